//! Health from what a bridge really delivers, not from whether its link is up.
//!
//! A bridge whose receiver sends 50 epochs and which publishes one is not healthy,
//! nor is a Modbus bridge whose drives answer with exception replies. [`DropWindow`]
//! watches two cumulative counters, what the device offered (messages, requests) and
//! what the bridge had to drop or the device refused, over a sliding window, and says
//! `degraded` while the dropped share is above a fraction. [`Throttle`] keeps the
//! log of such events to the first one and then one line per period with a count of
//! what it held back. The rtk-bridge (late messages), the vfd-bridge (failed and
//! refused Modbus transactions) and the can-bridge use them.
//!
//! Sans-IO: times are CLOCK_MONOTONIC nanoseconds passed in; nothing here reads a
//! clock or allocates.

/// Samples kept: one per heartbeat (≥ 20 ms), so a 5 s window fits with room.
const SAMPLES: usize = 512;

/// Default window of [`DropWindow`], ns (5 s).
pub const DROP_WINDOW_NS: u64 = 5_000_000_000;
/// Default dropped share above which a bridge is degraded (5 %).
pub const DROP_FRACTION: f64 = 0.05;
/// Drops in the window below this never degrade (one late message is noise).
pub const DROP_MIN: u64 = 3;

/// What the window holds now.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Delivery {
    /// Offered in the window.
    pub offered: u64,
    /// Dropped or refused in the window.
    pub dropped: u64,
    /// `dropped ≥ min_drops` and `dropped > fraction · offered`.
    pub degraded: bool,
}

impl Delivery {
    /// Dropped share of the window, 0 when nothing was offered.
    pub fn fraction(&self) -> f64 {
        if self.offered == 0 {
            0.0
        } else {
            self.dropped as f64 / self.offered as f64
        }
    }
}

/// Sliding window over cumulative (offered, dropped) counters.
#[derive(Debug, Clone)]
pub struct DropWindow {
    window_ns: u64,
    fraction: f64,
    min_drops: u64,
    samples: heapless::Deque<(u64, u64, u64), SAMPLES>,
}

impl Default for DropWindow {
    fn default() -> Self {
        Self::new(DROP_WINDOW_NS, DROP_FRACTION, DROP_MIN)
    }
}

impl DropWindow {
    /// `fraction` is clamped to [0, 1]; a zero window is one sample wide.
    pub fn new(window_ns: u64, fraction: f64, min_drops: u64) -> Self {
        let fraction = if fraction.is_finite() {
            fraction.clamp(0.0, 1.0)
        } else {
            DROP_FRACTION
        };
        Self {
            window_ns,
            fraction,
            min_drops,
            samples: heapless::Deque::new(),
        }
    }

    /// Take the cumulative counters at `now_ns` and return the window's figures.
    /// Counters that go back (a restarted device, a reset) restart the window.
    pub fn observe(&mut self, now_ns: u64, offered_total: u64, dropped_total: u64) -> Delivery {
        if let Some(&(t, o, d)) = self.samples.back()
            && (now_ns < t || offered_total < o || dropped_total < d)
        {
            self.samples.clear();
        }
        if self.samples.is_full() {
            let _ = self.samples.pop_front();
        }
        let _ = self
            .samples
            .push_back((now_ns, offered_total, dropped_total));
        // keep one sample at or before the window's start as the base
        while self.samples.len() > 2 {
            let second = self.samples.iter().nth(1).map_or(0, |s| s.0);
            if now_ns.saturating_sub(second) >= self.window_ns {
                let _ = self.samples.pop_front();
            } else {
                break;
            }
        }
        let (_, o0, d0) =
            self.samples
                .front()
                .copied()
                .unwrap_or((now_ns, offered_total, dropped_total));
        let offered = offered_total - o0;
        let dropped = dropped_total - d0;
        Delivery {
            offered,
            dropped,
            degraded: dropped >= self.min_drops && dropped as f64 > self.fraction * offered as f64,
        }
    }
}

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
            let suppressed = core::mem::take(&mut self.suppressed);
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

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    #[test]
    fn two_percent_delivered_is_degraded_and_recovers_after_the_window() {
        let mut w = DropWindow::default();
        // 20 messages/s offered, 98 % dropped, heartbeats every 50 ms
        let (mut o, mut d) = (0, 0);
        let mut last = Delivery::default();
        for k in 0..100u64 {
            o += 1;
            d += u64::from(k % 50 != 0);
            last = w.observe(k * 50 * MS, o, d);
        }
        assert!(last.degraded, "{last:?}");
        assert!(last.fraction() > 0.9, "{last:?}");
        // then everything is delivered: degraded until the drops leave the window
        let mut cleared_at = None;
        for k in 100..300u64 {
            o += 1;
            let now = k * 50 * MS;
            if !w.observe(now, o, d).degraded && cleared_at.is_none() {
                cleared_at = Some(now);
            }
        }
        let t = cleared_at.expect("recovers");
        assert!(t > 5_000 * MS && t <= 10_000 * MS, "{t}");
    }

    #[test]
    fn a_few_late_messages_are_not_degraded() {
        let mut w = DropWindow::default();
        let mut d = Delivery::default();
        for k in 0..100u64 {
            // 2 drops in 100 messages: under both the fraction and the minimum
            d = w.observe(k * 50 * MS, k, u64::from(k > 40) + u64::from(k > 80));
        }
        assert_eq!(d.dropped, 2);
        assert!(!d.degraded);
        // 3 drops in a quiet window (few offered) is degraded
        let mut w = DropWindow::default();
        w.observe(0, 0, 0);
        assert!(w.observe(100 * MS, 10, 3).degraded);
    }

    #[test]
    fn counters_that_go_back_restart_the_window() {
        let mut w = DropWindow::default();
        w.observe(0, 100, 50);
        assert!(w.observe(100 * MS, 200, 90).degraded);
        let d = w.observe(200 * MS, 5, 0);
        assert_eq!((d.offered, d.dropped, d.degraded), (0, 0, false));
    }

    #[test]
    fn first_then_one_summary_per_period() {
        const S: u64 = 1_000_000_000;
        let mut t = Throttle::new(10 * S);
        assert_eq!(t.hit(S), Say::Log { suppressed: 0 });
        for k in 0..49 {
            assert_eq!(t.hit(S + k * S / 5), Say::Quiet);
        }
        assert_eq!(t.hit(11 * S), Say::Log { suppressed: 49 });
        assert_eq!(t.hit(11 * S + 1), Say::Quiet);
        assert_eq!(t.total(), 52);
    }
}
