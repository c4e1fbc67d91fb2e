//! RTK receiver emulator: given the true antenna pose and the GNSS time of an
//! epoch, writes the bytes a dual-antenna receiver would send (NMEA GGA / RMC /
//! VTG / HDT / GST / HPR, Unicore `#HEADINGA` / `#UNIHEADINGA`, UBX NAV-PVT /
//! NAV-RELPOSNED) into a caller buffer.
//!
//! The fix quality of position and heading and dropouts are inputs, so a plant
//! model or a test can script an RTK fixed → float → lost sequence. The emulator
//! adds no noise: the caller passes the pose it wants reported.
//!
//! Frames: latitude/longitude WGS-84 degrees, height above the ellipsoid in m,
//! heading clockwise from true north of the primary→secondary antenna baseline,
//! velocity north/east/down in m/s.

use fieldctl_codecs::gnss::nmea::{
    self, AttitudeSentence, Gga, Gst, Hdt, Hpr, NmeaStyle, Rmc, Vtg,
};
use fieldctl_codecs::gnss::ubx::{self, CarrSoln, NavPvt, RelPosNed};
use fieldctl_codecs::gnss::unicore::{self, AttitudeLog, HeadingLog, PosType, SolStatus};
use fieldctl_codecs::gnss::{Date, EncodeError, FixQuality, Talker, UtcTime};
use io_bridge::gnss::epoch::kinds;

/// True state of the receiver's antennas at an epoch.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Truth {
    pub lat_deg: f64,
    pub lon_deg: f64,
    /// Height above the WGS-84 ellipsoid, m.
    pub height_m: f64,
    /// Baseline heading, degrees clockwise from true north.
    pub heading_deg: f64,
    pub pitch_deg: f64,
    pub vel_n_mps: f64,
    pub vel_e_mps: f64,
    pub vel_d_mps: f64,
}

/// GNSS time of an epoch.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GnssTime {
    pub gps_week: u16,
    /// GPS time of week, ms.
    pub gps_tow_ms: u32,
    /// GPS - UTC, s.
    pub leap_seconds: u8,
}

impl GnssTime {
    /// UTC time of day and date of this GPS time.
    pub fn utc(&self) -> (UtcTime, Date) {
        let total_ms = i64::from(self.gps_week) * 604_800_000 + i64::from(self.gps_tow_ms)
            - i64::from(self.leap_seconds) * 1000;
        let days = total_ms.div_euclid(86_400_000);
        let ms = total_ms.rem_euclid(86_400_000) as u32;
        // GPS epoch 1980-01-06 is day 3657 of the Unix epoch.
        let (year, month, day) = civil_from_days(days + 3657);
        let time = UtcTime {
            hour: (ms / 3_600_000) as u8,
            minute: (ms / 60_000 % 60) as u8,
            second: (ms / 1000 % 60) as u8,
            nanos: ms % 1000 * 1_000_000,
        };
        (
            time,
            Date {
                year: year as u16,
                month,
                day,
            },
        )
    }

    /// This time plus `ms`, rolling the week.
    /// This time moved by `ms` (either way; a receiver clock error or glitch),
    /// clamped at the GPS epoch.
    pub fn shifted_ms(&self, ms: i64) -> Self {
        let t = (i64::from(self.gps_week) * 604_800_000 + i64::from(self.gps_tow_ms) + ms).max(0);
        Self {
            gps_week: (t / 604_800_000) as u16,
            gps_tow_ms: (t % 604_800_000) as u32,
            leap_seconds: self.leap_seconds,
        }
    }

    pub fn plus_ms(&self, ms: u32) -> Self {
        let t = u64::from(self.gps_tow_ms) + u64::from(ms);
        Self {
            gps_week: self.gps_week.wrapping_add((t / 604_800_000) as u16),
            gps_tow_ms: (t % 604_800_000) as u32,
            leap_seconds: self.leap_seconds,
        }
    }
}

/// Days since 1970-01-01 to (year, month, day), proleptic Gregorian
/// (H. Hinnant's algorithm).
fn civil_from_days(z: i64) -> (i64, u8, u8) {
    let z = z + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u8;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u8;
    let y = yoe + era * 400 + i64::from(m <= 2);
    (y, m, d)
}

/// What the emulated receiver sends.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EmulatorConfig {
    /// Bit set of [`kinds`] to emit each epoch, in the fixed order GGA, RMC, VTG,
    /// HDT, GST, HPR, heading log, NAV-PVT, NAV-RELPOSNED.
    pub outputs: u16,
    pub talker: Talker,
    /// Which ASCII heading log `kinds::HEADING_LOG` means.
    pub heading_log: HeadingLog,
    /// `$--HPR` or `$--TRA` for `kinds::HPR`.
    pub attitude_sentence: AttitudeSentence,
    pub baseline_m: f64,
    /// Geoid separation reported in GGA (ellipsoid minus MSL), m.
    pub geoid_sep_m: f64,
    pub style: NmeaStyle,
    pub num_sats: u8,
    pub station_id: u16,
}

impl Default for EmulatorConfig {
    fn default() -> Self {
        Self {
            outputs: kinds::GGA | kinds::RMC | kinds::HDT | kinds::GST,
            talker: Talker::Gn,
            heading_log: HeadingLog::UniHeading,
            attitude_sentence: AttitudeSentence::Hpr,
            baseline_m: 2.0,
            geoid_sep_m: 0.0,
            style: NmeaStyle::default(),
            num_sats: 24,
            station_id: 1,
        }
    }
}

/// Outage inputs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Dropout {
    #[default]
    None,
    /// The receiver sends nothing (cable cut, power loss).
    Silent,
    /// Heading messages are not sent.
    Heading,
    /// Position messages are not sent.
    Position,
}

/// The emulator. Inputs change between epochs; [`RtkEmulator::epoch`] writes one.
#[derive(Debug, Clone)]
pub struct RtkEmulator {
    cfg: EmulatorConfig,
    quality: FixQuality,
    heading_quality: FixQuality,
    dropout: Dropout,
}

/// 1-sigma horizontal accuracy a receiver reports for a fix quality, m.
pub fn sigma_for(q: FixQuality) -> f64 {
    match q {
        FixQuality::RtkFixed => 0.01,
        FixQuality::RtkFloat => 0.25,
        FixQuality::Differential => 0.6,
        FixQuality::Autonomous | FixQuality::Pps => 1.5,
        _ => 99.0,
    }
}

impl RtkEmulator {
    pub fn new(cfg: EmulatorConfig) -> Self {
        Self {
            cfg,
            quality: FixQuality::RtkFixed,
            heading_quality: FixQuality::RtkFixed,
            dropout: Dropout::None,
        }
    }
    pub fn config(&self) -> &EmulatorConfig {
        &self.cfg
    }
    pub fn set_quality(&mut self, q: FixQuality) {
        self.quality = q;
    }
    pub fn set_heading_quality(&mut self, q: FixQuality) {
        self.heading_quality = q;
    }
    pub fn set_dropout(&mut self, d: Dropout) {
        self.dropout = d;
    }
    pub fn quality(&self) -> FixQuality {
        self.quality
    }

    /// Writes every configured message of one epoch into `out`; returns the
    /// number of bytes. `Ok(0)` during a silent dropout.
    pub fn epoch(
        &mut self,
        truth: &Truth,
        t: GnssTime,
        out: &mut [u8],
    ) -> Result<usize, EncodeError> {
        check_finite(truth)?;
        if self.dropout == Dropout::Silent {
            return Ok(0);
        }
        let c = self.cfg;
        let want = |k: u16| c.outputs & k != 0;
        let pos_on = self.dropout != Dropout::Position;
        let hdg_on = self.dropout != Dropout::Heading;
        let x = EpochInputs::new(c, truth, t, self.quality, self.heading_quality);
        let mut n = 0;

        macro_rules! put {
            ($e:expr) => {{
                let written = $e(out.get_mut(n..).ok_or(EncodeError::BufferTooSmall)?)?;
                n += written;
            }};
        }

        if want(kinds::GGA) && pos_on {
            let g = x.gga();
            put!(|b: &mut [u8]| nmea::encode_gga(&g, c.style, b));
        }
        if want(kinds::RMC) && pos_on {
            let r = x.rmc();
            put!(|b: &mut [u8]| nmea::encode_rmc(&r, c.style, b));
        }
        if want(kinds::VTG) && pos_on {
            let v = x.vtg();
            put!(|b: &mut [u8]| nmea::encode_vtg(&v, b));
        }
        if want(kinds::HDT) && hdg_on {
            let h = x.hdt();
            put!(|b: &mut [u8]| nmea::encode_hdt(&h, b));
        }
        if want(kinds::GST) && pos_on {
            let g = x.gst();
            put!(|b: &mut [u8]| nmea::encode_gst(&g, c.style, b));
        }
        if want(kinds::HPR) && hdg_on {
            let h = x.hpr();
            put!(|b: &mut [u8]| nmea::encode_hpr(&h, c.style, b));
        }
        if want(kinds::HEADING_LOG) && hdg_on {
            let a = x.attitude_log();
            put!(|b: &mut [u8]| unicore::encode_attitude(&a, b));
        }
        if want(kinds::NAV_PVT) && pos_on {
            let p = x.nav_pvt();
            let payload = p.encode_payload();
            put!(|b: &mut [u8]| ubx::encode_frame(ubx::CLASS_NAV, ubx::ID_NAV_PVT, &payload, b));
        }
        if want(kinds::RELPOSNED) && hdg_on {
            let r = x.relposned();
            let (payload, len) = r.encode_payload();
            put!(|b: &mut [u8]| ubx::encode_frame(
                ubx::CLASS_NAV,
                ubx::ID_NAV_RELPOSNED,
                &payload[..len],
                b
            ));
        }
        Ok(n)
    }
}

/// Every input value must be finite: a NaN would be written as garbage digits.
fn check_finite(truth: &Truth) -> Result<(), EncodeError> {
    for v in [
        truth.lat_deg,
        truth.lon_deg,
        truth.height_m,
        truth.heading_deg,
        truth.pitch_deg,
        truth.vel_n_mps,
        truth.vel_e_mps,
        truth.vel_d_mps,
    ] {
        if !v.is_finite() {
            return Err(EncodeError::BadValue);
        }
    }
    Ok(())
}

/// What one epoch's messages are built from: the truth, the emulator's inputs
/// and the values derived from them once per epoch (degrees, m/s, m).
#[derive(Clone, Copy)]
struct EpochInputs<'a> {
    c: EmulatorConfig,
    truth: &'a Truth,
    t: GnssTime,
    utc: UtcTime,
    date: Date,
    q: FixQuality,
    hq: FixQuality,
    has_pos: bool,
    has_hdg: bool,
    /// Baseline heading in [0, 360).
    heading: f64,
    /// Ground speed.
    speed: f64,
    /// Course over ground in [0, 360).
    course: f64,
    /// 1-sigma horizontal accuracy of the position fix.
    sigma: f64,
}

impl<'a> EpochInputs<'a> {
    fn new(
        c: EmulatorConfig,
        truth: &'a Truth,
        t: GnssTime,
        q: FixQuality,
        hq: FixQuality,
    ) -> Self {
        let (utc, date) = t.utc();
        let has_pos = q.has_position();
        let has_hdg = hq.has_position();
        let heading = truth.heading_deg.rem_euclid(360.0);
        let speed = truth.vel_n_mps.hypot(truth.vel_e_mps);
        let course = truth
            .vel_e_mps
            .atan2(truth.vel_n_mps)
            .to_degrees()
            .rem_euclid(360.0);
        let sigma = sigma_for(q);
        Self {
            c,
            truth,
            t,
            utc,
            date,
            q,
            hq,
            has_pos,
            has_hdg,
            heading,
            speed,
            course,
            sigma,
        }
    }

    fn gga(&self) -> Gga {
        let Self {
            c,
            truth,
            utc,
            q,
            has_pos,
            ..
        } = *self;
        Gga {
            talker: c.talker,
            time: Some(utc),
            lat_deg: has_pos.then_some(truth.lat_deg),
            lon_deg: has_pos.then_some(truth.lon_deg),
            quality: Some(q),
            num_sats: Some(if has_pos { c.num_sats } else { 0 }),
            hdop: Some(if has_pos { 0.6 } else { 99.99 }),
            alt_msl_m: has_pos.then_some(truth.height_m - c.geoid_sep_m),
            geoid_sep_m: has_pos.then_some(c.geoid_sep_m),
            diff_age_s: matches!(
                q,
                FixQuality::RtkFixed | FixQuality::RtkFloat | FixQuality::Differential
            )
            .then_some(1.0),
            diff_station: matches!(
                q,
                FixQuality::RtkFixed | FixQuality::RtkFloat | FixQuality::Differential
            )
            .then_some(c.station_id),
        }
    }

    fn rmc(&self) -> Rmc {
        let Self {
            c,
            truth,
            utc,
            date,
            q,
            has_pos,
            speed,
            course,
            ..
        } = *self;
        Rmc {
            talker: c.talker,
            time: Some(utc),
            valid: Some(has_pos),
            lat_deg: has_pos.then_some(truth.lat_deg),
            lon_deg: has_pos.then_some(truth.lon_deg),
            speed_knots: has_pos.then_some(speed / nmea::KNOT_MPS),
            course_deg: has_pos.then_some(course),
            date: Some(date),
            mag_var_deg: None,
            mode: Some(match q {
                FixQuality::RtkFixed => b'R',
                FixQuality::RtkFloat => b'F',
                FixQuality::Differential => b'D',
                FixQuality::Autonomous => b'A',
                _ => b'N',
            }),
            nav_status: None,
        }
    }

    fn vtg(&self) -> Vtg {
        let Self {
            c,
            has_pos,
            speed,
            course,
            ..
        } = *self;
        Vtg {
            talker: c.talker,
            course_true_deg: has_pos.then_some(course),
            course_mag_deg: None,
            speed_knots: has_pos.then_some(speed / nmea::KNOT_MPS),
            speed_kmh: has_pos.then_some(speed * 3.6),
            mode: Some(if has_pos { b'D' } else { b'N' }),
        }
    }

    fn hdt(&self) -> Hdt {
        let Self {
            c,
            has_hdg,
            heading,
            ..
        } = *self;
        Hdt {
            talker: c.talker,
            heading_deg: has_hdg.then_some(heading),
        }
    }

    fn gst(&self) -> Gst {
        let Self { c, utc, sigma, .. } = *self;
        Gst {
            talker: c.talker,
            time: Some(utc),
            rms: Some(sigma),
            sigma_major_m: Some(sigma),
            sigma_minor_m: Some(sigma),
            orientation_deg: Some(0.0),
            sigma_lat_m: Some(sigma),
            sigma_lon_m: Some(sigma),
            sigma_alt_m: Some(sigma * 2.0),
        }
    }

    fn hpr(&self) -> Hpr {
        let Self {
            c,
            truth,
            utc,
            hq,
            has_hdg,
            heading,
            ..
        } = *self;
        Hpr {
            talker: c.talker,
            sentence: c.attitude_sentence,
            time: Some(utc),
            heading_deg: has_hdg.then_some(heading),
            pitch_deg: has_hdg.then_some(truth.pitch_deg),
            roll_deg: has_hdg.then_some(0.0),
            quality: Some(hq),
            num_sats: Some(c.num_sats),
            diff_age_s: Some(1.0),
            station: Some(c.station_id),
        }
    }

    fn attitude_log(&self) -> AttitudeLog {
        let Self {
            c,
            truth,
            t,
            hq,
            heading,
            ..
        } = *self;
        let (sol_status, pos_type) = match hq {
            FixQuality::RtkFixed => (SolStatus::Computed, PosType::Fixed),
            FixQuality::RtkFloat => (SolStatus::Computed, PosType::Float),
            FixQuality::Differential => (SolStatus::Computed, PosType::PsrDiff),
            FixQuality::Autonomous => (SolStatus::Computed, PosType::Single),
            _ => (SolStatus::InsufficientObs, PosType::None),
        };
        let computed = sol_status == SolStatus::Computed;
        let mut stn = [0u8; 4];
        let digits = [
            b'0' + (c.station_id / 1000 % 10) as u8,
            b'0' + (c.station_id / 100 % 10) as u8,
            b'0' + (c.station_id / 10 % 10) as u8,
            b'0' + (c.station_id % 10) as u8,
        ];
        stn.copy_from_slice(&digits);
        AttitudeLog {
            log: c.heading_log,
            gps_week: Some(t.gps_week),
            gps_tow_ms: Some(t.gps_tow_ms),
            leap_seconds: (c.heading_log == HeadingLog::UniHeading).then_some(t.leap_seconds),
            sol_status,
            pos_type,
            baseline_m: if computed { c.baseline_m } else { 0.0 },
            heading_deg: if computed { heading } else { 0.0 },
            pitch_deg: if computed {
                truth.pitch_deg.clamp(-90.0, 90.0)
            } else {
                0.0
            },
            heading_sd_deg: if computed {
                (sigma_for(hq) / c.baseline_m.max(0.1)).to_degrees()
            } else {
                0.0
            },
            pitch_sd_deg: if computed {
                2.0 * (sigma_for(hq) / c.baseline_m.max(0.1)).to_degrees()
            } else {
                0.0
            },
            station_id: stn,
            svs_tracked: Some(c.num_sats),
            svs_used: Some(if computed { c.num_sats } else { 0 }),
        }
    }

    fn nav_pvt(&self) -> NavPvt {
        let Self {
            c,
            truth,
            t,
            utc,
            date,
            q,
            has_pos,
            speed,
            course,
            sigma,
            ..
        } = *self;
        let mut p = NavPvt {
            itow_ms: t.gps_tow_ms,
            year: date.year,
            month: date.month,
            day: date.day,
            hour: utc.hour,
            min: utc.minute,
            sec: utc.second,
            valid: 0b0111,
            t_acc_ns: 20,
            nano_ns: utc.nanos as i32,
            fix_type: if has_pos { 3 } else { 0 },
            num_sv: if has_pos { c.num_sats } else { 0 },
            lon_1e7_deg: (truth.lon_deg / ubx::SCALE_LATLON_DEG).round() as i32,
            lat_1e7_deg: (truth.lat_deg / ubx::SCALE_LATLON_DEG).round() as i32,
            height_mm: (truth.height_m / ubx::SCALE_MM).round() as i32,
            hmsl_mm: ((truth.height_m - c.geoid_sep_m) / ubx::SCALE_MM).round() as i32,
            h_acc_mm: (sigma / ubx::SCALE_MM).round() as u32,
            v_acc_mm: (2.0 * sigma / ubx::SCALE_MM).round() as u32,
            vel_n_mm_s: (truth.vel_n_mps / ubx::SCALE_MM).round() as i32,
            vel_e_mm_s: (truth.vel_e_mps / ubx::SCALE_MM).round() as i32,
            vel_d_mm_s: (truth.vel_d_mps / ubx::SCALE_MM).round() as i32,
            g_speed_mm_s: (speed / ubx::SCALE_MM).round() as i32,
            head_mot_1e5_deg: (course / ubx::SCALE_HEADING_DEG).round() as i32,
            s_acc_mm_s: 50,
            head_acc_1e5_deg: 100_000,
            p_dop_0_01: if has_pos { 120 } else { 9999 },
            flags3: if has_pos { 0 } else { 1 },
            ..NavPvt::default()
        };
        let carr = match q {
            FixQuality::RtkFixed => CarrSoln::Fixed,
            FixQuality::RtkFloat => CarrSoln::Float,
            _ => CarrSoln::None,
        };
        p.set_solution(
            has_pos,
            matches!(
                q,
                FixQuality::RtkFixed | FixQuality::RtkFloat | FixQuality::Differential
            ),
            carr,
        );
        p
    }

    fn relposned(&self) -> RelPosNed {
        let Self {
            c,
            truth,
            t,
            hq,
            has_hdg,
            heading,
            ..
        } = *self;
        let (hs, hc) = heading.to_radians().sin_cos();
        let (ps, pc) = truth.pitch_deg.to_radians().sin_cos();
        let l = c.baseline_m;
        let ned = [l * pc * hc, l * pc * hs, -l * ps];
        let split = |m: f64| -> (i32, i8) {
            let cm = (m / ubx::SCALE_CM).trunc();
            let hp = ((m - cm * ubx::SCALE_CM) / ubx::SCALE_0_1_MM)
                .round()
                .clamp(-99.0, 99.0);
            (cm as i32, hp as i8)
        };
        let (n_cm, n_hp) = split(ned[0]);
        let (e_cm, e_hp) = split(ned[1]);
        let (d_cm, d_hp) = split(ned[2]);
        let (l_cm, l_hp) = split(l);
        let mut r = RelPosNed {
            version: 1,
            ref_station_id: c.station_id,
            itow_ms: t.gps_tow_ms,
            rel_pos_n_cm: n_cm,
            rel_pos_e_cm: e_cm,
            rel_pos_d_cm: d_cm,
            rel_pos_length_cm: l_cm,
            rel_pos_heading_1e5_deg: ((heading / ubx::SCALE_HEADING_DEG).round() as i32)
                .rem_euclid(36_000_000),
            rel_pos_hp_n_0_1mm: n_hp,
            rel_pos_hp_e_0_1mm: e_hp,
            rel_pos_hp_d_0_1mm: d_hp,
            rel_pos_hp_length_0_1mm: l_hp,
            acc_n_0_1mm: (sigma_for(hq) / ubx::SCALE_0_1_MM) as u32,
            acc_e_0_1mm: (sigma_for(hq) / ubx::SCALE_0_1_MM) as u32,
            acc_d_0_1mm: (2.0 * sigma_for(hq) / ubx::SCALE_0_1_MM) as u32,
            acc_length_0_1mm: (sigma_for(hq) / ubx::SCALE_0_1_MM) as u32,
            acc_heading_1e5_deg: ((sigma_for(hq) / l.max(0.1)).to_degrees()
                / ubx::SCALE_HEADING_DEG) as u32,
            flags: 0,
        };
        let carr = match hq {
            FixQuality::RtkFixed => CarrSoln::Fixed,
            FixQuality::RtkFloat => CarrSoln::Float,
            _ => CarrSoln::None,
        };
        r.set_solution(has_hdg, has_hdg, carr, has_hdg && carr != CarrSoln::None);
        r
    }
}

/// Largest epoch the emulator writes with every output enabled, with margin.
pub const MAX_EPOCH_BYTES: usize = 2048;

#[cfg(test)]
mod tests {
    use super::*;
    use io_bridge::gnss::epoch::{EpochMerger, MergeConfig};
    use io_bridge::gnss::stream::Decoder;

    #[test]
    fn gps_time_to_utc() {
        // GPS week 2428, tow 116060 s, leap 18 -> 2026-07-20 08:14:02 UTC
        // (week 2428 starts Sunday 2026-07-19).
        let t = GnssTime {
            gps_week: 2428,
            gps_tow_ms: 116_060_000,
            leap_seconds: 18,
        };
        let (utc, date) = t.utc();
        assert_eq!((utc.hour, utc.minute, utc.second), (8, 14, 2));
        assert_eq!(
            date,
            Date {
                year: 2026,
                month: 7,
                day: 20
            }
        );
        // GPS epoch itself.
        let (_, d0) = GnssTime {
            gps_week: 0,
            gps_tow_ms: 18_000,
            leap_seconds: 18,
        }
        .utc();
        assert_eq!(
            d0,
            Date {
                year: 1980,
                month: 1,
                day: 6
            }
        );
    }

    fn truth() -> Truth {
        Truth {
            lat_deg: 34.123_456_78,
            lon_deg: 108.987_654_32,
            height_m: 412.345,
            heading_deg: 87.5,
            pitch_deg: 1.2,
            vel_n_mps: 0.0,
            vel_e_mps: 0.025,
            vel_d_mps: 0.0,
        }
    }

    const T0: GnssTime = GnssTime {
        gps_week: 2400,
        gps_tow_ms: 200_000_000,
        leap_seconds: 18,
    };

    #[test]
    fn every_output_decodes_and_merges_to_the_truth() {
        let mut emu = RtkEmulator::new(EmulatorConfig {
            outputs: 0x1FF,
            ..EmulatorConfig::default()
        });
        let mut buf = [0u8; MAX_EPOCH_BYTES];
        let n = emu.epoch(&truth(), T0, &mut buf).unwrap();
        let mut dec = Decoder::new();
        let msgs: Vec<_> = dec.feed(&buf[..n]).collect();
        assert_eq!(msgs.len(), 9, "{msgs:?}");
        assert!(msgs.iter().all(Result::is_ok), "{msgs:?}");
        let mut m = EpochMerger::new(MergeConfig {
            expected: 0x1FF,
            ..MergeConfig::default()
        });
        let mut got = None;
        for msg in msgs.iter().flatten() {
            for e in m.push(msg, 1).into_iter().flatten() {
                got = Some(e);
            }
        }
        let e = got.expect("one epoch");
        assert!(e.complete);
        let p = e.position.unwrap();
        assert_eq!(p.quality, FixQuality::RtkFixed);
        assert!((p.lat_deg - truth().lat_deg).abs() < 1e-9);
        assert!((p.lon_deg - truth().lon_deg).abs() < 1e-9);
        assert!((e.heading.unwrap().heading_deg - 87.5).abs() < 1e-4);
        assert!((e.velocity.unwrap().speed_mps - 0.025).abs() < 1e-3);
    }

    #[test]
    fn quality_inputs_change_the_wire() {
        let mut emu = RtkEmulator::new(EmulatorConfig {
            outputs: kinds::GGA | kinds::HEADING_LOG | kinds::NAV_PVT | kinds::RELPOSNED,
            ..EmulatorConfig::default()
        });
        emu.set_quality(FixQuality::RtkFloat);
        emu.set_heading_quality(FixQuality::NoFix);
        let mut buf = [0u8; MAX_EPOCH_BYTES];
        let n = emu.epoch(&truth(), T0, &mut buf).unwrap();
        let s = String::from_utf8_lossy(&buf[..n]);
        assert!(s.contains(",5,24,"), "GGA quality 5: {s}");
        assert!(s.contains("INSUFFICIENT_OBS,NONE"), "{s}");
        let mut m = EpochMerger::new(MergeConfig {
            expected: kinds::GGA | kinds::HEADING_LOG | kinds::NAV_PVT | kinds::RELPOSNED,
            ..MergeConfig::default()
        });
        let mut dec = Decoder::new();
        let msgs: Vec<_> = dec.feed(&buf[..n]).flatten().collect();
        let e = msgs
            .iter()
            .flat_map(|msg| m.push(msg, 1))
            .flatten()
            .last()
            .unwrap();
        assert_eq!(e.position.unwrap().quality, FixQuality::RtkFloat);
        assert!(e.heading.is_none(), "no heading without a solution");
        emu.set_dropout(Dropout::Silent);
        assert_eq!(emu.epoch(&truth(), T0, &mut buf).unwrap(), 0);
    }

    #[test]
    fn small_buffer_is_an_error_not_a_panic() {
        let mut emu = RtkEmulator::new(EmulatorConfig::default());
        let mut buf = [0u8; 50];
        assert_eq!(
            emu.epoch(&truth(), T0, &mut buf),
            Err(EncodeError::BufferTooSmall)
        );
        let mut bad = truth();
        bad.lat_deg = f64::NAN;
        assert_eq!(
            emu.epoch(&bad, T0, &mut [0u8; MAX_EPOCH_BYTES]),
            Err(EncodeError::BadValue)
        );
    }
}
