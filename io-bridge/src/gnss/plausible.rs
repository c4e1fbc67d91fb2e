//! Plausibility of a receiver solution for the configured machine, checked before a
//! sample is published.
//!
//! A checksum says the bytes arrived as the receiver (or whoever wrote them) sent
//! them; it says nothing about whether the solution can be true. A GGA with fix 4
//! and an altitude of 1e20 m, or a fix 100 km from the last one a tenth of a second
//! later, is well formed and would reach the kernel as "RTK fixed". This filter
//! refuses, before publication, what cannot be true for a field machine:
//!
//! - per sample: non-finite or out-of-range coordinates, a height outside
//!   `[height_min_m, height_max_m]`, HDOP above `max_hdop`, horizontal sigma above
//!   `max_sigma_m` (when the messages carry them);
//! - against the last *accepted* epoch: receiver time not later than it, and a
//!   horizontal jump larger than `max_speed_mps * dt + jump_margin_m`;
//! - against the *fastest delivery* accepted on this link: receiver time ahead of the
//!   host's elapsed time by more than `max_time_lead_ms` (the 440 ms budget; a lead
//!   over the host clock itself is the epoch clock's, at the clock-discipline
//!   tolerance). Against the last epoch instead, a link catching up after a delay
//!   would read as the receiver's clock stepping ahead.
//!
//! **Jumps and re-anchoring.** After a refusal the next fix is still measured against
//! the last accepted one, with `dt` growing, so a single outlier never moves the
//! anchor and the stream after it is accepted again as soon as it is back near the
//! track. A receiver that really is somewhere else (or an anchor that was itself
//! wrong, e.g. the very first fix) would be refused forever; instead, when the
//! refused fixes agree with each other (each one passes the jump and time checks
//! against the previous refused one) for `reanchor_after_ms` of host time, the
//! filter re-anchors on the newest one, publishes it, logs it and counts it. By then
//! the input has been silent for `reanchor_after_ms` (default 10 s), far beyond the
//! kernel's and the supervisor's staleness limits (440 ms): the machine has already
//! been stopped on a stale input, and the supervisor's stop is latched, so the
//! re-anchored position can only be driven on after an operator re-arms. A stream
//! that keeps jumping is never re-anchored on and simply stays unpublished.
//!
//! Sans-IO and allocation-free: times are passed in (the placed UTC of the solution,
//! and the CLOCK_MONOTONIC receive time).

use serde::Deserialize;

use super::FixQuality;
use super::epoch::Epoch;

/// `[plausibility]` as written (TOML); every key optional.
#[derive(Debug, Clone, Default, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RawPlausibility {
    /// Lowest plausible ellipsoidal height, m.
    pub height_min_m: Option<f64>,
    /// Highest plausible ellipsoidal height, m.
    pub height_max_m: Option<f64>,
    /// Fastest the antenna can move, m/s (machine time).
    pub max_speed_mps: Option<f64>,
    /// Noise allowance added to every jump bound, m.
    pub jump_margin_m: Option<f64>,
    /// Largest HDOP accepted.
    pub max_hdop: Option<f64>,
    /// Largest horizontal 1-sigma accepted, m.
    pub max_sigma_m: Option<f64>,
    /// Removed: the time-lead check uses the clock-discipline tolerance
    /// `clock.max_lead_ms`. Set, it is refused with an error saying so.
    pub max_time_lead_ms: Option<u64>,
    /// Self-consistent refusals for this long (machine ms of host time) re-anchor.
    pub reanchor_after_ms: Option<u64>,
}

/// A `[plausibility]` value out of range; names the key and what is allowed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {message}")]
pub struct PlausibilityConfigError {
    pub field: &'static str,
    pub message: String,
}

/// Defaults, chosen for an irrigator or sprayer (both move below 1 m/s; the sprayer's
/// rows at 0.7 m/s) but generous, so a real field never trips them:
pub mod defaults {
    /// Below the Dead Sea shore (about -430 m MSL, ellipsoidal height similar).
    pub const HEIGHT_MIN_M: f64 = -500.0;
    /// Above any farmed land (the Altiplano is about 4000 m).
    pub const HEIGHT_MAX_M: f64 = 6000.0;
    /// Five times the fastest field speed; road transport is not a field job.
    pub const MAX_SPEED_MPS: f64 = 5.0;
    /// A fall-back from RTK fixed to an autonomous fix moves the solution by metres;
    /// 20 m covers that and multipath without letting a jump of 100 m through.
    pub const JUMP_MARGIN_M: f64 = 20.0;
    /// NMEA allows 99.99; nothing above 50 is a position anyone steers on.
    pub const MAX_HDOP: f64 = 50.0;
    /// A receiver still acquiring reports tens of metres; 100 m is not a position.
    pub const MAX_SIGMA_M: f64 = 100.0;
    /// A step of the receiver's time ahead of the host's, measured from the fastest
    /// delivery seen, larger than the whole budget is a clock fault, never link
    /// jitter. (A lead over the host clock itself is refused by the epoch clock at the
    /// clock-discipline tolerance, `clock.max_lead_ms`.)
    pub const MAX_TIME_LEAD_MS: u64 = fieldctl_app::clock_discipline::BUDGET_MS;
    /// Far beyond every staleness limit, so the machine has stopped before it.
    pub const REANCHOR_AFTER_MS: u64 = 10_000;
}

/// Validated [`RawPlausibility`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlausibilityConfig {
    pub height_min_m: f64,
    pub height_max_m: f64,
    pub max_speed_mps: f64,
    pub jump_margin_m: f64,
    pub max_hdop: f64,
    pub max_sigma_m: f64,
    pub max_time_lead_ms: u64,
    pub reanchor_after_ms: u64,
    /// K: host (CLOCK_MONOTONIC) durations times K are machine time.
    pub time_scale: f64,
}

impl Default for PlausibilityConfig {
    fn default() -> Self {
        Self {
            height_min_m: defaults::HEIGHT_MIN_M,
            height_max_m: defaults::HEIGHT_MAX_M,
            max_speed_mps: defaults::MAX_SPEED_MPS,
            jump_margin_m: defaults::JUMP_MARGIN_M,
            max_hdop: defaults::MAX_HDOP,
            max_sigma_m: defaults::MAX_SIGMA_M,
            max_time_lead_ms: defaults::MAX_TIME_LEAD_MS,
            reanchor_after_ms: defaults::REANCHOR_AFTER_MS,
            time_scale: 1.0,
        }
    }
}

fn float_in(
    field: &'static str,
    v: Option<f64>,
    default: f64,
    lo: f64,
    hi: f64,
    unit: &str,
) -> Result<f64, PlausibilityConfigError> {
    let v = v.unwrap_or(default);
    if !(v.is_finite() && (lo..=hi).contains(&v)) {
        return Err(PlausibilityConfigError {
            field,
            message: format!("{v} {unit} is out of range, allowed {lo} ..= {hi} {unit}"),
        });
    }
    Ok(v)
}

fn int_in(
    field: &'static str,
    v: Option<u64>,
    default: u64,
    lo: u64,
    hi: u64,
) -> Result<u64, PlausibilityConfigError> {
    let v = v.unwrap_or(default);
    if !(lo..=hi).contains(&v) {
        return Err(PlausibilityConfigError {
            field,
            message: format!("{v} ms is out of range, allowed {lo} ..= {hi} ms"),
        });
    }
    Ok(v)
}

impl RawPlausibility {
    /// `time_scale` is the bridge's K (already validated).
    pub fn validate(&self, time_scale: f64) -> Result<PlausibilityConfig, PlausibilityConfigError> {
        use defaults as d;
        let height_min_m = float_in(
            "plausibility.height_min_m",
            self.height_min_m,
            d::HEIGHT_MIN_M,
            -11_000.0,
            100_000.0,
            "m",
        )?;
        let height_max_m = float_in(
            "plausibility.height_max_m",
            self.height_max_m,
            d::HEIGHT_MAX_M,
            -11_000.0,
            100_000.0,
            "m",
        )?;
        if height_max_m <= height_min_m {
            return Err(PlausibilityConfigError {
                field: "plausibility.height_max_m",
                message: format!(
                    "{height_max_m} m must be above plausibility.height_min_m ({height_min_m} m)"
                ),
            });
        }
        Ok(PlausibilityConfig {
            height_min_m,
            height_max_m,
            max_speed_mps: float_in(
                "plausibility.max_speed_mps",
                self.max_speed_mps,
                d::MAX_SPEED_MPS,
                0.01,
                100.0,
                "m/s",
            )?,
            jump_margin_m: float_in(
                "plausibility.jump_margin_m",
                self.jump_margin_m,
                d::JUMP_MARGIN_M,
                0.1,
                10_000.0,
                "m",
            )?,
            max_hdop: float_in(
                "plausibility.max_hdop",
                self.max_hdop,
                d::MAX_HDOP,
                0.5,
                100.0,
                "",
            )?,
            max_sigma_m: float_in(
                "plausibility.max_sigma_m",
                self.max_sigma_m,
                d::MAX_SIGMA_M,
                0.01,
                100_000.0,
                "m",
            )?,
            max_time_lead_ms: match self.max_time_lead_ms {
                None => d::MAX_TIME_LEAD_MS,
                Some(v) => {
                    return Err(PlausibilityConfigError {
                        field: "plausibility.max_time_lead_ms",
                        message: format!(
                            "{v} ms: removed, a seconds-scale lead hides link delay; set \
                             the clock-discipline tolerance clock.max_lead_ms instead \
                             (default {} ms, allowed {} ..= {} ms)",
                            fieldctl_app::clock_discipline::DEFAULT_MAX_LEAD_MS,
                            fieldctl_app::clock_discipline::MIN_LEAD_MS,
                            fieldctl_app::clock_discipline::MAX_LEAD_LIMIT_MS
                        ),
                    });
                }
            },
            // At least 1 s: the re-anchor must come long after the staleness stop.
            reanchor_after_ms: int_in(
                "plausibility.reanchor_after_ms",
                self.reanchor_after_ms,
                d::REANCHOR_AFTER_MS,
                1000,
                3_600_000,
            )?,
            time_scale,
        })
    }
}

/// Why a solution was refused. Values are what the sample carried.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum Implausible {
    #[error("{what} is not a finite number")]
    NonFinite { what: &'static str },
    #[error("{what} {value} deg is outside the globe")]
    Coordinate { what: &'static str, value: f64 },
    #[error("height {height_m} m outside the band {min_m} ..= {max_m} m")]
    Height {
        height_m: f64,
        min_m: f64,
        max_m: f64,
    },
    #[error("HDOP {hdop} above the limit {max}")]
    Hdop { hdop: f64, max: f64 },
    #[error("horizontal sigma {sigma_m} m above the limit {max_m} m")]
    Sigma { sigma_m: f64, max_m: f64 },
    #[error("receiver time {back_ms} ms behind the last accepted epoch")]
    TimeBackwards { back_ms: i64 },
    #[error(
        "receiver time advanced {lead_ms} ms more than the host clock since the last \
         accepted epoch (limit {limit_ms} ms)"
    )]
    TimeLead { lead_ms: i64, limit_ms: u64 },
    #[error(
        "position jumped {distance_m:.1} m in {dt_s:.2} s from the last accepted fix \
         (allowed {allowed_m:.1} m)"
    )]
    Jump {
        distance_m: f64,
        allowed_m: f64,
        dt_s: f64,
    },
}

/// Coarse class of a refusal: counters and "change of verdict" logging.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ImplausibleKind {
    NonFinite,
    Height,
    Hdop,
    Sigma,
    Time,
    Jump,
}

impl Implausible {
    pub fn kind(&self) -> ImplausibleKind {
        match self {
            Implausible::NonFinite { .. } | Implausible::Coordinate { .. } => {
                ImplausibleKind::NonFinite
            }
            Implausible::Height { .. } => ImplausibleKind::Height,
            Implausible::Hdop { .. } => ImplausibleKind::Hdop,
            Implausible::Sigma { .. } => ImplausibleKind::Sigma,
            Implausible::TimeBackwards { .. } | Implausible::TimeLead { .. } => {
                ImplausibleKind::Time
            }
            Implausible::Jump { .. } => ImplausibleKind::Jump,
        }
    }

    /// Refusals measured against the anchor (the last accepted epoch): only these
    /// can be ended by a re-anchor. Time going backwards never is (the epoch clock
    /// refuses it as well).
    fn relative(&self) -> bool {
        matches!(
            self,
            Implausible::Jump { .. } | Implausible::TimeLead { .. }
        )
    }
}

/// Refusal counters (status line, exit line).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PlausibilityCounters {
    pub accepted: u64,
    pub non_finite: u64,
    pub height: u64,
    pub hdop: u64,
    pub sigma: u64,
    pub time: u64,
    pub jump: u64,
    /// Re-anchors after `reanchor_after_ms` of self-consistent refusals.
    pub reanchors: u64,
}

impl PlausibilityCounters {
    pub fn refused(&self) -> u64 {
        self.non_finite + self.height + self.hdop + self.sigma + self.time + self.jump
    }
}

/// A solution that passed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Accepted {
    /// Plausible against the last accepted epoch.
    Plausible,
    /// Re-anchored after `reanchor_after_ms` of self-consistent refusals; `jump_m` is
    /// its distance from the previous anchor (NaN without a position).
    Reanchored { jump_m: f64, refused_for_ms: u64 },
}

/// The time and place of an epoch, as the checks need it.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Mark {
    /// Full UTC of the solution, ms (day resolved), when the receiver gave one.
    utc_ms: Option<i64>,
    rx_mono_ns: u64,
    /// Latitude, longitude (deg) of a position fix.
    pos: Option<(f64, f64)>,
}

/// A run of refusals that agree with each other: the re-anchor candidate.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Candidate {
    first_rx_mono_ns: u64,
    last: Mark,
}

const EARTH_RADIUS_M: f64 = 6_371_008.8;

/// Great-circle distance (haversine), m: exact enough from centimetres to the antipode.
pub fn distance_m(lat1: f64, lon1: f64, lat2: f64, lon2: f64) -> f64 {
    let (p1, p2) = (lat1.to_radians(), lat2.to_radians());
    let dp = p2 - p1;
    let dl = (lon2 - lon1).to_radians();
    let a = (dp * 0.5).sin().powi(2) + p1.cos() * p2.cos() * (dl * 0.5).sin().powi(2);
    2.0 * EARTH_RADIUS_M * a.sqrt().min(1.0).asin()
}

/// The filter. One per receiver.
#[derive(Debug, Clone)]
pub struct Plausibility {
    cfg: PlausibilityConfig,
    /// Last accepted epoch (time), and its position if it had one.
    last: Option<Mark>,
    /// Last accepted position fix (may be older than `last`).
    anchor: Option<Mark>,
    /// The accepted epoch delivered fastest (largest receiver time minus host
    /// receive time): the time-lead reference. Against the last accepted epoch a
    /// link recovering from a delay (an outage's burst, DTU jitter) would read as
    /// the receiver's clock stepping ahead.
    fastest: Option<Mark>,
    candidate: Option<Candidate>,
    counters: PlausibilityCounters,
}

impl Plausibility {
    pub fn new(cfg: PlausibilityConfig) -> Self {
        Self {
            cfg,
            last: None,
            anchor: None,
            fastest: None,
            candidate: None,
            counters: PlausibilityCounters::default(),
        }
    }

    pub fn config(&self) -> &PlausibilityConfig {
        &self.cfg
    }

    pub fn counters(&self) -> PlausibilityCounters {
        self.counters
    }

    /// Checks one epoch whose solution time the epoch clock placed at `utc_ms` (full
    /// UTC ms, `None` without receiver time) and whose last byte arrived at
    /// `rx_mono_ns`. An accepted epoch becomes the reference for the next ones; a
    /// refused one is counted and must not be published.
    pub fn check(
        &mut self,
        e: &Epoch,
        utc_ms: Option<i64>,
        rx_mono_ns: u64,
    ) -> Result<Accepted, Implausible> {
        let r = self.check_inner(e, utc_ms, rx_mono_ns);
        let c = &mut self.counters;
        match &r {
            Ok(Accepted::Plausible) => c.accepted += 1,
            Ok(Accepted::Reanchored { .. }) => {
                c.accepted += 1;
                c.reanchors += 1;
            }
            Err(why) => match why.kind() {
                ImplausibleKind::NonFinite => c.non_finite += 1,
                ImplausibleKind::Height => c.height += 1,
                ImplausibleKind::Hdop => c.hdop += 1,
                ImplausibleKind::Sigma => c.sigma += 1,
                ImplausibleKind::Time => c.time += 1,
                ImplausibleKind::Jump => c.jump += 1,
            },
        }
        r
    }

    fn check_inner(
        &mut self,
        e: &Epoch,
        utc_ms: Option<i64>,
        rx_mono_ns: u64,
    ) -> Result<Accepted, Implausible> {
        let pos = self.sample_checks(e)?;
        let mark = Mark {
            utc_ms,
            rx_mono_ns,
            pos,
        };
        match self.relative_checks(&mark) {
            Ok(()) => {
                self.accept(mark);
                Ok(Accepted::Plausible)
            }
            Err(why) if why.relative() => {
                // Does this refusal continue a self-consistent run of refusals?
                let run = match self.candidate {
                    Some(c) if Self::relative_between(&self.cfg, &c.last, &mark).is_ok() => {
                        Candidate { last: mark, ..c }
                    }
                    _ => Candidate {
                        first_rx_mono_ns: rx_mono_ns,
                        last: mark,
                    },
                };
                let refused_for_ms =
                    self.machine_ms(rx_mono_ns.saturating_sub(run.first_rx_mono_ns));
                if refused_for_ms >= self.cfg.reanchor_after_ms as f64 {
                    let jump_m = match (self.anchor.and_then(|a| a.pos), pos) {
                        (Some((la, lo)), Some((lb, lob))) => distance_m(la, lo, lb, lob),
                        _ => f64::NAN,
                    };
                    self.accept(mark);
                    return Ok(Accepted::Reanchored {
                        jump_m,
                        refused_for_ms: refused_for_ms as u64,
                    });
                }
                self.candidate = Some(run);
                Err(why)
            }
            Err(why) => Err(why),
        }
    }

    fn accept(&mut self, mark: Mark) {
        let faster = match (&self.fastest, mark.utc_ms) {
            (_, None) => false,
            (None, Some(_)) => true,
            (Some(f), Some(_)) => Self::lead_ms(&self.cfg, f, &mark).is_some_and(|l| l > 0.0),
        };
        if faster {
            self.fastest = Some(mark);
        }
        self.last = Some(mark);
        if mark.pos.is_some() {
            self.anchor = Some(mark);
        }
        self.candidate = None;
    }

    /// Host ns to machine ms.
    fn machine_ms(&self, host_ns: u64) -> f64 {
        host_ns as f64 * 1e-6 * self.cfg.time_scale
    }

    /// Checks that need no history. Returns the position if the epoch carries one
    /// the bridge would publish.
    fn sample_checks(&self, e: &Epoch) -> Result<Option<(f64, f64)>, Implausible> {
        let Some(p) = &e.position else {
            return Ok(None);
        };
        // The sample builder publishes coordinates only for these (else NaN, fix None).
        if !p.quality.has_position() || p.quality == FixQuality::NoFix {
            return Ok(None);
        }
        let c = &self.cfg;
        for (what, v) in [("latitude", p.lat_deg), ("longitude", p.lon_deg)] {
            if !v.is_finite() {
                return Err(Implausible::NonFinite { what });
            }
        }
        if p.lat_deg.abs() > 90.0 {
            return Err(Implausible::Coordinate {
                what: "latitude",
                value: p.lat_deg,
            });
        }
        if p.lon_deg.abs() > 180.0 {
            return Err(Implausible::Coordinate {
                what: "longitude",
                value: p.lon_deg,
            });
        }
        // An absent height is unknown, not implausible (GGA may leave it empty).
        if let Some(h) = p.height_m {
            if !h.is_finite() {
                return Err(Implausible::NonFinite { what: "height" });
            }
            if !(c.height_min_m..=c.height_max_m).contains(&h) {
                return Err(Implausible::Height {
                    height_m: h,
                    min_m: c.height_min_m,
                    max_m: c.height_max_m,
                });
            }
        }
        if let Some(hdop) = p.hdop
            && !(hdop.is_finite() && hdop <= c.max_hdop)
        {
            return Err(Implausible::Hdop {
                hdop,
                max: c.max_hdop,
            });
        }
        if let Some(s) = p.sigma_h_m
            && !(s.is_finite() && s <= c.max_sigma_m)
        {
            return Err(Implausible::Sigma {
                sigma_m: s,
                max_m: c.max_sigma_m,
            });
        }
        Ok(Some((p.lat_deg, p.lon_deg)))
    }

    /// Forgets the time-lead reference: a new link (reconnect) may be routed
    /// differently, with another delay.
    pub fn link_reset(&mut self) {
        self.fastest = None;
    }

    fn relative_checks(&self, m: &Mark) -> Result<(), Implausible> {
        if let Some(last) = &self.last {
            Self::time_between(&self.cfg, last, m)?;
        }
        if let Some(f) = &self.fastest {
            Self::lead_between(&self.cfg, f, m)?;
        }
        if let Some(anchor) = &self.anchor {
            Self::jump_between(&self.cfg, anchor, m)?;
        }
        Ok(())
    }

    /// Both relative checks of `b` against `a` (for the re-anchor candidate run).
    fn relative_between(cfg: &PlausibilityConfig, a: &Mark, b: &Mark) -> Result<(), Implausible> {
        Self::time_between(cfg, a, b)?;
        Self::lead_between(cfg, a, b)?;
        Self::jump_between(cfg, a, b)
    }

    /// Receiver time advanced from `a` to `b` minus host time (machine ms): how much
    /// faster `b` was delivered than `a`, or how far the receiver's clock stepped.
    fn lead_ms(cfg: &PlausibilityConfig, a: &Mark, b: &Mark) -> Option<f64> {
        let (ta, tb) = (a.utc_ms?, b.utc_ms?);
        let host_dt_ms = (b.rx_mono_ns as f64 - a.rx_mono_ns as f64) * 1e-6 * cfg.time_scale;
        Some((tb - ta) as f64 - host_dt_ms)
    }

    /// Receiver time must go forward from `a`.
    fn time_between(_cfg: &PlausibilityConfig, a: &Mark, b: &Mark) -> Result<(), Implausible> {
        let (Some(ta), Some(tb)) = (a.utc_ms, b.utc_ms) else {
            return Ok(());
        };
        let rx_dt_ms = tb - ta;
        if rx_dt_ms <= 0 {
            return Err(Implausible::TimeBackwards { back_ms: -rx_dt_ms });
        }
        Ok(())
    }

    /// The receiver's clock cannot run ahead of the host's by more than the link
    /// delay of the earlier fix (TCP keeps order: b arrived after a).
    fn lead_between(cfg: &PlausibilityConfig, a: &Mark, b: &Mark) -> Result<(), Implausible> {
        let Some(lead_ms) = Self::lead_ms(cfg, a, b) else {
            return Ok(());
        };
        if lead_ms > cfg.max_time_lead_ms as f64 {
            return Err(Implausible::TimeLead {
                lead_ms: lead_ms.round() as i64,
                limit_ms: cfg.max_time_lead_ms,
            });
        }
        Ok(())
    }

    fn jump_between(cfg: &PlausibilityConfig, a: &Mark, b: &Mark) -> Result<(), Implausible> {
        let (Some((la, loa)), Some((lb, lob))) = (a.pos, b.pos) else {
            return Ok(());
        };
        // Receiver time where both have it (the time checks bound it by the host's);
        // else host time.
        let dt_ms = match (a.utc_ms, b.utc_ms) {
            (Some(ta), Some(tb)) => (tb - ta).max(0) as f64,
            _ => b.rx_mono_ns.saturating_sub(a.rx_mono_ns) as f64 * 1e-6 * cfg.time_scale,
        };
        let dt_s = dt_ms * 1e-3;
        let distance_m = distance_m(la, loa, lb, lob);
        let allowed_m = cfg.max_speed_mps * dt_s + cfg.jump_margin_m;
        // A NaN distance (cannot happen with finite inputs) is refused too.
        if distance_m.is_nan() || distance_m > allowed_m {
            return Err(Implausible::Jump {
                distance_m,
                allowed_m,
                dt_s,
            });
        }
        Ok(())
    }
}

/// What to log about the filter's verdicts: one line when the verdict changes (first
/// refusal, another kind of refusal, plausible again), never per sample, and at most
/// one line per second; a change inside that second is logged when the second is over
/// (with the verdict then current). Counts go in the periodic status line.
#[derive(Debug, Clone, Default)]
pub struct VerdictLog {
    /// Verdict last logged (`None` = accepting).
    logged: Option<ImplausibleKind>,
    current: Option<ImplausibleKind>,
    last_line_ns: Option<u64>,
}

/// A line to log.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VerdictLine {
    /// Refusing now, for this reason (first refusal, or another kind).
    Refusing(ImplausibleKind),
    /// Accepting again after refusals.
    Plausible,
}

impl VerdictLog {
    const MIN_GAP_NS: u64 = 1_000_000_000;

    /// The verdict on a sample at `now_ns` (`None` = accepted). Returns the line to
    /// log, if any.
    pub fn note(&mut self, now_ns: u64, verdict: Option<ImplausibleKind>) -> Option<VerdictLine> {
        self.current = verdict;
        self.flush(now_ns)
    }

    /// A pending change whose second is over (call periodically, e.g. with the
    /// heartbeat), so the last change is not left unlogged when samples stop.
    pub fn flush(&mut self, now_ns: u64) -> Option<VerdictLine> {
        if self.current == self.logged {
            return None;
        }
        if self
            .last_line_ns
            .is_some_and(|t| now_ns.saturating_sub(t) < Self::MIN_GAP_NS)
        {
            return None;
        }
        self.logged = self.current;
        self.last_line_ns = Some(now_ns);
        Some(match self.current {
            Some(k) => VerdictLine::Refusing(k),
            None => VerdictLine::Plausible,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gnss::emulator::{EmulatorConfig, GnssTime, RtkEmulator, Truth};
    use crate::gnss::epoch::{EpochMerger, MergeConfig, kinds};
    use crate::gnss::nmea::{self, Gga, NmeaStyle};
    use crate::gnss::stream::Decoder;
    use crate::gnss::{Talker, UtcTime};

    const LAT: f64 = 34.2611;
    const LON: f64 = 108.9422;
    /// 2026-01-05 00:00:00 UTC, ms since the Unix epoch (any day works).
    const DAY0_MS: i64 = 1_767_571_200_000;

    /// Decodes `bytes` (whole epochs of the given kinds) into merged epochs, the way
    /// the bridge does.
    fn epochs(bytes: &[u8], expected: u16) -> Vec<Epoch> {
        let mut merger = EpochMerger::new(MergeConfig {
            expected,
            ..MergeConfig::default()
        });
        let mut dec = Decoder::new();
        let mut out = Vec::new();
        for ev in dec.feed(bytes) {
            let msg = ev.expect("well-formed bytes");
            out.extend(merger.push(&msg, 1).into_iter().flatten());
        }
        out.extend(merger.poll(u64::MAX));
        out
    }

    /// One GGA (byte-exact, checksum by the encoder) at second `t_s` of the day.
    fn gga_bytes(t_s: f64, lat: f64, lon: f64, alt: f64, q: FixQuality, hdop: f64) -> Vec<u8> {
        let g = Gga {
            talker: Talker::Gn,
            time: UtcTime::from_seconds_of_day(t_s),
            lat_deg: Some(lat),
            lon_deg: Some(lon),
            quality: Some(q),
            num_sats: Some(24),
            hdop: Some(hdop),
            alt_msl_m: Some(alt),
            geoid_sep_m: Some(0.0),
            diff_age_s: Some(1.0),
            diff_station: Some(1),
        };
        let mut buf = [0u8; 256];
        let n = nmea::encode_gga(&g, NmeaStyle::default(), &mut buf).unwrap();
        buf[..n].to_vec()
    }

    fn gga(t_s: f64, lat: f64, lon: f64, alt: f64, q: FixQuality) -> Epoch {
        let v = epochs(&gga_bytes(t_s, lat, lon, alt, q, 0.6), kinds::GGA);
        assert_eq!(v.len(), 1);
        v[0]
    }

    /// Feeds one epoch at second `t_s`, received at the same host second (no delay).
    fn feed(f: &mut Plausibility, e: &Epoch, t_s: f64) -> Result<Accepted, Implausible> {
        let utc = DAY0_MS + (t_s * 1000.0).round() as i64;
        f.check(e, Some(utc), (t_s * 1e9) as u64 + 1_000_000_000)
    }

    fn filt() -> Plausibility {
        Plausibility::new(PlausibilityConfig::default())
    }

    #[test]
    fn altitude_1e20_with_fix_4_is_refused() {
        let bytes = gga_bytes(10.0, LAT, LON, 1e20, FixQuality::RtkFixed, 0.6);
        // The bytes are well formed and carry a correct checksum: only plausibility
        // can refuse them.
        assert!(bytes.starts_with(b"$GNGGA,000010.00,"), "{bytes:?}");
        let e = epochs(&bytes, kinds::GGA)[0];
        assert_eq!(e.position.unwrap().height_m, Some(1e20));
        let mut f = filt();
        assert_eq!(
            feed(
                &mut f,
                &gga(9.9, LAT, LON, 400.0, FixQuality::RtkFixed),
                9.9
            ),
            Ok(Accepted::Plausible)
        );
        let r = feed(&mut f, &e, 10.0);
        assert!(
            matches!(r, Err(Implausible::Height { height_m, .. }) if height_m == 1e20),
            "{r:?}"
        );
        assert_eq!(f.counters().height, 1);
        assert_eq!(f.counters().refused(), 1);
        // The band's edges are plausible; just outside is not.
        assert!(
            feed(
                &mut f,
                &gga(10.1, LAT, LON, 6000.0, FixQuality::RtkFixed),
                10.1
            )
            .is_ok()
        );
        assert!(
            feed(
                &mut f,
                &gga(10.2, LAT, LON, -500.0, FixQuality::RtkFixed),
                10.2
            )
            .is_ok()
        );
        assert!(
            feed(
                &mut f,
                &gga(10.3, LAT, LON, -500.1, FixQuality::RtkFixed),
                10.3
            )
            .is_err()
        );
    }

    #[test]
    fn a_100_km_jump_is_refused_and_the_stream_resumes() {
        let mut f = filt();
        for i in 0..10 {
            let t = 100.0 + f64::from(i) * 0.1;
            assert_eq!(
                feed(&mut f, &gga(t, LAT, LON, 400.0, FixQuality::RtkFixed), t),
                Ok(Accepted::Plausible)
            );
        }
        // 100 km north: 0.9 degrees of latitude.
        let far = gga(101.0, LAT + 0.9, LON, 400.0, FixQuality::RtkFixed);
        match feed(&mut f, &far, 101.0) {
            Err(Implausible::Jump {
                distance_m,
                allowed_m,
                ..
            }) => {
                assert!((distance_m - 100_075.0).abs() < 100.0, "{distance_m}");
                assert!((allowed_m - 20.5).abs() < 1e-6, "{allowed_m}");
            }
            other => panic!("expected a jump refusal, got {other:?}"),
        }
        assert_eq!(f.counters().jump, 1);
        // Back on the track: accepted, measured against the last accepted fix.
        assert_eq!(
            feed(
                &mut f,
                &gga(101.1, LAT, LON, 400.0, FixQuality::RtkFixed),
                101.1
            ),
            Ok(Accepted::Plausible)
        );
        // A fix 10 m away after 0.1 s is within the noise margin; 30 m is not.
        let ten_m = LAT + 10.0 / 111_195.0;
        assert!(
            feed(
                &mut f,
                &gga(101.2, ten_m, LON, 400.0, FixQuality::RtkFixed),
                101.2
            )
            .is_ok()
        );
        let thirty_m = ten_m + 30.0 / 111_195.0;
        assert!(matches!(
            feed(
                &mut f,
                &gga(101.3, thirty_m, LON, 400.0, FixQuality::RtkFixed),
                101.3
            ),
            Err(Implausible::Jump { .. })
        ));
    }

    #[test]
    fn the_allowed_jump_grows_with_dt_from_the_last_accepted_fix() {
        let mut f = filt();
        assert!(
            feed(
                &mut f,
                &gga(0.0, LAT, LON, 400.0, FixQuality::RtkFixed),
                0.0
            )
            .is_ok()
        );
        // 60 m away: refused at 1 s (allowed 25 m), accepted at 9 s (allowed 65 m),
        // because every refusal is measured against the fix at 0 s.
        let p = LAT + 60.0 / 111_195.0;
        assert!(feed(&mut f, &gga(1.0, p, LON, 400.0, FixQuality::RtkFixed), 1.0).is_err());
        assert!(feed(&mut f, &gga(5.0, p, LON, 400.0, FixQuality::RtkFixed), 5.0).is_err());
        assert_eq!(
            feed(&mut f, &gga(9.0, p, LON, 400.0, FixQuality::RtkFixed), 9.0),
            Ok(Accepted::Plausible)
        );
    }

    #[test]
    fn a_teleported_stream_is_refused_until_the_reanchor_window_then_anchored_once() {
        let mut f = filt();
        for i in 0..10 {
            let t = f64::from(i) * 0.1;
            assert!(feed(&mut f, &gga(t, LAT, LON, 400.0, FixQuality::RtkFixed), t).is_ok());
        }
        // From 1 s on the receiver reports a consistent position 100 km away at 10 Hz.
        let far = LAT + 0.9;
        let mut refused = 0;
        let mut reanchored_at = None;
        for i in 10..200 {
            let t = f64::from(i) * 0.1;
            match feed(&mut f, &gga(t, far, LON, 400.0, FixQuality::RtkFixed), t) {
                Err(Implausible::Jump { .. }) => refused += 1,
                Ok(Accepted::Reanchored {
                    jump_m,
                    refused_for_ms,
                }) => {
                    assert!(jump_m > 99_000.0, "{jump_m}");
                    assert!(refused_for_ms >= 10_000);
                    reanchored_at = Some(t);
                    break;
                }
                other => panic!("at {t}: {other:?}"),
            }
        }
        // Not one of the first 10 s of it was accepted.
        assert_eq!(refused, 100);
        assert!((reanchored_at.unwrap() - 11.0).abs() < 1e-9);
        assert_eq!(f.counters().reanchors, 1);
        // From then on the new place is the anchor.
        assert_eq!(
            feed(
                &mut f,
                &gga(11.1, far, LON, 400.0, FixQuality::RtkFixed),
                11.1
            ),
            Ok(Accepted::Plausible)
        );
    }

    #[test]
    fn a_stream_that_keeps_jumping_is_never_reanchored() {
        let mut f = filt();
        assert!(
            feed(
                &mut f,
                &gga(0.0, LAT, LON, 400.0, FixQuality::RtkFixed),
                0.0
            )
            .is_ok()
        );
        // Alternating between two far places: the refusals never agree with each other.
        for i in 1..400 {
            let t = f64::from(i) * 0.1;
            let lat = if i % 2 == 0 { LAT + 0.9 } else { LAT - 0.9 };
            assert!(matches!(
                feed(&mut f, &gga(t, lat, LON, 400.0, FixQuality::RtkFixed), t),
                Err(Implausible::Jump { .. })
            ));
        }
        assert_eq!(f.counters().reanchors, 0);
        assert_eq!(f.counters().jump, 399);
    }

    #[test]
    fn time_backwards_and_time_leads_are_refused() {
        let mut f = filt();
        let e = gga(50.0, LAT, LON, 400.0, FixQuality::RtkFixed);
        assert!(f.check(&e, Some(DAY0_MS + 50_000), 1_000_000_000).is_ok());
        // Same or earlier receiver time.
        assert!(matches!(
            f.check(&e, Some(DAY0_MS + 50_000), 1_100_000_000),
            Err(Implausible::TimeBackwards { back_ms: 0 })
        ));
        assert!(matches!(
            f.check(&e, Some(DAY0_MS + 49_000), 1_200_000_000),
            Err(Implausible::TimeBackwards { back_ms: 1000 })
        ));
        // Receiver time 1 h ahead after 0.3 s of host time.
        assert!(matches!(
            f.check(&e, Some(DAY0_MS + 50_000 + 3_600_000), 1_300_000_000),
            Err(Implausible::TimeLead { .. })
        ));
        // A burst after a link outage: receiver and host both advanced 30 s.
        assert!(f.check(&e, Some(DAY0_MS + 80_000), 31_000_000_000).is_ok());
        assert_eq!(f.counters().time, 3);
        // Under a time scale the host's elapsed time counts K times.
        let mut k5 = Plausibility::new(PlausibilityConfig {
            time_scale: 5.0,
            ..PlausibilityConfig::default()
        });
        assert!(k5.check(&e, Some(DAY0_MS), 1_000_000_000).is_ok());
        // 10 s of receiver time in 2 s of wall time is on time at K = 5.
        assert!(k5.check(&e, Some(DAY0_MS + 10_000), 3_000_000_000).is_ok());
    }

    #[test]
    fn time_lead_is_measured_from_the_fastest_delivery_not_the_last() {
        let mut f = filt();
        let e = gga(50.0, LAT, LON, 400.0, FixQuality::RtkFixed);
        let ms = 1_000_000u64;
        // Epoch i at receiver time 100 i ms, received `delay` ms later.
        let at = |f: &mut Plausibility, i: i64, delay: u64, step: i64| {
            f.check(
                &e,
                Some(DAY0_MS + i * 100 + step),
                1_000 * ms + i as u64 * 100 * ms + delay * ms,
            )
        };
        for i in 0..10 {
            assert!(at(&mut f, i, 20, 0).is_ok());
        }
        // The link slows to 600 ms (DTU, outage) and recovers at once: the first fast
        // epoch after it leads the last slow one by 580 ms, which is the link, not the
        // clock, and is accepted.
        for i in 10..20 {
            assert!(at(&mut f, i, 600, 0).is_ok());
        }
        for i in 20..30 {
            assert_eq!(at(&mut f, i, 20, 0), Ok(Accepted::Plausible), "epoch {i}");
        }
        // The receiver's clock steps 500 ms ahead on the same link: refused, and so
        // is every epoch after it while the step lasts.
        for i in 30..40 {
            assert!(
                matches!(
                    at(&mut f, i, 20, 500),
                    Err(Implausible::TimeLead {
                        lead_ms: 500,
                        limit_ms: 440
                    })
                ),
                "epoch {i}"
            );
        }
        assert_eq!(f.counters().time, 10);
        // The clock is right again: accepted.
        assert!(at(&mut f, 40, 20, 0).is_ok());
        // A new link starts a new reference.
        f.link_reset();
        assert!(at(&mut f, 41, 20, 500).is_ok());
    }

    #[test]
    fn dop_sigma_and_non_finite_are_refused() {
        let mut f = filt();
        let v = epochs(
            &gga_bytes(1.0, LAT, LON, 400.0, FixQuality::RtkFixed, 99.99),
            kinds::GGA,
        );
        assert!(matches!(
            feed(&mut f, &v[0], 1.0),
            Err(Implausible::Hdop { .. })
        ));
        // UBX NAV-PVT from the emulator: hAcc comes in as sigma.
        let mut emu = RtkEmulator::new(EmulatorConfig {
            outputs: kinds::NAV_PVT,
            ..EmulatorConfig::default()
        });
        let truth = Truth {
            lat_deg: LAT,
            lon_deg: LON,
            height_m: 400.0,
            heading_deg: 90.0,
            pitch_deg: 0.0,
            vel_n_mps: 0.0,
            vel_e_mps: 0.0,
            vel_d_mps: 0.0,
        };
        let t = GnssTime {
            gps_week: 2400,
            gps_tow_ms: 100_000,
            leap_seconds: 18,
        };
        let mut buf = [0u8; 512];
        let n = emu.epoch(&truth, t, &mut buf).unwrap();
        assert_eq!(&buf[..2], &[0xB5, 0x62]);
        let e = epochs(&buf[..n], kinds::NAV_PVT)[0];
        assert!(
            feed(&mut f, &e, 2.0).is_ok(),
            "an RTK fixed NAV-PVT is plausible"
        );
        let mut bad = e;
        bad.position.as_mut().unwrap().sigma_h_m = Some(250.0);
        assert!(matches!(
            feed(&mut f, &bad, 2.1),
            Err(Implausible::Sigma { .. })
        ));
        for (i, v) in [f64::NAN, f64::INFINITY].into_iter().enumerate() {
            let mut bad = e;
            bad.position.as_mut().unwrap().lat_deg = v;
            assert!(matches!(
                feed(&mut f, &bad, 2.2 + i as f64 * 0.1),
                Err(Implausible::NonFinite { what: "latitude" })
            ));
            let mut bad = e;
            bad.position.as_mut().unwrap().height_m = Some(v);
            assert!(matches!(
                feed(&mut f, &bad, 2.2 + i as f64 * 0.1),
                Err(Implausible::NonFinite { what: "height" })
            ));
        }
        let mut bad = e;
        bad.position.as_mut().unwrap().lon_deg = 200.0;
        assert!(matches!(
            feed(&mut f, &bad, 2.5),
            Err(Implausible::Coordinate { .. })
        ));
        assert_eq!(f.counters().non_finite, 5);
        // Without a fix the coordinates are not published, so not judged.
        let mut none = bad;
        none.position.as_mut().unwrap().quality = FixQuality::NoFix;
        assert!(feed(&mut f, &none, 2.6).is_ok());
        // An absent height is unknown, not implausible.
        let mut no_h = e;
        no_h.position.as_mut().unwrap().height_m = None;
        assert!(feed(&mut f, &no_h, 2.7).is_ok());
    }

    #[test]
    fn config_defaults_and_errors_name_the_field() {
        let c = RawPlausibility::default().validate(1.0).unwrap();
        assert_eq!(c, PlausibilityConfig::default());
        let err = |t: &str| {
            toml::from_str::<RawPlausibility>(t)
                .unwrap()
                .validate(1.0)
                .unwrap_err()
                .field
        };
        assert_eq!(err("height_min_m = -20000.0"), "plausibility.height_min_m");
        assert_eq!(
            err("height_min_m = 100.0\nheight_max_m = 50.0"),
            "plausibility.height_max_m"
        );
        assert_eq!(err("max_speed_mps = 0.0"), "plausibility.max_speed_mps");
        assert_eq!(err("max_speed_mps = nan"), "plausibility.max_speed_mps");
        assert_eq!(err("jump_margin_m = 0.0"), "plausibility.jump_margin_m");
        assert_eq!(err("max_hdop = 1000.0"), "plausibility.max_hdop");
        assert_eq!(err("max_sigma_m = -1.0"), "plausibility.max_sigma_m");
        assert_eq!(
            err("max_time_lead_ms = 10"),
            "plausibility.max_time_lead_ms"
        );
        assert_eq!(
            err("reanchor_after_ms = 500"),
            "plausibility.reanchor_after_ms"
        );
        let msg = toml::from_str::<RawPlausibility>("max_speed_mps = 1000.0")
            .unwrap()
            .validate(1.0)
            .unwrap_err()
            .to_string();
        assert!(msg.contains("0.01 ..= 100 m/s"), "{msg}");
        assert!(toml::from_str::<RawPlausibility>("max_speed = 1.0").is_err());
    }

    #[test]
    fn verdict_log_is_one_line_per_change_and_at_most_one_per_second() {
        let mut l = VerdictLog::default();
        let s = 1_000_000_000u64;
        // Accepting from the start: nothing to say.
        assert_eq!(l.note(0, None), None);
        assert_eq!(
            l.note(s / 10, Some(ImplausibleKind::Jump)),
            Some(VerdictLine::Refusing(ImplausibleKind::Jump))
        );
        // The same verdict per sample: silent.
        for i in 2..50 {
            assert_eq!(l.note(i * s / 10, Some(ImplausibleKind::Jump)), None);
        }
        // A flapping input inside one second: at most one line.
        let mut lines = 0;
        let t0 = 10 * s;
        assert!(l.note(t0, None).is_some());
        for i in 1..10 {
            let v = (i % 2 == 0).then_some(ImplausibleKind::Height);
            lines += usize::from(l.note(t0 + i * s / 20, v).is_some());
        }
        assert_eq!(lines, 0);
        // It ends refusing; that change is logged once the second is over, by a
        // flush (no further sample needed), and only once.
        assert_eq!(l.note(t0 + 9 * s / 10, Some(ImplausibleKind::Height)), None);
        assert_eq!(
            l.flush(t0 + s),
            Some(VerdictLine::Refusing(ImplausibleKind::Height))
        );
        assert_eq!(l.flush(t0 + 3 * s), None);
        assert_eq!(l.note(t0 + 4 * s, None), Some(VerdictLine::Plausible));
    }
}
