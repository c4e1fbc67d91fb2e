//! The kernel loop: ports opened before the loop, absolute-deadline periodic wake-ups,
//! non-blocking drains, staleness, safety, control, publish. Times are CLOCK_MONOTONIC
//! ns (wall); limits from the config are already divided by the time scale K.

use core::sync::atomic::{AtomicBool, Ordering};
use std::fs::File;
use std::io::Write;
use std::path::PathBuf;
use std::time::Duration;

use fieldctl_histio::hlog::{self as hlog_io, LogHeader, LogWriter};
use fieldctl_ipc::Names;
use fieldctl_ipc::lock::{InstanceLock, LockError};
use fieldctl_ipc::msg::{
    DriveCommand, DriveStatus, Heartbeat, KernelMode, KernelStatus, MAX_DRIVES, MAX_TOWERS,
    PumpCommand, Role, RtkSample, SafetyState, SteeringCommand, SteeringStatus, StopReason, health,
};
use fieldctl_ipc::ports::{self, IpcError, Publisher, Subscriber};
use fieldctl_ipc::time::monotonic_ns;
use hdrhistogram::serialization::V2DeflateSerializer;
use iceoryx2::prelude::SignalHandlingMode;

use crate::alloc;
use crate::config::{KernelConfig, MachineConfig};
use crate::hist::{self, AGE, BRIDGE, BUS, Handoff, HistSet, IPC_WAIT, LINK, S2A, STEP, WAKE};
use crate::plant::{Hold, Plant, PlantError, StepInput, detail, tower_status_default};
use crate::rt::{self, RtError};
use crate::timing::{PeriodicTimer, TimingError};

/// The process id segment of the kernel's heartbeat and latency services.
pub const KERNEL_ID: &str = "main";

/// Why the kernel could not run.
#[derive(Debug, thiserror::Error)]
pub enum KernelError {
    #[error(transparent)]
    Lock(#[from] LockError),
    #[error(transparent)]
    Ipc(#[from] IpcError),
    #[error(transparent)]
    Rt(#[from] RtError),
    #[error(transparent)]
    Timing(#[from] TimingError),
    #[error(transparent)]
    Plant(#[from] PlantError),
    #[error(transparent)]
    Auth(#[from] fieldctl_ipc::auth::AuthError),
    #[error("signal handling: {0}")]
    Signals(String),
    #[error("histogram output {path}: {source}")]
    Output {
        path: PathBuf,
        source: std::io::Error,
    },
}

/// Shutdown and dump requests: the process's signal latch
/// ([`fieldctl_app::signals`]): SIGTERM/SIGINT stop the loop, SIGUSR1 writes the
/// `.hgrm` now. Tests may run the kernel on a latch of their own.
pub type Control = fieldctl_app::signals::Latch;

/// Figures at exit.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ExitReport {
    pub cycles: u64,
    pub overruns: u64,
    pub missed_periods: u64,
    /// Allocations on the loop thread over `counted_cycles` steady-state cycles.
    pub loop_allocs: u64,
    pub counted_cycles: u64,
    /// Of those, served by the system allocator because the arena was full.
    pub arena_fallbacks: u64,
    /// Arena fallbacks of the loop thread over the whole run (warm-up and stop
    /// cycles included).
    pub arena_fallbacks_all: u64,
    /// System-allocator blocks the loop thread freed over the `counted_cycles`
    /// (deferred to the reporter thread, never freed on the loop; see `alloc`).
    pub deferred_frees: u64,
    pub receive_errors: u64,
    pub send_errors: u64,
    /// Safety states refused by verification (not signed by the supervisor, replayed).
    pub forged_safety: u64,
    pub rt_notes: Vec<String>,
    /// Resident / peak resident memory at exit, KiB.
    pub rss_kib: u64,
    pub peak_rss_kib: u64,
}

impl ExitReport {
    /// Steady-state allocations per cycle.
    pub fn allocs_per_cycle(&self) -> f64 {
        if self.counted_cycles == 0 {
            0.0
        } else {
            self.loop_allocs as f64 / self.counted_cycles as f64
        }
    }
}

struct Ports {
    rtk: Vec<Subscriber<RtkSample>>,
    safety: Subscriber<SafetyState>,
    drive_status: Vec<Subscriber<DriveStatus>>,
    steer_status: Option<Subscriber<SteeringStatus>>,
    drive_cmd: Vec<Publisher<DriveCommand>>,
    steer_cmd: Option<Publisher<SteeringCommand>>,
    pump_cmd: Publisher<PumpCommand>,
    status: Publisher<KernelStatus>,
    heartbeat: Publisher<Heartbeat>,
}

fn buses(cfg: &KernelConfig) -> (Vec<String>, Option<String>) {
    match &cfg.machine {
        MachineConfig::Irrigator(i) => (i.buses.clone(), None),
        MachineConfig::Sprayer(s) => (Vec::new(), Some(s.steer_bus.clone())),
    }
}

fn open_ports(node: &ports::Node, names: &Names, cfg: &KernelConfig) -> Result<Ports, IpcError> {
    let (drive_buses, steer_bus) = buses(cfg);
    let mut rtk = Vec::new();
    for i in 0..cfg.n_towers() {
        rtk.push(ports::subscriber(node, &names.rtk_tower(i))?);
    }
    let mut drive_status = Vec::new();
    let mut drive_cmd = Vec::new();
    for b in &drive_buses {
        drive_status.push(ports::subscriber(node, &names.drive_status(b)?)?);
        drive_cmd.push(ports::publisher(node, &names.drive_cmd(b)?)?);
    }
    let (steer_status, steer_cmd) = match &steer_bus {
        Some(b) => (
            Some(ports::subscriber(node, &names.steer_status(b)?)?),
            Some(ports::publisher(node, &names.steer_cmd(b)?)?),
        ),
        None => (None, None),
    };
    Ok(Ports {
        rtk,
        safety: ports::subscriber(node, &names.safety())?,
        drive_status,
        steer_status,
        drive_cmd,
        steer_cmd,
        pump_cmd: ports::publisher(node, &names.pump_cmd())?,
        status: ports::publisher(node, &names.kernel_status())?,
        heartbeat: ports::publisher(node, &names.heartbeat(Role::Kernel, KERNEL_ID)?)?,
    })
}

/// Run the kernel until `ctl` says terminate. Blocks the calling thread, which
/// becomes the RT loop thread.
pub fn run(cfg: &KernelConfig, ctl: &Control) -> Result<ExitReport, KernelError> {
    let names = Names::new(cfg.instance.clone());
    let _lock = InstanceLock::acquire(&cfg.instance, Role::Kernel, "")?;
    let node = ports::open_node(
        &names,
        Role::Kernel,
        KERNEL_ID,
        SignalHandlingMode::Disabled,
    )?;
    // our handler is still the one in place (iceoryx2 never took SIGTERM over)
    fieldctl_app::signals::check().map_err(|e| KernelError::Signals(e.to_string()))?;
    // Only states signed by this run's supervisor are obeyed (fieldctl_ipc::auth).
    let verifier = fieldctl_ipc::auth::SafetyVerifier::from_env(cfg.instance.as_str())?;
    let ports = open_ports(&node, &names, cfg)?;
    let plant = Plant::new(&cfg.machine, cfg.rtk_max_age_s)?;

    let open = |p: &PathBuf| {
        if let Some(d) = p.parent() {
            let _ = std::fs::create_dir_all(d);
        }
        File::create(p).map_err(|source| KernelError::Output {
            path: p.clone(),
            source,
        })
    };
    let hlog = open(&cfg.hist.hlog)?;
    // Fail early if the .hgrm cannot be written; it is rewritten at exit.
    drop(open(&cfg.hist.hgrm)?);

    let handoff = Handoff::new(cfg.hist.highest_ns, monotonic_ns())?;
    let (loop_side, reader_side) = hist::split(&handoff);
    let reporter_stop = AtomicBool::new(false);

    std::thread::scope(|s| {
        let reporter = s.spawn(|| reporter(cfg, &names, reader_side, hlog, &reporter_stop, ctl));
        // RT settings after spawning the reporter so it keeps the normal policy.
        let result = rt::apply(&cfg.rt)
            .map_err(KernelError::from)
            .and_then(|rep| {
                run_loop(cfg, ctl, &ports, plant, verifier, loop_side, rep.degraded).map(|mut r| {
                    r.rt_notes = rep.notes;
                    r
                })
            });
        reporter_stop.store(true, Ordering::Release);
        let _ = reporter.join();
        // The loop has given the arena up: what it deferred after the reporter's last
        // pass is freed here.
        alloc::reclaim_deferred();
        result.map(|mut r| {
            if let Some((rss, hwm)) = hist::resident_kib() {
                r.rss_kib = rss;
                r.peak_rss_kib = hwm;
            }
            r
        })
    })
}

/// Commands remembered for the bus stage: a drive acknowledges within a few bus
/// cycles, far fewer than this many distinct source epochs.
const SRC_RING: usize = 32;

/// When the first command computed from `source` was published (bounded search).
fn issued_of(ring: &[(u64, u64); SRC_RING], source: u64) -> Option<u64> {
    ring.iter().find(|(s, _)| *s == source).map(|&(_, i)| i)
}

struct Inputs {
    towers: [Option<RtkSample>; MAX_TOWERS],
    safety: Option<SafetyState>,
    drive_status: Vec<Option<DriveStatus>>,
    steer_status: Option<SteeringStatus>,
    last_ack: Vec<[u64; MAX_DRIVES]>,
}

/// Warm-up before allocations are counted: connections are set up and history
/// delivered in the first cycles.
const WARMUP_CYCLES: u64 = 200;

/// How long after the last forged safety state the kernel reports it (heartbeat
/// `FORGED_SAFETY`) and refuses to arm, wall ns.
const FORGED_HOLD_NS: u64 = 2_000_000_000;

#[allow(clippy::too_many_lines)]
fn run_loop(
    cfg: &KernelConfig,
    ctl: &Control,
    ports: &Ports,
    mut plant: Plant,
    mut verifier: fieldctl_ipc::auth::SafetyVerifier,
    mut hs: hist::LoopSide<'_>,
    rt_degraded: bool,
) -> Result<ExitReport, KernelError> {
    let n_towers = cfg.n_towers();
    let (drive_buses, _) = buses(cfg);
    let mut inp = Inputs {
        towers: [None; MAX_TOWERS],
        safety: None,
        drive_status: vec![None; drive_buses.len()],
        steer_status: None,
        last_ack: vec![[0; MAX_DRIVES]; drive_buses.len()],
    };
    let mut drive_msgs: Vec<DriveCommand> = vec![DriveCommand::default(); drive_buses.len()];
    let mut steer_msg = SteeringCommand::default();
    let mut pump_msg = PumpCommand::default();
    let mut status = KernelStatus {
        period_us: (cfg.period_ns / 1000) as u32,
        n_towers: n_towers as u8,
        machine: plant.machine_code(),
        ..Default::default()
    };
    for t in status.towers.iter_mut() {
        *t = tower_status_default();
    }
    let mut hb = Heartbeat::of(Role::Kernel, 0);
    let mut seq: u64 = 0;
    let mut hb_next = 0u64;
    let mut overrun_since_hb = false;
    let mut armed_epoch: Option<u64> = None;
    let mut spent_epoch: Option<u64> = None;
    let mut was_armed = false;
    // Epoch (CLOCK_MONOTONIC) of the newest measurement the last step used.
    let mut last_step_epoch: Option<u64> = None;
    let mut source_ns: u64 = 0;
    let mut source_tower = 0usize;
    // (source epoch, first publish of a command carrying it): the bus stage of an ack.
    let mut src_ring = [(0u64, 0u64); SRC_RING];
    let mut src_head = 0usize;
    let mut used_seq = [0u64; MAX_TOWERS];
    let mut last_steer_ack = 0u64;
    let mut receive_errors = 0u64;
    let mut forged_safety = 0u64;
    // When a safety state last failed verification.
    let mut forged_at: Option<u64> = None;
    let mut send_errors = 0u64;
    let mut counted_allocs = 0u64;
    let mut counted_fallbacks = 0u64;
    let mut counted_deferred = 0u64;
    let mut counted_cycles = 0u64;
    let k = cfg.time_scale;

    let claimed = alloc::claim_arena();
    // Give the arena up when the loop returns (on every path), so the thread that
    // goes on after it frees system blocks itself instead of deferring them.
    struct Release;
    impl Drop for Release {
        fn drop(&mut self) {
            alloc::release_arena();
        }
    }
    let _release = Release;
    let fallbacks_at_start = alloc::thread_fallbacks();
    if !claimed {
        tracing::warn!(
            "allocation arena already owned by another thread; loop allocations use the system allocator"
        );
    }
    let mut timer = PeriodicTimer::start(cfg.period_ns)?;
    let mut stopping = false;

    loop {
        let wake = timer.wait();
        let now = wake.woke_ns;
        let allocs_before = alloc::thread_allocs();
        let fallbacks_before = alloc::thread_fallbacks();
        let deferred_before = alloc::thread_deferred_frees();
        hs.poll(now);
        hs.set().hists[WAKE].record_periodic(wake.lateness_ns.max(1), cfg.period_ns);
        if ctl.terminate_requested() {
            stopping = true;
        }

        // -- drain, never blocking
        for (i, sub) in ports.rtk.iter().enumerate() {
            match ports::drain_latest(sub) {
                Ok((Some(s), _)) => inp.towers[i] = Some(s),
                Ok((None, _)) => {}
                Err(_) => receive_errors += 1,
            }
        }
        // Every safety sample is verified, not only the newest: a forged one must not
        // hide behind a genuine one in the same cycle.
        loop {
            match ports.safety.receive() {
                Ok(Some(sample)) => {
                    let st = *sample.payload();
                    if verifier.verify(&st).is_ok() {
                        inp.safety = Some(st);
                    } else {
                        forged_safety += 1;
                        forged_at = Some(now);
                    }
                }
                Ok(None) => break,
                Err(_) => {
                    receive_errors += 1;
                    break;
                }
            }
        }
        // Someone else publishes on `safety`: no driving under the current epoch (only
        // the operator's re-arm, a new epoch, after the intruder has gone quiet).
        let intruded = forged_at.is_some_and(|t| now.saturating_sub(t) <= FORGED_HOLD_NS);
        if intruded {
            spent_epoch = Some(inp.safety.map_or(0, |s| s.epoch));
        }
        for (b, sub) in ports.drive_status.iter().enumerate() {
            loop {
                match sub.receive() {
                    Ok(Some(sample)) => {
                        let st = *sample.payload();
                        // Every status counts for latency, not only the newest.
                        for f in st.active() {
                            let id = f.drive_id as usize;
                            if id < MAX_DRIVES
                                && f.ack_mono_ns > inp.last_ack[b][id]
                                && f.acked_source_mono_ns > 0
                                && f.ack_mono_ns >= f.acked_source_mono_ns
                            {
                                inp.last_ack[b][id] = f.ack_mono_ns;
                                hs.set().hists[S2A].record(f.ack_mono_ns - f.acked_source_mono_ns);
                                if let Some(issued) = issued_of(&src_ring, f.acked_source_mono_ns) {
                                    hs.set().hists[BUS]
                                        .record(f.ack_mono_ns.saturating_sub(issued));
                                }
                            }
                        }
                        inp.drive_status[b] = Some(st);
                    }
                    Ok(None) => break,
                    Err(_) => {
                        receive_errors += 1;
                        break;
                    }
                }
            }
        }
        if let Some(sub) = &ports.steer_status {
            match ports::drain_latest(sub) {
                Ok((Some(s), _)) => {
                    // the wheels are acknowledged together: one latency per new ack
                    let w = &s.wheels[0];
                    if w.ack_mono_ns > last_steer_ack
                        && w.acked_source_mono_ns > 0
                        && w.ack_mono_ns >= w.acked_source_mono_ns
                    {
                        last_steer_ack = w.ack_mono_ns;
                        hs.set().hists[S2A].record(w.ack_mono_ns - w.acked_source_mono_ns);
                        if let Some(issued) = issued_of(&src_ring, w.acked_source_mono_ns) {
                            hs.set().hists[BUS].record(w.ack_mono_ns.saturating_sub(issued));
                        }
                    }
                    inp.steer_status = Some(s);
                }
                Ok((None, _)) => {}
                Err(_) => receive_errors += 1,
            }
        }

        // -- safety: armed only by a fresh, well-formed Armed state
        let safety_fresh = inp
            .safety
            .is_some_and(|s| now.saturating_sub(s.issued_mono_ns) <= cfg.staleness.safety_ns);
        let offered = !stopping && safety_fresh && inp.safety.is_some_and(|s| s.is_armed());
        let safety_epoch = inp.safety.map_or(0, |s| s.epoch);
        // An epoch the kernel stopped under (its safety state went stale) never arms it
        // again: only the operator's re-arm, a new epoch, does.
        let armed = offered && spent_epoch != Some(safety_epoch);
        let safety_why = if armed {
            None
        } else {
            Some(if stopping {
                Hold {
                    reason: StopReason::Shutdown,
                    detail: 0,
                }
            } else if intruded {
                Hold {
                    reason: StopReason::SafetyIntrusion,
                    detail: 0,
                }
            } else if !safety_fresh && inp.safety.is_some() {
                Hold {
                    reason: StopReason::StaleSample,
                    detail: detail::SAFETY,
                }
            } else {
                let s = inp.safety.unwrap_or_default();
                Hold {
                    reason: match StopReason::try_from(s.reason) {
                        Ok(StopReason::None) | Err(_) => StopReason::NotArmed,
                        Ok(r) => r,
                    },
                    detail: s.detail,
                }
            })
        };
        if armed {
            if armed_epoch != Some(safety_epoch) {
                plant.rearm();
                armed_epoch = Some(safety_epoch);
                last_step_epoch = None;
                // commands of this epoch start from its first step's samples
                source_ns = 0;
            }
        } else if let Some(why) = safety_why
            && (was_armed || armed_epoch.is_none())
        {
            plant.hold(why);
            if was_armed {
                spent_epoch = armed_epoch;
            }
        }
        was_armed = armed;

        // -- staleness and actuator health (only matters while armed)
        let mut stale_input = false;
        let mut device_fault = false;
        let mut kernel_hold: Option<Hold> = None;
        for i in 0..n_towers {
            // Fresh = measured within the limit: counted from the epoch, so the DTU's
            // delay is inside it and a flushed backlog of old fixes is stale on arrival.
            let (fresh, fix) = match inp.towers[i] {
                Some(s) => (
                    s.epoch_ns()
                        .is_some_and(|e| now.saturating_sub(e) <= cfg.staleness.rtk_ns),
                    s.fix_quality,
                ),
                None => (false, 0),
            };
            let t = &mut status.towers[i];
            t.fresh = u8::from(fresh);
            t.fix_quality = fix;
            t.sample_age_ms = inp.towers[i]
                .and_then(|s| s.epoch_ns())
                .map_or(f32::INFINITY, |e| {
                    (now.saturating_sub(e) as f64 * 1e-6 * k) as f32
                });
            if !fresh {
                stale_input = true;
                kernel_hold.get_or_insert(Hold {
                    reason: StopReason::StaleSample,
                    detail: i as u32,
                });
            }
        }
        if let MachineConfig::Irrigator(ic) = &cfg.machine {
            for (b, bus) in drive_buses.iter().enumerate() {
                match &inp.drive_status[b] {
                    Some(st)
                        if now.saturating_sub(st.publish_mono_ns)
                            <= cfg.staleness.actuator_status_ns =>
                    {
                        for slot in ic.drives.iter().filter(|d| &d.bus == bus) {
                            match st.active().iter().find(|f| f.drive_id == slot.id) {
                                Some(f) if f.fault_code != 0 => {
                                    device_fault = true;
                                    kernel_hold.get_or_insert(Hold {
                                        reason: StopReason::DriveFault,
                                        detail: (u32::from(slot.id) << 16)
                                            | u32::from(f.fault_code),
                                    });
                                }
                                Some(f) if f.online == 1 => {}
                                _ => {
                                    device_fault = true;
                                    kernel_hold.get_or_insert(Hold {
                                        reason: StopReason::ActuatorOffline,
                                        detail: u32::from(slot.id),
                                    });
                                }
                            }
                        }
                    }
                    _ => {
                        stale_input = true;
                        kernel_hold.get_or_insert(Hold {
                            reason: StopReason::StaleSample,
                            detail: detail::ACTUATOR + b as u32,
                        });
                    }
                }
            }
        }
        let steering_fresh = inp
            .steer_status
            .filter(|s| now.saturating_sub(s.publish_mono_ns) <= cfg.staleness.actuator_status_ns);
        if ports.steer_status.is_some() {
            match &steering_fresh {
                Some(s) => {
                    if let Some((w, f)) = s
                        .wheels
                        .iter()
                        .enumerate()
                        .find(|(_, f)| f.fault_code != 0 || f.online != 1)
                    {
                        device_fault = true;
                        kernel_hold.get_or_insert(if f.fault_code != 0 {
                            Hold {
                                reason: StopReason::DriveFault,
                                detail: ((w as u32) << 16) | u32::from(f.fault_code),
                            }
                        } else {
                            Hold {
                                reason: StopReason::ActuatorOffline,
                                detail: w as u32,
                            }
                        });
                    }
                }
                None => {
                    stale_input = true;
                    kernel_hold.get_or_insert(Hold {
                        reason: StopReason::StaleSample,
                        detail: detail::ACTUATOR,
                    });
                }
            }
        }

        // -- control: only from fresh samples, only while armed
        if armed {
            if let Some(h) = kernel_hold {
                if plant.stop_reason().is_none() {
                    plant.hold(h);
                }
            } else if let Some(s0) = inp.towers[0]
                && let Some(newest) = inp.towers[..n_towers]
                    .iter()
                    .flatten()
                    .filter_map(RtkSample::epoch_ns)
                    .max()
                && last_step_epoch.is_none_or(|prev| newest > prev)
            {
                // One step per new measurement, whichever tower brings it, so a command
                // is never older than the data at hand. dt is the measurement time
                // between steps: epochs are receiver time mapped onto the host clock (at
                // K > 1 scaled back to machine time).
                let dt = match last_step_epoch {
                    Some(prev) => (newest - prev) as f64 * 1e-9 * k,
                    // first step of an arm: one loop period
                    None => cfg.machine_period_s,
                };
                let step = StepInput {
                    towers: &inp.towers[..n_towers],
                    now_ns: now,
                    time_scale: k,
                    steering: steering_fresh.as_ref(),
                };
                let _ = plant.step(&step, dt);
                last_step_epoch = Some(newest);
                status.plant_time_ms = s0.receiver_time_ms;
                // The command is as old as the oldest sample it was computed from.
                (source_ns, source_tower) = inp.towers[..n_towers]
                    .iter()
                    .enumerate()
                    .filter_map(|(i, s)| s.and_then(|s| s.epoch_ns()).map(|e| (e, i)))
                    .min()
                    .unwrap_or((0, 0));
                for (i, s) in inp.towers[..n_towers].iter().enumerate() {
                    let Some(s) = s else { continue };
                    let Some(e) = s.epoch_ns() else { continue };
                    hs.set().hists[AGE].record(now.saturating_sub(e));
                    // Stages once per sample, at its first use.
                    if used_seq[i] != s.seq {
                        used_seq[i] = s.seq;
                        let set = hs.set();
                        set.hists[LINK].record(s.receive_mono_ns.saturating_sub(e).max(1));
                        if s.publish_mono_ns >= s.receive_mono_ns {
                            set.hists[BRIDGE]
                                .record((s.publish_mono_ns - s.receive_mono_ns).max(1));
                            set.hists[IPC_WAIT]
                                .record(now.saturating_sub(s.publish_mono_ns).max(1));
                        }
                    }
                }
            }
        }
        // Between steps the last command is re-published: it must not outlive its data.
        // Each tower's newest sample can be fresh while the one the command was computed
        // from (the oldest it used) has passed the limit.
        if armed
            && plant.stop_reason().is_none()
            && source_ns != 0
            && monotonic_ns().saturating_sub(source_ns) > cfg.staleness.rtk_ns
        {
            stale_input = true;
            plant.hold(Hold {
                reason: StopReason::StaleSample,
                detail: source_tower as u32,
            });
        }
        let stop = plant.stop_reason();
        let mode = if stopping {
            KernelMode::Stopping
        } else if !armed {
            if offered {
                // the supervisor still says Armed under the spent epoch: this is the
                // kernel's own stop, reported as such so the supervisor latches it
                KernelMode::Holding
            } else if inp.safety.is_none() {
                KernelMode::Starting
            } else {
                KernelMode::SafeStopped
            }
        } else if plant.done() {
            KernelMode::Done
        } else if stop.is_some() {
            KernelMode::Holding
        } else {
            KernelMode::Running
        };

        // -- publish
        seq += 1;
        let issued = monotonic_ns();
        if source_ns != 0 && src_ring[src_head].0 != source_ns {
            src_head = (src_head + 1) % SRC_RING;
            src_ring[src_head] = (source_ns, issued);
        }
        for (b, bus) in drive_buses.iter().enumerate() {
            let m = &mut drive_msgs[b];
            plant.fill_drive(bus, source_ns, m);
            m.seq = seq;
            m.issued_mono_ns = issued;
            m.safety_epoch = safety_epoch;
            if ports::send(&ports.drive_cmd[b], *m).is_err() {
                send_errors += 1;
            }
        }
        if let Some(p) = &ports.steer_cmd {
            plant.fill_steer(&mut steer_msg);
            steer_msg.seq = seq;
            steer_msg.issued_mono_ns = issued;
            steer_msg.source_mono_ns = source_ns;
            steer_msg.safety_epoch = safety_epoch;
            if ports::send(p, steer_msg).is_err() {
                send_errors += 1;
            }
        }
        let pump_on = armed && stop.is_none() && plant.pump_on();
        pump_msg = PumpCommand {
            seq,
            issued_mono_ns: issued,
            source_mono_ns: source_ns,
            safety_epoch,
            duty: if pump_on { 1.0 } else { 0.0 },
            on: u8::from(pump_on),
            ..pump_msg
        };
        if ports::send(&ports.pump_cmd, pump_msg).is_err() {
            send_errors += 1;
        }
        plant.fill_status(&mut status);
        let sched = timer.schedule();
        let (reason, det) = match (mode, stop) {
            (KernelMode::Running, _) => (StopReason::None, 0),
            (KernelMode::Stopping, _) => (StopReason::Shutdown, 0),
            // not armed: the supervisor's reason, whatever the controller latched
            (KernelMode::SafeStopped | KernelMode::Starting, _) => {
                safety_why.map_or((StopReason::NotArmed, 0), |h| (h.reason, h.detail))
            }
            (_, Some(h)) => (h.reason, h.detail),
            (_, None) => (StopReason::NotArmed, 0),
        };
        status.seq = seq;
        status.mono_ns = issued;
        status.cycle_count = sched.cycles();
        status.overruns = sched.overruns();
        status.missed_periods = sched.missed_periods();
        status.safety_epoch = safety_epoch;
        status.mode = mode.code();
        status.stop_reason = reason.code();
        status.stop_detail = det;
        status.job_state = plant.job_state();
        // Not armed: say what would stop the machine at once, so the supervisor waits
        // for it to clear instead of arming into an immediate stop.
        let pending = if armed { None } else { kernel_hold };
        status.pending_reason = pending.map_or(StopReason::None, |h| h.reason).code();
        status.pending_detail = pending.map_or(0, |h| h.detail);
        if ports::send(&ports.status, status).is_err() {
            send_errors += 1;
        }
        if issued >= hb_next || stopping {
            hb_next = issued + cfg.heartbeat_period_ns;
            let mut h = health::OK;
            if rt_degraded {
                h |= health::RT_DEGRADED;
            }
            if overrun_since_hb {
                h |= health::OVERRUN;
            }
            if stale_input {
                h |= health::STALE_INPUT;
            }
            if device_fault {
                h |= health::DEVICE_FAULT;
            }
            if stopping {
                h |= health::STOPPING;
            }
            if intruded {
                h |= health::FORGED_SAFETY;
            }
            if stale_input || device_fault {
                h |= health::DEGRADED;
            }
            hb.seq += 1;
            hb.mono_ns = issued;
            hb.health = h;
            if ports::send(&ports.heartbeat, hb).is_err() {
                send_errors += 1;
            }
            overrun_since_hb = false;
        }

        // -- accounting
        let end = monotonic_ns();
        hs.set().hists[STEP].record(end.saturating_sub(now));
        if timer.finished(end) {
            overrun_since_hb = true;
        }
        let sched = timer.schedule();
        let c = hs.counters();
        c.cycles.store(sched.cycles(), Ordering::Relaxed);
        c.overruns.store(sched.overruns(), Ordering::Relaxed);
        c.missed.store(sched.missed_periods(), Ordering::Relaxed);
        if sched.cycles() > WARMUP_CYCLES && !stopping {
            counted_allocs += alloc::thread_allocs() - allocs_before;
            counted_fallbacks += alloc::thread_fallbacks() - fallbacks_before;
            counted_deferred += alloc::thread_deferred_frees() - deferred_before;
            counted_cycles += 1;
            c.loop_allocs.store(counted_allocs, Ordering::Relaxed);
            c.counted_cycles.store(counted_cycles, Ordering::Relaxed);
        }
        if stopping {
            break;
        }
    }
    let sched = timer.schedule();
    Ok(ExitReport {
        cycles: sched.cycles(),
        overruns: sched.overruns(),
        missed_periods: sched.missed_periods(),
        loop_allocs: counted_allocs,
        counted_cycles,
        arena_fallbacks: counted_fallbacks,
        arena_fallbacks_all: alloc::thread_fallbacks() - fallbacks_at_start,
        deferred_frees: counted_deferred,
        receive_errors,
        send_errors,
        forged_safety,
        rt_notes: Vec::new(),
        rss_kib: 0,
        peak_rss_kib: 0,
    })
}

/// The non-RT reporter: swaps intervals, publishes `LatencySnapshot`s, appends to the
/// `.hlog`, writes the `.hgrm` on request and at exit, and frees the system blocks the
/// loop deferred (`alloc::reclaim_deferred`, every 20 ms).
fn reporter(
    cfg: &KernelConfig,
    names: &Names,
    mut rd: hist::ReaderSide<'_>,
    mut hlog: File,
    stop: &AtomicBool,
    ctl: &Control,
) {
    let publ = ports::open_node(
        names,
        Role::Kernel,
        "reporter",
        SignalHandlingMode::Disabled,
    )
    .and_then(|node| {
        let topic = names.latency(Role::Kernel, KERNEL_ID)?;
        ports::publisher(&node, &topic).map(|p| (node, p))
    });
    let publ = match publ {
        Ok(p) => Some(p),
        Err(e) => {
            tracing::error!("latency snapshots disabled: {e}");
            None
        }
    };
    let Ok(mut total) = HistSet::new(cfg.hist.highest_ns) else {
        return;
    };
    // The published snapshots are of the whole run (window from the first interval's
    // start), so `fieldctl latency` and the final report read as the run's figures.
    total.start_ns = 0;
    let mut serializer = V2DeflateSerializer::new();
    let start_wall = std::time::SystemTime::now();
    let start_mono = monotonic_ns();
    let header = LogHeader {
        comment: "fieldctl-kernel latency interval log, values in ns; tags: wake_lateness, step_compute, sample_age, sensor_to_actuator, stage_link, stage_bridge, stage_ipc_wait, stage_bus",
        start_time: Some(start_wall),
        max_value_divisor: 1.0,
    };
    let mut writer = match hlog_io::begin(&mut hlog, &mut serializer, &header) {
        Ok(w) => w,
        Err(e) => {
            tracing::error!("hlog: {e}");
            return;
        }
    };
    let counters = rd.counters();
    let tags = hist::TAGS;
    let mut seq = 0u64;
    let period = Duration::from_nanos(cfg.hist.snapshot_period_ns);
    let mut next = std::time::Instant::now() + period;
    let write_interval = |set: &HistSet, end_ns: u64, writer: &mut LogWriter<'_, '_, File>| {
        let rel = Duration::from_nanos(set.start_ns.saturating_sub(start_mono));
        let dur = Duration::from_nanos(end_ns.saturating_sub(set.start_ns));
        for (h, tag) in set.hists.iter().zip(tags) {
            if !h.is_empty() {
                let _ = hlog_io::write_interval(writer, tag, h.histogram(), rel, dur);
            }
        }
    };
    let write_hgrm = |total: &HistSet, counters: &hist::Counters| {
        let text = hist::hgrm_text(total, counters, cfg.period_ns);
        if let Err(e) = std::fs::write(&cfg.hist.hgrm, text) {
            tracing::error!("writing {}: {e}", cfg.hist.hgrm.display());
        }
    };
    loop {
        let stopping = stop.load(Ordering::Acquire);
        if stopping {
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
        // System blocks the loop freed: the loop never calls `free` itself.
        alloc::reclaim_deferred();
        let dump = ctl.take_usr1();
        if std::time::Instant::now() < next && !dump {
            continue;
        }
        next = std::time::Instant::now() + period;
        if let Some((set, end)) = rd.take(Duration::from_secs(2)) {
            seq += 1;
            if total.start_ns == 0 {
                total.start_ns = set.start_ns;
            }
            total.add(set);
            let snap = hist::snapshot(&total, end, seq, counters);
            if let Some((_, p)) = &publ {
                let _ = ports::send(p, snap);
            }
            write_interval(set, end, &mut writer);
        }
        if dump {
            write_hgrm(&total, counters);
        }
    }
    // The loop has returned. An interval it flipped after a timed-out request is
    // collected first, then the one it was recording into is ours.
    if let Some((set, end)) = rd.take(Duration::ZERO) {
        total.add(set);
        write_interval(set, end, &mut writer);
    }
    // SAFETY: `stop` is set only after `run_loop` returned.
    let last = unsafe { rd.final_active() };
    let end = monotonic_ns();
    if total.start_ns == 0 {
        total.start_ns = last.start_ns;
    }
    total.add(last);
    seq += 1;
    if let Some((_, p)) = &publ {
        let _ = ports::send(p, hist::snapshot(&total, end, seq, counters));
    }
    write_interval(last, end, &mut writer);
    drop(writer);
    let _ = hlog.flush();
    write_hgrm(&total, counters);
    alloc::reclaim_deferred();
}
