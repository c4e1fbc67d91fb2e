//! `improved`: an irrigator law that goes beyond seed 000's eq 14-22.
//!
//! Units SI (m, s, rad, m/s); frame: the navigation frame (X along AB, Y left of travel),
//! sub-tower i nominally at y = i L, sync error e_s,i = x_i - x_0 (eq 13).
//!
//! Seed 000 says its errors grow with speed because its law has no speed-adapted term
//! and the drives ramp their output frequency linearly. The paper's PI acts on raw,
//! delayed RTK samples and on the *commanded* speed, so it (a) feeds the full position
//! noise into the drive commands, (b) reacts a sample period plus two link delays late,
//! (c) winds its integrator up while the VFD ramps, and (d) references every sub-tower to
//! the main tower only. This law replaces the PI by a small model-based loop per tower:
//!
//! 1. **Drive model (feed-forward through ramp and map).** The law knows each VFD's ramp
//!    rate and the Table 1 map (`rt_core::drive`), so it integrates the output frequency
//!    each drive is actually producing and, from it, the ground speed m_k every tower
//!    is expected to make — not the speed it was told to make.
//! 2. **Per-tower observer with delay compensation from timestamps.** Each tower has a
//!    predicted along-track position x̂_k (x̂_k += (m_k + d̂_k) dt) and a speed-bias
//!    estimate d̂_k (slip, terrain, load). When a sample arrives, its epoch is known
//!    (`now - age`): the innovation is taken against the prediction *at that epoch*
//!    (from a short history ring), and the correction is applied to the present estimate.
//!    So a 0.4 s old sample corrects the state as it was 0.4 s ago; nothing is thrown away
//!    and nothing is used as if it were fresh. The α-β gains low-pass the RTK noise.
//! 3. **Sync law.** With ê_i = x̂_i - x̂_0, the target ground speed of tower i is the main
//!    tower's *estimated actual* speed minus k_s ê_i minus k_n (ê_i - ê_{i-1}) (the
//!    neighbour term limits the span angle between adjacent spans), and the command
//!    removes the tower's estimated bias: c_i = target - d̂_i. The bias estimate plays the
//!    role of the paper's integral, but it is bounded (`max_bias`), it is not charged
//!    while a drive saturates or ramps (the model already accounts for that: no windup),
//!    and it tracks a multiplicative slip at any speed.
//! 4. **Speed-scheduled gain.** k_s grows linearly with the set speed between
//!    `k_sync_low` (at 0) and `k_sync_high` (at `speed_ref`): disturbances that are
//!    fractions of the ground speed need proportionally more authority at higher speed.
//! 5. **Faults.** A tower without a valid, fresh sample, a tower whose estimated speed
//!    stays below `stuck_ratio` of its modelled speed for `stuck_time` (a stuck drive), or
//!    samples whose normalised innovation squared exceeds a chi-square quantile of the
//!    estimated measurement noise, singly or summed over a persistence window (the drive does not do
//!    what the model says), or an estimated sync error beyond `max_sync` stops every
//!    drive (0 Hz) with the reason.
//!
//! The main tower keeps the paper's state-feedback path law ([`PathLaw`], eq 14-16), fed
//! with lateral and heading errors predicted forward over the sample's age.
//!
//! No allocation: fixed arrays sized by [`MAX_SUB_TOWERS`]; `step` checks every input
//! before it changes any state. The step and its phases are in `step.rs`.

use crate::control::{ParamError, PathLaw, PathParams, StepError, TowerFault};
use crate::drive::{DriveMap, DriveParams, FreqCommand, Saturation};
use crate::machine::{
    DriveCommand, IrrigatorErrors, IrrigatorInput, IrrigatorLaw, IrrigatorOutput, StopReason,
};

mod step;

/// Largest number of sub-towers.
pub use crate::control::MAX_SUB_TOWERS;

const TOWERS: usize = MAX_SUB_TOWERS + 1;
const DRIVES: usize = MAX_SUB_TOWERS + 2;
/// History length of the per-tower prediction (ticks).
const HIST: usize = 64;
/// Longest NIS persistence window (samples).
pub const MAX_NIS_WINDOW: usize = 64;

/// Parameters of [`ImprovedLaw`], SI.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImprovedParams {
    /// Number of sub-towers, 1..=128.
    pub n_towers: usize,
    /// Main-tower path law (eq 14-16).
    pub path: PathParams,
    /// Drive map of every drive.
    pub drive: DriveParams,
    /// VFD acceleration ramp, Hz/s (base frequency / acceleration time).
    pub ramp_up_hz_per_s: f64,
    /// VFD deceleration ramp, Hz/s.
    pub ramp_down_hz_per_s: f64,
    /// Sync gain at zero speed, 1/s.
    pub k_sync_low: f64,
    /// Sync gain at `speed_ref`, 1/s.
    pub k_sync_high: f64,
    /// Speed at which `k_sync_high` applies, m/s.
    pub speed_ref: f64,
    /// Neighbour (span-angle) gain, 1/s.
    pub k_neighbour: f64,
    /// Observer position gain α, (0, 1].
    pub alpha: f64,
    /// Observer bias gain β, [0, 1].
    pub beta: f64,
    /// Integral gain on the main tower's lateral error, rad/(m·s²).
    pub k_lateral_i: f64,
    /// Bound of |∫e_l dt|, m·s.
    pub max_lateral_int: f64,
    /// Bound of |d̂|, m/s.
    pub max_bias: f64,
    /// Oldest usable sample, s.
    pub max_age: f64,
    /// Prior per-axis standard deviation of an RTK fixed position, m: the measurement
    /// noise assumed until the innovations have estimated it.
    pub noise_sigma: f64,
    /// Bounds of the estimated measurement noise σ, m (the estimate is clamped).
    pub noise_sigma_min: f64,
    pub noise_sigma_max: f64,
    /// Time constant of the running innovation-variance estimate, s.
    pub noise_tau: f64,
    /// Process part of S: the drive model's speed is uncertain by this fraction of the
    /// set speed (soft ground, slip) ...
    pub speed_sigma_frac: f64,
    /// ... over this horizon (about the bias estimate's settling time), s. S gains
    /// (speed_sigma_frac · |m_k| · speed_horizon_s)².
    pub speed_horizon_s: f64,
    /// NIS persistence window, samples, 1..=[`MAX_NIS_WINDOW`].
    pub nis_window: usize,
    /// False-alarm probability of the NIS tests per window (and of the single-sample
    /// gross test per sample) under the estimated noise, (0, 0.01].
    pub nis_p: f64,
    /// Estimated |sync error| that stops the machine, m.
    pub max_sync: f64,
    /// A drive is stuck when its estimated speed is below this fraction of its model...
    pub stuck_ratio: f64,
    /// ... for this long, s.
    pub stuck_time: f64,
}

impl ImprovedParams {
    /// Defaults for the seed 000 machine with `n` sub-towers, the paper's path gains and
    /// a VFD ramp of 50 Hz in `accel_s` seconds.
    pub fn reference(n: usize, accel_s: f64) -> Self {
        let ramp = 50.0 / accel_s;
        Self {
            n_towers: n,
            path: PathParams::paper(),
            drive: DriveParams::reference(),
            ramp_up_hz_per_s: ramp,
            ramp_down_hz_per_s: ramp,
            k_sync_low: 0.08,
            k_sync_high: 0.15,
            speed_ref: 0.025,
            k_neighbour: 0.03,
            alpha: 0.1,
            beta: 0.01,
            k_lateral_i: 0.000025,
            max_lateral_int: 5.0,
            max_bias: 0.08,
            max_age: 1.5,
            noise_sigma: 0.02,
            noise_sigma_min: 0.005,
            noise_sigma_max: 0.06,
            noise_tau: 120.0,
            speed_sigma_frac: 0.1,
            speed_horizon_s: 5.0,
            nis_window: 10,
            nis_p: 1e-9,
            max_sync: 0.30,
            stuck_ratio: 0.3,
            stuck_time: 10.0,
        }
    }

    /// Validate every field.
    pub fn validate(&self) -> Result<(), ParamError> {
        chk("n_towers", self.n_towers as f64, 1.0, MAX_SUB_TOWERS as f64)?;
        self.path.validate()?;
        DriveMap::new(self.drive).map_err(|_| ParamError {
            field: "drive",
            value: f64::NAN,
            min: 0.0,
            max: 0.0,
        })?;
        chk("ramp_up_hz_per_s", self.ramp_up_hz_per_s, 1e-3, 1e4)?;
        chk("ramp_down_hz_per_s", self.ramp_down_hz_per_s, 1e-3, 1e4)?;
        chk("k_sync_low", self.k_sync_low, 0.0, 10.0)?;
        chk("k_sync_high", self.k_sync_high, 0.0, 10.0)?;
        chk("speed_ref", self.speed_ref, 1e-6, 10.0)?;
        chk("k_neighbour", self.k_neighbour, 0.0, 10.0)?;
        chk("alpha", self.alpha, 1e-6, 1.0)?;
        chk("beta", self.beta, 0.0, 1.0)?;
        chk("k_lateral_i", self.k_lateral_i, 0.0, 1.0)?;
        chk("max_lateral_int", self.max_lateral_int, 0.0, 1e6)?;
        chk("max_bias", self.max_bias, 0.0, 10.0)?;
        chk("max_age", self.max_age, 1e-3, 60.0)?;
        chk("noise_sigma_min", self.noise_sigma_min, 1e-4, 1.0)?;
        chk(
            "noise_sigma_max",
            self.noise_sigma_max,
            self.noise_sigma_min,
            1.0,
        )?;
        chk(
            "noise_sigma",
            self.noise_sigma,
            self.noise_sigma_min,
            self.noise_sigma_max,
        )?;
        chk("noise_tau", self.noise_tau, 1.0, 3600.0)?;
        chk("speed_sigma_frac", self.speed_sigma_frac, 0.0, 10.0)?;
        chk("speed_horizon_s", self.speed_horizon_s, 0.0, 600.0)?;
        chk(
            "nis_window",
            self.nis_window as f64,
            1.0,
            MAX_NIS_WINDOW as f64,
        )?;
        chk("nis_p", self.nis_p, 1e-15, 0.01)?;
        chk("max_sync", self.max_sync, 1e-3, 100.0)?;
        chk("stuck_ratio", self.stuck_ratio, 0.0, 1.0)?;
        chk("stuck_time", self.stuck_time, 1e-3, 3600.0)?;
        Ok(())
    }
}

/// Chi-square 1-dof quantile at upper-tail probability 1e-3.
const CHI2_1_P1E3: f64 = 10.828;

/// Upper-tail standard normal quantile z with P(Z > z) = p, p in (0, 0.5]
/// (Abramowitz & Stegun 26.2.23, |error| < 4.5e-4).
fn normal_upper_quantile(p: f64) -> f64 {
    let t = libm::sqrt(-2.0 * libm::log(p));
    t - (2.515517 + 0.802853 * t + 0.010328 * t * t)
        / (1.0 + 1.432788 * t + 0.189269 * t * t + 0.001308 * t * t * t)
}

/// Chi-square quantile with `k` degrees of freedom at upper-tail probability `p`: the
/// exact z² for k = 1 (two-sided normal tail), Wilson-Hilferty for k ≥ 2.
pub fn chi2_quantile(k: usize, p: f64) -> f64 {
    if k <= 1 {
        let z = normal_upper_quantile(p / 2.0);
        return z * z;
    }
    let k = k as f64;
    let z = normal_upper_quantile(p);
    let c = 2.0 / (9.0 * k);
    let b = 1.0 - c + z * libm::sqrt(c);
    k * b * b * b
}

fn chk(field: &'static str, value: f64, min: f64, max: f64) -> Result<(), ParamError> {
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

/// One tower's newest sample: the same type every irrigator law takes
/// (`crate::machine::TowerSample`; `age` is now − epoch, `heading_error` θ − θ_s).
pub use crate::machine::TowerSample;

/// Why the law stopped the machine.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ImprovedFault {
    /// A tower's pose is unusable.
    Tower { index: usize, reason: TowerFault },
    /// Tower `index`'s samples disagree with the drive model beyond the noise: the
    /// normalised innovation squared (single sample, or summed over the persistence
    /// window) exceeded its chi-square quantile. `innovation` is the last sample's, m;
    /// `nis` the statistic that tripped and `limit` its quantile.
    ModelMismatch {
        index: usize,
        innovation: f64,
        nis: f64,
        limit: f64,
    },
    /// A drive does not move the tower as commanded.
    DriveStuck { drive: usize },
    /// Estimated sync error beyond the limit, m.
    SyncLimit { index: usize, e_s: f64 },
    /// The path law refused (heading error too large etc.).
    Path(StepError),
}

/// Output of one step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImprovedOutput {
    /// Commanded ground speed per drive (0 main left, 1 main right, 1 + i sub-tower i), m/s.
    pub speeds: [f64; DRIVES],
    /// Frequency command per drive.
    pub freq: [FreqCommand; DRIVES],
    /// Estimated e_l, e_θ (main tower) and e_s,i (index i - 1).
    pub e_l: f64,
    pub e_theta: f64,
    pub e_s: [f64; MAX_SUB_TOWERS],
    /// Estimated speed bias per tower (0 main), m/s.
    pub bias: [f64; TOWERS],
    /// Set when the machine must stop: every command is 0 Hz.
    pub fault: Option<ImprovedFault>,
}

/// The improved irrigator law.
#[derive(Debug, Clone)]
pub struct ImprovedLaw {
    p: ImprovedParams,
    map: DriveMap,
    path: PathLaw,
    /// Modelled output frequency per drive (signed), Hz.
    out_hz: [f64; DRIVES],
    /// Last command per drive (signed), Hz.
    cmd_hz: [f64; DRIVES],
    /// Estimated along-track position and bias per tower.
    xh: [f64; TOWERS],
    dh: [f64; TOWERS],
    /// Epoch of the last sample used per tower (law clock), s.
    last_epoch: [f64; TOWERS],
    /// Ring of (time, x̂) per tower.
    hist_t: [f64; HIST],
    hist_x: [[f64; TOWERS]; HIST],
    head: usize,
    filled: usize,
    /// Law clock, s.
    now: f64,
    stuck_for: [f64; DRIVES],
    initialised: bool,
    /// Last main-tower yaw-rate command, rad/s.
    omega: f64,
    /// ∫ e_l dt, m·s.
    lat_int: f64,
    /// Running estimate of the innovation variance S per tower, m².
    s_hat: [f64; TOWERS],
    /// Ring of the last NIS values per tower and their sum.
    nis_ring: [[f64; MAX_NIS_WINDOW]; TOWERS],
    nis_sum: [f64; TOWERS],
    nis_head: [usize; TOWERS],
    /// Samples seen per tower (saturating).
    n_samples: [u32; TOWERS],
    /// Chi-square quantiles: single sample (1 dof) and window (`nis_window` dof).
    gate_one: f64,
    gate_window: f64,
}

impl ImprovedLaw {
    pub fn new(p: ImprovedParams) -> Result<Self, ParamError> {
        p.validate()?;
        let map = DriveMap::new(p.drive).map_err(|_| ParamError {
            field: "drive",
            value: f64::NAN,
            min: 0.0,
            max: 0.0,
        })?;
        Ok(Self {
            p,
            map,
            path: PathLaw::new(p.path)?,
            out_hz: [0.0; DRIVES],
            cmd_hz: [0.0; DRIVES],
            xh: [0.0; TOWERS],
            dh: [0.0; TOWERS],
            last_epoch: [f64::NEG_INFINITY; TOWERS],
            hist_t: [0.0; HIST],
            hist_x: [[0.0; TOWERS]; HIST],
            head: 0,
            filled: 0,
            now: 0.0,
            stuck_for: [0.0; DRIVES],
            initialised: false,
            omega: 0.0,
            lat_int: 0.0,
            s_hat: [Self::s_prior(&p); TOWERS],
            nis_ring: [[0.0; MAX_NIS_WINDOW]; TOWERS],
            nis_sum: [0.0; TOWERS],
            nis_head: [0; TOWERS],
            n_samples: [0; TOWERS],
            gate_one: chi2_quantile(1, p.nis_p),
            gate_window: chi2_quantile(p.nis_window, p.nis_p),
        })
    }

    /// Innovation variance S = H P Hᵀ + R of the prior noise: with the α-β observer at
    /// steady state (P = α R / (1 - α) of the one-step prediction, H = 1) this is
    /// R / (1 - α).
    fn s_prior(p: &ImprovedParams) -> f64 {
        p.noise_sigma * p.noise_sigma / (1.0 - p.alpha.min(0.99))
    }

    /// Estimated per-axis measurement noise σ of tower k, m (from its innovations).
    pub fn noise_sigma(&self, k: usize) -> f64 {
        libm::sqrt(self.s_hat[k] * (1.0 - self.p.alpha.min(0.99)))
    }

    /// Chi-square quantiles of the single-sample and the windowed NIS test.
    pub fn nis_limits(&self) -> (f64, f64) {
        (self.gate_one, self.gate_window)
    }

    pub fn params(&self) -> &ImprovedParams {
        &self.p
    }

    /// Forget every estimate; the drives are assumed stopped.
    pub fn reset(&mut self) {
        let p = self.p;
        let map = self.map;
        let path = {
            let mut l = self.path;
            l.reset();
            l
        };
        *self = Self {
            p,
            map,
            path,
            out_hz: [0.0; DRIVES],
            cmd_hz: [0.0; DRIVES],
            xh: [0.0; TOWERS],
            dh: [0.0; TOWERS],
            last_epoch: [f64::NEG_INFINITY; TOWERS],
            hist_t: [0.0; HIST],
            hist_x: [[0.0; TOWERS]; HIST],
            head: 0,
            filled: 0,
            now: 0.0,
            stuck_for: [0.0; DRIVES],
            initialised: false,
            omega: 0.0,
            lat_int: 0.0,
            // The receivers' noise is not a property of the motion: the estimate
            // survives a re-arm; the persistence windows start empty.
            s_hat: self.s_hat,
            nis_ring: [[0.0; MAX_NIS_WINDOW]; TOWERS],
            nis_sum: [0.0; TOWERS],
            nis_head: [0; TOWERS],
            n_samples: [0; TOWERS],
            gate_one: self.gate_one,
            gate_window: self.gate_window,
        };
    }

    fn k_sync(&self, v_s: f64) -> f64 {
        let r = (libm::fabs(v_s) / self.p.speed_ref).min(1.0);
        self.p.k_sync_low + (self.p.k_sync_high - self.p.k_sync_low) * r
    }

    /// Modelled ground speed of a drive from its modelled output frequency, m/s.
    fn model_speed(&self, k: usize) -> f64 {
        self.map.freq_to_speed(self.out_hz[k]).unwrap_or(0.0)
    }

    /// Prediction of tower k's x̂ at time t from the history (nearest older entry).
    fn x_at(&self, k: usize, t: f64) -> f64 {
        let mut best = self.xh[k];
        for j in 0..self.filled {
            let idx = (self.head + HIST - 1 - j) % HIST;
            best = self.hist_x[idx][k];
            if self.hist_t[idx] <= t {
                break;
            }
        }
        best
    }

    fn stopped(&self, fault: ImprovedFault, e_l: f64, e_theta: f64) -> ImprovedOutput {
        let mut e_s = [0.0; MAX_SUB_TOWERS];
        for (i, e) in e_s.iter_mut().enumerate().take(self.p.n_towers) {
            *e = self.xh[i + 1] - self.xh[0];
        }
        ImprovedOutput {
            speeds: [0.0; DRIVES],
            freq: [FreqCommand::STOP; DRIVES],
            e_l,
            e_theta,
            e_s,
            bias: self.dh,
            fault: Some(fault),
        }
    }

    /// Command every drive to 0 Hz in the model (the machine is being stopped).
    fn halt(&mut self) {
        self.cmd_hz = [0.0; DRIVES];
    }
}

/// The improved law behind the common irrigator interface, so the kernel (and the
/// safety latch of `crate::machine::IrrigatorController`) runs it exactly like the
/// paper's law. `input.time` is not used: the law keeps its own clock from `dt`.
impl IrrigatorLaw for ImprovedLaw {
    fn n_sub(&self) -> usize {
        self.p.n_towers
    }

    fn step(&mut self, input: &IrrigatorInput, dt: f64) -> Result<IrrigatorOutput, StepError> {
        let n = self.p.n_towers;
        let out = ImprovedLaw::step(self, &input.towers, input.v_s, dt)?;
        if let Some(f) = out.fault {
            let reason = match f {
                ImprovedFault::Tower { index, reason } => StopReason::Tower {
                    index,
                    fault: reason,
                },
                ImprovedFault::Path(e) => StopReason::Step(e),
                other => StopReason::Supervision(other),
            };
            return Ok(IrrigatorOutput::stopped(n, reason));
        }
        let cmd = |k: usize| DriveCommand {
            speed: out.speeds[k],
            freq: out.freq[k],
        };
        let mut sub = heapless::Vec::new();
        let mut sync = heapless::Vec::new();
        for i in 0..n {
            // n <= MAX_SUB_TOWERS, validated at construction
            let _ = sub.push(cmd(i + 2));
            let _ = sync.push(out.e_s[i]);
        }
        let saturated = out.freq[..n + 2]
            .iter()
            .any(|f| f.saturated != Saturation::None);
        Ok(IrrigatorOutput {
            main_left: cmd(0),
            main_right: cmd(1),
            sub,
            errors: IrrigatorErrors {
                e_l: out.e_l,
                e_theta: out.e_theta,
                sync,
            },
            stop: None,
            saturated,
        })
    }

    fn reset(&mut self) {
        ImprovedLaw::reset(self);
    }

    /// The law stops on its estimated sync error (`max_sync`); the controller's check
    /// of the raw measured difference x_i - x_0 is a backstop, widened by the
    /// single-sample gate's z times the estimated σ of that difference, so that noise
    /// alone (p = `nis_p` per sample) cannot trip it.
    fn measured_sync_margin(&self, index: usize) -> f64 {
        if index == 0 || index > self.p.n_towers {
            return 0.0;
        }
        let (s0, si) = (self.noise_sigma(0), self.noise_sigma(index));
        libm::sqrt(self.gate_one) * libm::sqrt(s0 * s0 + si * si)
    }
}

#[cfg(test)]
#[allow(clippy::needless_range_loop)]
mod tests;
