//! What the kernel publishes: its status (per tower, the route, the mode) and its
//! latency snapshot.

use iceoryx2::prelude::ZeroCopySend;

use super::*;

/// Per-tower (per-receiver) state in [`KernelStatus`].
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct TowerStatus {
    /// Age of the newest sample at the kernel cycle (measurement epoch -> now), ms.
    pub sample_age_ms: f32,
    /// Main tower: lateral error, m (sprayer: cross-track error). NaN if unknown.
    pub lateral_error_m: f32,
    /// Main tower: heading error, rad. NaN if unknown.
    pub heading_error_rad: f32,
    /// Sub-tower i: sync error x_i - x_0 along the path, m. NaN for tower 0 / unknown.
    pub sync_error_m: f32,
    /// Commanded ground speed, m/s.
    pub cmd_speed_mps: f32,
    /// Newest [`FixQuality`] code.
    pub fix_quality: u8,
    /// 1 if the sample is fresh (younger than the staleness limit).
    pub fresh: u8,
    /// Sub-tower i: the sync error predicted at *standstill* if every drive were
    /// stopped now (the kernel's standstill guard), mm, saturated at ±32 767;
    /// [`STOP_SYNC_UNKNOWN`] for tower 0, the sprayer, or no prediction.
    pub stop_sync_mm: i16,
}

/// [`TowerStatus::stop_sync_mm`] when there is no prediction.
pub const STOP_SYNC_UNKNOWN: i16 = i16::MIN;

impl TowerStatus {
    /// The predicted sync error at standstill, m, if known.
    pub fn stop_sync_m(&self) -> Option<f64> {
        (self.stop_sync_mm != STOP_SYNC_UNKNOWN).then(|| f64::from(self.stop_sync_mm) / 1000.0)
    }

    /// Encode a predicted sync error at standstill (m; NaN or None: unknown).
    pub fn encode_stop_sync(m: Option<f64>) -> i16 {
        match m {
            Some(v) if v.is_finite() => {
                let mm = (v * 1000.0).round();
                // i16::MIN is the unknown marker: saturate one above it
                mm.clamp(-32_767.0, 32_767.0) as i16
            }
            _ => STOP_SYNC_UNKNOWN,
        }
    }
}

/// The kernel's state, published every cycle (history 1), read by the supervisor
/// and the `status` CLI.
///
/// Service: [`crate::names::Names::kernel_status`].
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("fieldctl.KernelStatus.v4")]
pub struct KernelStatus {
    pub seq: u64,
    pub mono_ns: u64,
    pub cycle_count: u64,
    /// Cycles that finished after the next deadline.
    pub overruns: u64,
    /// Periods skipped entirely (the loop keeps phase and jumps over them).
    pub missed_periods: u64,
    /// Safety epoch the kernel obeys.
    pub safety_epoch: u64,
    /// Plant time the controller last used, ms (receiver time base).
    pub plant_time_ms: u64,
    /// Detail of `stop_reason` (e.g. tower index).
    pub stop_detail: u32,
    /// Loop period, us.
    pub period_us: u32,
    /// [`KernelMode`] code.
    pub mode: u8,
    /// [`StopReason`] code.
    pub stop_reason: u8,
    /// Towers in use (`towers[0..n_towers]`).
    pub n_towers: u8,
    /// Machine: 0 = irrigator, 1 = sprayer.
    pub machine: u8,
    /// Sprayer job state code (rt-core job FSM), 0 for the irrigator.
    pub job_state: u8,
    /// Not armed: the [`StopReason`] code that would stop the machine at once if it
    /// were armed now (a stale input, a drive fault), `None` (0) when ready. The
    /// supervisor refuses to arm until it is 0.
    pub pending_reason: u8,
    pub _reserved: [u8; 2],
    /// Distance covered of the planned route, m (irrigator: main tower x from A;
    /// sprayer: along the route). NaN if unknown.
    pub route_done_m: f32,
    /// Planned route length, m (NaN if the route has no end, e.g. no `end_x_m`).
    pub route_total_m: f32,
    /// Machine ground speed, m/s (irrigator: main tower; sprayer: chassis). NaN if
    /// unknown.
    pub speed_mps: f32,
    /// Detail of `pending_reason` (as `stop_detail`).
    pub pending_detail: u32,
    pub towers: [TowerStatus; MAX_TOWERS],
}

/// Compact summary of one latency histogram, ns.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct HistogramSummary {
    /// Values recorded in the interval (including coordinated-omission fill-ins).
    pub count: u64,
    pub min_ns: u64,
    pub p50_ns: u64,
    pub p90_ns: u64,
    pub p99_ns: u64,
    pub p999_ns: u64,
    pub max_ns: u64,
    pub mean_ns: u64,
    /// Values above the histogram's highest trackable value (clamped when recorded).
    pub saturated: u64,
    /// [`HistogramKind`] code.
    pub kind: u8,
    pub _reserved: [u8; 7],
}

/// Latency percentiles of one process: `interval_start_mono_ns` names the window the
/// summaries cover (the kernel publishes whole-run summaries: the window starts at its
/// first cycle).
///
/// Service: [`crate::names::Names::latency`]. The full histograms go to `.hlog`.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("fieldctl.LatencySnapshot.v1")]
pub struct LatencySnapshot {
    pub seq: u64,
    pub mono_ns: u64,
    pub interval_start_mono_ns: u64,
    /// Totals since process start.
    pub total_cycles: u64,
    pub total_overruns: u64,
    pub total_missed_periods: u64,
    /// [`Role`] code of the publisher.
    pub role: u8,
    /// Summaries in use (`hists[0..count]`).
    pub count: u8,
    pub _reserved: [u8; 6],
    pub hists: [HistogramSummary; MAX_HISTOGRAMS],
}

impl KernelStatus {
    /// The towers in use.
    pub fn active_towers(&self) -> &[TowerStatus] {
        &self.towers[..(self.n_towers as usize).min(MAX_TOWERS)]
    }
}

impl LatencySnapshot {
    /// The summaries in use.
    pub fn active(&self) -> &[HistogramSummary] {
        &self.hists[..(self.count as usize).min(MAX_HISTOGRAMS)]
    }

    /// The summary of `kind`, if present.
    pub fn get(&self, kind: HistogramKind) -> Option<&HistogramSummary> {
        self.active().iter().find(|h| h.kind == kind as u8)
    }
}

/// Most drive buses a [`CycleTrace`] names: every drive of the largest irrigator
/// (main tower left/right + 7 sub-towers) on a bus of its own.
pub const MAX_DRIVE_BUSES: usize = MAX_TOWERS + 1;

/// The identity of one received sample: its publisher's `seq` and its own publish
/// stamp (a hot-swapped bridge restarts `seq` at 1, the stamp tells the two apart).
/// All zero: no sample held.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, ZeroCopySend)]
#[repr(C)]
pub struct SampleRef {
    pub seq: u64,
    /// The sample's publish stamp, CLOCK_MONOTONIC ns (`RtkSample::publish_mono_ns`,
    /// `SafetyState::issued_mono_ns`, `DriveStatus::publish_mono_ns`,
    /// `SteeringStatus::publish_mono_ns`).
    pub stamp_mono_ns: u64,
}

impl SampleRef {
    /// No sample held.
    pub const NONE: SampleRef = SampleRef {
        seq: 0,
        stamp_mono_ns: 0,
    };

    /// Whether a sample is named (`seq` starts at 1).
    pub fn is_some(&self) -> bool {
        *self != Self::NONE
    }
}

/// What the deterministic part of one kernel cycle consumed, published every cycle
/// (after the cycle's commands, with their `seq`): the clock readings it used and the
/// identity of the sample held in each input slot, so a recording replays the cycle
/// without a clock (`fieldctl_kernel::replay`). Times are CLOCK_MONOTONIC ns.
///
/// Service: [`crate::names::Names::kernel_trace`].
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("fieldctl.CycleTrace.v1")]
pub struct CycleTrace {
    /// The cycle's publish counter, the `seq` of its commands.
    pub seq: u64,
    /// The cycle's wake-up: the decision's "now" (every freshness check of `decide`).
    pub wake_mono_ns: u64,
    /// The reading of the command-source staleness check after the step.
    pub check_mono_ns: u64,
    /// The commands' `issued_mono_ns`.
    pub issued_mono_ns: u64,
    /// When a safety state last failed verification (0: never).
    pub forged_at_mono_ns: u64,
    /// The verified safety state held.
    pub safety: SampleRef,
    /// The steering status held (sprayer).
    pub steering: SampleRef,
    /// The newest sample of each tower (`towers[0..n_towers]`).
    pub towers: [SampleRef; MAX_TOWERS],
    /// The newest status of each drive bus, in config bus order (`[0..n_buses]`).
    pub drive_status: [SampleRef; MAX_DRIVE_BUSES],
    /// 1 on the last cycle (termination requested).
    pub stopping: u8,
    pub n_towers: u8,
    pub n_buses: u8,
    pub _reserved: [u8; 5],
}
