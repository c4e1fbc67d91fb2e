//! `vfd-bridge` as a real process against the Modbus RTU VFD emulator on a real pty
//! (and on a TCP socket, as a transparent DTU), commanded over real iceoryx2 with a
//! unique instance name.
//!
//! Timeouts are generous (seconds) so a loaded 2-core machine does not make the test
//! flaky; nothing here asserts a latency figure.

use fieldctl_ipc::mac::CommandExt as _;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use fieldctl_emulators::fieldbus::{FaultInjection, Served, VfdParams, VfdSlave};
use fieldctl_ipc::{
    Direction, DriveCommand, DriveSetpoint, DriveStatus, Heartbeat, Names, Role, SafetyMode,
    SafetyState, health, ports, time::monotonic_ns,
};
use iceoryx2::prelude::SignalHandlingMode;
use io_bridge::fieldbus::drives::{DriveMap, DriveModel};
use io_bridge::fieldbus::modbus::{ExceptionCode, RtuTiming};
use io_bridge::fieldbus::vfd_bus::EXCEPTION_FAULT_BASE;
use io_bridge::transport::{Link, PtyPair, TcpLink};

const WAIT: Duration = Duration::from_secs(15);

fn unique_instance(tag: &str) -> String {
    format!(
        "t-{tag}-{}-{}",
        std::process::id(),
        monotonic_ns() % 1_000_000_000
    )
}

fn emulator(serial: bool) -> VfdSlave {
    let drives = vec![
        VfdParams {
            slave: 1,
            map: DriveMap::builtin(DriveModel::Ski600, 50.0),
            accel_s: 1.0,
            decel_s: 1.0,
            quick_s: None,
        },
        VfdParams {
            slave: 2,
            map: DriveMap::builtin(DriveModel::InovanceMd, 50.0),
            accel_s: 1.0,
            decel_s: 1.0,
            quick_s: None,
        },
    ];
    let timing = serial.then(|| RtuTiming::for_baud(115_200).unwrap());
    VfdSlave::new(drives, timing)
}

/// Serve the emulator on `link` from a thread until `stop`.
fn serve(
    link: Box<dyn Link>,
    emu: VfdSlave,
    stop: Arc<AtomicBool>,
) -> (Arc<Mutex<Served<VfdSlave>>>, std::thread::JoinHandle<()>) {
    serve_observed(link, emu, stop, |_| {})
}

/// [`serve`], calling `observe` with the emulator after every poll (under the lock,
/// so it sees each change within one poll, ~2 ms, whoever else waits for the lock).
fn serve_observed(
    link: Box<dyn Link>,
    emu: VfdSlave,
    stop: Arc<AtomicBool>,
    mut observe: impl FnMut(&VfdSlave) + Send + 'static,
) -> (Arc<Mutex<Served<VfdSlave>>>, std::thread::JoinHandle<()>) {
    let served = Arc::new(Mutex::new(Served::new(emu, link)));
    let s2 = served.clone();
    let h = std::thread::spawn(move || {
        while !stop.load(Ordering::Relaxed) {
            let now_us = monotonic_ns() / 1000;
            // The lock is held only for one bounded poll.
            let mut g = s2.lock().unwrap();
            let r = g.poll_io(now_us, Duration::from_millis(2));
            observe(&g.device);
            drop(g);
            if r.is_err() {
                std::thread::sleep(Duration::from_millis(2));
            }
            std::thread::yield_now();
        }
    });
    (served, h)
}

fn write_config(dir: &Path, transport: &str, instance_in_file: &str) -> std::path::PathBuf {
    write_config_with(dir, transport, instance_in_file, 400, "")
}

/// `extra`: more top-level keys.
fn write_config_with(
    dir: &Path,
    transport: &str,
    instance_in_file: &str,
    command_timeout_ms: u64,
    extra: &str,
) -> std::path::PathBuf {
    let text = format!(
        r#"
instance = "{instance_in_file}"
bus = "bus0"
command_timeout_ms = {command_timeout_ms}
poll_period_ms = 100
{extra}
{transport}

[[drive]]
drive_id = 0
slave = 1
model = "ski600"

[[drive]]
drive_id = 1
slave = 2
model = "inovance-md"
comm_timeout_s = 2.0
"#
    );
    let p = dir.join("vfd.toml");
    std::fs::write(&p, text).unwrap();
    p
}

/// The test's stand-in for the supervisor's signing key; the bridge gets its public key.
fn test_signer(instance: &str) -> fieldctl_ipc::auth::SafetySigner {
    fieldctl_ipc::auth::SafetySigner::from_seed(instance, [9; 32])
}

fn spawn_bridge(config: &Path, instance: &str) -> Child {
    Command::new(env!("CARGO_BIN_EXE_vfd-bridge"))
        .with_run_key(fieldctl_ipc::mac::install_generated().unwrap())
        .env(
            fieldctl_ipc::auth::PUBLIC_KEY_ENV,
            test_signer("").public_hex(),
        )
        .args(["--config", config.to_str().unwrap(), "--instance", instance])
        .env("RUST_LOG", "info")
        .stdin(Stdio::null())
        .spawn()
        .expect("spawn vfd-bridge")
}

struct Ipc {
    _node: ports::Node,
    safety: ports::Publisher<SafetyState>,
    signer: fieldctl_ipc::auth::SafetySigner,
    cmd: ports::Publisher<DriveCommand>,
    status: ports::Subscriber<DriveStatus>,
    cmd_seq: u64,
    safety_seq: u64,
    current_safety: (bool, u64),
    last_status: Option<DriveStatus>,
    /// `fault_reset_seq` of the published safety states.
    fault_reset_seq: u32,
    /// How far behind its issue time a command's source epoch is.
    source_age_ns: u64,
    /// The source epoch of the last command.
    last_source: u64,
}

impl Ipc {
    fn new(instance: &str) -> Self {
        let names = Names::for_instance(instance).unwrap();
        let node =
            ports::open_node(&names, Role::Sim, "test", SignalHandlingMode::Disabled).unwrap();
        Self {
            signer: test_signer(instance),
            safety: ports::publisher(&node, &names.safety()).unwrap(),
            cmd: ports::publisher(&node, &names.drive_cmd("bus0").unwrap()).unwrap(),
            status: ports::subscriber(&node, &names.drive_status("bus0").unwrap()).unwrap(),
            _node: node,
            cmd_seq: 0,
            safety_seq: 0,
            current_safety: (false, 0),
            last_status: None,
            fault_reset_seq: 0,
            source_age_ns: 1_000_000,
            last_source: 0,
        }
    }

    /// Publish (and keep re-publishing with every command, as the supervisor does
    /// periodically) the safety state.
    fn safety(&mut self, armed: bool, epoch: u64) {
        self.current_safety = (armed, epoch);
        self.safety_seq += 1;
        let mut s = SafetyState {
            seq: self.safety_seq,
            issued_mono_ns: monotonic_ns(),
            epoch,
            mode: if armed {
                SafetyMode::Armed as u8
            } else {
                SafetyMode::SafeStopped as u8
            },
            fault_reset_seq: self.fault_reset_seq,
            ..Default::default()
        };
        self.signer.sign(&mut s);
        ports::send(&self.safety, s).unwrap();
    }

    fn command(&mut self, epoch: u64, hz: f32) {
        let (armed, e) = self.current_safety;
        self.safety(armed, e);
        self.command_only(epoch, hz);
    }

    /// A command without re-publishing the safety state (a silent supervisor).
    fn command_only(&mut self, epoch: u64, hz: f32) {
        self.cmd_seq += 1;
        let now = monotonic_ns();
        let mut c = DriveCommand {
            seq: self.cmd_seq,
            issued_mono_ns: now,
            safety_epoch: epoch,
            count: 2,
            ..Default::default()
        };
        c.drives[0] = DriveSetpoint {
            source_mono_ns: now - self.source_age_ns,
            freq_hz: hz,
            drive_id: 0,
            slave_addr: 1,
            direction: Direction::Forward as u8,
            run: 1,
        };
        c.drives[1] = DriveSetpoint {
            source_mono_ns: now - self.source_age_ns,
            freq_hz: hz,
            drive_id: 1,
            slave_addr: 2,
            direction: Direction::Reverse as u8,
            run: 1,
        };
        self.last_source = c.drives[0].source_mono_ns;
        ports::send(&self.cmd, c).unwrap();
    }

    fn status(&mut self) -> Option<DriveStatus> {
        if let (Some(s), _) = ports::drain_latest(&self.status).unwrap() {
            self.last_status = Some(s);
        }
        self.last_status
    }
}

/// Repeat `tick` every 20 ms until `done` or the timeout.
fn until(
    what: &str,
    ipc: &mut Ipc,
    mut tick: impl FnMut(&mut Ipc),
    mut done: impl FnMut(&mut Ipc) -> bool,
) {
    let t0 = Instant::now();
    while !done(ipc) {
        assert!(t0.elapsed() < WAIT, "timed out waiting for: {what}");
        tick(ipc);
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn drive_state(served: &Arc<Mutex<Served<VfdSlave>>>, slave: u8) -> (bool, f32, f32) {
    let s = served.lock().unwrap();
    let d = s.device.drive(slave).unwrap();
    (d.is_running(), d.setpoint_hz(), d.output_hz())
}

/// Kills the child if the test panics before it exited, so a failed test leaves no
/// bridge behind (holding the test's output pipes open).
struct KillOnDrop(Child);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        if matches!(self.0.try_wait(), Ok(None)) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
}

fn sigterm(child: &Child) {
    // SAFETY: plain kill(2) on our own child's pid.
    let r = unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGTERM) };
    assert_eq!(r, 0);
}

fn wait_exit(child: &mut Child) -> std::process::ExitStatus {
    let t0 = Instant::now();
    loop {
        if let Some(st) = child.try_wait().unwrap() {
            return st;
        }
        if t0.elapsed() > WAIT {
            let _ = child.kill();
            panic!("vfd-bridge did not exit after SIGTERM");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn vfd_bridge_over_pty_runs_stops_and_reports() {
    fieldctl_ipc::mac::install_generated().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let instance = unique_instance("vfdpty");
    let pty = PtyPair::open().unwrap();
    let transport = format!(
        "[transport]\nkind = \"serial\"\npath = \"{}\"\nbaud = 115200\n",
        pty.slave_path().display()
    );
    // The file names another instance; --instance must win.
    let cfg = write_config(dir.path(), &transport, "not-this-one");
    let stop = Arc::new(AtomicBool::new(false));
    let (served, emu_thread) = serve(
        Box::new(pty.into_master_link()),
        emulator(true),
        stop.clone(),
    );
    let mut ipc = Ipc::new(&instance);
    let mut bridge = spawn_bridge(&cfg, &instance);

    // Start-up: no safety publisher yet = SafeStopped; the comm-loss timeout is written.
    until(
        "comm-loss timeout written and status published",
        &mut ipc,
        |i| i.safety(false, 0),
        |i| {
            let written = served
                .lock()
                .unwrap()
                .device
                .drive(2)
                .unwrap()
                .comm_timeout_s()
                == 2.0;
            written && i.status().is_some()
        },
    );
    assert!(!drive_state(&served, 1).0);

    // Armed + fresh commands: both drives run at the setpoint, status acks the command.
    ipc.safety(true, 1);
    until(
        "drives running at 30 Hz",
        &mut ipc,
        |i| i.command(1, 30.0),
        |_| {
            let (r1, sp1, out1) = drive_state(&served, 1);
            let (r2, sp2, out2) = drive_state(&served, 2);
            r1 && r2
                && (sp1 - 30.0).abs() < 0.01
                && (sp2 - 30.0).abs() < 0.01
                && out1 > 1.0
                && out2 < -1.0
        },
    );
    until(
        "status shows the running drives and the acked command",
        &mut ipc,
        |i| i.command(1, 30.0),
        |i| {
            i.status().is_some_and(|s| {
                let f = s.active();
                f.len() == 2
                    && f.iter().all(|d| d.online == 1 && d.acked_cmd_seq > 0)
                    && f[0].actual_freq_hz > 1.0
                    && f[0].ack_mono_ns >= f[0].acked_source_mono_ns
                    && f[1].direction == Direction::Reverse as u8
            })
        },
    );

    // Safety stop while the kernel keeps sending: both drives stop, ramp to 0 Hz.
    ipc.safety(false, 2);
    until(
        "safety stop -> drives at 0 Hz",
        &mut ipc,
        |i| i.command(1, 30.0),
        |_| {
            let (r1, _, o1) = drive_state(&served, 1);
            let (r2, _, o2) = drive_state(&served, 2);
            !r1 && !r2 && o1 == 0.0 && o2 == 0.0
        },
    );
    // Commands of the old epoch do not restart them after a re-arm.
    ipc.safety(true, 3);
    for _ in 0..20 {
        ipc.command(1, 30.0);
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(!drive_state(&served, 1).0, "old-epoch command must not run");

    // New epoch runs; then the commands stop coming: stale -> stopped.
    until(
        "re-armed drives run",
        &mut ipc,
        |i| i.command(3, 20.0),
        |_| drive_state(&served, 1).0,
    );
    until(
        "stale commands -> stopped",
        &mut ipc,
        |_| {},
        |_| !drive_state(&served, 1).0 && !drive_state(&served, 2).0,
    );

    // An exception reply is reported with its code; the drive stays online.
    served.lock().unwrap().device.inject(
        2,
        FaultInjection {
            exception: Some(ExceptionCode::SERVER_DEVICE_BUSY),
            ..Default::default()
        },
    );
    until(
        "exception code in the status",
        &mut ipc,
        |i| i.command(3, 20.0),
        |i| {
            i.status().is_some_and(|s| {
                let f = s.active()[1];
                f.online == 1
                    && f.fault_code & EXCEPTION_FAULT_BASE != 0
                    && f.fault_code & 0xFF == 6
            })
        },
    );
    served
        .lock()
        .unwrap()
        .device
        .inject(2, FaultInjection::default());

    // CRC errors on every reply of drive 1: retried, then reported offline; drive 2
    // keeps being served. Clean replies again: back online.
    served.lock().unwrap().device.inject(
        1,
        FaultInjection {
            corrupt_crc: true,
            ..Default::default()
        },
    );
    until(
        "drive 1 offline after CRC errors, drive 2 online",
        &mut ipc,
        |i| i.command(3, 20.0),
        |i| {
            i.status().is_some_and(|s| {
                let f = s.active();
                f[0].online == 0 && f[1].online == 1 && f[1].fault_code == 0
            })
        },
    );
    served
        .lock()
        .unwrap()
        .device
        .inject(1, FaultInjection::default());
    until(
        "drive 1 online again",
        &mut ipc,
        |i| i.command(3, 20.0),
        |i| i.status().is_some_and(|s| s.active()[0].online == 1),
    );

    // Running again, then SIGTERM: the bridge stops both drives before it exits.
    until(
        "running before SIGTERM",
        &mut ipc,
        |i| i.command(3, 25.0),
        |_| drive_state(&served, 1).0 && drive_state(&served, 2).0,
    );
    sigterm(&bridge);
    let st = wait_exit(&mut bridge);
    assert!(st.success(), "vfd-bridge exit status {st}");
    assert!(!drive_state(&served, 1).0);
    assert!(!drive_state(&served, 2).0);
    // The bridge never sent a corrupt frame.
    let counters = served.lock().unwrap().device.codec_stats();
    assert_eq!(counters.crc_errors, 0, "{counters:?}");

    stop.store(true, Ordering::Relaxed);
    emu_thread.join().unwrap();
}

#[test]
fn vfd_bridge_over_tcp_dtu_survives_a_lost_link() {
    fieldctl_ipc::mac::install_generated().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let instance = unique_instance("vfdtcp");
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap();
    let transport = format!(
        "[transport]\nkind = \"tcp-client\"\naddr = \"{addr}\"\nbackoff_initial_ms = 50\nbackoff_max_ms = 200\n"
    );
    let cfg = write_config(dir.path(), &transport, &instance);
    let mut ipc = Ipc::new(&instance);
    let mut bridge = spawn_bridge(&cfg, &instance);
    ipc.safety(true, 1);

    // The "DTU": accept, serve RTU frames on the stream.
    let accept = |l: &std::net::TcpListener| {
        l.set_nonblocking(false).unwrap();
        let (s, _) = l.accept().unwrap();
        Box::new(TcpLink::new(s).unwrap()) as Box<dyn Link>
    };
    let stop = Arc::new(AtomicBool::new(false));
    let (served, emu_thread) = serve(accept(&listener), emulator(false), stop.clone());
    until(
        "drive runs over the DTU",
        &mut ipc,
        |i| i.command(1, 15.0),
        |i| drive_state(&served, 1).0 && i.status().is_some_and(|s| s.active()[0].online == 1),
    );

    // Link lost: the drives are reported offline.
    stop.store(true, Ordering::Relaxed);
    emu_thread.join().unwrap();
    let emu = Arc::try_unwrap(served)
        .ok()
        .unwrap()
        .into_inner()
        .unwrap()
        .into_parts()
        .0;
    until(
        "offline reported",
        &mut ipc,
        |i| i.command(1, 15.0),
        |i| {
            i.status()
                .is_some_and(|s| s.active().iter().all(|d| d.online == 0))
        },
    );

    // The DTU comes back: the bridge reconnects and the drives are online again.
    let stop = Arc::new(AtomicBool::new(false));
    let (served, emu_thread) = serve(accept(&listener), emu, stop.clone());
    until(
        "online again after reconnect",
        &mut ipc,
        |i| i.command(1, 15.0),
        |i| {
            i.status()
                .is_some_and(|s| s.active().iter().all(|d| d.online == 1))
        },
    );
    sigterm(&bridge);
    assert!(wait_exit(&mut bridge).success());
    assert!(!drive_state(&served, 1).0);
    assert!(!drive_state(&served, 2).0);
    stop.store(true, Ordering::Relaxed);
    emu_thread.join().unwrap();
}

#[test]
fn vfd_bridge_reopens_a_serial_port_that_came_back() {
    fieldctl_ipc::mac::install_generated().unwrap();
    // The bus pty is reached through a symlink, as the simulated field publishes it;
    // the first pty goes away (adapter unplugged) and a new one appears at the path.
    let dir = tempfile::tempdir().unwrap();
    let instance = unique_instance("vfdre");
    let link_path = dir.path().join("vfd-bus0");
    let pty = PtyPair::open().unwrap();
    std::os::unix::fs::symlink(pty.slave_path(), &link_path).unwrap();
    let transport = format!(
        "[transport]\nkind = \"serial\"\npath = \"{}\"\nbaud = 115200\n",
        link_path.display()
    );
    let cfg = write_config(dir.path(), &transport, &instance);
    let stop = Arc::new(AtomicBool::new(false));
    let (served, emu_thread) = serve(
        Box::new(pty.into_master_link()),
        emulator(true),
        stop.clone(),
    );
    let mut ipc = Ipc::new(&instance);
    let mut bridge = spawn_bridge(&cfg, &instance);
    ipc.safety(true, 1);
    until(
        "online on the first port",
        &mut ipc,
        |i| i.command(1, 10.0),
        |i| {
            i.status()
                .is_some_and(|s| s.active().iter().all(|d| d.online == 1))
        },
    );
    // Unplug: the pty (and its held slave side) closes.
    stop.store(true, Ordering::Relaxed);
    emu_thread.join().unwrap();
    drop(Arc::try_unwrap(served).ok().unwrap());
    until(
        "offline after the port went away",
        &mut ipc,
        |i| i.command(1, 10.0),
        |i| {
            i.status()
                .is_some_and(|s| s.active().iter().all(|d| d.online == 0))
        },
    );
    // Plug in again at the same path.
    let pty2 = PtyPair::open().unwrap();
    std::fs::remove_file(&link_path).unwrap();
    std::os::unix::fs::symlink(pty2.slave_path(), &link_path).unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let (served, emu_thread) = serve(
        Box::new(pty2.into_master_link()),
        emulator(true),
        stop.clone(),
    );
    until(
        "online again on the new port",
        &mut ipc,
        |i| i.command(1, 10.0),
        |i| {
            i.status()
                .is_some_and(|s| s.active().iter().all(|d| d.online == 1))
        },
    );
    assert!(drive_state(&served, 1).0, "commanded again after reopen");
    sigterm(&bridge);
    assert!(wait_exit(&mut bridge).success());
    assert!(!drive_state(&served, 1).0);
    stop.store(true, Ordering::Relaxed);
    emu_thread.join().unwrap();
}

#[test]
fn vfd_bridge_stops_the_drives_when_the_safety_state_goes_stale() {
    fieldctl_ipc::mac::install_generated().unwrap();
    // The supervisor's safety publisher stays alive (its service and port exist) but
    // stops publishing while the last state it sent was Armed; the kernel keeps sending
    // fresh commands of the current epoch. The drives must stop after safety_stale_ms
    // and stay stopped, until a fresh safety sample comes.
    const STALE_MS: u64 = 500;
    let dir = tempfile::tempdir().unwrap();
    let instance = unique_instance("vfdstale");
    let pty = PtyPair::open().unwrap();
    let transport = format!(
        "[transport]\nkind = \"serial\"\npath = \"{}\"\nbaud = 115200\n",
        pty.slave_path().display()
    );
    // Commands time out only well after the safety limit: a stop before that is the
    // stale safety state's, even if this test's thread is scheduled late.
    let cfg = write_config_with(
        dir.path(),
        &transport,
        &instance,
        4 * STALE_MS,
        &format!("safety_stale_ms = {STALE_MS}"),
    );
    let stop = Arc::new(AtomicBool::new(false));
    // Seen by the emulator thread, so the test's checks never wait for its lock (a
    // test thread waiting there sends neither commands nor safety samples): when it
    // first saw both drives stopped at 0 Hz (0: not both), and how often a drive went
    // from running to stopped.
    let stopped_since = Arc::new(AtomicU64::new(0));
    let stops = Arc::new(AtomicU64::new(0));
    let (served, emu_thread) = {
        let stopped_since = stopped_since.clone();
        let stops = stops.clone();
        let mut was_running = [false; 2];
        serve_observed(
            Box::new(pty.into_master_link()),
            emulator(true),
            stop.clone(),
            move |emu| {
                for (i, was) in was_running.iter_mut().enumerate() {
                    let running = emu.drive(i as u8 + 1).unwrap().is_running();
                    if *was && !running {
                        stops.fetch_add(1, Ordering::Relaxed);
                    }
                    *was = running;
                }
                let stopped = [1, 2].iter().all(|&a| {
                    let d = emu.drive(a).unwrap();
                    !d.is_running() && d.setpoint_hz() == 0.0
                });
                if !stopped {
                    stopped_since.store(0, Ordering::Relaxed);
                } else if stopped_since.load(Ordering::Relaxed) == 0 {
                    stopped_since.store(monotonic_ns(), Ordering::Relaxed);
                }
            },
        )
    };
    let mut ipc = Ipc::new(&instance);
    let names = Names::for_instance(&instance).unwrap();
    let hb_sub: ports::Subscriber<Heartbeat> = ports::subscriber(
        &ipc._node,
        &names.heartbeat(Role::VfdBridge, "bus0").unwrap(),
    )
    .unwrap();
    let mut last_health = 0u32;
    let mut health_now = |sub: &ports::Subscriber<Heartbeat>| {
        if let (Some(h), _) = ports::drain_latest(sub).unwrap() {
            last_health = h.health;
        }
        last_health
    };
    let mut bridge = KillOnDrop(spawn_bridge(&cfg, &instance));
    let stale_bits = health::STALE_INPUT | health::DEGRADED;

    ipc.safety(true, 1);
    until(
        "drives running at 20 Hz with safety samples",
        &mut ipc,
        |i| i.command(1, 20.0),
        |_| {
            let (r1, sp1, _) = drive_state(&served, 1);
            let (r2, sp2, _) = drive_state(&served, 2);
            r1 && r2 && (sp1 - 20.0).abs() < 0.01 && (sp2 - 20.0).abs() < 0.01
        },
    );
    // Running on fresh samples for a while (longer than the limit): no stale stop.
    let stops_before = stops.load(Ordering::Relaxed);
    let t = Instant::now();
    while t.elapsed() < Duration::from_millis(2 * STALE_MS) {
        ipc.command(1, 20.0);
        std::thread::sleep(Duration::from_millis(20));
    }
    assert_eq!(
        stops.load(Ordering::Relaxed),
        stops_before,
        "a drive stopped although safety is fresh"
    );
    assert_eq!(health_now(&hb_sub) & stale_bits, 0);

    assert_eq!(stopped_since.load(Ordering::Relaxed), 0, "running");

    // The last safety sample; from now on only commands.
    let last_sample_ns = monotonic_ns();
    ipc.safety(true, 1);
    let t = Instant::now();
    let stopped_at_ns = loop {
        ipc.command_only(1, 20.0);
        let at = stopped_since.load(Ordering::Relaxed);
        if at != 0 {
            break at;
        }
        // Generous: the limit plus seconds for a loaded 2-core host.
        assert!(
            t.elapsed() < Duration::from_millis(STALE_MS) + WAIT,
            "drives still commanded to run {:?} after the last safety sample",
            t.elapsed()
        );
        std::thread::sleep(Duration::from_millis(10));
    };
    let after = Duration::from_nanos(stopped_at_ns - last_sample_ns);
    eprintln!("last safety sample -> both drives stopped at 0 Hz: {after:?}");
    // Never before the limit: the bridge cannot have received the sample before it
    // was sent.
    assert!(
        after >= Duration::from_millis(STALE_MS),
        "stopped after {after:?}, before the {STALE_MS} ms limit"
    );
    // Stays stopped while fresh commands of the current epoch keep coming.
    let t = Instant::now();
    while t.elapsed() < Duration::from_millis(3 * STALE_MS) {
        ipc.command_only(1, 20.0);
        std::thread::sleep(Duration::from_millis(20));
    }
    assert_eq!(
        stopped_since.load(Ordering::Relaxed),
        stopped_at_ns,
        "a drive was restarted without a safety sample"
    );
    let hb_t = Instant::now();
    while health_now(&hb_sub) & stale_bits != stale_bits {
        assert!(
            hb_t.elapsed() < WAIT,
            "heartbeat never flagged the stale safety"
        );
        ipc.command_only(1, 20.0);
        std::thread::sleep(Duration::from_millis(20));
    }
    assert_eq!(stopped_since.load(Ordering::Relaxed), stopped_at_ns);

    // Safety samples again (Armed, same epoch): the current epoch's commands drive
    // again, and the heartbeat flags clear.
    until(
        "drives run again on a fresh Armed of the same epoch",
        &mut ipc,
        |i| i.command(1, 20.0),
        |_| drive_state(&served, 1).0 && drive_state(&served, 2).0,
    );
    let hb_t = Instant::now();
    while health_now(&hb_sub) & stale_bits != 0 {
        assert!(hb_t.elapsed() < WAIT, "stale flags did not clear");
        ipc.command(1, 20.0);
        std::thread::sleep(Duration::from_millis(20));
    }

    sigterm(&bridge.0);
    assert!(wait_exit(&mut bridge.0).success());
    assert!(!drive_state(&served, 1).0);
    assert!(!drive_state(&served, 2).0);
    stop.store(true, Ordering::Relaxed);
    emu_thread.join().unwrap();
}

/// After a bridge died (kill -9 while armed) the drive with a comm-loss timeout latched
/// its comm-loss fault (Inovance Err16, 0x0010); the other drive has a fault of its own
/// (0x0007, cause persisting). The restarted bridge takes its first `fault_reset_seq`
/// as the baseline, ignores a new value while armed, and on a new value while
/// safe-stopped resets the comm-loss fault only; the other is logged as needing a
/// person at the drive.
#[test]
fn vfd_bridge_resets_only_comm_loss_faults_on_an_operator_order() {
    fieldctl_ipc::mac::install_generated().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let instance = unique_instance("vfdreset");
    let pty = PtyPair::open().unwrap();
    let transport = format!(
        "[transport]\nkind = \"serial\"\npath = \"{}\"\nbaud = 115200\n",
        pty.slave_path().display()
    );
    let cfg = write_config(dir.path(), &transport, &instance);
    let stop = Arc::new(AtomicBool::new(false));
    let (served, emu_thread) = serve(
        Box::new(pty.into_master_link()),
        emulator(true),
        stop.clone(),
    );
    let mut ipc = Ipc::new(&instance);
    ipc.fault_reset_seq = 3;
    let mut first = KillOnDrop(spawn_bridge(&cfg, &instance));
    ipc.safety(true, 1);
    until(
        "drives running",
        &mut ipc,
        |i| i.command(1, 20.0),
        |_| {
            drive_state(&served, 1).0
                && drive_state(&served, 2).0
                && served
                    .lock()
                    .unwrap()
                    .device
                    .drive(2)
                    .unwrap()
                    .comm_timeout_s()
                    > 1.9
        },
    );
    first.0.kill().unwrap();
    first.0.wait().unwrap();
    let resets = |slave: u8| served.lock().unwrap().device.drive(slave).unwrap().resets;
    let fault = |slave: u8| {
        served
            .lock()
            .unwrap()
            .device
            .drive(slave)
            .unwrap()
            .fault_code()
    };
    // The supervisor safe-stops; drive 2's 2 s comm-loss watchdog latches Err16 (the
    // serving thread's poll fails while no bridge holds the pty: step it here).
    until(
        "comm-loss fault latched",
        &mut ipc,
        |i| i.safety(false, 2),
        |_| {
            let mut g = served.lock().unwrap();
            g.device.step(monotonic_ns() / 1000);
            g.device.drive(2).unwrap().fault_code() == 0x0010
        },
    );
    served.lock().unwrap().device.inject(
        1,
        FaultInjection {
            fault_code: 0x0007,
            ..Default::default()
        },
    );
    // A new bridge; the order counter moved meanwhile: its first value is no order.
    ipc.fault_reset_seq = 4;
    let log = dir.path().join("bridge2.log");
    let mut second = KillOnDrop(
        Command::new(env!("CARGO_BIN_EXE_vfd-bridge"))
            .with_run_key(fieldctl_ipc::mac::install_generated().unwrap())
            .args(["--config", cfg.to_str().unwrap(), "--instance", &instance])
            .env(
                fieldctl_ipc::auth::PUBLIC_KEY_ENV,
                test_signer("").public_hex(),
            )
            .env("RUST_LOG", "info")
            .stdin(Stdio::null())
            .stdout(std::fs::File::create(&log).unwrap())
            .stderr(std::fs::File::create(dir.path().join("bridge2.err")).unwrap())
            .spawn()
            .unwrap(),
    );
    until(
        "restarted bridge reports both faults",
        &mut ipc,
        |i| i.safety(false, 2),
        |i| {
            i.status()
                .is_some_and(|s| s.drives[0].fault_code == 7 && s.drives[1].fault_code == 0x10)
        },
    );
    let t = Instant::now();
    while t.elapsed() < Duration::from_millis(500) {
        ipc.safety(false, 2);
        std::thread::sleep(Duration::from_millis(20));
    }
    assert_eq!((resets(1), resets(2)), (0, 0), "the baseline is no order");
    // A new value while armed: ignored (an armed drive is never reset).
    ipc.fault_reset_seq = 5;
    let t = Instant::now();
    while t.elapsed() < Duration::from_millis(500) {
        ipc.safety(true, 3);
        std::thread::sleep(Duration::from_millis(20));
    }
    assert_eq!((resets(1), resets(2)), (0, 0), "no reset while armed");
    assert_eq!(fault(2), 0x0010);
    // Safe-stopped again, then the operator's order.
    ipc.safety(false, 4);
    std::thread::sleep(Duration::from_millis(100));
    ipc.fault_reset_seq = 6;
    let t0 = Instant::now();
    until(
        "comm-loss fault reset and reported cleared",
        &mut ipc,
        |i| i.safety(false, 4),
        |i| i.status().is_some_and(|s| s.drives[1].fault_code == 0),
    );
    eprintln!(
        "order published -> cleared fault in DriveStatus: {:?}",
        t0.elapsed()
    );
    assert_eq!(resets(2), 1);
    assert_eq!(resets(1), 0, "a fault that is not comm loss is not reset");
    assert_eq!(fault(1), 0x0007);
    assert_eq!(ipc.status().unwrap().drives[0].fault_code, 7);
    // Once per value: the same value again does nothing.
    let t = Instant::now();
    while t.elapsed() < Duration::from_millis(300) {
        ipc.safety(false, 4);
        std::thread::sleep(Duration::from_millis(20));
    }
    assert_eq!(resets(2), 1);
    sigterm(&second.0);
    assert!(wait_exit(&mut second.0).success());
    let text = std::fs::read_to_string(&log).unwrap()
        + &std::fs::read_to_string(dir.path().join("bridge2.err")).unwrap();
    assert!(text.contains("resetting comm-loss fault"), "{text}");
    assert!(text.contains("needs a person at the drive"), "{text}");
    assert!(text.contains("ignored"), "{text}");
    stop.store(true, Ordering::Relaxed);
    emu_thread.join().unwrap();
}

/// The age check at the last point, on the real process over a pty: commands whose
/// source epochs are a steady age behind (0 ms up to past the 440 ms budget, as a
/// steady DTU delay would make them). No run write may be acknowledged later than the
/// budget after its epoch; setpoints too old for it (age + the 20 ms worst write
/// time over the budget) get their drive's stop instead, counted in the status and
/// flagged in the heartbeat.
#[test]
fn vfd_bridge_refuses_setpoints_too_old_for_the_budget() {
    const BUDGET_NS: u64 = 440_000_000;
    let dir = tempfile::tempdir().unwrap();
    let instance = unique_instance("vfdage");
    let pty = PtyPair::open().unwrap();
    let transport = format!(
        "[transport]\nkind = \"serial\"\npath = \"{}\"\nbaud = 115200\n",
        pty.slave_path().display()
    );
    // Commands stay fresh (issued now) whatever their source's age; a test thread
    // stalled on a loaded host must not make the safety state stale meanwhile.
    let cfg = write_config_with(
        dir.path(),
        &transport,
        &instance,
        400,
        "budget_ms = 440\nwrite_ack_worst_ms = 20\nsafety_stale_ms = 3000",
    );
    let stop = Arc::new(AtomicBool::new(false));
    // Seen by the emulator thread, so the test thread never waits for its lock (it
    // would send no commands meanwhile): both drives running, either running.
    let (both_run, any_run) = (
        Arc::new(AtomicBool::new(false)),
        Arc::new(AtomicBool::new(false)),
    );
    let (served, emu_thread) = {
        let (both, any) = (both_run.clone(), any_run.clone());
        serve_observed(
            Box::new(pty.into_master_link()),
            emulator(true),
            stop.clone(),
            move |emu| {
                let r = [1, 2].map(|a| emu.drive(a).unwrap().is_running());
                both.store(r[0] && r[1], Ordering::Relaxed);
                any.store(r[0] || r[1], Ordering::Relaxed);
            },
        )
    };
    let mut ipc = Ipc::new(&instance);
    let names = Names::for_instance(&instance).unwrap();
    let hb_sub: ports::Subscriber<Heartbeat> = ports::subscriber(
        &ipc._node,
        &names.heartbeat(Role::VfdBridge, "bus0").unwrap(),
    )
    .unwrap();
    let status_sub: ports::Subscriber<DriveStatus> =
        ports::subscriber(&ipc._node, &names.drive_status("bus0").unwrap()).unwrap();
    let mut bridge = KillOnDrop(spawn_bridge(&cfg, &instance));
    until(
        "comm-loss timeout written and status published",
        &mut ipc,
        |i| i.safety(false, 0),
        |i| {
            let written = served
                .lock()
                .unwrap()
                .device
                .drive(2)
                .unwrap()
                .comm_timeout_s()
                == 2.0;
            written && i.status().is_some()
        },
    );
    ipc.safety(true, 1);
    let mut late_setpoints = 0u32;
    let mut last_status = None::<DriveStatus>;
    let mut seen = std::collections::HashSet::new();
    for age_ms in [0u64, 200, 380, 420, 439, 500] {
        ipc.source_age_ns = age_ms * 1_000_000;
        let mut sources = std::collections::HashSet::new();
        let (mut run_acks, mut stop_acks, mut ran) = (0u32, 0u32, false);
        let mut worst_run_ack_ns = 0u64;
        let mut flagged = false;
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_millis(1200) {
            ipc.command(1, 30.0);
            sources.insert(ipc.last_source);
            std::thread::sleep(Duration::from_millis(20));
            while let Some(smp) = status_sub.receive().unwrap() {
                let st = *smp.payload();
                assert_eq!(
                    st.late_acks, 0,
                    "a run write acknowledged over the budget: {st:?}"
                );
                for f in st.active() {
                    if f.acked_source_mono_ns == 0 || !seen.insert((f.drive_id, f.ack_mono_ns)) {
                        continue;
                    }
                    let lat = f.ack_mono_ns.saturating_sub(f.acked_source_mono_ns);
                    // every run ack, of whichever phase, is inside the budget
                    if f.acked_run == 1 {
                        assert!(
                            lat <= BUDGET_NS,
                            "age {age_ms} ms: drive {} run write acknowledged {:.1} ms after its epoch",
                            f.drive_id,
                            lat as f64 / 1e6
                        );
                    }
                    if !sources.contains(&f.acked_source_mono_ns) {
                        continue; // a write of the phase before
                    }
                    if f.acked_run == 1 {
                        worst_run_ack_ns = worst_run_ack_ns.max(lat);
                        run_acks += 1;
                    } else {
                        stop_acks += 1;
                    }
                }
                last_status = Some(st);
            }
            if let (Some(h), _) = ports::drain_latest(&hb_sub).unwrap() {
                flagged |= h.health & health::LATE_SETPOINT != 0;
            }
            ran |= both_run.load(Ordering::Relaxed);
        }
        let st = last_status.expect("statuses");
        let refused = st.late_setpoints - late_setpoints;
        late_setpoints = st.late_setpoints;
        eprintln!(
            "source age {age_ms:>3} ms: {run_acks} run acks (worst {:.1} ms after the epoch), \
             {stop_acks} stop acks, {refused} setpoints refused",
            worst_run_ack_ns as f64 / 1e6
        );
        match age_ms {
            // well inside: the drives run, nothing refused (a host stall may refuse one)
            0 | 200 | 380 => {
                assert!(ran && run_acks > 0, "age {age_ms} ms: the drives must run");
                assert!(refused <= 2, "age {age_ms} ms: {refused} refused");
            }
            // 420 + 20 = 440: on the edge, either; only the invariant above holds
            420 => {}
            // over: never a run, the drives are stopped and it is said
            _ => {
                assert_eq!(run_acks, 0, "age {age_ms} ms: no run write");
                assert!(
                    stop_acks > 0 && refused > 0,
                    "age {age_ms} ms: stop writes instead"
                );
                assert!(
                    !any_run.load(Ordering::Relaxed),
                    "age {age_ms} ms: a drive runs"
                );
                assert!(flagged, "age {age_ms} ms: heartbeat LATE_SETPOINT");
            }
        }
    }
    assert_eq!(last_status.unwrap().late_acks, 0);
    sigterm(&bridge.0);
    let st = wait_exit(&mut bridge.0);
    assert!(st.success(), "vfd-bridge exit status {st}");
    stop.store(true, Ordering::Relaxed);
    emu_thread.join().unwrap();
}
