//! Supervisor safety and hot-swap tests over real processes and real iceoryx2, with the
//! small `ipc-test-bridge` standing in for kernel, bridges and field (it speaks the real
//! ipc contract and can be told to misbehave). K = 1 and the real 440 ms budget: every
//! reaction time is measured from the kill (CLOCK_MONOTONIC) to the moment this test
//! process *received* the SafeStopped state on `safety`, i.e. what a bridge would see.

use std::time::{Duration, Instant};

use std::os::unix::fs::PermissionsExt as _;
use std::path::{Path, PathBuf};

use fieldctl_ipc::time::monotonic_ns;
use fieldctl_tests::{SafetyWatch, Stack, arm, signal, unique_instance, workspace_bin};
use supervisor::control::{Reply, Request};
use supervisor::safety::{Cause, SafetyState};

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
    let text = stack_toml(&instance, backoff_ms);
    let (stack, watch) = up_text(&instance, &text);
    (stack, watch, instance)
}

fn up_text(instance: &str, text: &str) -> (Stack, SafetyWatch) {
    let stack = Stack::start(text);
    let watch = SafetyWatch::start(instance);
    stack.wait_for("all processes running", Duration::from_secs(60), |s| {
        s.processes.iter().all(|p| p.state == "running")
    });
    arm(&stack, Duration::from_secs(30));
    (stack, watch)
}

fn chmod(p: &Path, mode: u32) {
    std::fs::set_permissions(p, std::fs::Permissions::from_mode(mode)).unwrap();
}

/// A fresh directory the exec policy trusts: under the target dir (owned by the user
/// running the tests, root or not, mode 0755 all the way up), unlike /tmp.
fn trusted_dir(tag: &str) -> PathBuf {
    let base = Path::new(env!("CARGO_TARGET_TMPDIR")).join("swap-execs");
    std::fs::create_dir_all(&base).unwrap();
    chmod(&base, 0o755);
    let d = std::fs::canonicalize(&base)
        .unwrap()
        .join(unique_instance(tag));
    std::fs::create_dir(&d).unwrap();
    chmod(&d, 0o755);
    d
}

fn script(dir: &Path, name: &str, body: &str, mode: u32) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, body).unwrap();
    chmod(&p, mode);
    p
}

/// The latched cause, if safe-stopped.
fn latched(stack: &Stack) -> Option<Cause> {
    match stack.status().safety {
        SafetyState::SafeStopped { cause, .. } => Some(cause),
        SafetyState::Armed { .. } => None,
    }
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
        let r = stack.swap_ok(bridge, i);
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
    let instance = unique_instance("fail");
    let dir = trusted_dir("fail");
    let text = format!(
        "{}\n[swap]\nexec_dirs = [\"{}\", \"/usr/bin\", \"/bin\"]\n",
        stack_toml(&instance, 1500),
        dir.display()
    );
    let (stack, watch) = up_text(&instance, &text);
    // a replacement that runs but never heartbeats nor publishes
    let silent = script(&dir, "silent-bridge", "#!/bin/sh\nexec sleep 30\n", 0o755);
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
        // the cause says what happened, measured, and the status shows that same text
        // (a break-before-make swap may latch the input's staleness first)
        let failed = format!("hot swap of {bridge} failed: {}", r.message);
        match &st.safety {
            SafetyState::SafeStopped {
                cause: c @ Cause::SwapFailed { .. },
                ..
            } => assert_eq!(c.to_string(), failed),
            other => assert!(exec != "/bin/false", "{other:?}"),
        }
        for c in &st.active {
            assert!(!c.to_string().contains("not healthy in time"), "{c}");
        }
        assert!(
            stack
                .output()
                .contains(&format!("swap of {bridge} failed: {}", r.message)),
            "{}",
            stack.output()
        );
        if exec == "/bin/false" {
            // exits at once: "replacement exited with status 1 after N ms"
            let rest = r
                .message
                .strip_prefix("replacement exited with status 1 after ")
                .and_then(|m| m.strip_suffix(" ms"))
                .unwrap_or_else(|| panic!("{}", r.message));
            let ms: f64 = rest.parse().unwrap();
            assert!(ms < 1000.0, "{}", r.message);
            assert_eq!(r.exec.as_deref(), Some("/usr/bin/false"));
        } else {
            assert!(
                r.message
                    .starts_with("replacement sent no healthy heartbeat in "),
                "{}",
                r.message
            );
        }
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
    // the 1.5 s backoff is longer than the 220 ms return window: the stop is at once,
    // and its figure is the measured time since vfd's last heartbeat (50 ms period),
    // not the window
    match latched(&stack) {
        Some(Cause::ProcessDown { process, down_ms }) => {
            assert_eq!(process, "vfd");
            assert!(down_ms < 200, "down_ms {down_ms}: the window, not measured");
            println!("kill -9 vfd: latched 'process vfd down for {down_ms} ms'");
        }
        other => panic!("{other:?}"),
    }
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
            good.replace("total_ms = 440", "total_ms = 440.5"),
            "`budget.total_ms`: 440.5 must be a whole number of ms",
        ),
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

#[test]
fn swap_exec_outside_the_policy_is_refused_and_an_accepted_one_is_logged_with_its_sha256() {
    let instance = unique_instance("xpol");
    let dir = trusted_dir("xpol");
    let text = format!(
        "{}\n[swap]\nexec_dirs = [\"{}\"]\n",
        stack_toml(&instance, 300),
        dir.display()
    );
    let (stack, watch) = up_text(&instance, &text);
    let before = stack.pid("rtk0");
    let from = watch.events().len();
    let marker = dir.join("evil.ran");
    let evil = format!("#!/bin/sh\ntouch {}\nexit 0\n", marker.display());
    // a script in a world-writable directory (what ran as root in the run dir)
    let tmp = tempfile::tempdir().unwrap();
    chmod(tmp.path(), 0o755);
    let in_tmp = script(tmp.path(), "evil", &evil, 0o755);
    // inside exec_dirs, but in a directory anyone may write
    let open = dir.join("open");
    std::fs::create_dir(&open).unwrap();
    chmod(&open, 0o777);
    let in_open = script(&open, "evil", &evil, 0o755);
    let group_writable = script(&dir, "gw", &evil, 0o775);
    let plain = script(&dir, "plain", &evil, 0o644);
    let cases = [
        (in_tmp.clone(), "not in [swap] exec_dirs".to_string()),
        (
            in_open,
            format!(
                "directory {} is writable by group and others (mode 0777)",
                open.display()
            ),
        ),
        (
            group_writable,
            "is writable by group (mode 0775)".to_string(),
        ),
        (
            plain.clone(),
            format!("exec {}: not executable (mode 0644)", plain.display()),
        ),
        (
            dir.clone(),
            format!("exec {}: is a directory", dir.display()),
        ),
        (dir.join("missing"), "not found".to_string()),
    ];
    for (exec, why) in &cases {
        let r = stack
            .request(&Request::Swap {
                bridge: "rtk0".into(),
                exec: Some(exec.display().to_string()),
            })
            .unwrap();
        let Reply::Error { message } = r else {
            panic!("swap to {} not refused: {r:?}", exec.display())
        };
        assert!(
            message.starts_with("swap rtk0 refused: exec ") && message.contains(why.as_str()),
            "{}: {message}",
            exec.display()
        );
        println!("refused: {message}");
    }
    let out = stack.output();
    assert!(
        out.contains("swap rtk0 refused (requested by uid "),
        "refusals are logged\n{out}"
    );
    // nothing ran, the old bridge serves on, the machine stayed armed
    assert!(!marker.exists(), "a refused binary ran");
    let st = stack.status();
    assert_eq!(stack.pid("rtk0"), before);
    assert!(st.processes.iter().all(|p| p.state == "running"), "{st:?}");
    assert!(st.safety.is_armed(), "{:?}", st.safety);
    assert!(watch.events()[from..].iter().all(|e| e.armed));

    // a binary from exec_dirs, root/own-uid owned and not writable: swapped, path and
    // SHA-256 logged and reported
    let good = script(
        &dir,
        "rtk-bridge-v2",
        &format!("#!/bin/sh\nexec {} \"$@\"\n", bridge()),
        0o755,
    );
    let sha = supervisor::exec_policy::sha256_file(&good).unwrap();
    let r = stack
        .request(&Request::Swap {
            bridge: "rtk0".into(),
            exec: Some(good.display().to_string()),
        })
        .unwrap();
    let Reply::Swap(r) = r else {
        panic!("{r:?}\n{}", stack.output())
    };
    assert!(r.ok, "{r:?}\n{}", stack.output());
    assert_eq!(r.exec.as_deref(), Some(good.display().to_string().as_str()));
    assert_eq!(r.sha256.as_deref(), Some(sha.as_str()));
    let line = format!(
        "swap rtk0: exec {} sha256 {sha} (requested by uid ",
        good.display()
    );
    assert!(stack.output().contains(&line), "{line}\n{}", stack.output());
    let st = stack.status();
    let p = st.processes.iter().find(|p| p.name == "rtk0").unwrap();
    assert_eq!(p.exec, good.display().to_string());
    assert_ne!(p.pid, Some(before));
    assert!(st.safety.is_armed());
    println!("accepted: {line}...");
    stack.shutdown();
}

#[test]
fn a_hung_bridge_is_killed_with_sigkill_alone_and_never_resumes() {
    let instance = unique_instance("hung");
    // rtk0 marks a SIGCONT; it runs SCHED_FIFO on CPU 0 and the supervisor's loop is
    // pinned there too, so a SIGCONT before the SIGKILL would let it run at once
    let text = stack_toml(&instance, 300).replace(
        "\"--data\", \"rtk/tower0\"]",
        "\"--data\", \"rtk/tower0\", \"--resume-marker\", \"{run_dir}/{name}.resumed\", \"--rt-cpu\", \"0\"]",
    );
    assert!(text.contains("--resume-marker"));
    let (stack, watch) = up_text(&instance, &text);
    // SAFETY: sched_setaffinity on our own child (its main thread runs the loop).
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_SET(0, &mut set);
        libc::sched_setaffinity(
            stack.child.id() as libc::pid_t,
            std::mem::size_of::<libc::cpu_set_t>(),
            &set,
        );
    }
    let pid = stack.pid("rtk0");
    let t0 = monotonic_ns();
    signal(pid, libc::SIGSTOP);
    let stop = watch
        .wait_stop_after(t0, Duration::from_secs(5))
        .expect("safe stop after SIGSTOP");
    let ms = (stop.rx_ns - t0) as f64 / 1e6;
    stack.wait_for("rtk0 restarted", Duration::from_secs(30), |s| {
        s.processes
            .iter()
            .any(|p| p.name == "rtk0" && p.state == "running" && p.pid != Some(pid))
    });
    let marker = stack.run_dir.path().join("rtk0.resumed");
    assert!(
        !marker.exists(),
        "the stopped bridge was resumed (SIGCONT) before it was killed\n{}",
        stack.output()
    );
    let out = stack.output();
    assert!(
        out.contains(&format!("killing pid {pid} (SIGKILL)"))
            && out.contains("rtk0 exited (signal 9)"),
        "{out}"
    );
    // the stop's figure is the time since its last heartbeat (deadline 250 ms)
    match latched(&stack) {
        Some(Cause::ProcessDown { process, down_ms }) => {
            assert_eq!(process, "rtk0");
            assert!((250..450).contains(&down_ms), "down_ms {down_ms}");
            println!(
                "SIGSTOP rtk0: safe stop received after {ms:.1} ms, latched 'process rtk0 down for {down_ms} ms', killed by SIGKILL alone, no resume"
            );
        }
        other => panic!("{other:?}"),
    }
    stack.shutdown();
}

#[test]
fn check_and_run_refuse_bad_execs_and_run_starts_nothing() {
    let sup = workspace_bin("supervisor");
    let dir = trusted_dir("badexec");
    let marker = dir.join("field.started");
    // the first process would leave a marker if it were ever started
    let first = script(
        &dir,
        "field-wrapper",
        &format!(
            "#!/bin/sh\ntouch {}\nexec {} \"$@\"\n",
            marker.display(),
            bridge()
        ),
        0o755,
    );
    let plain = script(&dir, "plain", "#!/bin/sh\n", 0o644);
    let b = bridge();
    for (exec, why) in [
        (
            dir.clone(),
            format!("process vfd: exec {}: is a directory", dir.display()),
        ),
        (
            plain.clone(),
            format!(
                "process vfd: exec {}: not executable (mode 0644)",
                plain.display()
            ),
        ),
        (
            dir.join("missing"),
            format!(
                "process vfd: exec {}: not found",
                dir.join("missing").display()
            ),
        ),
    ] {
        let text = stack_toml(&unique_instance("badexec"), 300);
        // the vfd process (the last one) gets the bad exec, the field (first) the wrapper
        let (head, tail) = text.split_at(text.find("name = \"vfd\"").unwrap());
        let text = format!(
            "{}{}",
            head.replacen(
                &format!("exec = \"{b}\""),
                &format!("exec = \"{}\"", first.display()),
                1
            ),
            tail.replacen(
                &format!("exec = \"{b}\""),
                &format!("exec = \"{}\"", exec.display()),
                1
            )
        );
        let cfg = dir.join("stack.toml");
        std::fs::write(&cfg, &text).unwrap();
        for sub in ["check", "run"] {
            let mut cmd = std::process::Command::new(&sup);
            cmd.arg(sub).arg(&cfg);
            if sub == "run" {
                cmd.arg("--run-dir").arg(dir.join("run"));
            }
            let out = cmd.output().unwrap();
            let err = String::from_utf8_lossy(&out.stderr);
            assert!(!out.status.success(), "{sub} accepted {}", exec.display());
            assert!(err.contains(&why), "{sub}: {err}");
            assert!(
                !err.contains("Permission denied"),
                "{sub}: a directory is not a permission problem: {err}"
            );
            println!("{sub}: {}", err.trim());
        }
        assert!(!marker.exists(), "run started a process before refusing");
    }
}
