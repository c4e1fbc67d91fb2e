//! Merges the messages of one receiver epoch (position, heading, velocity,
//! accuracy) into one [`Epoch`], whatever protocol each part came in.
//!
//! Epochs are keyed by UTC milliseconds of the day. Messages with GPS time
//! (Unicore/NovAtel logs, UBX iTOW) are converted with the GPS-UTC leap seconds,
//! learned from the `#UNIHEADINGA` header or from NAV-PVT (which carries both), and
//! otherwise taken from the configuration. UBX messages are always matched by iTOW,
//! as u-blox specifies for the messages of one navigation epoch: NAV-PVT's UTC fields
//! are a result of the solution, not its key (a receiver whose UTC fields stand
//! still while iTOW advances still gives one epoch per iTOW). A leap second learned
//! from NAV-PVT is taken only when it is whole, within ±2 s of the configured value
//! and the same over [`LEAP_CONFIRM`] epochs in a row. Messages without any time (HDT, VTG)
//! belong to the epoch that is open when they arrive, or, if none is, to the
//! next one that opens within [`MergeConfig::keyless_window_ns`].
//!
//! An epoch is emitted as soon as every expected message kind has arrived, when
//! a message of a newer epoch arrives, or when it has been open longer than
//! [`MergeConfig::max_wait_ns`] (see [`EpochMerger::poll`]). Messages for an
//! epoch already emitted are counted as late and dropped.
//!
//! **Refused epochs do not move "latest".** The bridge refuses an epoch after the
//! merger emitted it (its time ahead of the host, behind the last one, implausible)
//! and says so with [`EpochMerger::refused`]: the key that makes later messages
//! "late" goes back to the last epoch not refused. A single glitched time (+1 h, or
//! -13 h, which reads as +11 h modulo the day) therefore never makes every correct
//! epoch after it look late: the next one is merged and emitted as usual.
//!
//! Times passed in are CLOCK_MONOTONIC nanoseconds of the receipt of the
//! message's last byte; the merger never reads a clock.

use super::FixQuality;
use super::nmea::Sentence;
use super::stream::{Message, UbxMessage};
use super::unicore::Log;

const DAY_MS: i64 = 86_400_000;
/// Consecutive NAV-PVTs that must agree before their GPS-UTC offset is taken.
pub const LEAP_CONFIRM: u8 = 3;
/// Two keys within this many ms are the same epoch (GGA carries 10 ms steps).
const SAME_EPOCH_MS: i64 = 5;

/// Message kinds as bits, for the expected set of an epoch.
pub mod kinds {
    pub const GGA: u16 = 1 << 0;
    pub const RMC: u16 = 1 << 1;
    pub const VTG: u16 = 1 << 2;
    pub const HDT: u16 = 1 << 3;
    pub const GST: u16 = 1 << 4;
    pub const HPR: u16 = 1 << 5;
    /// `#HEADINGA`, `#DUALANTENNAHEADINGA` or `#UNIHEADINGA`.
    pub const HEADING_LOG: u16 = 1 << 6;
    pub const NAV_PVT: u16 = 1 << 7;
    pub const RELPOSNED: u16 = 1 << 8;
}

/// Merger parameters (validated by the bridge config).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MergeConfig {
    /// Bit set of [`kinds`] the receiver is configured to send every epoch.
    pub expected: u16,
    /// Emit an incomplete epoch this long after its first message.
    pub max_wait_ns: u64,
    /// How long a time-less message waits for its epoch to open.
    pub keyless_window_ns: u64,
    /// GPS - UTC leap seconds until a message tells us (18 since 2017).
    pub default_leap_seconds: u8,
}

impl Default for MergeConfig {
    fn default() -> Self {
        Self {
            expected: kinds::GGA | kinds::HDT,
            max_wait_ns: 60_000_000,
            keyless_window_ns: 60_000_000,
            default_leap_seconds: 18,
        }
    }
}

/// Position part of an epoch.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PositionFix {
    pub lat_deg: f64,
    pub lon_deg: f64,
    /// Height above the ellipsoid, m, when known.
    pub height_m: Option<f64>,
    pub quality: FixQuality,
    pub num_sats: Option<u8>,
    pub hdop: Option<f64>,
    /// Horizontal 1-sigma, m (GST lat/lon sigmas or UBX hAcc).
    pub sigma_h_m: Option<f64>,
    pub diff_age_s: Option<f64>,
    /// Receipt of the last byte of the position message.
    pub rx_ns: u64,
}

/// Heading part of an epoch.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeadingFix {
    /// Degrees clockwise from true north, primary to secondary antenna.
    pub heading_deg: f64,
    pub pitch_deg: Option<f64>,
    /// `None` when the message carries no quality (HDT).
    pub quality: Option<FixQuality>,
    pub sd_deg: Option<f64>,
    pub baseline_m: Option<f64>,
    pub rx_ns: u64,
}

/// Velocity part of an epoch.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VelocityFix {
    pub speed_mps: f64,
    /// Course over ground, degrees true (meaningless at standstill).
    pub course_deg: Option<f64>,
    pub rx_ns: u64,
}

/// One merged receiver epoch.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Epoch {
    /// UTC milliseconds of the day, or `None` if only time-less messages came.
    pub utc_ms_of_day: Option<u32>,
    pub position: Option<PositionFix>,
    pub heading: Option<HeadingFix>,
    pub velocity: Option<VelocityFix>,
    /// Bit set of [`kinds`] that arrived.
    pub seen: u16,
    pub first_rx_ns: u64,
    pub last_rx_ns: u64,
    /// True if emitted because every expected kind arrived.
    pub complete: bool,
}

/// Counters of the merger.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct MergeStats {
    pub epochs: u64,
    pub incomplete: u64,
    pub late_messages: u64,
    pub orphan_keyless: u64,
    /// NAV-PVTs whose UTC fields disagree with iTOW − leap seconds by more than
    /// whole seconds, or by an implausible offset (their UTC is ignored).
    pub utc_mismatch: u64,
}

#[derive(Debug, Clone, Copy)]
struct Part {
    key: Option<i64>,
    kind: u16,
    position: Option<PositionFix>,
    heading: Option<HeadingFix>,
    velocity: Option<VelocityFix>,
    sigma_h_m: Option<f64>,
}

/// The merger. Feed decoded messages with [`EpochMerger::push`]; call
/// [`EpochMerger::poll`] regularly to flush epochs that timed out.
pub struct EpochMerger {
    cfg: MergeConfig,
    open: Option<Epoch>,
    open_key: Option<i64>,
    last_emitted_key: Option<i64>,
    /// The newest emitted key the bridge did not refuse: where a refusal sends
    /// `last_emitted_key` back to.
    accepted_key: Option<i64>,
    pending_keyless: Option<(Part, u64)>,
    leap_ms: i64,
    /// A GPS-UTC offset seen in NAV-PVT and how many epochs in a row agreed, ms.
    leap_candidate: Option<(i64, u8)>,
    stats: MergeStats,
}

fn key_diff(a: i64, b: i64) -> i64 {
    // Signed difference modulo one day, in -DAY/2..DAY/2.
    let d = (a - b).rem_euclid(DAY_MS);
    if d > DAY_MS / 2 { d - DAY_MS } else { d }
}

impl EpochMerger {
    pub fn new(cfg: MergeConfig) -> Self {
        Self {
            cfg,
            open: None,
            open_key: None,
            last_emitted_key: None,
            accepted_key: None,
            pending_keyless: None,
            leap_ms: i64::from(cfg.default_leap_seconds) * 1000,
            leap_candidate: None,
            stats: MergeStats::default(),
        }
    }

    pub fn stats(&self) -> MergeStats {
        self.stats
    }

    /// GPS - UTC offset in use, s.
    pub fn leap_seconds(&self) -> i64 {
        self.leap_ms / 1000
    }

    fn gps_to_key(&self, tow_ms: u32) -> i64 {
        (i64::from(tow_ms) - self.leap_ms).rem_euclid(DAY_MS)
    }

    /// The GPS-UTC offset from a NAV-PVT with valid time: taken when whole, near the
    /// configured value and stable over [`LEAP_CONFIRM`] epochs; else counted.
    fn learn_leap(&mut self, v: &super::ubx::NavPvt) {
        let utc = i64::from(v.hour) * 3_600_000
            + i64::from(v.min) * 60_000
            + i64::from(v.sec) * 1000
            + (f64::from(v.nano_ns) / 1e6).round() as i64;
        let diff = key_diff(i64::from(v.itow_ms) % DAY_MS, utc.rem_euclid(DAY_MS));
        let whole = (diff as f64 / 1000.0).round() as i64 * 1000;
        let near = (whole - i64::from(self.cfg.default_leap_seconds) * 1000).abs() <= 2000;
        if (diff - whole).abs() > 20 || !near {
            self.stats.utc_mismatch += 1;
            self.leap_candidate = None;
            return;
        }
        let n = match self.leap_candidate {
            Some((c, n)) if c == whole => n.saturating_add(1),
            _ => 1,
        };
        self.leap_candidate = Some((whole, n));
        if n >= LEAP_CONFIRM {
            self.leap_ms = whole;
        }
    }

    /// Turns a message into an epoch part, or `None` if it carries nothing we merge.
    fn part(&mut self, msg: &Message, rx_ns: u64) -> Option<Part> {
        let mut p = Part {
            key: None,
            kind: 0,
            position: None,
            heading: None,
            velocity: None,
            sigma_h_m: None,
        };
        match msg {
            Message::Nmea(Sentence::Gga(g)) => {
                p.kind = kinds::GGA;
                p.key = g.time.map(|t| i64::from(t.millis_of_day()));
                if let (Some(lat), Some(lon), Some(q)) = (g.lat_deg, g.lon_deg, g.quality) {
                    p.position = Some(PositionFix {
                        lat_deg: lat,
                        lon_deg: lon,
                        height_m: g.alt_msl_m.map(|a| a + g.geoid_sep_m.unwrap_or(0.0)),
                        quality: q,
                        num_sats: g.num_sats,
                        hdop: g.hdop,
                        sigma_h_m: None,
                        diff_age_s: g.diff_age_s,
                        rx_ns,
                    });
                }
            }
            Message::Nmea(Sentence::Rmc(r)) => {
                p.kind = kinds::RMC;
                p.key = r.time.map(|t| i64::from(t.millis_of_day()));
                if r.valid == Some(true) {
                    p.velocity = r.speed_mps().map(|s| VelocityFix {
                        speed_mps: s,
                        course_deg: r.course_deg,
                        rx_ns,
                    });
                }
            }
            Message::Nmea(Sentence::Vtg(v)) => {
                p.kind = kinds::VTG;
                p.velocity = v.speed_mps().map(|s| VelocityFix {
                    speed_mps: s,
                    course_deg: v.course_true_deg,
                    rx_ns,
                });
            }
            Message::Nmea(Sentence::Hdt(h)) => {
                p.kind = kinds::HDT;
                p.heading = h.heading_deg.map(|hd| HeadingFix {
                    heading_deg: hd,
                    pitch_deg: None,
                    quality: None,
                    sd_deg: None,
                    baseline_m: None,
                    rx_ns,
                });
            }
            Message::Nmea(Sentence::Gst(g)) => {
                p.kind = kinds::GST;
                p.key = g.time.map(|t| i64::from(t.millis_of_day()));
                p.sigma_h_m = match (g.sigma_lat_m, g.sigma_lon_m) {
                    (Some(a), Some(b)) => Some((a * a + b * b).sqrt()),
                    _ => None,
                };
            }
            Message::Nmea(Sentence::Hpr(h)) => {
                p.kind = kinds::HPR;
                p.key = h.time.map(|t| i64::from(t.millis_of_day()));
                let q = h.quality.unwrap_or(FixQuality::NoFix);
                if q != FixQuality::NoFix {
                    p.heading = h.heading_deg.map(|hd| HeadingFix {
                        heading_deg: hd,
                        pitch_deg: h.pitch_deg,
                        quality: Some(q),
                        sd_deg: None,
                        baseline_m: None,
                        rx_ns,
                    });
                }
            }
            Message::Unicore(Log::Attitude(a)) => {
                p.kind = kinds::HEADING_LOG;
                if let Some(l) = a.leap_seconds {
                    self.leap_ms = i64::from(l) * 1000;
                }
                p.key = a.gps_tow_ms.map(|t| self.gps_to_key(t));
                let q = a.fix_quality();
                if q != FixQuality::NoFix {
                    p.heading = Some(HeadingFix {
                        heading_deg: a.heading_deg,
                        pitch_deg: Some(a.pitch_deg),
                        quality: Some(q),
                        sd_deg: Some(a.heading_sd_deg),
                        baseline_m: (a.baseline_m > 0.0).then_some(a.baseline_m),
                        rx_ns,
                    });
                }
            }
            Message::Ubx(UbxMessage::NavPvt(v)) => {
                p.kind = kinds::NAV_PVT;
                if v.valid & 0b10 != 0 {
                    self.learn_leap(v);
                }
                p.key = Some(self.gps_to_key(v.itow_ms));
                let q = v.fix_quality();
                if q != FixQuality::NoFix {
                    p.position = Some(PositionFix {
                        lat_deg: v.lat_deg(),
                        lon_deg: v.lon_deg(),
                        height_m: Some(v.height_m()),
                        quality: q,
                        num_sats: Some(v.num_sv),
                        hdop: None,
                        sigma_h_m: Some(v.h_acc_m()),
                        diff_age_s: None,
                        rx_ns,
                    });
                    p.velocity = Some(VelocityFix {
                        speed_mps: v.ground_speed_mps(),
                        course_deg: Some(v.head_mot_deg()),
                        rx_ns,
                    });
                }
            }
            Message::Ubx(UbxMessage::RelPosNed(r)) => {
                p.kind = kinds::RELPOSNED;
                p.key = Some(self.gps_to_key(r.itow_ms));
                let q = r.fix_quality();
                if r.rel_pos_heading_valid() && q != FixQuality::NoFix {
                    p.heading = Some(HeadingFix {
                        heading_deg: r.heading_deg(),
                        pitch_deg: None,
                        quality: Some(q),
                        sd_deg: Some(r.heading_acc_deg()),
                        baseline_m: Some(r.length_m()),
                        rx_ns,
                    });
                }
            }
            _ => return None,
        }
        Some(p)
    }

    fn open_epoch(&mut self, key: Option<i64>, rx_ns: u64) {
        self.open_key = key;
        self.open = Some(Epoch {
            utc_ms_of_day: key.map(|k| k as u32),
            position: None,
            heading: None,
            velocity: None,
            seen: 0,
            first_rx_ns: rx_ns,
            last_rx_ns: rx_ns,
            complete: false,
        });
        // A time-less message that arrived just before belongs here.
        if let Some((part, at)) = self.pending_keyless.take() {
            if rx_ns.saturating_sub(at) <= self.cfg.keyless_window_ns {
                self.merge(part, at);
                if let Some(e) = self.open.as_mut() {
                    e.first_rx_ns = e.first_rx_ns.min(at);
                }
            } else {
                self.stats.orphan_keyless += 1;
            }
        }
    }

    fn merge(&mut self, p: Part, rx_ns: u64) {
        let Some(e) = self.open.as_mut() else { return };
        e.seen |= p.kind;
        e.last_rx_ns = e.last_rx_ns.max(rx_ns);
        if e.position.is_none() {
            e.position = p.position;
        }
        if e.heading.is_none() {
            e.heading = p.heading;
        }
        if e.velocity.is_none() {
            e.velocity = p.velocity;
        }
        if let (Some(s), Some(pos)) = (p.sigma_h_m, e.position.as_mut()) {
            pos.sigma_h_m = pos.sigma_h_m.or(Some(s));
        }
    }

    fn close(&mut self, complete: bool) -> Option<Epoch> {
        let mut e = self.open.take()?;
        e.complete = complete;
        if self.open_key.is_some() {
            self.last_emitted_key = self.open_key;
        }
        self.open_key = None;
        self.stats.epochs += 1;
        if !complete {
            self.stats.incomplete += 1;
        }
        Some(e)
    }

    fn is_complete(&self) -> bool {
        self.open
            .as_ref()
            .is_some_and(|e| e.seen & self.cfg.expected == self.cfg.expected)
    }

    /// Adds a decoded message received (last byte) at `rx_ns`. Returns up to two
    /// epochs: one superseded by this message, and the one it completed.
    pub fn push(&mut self, msg: &Message, rx_ns: u64) -> [Option<Epoch>; 2] {
        let mut out = [None, None];
        let Some(part) = self.part(msg, rx_ns) else {
            return out;
        };
        match part.key {
            None => {
                if self.open.is_some() {
                    self.merge(part, rx_ns);
                } else {
                    if self.pending_keyless.is_some() {
                        self.stats.orphan_keyless += 1;
                    }
                    self.pending_keyless = Some((part, rx_ns));
                }
            }
            Some(k) => {
                if let Some(last) = self.last_emitted_key {
                    let same_open = self
                        .open_key
                        .is_some_and(|ok| key_diff(k, ok).abs() <= SAME_EPOCH_MS);
                    if !same_open && key_diff(k, last) <= SAME_EPOCH_MS {
                        self.stats.late_messages += 1;
                        return out;
                    }
                }
                match self.open_key {
                    Some(ok) if key_diff(k, ok).abs() <= SAME_EPOCH_MS => self.merge(part, rx_ns),
                    Some(ok) if key_diff(k, ok) < 0 => {
                        self.stats.late_messages += 1;
                        return out;
                    }
                    _ => {
                        // A newer epoch (or the open one had no time yet).
                        if self.open.is_some() {
                            if self.open_key.is_none() {
                                // Time-less parts so far: adopt this key.
                                self.open_key = Some(k);
                                if let Some(e) = self.open.as_mut() {
                                    e.utc_ms_of_day = Some(k as u32);
                                }
                                self.merge(part, rx_ns);
                                if self.is_complete() {
                                    out[1] = self.close(true);
                                }
                                return out;
                            }
                            out[0] = self.close(false);
                        }
                        self.open_epoch(Some(k), rx_ns);
                        self.merge(part, rx_ns);
                    }
                }
            }
        }
        if self.is_complete() {
            out[1] = self.close(true);
        }
        out
    }

    /// Emits the open epoch if it has waited longer than `max_wait_ns`, and
    /// drops a time-less message whose window has passed.
    pub fn poll(&mut self, now_ns: u64) -> Option<Epoch> {
        if let Some((_, at)) = self.pending_keyless
            && now_ns.saturating_sub(at) > self.cfg.keyless_window_ns
        {
            self.pending_keyless = None;
            self.stats.orphan_keyless += 1;
        }
        let first = self.open.as_ref()?.first_rx_ns;
        if now_ns.saturating_sub(first) > self.cfg.max_wait_ns {
            return self.close(false);
        }
        None
    }

    /// The bridge took the emitted epoch `e` (published it): its key is the newest
    /// accepted one.
    pub fn accepted(&mut self, e: &Epoch) {
        if let Some(k) = e.utc_ms_of_day.map(i64::from)
            && self.accepted_key.is_none_or(|a| key_diff(k, a) > 0)
        {
            self.accepted_key = Some(k);
        }
    }

    /// The bridge refused the emitted epoch `e`: if it is the newest emitted one, the
    /// newest accepted epoch becomes "latest" again, so the correct epochs after a
    /// glitched time are not dropped as late. An epoch superseded since (a newer one
    /// already emitted) changes nothing.
    pub fn refused(&mut self, e: &Epoch) {
        let Some(k) = e.utc_ms_of_day.map(i64::from) else {
            return;
        };
        if self
            .last_emitted_key
            .is_some_and(|l| key_diff(l, k).abs() <= SAME_EPOCH_MS)
        {
            self.last_emitted_key = self.accepted_key;
        }
    }

    /// Forgets all state (after a link loss: the next bytes start a new stream).
    pub fn reset(&mut self) {
        self.open = None;
        self.open_key = None;
        self.pending_keyless = None;
        self.last_emitted_key = None;
        self.accepted_key = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gnss::nmea::parse_sentence;
    use crate::gnss::unicore::parse_log;

    fn nmea(s: &str) -> Message {
        Message::Nmea(parse_sentence(s.as_bytes()).unwrap())
    }

    const MS: u64 = 1_000_000;

    #[test]
    fn gga_then_hdt_completes_one_epoch() {
        let mut m = EpochMerger::new(MergeConfig::default());
        let gga = nmea("$GPGGA,092725.00,4717.11399,N,00833.91590,E,4,08,1.01,499.6,M,48.0,M,,*5E");
        let hdt = nmea("$GPHDT,75.5664,T*36");
        assert_eq!(m.push(&gga, 10 * MS), [None, None]);
        let [a, b] = m.push(&hdt, 12 * MS);
        assert!(a.is_none());
        let e = b.unwrap();
        assert!(e.complete);
        assert_eq!(e.utc_ms_of_day, Some((9 * 3600 + 27 * 60 + 25) * 1000));
        let p = e.position.unwrap();
        assert_eq!(p.quality, FixQuality::RtkFixed);
        assert_eq!(p.rx_ns, 10 * MS);
        assert!((p.height_m.unwrap() - 547.6).abs() < 1e-9);
        let h = e.heading.unwrap();
        assert_eq!(h.heading_deg, 75.5664);
        assert_eq!(h.rx_ns, 12 * MS);
    }

    #[test]
    fn hdt_before_gga_joins_the_next_epoch() {
        let mut m = EpochMerger::new(MergeConfig::default());
        let hdt = nmea("$GPHDT,75.5664,T*36");
        let gga = nmea("$GPGGA,092725.00,4717.11399,N,00833.91590,E,4,08,1.01,499.6,M,48.0,M,,*5E");
        assert_eq!(m.push(&hdt, 5 * MS), [None, None]);
        let [_, b] = m.push(&gga, 8 * MS);
        let e = b.unwrap();
        assert_eq!(e.heading.unwrap().heading_deg, 75.5664);
        assert_eq!(e.first_rx_ns, 5 * MS);
    }

    #[test]
    fn unicore_heading_matched_by_gps_time_with_leap_seconds() {
        let mut m = EpochMerger::new(MergeConfig {
            expected: kinds::GGA | kinds::HEADING_LOG,
            ..MergeConfig::default()
        });
        // UNIHEADINGA at GPS tow 116060.000 s, leap 18 -> UTC 116042 s of week
        // = day 1, 29:... -> 116042 - 86400 = 29642 s = 08:14:02.
        let uni = Message::Unicore(parse_log(b"#UNIHEADINGA,78,GPS,FINE,2428,116060000,0,0,18,11;SOL_COMPUTED,NARROW_INT,1.4773,179.0284,-2.4202,0.0000,0.8259,1.0921,\"999\",27,21,21,15,3,01,3,f3*5d424350").unwrap());
        let mut buf = [0u8; 128];
        let g = crate::gnss::nmea::Gga {
            talker: crate::gnss::Talker::Gn,
            time: crate::gnss::UtcTime::from_seconds_of_day(29_642.0),
            lat_deg: Some(30.0),
            lon_deg: Some(120.0),
            quality: Some(FixQuality::RtkFixed),
            num_sats: Some(20),
            hdop: Some(0.6),
            alt_msl_m: Some(10.0),
            geoid_sep_m: Some(5.0),
            diff_age_s: Some(1.0),
            diff_station: Some(1),
        };
        let n = crate::gnss::nmea::encode_gga(&g, Default::default(), &mut buf).unwrap();
        let gga = nmea(core::str::from_utf8(&buf[..n - 2]).unwrap());
        assert_eq!(m.push(&uni, MS), [None, None]);
        let [_, b] = m.push(&gga, 2 * MS);
        let e = b.expect("same epoch");
        assert_eq!(e.heading.unwrap().heading_deg, 179.0284);
        assert_eq!(e.heading.unwrap().quality, Some(FixQuality::RtkFixed));
        // One second later the same heading would be a different epoch.
        assert_eq!(m.leap_seconds(), 18);
    }

    fn pvt(itow_ms: u32, utc_s: u32) -> Message {
        let mut p = crate::gnss::ubx::NavPvt {
            itow_ms,
            hour: (utc_s / 3600) as u8,
            min: (utc_s / 60 % 60) as u8,
            sec: (utc_s % 60) as u8,
            valid: 0x07,
            fix_type: 3,
            num_sv: 20,
            lat_1e7_deg: 340_000_000,
            lon_1e7_deg: 1_080_000_000,
            ..Default::default()
        };
        p.set_solution(true, true, crate::gnss::ubx::CarrSoln::Fixed);
        Message::Ubx(UbxMessage::NavPvt(p))
    }

    #[test]
    fn ubx_epochs_are_matched_by_itow_even_when_utc_stands_still() {
        // The pyubx2 stream: validTime set, UTC fields constant, iTOW +100 ms.
        let mut m = EpochMerger::new(MergeConfig {
            expected: kinds::NAV_PVT,
            ..MergeConfig::default()
        });
        let mut emitted = Vec::new();
        for k in 0..50u32 {
            let msg = pvt(100_000_000 + 100 * k, 36_000);
            for e in m.push(&msg, u64::from(k) * 100 * MS).into_iter().flatten() {
                emitted.push(e.utc_ms_of_day.unwrap());
            }
        }
        assert_eq!(emitted.len(), 50, "one epoch per iTOW");
        assert_eq!(m.stats().late_messages, 0);
        // keys follow iTOW - 18 s, 100 ms apart
        assert_eq!(emitted[0], ((100_000_000 - 18_000) % DAY_MS) as u32);
        assert!(emitted.windows(2).all(|w| w[1] - w[0] == 100));
        assert!(m.stats().utc_mismatch > 0, "the standing UTC is counted");
        assert_eq!(m.leap_seconds(), 18);
    }

    #[test]
    fn a_stable_whole_leap_second_from_nav_pvt_is_learned() {
        let mut m = EpochMerger::new(MergeConfig {
            expected: kinds::NAV_PVT,
            default_leap_seconds: 17,
            ..MergeConfig::default()
        });
        // GPS tow 100 018 s with UTC 100 000 s of the week: 18 s, three times in a row
        for k in 0..3u32 {
            m.push(
                &pvt(100_018_000 + 1000 * k, (100_000 + k) % 86_400),
                u64::from(k) * MS,
            );
            if k < 2 {
                assert_eq!(m.leap_seconds(), 17, "not yet confirmed");
            }
        }
        assert_eq!(m.leap_seconds(), 18);
        // a NAV-PVT 7 s off is not a leap second: counted and ignored
        m.push(&pvt(100_030_000, (100_000 + 5) % 86_400), 5 * MS);
        assert_eq!(m.leap_seconds(), 18);
        assert_eq!(m.stats().utc_mismatch, 1);
    }

    #[test]
    fn newer_epoch_flushes_incomplete_and_late_is_dropped() {
        let mut m = EpochMerger::new(MergeConfig::default());
        let g1 = nmea("$GPGGA,092725.00,4717.11399,N,00833.91590,E,4,08,1.01,499.6,M,48.0,M,,*5E");
        let mut buf = [0u8; 128];
        let Message::Nmea(Sentence::Gga(mut g)) = g1 else {
            panic!()
        };
        g.time = crate::gnss::UtcTime::from_seconds_of_day(g.time.unwrap().seconds_of_day() + 0.1);
        let n = crate::gnss::nmea::encode_gga(&g, Default::default(), &mut buf).unwrap();
        let g2 = nmea(core::str::from_utf8(&buf[..n - 2]).unwrap());
        m.push(&g1, MS);
        let [a, b] = m.push(&g2, 101 * MS);
        let old = a.expect("flushed");
        assert!(!old.complete);
        assert!(old.heading.is_none());
        assert!(b.is_none());
        // GGA of the first epoch again: late.
        assert_eq!(m.push(&g1, 102 * MS), [None, None]);
        assert_eq!(m.stats().late_messages, 1);
        // Timeout flush.
        assert!(m.poll(150 * MS).is_none());
        let e = m.poll(200 * MS).expect("timed out");
        assert!(!e.complete);
        assert_eq!(m.stats().incomplete, 2);
    }
}
