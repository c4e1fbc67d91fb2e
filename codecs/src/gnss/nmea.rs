//! NMEA 0183 sentences: framing check, XOR checksum, GGA / RMC / VTG / HDT / GST and
//! the Unicore attitude sentences HPR / TRA; encoders for the emulator.
//!
//! A sentence is `$` + address + `,`-separated fields + `*hh`, where `hh` is the
//! XOR of every byte between `$` and `*` in hex. The line terminator (CR LF, or a
//! bare LF as some receivers and DTUs send) is stripped by the stream decoder
//! before the functions here see the line.
//!
//! Lengths: the standard says 82 characters, but RTK receivers emit GGA with
//! eight or more decimals of minutes and exceed it, so the only limit is the
//! decoder's line buffer (`io_bridge::gnss::stream::MAX_ASCII_LINE`).
//!
//! Every field is optional: an empty field decodes as `None`; missing trailing
//! fields too. A non-empty field that does not parse, or is out of range, is a
//! [`DecodeError::BadField`] naming the message and the 1-based field index.

use core::fmt::Write as _;

use super::{
    Date, DecodeError, EncodeError, FixQuality, MessageKind, Protocol, SliceWriter, Talker, UtcTime,
};

/// Knots to metres per second (1 nmi = 1852 m exactly).
pub const KNOT_MPS: f64 = 1852.0 / 3600.0;
/// Kilometres per hour to metres per second.
pub const KMH_MPS: f64 = 1.0 / 3.6;

/// XOR of all bytes (the NMEA checksum of the body between `$` and `*`).
pub fn xor_checksum(body: &[u8]) -> u8 {
    body.iter().fold(0, |a, b| a ^ b)
}

fn hex_val(b: u8) -> Option<u8> {
    match b {
        b'0'..=b'9' => Some(b - b'0'),
        b'a'..=b'f' => Some(b - b'a' + 10),
        b'A'..=b'F' => Some(b - b'A' + 10),
        _ => None,
    }
}

/// Validates `$body*hh` (no line terminator) and returns the body.
pub fn checked_body(line: &[u8]) -> Result<&[u8], DecodeError> {
    let p = Protocol::Nmea;
    let Some((&b'$', rest)) = line.split_first() else {
        return Err(DecodeError::Truncated {
            protocol: p,
            bytes: line.len(),
        });
    };
    let Some(star) = rest.iter().rposition(|&b| b == b'*') else {
        return Err(DecodeError::MissingChecksum { protocol: p });
    };
    let (body, ck) = (&rest[..star], &rest[star + 1..]);
    let got = match ck {
        [h, l] => match (hex_val(*h), hex_val(*l)) {
            (Some(h), Some(l)) => (h << 4) | l,
            _ => return Err(DecodeError::MalformedChecksum { protocol: p }),
        },
        [] => return Err(DecodeError::MissingChecksum { protocol: p }),
        _ => return Err(DecodeError::MalformedChecksum { protocol: p }),
    };
    let expected = xor_checksum(body);
    if expected != got {
        return Err(DecodeError::BadChecksum {
            protocol: p,
            expected: expected.into(),
            got: got.into(),
        });
    }
    Ok(body)
}

/// GGA: time, position and fix quality.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gga {
    pub talker: Talker,
    pub time: Option<UtcTime>,
    /// Degrees, north positive.
    pub lat_deg: Option<f64>,
    /// Degrees, east positive.
    pub lon_deg: Option<f64>,
    pub quality: Option<FixQuality>,
    pub num_sats: Option<u8>,
    pub hdop: Option<f64>,
    /// Antenna altitude above mean sea level, m.
    pub alt_msl_m: Option<f64>,
    /// Geoid separation (ellipsoid minus MSL), m.
    pub geoid_sep_m: Option<f64>,
    /// Age of differential corrections, s.
    pub diff_age_s: Option<f64>,
    pub diff_station: Option<u16>,
}

/// RMC: recommended minimum data.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rmc {
    pub talker: Talker,
    pub time: Option<UtcTime>,
    /// `A` = valid, `V` = warning.
    pub valid: Option<bool>,
    pub lat_deg: Option<f64>,
    pub lon_deg: Option<f64>,
    pub speed_knots: Option<f64>,
    /// Course over ground, degrees true.
    pub course_deg: Option<f64>,
    pub date: Option<Date>,
    /// Magnetic variation, degrees, east positive.
    pub mag_var_deg: Option<f64>,
    /// FAA mode indicator (A, D, E, F, M, N, R, S) from NMEA 2.3 on.
    pub mode: Option<u8>,
    /// Navigational status (NMEA 4.1).
    pub nav_status: Option<u8>,
}

impl Rmc {
    pub fn speed_mps(&self) -> Option<f64> {
        self.speed_knots.map(|k| k * KNOT_MPS)
    }
}

/// VTG: course and speed over ground.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Vtg {
    pub talker: Talker,
    pub course_true_deg: Option<f64>,
    pub course_mag_deg: Option<f64>,
    pub speed_knots: Option<f64>,
    pub speed_kmh: Option<f64>,
    pub mode: Option<u8>,
}

impl Vtg {
    /// Speed in m/s, from the km/h field if present, else from knots.
    pub fn speed_mps(&self) -> Option<f64> {
        self.speed_kmh
            .map(|k| k * KMH_MPS)
            .or(self.speed_knots.map(|k| k * KNOT_MPS))
    }
}

/// HDT: true heading (dual-antenna receivers, gyrocompasses). No time field.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hdt {
    pub talker: Talker,
    /// Degrees clockwise from true north.
    pub heading_deg: Option<f64>,
}

/// GST: pseudorange error statistics (1-sigma, metres; orientation degrees).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gst {
    pub talker: Talker,
    pub time: Option<UtcTime>,
    pub rms: Option<f64>,
    pub sigma_major_m: Option<f64>,
    pub sigma_minor_m: Option<f64>,
    pub orientation_deg: Option<f64>,
    pub sigma_lat_m: Option<f64>,
    pub sigma_lon_m: Option<f64>,
    pub sigma_alt_m: Option<f64>,
}

/// Which Unicore attitude sentence an [`Hpr`] came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AttitudeSentence {
    /// `$GNHPR` (UM98x).
    Hpr,
    /// `$GNTRA` (UB482 and older firmware).
    Tra,
}

/// Unicore `$--HPR` / `$--TRA`: heading, pitch, roll of the antenna baseline.
/// `$GNHPR,hhmmss.ss,heading,pitch,roll,QF,satNo,age,stnID*hh`
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hpr {
    pub talker: Talker,
    pub sentence: AttitudeSentence,
    pub time: Option<UtcTime>,
    /// Degrees clockwise from true north, 0..360.
    pub heading_deg: Option<f64>,
    /// Degrees, -90..90.
    pub pitch_deg: Option<f64>,
    /// Degrees, -180..180 (0 with a two-antenna baseline).
    pub roll_deg: Option<f64>,
    /// Quality factor: 0 invalid, 1 single, 2 differential, 4 fixed, 5 float.
    pub quality: Option<FixQuality>,
    pub num_sats: Option<u8>,
    pub diff_age_s: Option<f64>,
    pub station: Option<u16>,
}

/// A checked NMEA sentence we do not decode further (GSA, GSV, proprietary ...).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OtherSentence {
    /// Address field, up to 8 bytes, zero-padded.
    pub address: [u8; 8],
    pub address_len: u8,
}

impl OtherSentence {
    pub fn address(&self) -> &[u8] {
        &self.address[..usize::from(self.address_len).min(8)]
    }
}

/// A decoded NMEA sentence.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Sentence {
    Gga(Gga),
    Rmc(Rmc),
    Vtg(Vtg),
    Hdt(Hdt),
    Gst(Gst),
    Hpr(Hpr),
    Other(OtherSentence),
}

type FieldSplit<'a> = core::slice::Split<'a, u8, fn(&u8) -> bool>;

fn is_comma(b: &u8) -> bool {
    *b == b','
}

/// Field cursor: hands out fields in order, empty once the sentence runs out.
struct Fields<'a> {
    it: FieldSplit<'a>,
    /// 1-based index of the field last handed out.
    idx: u8,
    kind: MessageKind,
}

impl<'a> Fields<'a> {
    fn new(it: FieldSplit<'a>, kind: MessageKind) -> Self {
        Self { it, idx: 0, kind }
    }
    fn err(&self) -> DecodeError {
        DecodeError::BadField {
            kind: self.kind,
            field: self.idx,
        }
    }
    fn raw(&mut self) -> &'a [u8] {
        self.idx = self.idx.saturating_add(1);
        self.it.next().unwrap_or(&[])
    }
    fn f64(&mut self) -> Result<Option<f64>, DecodeError> {
        let f = self.raw();
        parse_f64(f).map_err(|()| self.err())
    }
    fn f64_in(&mut self, lo: f64, hi: f64) -> Result<Option<f64>, DecodeError> {
        match self.f64()? {
            Some(v) if !(lo..=hi).contains(&v) => Err(self.err()),
            v => Ok(v),
        }
    }
    fn uint<T: TryFrom<u64>>(&mut self) -> Result<Option<T>, DecodeError> {
        let f = self.raw();
        if f.is_empty() {
            return Ok(None);
        }
        if f.len() > 9 || !f.iter().all(u8::is_ascii_digit) {
            return Err(self.err());
        }
        let v = f.iter().fold(0u64, |a, &d| a * 10 + u64::from(d - b'0'));
        T::try_from(v).map(Some).map_err(|_| self.err())
    }
    fn char(&mut self) -> Result<Option<u8>, DecodeError> {
        match self.raw() {
            [] => Ok(None),
            [c] if c.is_ascii_alphanumeric() => Ok(Some(*c)),
            _ => Err(self.err()),
        }
    }
    /// A field that must be `unit` when present (e.g. `M` after altitude).
    fn unit(&mut self, unit: u8) -> Result<(), DecodeError> {
        match self.raw() {
            [] => Ok(()),
            [c] if *c == unit => Ok(()),
            _ => Err(self.err()),
        }
    }
    fn time(&mut self) -> Result<Option<UtcTime>, DecodeError> {
        let f = self.raw();
        parse_time(f).map_err(|()| self.err())
    }
    fn date(&mut self) -> Result<Option<Date>, DecodeError> {
        let f = self.raw();
        if f.is_empty() {
            return Ok(None);
        }
        if f.len() != 6 || !f.iter().all(u8::is_ascii_digit) {
            return Err(self.err());
        }
        let d = |i: usize| (f[i] - b'0') * 10 + (f[i + 1] - b'0');
        let (day, month, yy) = (d(0), d(2), d(4));
        if !(1..=31).contains(&day) || !(1..=12).contains(&month) {
            return Err(self.err());
        }
        // Two-digit year: NMEA receivers in service are all after 1980.
        let year = if yy >= 80 { 1900 } else { 2000 } + u16::from(yy);
        Ok(Some(Date { year, month, day }))
    }
    /// `ddmm.mmm,N` / `dddmm.mmm,E` into signed degrees.
    fn latlon(&mut self, deg_digits: usize, pos: u8, neg: u8) -> Result<Option<f64>, DecodeError> {
        let v = self.raw();
        let v_idx = self.idx;
        let h = self.raw();
        let bad = DecodeError::BadField {
            kind: self.kind,
            field: v_idx,
        };
        if v.is_empty() && h.is_empty() {
            return Ok(None);
        }
        let sign = match h {
            [c] if *c == pos => 1.0,
            [c] if *c == neg => -1.0,
            _ => return Err(self.err()),
        };
        let dot = v.iter().position(|&b| b == b'.').unwrap_or(v.len());
        if dot != deg_digits + 2 || !v[..dot].iter().all(u8::is_ascii_digit) {
            return Err(bad);
        }
        let deg = v[..deg_digits]
            .iter()
            .fold(0.0, |a, &d| a * 10.0 + f64::from(d - b'0'));
        let min = parse_f64(&v[deg_digits..]).map_err(|()| bad)?.ok_or(bad)?;
        let limit = if deg_digits == 2 { 90.0 } else { 180.0 };
        let value = deg + min / 60.0;
        if !(0.0..60.0).contains(&min) || value > limit {
            return Err(bad);
        }
        Ok(Some(sign * value))
    }
}

/// Parses a decimal number field: digits, one optional sign and one dot only
/// (no exponents, no "inf"/"nan"). Empty is `None`.
pub(crate) fn parse_f64(f: &[u8]) -> Result<Option<f64>, ()> {
    if f.is_empty() {
        return Ok(None);
    }
    if f.len() > 32 {
        return Err(());
    }
    let digits = f.strip_prefix(b"-").or(f.strip_prefix(b"+")).unwrap_or(f);
    let mut dots = 0;
    let mut any_digit = false;
    for &b in digits {
        match b {
            b'0'..=b'9' => any_digit = true,
            b'.' => dots += 1,
            _ => return Err(()),
        }
    }
    if dots > 1 || !any_digit {
        return Err(());
    }
    let s = core::str::from_utf8(f).map_err(|_| ())?;
    let v: f64 = s.parse().map_err(|_| ())?;
    if v.is_finite() { Ok(Some(v)) } else { Err(()) }
}

/// `hhmmss[.s...]` into a time of day.
pub(crate) fn parse_time(f: &[u8]) -> Result<Option<UtcTime>, ()> {
    if f.is_empty() {
        return Ok(None);
    }
    if f.len() < 6 || !f[..6].iter().all(u8::is_ascii_digit) {
        return Err(());
    }
    let d = |i: usize| (f[i] - b'0') * 10 + (f[i + 1] - b'0');
    let (hour, minute, second) = (d(0), d(2), d(4));
    if hour > 23 || minute > 59 || second > 60 {
        return Err(());
    }
    let mut nanos = 0u32;
    match &f[6..] {
        [] => {}
        [b'.', frac @ ..] if !frac.is_empty() && frac.iter().all(u8::is_ascii_digit) => {
            let mut scale = 100_000_000u32;
            for &c in frac.iter().take(9) {
                nanos += u32::from(c - b'0') * scale;
                scale /= 10;
            }
        }
        _ => return Err(()),
    }
    Ok(Some(UtcTime {
        hour,
        minute,
        second,
        nanos,
    }))
}

/// Decodes one checked sentence line (`$...*hh`, no terminator).
pub fn parse_sentence(line: &[u8]) -> Result<Sentence, DecodeError> {
    let body = checked_body(line)?;
    let mut it: FieldSplit<'_> = body.split(is_comma as fn(&u8) -> bool);
    let address = it.next().unwrap_or(&[]);
    let other = || {
        let mut a = [0u8; 8];
        let n = address.len().min(8);
        a[..n].copy_from_slice(&address[..n]);
        Sentence::Other(OtherSentence {
            address: a,
            address_len: n as u8,
        })
    };
    if address.len() != 5 || address[0] == b'P' {
        return Ok(other());
    }
    let talker = Talker::from_bytes([address[0], address[1]]);
    Ok(match &address[2..5] {
        b"GGA" => Sentence::Gga(parse_gga(talker, Fields::new(it, MessageKind::Gga))?),
        b"RMC" => Sentence::Rmc(parse_rmc(talker, Fields::new(it, MessageKind::Rmc))?),
        b"VTG" => Sentence::Vtg(parse_vtg(talker, Fields::new(it, MessageKind::Vtg))?),
        b"HDT" => {
            let mut f = Fields::new(it, MessageKind::Hdt);
            let heading_deg = f.f64_in(0.0, 360.0)?;
            f.unit(b'T')?;
            Sentence::Hdt(Hdt {
                talker,
                heading_deg,
            })
        }
        b"GST" => Sentence::Gst(parse_gst(talker, Fields::new(it, MessageKind::Gst))?),
        b"HPR" => Sentence::Hpr(parse_hpr(
            talker,
            AttitudeSentence::Hpr,
            Fields::new(it, MessageKind::Hpr),
        )?),
        b"TRA" => Sentence::Hpr(parse_hpr(
            talker,
            AttitudeSentence::Tra,
            Fields::new(it, MessageKind::Tra),
        )?),
        _ => other(),
    })
}

fn parse_gga(talker: Talker, mut f: Fields<'_>) -> Result<Gga, DecodeError> {
    let time = f.time()?;
    let lat_deg = f.latlon(2, b'N', b'S')?;
    let lon_deg = f.latlon(3, b'E', b'W')?;
    let quality = match f.uint::<u8>()? {
        None => None,
        Some(q) => Some(FixQuality::from_code(q).ok_or_else(|| f.err())?),
    };
    let num_sats = f.uint::<u8>()?;
    let hdop = f.f64_in(0.0, 100_000.0)?;
    let alt_msl_m = f.f64()?;
    f.unit(b'M')?;
    let geoid_sep_m = f.f64()?;
    f.unit(b'M')?;
    let diff_age_s = f.f64_in(0.0, 1.0e6)?;
    let diff_station = f.uint::<u16>()?;
    Ok(Gga {
        talker,
        time,
        lat_deg,
        lon_deg,
        quality,
        num_sats,
        hdop,
        alt_msl_m,
        geoid_sep_m,
        diff_age_s,
        diff_station,
    })
}

fn parse_rmc(talker: Talker, mut f: Fields<'_>) -> Result<Rmc, DecodeError> {
    let time = f.time()?;
    let valid = match f.char()? {
        None => None,
        Some(b'A') => Some(true),
        Some(b'V') => Some(false),
        Some(_) => return Err(f.err()),
    };
    let lat_deg = f.latlon(2, b'N', b'S')?;
    let lon_deg = f.latlon(3, b'E', b'W')?;
    let speed_knots = f.f64_in(0.0, 1.0e5)?;
    let course_deg = f.f64_in(0.0, 360.0)?;
    let date = f.date()?;
    let var = f.f64_in(0.0, 180.0)?;
    let var_dir = f.char()?;
    let mag_var_deg = match (var, var_dir) {
        (Some(v), Some(b'E')) => Some(v),
        (Some(v), Some(b'W')) => Some(-v),
        (None, None) => None,
        _ => return Err(f.err()),
    };
    let mode = f.char()?;
    let nav_status = f.char()?;
    Ok(Rmc {
        talker,
        time,
        valid,
        lat_deg,
        lon_deg,
        speed_knots,
        course_deg,
        date,
        mag_var_deg,
        mode,
        nav_status,
    })
}

fn parse_vtg(talker: Talker, mut f: Fields<'_>) -> Result<Vtg, DecodeError> {
    let course_true_deg = f.f64_in(0.0, 360.0)?;
    f.unit(b'T')?;
    let course_mag_deg = f.f64_in(0.0, 360.0)?;
    f.unit(b'M')?;
    let speed_knots = f.f64_in(0.0, 1.0e5)?;
    f.unit(b'N')?;
    let speed_kmh = f.f64_in(0.0, 2.0e5)?;
    f.unit(b'K')?;
    let mode = f.char()?;
    Ok(Vtg {
        talker,
        course_true_deg,
        course_mag_deg,
        speed_knots,
        speed_kmh,
        mode,
    })
}

fn parse_gst(talker: Talker, mut f: Fields<'_>) -> Result<Gst, DecodeError> {
    let time = f.time()?;
    let mut sd = || f.f64_in(0.0, 1.0e7);
    let rms = sd()?;
    let sigma_major_m = sd()?;
    let sigma_minor_m = sd()?;
    let orientation_deg = f.f64_in(-180.0, 360.0)?;
    let sigma_lat_m = f.f64_in(0.0, 1.0e7)?;
    let sigma_lon_m = f.f64_in(0.0, 1.0e7)?;
    let sigma_alt_m = f.f64_in(0.0, 1.0e7)?;
    Ok(Gst {
        talker,
        time,
        rms,
        sigma_major_m,
        sigma_minor_m,
        orientation_deg,
        sigma_lat_m,
        sigma_lon_m,
        sigma_alt_m,
    })
}

fn parse_hpr(
    talker: Talker,
    sentence: AttitudeSentence,
    mut f: Fields<'_>,
) -> Result<Hpr, DecodeError> {
    let time = f.time()?;
    let heading_deg = f.f64_in(0.0, 360.0)?;
    let pitch_deg = f.f64_in(-90.0, 90.0)?;
    let roll_deg = f.f64_in(-180.0, 180.0)?;
    let quality = match f.uint::<u8>()? {
        None => None,
        Some(q) => Some(FixQuality::from_code(q).ok_or_else(|| f.err())?),
    };
    let num_sats = f.uint::<u8>()?;
    let diff_age_s = f.f64_in(0.0, 1.0e6)?;
    let station = f.uint::<u16>()?;
    Ok(Hpr {
        talker,
        sentence,
        time,
        heading_deg,
        pitch_deg,
        roll_deg,
        quality,
        num_sats,
        diff_age_s,
        station,
    })
}

// ------------------------------------------------------------------ encoding

/// Number formatting of encoded sentences.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct NmeaStyle {
    /// Decimals of the minutes of latitude/longitude (7 gives 0.2 mm).
    pub minute_decimals: u8,
    /// Decimals of the seconds in time fields.
    pub time_decimals: u8,
}

impl Default for NmeaStyle {
    fn default() -> Self {
        Self {
            minute_decimals: 7,
            time_decimals: 2,
        }
    }
}

fn finish_sentence(mut w: SliceWriter<'_>) -> Result<usize, EncodeError> {
    let ck = xor_checksum(w.written().get(1..).unwrap_or(&[]));
    let _ = write!(w, "*{ck:02X}\r\n");
    w.finish()
}

fn start(w: &mut SliceWriter<'_>, talker: Talker, kind: &str) {
    w.push(b"$");
    w.push(&talker.as_bytes());
    w.push(kind.as_bytes());
}

fn put_time(w: &mut SliceWriter<'_>, t: Option<UtcTime>, decimals: u8) -> Result<(), EncodeError> {
    w.push(b",");
    if let Some(t) = t {
        if t.hour > 23 || t.minute > 59 || t.second > 60 || t.nanos >= 1_000_000_000 {
            return Err(EncodeError::BadValue);
        }
        let _ = write!(w, "{:02}{:02}{:02}", t.hour, t.minute, t.second);
        if decimals > 0 {
            let d = u32::from(decimals.min(9));
            let frac = t.nanos / 10u32.pow(9 - d);
            let _ = write!(w, ".{:0width$}", frac, width = d as usize);
        }
    }
    Ok(())
}

fn put_f64(w: &mut SliceWriter<'_>, v: Option<f64>, decimals: usize) -> Result<(), EncodeError> {
    w.push(b",");
    if let Some(v) = v {
        if !v.is_finite() {
            return Err(EncodeError::BadValue);
        }
        let _ = write!(w, "{v:.decimals$}");
    }
    Ok(())
}

fn put_uint(w: &mut SliceWriter<'_>, v: Option<u64>, width: usize) {
    w.push(b",");
    if let Some(v) = v {
        let _ = write!(w, "{v:0width$}");
    }
}

fn put_char(w: &mut SliceWriter<'_>, c: Option<u8>) {
    w.push(b",");
    if let Some(c) = c {
        w.push(&[c]);
    }
}

fn put_latlon(
    w: &mut SliceWriter<'_>,
    v: Option<f64>,
    deg_digits: usize,
    pos: u8,
    neg: u8,
    decimals: u8,
) -> Result<(), EncodeError> {
    w.push(b",");
    let Some(v) = v else {
        w.push(b",");
        return Ok(());
    };
    let limit = if deg_digits == 2 { 90.0 } else { 180.0 };
    if !v.is_finite() || v.abs() > limit {
        return Err(EncodeError::BadValue);
    }
    let a = v.abs();
    let mut deg = libm::floor(a);
    let scale = powi(10.0, u32::from(decimals));
    let mut min = libm::round((a - deg) * 60.0 * scale) / scale;
    if min >= 60.0 {
        min -= 60.0;
        deg += 1.0;
    }
    let d = usize::from(decimals);
    let width = if d == 0 { 2 } else { d + 3 };
    let _ = write!(
        w,
        "{:0dw$}{:0width$.d$},",
        deg as u32,
        min,
        dw = deg_digits,
        width = width,
        d = d
    );
    w.push(&[if v < 0.0 { neg } else { pos }]);
    Ok(())
}

/// Encodes a GGA sentence with CR LF into `out`; returns the length.
pub fn encode_gga(g: &Gga, style: NmeaStyle, out: &mut [u8]) -> Result<usize, EncodeError> {
    let mut w = SliceWriter::new(out);
    start(&mut w, g.talker, "GGA");
    put_time(&mut w, g.time, style.time_decimals)?;
    put_latlon(&mut w, g.lat_deg, 2, b'N', b'S', style.minute_decimals)?;
    put_latlon(&mut w, g.lon_deg, 3, b'E', b'W', style.minute_decimals)?;
    put_uint(&mut w, g.quality.map(|q| u64::from(q.code())), 1);
    put_uint(&mut w, g.num_sats.map(u64::from), 2);
    put_f64(&mut w, g.hdop, 2)?;
    put_f64(&mut w, g.alt_msl_m, 4)?;
    w.push(b",M");
    put_f64(&mut w, g.geoid_sep_m, 4)?;
    w.push(b",M");
    put_f64(&mut w, g.diff_age_s, 1)?;
    put_uint(&mut w, g.diff_station.map(u64::from), 4);
    finish_sentence(w)
}

/// Encodes an RMC sentence.
pub fn encode_rmc(r: &Rmc, style: NmeaStyle, out: &mut [u8]) -> Result<usize, EncodeError> {
    let mut w = SliceWriter::new(out);
    start(&mut w, r.talker, "RMC");
    put_time(&mut w, r.time, style.time_decimals)?;
    put_char(&mut w, r.valid.map(|v| if v { b'A' } else { b'V' }));
    put_latlon(&mut w, r.lat_deg, 2, b'N', b'S', style.minute_decimals)?;
    put_latlon(&mut w, r.lon_deg, 3, b'E', b'W', style.minute_decimals)?;
    put_f64(&mut w, r.speed_knots, 3)?;
    put_f64(&mut w, r.course_deg, 2)?;
    w.push(b",");
    if let Some(d) = r.date {
        if d.year < 1980 || d.year > 2079 || !(1..=12).contains(&d.month) || d.day == 0 {
            return Err(EncodeError::BadValue);
        }
        let _ = write!(w, "{:02}{:02}{:02}", d.day, d.month, d.year % 100);
    }
    put_f64(&mut w, r.mag_var_deg.map(f64::abs), 1)?;
    put_char(
        &mut w,
        r.mag_var_deg.map(|v| if v < 0.0 { b'W' } else { b'E' }),
    );
    put_char(&mut w, r.mode);
    if r.nav_status.is_some() {
        put_char(&mut w, r.nav_status);
    }
    finish_sentence(w)
}

/// Encodes a VTG sentence.
pub fn encode_vtg(v: &Vtg, out: &mut [u8]) -> Result<usize, EncodeError> {
    let mut w = SliceWriter::new(out);
    start(&mut w, v.talker, "VTG");
    put_f64(&mut w, v.course_true_deg, 2)?;
    w.push(b",T");
    put_f64(&mut w, v.course_mag_deg, 2)?;
    w.push(b",M");
    put_f64(&mut w, v.speed_knots, 3)?;
    w.push(b",N");
    put_f64(&mut w, v.speed_kmh, 3)?;
    w.push(b",K");
    put_char(&mut w, v.mode);
    finish_sentence(w)
}

/// Encodes an HDT sentence.
pub fn encode_hdt(h: &Hdt, out: &mut [u8]) -> Result<usize, EncodeError> {
    let mut w = SliceWriter::new(out);
    start(&mut w, h.talker, "HDT");
    put_f64(&mut w, h.heading_deg, 4)?;
    w.push(b",T");
    finish_sentence(w)
}

/// Encodes a GST sentence.
pub fn encode_gst(g: &Gst, style: NmeaStyle, out: &mut [u8]) -> Result<usize, EncodeError> {
    let mut w = SliceWriter::new(out);
    start(&mut w, g.talker, "GST");
    put_time(&mut w, g.time, style.time_decimals)?;
    for v in [g.rms, g.sigma_major_m, g.sigma_minor_m] {
        put_f64(&mut w, v, 3)?;
    }
    put_f64(&mut w, g.orientation_deg, 1)?;
    for v in [g.sigma_lat_m, g.sigma_lon_m, g.sigma_alt_m] {
        put_f64(&mut w, v, 3)?;
    }
    finish_sentence(w)
}

/// Encodes an HPR or TRA sentence.
pub fn encode_hpr(h: &Hpr, style: NmeaStyle, out: &mut [u8]) -> Result<usize, EncodeError> {
    let mut w = SliceWriter::new(out);
    let kind = match h.sentence {
        AttitudeSentence::Hpr => "HPR",
        AttitudeSentence::Tra => "TRA",
    };
    start(&mut w, h.talker, kind);
    put_time(&mut w, h.time, style.time_decimals)?;
    put_f64(&mut w, h.heading_deg, 4)?;
    put_f64(&mut w, h.pitch_deg, 4)?;
    put_f64(&mut w, h.roll_deg, 4)?;
    put_uint(&mut w, h.quality.map(|q| u64::from(q.code())), 1);
    put_uint(&mut w, h.num_sats.map(u64::from), 2);
    put_f64(&mut w, h.diff_age_s, 2)?;
    put_uint(&mut w, h.station.map(u64::from), 4);
    finish_sentence(w)
}

/// `base` to the power `exp` by binary exponentiation, the algorithm of
/// `f64::powi` (compiler-rt `__powidf2`), which `core` does not provide.
fn powi(mut base: f64, mut exp: u32) -> f64 {
    let mut r = 1.0;
    loop {
        if exp & 1 != 0 {
            r *= base;
        }
        exp >>= 1;
        if exp == 0 {
            return r;
        }
        base *= base;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line(s: &str) -> &[u8] {
        s.trim_end().as_bytes()
    }

    #[test]
    fn ublox_manual_gga_vector() {
        // u-blox 8 / M8 receiver description, GGA example.
        let s = parse_sentence(line(
            "$GPGGA,092725.00,4717.11399,N,00833.91590,E,1,08,1.01,499.6,M,48.0,M,,*5B",
        ))
        .unwrap();
        let Sentence::Gga(g) = s else { panic!("{s:?}") };
        assert_eq!(g.talker, Talker::Gp);
        assert_eq!(
            g.time.unwrap().millis_of_day(),
            (9 * 3600 + 27 * 60 + 25) * 1000
        );
        assert!((g.lat_deg.unwrap() - (47.0 + 17.11399 / 60.0)).abs() < 1e-12);
        assert!((g.lon_deg.unwrap() - (8.0 + 33.91590 / 60.0)).abs() < 1e-12);
        assert_eq!(g.quality, Some(FixQuality::Autonomous));
        assert_eq!(g.num_sats, Some(8));
        assert_eq!(g.hdop, Some(1.01));
        assert_eq!(g.alt_msl_m, Some(499.6));
        assert_eq!(g.geoid_sep_m, Some(48.0));
        assert_eq!(g.diff_age_s, None);
        assert_eq!(g.diff_station, None);
    }

    #[test]
    fn classic_spec_examples_south_west_and_no_decimals() {
        let Sentence::Gga(g) = parse_sentence(line(
            "$GPGGA,092750.000,5321.6802,N,00630.3372,W,1,8,1.03,61.7,M,55.2,M,,*76",
        ))
        .unwrap() else {
            panic!()
        };
        assert!(g.lon_deg.unwrap() < 0.0, "W must be negative");
        let Sentence::Rmc(r) = parse_sentence(line(
            "$GPRMC,123519,A,4807.038,N,01131.000,E,022.4,084.4,230394,003.1,W*6A",
        ))
        .unwrap() else {
            panic!()
        };
        assert_eq!(r.valid, Some(true));
        assert_eq!(r.speed_knots, Some(22.4));
        assert_eq!(r.course_deg, Some(84.4));
        assert_eq!(
            r.date,
            Some(Date {
                year: 1994,
                month: 3,
                day: 23
            })
        );
        assert_eq!(r.mag_var_deg, Some(-3.1));
        assert!((r.speed_mps().unwrap() - 22.4 * 0.514_444).abs() < 1e-3);
    }

    #[test]
    fn ublox_rmc_vtg_gst_vectors() {
        let Sentence::Rmc(r) = parse_sentence(line(
            "$GPRMC,083559.00,A,4717.11437,N,00833.91522,E,0.004,77.52,091202,,,A*57",
        ))
        .unwrap() else {
            panic!()
        };
        assert_eq!(r.mode, Some(b'A'));
        assert_eq!(r.mag_var_deg, None);
        let Sentence::Vtg(v) =
            parse_sentence(line("$GPVTG,77.52,T,,M,0.004,N,0.008,K,A*06")).unwrap()
        else {
            panic!()
        };
        assert_eq!(v.course_true_deg, Some(77.52));
        assert_eq!(v.course_mag_deg, None);
        assert!((v.speed_mps().unwrap() - 0.008 / 3.6).abs() < 1e-12);
        let Sentence::Gst(g) =
            parse_sentence(line("$GPGST,082356.00,1.8,,,,1.7,1.3,2.2*7E")).unwrap()
        else {
            panic!()
        };
        assert_eq!(g.rms, Some(1.8));
        assert_eq!(g.sigma_major_m, None);
        assert_eq!(g.orientation_deg, None);
        assert_eq!(
            (g.sigma_lat_m, g.sigma_lon_m, g.sigma_alt_m),
            (Some(1.7), Some(1.3), Some(2.2))
        );
    }

    #[test]
    fn hdt_and_unicore_hpr_vectors() {
        // NovAtel OEM7 GPHDT example.
        let Sentence::Hdt(h) = parse_sentence(line("$GPHDT,75.5664,T*36")).unwrap() else {
            panic!()
        };
        assert_eq!(h.heading_deg, Some(75.5664));
        // Unicore protocol manual HPR example.
        let Sentence::Hpr(h) = parse_sentence(line(
            "$GNHPR,081212.00,341.48,-00.64,000.00,4,46,0.00,0999*4F",
        ))
        .unwrap() else {
            panic!()
        };
        assert_eq!(h.sentence, AttitudeSentence::Hpr);
        assert_eq!(h.heading_deg, Some(341.48));
        assert_eq!(h.pitch_deg, Some(-0.64));
        assert_eq!(h.quality, Some(FixQuality::RtkFixed));
        assert_eq!(h.num_sats, Some(46));
        assert_eq!(h.station, Some(999));
    }

    #[test]
    fn checksum_errors_are_specific() {
        assert_eq!(
            parse_sentence(line("$GPHDT,75.5664,T*37")),
            Err(DecodeError::BadChecksum {
                protocol: Protocol::Nmea,
                expected: 0x36,
                got: 0x37
            })
        );
        assert_eq!(
            parse_sentence(line("$GPHDT,75.5664,T")),
            Err(DecodeError::MissingChecksum {
                protocol: Protocol::Nmea
            })
        );
        assert_eq!(
            parse_sentence(line("$GPHDT,75.5664,T*3G")),
            Err(DecodeError::MalformedChecksum {
                protocol: Protocol::Nmea
            })
        );
        // Lower-case hex is accepted.
        assert!(
            parse_sentence(line(
                "$GNHPR,155812.60,291.4968,000.7811,000.0000,4,20,0.00,0999*58"
            ))
            .is_ok()
        );
    }

    #[test]
    fn bad_fields_name_message_and_index() {
        let mut buf = [0u8; 128];
        // Latitude minutes 61 is invalid: field 2 of GGA.
        let body = b"GPGGA,092725.00,4761.11399,N,00833.91590,E,1,08,1.01,499.6,M,48.0,M,,";
        let n = body.len();
        buf[0] = b'$';
        buf[1..=n].copy_from_slice(body);
        let ck = xor_checksum(body);
        let tail = [
            b'*',
            b"0123456789ABCDEF"[(ck >> 4) as usize],
            b"0123456789ABCDEF"[(ck & 15) as usize],
        ];
        buf[n + 1..n + 4].copy_from_slice(&tail);
        assert_eq!(
            parse_sentence(&buf[..n + 4]),
            Err(DecodeError::BadField {
                kind: MessageKind::Gga,
                field: 2
            })
        );
    }

    #[test]
    fn long_rtk_gga_round_trips_beyond_82_chars() {
        let g = Gga {
            talker: Talker::Gn,
            time: UtcTime::from_seconds_of_day(3723.45),
            lat_deg: Some(-34.123_456_789_1),
            lon_deg: Some(-117.987_654_321),
            quality: Some(FixQuality::RtkFixed),
            num_sats: Some(31),
            hdop: Some(0.55),
            alt_msl_m: Some(1234.5678),
            geoid_sep_m: Some(-32.1234),
            diff_age_s: Some(1.2),
            diff_station: Some(123),
        };
        let mut buf = [0u8; 200];
        let n = encode_gga(
            &g,
            NmeaStyle {
                minute_decimals: 9,
                time_decimals: 3,
            },
            &mut buf,
        )
        .unwrap();
        assert!(n > 84, "sentence is {n} bytes");
        assert_eq!(&buf[n - 2..n], b"\r\n");
        let Sentence::Gga(d) = parse_sentence(&buf[..n - 2]).unwrap() else {
            panic!()
        };
        assert!((d.lat_deg.unwrap() - g.lat_deg.unwrap()).abs() < 1e-10);
        assert!((d.lon_deg.unwrap() - g.lon_deg.unwrap()).abs() < 1e-10);
        assert_eq!(d.quality, g.quality);
        assert_eq!(d.diff_station, Some(123));
        assert_eq!(d.time.unwrap().millis_of_day(), 3_723_450);
    }

    #[test]
    fn latlon_rounding_carries_into_degrees() {
        let g = Gga {
            talker: Talker::Gp,
            time: None,
            lat_deg: Some(47.999_999_999_9),
            lon_deg: Some(8.0),
            quality: None,
            num_sats: None,
            hdop: None,
            alt_msl_m: None,
            geoid_sep_m: None,
            diff_age_s: None,
            diff_station: None,
        };
        let mut buf = [0u8; 128];
        let n = encode_gga(
            &g,
            NmeaStyle {
                minute_decimals: 4,
                time_decimals: 2,
            },
            &mut buf,
        )
        .unwrap();
        let s = core::str::from_utf8(&buf[..n]).unwrap();
        assert!(s.starts_with("$GPGGA,,4800.0000,N,00800.0000,E,"), "{s}");
        assert!(parse_sentence(&buf[..n - 2]).is_ok());
    }
}
