//! Glue between the simulator and the control code of `rt-core`.
//!
//! The simulator never carries a controller of its own: the `paper` irrigator law is
//! `rt_core::control::{PathLaw, SubTowerCascade}` (seed 000 eq 14-22) with the paper's
//! gains converted to SI, the `improved` law is `rt_core::machine::improved::ImprovedLaw`, and the
//! drive map is `rt_core::drive::DriveMap`. This module only converts the simulator's
//! observations into the laws' inputs and their outputs into per-drive signed VFD
//! frequencies.

use crate::scenario::{IrrigatorScenario, IrrigatorVariant};

/// A controller could not be built from the scenario.
#[derive(Debug, thiserror::Error)]
pub enum LawError {
    #[error("controller parameters rejected: {0}")]
    Params(String),
    #[error("writing the time series: {0}")]
    Io(String),
}

/// The newest sample the controller holds for one tower.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Obs {
    pub x: f64,
    pub y: f64,
    pub heading: f64,
    /// Age of the sample at the control tick (tick time - epoch time), s.
    pub age_s: f64,
    /// RTK fixed solution.
    pub fixed: bool,
    /// A sample has been received at all.
    pub present: bool,
}

/// Per-drive commands of one control tick.
#[derive(Debug, Clone, PartialEq)]
pub struct LawOutput {
    /// Signed VFD frequency per drive: 0 main left, 1 main right, 1 + i sub-tower i.
    pub drive_hz: Vec<f64>,
    /// The law refused to drive (all drives at 0 Hz) and why.
    pub stop: Option<String>,
}

impl LawOutput {
    pub fn stopped(n_sub: usize, why: &str) -> Self {
        Self {
            drive_hz: vec![0.0; n_sub + 2],
            stop: Some(why.to_string()),
        }
    }
}

/// A control law as the simulator drives it.
pub trait SimLaw {
    fn step(&mut self, obs: &[Obs], v_s: f64, dt: f64) -> LawOutput;
}

use rt_core::control::{CascadeParams, IrrigatorGains, PaperGains, PathParams};
pub use rt_core::drive::DriveMap;
use rt_core::drive::DriveParams;
use rt_core::machine::setup::{self, LawChoice, LawSpec};
use rt_core::machine::{
    IrrigatorController, IrrigatorInput, IrrigatorLaw, IrrigatorOutput, StopReason, TowerSample,
};

/// The drive map of seed 000 Table 1 (`rt_core::drive`).
pub fn drive_map() -> DriveMap {
    // reference() is a validated constant table.
    DriveMap::new(DriveParams::reference()).expect("seed 000 drive table is valid")
}

/// Each drive's map of a scenario (drive id order), validated at load.
pub fn drive_maps(sc: &IrrigatorScenario) -> Vec<DriveMap> {
    sc.drive_maps
        .iter()
        .map(|p| DriveMap::new(*p).unwrap_or_else(|_| drive_map()))
        .collect()
}

fn gains(sc: &IrrigatorScenario) -> IrrigatorGains {
    IrrigatorGains::from_paper_units(
        sc.k_l,
        sc.k_theta,
        sc.k_p,
        sc.k_i,
        PaperGains::IRRIGATOR_SAMPLE_PERIOD,
    )
}

fn path_params(sc: &IrrigatorScenario) -> PathParams {
    let g = gains(sc);
    PathParams {
        k_l: g.k_l,
        k_theta: g.k_theta,
        track_width: sc.track_width_m,
        ..PathParams::paper()
    }
}

fn params_err(e: impl std::fmt::Display) -> LawError {
    LawError::Params(e.to_string())
}

/// Build the law of `variant` for a scenario, behind rt-core's safety latch, armed.
pub fn irrigator_law(
    sc: &IrrigatorScenario,
    variant: IrrigatorVariant,
) -> Result<Box<dyn SimLaw>, LawError> {
    let g = gains(sc);
    let choice = match variant {
        IrrigatorVariant::Paper => LawChoice::Paper,
        IrrigatorVariant::Improved => LawChoice::Improved {
            ramp_up_hz_per_s: sc.drive.base_hz / sc.drive.accel_s.max(1e-3),
            ramp_down_hz_per_s: sc.drive.base_hz / sc.drive.decel_s.max(1e-3),
            // unlike the kernel, the law's estimated-sync stop is the scenario's limit
            estimated_sync_stop_m: Some(sc.max_sync_m),
        },
    };
    // One curve for all drives with the improved law (Table 1); each max_hz enters via
    // the limit.
    let law = setup::irrigator_law(&LawSpec {
        n_sub: sc.sub_towers,
        path: path_params(sc),
        cascade: CascadeParams {
            n_towers: sc.sub_towers,
            k_p: g.k_p,
            k_i: g.k_i,
            ..CascadeParams::paper()
        },
        max_sample_age_s: sc.stale_after_s,
        drives: &sc.drive_maps,
        choice,
    })
    .map_err(params_err)?;
    // Plan with the drives' limits, as the kernel does (docs/control.md).
    let limit = rt_core::drive::plan_speed_limit(&drive_maps(sc), rt_core::drive::PLAN_HEADROOM);
    let mut ctl = setup::irrigator_controller(
        law.boxed(),
        sc.max_sync_m,
        limit,
        sc.stop_check().model(sc.safe_stop),
    )
    .map_err(params_err)?;
    // The simulated operator arms once every tower has a fix (see `irrigator::run`).
    ctl.rearm();
    Ok(Box::new(Machine {
        n: sc.sub_towers,
        ctl,
        time: 0.0,
    }))
}

/// `rt_core::machine::IrrigatorController` around either law: the kernel's code path.
struct Machine {
    n: usize,
    ctl: IrrigatorController<Box<dyn IrrigatorLaw>>,
    time: f64,
}

fn reason(r: &StopReason) -> String {
    match r {
        StopReason::Tower { index, fault } => format!("tower {index}: {fault}"),
        other => format!("{other:?}"),
    }
}

impl SimLaw for Machine {
    fn step(&mut self, obs: &[Obs], v_s: f64, dt: f64) -> LawOutput {
        self.time += dt;
        let mut input = IrrigatorInput {
            time: self.time,
            v_s,
            ..IrrigatorInput::default()
        };
        for o in obs {
            let s = TowerSample {
                x: o.x,
                y: o.y,
                heading_error: o.heading,
                valid: o.present && o.fixed,
                age: if o.present { o.age_s } else { f64::MAX },
            };
            if input.towers.push(s).is_err() {
                return LawOutput::stopped(self.n, "more towers than rt-core supports");
            }
        }
        let out: IrrigatorOutput = self.ctl.step(&input, dt);
        if let Some(r) = out.stop {
            return LawOutput::stopped(self.n, &reason(&r));
        }
        let mut drive_hz = Vec::with_capacity(self.n + 2);
        drive_hz.push(out.main_left.freq.signed_hz());
        drive_hz.push(out.main_right.freq.signed_hz());
        drive_hz.extend(out.sub.iter().map(|d| d.freq.signed_hz()));
        LawOutput {
            drive_hz,
            stop: None,
        }
    }
}
