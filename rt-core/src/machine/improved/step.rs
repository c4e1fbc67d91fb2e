//! One step of the improved law, in its phases: check the input (no state changes on
//! an `Err`), refuse unusable towers, predict (drive model, history), observe (the
//! gated α-β update per new sample), the main tower's path law, the sub-towers' sync
//! law, and the frequencies with the stuck-drive watch. A phase that finds a fault
//! halts the drive model and the step returns the stopped output. Units SI.

use crate::control::{MAX_DT, PathInput, PathOutput, StepError, TowerFault};
use crate::drive::FreqCommand;

use super::{
    CHI2_1_P1E3, DRIVES, HIST, ImprovedFault, ImprovedLaw, ImprovedOutput, MAX_SUB_TOWERS,
    TowerSample,
};

/// A fault found by a phase, with the errors the stopped output reports.
struct Halt {
    fault: ImprovedFault,
    e_l: f64,
    e_theta: f64,
}

impl Halt {
    /// A fault found before the path errors are known.
    fn early(fault: ImprovedFault) -> Self {
        Self {
            fault,
            e_l: 0.0,
            e_theta: 0.0,
        }
    }
}

/// The main tower's path-law result of this step.
struct Main {
    path: PathOutput,
    e_l: f64,
    e_theta: f64,
}

impl ImprovedLaw {
    /// One step. `towers[0]` is the main tower, `towers[i]` sub-tower i; `v_s` the set
    /// speed along the path, m/s; `dt` the time since the previous step, s.
    pub fn step(
        &mut self,
        towers: &[TowerSample],
        v_s: f64,
        dt: f64,
    ) -> Result<ImprovedOutput, StepError> {
        self.check_input(towers, v_s, dt)?;
        match self.run_phases(towers, v_s, dt) {
            Ok(out) => Ok(out),
            Err(h) => {
                self.halt();
                Ok(self.stopped(h.fault, h.e_l, h.e_theta))
            }
        }
    }

    fn run_phases(
        &mut self,
        towers: &[TowerSample],
        v_s: f64,
        dt: f64,
    ) -> Result<ImprovedOutput, Halt> {
        // Validity first: never drive blind.
        self.check_towers(towers)?;
        // 1. Advance the drive model and the prediction to `now`.
        self.predict(towers, dt);
        // 2. Observer updates from new samples, against the prediction at their epoch.
        self.observe(towers, v_s)?;
        // 3. Main tower: path law on errors predicted over the sample age.
        let main = self.main_tower(&towers[0], v_s, dt)?;
        let mut speeds = [0.0; DRIVES];
        let half = self.lateral_integral(&main, dt);
        speeds[0] = main.path.v_left - half;
        speeds[1] = main.path.v_right + half;
        // 4. Sub-towers.
        let e_s = self.sub_towers(&main, v_s, &mut speeds)?;
        // 5. Frequencies, stuck-drive watch.
        let freq = self.frequencies(&main, &speeds, dt)?;
        Ok(ImprovedOutput {
            speeds,
            freq,
            e_l: main.e_l,
            e_theta: main.e_theta,
            e_s,
            bias: self.dh,
            fault: None,
        })
    }

    /// Malformed input is an `Err` before any state changes.
    fn check_input(&self, towers: &[TowerSample], v_s: f64, dt: f64) -> Result<(), StepError> {
        let n = self.p.n_towers;
        if towers.len() != n + 1 {
            return Err(StepError::TowerCount {
                got: towers.len(),
                expected: n + 1,
            });
        }
        for t in towers {
            // An invalid tower's coordinates are not inspected (they may be NaN); it
            // stops the machine below.
            let coords = if t.valid {
                [t.x, t.y, t.heading_error]
            } else {
                [0.0; 3]
            };
            for (name, v) in [
                ("x", coords[0]),
                ("y", coords[1]),
                ("heading_error", coords[2]),
                ("age", t.age),
            ] {
                if !v.is_finite() {
                    return Err(StepError::NonFinite {
                        input: name,
                        value: v,
                    });
                }
            }
        }
        if !v_s.is_finite() {
            return Err(StepError::NonFinite {
                input: "v_s",
                value: v_s,
            });
        }
        if !(dt.is_finite() && dt > 0.0 && dt <= MAX_DT) {
            return Err(StepError::BadDt { dt, max: MAX_DT });
        }
        Ok(())
    }

    /// The first tower without a valid, fresh sample stops the machine.
    fn check_towers(&self, towers: &[TowerSample]) -> Result<(), Halt> {
        for (i, t) in towers.iter().enumerate() {
            let reason = if !t.valid {
                Some(TowerFault::Invalid)
            } else if t.age > self.p.max_age || t.age < 0.0 {
                Some(TowerFault::Stale)
            } else {
                None
            };
            if let Some(reason) = reason {
                return Err(Halt::early(ImprovedFault::Tower { index: i, reason }));
            }
        }
        Ok(())
    }

    /// Advance the clock, the drives' modelled output (ramps) and the predicted
    /// positions by `dt`, and record the prediction in the history ring.
    fn predict(&mut self, towers: &[TowerSample], dt: f64) {
        let n = self.p.n_towers;
        self.now += dt;
        if !self.initialised {
            for (k, t) in towers.iter().enumerate() {
                self.xh[k] = t.x;
                self.last_epoch[k] = self.now - t.age;
            }
            self.initialised = true;
        } else {
            for k in 0..n + 2 {
                let (o, c) = (self.out_hz[k], self.cmd_hz[k]);
                let rising = libm::fabs(c) > libm::fabs(o) && (o == 0.0 || (o > 0.0) == (c > 0.0));
                let rate = if rising {
                    self.p.ramp_up_hz_per_s
                } else {
                    self.p.ramp_down_hz_per_s
                } * dt;
                let d = c - o;
                self.out_hz[k] = if libm::fabs(d) <= rate {
                    c
                } else {
                    o + rate * d.signum()
                };
            }
            let th0 = towers[0].heading_error;
            let m0 = 0.5 * (self.model_speed(0) + self.model_speed(1)) * libm::cos(th0);
            self.xh[0] += (m0 + self.dh[0]) * dt;
            for i in 1..=n {
                self.xh[i] += (self.model_speed(i + 1) + self.dh[i]) * dt;
            }
        }
        // History entry for `now`.
        self.hist_t[self.head] = self.now;
        self.hist_x[self.head] = self.xh;
        self.head = (self.head + 1) % HIST;
        self.filled = (self.filled + 1).min(HIST);
    }

    /// The gated α-β update of every tower with a new sample; a sample the drive
    /// model cannot explain stops the machine.
    fn observe(&mut self, towers: &[TowerSample], v_s: f64) -> Result<(), Halt> {
        for (k, t) in towers.iter().enumerate() {
            let epoch = self.now - t.age;
            if epoch > self.last_epoch[k] + 1e-9 {
                self.observe_one(k, t, epoch, v_s)?;
            }
        }
        Ok(())
    }

    fn observe_one(&mut self, k: usize, t: &TowerSample, epoch: f64, v_s: f64) -> Result<(), Halt> {
        let gap = (epoch - self.last_epoch[k]).clamp(1e-3, 5.0);
        self.last_epoch[k] = epoch;
        let innov = t.x - self.x_at(k, epoch);
        // Normalised innovation squared against the estimated innovation
        // variance S (docs/control.md, "The drive-model gate").
        // Process part from the set speed (not the tower's own command, which a
        // stuck tower's catching-up would inflate).
        let q = self.p.speed_sigma_frac * libm::fabs(v_s) * self.p.speed_horizon_s;
        let nis = innov * innov / (self.s_hat[k] + q * q);
        let w = self.p.nis_window;
        let h = self.nis_head[k];
        self.nis_sum[k] += nis - self.nis_ring[k][h];
        self.nis_ring[k][h] = nis;
        self.nis_head[k] = (h + 1) % w;
        self.n_samples[k] = self.n_samples[k].saturating_add(1);
        // The windowed sum is recomputed now and then so rounding cannot drift.
        if h == 0 {
            self.nis_sum[k] = self.nis_ring[k][..w].iter().sum();
        }
        let trip = if nis > self.gate_one {
            Some((nis, self.gate_one))
        } else if self.n_samples[k] as usize >= w && self.nis_sum[k] > self.gate_window {
            Some((self.nis_sum[k], self.gate_window))
        } else {
            None
        };
        if let Some((stat, limit)) = trip {
            // The tower is not where its drive model puts it, beyond what the
            // measurement noise explains: a stuck or spinning drive (or a jump
            // of the receiver). Never drive on it.
            return Err(Halt::early(ImprovedFault::ModelMismatch {
                index: k,
                innovation: innov,
                nis: stat,
                limit,
            }));
        }
        // Running innovation variance (exponentially weighted over `noise_tau`,
        // clamped to the σ bounds). A sample the single-sample test calls
        // unlikely (p < 1e-3) does not feed it, so a fault cannot widen its own
        // gate quickly.
        if nis < CHI2_1_P1E3 {
            let a = (gap / self.p.noise_tau).min(1.0);
            let q = 1.0 - self.p.alpha.min(0.99);
            let (lo, hi) = (
                self.p.noise_sigma_min * self.p.noise_sigma_min / q,
                self.p.noise_sigma_max * self.p.noise_sigma_max / q,
            );
            self.s_hat[k] = (self.s_hat[k] + a * (innov * innov - self.s_hat[k])).clamp(lo, hi);
        }
        self.xh[k] += self.p.alpha * innov;
        // Shift the stored history too so later innovations are consistent.
        for row in self.hist_x.iter_mut() {
            row[k] += self.p.alpha * innov;
        }
        self.dh[k] =
            (self.dh[k] + self.p.beta * innov / gap).clamp(-self.p.max_bias, self.p.max_bias);
        Ok(())
    }

    /// The path law on the main tower's errors predicted over its sample age.
    fn main_tower(&mut self, m: &TowerSample, v_s: f64, dt: f64) -> Result<Main, Halt> {
        let e_theta = m.heading_error + self.omega * m.age;
        let e_l = m.y + v_s * libm::sin(m.heading_error) * m.age;
        match self.path.step(PathInput { e_l, e_theta, v_s }, dt) {
            Ok(path) => Ok(Main { path, e_l, e_theta }),
            Err(e) => Err(Halt {
                fault: ImprovedFault::Path(e),
                e_l,
                e_theta,
            }),
        }
    }

    /// Integral on the lateral error removes the offset a left/right imbalance leaves
    /// with the proportional eq 14 (conditional integration: held at its bound).
    /// Updates the yaw-rate command; returns the half speed difference it adds, m/s.
    fn lateral_integral(&mut self, main: &Main, dt: f64) -> f64 {
        let li =
            (self.lat_int + main.e_l * dt).clamp(-self.p.max_lateral_int, self.p.max_lateral_int);
        self.lat_int = li;
        let w_i = -self.p.k_lateral_i * li;
        self.omega = main.path.omega + w_i;
        w_i * self.p.path.track_width / 2.0
    }

    /// The sync law: each sub-tower's speed from the estimated sync errors; an
    /// estimated error beyond `max_sync` stops the machine.
    fn sub_towers(
        &self,
        main: &Main,
        v_s: f64,
        speeds: &mut [f64; DRIVES],
    ) -> Result<[f64; MAX_SUB_TOWERS], Halt> {
        let ks = self.k_sync(v_s);
        let mut e_s = [0.0; MAX_SUB_TOWERS];
        for i in 1..=self.p.n_towers {
            let e = self.xh[i] - self.xh[0];
            e_s[i - 1] = e;
            if libm::fabs(e) > self.p.max_sync {
                return Err(Halt {
                    fault: ImprovedFault::SyncLimit { index: i, e_s: e },
                    e_l: main.e_l,
                    e_theta: main.e_theta,
                });
            }
            let e_prev = if i == 1 { 0.0 } else { e_s[i - 2] };
            // Feed-forward: the main tower's command plus its estimated bias. All drives
            // ramp at the same rate, so a common command keeps them together through the
            // ramp; the bias makes the sub-towers follow what the main tower really does.
            let base = main.path.v0 + self.dh[0];
            let target = base - ks * e - self.p.k_neighbour * (e - e_prev);
            speeds[i + 1] = target - self.dh[i];
        }
        Ok(e_s)
    }

    /// The drives' frequencies through the map (forward only), remembered for the drive
    /// model; a drive whose tower stays far slower than modelled stops the machine.
    fn frequencies(
        &mut self,
        main: &Main,
        speeds: &[f64; DRIVES],
        dt: f64,
    ) -> Result<[FreqCommand; DRIVES], Halt> {
        let mut freq = [FreqCommand::STOP; DRIVES];
        for k in 0..self.p.n_towers + 2 {
            let c = self
                .map
                .speed_to_freq(speeds[k])
                .unwrap_or(FreqCommand::STOP);
            // The irrigator drives forward only.
            let c = if c.reverse { FreqCommand::STOP } else { c };
            freq[k] = c;
            self.cmd_hz[k] = c.signed_hz();
            let tower = k.saturating_sub(1);
            let model = self.model_speed(k);
            let est = model + self.dh[tower];
            if model > 0.5 * self.map.speed_range().0 && est < self.p.stuck_ratio * model {
                self.stuck_for[k] += dt;
            } else {
                self.stuck_for[k] = 0.0;
            }
            if self.stuck_for[k] >= self.p.stuck_time {
                return Err(Halt {
                    fault: ImprovedFault::DriveStuck { drive: k },
                    e_l: main.e_l,
                    e_theta: main.e_theta,
                });
            }
        }
        Ok(freq)
    }
}
