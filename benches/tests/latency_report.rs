//! The latency report command end to end: the kernel's loop runs, the figures and the
//! files come out; cyclictest runs beside it when installed. No timing is asserted.
use std::process::Command;

fn report(extra: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_fieldctl-latency-report"))
        .args(["--rate", "1000", "--duration", "0.3"])
        .args(extra)
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn count_of(stdout: &str, row: &str) -> u64 {
    let line = stdout
        .lines()
        .find(|l| l.starts_with(row))
        .unwrap_or_else(|| panic!("no {row} row:\n{stdout}"));
    line[row.len()..]
        .split_whitespace()
        .next()
        .unwrap()
        .parse()
        .unwrap()
}

#[test]
fn loop_runs_the_requested_cycles_and_writes_hgrm_and_svg() {
    let dir = tempfile::tempdir().unwrap();
    let hgrm = dir.path().join("lat.hgrm");
    let svg = dir.path().join("lat.svg");
    let (ok, stdout, stderr) = report(&[
        "--cyclictest",
        "/nonexistent/cyclictest",
        "--hgrm",
        hgrm.to_str().unwrap(),
        "--svg",
        svg.to_str().unwrap(),
    ]);
    assert!(ok, "{stdout}\n{stderr}");
    assert_eq!(count_of(&stdout, "fieldctl loop"), 300);
    assert!(stdout.contains("overruns"), "{stdout}");
    assert!(
        stdout.contains("not found (Debian: apt install rt-tests)"),
        "{stdout}"
    );
    assert!(
        std::fs::read_to_string(&hgrm)
            .unwrap()
            .contains("Total count    =          300")
    );
    assert!(std::fs::read_to_string(&svg).unwrap().contains("<polyline"));
}

#[test]
fn bad_rate_is_refused_with_the_allowed_range() {
    let out = Command::new(env!("CARGO_BIN_EXE_fieldctl-latency-report"))
        .args(["--rate", "3000", "--duration", "1"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("--rate 3000 Hz") && err.contains("100..=10000000 us"),
        "{err}"
    );
}

#[test]
fn cyclictest_runs_beside_the_loop_when_installed() {
    let installed = Command::new("cyclictest").arg("--help").output().is_ok();
    if !installed {
        eprintln!("cyclictest not installed (apt install rt-tests): side-by-side run not tested");
        return;
    }
    let (ok, stdout, stderr) = report(&[]);
    assert!(ok, "{stdout}\n{stderr}");
    assert_eq!(count_of(&stdout, "fieldctl loop"), 300);
    assert_eq!(count_of(&stdout, "cyclictest"), 300);
    assert!(stdout.contains("ratio fieldctl / cyclictest"), "{stdout}");
    // the two alternate in rounds, and the ratio's spread over them is reported
    assert!(stdout.contains("rounds: 10 alternating"), "{stdout}");
    assert!(stdout.contains("ratio p99.9 per round: min"), "{stdout}");
}

#[test]
fn rounds_out_of_range_are_refused() {
    for bad in ["0", "400"] {
        let (ok, _, stderr) = report(&["--no-cyclictest", "--rounds", bad]);
        assert!(!ok);
        assert!(stderr.contains(&format!("--rounds {bad}")), "{stderr}");
    }
}
