//! The `fieldctl-kernel` binary as a real process, talking to this test process over
//! real iceoryx2 shared memory. The test plays the RTK bridge, the VFD bridge and the
//! supervisor. Timing asserts are generous (a loaded 2-core CI machine): staleness is
//! checked to stop "soon after the limit" with a margin of seconds, the figure itself
//! is printed, not asserted tightly.

use fieldctl_ipc::mac::CommandExt as _;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

use fieldctl_ipc::msg::{
    DriveCommand, DriveFeedback, DriveStatus, FixQuality, Heartbeat, KernelMode, KernelStatus,
    LatencySnapshot, MAX_DRIVES, RtkSample, SafetyMode, SafetyState, StopReason,
};
use fieldctl_ipc::ports::{self, Publisher, Subscriber};
use fieldctl_ipc::time::monotonic_ns;
use fieldctl_ipc::{Names, Role};
use iceoryx2::prelude::SignalHandlingMode;
use rt_core::geodesy::{Lla, NavFrame};

const A: (f64, f64) = (34.2960, 108.0640);
const B: (f64, f64) = (34.2990, 108.0640);

static COUNTER: AtomicU32 = AtomicU32::new(0);

fn unique(tag: &str) -> String {
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    format!("k{}-{tag}-{n}", std::process::id())
}

fn irrigator_config(instance: &str, rtk_ms: u32, extra: &str) -> String {
    format!(
        r#"
instance = "{instance}"
loop_rate_hz = 100
machine = "irrigator"
{extra}
[irrigator]
sub_towers = 1
track_width_m = 2.9
set_speed_mps = 0.025

# 1.5 m/min: the 10 s ramp-down is refused (docs/configuration.md), the quick stop fits
[irrigator.vfd]
ramp_base_hz = 50.0
accel_time_s = 10.0
decel_time_s = 10.0
safe_stop = "quick"
quick_stop_time_s = 1.0

[irrigator.path]
a = {{ lat_deg = {}, lon_deg = {} }}
b = {{ lat_deg = {}, lon_deg = {} }}

[[irrigator.drives]]
id = 0
bus = "bus0"
slave = 1
[[irrigator.drives]]
id = 1
bus = "bus0"
slave = 2
[[irrigator.drives]]
id = 2
bus = "bus0"
slave = 3

[staleness]
rtk_ms = {rtk_ms}
actuator_status_ms = 1000
safety_ms = 1000

[histograms]
snapshot_period_ms = 200
"#,
        A.0, A.1, B.0, B.1
    )
}

struct Kernel {
    child: Child,
    stderr: PathBuf,
}

impl Kernel {
    fn spawn(dir: &Path, config: &str, runtime_dir: &Path) -> Kernel {
        let cfg = dir.join(format!(
            "kernel-{}.toml",
            COUNTER.fetch_add(1, Ordering::Relaxed)
        ));
        std::fs::write(&cfg, config).unwrap();
        let stderr = cfg.with_extension("stderr");
        let child = Command::new(env!("CARGO_BIN_EXE_fieldctl-kernel"))
            .with_run_key(fieldctl_ipc::mac::install_generated().unwrap())
            .current_dir(dir)
            .arg("--config")
            .arg(&cfg)
            .env("FIELDCTL_RUNTIME_DIR", runtime_dir)
            .env(
                fieldctl_ipc::auth::PUBLIC_KEY_ENV,
                test_signer("any").public_hex(),
            )
            .env("RUST_LOG", "info")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&stderr).unwrap())
            .spawn()
            .unwrap();
        Kernel { child, stderr }
    }

    fn stderr(&self) -> String {
        std::fs::read_to_string(&self.stderr).unwrap_or_default()
    }

    fn signal(&self, sig: i32) {
        // SAFETY: kill(2) on our own child's pid.
        assert_eq!(unsafe { libc::kill(self.child.id() as i32, sig) }, 0);
    }

    /// Wait for exit with a generous timeout.
    fn wait(&mut self, timeout: Duration) -> std::process::ExitStatus {
        let t0 = Instant::now();
        loop {
            if let Some(st) = self.child.try_wait().unwrap() {
                return st;
            }
            if t0.elapsed() > timeout {
                let _ = self.child.kill();
                panic!(
                    "kernel did not exit in {timeout:?}; stderr:\n{}",
                    self.stderr()
                );
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Kernel {
    fn drop(&mut self) {
        if self.child.try_wait().ok().flatten().is_none() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// The test's side of the machine: publishes what bridges and the supervisor would.
/// The test's stand-in for the supervisor's key: the kernel is given its public key.
fn test_signer(instance: &str) -> fieldctl_ipc::auth::SafetySigner {
    fieldctl_ipc::auth::SafetySigner::from_seed(instance, [9; 32])
}

struct Field {
    signer: fieldctl_ipc::auth::SafetySigner,
    safety_seq: u64,
    nav: NavFrame,
    enu: rt_core::geodesy::EnuFrame,
    rtk: Vec<Publisher<RtkSample>>,
    safety: Publisher<SafetyState>,
    drive_status: Publisher<DriveStatus>,
    drive_cmd: Subscriber<DriveCommand>,
    status: Subscriber<KernelStatus>,
    heartbeat: Subscriber<Heartbeat>,
    latency: Subscriber<LatencySnapshot>,
    seq: u64,
    last_cmd: Option<DriveCommand>,
    last_status: Option<KernelStatus>,
    _node: ports::Node,
}

impl Field {
    fn new(instance: &str, towers: usize) -> Field {
        let names = Names::for_instance(instance).unwrap();
        let node =
            ports::open_node(&names, Role::Bench, "field", SignalHandlingMode::Disabled).unwrap();
        let (enu, nav) = NavFrame::from_lla(
            Lla::from_deg(A.0, A.1, 0.0).unwrap(),
            Lla::from_deg(B.0, B.1, 0.0).unwrap(),
        )
        .unwrap();
        Field {
            signer: test_signer(instance),
            safety_seq: 0,
            nav,
            enu,
            rtk: (0..towers)
                .map(|i| ports::publisher(&node, &names.rtk_tower(i)).unwrap())
                .collect(),
            safety: ports::publisher(&node, &names.safety()).unwrap(),
            drive_status: ports::publisher(&node, &names.drive_status("bus0").unwrap()).unwrap(),
            drive_cmd: ports::subscriber(&node, &names.drive_cmd("bus0").unwrap()).unwrap(),
            status: ports::subscriber(&node, &names.kernel_status()).unwrap(),
            heartbeat: ports::subscriber(&node, &names.heartbeat(Role::Kernel, "main").unwrap())
                .unwrap(),
            latency: ports::subscriber(&node, &names.latency(Role::Kernel, "main").unwrap())
                .unwrap(),
            seq: 0,
            last_cmd: None,
            last_status: None,
            _node: node,
        }
    }

    /// Tower `i` at nav (x, y), heading along AB, RTK fixed.
    fn send_tower(&mut self, i: usize, x: f64, y: f64) {
        self.seq += 1;
        let lla = self.enu.lla_from_enu(&self.nav.from_nav(x, y)).unwrap();
        let s = RtkSample {
            seq: self.seq,
            epoch_mono_ns: monotonic_ns(),
            epoch_source: fieldctl_ipc::EpochSource::SimField.code(),
            receive_mono_ns: monotonic_ns(),
            receiver_time_ms: self.seq * 100,
            lat_deg: lla.lat_deg(),
            lon_deg: lla.lon_deg(),
            heading_deg: 0.0,
            tower_id: i as u8,
            fix_quality: FixQuality::RtkFixed.code(),
            satellites: 20,
            heading_valid: 1,
            time_base: 4,
            ..Default::default()
        };
        ports::send(&self.rtk[i], s).unwrap();
    }

    fn send_safety(&mut self, mode: SafetyMode, epoch: u64) {
        self.safety_seq += 1;
        let mut s = SafetyState {
            seq: self.safety_seq,
            issued_mono_ns: monotonic_ns(),
            epoch,
            mode: mode.code(),
            reason: if mode == SafetyMode::Armed {
                StopReason::None.code()
            } else {
                StopReason::Operator.code()
            },
            latched: u8::from(mode != SafetyMode::Armed),
            issuer_role: Role::Supervisor.code(),
            ..Default::default()
        };
        self.signer.sign(&mut s);
        ports::send(&self.safety, s).unwrap();
    }

    /// Echo the last command like a VFD bridge: every drive online, acknowledged now.
    fn send_drive_status(&mut self) {
        let now = monotonic_ns();
        let mut st = DriveStatus {
            seq: self.seq,
            publish_mono_ns: now,
            count: 3,
            ..Default::default()
        };
        for id in 0..3usize {
            let (src, seq, hz) = self.last_cmd.map_or((0, 0, 0.0), |c| {
                (c.drives[id].source_mono_ns, c.seq, c.drives[id].freq_hz)
            });
            st.drives[id] = DriveFeedback {
                ack_mono_ns: now,
                acked_source_mono_ns: src,
                acked_cmd_seq: seq,
                read_mono_ns: now,
                actual_freq_hz: hz,
                drive_id: id as u8,
                slave_addr: id as u8 + 1,
                online: 1,
                ..Default::default()
            };
        }
        ports::send(&self.drive_status, st).unwrap();
    }

    fn drain(&mut self) {
        if let (Some(c), _) = ports::drain_latest(&self.drive_cmd).unwrap() {
            self.last_cmd = Some(c);
        }
        if let (Some(s), _) = ports::drain_latest(&self.status).unwrap() {
            self.last_status = Some(s);
        }
    }

    fn all_stopped(c: &DriveCommand) -> bool {
        c.count == 3 && c.active().iter().all(|d| d.run == 0 && d.freq_hz == 0.0)
    }

    fn mode(&self) -> Option<KernelMode> {
        self.last_status
            .and_then(|s| KernelMode::try_from(s.mode).ok())
    }
}

/// Run `tick` every 20 ms until `done` holds or `timeout` passes.
fn until(
    f: &mut Field,
    timeout: Duration,
    what: &str,
    k: &Kernel,
    mut tick: impl FnMut(&mut Field),
    done: impl Fn(&Field) -> bool,
) -> Duration {
    let t0 = Instant::now();
    loop {
        tick(f);
        std::thread::sleep(Duration::from_millis(20));
        f.drain();
        if done(f) {
            return t0.elapsed();
        }
        if t0.elapsed() > timeout {
            panic!(
                "timed out waiting for {what}; last status {:?}; last command {:?}\nkernel stderr:\n{}",
                f.last_status,
                f.last_cmd.map(|c| c.drives[0]),
                k.stderr()
            );
        }
    }
}

#[test]
fn commands_follow_samples_stale_and_safe_stop_then_clean_sigterm() {
    fieldctl_ipc::mac::install_generated().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let inst = unique("run");
    let rtk_ms = 300;
    // CPU 1000 does not exist: under the default `warn` policy the kernel runs on and
    // says so in its heartbeat.
    let cfg = irrigator_config(&inst, rtk_ms, "[rt]\ncpu = 1000\n");
    let mut k = Kernel::spawn(dir.path(), &cfg, dir.path());
    let mut f = Field::new(&inst, 2);
    let long = Duration::from_secs(20);

    // Not armed: the kernel publishes stop commands.
    until(
        &mut f,
        long,
        "stop commands before arming",
        &k,
        |_| {},
        |f| {
            f.last_cmd.is_some_and(|c| Field::all_stopped(&c))
                && matches!(f.mode(), Some(KernelMode::Starting))
        },
    );

    // Armed, fresh samples, sub-tower 0.08 m behind (a 0.2 m lag would be a stop: the main tower alone coasts ~0.11 m on the 10 s ramp at 1.5 m/min): drives run.
    let mut x = 0.0;
    let feed = |f: &mut Field, x: &mut f64| {
        *x += 0.001;
        f.send_tower(0, *x, 0.2);
        f.send_tower(1, *x - 0.08, 50.0);
        f.send_drive_status();
    };
    until(
        &mut f,
        long,
        "running commands",
        &k,
        |f| {
            f.send_safety(SafetyMode::Armed, 1);
            feed(f, &mut x);
        },
        |f| {
            f.last_cmd
                .is_some_and(|c| c.active()[0].run == 1 && c.active()[0].freq_hz > 0.0)
                && matches!(f.mode(), Some(KernelMode::Running))
        },
    );
    let c = f.last_cmd.unwrap();
    assert_eq!(c.safety_epoch, 1);
    assert!(
        c.active()[0].source_mono_ns > 0,
        "commands carry the sample stamp"
    );
    assert_eq!(c.active()[2].slave_addr, 3);
    // the sub-tower is behind, so it is commanded at least as fast as the main tower mean
    let st = f.last_status.unwrap();
    assert_eq!(st.n_towers, 2);
    assert!(
        (st.towers[1].sync_error_m + 0.08).abs() < 0.05,
        "{:?}",
        st.towers[1]
    );
    assert!(
        (st.towers[0].lateral_error_m - 0.2).abs() < 0.05,
        "{:?}",
        st.towers[0]
    );
    // KernelStatus.v4: the sub-tower's sync predicted at standstill (both towers move
    // alike, so it stays near the measured -0.08 m); none for the main tower
    let e_stop = st.towers[1]
        .stop_sync_m()
        .expect("a prediction while running");
    assert!((e_stop + 0.08).abs() < 0.13, "{:?}", st.towers[1]);
    assert_eq!(st.towers[0].stop_sync_m(), None);

    // Sub-tower 1 goes silent: stop with the reason, soon after the staleness limit.
    let t_last = Instant::now();
    f.send_tower(1, x - 0.08, 50.0);
    let took = until(
        &mut f,
        long,
        "stale stop",
        &k,
        |f| {
            f.send_safety(SafetyMode::Armed, 1);
            x += 0.001;
            f.send_tower(0, x, 0.2);
            f.send_drive_status();
        },
        |f| {
            f.last_cmd.is_some_and(|c| Field::all_stopped(&c))
                && matches!(f.mode(), Some(KernelMode::Holding))
        },
    );
    let st = f.last_status.unwrap();
    assert_eq!(st.stop_reason, StopReason::StaleSample.code());
    assert_eq!(st.stop_detail, 1, "names the stale tower");
    assert_eq!(st.towers[1].fresh, 0);
    let since = t_last.elapsed();
    eprintln!("stale stop {since:?} after the last sample (limit {rtk_ms} ms; test poll {took:?})");
    assert!(
        since >= Duration::from_millis(rtk_ms as u64 - 50),
        "stopped before the limit"
    );
    assert!(since < Duration::from_millis(rtk_ms as u64) + Duration::from_secs(5));

    // The stop is latched: fresh samples again do not restart without a new epoch.
    for _ in 0..20 {
        f.send_safety(SafetyMode::Armed, 1);
        feed(&mut f, &mut x);
        std::thread::sleep(Duration::from_millis(20));
        f.drain();
    }
    assert!(
        Field::all_stopped(&f.last_cmd.unwrap()),
        "latched until re-armed"
    );
    // Re-arm (new epoch): runs again.
    until(
        &mut f,
        long,
        "running after re-arm",
        &k,
        |f| {
            f.send_safety(SafetyMode::Armed, 2);
            feed(f, &mut x);
        },
        |f| {
            matches!(f.mode(), Some(KernelMode::Running))
                && f.last_cmd.is_some_and(|c| c.active()[0].run == 1)
        },
    );

    // A sub-tower left 0.5 m behind (beyond the default max_sync_m = 0.30 m): a
    // SyncLimit stop naming the tower.
    until(
        &mut f,
        long,
        "sync-limit stop",
        &k,
        |f| {
            f.send_safety(SafetyMode::Armed, 2);
            x += 0.001;
            f.send_tower(0, x, 0.2);
            f.send_tower(1, x - 0.5, 50.0);
            f.send_drive_status();
        },
        |f| {
            f.last_cmd.is_some_and(|c| Field::all_stopped(&c))
                && matches!(f.mode(), Some(KernelMode::Holding))
        },
    );
    let st = f.last_status.unwrap();
    assert_eq!(st.stop_reason, StopReason::SyncLimit.code());
    assert_eq!(st.stop_detail, 1);

    // Safe stop from the supervisor: 0 Hz on every drive.
    until(
        &mut f,
        long,
        "safe stop",
        &k,
        |f| {
            f.send_safety(SafetyMode::SafeStopped, 3);
            feed(f, &mut x);
        },
        |f| {
            f.last_cmd
                .is_some_and(|c| Field::all_stopped(&c) && c.safety_epoch == 3)
                && matches!(f.mode(), Some(KernelMode::SafeStopped))
        },
    );
    assert_eq!(
        f.last_status.unwrap().stop_reason,
        StopReason::Operator.code()
    );

    // Heartbeats and latency snapshots arrive.
    let (hb, _) = ports::drain_latest(&f.heartbeat).unwrap();
    let hb = hb.expect("heartbeat");
    assert_eq!(hb.role, Role::Kernel.code());
    assert_eq!(hb.pid, k.child.id());
    assert_ne!(
        hb.health & fieldctl_ipc::msg::health::RT_DEGRADED,
        0,
        "{:#x}",
        hb.health
    );
    let t0 = Instant::now();
    let snap = loop {
        if let (Some(s), _) = ports::drain_latest(&f.latency).unwrap() {
            break s;
        }
        assert!(t0.elapsed() < long, "no latency snapshot");
        std::thread::sleep(Duration::from_millis(50));
    };
    // loop timing, end to end and the four measured stages of the budget
    assert_eq!(snap.count, 8);
    assert!(snap.total_cycles > 0);
    // whole-run summaries: the window starts at the kernel's first interval, and the
    // stages of samples this test sent were recorded
    assert!(snap.interval_start_mono_ns > 0 && snap.interval_start_mono_ns < snap.mono_ns);
    let link = snap
        .get(fieldctl_ipc::HistogramKind::StageLink)
        .expect("link stage");
    assert!(link.count > 0, "{link:?}");

    // SIGTERM: clean exit, final stop command, histograms written.
    k.signal(libc::SIGTERM);
    let status = k.wait(long);
    assert!(status.success(), "exit {status:?}; stderr:\n{}", k.stderr());
    f.drain();
    let last = f.last_cmd.unwrap();
    assert!(Field::all_stopped(&last));
    assert_eq!(f.mode(), Some(KernelMode::Stopping));
    let hgrm = std::fs::read_to_string(dir.path().join("kernel.hgrm")).unwrap();
    for kind in [
        "WakeLateness",
        "StepCompute",
        "SampleAge",
        "SensorToActuator",
    ] {
        assert!(hgrm.contains(kind), "{kind} missing in .hgrm:\n{hgrm}");
    }
    assert!(hgrm.contains("loop_allocations"));
    let hlog = std::fs::read_to_string(dir.path().join("kernel.hlog")).unwrap();
    assert!(hlog.contains("Tag=wake_lateness"), "{hlog}");
    assert!(hlog.contains("Tag=sensor_to_actuator"), "{hlog}");
    let err = k.stderr();
    assert!(err.contains("kernel stopped"), "{err}");

    // Once this process closes its ports too, nothing of the instance is left.
    drop(f);
    let prefix = format!("fieldctl/{inst}/");
    let t0 = Instant::now();
    loop {
        let left = ports::services_with_prefix(&prefix);
        if left.is_empty() {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(5),
            "left behind: {left:?}"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let _ = MAX_DRIVES;
}

#[test]
fn second_kernel_for_the_same_instance_is_refused() {
    fieldctl_ipc::mac::install_generated().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let inst = unique("dup");
    let cfg = irrigator_config(&inst, 440, "");
    let mut first = Kernel::spawn(dir.path(), &cfg, dir.path());
    // Wait until the first one runs (its status arrives).
    let names = Names::for_instance(&inst).unwrap();
    let node =
        ports::open_node(&names, Role::Bench, "probe", SignalHandlingMode::Disabled).unwrap();
    let sub = ports::subscriber(&node, &names.kernel_status()).unwrap();
    let t0 = Instant::now();
    while ports::drain_latest(&sub).unwrap().0.is_none() {
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "first kernel silent:\n{}",
            first.stderr()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let mut second = Kernel::spawn(dir.path(), &cfg, dir.path());
    let st = second.wait(Duration::from_secs(20));
    assert!(!st.success());
    let err = second.stderr();
    assert!(
        err.contains("already running") && err.contains(&first.child.id().to_string()),
        "{err}"
    );
    first.signal(libc::SIGINT);
    assert!(first.wait(Duration::from_secs(20)).success());
}

#[test]
fn bad_config_is_refused_naming_field_and_range() {
    fieldctl_ipc::mac::install_generated().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let inst = unique("bad");
    let cases = [
        (
            irrigator_config(&inst, 440, "").replace("loop_rate_hz = 100", "loop_rate_hz = 5000"),
            ["loop_rate_hz", "[0.1, 2000]"],
        ),
        (
            irrigator_config(&inst, 440, "").replace("slave = 3", "slave = 0"),
            ["irrigator.drives[2].slave", "1..=247"],
        ),
        (
            irrigator_config(&inst, 440, "[rt]\nsched_fifo_priority = 120\n"),
            ["rt.sched_fifo_priority", "0..=99"],
        ),
        (
            irrigator_config(&inst, 440, "[rt]\ncpu = 1000\ncpu_policy = \"strict\"\n"),
            ["rt.cpu = 1000 refused", "policy strict"],
        ),
        (
            irrigator_config(&inst, 440, "").replace("rtk_ms = 440", "rtk_ms = 440\nrtk_sec = 1"),
            ["rtk_sec", "unknown field"],
        ),
    ];
    for (cfg, needles) in cases {
        let mut k = Kernel::spawn(dir.path(), &cfg, dir.path());
        let st = k.wait(Duration::from_secs(20));
        assert!(!st.success());
        let err = k.stderr();
        for n in needles {
            assert!(err.contains(n), "{n:?} not in:\n{err}");
        }
    }
}

#[test]
fn sprayer_steers_sprays_and_safe_stops() {
    fieldctl_ipc::mac::install_generated().unwrap();
    use fieldctl_ipc::msg::{PumpCommand, SteeringCommand, SteeringStatus, WheelFeedback};
    let dir = tempfile::tempdir().unwrap();
    let inst = unique("spr");
    let cfg = format!(
        r#"
instance = "{inst}"
loop_rate_hz = 100
machine = "sprayer"

[sprayer]
controller = "pid"
row = {{ a = {{ lat_deg = {}, lon_deg = {} }}, b = {{ lat_deg = {}, lon_deg = {} }} }}
row_spacing_m = 3.0
rows = 2
side = "right"
steer_bus = "can0"
"#,
        A.0, A.1, B.0, B.1
    );
    let mut k = Kernel::spawn(dir.path(), &cfg, dir.path());
    let names = Names::for_instance(&inst).unwrap();
    let node =
        ports::open_node(&names, Role::Bench, "field", SignalHandlingMode::Disabled).unwrap();
    let rtk = ports::publisher(&node, &names.rtk_tower(0)).unwrap();
    let safety = ports::publisher(&node, &names.safety()).unwrap();
    let signer = test_signer(&inst);
    let steer_status = ports::publisher(&node, &names.steer_status("can0").unwrap()).unwrap();
    let steer_cmd = ports::subscriber(&node, &names.steer_cmd("can0").unwrap()).unwrap();
    let pump_cmd = ports::subscriber(&node, &names.pump_cmd()).unwrap();
    let status = ports::subscriber(&node, &names.kernel_status()).unwrap();
    let (enu, nav) = NavFrame::from_lla(
        Lla::from_deg(A.0, A.1, 0.0).unwrap(),
        Lla::from_deg(B.0, B.1, 0.0).unwrap(),
    )
    .unwrap();
    let mut seq = 0u64;
    let mut last_steer: Option<SteeringCommand> = None;
    let mut last_pump: Option<PumpCommand> = None;
    let mut last_status: Option<KernelStatus> = None;
    let mut tick = |mode: SafetyMode, epoch: u64, along: f64| {
        seq += 1;
        let now = monotonic_ns();
        let lla = enu.lla_from_enu(&nav.from_nav(along, 0.05)).unwrap();
        ports::send(
            &rtk,
            RtkSample {
                seq,
                epoch_mono_ns: now,
                epoch_source: fieldctl_ipc::EpochSource::SimField.code(),
                receive_mono_ns: now,
                receiver_time_ms: seq * 100,
                lat_deg: lla.lat_deg(),
                lon_deg: lla.lon_deg(),
                heading_deg: 0.0,
                fix_quality: FixQuality::RtkFixed.code(),
                heading_valid: 1,
                ..Default::default()
            },
        )
        .unwrap();
        let mut st = SafetyState {
            seq,
            issued_mono_ns: now,
            epoch,
            mode: mode.code(),
            ..Default::default()
        };
        signer.sign(&mut st);
        ports::send(&safety, st).unwrap();
        // steering feedback: the wheels are where they were commanded
        let mut st = SteeringStatus {
            seq,
            publish_mono_ns: now,
            ..Default::default()
        };
        for (i, w) in st.wheels.iter_mut().enumerate() {
            *w = WheelFeedback {
                ack_mono_ns: now,
                acked_source_mono_ns: last_steer.map_or(0, |c| c.source_mono_ns),
                angle_rad: last_steer.map_or(0.0, |c| c.wheels[i].angle_rad),
                online: 1,
                ..Default::default()
            };
        }
        ports::send(&steer_status, st).unwrap();
        std::thread::sleep(Duration::from_millis(20));
        if let (Some(c), _) = ports::drain_latest(&steer_cmd).unwrap() {
            last_steer = Some(c);
        }
        if let (Some(c), _) = ports::drain_latest(&pump_cmd).unwrap() {
            last_pump = Some(c);
        }
        if let (Some(c), _) = ports::drain_latest(&status).unwrap() {
            last_status = Some(c);
        }
        (last_steer, last_pump, last_status)
    };
    let t0 = Instant::now();
    let mut along = 1.0;
    loop {
        along += 0.01;
        let (s, p, st) = tick(SafetyMode::Armed, 1, along);
        let driving = s.is_some_and(|c| c.wheels.iter().all(|w| w.hold == 0 && w.speed_mps > 0.1));
        let spraying = p.is_some_and(|p| p.on == 1);
        if driving && spraying && st.is_some_and(|s| s.mode == KernelMode::Running.code()) {
            let st = st.unwrap();
            assert_eq!(st.machine, 1);
            assert_eq!(st.job_state, 2, "spray row: S2");
            assert!(
                (st.towers[0].lateral_error_m.abs() - 0.05).abs() < 0.02,
                "{:?}",
                st.towers[0]
            );
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "sprayer never drove: {s:?} {p:?} {st:?}\n{}",
            k.stderr()
        );
    }
    let t0 = Instant::now();
    loop {
        along += 0.01;
        let (s, p, st) = tick(SafetyMode::SafeStopped, 2, along);
        let held = s.is_some_and(|c| {
            c.safety_epoch == 2 && c.wheels.iter().all(|w| w.hold == 1 && w.speed_mps == 0.0)
        });
        if held
            && p.is_some_and(|p| p.on == 0)
            && st.is_some_and(|s| s.mode == KernelMode::SafeStopped.code())
        {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "no safe stop: {s:?} {p:?}"
        );
    }
    k.signal(libc::SIGTERM);
    assert!(k.wait(Duration::from_secs(20)).success(), "{}", k.stderr());
}

#[test]
fn irrigator_run_end_stops_every_drive_as_job_done_until_rearmed() {
    fieldctl_ipc::mac::install_generated().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let inst = unique("end");
    let cfg = irrigator_config(&inst, 300, "")
        .replace(
            "set_speed_mps = 0.025\n",
            "set_speed_mps = 0.025\nend_x_m = 5.0\n",
        )
        // the main tower's left drive may run at most 7 Hz: the law plans with it
        .replace("slave = 1\n", "slave = 1\nmax_hz = 7.0\n");
    assert!(cfg.contains("end_x_m") && cfg.contains("max_hz"));
    let k = Kernel::spawn(dir.path(), &cfg, dir.path());
    let mut f = Field::new(&inst, 2);
    let long = Duration::from_secs(20);
    let at = |f: &mut Field, x: f64, epoch: u64| {
        f.send_safety(SafetyMode::Armed, epoch);
        f.send_tower(0, x, 0.0);
        f.send_tower(1, x, 50.0);
        f.send_drive_status();
    };
    let running = |f: &Field| {
        f.last_cmd.is_some_and(|c| c.active()[0].run == 1)
            && matches!(f.mode(), Some(KernelMode::Running))
    };
    until(
        &mut f,
        long,
        "running short of the end",
        &k,
        |f| at(f, 4.9, 1),
        running,
    );
    let c = f.last_cmd.unwrap();
    // The whole machine is slowed to what drive 0 can follow with headroom (not
    // drive 0 clamped while the others run on at the set speed).
    assert!(
        c.active()[..3]
            .iter()
            .all(|d| d.freq_hz > 0.0 && d.freq_hz <= 7.0),
        "not planned within drive 0's max_hz: {:?}",
        &c.active()[..3]
    );

    // Past the end: every drive stopped, the job named as done (not a fault).
    until(
        &mut f,
        long,
        "done at the end",
        &k,
        |f| at(f, 5.05, 1),
        |f| {
            f.last_cmd.is_some_and(|c| Field::all_stopped(&c))
                && matches!(f.mode(), Some(KernelMode::Done))
        },
    );
    assert_eq!(
        f.last_status.unwrap().stop_reason,
        StopReason::JobDone.code()
    );

    // Latched: back short of the end (e.g. a position jump) in the same epoch stays stopped.
    for _ in 0..20 {
        at(&mut f, 4.0, 1);
        std::thread::sleep(Duration::from_millis(20));
        f.drain();
        assert!(
            Field::all_stopped(&f.last_cmd.unwrap()),
            "restarted after the end"
        );
    }
    // An operator re-arm (new epoch) short of the end drives again.
    until(
        &mut f,
        long,
        "running after re-arm",
        &k,
        |f| at(f, 4.0, 2),
        running,
    );
}

/// The loop's steady-state allocations are iceoryx2's loans only (one small object per
/// sent sample: drive command, pump command, status, and the heartbeat when due), all
/// served from the arena: the loop's own code allocates nothing.
#[test]
fn steady_state_loop_allocates_only_the_ipc_loans() {
    fieldctl_ipc::mac::install_generated().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let inst = unique("alloc");
    // 500 Hz, heartbeat every 50 ms: past the 200-cycle warm-up in 0.4 s
    let cfg = irrigator_config(
        &inst,
        300,
        "loop_rate_hz = 500\nheartbeat_period_ms = 50.0\n",
    )
    .replacen("loop_rate_hz = 100\n", "", 1);
    let mut k = Kernel::spawn(dir.path(), &cfg, dir.path());
    let mut f = Field::new(&inst, 2);
    let long = Duration::from_secs(20);
    let mut x = 0.0;
    let mut feed = |f: &mut Field| {
        f.send_safety(SafetyMode::Armed, 1);
        x += 0.001;
        f.send_tower(0, x, 0.2);
        f.send_tower(1, x - 0.08, 50.0);
        f.send_drive_status();
    };
    until(&mut f, long, "running", &k, &mut feed, |f| {
        matches!(f.mode(), Some(KernelMode::Running))
    });
    let t0 = Instant::now();
    until(&mut f, long, "1.5 s of running", &k, &mut feed, |f| {
        t0.elapsed() > Duration::from_millis(1500) && matches!(f.mode(), Some(KernelMode::Running))
    });
    k.signal(libc::SIGTERM);
    assert!(k.wait(long).success(), "stderr:\n{}", k.stderr());
    let err = k.stderr();
    let line = err
        .lines()
        .find(|l| l.contains("kernel stopped"))
        .unwrap_or_else(|| panic!("no exit report:\n{err}"));
    let field = |key: &str| -> u64 {
        let at = line
            .find(&format!(" {key}="))
            .unwrap_or_else(|| panic!("{key} in {line}"));
        line[at + key.len() + 2..]
            .split(' ')
            .next()
            .unwrap()
            .parse()
            .unwrap()
    };
    eprintln!("{line}");
    let (allocs, cycles) = (field("loop_allocs"), field("counted_cycles"));
    assert!(cycles > 100, "{line}");
    // 4 sends per cycle (drive, pump, status, the cycle trace) plus a heartbeat every
    // 25th cycle (4.04; the margin is for missed periods under load, one allocation
    // per cycle of our own would be 5)
    assert!(allocs as f64 <= 4.2 * cycles as f64, "{line}");
    assert_eq!(field("arena_fallbacks"), 0, "{line}");
    assert_eq!(field("deferred_frees"), 0, "{line}");
}
