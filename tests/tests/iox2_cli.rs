//! The stack is visible and readable with iceoryx2's own tools (`iox2`, from the
//! `iceoryx2-cli` crate of the same release as the stack's iceoryx2, 0.10.0): a real
//! process publishes on a fieldctl service, and the real `iox2` lists the node and the
//! service, shows its payload type and size, measures its rate and dumps samples
//! whose bytes are the stack's own `RtkSample` layout.
//!
//! `.ci/run` installs `iox2` and sets `FIELDCTL_REQUIRE_IOX2=1`, so there a missing
//! tool fails the test; on a developer machine without it the test says so and passes.

use fieldctl_ipc::mac::CommandExt as _;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use fieldctl_tests::unique_instance;

fn iox2() -> Option<PathBuf> {
    let home = std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cargo/bin/iox2"));
    let on_path = std::env::var_os("PATH").and_then(|p| {
        std::env::split_paths(&p)
            .map(|d| d.join("iox2"))
            .find(|f| f.is_file())
    });
    on_path.or(home.filter(|h| h.is_file()))
}

/// `iox2 <args>` with the stack's iceoryx2 defaults; stdout (stderr carries iox2's
/// "no config file" notice).
fn run(iox2: &PathBuf, args: &[&str]) -> String {
    let out = Command::new(iox2)
        .args(args)
        .stdin(Stdio::null())
        .output()
        .expect("running iox2");
    assert!(
        out.status.success(),
        "iox2 {args:?}: {:?}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

struct Kill(std::process::Child);
impl Drop for Kill {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

#[test]
fn iox2_lists_measures_and_dumps_a_fieldctl_service() {
    fieldctl_ipc::mac::install_generated().unwrap();
    let Some(iox2) = iox2() else {
        assert!(
            std::env::var_os("FIELDCTL_REQUIRE_IOX2").is_none(),
            "iox2 not found: cargo install iceoryx2-cli --version 0.10.0 --locked"
        );
        eprintln!("SKIPPED: iox2 not installed (cargo install iceoryx2-cli --version 0.10.0)");
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let ready = dir.path().join("ready");
    let instance = unique_instance("iox2");
    let _bridge = Kill(
        Command::new(env!("CARGO_BIN_EXE_ipc-test-bridge"))
            .with_run_key(fieldctl_ipc::mac::install_generated().unwrap())
            .args([
                "--instance",
                &instance,
                "--role",
                "rtk-bridge",
                "--id",
                "t0",
            ])
            .args(["--data", "rtk/tower0", "--rate-hz", "20", "--ready-file"])
            .arg(&ready)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    let deadline = Instant::now() + Duration::from_secs(20);
    while !ready.exists() {
        assert!(Instant::now() < deadline, "test bridge never ready");
        std::thread::sleep(Duration::from_millis(20));
    }
    let service = format!("fieldctl/{instance}/rtk/tower0");

    let list = run(&iox2, &["service", "list"]);
    assert!(
        list.contains(&format!("PublishSubscribe(\"{service}\")")),
        "{list}"
    );
    assert!(
        list.contains(&format!("fieldctl/{instance}/hb/rtk-bridge/t0")),
        "{list}"
    );

    let nodes = run(&iox2, &["node", "list"]);
    assert!(
        nodes.contains(&format!("fieldctl/{instance}/rtk-bridge/t0")),
        "{nodes}"
    );

    let details = run(&iox2, &["service", "details", &service]);
    assert!(
        details.contains("type_name: \"fieldctl.RtkSample.v2\""),
        "{details}"
    );
    assert!(
        details.contains(&format!(
            "size: {}",
            std::mem::size_of::<fieldctl_ipc::RtkSample>()
        )),
        "{details}"
    );

    let hz = run(&iox2, &["service", "hz", "-t", "3", "-f", "JSON", &service]);
    let rate: f64 = hz
        .split("\"rate_hz\":")
        .nth(1)
        .and_then(|r| r.split([',', '}']).next())
        .and_then(|r| r.trim().parse().ok())
        .unwrap_or_else(|| panic!("no rate in {hz}"));
    assert!(
        (10.0..30.0).contains(&rate),
        "20 Hz publisher measured at {rate} Hz"
    );

    // Two samples, as hex; the bytes are our layout: seq (u64 LE) first, growing.
    let dump = run(
        &iox2,
        &["service", "subscribe", "-m", "2", "-t", "5000", &service],
    );
    let payloads: Vec<Vec<u8>> = dump
        .lines()
        .filter_map(|l| l.trim().strip_prefix("payload: \""))
        .map(|hex| {
            hex.trim_end_matches("\",")
                .split_whitespace()
                .map(|b| u8::from_str_radix(b, 16).unwrap())
                .collect()
        })
        .collect();
    assert_eq!(payloads.len(), 2, "{dump}");
    assert!(payloads.iter().all(|p| p.len() == 88), "{dump}");
    let seq = |p: &[u8]| u64::from_le_bytes(p[..8].try_into().unwrap());
    assert!(seq(&payloads[1]) > seq(&payloads[0]), "{dump}");
}
