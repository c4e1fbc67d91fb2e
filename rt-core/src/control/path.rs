//! Main-tower path law of the irrigator, seed 000 eq 14-16.
//!
//! Frame: the navigation frame of path AB, X along AB (direction of travel), Y to the
//! left of travel, angles counter-clockwise from X. e_l = y_0 (m, positive = main
//! tower left of the path), e_θ = θ_0 − θ_s (rad, positive = pointing left of AB),
//! ω positive counter-clockwise, which is what eq 2 gives for v_r > v_l.
//!
//! Sign: linearised about the path the tower obeys ẏ = v e_θ and ė_θ = ω. The paper's
//! ω = +(K_l e_l + K_θ e_θ) with positive gains gives s² − K_θ s − v K_l, unstable in
//! this frame. We use negative feedback
//!
//! ω = −(sgn(v) K_l e_l + K_θ e_θ)            (eq 14, sign fixed)
//!
//! which gives s² + K_θ s + |v| K_l: both coefficients positive, hence stable for any
//! positive gains and any speed (sgn(v) keeps it stable when driving in reverse).
//!
//! Forward speed v_0 = v_s / cos e_θ (eq 15), refused when |e_θ| exceeds
//! `max_heading_error` (a tower 60° off its path is a fault, not a control problem).
//! Wheels: v_r,l = v_0 ± ω W_s / 2 (eq 16).
//!
//! Limits: |ω| ≤ `max_yaw_rate`; if a wheel would exceed `max_wheel_speed` the common
//! speed v_0 is reduced first so that the commanded turn is kept, and only then are the
//! wheels clamped. The law has no integrator, hence no windup.

use super::{MAX_DT, ParamError, StepError, check_dt, check_finite, check_param, clamp};

/// Parameters of [`PathLaw`], SI.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PathParams {
    /// Lateral-error gain K_l, rad/(m·s), in (0, 10].
    pub k_l: f64,
    /// Heading-error gain K_θ, 1/s, in (0, 10].
    pub k_theta: f64,
    /// Main-tower track width W_s, m, in [0.1, 50].
    pub track_width: f64,
    /// Largest yaw-rate command, rad/s, in (0, 1].
    pub max_yaw_rate: f64,
    /// Largest wheel speed magnitude, m/s, in (0, 10].
    pub max_wheel_speed: f64,
    /// Largest accepted |e_θ|, rad, in (0, 1.4] (1.4 rad ≈ 80°).
    pub max_heading_error: f64,
}

impl PathParams {
    /// Seed 000 machine (W_s = 2.9 m) with the paper's gains converted to SI, a yaw-rate
    /// limit of 0.02 rad/s, the 120 Hz wheel speed (0.0729 m/s) and a 30° heading limit.
    pub fn paper() -> Self {
        let g = super::PaperGains::irrigator();
        Self {
            k_l: g.k_l,
            k_theta: g.k_theta,
            track_width: 2.9,
            max_yaw_rate: 0.02,
            max_wheel_speed: 0.0729,
            max_heading_error: 30f64.to_radians(),
        }
    }

    /// Validate every field.
    pub fn validate(&self) -> Result<(), ParamError> {
        check_param("k_l", self.k_l, f64::MIN_POSITIVE, 10.0)?;
        check_param("k_theta", self.k_theta, f64::MIN_POSITIVE, 10.0)?;
        check_param("track_width", self.track_width, 0.1, 50.0)?;
        check_param("max_yaw_rate", self.max_yaw_rate, f64::MIN_POSITIVE, 1.0)?;
        check_param(
            "max_wheel_speed",
            self.max_wheel_speed,
            f64::MIN_POSITIVE,
            10.0,
        )?;
        check_param(
            "max_heading_error",
            self.max_heading_error,
            f64::MIN_POSITIVE,
            1.4,
        )?;
        Ok(())
    }
}

/// Input of one step: errors in the navigation frame and the set speed along the path.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PathInput {
    /// Lateral error e_l = y_0 in the nav frame, m (positive = left of the path).
    pub e_l: f64,
    /// Heading error e_θ = θ_0 − θ_s, rad, wrapped to (−π, π].
    pub e_theta: f64,
    /// Set speed along the path v_s, m/s (negative = reverse).
    pub v_s: f64,
}

/// Output of one step.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PathOutput {
    /// Yaw-rate command after limiting, rad/s (CCW positive).
    pub omega: f64,
    /// Common forward speed after limiting, m/s.
    pub v0: f64,
    /// Right wheel speed, m/s.
    pub v_right: f64,
    /// Left wheel speed, m/s.
    pub v_left: f64,
    /// Some limit was active.
    pub saturated: bool,
}

/// The main-tower state-feedback path law.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PathLaw {
    params: PathParams,
    last: PathOutput,
}

impl PathLaw {
    /// Build from validated parameters.
    pub fn new(params: PathParams) -> Result<Self, ParamError> {
        params.validate()?;
        Ok(Self {
            params,
            last: PathOutput::default(),
        })
    }

    /// The parameters in use.
    pub fn params(&self) -> &PathParams {
        &self.params
    }

    /// The last output (zero after `new` and `reset`).
    pub fn last(&self) -> PathOutput {
        self.last
    }

    /// Unlimited eq 14 with the negative-feedback sign of this frame.
    pub fn yaw_rate_command(&self, e_l: f64, e_theta: f64, v_s: f64) -> f64 {
        let dir = if v_s < 0.0 { -1.0 } else { 1.0 };
        -(dir * self.params.k_l * e_l + self.params.k_theta * e_theta)
    }

    /// One step. `dt` is checked (0 < dt ≤ 10 s) though the law itself is static.
    pub fn step(&mut self, input: PathInput, dt: f64) -> Result<PathOutput, StepError> {
        check_finite("e_l", input.e_l)?;
        check_finite("e_theta", input.e_theta)?;
        check_finite("v_s", input.v_s)?;
        check_dt(dt, MAX_DT)?;
        let p = &self.params;
        if input.e_theta.abs() > p.max_heading_error {
            return Err(StepError::HeadingErrorTooLarge {
                e_theta: input.e_theta,
                limit: p.max_heading_error,
            });
        }
        if input.v_s.abs() > p.max_wheel_speed {
            return Err(StepError::OutOfRange {
                input: "v_s",
                value: input.v_s,
                min: -p.max_wheel_speed,
                max: p.max_wheel_speed,
            });
        }

        let (omega, mut sat) = clamp(
            self.yaw_rate_command(input.e_l, input.e_theta, input.v_s),
            -p.max_yaw_rate,
            p.max_yaw_rate,
        );
        let mut v0 = input.v_s / libm::cos(input.e_theta);
        let half = (omega * p.track_width / 2.0).abs();
        let over = v0 + half - p.max_wheel_speed;
        if over > 0.0 {
            v0 -= over;
            sat = true;
        }
        let under = -p.max_wheel_speed - (v0 - half);
        if under > 0.0 {
            v0 += under;
            sat = true;
        }
        let (v_right, s_r) = clamp(
            v0 + omega * p.track_width / 2.0,
            -p.max_wheel_speed,
            p.max_wheel_speed,
        );
        let (v_left, s_l) = clamp(
            v0 - omega * p.track_width / 2.0,
            -p.max_wheel_speed,
            p.max_wheel_speed,
        );
        let out = PathOutput {
            omega,
            v0,
            v_right,
            v_left,
            saturated: sat || s_r || s_l,
        };
        self.last = out;
        Ok(out)
    }

    /// Forget the last output.
    pub fn reset(&mut self) {
        self.last = PathOutput::default();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn law() -> PathLaw {
        PathLaw::new(PathParams::paper()).unwrap()
    }

    #[test]
    fn left_of_path_turns_right() {
        // e_l > 0 (left of AB): the law must turn clockwise (ω < 0): right wheel slower.
        let mut l = law();
        let o = l
            .step(
                PathInput {
                    e_l: 0.1,
                    e_theta: 0.0,
                    v_s: 0.025,
                },
                0.1,
            )
            .unwrap();
        assert!((o.omega - (-0.008 * 0.1)).abs() < 1e-15);
        assert!(o.v_right < o.v_left);
        // eq 16 by hand: v_r,l = 0.025 ∓ 0.0008 * 2.9 / 2
        assert!((o.v_right - (0.025 - 0.00116)).abs() < 1e-12);
        assert!((o.v_left - (0.025 + 0.00116)).abs() < 1e-12);
        // eq 2 back: (v_r - v_l) / W_s = ω, (v_r + v_l) / 2 = v0
        assert!(((o.v_right - o.v_left) / 2.9 - o.omega).abs() < 1e-15);
        assert!(((o.v_right + o.v_left) / 2.0 - o.v0).abs() < 1e-15);
    }

    #[test]
    fn heading_left_turns_right_and_speed_compensates() {
        let mut l = law();
        let e = 5f64.to_radians();
        let o = l
            .step(
                PathInput {
                    e_l: 0.0,
                    e_theta: e,
                    v_s: 0.02,
                },
                0.1,
            )
            .unwrap();
        assert!((o.omega + 0.86 / 60.0 * e).abs() < 1e-15);
        assert!((o.v0 - 0.02 / e.cos()).abs() < 1e-15);
    }

    #[test]
    fn reverse_keeps_negative_feedback_on_lateral_error() {
        // Driving backwards along X (v < 0), a tower left of the path must yaw CCW so
        // that its (reversed) motion carries it right: ẏ = v·e_θ with v < 0.
        let l = law();
        assert!(l.yaw_rate_command(0.1, 0.0, -0.02) > 0.0);
        assert!(l.yaw_rate_command(0.1, 0.0, 0.02) < 0.0);
        // heading term keeps its sign
        assert!(l.yaw_rate_command(0.0, 0.1, -0.02) < 0.0);
    }

    #[test]
    fn limits_keep_turn_and_cap_wheels() {
        let mut l = law();
        let o = l
            .step(
                PathInput {
                    e_l: 100.0,
                    e_theta: 0.0,
                    v_s: 0.07,
                },
                0.1,
            )
            .unwrap();
        assert!(o.saturated);
        assert_eq!(o.omega, -0.02);
        assert!(o.v_left <= 0.0729 + 1e-15 && o.v_right <= 0.0729 + 1e-15);
        // the turn is preserved even though v0 had to drop
        assert!(((o.v_right - o.v_left) / 2.9 - o.omega).abs() < 1e-12);
    }

    #[test]
    fn rejects_bad_input_without_state_change() {
        let mut l = law();
        let good = PathInput {
            e_l: 0.1,
            e_theta: 0.0,
            v_s: 0.02,
        };
        let before = l.step(good, 0.1).unwrap();
        for bad in [
            PathInput {
                e_l: f64::NAN,
                ..good
            },
            PathInput {
                e_theta: f64::INFINITY,
                ..good
            },
            PathInput {
                v_s: f64::NAN,
                ..good
            },
        ] {
            assert!(matches!(l.step(bad, 0.1), Err(StepError::NonFinite { .. })));
            assert_eq!(l.last(), before);
        }
        assert!(matches!(
            l.step(
                PathInput {
                    e_theta: 1.2,
                    ..good
                },
                0.1
            ),
            Err(StepError::HeadingErrorTooLarge { .. })
        ));
        assert!(matches!(l.step(good, 0.0), Err(StepError::BadDt { .. })));
        assert!(matches!(
            l.step(PathInput { v_s: 1.0, ..good }, 0.1),
            Err(StepError::OutOfRange { input: "v_s", .. })
        ));
        assert_eq!(l.last(), before);
        l.reset();
        assert_eq!(l.last(), PathOutput::default());
    }

    #[test]
    fn params_validation_names_field() {
        let mut p = PathParams::paper();
        p.k_theta = -0.1;
        assert_eq!(PathLaw::new(p).unwrap_err().field, "k_theta");
        let mut p = PathParams::paper();
        p.track_width = 0.0;
        assert_eq!(PathLaw::new(p).unwrap_err().field, "track_width");
    }

    /// Closed loop on the linearised unicycle ẏ = v sin e_θ, ė_θ = ω: converges with
    /// our sign, diverges with the paper's printed sign.
    #[test]
    fn closed_loop_sign_proof() {
        fn run(sign: f64) -> f64 {
            let p = PathParams::paper();
            let l = PathLaw::new(p).unwrap();
            let (mut y, mut th) = (0.5f64, 0.0f64);
            let v = 0.025;
            let dt = 1.0;
            for _ in 0..3600 {
                let w = sign * l.yaw_rate_command(y, th, v);
                y += v * th.sin() * dt;
                th += w * dt;
            }
            y.abs()
        }
        assert!(run(1.0) < 0.01, "negative feedback must converge");
        assert!(
            run(-1.0) > 0.5,
            "the printed sign must diverge in this frame"
        );
    }
}
