//! Positional PID of the sprayer, seed 001 eq 7, and the heading projection of eq 8.
//!
//! Eq 7 is written per sample: u_k = k_p e_k + k_i Σ e_j + k_d (e_k − e_k−1). This
//! implementation is its continuous-time form with `dt` passed in,
//!
//! u = K_P e + K_I ∫e dt + K_D (e_k − e_k−1) / dt,
//!
//! which equals eq 7 exactly when dt is the paper's sample period and the gains are
//! converted by [`PidGains::from_per_sample`]. The first step after `new`/`reset` has
//! no derivative term (no previous error), so a step in the set point does not kick.
//!
//! Anti-windup: conditional integration. When the output is clamped and the error has
//! the sign that drives it further into the clamp, the integral is not advanced.

use super::{MAX_DT, ParamError, PidGains, StepError, check_dt, check_finite, check_param, clamp};

/// Parameters of [`Pid`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PidParams {
    /// Continuous-time gains. Each in [0, 1e4].
    pub gains: PidGains,
    /// Lowest output, in [−1e6, out_max).
    pub out_min: f64,
    /// Highest output, in (out_min, 1e6].
    pub out_max: f64,
}

impl PidParams {
    /// Validate every field.
    pub fn validate(&self) -> Result<(), ParamError> {
        check_param("gains.kp", self.gains.kp, 0.0, 1e4)?;
        check_param("gains.ki", self.gains.ki, 0.0, 1e4)?;
        check_param("gains.kd", self.gains.kd, 0.0, 1e4)?;
        check_param("out_max", self.out_max, -1e6, 1e6)?;
        check_param("out_min", self.out_min, -1e6, self.out_max - 1e-12)?;
        Ok(())
    }
}

/// Output of one PID step.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PidOutput {
    /// Control output after clamping.
    pub u: f64,
    /// Proportional term.
    pub p: f64,
    /// Integral term.
    pub i: f64,
    /// Derivative term.
    pub d: f64,
    /// The output was clamped.
    pub saturated: bool,
}

/// Positional PID.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pid {
    params: PidParams,
    integral: f64,
    prev_error: Option<f64>,
}

impl Pid {
    /// Build from validated parameters.
    pub fn new(params: PidParams) -> Result<Self, ParamError> {
        params.validate()?;
        Ok(Self {
            params,
            integral: 0.0,
            prev_error: None,
        })
    }

    /// The parameters in use.
    pub fn params(&self) -> &PidParams {
        &self.params
    }

    /// ∫ e dt so far.
    pub fn integral(&self) -> f64 {
        self.integral
    }

    /// One step on the error `e` (set point minus measurement, in the caller's unit).
    pub fn step(&mut self, e: f64, dt: f64) -> Result<PidOutput, StepError> {
        check_finite("error", e)?;
        check_dt(dt, MAX_DT)?;
        let g = self.params.gains;
        let p = g.kp * e;
        let d = match self.prev_error {
            Some(prev) => g.kd * (e - prev) / dt,
            None => 0.0,
        };
        let new_integral = self.integral + e * dt;
        let raw = p + g.ki * new_integral + d;
        let (u, sat) = clamp(raw, self.params.out_min, self.params.out_max);
        let winding =
            (raw > self.params.out_max && e > 0.0) || (raw < self.params.out_min && e < 0.0);
        let (integral, u) = if sat && winding {
            let raw = p + g.ki * self.integral + d;
            (
                self.integral,
                clamp(raw, self.params.out_min, self.params.out_max).0,
            )
        } else {
            (new_integral, u)
        };
        self.integral = integral;
        self.prev_error = Some(e);
        Ok(PidOutput {
            u,
            p,
            i: g.ki * integral,
            d,
            saturated: sat,
        })
    }

    /// Zero the integral and forget the previous error.
    pub fn reset(&mut self) {
        self.integral = 0.0;
        self.prev_error = None;
    }
}

/// Eq 8: split a speed command `u_v` along heading `theta` (rad) into
/// (u_x, u_y) = (u_v cos θ, u_v sin θ).
pub fn project_by_heading(u_v: f64, theta: f64) -> (f64, f64) {
    (u_v * libm::cos(theta), u_v * libm::sin(theta))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::PaperGains;

    fn paper_pid(lim: f64) -> Pid {
        Pid::new(PidParams {
            gains: PaperGains::sprayer_pid(),
            out_min: -lim,
            out_max: lim,
        })
        .unwrap()
    }

    #[test]
    fn matches_per_sample_eq7_at_paper_period() {
        let t = PaperGains::SPRAYER_SAMPLE_PERIOD;
        let mut pid = paper_pid(100.0);
        let errs = [0.3, 0.1, -0.2, 0.05, 0.4];
        let (mut sum, mut prev) = (0.0, None::<f64>);
        for e in errs {
            sum += e;
            let d = prev.map_or(0.0, |p| 0.01 * (e - p));
            let expected = 0.5 * e + 0.02 * sum + d;
            let got = pid.step(e, t).unwrap().u;
            assert!((got - expected).abs() < 1e-12, "{got} vs {expected}");
            prev = Some(e);
        }
    }

    #[test]
    fn rate_independent_integral() {
        // The same constant error over 1 s gives the same integral at 10 Hz and 100 Hz.
        let mut a = paper_pid(100.0);
        let mut b = paper_pid(100.0);
        for _ in 0..10 {
            a.step(0.2, 0.1).unwrap();
        }
        for _ in 0..100 {
            b.step(0.2, 0.01).unwrap();
        }
        assert!((a.integral() - b.integral()).abs() < 1e-12);
        assert!((a.integral() - 0.2).abs() < 1e-12);
    }

    #[test]
    fn anti_windup() {
        let mut pid = paper_pid(0.1);
        for _ in 0..1000 {
            let o = pid.step(1.0, 0.1).unwrap();
            assert_eq!(o.u, 0.1);
        }
        // p alone (0.5) saturates, so the integral never moved
        assert_eq!(pid.integral(), 0.0);
        // error reverses: the output leaves the clamp at once
        let o = pid.step(-0.1, 0.1).unwrap();
        assert!(o.u < 0.0);
    }

    #[test]
    fn rejects_non_finite_before_state_change() {
        let mut pid = paper_pid(1.0);
        pid.step(0.1, 0.1).unwrap();
        let before = pid;
        assert!(pid.step(f64::NAN, 0.1).is_err());
        assert!(pid.step(0.1, f64::NAN).is_err());
        assert!(pid.step(0.1, 0.0).is_err());
        assert_eq!(pid, before);
        pid.reset();
        assert_eq!(pid.integral(), 0.0);
        // after reset there is no derivative kick
        assert_eq!(pid.step(1.0, 0.1).unwrap().d, 0.0);
    }

    #[test]
    fn params_validation() {
        let p = PidParams {
            gains: PidGains {
                kp: -1.0,
                ki: 0.0,
                kd: 0.0,
            },
            out_min: -1.0,
            out_max: 1.0,
        };
        assert_eq!(Pid::new(p).unwrap_err().field, "gains.kp");
        let p = PidParams {
            gains: PaperGains::sprayer_pid(),
            out_min: 1.0,
            out_max: 1.0,
        };
        assert_eq!(Pid::new(p).unwrap_err().field, "out_min");
    }

    #[test]
    fn projection_eq8() {
        let (x, y) = project_by_heading(2.0, core::f64::consts::FRAC_PI_6);
        assert!((x - 3f64.sqrt()).abs() < 1e-12);
        assert!((y - 1.0).abs() < 1e-12);
        let (x, y) = project_by_heading(1.0, -core::f64::consts::FRAC_PI_2);
        assert!(x.abs() < 1e-12 && (y + 1.0).abs() < 1e-12);
    }
}
