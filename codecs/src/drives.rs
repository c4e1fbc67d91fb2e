//! Modbus register maps of the VFD models fieldctl drives, and the scaling between
//! engineering units (Hz, s) and register values.
//!
//! The maps follow the common "0x2000 control word / 0x2001 setpoint" convention of
//! Chinese general-purpose drives. Addresses and scaling come from the vendors'
//! published communication appendices (see `docs/protocols.md`); firmware revisions
//! differ, so a deployer must check them against the manual of the actual drive and
//! override any register in the config.

use serde::Deserialize;

/// A drive model with a built-in register map.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DriveModel {
    /// SKI600-style (the irrigator paper's drive): INVT-compatible register layout.
    Ski600,
    /// INVT Goodrive GD20 / GD200A.
    InvtGd,
    /// Inovance MD280 / MD380 / MD500.
    InovanceMd,
}

/// How the frequency setpoint register is scaled.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SetpointScale {
    /// Register = Hz / lsb_hz (e.g. 0.01 Hz per count).
    Hz { lsb_hz: f32 },
    /// Register = Hz / max_hz * full_scale (Inovance: 10000 = 100.00 % of F0-10).
    PercentOfMax { max_hz: f32, full_scale: u16 },
}

/// Decoded run state from the status register.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RunState {
    RunningForward,
    RunningReverse,
    Stopped,
    Faulted,
    /// A value the map does not know (vendor-specific).
    Other(u16),
}

/// A drive's register map (all addresses are Modbus holding-register addresses).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriveMap {
    pub control_reg: u16,
    pub cmd_run_forward: u16,
    pub cmd_run_reverse: u16,
    /// Ramp-down stop (the drive decelerates on its deceleration time).
    pub cmd_stop: u16,
    /// The drive's fastest stop over the control word, written on a safe stop to a
    /// drive configured `safe_stop = "quick"`; `None`: the map has none (such a config
    /// is refused). The built-in models have no quick-*deceleration* command on the
    /// control word: theirs is the emergency/free stop, which cuts the output (the
    /// motor coasts); a map with a real quick-stop command sets `registers.quick_stop`.
    pub cmd_quick_stop: Option<u16>,
    /// Fault-reset command, written to the control word (FC06). The drive acts on the
    /// change to this value (a rising edge of its reset input), so the bridge writes it
    /// once and then the stop command again.
    pub cmd_fault_reset: u16,
    /// Fault code the drive latches on loss of communication (its RS-485 timeout).
    /// The only fault a bridge resets, on an operator's order (`fieldctl reset-faults`):
    /// its cause, the dead bridge, is gone once a bridge talks to the drive again. Every
    /// other fault needs a person at the drive.
    pub comm_loss_fault: u16,
    pub setpoint_reg: u16,
    pub setpoint: SetpointScale,
    pub status_reg: u16,
    pub status_forward: u16,
    pub status_reverse: u16,
    pub status_stopped: u16,
    pub status_fault: Option<u16>,
    pub output_freq_reg: u16,
    /// Hz per count of the output frequency register.
    pub output_freq_lsb_hz: f32,
    /// Fault code register, 0 = no fault.
    pub fault_reg: u16,
    /// Communication-loss timeout parameter, if the model has a known one.
    pub comm_timeout_reg: Option<u16>,
    /// Seconds per count of the comm-loss timeout parameter.
    pub comm_timeout_lsb_s: f32,
    /// Highest frequency the drive accepts (Hz), used to range-check setpoints.
    pub max_hz: f32,
}

/// Setpoint or parameter out of what the drive accepts.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum ScaleError {
    #[error("frequency {hz} Hz outside 0..={max} Hz")]
    FrequencyRange { hz: f32, max: f32 },
    #[error("comm-loss timeout {s} s outside 0.1..={max} s")]
    TimeoutRange { s: f32, max: f32 },
}

impl DriveMap {
    /// Built-in map of `model` with the drive's maximum frequency `max_hz`.
    pub fn builtin(model: DriveModel, max_hz: f32) -> Self {
        match model {
            // INVT GD20/GD200A communication appendix: 2000H control (1 fwd, 2 rev,
            // 5 stop, 6 coast to stop = "emergency stop", 7 fault reset), 2001H setpoint 0.01 Hz, 2100H state
            // (1 fwd, 2 rev, 3 stopped, 4 fault), 2102H fault code, 3000H running
            // frequency 0.01 Hz, P14.04 (address 0E04H) comm timeout 0.1 s; fault
            // code 18 (0x0012) "CE", 485 communication fault.
            DriveModel::InvtGd => Self {
                control_reg: 0x2000,
                cmd_run_forward: 1,
                cmd_run_reverse: 2,
                cmd_stop: 5,
                cmd_quick_stop: Some(6),
                cmd_fault_reset: 7,
                comm_loss_fault: 0x0012,
                setpoint_reg: 0x2001,
                setpoint: SetpointScale::Hz { lsb_hz: 0.01 },
                status_reg: 0x2100,
                status_forward: 1,
                status_reverse: 2,
                status_stopped: 3,
                status_fault: Some(4),
                output_freq_reg: 0x3000,
                output_freq_lsb_hz: 0.01,
                fault_reg: 0x2102,
                comm_timeout_reg: Some(0x0E04),
                comm_timeout_lsb_s: 0.1,
                max_hz,
            },
            // SKI600-style: same control word, setpoint and fault codes as the INVT
            // layout (comm loss 0x0012); the comm-loss parameter address is not built
            // in (configure it).
            DriveModel::Ski600 => Self {
                comm_timeout_reg: None,
                ..Self::builtin(DriveModel::InvtGd, max_hz)
            },
            // Inovance MD380/MD500 manual, communication appendix: 2000H control
            // (1 fwd, 2 rev, 5 coast, 6 decelerate stop, 7 fault reset), 1000H
            // setpoint -10000..10000 = percent of F0-10 in 0.01 %, 3000H state
            // (1 fwd, 2 rev, 3 stopped), 8000H fault code, 1001H running frequency
            // 0.01 Hz, Fd-04 (FD04H) comm timeout 0.1 s; Err16 (0x0010)
            // communication fault.
            DriveModel::InovanceMd => Self {
                control_reg: 0x2000,
                cmd_run_forward: 1,
                cmd_run_reverse: 2,
                cmd_stop: 6,
                // 5 = coast to stop (free stop); the MD's emergency-stop deceleration
                // (F8-55) is a DI function, not a control-word command
                cmd_quick_stop: Some(5),
                cmd_fault_reset: 7,
                comm_loss_fault: 0x0010,
                setpoint_reg: 0x1000,
                setpoint: SetpointScale::PercentOfMax {
                    max_hz,
                    full_scale: 10_000,
                },
                status_reg: 0x3000,
                status_forward: 1,
                status_reverse: 2,
                status_stopped: 3,
                status_fault: None,
                output_freq_reg: 0x1001,
                output_freq_lsb_hz: 0.01,
                fault_reg: 0x8000,
                comm_timeout_reg: Some(0xFD04),
                comm_timeout_lsb_s: 0.1,
                max_hz,
            },
        }
    }

    /// Setpoint register value for `hz` (>= 0; the direction is in the control word).
    pub fn encode_setpoint(&self, hz: f32) -> Result<u16, ScaleError> {
        if !hz.is_finite() || hz < 0.0 || hz > self.max_hz {
            return Err(ScaleError::FrequencyRange {
                hz,
                max: self.max_hz,
            });
        }
        let raw = match self.setpoint {
            SetpointScale::Hz { lsb_hz } => libm::roundf(hz / lsb_hz),
            SetpointScale::PercentOfMax { max_hz, full_scale } => {
                libm::roundf(hz / max_hz * f32::from(full_scale))
            }
        };
        Ok(raw.clamp(0.0, f32::from(u16::MAX)) as u16)
    }

    /// Frequency a setpoint register value stands for (the emulator's view).
    pub fn decode_setpoint(&self, raw: u16) -> f32 {
        match self.setpoint {
            SetpointScale::Hz { lsb_hz } => f32::from(raw) * lsb_hz,
            // Negative percentages (reverse) are treated as their magnitude; direction
            // comes from the control word.
            SetpointScale::PercentOfMax { max_hz, full_scale } => {
                f32::from((raw as i16).unsigned_abs()) / f32::from(full_scale) * max_hz
            }
        }
    }

    /// Output frequency in Hz from its register.
    pub fn decode_output_hz(&self, raw: u16) -> f32 {
        f32::from(raw) * self.output_freq_lsb_hz
    }

    /// Output frequency register value for `hz` (the emulator's view).
    pub fn encode_output_hz(&self, hz: f32) -> u16 {
        libm::roundf(hz.abs() / self.output_freq_lsb_hz).clamp(0.0, 65535.0) as u16
    }

    pub fn decode_status(&self, raw: u16) -> RunState {
        match raw {
            r if r == self.status_forward => RunState::RunningForward,
            r if r == self.status_reverse => RunState::RunningReverse,
            r if r == self.status_stopped => RunState::Stopped,
            r if Some(r) == self.status_fault => RunState::Faulted,
            r => RunState::Other(r),
        }
    }

    /// Comm-loss timeout parameter value for `s` seconds (0.1..=60 s).
    pub fn encode_comm_timeout(&self, s: f32) -> Result<u16, ScaleError> {
        let max = 60.0;
        if !s.is_finite() || !(0.1..=max).contains(&s) {
            return Err(ScaleError::TimeoutRange { s, max });
        }
        Ok(libm::roundf(s / self.comm_timeout_lsb_s) as u16)
    }

    /// Whether `code` (the fault register) is this drive's comm-loss fault.
    pub fn is_comm_loss(&self, code: u16) -> bool {
        code != 0 && code == self.comm_loss_fault
    }

    /// Control word and setpoint are adjacent (one FC16 write carries both).
    pub fn control_and_setpoint_adjacent(&self) -> bool {
        self.setpoint_reg == self.control_reg.wrapping_add(1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ski600_scaling_is_centihertz() {
        let m = DriveMap::builtin(DriveModel::Ski600, 50.0);
        assert_eq!(m.encode_setpoint(37.5).unwrap(), 3750);
        assert_eq!(m.decode_setpoint(3750), 37.5);
        assert_eq!(m.decode_output_hz(1234), 12.34);
        assert!(m.control_and_setpoint_adjacent());
        assert_eq!(m.comm_timeout_reg, None);
        assert!(m.is_comm_loss(0x0012));
        assert!(!m.is_comm_loss(0) && !m.is_comm_loss(0x0007));
        assert_eq!((m.control_reg, m.cmd_fault_reset), (0x2000, 7));
        assert!(m.encode_setpoint(50.01).is_err());
        assert!(m.encode_setpoint(-1.0).is_err());
        assert!(m.encode_setpoint(f32::NAN).is_err());
    }

    #[test]
    fn inovance_setpoint_is_percent_of_max() {
        let m = DriveMap::builtin(DriveModel::InovanceMd, 50.0);
        assert_eq!(m.encode_setpoint(25.0).unwrap(), 5000);
        assert_eq!(m.encode_setpoint(50.0).unwrap(), 10_000);
        assert!((m.decode_setpoint(5000) - 25.0).abs() < 1e-4);
        assert_eq!(m.cmd_stop, 6);
        assert_eq!(m.cmd_quick_stop, Some(5));
        assert_eq!(
            DriveMap::builtin(DriveModel::InvtGd, 50.0).cmd_quick_stop,
            Some(6)
        );
        assert_eq!(
            DriveMap::builtin(DriveModel::Ski600, 50.0).cmd_quick_stop,
            Some(6)
        );
        assert!(m.is_comm_loss(0x0010) && !m.is_comm_loss(0x0012));
        assert!(!m.control_and_setpoint_adjacent());
        assert_eq!(m.encode_comm_timeout(1.5).unwrap(), 15);
        assert!(m.encode_comm_timeout(0.0).is_err());
    }

    #[test]
    fn status_decoding() {
        let m = DriveMap::builtin(DriveModel::InvtGd, 50.0);
        assert_eq!(m.decode_status(1), RunState::RunningForward);
        assert_eq!(m.decode_status(2), RunState::RunningReverse);
        assert_eq!(m.decode_status(3), RunState::Stopped);
        assert_eq!(m.decode_status(4), RunState::Faulted);
        assert_eq!(m.decode_status(9), RunState::Other(9));
    }
}
