//! WitMotion WT901C485 9-axis attitude sensor over Modbus RTU (RS-485).
//!
//! Holding registers (WitMotion WT901C485 manual, Modbus protocol section), each a
//! signed 16-bit value:
//!
//! | reg | value | scaling |
//! |---|---|---|
//! | 0x34..0x36 | acceleration x, y, z | raw / 32768 * 16 g |
//! | 0x37..0x39 | angular rate x, y, z | raw / 32768 * 2000 deg/s |
//! | 0x3A..0x3C | magnetic field x, y, z | raw (sensor units) |
//! | 0x3D..0x3F | roll, pitch, yaw | raw / 32768 * 180 deg |
//!
//! Default slave address 0x50, 9600 baud. One FC03 read of 12 registers from 0x34
//! fetches everything a sample needs.

use super::modbus::Request;

pub const DEFAULT_SLAVE: u8 = 0x50;
pub const FIRST_REG: u16 = 0x34;
pub const REG_COUNT: u16 = 12;
pub const ROLL_REG: u16 = 0x3D;

/// One decoded attitude sample (sensor frame, degrees).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Attitude {
    pub accel_g: [f64; 3],
    pub rate_dps: [f64; 3],
    pub roll_deg: f64,
    pub pitch_deg: f64,
    pub yaw_deg: f64,
}

/// The FC03 request that reads a sample.
pub fn request(slave: u8) -> Request {
    Request::ReadHolding {
        slave,
        start: FIRST_REG,
        count: REG_COUNT,
    }
}

fn scaled(raw: u16, full_scale: f64) -> f64 {
    f64::from(raw as i16) / 32768.0 * full_scale
}

/// Register value for an angle in degrees (the emulator's view); wraps like the
/// sensor does at +-180 deg.
pub fn encode_angle(deg: f64) -> u16 {
    // `f64::rem_euclid` as std defines it (core has no float `rem_euclid`).
    let r = (deg + 180.0) % 360.0;
    let wrapped = (if r < 0.0 { r + 360.0 } else { r }) - 180.0;
    (libm::round(wrapped / 180.0 * 32768.0) as i32).clamp(-32768, 32767) as i16 as u16
}

/// Decode the 12 registers from 0x34. `None` if fewer were given.
pub fn decode(regs: &[u16]) -> Option<Attitude> {
    if regs.len() < REG_COUNT as usize {
        return None;
    }
    Some(Attitude {
        accel_g: [
            scaled(regs[0], 16.0),
            scaled(regs[1], 16.0),
            scaled(regs[2], 16.0),
        ],
        rate_dps: [
            scaled(regs[3], 2000.0),
            scaled(regs[4], 2000.0),
            scaled(regs[5], 2000.0),
        ],
        roll_deg: scaled(regs[9], 180.0),
        pitch_deg: scaled(regs[10], 180.0),
        yaw_deg: scaled(regs[11], 180.0),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn manual_scaling() {
        let mut regs = [0u16; 12];
        regs[9] = 0x1000; // 4096 / 32768 * 180 = 22.5 deg
        regs[10] = (-8192i16) as u16; // -45 deg
        regs[11] = 0x7FFF;
        regs[2] = 2048; // 1 g
        regs[5] = (-16384i16) as u16; // -1000 deg/s
        let a = decode(&regs).unwrap();
        assert_eq!(a.roll_deg, 22.5);
        assert_eq!(a.pitch_deg, -45.0);
        assert!((a.yaw_deg - 179.9945).abs() < 1e-3);
        assert_eq!(a.accel_g[2], 1.0);
        assert_eq!(a.rate_dps[2], -1000.0);
        assert!(decode(&regs[..11]).is_none());
    }

    #[test]
    fn encode_round_trips_and_wraps() {
        for deg in [-179.0, -45.5, 0.0, 12.34, 90.0, 179.0] {
            let back = scaled(encode_angle(deg), 180.0);
            assert!((back - deg).abs() < 0.006, "{deg} -> {back}");
        }
        assert!((scaled(encode_angle(190.0), 180.0) + 170.0).abs() < 0.006);
    }
}
