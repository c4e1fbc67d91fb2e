//! The decision of one kernel cycle, a pure function: from the safety state, the arm
//! history, the ages of the inputs and the health of the actuators to run / hold /
//! stop and why. No I/O, no clock: every time is passed in (CLOCK_MONOTONIC ns,
//! wall; the limits of [`Staleness`] are already divided by the time scale K).

use fieldctl_ipc::msg::{DriveStatus, RtkSample, SafetyState, SteeringStatus, StopReason};

use crate::config::Staleness;
use crate::plant::{Hold, detail};

/// How long after the last forged safety state the kernel reports it (heartbeat
/// `FORGED_SAFETY`) and refuses to arm, wall ns.
pub(crate) const FORGED_HOLD_NS: u64 = 2_000_000_000;

/// Arm history carried from one cycle to the next.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub(crate) struct ArmState {
    /// The safety epoch the plant was last re-armed under.
    pub armed_epoch: Option<u64>,
    /// An epoch the kernel stopped under (its safety state went stale, or someone
    /// forged one): it never arms the kernel again, only the operator's re-arm (a new
    /// epoch) does.
    pub spent_epoch: Option<u64>,
    /// Whether the last cycle was armed.
    pub was_armed: bool,
}

/// What the loop has seen this cycle (the drained inputs).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Observed<'a> {
    pub now_ns: u64,
    /// Termination requested: this is the last cycle.
    pub stopping: bool,
    /// The newest verified safety state.
    pub safety: Option<SafetyState>,
    /// When a safety state last failed verification.
    pub forged_at: Option<u64>,
    /// The newest sample of each of the machine's towers.
    pub towers: &'a [Option<RtkSample>],
    /// Per drive bus: its newest status ...
    pub drive_status: &'a [Option<DriveStatus>],
    /// ... and the ids of the configured drives on it, in config order.
    pub drive_ids: &'a [Vec<u8>],
    /// Whether the machine steers (a steering status is expected).
    pub has_steering: bool,
    /// The newest steering status.
    pub steering: Option<SteeringStatus>,
}

/// What this cycle does.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Verdict {
    /// Armed and nothing in the way: step on each new measurement.
    Run,
    /// Armed, but an input is stale or an actuator unhealthy: latch this hold (unless
    /// the controller has latched a stop already).
    Hold(Hold),
    /// Not armed (or shutting down): stopped, for the safety side's reason.
    Stop(Hold),
}

/// What the arm history asks of the plant this cycle.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum ArmAction {
    /// Nothing.
    Keep,
    /// A new epoch armed the kernel: re-arm the controller, start its steps afresh.
    Rearm,
    /// Disarmed (or never armed yet): latch this stop once.
    Hold(Hold),
}

/// The decision of one cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Decision {
    pub verdict: Verdict,
    pub action: ArmAction,
    /// The arm history for the next cycle.
    pub arm: ArmState,
    /// The supervisor offers `Armed` (fresh) and the kernel is not stopping, whether
    /// or not the kernel takes it.
    pub offered: bool,
    /// A forged safety state arrived within [`FORGED_HOLD_NS`].
    pub intruded: bool,
    /// Epoch of the newest safety state (0 for none).
    pub safety_epoch: u64,
    /// What would stop the machine at once if it were armed (the first stale input or
    /// unhealthy actuator).
    pub kernel_hold: Option<Hold>,
    pub stale_input: bool,
    pub device_fault: bool,
    /// The steering status if fresh (what a step may use).
    pub steering: Option<SteeringStatus>,
}

impl Decision {
    pub fn armed(&self) -> bool {
        !matches!(self.verdict, Verdict::Stop(_))
    }

    /// Why the kernel is not armed (`None` while armed).
    pub fn safety_why(&self) -> Option<Hold> {
        match self.verdict {
            Verdict::Stop(h) => Some(h),
            Verdict::Run | Verdict::Hold(_) => None,
        }
    }
}

/// Measured within the limit: counted from the epoch, so the DTU's delay is inside it
/// and a flushed backlog of old fixes is stale on arrival.
pub(crate) fn tower_fresh(s: &RtkSample, now_ns: u64, lim: &Staleness) -> bool {
    s.epoch_ns()
        .is_some_and(|e| now_ns.saturating_sub(e) <= lim.rtk_ns)
}

/// The decision of one cycle; `arm` is the history from the last one.
pub(crate) fn decide(o: &Observed<'_>, arm: ArmState, lim: &Staleness) -> Decision {
    let now = o.now_ns;
    let mut next = arm;
    // Someone else publishes on `safety`: no driving under the current epoch (only the
    // operator's re-arm, a new epoch, after the intruder has gone quiet).
    let intruded = o
        .forged_at
        .is_some_and(|t| now.saturating_sub(t) <= FORGED_HOLD_NS);
    if intruded {
        next.spent_epoch = Some(o.safety.map_or(0, |s| s.epoch));
    }
    // Armed only by a fresh, well-formed Armed state.
    let safety_fresh = o
        .safety
        .is_some_and(|s| now.saturating_sub(s.issued_mono_ns) <= lim.safety_ns);
    let offered = !o.stopping && safety_fresh && o.safety.is_some_and(|s| s.is_armed());
    let safety_epoch = o.safety.map_or(0, |s| s.epoch);
    let armed = offered && next.spent_epoch != Some(safety_epoch);
    let mut action = ArmAction::Keep;
    let safety_why = (!armed).then(|| safety_hold(o, intruded, safety_fresh));
    if armed {
        if next.armed_epoch != Some(safety_epoch) {
            action = ArmAction::Rearm;
            next.armed_epoch = Some(safety_epoch);
        }
    } else if let Some(why) = safety_why
        && (arm.was_armed || next.armed_epoch.is_none())
    {
        action = ArmAction::Hold(why);
        if arm.was_armed {
            next.spent_epoch = next.armed_epoch;
        }
    }
    next.was_armed = armed;

    let health = assess(o, lim);
    let verdict = match (safety_why, health.hold) {
        (Some(why), _) => Verdict::Stop(why),
        (None, Some(h)) => Verdict::Hold(h),
        (None, None) => Verdict::Run,
    };
    Decision {
        verdict,
        action,
        arm: next,
        offered,
        intruded,
        safety_epoch,
        kernel_hold: health.hold,
        stale_input: health.stale_input,
        device_fault: health.device_fault,
        steering: health.steering,
    }
}

/// Why a kernel that is not armed is stopped, most urgent first.
fn safety_hold(o: &Observed<'_>, intruded: bool, safety_fresh: bool) -> Hold {
    if o.stopping {
        Hold {
            reason: StopReason::Shutdown,
            detail: 0,
        }
    } else if intruded {
        Hold {
            reason: StopReason::SafetyIntrusion,
            detail: 0,
        }
    } else if !safety_fresh && o.safety.is_some() {
        Hold {
            reason: StopReason::StaleSample,
            detail: detail::SAFETY,
        }
    } else {
        // the supervisor's own reason
        let s = o.safety.unwrap_or_default();
        Hold {
            reason: match StopReason::try_from(s.reason) {
                Ok(StopReason::None) | Err(_) => StopReason::NotArmed,
                Ok(r) => r,
            },
            detail: s.detail,
        }
    }
}

/// Staleness of the inputs and health of the actuators.
struct Health {
    /// The first problem found (towers, then drives, then steering).
    hold: Option<Hold>,
    stale_input: bool,
    device_fault: bool,
    steering: Option<SteeringStatus>,
}

fn assess(o: &Observed<'_>, lim: &Staleness) -> Health {
    let now = o.now_ns;
    let mut h = Health {
        hold: None,
        stale_input: false,
        device_fault: false,
        steering: None,
    };
    for (i, s) in o.towers.iter().enumerate() {
        if !s.is_some_and(|s| tower_fresh(&s, now, lim)) {
            h.stale_input = true;
            h.hold.get_or_insert(Hold {
                reason: StopReason::StaleSample,
                detail: i as u32,
            });
        }
    }
    for (b, (status, ids)) in o.drive_status.iter().zip(o.drive_ids).enumerate() {
        match status {
            Some(st) if now.saturating_sub(st.publish_mono_ns) <= lim.actuator_status_ns => {
                for &id in ids {
                    match st.active().iter().find(|f| f.drive_id == id) {
                        Some(f) if f.fault_code != 0 => {
                            h.device_fault = true;
                            h.hold.get_or_insert(Hold {
                                reason: StopReason::DriveFault,
                                detail: (u32::from(id) << 16) | u32::from(f.fault_code),
                            });
                        }
                        Some(f) if f.online == 1 => {}
                        _ => {
                            h.device_fault = true;
                            h.hold.get_or_insert(Hold {
                                reason: StopReason::ActuatorOffline,
                                detail: u32::from(id),
                            });
                        }
                    }
                }
            }
            _ => {
                h.stale_input = true;
                h.hold.get_or_insert(Hold {
                    reason: StopReason::StaleSample,
                    detail: detail::ACTUATOR + b as u32,
                });
            }
        }
    }
    h.steering = o
        .steering
        .filter(|s| now.saturating_sub(s.publish_mono_ns) <= lim.actuator_status_ns);
    if o.has_steering {
        steering_health(&mut h);
    }
    h
}

fn steering_health(h: &mut Health) {
    match &h.steering {
        Some(s) => {
            if let Some((w, f)) = s
                .wheels
                .iter()
                .enumerate()
                .find(|(_, f)| f.fault_code != 0 || f.online != 1)
            {
                h.device_fault = true;
                h.hold.get_or_insert(if f.fault_code != 0 {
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
            h.stale_input = true;
            h.hold.get_or_insert(Hold {
                reason: StopReason::StaleSample,
                detail: detail::ACTUATOR,
            });
        }
    }
}

#[cfg(test)]
mod tests;
