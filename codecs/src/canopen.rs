//! CANopen CiA 402-style frame map for the four steered wheels of the sprayer.
//!
//! Each wheel is one CANopen node (default ids 1..=4: front-left, front-right,
//! rear-left, rear-right) with a steering axis in profile-position mode and a drive
//! axis in profile-velocity mode, mapped onto the default PDO COB-IDs:
//!
//! | frame | COB-ID | bytes (little-endian) |
//! |---|---|---|
//! | NMT | 0x000 | `[cmd, node]`, cmd 0x01 start, 0x80 pre-operational |
//! | RPDO1 | 0x200 + node | controlword u16, target position i32 (steering angle counts) |
//! | RPDO2 | 0x300 + node | controlword u16, target velocity i32 (wheel speed counts) |
//! | TPDO1 | 0x180 + node | statusword u16, position actual i32 (angle counts) |
//! | TPDO2 | 0x280 + node | error code u16 (0x603F), velocity actual i32 (speed counts) |
//! | heartbeat | 0x700 + node | `[nmt state]` |
//!
//! Controlword 0x000F = enable operation; bit 8 (0x0100) = halt (the axis stops and
//! holds). Scaling (counts per unit) is configurable; defaults 0.01 deg and 1 mm/s.

use super::can::{CanFrame, CanId};

pub const NMT_START: u8 = 0x01;
pub const NMT_STOP: u8 = 0x02;
pub const NMT_PRE_OPERATIONAL: u8 = 0x80;

pub const CW_SHUTDOWN: u16 = 0x0006;
pub const CW_SWITCH_ON: u16 = 0x0007;
pub const CW_ENABLE_OPERATION: u16 = 0x000F;
pub const CW_HALT: u16 = 0x0100;
pub const CW_FAULT_RESET: u16 = 0x0080;

/// Statusword "operation enabled" (ready, switched on, operation enabled, quick stop
/// not active) under mask 0x006F.
pub const SW_OPERATION_ENABLED: u16 = 0x0027;
pub const SW_MASK: u16 = 0x006F;
/// Statusword fault bit.
pub const SW_FAULT: u16 = 0x0008;

/// Heartbeat NMT states.
pub const HB_OPERATIONAL: u8 = 0x05;
pub const HB_PRE_OPERATIONAL: u8 = 0x7F;

pub const WHEELS: usize = 4;

/// Frame map: node ids and scaling.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameMap {
    /// Node id per wheel (1..=127), order FL, FR, RL, RR.
    pub nodes: [u8; WHEELS],
    /// Radians per steering position count.
    pub angle_lsb_rad: f32,
    /// m/s per wheel velocity count.
    pub speed_lsb_mps: f32,
}

impl Default for FrameMap {
    fn default() -> Self {
        Self {
            nodes: [1, 2, 3, 4],
            angle_lsb_rad: 0.01_f32.to_radians(),
            speed_lsb_mps: 0.001,
        }
    }
}

/// A command a node receives (the emulator's view of the bus).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum NodeCommand {
    Nmt {
        command: u8,
        node: u8,
    },
    Position {
        wheel: usize,
        controlword: u16,
        angle_rad: f32,
    },
    Velocity {
        wheel: usize,
        controlword: u16,
        speed_mps: f32,
    },
}

/// Feedback the bridge receives.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Feedback {
    Position {
        wheel: usize,
        statusword: u16,
        angle_rad: f32,
    },
    Velocity {
        wheel: usize,
        error_code: u16,
        speed_mps: f32,
    },
    Heartbeat {
        wheel: usize,
        state: u8,
    },
}

/// A value outside what the frame can carry.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
#[error("{what} {value} does not fit the i32 count range at this scaling")]
pub struct RangeError {
    pub what: &'static str,
    pub value: f32,
}

fn counts(value: f32, lsb: f32, what: &'static str) -> Result<i32, RangeError> {
    let c = libm::roundf(value / lsb);
    if !c.is_finite() || c.abs() > i32::MAX as f32 / 2.0 {
        return Err(RangeError { what, value });
    }
    Ok(c as i32)
}

fn pdo(cob: u16, word: u16, value: i32) -> CanFrame {
    let mut d = [0u8; 6];
    d[..2].copy_from_slice(&word.to_le_bytes());
    d[2..].copy_from_slice(&value.to_le_bytes());
    // COB-IDs here are all <= 0x7FF by construction (node <= 127).
    CanFrame::data_frame(CanId::Standard(cob & 0x7FF), &d).unwrap_or_else(|_| unreachable!())
}

fn split_pdo(f: &CanFrame) -> Option<(u16, i32)> {
    let d = f.data();
    if d.len() < 6 {
        return None;
    }
    Some((
        u16::from_le_bytes([d[0], d[1]]),
        i32::from_le_bytes([d[2], d[3], d[4], d[5]]),
    ))
}

impl FrameMap {
    fn node(&self, wheel: usize) -> u16 {
        u16::from(self.nodes[wheel % WHEELS])
    }

    fn wheel_of(&self, node: u16) -> Option<usize> {
        self.nodes.iter().position(|&n| u16::from(n) == node)
    }

    pub fn nmt(&self, command: u8, node: u8) -> CanFrame {
        CanFrame::data_frame(CanId::Standard(0), &[command, node])
            .unwrap_or_else(|_| unreachable!())
    }

    pub fn position_command(
        &self,
        wheel: usize,
        controlword: u16,
        angle_rad: f32,
    ) -> Result<CanFrame, RangeError> {
        let c = counts(angle_rad, self.angle_lsb_rad, "steering angle (rad)")?;
        Ok(pdo(0x200 + self.node(wheel), controlword, c))
    }

    pub fn velocity_command(
        &self,
        wheel: usize,
        controlword: u16,
        speed_mps: f32,
    ) -> Result<CanFrame, RangeError> {
        let c = counts(speed_mps, self.speed_lsb_mps, "wheel speed (m/s)")?;
        Ok(pdo(0x300 + self.node(wheel), controlword, c))
    }

    pub fn position_feedback(
        &self,
        wheel: usize,
        statusword: u16,
        angle_rad: f32,
    ) -> Result<CanFrame, RangeError> {
        let c = counts(angle_rad, self.angle_lsb_rad, "steering angle (rad)")?;
        Ok(pdo(0x180 + self.node(wheel), statusword, c))
    }

    pub fn velocity_feedback(
        &self,
        wheel: usize,
        error_code: u16,
        speed_mps: f32,
    ) -> Result<CanFrame, RangeError> {
        let c = counts(speed_mps, self.speed_lsb_mps, "wheel speed (m/s)")?;
        Ok(pdo(0x280 + self.node(wheel), error_code, c))
    }

    pub fn heartbeat(&self, wheel: usize, state: u8) -> CanFrame {
        CanFrame::data_frame(CanId::Standard(0x700 + self.node(wheel)), &[state])
            .unwrap_or_else(|_| unreachable!())
    }

    /// Decode a frame a node would act on; `None` for frames not addressed to our nodes.
    pub fn decode_command(&self, f: &CanFrame) -> Option<NodeCommand> {
        let CanId::Standard(id) = f.id() else {
            return None;
        };
        if f.is_remote() {
            return None;
        }
        if id == 0 {
            let d = f.data();
            return (d.len() == 2).then(|| NodeCommand::Nmt {
                command: d[0],
                node: d[1],
            });
        }
        let (base, node) = (id & 0x780, id & 0x7F);
        let wheel = self.wheel_of(node)?;
        let (word, v) = split_pdo(f)?;
        match base {
            0x200 => Some(NodeCommand::Position {
                wheel,
                controlword: word,
                angle_rad: v as f32 * self.angle_lsb_rad,
            }),
            0x300 => Some(NodeCommand::Velocity {
                wheel,
                controlword: word,
                speed_mps: v as f32 * self.speed_lsb_mps,
            }),
            _ => None,
        }
    }

    /// Decode a frame the bridge listens to; `None` for anything else.
    pub fn decode_feedback(&self, f: &CanFrame) -> Option<Feedback> {
        let CanId::Standard(id) = f.id() else {
            return None;
        };
        if f.is_remote() {
            return None;
        }
        let (base, node) = (id & 0x780, id & 0x7F);
        let wheel = self.wheel_of(node)?;
        if base == 0x700 {
            let d = f.data();
            return (d.len() == 1).then(|| Feedback::Heartbeat { wheel, state: d[0] });
        }
        let (word, v) = split_pdo(f)?;
        match base {
            0x180 => Some(Feedback::Position {
                wheel,
                statusword: word,
                angle_rad: v as f32 * self.angle_lsb_rad,
            }),
            0x280 => Some(Feedback::Velocity {
                wheel,
                error_code: word,
                speed_mps: v as f32 * self.speed_lsb_mps,
            }),
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rpdo_layout_is_little_endian_on_default_cob_ids() {
        let m = FrameMap::default();
        let f = m
            .position_command(1, CW_ENABLE_OPERATION, 0.5_f32.to_radians())
            .unwrap();
        assert_eq!(f.id(), CanId::Standard(0x202));
        // 0.5 deg = 50 counts of 0.01 deg.
        assert_eq!(f.data(), &[0x0F, 0x00, 50, 0, 0, 0]);
        let f = m
            .velocity_command(3, CW_ENABLE_OPERATION | CW_HALT, -0.7)
            .unwrap();
        assert_eq!(f.id(), CanId::Standard(0x304));
        assert_eq!(f.data(), &[0x0F, 0x01, 0x44, 0xFD, 0xFF, 0xFF]); // -700
        assert_eq!(m.nmt(NMT_START, 0).data(), &[1, 0]);
    }

    #[test]
    fn round_trip_feedback_and_commands() {
        let m = FrameMap {
            nodes: [10, 11, 12, 13],
            ..FrameMap::default()
        };
        let f = m.position_feedback(2, SW_OPERATION_ENABLED, -1.2).unwrap();
        assert_eq!(f.id(), CanId::Standard(0x18C));
        let Some(Feedback::Position {
            wheel, angle_rad, ..
        }) = m.decode_feedback(&f)
        else {
            panic!()
        };
        assert_eq!(wheel, 2);
        assert!((angle_rad + 1.2).abs() < 2e-4);
        let f = m.velocity_command(0, CW_ENABLE_OPERATION, 0.7).unwrap();
        let Some(NodeCommand::Velocity {
            wheel: 0,
            controlword: 0x0F,
            speed_mps,
        }) = m.decode_command(&f)
        else {
            panic!("{:?}", m.decode_command(&f))
        };
        assert!((speed_mps - 0.7).abs() < 1e-6);
        // Unknown node: ignored.
        let other = FrameMap::default().velocity_command(0, 0x0F, 0.7).unwrap();
        assert_eq!(m.decode_command(&other), None);
        assert!(m.position_command(0, 0x0F, f32::NAN).is_err());
    }
}
