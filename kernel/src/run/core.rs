//! The kernel's deterministic core: the plant, the arm history and the held input
//! samples, and the part of a cycle that turns them into commands and status. No
//! I/O, no clock, no allocation: every clock reading is a parameter
//! (CLOCK_MONOTONIC ns, wall; limits from the config are already divided by K), so
//! the live loop ([`super::cycle`]) and replay ([`crate::replay`]) run the same code
//! on the same inputs to the same bits.
//!
//! One cycle is three calls, at the points where the loop reads its clock:
//! [`Core::decide_and_step`] (at the wake-up), [`Core::check_source`] (the source
//! staleness reading, after the step) and [`Core::fill`] (the commands' `issued`
//! reading). Keeping the three readings where they were before the split keeps the
//! live behaviour unchanged; the loop publishes them in the [`CycleTrace`].

use fieldctl_ipc::msg::{
    CycleTrace, DriveCommand, DriveStatus, KernelMode, KernelStatus, MAX_DRIVE_BUSES, MAX_TOWERS,
    PumpCommand, RtkSample, SafetyState, SampleRef, SteeringCommand, SteeringStatus, StopReason,
};

use super::decide::{ArmAction, ArmState, Decision, Observed, Verdict, decide, tower_fresh};
use crate::config::{KernelConfig, MachineConfig};
use crate::plant::{Hold, Plant, StepInput, tower_status_default};

/// The newest input of each kind, as the cycle's decision sees it.
#[derive(Debug, Clone)]
pub struct Held {
    pub towers: [Option<RtkSample>; MAX_TOWERS],
    /// The newest *verified* safety state.
    pub safety: Option<SafetyState>,
    /// Per drive bus, in config bus order.
    pub drive_status: Vec<Option<DriveStatus>>,
    pub steer_status: Option<SteeringStatus>,
    /// When a safety state last failed verification.
    pub forged_at: Option<u64>,
}

/// What the last step was computed from.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct Source {
    /// Epoch (CLOCK_MONOTONIC) of the newest measurement the last step used.
    pub last_step_epoch: Option<u64>,
    /// Epoch of the oldest sample the command was computed from (0: none yet).
    pub ns: u64,
    pub tower: usize,
}

/// The messages a cycle computes, reused every cycle.
#[derive(Debug, Clone)]
pub struct Commands {
    /// Per drive bus, in config bus order.
    pub drive: Vec<DriveCommand>,
    /// Filled only on a steering machine.
    pub steer: SteeringCommand,
    pub pump: PumpCommand,
    /// Everything but the timer's figures (`cycle_count`, `overruns`,
    /// `missed_periods`), which the loop adds.
    pub status: KernelStatus,
}

/// The deterministic state of the kernel between cycles.
pub struct Core {
    time_scale: f64,
    machine_period_s: f64,
    staleness: crate::config::Staleness,
    pub(crate) plant: Plant,
    pub(crate) n_towers: usize,
    pub(crate) drive_buses: Vec<String>,
    /// Per drive bus: the ids of its configured drives, in config order.
    drive_ids: Vec<Vec<u8>>,
    pub(crate) has_steering: bool,
    pub(crate) inp: Held,
    pub(crate) arm: ArmState,
    pub(crate) src: Source,
    pub(crate) out: Commands,
    /// The cycles' publish counter: the `seq` of this cycle's commands.
    pub(crate) seq: u64,
    wake_ns: u64,
}

/// What [`Core::decide_and_step`] decided.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Stepped {
    pub d: Decision,
    /// The controller stepped on a new measurement this cycle.
    pub stepped: bool,
}

impl Core {
    /// A core before its first cycle. Every buffer is allocated here.
    pub fn new(cfg: &KernelConfig, plant: Plant) -> Self {
        let n_towers = cfg.n_towers();
        let (drive_buses, steer_bus) = super::buses(cfg);
        let drive_ids: Vec<Vec<u8>> = match &cfg.machine {
            MachineConfig::Irrigator(ic) => drive_buses
                .iter()
                .map(|bus| {
                    let on_bus = ic.drives.iter().filter(|d| &d.bus == bus);
                    on_bus.map(|d| d.id).collect()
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
            time_scale: cfg.time_scale,
            machine_period_s: cfg.machine_period_s,
            staleness: cfg.staleness,
            inp: Held {
                towers: [None; MAX_TOWERS],
                safety: None,
                drive_status: vec![None; drive_buses.len()],
                steer_status: None,
                forged_at: None,
            },
            out: Commands {
                drive: vec![DriveCommand::default(); drive_buses.len()],
                steer: SteeringCommand::default(),
                pump: PumpCommand::default(),
                status,
            },
            plant,
            n_towers,
            drive_ids,
            has_steering: steer_bus.is_some(),
            drive_buses,
            arm: ArmState::default(),
            src: Source::default(),
            seq: 0,
            wake_ns: 0,
        }
    }

    /// The drive buses, in the order of [`Commands::drive`].
    pub fn drive_buses(&self) -> &[String] {
        &self.drive_buses
    }

    /// Whether the machine steers (a steering command is computed).
    pub fn has_steering(&self) -> bool {
        self.has_steering
    }

    /// The input slots, to fill before a cycle.
    pub fn held_mut(&mut self) -> &mut Held {
        &mut self.inp
    }

    /// The last cycle's commands.
    pub fn commands(&self) -> &Commands {
        &self.out
    }

    /// One whole cycle on the held inputs and the readings of `trace` (replay).
    pub fn replay_cycle(&mut self, t: &CycleTrace) {
        let s = self.decide_and_step(t.wake_mono_ns, t.stopping != 0);
        self.check_source(&s.d, t.check_mono_ns);
        self.fill(&s.d, t.stopping != 0, t.issued_mono_ns);
    }

    /// Decide on the held inputs at wake-up `now` and step the controller on a new
    /// measurement.
    pub(crate) fn decide_and_step(&mut self, now: u64, stopping: bool) -> Stepped {
        self.wake_ns = now;
        let o = Observed {
            now_ns: now,
            stopping,
            safety: self.inp.safety,
            forged_at: self.inp.forged_at,
            towers: &self.inp.towers[..self.n_towers],
            drive_status: &self.inp.drive_status,
            drive_ids: &self.drive_ids,
            has_steering: self.has_steering,
            steering: self.inp.steer_status,
        };
        let d = decide(&o, self.arm, &self.staleness);
        self.apply_arm(&d);
        let stepped = match d.verdict {
            Verdict::Hold(h) => {
                if self.plant.stop_reason().is_none() {
                    self.plant.hold(h);
                }
                false
            }
            Verdict::Run => self.step_on_new_measurement(now, d.steering.as_ref()),
            Verdict::Stop(_) => false,
        };
        Stepped { d, stepped }
    }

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

    /// Between steps the last command is re-published: it must not outlive its data.
    /// Each tower's newest sample can be fresh while the one the command was computed
    /// from (the oldest it used) has passed the limit. `check_ns` is read after the
    /// step. Returns whether the command went stale (and the plant now holds).
    pub(crate) fn check_source(&mut self, d: &Decision, check_ns: u64) -> bool {
        if d.armed()
            && self.plant.stop_reason().is_none()
            && self.src.ns != 0
            && check_ns.saturating_sub(self.src.ns) > self.staleness.rtk_ns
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
    /// older than the data at hand. Returns whether it stepped.
    fn step_on_new_measurement(&mut self, now: u64, steering: Option<&SteeringStatus>) -> bool {
        let towers = &self.inp.towers[..self.n_towers];
        let Some(s0) = self.inp.towers[0] else {
            return false;
        };
        let Some(newest) = towers
            .iter()
            .flatten()
            .filter_map(RtkSample::epoch_ns)
            .max()
        else {
            return false;
        };
        // a step only on a newer measurement than the last step's
        if self.src.last_step_epoch.is_some_and(|prev| newest <= prev) {
            return false;
        }
        let k = self.time_scale;
        // dt is the measurement time between steps: epochs are receiver time mapped
        // onto the host clock (at K > 1 scaled back to machine time).
        let dt = match self.src.last_step_epoch {
            Some(prev) => (newest - prev) as f64 * 1e-9 * k,
            // first step of an arm: one loop period
            None => self.machine_period_s,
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
        true
    }

    /// Number the cycle and fill its commands and status, `issued` being the
    /// commands' publish reading.
    pub(crate) fn fill(&mut self, d: &Decision, stopping: bool, issued: u64) -> KernelMode {
        let stop = self.plant.stop_reason();
        let plant = &self.plant;
        let mode = mode_of(
            stopping,
            d,
            self.inp.safety.is_some(),
            || plant.done(),
            stop,
        );
        self.seq += 1;
        self.fill_commands(d, stop, issued);
        self.fill_status(d, mode, stop, issued);
        mode
    }

    fn fill_commands(&mut self, d: &Decision, stop: Option<Hold>, issued: u64) {
        let o = &mut self.out;
        let (seq, source_ns, safety_epoch) = (self.seq, self.src.ns, d.safety_epoch);
        for (b, bus) in self.drive_buses.iter().enumerate() {
            let m = &mut o.drive[b];
            self.plant.fill_drive(bus, source_ns, m);
            m.seq = seq;
            m.issued_mono_ns = issued;
            m.safety_epoch = safety_epoch;
        }
        if self.has_steering {
            self.plant.fill_steer(&mut o.steer);
            o.steer.seq = seq;
            o.steer.issued_mono_ns = issued;
            o.steer.source_mono_ns = source_ns;
            o.steer.safety_epoch = safety_epoch;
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
    }

    fn fill_status(&mut self, d: &Decision, mode: KernelMode, stop: Option<Hold>, issued: u64) {
        let (now, k) = (self.wake_ns, self.time_scale);
        let status = &mut self.out.status;
        for (t, s) in status
            .towers
            .iter_mut()
            .zip(&self.inp.towers[..self.n_towers])
        {
            t.fresh = u8::from(s.is_some_and(|s| tower_fresh(&s, now, &self.staleness)));
            t.fix_quality = s.map_or(0, |s| s.fix_quality);
            t.sample_age_ms = s.and_then(|s| s.epoch_ns()).map_or(f32::INFINITY, |e| {
                (now.saturating_sub(e) as f64 * 1e-6 * k) as f32
            });
        }
        self.plant.fill_status(status);
        let (reason, det) = status_reason(mode, stop, d.safety_why());
        status.seq = self.seq;
        status.mono_ns = issued;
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
    }

    /// The trace of the cycle just filled: its readings and what each slot held.
    pub(crate) fn trace(&self, t: &mut CycleTrace, stopping: bool, check: u64, issued: u64) {
        t.seq = self.seq;
        t.wake_mono_ns = self.wake_ns;
        t.check_mono_ns = check;
        t.issued_mono_ns = issued;
        t.forged_at_mono_ns = self.inp.forged_at.unwrap_or(0);
        t.stopping = u8::from(stopping);
        t.n_towers = self.n_towers as u8;
        t.n_buses = self.drive_buses.len().min(MAX_DRIVE_BUSES) as u8;
        t.safety = self.inp.safety.map_or(SampleRef::NONE, |s| SampleRef {
            seq: s.seq,
            stamp_mono_ns: s.issued_mono_ns,
        });
        t.steering = self
            .inp
            .steer_status
            .map_or(SampleRef::NONE, |s| SampleRef {
                seq: s.seq,
                stamp_mono_ns: s.publish_mono_ns,
            });
        for (r, s) in t.towers.iter_mut().zip(&self.inp.towers) {
            *r = s.map_or(SampleRef::NONE, |s| SampleRef {
                seq: s.seq,
                stamp_mono_ns: s.publish_mono_ns,
            });
        }
        for (r, s) in t.drive_status.iter_mut().zip(&self.inp.drive_status) {
            *r = s.map_or(SampleRef::NONE, |s| SampleRef {
                seq: s.seq,
                stamp_mono_ns: s.publish_mono_ns,
            });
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

#[cfg(test)]
mod tests {
    use super::*;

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
}
