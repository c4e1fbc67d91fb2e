//! GNSS receiver codecs: NMEA 0183, Unicore/NovAtel ASCII heading logs, u-blox UBX,
//! and the types they share (errors, fix quality, UTC time, talker).
//!
//! Units: angles in degrees as the receivers send them (latitude/longitude
//! positive north/east, heading clockwise from true north, 0..360), distances in
//! metres, speeds in m/s unless a field name says otherwise (`_knots`, `_kmh`).
//! Conversion to radians and to the local navigation frame happens downstream.
//!
//! Decoding never allocates and never panics: every decoder is total over its
//! input and reports structured [`DecodeError`]s. The streaming decoder that frames
//! these messages out of a byte stream is `io_bridge::gnss::stream`.

pub mod nmea;
pub mod ubx;
pub mod unicore;

/// Which wire protocol a frame or error belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Protocol {
    Nmea,
    Unicore,
    Ubx,
}

/// Which message a field error was found in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum MessageKind {
    Gga,
    Rmc,
    Vtg,
    Hdt,
    Gst,
    Hpr,
    Tra,
    UnicoreHeading,
    NavPvt,
    RelPosNed,
}

/// Structured decode errors. For checksums, `expected` is what the received bytes
/// hash to and `got` is the value the frame carried.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    #[error("{protocol:?} checksum mismatch: computed {expected:#x}, frame carried {got:#x}")]
    BadChecksum {
        protocol: Protocol,
        expected: u32,
        got: u32,
    },
    #[error("{protocol:?} frame has no checksum")]
    MissingChecksum { protocol: Protocol },
    #[error("{protocol:?} checksum field is malformed")]
    MalformedChecksum { protocol: Protocol },
    #[error("{protocol:?} frame cut off after {bytes} bytes")]
    Truncated { protocol: Protocol, bytes: usize },
    #[error("{protocol:?} frame longer than {limit} bytes")]
    TooLong { protocol: Protocol, limit: usize },
    #[error("{bytes} bytes outside any frame")]
    Garbage { bytes: usize },
    #[error("{kind:?}: field {field} is malformed or out of range")]
    BadField { kind: MessageKind, field: u8 },
    #[error("{kind:?}: payload is {len} bytes, expected {expected}")]
    BadLength {
        kind: MessageKind,
        len: usize,
        expected: usize,
    },
    #[error("UBX class {class:#04x} id {id:#04x}: length {len} exceeds the frame limit")]
    UbxLengthTooLarge { class: u8, id: u8, len: u16 },
}

impl DecodeError {
    /// Coarse class for wire-error counters.
    pub fn class(&self) -> ErrorClass {
        match self {
            DecodeError::BadChecksum { .. }
            | DecodeError::MissingChecksum { .. }
            | DecodeError::MalformedChecksum { .. } => ErrorClass::Checksum,
            DecodeError::Truncated { .. }
            | DecodeError::TooLong { .. }
            | DecodeError::UbxLengthTooLarge { .. } => ErrorClass::Framing,
            DecodeError::Garbage { .. } => ErrorClass::Garbage,
            DecodeError::BadField { .. } | DecodeError::BadLength { .. } => ErrorClass::Content,
        }
    }
}

/// Coarse error classes counted by the bridge.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ErrorClass {
    /// Checksum / CRC missing, malformed or wrong.
    Checksum,
    /// Truncated or over-long frames.
    Framing,
    /// Bytes outside any frame.
    Garbage,
    /// Frame intact but a field is malformed.
    Content,
}

/// Position fix quality, with the GGA quality indicator codes: everything a receiver
/// may send. Not the same enum as `fieldctl_ipc::FixQuality`, the narrower set a
/// published `RtkSample` may carry (no PPS, manual or simulation codes); the RTK
/// bridge maps this one onto it (`io_bridge::gnss::bridge`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum FixQuality {
    NoFix = 0,
    Autonomous = 1,
    Differential = 2,
    Pps = 3,
    RtkFixed = 4,
    RtkFloat = 5,
    DeadReckoning = 6,
    Manual = 7,
    Simulation = 8,
}

impl FixQuality {
    /// From the GGA quality digit (also used by Unicore HPR/TRA "QF").
    pub fn from_code(code: u8) -> Option<Self> {
        Some(match code {
            0 => FixQuality::NoFix,
            1 => FixQuality::Autonomous,
            2 => FixQuality::Differential,
            3 => FixQuality::Pps,
            4 => FixQuality::RtkFixed,
            5 => FixQuality::RtkFloat,
            6 => FixQuality::DeadReckoning,
            7 => FixQuality::Manual,
            8 => FixQuality::Simulation,
            _ => return None,
        })
    }
    pub fn code(self) -> u8 {
        self as u8
    }
    /// Good enough to steer on: RTK fixed only.
    pub fn is_rtk_fixed(self) -> bool {
        self == FixQuality::RtkFixed
    }
    /// Any position at all.
    pub fn has_position(self) -> bool {
        !matches!(
            self,
            FixQuality::NoFix | FixQuality::Manual | FixQuality::Simulation
        )
    }
}

/// UTC time of day as sent in NMEA (`hhmmss.sss`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct UtcTime {
    pub hour: u8,
    pub minute: u8,
    /// 0..=60 (60 only in a leap second).
    pub second: u8,
    /// Fraction of the second in nanoseconds.
    pub nanos: u32,
}

impl UtcTime {
    pub fn from_seconds_of_day(s: f64) -> Option<Self> {
        if !(0.0..86_400.0).contains(&s) {
            return None;
        }
        let whole = libm::floor(s);
        // Round the fraction to whole microseconds so 12.3 does not become 12.2999999.
        let mut micros = libm::round((s - whole) * 1e6) as u32;
        let mut whole = whole as u32;
        if micros >= 1_000_000 {
            micros -= 1_000_000;
            whole += 1;
        }
        if whole >= 86_400 {
            return None;
        }
        Some(Self {
            hour: (whole / 3600) as u8,
            minute: ((whole / 60) % 60) as u8,
            second: (whole % 60) as u8,
            nanos: micros * 1000,
        })
    }
    pub fn seconds_of_day(&self) -> f64 {
        f64::from(self.hour) * 3600.0
            + f64::from(self.minute) * 60.0
            + f64::from(self.second)
            + f64::from(self.nanos) * 1e-9
    }
    /// Milliseconds of the day, rounded: the key epochs are matched on.
    pub fn millis_of_day(&self) -> u32 {
        (u32::from(self.hour) * 3600 + u32::from(self.minute) * 60 + u32::from(self.second)) * 1000
            + (self.nanos + 500_000) / 1_000_000
    }
}

/// UTC date as sent in RMC (`ddmmyy`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Date {
    pub year: u16,
    pub month: u8,
    pub day: u8,
}

/// NMEA talker identifier.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Talker {
    /// GPS
    Gp,
    /// Combined GNSS
    Gn,
    /// GLONASS
    Gl,
    /// Galileo
    Ga,
    /// BeiDou (NMEA 4.11)
    Gb,
    /// BeiDou (older Chinese receivers)
    Bd,
    /// QZSS
    Gq,
    Other([u8; 2]),
}

impl Talker {
    pub fn from_bytes(b: [u8; 2]) -> Self {
        match &b {
            b"GP" => Talker::Gp,
            b"GN" => Talker::Gn,
            b"GL" => Talker::Gl,
            b"GA" => Talker::Ga,
            b"GB" => Talker::Gb,
            b"BD" => Talker::Bd,
            b"GQ" => Talker::Gq,
            _ => Talker::Other(b),
        }
    }
    pub fn as_bytes(&self) -> [u8; 2] {
        match self {
            Talker::Gp => *b"GP",
            Talker::Gn => *b"GN",
            Talker::Gl => *b"GL",
            Talker::Ga => *b"GA",
            Talker::Gb => *b"GB",
            Talker::Bd => *b"BD",
            Talker::Gq => *b"GQ",
            Talker::Other(b) => *b,
        }
    }
}

/// Encoding into a caller buffer failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum EncodeError {
    #[error("output buffer too small")]
    BufferTooSmall,
    #[error("value not encodable (non-finite or out of range)")]
    BadValue,
}

/// `core::fmt::Write` into a fixed slice; remembers overflow instead of panicking.
pub(crate) struct SliceWriter<'a> {
    pub buf: &'a mut [u8],
    pub len: usize,
    pub overflow: bool,
}

impl<'a> SliceWriter<'a> {
    pub fn new(buf: &'a mut [u8]) -> Self {
        Self {
            buf,
            len: 0,
            overflow: false,
        }
    }
    pub fn push(&mut self, bytes: &[u8]) {
        if self.overflow || self.len + bytes.len() > self.buf.len() {
            self.overflow = true;
            return;
        }
        self.buf[self.len..self.len + bytes.len()].copy_from_slice(bytes);
        self.len += bytes.len();
    }
    pub fn written(&self) -> &[u8] {
        &self.buf[..self.len]
    }
    pub fn finish(self) -> Result<usize, EncodeError> {
        if self.overflow {
            Err(EncodeError::BufferTooSmall)
        } else {
            Ok(self.len)
        }
    }
}

impl core::fmt::Write for SliceWriter<'_> {
    fn write_str(&mut self, s: &str) -> core::fmt::Result {
        self.push(s.as_bytes());
        if self.overflow {
            Err(core::fmt::Error)
        } else {
            Ok(())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn utc_time_round_trip_and_millis() {
        let t = UtcTime::from_seconds_of_day(45_296.25).unwrap();
        assert_eq!((t.hour, t.minute, t.second), (12, 34, 56));
        assert_eq!(t.nanos, 250_000_000);
        assert_eq!(t.millis_of_day(), 45_296_250);
        assert!(UtcTime::from_seconds_of_day(86_400.0).is_none());
        assert!(UtcTime::from_seconds_of_day(-1.0).is_none());
        assert!(UtcTime::from_seconds_of_day(f64::NAN).is_none());
    }

    #[test]
    fn fix_quality_codes() {
        for c in 0..=8 {
            assert_eq!(FixQuality::from_code(c).unwrap().code(), c);
        }
        assert_eq!(FixQuality::from_code(9), None);
        assert!(FixQuality::RtkFixed.is_rtk_fixed());
        assert!(!FixQuality::RtkFloat.is_rtk_fixed());
    }
}
