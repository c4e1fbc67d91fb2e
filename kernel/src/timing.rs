//! Loop timing core: absolute CLOCK_MONOTONIC deadlines, overrun and missed-period
//! accounting, and bounded latency histograms. Times are nanoseconds of
//! CLOCK_MONOTONIC ([`fieldctl_ipc::time::monotonic_ns`]).
//!
//! [`Schedule`] is the pure bookkeeping (testable without sleeping); [`PeriodicTimer`]
//! adds the `clock_nanosleep(TIMER_ABSTIME)` wait. Phase is kept: deadlines are always
//! `start + k * period`, and a late wake-up skips whole periods instead of drifting.
//! The kernel and the latency-report bench share this code, so their figures compare.

use hdrhistogram::Histogram;

use fieldctl_ipc::msg::{HistogramKind, HistogramSummary};

/// Bad timing parameters.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum TimingError {
    /// The period is outside the supported range.
    #[error("period {period_ns} ns is outside [{min} ns, {max} ns]", min = MIN_PERIOD_NS, max = MAX_PERIOD_NS)]
    Period {
        /// The rejected period, ns.
        period_ns: u64,
    },
    /// The histogram bound is unusable.
    #[error("histogram highest value {highest_ns} ns must be >= 1000 ns")]
    Histogram {
        /// The rejected bound, ns.
        highest_ns: u64,
    },
}

/// Shortest loop period: 10 kHz.
pub const MIN_PERIOD_NS: u64 = 100_000;
/// Longest loop period: 10 s.
pub const MAX_PERIOD_NS: u64 = 10_000_000_000;

/// What happened at one wake-up.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Wake {
    /// The absolute deadline this cycle belongs to.
    pub deadline_ns: u64,
    /// When the thread actually ran.
    pub woke_ns: u64,
    /// `woke_ns - deadline_ns` (0 if early, which `TIMER_ABSTIME` never is).
    pub lateness_ns: u64,
    /// Whole periods that passed without a cycle before this wake-up.
    pub missed: u64,
}

/// Deadline bookkeeping of a fixed-rate loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Schedule {
    period_ns: u64,
    next_ns: u64,
    cycles: u64,
    overruns: u64,
    missed: u64,
}

impl Schedule {
    /// First deadline at `first_deadline_ns`.
    pub fn new(period_ns: u64, first_deadline_ns: u64) -> Result<Self, TimingError> {
        if !(MIN_PERIOD_NS..=MAX_PERIOD_NS).contains(&period_ns) {
            return Err(TimingError::Period { period_ns });
        }
        Ok(Self {
            period_ns,
            next_ns: first_deadline_ns,
            cycles: 0,
            overruns: 0,
            missed: 0,
        })
    }

    /// Loop period, ns.
    pub fn period_ns(&self) -> u64 {
        self.period_ns
    }

    /// The deadline to sleep until.
    pub fn next_deadline_ns(&self) -> u64 {
        self.next_ns
    }

    /// Cycles started.
    pub fn cycles(&self) -> u64 {
        self.cycles
    }

    /// Cycles that finished after the next cycle's deadline.
    pub fn overruns(&self) -> u64 {
        self.overruns
    }

    /// Periods skipped.
    pub fn missed_periods(&self) -> u64 {
        self.missed
    }

    /// The thread woke at `now_ns` for the pending deadline: account for it and move the
    /// deadline on. If `now` is past further deadlines, those periods are skipped
    /// (counted in `missed`) and the next deadline stays on the original phase.
    pub fn woke(&mut self, now_ns: u64) -> Wake {
        let deadline = self.next_ns;
        let lateness = now_ns.saturating_sub(deadline);
        let missed = lateness / self.period_ns;
        self.next_ns = deadline + (missed + 1) * self.period_ns;
        self.cycles += 1;
        self.missed += missed;
        Wake {
            deadline_ns: deadline,
            woke_ns: now_ns,
            lateness_ns: lateness,
            missed,
        }
    }

    /// The cycle's work ended at `now_ns`; returns true (and counts an overrun) if that
    /// is after the next deadline.
    pub fn finished(&mut self, now_ns: u64) -> bool {
        let over = now_ns > self.next_ns;
        if over {
            self.overruns += 1;
        }
        over
    }
}

/// Sleep until the absolute CLOCK_MONOTONIC time `deadline_ns` (`clock_nanosleep` with
/// `TIMER_ABSTIME`, restarted on `EINTR` so a signal cannot shorten a period).
pub fn sleep_until(deadline_ns: u64) {
    let ts = libc::timespec {
        tv_sec: (deadline_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (deadline_ns % 1_000_000_000) as libc::c_long,
    };
    loop {
        // SAFETY: `ts` is a valid timespec; the remainder pointer may be null with
        // TIMER_ABSTIME.
        let rc = unsafe {
            libc::clock_nanosleep(
                libc::CLOCK_MONOTONIC,
                libc::TIMER_ABSTIME,
                &ts,
                core::ptr::null_mut(),
            )
        };
        if rc != libc::EINTR {
            return;
        }
    }
}

/// [`Schedule`] plus the sleep.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PeriodicTimer {
    schedule: Schedule,
}

impl PeriodicTimer {
    /// A timer whose first deadline is one period from now.
    pub fn start(period_ns: u64) -> Result<Self, TimingError> {
        let now = fieldctl_ipc::time::monotonic_ns();
        Ok(Self {
            schedule: Schedule::new(period_ns, now + period_ns)?,
        })
    }

    /// Sleep until the next deadline and account for the wake-up.
    pub fn wait(&mut self) -> Wake {
        sleep_until(self.schedule.next_deadline_ns());
        self.schedule.woke(fieldctl_ipc::time::monotonic_ns())
    }

    /// Mark the end of the cycle's work (see [`Schedule::finished`]).
    pub fn finished(&mut self, now_ns: u64) -> bool {
        self.schedule.finished(now_ns)
    }

    /// The bookkeeping.
    pub fn schedule(&self) -> &Schedule {
        &self.schedule
    }
}

/// A preallocated, fixed-range histogram of nanosecond values. It never resizes:
/// values above the range are clamped to the highest trackable value and counted in
/// `saturated`, so recording never allocates and never fails.
#[derive(Debug, Clone)]
pub struct LatencyHistogram {
    kind: HistogramKind,
    hist: Histogram<u64>,
    saturated: u64,
}

impl LatencyHistogram {
    /// Range 1 ns ..= `highest_ns`, 3 significant digits.
    pub fn new(kind: HistogramKind, highest_ns: u64) -> Result<Self, TimingError> {
        if highest_ns < 1000 {
            return Err(TimingError::Histogram { highest_ns });
        }
        let mut hist = Histogram::new_with_bounds(1, highest_ns, 3)
            .map_err(|_| TimingError::Histogram { highest_ns })?;
        hist.auto(false);
        Ok(Self {
            kind,
            hist,
            saturated: 0,
        })
    }

    /// Which quantity this histogram holds.
    pub fn kind(&self) -> HistogramKind {
        self.kind
    }

    fn clamp(&mut self, v: u64) -> u64 {
        let high = self.hist.high();
        if v > high {
            self.saturated += 1;
            high
        } else {
            v.max(1)
        }
    }

    /// Record one value.
    pub fn record(&mut self, value_ns: u64) {
        let v = self.clamp(value_ns);
        // In range by construction, so this cannot fail.
        let _ = self.hist.record(v);
    }

    /// Record a value of a periodic activity with coordinated-omission correction: a
    /// value above `interval_ns` also records the values the skipped activations would
    /// have seen (`value - interval`, `value - 2 interval`, ... down to `interval`).
    /// Bounded: at most `highest / interval` extra records.
    pub fn record_periodic(&mut self, value_ns: u64, interval_ns: u64) {
        let v = self.clamp(value_ns);
        let _ = self.hist.record_correct(v, interval_ns);
    }

    /// Values recorded (including coordinated-omission fill-ins).
    pub fn len(&self) -> u64 {
        self.hist.len()
    }

    /// True if nothing was recorded.
    pub fn is_empty(&self) -> bool {
        self.hist.is_empty()
    }

    /// Values clamped to the range.
    pub fn saturated(&self) -> u64 {
        self.saturated
    }

    /// The underlying histogram.
    pub fn histogram(&self) -> &Histogram<u64> {
        &self.hist
    }

    /// Forget all values (keeps the allocation).
    pub fn reset(&mut self) {
        self.hist.reset();
        self.saturated = 0;
    }

    /// Add another histogram of the same range (for totals across intervals).
    pub fn add(&mut self, other: &LatencyHistogram) {
        let _ = self.hist.add(&other.hist);
        self.saturated += other.saturated;
    }

    /// Percentile summary for a [`fieldctl_ipc::LatencySnapshot`].
    pub fn summary(&self) -> HistogramSummary {
        let h = &self.hist;
        let empty = h.is_empty();
        let q = |x: f64| if empty { 0 } else { h.value_at_quantile(x) };
        HistogramSummary {
            count: h.len(),
            min_ns: if empty { 0 } else { h.min() },
            p50_ns: q(0.5),
            p90_ns: q(0.9),
            p99_ns: q(0.99),
            p999_ns: q(0.999),
            max_ns: if empty { 0 } else { h.max() },
            mean_ns: if empty { 0 } else { h.mean() as u64 },
            saturated: self.saturated,
            kind: self.kind.code(),
            _reserved: [0; 7],
        }
    }

    /// HdrHistogram percentile distribution text (the `.hgrm` format,
    /// `fieldctl_histio::hgrm`), values in microseconds.
    pub fn percentile_text(&self) -> String {
        let title = format!("{} (us); saturated: {}", self.kind.as_str(), self.saturated);
        fieldctl_histio::hgrm(Some(&title), &self.hist, 1000.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    #[test]
    fn on_time_wakeups_advance_one_period() {
        let mut s = Schedule::new(10 * MS, 100 * MS).unwrap();
        let w = s.woke(100 * MS + 20_000);
        assert_eq!(w.lateness_ns, 20_000);
        assert_eq!(w.missed, 0);
        assert_eq!(s.next_deadline_ns(), 110 * MS);
        assert!(!s.finished(101 * MS));
        assert_eq!((s.cycles(), s.overruns(), s.missed_periods()), (1, 0, 0));
    }

    #[test]
    fn late_wakeup_skips_whole_periods_and_keeps_phase() {
        let mut s = Schedule::new(10 * MS, 100 * MS).unwrap();
        // woke 35 ms late: deadlines 110, 120, 130 passed -> 3 missed, next at 140.
        let w = s.woke(135 * MS);
        assert_eq!(w.missed, 3);
        assert_eq!(w.lateness_ns, 35 * MS);
        assert_eq!(s.next_deadline_ns(), 140 * MS);
        assert_eq!(s.missed_periods(), 3);
        // phase is kept: next deadline is still on the 10 ms grid of the start
        assert_eq!((s.next_deadline_ns() - 100 * MS) % (10 * MS), 0);
    }

    #[test]
    fn overrun_is_work_ending_after_next_deadline() {
        let mut s = Schedule::new(10 * MS, 0).unwrap();
        s.woke(0);
        assert!(s.finished(10 * MS + 1));
        assert_eq!(s.overruns(), 1);
        s.woke(10 * MS + 1);
        assert!(!s.finished(12 * MS));
        assert_eq!(s.overruns(), 1);
    }

    #[test]
    fn bad_period_is_refused() {
        assert!(matches!(
            Schedule::new(10, 0),
            Err(TimingError::Period { period_ns: 10 })
        ));
        assert!(Schedule::new(MAX_PERIOD_NS + 1, 0).is_err());
    }

    #[test]
    fn real_timer_sleeps_to_absolute_deadlines() {
        let mut t = PeriodicTimer::start(2 * MS).unwrap();
        let first = t.schedule().next_deadline_ns();
        for _ in 0..5 {
            let w = t.wait();
            assert!(w.woke_ns >= w.deadline_ns, "woke before its deadline");
            assert_eq!((w.deadline_ns - first) % (2 * MS), 0);
        }
        assert_eq!(t.schedule().cycles(), 5);
    }

    #[test]
    fn histogram_clamps_counts_saturation_and_corrects_omission() {
        let mut h = LatencyHistogram::new(HistogramKind::WakeLateness, 10 * MS).unwrap();
        h.record(5_000);
        h.record(50 * MS);
        assert_eq!(h.saturated(), 1);
        assert_eq!(h.len(), 2);
        assert!(h.histogram().max() >= 10 * MS - 10 * MS / 1000);
        h.reset();
        // a 5 ms stall of a 1 ms loop: 5 ms + fill-ins 4, 3, 2, 1 ms
        h.record_periodic(5 * MS, MS);
        assert_eq!(h.len(), 5);
        let s = h.summary();
        assert_eq!(s.kind, HistogramKind::WakeLateness.code());
        assert!(s.p50_ns >= 3 * MS - 3 * MS / 100 && s.p50_ns <= 3 * MS + 3 * MS / 100);
        assert!(h.percentile_text().contains("Total count"));
        assert!(LatencyHistogram::new(HistogramKind::StepCompute, 10).is_err());
    }
}
