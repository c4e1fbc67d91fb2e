//! Recovery after a drive bridge failed, on the shipped irrigator stack with the real
//! processes (`fieldsim field`, five `rtk-bridge`s, `vfd-bridge`, `fieldctl-kernel`
//! under `supervisor run`, K = 1, real iceoryx2).
//!
//! A `kill -9` of the vfd-bridge while armed leaves the emulated SKI600 drives with their
//! comm-loss fault (0x0012) latched by their own 1 s watchdog (the shipped
//! `comm_timeout_s = 1.0`). Arming is refused naming it and pointing at
//! `fieldctl reset-faults`; the operator's reset (safe-stopped only) clears it and the
//! machine arms and drives again. And a crashed field that is not restarted ends the run
//! with a failure instead of leaving an un-armable stack.

use std::time::{Duration, Instant};

use fieldctl_ipc::time::monotonic_ns;
use fieldctl_tests::{SafetyWatch, Stack, arm, irrigator_stack_files, signal, unique_instance};
use supervisor::control::{Reply, Request, Status};
use supervisor::safety::Cause;

/// The shipped stack as the other stack tests run it, but with the shipped drive
/// watchdog (1 s) and a restart backoff (2 s) longer than it, so a killed bridge is
/// always back only after its drives faulted.
fn files(instance: &str, field_restart: bool) -> (String, Vec<(String, String)>) {
    let (stack, mut files) = irrigator_stack_files(instance, 1.0, field_restart, |f| f);
    for (name, text) in &mut files {
        if name == "vfd-irrigator.toml" {
            *text = text.replace("comm_timeout_s = 10.0", "comm_timeout_s = 1.0");
        }
    }
    let stack = stack.replace(
        "initial_backoff_ms = 500\nmax_backoff_ms = 1000",
        "initial_backoff_ms = 2000\nmax_backoff_ms = 2000",
    );
    assert!(stack.contains("initial_backoff_ms = 2000"));
    (stack, files)
}

fn comm_loss_faults(s: &Status) -> usize {
    s.active
        .iter()
        .filter(|c| matches!(c, Cause::DriveFault { code: 0x12, .. }))
        .count()
}

/// The vfd-bridge's `DriveStatus`, read as the kernel reads it.
struct Drives {
    _node: fieldctl_ipc::ports::Node,
    sub: fieldctl_ipc::ports::Subscriber<fieldctl_ipc::DriveStatus>,
    last: Option<fieldctl_ipc::DriveStatus>,
}

impl Drives {
    fn new(instance: &str) -> Self {
        use fieldctl_ipc::ports;
        let names = fieldctl_ipc::Names::for_instance(instance).unwrap();
        let node = ports::open_node(
            &names,
            fieldctl_ipc::Role::Cli,
            "test-drives",
            iceoryx2::prelude::SignalHandlingMode::Disabled,
        )
        .unwrap();
        let sub = ports::observer(&node, &names.drive_status("rs485-0").unwrap()).unwrap();
        Drives {
            _node: node,
            sub,
            last: None,
        }
    }

    /// Armed, every drive online without a fault, and the drives turning.
    fn wait_running(&mut self, stack: &Stack, what: &str) {
        let t0 = Instant::now();
        loop {
            if let (Some(s), _) = fieldctl_ipc::ports::drain_latest(&self.sub).unwrap() {
                self.last = Some(s);
            }
            if let Some(s) = &self.last
                && stack.status().safety.is_armed()
                && s.active()
                    .iter()
                    .all(|f| f.online == 1 && f.fault_code == 0)
                && s.active().iter().any(|f| f.actual_freq_hz > 0.1)
            {
                return;
            }
            assert!(
                t0.elapsed() < Duration::from_secs(60),
                "{what}: drives not running: {:?}\n{}",
                self.last,
                stack.output()
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

/// kill -9 of the vfd-bridge while armed; returns once it is back and its drives report
/// the comm-loss fault.
fn kill_vfd_until_comm_loss(stack: &Stack, watch: &SafetyWatch, drives: &mut Drives) {
    drives.wait_running(stack, "before the kill");
    let pid = stack.pid("vfd");
    let kill_ns = monotonic_ns();
    signal(pid, libc::SIGKILL);
    watch
        .wait_stop_after(kill_ns, Duration::from_secs(5))
        .unwrap_or_else(|| panic!("no safe stop after kill -9 vfd\n{}", stack.output()));
    let st = stack.wait_for(
        "vfd back, drives reporting comm loss",
        Duration::from_secs(60),
        |s| {
            s.processes
                .iter()
                .any(|p| p.name == "vfd" && p.state == "running" && p.pid != Some(pid))
                && comm_loss_faults(s) > 0
        },
    );
    println!(
        "after kill -9 vfd: {} drives report comm-loss fault 0x0012",
        comm_loss_faults(&st)
    );
}

fn reply_text(r: &Reply) -> (bool, String) {
    match r {
        Reply::Ok { message } => (true, message.clone()),
        Reply::Error { message } => (false, message.clone()),
        other => panic!("unexpected reply {other:?}"),
    }
}

#[test]
fn comm_loss_after_a_vfd_bridge_kill_is_reset_by_the_operator_and_the_machine_rearms() {
    let instance = unique_instance("freset");
    let (stack_toml, files) = files(&instance, false);
    let stack = Stack::start_with(&stack_toml, &files);
    let watch = SafetyWatch::start(&instance);
    let mut drives = Drives::new(&instance);
    stack.wait_for("every process running", Duration::from_secs(120), |s| {
        s.processes.iter().all(|p| p.state == "running")
    });
    arm(&stack, Duration::from_secs(60));

    // reset-faults while armed: refused, the machine stays armed
    let (ok, msg) = reply_text(&stack.request(&Request::ResetFaults { arm: false }).unwrap());
    assert!(!ok && msg.contains("armed"), "{msg}");
    assert!(stack.status().safety.is_armed());

    kill_vfd_until_comm_loss(&stack, &watch, &mut drives);
    // Arming is refused for as long as anyone waits, and says what to do.
    std::thread::sleep(Duration::from_secs(2));
    let (ok, msg) = reply_text(&stack.request(&Request::Arm).unwrap());
    assert!(!ok, "armed with a faulted drive: {msg}");
    assert!(
        msg.contains("0x0012") && msg.contains("fieldctl reset-faults"),
        "{msg}"
    );
    println!("arm refused: {msg}");

    let t0 = Instant::now();
    let r = stack.request(&Request::ResetFaults { arm: false }).unwrap();
    let reply_ms = t0.elapsed().as_secs_f64() * 1e3;
    let (ok, msg) = reply_text(&r);
    assert!(ok, "reset-faults: {msg}\n{}", stack.output());
    assert!(msg.contains("0x0012"), "{msg}");
    println!("reset-faults: {msg}");
    arm(&stack, Duration::from_secs(10));
    let armed_ms = t0.elapsed().as_secs_f64() * 1e3;
    drives.wait_running(&stack, "after reset-faults");
    let running_ms = t0.elapsed().as_secs_f64() * 1e3;
    println!(
        "reset-faults -> reply (faults cleared) {reply_ms:.0} ms, -> armed {armed_ms:.0} ms, \
         -> every drive running {running_ms:.0} ms"
    );

    // The same with one command: arm --reset-faults.
    kill_vfd_until_comm_loss(&stack, &watch, &mut drives);
    let t0 = Instant::now();
    let r = stack.request(&Request::ResetFaults { arm: true }).unwrap();
    let (ok, msg) = reply_text(&r);
    assert!(
        ok && msg.ends_with("armed"),
        "arm --reset-faults: {msg}\n{}",
        stack.output()
    );
    println!(
        "arm --reset-faults -> armed {:.0} ms: {msg}",
        t0.elapsed().as_secs_f64() * 1e3
    );
    drives.wait_running(&stack, "after arm --reset-faults");
    let out = stack.shutdown();
    assert!(out.contains("fault reset 1 by operator"), "{out}");
}

#[test]
fn a_crashed_field_that_is_not_restarted_ends_the_run_with_a_failure() {
    let instance = unique_instance("fcrash");
    let (stack_toml, files) = files(&instance, false);
    assert!(!stack_toml.contains("restart = true"));
    let mut stack = Stack::start_with(&stack_toml, &files);
    stack.wait_for("every process running", Duration::from_secs(120), |s| {
        s.processes.iter().all(|p| p.state == "running")
    });
    arm(&stack, Duration::from_secs(60));
    signal(stack.pid("field"), libc::SIGKILL);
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
    println!(
        "field kill -9 -> supervisor exited after {:.1} s ({status})",
        t0.elapsed().as_secs_f64()
    );
    assert_eq!(status.code(), Some(1), "{out}");
    assert!(
        out.contains("field (simulation) exited") && out.contains("the run ends"),
        "{out}"
    );
    assert!(out.contains("RUN FAILED"), "{out}");
}
