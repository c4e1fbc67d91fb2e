//! One kernel cycle: **drain** (non-blocking receives into the core's input slots)
//! -> the deterministic [`Core`] (decide, step on new measurements only, fill the
//! commands and status) -> **publish** (commands, status, the cycle trace,
//! heartbeat) and the cycle's accounting (histograms, allocations).
//! Times are CLOCK_MONOTONIC ns (wall); limits from the config are already divided by
//! the time scale K. Nothing here allocates, locks or blocks beyond the IPC calls:
//! every buffer is sized before the loop starts.

use core::sync::atomic::Ordering;

use fieldctl_ipc::auth::SafetyVerifier;
use fieldctl_ipc::msg::{CycleTrace, Heartbeat, MAX_DRIVES, MAX_TOWERS, Role, health};
use fieldctl_ipc::ports;
use fieldctl_ipc::time::monotonic_ns;

use super::core::Core;
use super::decide::Decision;
use super::{Control, ExitReport, KernelError, Ports};
use crate::alloc;
use crate::config::KernelConfig;
use crate::hist::{self, AGE, BRIDGE, BUS, IPC_WAIT, LINK, S2A, STEP, WAKE};
use crate::plant::Plant;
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

/// The loop's own bookkeeping of the inputs (latency accounting, not decisions).
struct Acks {
    last_ack: Vec<[u64; MAX_DRIVES]>,
    last_steer_ack: u64,
    /// Per tower: the sequence number of the sample whose stages were last recorded.
    used_seq: [u64; MAX_TOWERS],
}

/// The messages only the loop publishes, reused every cycle.
struct Outgoing {
    trace: CycleTrace,
    hb: Heartbeat,
    hb_next: u64,
    overrun_since_hb: bool,
    /// (source epoch, first publish of a command carrying it): the bus stage of an ack.
    src_ring: [(u64, u64); SRC_RING],
    src_head: usize,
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

/// The loop's state between cycles: the deterministic [`Core`] and the IPC ports
/// and accounting around it.
struct Kernel<'a> {
    cfg: &'a KernelConfig,
    ports: &'a Ports,
    core: Core,
    verifier: SafetyVerifier,
    hs: hist::LoopSide<'a>,
    rt_degraded: bool,
    acks: Acks,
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
        let core = Core::new(cfg, plant);
        let n_buses = core.drive_buses.len();
        Self {
            acks: Acks {
                last_ack: vec![[0; MAX_DRIVES]; n_buses],
                last_steer_ack: 0,
                used_seq: [0; MAX_TOWERS],
            },
            out: Outgoing {
                trace: CycleTrace::default(),
                hb: Heartbeat::of(Role::Kernel, 0),
                hb_next: 0,
                overrun_since_hb: false,
                src_ring: [(0, 0); SRC_RING],
                src_head: 0,
            },
            core,
            counts: Counts::default(),
            stopping: false,
            cfg,
            ports,
            verifier,
            hs,
            rt_degraded,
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
        // The deterministic part, every clock reading passed in where it was read
        // before the core was split off: the wake-up for the decision, one reading
        // after the step for the source-staleness check, one for the commands'
        // `issued`. All three go in the trace, so replay needs no clock. The wake
        // time is not reused for the other two: the check would then run earlier by
        // the drain and step (tens of µs, up to ms under load) and could hold one
        // cycle later at the limit, and `issued` is a published stamp (the bus-stage
        // latency counts from it); 16 bytes of trace keep the behaviour unchanged.
        let s = self.core.decide_and_step(now, self.stopping);
        if s.stepped {
            self.record_step(now);
        }
        let check = monotonic_ns();
        let stale_source = self.core.check_source(&s.d, check);
        let issued = monotonic_ns();
        self.core.fill(&s.d, self.stopping, issued);
        self.publish(&s.d, stale_source, check, issued, timer);
        self.account(now, &mark, timer);
        !self.stopping
    }

    // -- drain, never blocking

    /// Take the samples waiting on every subscriber (newest RTK fix and steering
    /// status; every safety state and drive status).
    fn drain(&mut self, now: u64) {
        let ports = self.ports;
        for (i, sub) in ports.rtk.iter().enumerate() {
            match ports::drain_latest(sub) {
                Ok((Some(s), _)) => self.core.inp.towers[i] = Some(s),
                Ok((None, _)) => {}
                Err(_) => self.counts.receive_errors += 1,
            }
        }
        self.drain_safety(now);
        self.drain_drive_status();
        self.drain_steering();
        // A sample that failed message authentication on any subscription (a forged
        // or replayed fix, status or safety state; `fieldctl_ipc::mac`) was refused by
        // the port; it spends the epoch exactly as a forged safety state does.
        if let Some(t) = fieldctl_ipc::mac::last_intrusion_ns()
            && self.core.inp.forged_at.is_none_or(|f| f < t)
        {
            self.core.inp.forged_at = Some(t);
        }
    }

    /// Every safety sample is verified, not only the newest: a forged one must not
    /// hide behind a genuine one in the same cycle.
    fn drain_safety(&mut self, now: u64) {
        loop {
            match self.ports.safety.receive() {
                Ok(Some(sample)) => {
                    let st = *sample.payload();
                    if self.verifier.verify(&st).is_ok() {
                        self.core.inp.safety = Some(st);
                    } else {
                        self.counts.forged_safety += 1;
                        self.core.inp.forged_at = Some(now);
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
                                && f.ack_mono_ns > self.acks.last_ack[b][id]
                                && f.acked_source_mono_ns > 0
                                && f.ack_mono_ns >= f.acked_source_mono_ns
                            {
                                self.acks.last_ack[b][id] = f.ack_mono_ns;
                                self.record_ack(f.ack_mono_ns, f.acked_source_mono_ns);
                            }
                        }
                        self.core.inp.drive_status[b] = Some(st);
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
                if w.ack_mono_ns > self.acks.last_steer_ack
                    && w.acked_source_mono_ns > 0
                    && w.ack_mono_ns >= w.acked_source_mono_ns
                {
                    self.acks.last_steer_ack = w.ack_mono_ns;
                    self.record_ack(w.ack_mono_ns, w.acked_source_mono_ns);
                }
                self.core.inp.steer_status = Some(s);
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

    /// The stages of the samples a step used: ages every step, link/bridge/wait
    /// once per sample, at its first use.
    fn record_step(&mut self, now: u64) {
        let towers = &self.core.inp.towers[..self.core.n_towers];
        for (i, s) in towers.iter().enumerate() {
            let Some(s) = s else { continue };
            let Some(e) = s.epoch_ns() else { continue };
            self.hs.set().hists[AGE].record(now.saturating_sub(e));
            if self.acks.used_seq[i] != s.seq {
                self.acks.used_seq[i] = s.seq;
                let set = self.hs.set();
                set.hists[LINK].record(s.receive_mono_ns.saturating_sub(e).max(1));
                if s.publish_mono_ns >= s.receive_mono_ns {
                    set.hists[BRIDGE].record((s.publish_mono_ns - s.receive_mono_ns).max(1));
                    set.hists[IPC_WAIT].record(now.saturating_sub(s.publish_mono_ns).max(1));
                }
            }
        }
    }

    // -- publish: what the core filled, then the trace naming what it consumed

    fn publish(
        &mut self,
        d: &Decision,
        stale_source: bool,
        check: u64,
        issued: u64,
        timer: &PeriodicTimer,
    ) {
        let source_ns = self.core.src.ns;
        let o = &mut self.out;
        if source_ns != 0 && o.src_ring[o.src_head].0 != source_ns {
            o.src_head = (o.src_head + 1) % SRC_RING;
            o.src_ring[o.src_head] = (source_ns, issued);
        }
        let (ports, c) = (self.ports, self.core.commands());
        let mut errors = 0;
        for (p, m) in ports.drive_cmd.iter().zip(&c.drive) {
            errors += u64::from(ports::send(p, *m).is_err());
        }
        if let Some(p) = &ports.steer_cmd {
            errors += u64::from(ports::send(p, c.steer).is_err());
        }
        errors += u64::from(ports::send(&ports.pump_cmd, c.pump).is_err());
        let mut status = c.status;
        let sched = timer.schedule();
        status.cycle_count = sched.cycles();
        status.overruns = sched.overruns();
        status.missed_periods = sched.missed_periods();
        errors += u64::from(ports::send(&ports.status, status).is_err());
        self.core
            .trace(&mut self.out.trace, self.stopping, check, issued);
        errors += u64::from(ports::send(&ports.trace, self.out.trace).is_err());
        self.counts.send_errors += errors;
        if issued >= self.out.hb_next || self.stopping {
            self.publish_heartbeat(d, stale_source, issued);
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
