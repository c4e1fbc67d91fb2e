//! Glue between the simulator and the control code of `rt-core`.
//!
//! The simulator never carries a controller of its own: the `paper` irrigator law is
//! `rt_core::control::{PathLaw, SubTowerCascade}` (seed 000 eq 14-22) with the paper's
//! gains converted to SI, the `improved` law is `rt_core::improved::ImprovedLaw`, and the
//! drive map is `rt_core::drive::DriveMap`. This module only converts the simulator's
//! observations into the laws' inputs and their outputs into per-drive signed VFD
//! frequencies.

use crate::scenario::{IrrigatorScenario, IrrigatorVariant};

/// A controller could not be built from the scenario.
#[derive(Debug, thiserror::Error)]
pub enum LawError {
    #[error("controller parameters rejected: {0}")]
    Params(String),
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

use rt_core::control::{
    CascadeParams, IrrigatorGains, PaperGains, PathInput, PathLaw, PathParams, SubTowerCascade,
};
pub use rt_core::drive::DriveMap;
use rt_core::drive::{DriveParams, FreqCommand};
use rt_core::improved::{ImprovedLaw, ImprovedParams, TowerSample};

/// The drive map of seed 000 Table 1 (`rt_core::drive`).
pub fn drive_map() -> DriveMap {
    // seed000() is a validated constant table.
    DriveMap::new(DriveParams::seed000()).expect("seed 000 drive table is valid")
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

/// Build the law of `variant` for a scenario.
pub fn irrigator_law(
    sc: &IrrigatorScenario,
    variant: IrrigatorVariant,
) -> Result<Box<dyn SimLaw>, LawError> {
    let map = drive_map();
    match variant {
        IrrigatorVariant::Paper => {
            let g = gains(sc);
            let cascade = SubTowerCascade::new(CascadeParams {
                n_towers: sc.sub_towers,
                k_p: g.k_p,
                k_i: g.k_i,
                ..CascadeParams::paper()
            })
            .map_err(params_err)?;
            let path = PathLaw::new(path_params(sc)).map_err(params_err)?;
            Ok(Box::new(Paper {
                n: sc.sub_towers,
                path,
                cascade,
                map,
                stale: sc.stale_after_s,
                e_s: vec![0.0; sc.sub_towers],
            }))
        }
        IrrigatorVariant::Improved => {
            let mut p = ImprovedParams::seed000(sc.sub_towers, sc.drive.accel_s.max(1e-3));
            p.path = path_params(sc);
            p.ramp_up_hz_per_s = sc.drive.base_hz / sc.drive.accel_s.max(1e-3);
            p.ramp_down_hz_per_s = sc.drive.base_hz / sc.drive.decel_s.max(1e-3);
            p.max_age = sc.stale_after_s;
            let law = ImprovedLaw::new(p).map_err(params_err)?;
            Ok(Box::new(Improved {
                n: sc.sub_towers,
                law,
                samples: vec![TowerSample::default(); sc.sub_towers + 1],
            }))
        }
    }
}

fn check_towers(obs: &[Obs], stale: f64) -> Option<String> {
    for (i, o) in obs.iter().enumerate() {
        if !o.present {
            return Some(format!("tower {i}: no RTK sample"));
        }
        if !o.fixed {
            return Some(format!("tower {i}: no RTK fixed solution"));
        }
        if o.age_s > stale {
            return Some(format!("tower {i}: newest sample {:.2} s old", o.age_s));
        }
    }
    None
}

fn hz(map: &DriveMap, v: f64) -> f64 {
    map.speed_to_freq(v)
        .map_or(0.0, |c: FreqCommand| c.signed_hz())
}

/// Seed 000 eq 14-22 from `rt_core::control` (path law + cascade PI, eq 22 form).
struct Paper {
    n: usize,
    path: PathLaw,
    cascade: SubTowerCascade,
    map: DriveMap,
    stale: f64,
    e_s: Vec<f64>,
}

impl SimLaw for Paper {
    fn step(&mut self, obs: &[Obs], v_s: f64, dt: f64) -> LawOutput {
        if let Some(why) = check_towers(obs, self.stale) {
            return LawOutput::stopped(self.n, &why);
        }
        let input = PathInput {
            e_l: obs[0].y,
            e_theta: obs[0].heading,
            v_s,
        };
        let path = match self.path.step(input, dt) {
            Ok(p) => p,
            Err(e) => return LawOutput::stopped(self.n, &format!("path law: {e}")),
        };
        for i in 0..self.n {
            self.e_s[i] = obs[i + 1].x - obs[0].x;
        }
        let casc = match self.cascade.step(path.v0, &self.e_s, dt) {
            Ok(c) => c,
            Err(e) => return LawOutput::stopped(self.n, &format!("cascade: {e}")),
        };
        let mut drive_hz = vec![0.0; self.n + 2];
        drive_hz[0] = hz(&self.map, path.v_left);
        drive_hz[1] = hz(&self.map, path.v_right);
        for i in 0..self.n {
            drive_hz[i + 2] = hz(&self.map, casc.speeds[i]);
        }
        LawOutput {
            drive_hz,
            stop: None,
        }
    }
}

/// `rt_core::improved::ImprovedLaw`.
struct Improved {
    n: usize,
    law: ImprovedLaw,
    samples: Vec<TowerSample>,
}

impl SimLaw for Improved {
    fn step(&mut self, obs: &[Obs], v_s: f64, dt: f64) -> LawOutput {
        for (s, o) in self.samples.iter_mut().zip(obs) {
            *s = TowerSample {
                x: o.x,
                y: o.y,
                heading_error: o.heading,
                age: if o.present { o.age_s } else { f64::MAX },
                valid: o.present && o.fixed,
            };
        }
        match self.law.step(&self.samples, v_s, dt) {
            Ok(out) => match out.fault {
                Some(f) => LawOutput::stopped(self.n, &format!("{f:?}")),
                None => LawOutput {
                    drive_hz: out.freq[..self.n + 2]
                        .iter()
                        .map(|c| c.signed_hz())
                        .collect(),
                    stop: None,
                },
            },
            Err(e) => LawOutput::stopped(self.n, &format!("improved law: {e}")),
        }
    }
}
