//! One construction of the irrigator's control law and its controller from validated
//! parameters: the kernel builds it from its config, the simulator from a scenario, so
//! both run the same law with the same parameters. Pure, `no_std`, no allocation.
//! Units SI: m, s, Hz/s.

use crate::control::{CascadeParams, ParamError, PathParams, StepError};
use crate::drive::DriveParams;

use super::ConfigError;
use super::improved::{ImprovedLaw, ImprovedParams};
use super::irrigator::{
    IrrigatorController, IrrigatorInput, IrrigatorLaw, IrrigatorOutput, IrrigatorParams, PaperLaw,
};
use super::standstill::StandstillModel;

/// Which law, with what only that law takes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LawChoice {
    /// Seed 000 eq 14-22 ([`PaperLaw`]), each drive on its own map.
    Paper,
    /// [`ImprovedLaw`] with the drives' VFD run ramps.
    Improved {
        ramp_up_hz_per_s: f64,
        ramp_down_hz_per_s: f64,
        /// The law's own stop on its *estimated* sync error, m: `None` keeps
        /// [`ImprovedParams::reference`]'s 0.30 m (what the kernel has always done),
        /// `Some` sets it (the simulator passes the scenario's `max_sync_m`).
        estimated_sync_stop_m: Option<f64>,
    },
}

/// Everything the law is built from.
#[derive(Debug, Clone, Copy)]
pub struct LawSpec<'a> {
    /// Sub-towers N.
    pub n_sub: usize,
    pub path: PathParams,
    /// The paper law's sync cascade (`n_towers` = N).
    pub cascade: CascadeParams,
    /// Oldest usable tower sample, s (machine time).
    pub max_sample_age_s: f64,
    /// Each drive's map in id order: 0 main left, 1 main right, 1 + i sub-tower i
    /// (N + 2 of them). The improved law takes one curve for all, sub-tower 1's.
    pub drives: &'a [DriveParams],
    pub choice: LawChoice,
}

/// Either irrigator law, without a box. Every method is the law's own trait method.
// One law per machine, built once. Callers with an allocator keep the law itself on
// the heap ([`AnyIrrigatorLaw::boxed`]): moved by value through a controller it is
// large for a debug-build thread stack.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone)]
pub enum AnyIrrigatorLaw {
    Paper(PaperLaw),
    Improved(ImprovedLaw),
}

impl IrrigatorLaw for AnyIrrigatorLaw {
    fn n_sub(&self) -> usize {
        match self {
            Self::Paper(l) => IrrigatorLaw::n_sub(l),
            Self::Improved(l) => IrrigatorLaw::n_sub(l),
        }
    }
    fn step(&mut self, input: &IrrigatorInput, dt: f64) -> Result<IrrigatorOutput, StepError> {
        match self {
            Self::Paper(l) => IrrigatorLaw::step(l, input, dt),
            Self::Improved(l) => IrrigatorLaw::step(l, input, dt),
        }
    }
    fn reset(&mut self) {
        match self {
            Self::Paper(l) => IrrigatorLaw::reset(l),
            Self::Improved(l) => IrrigatorLaw::reset(l),
        }
    }
    fn measured_sync_margin(&self, index: usize) -> f64 {
        match self {
            Self::Paper(l) => IrrigatorLaw::measured_sync_margin(l, index),
            Self::Improved(l) => IrrigatorLaw::measured_sync_margin(l, index),
        }
    }
}

impl AnyIrrigatorLaw {
    /// The law itself behind a box (as `Box<dyn IrrigatorLaw>`, the variant's own size
    /// on the heap).
    #[cfg(feature = "std")]
    pub fn boxed(self) -> std::boxed::Box<dyn IrrigatorLaw> {
        match self {
            Self::Paper(l) => std::boxed::Box::new(l),
            Self::Improved(l) => std::boxed::Box::new(l),
        }
    }
}

/// Build the law of `spec`. `spec.drives` must hold N + 2 maps (the paper law
/// refuses another count naming `drives`; callers validate it with their config).
pub fn irrigator_law(spec: &LawSpec<'_>) -> Result<AnyIrrigatorLaw, ConfigError> {
    let d = spec.drives;
    Ok(match spec.choice {
        LawChoice::Paper => {
            let p = IrrigatorParams {
                path: spec.path,
                cascade: spec.cascade,
                max_sample_age: spec.max_sample_age_s,
                ..IrrigatorParams::paper()
            };
            AnyIrrigatorLaw::Paper(PaperLaw::new(p)?.with_drives(d[0], d[1], &d[2..])?)
        }
        LawChoice::Improved {
            ramp_up_hz_per_s,
            ramp_down_hz_per_s,
            estimated_sync_stop_m,
        } => {
            // The ramps of `reference` are replaced just below.
            let mut p = ImprovedParams::reference(spec.n_sub, 1.0);
            p.path = spec.path;
            p.ramp_up_hz_per_s = ramp_up_hz_per_s;
            p.ramp_down_hz_per_s = ramp_down_hz_per_s;
            p.max_age = spec.max_sample_age_s;
            if let Some(m) = estimated_sync_stop_m {
                p.max_sync = m;
            }
            // One curve for every drive (the config refuses others); each drive's
            // max_hz enters through the planning speed limit.
            p.drive = d[2];
            AnyIrrigatorLaw::Improved(ImprovedLaw::new(p)?)
        }
    })
}

/// `law` behind the safety latch with the measured sync limit `max_sync_m`, the
/// planning speed limit `speed_limit_mps` (`crate::drive::plan_speed_limit`) and the
/// standstill guard.
pub fn irrigator_controller<L: IrrigatorLaw>(
    law: L,
    max_sync_m: f64,
    speed_limit_mps: f64,
    standstill: StandstillModel,
) -> Result<IrrigatorController<L>, ParamError> {
    IrrigatorController::new(law)
        .with_sync_limit(max_sync_m)
        .and_then(|c| c.with_speed_limit(speed_limit_mps))
        .and_then(|c| c.with_standstill(standstill))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(drives: &[DriveParams], choice: LawChoice) -> LawSpec<'_> {
        let mut cascade = CascadeParams::paper();
        cascade.n_towers = 2;
        LawSpec {
            n_sub: 2,
            path: PathParams::paper(),
            cascade,
            max_sample_age_s: 0.7,
            drives,
            choice,
        }
    }

    const IMPROVED: LawChoice = LawChoice::Improved {
        ramp_up_hz_per_s: 5.0,
        ramp_down_hz_per_s: 2.5,
        estimated_sync_stop_m: None,
    };

    #[test]
    fn paper_law_takes_path_cascade_age_and_each_drive() {
        let mut drives = [DriveParams::reference(); 4];
        drives[3] = DriveParams::reference().with_max_hz(40.0).unwrap();
        let Ok(AnyIrrigatorLaw::Paper(l)) = irrigator_law(&spec(&drives, LawChoice::Paper)) else {
            panic!("paper law");
        };
        assert_eq!(l.params().max_sample_age, 0.7);
        assert_eq!(l.params().cascade.n_towers, 2);
        assert_eq!(IrrigatorLaw::n_sub(&l), 2);
    }

    #[test]
    fn improved_law_takes_the_ramps_and_sub_tower_1s_curve() {
        let mut drives = [DriveParams::reference(); 4];
        drives[2] = DriveParams::reference().with_max_hz(45.0).unwrap();
        let Ok(AnyIrrigatorLaw::Improved(l)) = irrigator_law(&spec(&drives, IMPROVED)) else {
            panic!("improved law");
        };
        let p = l.params();
        assert_eq!((p.ramp_up_hz_per_s, p.ramp_down_hz_per_s), (5.0, 2.5));
        assert_eq!(p.max_age, 0.7);
        assert_eq!(p.drive, drives[2]);
        // the kernel's choice: the reference estimated-sync stop
        assert_eq!(p.max_sync, ImprovedParams::reference(2, 1.0).max_sync);
        // the simulator's: the scenario's limit
        let sim = LawChoice::Improved {
            ramp_up_hz_per_s: 5.0,
            ramp_down_hz_per_s: 2.5,
            estimated_sync_stop_m: Some(0.12),
        };
        let Ok(AnyIrrigatorLaw::Improved(l)) = irrigator_law(&spec(&drives, sim)) else {
            panic!("improved law");
        };
        assert_eq!(l.params().max_sync, 0.12);
    }

    #[test]
    fn bad_parameters_are_refused() {
        let drives = [DriveParams::reference(); 4];
        let bad = LawChoice::Improved {
            ramp_up_hz_per_s: 5.0,
            ramp_down_hz_per_s: 2.5,
            estimated_sync_stop_m: Some(-1.0),
        };
        assert!(matches!(
            irrigator_law(&spec(&drives, bad)),
            Err(ConfigError::Param(e)) if e.field == "max_sync"
        ));
        // the paper law counts the drives
        assert!(irrigator_law(&spec(&drives[..3], LawChoice::Paper)).is_err());
    }
}
