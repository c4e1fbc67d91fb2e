//! The IPC bench between real processes: every mode completes, checks its replies and
//! reports one figure per exchange. No timing is asserted (a loaded CI machine decides
//! the figures); only that the exchanges happened and were counted.
use std::process::Command;

#[test]
fn every_mode_runs_between_real_processes_and_counts_each_exchange() {
    let dir = tempfile::tempdir().unwrap();
    let svg = dir.path().join("ipc.svg");
    let out = Command::new(env!("CARGO_BIN_EXE_fieldctl-ipc-bench"))
        .args([
            "--iterations",
            "300",
            "--warmup",
            "20",
            "--no-pin",
            "--timeout-s",
            "60",
        ])
        .arg("--hgrm-dir")
        .arg(dir.path())
        .arg("--svg")
        .arg(&svg)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "stdout:\n{stdout}\nstderr:\n{stderr}");
    for mode in ["iox-ref", "iox-hop", "uds-hop", "iox-rt", "uds-rt"] {
        let row = stdout
            .lines()
            .find(|l| l.split_whitespace().next() == Some(mode))
            .unwrap_or_else(|| panic!("no row for {mode}:\n{stdout}"));
        let count: u64 = row.split_whitespace().nth(1).unwrap().parse().unwrap();
        assert_eq!(count, 300, "{row}");
        let hgrm = std::fs::read_to_string(dir.path().join(format!("{mode}.hgrm"))).unwrap();
        assert!(hgrm.contains("Total count    =          300"), "{hgrm}");
    }
    assert!(stdout.contains("uds-rt / iox-rt"), "{stdout}");
    let plot = std::fs::read_to_string(&svg).unwrap();
    assert_eq!(plot.matches("<polyline").count(), 5);
}

#[test]
fn a_peer_that_is_told_garbage_fails_with_a_message_not_a_hang() {
    let out = Command::new(env!("CARGO_BIN_EXE_fieldctl-ipc-bench"))
        .env("FIELDCTL_BENCH_CHILD", "no-such-mode")
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown mode"));
}
