//! Sub-tower cascade PI of the irrigator, seed 000 eq 17-22, for N sub-towers.
//!
//! Sync error of sub-tower i: e_s,i = x_i − x_0 in the nav frame (m, positive = ahead
//! of the main tower). Control speed (eq 22, continuous-time form):
//!
//! v_c,i = v_c,0 − (K_p e_s,i + K_i ∫ e_s,i dt)
//!
//! A tower ahead (e_s,i > 0) is slowed down: ė_s,i = v_i − v_0 = −K_p e_s,i − …, so the
//! loop is negative feedback for positive gains. The paper writes a per-sample sum
//! Σ e_s,i; [`crate::control::gains`] says how its K_i maps to the K_i here.
//!
//! The paper derives eq 22 from a cascade in which tower i follows tower i−1 on the
//! relative error e_s,i − e_s,i−1 (eq 19-21). [`RecursiveCascade`] implements that
//! form literally; the tests prove both give the same speeds.
//!
//! Anti-windup: conditional integration. The integral of tower i is not advanced when
//! the tower's speed is clamped and the new error would push it further into the
//! clamp; the integral is also bounded by `max_integral`.

use heapless::Vec;

use super::{MAX_DT, ParamError, StepError, check_dt, check_finite, check_param, clamp};

/// Largest number of sub-towers any controller supports.
pub const MAX_SUB_TOWERS: usize = 128;

/// Parameters of [`SubTowerCascade`] and [`RecursiveCascade`], SI.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CascadeParams {
    /// Number of sub-towers N, in [1, 128].
    pub n_towers: usize,
    /// Proportional gain K_p, 1/s, in [0, 100].
    pub k_p: f64,
    /// Integral gain K_i, 1/s², in [0, 100].
    pub k_i: f64,
    /// Lowest tower speed, m/s, in [−10, max_speed).
    pub min_speed: f64,
    /// Highest tower speed, m/s, in (min_speed, 10].
    pub max_speed: f64,
    /// Bound of |∫ e dt| per tower, m·s, in (0, 1e6].
    pub max_integral: f64,
}

impl CascadeParams {
    /// Seed 000 machine (4 sub-towers) with the paper's K_p, K_i in SI, wheels between 0
    /// and 0.0729 m/s (6-120 Hz is forward only), and a 10 m·s integral bound.
    pub fn paper() -> Self {
        let g = super::PaperGains::irrigator();
        Self {
            n_towers: 4,
            k_p: g.k_p,
            k_i: g.k_i,
            min_speed: 0.0,
            max_speed: 0.0729,
            max_integral: 10.0,
        }
    }

    /// Validate every field.
    pub fn validate(&self) -> Result<(), ParamError> {
        check_param("n_towers", self.n_towers as f64, 1.0, MAX_SUB_TOWERS as f64)?;
        check_param("k_p", self.k_p, 0.0, 100.0)?;
        check_param("k_i", self.k_i, 0.0, 100.0)?;
        check_param("max_speed", self.max_speed, -10.0, 10.0)?;
        check_param("min_speed", self.min_speed, -10.0, self.max_speed - 1e-9)?;
        check_param("max_integral", self.max_integral, f64::MIN_POSITIVE, 1e6)?;
        Ok(())
    }

    fn check_inputs(&self, v_c0: f64, sync_errors: &[f64], dt: f64) -> Result<(), StepError> {
        check_finite("v_c0", v_c0)?;
        if sync_errors.len() != self.n_towers {
            return Err(StepError::TowerCount {
                got: sync_errors.len(),
                expected: self.n_towers,
            });
        }
        for &e in sync_errors {
            check_finite("sync_error", e)?;
        }
        check_dt(dt, MAX_DT)
    }
}

/// Output of one cascade step.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct CascadeOutput {
    /// Control speed v_c,i of sub-tower i at index i−1, m/s.
    pub speeds: Vec<f64, MAX_SUB_TOWERS>,
    /// Unclamped correction K_p e_s,i + K_i ∫e_s,i, m/s.
    pub corrections: Vec<f64, MAX_SUB_TOWERS>,
    /// Some tower's speed was clamped.
    pub saturated: bool,
}

/// The cascade PI in its closed form, eq 22.
#[derive(Debug, Clone, PartialEq)]
pub struct SubTowerCascade {
    params: CascadeParams,
    integrals: [f64; MAX_SUB_TOWERS],
}

impl SubTowerCascade {
    /// Build from validated parameters.
    pub fn new(params: CascadeParams) -> Result<Self, ParamError> {
        params.validate()?;
        Ok(Self {
            params,
            integrals: [0.0; MAX_SUB_TOWERS],
        })
    }

    /// The parameters in use.
    pub fn params(&self) -> &CascadeParams {
        &self.params
    }

    /// ∫ e_s,i dt per tower (index i−1), m·s.
    pub fn integrals(&self) -> &[f64] {
        &self.integrals[..self.params.n_towers]
    }

    /// One step: `v_c0` is the main tower's control speed, `sync_errors[i-1]` is e_s,i.
    pub fn step(
        &mut self,
        v_c0: f64,
        sync_errors: &[f64],
        dt: f64,
    ) -> Result<CascadeOutput, StepError> {
        let mut out = CascadeOutput::default();
        out.saturated = self.step_each(v_c0, sync_errors, dt, |_, v, corr| {
            // Capacity is MAX_SUB_TOWERS and n_towers <= MAX_SUB_TOWERS (validated).
            let _ = out.speeds.push(v);
            let _ = out.corrections.push(corr);
        })?;
        Ok(out)
    }

    /// [`SubTowerCascade::step`] without building a [`CascadeOutput`]: calls
    /// `each(i − 1, v_c,i, correction)` for every sub-tower i in order and returns
    /// whether any speed was clamped. For callers that map the speeds straight into
    /// their own output (it saves copying two fixed-capacity vectors per step).
    pub fn step_each(
        &mut self,
        v_c0: f64,
        sync_errors: &[f64],
        dt: f64,
        mut each: impl FnMut(usize, f64, f64),
    ) -> Result<bool, StepError> {
        let p = self.params;
        p.check_inputs(v_c0, sync_errors, dt)?;
        let mut saturated = false;
        for (i, &e) in sync_errors.iter().enumerate() {
            let old = self.integrals[i];
            let new = (old + e * dt).clamp(-p.max_integral, p.max_integral);
            let corr = p.k_p * e + p.k_i * new;
            let raw = v_c0 - corr;
            let (v, sat) = clamp(raw, p.min_speed, p.max_speed);
            // Integrating e > 0 raises corr and lowers v: hold it at the lower clamp.
            let winding = (raw < p.min_speed && e > 0.0) || (raw > p.max_speed && e < 0.0);
            let (integral, corr, v) = if sat && winding {
                let corr = p.k_p * e + p.k_i * old;
                (old, corr, clamp(v_c0 - corr, p.min_speed, p.max_speed).0)
            } else {
                (new, corr, v)
            };
            self.integrals[i] = integral;
            saturated |= sat;
            each(i, v, corr);
        }
        Ok(saturated)
    }

    /// Zero every integral.
    pub fn reset(&mut self) {
        self.integrals = [0.0; MAX_SUB_TOWERS];
    }
}

/// The cascade in the recursive form of eq 19-21: tower i follows tower i−1 with
/// Δv_i = K_p (e_s,i − e_s,i−1) + K_i ∫(e_s,i − e_s,i−1) dt and v_c,i = v_c,i−1 − Δv_i
/// (e_s,0 = 0). It keeps its own integrals of the *relative* errors. It has no clamps:
/// it is the paper's derivation made executable, used to check eq 22 and to analyse a
/// design; the machine runs [`SubTowerCascade`].
#[derive(Debug, Clone, PartialEq)]
pub struct RecursiveCascade {
    params: CascadeParams,
    rel_integrals: [f64; MAX_SUB_TOWERS],
}

impl RecursiveCascade {
    /// Build from validated parameters (only `n_towers`, `k_p`, `k_i` are used).
    pub fn new(params: CascadeParams) -> Result<Self, ParamError> {
        params.validate()?;
        Ok(Self {
            params,
            rel_integrals: [0.0; MAX_SUB_TOWERS],
        })
    }

    /// One step; see [`SubTowerCascade::step`]. Returns v_c,i, unclamped.
    pub fn step(
        &mut self,
        v_c0: f64,
        sync_errors: &[f64],
        dt: f64,
    ) -> Result<Vec<f64, MAX_SUB_TOWERS>, StepError> {
        let p = self.params;
        p.check_inputs(v_c0, sync_errors, dt)?;
        let mut speeds = Vec::new();
        let mut v_prev = v_c0;
        let mut e_prev = 0.0;
        for (i, &e) in sync_errors.iter().enumerate() {
            let rel = e - e_prev;
            self.rel_integrals[i] += rel * dt;
            let dv = p.k_p * rel + p.k_i * self.rel_integrals[i];
            let v = v_prev - dv;
            let _ = speeds.push(v);
            v_prev = v;
            e_prev = e;
        }
        Ok(speeds)
    }

    /// Zero every integral.
    pub fn reset(&mut self) {
        self.rel_integrals = [0.0; MAX_SUB_TOWERS];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unclamped(n: usize) -> CascadeParams {
        CascadeParams {
            n_towers: n,
            k_p: 0.25,
            k_i: 2.5 / 60.0,
            min_speed: -10.0,
            max_speed: 10.0,
            max_integral: 1e6,
        }
    }

    /// Small deterministic generator for test sequences.
    fn lcg(state: &mut u64) -> f64 {
        *state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((*state >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
    }

    #[test]
    fn hand_computed_step() {
        let mut c = SubTowerCascade::new(unclamped(2)).unwrap();
        let o = c.step(0.02, &[0.1, -0.2], 1.0).unwrap();
        // v1 = 0.02 - (0.25*0.1 + 0.041667*0.1)
        assert!((o.speeds[0] - (0.02 - 0.025 - 2.5 / 60.0 * 0.1)).abs() < 1e-15);
        assert!((o.speeds[1] - (0.02 + 0.05 + 2.5 / 60.0 * 0.2)).abs() < 1e-15);
        let o = c.step(0.02, &[0.1, -0.2], 1.0).unwrap();
        assert!((o.speeds[0] - (0.02 - 0.025 - 2.5 / 60.0 * 0.2)).abs() < 1e-15);
    }

    #[test]
    fn tower_ahead_is_slowed() {
        let mut c = SubTowerCascade::new(CascadeParams::paper()).unwrap();
        let o = c.step(0.02, &[0.05, 0.0, -0.05, 0.0], 0.5).unwrap();
        assert!(o.speeds[0] < 0.02);
        assert_eq!(o.speeds[1], 0.02);
        assert!(o.speeds[2] > 0.02);
    }

    #[test]
    fn eq22_equals_recursive_eq19_21() {
        for n in [1, 4, 17] {
            let mut closed = SubTowerCascade::new(unclamped(n)).unwrap();
            let mut rec = RecursiveCascade::new(unclamped(n)).unwrap();
            let mut s = 7u64 + n as u64;
            let mut e = [0.0; MAX_SUB_TOWERS];
            for k in 0..500 {
                for x in e.iter_mut().take(n) {
                    *x = 0.3 * lcg(&mut s);
                }
                let dt = 0.2 + 0.8 * lcg(&mut s).abs();
                let v0 = 0.02 + 0.005 * lcg(&mut s);
                let a = closed.step(v0, &e[..n], dt).unwrap();
                let b = rec.step(v0, &e[..n], dt).unwrap();
                assert!(!a.saturated);
                for i in 0..n {
                    assert!(
                        (a.speeds[i] - b[i]).abs() < 1e-9,
                        "n={n} k={k} i={i}: {} vs {}",
                        a.speeds[i],
                        b[i]
                    );
                }
            }
        }
    }

    #[test]
    fn closed_loop_sync_converges() {
        // Plant: ẋ_i = v_i; main tower at constant v0. Start with tower errors.
        let p = CascadeParams {
            min_speed: -1.0,
            max_speed: 1.0,
            ..CascadeParams::paper()
        };
        let mut c = SubTowerCascade::new(p).unwrap();
        let v0 = 0.025;
        let mut x0 = 0.0;
        let mut x = [0.3, -0.2, 0.1, -0.3];
        let dt = 0.5;
        for _ in 0..400 {
            let e: [f64; 4] = core::array::from_fn(|i| x[i] - x0);
            let o = c.step(v0, &e, dt).unwrap();
            for (xi, v) in x.iter_mut().zip(&o.speeds) {
                *xi += v * dt;
            }
            x0 += v0 * dt;
        }
        for xi in x {
            assert!((xi - x0).abs() < 0.005, "sync error {}", xi - x0);
        }
    }

    #[test]
    fn anti_windup_holds_integral_in_saturation() {
        let mut c = SubTowerCascade::new(CascadeParams::paper()).unwrap();
        // Tower far ahead: wants a negative speed, min is 0 -> clamped, integral frozen.
        for _ in 0..100 {
            let o = c.step(0.02, &[1.0, 0.0, 0.0, 0.0], 1.0).unwrap();
            assert!(o.saturated);
            assert_eq!(o.speeds[0], 0.0);
        }
        assert_eq!(c.integrals()[0], 0.0);
        // Once the tower is back behind, the correction reverses immediately.
        let o = c.step(0.02, &[-0.01, 0.0, 0.0, 0.0], 1.0).unwrap();
        assert!(o.speeds[0] > 0.02);
    }

    #[test]
    fn rejects_bad_input_without_state_change() {
        let mut c = SubTowerCascade::new(CascadeParams::paper()).unwrap();
        c.step(0.02, &[0.01, 0.02, 0.03, 0.04], 1.0).unwrap();
        let before = c.clone();
        assert!(matches!(
            c.step(0.02, &[0.01, f64::NAN, 0.03, 0.04], 1.0),
            Err(StepError::NonFinite { .. })
        ));
        assert!(matches!(
            c.step(0.02, &[0.01, 0.02, 0.03], 1.0),
            Err(StepError::TowerCount {
                got: 3,
                expected: 4
            })
        ));
        assert!(c.step(f64::INFINITY, &[0.0; 4], 1.0).is_err());
        assert!(c.step(0.02, &[0.0; 4], -1.0).is_err());
        assert_eq!(c, before);
        c.reset();
        assert!(c.integrals().iter().all(|&i| i == 0.0));
    }

    #[test]
    fn params_validation() {
        let mut p = CascadeParams::paper();
        p.n_towers = 0;
        assert_eq!(SubTowerCascade::new(p).unwrap_err().field, "n_towers");
        p.n_towers = 129;
        assert_eq!(SubTowerCascade::new(p).unwrap_err().field, "n_towers");
        let mut p = CascadeParams::paper();
        p.min_speed = p.max_speed;
        assert_eq!(SubTowerCascade::new(p).unwrap_err().field, "min_speed");
    }
}
