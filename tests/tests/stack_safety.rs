//! One authority for the safety state, on the shipped irrigator stack at K = 1 (real
//! `supervisor run`, field, rtk-bridges, vfd-bridge and kernel, real iceoryx2).
//!
//! The intruder is this test process: same user as the stack, it opens a publisher on
//! the instance's `safety` service and publishes states the supervisor never issued.
//! It cannot sign them (the supervisor's key never leaves the supervisor), so every
//! consumer refuses them; the supervisor names the second publisher and stops.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use fieldctl_ipc::time::monotonic_ns;
use fieldctl_ipc::{
    DriveCommand, DriveStatus, Names, Role, SafetyMode, SafetyState, StopReason, ports,
};
use fieldctl_tests::{Stack, arm, irrigator_stack_files, unique_instance};
use iceoryx2::prelude::SignalHandlingMode;
use supervisor::control::{Reply, Request};
use supervisor::safety::{Cause, SafetyState as Latched};

/// What the drive bus carried, seen from outside: the drives' actual output and the
/// epochs of the kernel's commands.
struct BusWatch {
    /// (receive ns, highest actual output frequency of any drive, Hz)
    freq: Arc<Mutex<Vec<(u64, f32)>>>,
    /// Highest `safety_epoch` of a command that asked a drive to run.
    max_run_epoch: Arc<Mutex<u64>>,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl BusWatch {
    fn start(instance: &str) -> BusWatch {
        let freq = Arc::new(Mutex::new(Vec::new()));
        let max_run_epoch = Arc::new(Mutex::new(0));
        let stop = Arc::new(AtomicBool::new(false));
        let (f, m, s) = (freq.clone(), max_run_epoch.clone(), stop.clone());
        let instance = instance.to_string();
        let thread = std::thread::spawn(move || {
            let names = Names::for_instance(&instance).unwrap();
            let node = ports::open_node(
                &names,
                Role::Bench,
                "buswatch",
                SignalHandlingMode::Disabled,
            )
            .unwrap();
            let st = ports::observer::<DriveStatus>(&node, &names.drive_status("rs485-0").unwrap())
                .unwrap();
            let cmd = ports::observer::<DriveCommand>(&node, &names.drive_cmd("rs485-0").unwrap())
                .unwrap();
            while !s.load(Ordering::Relaxed) {
                while let Ok(Some(x)) = st.receive() {
                    let hz = x
                        .active()
                        .iter()
                        .map(|d| d.actual_freq_hz.abs())
                        .fold(0.0f32, f32::max);
                    f.lock().unwrap().push((monotonic_ns(), hz));
                }
                while let Ok(Some(c)) = cmd.receive() {
                    if c.active().iter().any(|d| d.run == 1) {
                        let mut e = m.lock().unwrap();
                        *e = (*e).max(c.safety_epoch);
                    }
                }
                std::thread::sleep(Duration::from_millis(5));
            }
        });
        BusWatch {
            freq,
            max_run_epoch,
            stop,
            thread: Some(thread),
        }
    }

    /// Highest drive output seen in [from, to].
    fn max_hz(&self, from: u64, to: u64) -> f32 {
        self.freq
            .lock()
            .unwrap()
            .iter()
            .filter(|(t, _)| *t >= from && *t <= to)
            .map(|(_, h)| *h)
            .fold(0.0, f32::max)
    }

    fn latest_hz(&self) -> f32 {
        self.freq.lock().unwrap().last().map_or(0.0, |x| x.1)
    }
}

impl Drop for BusWatch {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// A publisher on `safety` that is not the supervisor.
struct Intruder {
    _node: ports::Node,
    publisher: ports::Publisher<SafetyState>,
    seq: u64,
}

impl Intruder {
    fn open(instance: &str) -> Intruder {
        let names = Names::for_instance(instance).unwrap();
        let node = ports::open_node(
            &names,
            Role::Bench,
            "intruder",
            SignalHandlingMode::Disabled,
        )
        .unwrap();
        let publisher = ports::publisher(&node, &names.safety())
            .expect("the safety service leaves a slot for a second publisher");
        Intruder {
            _node: node,
            publisher,
            seq: 1_000_000,
        }
    }

    /// Publish `mode` under `epoch` every 20 ms for `d`, as the supervisor would.
    fn publish_for(&mut self, mode: SafetyMode, epoch: u64, d: Duration) {
        let t0 = Instant::now();
        while t0.elapsed() < d {
            self.seq += 1;
            let s = SafetyState {
                seq: self.seq,
                issued_mono_ns: monotonic_ns(),
                epoch,
                mode: mode.code(),
                reason: if mode == SafetyMode::Armed {
                    StopReason::None.code()
                } else {
                    StopReason::Operator.code()
                },
                issuer_role: Role::Supervisor.code(),
                ..Default::default()
            };
            ports::send(&self.publisher, s).unwrap();
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

fn intrusion_active(s: &supervisor::control::Status) -> bool {
    s.active
        .iter()
        .any(|c| matches!(c, Cause::SafetyIntrusion { what } if what.contains("second publisher")))
}

#[test]
fn real_stack_a_second_safety_publisher_is_never_obeyed_and_stops_the_machine() {
    // a run key of this process (not the stack's): the intruder can seal, wrongly
    fieldctl_ipc::mac::install_generated().unwrap();
    let instance = unique_instance("rintr");
    let (toml, files) = irrigator_stack_files(&instance, 1.0, false, |f| f);
    let stack = Stack::start_with(&toml, &files);
    let bus = BusWatch::start(&instance);
    stack.wait_for("every process running", Duration::from_secs(120), |s| {
        s.processes.iter().all(|p| p.state == "running")
    });
    arm(&stack, Duration::from_secs(60));
    // let the drives come up to speed
    let t_run = Instant::now();
    while bus.latest_hz() < 5.0 {
        assert!(
            t_run.elapsed() < Duration::from_secs(30),
            "drives never ran\n{}",
            stack.output()
        );
        std::thread::sleep(Duration::from_millis(50));
    }

    // Trial 1: after an operator stop, an Armed state under a higher epoch.
    assert!(matches!(
        stack.request(&Request::Stop),
        Ok(Reply::Ok { .. })
    ));
    let genuine_epoch = *bus.max_run_epoch.lock().unwrap();
    std::thread::sleep(Duration::from_millis(200));
    let hz_at_attack = bus.latest_hz();
    let attack_ns = monotonic_ns();
    let mut intruder = Intruder::open(&instance);
    intruder.publish_for(
        SafetyMode::Armed,
        genuine_epoch + 1000,
        Duration::from_secs(2),
    );
    let st = stack.status();
    assert!(
        intrusion_active(&st),
        "the supervisor names the second publisher: {:?}\n{}",
        st.active,
        stack.output()
    );
    assert!(!st.safety.is_armed(), "the supervisor stays stopped");
    let attack_end = monotonic_ns() + 500_000_000;
    std::thread::sleep(Duration::from_millis(500));
    let hz_during = bus.max_hz(attack_ns, attack_end);
    println!(
        "trial 1: drives at {hz_at_attack:.1} Hz when the fake Armed came, at most {hz_during:.1} Hz during it"
    );
    assert!(
        hz_during <= hz_at_attack + 0.3,
        "the drives sped up under a state the supervisor never issued: {hz_at_attack:.1} -> {hz_during:.1} Hz"
    );
    assert!(
        *bus.max_run_epoch.lock().unwrap() < genuine_epoch + 1000,
        "the kernel commanded a run under the intruder's epoch"
    );
    // Re-arming is refused while the intruder is there.
    match stack.request(&Request::Arm) {
        Ok(Reply::Error { message }) => assert!(
            message.contains("safety intrusion") || message.contains("second publisher"),
            "{message}"
        ),
        other => panic!("arm with an intruder present: {other:?}"),
    }
    drop(intruder);
    stack.wait_for("intrusion over", Duration::from_secs(20), |s| {
        !intrusion_active(s)
            && s.active
                .iter()
                .all(|c| !matches!(c, Cause::SafetyIntrusion { .. }))
    });
    arm(&stack, Duration::from_secs(60));
    let t_rerun = Instant::now();
    while bus.latest_hz() < hz_at_attack.max(5.0) - 0.5 {
        assert!(
            t_rerun.elapsed() < Duration::from_secs(30),
            "the drives did not run again after the operator re-armed\n{}",
            stack.output()
        );
        std::thread::sleep(Duration::from_millis(50));
    }

    // Trial 2: a fake SafeStopped while armed. The consumers refuse it (no flip-flop);
    // the supervisor latches a stop on the intrusion instead of reporting ARMED.
    let mut intruder = Intruder::open(&instance);
    let t_attack = Instant::now();
    intruder.publish_for(
        SafetyMode::SafeStopped,
        genuine_epoch + 5,
        Duration::from_millis(1500),
    );
    let st = stack.status();
    match &st.safety {
        Latched::SafeStopped { cause, .. } => assert!(
            matches!(cause, Cause::SafetyIntrusion { .. })
                || matches!(cause, Cause::KernelStop { code, .. } if *code == u32::from(StopReason::SafetyIntrusion.code())),
            "latched on {cause}"
        ),
        other => panic!(
            "still {other:?} {:.1} s into a fake SafeStopped",
            t_attack.elapsed().as_secs_f64()
        ),
    }
    println!(
        "trial 2: latched {}",
        match &st.safety {
            Latched::SafeStopped { cause, .. } => cause.to_string(),
            _ => String::new(),
        }
    );
    drop(intruder);
    let out = stack.shutdown();
    assert!(
        out.contains("INTRUSION"),
        "the supervisor logs the intrusion:\n{out}"
    );
}
