//! The cycle decision, one case per rule: each would fail a wrong implementation
//! (arming without a fresh `Armed`, re-arming a spent epoch, ignoring a stale input
//! or an unhealthy actuator, or reporting the wrong reason).

use fieldctl_ipc::msg::{
    DriveFeedback, DriveStatus, EpochSource, RtkSample, SafetyMode, SafetyState, SteeringStatus,
    StopReason,
};

use super::*;

const MS: u64 = 1_000_000;
/// A "now" far from zero, so that saturating subtractions do not hide anything.
const T0: u64 = 1_000_000 * MS;

fn lim() -> Staleness {
    Staleness {
        rtk_ns: 200 * MS,
        actuator_status_ns: 300 * MS,
        safety_ns: 500 * MS,
    }
}

fn armed_state(epoch: u64, issued: u64) -> SafetyState {
    SafetyState {
        epoch,
        issued_mono_ns: issued,
        mode: SafetyMode::Armed as u8,
        ..Default::default()
    }
}

fn stopped_state(epoch: u64, issued: u64, reason: StopReason, detail: u32) -> SafetyState {
    SafetyState {
        epoch,
        issued_mono_ns: issued,
        mode: SafetyMode::SafeStopped as u8,
        reason: reason.code(),
        detail,
        ..Default::default()
    }
}

fn fix(epoch: u64) -> Option<RtkSample> {
    Some(RtkSample {
        epoch_mono_ns: epoch,
        epoch_source: EpochSource::ReceiverUtc as u8,
        fix_quality: 4,
        ..Default::default()
    })
}

fn drives(publish: u64, fb: &[(u8, u16, u8)]) -> Option<DriveStatus> {
    let mut st = DriveStatus {
        publish_mono_ns: publish,
        count: fb.len() as u8,
        ..Default::default()
    };
    for (slot, &(id, fault, online)) in st.drives.iter_mut().zip(fb) {
        *slot = DriveFeedback {
            drive_id: id,
            fault_code: fault,
            online,
            ..Default::default()
        };
    }
    Some(st)
}

fn steering(publish: u64) -> SteeringStatus {
    let mut s = SteeringStatus {
        publish_mono_ns: publish,
        ..Default::default()
    };
    for w in s.wheels.iter_mut() {
        w.online = 1;
    }
    s
}

/// An irrigator with two towers and one bus of drives 1 and 2, all fresh and healthy.
struct World {
    now: u64,
    stopping: bool,
    safety: Option<SafetyState>,
    forged_at: Option<u64>,
    towers: Vec<Option<RtkSample>>,
    drive_status: Vec<Option<DriveStatus>>,
    drive_ids: Vec<Vec<u8>>,
    has_steering: bool,
    steering: Option<SteeringStatus>,
}

impl World {
    fn irrigator() -> Self {
        World {
            now: T0,
            stopping: false,
            safety: Some(armed_state(7, T0 - MS)),
            forged_at: None,
            towers: vec![fix(T0 - 10 * MS), fix(T0 - 12 * MS)],
            drive_status: vec![drives(T0 - MS, &[(1, 0, 1), (2, 0, 1)])],
            drive_ids: vec![vec![1, 2]],
            has_steering: false,
            steering: None,
        }
    }

    fn sprayer() -> Self {
        World {
            towers: vec![fix(T0 - 10 * MS)],
            drive_status: Vec::new(),
            drive_ids: Vec::new(),
            has_steering: true,
            steering: Some(steering(T0 - MS)),
            ..World::irrigator()
        }
    }

    fn decide(&self, arm: ArmState) -> Decision {
        let o = Observed {
            now_ns: self.now,
            stopping: self.stopping,
            safety: self.safety,
            forged_at: self.forged_at,
            towers: &self.towers,
            drive_status: &self.drive_status,
            drive_ids: &self.drive_ids,
            has_steering: self.has_steering,
            steering: self.steering,
        };
        decide(&o, arm, &lim())
    }
}

fn hold(reason: StopReason, detail: u32) -> Hold {
    Hold { reason, detail }
}

/// The arm history after the kernel armed under `epoch`.
fn armed_under(epoch: u64) -> ArmState {
    ArmState {
        armed_epoch: Some(epoch),
        spent_epoch: None,
        was_armed: true,
    }
}

#[test]
fn a_fresh_armed_state_arms_and_rearms_once_per_epoch() {
    let w = World::irrigator();
    let d = w.decide(ArmState::default());
    assert_eq!(d.verdict, Verdict::Run);
    assert!(d.armed() && d.offered);
    assert_eq!(d.action, ArmAction::Rearm);
    assert_eq!(d.arm, armed_under(7));
    assert_eq!(d.safety_epoch, 7);
    assert_eq!(d.safety_why(), None);
    assert_eq!(
        (d.kernel_hold, d.stale_input, d.device_fault),
        (None, false, false)
    );
    // the next cycle under the same epoch only runs
    let d2 = w.decide(d.arm);
    assert_eq!((d2.verdict, d2.action), (Verdict::Run, ArmAction::Keep));
    assert_eq!(d2.arm, d.arm);
}

#[test]
fn no_safety_state_is_starting_stopped_and_held_once() {
    let w = World {
        safety: None,
        ..World::irrigator()
    };
    let d = w.decide(ArmState::default());
    let why = hold(StopReason::NotArmed, 0);
    assert_eq!(d.verdict, Verdict::Stop(why));
    assert!(!d.armed() && !d.offered);
    // never armed: the plant is held at once ...
    assert_eq!(d.action, ArmAction::Hold(why));
    assert_eq!(d.safety_epoch, 0);
    // ... and once only: the hold is latched in the controller
    let once = ArmState {
        armed_epoch: Some(3),
        ..ArmState::default()
    };
    assert_eq!(w.decide(once).action, ArmAction::Keep);
}

#[test]
fn the_supervisors_stop_reason_and_detail_are_reported() {
    let w = World {
        safety: Some(stopped_state(8, T0 - MS, StopReason::EmergencyStop, 42)),
        ..World::irrigator()
    };
    let d = w.decide(armed_under(7));
    let why = hold(StopReason::EmergencyStop, 42);
    assert_eq!(d.verdict, Verdict::Stop(why));
    assert_eq!(d.action, ArmAction::Hold(why));
    // disarmed from armed: the epoch is spent
    assert_eq!(d.arm.spent_epoch, Some(7));
    assert!(!d.arm.was_armed);
    // a stop without a reason reads as not armed
    let w = World {
        safety: Some(stopped_state(8, T0 - MS, StopReason::None, 0)),
        ..World::irrigator()
    };
    assert_eq!(
        w.decide(armed_under(7)).verdict,
        Verdict::Stop(hold(StopReason::NotArmed, 0))
    );
}

#[test]
fn a_stale_safety_state_stops_and_its_epoch_never_arms_again() {
    let mut w = World {
        safety: Some(armed_state(7, T0 - 501 * MS)),
        ..World::irrigator()
    };
    let d = w.decide(armed_under(7));
    let why = hold(StopReason::StaleSample, detail::SAFETY);
    assert_eq!(d.verdict, Verdict::Stop(why));
    assert!(!d.offered);
    assert_eq!(d.action, ArmAction::Hold(why));
    assert_eq!(d.arm.spent_epoch, Some(7));
    // exactly at the limit it is still fresh
    w.safety = Some(armed_state(7, T0 - 500 * MS));
    assert_eq!(w.decide(armed_under(7)).verdict, Verdict::Run);
    // fresh again under the spent epoch: offered, but the kernel holds
    let d2 = w.decide(d.arm);
    assert!(d2.offered && !d2.armed());
    assert_eq!(d2.verdict, Verdict::Stop(hold(StopReason::NotArmed, 0)));
    assert_eq!(d2.action, ArmAction::Keep);
    // the operator's re-arm (a new epoch) arms it
    w.safety = Some(armed_state(8, T0 - MS));
    let d3 = w.decide(d2.arm);
    assert_eq!((d3.verdict, d3.action), (Verdict::Run, ArmAction::Rearm));
    assert_eq!(d3.arm.armed_epoch, Some(8));
}

#[test]
fn shutting_down_stops_whatever_the_supervisor_says() {
    let w = World {
        stopping: true,
        ..World::irrigator()
    };
    let d = w.decide(armed_under(7));
    assert!(!d.offered);
    assert_eq!(d.verdict, Verdict::Stop(hold(StopReason::Shutdown, 0)));
}

#[test]
fn a_forged_safety_state_spends_the_epoch_for_the_hold_time() {
    let mut w = World {
        forged_at: Some(T0 - FORGED_HOLD_NS),
        ..World::irrigator()
    };
    let d = w.decide(armed_under(7));
    assert!(d.intruded && d.offered);
    assert_eq!(
        d.verdict,
        Verdict::Stop(hold(StopReason::SafetyIntrusion, 0))
    );
    assert_eq!(d.arm.spent_epoch, Some(7));
    // the intruder gone quiet: still not under the spent epoch, and not an intrusion
    w.forged_at = Some(T0 - FORGED_HOLD_NS - 1);
    let d2 = w.decide(d.arm);
    assert!(!d2.intruded && !d2.armed());
    assert_eq!(d2.verdict, Verdict::Stop(hold(StopReason::NotArmed, 0)));
    // a new epoch arms
    w.safety = Some(armed_state(8, T0 - MS));
    assert_eq!(w.decide(d2.arm).verdict, Verdict::Run);
}

#[test]
fn a_stale_or_missing_tower_holds_naming_the_first() {
    let mut w = World::irrigator();
    w.towers[1] = fix(T0 - 201 * MS);
    let d = w.decide(armed_under(7));
    assert_eq!(d.verdict, Verdict::Hold(hold(StopReason::StaleSample, 1)));
    assert!(d.armed() && d.stale_input && !d.device_fault);
    // the first stale tower wins
    w.towers[0] = None;
    assert_eq!(
        w.decide(armed_under(7)).verdict,
        Verdict::Hold(hold(StopReason::StaleSample, 0))
    );
    // a sample without an epoch is stale
    w.towers = vec![
        Some(RtkSample {
            epoch_source: EpochSource::Unknown as u8,
            ..fix(T0).unwrap()
        }),
        fix(T0),
    ];
    assert_eq!(
        w.decide(armed_under(7)).verdict,
        Verdict::Hold(hold(StopReason::StaleSample, 0))
    );
    // exactly at the limit is fresh
    w.towers = vec![fix(T0 - 200 * MS), fix(T0)];
    assert_eq!(w.decide(armed_under(7)).verdict, Verdict::Run);
}

#[test]
fn not_armed_the_would_be_hold_is_still_reported() {
    let mut w = World {
        safety: None,
        ..World::irrigator()
    };
    w.towers[0] = None;
    let d = w.decide(ArmState::default());
    assert_eq!(d.verdict, Verdict::Stop(hold(StopReason::NotArmed, 0)));
    assert_eq!(d.kernel_hold, Some(hold(StopReason::StaleSample, 0)));
    assert!(d.stale_input);
}

#[test]
fn drive_faults_and_offline_drives_hold_naming_the_drive() {
    let mut w = World::irrigator();
    w.drive_status[0] = drives(T0 - MS, &[(1, 0, 1), (2, 0x31, 1)]);
    let d = w.decide(armed_under(7));
    assert_eq!(
        d.verdict,
        Verdict::Hold(hold(StopReason::DriveFault, (2 << 16) | 0x31))
    );
    assert!(d.device_fault && !d.stale_input);
    // offline
    w.drive_status[0] = drives(T0 - MS, &[(1, 0, 0), (2, 0, 1)]);
    assert_eq!(
        w.decide(armed_under(7)).verdict,
        Verdict::Hold(hold(StopReason::ActuatorOffline, 1))
    );
    // a configured drive missing from the status is offline
    w.drive_status[0] = drives(T0 - MS, &[(1, 0, 1)]);
    let d = w.decide(armed_under(7));
    assert_eq!(
        d.verdict,
        Verdict::Hold(hold(StopReason::ActuatorOffline, 2))
    );
    assert!(d.device_fault);
    // a drive on the bus that is not configured does not matter
    w.drive_status[0] = drives(T0 - MS, &[(1, 0, 1), (2, 0, 1), (3, 9, 0)]);
    assert_eq!(w.decide(armed_under(7)).verdict, Verdict::Run);
}

#[test]
fn a_stale_or_silent_drive_bus_holds_naming_the_bus() {
    let mut w = World::irrigator();
    w.drive_ids.push(vec![3]);
    w.drive_status.push(drives(T0 - 301 * MS, &[(3, 0, 1)]));
    let d = w.decide(armed_under(7));
    assert_eq!(
        d.verdict,
        Verdict::Hold(hold(StopReason::StaleSample, detail::ACTUATOR + 1))
    );
    assert!(d.stale_input && !d.device_fault);
    w.drive_status[1] = None;
    assert_eq!(
        w.decide(armed_under(7)).verdict,
        Verdict::Hold(hold(StopReason::StaleSample, detail::ACTUATOR + 1))
    );
    w.drive_status[1] = drives(T0 - 300 * MS, &[(3, 0, 1)]);
    assert_eq!(w.decide(armed_under(7)).verdict, Verdict::Run);
}

#[test]
fn towers_come_before_actuators() {
    let mut w = World::irrigator();
    w.towers[1] = None;
    w.drive_status[0] = drives(T0 - MS, &[(1, 5, 1), (2, 0, 1)]);
    let d = w.decide(armed_under(7));
    assert_eq!(d.verdict, Verdict::Hold(hold(StopReason::StaleSample, 1)));
    // both problems are reported in the flags
    assert!(d.stale_input && d.device_fault);
}

#[test]
fn steering_health_and_staleness() {
    let mut w = World::sprayer();
    let d = w.decide(armed_under(7));
    assert_eq!(d.verdict, Verdict::Run);
    assert_eq!(d.steering, w.steering);
    // a wheel fault names the wheel and the code
    let mut s = steering(T0 - MS);
    s.wheels[2].fault_code = 0x12;
    w.steering = Some(s);
    let d = w.decide(armed_under(7));
    assert_eq!(
        d.verdict,
        Verdict::Hold(hold(StopReason::DriveFault, (2 << 16) | 0x12))
    );
    assert!(d.device_fault);
    // an offline wheel
    let mut s = steering(T0 - MS);
    s.wheels[1].online = 0;
    w.steering = Some(s);
    assert_eq!(
        w.decide(armed_under(7)).verdict,
        Verdict::Hold(hold(StopReason::ActuatorOffline, 1))
    );
    // stale: held, and a step does not get it
    w.steering = Some(steering(T0 - 301 * MS));
    let d = w.decide(armed_under(7));
    assert_eq!(
        d.verdict,
        Verdict::Hold(hold(StopReason::StaleSample, detail::ACTUATOR))
    );
    assert!(d.stale_input);
    assert_eq!(d.steering, None);
    // none at all
    w.steering = None;
    assert_eq!(
        w.decide(armed_under(7)).verdict,
        Verdict::Hold(hold(StopReason::StaleSample, detail::ACTUATOR))
    );
}

#[test]
fn a_machine_without_steering_ignores_a_steering_status() {
    let mut w = World::irrigator();
    w.steering = Some(steering(T0 - 10_000 * MS));
    let d = w.decide(armed_under(7));
    assert_eq!(d.verdict, Verdict::Run);
    assert!(!d.stale_input);
}
