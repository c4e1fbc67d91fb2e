//! The 440 ms budget counted from the GNSS measurement epoch, on the real irrigator
//! stack (K = 1): `fieldsim field` injects the faults into the receivers' links and
//! clocks, five real `rtk-bridge`s, the `vfd-bridge`, the kernel and `supervisor run`
//! do the rest. Every fault must end in a safe stop no later than one kernel period
//! after the newest fix of the faulted tower grew older than the budget, and no
//! command that runs a drive may be computed from a fix older than the budget.
//!
//! The deadline is taken from what this process saw: it subscribes to the towers' RTK
//! samples (their `epoch_mono_ns`) and to the safety state, on the same host clock.
//! The two tests share the machine's two cores, so they run one after the other.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use fieldctl_ipc::time::monotonic_ns;
use fieldctl_ipc::{DriveCommand, Names, Role, RtkSample, ports};
use fieldctl_tests::{SafetyWatch, Stack, arm, irrigator_stack_files, unique_instance};
use iceoryx2::prelude::SignalHandlingMode;
use supervisor::control::{Reply, Request};

const BUDGET_NS: u64 = 440_000_000;
/// The kernel's period (100 Hz).
const PERIOD_NS: u64 = 10_000_000;
/// What this test adds on top: its own 0.5 ms polling of two topics, and the debug
/// supervisor's tick on a 2-core machine running ten processes.
const OBSERVER_SLACK_NS: u64 = 15_000_000;

static SERIAL: Mutex<()> = Mutex::new(());

/// Newest epoch per tower as this process received them, and every run command's age.
struct Observer {
    /// (receive time here, tower, epoch)
    fixes: Arc<Mutex<Vec<(u64, u8, u64)>>>,
    /// Commands that ran a drive from data older than the budget: (seq, age ns).
    stale_runs: Arc<Mutex<Vec<(u64, u64)>>>,
    run_commands: Arc<Mutex<u64>>,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Observer {
    fn start(instance: &str, towers: u8) -> Self {
        let fixes = Arc::new(Mutex::new(Vec::new()));
        let stale_runs = Arc::new(Mutex::new(Vec::new()));
        let run_commands = Arc::new(Mutex::new(0u64));
        let stop = Arc::new(AtomicBool::new(false));
        let (f2, s2, r2, stop2) = (
            fixes.clone(),
            stale_runs.clone(),
            run_commands.clone(),
            stop.clone(),
        );
        let instance = instance.to_string();
        let (tx, rx) = std::sync::mpsc::channel();
        let thread = std::thread::spawn(move || {
            let names = Names::for_instance(&instance).expect("instance");
            let node = ports::open_node(
                &names,
                Role::Cli,
                "test-budget",
                SignalHandlingMode::Disabled,
            )
            .expect("node");
            let subs: Vec<_> = (0..towers)
                .map(|t| ports::observer(&node, &names.rtk_tower(usize::from(t))).expect("rtk sub"))
                .collect();
            let cmd = ports::observer(&node, &names.drive_cmd("rs485-0").expect("bus name"))
                .expect("cmd sub");
            let _ = tx.send(());
            while !stop2.load(Ordering::Relaxed) {
                for (t, sub) in subs.iter().enumerate() {
                    while let Ok(Some(s)) = sub.receive() {
                        let now = monotonic_ns();
                        let s: RtkSample = *s.payload();
                        if let Some(e) = s.epoch_ns() {
                            f2.lock().unwrap().push((now, t as u8, e));
                        }
                    }
                }
                while let Ok(Some(c)) = cmd.receive() {
                    let c: DriveCommand = *c.payload();
                    for d in c.active().iter().filter(|d| d.run == 1) {
                        *r2.lock().unwrap() += 1;
                        let age = c.issued_mono_ns.saturating_sub(d.source_mono_ns);
                        if d.source_mono_ns == 0 || age > BUDGET_NS {
                            s2.lock().unwrap().push((c.seq, age));
                        }
                    }
                }
                std::thread::sleep(Duration::from_micros(500));
            }
        });
        let _ = rx.recv_timeout(Duration::from_secs(30));
        Self {
            fixes,
            stale_runs,
            run_commands,
            stop,
            thread: Some(thread),
        }
    }

    /// Newest epoch of `tower` among the fixes received here before `before_ns`.
    fn newest_epoch(&self, tower: u8, before_ns: u64) -> Option<u64> {
        self.fixes
            .lock()
            .unwrap()
            .iter()
            .filter(|(rx, t, _)| *t == tower && *rx < before_ns)
            .map(|(_, _, e)| *e)
            .max()
    }
}

impl Drop for Observer {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The field's clock file: plant time `t` happens at `mono_ns_t0 + t / K`.
fn field_t0(stack: &Stack) -> u64 {
    let path = stack.run_dir.path().join("field.clock");
    let t0 = Instant::now();
    loop {
        if let Ok(text) = std::fs::read_to_string(&path)
            && let Some(v) = text
                .lines()
                .filter_map(|l| l.split_once('='))
                .find(|(k, _)| k.trim() == "mono_ns_t0")
                .and_then(|(_, v)| v.trim().parse().ok())
        {
            return v;
        }
        assert!(t0.elapsed() < Duration::from_secs(120), "no field.clock");
        std::thread::sleep(Duration::from_millis(50));
    }
}

struct Fault {
    what: &'static str,
    tower: u8,
    at_s: f64,
    toml: String,
}

fn faults() -> Vec<Fault> {
    let f = |what, tower, at_s: f64, body: &str| Fault {
        what,
        tower,
        at_s,
        toml: format!("\n[[fault]]\ntower = {tower}\nat_s = {at_s}\n{body}\n"),
    };
    vec![
        f(
            "steady link delay 600 ms",
            1,
            60.0,
            "kind = \"delay\"\ndelay_ms = 600\nduration_s = 5",
        ),
        f(
            "3 s link outage, then the DTU flushes its buffer",
            2,
            85.0,
            "kind = \"outage\"\nduration_s = 3",
        ),
        f(
            "receiver clock goes back 3 s (for 1 s)",
            3,
            110.0,
            "kind = \"clock-step\"\nstep_ms = -3000\nduration_s = 1",
        ),
        f(
            "receiver clock jumps 5 s ahead (for 2 s)",
            4,
            135.0,
            "kind = \"clock-step\"\nstep_ms = 5000\nduration_s = 2",
        ),
    ]
}

#[test]
fn real_stack_link_and_clock_faults_stop_within_budget_plus_one_period() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let faults = faults();
    let extra: String = faults.iter().map(|f| f.toml.clone()).collect();
    let instance = unique_instance("budget");
    let (stack_toml, files) = irrigator_stack_files(&instance, 1.0, false, |f| f + &extra);
    let stack = Stack::start_with(&stack_toml, &files);
    let watch = SafetyWatch::start(&instance);
    let obs = Observer::start(&instance, 5);
    stack.wait_for("every process running", Duration::from_secs(120), |s| {
        s.processes.iter().all(|p| p.state == "running")
    });
    let t0 = field_t0(&stack);
    let at_ns = |s: f64| t0 + (s * 1e9) as u64;
    arm(&stack, Duration::from_secs(40));
    let mut armed_at = monotonic_ns();
    assert!(
        armed_at < at_ns(faults[0].at_s) - 2_000_000_000,
        "the stack armed only {:.1} s after the field started; the first fault is at {} s",
        (armed_at - t0) as f64 / 1e9,
        faults[0].at_s
    );
    let mut report = HashMap::new();
    for f in &faults {
        let fault_ns = at_ns(f.at_s);
        let seen_before = watch.events().len();
        let stop = watch
            .wait_stop_after(
                armed_at,
                Duration::from_nanos(fault_ns.saturating_sub(monotonic_ns()))
                    + Duration::from_secs(10),
            )
            .unwrap_or_else(|| panic!("{}: no safe stop\n{}", f.what, stack.output()));
        assert!(
            stop.rx_ns >= fault_ns,
            "{}: false safe stop {:.3} s before the fault (events {:?})\n{}",
            f.what,
            (fault_ns - stop.rx_ns) as f64 / 1e9,
            &watch.events()[seen_before..],
            stack.output()
        );
        let newest = obs
            .newest_epoch(f.tower, stop.rx_ns)
            .expect("fixes of the faulted tower");
        let deadline = newest + BUDGET_NS + PERIOD_NS;
        let late_ms = stop.rx_ns as f64 / 1e6 - deadline as f64 / 1e6;
        let after_budget_ms = (stop.rx_ns - newest) as f64 / 1e6 - 440.0;
        println!(
            "{}: safe stop {:.1} ms after the newest fix of tower {} passed the budget \
             (limit: one period, 10 ms; {:.1} ms after the fault began)",
            f.what,
            after_budget_ms,
            f.tower,
            (stop.rx_ns - fault_ns) as f64 / 1e6
        );
        assert!(
            stop.rx_ns <= deadline + OBSERVER_SLACK_NS,
            "{}: safe stop {late_ms:.1} ms after budget + one period\n{}",
            f.what,
            stack.output()
        );
        report.insert(f.what, after_budget_ms);
        // Latched: nothing re-arms by itself while the fault lasts and after it.
        std::thread::sleep(Duration::from_secs(6));
        assert!(!watch.armed(), "{}: re-armed without an operator", f.what);
        // The fault is over: the operator re-arms.
        arm(&stack, Duration::from_secs(15));
        armed_at = monotonic_ns();
    }
    let stale = obs.stale_runs.lock().unwrap().clone();
    let runs = *obs.run_commands.lock().unwrap();
    assert!(runs > 100, "the drives never ran ({runs} run setpoints)");
    assert!(
        stale.is_empty(),
        "{} of {runs} run setpoints were computed from data older than the budget: {:?}",
        stale.len(),
        &stale[..stale.len().min(10)]
    );
    let st = stack.status();
    let refused: u64 = st.inputs.iter().map(|i| i.errors).sum();
    println!("input errors counted by the supervisor: {refused}; {runs} run setpoints, none stale");
    stack.shutdown();
}

#[test]
fn real_stack_with_a_link_delay_of_1_5_s_never_arms() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let instance = unique_instance("slowlink");
    let (stack_toml, files) = irrigator_stack_files(&instance, 1.0, false, |f| {
        assert!(f.contains("sensor_delay_ms = [80, 250]"));
        f.replace(
            "sensor_delay_ms = [80, 250]",
            "sensor_delay_ms = [1500, 1600]",
        )
    });
    let stack = Stack::start_with(&stack_toml, &files);
    let watch = SafetyWatch::start(&instance);
    stack.wait_for("every process running", Duration::from_secs(120), |s| {
        s.processes.iter().all(|p| p.state == "running")
    });
    // Fixes flow (late): give them time to arrive, then keep asking to arm.
    std::thread::sleep(Duration::from_secs(3));
    let t0 = Instant::now();
    let mut refusals = 0;
    let mut last = String::new();
    while t0.elapsed() < Duration::from_secs(10) {
        match stack.request(&Request::Arm) {
            Ok(Reply::Ok { message }) => {
                panic!("armed with a 1.5 s link: {message}\n{}", stack.output())
            }
            Ok(Reply::Error { message }) => {
                refusals += 1;
                last = message;
            }
            other => panic!("arm: {other:?}\n{}", stack.output()),
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    assert!(refusals > 10);
    assert!(
        !watch.events().iter().any(|e| e.armed),
        "the safety state went Armed"
    );
    let st = stack.status();
    let ages: Vec<u64> = st.inputs.iter().filter_map(|i| i.age_ms).collect();
    println!("arm refused {refusals} times: {last}; input ages {ages:?} ms");
    assert!(
        st.inputs
            .iter()
            .filter(|i| i.name.starts_with("rtk"))
            .all(|i| i.age_ms.is_some_and(|a| a >= 1400)),
        "RTK ages are counted from the epoch: {:?}",
        st.inputs
    );
    stack.shutdown();
}

/// The supervisor, the only safety publisher, stops (SIGSTOP) while the machine runs:
/// the kernel and the vfd-bridge each stop by themselves once the safety state they
/// hold is older than their limit (400 ms, inside the budget).
#[test]
fn real_stack_silent_safety_publisher_stops_kernel_and_vfd_bridge_by_themselves() {
    use fieldctl_ipc::{Heartbeat, SafetyState, health};
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let instance = unique_instance("silent");
    let (stack_toml, files) = irrigator_stack_files(&instance, 1.0, false, |f| f);
    let stack = Stack::start_with(&stack_toml, &files);
    stack.wait_for("every process running", Duration::from_secs(120), |s| {
        s.processes.iter().all(|p| p.state == "running")
    });
    let names = Names::for_instance(&instance).unwrap();
    let node = ports::open_node(
        &names,
        Role::Cli,
        "test-silent",
        SignalHandlingMode::Disabled,
    )
    .unwrap();
    let safety = ports::observer(&node, &names.safety()).unwrap();
    let cmd = ports::observer(&node, &names.drive_cmd("rs485-0").unwrap()).unwrap();
    let hb = ports::observer(&node, &names.heartbeat(Role::VfdBridge, "rs485-0").unwrap()).unwrap();
    arm(&stack, Duration::from_secs(40));
    // Drive a while, then silence the supervisor.
    let t_run = Instant::now();
    let mut running = false;
    while t_run.elapsed() < Duration::from_secs(20) && !running {
        while let Ok(Some(c)) = cmd.receive() {
            let c: DriveCommand = *c.payload();
            running |= c.active().iter().any(|d| d.run == 1);
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    assert!(running, "the drives never ran\n{}", stack.output());
    std::thread::sleep(Duration::from_secs(3));
    let sup = stack.child.id();
    fieldctl_tests::signal(sup, libc::SIGSTOP);
    let mut last_safety = 0u64;
    let mut kernel_stop = None;
    let mut bridge_stale = None;
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(5) && (kernel_stop.is_none() || bridge_stale.is_none())
    {
        let now = monotonic_ns();
        while let Ok(Some(s)) = safety.receive() {
            let s: SafetyState = *s.payload();
            if s.is_armed() {
                // the supervisor's issue stamp, which both limits count from
                last_safety = last_safety.max(s.issued_mono_ns);
            }
        }
        while let Ok(Some(c)) = cmd.receive() {
            let c: DriveCommand = *c.payload();
            if kernel_stop.is_none() && c.active().iter().all(|d| d.run == 0) {
                kernel_stop = Some(now);
            }
        }
        while let Ok(Some(h)) = hb.receive() {
            let h: Heartbeat = *h.payload();
            if bridge_stale.is_none() && h.health & health::STALE_INPUT != 0 {
                bridge_stale = Some(now);
            }
        }
        std::thread::sleep(Duration::from_micros(500));
    }
    fieldctl_tests::signal(sup, libc::SIGCONT);
    assert!(last_safety > 0, "no safety sample seen before the stop");
    let k = kernel_stop.expect("the kernel never commanded a stop");
    let b = bridge_stale.expect("the vfd-bridge never flagged the stale safety state");
    let ms = |t: u64| (t.saturating_sub(last_safety)) as f64 / 1e6;
    println!(
        "silent safety publisher: kernel stop commands {:.1} ms, vfd-bridge stale flag {:.1} ms \
         after the last safety sample was issued (limit 400 ms; budget 440 ms)",
        ms(k),
        ms(b)
    );
    // the kernel's stop within its limit + one period; the bridge's heartbeat flag comes
    // with its next heartbeat (every 50 ms), after it already acts as SafeStopped
    assert!(ms(k) <= 440.0 + 10.0 + 15.0, "kernel {:.1} ms", ms(k));
    assert!(ms(b) <= 440.0 + 50.0 + 15.0, "vfd-bridge {:.1} ms", ms(b));
    assert!(ms(k) >= 399.0 && ms(b) >= 399.0, "stopped before the limit");
    // The supervisor resumes: the machine stays stopped until an operator re-arms.
    std::thread::sleep(Duration::from_secs(2));
    let st = stack.status();
    assert!(
        !matches!(st.safety, supervisor::safety::SafetyState::Armed { .. }),
        "armed again after the silence: {:?}",
        st.safety
    );
    stack.shutdown();
}

/// Every drive acknowledgement the vfd-bridge published, as this process saw them.
#[derive(Default)]
struct AckLog {
    /// (drive id, ack ns, source ns, run) of each new acknowledgement.
    acks: Vec<(u8, u64, u64, bool)>,
    /// Newest `late_setpoints` / `late_acks` of the status, and the most `late_acks` seen.
    late_setpoints: u32,
    late_acks_max: u32,
}

/// Collects every new acknowledgement of `drive/rs485-0/status` until `stop`.
fn watch_acks(
    instance: &str,
    stop: Arc<AtomicBool>,
) -> (Arc<Mutex<AckLog>>, std::thread::JoinHandle<()>) {
    let log = Arc::new(Mutex::new(AckLog::default()));
    let (log2, instance) = (log.clone(), instance.to_string());
    let (tx, rx) = std::sync::mpsc::channel();
    let h = std::thread::spawn(move || {
        let names = Names::for_instance(&instance).expect("instance");
        let node = ports::open_node(&names, Role::Cli, "test-acks", SignalHandlingMode::Disabled)
            .expect("node");
        let sub = ports::observer::<fieldctl_ipc::DriveStatus>(
            &node,
            &names.drive_status("rs485-0").expect("bus name"),
        )
        .expect("status sub");
        let _ = tx.send(());
        let mut last = HashMap::new();
        while !stop.load(Ordering::Relaxed) {
            while let Ok(Some(s)) = sub.receive() {
                let st = *s.payload();
                let mut l = log2.lock().unwrap();
                l.late_setpoints = st.late_setpoints;
                l.late_acks_max = l.late_acks_max.max(st.late_acks);
                for f in st.active() {
                    if f.ack_mono_ns != 0
                        && last.insert(f.drive_id, f.ack_mono_ns) != Some(f.ack_mono_ns)
                    {
                        l.acks.push((
                            f.drive_id,
                            f.ack_mono_ns,
                            f.acked_source_mono_ns,
                            f.acked_run == 1,
                        ));
                    }
                }
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    });
    let _ = rx.recv_timeout(Duration::from_secs(30));
    (log, h)
}

/// Issue 21: a steady DTU delay inside the budget (0.30 s, where main stopped on a run
/// write acknowledged 467 ms after its epoch, and 0.40 s, near the budget) with the
/// age check at the last point: no run write is acknowledged later than the budget
/// after its epoch; the stack either keeps running or stops cleanly (latched, every
/// drive's last write a stop).
#[test]
fn real_stack_with_a_steady_link_delay_inside_the_budget_never_acks_a_late_run() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    for delay_ms in [300, 400] {
        let instance = unique_instance(&format!("steady{delay_ms}"));
        let (stack_toml, files) = irrigator_stack_files(&instance, 1.0, false, |f| {
            assert!(f.contains("sensor_delay_ms = [80, 250]"));
            f.replace(
                "sensor_delay_ms = [80, 250]",
                &format!("sensor_delay_ms = [{delay_ms}, {delay_ms}]"),
            )
        });
        let stack = Stack::start_with(&stack_toml, &files);
        let watch = SafetyWatch::start(&instance);
        let stop = Arc::new(AtomicBool::new(false));
        let (log, h) = watch_acks(&instance, stop.clone());
        stack.wait_for("every process running", Duration::from_secs(120), |s| {
            s.processes.iter().all(|p| p.state == "running")
        });
        // the last refusal, if arming never succeeded (inputs that never deliver at
        // their health thresholds are refused by name: a clean "stopped")
        let mut refusal = String::new();
        let armed = {
            let t0 = Instant::now();
            loop {
                match stack.request(&Request::Arm) {
                    Ok(Reply::Ok { .. }) => break true,
                    other if t0.elapsed() > Duration::from_secs(40) => {
                        refusal = format!("{other:?}");
                        break false;
                    }
                    _ => std::thread::sleep(Duration::from_millis(50)),
                }
            }
        };
        let armed_at = monotonic_ns();
        std::thread::sleep(Duration::from_secs(30));
        let stopped = watch.stop_after(armed_at);
        if stopped.is_some() {
            // a clean stop: latched, and every drive's last write is a stop
            std::thread::sleep(Duration::from_secs(2));
            assert!(!watch.armed(), "{delay_ms} ms: re-armed by itself");
        }
        stop.store(true, Ordering::Relaxed);
        h.join().unwrap();
        let st = stack.status();
        let l = log.lock().unwrap();
        let runs: Vec<u64> = l
            .acks
            .iter()
            .filter(|a| a.3 && a.2 != 0)
            .map(|a| a.1.saturating_sub(a.2))
            .collect();
        let worst = runs.iter().copied().max().unwrap_or(0);
        let late: Vec<u64> = runs.iter().copied().filter(|&x| x > BUDGET_NS).collect();
        println!(
            "DTU {delay_ms} ms: armed {armed}, {} run acks (worst {:.1} ms after the epoch), \
             {} stop acks, {} setpoints refused at the last point, late acks {}; {}",
            runs.len(),
            worst as f64 / 1e6,
            l.acks.iter().filter(|a| !a.3).count(),
            l.late_setpoints,
            l.late_acks_max,
            match &stopped {
                Some(_) => format!("stopped: {:?}", st.safety),
                None => "running to the end".into(),
            }
        );
        assert!(
            late.is_empty() && l.late_acks_max == 0,
            "{delay_ms} ms: {} run writes acknowledged over the budget: {:?} ms",
            late.len(),
            late.iter().map(|x| x / 1_000_000).collect::<Vec<_>>()
        );
        if stopped.is_some() {
            let mut last = HashMap::new();
            for a in l.acks.iter() {
                last.insert(a.0, a.3);
            }
            assert!(
                last.values().all(|run| !run),
                "{delay_ms} ms: stopped, but a drive's last acknowledged write is a run: {last:?}"
            );
        } else if !armed {
            // never armed: arm was refused naming an input, and no drive ever ran
            println!("DTU {delay_ms} ms: arm refused: {refusal}");
            assert!(
                refusal.contains("arm refused") || refusal.contains("refused"),
                "{delay_ms} ms: not armed, but not refused either: {refusal}\n{}",
                stack.output()
            );
            assert!(
                runs.is_empty(),
                "{delay_ms} ms: never armed, yet {} run writes",
                runs.len()
            );
        } else {
            assert!(
                watch.armed(),
                "{delay_ms} ms: neither running nor stopped\n{}",
                stack.output()
            );
            assert!(
                !runs.is_empty(),
                "{delay_ms} ms: armed, but the drives never ran"
            );
        }
        drop(l);
        stack.shutdown();
    }
}
