//! The shipped irrigator stack (`configs/stack-irrigator.toml` and the configs it names)
//! with the real processes: `fieldsim field` emulating the receivers and the VFD bus over
//! real ptys and TCP, five `rtk-bridge`s, one `vfd-bridge`, `fieldctl-kernel`, all
//! supervised by `supervisor run`. K = 1 and the real 440 ms budget. Reaction times are
//! measured from the kill to the moment this process received SafeStopped on `safety`.
//!
//! Each test gets its own instance, run directory and TCP ports, so tests run in parallel.

use std::time::{Duration, Instant};

use fieldctl_ipc::time::monotonic_ns;
use fieldctl_tests::{
    SafetyWatch, Stack, arm, configs_dir, irrigator_stack_files, reset_faults_and_arm, signal,
    unique_instance,
};
use supervisor::control::{Reply, Request};

const BUDGET_MS: f64 = 440.0;

fn up(tag: &str, field_restart: bool) -> (Stack, SafetyWatch) {
    let instance = unique_instance(tag);
    let (stack, files) = irrigator_stack_files(&instance, 1.0, field_restart, |f| f);
    // the failed-swap check swaps to /bin/false: allow that directory's binaries
    let stack = format!("{stack}\n[swap]\nexec_dirs = [\"/usr/bin\", \"/bin\"]\n");
    let stack = Stack::start_with(&stack, &files);
    let watch = SafetyWatch::start(&instance);
    stack.wait_for("every process running", Duration::from_secs(120), |s| {
        s.processes.iter().all(|p| p.state == "running")
    });
    arm(&stack, Duration::from_secs(60));
    (stack, watch)
}

fn wait_armed(watch: &SafetyWatch, stack: &Stack) {
    let t0 = Instant::now();
    while !watch.armed() {
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "never armed\n{}",
            stack.output()
        );
        std::thread::sleep(Duration::from_millis(5));
    }
}

fn kill_and_measure(stack: &Stack, watch: &SafetyWatch, name: &str) -> f64 {
    wait_armed(watch, stack);
    let pid = stack.pid(name);
    let kill_ns = monotonic_ns();
    signal(pid, libc::SIGKILL);
    let stop = watch
        .wait_stop_after(kill_ns, Duration::from_secs(5))
        .unwrap_or_else(|| panic!("no safe stop after kill -9 of {name}\n{}", stack.output()));
    let ms = (stop.rx_ns - kill_ns) as f64 / 1e6;
    assert!(
        ms <= BUDGET_MS,
        "{name}: safe stop after {ms:.1} ms > {BUDGET_MS} ms"
    );
    stack.wait_for(&format!("{name} back"), Duration::from_secs(60), |s| {
        s.processes
            .iter()
            .any(|p| p.name == name && p.state == "running" && p.pid != Some(pid))
            && s.active.is_empty()
    });
    if name == "vfd" {
        // the drives latched their comm-loss fault while no bridge talked to them
        reset_faults_and_arm(stack, Duration::from_secs(60));
    } else {
        arm(stack, Duration::from_secs(60));
    }
    ms
}

#[test]
fn real_stack_kill_9_of_each_process_kind_safe_stops_within_budget() {
    let (stack, watch) = up("rkill", true);
    let mut all = Vec::new();
    for trial in 0..3 {
        for name in ["kernel", "rtk0", "rtk2", "vfd", "field"] {
            let ms = kill_and_measure(&stack, &watch, name);
            println!("real stack trial {trial}: kill -9 {name:<6} -> safe stop after {ms:7.1} ms");
            all.push(ms);
        }
    }
    all.sort_by(f64::total_cmp);
    println!(
        "real stack: {} kills, kill -9 -> safe stop median {:.1} ms, worst {:.1} ms (budget {BUDGET_MS} ms)",
        all.len(),
        all[all.len() / 2],
        all[all.len() - 1]
    );
    stack.shutdown();
}

/// At least 20 hot swaps of real bridges, mixed: RTK towers 1-4 over TCP
/// (make-before-break), tower 0 on a pty and the vfd-bridge on the RS-485 pty
/// (break-before-make: the old process stops its drives and exits before the new one
/// opens the port). No false safe stop, every gap within its limit.
#[test]
fn real_stack_repeated_hot_swaps_without_false_stop() {
    let (stack, watch) = up("rswap", false);
    // The gap limit of each input is the supervisor's own staleness limit for it (its
    // `stale_ms` in configs/stack-irrigator.toml, machine time = wall at K = 1), never
    // more than the 440 ms budget: the field's receivers send at 20 Hz behind a
    // 150-400 ms 4G delay (undisturbed gaps up to 300 ms), and the drive status is the
    // bridge's own output.
    let stack_cfg = supervisor::config::StackConfig::parse(
        &std::fs::read_to_string(configs_dir().join("stack-irrigator.toml")).unwrap(),
        configs_dir(),
    )
    .expect("shipped stack config");
    let limit_ms = |bridge: &str| {
        let stale = stack_cfg.process(bridge).expect("process").stale;
        (stale.as_secs_f64() * 1000.0).min(BUDGET_MS)
    };
    let from = watch.events().len();
    let mut gaps: Vec<(String, f64)> = Vec::new();
    // every bridge of the irrigator: 10 swaps of the vfd-bridge, 10 of rtk-bridges
    // (two of each tower's)
    let order = [
        "rtk1", "vfd", "rtk0", "vfd", "rtk3", "vfd", "rtk2", "vfd", "rtk4", "vfd",
    ];
    let t_swaps = Instant::now();
    for i in 0..20 {
        let bridge = order[i % order.len()];
        let r = stack.swap_ok(bridge, i);
        let gap = r.gap_ms.expect("gap");
        let limit = limit_ms(bridge);
        assert!(
            gap <= limit,
            "swap {i} of {bridge}: gap {gap:.1} ms > {limit} ms\n{}",
            stack.output()
        );
        let kind = if bridge.starts_with("rtk") {
            "rtk"
        } else {
            "vfd"
        };
        gaps.push((format!("{kind} {}", r.mode), gap));
    }
    let during = watch.events()[from..].to_vec();
    assert!(
        during.iter().all(|e| e.armed),
        "false safe stop during swaps: {during:?}\n{}",
        stack.output()
    );
    assert!(stack.status().safety.is_armed());
    println!(
        "real stack: {} swaps in {:.1} s, no safe stop",
        gaps.len(),
        t_swaps.elapsed().as_secs_f64()
    );
    for mode in [
        "rtk make-before-break",
        "rtk break-before-make",
        "vfd break-before-make",
    ] {
        let mut g: Vec<f64> = gaps.iter().filter(|x| x.0 == mode).map(|x| x.1).collect();
        assert!(!g.is_empty(), "no {mode} swap");
        g.sort_by(f64::total_cmp);
        println!(
            "real stack {mode}: {} swaps, gap median {:.1} ms, max {:.1} ms",
            g.len(),
            g[g.len() / 2],
            g[g.len() - 1]
        );
    }
    // a failed swap ends in a safe stop; re-arm only once the known-good bridge is back
    let t0 = monotonic_ns();
    let r = stack
        .request(&Request::Swap {
            bridge: "vfd".into(),
            exec: Some("/bin/false".into()),
        })
        .unwrap();
    let Reply::Swap(r) = r else { panic!("{r:?}") };
    assert!(!r.ok);
    assert!(
        r.message
            .starts_with("replacement exited with status 1 after "),
        "{}",
        r.message
    );
    watch
        .wait_stop_after(t0, Duration::from_secs(5))
        .expect("safe stop after failed swap");
    stack.wait_for("vfd back", Duration::from_secs(60), |s| {
        s.active.is_empty() && s.processes.iter().all(|p| p.state == "running")
    });
    assert!(
        !stack.status().safety.is_armed(),
        "the stop must stay latched"
    );
    arm(&stack, Duration::from_secs(60));
    stack.shutdown();
}
