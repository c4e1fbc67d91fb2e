//! The actuator side: drive (VFD) commands and status, steering commands and status,
//! the pump.

use iceoryx2::prelude::ZeroCopySend;

use super::*;

/// One VFD setpoint inside a [`DriveCommand`].
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct DriveSetpoint {
    /// Measurement epoch (CLOCK_MONOTONIC) of the oldest sensor sample this setpoint
    /// was computed from. The drive status echoes it so the kernel and the supervisor
    /// measure sensor-to-actuator latency from the epoch to the write acknowledgement.
    pub source_mono_ns: u64,
    /// Output frequency, Hz, >= 0 (direction is separate).
    pub freq_hz: f32,
    /// Logical drive id (irrigator: 0 = main-left, 1 = main-right, 1+i = sub-tower i;
    /// see docs/ipc.md).
    pub drive_id: u8,
    /// Modbus slave address on the bus.
    pub slave_addr: u8,
    /// [`Direction`] code.
    pub direction: u8,
    /// 1 = run, 0 = stop (ramp down).
    pub run: u8,
}

impl DriveSetpoint {
    /// A stop setpoint for the drive.
    pub const fn stop(drive_id: u8, slave_addr: u8, source_mono_ns: u64) -> Self {
        Self {
            source_mono_ns,
            freq_hz: 0.0,
            drive_id,
            slave_addr,
            direction: Direction::Forward as u8,
            run: 0,
        }
    }
}

/// Setpoints for all VFDs of one drive bus, published once per kernel cycle.
///
/// Service: [`crate::names::Names::drive_cmd`]. Entries `0..count` are valid.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("fieldctl.DriveCommand.v1")]
pub struct DriveCommand {
    pub seq: u64,
    /// When the kernel published it.
    pub issued_mono_ns: u64,
    /// [`SafetyState::epoch`] the kernel saw when computing this; bridges drop commands
    /// from an older epoch than the safety state they hold.
    pub safety_epoch: u64,
    pub count: u8,
    pub _reserved: [u8; 7],
    pub drives: [DriveSetpoint; MAX_DRIVES],
}

/// Feedback of one VFD inside a [`DriveStatus`].
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct DriveFeedback {
    /// When the drive acknowledged the last setpoint write (Modbus write reply).
    pub ack_mono_ns: u64,
    /// `source_mono_ns` of the setpoint that write carried.
    pub acked_source_mono_ns: u64,
    /// `DriveCommand::seq` of that setpoint.
    pub acked_cmd_seq: u64,
    /// When the status registers below were read.
    pub read_mono_ns: u64,
    /// Actual output frequency, Hz.
    pub actual_freq_hz: f32,
    /// Drive status word (vendor bits, see docs/protocols.md).
    pub status_word: u16,
    /// Drive fault code, 0 = none.
    pub fault_code: u16,
    pub drive_id: u8,
    pub slave_addr: u8,
    /// 1 if the drive answered its last poll.
    pub online: u8,
    /// [`Direction`] code actually running.
    pub direction: u8,
    /// The drive's comm-loss protection ([`protection`] codes): a drive whose
    /// protection could not be written and read back is never given a run command.
    pub protection: u8,
    /// 1 if the acknowledged write (`ack_mono_ns`) was a run command, 0 a stop (the
    /// kernel's, a safe stop, or the safe command written in place of a setpoint too
    /// old for the budget).
    pub acked_run: u8,
    pub _reserved: [u8; 2],
}

/// [`DriveFeedback::protection`] codes.
pub mod protection {
    /// No comm-loss register configured for this drive.
    pub const NOT_CONFIGURED: u8 = 0;
    /// Being written / read back; no run command yet.
    pub const PENDING: u8 = 1;
    /// Written and read back: the drive may run.
    pub const VERIFIED: u8 = 2;
    /// Refused or read back wrong: the drive is never run.
    pub const FAILED: u8 = 3;
}

/// Feedback of all VFDs of one drive bus.
///
/// Service: [`crate::names::Names::drive_status`]. Entries `0..count` are valid.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("fieldctl.DriveStatus.v3")]
pub struct DriveStatus {
    pub seq: u64,
    pub publish_mono_ns: u64,
    /// Run setpoints the bridge refused at the last point since it started: their
    /// source epoch plus the bus's worst write-and-acknowledge time would have been
    /// over the budget, so the drive's safe command was written instead (wraps).
    pub late_setpoints: u32,
    /// Run writes acknowledged later than the budget after their source epoch since
    /// the bridge started (the age check's miss; 0 when it holds; wraps).
    pub late_acks: u32,
    pub count: u8,
    pub _reserved: [u8; 7],
    pub drives: [DriveFeedback; MAX_DRIVES],
}

/// One wheel setpoint of the 4WS sprayer.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct WheelSetpoint {
    /// Steering angle, rad, positive turns the wheel left (counter-clockwise from above).
    pub angle_rad: f32,
    /// Wheel ground speed, m/s, signed (negative = reverse).
    pub speed_mps: f32,
    /// 1 = hold the current angle and stop the wheel (safe).
    pub hold: u8,
    pub _reserved: [u8; 7],
}

/// Steering and wheel-speed setpoints of the sprayer. Wheel order: front-left,
/// front-right, rear-left, rear-right.
///
/// Service: [`crate::names::Names::steer_cmd`].
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("fieldctl.SteeringCommand.v1")]
pub struct SteeringCommand {
    pub seq: u64,
    pub issued_mono_ns: u64,
    pub source_mono_ns: u64,
    pub safety_epoch: u64,
    pub wheels: [WheelSetpoint; MAX_WHEELS],
}

/// Feedback of one steered wheel.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct WheelFeedback {
    pub ack_mono_ns: u64,
    pub acked_source_mono_ns: u64,
    /// Measured steering angle, rad.
    pub angle_rad: f32,
    /// Measured wheel speed, m/s.
    pub speed_mps: f32,
    pub fault_code: u16,
    pub online: u8,
    /// 1 if the acknowledged frame set (`ack_mono_ns`) drove this wheel, 0 if it halted
    /// and held it (a hold, a safe stop, or a setpoint refused as too old).
    pub acked_run: u8,
    pub _reserved: [u8; 4],
}

/// Steering feedback of the sprayer, same wheel order as [`SteeringCommand`].
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("fieldctl.SteeringStatus.v2")]
pub struct SteeringStatus {
    pub seq: u64,
    pub publish_mono_ns: u64,
    /// Driving setpoints refused at the last point (see [`DriveStatus::late_setpoints`]):
    /// the wheels were halted and held instead (wraps).
    pub late_setpoints: u32,
    /// Driving frame sets handed to the adapter later than the budget after their
    /// source epoch (wraps).
    pub late_acks: u32,
    pub wheels: [WheelFeedback; MAX_WHEELS],
}

/// Spray pump command.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("fieldctl.PumpCommand.v1")]
pub struct PumpCommand {
    pub seq: u64,
    pub issued_mono_ns: u64,
    pub source_mono_ns: u64,
    pub safety_epoch: u64,
    /// Pump duty or pressure setpoint, 0..=1 of full scale.
    pub duty: f32,
    /// 1 = pump on.
    pub on: u8,
    pub _reserved: [u8; 3],
}

/// Spray pump feedback.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("fieldctl.PumpStatus.v1")]
pub struct PumpStatus {
    pub seq: u64,
    pub ack_mono_ns: u64,
    pub acked_source_mono_ns: u64,
    pub fault_code: u16,
    /// 1 = pump running.
    pub running: u8,
    pub online: u8,
    pub _reserved: [u8; 4],
}

impl DriveCommand {
    /// The valid entries.
    pub fn active(&self) -> &[DriveSetpoint] {
        &self.drives[..(self.count as usize).min(MAX_DRIVES)]
    }
}

impl DriveStatus {
    /// The valid entries.
    pub fn active(&self) -> &[DriveFeedback] {
        &self.drives[..(self.count as usize).min(MAX_DRIVES)]
    }
}

impl WheelSetpoint {
    /// Hold angle, zero speed.
    pub const HOLD: WheelSetpoint = WheelSetpoint {
        angle_rad: 0.0,
        speed_mps: 0.0,
        hold: 1,
        _reserved: [0; 7],
    };
}
