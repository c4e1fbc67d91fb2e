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

use fieldctl_tests::{Stack, configs_dir, unique_instance};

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
        .replace("row_length_m = 30.0 ", "row_length_m = 6.0 ")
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
    let short_b = shortened_b_lon(b_lon.parse().unwrap(), a_lon.parse().unwrap(), 6.0);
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
    for n in ["rtk-sprayer.toml", "can-sprayer.toml", "imu-sprayer.toml"] {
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
