//! Control laws of the two machines, SI units inside (m, s, rad, m/s, rad/s).
//!
//! * [`path`]: main-tower state-feedback path law of the irrigator (seed 000 eq 14-16).
//! * [`cascade`]: sub-tower cascade PI on the sync error (seed 000 eq 17-22).
//! * [`pid`]: positional PID of the sprayer (seed 001 eq 7) and the heading projection
//!   (eq 8).
//! * [`neuron`]: single-neuron adaptive PID with supervised Hebb learning (seed 001
//!   eq 9-14).
//! * [`gains`]: the papers' gains and their conversion to SI.
//!
//! Every law is built by `new(params) -> Result<Self, ParamError>` from `Copy` parameters
//! that are validated once, and advanced by `step(&mut self, input, dt)`. A step checks
//! every input (and `dt`) for finiteness and range *before* it touches any state, so a
//! rejected step leaves the controller exactly as it was. No step allocates (see
//! `tests/no_alloc.rs`). Frames and signs are documented in `docs/control.md`.

pub mod cascade;
pub mod gains;
pub mod neuron;
pub mod path;
pub mod pid;

pub use cascade::{
    CascadeOutput, CascadeParams, MAX_SUB_TOWERS, RecursiveCascade, SubTowerCascade,
};
pub use gains::{IrrigatorGains, NeuronGains, PaperGains, PidGains};
pub use neuron::{NeuronOutput, NeuronParams, NeuronPid};
pub use path::{PathInput, PathLaw, PathOutput, PathParams};
pub use pid::{Pid, PidOutput, PidParams, project_by_heading};

/// A parameter outside its allowed range (or not finite).
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
#[error("parameter `{field}` = {value} is outside the allowed range [{min}, {max}]")]
pub struct ParamError {
    /// Name of the offending field, as spelled in the params struct.
    pub field: &'static str,
    /// The rejected value (counts are converted to `f64`).
    pub value: f64,
    /// Smallest allowed value.
    pub min: f64,
    /// Largest allowed value.
    pub max: f64,
}

/// Why a controller step was refused. A refused step changes no state.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum StepError {
    /// An input is NaN or infinite.
    #[error("input `{input}` is not finite ({value})")]
    NonFinite {
        /// Name of the input.
        input: &'static str,
        /// The value received.
        value: f64,
    },
    /// The time step is not finite, not positive, or larger than the law accepts.
    #[error("time step dt = {dt} s is outside (0, {max}] s")]
    BadDt {
        /// The time step received, s.
        dt: f64,
        /// Largest accepted time step, s.
        max: f64,
    },
    /// The main tower's heading error is so large that `v_s / cos(e_theta)` blows up;
    /// the machine is not on its path and must stop.
    #[error("heading error {e_theta} rad exceeds the limit {limit} rad")]
    HeadingErrorTooLarge {
        /// Heading error, rad.
        e_theta: f64,
        /// Configured limit, rad.
        limit: f64,
    },
    /// The number of per-tower inputs does not match the configured tower count.
    #[error("got {got} tower inputs, expected {expected}")]
    TowerCount {
        /// Number received.
        got: usize,
        /// Number configured.
        expected: usize,
    },
    /// A tower's pose is not usable (no fix, too old, or flagged invalid).
    #[error("tower {index} is not usable: {reason}")]
    InvalidTower {
        /// 0 = main tower, i = sub-tower i.
        index: usize,
        /// Why.
        reason: TowerFault,
    },
    /// The input is finite but outside its physical range.
    #[error("input `{input}` = {value} is outside [{min}, {max}]")]
    OutOfRange {
        /// Name of the input.
        input: &'static str,
        /// The value received.
        value: f64,
        /// Smallest accepted value.
        min: f64,
        /// Largest accepted value.
        max: f64,
    },
}

/// Why a tower's pose cannot be used.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TowerFault {
    /// The bridge or the receiver flagged the sample invalid (e.g. no RTK fix).
    Invalid,
    /// The newest sample is older than the allowed age.
    Stale,
}

impl core::fmt::Display for TowerFault {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            TowerFault::Invalid => f.write_str("sample flagged invalid"),
            TowerFault::Stale => f.write_str("sample too old"),
        }
    }
}

/// Largest time step any law accepts, s. A longer gap means the loop stalled; the
/// caller must treat it as a fault rather than integrate over it.
pub const MAX_DT: f64 = 10.0;

/// Check `min <= value <= max` and finiteness of a parameter.
pub(crate) fn check_param(
    field: &'static str,
    value: f64,
    min: f64,
    max: f64,
) -> Result<(), ParamError> {
    if value.is_finite() && value >= min && value <= max {
        Ok(())
    } else {
        Err(ParamError {
            field,
            value,
            min,
            max,
        })
    }
}

/// Reject NaN and infinities.
pub(crate) fn check_finite(input: &'static str, value: f64) -> Result<(), StepError> {
    if value.is_finite() {
        Ok(())
    } else {
        Err(StepError::NonFinite { input, value })
    }
}

/// Accept `0 < dt <= max`.
pub(crate) fn check_dt(dt: f64, max: f64) -> Result<(), StepError> {
    if dt.is_finite() && dt > 0.0 && dt <= max {
        Ok(())
    } else {
        Err(StepError::BadDt { dt, max })
    }
}

/// `min(max(x, lo), hi)` that also reports whether it clamped.
pub(crate) fn clamp(x: f64, lo: f64, hi: f64) -> (f64, bool) {
    if x > hi {
        (hi, true)
    } else if x < lo {
        (lo, true)
    } else {
        (x, false)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn param_check_names_field_and_range() {
        let e = check_param("k_l", -1.0, 0.0, 1.0).unwrap_err();
        assert_eq!(e.field, "k_l");
        assert_eq!((e.min, e.max), (0.0, 1.0));
        assert!(check_param("k_l", f64::NAN, 0.0, 1.0).is_err());
        assert!(check_param("k_l", 1.0, 0.0, 1.0).is_ok());
    }

    #[test]
    fn dt_check() {
        assert!(check_dt(0.0, 1.0).is_err());
        assert!(check_dt(-0.1, 1.0).is_err());
        assert!(check_dt(f64::INFINITY, 1.0).is_err());
        assert!(check_dt(1.5, 1.0).is_err());
        assert!(check_dt(0.01, 1.0).is_ok());
    }
}
