//! Expected failures (a refused stack file, no supervisor to talk to) end with one
//! `error:` line on stderr and a non-zero status, never a backtrace, whatever
//! RUST_BACKTRACE says.

use std::path::Path;
use std::process::{Command, Output};

fn run(bin: &str, args: &[&str]) -> Output {
    Command::new(bin)
        .args(args)
        .env("RUST_BACKTRACE", "1")
        .env("RUST_LIB_BACKTRACE", "1")
        .output()
        .expect("spawn")
}

/// Non-zero exit, exactly one non-empty stderr line, starting with `error:`, no
/// backtrace. Returns that line.
fn assert_one_error_line(out: &Output) -> String {
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success(),
        "expected a failure, got {}; stderr:\n{stderr}",
        out.status
    );
    assert_eq!(out.status.code(), Some(1), "stderr:\n{stderr}");
    assert!(
        !stderr.to_ascii_lowercase().contains("backtrace"),
        "backtrace printed:\n{stderr}"
    );
    let lines: Vec<&str> = stderr.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "expected one line, got:\n{stderr}");
    assert!(lines[0].starts_with("error: "), "{stderr}");
    lines[0].to_string()
}

fn write(dir: &Path, name: &str, text: &str) -> String {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p.display().to_string()
}

#[test]
fn supervisor_check_of_a_broken_stack_file_is_one_error_line() {
    let t = tempfile::tempdir().unwrap();
    // not TOML at all: the parser's message spans several lines
    let bad = write(t.path(), "broken.toml", "[stack\nname = \n");
    let out = run(env!("CARGO_BIN_EXE_supervisor"), &["check", &bad]);
    let line = assert_one_error_line(&out);
    assert!(
        line.starts_with(&format!("error: stack file {bad}: ")),
        "{line}"
    );
    assert!(out.stdout.is_empty());

    // valid TOML, refused by validation
    let refused = write(t.path(), "refused.toml", "[stack]\nname = \"bad name!\"\n");
    let out = run(env!("CARGO_BIN_EXE_supervisor"), &["check", &refused]);
    let line = assert_one_error_line(&out);
    assert!(line.contains("refused.toml: "), "{line}");

    // `run` refuses the same file before starting anything
    let out = run(env!("CARGO_BIN_EXE_supervisor"), &["run", &refused]);
    assert_one_error_line(&out);

    // a missing file names the file and the OS cause
    let missing = t.path().join("absent.toml").display().to_string();
    let out = run(env!("CARGO_BIN_EXE_supervisor"), &["check", &missing]);
    let line = assert_one_error_line(&out);
    assert!(line.contains("absent.toml"), "{line}");
}

#[test]
fn fieldctl_without_a_supervisor_is_one_error_line() {
    let t = tempfile::tempdir().unwrap();
    let sock = t.path().join("control.sock").display().to_string();
    let out = run(
        env!("CARGO_BIN_EXE_fieldctl"),
        &["--socket", &sock, "--timeout-s", "0.5", "status"],
    );
    let line = assert_one_error_line(&out);
    assert!(
        line.starts_with(&format!("error: supervisor at {sock}: ")),
        "{line}"
    );
}
