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

/// A little-endian integer field of a UBX payload.
trait Le: Copy {
    fn get(p: &[u8], o: usize) -> Self;
    fn put(self, p: &mut [u8], o: usize);
}

macro_rules! le_int {
    ($($t:ty),*) => {$(
        impl Le for $t {
            fn get(p: &[u8], o: usize) -> Self {
                let mut b = [0u8; core::mem::size_of::<$t>()];
                b.copy_from_slice(&p[o..o + core::mem::size_of::<$t>()]);
                <$t>::from_le_bytes(b)
            }
            fn put(self, p: &mut [u8], o: usize) {
                p[o..o + core::mem::size_of::<$t>()].copy_from_slice(&self.to_le_bytes());
            }
        }
    )*};
}
le_int!(u8, i8, u16, i16, u32, i32);

/// A payload layout, declared once: each field of the struct with its wire type and
/// byte offset (`field: type = offset`) (from the u-blox interface description). Generates, in `mod $at`, the
/// offsets as constants (errors name a field by its offset), the payload length, and
/// `read` / `write` between the struct and the payload bytes. `read` is called only on
/// a payload whose length was checked against `LEN`, and the layout test checks that
/// every field ends inside `LEN` and no two overlap.
macro_rules! layout {
    (
        $(#[$meta:meta])*
        mod $at:ident for $T:ident, len $len:ident;
        $($field:ident: $ty:ty = $off:literal),* $(,)?
    ) => {
        $(#[$meta])*
        #[allow(non_upper_case_globals, dead_code)]
        pub mod $at {
            use super::{Le, $T};
            /// Payload length, bytes.
            pub const LEN: usize = super::$len;
            $(pub const $field: usize = $off;)*
            /// (offset, size) of every field.
            pub(super) const FIELDS: &[(usize, usize)] = &[$(($off, core::mem::size_of::<$ty>())),*];
            /// The fields from `p` (at least `LEN` bytes); fields not in this layout
            /// keep their value in `v`.
            pub(super) fn read(v: &mut $T, p: &[u8]) {
                $(v.$field = <$ty as Le>::get(p, $off);)*
            }
            /// The fields into `p` (at least `LEN` bytes); bytes not in this layout
            /// (reserved) are left as they are.
            pub(super) fn write(v: &$T, p: &mut [u8]) {
                $(<$ty as Le>::put(v.$field, p, $off);)*
            }
        }
    };
}

layout! {
    /// UBX-NAV-PVT, 92 bytes (reserved: 80..84).
    mod pvt_at for NavPvt, len LEN_NAV_PVT;
    itow_ms: u32 = 0,
    year: u16 = 4,
    month: u8 = 6,
    day: u8 = 7,
    hour: u8 = 8,
    min: u8 = 9,
    sec: u8 = 10,
    valid: u8 = 11,
    t_acc_ns: u32 = 12,
    nano_ns: i32 = 16,
    fix_type: u8 = 20,
    flags: u8 = 21,
    flags2: u8 = 22,
    num_sv: u8 = 23,
    lon_1e7_deg: i32 = 24,
    lat_1e7_deg: i32 = 28,
    height_mm: i32 = 32,
    hmsl_mm: i32 = 36,
    h_acc_mm: u32 = 40,
    v_acc_mm: u32 = 44,
    vel_n_mm_s: i32 = 48,
    vel_e_mm_s: i32 = 52,
    vel_d_mm_s: i32 = 56,
    g_speed_mm_s: i32 = 60,
    head_mot_1e5_deg: i32 = 64,
    s_acc_mm_s: u32 = 68,
    head_acc_1e5_deg: u32 = 72,
    p_dop_0_01: u16 = 76,
    flags3: u16 = 78,
    head_veh_1e5_deg: i32 = 84,
    mag_dec_1e2_deg: i16 = 88,
    mag_acc_1e2_deg: u16 = 90,
}

layout! {
    /// UBX-NAV-RELPOSNED version 1 (ZED-F9P), 64 bytes (reserved: 1, 28..32, 56..60).
    mod relposned_v1_at for RelPosNed, len LEN_RELPOSNED_V1;
    version: u8 = 0,
    ref_station_id: u16 = 2,
    itow_ms: u32 = 4,
    rel_pos_n_cm: i32 = 8,
    rel_pos_e_cm: i32 = 12,
    rel_pos_d_cm: i32 = 16,
    rel_pos_length_cm: i32 = 20,
    rel_pos_heading_1e5_deg: i32 = 24,
    rel_pos_hp_n_0_1mm: i8 = 32,
    rel_pos_hp_e_0_1mm: i8 = 33,
    rel_pos_hp_d_0_1mm: i8 = 34,
    rel_pos_hp_length_0_1mm: i8 = 35,
    acc_n_0_1mm: u32 = 36,
    acc_e_0_1mm: u32 = 40,
    acc_d_0_1mm: u32 = 44,
    acc_length_0_1mm: u32 = 48,
    acc_heading_1e5_deg: u32 = 52,
    flags: u32 = 60,
}

layout! {
    /// UBX-NAV-RELPOSNED version 0 (M8P), 40 bytes: no length, heading or their
    /// accuracies (reserved: 1, 23).
    mod relposned_v0_at for RelPosNed, len LEN_RELPOSNED_V0;
    version: u8 = 0,
    ref_station_id: u16 = 2,
    itow_ms: u32 = 4,
    rel_pos_n_cm: i32 = 8,
    rel_pos_e_cm: i32 = 12,
    rel_pos_d_cm: i32 = 16,
    rel_pos_hp_n_0_1mm: i8 = 20,
    rel_pos_hp_e_0_1mm: i8 = 21,
    rel_pos_hp_d_0_1mm: i8 = 22,
    acc_n_0_1mm: u32 = 24,
    acc_e_0_1mm: u32 = 28,
    acc_d_0_1mm: u32 = 32,
    flags: u32 = 36,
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
        let mut v = Self::default();
        pvt_at::read(&mut v, p);
        let bad = |at: usize| DecodeError::BadField {
            kind: MessageKind::NavPvt,
            field: at as u8,
        };
        // Ranges from the interface description; a frame outside them is corrupt
        // even if its checksum matched.
        if v.itow_ms >= 604_800_000 {
            return Err(bad(pvt_at::itow_ms));
        }
        if v.fix_type > 5 {
            return Err(bad(pvt_at::fix_type));
        }
        if !(-900_000_000..=900_000_000).contains(&v.lat_1e7_deg) {
            return Err(bad(pvt_at::lat_1e7_deg));
        }
        if !(-1_800_000_000..=1_800_000_000).contains(&v.lon_1e7_deg) {
            return Err(bad(pvt_at::lon_1e7_deg));
        }
        Ok(v)
    }

    pub fn encode_payload(&self) -> [u8; LEN_NAV_PVT] {
        let mut p = [0u8; LEN_NAV_PVT];
        pvt_at::write(self, &mut p);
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
        let mut v = Self::default();
        let hp: &[(i8, usize)] = if version == 0 {
            relposned_v0_at::read(&mut v, p);
            use relposned_v0_at as at;
            &[
                (v.rel_pos_hp_n_0_1mm, at::rel_pos_hp_n_0_1mm),
                (v.rel_pos_hp_e_0_1mm, at::rel_pos_hp_e_0_1mm),
                (v.rel_pos_hp_d_0_1mm, at::rel_pos_hp_d_0_1mm),
            ]
        } else {
            relposned_v1_at::read(&mut v, p);
            use relposned_v1_at as at;
            &[
                (v.rel_pos_hp_n_0_1mm, at::rel_pos_hp_n_0_1mm),
                (v.rel_pos_hp_e_0_1mm, at::rel_pos_hp_e_0_1mm),
                (v.rel_pos_hp_d_0_1mm, at::rel_pos_hp_d_0_1mm),
                (v.rel_pos_hp_length_0_1mm, at::rel_pos_hp_length_0_1mm),
            ]
        };
        if v.itow_ms >= 604_800_000 {
            return Err(DecodeError::BadField {
                kind,
                field: relposned_v1_at::itow_ms as u8,
            });
        }
        // High-precision parts are specified as -99..+99 (0.1 mm); the error names
        // the offset in this version's layout.
        for &(hp, at) in hp {
            if !(-99..=99).contains(&hp) {
                return Err(DecodeError::BadField {
                    kind,
                    field: at as u8,
                });
            }
        }
        if version >= 1 && !(0..=36_000_000).contains(&v.rel_pos_heading_1e5_deg) {
            // Only a heading flagged valid must be in range; an invalid one is
            // reported by the receiver as whatever it had.
            if v.rel_pos_heading_valid() {
                return Err(DecodeError::BadField {
                    kind,
                    field: relposned_v1_at::rel_pos_heading_1e5_deg as u8,
                });
            }
        }
        Ok(v)
    }

    /// Payload bytes; 64 for version 1, 40 for version 0 (returned length).
    pub fn encode_payload(&self) -> ([u8; LEN_RELPOSNED_V1], usize) {
        let mut p = [0u8; LEN_RELPOSNED_V1];
        if self.version == 0 {
            relposned_v0_at::write(self, &mut p);
            return (p, LEN_RELPOSNED_V0);
        }
        relposned_v1_at::write(self, &mut p);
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
    fn layouts_fit_their_payloads_without_overlap() {
        for (name, len, fields) in [
            ("NAV-PVT", pvt_at::LEN, pvt_at::FIELDS),
            (
                "RELPOSNED v1",
                relposned_v1_at::LEN,
                relposned_v1_at::FIELDS,
            ),
            (
                "RELPOSNED v0",
                relposned_v0_at::LEN,
                relposned_v0_at::FIELDS,
            ),
        ] {
            let mut used = [false; 128];
            for &(o, n) in fields {
                assert!(o + n <= len, "{name}: field at {o} (+{n}) past {len}");
                for b in &mut used[o..o + n] {
                    assert!(!*b, "{name}: byte {o} in two fields");
                    *b = true;
                }
            }
        }
    }

    #[test]
    fn relposned_v0_errors_name_v0_offsets() {
        let mut r = RelPosNed {
            version: 0,
            itow_ms: 1000,
            rel_pos_hp_e_0_1mm: 50,
            ..RelPosNed::default()
        };
        let (mut p, n) = r.encode_payload();
        p[relposned_v0_at::rel_pos_hp_e_0_1mm] = 120; // outside -99..=99
        assert_eq!(
            RelPosNed::decode(&p[..n]),
            Err(DecodeError::BadField {
                kind: MessageKind::RelPosNed,
                field: 21
            })
        );
        r.version = 1;
        let (mut p, n) = r.encode_payload();
        p[relposned_v1_at::rel_pos_hp_e_0_1mm] = 120;
        assert_eq!(
            RelPosNed::decode(&p[..n]),
            Err(DecodeError::BadField {
                kind: MessageKind::RelPosNed,
                field: 33
            })
        );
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
