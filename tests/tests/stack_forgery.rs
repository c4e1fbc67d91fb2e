//! Only the kernel's commands move a drive, only the bridges' samples reach the kernel:
//! the shipped irrigator stack at K = 1 (real `supervisor run`, field, rtk-bridges,
//! vfd-bridge and kernel, real iceoryx2) under attack by this test process.
//!
//! The attacker runs as the same user as the stack. It can open every service of the
//! instance and publish on it; what it lacks is the run key, which the supervisor
//! hands its children on an inherited pipe (`fieldctl_ipc::mac`). Three shapes:
//! drive commands sealed with a key of its own under the current epoch (what the
//! issue saw obeyed: 1 133 of 1 457 acknowledgements), a genuine command captured from
//! shared memory and sent again byte for byte, and RTK fixes of its own on a tower's
//! service. Each must be refused where it would act, named in `fieldctl status`, and
//! latch a stop; no drive may acknowledge a forged command.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use fieldctl_ipc::mac::{self, MsgAuth};
use fieldctl_ipc::ports::{self, Received};
use fieldctl_ipc::time::monotonic_ns;
use fieldctl_ipc::wire::Wire;
use fieldctl_ipc::{DriveCommand, DriveSetpoint, DriveStatus, Names, Role, RtkSample};
use fieldctl_tests::{Stack, arm, irrigator_stack_files, unique_instance};
use iceoryx2::prelude::SignalHandlingMode;
use supervisor::control::Status;
use supervisor::safety::{Cause, SafetyState as Latched};

/// Forged command seqs start here, far above the kernel's own: an acknowledgement of
/// one is a forged command obeyed.
const FORGED_SEQ: u64 = 9_000_000;

#[derive(Default)]
struct Seen {
    /// (receive ns, highest actual output frequency of any drive, Hz)
    freq: Vec<(u64, f32)>,
    /// Acknowledged command seqs at or above FORGED_SEQ.
    forged_acks: u64,
    acks: u64,
    last_cmd: Option<Received<DriveCommand>>,
    max_epoch: u64,
}

/// What the drive bus carried, seen through unverifying observers.
struct BusWatch {
    seen: Arc<Mutex<Seen>>,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl BusWatch {
    fn start(instance: &str) -> BusWatch {
        let seen = Arc::new(Mutex::new(Seen::default()));
        let stop = Arc::new(AtomicBool::new(false));
        let (sn, st) = (seen.clone(), stop.clone());
        let instance = instance.to_string();
        let thread = std::thread::spawn(move || {
            let names = Names::for_instance(&instance).unwrap();
            let node = ports::open_node(&names, Role::Bench, "watch", SignalHandlingMode::Disabled)
                .unwrap();
            let status =
                ports::observer::<DriveStatus>(&node, &names.drive_status("rs485-0").unwrap())
                    .unwrap();
            let cmd = ports::observer::<DriveCommand>(&node, &names.drive_cmd("rs485-0").unwrap())
                .unwrap();
            let mut last_ack = [0u64; 16];
            while !st.load(Ordering::Relaxed) {
                while let Ok(Some(x)) = status.receive() {
                    let mut s = sn.lock().unwrap();
                    let hz = x
                        .active()
                        .iter()
                        .map(|d| d.actual_freq_hz.abs())
                        .fold(0.0f32, f32::max);
                    s.freq.push((monotonic_ns(), hz));
                    for f in x.active() {
                        let id = usize::from(f.drive_id) % 16;
                        if f.ack_mono_ns > last_ack[id] {
                            last_ack[id] = f.ack_mono_ns;
                            s.acks += 1;
                            if f.acked_cmd_seq >= FORGED_SEQ {
                                s.forged_acks += 1;
                            }
                        }
                    }
                }
                while let Ok(Some(c)) = cmd.receive() {
                    let mut s = sn.lock().unwrap();
                    if c.seq < FORGED_SEQ && c.active().iter().any(|d| d.run == 1) {
                        s.max_epoch = s.max_epoch.max(c.safety_epoch);
                        s.last_cmd = Some(c);
                    }
                }
                std::thread::sleep(Duration::from_millis(2));
            }
        });
        BusWatch {
            seen,
            stop,
            thread: Some(thread),
        }
    }

    fn max_hz(&self, from: u64, to: u64) -> f32 {
        self.seen
            .lock()
            .unwrap()
            .freq
            .iter()
            .filter(|(t, _)| *t >= from && *t <= to)
            .map(|(_, h)| *h)
            .fold(0.0, f32::max)
    }

    fn latest_hz(&self) -> f32 {
        self.seen.lock().unwrap().freq.last().map_or(0.0, |x| x.1)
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

fn wait_running(stack: &Stack, bus: &BusWatch, what: &str) {
    let t0 = Instant::now();
    while bus.latest_hz() < 5.0 {
        assert!(
            t0.elapsed() < Duration::from_secs(40),
            "drives never ran ({what})\n{}",
            stack.output()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// The latched stop, if it is an intrusion naming `topic`.
fn intrusion_on(s: &Status, topic: &str) -> Option<String> {
    match &s.safety {
        Latched::SafeStopped {
            cause: Cause::SafetyIntrusion { what },
            ..
        } if what.contains(topic) => Some(what.clone()),
        _ => None,
    }
}

fn wait_intrusion_over_and_rearm(stack: &Stack, bus: &BusWatch, what: &str) {
    stack.wait_for("intrusion over", Duration::from_secs(20), |s| {
        s.active
            .iter()
            .all(|c| !matches!(c, Cause::SafetyIntrusion { .. }))
    });
    arm(stack, Duration::from_secs(60));
    wait_running(stack, bus, what);
}

/// Sends `f(i)` every ~16 ms (60 Hz) for `d`.
fn at_60hz(d: Duration, mut f: impl FnMut(u64)) {
    let t0 = Instant::now();
    let mut i = 0;
    while t0.elapsed() < d {
        f(i);
        i += 1;
        std::thread::sleep(Duration::from_millis(16));
    }
}

#[test]
fn real_stack_forged_and_replayed_commands_and_forged_fixes_are_refused_and_stop() {
    // a key of this process: what a same-user attacker can make, never the run's
    let own = mac::install_generated().unwrap();
    let instance = unique_instance("forge");
    let (toml, files) = irrigator_stack_files(&instance, 1.0, false, |f| f);
    let stack = Stack::start_with(&toml, &files);
    let bus = BusWatch::start(&instance);
    stack.wait_for("every process running", Duration::from_secs(120), |s| {
        s.processes.iter().all(|p| p.state == "running")
    });
    arm(&stack, Duration::from_secs(60));
    wait_running(&stack, &bus, "first arm");

    let names = Names::for_instance(&instance).unwrap();
    let node = ports::open_node(
        &names,
        Role::Bench,
        "attacker",
        SignalHandlingMode::Disabled,
    )
    .unwrap();
    let cmd_topic = names.drive_cmd("rs485-0").unwrap();
    let raw_cmd = ports::raw_publisher(&node, &cmd_topic).unwrap();

    // Trial 1: run commands at 50 Hz under the current epoch, sealed with our key.
    let (epoch, template) = {
        let s = bus.seen.lock().unwrap();
        (
            s.max_epoch,
            *s.last_cmd.expect("a genuine command").payload(),
        )
    };
    let hz_at_attack = bus.latest_hz();
    let acks_before = bus.seen.lock().unwrap().acks;
    let t_attack = monotonic_ns();
    let sealer = own.sealer(cmd_topic.name());
    at_60hz(Duration::from_secs(2), |i| {
        let mut c = template;
        c.seq = FORGED_SEQ + i;
        c.safety_epoch = epoch;
        c.issued_mono_ns = monotonic_ns();
        for d in c.drives.iter_mut().take(usize::from(c.count)) {
            *d = DriveSetpoint {
                freq_hz: 50.0,
                run: 1,
                source_mono_ns: monotonic_ns(),
                ..*d
            };
        }
        let a = sealer.seal(c.as_bytes(), monotonic_ns());
        ports::send_with_header(&raw_cmd, c, a).unwrap();
    });
    std::thread::sleep(Duration::from_millis(300));
    let hz_during = bus.max_hz(t_attack, monotonic_ns());
    let (forged_acks, acks) = {
        let s = bus.seen.lock().unwrap();
        (s.forged_acks, s.acks - acks_before)
    };
    let st = stack.status();
    let vfd = st
        .processes
        .iter()
        .find(|p| p.kind.contains("vfd") || p.name.contains("vfd"))
        .expect("the vfd-bridge in status");
    println!(
        "trial 1 (forged commands): {forged_acks} of {acks} acknowledgements were forged; drives {hz_at_attack:.1} -> at most {hz_during:.1} Hz; vfd-bridge refused {} (last on {:?}); latched {:?}",
        vfd.auth_refused, vfd.auth_topic, st.safety
    );
    assert_eq!(forged_acks, 0, "a drive acknowledged a forged command");
    assert!(
        hz_during <= hz_at_attack + 0.3,
        "the drives sped up under forged commands: {hz_at_attack:.1} -> {hz_during:.1} Hz"
    );
    assert!(vfd.auth_refused >= 60, "refusals counted: {vfd:?}");
    assert_eq!(vfd.auth_topic.as_deref(), Some("drive/rs485-0/cmd"));
    let what = intrusion_on(&st, "drive/rs485-0/cmd")
        .unwrap_or_else(|| panic!("no intrusion stop naming the service: {:?}", st.safety));
    assert!(what.contains("vfd"), "names the refusing bridge: {what}");
    wait_intrusion_over_and_rearm(&stack, &bus, "after trial 1");

    // Trial 2: a genuine command, captured from shared memory, sent again as it was.
    let captured = bus
        .seen
        .lock()
        .unwrap()
        .last_cmd
        .expect("a genuine command");
    let refused_before = stack
        .status()
        .processes
        .iter()
        .find(|p| p.name.contains("vfd"))
        .map_or(0, |p| p.auth_refused);
    at_60hz(Duration::from_secs(1), |_| {
        ports::send_with_header(&raw_cmd, *captured.payload(), *captured.auth()).unwrap();
    });
    std::thread::sleep(Duration::from_millis(300));
    let st = stack.status();
    let refused = st
        .processes
        .iter()
        .find(|p| p.name.contains("vfd"))
        .map_or(0, |p| p.auth_refused);
    println!(
        "trial 2 (replayed command): vfd-bridge refused {} more; latched {:?}",
        refused - refused_before,
        st.safety
    );
    assert!(
        refused - refused_before >= 30,
        "replays refused: {refused_before} -> {refused}"
    );
    assert!(
        intrusion_on(&st, "drive/rs485-0/cmd").is_some(),
        "no intrusion stop on the replay: {:?}",
        st.safety
    );
    wait_intrusion_over_and_rearm(&stack, &bus, "after trial 2");

    // Trial 3: fixes of our own on tower 1 (half a metre out of line), fresh epochs.
    let rtk_topic = names.rtk_tower(1);
    let raw_rtk = ports::raw_publisher(&node, &rtk_topic).unwrap();
    let observer = ports::observer(&node, &rtk_topic).unwrap();
    let t0 = Instant::now();
    let genuine: RtkSample = loop {
        if let Some(s) = observer.receive().unwrap() {
            break *s.payload();
        }
        assert!(t0.elapsed() < Duration::from_secs(5), "no fix on tower 1");
        std::thread::sleep(Duration::from_millis(10));
    };
    let rtk_sealer = own.sealer(rtk_topic.name());
    at_60hz(Duration::from_secs(1), |i| {
        let now = monotonic_ns();
        let s = RtkSample {
            seq: FORGED_SEQ + i,
            epoch_mono_ns: now,
            receive_mono_ns: now,
            publish_mono_ns: now,
            lat_deg: genuine.lat_deg + 5e-6,
            ..genuine
        };
        let a = rtk_sealer.seal(s.as_bytes(), now);
        ports::send_with_header(&raw_rtk, s, a).unwrap();
    });
    // the same shape with no header at all
    ports::send_with_header(&raw_rtk, genuine, MsgAuth::default()).unwrap();
    std::thread::sleep(Duration::from_millis(300));
    let st = stack.status();
    let kernel = st
        .processes
        .iter()
        .find(|p| p.kind.contains("kernel"))
        .expect("the kernel in status");
    println!(
        "trial 3 (forged fixes): kernel refused {} (last on {:?}); latched {:?}",
        kernel.auth_refused, kernel.auth_topic, st.safety
    );
    assert!(kernel.auth_refused >= 30, "{kernel:?}");
    assert_eq!(kernel.auth_topic.as_deref(), Some("rtk/tower1"));
    assert!(
        intrusion_on(&st, "rtk/tower1").is_some(),
        "no intrusion stop on forged fixes: {:?}",
        st.safety
    );
    assert!(!st.safety.is_armed());
    let out = stack.shutdown();
    assert!(out.contains("INTRUSION"), "the supervisor logs it:\n{out}");
}
