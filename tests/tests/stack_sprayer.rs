//! The shipped sprayer stack (`configs/stack-sprayer.toml` and the configs it names) with
//! the real processes: `fieldsim field` emulating the ZED-F9P (UBX on a pty), the slcan
//! adapter with the four CiA 402-style wheel nodes (pty) and the WT901C485 (Modbus RTU
//! on a pty); `rtk-bridge`, `can-bridge`, `imu-bridge` and `fieldctl-kernel`, supervised
//! by `supervisor run`. K = 1 and the real 440 ms budget.
//!
//! The field is shortened to keep the test fast (2 rows of 6 m, 3 m apart: one
//! translation line change with the wheels at 90°); the kernel's row and spacing follow.
//! The errors are those of the field's report: the true chassis centre against the
//! route segment it is on.

use std::time::{Duration, Instant};

use fieldctl_tests::{SafetyWatch, Stack, configs_dir, unique_instance, workspace_bin};
use supervisor::control::{Reply, Request};

/// Generous bound on a segment's max |d|: a whole-stack run tracks within about 6 cm;
/// a wrong wheel map, angle sign or range flip drives metres off (or off the route,
/// which the kernel stops at 1 m), and a report that measures a row against the line
/// change before it (the fault of issue 6) read 1.4-2.8 m.
const MAX_ERROR_M: f64 = 0.25;

/// The shipped row A-B is 30 m due east: the same A and direction, `len` metres long.
fn shortened_b_lon(shipped_b_lon: f64, a_lon: f64, len: f64) -> f64 {
    a_lon + (shipped_b_lon - a_lon) * len / 30.0
}

fn stack_files(instance: &str) -> (String, Vec<(String, String)>) {
    stack_files_len(instance, 6.0)
}

/// The shortened field with rows of `len` m (2 rows, 3 m apart).
fn stack_files_len(instance: &str, len: f64) -> (String, Vec<(String, String)>) {
    let dir = configs_dir();
    let read =
        |n: &str| std::fs::read_to_string(dir.join(n)).unwrap_or_else(|e| panic!("{n}: {e}"));
    let mut files = Vec::new();

    let scenario = std::fs::read_to_string(dir.join("../sim/scenarios/sprayer-square-hard.toml"))
        .expect("sprayer scenario");
    for key in ["rows = 4 ", "row_length_m = 30.0 ", "row_spacing_m = 6.0 "] {
        assert!(scenario.contains(key), "scenario changed: {key}");
    }
    let scenario = scenario
        .replace("rows = 4 ", "rows = 2 ")
        .replace("row_length_m = 30.0 ", &format!("row_length_m = {len:.1} "))
        .replace("row_spacing_m = 6.0 ", "row_spacing_m = 3.0 ");
    files.push(("sprayer-short.toml".to_string(), scenario));

    let field = read("field-sprayer.toml");
    let shipped_scenario = "scenario = \"../sim/scenarios/sprayer-square-hard.toml\"";
    assert!(field.contains(shipped_scenario));
    files.push((
        "field-sprayer.toml".to_string(),
        field.replace(shipped_scenario, "scenario = \"sprayer-short.toml\""),
    ));

    let kernel = read("kernel-sprayer-field.toml");
    let (a_lon, b_lon) = ("108.9422", "108.942526073");
    assert!(kernel.contains(&format!("lon_deg = {a_lon}, height_m = 400.0 }}, b =")));
    assert!(kernel.contains(&format!("lon_deg = {b_lon},")));
    let short_b = shortened_b_lon(b_lon.parse().unwrap(), a_lon.parse().unwrap(), len);
    let kernel = kernel
        .replace(
            &format!("lon_deg = {b_lon},"),
            &format!("lon_deg = {short_b:.12},"),
        )
        .replace("row_spacing_m = 6.0", "row_spacing_m = 3.0")
        .replace("rows = 4", "rows = 2")
        .replace(
            "instance = \"sprayer\"",
            &format!("instance = \"{instance}\""),
        );
    files.push(("kernel-sprayer-field.toml".to_string(), kernel));
    for n in [
        "rtk-sprayer.toml",
        "can-sprayer.toml",
        "imu-sprayer.toml",
        "recorder.toml",
    ] {
        files.push((n.to_string(), read(n)));
    }

    let shipped = read("stack-sprayer.toml");
    for key in ["\ntime_scale = 5\n", "\nmax_run_s = 900\n", "[budget]\n"] {
        assert!(shipped.contains(key), "shipped stack changed: {key:?}");
    }
    let stack = shipped
        .replace(
            "instance = \"sprayer\"",
            &format!("instance = \"{instance}\""),
        )
        .replace("\ntime_scale = 5\n", "\ntime_scale = 1\n")
        .replace("\nmax_run_s = 900\n", "\nmax_run_s = 240\n")
        // debug binaries of six processes on a loaded 2-core CI machine (as in
        // stack_field.rs): the hung-process deadline is 1 s here, 250 ms when shipped
        .replace("[budget]\n", "[budget]\nheartbeat_deadline_ms = 1000\n");
    (stack, files)
}

#[test]
fn real_sprayer_stack_drives_the_line_change_within_centimetres() {
    let instance = unique_instance("spray");
    let (stack_toml, files) = stack_files(&instance);
    let mut stack = Stack::start_with(&stack_toml, &files);
    // The stack arms itself and ends when the field has seen the route driven.
    let t0 = Instant::now();
    let status = loop {
        if let Ok(Some(st)) = stack.child.try_wait() {
            break st;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(300),
            "the stack did not finish\n{}",
            stack.output()
        );
        std::thread::sleep(Duration::from_millis(200));
    };
    let out = stack.output();
    // The run's report (shown with --nocapture or on failure).
    println!("{out}");
    assert!(status.success(), "supervisor: {status}\n{out}");
    let path = stack.run_dir.path().join("field-report.json");
    let report: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{e}\n{out}")),
    )
    .expect("field report JSON");
    assert_eq!(report["completed"], true, "route not completed\n{out}");
    let segs = report["segments"].as_array().expect("segments");
    let kinds: Vec<&str> = segs.iter().map(|s| s["kind"].as_str().unwrap()).collect();
    assert_eq!(kinds, ["Transit", "Spray", "Translate", "Spray"], "{out}");
    for (i, s) in segs.iter().enumerate() {
        let n = s["samples"].as_u64().unwrap();
        let max = s["max_abs_m"].as_f64().unwrap();
        assert!(
            n > 10,
            "segment {} ({}) has {n} samples\n{out}",
            i + 1,
            kinds[i]
        );
        assert!(
            max < MAX_ERROR_M,
            "segment {} ({}): max |d| {max:.3} m >= {MAX_ERROR_M} m\n{out}",
            i + 1,
            kinds[i]
        );
    }
    assert!(
        out.contains("job done"),
        "kernel did not finish the job\n{out}"
    );
    // The run's one stop is the job's end, not an input that winds down after it.
    let events = out
        .split("--- safety events ---")
        .nth(1)
        .expect("events\n{out}");
    let first_stop = events.lines().find(|l| l.contains("safe stop:"));
    assert!(
        first_stop.is_some_and(|l| l.contains("safe stop: job done")),
        "first stop {first_stop:?}\n{out}"
    );
}

/// Steering-bridge hot swaps on the real sprayer stack (K = 1, the can-bridge on the
/// slcan pty, break-before-make with a handover): the machine stays armed across every
/// swap and each verdict is `ok`, with the status gap inside the kernel's 1000 ms
/// actuator-status limit. Then a swap to a replacement that cannot see the wheels (a
/// wrong node map: its status reports them offline once its feedback timeout passed)
/// stops the machine, and that swap is reported as failed, not `ok`: a dead steering
/// bridge still ends in a safe stop.
#[test]
fn real_sprayer_stack_hot_swaps_the_steering_bridge_without_a_stop() {
    const SWAPS: usize = 10;
    let instance = unique_instance("sswap");
    // rows of 30 m: the job lasts long enough for the swaps
    let (stack_toml, mut files) = stack_files_len(&instance, 30.0);
    // the failing replacement: can-bridge with the wheels at nodes 5-8
    let bin = workspace_bin("can-bridge");
    let bin_dir = bin.parent().expect("bin dir").to_path_buf();
    let can = std::fs::read_to_string(configs_dir().join("can-sprayer.toml")).unwrap();
    files.push((
        "can-wrong-nodes.toml".into(),
        format!("{can}\n[frame_map]\nnodes = [5, 6, 7, 8]\n"),
    ));
    let stack_toml = format!(
        "{stack_toml}\n[swap]\nexec_dirs = [\"{}\"]\n",
        bin_dir.display()
    );
    let stack = Stack::start_with(&stack_toml, &files);
    let watch = SafetyWatch::start(&instance);
    let wrapper = bin_dir.join(format!("can-bridge-wrong-nodes-{instance}"));
    std::fs::write(
        &wrapper,
        format!(
            "#!/bin/sh\n# the stack's args with another config\nshift 2\nexec {} --config {} \"$@\"\n",
            bin.display(),
            stack.run_dir.path().join("can-wrong-nodes.toml").display()
        ),
    )
    .unwrap();
    {
        use std::os::unix::fs::PermissionsExt as _;
        std::fs::set_permissions(&wrapper, std::fs::Permissions::from_mode(0o755)).unwrap();
    }
    struct Rm(std::path::PathBuf);
    impl Drop for Rm {
        fn drop(&mut self) {
            let _ = std::fs::remove_file(&self.0);
        }
    }
    let _rm = Rm(wrapper.clone());

    let t0 = Instant::now();
    while !(watch.armed() && stack.status().safety.is_armed()) {
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "never armed\n{}",
            stack.output()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    // let the kernel drive for a moment
    std::thread::sleep(Duration::from_secs(2));
    let from = watch.events().len();
    let mut gaps: Vec<(&str, f64)> = Vec::new();
    // every bridge of the sprayer, SWAPS times each, interleaved
    let kinds = ["steer", "imu", "rtk0"];
    for i in 0..SWAPS * kinds.len() {
        let bridge = kinds[i % kinds.len()];
        let r = stack.swap_ok(bridge, i);
        let gap = r.gap_ms.expect("gap");
        // steering: the kernel's 1000 ms actuator-status limit; sensors: the budget
        let limit = if bridge == "steer" { 1000.0 } else { 440.0 };
        assert!(
            gap <= limit,
            "swap {i} of {bridge}: gap {gap:.1} ms > {limit} ms\n{}",
            stack.output()
        );
        gaps.push((bridge, gap));
        std::thread::sleep(Duration::from_millis(300));
    }
    let during = watch.events()[from..].to_vec();
    assert!(
        during.iter().all(|e| e.armed),
        "safe stop during the swaps: {during:?}\n{}",
        stack.output()
    );
    assert!(stack.status().safety.is_armed(), "{}", stack.output());
    for kind in kinds {
        let mut g: Vec<f64> = gaps
            .iter()
            .filter(|(b, _)| *b == kind)
            .map(|(_, g)| *g)
            .collect();
        g.sort_by(f64::total_cmp);
        println!(
            "{kind} swaps: {} ok, no stop; data gap min {:.1} median {:.1} max {:.1} ms",
            g.len(),
            g[0],
            g[g.len() / 2],
            g[g.len() - 1]
        );
    }

    // A replacement that cannot reach the wheels: a stop, and a failed swap.
    let t_bad = fieldctl_ipc::time::monotonic_ns();
    let r = stack
        .request(&Request::Swap {
            bridge: "steer".into(),
            exec: Some(wrapper.display().to_string()),
        })
        .expect("swap request");
    let Reply::Swap(r) = r else {
        panic!("bad swap: {r:?}\n{}", stack.output())
    };
    let out = stack.output();
    assert!(
        !r.ok,
        "a swap that stopped the machine reported ok: {r:?}\n{out}"
    );
    assert!(
        r.message.contains("stopped"),
        "the verdict names the stop: {r:?}\n{out}"
    );
    let stop = watch
        .wait_stop_after(t_bad, Duration::from_secs(5))
        .unwrap_or_else(|| panic!("no safe stop with the wheels unreachable\n{out}"));
    println!(
        "bad steer swap: safe stop {:.0} ms after the request; verdict: {}",
        (stop.rx_ns - t_bad) as f64 / 1e6,
        r.message
    );
    stack.shutdown();
}
