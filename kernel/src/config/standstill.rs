//! The irrigator's standstill check: the drives' stop (ramp or quick stop, after the
//! detection delay) must bring the machine to rest within the field limit. Speeds
//! m/s, times s, distances m.

use super::{ConfigError, IrrigatorConfig, STOP_DELAY_S, STOP_SPEED_TAU_S, SafeStopKind, invalid};

impl IrrigatorConfig {
    /// The standstill model of the configured safe stop, with the map of `drive`
    /// over its curve's whole range (a lower max_hz must not shorten the coast).
    pub fn standstill_model(&self, drive: usize) -> rt_core::machine::standstill::StandstillModel {
        let d = self.drives[drive.min(self.drives.len() - 1)].map;
        rt_core::machine::standstill::StandstillModel {
            limit_m: self.field_limit_m,
            margin_m: self.stop_margin_m,
            stop_delay_s: STOP_DELAY_S,
            decel_hz_per_s: self.stop_decel_hz_per_s,
            speed_tau_s: STOP_SPEED_TAU_S,
            drive: d.with_max_hz(400.0).unwrap_or(d),
            ramp_up_hz_per_s: self.run_ramps_hz_per_s.0,
            ramp_down_hz_per_s: self.run_ramps_hz_per_s.1,
        }
    }

    /// The configuration check of the standstill guard: a neighbour stuck while the
    /// machine runs at the set speed, detected after the worst sample age plus the
    /// speed estimate's time constant, must stand still inside
    /// `field_limit_m - stop_margin_m` on every drive's map. Returns the worst case, m.
    pub fn check_standstill(&self, rtk_stale_ms: f64) -> Result<f64, ConfigError> {
        let v = libm::fabs(self.set_speed_mps);
        let detect_s = rtk_stale_ms / 1000.0 + STOP_SPEED_TAU_S;
        let mut drives = Vec::with_capacity(self.drives.len());
        for k in 0..self.drives.len() {
            let m = self.standstill_model(k);
            let map = m
                .validate()
                .map_err(|e| invalid(format!("irrigator.drives[id = {k}]"), e, "a valid map"))?;
            drives.push((m, map));
        }
        // the ramp-down must hold from a tower catching up faster than the set speed
        let headroom = self.safe_stop.headroom();
        let a = rt_core::machine::standstill::assess(v, self.safe_stop, detect_s, drives);
        let (worst, budget, vmax) = (a.worst_case_m, a.budget_m, a.max_set_speed_mps);
        if a.fits() {
            return Ok(worst);
        }
        let (keys, stop) = match self.safe_stop {
            SafeStopKind::Ramp => (
                "irrigator.set_speed_mps × irrigator.vfd.decel_time_s",
                "the ramp-down (irrigator.vfd.decel_time_s)",
            ),
            SafeStopKind::Quick => (
                "irrigator.set_speed_mps × irrigator.vfd.quick_stop_time_s",
                "the quick stop (irrigator.vfd.quick_stop_time_s)",
            ),
        };
        Err(ConfigError::StopTooLong {
            keys: format!(
                "{keys} (irrigator.vfd.ramp_base_hz, irrigator.field_limit_m, irrigator.stop_margin_m, staleness.rtk_ms)"
            ),
            speed_m_per_min: v * 60.0,
            worst_case_m: worst,
            budget_m: budget,
            allowed: format!(
                "with {stop} at most {:.3} m/s ({:.2} m/min){}",
                vmax,
                vmax * 60.0,
                match self.safe_stop {
                    SafeStopKind::Ramp => format!(
                        " (the ramp-down is checked from {headroom} × the set speed: a tower catching up runs faster), or a shorter decel_time_s, or safe_stop = \"quick\" with quick_stop_time_s"
                    ),
                    SafeStopKind::Quick => ", or a shorter quick_stop_time_s".to_string(),
                }
            ),
        })
    }
}
