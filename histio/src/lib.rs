//! Histogram output of fieldctl, written once: HdrHistogram percentile-distribution
//! text ([`hgrm`], the `.hgrm` format of `outputPercentileDistribution`), interval
//! logs ([`hlog`], `.hlog`, base64 V2-deflate, tagged) and SVG percentile plots
//! ([`svg`], in the style of the HdrHistogram plotter: x = percentile on a log scale
//! of 1/(1-p), y = latency) and line plots of (x, y) series ([`lines`]).
//!
//! Used by the kernel (`fieldctl-kernel`), the supervisor and the benches.
//! It is a crate of its own because the supervisor does not depend on rt-core or the
//! benches, and the no_std control core must not pull in hdrhistogram; it depends on
//! hdrhistogram and base64 only. Values are whatever unit the histogram recorded;
//! every writer takes the divisor to the displayed unit (1000 for ns -> us or
//! us -> ms).
#![forbid(unsafe_code)]

pub mod hgrm;
pub mod hlog;
pub mod lines;
pub mod svg;

pub use hgrm::hgrm;
pub use hlog::{HistIoError, Set, hlog_text, read_hlog};
pub use svg::{Plot, YScale, percentile_svg};
