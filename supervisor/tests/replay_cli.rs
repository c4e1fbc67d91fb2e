//! `fieldctl replay` as a process: exit 0 on identical commands, 1 on differences
//! (with the table), 2 on an unreadable recording; `--json` and `--plot`. The
//! recording is made through the kernel library's public core (a safe-stopped
//! irrigator on the shipped config, so every command is a stop); the replay's own
//! determinism is tested in the kernel crate.

use std::path::Path;
use std::process::Command;

use fieldctl_ipc::msg::{CycleTrace, SafetyMode, SafetyState, SampleRef};
use fieldctl_kernel::plant::Plant;
use fieldctl_kernel::run::core::Core;
use fieldctl_kernel::{KernelConfig, Overrides};
use fieldctl_recorder::raw::RawWriter;

const CONFIG: &str = include_str!("../../configs/kernel-irrigator.toml");

fn record(dir: &Path) -> std::path::PathBuf {
    let cfg = KernelConfig::parse(CONFIG, &Overrides::default(), dir).unwrap();
    let mut core = Core::new(&cfg, Plant::new(&cfg.machine, cfg.rtk_max_age_s).unwrap());
    let path = dir.join("rec-irrigator-20261218T100000Z-0000.mcap");
    let mut w = RawWriter::create(&path, "irrigator").unwrap();
    w.metadata(&[("kernel.time_scale", "1".into())]).unwrap();
    w.attach("kernel.toml", CONFIG.as_bytes()).unwrap();
    for c in 0..300u64 {
        let wake = 1_000_000_000 + c * 10_000_000;
        let safety = SafetyState {
            seq: c / 10 + 1,
            issued_mono_ns: wake - (c % 10) * 10_000_000,
            mode: SafetyMode::SafeStopped.code(),
            ..Default::default()
        };
        if c % 10 == 0 {
            w.put("safety", wake, safety.seq, &safety).unwrap();
        }
        core.held_mut().safety = Some(safety);
        let t = CycleTrace {
            seq: c + 1,
            wake_mono_ns: wake,
            check_mono_ns: wake + 30_000,
            issued_mono_ns: wake + 31_000,
            safety: SampleRef {
                seq: safety.seq,
                stamp_mono_ns: safety.issued_mono_ns,
            },
            n_towers: 5,
            n_buses: 1,
            ..Default::default()
        };
        core.replay_cycle(&t);
        let out = core.commands();
        w.put("drive/rs485-0/cmd", wake + 40_000, t.seq, &out.drive[0])
            .unwrap();
        w.put("pump/cmd", wake + 40_000, t.seq, &out.pump).unwrap();
        w.put("kernel/trace", wake + 50_000, t.seq, &t).unwrap();
    }
    w.finish().unwrap();
    path
}

fn fieldctl(args: &[&std::ffi::OsStr]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_fieldctl"))
        .arg("replay")
        .args(args)
        .output()
        .unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn replay_exit_codes_json_and_plot() {
    let dir = tempfile::tempdir().unwrap();
    let rec = record(dir.path());

    let (code, out, err) = fieldctl(&[rec.as_os_str()]);
    assert_eq!(code, 0, "{out}{err}");
    assert!(
        out.contains("replayed 300 cycles") && out.contains("IDENTICAL"),
        "{out}"
    );
    assert!(out.contains("x real time"), "{out}");

    let (code, out, _) = fieldctl(&[rec.as_os_str(), "--json".as_ref()]);
    assert_eq!(code, 0);
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["identical"], true);
    assert_eq!(v["commands_compared"], 600);

    // another drive table: drive 0 on slave 9, every drive command differs
    let other = dir.path().join("other.toml");
    assert!(CONFIG.contains("slave = 1\n"));
    std::fs::write(&other, CONFIG.replacen("slave = 1\n", "slave = 9\n", 1)).unwrap();
    let svg = dir.path().join("plot.svg");
    let (code, out, err) = fieldctl(&[
        rec.as_os_str(),
        "--config".as_ref(),
        other.as_os_str(),
        "--plot".as_ref(),
        svg.as_os_str(),
    ]);
    assert_eq!(code, 1, "{out}{err}");
    assert!(out.contains("DIFFERENT") && out.contains("seq 1 "), "{out}");
    assert!(
        out.contains("drive/rs485-0/cmd") && out.contains("signal"),
        "{out}"
    );
    let plot = std::fs::read_to_string(&svg).unwrap();
    assert!(plot.contains("<svg") && plot.contains("replayed"));

    // truncated: exit 2 with the reason, no panic
    let bytes = std::fs::read(&rec).unwrap();
    std::fs::write(&rec, &bytes[..bytes.len() / 2]).unwrap();
    let (code, out, err) = fieldctl(&[rec.as_os_str()]);
    assert_eq!(code, 2, "{out}{err}");
    assert!(
        err.starts_with("error: ") && err.contains("truncated"),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");
}
