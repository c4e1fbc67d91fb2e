//! Unicore / NovAtel ASCII logs: `#HEADINGA`, `#DUALANTENNAHEADINGA` (NovAtel
//! header) and `#UNIHEADINGA` (Unicore header), with their 32-bit CRC.
//!
//! Frame: `#` + header fields + `;` + data fields + `*` + 8 hex digits. The CRC
//! covers every byte between `#` and `*`: reflected polynomial 0xEDB88320,
//! initial value 0, no final XOR (the NovAtel `CalculateBlockCRC32` routine,
//! which Unicore uses unchanged).
//!
//! Header layouts differ:
//! - NovAtel: `port,sequence,idle%,time status,week,seconds,rx status,reserved,sw version`
//! - Unicore: `cpu idle,time ref,time status,week,milliseconds,reserved,version,leap s,delay ms`
//!
//! Data fields (both): solution status, position type, baseline length (m),
//! heading (deg, clockwise from north, master to slave antenna), pitch (deg),
//! reserved, heading sd (deg), pitch sd (deg), station id (quoted), satellites
//! tracked, satellites in solution, then receiver-specific counters and masks.

use core::fmt::Write as _;

use super::{DecodeError, EncodeError, FixQuality, MessageKind, Protocol, SliceWriter};
use crate::gnss::nmea::parse_f64;

const CRC32_POLY_REFLECTED: u32 = 0xEDB8_8320;

const fn crc_table() -> [u32; 256] {
    let mut t = [0u32; 256];
    let mut i = 0;
    while i < 256 {
        let mut c = i as u32;
        let mut k = 0;
        while k < 8 {
            c = if c & 1 != 0 {
                (c >> 1) ^ CRC32_POLY_REFLECTED
            } else {
                c >> 1
            };
            k += 1;
        }
        t[i] = c;
        i += 1;
    }
    t
}

static CRC_TABLE: [u32; 256] = crc_table();

/// NovAtel/Unicore CRC-32 (init 0, no final XOR).
pub fn crc32(data: &[u8]) -> u32 {
    data.iter().fold(0u32, |crc, &b| {
        CRC_TABLE[((crc ^ u32::from(b)) & 0xFF) as usize] ^ (crc >> 8)
    })
}

/// Which log an [`AttitudeLog`] came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HeadingLog {
    /// `#HEADINGA` with a NovAtel-style header (UB482, UM982 compatibility mode).
    Heading,
    /// `#DUALANTENNAHEADINGA` (NovAtel OEM7), same fields as HEADING.
    DualAntennaHeading,
    /// `#UNIHEADINGA` with the Unicore header (UM98x native).
    UniHeading,
}

/// Solution status (NovAtel/Unicore enumeration names).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SolStatus {
    Computed,
    InsufficientObs,
    NoConvergence,
    Singularity,
    CovTrace,
    TestDist,
    ColdStart,
    VHLimit,
    Variance,
    Residuals,
    Integrity,
    Pending,
    InvalidFix,
    Unauthorized,
    Other,
}

impl SolStatus {
    fn from_name(n: &[u8]) -> Self {
        match n {
            b"SOL_COMPUTED" => SolStatus::Computed,
            b"INSUFFICIENT_OBS" => SolStatus::InsufficientObs,
            b"NO_CONVERGENCE" => SolStatus::NoConvergence,
            b"SINGULARITY" => SolStatus::Singularity,
            b"COV_TRACE" => SolStatus::CovTrace,
            b"TEST_DIST" => SolStatus::TestDist,
            b"COLD_START" => SolStatus::ColdStart,
            b"V_H_LIMIT" => SolStatus::VHLimit,
            b"VARIANCE" => SolStatus::Variance,
            b"RESIDUALS" => SolStatus::Residuals,
            b"INTEGRITY_WARNING" => SolStatus::Integrity,
            b"PENDING" => SolStatus::Pending,
            b"INVALID_FIX" => SolStatus::InvalidFix,
            b"UNAUTHORIZED" => SolStatus::Unauthorized,
            _ => SolStatus::Other,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            SolStatus::Computed => "SOL_COMPUTED",
            SolStatus::InsufficientObs => "INSUFFICIENT_OBS",
            SolStatus::NoConvergence => "NO_CONVERGENCE",
            SolStatus::Singularity => "SINGULARITY",
            SolStatus::CovTrace => "COV_TRACE",
            SolStatus::TestDist => "TEST_DIST",
            SolStatus::ColdStart => "COLD_START",
            SolStatus::VHLimit => "V_H_LIMIT",
            SolStatus::Variance => "VARIANCE",
            SolStatus::Residuals => "RESIDUALS",
            SolStatus::Integrity => "INTEGRITY_WARNING",
            SolStatus::Pending => "PENDING",
            SolStatus::InvalidFix => "INVALID_FIX",
            SolStatus::Unauthorized => "UNAUTHORIZED",
            SolStatus::Other => "OTHER",
        }
    }
}

/// Position/heading solution type, reduced to what steering needs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PosType {
    None,
    Single,
    PsrDiff,
    Sbas,
    /// NARROW_FLOAT, L1_FLOAT, IONOFREE_FLOAT
    Float,
    /// NARROW_INT, WIDE_INT, L1_INT
    Fixed,
    Other,
}

impl PosType {
    fn from_name(n: &[u8]) -> Self {
        match n {
            b"NONE" => PosType::None,
            b"SINGLE" => PosType::Single,
            b"PSRDIFF" => PosType::PsrDiff,
            b"SBAS" | b"WAAS" => PosType::Sbas,
            b"NARROW_FLOAT" | b"L1_FLOAT" | b"IONOFREE_FLOAT" => PosType::Float,
            b"NARROW_INT" | b"WIDE_INT" | b"L1_INT" => PosType::Fixed,
            _ => PosType::Other,
        }
    }
    /// The canonical name written by the encoder.
    pub fn name(self) -> &'static str {
        match self {
            PosType::None => "NONE",
            PosType::Single => "SINGLE",
            PosType::PsrDiff => "PSRDIFF",
            PosType::Sbas => "SBAS",
            PosType::Float => "NARROW_FLOAT",
            PosType::Fixed => "NARROW_INT",
            PosType::Other => "OTHER",
        }
    }
    pub fn fix_quality(self) -> FixQuality {
        match self {
            PosType::None | PosType::Other => FixQuality::NoFix,
            PosType::Single => FixQuality::Autonomous,
            PosType::PsrDiff | PosType::Sbas => FixQuality::Differential,
            PosType::Float => FixQuality::RtkFloat,
            PosType::Fixed => FixQuality::RtkFixed,
        }
    }
}

/// A decoded heading log.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AttitudeLog {
    pub log: HeadingLog,
    /// GPS week from the header, if the time status allows.
    pub gps_week: Option<u16>,
    /// GPS time of week, ms.
    pub gps_tow_ms: Option<u32>,
    /// GPS - UTC leap seconds, only in the Unicore header.
    pub leap_seconds: Option<u8>,
    pub sol_status: SolStatus,
    pub pos_type: PosType,
    /// Baseline length, m (-1 on some models where unknown).
    pub baseline_m: f64,
    /// Degrees clockwise from true north, master to slave antenna.
    pub heading_deg: f64,
    pub pitch_deg: f64,
    pub heading_sd_deg: f64,
    pub pitch_sd_deg: f64,
    pub station_id: [u8; 4],
    pub svs_tracked: Option<u8>,
    pub svs_used: Option<u8>,
}

impl AttitudeLog {
    /// Heading fit to steer on only when the solution was computed.
    pub fn fix_quality(&self) -> FixQuality {
        if self.sol_status == SolStatus::Computed {
            self.pos_type.fix_quality()
        } else {
            FixQuality::NoFix
        }
    }
}

/// Decoded `#` log: a heading log, or any other log whose CRC checked.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Log {
    Attitude(AttitudeLog),
    /// Name (up to 20 bytes, zero-padded) of a log we do not decode.
    Other {
        name: [u8; 20],
        name_len: u8,
    },
}

/// Validates `#header;data*crc` (no line terminator); returns the bytes between
/// `#` and `*`.
pub fn checked_body(line: &[u8]) -> Result<&[u8], DecodeError> {
    let p = Protocol::Unicore;
    let Some((&b'#', rest)) = line.split_first() else {
        return Err(DecodeError::Truncated {
            protocol: p,
            bytes: line.len(),
        });
    };
    let Some(star) = rest.iter().rposition(|&b| b == b'*') else {
        return Err(DecodeError::MissingChecksum { protocol: p });
    };
    let (body, ck) = (&rest[..star], &rest[star + 1..]);
    if ck.is_empty() {
        return Err(DecodeError::MissingChecksum { protocol: p });
    }
    if ck.len() != 8 {
        return Err(DecodeError::MalformedChecksum { protocol: p });
    }
    let mut got = 0u32;
    for &c in ck {
        let v = match c {
            b'0'..=b'9' => c - b'0',
            b'a'..=b'f' => c - b'a' + 10,
            b'A'..=b'F' => c - b'A' + 10,
            _ => return Err(DecodeError::MalformedChecksum { protocol: p }),
        };
        got = (got << 4) | u32::from(v);
    }
    let expected = crc32(body);
    if expected != got {
        return Err(DecodeError::BadChecksum {
            protocol: p,
            expected,
            got,
        });
    }
    Ok(body)
}

fn field_err(idx: usize) -> DecodeError {
    DecodeError::BadField {
        kind: MessageKind::UnicoreHeading,
        field: idx.min(255) as u8,
    }
}

fn uint(f: &[u8], idx: usize) -> Result<u64, DecodeError> {
    if f.is_empty() || f.len() > 12 || !f.iter().all(u8::is_ascii_digit) {
        return Err(field_err(idx));
    }
    Ok(f.iter().fold(0u64, |a, &d| a * 10 + u64::from(d - b'0')))
}

fn float(f: &[u8], idx: usize) -> Result<f64, DecodeError> {
    parse_f64(f)
        .map_err(|()| field_err(idx))?
        .ok_or(field_err(idx))
}

/// Decodes a `#...` line (no terminator).
pub fn parse_log(line: &[u8]) -> Result<Log, DecodeError> {
    let body = checked_body(line)?;
    let Some(semi) = body.iter().position(|&b| b == b';') else {
        return Err(DecodeError::Truncated {
            protocol: Protocol::Unicore,
            bytes: line.len(),
        });
    };
    let (header, data) = (&body[..semi], &body[semi + 1..]);
    let mut h = header.split(|&b| b == b',');
    let name = h.next().unwrap_or(&[]);
    let log = match name {
        b"HEADINGA" => HeadingLog::Heading,
        b"DUALANTENNAHEADINGA" => HeadingLog::DualAntennaHeading,
        b"UNIHEADINGA" => HeadingLog::UniHeading,
        _ => {
            let mut n = [0u8; 20];
            let len = name.len().min(20);
            n[..len].copy_from_slice(&name[..len]);
            return Ok(Log::Other {
                name: n,
                name_len: len as u8,
            });
        }
    };
    // Header fields are indexed from 1 after the name; data fields continue the
    // numbering after the header so an error index is unique within the log.
    let mut hf = [&[][..]; 9];
    for (slot, f) in hf.iter_mut().zip(h) {
        *slot = f;
    }
    let (gps_week, gps_tow_ms, leap_seconds) = match log {
        HeadingLog::UniHeading => {
            let week = uint(hf[3], 4)?;
            let ms = uint(hf[4], 5)?;
            let leap = if hf[7].is_empty() {
                None
            } else {
                Some(uint(hf[7], 8)?)
            };
            if week > u64::from(u16::MAX) || ms >= 604_800_000 || leap.is_some_and(|l| l > 60) {
                return Err(field_err(5));
            }
            (Some(week as u16), Some(ms as u32), leap.map(|l| l as u8))
        }
        _ => {
            let week = uint(hf[4], 5)?;
            let secs = float(hf[5], 6)?;
            if week > u64::from(u16::MAX) || !(0.0..604_800.0).contains(&secs) {
                return Err(field_err(6));
            }
            (
                Some(week as u16),
                Some(libm::round(secs * 1000.0) as u32),
                None,
            )
        }
    };
    let base = 10;
    let mut d = [&[][..]; 17];
    let mut count = 0;
    for (slot, f) in d.iter_mut().zip(data.split(|&b| b == b',')) {
        *slot = f;
        count += 1;
    }
    if count < 10 {
        return Err(DecodeError::Truncated {
            protocol: Protocol::Unicore,
            bytes: line.len(),
        });
    }
    let sol_status = SolStatus::from_name(d[0]);
    let pos_type = PosType::from_name(d[1]);
    let baseline_m = float(d[2], base + 2)?;
    let heading_deg = float(d[3], base + 3)?;
    let pitch_deg = float(d[4], base + 4)?;
    let heading_sd_deg = float(d[6], base + 6)?;
    let pitch_sd_deg = float(d[7], base + 7)?;
    if !(0.0..=360.0).contains(&heading_deg) {
        return Err(field_err(base + 3));
    }
    if !(-90.0..=90.0).contains(&pitch_deg) {
        return Err(field_err(base + 4));
    }
    if heading_sd_deg < 0.0 || pitch_sd_deg < 0.0 {
        return Err(field_err(base + 6));
    }
    let stn = d[8];
    let stn = stn
        .strip_prefix(b"\"")
        .and_then(|s| s.strip_suffix(b"\""))
        .ok_or(field_err(base + 8))?;
    if stn.len() > 4 {
        return Err(field_err(base + 8));
    }
    let mut station_id = [0u8; 4];
    station_id[..stn.len()].copy_from_slice(stn);
    let small = |i: usize| -> Result<Option<u8>, DecodeError> {
        if d[i].is_empty() {
            return Ok(None);
        }
        let v = uint(d[i], base + i)?;
        u8::try_from(v).map(Some).map_err(|_| field_err(base + i))
    };
    Ok(Log::Attitude(AttitudeLog {
        log,
        gps_week,
        gps_tow_ms,
        leap_seconds,
        sol_status,
        pos_type,
        baseline_m,
        heading_deg,
        pitch_deg,
        heading_sd_deg,
        pitch_sd_deg,
        station_id,
        svs_tracked: small(9)?,
        svs_used: small(10)?,
    }))
}

/// Encodes a heading log in its own header style, with CRC and CR LF.
pub fn encode_attitude(a: &AttitudeLog, out: &mut [u8]) -> Result<usize, EncodeError> {
    for v in [
        a.baseline_m,
        a.heading_deg,
        a.pitch_deg,
        a.heading_sd_deg,
        a.pitch_sd_deg,
    ] {
        if !v.is_finite() {
            return Err(EncodeError::BadValue);
        }
    }
    let week = a.gps_week.unwrap_or(0);
    let tow = a.gps_tow_ms.unwrap_or(0);
    if tow >= 604_800_000 {
        return Err(EncodeError::BadValue);
    }
    let mut w = SliceWriter::new(out);
    match a.log {
        HeadingLog::UniHeading => {
            let _ = write!(
                w,
                "#UNIHEADINGA,80,GPS,FINE,{week},{tow},0,0,{},12;",
                a.leap_seconds.unwrap_or(18)
            );
        }
        HeadingLog::Heading | HeadingLog::DualAntennaHeading => {
            let name = if a.log == HeadingLog::Heading {
                "HEADINGA"
            } else {
                "DUALANTENNAHEADINGA"
            };
            let _ = write!(
                w,
                "#{name},COM1,0,80.0,FINESTEERING,{week},{}.{:03},00000000,0000,1114;",
                tow / 1000,
                tow % 1000
            );
        }
    }
    let stn_len = a.station_id.iter().position(|&b| b == 0).unwrap_or(4);
    let stn = core::str::from_utf8(&a.station_id[..stn_len]).map_err(|_| EncodeError::BadValue)?;
    if stn
        .bytes()
        .any(|b| b == b'"' || b == b',' || b == b'*' || !b.is_ascii_graphic())
    {
        return Err(EncodeError::BadValue);
    }
    let _ = write!(
        w,
        "{},{},{:.4},{:.4},{:.4},0.0000,{:.4},{:.4},\"{stn}\",{},{},{},{},0,00,0,0",
        a.sol_status.name(),
        a.pos_type.name(),
        a.baseline_m,
        a.heading_deg,
        a.pitch_deg,
        a.heading_sd_deg,
        a.pitch_sd_deg,
        a.svs_tracked.unwrap_or(0),
        a.svs_used.unwrap_or(0),
        a.svs_used.unwrap_or(0),
        a.svs_used.unwrap_or(0),
    );
    let crc = crc32(w.written().get(1..).unwrap_or(&[]));
    let _ = write!(w, "*{crc:08x}\r\n");
    w.finish()
}

#[cfg(test)]
mod tests {
    use super::*;

    // NovAtel OEM7 manual, DUALANTENNAHEADING log, ASCII example.
    const NOVATEL_DAH: &str = "#DUALANTENNAHEADINGA,UNKNOWN,0,66.5,FINESTEERING,1949,575614.000,02000000,d426,32768;SOL_COMPUTED,NARROW_INT,-1.000000000,255.538528442,0.006041416,0.0,0.043859947,0.052394450,\"J56X\",24,18,18,17,04,01,00,33*1f082ec5";
    // NovAtel OEM7 manual, HEADING2 log, ASCII example (CRC checked; log not decoded).
    const NOVATEL_HEADING2: &str = "#HEADING2A,COM1,0,39.5,FINESTEERING,1622,422892.200,02040000,f9bf,6521;SOL_COMPUTED,NARROW_INT,0.927607417,178.347869873,-1.3037414550,0,0.261901051,0.391376048,\"R222\",\"AAAA\",18,17,17,16,0,01,0,33*8c48d77c";
    // Captured from a Unicore UM982 (published in an open-source driver's tests).
    const UM982_FIXED: &str = "#UNIHEADINGA,78,GPS,FINE,2428,116060000,0,0,18,11;SOL_COMPUTED,NARROW_INT,1.4773,179.0284,-2.4202,0.0000,0.8259,1.0921,\"999\",27,21,21,15,3,01,3,f3*5d424350";
    const UM982_FLOAT: &str = "#UNIHEADINGA,93,GPS,FINE,2385,326588000,0,0,18,10;SOL_COMPUTED,NARROW_FLOAT,5.5208,219.9783,24.6813,0.0000,16.4390,35.3287,\"999\",21,9,9,5,3,00,3,13*53e4320d";

    #[test]
    fn crc32_reference_values() {
        // Check value of this CRC variant (init 0, no xorout) over "123456789".
        assert_eq!(crc32(b"123456789"), 0x2DFD_2D88);
        assert_eq!(crc32(b""), 0);
    }

    #[test]
    fn novatel_dual_antenna_heading_vector() {
        let Log::Attitude(a) = parse_log(NOVATEL_DAH.as_bytes()).unwrap() else {
            panic!()
        };
        assert_eq!(a.log, HeadingLog::DualAntennaHeading);
        assert_eq!(a.gps_week, Some(1949));
        assert_eq!(a.gps_tow_ms, Some(575_614_000));
        assert_eq!(a.sol_status, SolStatus::Computed);
        assert_eq!(a.pos_type, PosType::Fixed);
        assert_eq!(a.fix_quality(), FixQuality::RtkFixed);
        assert!((a.heading_deg - 255.538528442).abs() < 1e-9);
        assert!((a.pitch_deg - 0.006041416).abs() < 1e-12);
        assert_eq!(&a.station_id, b"J56X");
        assert_eq!((a.svs_tracked, a.svs_used), (Some(24), Some(18)));
    }

    #[test]
    fn other_logs_checked_but_not_decoded() {
        match parse_log(NOVATEL_HEADING2.as_bytes()).unwrap() {
            Log::Other { name, name_len } => assert_eq!(&name[..name_len as usize], b"HEADING2A"),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn unicore_uniheading_vectors() {
        let Log::Attitude(a) = parse_log(UM982_FIXED.as_bytes()).unwrap() else {
            panic!()
        };
        assert_eq!(a.log, HeadingLog::UniHeading);
        assert_eq!(a.gps_week, Some(2428));
        assert_eq!(a.gps_tow_ms, Some(116_060_000));
        assert_eq!(a.leap_seconds, Some(18));
        assert_eq!(a.heading_deg, 179.0284);
        assert_eq!(a.pitch_deg, -2.4202);
        assert_eq!(a.baseline_m, 1.4773);
        assert_eq!(a.fix_quality(), FixQuality::RtkFixed);
        let Log::Attitude(f) = parse_log(UM982_FLOAT.as_bytes()).unwrap() else {
            panic!()
        };
        assert_eq!(f.fix_quality(), FixQuality::RtkFloat);
        assert_eq!(f.heading_sd_deg, 16.4390);
    }

    #[test]
    fn crc_mismatch_is_reported_with_both_values() {
        let mut s = UM982_FIXED.as_bytes().to_vec();
        // Flip heading 179.0284 -> 178.0284: checksum must catch it.
        let i = UM982_FIXED.find("179.0284").unwrap() + 2;
        s[i] = b'8';
        match parse_log(&s) {
            Err(DecodeError::BadChecksum {
                protocol: Protocol::Unicore,
                expected,
                got,
            }) => {
                assert_eq!(got, 0x5d42_4350);
                assert_ne!(expected, got);
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn encode_round_trip_both_headers() {
        for log in [
            HeadingLog::Heading,
            HeadingLog::UniHeading,
            HeadingLog::DualAntennaHeading,
        ] {
            let a = AttitudeLog {
                log,
                gps_week: Some(2400),
                gps_tow_ms: Some(345_600_250),
                leap_seconds: if log == HeadingLog::UniHeading {
                    Some(18)
                } else {
                    None
                },
                sol_status: SolStatus::Computed,
                pos_type: PosType::Fixed,
                baseline_m: 2.9,
                heading_deg: 12.3456,
                pitch_deg: -1.25,
                heading_sd_deg: 0.08,
                pitch_sd_deg: 0.16,
                station_id: *b"0\0\0\0",
                svs_tracked: Some(30),
                svs_used: Some(24),
            };
            let mut buf = [0u8; 300];
            let n = encode_attitude(&a, &mut buf).unwrap();
            assert_eq!(&buf[n - 2..n], b"\r\n");
            let Log::Attitude(d) = parse_log(&buf[..n - 2]).unwrap() else {
                panic!()
            };
            assert_eq!(d, a);
        }
    }
}
