//! Supervisor safety and hot-swap tests over real processes and real iceoryx2, with the
//! small `ipc-test-bridge` standing in for kernel, bridges and field (it speaks the real
//! ipc contract and can be told to misbehave). K = 1 and the real 440 ms budget: every
//! reaction time is measured from the kill (CLOCK_MONOTONIC) to the moment this test
//! process *received* the SafeStopped state on `safety`, i.e. what a bridge would see.

use std::time::{Duration, Instant};

use fieldctl_ipc::time::monotonic_ns;
use fieldctl_tests::{SafetyWatch, Stack, arm, signal, unique_instance, workspace_bin};
use supervisor::control::{Reply, Request};

const BUDGET_MS: f64 = 440.0;

fn bridge() -> &'static str {
    env!("CARGO_BIN_EXE_ipc-test-bridge")
}

fn stack_toml(instance: &str, backoff_ms: u32) -> String {
    let b = bridge();
    format!(
        r#"
[stack]
name = "testbridge"
instance = "{instance}"
machine = "irrigator"

[budget]
total_ms = 440

[restart]
initial_backoff_ms = {backoff_ms}
max_backoff_ms = {backoff_ms}

[[process]]
name = "field"
kind = "sim"
exec = "{b}"
args = ["--instance", "{{instance}}", "--role", "sim", "--id", "field", "--ready-file", "{{run_dir}}/field.ready"]
heartbeat = "sim/field"
restart = true

[[process]]
name = "kernel"
kind = "kernel"
exec = "{b}"
args = ["--instance", "{{instance}}", "--role", "kernel", "--id", "main", "--data", "kernel", "--rate-hz", "50"]
heartbeat = "kernel/main"

[[process]]
name = "rtk0"
kind = "bridge"
transport = "tcp"
exec = "{b}"
wait_path = "{{run_dir}}/field.ready"
args = ["--instance", "{{instance}}", "--role", "rtk-bridge", "--id", "tower0", "--data", "rtk/tower0"]
heartbeat = "rtk-bridge/tower0"
data = "rtk/tower0"

[[process]]
name = "vfd"
kind = "bridge"
transport = "serial"
exec = "{b}"
args = ["--instance", "{{instance}}", "--role", "vfd-bridge", "--id", "bus0", "--data", "drive/bus0"]
heartbeat = "vfd-bridge/bus0"
data = "drive/bus0"
"#
    )
}

fn up(tag: &str, backoff_ms: u32) -> (Stack, SafetyWatch, String) {
    let instance = unique_instance(tag);
    let stack = Stack::start(&stack_toml(&instance, backoff_ms));
    let watch = SafetyWatch::start(&instance);
    stack.wait_for("all processes running", Duration::from_secs(60), |s| {
        s.processes.iter().all(|p| p.state == "running")
    });
    arm(&stack, Duration::from_secs(30));
    (stack, watch, instance)
}

#[test]
fn kill_9_of_each_process_kind_safe_stops_within_budget() {
    let (stack, watch, _) = up("kill", 300);
    let mut worst: f64 = 0.0;
    let mut all = Vec::new();
    for trial in 0..3 {
        for name in ["kernel", "rtk0", "vfd", "field"] {
            // wait until the stack is armed and the victim heartbeats again
            let t0 = Instant::now();
            while !watch.armed() {
                assert!(t0.elapsed() < Duration::from_secs(30), "never armed");
                std::thread::sleep(Duration::from_millis(5));
            }
            let pid = stack.pid(name);
            let kill_ns = monotonic_ns();
            signal(pid, libc::SIGKILL);
            let stop = watch
                .wait_stop_after(kill_ns, Duration::from_secs(5))
                .unwrap_or_else(|| {
                    panic!("no safe stop after kill -9 of {name}\n{}", stack.output())
                });
            let ms = (stop.rx_ns - kill_ns) as f64 / 1e6;
            println!("trial {trial}: kill -9 {name:<6} -> safe stop received after {ms:7.1} ms");
            assert!(
                ms <= BUDGET_MS,
                "{name}: safe stop after {ms:.1} ms > {BUDGET_MS} ms"
            );
            worst = worst.max(ms);
            all.push(ms);
            // comes back by itself (restart with backoff), then the operator re-arms
            stack.wait_for(&format!("{name} restarted"), Duration::from_secs(30), |s| {
                s.processes
                    .iter()
                    .any(|p| p.name == name && p.state == "running" && p.pid != Some(pid))
            });
            arm(&stack, Duration::from_secs(30));
        }
    }
    all.sort_by(f64::total_cmp);
    println!(
        "kill -9 -> safe stop over {} kills: median {:.1} ms, worst {worst:.1} ms (budget {BUDGET_MS} ms)",
        all.len(),
        all[all.len() / 2]
    );
    stack.shutdown();
}

#[test]
fn repeated_hot_swaps_have_no_false_stop_and_no_gap_over_budget() {
    let (stack, watch, _) = up("swap", 300);
    let start_events = watch.events().len();
    let mut gaps = Vec::new();
    for i in 0..24 {
        let bridge = if i % 2 == 0 { "rtk0" } else { "vfd" };
        let r = stack
            .request(&Request::Swap {
                bridge: bridge.into(),
                exec: None,
            })
            .expect("swap request");
        let Reply::Swap(r) = r else {
            panic!("swap {i}: {r:?}\n{}", stack.output())
        };
        assert!(
            r.ok,
            "swap {i} of {bridge} failed: {r:?}\n{}",
            stack.output()
        );
        let gap = r.gap_ms.expect("data bridge has a gap figure");
        assert!(
            gap <= BUDGET_MS,
            "swap {i} of {bridge}: gap {gap:.1} ms over budget"
        );
        gaps.push((bridge, r.mode.clone(), gap));
    }
    // no safe stop was ever published during the swaps
    let during: Vec<_> = watch.events()[start_events..].to_vec();
    assert!(
        during.iter().all(|e| e.armed),
        "false safe stop during swaps: {during:?}"
    );
    assert!(watch.armed());
    let st = stack.status();
    assert!(st.safety.is_armed(), "{:?}", st.safety);
    for mode in ["make-before-break", "break-before-make"] {
        let mut g: Vec<f64> = gaps.iter().filter(|x| x.1 == mode).map(|x| x.2).collect();
        g.sort_by(f64::total_cmp);
        println!(
            "{mode}: {} swaps, data gap median {:.1} ms, max {:.1} ms",
            g.len(),
            g[g.len() / 2],
            g[g.len() - 1]
        );
    }
    stack.shutdown();
}

#[test]
fn failed_swap_safe_stops_and_rearm_waits_for_the_cause_to_clear() {
    let (stack, watch, _) = up("fail", 1500);
    let dir = tempfile::tempdir().unwrap();
    // a replacement that runs but never heartbeats nor publishes
    let silent = dir.path().join("silent-bridge");
    std::fs::write(&silent, "#!/bin/sh\nexec sleep 30\n").unwrap();
    use std::os::unix::fs::PermissionsExt as _;
    std::fs::set_permissions(&silent, std::fs::Permissions::from_mode(0o755)).unwrap();
    for (bridge, exec) in [
        ("rtk0", silent.display().to_string()),
        ("vfd", silent.display().to_string()),
        ("vfd", "/bin/false".to_string()),
    ] {
        let t0 = monotonic_ns();
        let r = stack
            .request(&Request::Swap {
                bridge: bridge.into(),
                exec: Some(exec.clone()),
            })
            .unwrap();
        let Reply::Swap(r) = r else { panic!("{r:?}") };
        assert!(!r.ok, "swap of {bridge} to {exec} should fail: {r:?}");
        let stop = watch
            .wait_stop_after(t0, Duration::from_secs(5))
            .expect("safe stop after failed swap");
        println!(
            "failed swap {bridge} -> {exec}: {} ; safe stop after {:.1} ms",
            r.message,
            (stop.rx_ns - t0) as f64 / 1e6
        );
        let st = stack.status();
        assert!(!st.safety.is_armed());
        // the known-good bridge serves again (mbb kept the old one; bbm restarts it)
        stack.wait_for("bridge healthy again", Duration::from_secs(30), |s| {
            s.processes.iter().all(|p| p.state == "running") && s.active.is_empty()
        });
        arm(&stack, Duration::from_secs(30));
    }

    // re-arm is refused while the cause persists: a killed bridge stays down for the
    // 1.5 s restart backoff
    let pid = stack.pid("vfd");
    let t0 = monotonic_ns();
    signal(pid, libc::SIGKILL);
    watch
        .wait_stop_after(t0, Duration::from_secs(5))
        .expect("safe stop");
    match stack.request(&Request::Arm).unwrap() {
        Reply::Error { message } => {
            assert!(
                message.contains("re-arm refused") && message.contains("vfd"),
                "{message}"
            )
        }
        other => panic!("arm accepted while vfd is down: {other:?}"),
    }
    assert!(!stack.status().safety.is_armed());
    // the cause clears (restarted, heartbeating): still latched until the operator arms
    stack.wait_for("vfd back", Duration::from_secs(30), |s| {
        s.active.is_empty() && s.processes.iter().all(|p| p.state == "running")
    });
    std::thread::sleep(Duration::from_millis(200));
    assert!(
        !stack.status().safety.is_armed(),
        "safe stop must stay latched"
    );
    arm(&stack, Duration::from_secs(30));
    assert!(stack.status().safety.is_armed());
    stack.shutdown();
}

#[test]
fn bad_stack_configs_are_refused_naming_the_field() {
    let sup = workspace_bin("supervisor");
    let dir = tempfile::tempdir().unwrap();
    let good = stack_toml("badcfg", 300);
    let cases = [
        (
            good.replace("total_ms = 440", "total_ms = 0"),
            "budget.total_ms",
        ),
        (
            good.replace("machine = \"irrigator\"", "machine = \"combine\""),
            "stack.machine",
        ),
        (
            good.replace("transport = \"serial\"", "transport = \"usb\""),
            "process[3].transport",
        ),
        (good.replace("[budget]", "[budget]\nlatency = 3"), "latency"),
        (
            good.replace(
                "\"{instance}\", \"--role\", \"sim\"",
                "\"{instanse}\", \"--role\", \"sim\"",
            ),
            "process[0].args",
        ),
    ];
    for (i, (text, field)) in cases.iter().enumerate() {
        assert_ne!(text, &good, "case {i} did not change the file");
        let p = dir.path().join(format!("bad{i}.toml"));
        std::fs::write(&p, text).unwrap();
        for sub in ["check", "run"] {
            let out = std::process::Command::new(&sup)
                .arg(sub)
                .arg(&p)
                .args(if sub == "run" {
                    vec![
                        "--run-dir".to_string(),
                        dir.path().join("run").display().to_string(),
                    ]
                } else {
                    vec![]
                })
                .output()
                .unwrap();
            let err = String::from_utf8_lossy(&out.stderr);
            assert!(!out.status.success(), "{sub} accepted bad config {i}");
            assert!(
                err.contains(field),
                "{sub} case {i}: error does not name {field}: {err}"
            );
        }
    }
}

#[test]
fn a_second_supervisor_for_the_same_instance_is_refused_whatever_its_run_dir() {
    let (stack, _watch, instance) = up("twice", 300);
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("stack.toml");
    std::fs::write(&cfg, stack_toml(&instance, 300)).unwrap();
    let errf = dir.path().join("stderr");
    let mut second = std::process::Command::new(workspace_bin("supervisor"))
        .arg("run")
        .arg(&cfg)
        .arg("--run-dir")
        .arg(dir.path().join("other-run"))
        .stdout(std::process::Stdio::null())
        .stderr(std::fs::File::create(&errf).unwrap())
        .spawn()
        .unwrap();
    let t0 = std::time::Instant::now();
    let status = loop {
        if let Some(st) = second.try_wait().unwrap() {
            break st;
        }
        if t0.elapsed() > Duration::from_secs(20) {
            let _ = second.kill();
            let _ = second.wait();
            panic!("a second supervisor for instance {instance} kept running");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let err = std::fs::read_to_string(&errf).unwrap_or_default();
    assert!(!status.success(), "second supervisor ran: {err}");
    assert!(
        err.contains("another supervisor") && err.contains(&instance),
        "{err}"
    );
    // the first one is untouched
    assert!(
        stack
            .status()
            .processes
            .iter()
            .all(|p| p.state == "running")
    );
    stack.shutdown();
}

#[test]
fn an_unattended_run_ends_with_its_report_after_an_unanswered_safe_stop() {
    let instance = unique_instance("endstop");
    let text = stack_toml(&instance, 300).replace(
        "machine = \"irrigator\"\n",
        "machine = \"irrigator\"\nfinish_with = \"field\"\nend_after_stop_s = 1\n",
    );
    assert!(text.contains("end_after_stop_s"));
    let mut stack = Stack::start(&text);
    stack.wait_for("all processes running", Duration::from_secs(60), |s| {
        s.processes.iter().all(|p| p.state == "running")
    });
    arm(&stack, Duration::from_secs(30));
    // Armed for 2 s: no end while armed.
    std::thread::sleep(Duration::from_secs(2));
    assert!(
        stack.child.try_wait().unwrap().is_none(),
        "ended while armed"
    );
    let r = stack.request(&Request::Stop).expect("stop");
    assert!(matches!(r, Reply::Ok { .. }), "{r:?}");
    let t0 = std::time::Instant::now();
    let status = loop {
        if let Some(st) = stack.child.try_wait().unwrap() {
            break st;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "still running 30 s after the stop\n{}",
            stack.output()
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    let waited = t0.elapsed();
    let out = stack.output();
    assert!(
        !status.success(),
        "a run cut short by a safe stop exits non-zero\n{out}"
    );
    assert!(
        waited >= Duration::from_millis(900),
        "ended {waited:?} after the stop"
    );
    assert!(out.contains("end_after_stop_s"), "{out}");
    assert!(out.contains("fieldctl run report"), "no report\n{out}");
}
