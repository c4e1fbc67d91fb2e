//! u-blox UBX binary protocol: framing, Fletcher-8 checksum, NAV-PVT (92 bytes)
//! and NAV-RELPOSNED (version 1, 64 bytes, ZED-F9P; version 0, 40 bytes, M8P).
//!
//! Frame: `0xB5 0x62`, class, id, payload length (u16 LE), payload, `CK_A CK_B`.
//! The checksum is the 8-bit Fletcher algorithm over class, id, length and
//! payload. All multi-byte fields are little-endian.
//!
//! The structs keep the raw integers of the interface description (lossless,
//! so encode/decode round-trips exactly); accessors convert with the scale
//! constants below, declared once.

/// UBX sync characters.
pub const SYNC: [u8; 2] = [0xB5, 0x62];
/// Class NAV.
pub const CLASS_NAV: u8 = 0x01;
pub const ID_NAV_PVT: u8 = 0x07;
pub const ID_NAV_RELPOSNED: u8 = 0x3C;
pub const LEN_NAV_PVT: usize = 92;
pub const LEN_RELPOSNED_V1: usize = 64;
pub const LEN_RELPOSNED_V0: usize = 40;

/// Scale of latitude/longitude fields: 1e-7 deg per unit.
pub const SCALE_LATLON_DEG: f64 = 1e-7;
/// Scale of heading fields (headMot, headVeh, relPosHeading, accuracies): 1e-5 deg.
pub const SCALE_HEADING_DEG: f64 = 1e-5;
/// Millimetre fields (height, hMSL, hAcc, vAcc, velocities in mm/s).
pub const SCALE_MM: f64 = 1e-3;
/// Centimetre fields (relPosN/E/D/Length).
pub const SCALE_CM: f64 = 1e-2;
/// 0.1 mm fields (relPosHP*, acc* of RELPOSNED).
pub const SCALE_0_1_MM: f64 = 1e-4;
/// pDOP: 0.01 per unit.
pub const SCALE_DOP: f64 = 1e-2;
/// magDec/magAcc: 1e-2 deg.
pub const SCALE_MAG_DEG: f64 = 1e-2;

use super::{DecodeError, EncodeError, FixQuality, MessageKind};

/// 8-bit Fletcher checksum over `data` (class .. end of payload).
pub fn fletcher8(data: &[u8]) -> (u8, u8) {
    data.iter().fold((0u8, 0u8), |(a, b), &x| {
        let a = a.wrapping_add(x);
        (a, b.wrapping_add(a))
    })
}

fn u16le(p: &[u8], o: usize) -> u16 {
    u16::from_le_bytes([p[o], p[o + 1]])
}
fn u32le(p: &[u8], o: usize) -> u32 {
    u32::from_le_bytes([p[o], p[o + 1], p[o + 2], p[o + 3]])
}
fn i32le(p: &[u8], o: usize) -> i32 {
    u32le(p, o) as i32
}

/// Carrier-phase solution state (flags.carrSoln).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CarrSoln {
    None,
    Float,
    Fixed,
    /// Reserved value 3.
    Reserved,
}

impl CarrSoln {
    fn from_bits(b: u32) -> Self {
        match b & 3 {
            0 => CarrSoln::None,
            1 => CarrSoln::Float,
            2 => CarrSoln::Fixed,
            _ => CarrSoln::Reserved,
        }
    }
    fn bits(self) -> u8 {
        match self {
            CarrSoln::None => 0,
            CarrSoln::Float => 1,
            CarrSoln::Fixed => 2,
            CarrSoln::Reserved => 3,
        }
    }
}

/// UBX-NAV-PVT, raw fields (names as in the u-blox interface description).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct NavPvt {
    /// GPS time of week of the navigation epoch, ms.
    pub itow_ms: u32,
    pub year: u16,
    pub month: u8,
    pub day: u8,
    pub hour: u8,
    pub min: u8,
    pub sec: u8,
    /// validDate bit0, validTime bit1, fullyResolved bit2, validMag bit3.
    pub valid: u8,
    pub t_acc_ns: u32,
    pub nano_ns: i32,
    /// 0 no fix, 1 DR, 2 2D, 3 3D, 4 GNSS+DR, 5 time only.
    pub fix_type: u8,
    /// gnssFixOK bit0, diffSoln bit1, headVehValid bit5, carrSoln bits 6..7.
    pub flags: u8,
    pub flags2: u8,
    pub num_sv: u8,
    pub lon_1e7_deg: i32,
    pub lat_1e7_deg: i32,
    pub height_mm: i32,
    pub hmsl_mm: i32,
    pub h_acc_mm: u32,
    pub v_acc_mm: u32,
    pub vel_n_mm_s: i32,
    pub vel_e_mm_s: i32,
    pub vel_d_mm_s: i32,
    pub g_speed_mm_s: i32,
    pub head_mot_1e5_deg: i32,
    pub s_acc_mm_s: u32,
    pub head_acc_1e5_deg: u32,
    pub p_dop_0_01: u16,
    /// invalidLlh bit0, lastCorrectionAge bits 1..4.
    pub flags3: u16,
    pub head_veh_1e5_deg: i32,
    pub mag_dec_1e2_deg: i16,
    pub mag_acc_1e2_deg: u16,
}

impl NavPvt {
    pub fn lat_deg(&self) -> f64 {
        f64::from(self.lat_1e7_deg) * SCALE_LATLON_DEG
    }
    pub fn lon_deg(&self) -> f64 {
        f64::from(self.lon_1e7_deg) * SCALE_LATLON_DEG
    }
    pub fn height_m(&self) -> f64 {
        f64::from(self.height_mm) * SCALE_MM
    }
    pub fn hmsl_m(&self) -> f64 {
        f64::from(self.hmsl_mm) * SCALE_MM
    }
    pub fn h_acc_m(&self) -> f64 {
        f64::from(self.h_acc_mm) * SCALE_MM
    }
    /// Velocity north, east, down, m/s.
    pub fn vel_ned_mps(&self) -> [f64; 3] {
        [self.vel_n_mm_s, self.vel_e_mm_s, self.vel_d_mm_s].map(|v| f64::from(v) * SCALE_MM)
    }
    pub fn ground_speed_mps(&self) -> f64 {
        f64::from(self.g_speed_mm_s) * SCALE_MM
    }
    pub fn head_mot_deg(&self) -> f64 {
        f64::from(self.head_mot_1e5_deg) * SCALE_HEADING_DEG
    }
    pub fn gnss_fix_ok(&self) -> bool {
        self.flags & 1 != 0
    }
    pub fn invalid_llh(&self) -> bool {
        self.flags3 & 1 != 0
    }
    pub fn carr_soln(&self) -> CarrSoln {
        CarrSoln::from_bits(u32::from(self.flags >> 6))
    }
    /// The GGA-style quality this solution corresponds to.
    pub fn fix_quality(&self) -> FixQuality {
        if !self.gnss_fix_ok() || self.invalid_llh() {
            return FixQuality::NoFix;
        }
        match (self.fix_type, self.carr_soln()) {
            (3 | 4, CarrSoln::Fixed) => FixQuality::RtkFixed,
            (3 | 4, CarrSoln::Float) => FixQuality::RtkFloat,
            (2..=4, _) if self.flags & 2 != 0 => FixQuality::Differential,
            (2..=4, _) => FixQuality::Autonomous,
            (1, _) => FixQuality::DeadReckoning,
            _ => FixQuality::NoFix,
        }
    }
    /// Sets `flags` from the parts (gnssFixOK, diffSoln, carrSoln).
    pub fn set_solution(&mut self, fix_ok: bool, diff: bool, carr: CarrSoln) {
        self.flags = (self.flags & 0b0011_1100)
            | u8::from(fix_ok)
            | (u8::from(diff) << 1)
            | (carr.bits() << 6);
    }

    pub fn decode(p: &[u8]) -> Result<Self, DecodeError> {
        if p.len() != LEN_NAV_PVT {
            return Err(DecodeError::BadLength {
                kind: MessageKind::NavPvt,
                len: p.len(),
                expected: LEN_NAV_PVT,
            });
        }
        let v = Self {
            itow_ms: u32le(p, 0),
            year: u16le(p, 4),
            month: p[6],
            day: p[7],
            hour: p[8],
            min: p[9],
            sec: p[10],
            valid: p[11],
            t_acc_ns: u32le(p, 12),
            nano_ns: i32le(p, 16),
            fix_type: p[20],
            flags: p[21],
            flags2: p[22],
            num_sv: p[23],
            lon_1e7_deg: i32le(p, 24),
            lat_1e7_deg: i32le(p, 28),
            height_mm: i32le(p, 32),
            hmsl_mm: i32le(p, 36),
            h_acc_mm: u32le(p, 40),
            v_acc_mm: u32le(p, 44),
            vel_n_mm_s: i32le(p, 48),
            vel_e_mm_s: i32le(p, 52),
            vel_d_mm_s: i32le(p, 56),
            g_speed_mm_s: i32le(p, 60),
            head_mot_1e5_deg: i32le(p, 64),
            s_acc_mm_s: u32le(p, 68),
            head_acc_1e5_deg: u32le(p, 72),
            p_dop_0_01: u16le(p, 76),
            flags3: u16le(p, 78),
            head_veh_1e5_deg: i32le(p, 84),
            mag_dec_1e2_deg: u16le(p, 88) as i16,
            mag_acc_1e2_deg: u16le(p, 90),
        };
        let bad = |field| DecodeError::BadField {
            kind: MessageKind::NavPvt,
            field,
        };
        // Ranges from the interface description; a frame outside them is corrupt
        // even if its checksum matched.
        if v.itow_ms >= 604_800_000 {
            return Err(bad(0));
        }
        if v.fix_type > 5 {
            return Err(bad(20));
        }
        if !(-900_000_000..=900_000_000).contains(&v.lat_1e7_deg) {
            return Err(bad(28));
        }
        if !(-1_800_000_000..=1_800_000_000).contains(&v.lon_1e7_deg) {
            return Err(bad(24));
        }
        Ok(v)
    }

    pub fn encode_payload(&self) -> [u8; LEN_NAV_PVT] {
        let mut p = [0u8; LEN_NAV_PVT];
        p[0..4].copy_from_slice(&self.itow_ms.to_le_bytes());
        p[4..6].copy_from_slice(&self.year.to_le_bytes());
        p[6] = self.month;
        p[7] = self.day;
        p[8] = self.hour;
        p[9] = self.min;
        p[10] = self.sec;
        p[11] = self.valid;
        p[12..16].copy_from_slice(&self.t_acc_ns.to_le_bytes());
        p[16..20].copy_from_slice(&self.nano_ns.to_le_bytes());
        p[20] = self.fix_type;
        p[21] = self.flags;
        p[22] = self.flags2;
        p[23] = self.num_sv;
        for (o, v) in [
            (24, self.lon_1e7_deg),
            (28, self.lat_1e7_deg),
            (32, self.height_mm),
            (36, self.hmsl_mm),
        ] {
            p[o..o + 4].copy_from_slice(&v.to_le_bytes());
        }
        p[40..44].copy_from_slice(&self.h_acc_mm.to_le_bytes());
        p[44..48].copy_from_slice(&self.v_acc_mm.to_le_bytes());
        for (o, v) in [
            (48, self.vel_n_mm_s),
            (52, self.vel_e_mm_s),
            (56, self.vel_d_mm_s),
            (60, self.g_speed_mm_s),
            (64, self.head_mot_1e5_deg),
        ] {
            p[o..o + 4].copy_from_slice(&v.to_le_bytes());
        }
        p[68..72].copy_from_slice(&self.s_acc_mm_s.to_le_bytes());
        p[72..76].copy_from_slice(&self.head_acc_1e5_deg.to_le_bytes());
        p[76..78].copy_from_slice(&self.p_dop_0_01.to_le_bytes());
        p[78..80].copy_from_slice(&self.flags3.to_le_bytes());
        p[84..88].copy_from_slice(&self.head_veh_1e5_deg.to_le_bytes());
        p[88..90].copy_from_slice(&self.mag_dec_1e2_deg.to_le_bytes());
        p[90..92].copy_from_slice(&self.mag_acc_1e2_deg.to_le_bytes());
        p
    }
}

/// UBX-NAV-RELPOSNED (moving-base heading), raw fields. Version 0 frames have no
/// length/heading fields; they decode with those set to 0 and
/// `rel_pos_heading_valid()` false.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RelPosNed {
    pub version: u8,
    pub ref_station_id: u16,
    pub itow_ms: u32,
    pub rel_pos_n_cm: i32,
    pub rel_pos_e_cm: i32,
    pub rel_pos_d_cm: i32,
    pub rel_pos_length_cm: i32,
    /// Heading of the relative position vector, 1e-5 deg, 0..360.
    pub rel_pos_heading_1e5_deg: i32,
    pub rel_pos_hp_n_0_1mm: i8,
    pub rel_pos_hp_e_0_1mm: i8,
    pub rel_pos_hp_d_0_1mm: i8,
    pub rel_pos_hp_length_0_1mm: i8,
    pub acc_n_0_1mm: u32,
    pub acc_e_0_1mm: u32,
    pub acc_d_0_1mm: u32,
    pub acc_length_0_1mm: u32,
    pub acc_heading_1e5_deg: u32,
    /// gnssFixOK bit0, diffSoln bit1, relPosValid bit2, carrSoln bits 3..4,
    /// isMoving bit5, refPosMiss bit6, refObsMiss bit7, relPosHeadingValid bit8,
    /// relPosNormalized bit9.
    pub flags: u32,
}

impl RelPosNed {
    pub fn gnss_fix_ok(&self) -> bool {
        self.flags & 1 != 0
    }
    pub fn rel_pos_valid(&self) -> bool {
        self.flags & (1 << 2) != 0
    }
    pub fn carr_soln(&self) -> CarrSoln {
        CarrSoln::from_bits(self.flags >> 3)
    }
    pub fn rel_pos_heading_valid(&self) -> bool {
        self.version >= 1 && self.flags & (1 << 8) != 0
    }
    pub fn heading_deg(&self) -> f64 {
        f64::from(self.rel_pos_heading_1e5_deg) * SCALE_HEADING_DEG
    }
    pub fn heading_acc_deg(&self) -> f64 {
        f64::from(self.acc_heading_1e5_deg) * SCALE_HEADING_DEG
    }
    /// Baseline length including the high-precision part, m.
    pub fn length_m(&self) -> f64 {
        f64::from(self.rel_pos_length_cm) * SCALE_CM
            + f64::from(self.rel_pos_hp_length_0_1mm) * SCALE_0_1_MM
    }
    /// Relative position north, east, down including the high-precision part, m.
    pub fn ned_m(&self) -> [f64; 3] {
        [
            (self.rel_pos_n_cm, self.rel_pos_hp_n_0_1mm),
            (self.rel_pos_e_cm, self.rel_pos_hp_e_0_1mm),
            (self.rel_pos_d_cm, self.rel_pos_hp_d_0_1mm),
        ]
        .map(|(c, hp)| f64::from(c) * SCALE_CM + f64::from(hp) * SCALE_0_1_MM)
    }
    /// Quality of the heading: fixed carrier solution with valid heading only
    /// counts as RTK fixed.
    pub fn fix_quality(&self) -> FixQuality {
        if !self.gnss_fix_ok() || !self.rel_pos_valid() {
            return FixQuality::NoFix;
        }
        match self.carr_soln() {
            CarrSoln::Fixed => FixQuality::RtkFixed,
            CarrSoln::Float => FixQuality::RtkFloat,
            _ => FixQuality::Autonomous,
        }
    }
    pub fn set_solution(
        &mut self,
        fix_ok: bool,
        rel_valid: bool,
        carr: CarrSoln,
        heading_valid: bool,
    ) {
        self.flags = (self.flags & !0b1_0001_1111)
            | u32::from(fix_ok)
            | (u32::from(fix_ok) << 1)
            | (u32::from(rel_valid) << 2)
            | (u32::from(carr.bits()) << 3)
            | (u32::from(heading_valid) << 8);
    }

    pub fn decode(p: &[u8]) -> Result<Self, DecodeError> {
        let kind = MessageKind::RelPosNed;
        let version = p.first().copied().unwrap_or(0);
        let expected = if version == 0 {
            LEN_RELPOSNED_V0
        } else {
            LEN_RELPOSNED_V1
        };
        if p.len() != expected {
            return Err(DecodeError::BadLength {
                kind,
                len: p.len(),
                expected,
            });
        }
        if version > 1 {
            return Err(DecodeError::BadField { kind, field: 0 });
        }
        let mut v = Self {
            version,
            ref_station_id: u16le(p, 2),
            itow_ms: u32le(p, 4),
            rel_pos_n_cm: i32le(p, 8),
            rel_pos_e_cm: i32le(p, 12),
            rel_pos_d_cm: i32le(p, 16),
            ..Self::default()
        };
        if version == 0 {
            v.rel_pos_hp_n_0_1mm = p[20] as i8;
            v.rel_pos_hp_e_0_1mm = p[21] as i8;
            v.rel_pos_hp_d_0_1mm = p[22] as i8;
            v.acc_n_0_1mm = u32le(p, 24);
            v.acc_e_0_1mm = u32le(p, 28);
            v.acc_d_0_1mm = u32le(p, 32);
            v.flags = u32le(p, 36);
        } else {
            v.rel_pos_length_cm = i32le(p, 20);
            v.rel_pos_heading_1e5_deg = i32le(p, 24);
            v.rel_pos_hp_n_0_1mm = p[32] as i8;
            v.rel_pos_hp_e_0_1mm = p[33] as i8;
            v.rel_pos_hp_d_0_1mm = p[34] as i8;
            v.rel_pos_hp_length_0_1mm = p[35] as i8;
            v.acc_n_0_1mm = u32le(p, 36);
            v.acc_e_0_1mm = u32le(p, 40);
            v.acc_d_0_1mm = u32le(p, 44);
            v.acc_length_0_1mm = u32le(p, 48);
            v.acc_heading_1e5_deg = u32le(p, 52);
            v.flags = u32le(p, 60);
        }
        if v.itow_ms >= 604_800_000 {
            return Err(DecodeError::BadField { kind, field: 4 });
        }
        // High-precision parts are specified as -99..+99 (0.1 mm).
        for (hp, off) in [
            (v.rel_pos_hp_n_0_1mm, 32u8),
            (v.rel_pos_hp_e_0_1mm, 33),
            (v.rel_pos_hp_d_0_1mm, 34),
            (v.rel_pos_hp_length_0_1mm, 35),
        ] {
            if !(-99..=99).contains(&hp) {
                return Err(DecodeError::BadField { kind, field: off });
            }
        }
        if version >= 1 && !(0..=36_000_000).contains(&v.rel_pos_heading_1e5_deg) {
            // Only a heading flagged valid must be in range; an invalid one is
            // reported by the receiver as whatever it had.
            if v.rel_pos_heading_valid() {
                return Err(DecodeError::BadField { kind, field: 24 });
            }
        }
        Ok(v)
    }

    /// Payload bytes; 64 for version 1, 40 for version 0 (returned length).
    pub fn encode_payload(&self) -> ([u8; LEN_RELPOSNED_V1], usize) {
        let mut p = [0u8; LEN_RELPOSNED_V1];
        p[0] = self.version;
        p[2..4].copy_from_slice(&self.ref_station_id.to_le_bytes());
        p[4..8].copy_from_slice(&self.itow_ms.to_le_bytes());
        p[8..12].copy_from_slice(&self.rel_pos_n_cm.to_le_bytes());
        p[12..16].copy_from_slice(&self.rel_pos_e_cm.to_le_bytes());
        p[16..20].copy_from_slice(&self.rel_pos_d_cm.to_le_bytes());
        if self.version == 0 {
            p[20] = self.rel_pos_hp_n_0_1mm as u8;
            p[21] = self.rel_pos_hp_e_0_1mm as u8;
            p[22] = self.rel_pos_hp_d_0_1mm as u8;
            p[24..28].copy_from_slice(&self.acc_n_0_1mm.to_le_bytes());
            p[28..32].copy_from_slice(&self.acc_e_0_1mm.to_le_bytes());
            p[32..36].copy_from_slice(&self.acc_d_0_1mm.to_le_bytes());
            p[36..40].copy_from_slice(&self.flags.to_le_bytes());
            return (p, LEN_RELPOSNED_V0);
        }
        p[20..24].copy_from_slice(&self.rel_pos_length_cm.to_le_bytes());
        p[24..28].copy_from_slice(&self.rel_pos_heading_1e5_deg.to_le_bytes());
        p[32] = self.rel_pos_hp_n_0_1mm as u8;
        p[33] = self.rel_pos_hp_e_0_1mm as u8;
        p[34] = self.rel_pos_hp_d_0_1mm as u8;
        p[35] = self.rel_pos_hp_length_0_1mm as u8;
        p[36..40].copy_from_slice(&self.acc_n_0_1mm.to_le_bytes());
        p[40..44].copy_from_slice(&self.acc_e_0_1mm.to_le_bytes());
        p[44..48].copy_from_slice(&self.acc_d_0_1mm.to_le_bytes());
        p[48..52].copy_from_slice(&self.acc_length_0_1mm.to_le_bytes());
        p[52..56].copy_from_slice(&self.acc_heading_1e5_deg.to_le_bytes());
        p[60..64].copy_from_slice(&self.flags.to_le_bytes());
        (p, LEN_RELPOSNED_V1)
    }
}

/// Writes a complete UBX frame (sync, header, payload, checksum) into `out`.
pub fn encode_frame(
    class: u8,
    id: u8,
    payload: &[u8],
    out: &mut [u8],
) -> Result<usize, EncodeError> {
    let len = payload.len();
    if len > usize::from(u16::MAX) {
        return Err(EncodeError::BadValue);
    }
    let total = len + 8;
    if out.len() < total {
        return Err(EncodeError::BufferTooSmall);
    }
    out[0..2].copy_from_slice(&SYNC);
    out[2] = class;
    out[3] = id;
    out[4..6].copy_from_slice(&(len as u16).to_le_bytes());
    out[6..6 + len].copy_from_slice(payload);
    let (a, b) = fletcher8(&out[2..6 + len]);
    out[6 + len] = a;
    out[7 + len] = b;
    Ok(total)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fletcher_of_a_poll_request() {
        // UBX-MON-VER poll "B5 62 0A 04 00 00 0E 34", as printed in u-blox
        // application notes and tool logs.
        assert_eq!(fletcher8(&[0x0A, 0x04, 0x00, 0x00]), (0x0E, 0x34));
        // UBX-CFG-PRT poll "B5 62 06 00 00 00 06 18".
        assert_eq!(fletcher8(&[0x06, 0x00, 0x00, 0x00]), (0x06, 0x18));
        let mut buf = [0u8; 8];
        assert_eq!(encode_frame(0x0A, 0x04, &[], &mut buf).unwrap(), 8);
        assert_eq!(buf, [0xB5, 0x62, 0x0A, 0x04, 0x00, 0x00, 0x0E, 0x34]);
    }

    fn sample_pvt() -> NavPvt {
        let mut p = NavPvt {
            itow_ms: 118_800_250,
            year: 2024,
            month: 5,
            day: 6,
            hour: 9,
            min: 0,
            sec: 0,
            valid: 0x07,
            t_acc_ns: 25,
            nano_ns: 250_000_000,
            fix_type: 3,
            num_sv: 28,
            lon_1e7_deg: 1_163_456_789,
            lat_1e7_deg: 401_234_567,
            height_mm: 54_321,
            hmsl_mm: 45_000,
            h_acc_mm: 14,
            v_acc_mm: 20,
            vel_n_mm_s: 17,
            vel_e_mm_s: -25,
            vel_d_mm_s: 3,
            g_speed_mm_s: 30,
            head_mot_1e5_deg: 30_400_000,
            s_acc_mm_s: 40,
            head_acc_1e5_deg: 500_000,
            p_dop_0_01: 123,
            head_veh_1e5_deg: 30_400_000,
            ..NavPvt::default()
        };
        p.set_solution(true, true, CarrSoln::Fixed);
        p
    }

    #[test]
    fn nav_pvt_layout_and_scales() {
        let p = sample_pvt();
        let payload = p.encode_payload();
        // Spot-check offsets against the interface description table.
        assert_eq!(&payload[24..28], &1_163_456_789i32.to_le_bytes()); // lon @24
        assert_eq!(&payload[28..32], &401_234_567i32.to_le_bytes()); // lat @28
        assert_eq!(payload[21], 0b1000_0011); // carrSoln=2, diffSoln, gnssFixOK
        assert_eq!(NavPvt::decode(&payload).unwrap(), p);
        assert!((p.lat_deg() - 40.123_456_7).abs() < 1e-12);
        assert!((p.lon_deg() - 116.345_678_9).abs() < 1e-12);
        assert_eq!(p.fix_quality(), FixQuality::RtkFixed);
        assert_eq!(p.vel_ned_mps(), [0.017, -0.025, 0.003]);
        let mut q = p;
        q.set_solution(true, true, CarrSoln::Float);
        assert_eq!(q.fix_quality(), FixQuality::RtkFloat);
        q.set_solution(false, true, CarrSoln::Fixed);
        assert_eq!(q.fix_quality(), FixQuality::NoFix);
        assert!(matches!(
            NavPvt::decode(&payload[..91]),
            Err(DecodeError::BadLength { expected: 92, .. })
        ));
    }

    #[test]
    fn relposned_v1_layout_and_flags() {
        let mut r = RelPosNed {
            version: 1,
            itow_ms: 118_800_250,
            rel_pos_n_cm: 120,
            rel_pos_e_cm: -80,
            rel_pos_d_cm: 2,
            rel_pos_length_cm: 144,
            rel_pos_heading_1e5_deg: 32_630_993,
            rel_pos_hp_n_0_1mm: -12,
            rel_pos_hp_length_0_1mm: 22,
            acc_heading_1e5_deg: 20_000,
            ..RelPosNed::default()
        };
        r.set_solution(true, true, CarrSoln::Fixed, true);
        assert_eq!(r.flags, 0b1_0001_0111);
        let (p, n) = r.encode_payload();
        assert_eq!(n, 64);
        assert_eq!(&p[24..28], &32_630_993i32.to_le_bytes());
        assert_eq!(&p[60..64], &0b1_0001_0111u32.to_le_bytes());
        let d = RelPosNed::decode(&p[..n]).unwrap();
        assert_eq!(d, r);
        assert!(d.rel_pos_heading_valid());
        assert!((d.heading_deg() - 326.309_93).abs() < 1e-9);
        assert!((d.length_m() - 1.4422).abs() < 1e-12);
        assert_eq!(d.fix_quality(), FixQuality::RtkFixed);
        // v0 (40 bytes) decodes but carries no heading.
        let mut v0 = r;
        v0.version = 0;
        let (p0, n0) = v0.encode_payload();
        assert_eq!(n0, 40);
        let d0 = RelPosNed::decode(&p0[..n0]).unwrap();
        assert!(!d0.rel_pos_heading_valid());
        // A v1 frame with a 40-byte payload is a length error.
        let mut bad = p;
        bad[0] = 1;
        assert!(matches!(
            RelPosNed::decode(&bad[..40]),
            Err(DecodeError::BadLength { expected: 64, .. })
        ));
    }
}
