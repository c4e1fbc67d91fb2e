//! Rate limits for repeated warnings and a windowed failure ratio, sans-IO (time in
//! CLOCK_MONOTONIC ns passed in). No allocation; one per cause.

/// The first occurrence is logged at once; later ones within `period_ns` are counted
/// and summarised by the first occurrence after the period ("N more since").
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Throttle {
    period_ns: u64,
    next_ns: u64,
    suppressed: u64,
    total: u64,
}

/// What to do with one occurrence.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Say {
    /// Log it; `suppressed` occurrences were not logged since the last line.
    Log { suppressed: u64 },
    /// Count it only.
    Quiet,
}

impl Throttle {
    pub const fn new(period_ns: u64) -> Self {
        Self {
            period_ns,
            next_ns: 0,
            suppressed: 0,
            total: 0,
        }
    }

    /// One occurrence at `now_ns`.
    pub fn hit(&mut self, now_ns: u64) -> Say {
        self.total += 1;
        if now_ns >= self.next_ns {
            self.next_ns = now_ns.saturating_add(self.period_ns);
            let suppressed = std::mem::take(&mut self.suppressed);
            Say::Log { suppressed }
        } else {
            self.suppressed += 1;
            Say::Quiet
        }
    }

    /// Every occurrence so far.
    pub fn total(&self) -> u64 {
        self.total
    }
}

/// Failed share of transactions over fixed windows: `bad()` while the last complete
/// window, or the current one once it has `min_count` transactions, exceeded
/// `fraction`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ratio {
    window_ns: u64,
    fraction: f64,
    min_count: u64,
    start_ns: u64,
    total: u64,
    failed: u64,
    last_bad: bool,
}

impl Ratio {
    pub const fn new(window_ns: u64, fraction: f64, min_count: u64) -> Self {
        Self {
            window_ns,
            fraction,
            min_count,
            start_ns: 0,
            total: 0,
            failed: 0,
            last_bad: false,
        }
    }

    fn roll(&mut self, now_ns: u64) {
        if self.start_ns == 0 {
            self.start_ns = now_ns.max(1);
        }
        if now_ns.saturating_sub(self.start_ns) >= self.window_ns {
            self.last_bad = self.over();
            self.start_ns = now_ns.max(1);
            self.total = 0;
            self.failed = 0;
        }
    }

    fn over(&self) -> bool {
        self.total > 0 && self.failed as f64 > self.fraction * self.total as f64
    }

    /// One transaction at `now_ns`, `failed` or not.
    pub fn record(&mut self, now_ns: u64, failed: bool) {
        self.roll(now_ns);
        self.total += 1;
        self.failed += u64::from(failed);
    }

    /// Whether the share is above the fraction (see the type).
    pub fn bad(&self, now_ns: u64) -> bool {
        if self.start_ns != 0 && now_ns.saturating_sub(self.start_ns) >= self.window_ns {
            // the current window is complete: it decides
            return self.over();
        }
        self.last_bad || (self.total >= self.min_count && self.over())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const S: u64 = 1_000_000_000;

    #[test]
    fn first_then_one_summary_per_period() {
        let mut t = Throttle::new(10 * S);
        assert_eq!(t.hit(S), Say::Log { suppressed: 0 });
        for k in 0..49 {
            assert_eq!(t.hit(S + k * S / 5), Say::Quiet);
        }
        assert_eq!(t.hit(11 * S), Say::Log { suppressed: 49 });
        assert_eq!(t.hit(11 * S + 1), Say::Quiet);
        assert_eq!(t.total(), 52);
    }

    #[test]
    fn ratio_over_a_window() {
        let mut r = Ratio::new(5 * S, 0.1, 20);
        for k in 0..100 {
            r.record(S + k * S / 100, k % 20 == 0); // 5 %
        }
        assert!(!r.bad(2 * S));
        let mut r = Ratio::new(5 * S, 0.1, 20);
        for k in 0..10 {
            r.record(S + k, true);
        }
        assert!(!r.bad(S + 20), "too few yet");
        for k in 0..20 {
            r.record(S + 100 + k, k % 2 == 0);
        }
        assert!(r.bad(S + 200), "20 of 30 failed");
        // the bad window holds for the next one, then clears
        for k in 0..100 {
            r.record(7 * S + k, false);
        }
        assert!(r.bad(7 * S + 200));
        r.record(13 * S, false);
        assert!(!r.bad(13 * S + 1));
    }
}
