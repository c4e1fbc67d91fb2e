//! `can-bridge` as a real process against the emulated slcan adapter + four CiA 402
//! wheel nodes on a real pty, commanded over real iceoryx2 (unique instance).
//!
//! SocketCAN is not exercised here: this machine has no CAN netdev and no `vcan`
//! module. The SocketCAN back-end is compiled and unit-tested (frame conversion,
//! missing interface) in `io_bridge::fieldbus::socketcan`.
//!
//! Timeouts are generous (seconds); nothing asserts a latency figure.

use fieldctl_ipc::mac::CommandExt as _;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use fieldctl_emulators::fieldbus::{Served, SteerNode, SteerParams};
use fieldctl_ipc::{
    Heartbeat, MAX_WHEELS, Names, Role, SafetyMode, SafetyState, SteeringCommand, SteeringStatus,
    WheelSetpoint, health, ports, time::monotonic_ns,
};
use iceoryx2::prelude::SignalHandlingMode;
use io_bridge::transport::PtyPair;

const WAIT: Duration = Duration::from_secs(15);

/// The test's stand-in for the supervisor's signing key; the bridge gets its public key.
fn test_signer(instance: &str) -> fieldctl_ipc::auth::SafetySigner {
    fieldctl_ipc::auth::SafetySigner::from_seed(instance, [9; 32])
}

struct Ipc {
    _node: ports::Node,
    signer: fieldctl_ipc::auth::SafetySigner,
    safety: ports::Publisher<SafetyState>,
    cmd: ports::Publisher<SteeringCommand>,
    status: ports::Subscriber<SteeringStatus>,
    seq: u64,
    armed: bool,
    epoch: u64,
    /// Publish the safety state with every tick (false: a silent supervisor).
    publish_safety: bool,
    last: Option<SteeringStatus>,
    /// Statuses received with a wheel offline (every sample, not only the newest).
    offline_statuses: u64,
}

impl Ipc {
    fn tick(&mut self, angle: Option<f32>) {
        self.seq += 1;
        let now = monotonic_ns();
        let mut s = SafetyState {
            seq: self.seq,
            issued_mono_ns: now,
            epoch: self.epoch,
            mode: if self.armed {
                SafetyMode::Armed as u8
            } else {
                SafetyMode::SafeStopped as u8
            },
            ..Default::default()
        };
        self.signer.sign(&mut s);
        if self.publish_safety {
            ports::send(&self.safety, s).unwrap();
        }
        if let Some(a) = angle {
            let w = WheelSetpoint {
                angle_rad: a,
                speed_mps: 0.6,
                hold: 0,
                _reserved: [0; 7],
            };
            let c = SteeringCommand {
                seq: self.seq,
                issued_mono_ns: now,
                source_mono_ns: now - 1_000_000,
                safety_epoch: self.epoch,
                wheels: [w; MAX_WHEELS],
            };
            ports::send(&self.cmd, c).unwrap();
        }
        while let Some(s) = self.status.receive().unwrap() {
            let s = *s.payload();
            if s.wheels.iter().any(|w| w.online != 1) {
                self.offline_statuses += 1;
            }
            self.last = Some(s);
        }
    }
}

impl Ipc {
    /// The kernel's and the supervisor's side of the steering bus `steer0`.
    fn open(instance: &str, armed: bool, epoch: u64) -> Ipc {
        let names = Names::for_instance(instance).unwrap();
        let node =
            ports::open_node(&names, Role::Sim, "test", SignalHandlingMode::Disabled).unwrap();
        Ipc {
            signer: test_signer(instance),
            safety: ports::publisher(&node, &names.safety()).unwrap(),
            cmd: ports::publisher(&node, &names.steer_cmd("steer0").unwrap()).unwrap(),
            status: ports::subscriber(&node, &names.steer_status("steer0").unwrap()).unwrap(),
            _node: node,
            seq: 0,
            armed,
            epoch,
            publish_safety: true,
            last: None,
            offline_statuses: 0,
        }
    }
}

/// A can-bridge config for bus `steer0` over slcan at `port`.
fn can_config(dir: &std::path::Path, port: &std::path::Path) -> std::path::PathBuf {
    can_config_with(dir, port, 300, "")
}

/// `extra`: more top-level keys (one per line).
fn can_config_with(
    dir: &std::path::Path,
    port: &std::path::Path,
    command_timeout_ms: u64,
    extra: &str,
) -> std::path::PathBuf {
    let cfg = dir.join("can.toml");
    std::fs::write(
        &cfg,
        format!(
            "bus = \"steer0\"\ncommand_timeout_ms = {command_timeout_ms}\n{extra}\n[can]\nkind = \"slcan\"\npath = \"{}\"\nbitrate = 500000\n",
            port.display()
        ),
    )
    .unwrap();
    cfg
}

fn until(what: &str, ipc: &mut Ipc, angle: Option<f32>, mut done: impl FnMut(&Ipc) -> bool) {
    let t0 = Instant::now();
    loop {
        ipc.tick(angle);
        if done(ipc) {
            return;
        }
        assert!(t0.elapsed() < WAIT, "timed out waiting for: {what}");
        std::thread::sleep(Duration::from_millis(20));
    }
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

fn wait_exit(child: &mut Child) -> std::process::ExitStatus {
    let t0 = Instant::now();
    loop {
        if let Some(st) = child.try_wait().unwrap() {
            return st;
        }
        if t0.elapsed() > WAIT {
            let _ = child.kill();
            panic!("can-bridge did not exit after SIGTERM");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn can_bridge_over_slcan_pty_steers_holds_and_stops() {
    fieldctl_ipc::mac::install_generated().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let instance = format!(
        "t-can-{}-{}",
        std::process::id(),
        monotonic_ns() % 1_000_000_000
    );
    // The adapter behind a symlink, like a udev name.
    let adapter = Adapter::plug(&dir.path().join("ttyCAN0"));
    let cfg = can_config(dir.path(), &dir.path().join("ttyCAN0"));
    let mut ipc = Ipc::open(&instance, false, 0);
    let mut bridge: Child = Command::new(env!("CARGO_BIN_EXE_can-bridge"))
        .with_run_key(fieldctl_ipc::mac::install_generated().unwrap())
        .env(
            fieldctl_ipc::auth::PUBLIC_KEY_ENV,
            test_signer("").public_hex(),
        )
        .args(["--config", cfg.to_str().unwrap(), "--instance", &instance])
        .stdin(Stdio::null())
        .spawn()
        .expect("spawn can-bridge");

    let wheel = |i: usize| adapter.wheel(i);
    let target = 12f32.to_radians();

    // Not armed: the nodes are started but halted.
    until(
        "adapter opened, wheels online in the status",
        &mut ipc,
        Some(target),
        |i| {
            i.last
                .is_some_and(|s| s.wheels.iter().all(|w| w.online == 1))
        },
    );
    assert!(adapter.served.lock().unwrap().device.is_open());
    assert!(!wheel(0).enabled());

    ipc.armed = true;
    ipc.epoch = 1;
    until(
        "wheels steer to 12 deg and drive",
        &mut ipc,
        Some(target),
        |_| {
            (0..4).all(|i| {
                let w = wheel(i);
                w.enabled() && (w.angle_rad - target).abs() < 2e-3 && w.speed_mps > 0.3
            })
        },
    );
    until(
        "status reports the angle and acks the command",
        &mut ipc,
        Some(target),
        |i| {
            i.last.is_some_and(|s| {
                s.wheels
                    .iter()
                    .all(|w| (w.angle_rad - target).abs() < 2e-3 && w.acked_source_mono_ns > 0)
            })
        },
    );

    // Safety stop while commands keep coming: halt, steering held at its angle.
    ipc.armed = false;
    ipc.epoch = 2;
    until(
        "safety stop halts the wheels",
        &mut ipc,
        Some(-target),
        |_| {
            (0..4).all(|i| {
                let w = wheel(i);
                !w.enabled() && w.speed_mps.abs() < 0.02
            })
        },
    );
    assert!((wheel(0).angle_rad - target).abs() < 2e-3, "steering held");

    // Re-armed, driving; then commands stop: stale -> halted.
    ipc.armed = true;
    ipc.epoch = 3;
    until("re-armed wheels drive", &mut ipc, Some(0.0), |_| {
        wheel(3).enabled()
    });
    until("stale commands halt", &mut ipc, None, |_| {
        !wheel(3).enabled()
    });

    // Driving again, SIGTERM: halted on exit.
    until("driving before SIGTERM", &mut ipc, Some(0.0), |_| {
        wheel(1).enabled()
    });
    assert_eq!(
        // SAFETY: kill(2) on our own child.
        unsafe { libc::kill(bridge.id() as libc::pid_t, libc::SIGTERM) },
        0
    );
    assert!(wait_exit(&mut bridge).success());
    assert!((0..4).all(|i| !wheel(i).enabled()));
    adapter.unplug();
}

/// An emulated slcan adapter + four nodes served on its own thread until `stop`.
struct Adapter {
    served: Arc<Mutex<Served<SteerNode>>>,
    /// When the adapter thread first saw every wheel halted at target speed 0 (0 while
    /// one is driven): seen within one poll (~2 ms), whoever else waits for the lock.
    halted_since_ns: Arc<AtomicU64>,
    /// Times a wheel went from enabled to not enabled.
    halts: Arc<AtomicU64>,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Adapter {
    /// A fresh pty with the adapter behind it; `link` (a symlink, like a udev name)
    /// is pointed at its slave end.
    fn plug(link: &std::path::Path) -> Adapter {
        Self::plug_silent_for(link, Duration::ZERO)
    }

    /// As [`Self::plug`], but the adapter reads nothing and answers nothing for
    /// `silent` (an adapter still booting, or a pty nobody serves yet).
    fn plug_silent_for(link: &std::path::Path, silent: Duration) -> Adapter {
        let pty = PtyPair::open().unwrap();
        let _ = std::fs::remove_file(link);
        std::os::unix::fs::symlink(pty.slave_path(), link).unwrap();
        let served = Arc::new(Mutex::new(Served::new(
            SteerNode::new(SteerParams::default()),
            Box::new(pty.into_master_link()),
        )));
        let stop = Arc::new(AtomicBool::new(false));
        let halted_since_ns = Arc::new(AtomicU64::new(0));
        let halts = Arc::new(AtomicU64::new(0));
        let thread = {
            let (served, stop, since) = (served.clone(), stop.clone(), halted_since_ns.clone());
            let halts = halts.clone();
            let mut was_enabled = [false; MAX_WHEELS];
            std::thread::spawn(move || {
                let t0 = Instant::now();
                while t0.elapsed() < silent && !stop.load(Ordering::Relaxed) {
                    std::thread::sleep(Duration::from_millis(5));
                }
                while !stop.load(Ordering::Relaxed) {
                    let mut g = served.lock().unwrap();
                    let r = g.poll_io(monotonic_ns() / 1000, Duration::from_millis(2));
                    for (i, was) in was_enabled.iter_mut().enumerate() {
                        let enabled = g.device.wheel(i).enabled();
                        if *was && !enabled {
                            halts.fetch_add(1, Ordering::Relaxed);
                        }
                        *was = enabled;
                    }
                    let halted = (0..MAX_WHEELS).all(|i| {
                        let w = g.device.wheel(i);
                        !w.enabled() && w.target_speed_mps == 0.0
                    });
                    drop(g);
                    if !halted {
                        since.store(0, Ordering::Relaxed);
                    } else if since.load(Ordering::Relaxed) == 0 {
                        since.store(monotonic_ns(), Ordering::Relaxed);
                    }
                    if r.is_err() {
                        std::thread::sleep(Duration::from_millis(2));
                    }
                    std::thread::yield_now();
                }
            })
        };
        Adapter {
            served,
            halted_since_ns,
            halts,
            stop,
            thread: Some(thread),
        }
    }

    fn wheel(&self, i: usize) -> fieldctl_emulators::fieldbus::WheelState {
        self.served.lock().unwrap().device.wheel(i)
    }

    /// Unplug: the thread ends and the pty master (its only owner) closes.
    fn unplug(mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            t.join().unwrap();
        }
    }
}

impl Drop for Adapter {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

#[test]
fn can_bridge_reopens_a_lost_adapter_and_reports_the_wheels_offline_meanwhile() {
    fieldctl_ipc::mac::install_generated().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let instance = format!(
        "t-canre-{}-{}",
        std::process::id(),
        monotonic_ns() % 1_000_000_000
    );
    let link = dir.path().join("ttyCAN0");
    let first = Adapter::plug(&link);
    let cfg = can_config(dir.path(), &link);
    let mut ipc = Ipc::open(&instance, true, 1);
    let mut bridge: Child = Command::new(env!("CARGO_BIN_EXE_can-bridge"))
        .with_run_key(fieldctl_ipc::mac::install_generated().unwrap())
        .env(
            fieldctl_ipc::auth::PUBLIC_KEY_ENV,
            test_signer("").public_hex(),
        )
        .args(["--config", cfg.to_str().unwrap(), "--instance", &instance])
        .stdin(Stdio::null())
        .spawn()
        .expect("spawn can-bridge");
    let a = 10f32.to_radians();
    let online = |i: &Ipc| {
        i.last
            .is_some_and(|s| s.wheels.iter().all(|w| w.online == 1))
    };
    let offline = |i: &Ipc| {
        i.last
            .is_some_and(|s| s.wheels.iter().all(|w| w.online == 0))
    };
    until("first adapter: wheels steer", &mut ipc, Some(a), |i| {
        online(i) && (0..4).all(|w| (first.wheel(w).angle_rad - a).abs() < 2e-3)
    });

    first.unplug();
    until("adapter gone: wheels offline", &mut ipc, Some(a), offline);
    assert!(bridge.try_wait().unwrap().is_none(), "bridge exited");

    // A replacement adapter at the same path: new nodes, started and steered again.
    let second = Adapter::plug(&link);
    let b = -8f32.to_radians();
    until(
        "second adapter: wheels online and steering",
        &mut ipc,
        Some(b),
        |i| {
            online(i)
                && (0..4).all(|w| {
                    let wh = second.wheel(w);
                    wh.enabled() && (wh.angle_rad - b).abs() < 2e-3
                })
        },
    );

    assert_eq!(
        // SAFETY: kill(2) on our own child.
        unsafe { libc::kill(bridge.id() as libc::pid_t, libc::SIGTERM) },
        0
    );
    assert!(wait_exit(&mut bridge).success());
    assert!((0..4).all(|i| !second.wheel(i).enabled()));
}

#[test]
fn can_bridge_halts_the_wheels_when_the_safety_state_goes_stale() {
    fieldctl_ipc::mac::install_generated().unwrap();
    // The safety publisher stays alive but goes silent on Armed while the kernel keeps
    // sending fresh steering commands of the current epoch: after safety_stale_ms every
    // wheel must be halted at 0 m/s with its steering held, and stay so.
    const STALE_MS: u64 = 500;
    let dir = tempfile::tempdir().unwrap();
    let instance = format!(
        "t-canstale-{}-{}",
        std::process::id(),
        monotonic_ns() % 1_000_000_000
    );
    let link = dir.path().join("ttyCAN0");
    let adapter = Adapter::plug(&link);
    // Commands time out only well after the safety limit: a halt before that is the
    // stale safety state's, even if this test's thread is scheduled late.
    let cfg = can_config_with(
        dir.path(),
        &link,
        4 * STALE_MS,
        &format!("safety_stale_ms = {STALE_MS}"),
    );
    let mut ipc = Ipc::open(&instance, true, 1);
    let names = Names::for_instance(&instance).unwrap();
    let hb_sub: ports::Subscriber<Heartbeat> = ports::subscriber(
        &ipc._node,
        &names.heartbeat(Role::CanBridge, "steer0").unwrap(),
    )
    .unwrap();
    let mut last_health = 0u32;
    let mut health_now = |sub: &ports::Subscriber<Heartbeat>| {
        if let (Some(h), _) = ports::drain_latest(sub).unwrap() {
            last_health = h.health;
        }
        last_health
    };
    let stale_bits = health::STALE_INPUT | health::DEGRADED;
    let mut bridge = KillOnDrop(
        Command::new(env!("CARGO_BIN_EXE_can-bridge"))
            .with_run_key(fieldctl_ipc::mac::install_generated().unwrap())
            .env(
                fieldctl_ipc::auth::PUBLIC_KEY_ENV,
                test_signer("").public_hex(),
            )
            .args(["--config", cfg.to_str().unwrap(), "--instance", &instance])
            .stdin(Stdio::null())
            .spawn()
            .expect("spawn can-bridge"),
    );
    let a = 8f32.to_radians();
    let driving = |ad: &Adapter| {
        (0..4).all(|i| {
            let w = ad.wheel(i);
            w.enabled() && (w.angle_rad - a).abs() < 2e-3 && w.speed_mps > 0.3
        })
    };
    let halted = |ad: &Adapter| {
        (0..4).all(|i| {
            let w = ad.wheel(i);
            !w.enabled() && w.target_speed_mps == 0.0
        })
    };
    until("wheels steer and drive", &mut ipc, Some(a), |_| {
        driving(&adapter)
    });
    // Fresh samples for longer than the limit: still driving.
    // (The adapter's counters, not its lock: a test thread waiting for the lock
    // sends neither commands nor safety samples.)
    let halts_before = adapter.halts.load(Ordering::Relaxed);
    let t = Instant::now();
    while t.elapsed() < Duration::from_millis(2 * STALE_MS) {
        ipc.tick(Some(a));
        std::thread::sleep(Duration::from_millis(20));
    }
    assert_eq!(
        adapter.halts.load(Ordering::Relaxed),
        halts_before,
        "a wheel halted although safety is fresh"
    );
    assert_eq!(health_now(&hb_sub) & stale_bits, 0);

    assert_eq!(
        adapter.halted_since_ns.load(Ordering::Relaxed),
        0,
        "driving"
    );

    // The last safety sample goes out with this tick; then commands only.
    let last_sample_ns = monotonic_ns();
    ipc.tick(Some(a));
    ipc.publish_safety = false;
    let t = Instant::now();
    let halted_at_ns = loop {
        ipc.tick(Some(a));
        let at = adapter.halted_since_ns.load(Ordering::Relaxed);
        if at != 0 {
            break at;
        }
        assert!(
            t.elapsed() < Duration::from_millis(STALE_MS) + WAIT,
            "wheels still driven {:?} after the last safety sample",
            t.elapsed()
        );
        std::thread::sleep(Duration::from_millis(10));
    };
    let after = Duration::from_nanos(halted_at_ns - last_sample_ns);
    eprintln!("last safety sample -> all wheels halted: {after:?}");
    assert!(
        after >= Duration::from_millis(STALE_MS),
        "halted after {after:?}, before the {STALE_MS} ms limit"
    );
    // Stays halted, steering held, while commands (even to another angle) keep coming.
    let t = Instant::now();
    while t.elapsed() < Duration::from_millis(3 * STALE_MS) {
        ipc.tick(Some(-a));
        std::thread::sleep(Duration::from_millis(20));
    }
    assert_eq!(
        adapter.halted_since_ns.load(Ordering::Relaxed),
        halted_at_ns,
        "a wheel was driven without a safety sample"
    );
    assert!(halted(&adapter));
    assert!(
        (adapter.wheel(0).angle_rad - a).abs() < 2e-3,
        "steering held"
    );
    let hb_t = Instant::now();
    while health_now(&hb_sub) & stale_bits != stale_bits {
        assert!(
            hb_t.elapsed() < WAIT,
            "heartbeat never flagged the stale safety"
        );
        ipc.tick(Some(-a));
        std::thread::sleep(Duration::from_millis(20));
    }

    // Safety samples again (Armed, same epoch): commands of that epoch drive again.
    ipc.publish_safety = true;
    until(
        "wheels driven again after a fresh Armed",
        &mut ipc,
        Some(a),
        |_| driving(&adapter),
    );
    let hb_t = Instant::now();
    while health_now(&hb_sub) & stale_bits != 0 {
        assert!(hb_t.elapsed() < WAIT, "stale flags did not clear");
        ipc.tick(Some(a));
        std::thread::sleep(Duration::from_millis(20));
    }

    assert_eq!(
        // SAFETY: kill(2) on our own child.
        unsafe { libc::kill(bridge.0.id() as libc::pid_t, libc::SIGTERM) },
        0
    );
    assert!(wait_exit(&mut bridge.0).success());
    assert!((0..4).all(|i| !adapter.wheel(i).enabled()));
}

/// A hot-swap handover (SIGUSR1, what the supervisor sends on `fieldctl swap` of a
/// `handover = true` bridge): the old bridge exits without halting the wheels and
/// without a final status; the replacement publishes nothing until the wheels have
/// reported, so the consumer never reads a wheel offline and no wheel halts. A real
/// SIGTERM afterwards still halts every wheel.
#[test]
fn can_bridge_hands_over_to_a_replacement_without_a_halt_or_an_offline_status() {
    fieldctl_ipc::mac::install_generated().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let instance = format!(
        "t-canho-{}-{}",
        std::process::id(),
        monotonic_ns() % 1_000_000_000
    );
    let adapter = Adapter::plug(&dir.path().join("ttyCAN0"));
    let cfg = can_config(dir.path(), &dir.path().join("ttyCAN0"));
    let mut ipc = Ipc::open(&instance, true, 1);
    let spawn = || {
        KillOnDrop(
            Command::new(env!("CARGO_BIN_EXE_can-bridge"))
                .with_run_key(fieldctl_ipc::mac::install_generated().unwrap())
                .env(
                    fieldctl_ipc::auth::PUBLIC_KEY_ENV,
                    test_signer("").public_hex(),
                )
                .args(["--config", cfg.to_str().unwrap(), "--instance", &instance])
                .stdin(Stdio::null())
                .spawn()
                .expect("spawn can-bridge"),
        )
    };
    let target = 8f32.to_radians();
    let mut old = spawn();
    until("driving at 8 deg", &mut ipc, Some(target), |i| {
        i.last.is_some_and(|s| {
            s.wheels
                .iter()
                .all(|w| w.online == 1 && (w.angle_rad - target).abs() < 2e-3)
        }) && (0..4).all(|w| adapter.wheel(w).enabled())
    });
    // the first bridge's own start published no offline status either
    assert_eq!(
        ipc.offline_statuses, 0,
        "a status before the first feedback"
    );
    let halts_before = adapter.halts.load(Ordering::Relaxed);
    assert_eq!(
        // SAFETY: kill(2) on our own child.
        unsafe {
            libc::kill(
                old.0.id() as libc::pid_t,
                io_bridge::fieldbus::process::HANDOVER_SIGNAL,
            )
        },
        0
    );
    assert!(wait_exit(&mut old.0).success(), "handover is a clean exit");
    assert!(
        (0..4).all(|w| adapter.wheel(w).enabled()),
        "the old bridge halted a wheel on handover"
    );
    let mut new = spawn();
    until("the replacement drives", &mut ipc, Some(target), |i| {
        i.last.is_some_and(|s| {
            s.wheels
                .iter()
                .all(|w| w.online == 1 && w.acked_source_mono_ns > 0)
        })
    });
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_millis(300) {
        ipc.tick(Some(target));
        std::thread::sleep(Duration::from_millis(20));
    }
    assert_eq!(
        ipc.offline_statuses, 0,
        "a wheel was reported offline during the handover"
    );
    assert_eq!(
        adapter.halts.load(Ordering::Relaxed),
        halts_before,
        "a wheel halted during the handover"
    );
    assert!((0..4).all(|w| (adapter.wheel(w).angle_rad - target).abs() < 2e-3));
    // A real stop still halts.
    assert_eq!(
        // SAFETY: kill(2) on our own child.
        unsafe { libc::kill(new.0.id() as libc::pid_t, libc::SIGTERM) },
        0
    );
    assert!(wait_exit(&mut new.0).success());
    assert!((0..4).all(|w| !adapter.wheel(w).enabled()));
    adapter.unplug();
}

/// An adapter that does not answer `S` at start (silent for 2.5 s): the bridge does not
/// exit, heartbeats DEGRADED, reports the wheels offline (after its feedback timeout)
/// and retries with back-off; once the adapter answers, the wheels come online and
/// steer when armed.
#[test]
fn can_bridge_retries_an_adapter_silent_at_start() {
    fieldctl_ipc::mac::install_generated().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let instance = format!(
        "t-canst-{}-{}",
        std::process::id(),
        monotonic_ns() % 1_000_000_000
    );
    let adapter =
        Adapter::plug_silent_for(&dir.path().join("ttyCAN0"), Duration::from_millis(2500));
    let cfg = can_config(dir.path(), &dir.path().join("ttyCAN0"));
    let names = Names::for_instance(&instance).unwrap();
    let mut ipc = Ipc::open(&instance, false, 0);
    let hb_node =
        ports::open_node(&names, Role::Sim, "test-hb", SignalHandlingMode::Disabled).unwrap();
    let hb_sub: ports::Subscriber<Heartbeat> = ports::subscriber(
        &hb_node,
        &names.heartbeat(Role::CanBridge, "steer0").unwrap(),
    )
    .unwrap();
    let mut bridge = KillOnDrop(
        Command::new(env!("CARGO_BIN_EXE_can-bridge"))
            .with_run_key(fieldctl_ipc::mac::install_generated().unwrap())
            .env(
                fieldctl_ipc::auth::PUBLIC_KEY_ENV,
                test_signer("").public_hex(),
            )
            .args(["--config", cfg.to_str().unwrap(), "--instance", &instance])
            .stdin(Stdio::null())
            .spawn()
            .expect("spawn can-bridge"),
    );
    let t0 = Instant::now();
    let mut degraded_seen = false;
    let mut last_health = 0;
    while t0.elapsed() < Duration::from_millis(1200) {
        ipc.tick(None);
        while let Some(h) = hb_sub.receive().unwrap() {
            last_health = h.payload().health;
            degraded_seen |= last_health & health::DEGRADED != 0;
        }
        assert!(
            bridge.0.try_wait().unwrap().is_none(),
            "can-bridge exited with the adapter silent at start"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(degraded_seen, "heartbeat not DEGRADED without an adapter");
    // feedback_timeout_ms (200) passed: the status says offline, not nothing
    assert!(
        ipc.offline_statuses > 0,
        "no status reported the wheels offline: {:?}",
        ipc.last
    );
    until("the adapter answers: wheels online", &mut ipc, None, |i| {
        i.last
            .is_some_and(|s| s.wheels.iter().all(|w| w.online == 1))
    });
    let t1 = Instant::now();
    while t1.elapsed() < Duration::from_millis(300) {
        ipc.tick(None);
        while let Some(h) = hb_sub.receive().unwrap() {
            last_health = h.payload().health;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    assert_eq!(
        last_health & health::DEGRADED,
        0,
        "still DEGRADED: {last_health:#x}"
    );
    ipc.armed = true;
    ipc.epoch = 1;
    let target = 5f32.to_radians();
    until(
        "steers once the adapter came",
        &mut ipc,
        Some(target),
        |_| {
            (0..4).all(|w| {
                let s = adapter.wheel(w);
                s.enabled() && (s.angle_rad - target).abs() < 2e-3
            })
        },
    );
    assert_eq!(
        // SAFETY: kill(2) on our own child.
        unsafe { libc::kill(bridge.0.id() as libc::pid_t, libc::SIGTERM) },
        0
    );
    assert!(wait_exit(&mut bridge.0).success());
    adapter.unplug();
}
