//! Machine controllers: the single code path that the simulator and the kernel both
//! run, from tower/chassis poses to drive commands.
//!
//! * [`irrigator`]: lateral-move irrigator (seed 000). [`IrrigatorLaw`] is the
//!   object-safe interface every irrigator law implements; [`PaperLaw`] is eq 14-22 with
//!   the paper's gains; [`IrrigatorController`] wraps any law with the safety latch.
//! * [`setup`]: the one construction of an irrigator law and its controller from
//!   validated parameters (kernel and simulator alike);
//! * [`sprayer`]: 4WS boom sprayer (seed 001): route + job FSM + PID or single-neuron
//!   PID + 4WS inverse kinematics.
//!
//! Units SI; poses in the navigation frame (irrigator) or the route's planar frame
//! (sprayer), headings counter-clockwise from X. See `docs/control.md`.

pub mod improved;
pub mod irrigator;
pub mod setup;
pub mod sprayer;
pub mod standstill;

pub use irrigator::{
    DriveCommand, IrrigatorController, IrrigatorErrors, IrrigatorInput, IrrigatorLaw,
    IrrigatorOutput, IrrigatorParams, PaperLaw, StopReason, TowerSample,
};
pub use sprayer::{
    SprayerController, SprayerErrors, SprayerInput, SprayerLawKind, SprayerOutput, SprayerParams,
};

use crate::control::ParamError;
use crate::drive::DriveError;
use crate::kinematics::KinError;
use crate::route::RouteError;

/// Why a machine controller could not be built from its configuration.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum ConfigError {
    /// A control-law or machine parameter is out of range.
    #[error(transparent)]
    Param(#[from] ParamError),
    /// A drive map parameter is out of range.
    #[error("drive map: {0}")]
    Drive(#[from] DriveError),
    /// A kinematics parameter is out of range.
    #[error("kinematics: {0}")]
    Kin(#[from] KinError),
    /// The route is unusable.
    #[error("route: {0}")]
    Route(#[from] RouteError),
}
