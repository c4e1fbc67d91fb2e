//! The clock-discipline tolerance: one figure shared by `fieldctl check-host` (which
//! fails a host whose CLOCK_REALTIME error bound is above it) and the rtk-bridge (which
//! refuses a receiver solution time ahead of the host clock by more than it,
//! `[clock] max_lead_ms`). docs/deployment.md, "Clock discipline".
//!
//! Units: milliseconds of machine time (wall time at K = 1).

/// The sensor-epoch-to-drive-ack budget the product is built for, ms.
pub const BUDGET_MS: u64 = 440;

/// The tolerance for a budget: a tenth of it (44 ms of 440 ms). A host that
/// `check-host` passes keeps its clock within this of GNSS time, so a correct receiver
/// never leads the host by more; a lead beyond it is a receiver (or host) clock fault.
pub fn tolerance_ms(budget_ms: f64) -> f64 {
    budget_ms / 10.0
}

/// Default `[clock] max_lead_ms` of the rtk-bridge: [`tolerance_ms`] of [`BUDGET_MS`].
pub const DEFAULT_MAX_LEAD_MS: u64 = BUDGET_MS / 10;

/// `[clock] max_lead_ms` must stay below a quarter of the budget (110 ms of 440 ms):
/// a larger figure would let a receiver clock hide a quarter of the budget.
pub const MAX_LEAD_LIMIT_MS: u64 = BUDGET_MS / 4 - 1;

/// Smallest `[clock] max_lead_ms`: NMEA times have 10 ms steps.
pub const MIN_LEAD_MS: u64 = 10;

// The default is check-host's limit and inside the range the bridge accepts.
const _: () = assert!(DEFAULT_MAX_LEAD_MS * 10 == BUDGET_MS);
const _: () =
    assert!(MIN_LEAD_MS <= DEFAULT_MAX_LEAD_MS && DEFAULT_MAX_LEAD_MS <= MAX_LEAD_LIMIT_MS);
const _: () = assert!(MAX_LEAD_LIMIT_MS * 4 < BUDGET_MS);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_tolerance_scales_with_the_budget() {
        assert_eq!(tolerance_ms(BUDGET_MS as f64), DEFAULT_MAX_LEAD_MS as f64);
        assert_eq!(tolerance_ms(88.0), 8.8);
    }
}
