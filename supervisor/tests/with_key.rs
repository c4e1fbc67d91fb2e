//! `fieldctl with-key -- CMD`: CMD runs in place of fieldctl with a fresh 32-byte run
//! key on descriptor 3 (named in FIELDCTL_RUN_KEY_FD), none of it in argv or environ,
//! and a safety public key unless one is set; a command that cannot run is an error.

use std::process::Command;

fn run(script: &str, env: &[(&str, &str)]) -> std::process::Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_fieldctl"));
    c.args(["with-key", "--", "sh", "-c", script]);
    c.env_remove("FIELDCTL_SAFETY_KEY");
    for (k, v) in env {
        c.env(k, v);
    }
    c.output().unwrap()
}

#[test]
fn the_command_gets_a_fresh_key_on_descriptor_3_and_a_safety_key() {
    let script = "od -An -tx1 <&3 | tr -d ' \\n'; echo; echo \"fd=$FIELDCTL_RUN_KEY_FD\"; echo \"safety=$FIELDCTL_SAFETY_KEY\"";
    let a = run(script, &[]);
    let b = run(script, &[]);
    assert!(a.status.success(), "{a:?}");
    let (ta, tb) = (
        String::from_utf8_lossy(&a.stdout),
        String::from_utf8_lossy(&b.stdout),
    );
    let key_a = ta.lines().next().unwrap();
    let key_b = tb.lines().next().unwrap();
    assert_eq!(key_a.len(), 64, "32 bytes of key: {ta}");
    assert_ne!(key_a, key_b, "every with-key makes a fresh key");
    assert!(ta.contains("fd=3"), "{ta}");
    let safety = ta.lines().find_map(|l| l.strip_prefix("safety=")).unwrap();
    assert_eq!(safety.len(), 64, "an Ed25519 public key in hex: {ta}");
    // a safety key already set is kept
    let c = run(script, &[("FIELDCTL_SAFETY_KEY", "ab")]);
    assert!(String::from_utf8_lossy(&c.stdout).contains("safety=ab\n"));
}

#[test]
fn a_command_that_cannot_run_is_an_error() {
    let out = Command::new(env!("CARGO_BIN_EXE_fieldctl"))
        .args(["with-key", "--", "/nonexistent/prog"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("/nonexistent/prog"), "{err}");
}
