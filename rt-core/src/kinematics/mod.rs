//! Machine kinematics: the lateral-move multi-tower irrigator (seed 000 eq 2-8) and the
//! four-wheel-steering sprayer chassis (seed 001 eq 1-3).
//!
//! Units: m, s, rad, m/s, rad/s. Planar frames are right-handed with Z up; headings
//! are counter-clockwise from the frame's X axis (see `docs/control.md`, "Kinematics").

mod fourws;
mod lateral;

pub use fourws::*;
pub use lateral::*;

use core::fmt;

/// A planar pose: position (m) and heading (rad, counter-clockwise from X).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Pose {
    /// X, m.
    pub x: f64,
    /// Y, m.
    pub y: f64,
    /// Heading, rad, counter-clockwise from X.
    pub theta: f64,
}

impl Pose {
    /// A pose.
    pub const fn new(x: f64, y: f64, theta: f64) -> Self {
        Self { x, y, theta }
    }

    fn is_finite(&self) -> bool {
        self.x.is_finite() && self.y.is_finite() && self.theta.is_finite()
    }
}

impl fmt::Display for Pose {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "({} m, {} m, {} rad)", self.x, self.y, self.theta)
    }
}

/// Errors of the kinematics module.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum KinError {
    /// An input or parameter is NaN or infinite.
    #[error("{field} is not finite")]
    NonFinite {
        /// Name of the value.
        field: &'static str,
    },
    /// A parameter or input outside its allowed range.
    #[error("{field} = {value} is outside [{min}, {max}]")]
    OutOfRange {
        /// Name of the value.
        field: &'static str,
        /// The rejected value.
        value: f64,
        /// Smallest allowed value.
        min: f64,
        /// Largest allowed value.
        max: f64,
    },
    /// A slice has the wrong number of entries.
    #[error("{field} has {got} entries, expected {expected}")]
    WrongLength {
        /// Name of the slice.
        field: &'static str,
        /// Entries required.
        expected: usize,
        /// Entries given.
        got: usize,
    },
}

pub(crate) fn finite(v: f64, field: &'static str) -> Result<f64, KinError> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err(KinError::NonFinite { field })
    }
}

pub(crate) fn in_range(
    field: &'static str,
    value: f64,
    min: f64,
    max: f64,
) -> Result<f64, KinError> {
    finite(value, field)?;
    if value < min || value > max {
        return Err(KinError::OutOfRange {
            field,
            value,
            min,
            max,
        });
    }
    Ok(value)
}

/// Longest integration step accepted, s.
pub const MAX_DT_S: f64 = 10.0;

pub(crate) fn check_dt(dt: f64) -> Result<f64, KinError> {
    finite(dt, "dt")?;
    if dt <= 0.0 || dt > MAX_DT_S {
        return Err(KinError::OutOfRange {
            field: "dt",
            value: dt,
            min: 0.0,
            max: MAX_DT_S,
        });
    }
    Ok(dt)
}
