//! Issue 21, items 4 and 5, on the shipped irrigator stack with the real processes
//! (`fieldsim field`, five `rtk-bridge`s, `vfd-bridge`, `fieldctl-kernel` under
//! `supervisor run`, real iceoryx2, own instance, run dir and ports per test).
//!
//! - Re-arm only on healthy inputs: after an RTK input fault (its bridge stopped with
//!   SIGSTOP for 0.7 s: its input goes stale, the machine safe-stops), `fieldctl arm`
//!   is refused naming the input and the time left of its health window, and accepted
//!   once the window has passed.
//! - True outcomes: a field ended by SIGTERM mid-course exits 143 and says so in its end
//!   file; the supervisor names it in the report's outcome line and exits 1.

use std::time::{Duration, Instant};

use fieldctl_ipc::time::monotonic_ns;
use fieldctl_tests::{SafetyWatch, Stack, arm, irrigator_stack_files, signal, unique_instance};
use supervisor::control::{Reply, Request};

/// The shipped default (`budget.health_window_ms`).
const WINDOW_S: f64 = 5.0;

#[test]
fn arm_is_refused_until_a_faulted_input_was_healthy_for_a_whole_window() {
    let instance = unique_instance("rearm");
    let (stack_toml, files) = irrigator_stack_files(&instance, 1.0, false, |f| f);
    let stack = Stack::start_with(&stack_toml, &files);
    let watch = SafetyWatch::start(&instance);
    stack.wait_for("every process running", Duration::from_secs(120), |s| {
        s.processes.iter().all(|p| p.state == "running")
    });
    arm(&stack, Duration::from_secs(60));

    // The input fault: rtk2's bridge stops for 0.7 s (under the 1 s heartbeat deadline
    // of the test stack, so it is not killed), its input rtk/tower2 goes stale.
    let pid = stack.pid("rtk2");
    let t_fault = monotonic_ns();
    signal(pid, libc::SIGSTOP);
    std::thread::sleep(Duration::from_millis(700));
    signal(pid, libc::SIGCONT);
    let t_back = Instant::now();
    let stop = watch.wait_stop_after(t_fault, Duration::from_secs(5));
    assert!(
        stop.is_some(),
        "no safe stop while rtk2 was stopped\n{}",
        stack.output()
    );

    // Arm at once and on: refused while any stop cause or readiness condition holds,
    // then for the health window, naming rtk/tower2 and the time left.
    let mut window_refusal: Option<(Instant, String)> = None;
    let accepted_at = loop {
        let reply = stack.request(&Request::Arm).unwrap();
        match reply {
            Reply::Ok { .. } => break Instant::now(),
            Reply::Error { message } => {
                if message.contains("window") && window_refusal.is_none() {
                    window_refusal = Some((Instant::now(), message));
                }
            }
            other => panic!("arm: {other:?}"),
        }
        assert!(
            t_back.elapsed() < Duration::from_secs(60),
            "never armed again\n{}",
            stack.output()
        );
        std::thread::sleep(Duration::from_millis(100));
    };
    let (refused_at, msg) = window_refusal.unwrap_or_else(|| {
        panic!(
            "re-armed {:.1} s after the fault without a health-window refusal\n{}",
            t_back.elapsed().as_secs_f64(),
            stack.output()
        )
    });
    println!("refused: {msg}");
    println!(
        "re-armed {:.2} s after rtk2 resumed ({:.2} s after the window refusal)",
        t_back.elapsed().as_secs_f64() - accepted_at.elapsed().as_secs_f64(),
        (accepted_at - refused_at).as_secs_f64()
    );
    assert!(
        msg.starts_with("arm refused: rtk/tower2 healthy for ")
            && msg.contains(&format!("of the {WINDOW_S:.1} s window, ")),
        "{msg}"
    );
    // "..., N.N s left": the refusal's time left must not be shorter than what passed
    // until arming was accepted (less the 100 ms poll)
    let left: f64 = msg
        .split(" s left")
        .next()
        .and_then(|h| h.rsplit(", ").next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no time left in {msg:?}"));
    let waited = (accepted_at - refused_at).as_secs_f64();
    assert!(
        waited + 0.15 >= left,
        "armed {waited:.2} s after a refusal with {left} s left"
    );
    // and arming came no sooner than a whole window after the input recovered
    assert!(
        (accepted_at - t_back).as_secs_f64() >= WINDOW_S - 0.15,
        "armed {:.2} s after rtk2 resumed, inside the {WINDOW_S} s window",
        (accepted_at - t_back).as_secs_f64()
    );
    assert!(stack.status().safety.is_armed());
    stack.shutdown();
}

#[test]
fn a_field_ended_by_sigterm_mid_course_is_reported_and_the_supervisor_exits_1() {
    let instance = unique_instance("fterm");
    let (stack_toml, files) = irrigator_stack_files(&instance, 5.0, false, |f| f);
    // the shipped scripted run: it ends with the field (the test helper removes that)
    let stack_toml = stack_toml.replacen("[stack]\n", "[stack]\nfinish_with = \"field\"\n", 1);
    assert!(stack_toml.contains("end_file = \"{run_dir}/field.end\""));
    let mut stack = Stack::start_with(&stack_toml, &files);
    stack.wait_for("every process running", Duration::from_secs(120), |s| {
        s.processes.iter().all(|p| p.state == "running")
    });
    arm(&stack, Duration::from_secs(60));
    stack.wait_for("the kernel running", Duration::from_secs(30), |s| {
        s.safety.is_armed() && s.kernel.as_ref().is_some_and(|k| k.mode == "Running")
    });
    signal(stack.pid("field"), libc::SIGTERM);
    let t0 = Instant::now();
    let status = loop {
        if let Some(st) = stack.child.try_wait().unwrap() {
            break st;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "the supervisor kept running without its field\n{}",
            stack.output()
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    let out = stack.output();
    assert_eq!(status.code(), Some(1), "{out}");
    let line = out
        .lines()
        .find(|l| l.starts_with("outcome: "))
        .unwrap_or_else(|| panic!("no outcome line\n{out}"));
    println!("{line}");
    assert!(
        line.starts_with("outcome: NOT COMPLETED: field exited early (signal 15, SIGTERM) at ")
            && line.ends_with(" of 3 m"),
        "{line}"
    );
    assert!(!out.contains("outcome: completed"), "{out}");
    assert!(
        out.contains("error: the run did not complete: field exited early (signal 15"),
        "{out}"
    );
    // the field's own word: interrupted, not covered, exit 143
    let end = std::fs::read_to_string(stack.run_dir.path().join("field.end")).unwrap();
    for l in [
        "ending = interrupted",
        "covered = false",
        "exit_code = 143",
        "signal = 15",
    ] {
        assert!(end.lines().any(|x| x == l), "{l:?} missing in\n{end}");
    }
    let report = std::fs::read_to_string(stack.run_dir.path().join("report.txt")).unwrap();
    assert!(report.contains(line), "{report}");
}
