//! The kernel's latency histograms and their lock-free handoff to a non-RT thread.
//!
//! Two preallocated [`HistSet`]s: the loop records into the *active* one, the reporter
//! thread owns the other. To take an interval the reporter resets its set, raises
//! `request`; the loop, at the top of its next cycle, flips `active` and clears
//! `request` (two atomic stores, never a wait). The reporter then reads the set the
//! loop just left. Neither side ever touches the other's set, so no mutex exists that
//! the loop could block on. Values are nanoseconds of CLOCK_MONOTONIC.

use core::cell::UnsafeCell;
use core::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::time::Duration;

use fieldctl_ipc::msg::{HistogramKind, LatencySnapshot, MAX_HISTOGRAMS, Role};

use crate::timing::{LatencyHistogram, TimingError};

/// The histograms the kernel records, in snapshot order: the loop's own timing, then
/// the budget end to end (epoch -> acknowledgement) and its stages (docs/latency.md).
pub const KINDS: [HistogramKind; N_KINDS] = [
    HistogramKind::WakeLateness,
    HistogramKind::StepCompute,
    HistogramKind::SampleAge,
    HistogramKind::SensorToActuator,
    HistogramKind::StageLink,
    HistogramKind::StageBridge,
    HistogramKind::StageIpcWait,
    HistogramKind::StageBus,
];
/// Histograms per set.
pub const N_KINDS: usize = 8;
const _: () = assert!(N_KINDS <= MAX_HISTOGRAMS);

/// `.hlog` tags, in [`KINDS`] order.
pub const TAGS: [&str; N_KINDS] = [
    "wake_lateness",
    "step_compute",
    "sample_age",
    "sensor_to_actuator",
    "stage_link",
    "stage_bridge",
    "stage_ipc_wait",
    "stage_bus",
];

/// Index of a kind in [`KINDS`].
pub const WAKE: usize = 0;
pub const STEP: usize = 1;
pub const AGE: usize = 2;
pub const S2A: usize = 3;
pub const LINK: usize = 4;
pub const BRIDGE: usize = 5;
pub const IPC_WAIT: usize = 6;
pub const BUS: usize = 7;

/// One interval's histograms.
#[derive(Debug, Clone)]
pub struct HistSet {
    pub hists: [LatencyHistogram; N_KINDS],
    /// When the loop started recording into this set.
    pub start_ns: u64,
}

impl HistSet {
    /// Preallocate the histograms, range 1 ns ..= `highest_ns`.
    pub fn new(highest_ns: u64) -> Result<Self, TimingError> {
        let mut hists = Vec::with_capacity(N_KINDS);
        for kind in KINDS {
            hists.push(LatencyHistogram::new(kind, highest_ns)?);
        }
        let hists: [LatencyHistogram; N_KINDS] = hists
            .try_into()
            .unwrap_or_else(|_| unreachable!("one histogram per kind"));
        Ok(Self { hists, start_ns: 0 })
    }

    fn reset(&mut self) {
        for h in &mut self.hists {
            h.reset();
        }
    }

    /// Add `other` into `self`.
    pub fn add(&mut self, other: &HistSet) {
        for (a, b) in self.hists.iter_mut().zip(other.hists.iter()) {
            a.add(b);
        }
    }
}

/// Loop counters shared with the reporter (written by the loop, relaxed).
#[derive(Debug, Default)]
pub struct Counters {
    pub cycles: AtomicU64,
    pub overruns: AtomicU64,
    pub missed: AtomicU64,
    /// Allocations counted on the loop thread in steady state (see `alloc`).
    pub loop_allocs: AtomicU64,
    /// Steady-state cycles over which `loop_allocs` was counted.
    pub counted_cycles: AtomicU64,
}

/// The double buffer.
pub struct Handoff {
    bufs: [UnsafeCell<HistSet>; 2],
    active: AtomicUsize,
    request: AtomicBool,
    flip_ns: AtomicU64,
    pub counters: Counters,
}

// SAFETY: `bufs[active]` is only accessed by the loop side, `bufs[1 - active]` only by
// the reporter side, and ownership moves only through the request/active protocol
// (Release stores, Acquire loads). Each side is a single handle that is not Clone.
unsafe impl Sync for Handoff {}

impl Handoff {
    /// Two preallocated sets.
    pub fn new(highest_ns: u64, now_ns: u64) -> Result<Self, TimingError> {
        let mut a = HistSet::new(highest_ns)?;
        a.start_ns = now_ns;
        let b = HistSet::new(highest_ns)?;
        Ok(Self {
            bufs: [UnsafeCell::new(a), UnsafeCell::new(b)],
            active: AtomicUsize::new(0),
            request: AtomicBool::new(false),
            flip_ns: AtomicU64::new(now_ns),
            counters: Counters::default(),
        })
    }
}

/// The loop's handle (exactly one).
pub struct LoopSide<'a> {
    h: &'a Handoff,
}

/// The reporter's handle (exactly one).
pub struct ReaderSide<'a> {
    h: &'a Handoff,
    /// A request was raised and not yet collected.
    pending: bool,
}

/// Split a handoff into its two handles. Call once.
pub fn split(h: &Handoff) -> (LoopSide<'_>, ReaderSide<'_>) {
    (LoopSide { h }, ReaderSide { h, pending: false })
}

impl LoopSide<'_> {
    /// Top of a cycle: hand the active set over if the reporter asked. Wait-free.
    #[inline]
    pub fn poll(&mut self, now_ns: u64) {
        if self.h.request.load(Ordering::Acquire) {
            let next = 1 - self.h.active.load(Ordering::Relaxed);
            // SAFETY: the reporter reset `next` before raising the request and does not
            // touch it again until it sees the request cleared; we own it from here.
            unsafe { (*self.h.bufs[next].get()).start_ns = now_ns };
            self.h.flip_ns.store(now_ns, Ordering::Relaxed);
            self.h.active.store(next, Ordering::Release);
            self.h.request.store(false, Ordering::Release);
        }
    }

    /// The set to record into.
    #[inline]
    pub fn set(&mut self) -> &mut HistSet {
        let i = self.h.active.load(Ordering::Relaxed);
        // SAFETY: `bufs[active]` belongs to the loop side, of which only this handle
        // exists, and `&mut self` makes the borrow unique.
        unsafe { &mut *self.h.bufs[i].get() }
    }

    /// The shared counters.
    pub fn counters(&self) -> &Counters {
        &self.h.counters
    }
}

impl<'a> ReaderSide<'a> {
    /// Ask the loop for its interval and wait (sleeping, up to `timeout`) for the
    /// flip. Returns the finished interval and its end time, or `None` if the loop did
    /// not flip in time (the request stays pending; a later call collects it).
    pub fn take(&mut self, timeout: Duration) -> Option<(&HistSet, u64)> {
        if !self.pending {
            let mine = 1 - self.h.active.load(Ordering::Acquire);
            // SAFETY: no request outstanding, so `mine` is the reporter's set.
            unsafe { (*self.h.bufs[mine].get()).reset() };
            self.h.request.store(true, Ordering::Release);
            self.pending = true;
        }
        let t0 = std::time::Instant::now();
        while self.h.request.load(Ordering::Acquire) {
            if t0.elapsed() > timeout {
                return None;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        self.pending = false;
        let mine = 1 - self.h.active.load(Ordering::Acquire);
        // SAFETY: the loop flipped away from `mine`; it is ours until the next request.
        Some((
            unsafe { &*self.h.bufs[mine].get() },
            self.h.flip_ns.load(Ordering::Relaxed),
        ))
    }

    /// After the loop has exited for good: the set it was recording into.
    ///
    /// # Safety
    /// The loop side must no longer run (its thread finished or it will never call
    /// `poll`/`set` again).
    pub unsafe fn final_active(&mut self) -> &HistSet {
        let i = self.h.active.load(Ordering::Acquire);
        // SAFETY: per the caller's contract nobody else touches it.
        unsafe { &*self.h.bufs[i].get() }
    }

    /// The shared counters.
    pub fn counters(&self) -> &'a Counters {
        &self.h.counters
    }
}

/// A [`LatencySnapshot`] of one interval.
pub fn snapshot(set: &HistSet, end_ns: u64, seq: u64, counters: &Counters) -> LatencySnapshot {
    let mut s = LatencySnapshot {
        seq,
        mono_ns: end_ns,
        interval_start_mono_ns: set.start_ns,
        total_cycles: counters.cycles.load(Ordering::Relaxed),
        total_overruns: counters.overruns.load(Ordering::Relaxed),
        total_missed_periods: counters.missed.load(Ordering::Relaxed),
        role: Role::Kernel.code(),
        count: KINDS.len() as u8,
        ..Default::default()
    };
    for (i, h) in set.hists.iter().enumerate().take(MAX_HISTOGRAMS) {
        s.hists[i] = h.summary();
    }
    s
}

/// The `.hgrm` text: one percentile distribution per histogram, plus loop totals.
pub fn hgrm_text(total: &HistSet, counters: &Counters, period_ns: u64) -> String {
    let mut s = format!(
        "# fieldctl-kernel latency histograms, values in microseconds\n\
         # period_ns: {period_ns}; cycles: {}; overruns: {}; missed_periods: {}; \
         loop_allocations: {} over {} steady-state cycles\n\n",
        counters.cycles.load(Ordering::Relaxed),
        counters.overruns.load(Ordering::Relaxed),
        counters.missed.load(Ordering::Relaxed),
        counters.loop_allocs.load(Ordering::Relaxed),
        counters.counted_cycles.load(Ordering::Relaxed),
    );
    s.push_str("# summary (us): kind count p50 p90 p99 p99.9 max saturated\n");
    for h in &total.hists {
        let m = h.summary();
        let us = |v: u64| v as f64 / 1000.0;
        s.push_str(&format!(
            "# {} {} {:.1} {:.1} {:.1} {:.1} {:.1} {}\n",
            h.kind().as_str(),
            m.count,
            us(m.p50_ns),
            us(m.p90_ns),
            us(m.p99_ns),
            us(m.p999_ns),
            us(m.max_ns),
            m.saturated
        ));
    }
    s.push('\n');
    for h in &total.hists {
        s.push_str(&h.percentile_text());
        s.push('\n');
    }
    s
}

/// Resident and peak resident memory of this process, KiB (`VmRSS`, `VmHWM`).
pub fn resident_kib() -> Option<(u64, u64)> {
    let st = std::fs::read_to_string("/proc/self/status").ok()?;
    let field = |name: &str| {
        st.lines()
            .find(|l| l.starts_with(name))
            .and_then(|l| l.split_whitespace().nth(1))
            .and_then(|v| v.parse::<u64>().ok())
    };
    Some((field("VmRSS:")?, field("VmHWM:")?))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn handoff_moves_intervals_without_losing_values() {
        let h = Handoff::new(1_000_000_000, 0).unwrap();
        let (mut lp, mut rd) = split(&h);
        let stop = AtomicBool::new(false);
        let stop = &stop;
        std::thread::scope(|s| {
            let t = s.spawn(move || {
                let mut n = 0u64;
                while !stop.load(Ordering::Relaxed) {
                    n += 1;
                    lp.poll(n);
                    lp.set().hists[WAKE].record(1000 + n % 100);
                    std::thread::yield_now();
                }
                (n, lp)
            });
            let mut seen = 0;
            for _ in 0..5 {
                std::thread::sleep(Duration::from_millis(5));
                let (set, _end) = rd.take(Duration::from_secs(10)).expect("loop flips");
                seen += set.hists[WAKE].len();
            }
            stop.store(true, Ordering::Relaxed);
            let (n, _lp) = t.join().unwrap();
            // SAFETY: the loop thread has finished.
            let rest = unsafe { rd.final_active() }.hists[WAKE].len();
            assert_eq!(
                seen + rest,
                n,
                "every recorded value is in exactly one interval"
            );
        });
    }

    #[test]
    fn take_times_out_when_loop_is_silent_and_recovers() {
        let h = Handoff::new(1_000_000_000, 0).unwrap();
        let (mut lp, mut rd) = split(&h);
        assert!(rd.take(Duration::from_millis(5)).is_none());
        lp.poll(7);
        let (set, end) = rd.take(Duration::from_millis(5)).unwrap();
        assert_eq!(end, 7);
        assert_eq!(set.start_ns, 0);
    }
}
