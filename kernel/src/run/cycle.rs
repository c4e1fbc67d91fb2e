//! One kernel cycle: **drain** (non-blocking receives) -> **decide** (the pure
//! [`decide`](super::decide::decide)) -> **step** (the controller, on new measurements
//! only) -> **publish** (commands, status, heartbeat) and the cycle's accounting.
//! Times are CLOCK_MONOTONIC ns (wall); limits from the config are already divided by
//! the time scale K. Nothing here allocates, locks or blocks beyond the IPC calls:
//! every buffer is sized before the loop starts.

use core::sync::atomic::Ordering;

use fieldctl_ipc::auth::SafetyVerifier;
use fieldctl_ipc::msg::{
    DriveCommand, DriveStatus, Heartbeat, KernelMode, KernelStatus, MAX_DRIVES, MAX_TOWERS,
    PumpCommand, Role, RtkSample, SafetyState, SteeringCommand, SteeringStatus, StopReason, health,
};
use fieldctl_ipc::ports;
use fieldctl_ipc::time::monotonic_ns;

use super::decide::{ArmAction, ArmState, Decision, Observed, Verdict, decide, tower_fresh};
use super::{Control, ExitReport, KernelError, Ports, buses};
use crate::alloc;
use crate::config::{KernelConfig, MachineConfig};
use crate::hist::{self, AGE, BRIDGE, BUS, IPC_WAIT, LINK, S2A, STEP, WAKE};
use crate::plant::{Hold, Plant, StepInput, tower_status_default};
use crate::timing::PeriodicTimer;

/// Commands remembered for the bus stage: a drive acknowledges within a few bus
/// cycles, far fewer than this many distinct source epochs.
const SRC_RING: usize = 32;

/// Warm-up before allocations are counted: connections are set up and history
/// delivered in the first cycles.
const WARMUP_CYCLES: u64 = 200;

/// When the first command computed from `source` was published (bounded search).
fn issued_of(ring: &[(u64, u64); SRC_RING], source: u64) -> Option<u64> {
    ring.iter().find(|(s, _)| *s == source).map(|&(_, i)| i)
}

/// The newest input of each kind.
struct Inputs {
    towers: [Option<RtkSample>; MAX_TOWERS],
    safety: Option<SafetyState>,
    drive_status: Vec<Option<DriveStatus>>,
    steer_status: Option<SteeringStatus>,
    last_ack: Vec<[u64; MAX_DRIVES]>,
    last_steer_ack: u64,
    /// When a safety state last failed verification.
    forged_at: Option<u64>,
}

/// The messages the loop publishes, reused every cycle.
struct Outgoing {
    drive: Vec<DriveCommand>,
    steer: SteeringCommand,
    pump: PumpCommand,
    status: KernelStatus,
    hb: Heartbeat,
    seq: u64,
    hb_next: u64,
    overrun_since_hb: bool,
    /// (source epoch, first publish of a command carrying it): the bus stage of an ack.
    src_ring: [(u64, u64); SRC_RING],
    src_head: usize,
}

/// What the last step was computed from.
struct Source {
    /// Epoch (CLOCK_MONOTONIC) of the newest measurement the last step used.
    last_step_epoch: Option<u64>,
    /// Epoch of the oldest sample the command was computed from (0: none yet).
    ns: u64,
    tower: usize,
    /// Per tower: the sequence number of the sample whose stages were last recorded.
    used_seq: [u64; MAX_TOWERS],
}

/// Error and allocation counters of the run.
#[derive(Default)]
struct Counts {
    receive_errors: u64,
    send_errors: u64,
    forged_safety: u64,
    allocs: u64,
    fallbacks: u64,
    deferred: u64,
    cycles: u64,
}

/// The loop thread's allocation counters at the start of a cycle.
struct AllocMark {
    allocs: u64,
    fallbacks: u64,
    deferred: u64,
}

impl AllocMark {
    fn now() -> Self {
        Self {
            allocs: alloc::thread_allocs(),
            fallbacks: alloc::thread_fallbacks(),
            deferred: alloc::thread_deferred_frees(),
        }
    }
}

/// The loop's state between cycles.
struct Kernel<'a> {
    cfg: &'a KernelConfig,
    ports: &'a Ports,
    plant: Plant,
    verifier: SafetyVerifier,
    hs: hist::LoopSide<'a>,
    rt_degraded: bool,
    n_towers: usize,
    drive_buses: Vec<String>,
    /// Per drive bus: the ids of its configured drives, in config order.
    drive_ids: Vec<Vec<u8>>,
    inp: Inputs,
    arm: ArmState,
    src: Source,
    out: Outgoing,
    counts: Counts,
    stopping: bool,
}

/// Run the loop until `ctl` says terminate.
pub(super) fn run_loop<'a>(
    cfg: &'a KernelConfig,
    ctl: &Control,
    ports: &'a Ports,
    plant: Plant,
    verifier: SafetyVerifier,
    hs: hist::LoopSide<'a>,
    rt_degraded: bool,
) -> Result<ExitReport, KernelError> {
    // Every buffer of the loop is allocated here, before the arena is claimed.
    let mut k = Kernel::new(cfg, ports, plant, verifier, hs, rt_degraded);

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

    while k.cycle(&mut timer, ctl) {}

    let sched = timer.schedule();
    let c = &k.counts;
    Ok(ExitReport {
        cycles: sched.cycles(),
        overruns: sched.overruns(),
        missed_periods: sched.missed_periods(),
        loop_allocs: c.allocs,
        counted_cycles: c.cycles,
        arena_fallbacks: c.fallbacks,
        arena_fallbacks_all: alloc::thread_fallbacks() - fallbacks_at_start,
        deferred_frees: c.deferred,
        receive_errors: c.receive_errors,
        send_errors: c.send_errors,
        forged_safety: c.forged_safety,
        rt_notes: Vec::new(),
        rss_kib: 0,
        peak_rss_kib: 0,
    })
}

impl<'a> Kernel<'a> {
    fn new(
        cfg: &'a KernelConfig,
        ports: &'a Ports,
        plant: Plant,
        verifier: SafetyVerifier,
        hs: hist::LoopSide<'a>,
        rt_degraded: bool,
    ) -> Self {
        let n_towers = cfg.n_towers();
        let (drive_buses, _) = buses(cfg);
        let drive_ids = match &cfg.machine {
            MachineConfig::Irrigator(ic) => drive_buses
                .iter()
                .map(|bus| {
                    ic.drives
                        .iter()
                        .filter(|d| &d.bus == bus)
                        .map(|d| d.id)
                        .collect()
                })
                .collect(),
            MachineConfig::Sprayer(_) => vec![Vec::new(); drive_buses.len()],
        };
        let mut status = KernelStatus {
            period_us: (cfg.period_ns / 1000) as u32,
            n_towers: n_towers as u8,
            machine: plant.machine_code(),
            ..Default::default()
        };
        for t in status.towers.iter_mut() {
            *t = tower_status_default();
        }
        Self {
            inp: Inputs {
                towers: [None; MAX_TOWERS],
                safety: None,
                drive_status: vec![None; drive_buses.len()],
                steer_status: None,
                last_ack: vec![[0; MAX_DRIVES]; drive_buses.len()],
                last_steer_ack: 0,
                forged_at: None,
            },
            out: Outgoing {
                drive: vec![DriveCommand::default(); drive_buses.len()],
                steer: SteeringCommand::default(),
                pump: PumpCommand::default(),
                status,
                hb: Heartbeat::of(Role::Kernel, 0),
                seq: 0,
                hb_next: 0,
                overrun_since_hb: false,
                src_ring: [(0, 0); SRC_RING],
                src_head: 0,
            },
            src: Source {
                last_step_epoch: None,
                ns: 0,
                tower: 0,
                used_seq: [0; MAX_TOWERS],
            },
            arm: ArmState::default(),
            counts: Counts::default(),
            stopping: false,
            cfg,
            ports,
            plant,
            verifier,
            hs,
            rt_degraded,
            n_towers,
            drive_buses,
            drive_ids,
        }
    }

    /// One cycle; false after the last one (termination requested).
    fn cycle(&mut self, timer: &mut PeriodicTimer, ctl: &Control) -> bool {
        let wake = timer.wait();
        let now = wake.woke_ns;
        let mark = AllocMark::now();
        self.hs.poll(now);
        self.hs.set().hists[WAKE].record_periodic(wake.lateness_ns.max(1), self.cfg.period_ns);
        if ctl.terminate_requested() {
            self.stopping = true;
        }
        self.drain(now);
        let d = decide(&self.observed(now), self.arm, &self.cfg.staleness);
        self.apply_arm(&d);
        let stale_source = self.step(&d, now);
        self.publish(&d, stale_source, now, timer);
        self.account(now, &mark, timer);
        !self.stopping
    }

    fn observed(&self, now: u64) -> Observed<'_> {
        Observed {
            now_ns: now,
            stopping: self.stopping,
            safety: self.inp.safety,
            forged_at: self.inp.forged_at,
            towers: &self.inp.towers[..self.n_towers],
            drive_status: &self.inp.drive_status,
            drive_ids: &self.drive_ids,
            has_steering: self.ports.steer_status.is_some(),
            steering: self.inp.steer_status,
        }
    }

    // -- drain, never blocking

    /// Take the samples waiting on every subscriber (newest RTK fix and steering
    /// status; every safety state and drive status).
    fn drain(&mut self, now: u64) {
        let ports = self.ports;
        for (i, sub) in ports.rtk.iter().enumerate() {
            match ports::drain_latest(sub) {
                Ok((Some(s), _)) => self.inp.towers[i] = Some(s),
                Ok((None, _)) => {}
                Err(_) => self.counts.receive_errors += 1,
            }
        }
        self.drain_safety(now);
        self.drain_drive_status();
        self.drain_steering();
    }

    /// Every safety sample is verified, not only the newest: a forged one must not
    /// hide behind a genuine one in the same cycle.
    fn drain_safety(&mut self, now: u64) {
        loop {
            match self.ports.safety.receive() {
                Ok(Some(sample)) => {
                    let st = *sample.payload();
                    if self.verifier.verify(&st).is_ok() {
                        self.inp.safety = Some(st);
                    } else {
                        self.counts.forged_safety += 1;
                        self.inp.forged_at = Some(now);
                    }
                }
                Ok(None) => break,
                Err(_) => {
                    self.counts.receive_errors += 1;
                    break;
                }
            }
        }
    }

    fn drain_drive_status(&mut self) {
        let ports = self.ports;
        for (b, sub) in ports.drive_status.iter().enumerate() {
            loop {
                match sub.receive() {
                    Ok(Some(sample)) => {
                        let st = *sample.payload();
                        // Every status counts for latency, not only the newest.
                        for f in st.active() {
                            let id = f.drive_id as usize;
                            if id < MAX_DRIVES
                                && f.ack_mono_ns > self.inp.last_ack[b][id]
                                && f.acked_source_mono_ns > 0
                                && f.ack_mono_ns >= f.acked_source_mono_ns
                            {
                                self.inp.last_ack[b][id] = f.ack_mono_ns;
                                self.record_ack(f.ack_mono_ns, f.acked_source_mono_ns);
                            }
                        }
                        self.inp.drive_status[b] = Some(st);
                    }
                    Ok(None) => break,
                    Err(_) => {
                        self.counts.receive_errors += 1;
                        break;
                    }
                }
            }
        }
    }

    fn drain_steering(&mut self) {
        let Some(sub) = &self.ports.steer_status else {
            return;
        };
        match ports::drain_latest(sub) {
            Ok((Some(s), _)) => {
                // the wheels are acknowledged together: one latency per new ack
                let w = &s.wheels[0];
                if w.ack_mono_ns > self.inp.last_steer_ack
                    && w.acked_source_mono_ns > 0
                    && w.ack_mono_ns >= w.acked_source_mono_ns
                {
                    self.inp.last_steer_ack = w.ack_mono_ns;
                    self.record_ack(w.ack_mono_ns, w.acked_source_mono_ns);
                }
                self.inp.steer_status = Some(s);
            }
            Ok((None, _)) => {}
            Err(_) => self.counts.receive_errors += 1,
        }
    }

    /// Sensor-to-actuator latency of an acknowledgement, and its bus stage when the
    /// command it acknowledges is still in the ring.
    fn record_ack(&mut self, ack_ns: u64, source_ns: u64) {
        self.hs.set().hists[S2A].record(ack_ns - source_ns);
        if let Some(issued) = issued_of(&self.out.src_ring, source_ns) {
            self.hs.set().hists[BUS].record(ack_ns.saturating_sub(issued));
        }
    }

    // -- decide: the arm history's action on the plant

    fn apply_arm(&mut self, d: &Decision) {
        self.arm = d.arm;
        match d.action {
            ArmAction::Keep => {}
            ArmAction::Rearm => {
                self.plant.rearm();
                self.src.last_step_epoch = None;
                // commands of this epoch start from its first step's samples
                self.src.ns = 0;
            }
            ArmAction::Hold(why) => self.plant.hold(why),
        }
    }

    // -- step: control only from fresh samples, only while armed

    /// Returns whether the command went stale (its oldest sample passed the limit).
    fn step(&mut self, d: &Decision, now: u64) -> bool {
        match d.verdict {
            Verdict::Hold(h) => {
                if self.plant.stop_reason().is_none() {
                    self.plant.hold(h);
                }
            }
            Verdict::Run => self.step_on_new_measurement(now, d.steering.as_ref()),
            Verdict::Stop(_) => {}
        }
        // Between steps the last command is re-published: it must not outlive its data.
        // Each tower's newest sample can be fresh while the one the command was
        // computed from (the oldest it used) has passed the limit.
        if d.armed()
            && self.plant.stop_reason().is_none()
            && self.src.ns != 0
            && monotonic_ns().saturating_sub(self.src.ns) > self.cfg.staleness.rtk_ns
        {
            self.plant.hold(Hold {
                reason: StopReason::StaleSample,
                detail: self.src.tower as u32,
            });
            return true;
        }
        false
    }

    /// One step per new measurement, whichever tower brings it, so a command is never
    /// older than the data at hand.
    fn step_on_new_measurement(&mut self, now: u64, steering: Option<&SteeringStatus>) {
        let towers = &self.inp.towers[..self.n_towers];
        let Some(s0) = self.inp.towers[0] else {
            return;
        };
        let Some(newest) = towers
            .iter()
            .flatten()
            .filter_map(RtkSample::epoch_ns)
            .max()
        else {
            return;
        };
        // a step only on a newer measurement than the last step's
        if self.src.last_step_epoch.is_some_and(|prev| newest <= prev) {
            return;
        }
        let k = self.cfg.time_scale;
        // dt is the measurement time between steps: epochs are receiver time mapped
        // onto the host clock (at K > 1 scaled back to machine time).
        let dt = match self.src.last_step_epoch {
            Some(prev) => (newest - prev) as f64 * 1e-9 * k,
            // first step of an arm: one loop period
            None => self.cfg.machine_period_s,
        };
        let step = StepInput {
            towers,
            now_ns: now,
            time_scale: k,
            steering,
        };
        let _ = self.plant.step(&step, dt);
        self.src.last_step_epoch = Some(newest);
        self.out.status.plant_time_ms = s0.receiver_time_ms;
        // The command is as old as the oldest sample it was computed from.
        (self.src.ns, self.src.tower) = towers
            .iter()
            .enumerate()
            .filter_map(|(i, s)| s.and_then(|s| s.epoch_ns()).map(|e| (e, i)))
            .min()
            .unwrap_or((0, 0));
        for (i, s) in towers.iter().enumerate() {
            let Some(s) = s else { continue };
            let Some(e) = s.epoch_ns() else { continue };
            self.hs.set().hists[AGE].record(now.saturating_sub(e));
            // Stages once per sample, at its first use.
            if self.src.used_seq[i] != s.seq {
                self.src.used_seq[i] = s.seq;
                let set = self.hs.set();
                set.hists[LINK].record(s.receive_mono_ns.saturating_sub(e).max(1));
                if s.publish_mono_ns >= s.receive_mono_ns {
                    set.hists[BRIDGE].record((s.publish_mono_ns - s.receive_mono_ns).max(1));
                    set.hists[IPC_WAIT].record(now.saturating_sub(s.publish_mono_ns).max(1));
                }
            }
        }
    }

    // -- publish

    fn publish(&mut self, d: &Decision, stale_source: bool, now: u64, timer: &PeriodicTimer) {
        let stop = self.plant.stop_reason();
        let mode = mode_of(
            self.stopping,
            d,
            self.inp.safety.is_some(),
            || self.plant.done(),
            stop,
        );
        self.out.seq += 1;
        let issued = monotonic_ns();
        let source_ns = self.src.ns;
        let o = &mut self.out;
        if source_ns != 0 && o.src_ring[o.src_head].0 != source_ns {
            o.src_head = (o.src_head + 1) % SRC_RING;
            o.src_ring[o.src_head] = (source_ns, issued);
        }
        self.publish_commands(d, stop, issued);
        self.publish_status(d, mode, stop, now, issued, timer);
        if issued >= self.out.hb_next || self.stopping {
            self.publish_heartbeat(d, stale_source, issued);
        }
    }

    fn publish_commands(&mut self, d: &Decision, stop: Option<Hold>, issued: u64) {
        let (ports, o) = (self.ports, &mut self.out);
        let (seq, source_ns, safety_epoch) = (o.seq, self.src.ns, d.safety_epoch);
        for (b, bus) in self.drive_buses.iter().enumerate() {
            let m = &mut o.drive[b];
            self.plant.fill_drive(bus, source_ns, m);
            m.seq = seq;
            m.issued_mono_ns = issued;
            m.safety_epoch = safety_epoch;
            if ports::send(&ports.drive_cmd[b], *m).is_err() {
                self.counts.send_errors += 1;
            }
        }
        if let Some(p) = &ports.steer_cmd {
            self.plant.fill_steer(&mut o.steer);
            o.steer.seq = seq;
            o.steer.issued_mono_ns = issued;
            o.steer.source_mono_ns = source_ns;
            o.steer.safety_epoch = safety_epoch;
            if ports::send(p, o.steer).is_err() {
                self.counts.send_errors += 1;
            }
        }
        let pump_on = d.armed() && stop.is_none() && self.plant.pump_on();
        o.pump = PumpCommand {
            seq,
            issued_mono_ns: issued,
            source_mono_ns: source_ns,
            safety_epoch,
            duty: if pump_on { 1.0 } else { 0.0 },
            on: u8::from(pump_on),
            ..o.pump
        };
        if ports::send(&ports.pump_cmd, o.pump).is_err() {
            self.counts.send_errors += 1;
        }
    }

    fn publish_status(
        &mut self,
        d: &Decision,
        mode: KernelMode,
        stop: Option<Hold>,
        now: u64,
        issued: u64,
        timer: &PeriodicTimer,
    ) {
        let status = &mut self.out.status;
        let k = self.cfg.time_scale;
        for (t, s) in status
            .towers
            .iter_mut()
            .zip(&self.inp.towers[..self.n_towers])
        {
            t.fresh = u8::from(s.is_some_and(|s| tower_fresh(&s, now, &self.cfg.staleness)));
            t.fix_quality = s.map_or(0, |s| s.fix_quality);
            t.sample_age_ms = s.and_then(|s| s.epoch_ns()).map_or(f32::INFINITY, |e| {
                (now.saturating_sub(e) as f64 * 1e-6 * k) as f32
            });
        }
        self.plant.fill_status(status);
        let sched = timer.schedule();
        let (reason, det) = status_reason(mode, stop, d.safety_why());
        status.seq = self.out.seq;
        status.mono_ns = issued;
        status.cycle_count = sched.cycles();
        status.overruns = sched.overruns();
        status.missed_periods = sched.missed_periods();
        status.safety_epoch = d.safety_epoch;
        status.mode = mode.code();
        status.stop_reason = reason.code();
        status.stop_detail = det;
        status.job_state = self.plant.job_state();
        // Not armed: say what would stop the machine at once, so the supervisor waits
        // for it to clear instead of arming into an immediate stop.
        let pending = if d.armed() { None } else { d.kernel_hold };
        status.pending_reason = pending.map_or(StopReason::None, |h| h.reason).code();
        status.pending_detail = pending.map_or(0, |h| h.detail);
        if ports::send(&self.ports.status, *status).is_err() {
            self.counts.send_errors += 1;
        }
    }

    fn publish_heartbeat(&mut self, d: &Decision, stale_source: bool, issued: u64) {
        let o = &mut self.out;
        o.hb_next = issued + self.cfg.heartbeat_period_ns;
        o.hb.seq += 1;
        o.hb.mono_ns = issued;
        o.hb.health = health_bits(&HealthFlags {
            rt_degraded: self.rt_degraded,
            overrun: o.overrun_since_hb,
            stale_input: d.stale_input || stale_source,
            device_fault: d.device_fault,
            stopping: self.stopping,
            intruded: d.intruded,
        });
        if ports::send(&self.ports.heartbeat, o.hb).is_err() {
            self.counts.send_errors += 1;
        }
        o.overrun_since_hb = false;
    }

    // -- accounting

    fn account(&mut self, now: u64, mark: &AllocMark, timer: &mut PeriodicTimer) {
        let end = monotonic_ns();
        self.hs.set().hists[STEP].record(end.saturating_sub(now));
        if timer.finished(end) {
            self.out.overrun_since_hb = true;
        }
        let sched = timer.schedule();
        let c = self.hs.counters();
        c.cycles.store(sched.cycles(), Ordering::Relaxed);
        c.overruns.store(sched.overruns(), Ordering::Relaxed);
        c.missed.store(sched.missed_periods(), Ordering::Relaxed);
        if sched.cycles() > WARMUP_CYCLES && !self.stopping {
            let n = &mut self.counts;
            n.allocs += alloc::thread_allocs() - mark.allocs;
            n.fallbacks += alloc::thread_fallbacks() - mark.fallbacks;
            n.deferred += alloc::thread_deferred_frees() - mark.deferred;
            n.cycles += 1;
            c.loop_allocs.store(n.allocs, Ordering::Relaxed);
            c.counted_cycles.store(n.cycles, Ordering::Relaxed);
        }
    }
}

/// The mode the status reports. `done` is asked only while armed.
fn mode_of(
    stopping: bool,
    d: &Decision,
    has_safety: bool,
    done: impl FnOnce() -> bool,
    stop: Option<Hold>,
) -> KernelMode {
    if stopping {
        KernelMode::Stopping
    } else if !d.armed() {
        if d.offered {
            // the supervisor still says Armed under the spent epoch: this is the
            // kernel's own stop, reported as such so the supervisor latches it
            KernelMode::Holding
        } else if !has_safety {
            KernelMode::Starting
        } else {
            KernelMode::SafeStopped
        }
    } else if done() {
        KernelMode::Done
    } else if stop.is_some() {
        KernelMode::Holding
    } else {
        KernelMode::Running
    }
}

/// The stop reason and detail the status reports for `mode`.
fn status_reason(
    mode: KernelMode,
    stop: Option<Hold>,
    safety_why: Option<Hold>,
) -> (StopReason, u32) {
    match (mode, stop) {
        (KernelMode::Running, _) => (StopReason::None, 0),
        (KernelMode::Stopping, _) => (StopReason::Shutdown, 0),
        // not armed: the supervisor's reason, whatever the controller latched
        (KernelMode::SafeStopped | KernelMode::Starting, _) => {
            safety_why.map_or((StopReason::NotArmed, 0), |h| (h.reason, h.detail))
        }
        (_, Some(h)) => (h.reason, h.detail),
        (_, None) => (StopReason::NotArmed, 0),
    }
}

/// What the heartbeat's health bits say.
#[derive(Clone, Copy)]
struct HealthFlags {
    rt_degraded: bool,
    overrun: bool,
    stale_input: bool,
    device_fault: bool,
    stopping: bool,
    intruded: bool,
}

fn health_bits(f: &HealthFlags) -> u32 {
    let mut h = health::OK;
    if f.rt_degraded {
        h |= health::RT_DEGRADED;
    }
    if f.overrun {
        h |= health::OVERRUN;
    }
    if f.stale_input {
        h |= health::STALE_INPUT;
    }
    if f.device_fault {
        h |= health::DEVICE_FAULT;
    }
    if f.stopping {
        h |= health::STOPPING;
    }
    if f.intruded {
        h |= health::FORGED_SAFETY;
    }
    if f.stale_input || f.device_fault {
        h |= health::DEGRADED;
    }
    h
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::run::decide::Decision;

    fn decision(verdict: Verdict, offered: bool) -> Decision {
        Decision {
            verdict,
            action: ArmAction::Keep,
            arm: ArmState::default(),
            offered,
            intruded: false,
            safety_epoch: 1,
            kernel_hold: None,
            stale_input: false,
            device_fault: false,
            steering: None,
        }
    }

    const SYNC: Hold = Hold {
        reason: StopReason::SyncLimit,
        detail: 1,
    };
    const ESTOP: Hold = Hold {
        reason: StopReason::EmergencyStop,
        detail: 3,
    };

    #[test]
    fn modes() {
        let run = decision(Verdict::Run, true);
        let stop = decision(Verdict::Stop(ESTOP), false);
        let spent = decision(Verdict::Stop(ESTOP), true);
        assert_eq!(
            mode_of(true, &run, true, || false, None),
            KernelMode::Stopping
        );
        assert_eq!(
            mode_of(false, &run, true, || false, None),
            KernelMode::Running
        );
        assert_eq!(mode_of(false, &run, true, || true, None), KernelMode::Done);
        assert_eq!(
            mode_of(false, &run, true, || false, Some(SYNC)),
            KernelMode::Holding
        );
        assert_eq!(
            mode_of(false, &spent, true, || true, None),
            KernelMode::Holding
        );
        assert_eq!(
            mode_of(false, &stop, true, || true, None),
            KernelMode::SafeStopped
        );
        assert_eq!(
            mode_of(false, &stop, false, || true, None),
            KernelMode::Starting
        );
        // `done` is not asked while not armed
        mode_of(false, &stop, true, || panic!("asked"), None);
    }

    #[test]
    fn status_reasons() {
        assert_eq!(
            status_reason(KernelMode::Running, Some(SYNC), None),
            (StopReason::None, 0)
        );
        assert_eq!(
            status_reason(KernelMode::Stopping, Some(SYNC), None),
            (StopReason::Shutdown, 0)
        );
        // not armed: the supervisor's reason over the controller's
        assert_eq!(
            status_reason(KernelMode::SafeStopped, Some(SYNC), Some(ESTOP)),
            (StopReason::EmergencyStop, 3)
        );
        assert_eq!(
            status_reason(KernelMode::Starting, None, None),
            (StopReason::NotArmed, 0)
        );
        assert_eq!(
            status_reason(KernelMode::Holding, Some(SYNC), Some(ESTOP)),
            (StopReason::SyncLimit, 1)
        );
        assert_eq!(
            status_reason(KernelMode::Holding, None, None),
            (StopReason::NotArmed, 0)
        );
    }

    #[test]
    fn heartbeat_health() {
        let none = HealthFlags {
            rt_degraded: false,
            overrun: false,
            stale_input: false,
            device_fault: false,
            stopping: false,
            intruded: false,
        };
        assert_eq!(health_bits(&none), health::OK);
        let stale = HealthFlags {
            stale_input: true,
            ..none
        };
        assert_eq!(
            health_bits(&stale),
            health::OK | health::STALE_INPUT | health::DEGRADED
        );
        let fault = HealthFlags {
            device_fault: true,
            ..none
        };
        assert_eq!(
            health_bits(&fault),
            health::OK | health::DEVICE_FAULT | health::DEGRADED
        );
        let rest = HealthFlags {
            rt_degraded: true,
            overrun: true,
            stopping: true,
            intruded: true,
            ..none
        };
        assert_eq!(
            health_bits(&rest),
            health::OK
                | health::RT_DEGRADED
                | health::OVERRUN
                | health::STOPPING
                | health::FORGED_SAFETY
        );
    }
}
