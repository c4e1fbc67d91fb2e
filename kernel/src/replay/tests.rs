//! Replay of recordings written here with `mcap::Writer` after the issue-15
//! convention: the core drives a synthetic irrigator (the shipped
//! `configs/kernel-irrigator.toml`: main tower + 4 sub-towers) whose towers move with
//! the commanded drive frequencies, as the live loop would (same three core calls,
//! readings after the wake-up as on a real host), and the recording holds its traces,
//! the samples they name and the commands.

use std::path::{Path, PathBuf};

use fieldctl_ipc::msg::{
    CycleTrace, DriveFeedback, DriveStatus, EpochSource, FixQuality, RtkSample, SafetyMode,
    SafetyState, SteeringCommand, SteeringStatus, StopReason,
};
use fieldctl_ipc::wire::Wire;
use rt_core::geodesy::{Lla, NavFrame};

use super::*;
use fieldctl_recorder::raw::RawWriter;

const CONFIG: &str = include_str!("../../../configs/kernel-irrigator.toml");
const PERIOD_NS: u64 = 10_000_000;
/// Simulated host clock at the first wake-up.
const T0: u64 = 5_000_000_000;

/// Writes one segment per the convention, with the metadata and attachment the
/// shipped stack configs give the recorder.
fn segment(path: &Path, index: u32) -> RawWriter {
    segment_of(path, index, "irrigator", CONFIG)
}

fn segment_of(path: &Path, index: u32, instance: &str, config: &str) -> RawWriter {
    let mut w = RawWriter::create(path, instance).unwrap();
    let meta = [
        ("recorder_version", "test".to_string()),
        ("started_utc", "20261218T094000Z".to_string()),
        ("kernel.time_scale", "1".to_string()),
        ("segment_index", index.to_string()),
    ];
    w.metadata(&meta).unwrap();
    w.attach("kernel.toml", config.as_bytes()).unwrap();
    w
}

/// What to leave out of a recording.
#[derive(Clone, Copy, Default)]
struct Flaws {
    /// Leave out tower 0's sample of this seq (a recorder drop).
    drop_rtk_seq: Option<u64>,
    no_traces: bool,
}

/// The synthetic irrigator: tower i at x[i] along A->B (m), the main tower also
/// across (y, m) and yawed (deg); each drive moves its tower with its frequency.
struct Machine {
    enu: rt_core::geodesy::EnuFrame,
    nav: NavFrame,
    x: Vec<f64>,
    y: f64,
    yaw_deg: f64,
}

impl Machine {
    fn new(towers: usize) -> Self {
        let (enu, nav) = NavFrame::from_lla(
            Lla::from_deg(34.2960, 108.0640, 0.0).unwrap(),
            Lla::from_deg(34.2990, 108.0640, 0.0).unwrap(),
        )
        .unwrap();
        // a main tower off the line, sub-towers lagging
        let x = (0..towers).map(|i| 0.5 - 0.03 * i as f64).collect();
        Self {
            enu,
            nav,
            x,
            y: 0.15,
            yaw_deg: 0.5,
        }
    }

    /// Tower i's fix of number `seq`, measured 60 ms before `wake`.
    fn fix(&self, i: usize, seq: u64, wake: u64) -> RtkSample {
        let yi = if i == 0 { self.y } else { 0.0 };
        let lla = self
            .enu
            .lla_from_enu(&self.nav.from_nav(self.x[i], yi))
            .unwrap();
        RtkSample {
            seq,
            epoch_mono_ns: wake - 60_000_000,
            receive_mono_ns: wake - 2_000_000,
            publish_mono_ns: wake - 1_000_000 + i as u64,
            receiver_time_ms: seq * 100,
            lat_deg: lla.lat_deg(),
            lon_deg: lla.lon_deg(),
            tower_id: i as u8,
            fix_quality: FixQuality::RtkFixed.code(),
            satellites: 20,
            // A->B runs due north; the main tower yaws with its wheel difference
            heading_deg: if i == 0 {
                self.yaw_deg.rem_euclid(360.0)
            } else {
                0.0
            },
            heading_valid: 1,
            epoch_source: EpochSource::SimField.code(),
            time_base: 4,
            ..Default::default()
        }
    }

    /// One period under `cmd`: 1 mm/s per Hz (the main tower: the mean of its wheels).
    fn drive(&mut self, cmd: &DriveCommand) {
        let hz = |id: usize| {
            let d = cmd.active().iter().find(|d| d.drive_id as usize == id);
            d.map_or(0.0, |d| f64::from(d.freq_hz) * f64::from(d.run))
        };
        let dt = PERIOD_NS as f64 * 1e-9;
        self.x[0] += 0.5e-3 * (hz(0) + hz(1)) * dt;
        self.yaw_deg += 0.05 * (hz(1) - hz(0)) * dt;
        self.y += 0.5e-3 * (hz(0) + hz(1)) * dt * self.yaw_deg.to_radians().sin();
        for (i, xi) in self.x.iter_mut().enumerate().skip(1) {
            *xi += 1e-3 * hz(1 + i) * dt;
        }
    }
}

/// The supervisor's state number `seq`.
fn safety(seq: u64, wake: u64, armed: bool) -> SafetyState {
    SafetyState {
        seq,
        issued_mono_ns: wake - 500_000,
        epoch: 1,
        mode: if armed {
            SafetyMode::Armed
        } else {
            SafetyMode::SafeStopped
        }
        .code(),
        reason: StopReason::None.code(),
        ..Default::default()
    }
}

/// The VFD bridge's status of drives 0..n, all online.
fn drive_status(seq: u64, wake: u64, drives: usize) -> DriveStatus {
    let mut st = DriveStatus {
        seq,
        publish_mono_ns: wake - 300_000,
        count: drives as u8,
        ..Default::default()
    };
    for id in 0..drives {
        st.drives[id] = DriveFeedback {
            drive_id: id as u8,
            slave_addr: id as u8 + 1,
            online: 1,
            ..Default::default()
        };
    }
    st
}

/// Run `cycles` cycles of the core on the synthetic machine, recorded into `dir`
/// (two segments): RTK at 10 Hz, safety at 10 Hz (armed from 0.5 s until 0.5 s
/// before the end), drive status at 20 Hz. Returns the segment paths.
fn record(dir: &Path, cycles: u64, flaws: Flaws) -> Vec<PathBuf> {
    let cfg = KernelConfig::parse(CONFIG, &Overrides::default(), dir).unwrap();
    let plant = Plant::new(&cfg.machine, cfg.rtk_max_age_s).unwrap();
    let mut core = Core::new(&cfg, plant);
    let n = cfg.n_towers();
    let mut m = Machine::new(n);
    let paths: Vec<PathBuf> = (0..2)
        .map(|i| dir.join(format!("rec-irrigator-20261218T094000Z-{i:04}.mcap")))
        .collect();
    let mut seg = segment(&paths[0], 0);
    let mut trace = CycleTrace::default();
    for c in 0..cycles {
        if c == cycles / 2 {
            seg.finish().unwrap();
            seg = segment(&paths[1], 1);
        }
        let wake = T0 + c * PERIOD_NS + 37_000 * (c % 7);
        let log = wake + 1_000_000_000_000;
        if c % 10 == 3 {
            let seq = c / 10 + 1;
            for i in 0..n {
                let s = m.fix(i, seq, wake);
                core.inp.towers[i] = Some(s);
                if !(i == 0 && flaws.drop_rtk_seq == Some(seq)) {
                    seg.put(&format!("rtk/tower{i}"), log, s.seq, &s).unwrap();
                }
            }
        }
        if c % 10 == 0 {
            let s = safety(c / 10 + 1, wake, (50..cycles - 50).contains(&c));
            core.inp.safety = Some(s);
            seg.put("safety", log, s.seq, &s).unwrap();
        }
        if c % 5 == 1 {
            let st = drive_status(c / 5 + 1, wake, n + 1);
            core.inp.drive_status[0] = Some(st);
            seg.put("drive/rs485-0/status", log, st.seq, &st).unwrap();
        }
        // the cycle, as Kernel::cycle calls the core (readings after the wake-up)
        let s = core.decide_and_step(wake, false);
        let check = wake + 41_000;
        core.check_source(&s.d, check);
        let issued = check + 2_000;
        core.fill(&s.d, false, issued);
        core.trace(&mut trace, false, check, issued);
        let out = core.commands();
        let cmd = out.drive[0];
        seg.put("drive/rs485-0/cmd", log + 50_000, cmd.seq, &cmd)
            .unwrap();
        seg.put("pump/cmd", log + 50_000, out.pump.seq, &out.pump)
            .unwrap();
        if !flaws.no_traces {
            seg.put("kernel/trace", log + 60_000, trace.seq, &trace)
                .unwrap();
        }
        m.drive(&cmd);
    }
    seg.finish().unwrap();
    paths
}

/// The sprayer (configs/kernel-sprayer.toml) on its first row: the antenna moves
/// with the mean commanded wheel speed, the wheels report the commanded angles.
fn record_sprayer(dir: &Path, cycles: u64) -> PathBuf {
    const SPRAYER: &str = include_str!("../../../configs/kernel-sprayer.toml");
    let cfg = KernelConfig::parse(SPRAYER, &Overrides::default(), dir).unwrap();
    let mut core = Core::new(&cfg, Plant::new(&cfg.machine, cfg.rtk_max_age_s).unwrap());
    let mut m = Machine::new(1);
    (m.x[0], m.y, m.yaw_deg) = (0.2, 0.05, 1.0);
    let path = dir.join("rec-sprayer-20261218T094000Z-0000.mcap");
    let mut seg = segment_of(&path, 0, "sprayer", SPRAYER);
    let mut trace = CycleTrace::default();
    let mut cmd = SteeringCommand::default();
    for c in 0..cycles {
        let wake = T0 + c * PERIOD_NS + 23_000 * (c % 5);
        let log = wake + 1_000_000_000_000;
        if c % 10 == 3 {
            let s = m.fix(0, c / 10 + 1, wake);
            core.inp.towers[0] = Some(s);
            seg.put("rtk/tower0", log, s.seq, &s).unwrap();
        }
        if c % 10 == 0 {
            let s = safety(c / 10 + 1, wake, c >= 50);
            core.inp.safety = Some(s);
            seg.put("safety", log, s.seq, &s).unwrap();
        }
        if c % 2 == 1 {
            let mut st = SteeringStatus {
                seq: c / 2 + 1,
                publish_mono_ns: wake - 200_000,
                ..Default::default()
            };
            for (f, w) in st.wheels.iter_mut().zip(&cmd.wheels) {
                (f.online, f.angle_rad, f.speed_mps) = (1, w.angle_rad, w.speed_mps);
                (f.ack_mono_ns, f.acked_source_mono_ns) = (wake - 300_000, cmd.source_mono_ns);
            }
            core.inp.steer_status = Some(st);
            seg.put("steer/can0/status", log, st.seq, &st).unwrap();
        }
        let s = core.decide_and_step(wake, false);
        let check = wake + 35_000;
        core.check_source(&s.d, check);
        let issued = check + 1_500;
        core.fill(&s.d, false, issued);
        core.trace(&mut trace, false, check, issued);
        let out = core.commands();
        cmd = out.steer;
        seg.put("steer/can0/cmd", log + 40_000, cmd.seq, &cmd)
            .unwrap();
        seg.put("pump/cmd", log + 40_000, out.pump.seq, &out.pump)
            .unwrap();
        seg.put("kernel/trace", log + 50_000, trace.seq, &trace)
            .unwrap();
        let v: f64 = cmd
            .wheels
            .iter()
            .map(|w| f64::from(w.speed_mps))
            .sum::<f64>()
            / 4.0;
        let dt = PERIOD_NS as f64 * 1e-9;
        m.x[0] += v * dt;
        m.y -= v * dt * m.yaw_deg.to_radians().sin();
        m.yaw_deg -= 10.0 * f64::from(cmd.wheels[0].angle_rad) * v * dt;
    }
    seg.finish().unwrap();
    path
}

#[test]
fn a_sprayer_run_replays_its_steering_and_pump() {
    let dir = tempfile::tempdir().unwrap();
    let seg = record_sprayer(dir.path(), 1500);
    let r = replay(&seg, &ReplayOptions::default()).unwrap();
    assert_eq!(r.cycles, 1500);
    // steering + pump every cycle, no drive bus
    assert_eq!(r.commands_compared, 3000, "{r:?}");
    assert!(r.identical, "{:?}", r.first_divergence);
    let names: Vec<&str> = r.signals.iter().map(|s| s.signal.as_str()).collect();
    assert!(
        names.contains(&"wheel0 angle rad") && names.contains(&"pump on"),
        "{names:?}"
    );
    // the sprayer drove: a recorded wheel speed is not zero
    let rec = source::read(&seg).unwrap();
    let moving = rec.raw("steer/can0/cmd").unwrap().messages.iter().any(|m| {
        let c = SteeringCommand::from_bytes(&m.data).unwrap();
        c.wheels.iter().any(|w| w.speed_mps.abs() > 0.1)
    });
    assert!(moving, "the sprayer never drove");
    // a slower row speed: the wheel speeds differ, per wheel
    let slow = dir.path().join("slow.toml");
    let text = include_str!("../../../configs/kernel-sprayer.toml");
    assert!(text.contains("row_speed_mps = 0.7"));
    std::fs::write(
        &slow,
        text.replacen("row_speed_mps = 0.7", "row_speed_mps = 0.5", 1),
    )
    .unwrap();
    let opts = ReplayOptions {
        config: Some(slow),
        plot: false,
    };
    let r = replay(&seg, &opts).unwrap();
    assert!(!r.identical);
    let speed = r
        .signals
        .iter()
        .find(|s| s.signal == "wheel0 speed m/s")
        .unwrap();
    assert!(speed.differing > 0 && speed.max_abs > 0.05, "{speed:?}");
}

fn other_config(dir: &Path, from: &str, to: &str) -> PathBuf {
    assert!(CONFIG.contains(from));
    let p = dir.join("other.toml");
    std::fs::write(&p, CONFIG.replacen(from, to, 1)).unwrap();
    p
}

#[test]
fn an_unmodified_run_replays_to_identical_commands() {
    let dir = tempfile::tempdir().unwrap();
    record(dir.path(), 3000, Flaws::default());
    let r = replay(dir.path(), &ReplayOptions::default()).unwrap();
    assert_eq!(r.segments, 2);
    assert_eq!(r.runs, 1);
    assert_eq!(r.cycles, 3000);
    assert!(!r.starts_mid_run);
    assert_eq!(r.trace_gaps, 0);
    // drive bus + pump every cycle
    assert_eq!(r.commands_compared, 6000, "{r:?}");
    assert_eq!(r.commands_differing, 0, "{:?}", r.first_divergence);
    assert!(r.identical);
    assert!(r.first_divergence.is_none());
    // the machine moved: the setpoints are not all zero
    let moving = r
        .signals
        .iter()
        .filter(|s| s.signal.starts_with("drive/"))
        .count();
    assert_eq!(moving, 6, "{:?}", r.signals);
    assert!(
        r.signals
            .iter()
            .all(|s| s.differing == 0 && s.max_abs == 0.0)
    );
    assert!(r.speedup > 1.0, "faster than real time: {r:?}");
}

/// `FIELDCTL_REPLAY_SAVE=<dir> cargo test -p fieldctl-kernel --lib save_a_recording --
/// --ignored` writes a 10-minute recording (60 000 cycles) there, for measuring
/// `fieldctl replay` (docs/replay.md).
#[test]
#[ignore = "writes a recording for measurements"]
fn save_a_recording() {
    let Some(dir) = std::env::var_os("FIELDCTL_REPLAY_SAVE") else {
        return;
    };
    let dir = PathBuf::from(dir);
    std::fs::create_dir_all(&dir).unwrap();
    record(&dir, 60_000, Flaws::default());
    let r = replay(&dir, &ReplayOptions::default()).unwrap();
    eprintln!("{}", text_report(&r));
    assert!(r.identical);
}

#[test]
fn the_recording_really_drives() {
    // guard for the test above: armed cycles command non-zero frequencies
    let dir = tempfile::tempdir().unwrap();
    record(dir.path(), 1000, Flaws::default());
    let rec = source::read(dir.path()).unwrap();
    let ch = rec.raw("drive/rs485-0/cmd").unwrap();
    let running = ch
        .messages
        .iter()
        .filter(|m| {
            let c = DriveCommand::from_bytes(&m.data).unwrap();
            c.active().iter().any(|d| d.run == 1 && d.freq_hz > 1.0)
        })
        .count();
    assert!(running > 500, "{running} cycles drive");
}

#[test]
fn other_gains_differ_per_signal_with_a_plot() {
    let dir = tempfile::tempdir().unwrap();
    record(dir.path(), 2000, Flaws::default());
    let cfg = other_config(dir.path(), "k_l = 0.008", "k_l = 0.08");
    let opts = ReplayOptions {
        config: Some(cfg),
        plot: true,
    };
    let r = replay(dir.path(), &opts).unwrap();
    assert!(!r.identical);
    assert!(r.commands_differing > 0);
    let d = r.first_divergence.as_ref().unwrap();
    assert!(d.signal.starts_with("drive/rs485-0/"), "{d:?}");
    // the first divergence is at the first step after arming (cycle 51's RTK sample)
    assert!(d.seq > 50 && d.seq < 70, "{d:?}");
    let main = r
        .signals
        .iter()
        .find(|s| s.signal == "drive/rs485-0/0 Hz")
        .unwrap();
    assert!(
        main.differing > 0 && main.max_abs > 0.0 && main.rms > 0.0,
        "{main:?}"
    );
    assert!(main.first_diff_s.is_some());
    let pump = r.signals.iter().find(|s| s.signal == "pump on").unwrap();
    assert_eq!(pump.differing, 0);
    let svg = r.plot.unwrap();
    assert!(svg.starts_with("<?xml") && svg.contains("recorded") && svg.contains("replayed"));
    let t = table(&r.signals);
    assert!(t.contains("drive/rs485-0/0 Hz") && t.contains("rms"), "{t}");
}

#[test]
fn the_other_law_differs() {
    let dir = tempfile::tempdir().unwrap();
    record(dir.path(), 1500, Flaws::default());
    let cfg = other_config(
        dir.path(),
        "controller = \"paper\"",
        "controller = \"improved\"",
    );
    let r = replay(
        dir.path(),
        &ReplayOptions {
            config: Some(cfg),
            plot: false,
        },
    )
    .unwrap();
    assert!(!r.identical && r.commands_differing > 0, "{r:?}");
}

#[test]
fn a_truncated_recording_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let segs = record(dir.path(), 600, Flaws::default());
    let bytes = std::fs::read(&segs[1]).unwrap();
    std::fs::write(&segs[1], &bytes[..bytes.len() * 2 / 3]).unwrap();
    let e = replay(dir.path(), &ReplayOptions::default()).unwrap_err();
    assert!(
        matches!(&e, ReplayError::Source(SourceError::Truncated { path, .. }) if path == &segs[1]),
        "{e:?}"
    );
    assert!(e.to_string().contains("truncated"), "{e}");
}

#[test]
fn a_corrupt_chunk_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let segs = record(dir.path(), 600, Flaws::default());
    let mut bytes = std::fs::read(&segs[0]).unwrap();
    let mid = bytes.len() / 2;
    for b in &mut bytes[mid..mid + 16] {
        *b ^= 0x5a;
    }
    std::fs::write(&segs[0], &bytes).unwrap();
    let e = replay(dir.path(), &ReplayOptions::default()).unwrap_err();
    assert!(
        matches!(&e, ReplayError::Source(SourceError::Corrupt { .. })),
        "{e:?}"
    );
    assert!(e.to_string().contains("corrupt"), "{e}");
}

#[test]
fn a_sample_the_recorder_dropped_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let flaws = Flaws {
        drop_rtk_seq: Some(12),
        ..Default::default()
    };
    record(dir.path(), 600, flaws);
    let e = replay(dir.path(), &ReplayOptions::default()).unwrap_err();
    match &e {
        ReplayError::MissingSample {
            slot, seq, cycle, ..
        } => {
            assert_eq!((slot.as_str(), *seq), ("rtk/tower0", 12));
            // published in cycle index 113 (seq 114), held until the next one
            assert_eq!(*cycle, 114);
        }
        other => panic!("{other:?}"),
    }
    assert!(e.to_string().contains("rtk/tower0 sample seq 12"), "{e}");
}

#[test]
fn a_recording_without_traces_or_files_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let flaws = Flaws {
        no_traces: true,
        ..Default::default()
    };
    record(dir.path(), 100, flaws);
    let e = replay(dir.path(), &ReplayOptions::default()).unwrap_err();
    assert!(matches!(e, ReplayError::NoTraces), "{e:?}");
    let empty = tempfile::tempdir().unwrap();
    let e = replay(empty.path(), &ReplayOptions::default()).unwrap_err();
    assert!(
        matches!(e, ReplayError::Source(SourceError::NoSegments { .. })),
        "{e:?}"
    );
    let e = replay(&empty.path().join("nope.mcap"), &ReplayOptions::default()).unwrap_err();
    assert!(
        matches!(e, ReplayError::Source(SourceError::Io { .. })),
        "{e:?}"
    );
    let junk = empty.path().join("junk.mcap");
    std::fs::write(&junk, b"not an mcap file at all").unwrap();
    let e = replay(&junk, &ReplayOptions::default()).unwrap_err();
    assert!(matches!(e, ReplayError::Source(_)), "{e:?}");
}
