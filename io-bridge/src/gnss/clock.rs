//! Placing a receiver's solution time on the host's CLOCK_MONOTONIC.
//!
//! The 440 ms budget is counted from the measurement epoch, so every sample must say
//! when it was measured in the clock the kernel and supervisor compare against. The
//! receiver gives the UTC time of day of its solution (NMEA, Unicore and UBX all reduce
//! to that in [`super::epoch`], leap seconds applied); this module finds the day and
//! maps it onto CLOCK_MONOTONIC through one of three documented relations
//! ([`ClockSource`], docs/deployment.md "Clock discipline"):
//!
//! - `host-utc`: the host's CLOCK_REALTIME is disciplined to GNSS time (chrony with the
//!   receiver as refclock, PPS where wired), so `age = realtime(rx) - utc(epoch)` and
//!   `epoch_mono = rx_mono - age`;
//! - `sim-field`: the simulated field publishes its clock relation (plant t = 0 at a
//!   monotonic instant and a UTC, K machine seconds per wall second), exact by
//!   construction;
//! - `arrival`: no usable receiver time; the epoch is taken as arrival minus a
//!   configured worst-case link delay.
//!
//! Sans-IO: every clock reading is passed in. Times here are milliseconds of UTC since
//! the Unix epoch (`_utc_ms`) and CLOCK_MONOTONIC nanoseconds (`_mono_ns`).

use std::time::Duration;

use fieldctl_ipc::EpochSource;

const DAY_MS: i64 = 86_400_000;

/// The simulated field's clock relation (`<run_dir>/field.clock`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimAnchor {
    /// CLOCK_MONOTONIC at plant time 0.
    pub mono_ns_t0: u64,
    /// UTC of plant time 0, ms since the Unix epoch.
    pub utc_ms_t0: i64,
    /// Machine seconds per wall second (K).
    pub time_scale: f64,
}

/// Why a `field.clock` text was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AnchorError {
    #[error("field clock: missing key {0}")]
    Missing(&'static str),
    #[error("field clock: {key} = {value:?} is not valid ({why})")]
    Bad {
        key: &'static str,
        value: String,
        why: &'static str,
    },
}

impl SimAnchor {
    /// The file the simulated field writes: `key = value` lines.
    pub fn to_text(&self) -> String {
        format!(
            "# fieldsim field clock: plant t = 0 on CLOCK_MONOTONIC and in UTC, K\n\
             mono_ns_t0 = {}\nutc_ms_t0 = {}\ntime_scale = {}\n",
            self.mono_ns_t0, self.utc_ms_t0, self.time_scale
        )
    }

    pub fn parse(text: &str) -> Result<Self, AnchorError> {
        let get = |key: &'static str| {
            text.lines()
                .filter_map(|l| l.split_once('='))
                .find(|(k, _)| k.trim() == key)
                .map(|(_, v)| v.trim().to_string())
                .ok_or(AnchorError::Missing(key))
        };
        let bad = |key, value: String, why| AnchorError::Bad { key, value, why };
        let m = get("mono_ns_t0")?;
        let mono_ns_t0 = m
            .parse::<u64>()
            .map_err(|_| bad("mono_ns_t0", m, "an unsigned integer"))?;
        let u = get("utc_ms_t0")?;
        let utc_ms_t0 = u
            .parse::<i64>()
            .ok()
            .filter(|v| *v > 0)
            .ok_or_else(|| bad("utc_ms_t0", u, "a positive integer"))?;
        let k = get("time_scale")?;
        let time_scale = k
            .parse::<f64>()
            .ok()
            .filter(|v| v.is_finite() && *v >= 1.0)
            .ok_or_else(|| bad("time_scale", k, "a number >= 1"))?;
        Ok(Self {
            mono_ns_t0,
            utc_ms_t0,
            time_scale,
        })
    }
}

/// Where the epoch's host time comes from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ClockSource {
    HostUtc,
    SimField(SimAnchor),
    /// Worst-case link delay, wall time.
    Arrival {
        assumed_delay: Duration,
    },
}

impl ClockSource {
    pub fn epoch_source(&self) -> EpochSource {
        match self {
            ClockSource::HostUtc => EpochSource::ReceiverUtc,
            ClockSource::SimField(_) => EpochSource::SimField,
            ClockSource::Arrival { .. } => EpochSource::AssumedDelay,
        }
    }
}

/// One reading of both host clocks, taken together.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct HostClocks {
    pub mono_ns: u64,
    /// CLOCK_REALTIME, ns since the Unix epoch.
    pub realtime_ns: i64,
}

impl HostClocks {
    pub fn now() -> Self {
        let mut ts = libc::timespec {
            tv_sec: 0,
            tv_nsec: 0,
        };
        // SAFETY: `ts` is a valid, writable timespec; CLOCK_REALTIME always exists.
        unsafe { libc::clock_gettime(libc::CLOCK_REALTIME, &mut ts) };
        let realtime_ns = ts.tv_sec * 1_000_000_000 + ts.tv_nsec;
        Self {
            mono_ns: fieldctl_ipc::time::monotonic_ns(),
            realtime_ns,
        }
    }
}

/// A solution time that was not placed; the sample is not published.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum Refusal {
    #[error("the receiver gave no time for the solution (clock source needs one)")]
    NoTime,
    #[error("solution time {ahead_ms} ms ahead of the host clock (limit {limit_ms} ms)")]
    Future { ahead_ms: i64, limit_ms: i64 },
    #[error("solution time went back {back_ms} ms from the last placed epoch")]
    Backwards { back_ms: i64 },
}

/// Refusal counters (status line, heartbeat health).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ClockCounters {
    pub placed: u64,
    pub no_time: u64,
    pub future: u64,
    pub backwards: u64,
}

impl ClockCounters {
    pub fn refused(&self) -> u64 {
        self.no_time + self.future + self.backwards
    }
}

/// A placed epoch.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Placed {
    pub epoch_mono_ns: u64,
    /// Full UTC of the solution (day resolved), ms since the Unix epoch; `None` in
    /// `arrival` mode without receiver time.
    pub utc_ms: Option<i64>,
}

/// The time of day nearest to `reference_utc_ms`: the day is the one that puts the
/// epoch within half a day of the reference (so UTC midnight needs no special case).
pub fn resolve_day(tod_ms: u32, reference_utc_ms: i64) -> i64 {
    let day0 = reference_utc_ms.div_euclid(DAY_MS) * DAY_MS;
    let mut t = day0 + i64::from(tod_ms);
    if t - reference_utc_ms > DAY_MS / 2 {
        t -= DAY_MS;
    } else if reference_utc_ms - t > DAY_MS / 2 {
        t += DAY_MS;
    }
    t
}

/// Places solution times, refusing those ahead of the host clock or going back.
#[derive(Debug, Clone)]
pub struct EpochClock {
    source: ClockSource,
    /// Largest lead of a solution over the host clock still accepted (wall ns): the
    /// clock discipline's error. Beyond it the receiver's clock (or the host's) is wrong.
    max_ahead_ns: i64,
    last_utc_ms: Option<i64>,
    counters: ClockCounters,
}

impl EpochClock {
    pub fn new(source: ClockSource, max_ahead: Duration) -> Self {
        Self {
            source,
            max_ahead_ns: max_ahead.as_nanos() as i64,
            last_utc_ms: None,
            counters: ClockCounters::default(),
        }
    }

    pub fn source(&self) -> &ClockSource {
        &self.source
    }

    pub fn counters(&self) -> ClockCounters {
        self.counters
    }

    /// Place a solution with UTC time of day `tod_ms`, whose last byte was read at
    /// `rx_mono_ns`; `now` is a reading of both host clocks taken after that read.
    pub fn place(
        &mut self,
        tod_ms: Option<u32>,
        rx_mono_ns: u64,
        now: HostClocks,
    ) -> Result<Placed, Refusal> {
        let r = self.place_inner(tod_ms, rx_mono_ns, now);
        match &r {
            Ok(_) => self.counters.placed += 1,
            Err(Refusal::NoTime) => self.counters.no_time += 1,
            Err(Refusal::Future { .. }) => self.counters.future += 1,
            Err(Refusal::Backwards { .. }) => self.counters.backwards += 1,
        }
        r
    }

    fn place_inner(
        &mut self,
        tod_ms: Option<u32>,
        rx_mono_ns: u64,
        now: HostClocks,
    ) -> Result<Placed, Refusal> {
        let ahead_limit_ms = self.max_ahead_ns / 1_000_000;
        let (epoch_mono, utc) = match self.source {
            ClockSource::Arrival { assumed_delay } => {
                let epoch = rx_mono_ns.saturating_sub(assumed_delay.as_nanos() as u64);
                // Receiver time, if any, still orders the epochs.
                let utc = tod_ms.map(|t| {
                    let reference = now.realtime_ns.div_euclid(1_000_000);
                    resolve_day(t, reference)
                });
                (epoch as i128, utc)
            }
            ClockSource::HostUtc => {
                let tod = tod_ms.ok_or(Refusal::NoTime)?;
                // CLOCK_REALTIME at the receive instant.
                let since_rx = now.mono_ns.saturating_sub(rx_mono_ns) as i64;
                let real_rx_ns = now.realtime_ns - since_rx;
                let utc = resolve_day(tod, real_rx_ns.div_euclid(1_000_000));
                let age_ns = real_rx_ns - utc * 1_000_000;
                if -age_ns > self.max_ahead_ns {
                    return Err(Refusal::Future {
                        ahead_ms: -age_ns / 1_000_000,
                        limit_ms: ahead_limit_ms,
                    });
                }
                (rx_mono_ns as i128 - age_ns as i128, Some(utc))
            }
            ClockSource::SimField(a) => {
                let tod = tod_ms.ok_or(Refusal::NoTime)?;
                let k = a.time_scale;
                let machine_rx_ms =
                    a.utc_ms_t0 as f64 + (rx_mono_ns as f64 - a.mono_ns_t0 as f64) * 1e-6 * k;
                let utc = resolve_day(tod, machine_rx_ms.round() as i64);
                let epoch = a.mono_ns_t0 as f64 + (utc - a.utc_ms_t0) as f64 * 1e6 / k;
                let ahead_ns = epoch - rx_mono_ns as f64;
                if ahead_ns > self.max_ahead_ns as f64 / k {
                    return Err(Refusal::Future {
                        ahead_ms: (ahead_ns * k * 1e-6).round() as i64,
                        limit_ms: ahead_limit_ms,
                    });
                }
                (epoch.round() as i128, Some(utc))
            }
        };
        if let (Some(u), Some(last)) = (utc, self.last_utc_ms)
            && u <= last
        {
            return Err(Refusal::Backwards { back_ms: last - u });
        }
        if utc.is_some() {
            self.last_utc_ms = utc;
        }
        Ok(Placed {
            epoch_mono_ns: epoch_mono.clamp(1, u64::MAX as i128) as u64,
            utc_ms: utc,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    // 2026-12-17 09:27:25.000 UTC
    const UTC: i64 = 1_797_499_645_000;
    const TOD: u32 = ((9 * 3600 + 27 * 60 + 25) * 1000) as u32;

    fn clocks(mono_ns: u64, utc_ms: i64) -> HostClocks {
        HostClocks {
            mono_ns,
            realtime_ns: utc_ms * 1_000_000,
        }
    }

    #[test]
    fn day_is_resolved_across_midnight() {
        let midnight = UTC.div_euclid(DAY_MS) * DAY_MS + DAY_MS;
        // 23:59:59.900 seen at 00:00:00.200: yesterday, 300 ms old.
        assert_eq!(resolve_day(86_399_900, midnight + 200), midnight - 100);
        // 00:00:00.100 seen at 23:59:59.950 (host a little behind): tomorrow.
        assert_eq!(resolve_day(100, midnight - 50), midnight + 100);
        assert_eq!(resolve_day(TOD, UTC + 400), UTC);
    }

    #[test]
    fn host_utc_counts_the_link_delay_from_the_epoch() {
        let mut c = EpochClock::new(ClockSource::HostUtc, Duration::from_millis(50));
        // Solution at UTC; its last byte arrived 380 ms later (at mono 10 s); the
        // clocks were read 2 ms after that.
        let rx = 10_000_000_000;
        let p = c
            .place(Some(TOD), rx, clocks(rx + 2_000_000, UTC + 382))
            .unwrap();
        assert_eq!(p.epoch_mono_ns, rx - 380_000_000);
        assert_eq!(p.utc_ms, Some(UTC));
    }

    #[test]
    fn a_fix_13_hours_old_is_refused_not_read_as_11_hours_ahead() {
        let mut c = EpochClock::new(ClockSource::HostUtc, Duration::from_millis(50));
        let rx = 10_000_000_000;
        let r = c.place(Some(TOD), rx, clocks(rx, UTC + 13 * 3_600_000));
        assert_eq!(
            r,
            Err(Refusal::Future {
                ahead_ms: 11 * 3_600_000,
                limit_ms: 50
            })
        );
        assert_eq!(c.counters().future, 1);
    }

    #[test]
    fn future_limit_is_the_discipline_error() {
        let mut c = EpochClock::new(ClockSource::HostUtc, Duration::from_millis(50));
        let rx = 10_000_000_000;
        // 40 ms ahead: inside the clock error, placed (epoch after receive).
        let p = c.place(Some(TOD), rx, clocks(rx, UTC - 40)).unwrap();
        assert_eq!(p.epoch_mono_ns, rx + 40_000_000);
        // 60 ms ahead: refused.
        assert!(matches!(
            c.place(Some(TOD + 100), rx, clocks(rx, UTC + 100 - 60)),
            Err(Refusal::Future { ahead_ms: 60, .. })
        ));
    }

    #[test]
    fn repeated_or_earlier_solution_times_are_refused_and_counted() {
        let mut c = EpochClock::new(ClockSource::HostUtc, Duration::from_millis(50));
        let rx = 10_000_000_000;
        c.place(Some(TOD), rx, clocks(rx, UTC + 100)).unwrap();
        assert_eq!(
            c.place(
                Some(TOD),
                rx + 50_000_000,
                clocks(rx + 50_000_000, UTC + 150)
            ),
            Err(Refusal::Backwards { back_ms: 0 })
        );
        assert_eq!(
            c.place(
                Some(TOD - 5000),
                rx + 100_000_000,
                clocks(rx + 100_000_000, UTC + 200)
            ),
            Err(Refusal::Backwards { back_ms: 5000 })
        );
        // The next good epoch is placed: the last accepted one is the reference.
        c.place(
            Some(TOD + 200),
            rx + 150_000_000,
            clocks(rx + 150_000_000, UTC + 250),
        )
        .unwrap();
        let n = c.counters();
        assert_eq!((n.placed, n.backwards, n.refused()), (2, 2, 2));
    }

    #[test]
    fn sim_field_relation_is_exact_at_any_time_scale() {
        for k in [1.0, 5.0, 20.0] {
            let a = SimAnchor {
                mono_ns_t0: 1_000_000_000,
                utc_ms_t0: UTC,
                time_scale: k,
            };
            let mut c = EpochClock::new(ClockSource::SimField(a), Duration::from_millis(50));
            // Plant t = 12.3 s measured; delivered 300 ms (machine) later.
            let epoch_mono = a.mono_ns_t0 + (12_300.0 * 1e6 / k) as u64;
            let rx = epoch_mono + (300.0 * 1e6 / k) as u64;
            let p = c
                .place(Some(TOD + 12_300), rx, clocks(rx + 1000, 0))
                .unwrap();
            assert!(
                p.epoch_mono_ns.abs_diff(epoch_mono) <= 1,
                "K = {k}: {} vs {epoch_mono}",
                p.epoch_mono_ns
            );
        }
    }

    #[test]
    fn arrival_mode_takes_the_configured_delay_and_needs_no_time() {
        let mut c = EpochClock::new(
            ClockSource::Arrival {
                assumed_delay: Duration::from_millis(400),
            },
            Duration::from_millis(50),
        );
        let rx = 10_000_000_000;
        let p = c.place(None, rx, clocks(rx, UTC)).unwrap();
        assert_eq!(p.epoch_mono_ns, rx - 400_000_000);
        assert_eq!(c.source().epoch_source(), EpochSource::AssumedDelay);
        let mut h = EpochClock::new(ClockSource::HostUtc, Duration::from_millis(50));
        assert_eq!(h.place(None, rx, clocks(rx, UTC)), Err(Refusal::NoTime));
    }

    #[test]
    fn anchor_file_round_trips_and_bad_values_are_named() {
        let a = SimAnchor {
            mono_ns_t0: 123_456_789,
            utc_ms_t0: UTC,
            time_scale: 5.0,
        };
        assert_eq!(SimAnchor::parse(&a.to_text()), Ok(a));
        assert_eq!(
            SimAnchor::parse("mono_ns_t0 = 1\nutc_ms_t0 = 2\n"),
            Err(AnchorError::Missing("time_scale"))
        );
        assert!(matches!(
            SimAnchor::parse("mono_ns_t0 = x\nutc_ms_t0 = 2\ntime_scale = 1"),
            Err(AnchorError::Bad {
                key: "mono_ns_t0",
                ..
            })
        ));
        assert!(matches!(
            SimAnchor::parse("mono_ns_t0 = 1\nutc_ms_t0 = 2\ntime_scale = 0.5"),
            Err(AnchorError::Bad {
                key: "time_scale",
                ..
            })
        ));
    }
}
