//! Bounded recording of a run: the statistics stream (see [`crate::report::Stats`]),
//! the CSV is written row by row as the run goes, and only a decimated, bounded copy of
//! the time series is kept (for the SVG plot and for tests that look at the last row).
//!
//! Memory does not grow with the run length: a [`Decimated`] buffer keeps at most
//! `cap` rows; when it fills it drops every other row and doubles its stride, so the
//! kept rows stay evenly spread over the whole run. The last row offered is always
//! kept (see [`Decimated::into_vec`]).

use std::io::{self, Write};
use std::time::{Duration, Instant};

/// Rows kept for the plot by default.
pub const DEFAULT_PLOT_ROWS: usize = 4096;

/// At most `cap` rows, evenly spaced over everything offered.
#[derive(Debug, Clone)]
pub struct Decimated<T> {
    cap: usize,
    stride: u64,
    offered: u64,
    items: Vec<T>,
    last: Option<T>,
}

impl<T: Clone> Decimated<T> {
    /// A buffer of at most `cap` rows (at least 2; rounded up to even so the kept
    /// rows stay on one stride).
    pub fn new(cap: usize) -> Self {
        let cap = cap.clamp(2, usize::MAX / 2).next_multiple_of(2);
        Self {
            cap,
            stride: 1,
            offered: 0,
            items: Vec::new(),
            last: None,
        }
    }

    /// Offer one row; it is kept if it falls on the current stride.
    pub fn push(&mut self, item: T) {
        if self.offered.is_multiple_of(self.stride) {
            self.items.push(item);
            self.last = None;
            if self.items.len() >= self.cap {
                // Keep rows 0, 2, 4, ... (offered indices 0, 2s, 4s, ...).
                let mut k = 0;
                self.items.retain(|_| {
                    k += 1;
                    (k - 1) % 2 == 0
                });
                self.stride *= 2;
            }
        } else {
            self.last = Some(item);
        }
        self.offered += 1;
    }

    /// Rows offered so far.
    pub fn offered(&self) -> u64 {
        self.offered
    }

    /// Rows held now (never more than the cap, plus the held last row).
    pub fn retained(&self) -> usize {
        self.items.len() + usize::from(self.last.is_some())
    }

    /// Current stride (1 until the buffer first filled).
    pub fn stride(&self) -> u64 {
        self.stride
    }

    /// The kept rows in order, the last row offered at the end.
    pub fn into_vec(mut self) -> Vec<T> {
        if let Some(l) = self.last.take() {
            self.items.push(l);
        }
        self.items
    }
}

/// Where a run's rows go besides the bounded plot buffer.
pub struct Sinks<'a> {
    /// CSV rows (no header: the caller writes it), written as the run goes.
    pub csv: Option<&'a mut dyn Write>,
    /// Progress lines on stderr every `progress_every` of wall time (`None`: quiet).
    pub progress_every: Option<Duration>,
    /// Rows kept for the plot.
    pub plot_rows: usize,
}

impl Default for Sinks<'_> {
    fn default() -> Self {
        Self {
            csv: None,
            progress_every: None,
            plot_rows: DEFAULT_PLOT_ROWS,
        }
    }
}

/// Rows of one run: every row to the CSV (if any), a bounded copy kept.
pub struct Recorder<'a, T> {
    csv: Option<&'a mut dyn Write>,
    plot: Decimated<T>,
    rows: u64,
    error: Option<io::Error>,
}

impl<'a, T: Clone> Recorder<'a, T> {
    pub fn new(csv: Option<&'a mut dyn Write>, plot_rows: usize) -> Self {
        Self {
            csv,
            plot: Decimated::new(plot_rows),
            rows: 0,
            error: None,
        }
    }

    /// Record one row: `fmt` writes its CSV line (only called with a CSV sink).
    pub fn record(&mut self, row: T, fmt: impl FnOnce(&T, &mut dyn Write) -> io::Result<()>) {
        self.rows += 1;
        if self.error.is_none()
            && let Some(w) = self.csv.as_deref_mut()
            && let Err(e) = fmt(&row, w)
        {
            self.error = Some(e);
        }
        self.plot.push(row);
    }

    /// Rows recorded (= CSV rows written).
    pub fn rows(&self) -> u64 {
        self.rows
    }

    /// Rows held in memory now.
    pub fn retained(&self) -> usize {
        self.plot.retained()
    }

    /// The bounded series, and the first CSV write error if any.
    pub fn finish(mut self) -> (Vec<T>, Option<io::Error>) {
        if self.error.is_none()
            && let Some(w) = self.csv.as_deref_mut()
            && let Err(e) = w.flush()
        {
            self.error = Some(e);
        }
        (self.plot.into_vec(), self.error)
    }
}

/// Progress lines on stderr for long runs: at most one per `every` of wall time.
pub struct Progress {
    every: Option<Duration>,
    start: Instant,
    next: Duration,
    calls: u32,
}

impl Progress {
    pub fn new(every: Option<Duration>) -> Self {
        Self {
            every,
            start: Instant::now(),
            next: every.unwrap_or_default(),
            calls: 0,
        }
    }

    /// Call every plant step; prints `line()` when the interval has passed (the clock
    /// is read every 1024 calls).
    pub fn tick(&mut self, sim_t: f64, line: impl FnOnce() -> String) {
        let Some(every) = self.every else { return };
        self.calls = self.calls.wrapping_add(1);
        if !self.calls.is_multiple_of(1024) {
            return;
        }
        let wall = self.start.elapsed();
        if wall >= self.next {
            self.next = wall + every;
            let rate = sim_t / wall.as_secs_f64().max(1e-9);
            eprintln!(
                "fieldsim: {}, t = {:.0} s simulated, {:.0} s wall, {:.0}x real time",
                line(),
                sim_t,
                wall.as_secs_f64(),
                rate
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decimation_keeps_at_most_cap_rows_spread_over_the_run() {
        let mut d = Decimated::new(100);
        for i in 0..1_000_000u64 {
            d.push(i);
            assert!(d.retained() <= 101);
        }
        assert_eq!(d.offered(), 1_000_000);
        let v = d.into_vec();
        assert!(v.len() <= 101 && v.len() >= 50, "{}", v.len());
        assert_eq!(v[0], 0);
        assert_eq!(*v.last().unwrap(), 999_999);
        // evenly spaced (one stride) up to the appended last row
        let s = v[1] - v[0];
        assert!(v[..v.len() - 1].windows(2).all(|w| w[1] - w[0] == s));
        assert!(v[v.len() - 2] + s > 999_999 - s);
    }

    #[test]
    fn short_series_are_kept_whole() {
        let mut d = Decimated::new(100);
        for i in 0..99u64 {
            d.push(i);
        }
        assert_eq!(d.into_vec(), (0..99).collect::<Vec<_>>());
    }

    #[test]
    fn recorder_writes_every_row() {
        let mut out = Vec::new();
        let mut r = Recorder::new(Some(&mut out), 8);
        for i in 0..1000u32 {
            r.record(i, |i, w| writeln!(w, "{i}"));
        }
        assert_eq!(r.rows(), 1000);
        assert!(r.retained() <= 9);
        let (kept, err) = r.finish();
        assert!(err.is_none());
        assert!(kept.len() <= 9);
        let text = String::from_utf8(out).unwrap();
        assert_eq!(text.lines().count(), 1000);
        assert_eq!(text.lines().last(), Some("999"));
    }
}
