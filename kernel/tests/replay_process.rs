//! The live kernel's cycle trace is complete: the `fieldctl-kernel` binary runs as a
//! real process over real iceoryx2, this test plays the RTK bridge (two towers that
//! move with the commanded frequencies), the VFD bridge and the supervisor (signed
//! safety states), records every sample it sends and every command and trace the
//! kernel publishes into an MCAP segment as the recorder would, and replays it:
//! every recorded command must be reproduced bit for bit.

use fieldctl_ipc::mac::CommandExt as _;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use fieldctl_ipc::msg::{
    CycleTrace, DriveCommand, DriveFeedback, DriveStatus, FixQuality, PumpCommand, RtkSample,
    SafetyMode, SafetyState, StopReason,
};
use fieldctl_ipc::ports::{self, Publisher, Subscriber};
use fieldctl_ipc::time::monotonic_ns;
use fieldctl_ipc::{Names, Role};
use fieldctl_kernel::replay::{ReplayOptions, replay, text_report};
use fieldctl_recorder::raw::RawWriter;
use iceoryx2::prelude::SignalHandlingMode;
use rt_core::geodesy::{Lla, NavFrame};

const A: (f64, f64) = (34.2960, 108.0640);
const B: (f64, f64) = (34.2990, 108.0640);

fn config(instance: &str) -> String {
    format!(
        r#"
instance = "{instance}"
loop_rate_hz = 50
heartbeat_period_ms = 100.0
machine = "irrigator"
[irrigator]
sub_towers = 1
track_width_m = 2.9
set_speed_mps = 0.025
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
rtk_ms = 500
actuator_status_ms = 1000
safety_ms = 1000
"#,
        A.0, A.1, B.0, B.1
    )
}

struct Field {
    signer: fieldctl_ipc::auth::SafetySigner,
    nav: NavFrame,
    enu: rt_core::geodesy::EnuFrame,
    /// Towers along A->B, m.
    x: [f64; 2],
    seq: u64,
    safety_seq: u64,
    status_seq: u64,
    rtk: Vec<Publisher<RtkSample>>,
    safety: Publisher<SafetyState>,
    drive_status: Publisher<DriveStatus>,
    drive_cmd: Subscriber<DriveCommand>,
    pump_cmd: Subscriber<PumpCommand>,
    trace: Subscriber<CycleTrace>,
    _node: ports::Node,
}

impl Field {
    /// Both towers' fixes, moved on by the last command (1 mm/s per Hz over 100 ms).
    fn send_rtk(&mut self, w: &mut RawWriter, last: Option<DriveCommand>) {
        self.seq += 1;
        if let Some(c) = last {
            let hz = |id: usize| c.drives[id].freq_hz as f64 * f64::from(c.drives[id].run);
            self.x[0] += 0.1 * 1e-3 * (hz(0) + hz(1)) / 2.0;
            self.x[1] += 0.1 * 1e-3 * hz(2);
        }
        for (i, p) in self.rtk.iter().enumerate() {
            let lla = self
                .enu
                .lla_from_enu(&self.nav.from_nav(self.x[i], 0.1))
                .unwrap();
            let now = monotonic_ns();
            let s = RtkSample {
                seq: self.seq,
                epoch_mono_ns: now - 30_000_000,
                receive_mono_ns: now - 1_000_000,
                publish_mono_ns: now,
                receiver_time_ms: self.seq * 100,
                lat_deg: lla.lat_deg(),
                lon_deg: lla.lon_deg(),
                tower_id: i as u8,
                fix_quality: FixQuality::RtkFixed.code(),
                satellites: 20,
                heading_valid: 1,
                time_base: 4,
                epoch_source: fieldctl_ipc::EpochSource::SimField.code(),
                ..Default::default()
            };
            ports::send(p, s).unwrap();
            w.put(&format!("rtk/tower{i}"), monotonic_ns(), s.seq, &s)
                .unwrap();
        }
    }

    /// The supervisor's signed state.
    fn send_safety(&mut self, w: &mut RawWriter, armed: bool) {
        self.safety_seq += 1;
        let mut st = SafetyState {
            seq: self.safety_seq,
            issued_mono_ns: monotonic_ns(),
            epoch: 1,
            mode: if armed {
                SafetyMode::Armed
            } else {
                SafetyMode::SafeStopped
            }
            .code(),
            reason: if armed {
                StopReason::None
            } else {
                StopReason::Operator
            }
            .code(),
            latched: u8::from(!armed),
            issuer_role: Role::Supervisor.code(),
            ..Default::default()
        };
        self.signer.sign(&mut st);
        ports::send(&self.safety, st).unwrap();
        w.put("safety", monotonic_ns(), st.seq, &st).unwrap();
    }

    /// The VFD bridge's status: every drive online.
    fn send_drive_status(&mut self, w: &mut RawWriter) {
        self.status_seq += 1;
        let now = monotonic_ns();
        let mut st = DriveStatus {
            seq: self.status_seq,
            publish_mono_ns: now,
            count: 3,
            ..Default::default()
        };
        for id in 0..3usize {
            st.drives[id] = DriveFeedback {
                ack_mono_ns: now,
                read_mono_ns: now,
                drive_id: id as u8,
                slave_addr: id as u8 + 1,
                online: 1,
                ..Default::default()
            };
        }
        ports::send(&self.drive_status, st).unwrap();
        w.put("drive/bus0/status", monotonic_ns(), st.seq, &st)
            .unwrap();
    }
}

/// Take every waiting message of `sub` into the recording; the newest is returned.
fn record_all<T: fieldctl_ipc::wire::Wire + std::fmt::Debug>(
    sub: &Subscriber<T>,
    w: &mut RawWriter,
    rel: &str,
    seq: impl Fn(&T) -> u64,
) -> Option<T> {
    let mut last = None;
    while let Some(s) = sub.receive().unwrap() {
        let m = *s.payload();
        w.put(rel, monotonic_ns(), seq(&m), &m).unwrap();
        last = Some(m);
    }
    last
}

#[test]
fn a_live_kernel_run_replays_bit_for_bit() {
    fieldctl_ipc::mac::install_generated().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let inst = format!("rp{}", std::process::id());
    let names = Names::for_instance(&inst).unwrap();
    let node =
        ports::open_node(&names, Role::Bench, "field", SignalHandlingMode::Disabled).unwrap();
    let signer = fieldctl_ipc::auth::SafetySigner::from_seed(&inst, [7; 32]);
    let (enu, nav) = NavFrame::from_lla(
        Lla::from_deg(A.0, A.1, 0.0).unwrap(),
        Lla::from_deg(B.0, B.1, 0.0).unwrap(),
    )
    .unwrap();
    let mut f = Field {
        signer,
        nav,
        enu,
        x: [0.3, 0.22],
        seq: 0,
        safety_seq: 0,
        status_seq: 0,
        rtk: (0..2)
            .map(|i| ports::publisher(&node, &names.rtk_tower(i)).unwrap())
            .collect(),
        safety: ports::publisher(&node, &names.safety()).unwrap(),
        drive_status: ports::publisher(&node, &names.drive_status("bus0").unwrap()).unwrap(),
        drive_cmd: ports::subscriber(&node, &names.drive_cmd("bus0").unwrap()).unwrap(),
        pump_cmd: ports::subscriber(&node, &names.pump_cmd()).unwrap(),
        trace: ports::subscriber(&node, &names.kernel_trace()).unwrap(),
        _node: node,
    };
    let cfg_text = config(&inst);
    let cfg = dir.path().join("kernel.toml");
    std::fs::write(&cfg, &cfg_text).unwrap();
    let seg = dir
        .path()
        .join(format!("rec-{inst}-20261218T100000Z-0000.mcap"));
    let mut w = RawWriter::create(&seg, &inst).unwrap();
    w.metadata(&[("kernel.time_scale", "1".into())]).unwrap();
    w.attach("kernel.toml", cfg_text.as_bytes()).unwrap();

    let mut child = Command::new(env!("CARGO_BIN_EXE_fieldctl-kernel"))
        .with_run_key(fieldctl_ipc::mac::install_generated().unwrap())
        .current_dir(dir.path())
        .arg("--config")
        .arg(&cfg)
        .env("FIELDCTL_RUNTIME_DIR", dir.path())
        .env(fieldctl_ipc::auth::PUBLIC_KEY_ENV, f.signer.public_hex())
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(dir.path().join("kernel.stderr")).unwrap())
        .spawn()
        .unwrap();
    let (mut next_rtk, mut next_status) = (Instant::now(), Instant::now());
    let mut last_cmd: Option<DriveCommand> = None;
    let t0 = Instant::now();
    let mut drove = 0;
    let mut stop_sent = false;
    loop {
        let el = t0.elapsed();
        if Instant::now() >= next_rtk {
            next_rtk += Duration::from_millis(100);
            f.send_rtk(&mut w, last_cmd);
            // the supervisor: armed from 0.5 s, an operator stop at 3.5 s
            let armed = el > Duration::from_millis(500) && el < Duration::from_millis(3500);
            f.send_safety(&mut w, armed);
        }
        if Instant::now() >= next_status {
            next_status += Duration::from_millis(50);
            f.send_drive_status(&mut w);
        }
        if let Some(c) = record_all(&f.drive_cmd, &mut w, "drive/bus0/cmd", |m| m.seq) {
            drove += usize::from(c.active().iter().any(|d| d.run == 1 && d.freq_hz > 0.0));
            last_cmd = Some(c);
        }
        record_all(&f.pump_cmd, &mut w, "pump/cmd", |m| m.seq);
        record_all(&f.trace, &mut w, "kernel/trace", |m| m.seq);
        if el > Duration::from_millis(4200) && !stop_sent {
            // SAFETY: kill(2) on our own child's pid.
            assert_eq!(unsafe { libc::kill(child.id() as i32, libc::SIGTERM) }, 0);
            stop_sent = true;
        }
        if stop_sent && child.try_wait().unwrap().is_some() {
            break;
        }
        assert!(el < Duration::from_secs(30), "kernel did not stop");
        std::thread::sleep(Duration::from_millis(4));
    }
    w.finish().unwrap();
    let stderr = std::fs::read_to_string(dir.path().join("kernel.stderr")).unwrap();
    assert!(
        drove > 20,
        "the machine drove in {drove} commands:\n{stderr}"
    );

    let r = replay(&seg, &ReplayOptions::default()).unwrap();
    eprintln!("{}", text_report(&r));
    assert_eq!(r.runs, 1);
    assert!(!r.starts_mid_run, "{r:?}");
    assert!(r.cycles > 150, "{r:?}");
    assert!(r.commands_compared >= 2 * r.cycles - 4, "{r:?}");
    assert!(r.identical, "{}\n{stderr}", text_report(&r));
}
