//! Glue between the simulator and the control code of `rt-core`.
//!
//! The simulator never carries a controller of its own: the irrigator laws are
//! `rt_core::machine::PaperLaw` and `rt_core::improved::ImprovedLaw` behind the
//! `rt_core::machine::IrrigatorLaw` trait, the drive map is `rt_core::drive::DriveMap`.
//! This module only converts the simulator's observations into the law's input and its
//! output into per-drive signed VFD frequencies.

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

pub use interim::irrigator_law;
pub use rt_core::drive::DriveMap;

/// The drive map of seed 000 Table 1 (`rt_core::drive`).
pub fn drive_map() -> DriveMap {
    // seed000() is a validated constant table.
    DriveMap::new(rt_core::drive::DriveParams::seed000()).expect("seed 000 drive table is valid")
}

// Interim: until rt-core's drive map and machine laws are on main, this mirrors the
// shapes of their API so that the plant and the loop can be exercised. Replaced by the
// rt-core code (see the module doc); nothing here ships.
mod interim {
    use super::*;

    fn speed_to_freq(v: f64) -> f64 {
        drive_map().speed_to_freq(v).map_or(0.0, |c| c.signed_hz())
    }

    struct Interim {
        n: usize,
        k_l: f64,
        k_th: f64,
        k_p: f64,
        k_i: f64,
        track: f64,
        stale: f64,
        integ: Vec<f64>,
    }

    impl SimLaw for Interim {
        fn step(&mut self, obs: &[Obs], v_s: f64, dt: f64) -> LawOutput {
            for (i, o) in obs.iter().enumerate() {
                if !o.present || !o.fixed || o.age_s > self.stale {
                    return LawOutput::stopped(self.n, &format!("tower {i} not usable"));
                }
            }
            let e_l = obs[0].y;
            let e_th = obs[0].heading;
            let w = -(self.k_l * e_l + self.k_th * e_th);
            let v0 = v_s / e_th.cos();
            let mut hz = vec![0.0; self.n + 2];
            hz[0] = speed_to_freq(v0 - w * self.track / 2.0);
            hz[1] = speed_to_freq(v0 + w * self.track / 2.0);
            for i in 0..self.n {
                let e = obs[i + 1].x - obs[0].x;
                self.integ[i] += e * dt;
                let v = (v0 - (self.k_p * e + self.k_i * self.integ[i])).clamp(0.0, 0.0729);
                hz[i + 2] = speed_to_freq(v);
            }
            LawOutput {
                drive_hz: hz,
                stop: None,
            }
        }
    }

    pub fn irrigator_law(
        sc: &IrrigatorScenario,
        _variant: IrrigatorVariant,
    ) -> Result<Box<dyn SimLaw>, LawError> {
        Ok(Box::new(Interim {
            n: sc.sub_towers,
            k_l: sc.k_l / 60.0,
            k_th: sc.k_theta / 60.0,
            k_p: sc.k_p / 60.0,
            k_i: sc.k_i / 60.0,
            track: sc.track_width_m,
            stale: sc.stale_after_s,
            integ: vec![0.0; sc.sub_towers],
        }))
    }
}
