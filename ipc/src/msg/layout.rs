//! Pins size and alignment of every message. If one of these fails you changed a
//! layout: bump the version in its `type_name` and update the figure here.
use super::*;
use core::mem::{align_of, size_of};
use iceoryx2::prelude::ZeroCopySend;

fn check<T: ZeroCopySend>(name: &str, size: usize) {
    // SAFETY: type_name only returns the static string of the derive.
    assert_eq!(unsafe { <T as ZeroCopySend>::type_name() }, name);
    assert_eq!(size_of::<T>(), size, "{name} size");
    assert_eq!(align_of::<T>(), 8, "{name} align");
}

#[test]
fn message_layouts_are_pinned() {
    check::<RtkSample>("fieldctl.RtkSample.v2", 88);
    check::<ImuSample>("fieldctl.ImuSample.v1", 72);
    check::<DriveCommand>("fieldctl.DriveCommand.v1", 32 + 16 * 16);
    check::<DriveStatus>("fieldctl.DriveStatus.v3", 32 + 16 * 48);
    check::<SteeringCommand>("fieldctl.SteeringCommand.v1", 32 + 4 * 16);
    check::<SteeringStatus>("fieldctl.SteeringStatus.v2", 24 + 4 * 32);
    check::<PumpCommand>("fieldctl.PumpCommand.v1", 40);
    check::<PumpStatus>("fieldctl.PumpStatus.v1", 32);
    check::<SafetyState>("fieldctl.SafetyState.v2", 104);
    check::<Heartbeat>("fieldctl.Heartbeat.v2", 88);
    check::<KernelStatus>("fieldctl.KernelStatus.v4", 88 + 8 * 24);
    check::<LatencySnapshot>("fieldctl.LatencySnapshot.v1", 56 + 8 * 80);
    check::<CycleTrace>(
        "fieldctl.CycleTrace.v1",
        40 + 16 * (2 + MAX_TOWERS + MAX_DRIVE_BUSES) + 8,
    );
    assert_eq!(size_of::<CycleTrace>(), 352);
    assert_eq!(size_of::<SampleRef>(), 16);
    check::<RecorderStatus>("fieldctl.RecorderStatus.v1", 64 + 96);
    assert_eq!(size_of::<DriveSetpoint>(), 16);
    assert_eq!(size_of::<DriveFeedback>(), 48);
    assert_eq!(size_of::<WheelSetpoint>(), 16);
    assert_eq!(size_of::<WheelFeedback>(), 32);
    assert_eq!(size_of::<TowerStatus>(), 24);
    assert_eq!(size_of::<HistogramSummary>(), 80);
}

#[test]
fn enum_codes_roundtrip_and_reject_unknown() {
    for &q in FixQuality::ALL {
        assert_eq!(FixQuality::try_from(q.code()), Ok(q));
    }
    assert_eq!(FixQuality::RtkFixed.code(), 4);
    assert_eq!(FixQuality::RtkFloat.code(), 5);
    assert_eq!(FixQuality::DeadReckoning.code(), 6);
    assert_eq!(
        FixQuality::try_from(3),
        Err(UnknownCode {
            kind: "FixQuality",
            code: 3
        })
    );
    for &r in StopReason::ALL {
        assert_eq!(StopReason::try_from(r.code()), Ok(r));
    }
    assert!(StopReason::try_from(200).is_err());
    assert!(Role::try_from(0).is_err());
}

#[test]
fn safety_default_is_safe_stopped_and_unknown_mode_is_not_armed() {
    let mut s = SafetyState::default();
    assert_eq!(s.mode(), Ok(SafetyMode::SafeStopped));
    assert!(!s.is_armed());
    s.mode = 1;
    assert!(s.is_armed());
    s.mode = 7;
    assert!(!s.is_armed());
    assert!(s.mode().is_err());
}

#[test]
fn active_slices_clamp_count() {
    let mut c = DriveCommand {
        count: 3,
        ..Default::default()
    };
    assert_eq!(c.active().len(), 3);
    c.count = 200;
    assert_eq!(c.active().len(), MAX_DRIVES);
}
