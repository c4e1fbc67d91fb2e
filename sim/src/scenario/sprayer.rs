//! The sprayer's scenario: raw keys and validated values.

use super::*;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct RawSprayer {
    run: RawSprRun,
    field: RawField,
    geometry: RawSprGeometry,
    controller: RawSprController,
    chassis: RawChassis,
    ground: RawGround,
    sensor: RawSprSensor,
    link: RawLink,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSprRun {
    speed_m_per_s: f64,
    translate_speed_m_per_s: f64,
    plant_dt_s: f64,
    control_rate_hz: f64,
    time_limit_s: Option<f64>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawField {
    shape: String,
    rows: u64,
    row_length_m: f64,
    row_spacing_m: f64,
    /// Angle of the headland edge against the perpendicular of the rows (oblique only).
    edge_angle_deg: f64,
    /// Straight drive with the pump off before the first row (FSM S1), m.
    lead_in_m: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSprGeometry {
    track_m: f64,
    wheelbase_m: f64,
    steer_limit_deg: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSprController {
    kp: f64,
    ki: f64,
    kd: f64,
    kc: f64,
    eta_p: f64,
    eta_i: f64,
    eta_d: f64,
    stale_after_s: f64,
    /// The lever arm the controller compensates, m (default: the sensor's true mount).
    antenna_x_m: Option<f64>,
    antenna_y_m: Option<f64>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawChassis {
    steer_rate_deg_per_s: f64,
    /// Steady-state steering following error as a percentage of the commanded angle.
    steer_error_percent: f64,
    wheel_speed_tau_s: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawGround {
    kind: String,
    slip_walk_sigma: f64,
    slip_walk_tau_s: f64,
    slip_bound: f64,
    lateral_drift_sigma_m_per_s: f64,
    yaw_disturbance_sigma_deg_per_s: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSprSensor {
    rtk_rate_hz: f64,
    position_sigma_m: f64,
    imu_rate_hz: f64,
    heading_sigma_deg: f64,
    /// RTK antenna mount on the body, x forward / y left of the chassis centre, m (the
    /// plant reports this point).
    #[serde(default)]
    antenna_x_m: f64,
    #[serde(default)]
    antenna_y_m: f64,
    #[serde(default)]
    outage: Vec<RawSprOutage>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSprOutage {
    from_s: f64,
    to_s: f64,
    fix: String,
}

// ---------------------------------------------------------------------------------------
// Validated, SI values
// ---------------------------------------------------------------------------------------

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FieldShape {
    Square,
    Oblique,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GroundKind {
    Hard,
    Field,
}

impl GroundKind {
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Hard => "hard",
            Self::Field => "field",
        }
    }
}

impl FieldShape {
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Square => "square",
            Self::Oblique => "oblique",
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct SprayerScenario {
    pub speed_mps: f64,
    pub translate_speed_mps: f64,
    pub plant_dt_s: f64,
    pub control_period_s: f64,
    pub time_limit_s: f64,
    pub shape: FieldShape,
    pub rows: usize,
    pub row_length_m: f64,
    pub row_spacing_m: f64,
    pub edge_angle_rad: f64,
    pub lead_in_m: f64,
    pub track_m: f64,
    pub wheelbase_m: f64,
    pub steer_limit_rad: f64,
    pub kp: f64,
    pub ki: f64,
    pub kd: f64,
    pub kc: f64,
    pub eta_p: f64,
    pub eta_i: f64,
    pub eta_d: f64,
    pub stale_after_s: f64,
    pub steer_rate_rad_s: f64,
    /// Bound of each wheel's steady-state steering gain error (0.022 = 2.2 %).
    pub steer_error: f64,
    pub wheel_speed_tau_s: f64,
    pub ground: GroundKind,
    pub slip: SlipWalk,
    pub lateral_drift_sigma_mps: f64,
    pub yaw_disturbance_sigma_rad_s: f64,
    pub rtk_period_s: f64,
    pub position_sigma_m: f64,
    pub imu_period_s: f64,
    pub heading_sigma_rad: f64,
    /// True antenna mount (body x forward, y left of the chassis centre), m.
    pub antenna_offset_m: [f64; 2],
    /// The lever arm the controller is configured with, m.
    pub controller_antenna_offset_m: [f64; 2],
    pub outages: Vec<Outage>,
    pub link: LinkModel,
}

impl RawSprayer {
    pub(super) fn validate(self) -> Result<SprayerScenario, ScenarioError> {
        // Section by section, in this order: the first bad key is the one reported.
        let r = &self.run;
        let (speed_mps, translate_speed_mps, plant_dt_s, control_period_s) = r.validate()?;
        let f = &self.field;
        let (shape, rows, row_length_m, row_spacing_m, edge_angle_deg) = f.validate()?;
        let time_limit_s = match r.time_limit_s {
            Some(t) => range("sprayer.run.time_limit_s", t, 1.0, 1.0e6)?,
            None => {
                let path = rows as f64 * row_length_m
                    + (rows as f64 - 1.0) * row_spacing_m / edge_angle_deg.to_radians().cos();
                3.0 * path / speed_mps.min(translate_speed_mps) + 60.0
            }
        };
        let c = &self.controller;
        let gr = &self.ground;
        let ground = gr.kind()?;
        let s = &self.sensor;
        let (antenna, rtk_rate, imu_rate, outages) = s.validate()?;
        let lead_in_m = range("sprayer.field.lead_in_m", f.lead_in_m, 0.0, 100.0)?;
        let (track_m, wheelbase_m, steer_limit_rad) = self.geometry.validate()?;
        let SprGains {
            kp,
            ki,
            kd,
            kc,
            eta_p,
            eta_i,
            eta_d,
            stale_after_s,
        } = c.gains()?;
        let (steer_rate_rad_s, steer_error, wheel_speed_tau_s) = self.chassis.validate()?;
        let (slip, lateral_drift_sigma_mps, yaw_disturbance_sigma_rad_s) = gr.disturbance()?;
        let (position_sigma_m, heading_sigma_rad) = s.noise()?;
        let controller_antenna_offset_m = c.lever_arm(antenna)?;
        Ok(SprayerScenario {
            speed_mps,
            translate_speed_mps,
            plant_dt_s,
            control_period_s,
            time_limit_s,
            shape,
            rows,
            row_length_m,
            row_spacing_m,
            edge_angle_rad: edge_angle_deg.to_radians(),
            lead_in_m,
            track_m,
            wheelbase_m,
            steer_limit_rad,
            kp,
            ki,
            kd,
            kc,
            eta_p,
            eta_i,
            eta_d,
            stale_after_s,
            steer_rate_rad_s,
            steer_error,
            wheel_speed_tau_s,
            ground,
            slip,
            lateral_drift_sigma_mps,
            yaw_disturbance_sigma_rad_s,
            rtk_period_s: 1.0 / rtk_rate,
            position_sigma_m,
            imu_period_s: 1.0 / imu_rate,
            heading_sigma_rad,
            antenna_offset_m: antenna,
            controller_antenna_offset_m,
            outages,
            link: self.link.validate("sprayer.link")?,
        })
    }
}

impl RawSprRun {
    /// Speeds (m/s), the plant step and the control period (s); the time limit is
    /// checked after the field, whose path length gives its default.
    fn validate(&self) -> Result<(f64, f64, f64, f64), ScenarioError> {
        let r = self;
        let speed_mps = range("sprayer.run.speed_m_per_s", r.speed_m_per_s, 0.05, 3.0)?;
        let translate_speed_mps = range(
            "sprayer.run.translate_speed_m_per_s",
            r.translate_speed_m_per_s,
            0.05,
            3.0,
        )?;
        let plant_dt_s = range("sprayer.run.plant_dt_s", r.plant_dt_s, 0.0005, 0.1)?;
        let rate = range("sprayer.run.control_rate_hz", r.control_rate_hz, 1.0, 200.0)?;
        let control_period_s = 1.0 / rate;
        if control_period_s < plant_dt_s {
            return Err(invalid(
                "sprayer.run.control_rate_hz",
                "control period must not be shorter than plant_dt_s",
            ));
        }
        Ok((speed_mps, translate_speed_mps, plant_dt_s, control_period_s))
    }
}

impl RawField {
    /// Shape, rows, row length and spacing (m) and the edge angle (degrees); the
    /// lead-in is checked later.
    fn validate(&self) -> Result<(FieldShape, usize, f64, f64, f64), ScenarioError> {
        let f = self;
        let shape = match f.shape.as_str() {
            "square" => FieldShape::Square,
            "oblique" => FieldShape::Oblique,
            s => {
                return Err(invalid(
                    "sprayer.field.shape",
                    format!("`{s}` is not one of square, oblique"),
                ));
            }
        };
        let rows = range_u("sprayer.field.rows", f.rows, 1, 64)? as usize;
        let row_length_m = range("sprayer.field.row_length_m", f.row_length_m, 2.0, 2000.0)?;
        let row_spacing_m = range("sprayer.field.row_spacing_m", f.row_spacing_m, 0.5, 100.0)?;
        let edge_angle_deg = range(
            "sprayer.field.edge_angle_deg",
            f.edge_angle_deg,
            -60.0,
            60.0,
        )?;
        if shape == FieldShape::Square && edge_angle_deg != 0.0 {
            return Err(invalid(
                "sprayer.field.edge_angle_deg",
                "must be 0 for a square field",
            ));
        }
        if shape == FieldShape::Oblique && edge_angle_deg == 0.0 {
            return Err(invalid(
                "sprayer.field.edge_angle_deg",
                "must be non-zero for an oblique field",
            ));
        }
        Ok((shape, rows, row_length_m, row_spacing_m, edge_angle_deg))
    }
}

impl RawSprGeometry {
    /// Track and wheelbase (m) and the steering limit (rad).
    fn validate(&self) -> Result<(f64, f64, f64), ScenarioError> {
        let g = self;
        Ok((
            range("sprayer.geometry.track_m", g.track_m, 0.3, 10.0)?,
            range("sprayer.geometry.wheelbase_m", g.wheelbase_m, 0.3, 10.0)?,
            range(
                "sprayer.geometry.steer_limit_deg",
                g.steer_limit_deg,
                90.0,
                180.0,
            )?
            .to_radians(),
        ))
    }
}

/// The control law's keys of `[sprayer.controller]`.
struct SprGains {
    kp: f64,
    ki: f64,
    kd: f64,
    kc: f64,
    eta_p: f64,
    eta_i: f64,
    eta_d: f64,
    stale_after_s: f64,
}

impl RawSprController {
    fn gains(&self) -> Result<SprGains, ScenarioError> {
        let c = self;
        Ok(SprGains {
            kp: range("sprayer.controller.kp", c.kp, 0.0, 100.0)?,
            ki: range("sprayer.controller.ki", c.ki, 0.0, 100.0)?,
            kd: range("sprayer.controller.kd", c.kd, 0.0, 100.0)?,
            kc: range("sprayer.controller.kc", c.kc, 0.0, 100.0)?,
            eta_p: range("sprayer.controller.eta_p", c.eta_p, 0.0, 100.0)?,
            eta_i: range("sprayer.controller.eta_i", c.eta_i, 0.0, 100.0)?,
            eta_d: range("sprayer.controller.eta_d", c.eta_d, 0.0, 100.0)?,
            stale_after_s: range(
                "sprayer.controller.stale_after_s",
                c.stale_after_s,
                0.02,
                10.0,
            )?,
        })
    }

    /// The lever arm the controller compensates, m (default: the sensor's `antenna`).
    fn lever_arm(&self, antenna: [f64; 2]) -> Result<[f64; 2], ScenarioError> {
        let c = self;
        Ok([
            lever(
                "sprayer.controller.antenna_x_m",
                c.antenna_x_m.unwrap_or(antenna[0]),
            )?,
            lever(
                "sprayer.controller.antenna_y_m",
                c.antenna_y_m.unwrap_or(antenna[1]),
            )?,
        ])
    }
}

impl RawChassis {
    /// Steering rate (rad/s), steering error (fraction) and wheel speed lag (s).
    fn validate(&self) -> Result<(f64, f64, f64), ScenarioError> {
        let ch = self;
        Ok((
            range(
                "sprayer.chassis.steer_rate_deg_per_s",
                ch.steer_rate_deg_per_s,
                1.0,
                720.0,
            )?
            .to_radians(),
            range(
                "sprayer.chassis.steer_error_percent",
                ch.steer_error_percent,
                0.0,
                20.0,
            )? / 100.0,
            range(
                "sprayer.chassis.wheel_speed_tau_s",
                ch.wheel_speed_tau_s,
                0.0,
                10.0,
            )?,
        ))
    }
}

impl RawGround {
    fn kind(&self) -> Result<GroundKind, ScenarioError> {
        Ok(match self.kind.as_str() {
            "hard" => GroundKind::Hard,
            "field" => GroundKind::Field,
            s => {
                return Err(invalid(
                    "sprayer.ground.kind",
                    format!("`{s}` is not one of hard, field"),
                ));
            }
        })
    }

    /// Slip walk, lateral drift sigma (m/s) and yaw disturbance sigma (rad/s).
    fn disturbance(&self) -> Result<(SlipWalk, f64, f64), ScenarioError> {
        let gr = self;
        Ok((
            slip(
                "sprayer.ground",
                gr.slip_walk_sigma,
                gr.slip_walk_tau_s,
                gr.slip_bound,
            )?,
            range(
                "sprayer.ground.lateral_drift_sigma_m_per_s",
                gr.lateral_drift_sigma_m_per_s,
                0.0,
                1.0,
            )?,
            range(
                "sprayer.ground.yaw_disturbance_sigma_deg_per_s",
                gr.yaw_disturbance_sigma_deg_per_s,
                0.0,
                30.0,
            )?
            .to_radians(),
        ))
    }
}

impl RawSprSensor {
    /// The antenna's lever arm (m), the RTK and IMU rates (Hz) and the scripted
    /// outages; the noise figures are checked later ([`RawSprSensor::noise`]).
    fn validate(&self) -> Result<([f64; 2], f64, f64, Vec<Outage>), ScenarioError> {
        let s = self;
        let antenna = [
            lever("sprayer.sensor.antenna_x_m", s.antenna_x_m)?,
            lever("sprayer.sensor.antenna_y_m", s.antenna_y_m)?,
        ];
        range(
            "sprayer.sensor.antenna_x_m/antenna_y_m (lever arm length)",
            antenna[0].hypot(antenna[1]),
            0.0,
            10.0,
        )?;
        let rtk_rate = range("sprayer.sensor.rtk_rate_hz", s.rtk_rate_hz, 0.5, 100.0)?;
        let imu_rate = range("sprayer.sensor.imu_rate_hz", s.imu_rate_hz, 0.5, 500.0)?;
        let mut outages = Vec::new();
        for (k, o) in s.outage.iter().enumerate() {
            let key = format!("sprayer.sensor.outage[{k}]");
            let from_s = range(&format!("{key}.from_s"), o.from_s, 0.0, 1.0e6)?;
            let to_s = range(&format!("{key}.to_s"), o.to_s, 0.0, 1.0e6)?;
            if to_s <= from_s {
                return Err(invalid(
                    &format!("{key}.to_s"),
                    "must be greater than from_s",
                ));
            }
            outages.push(Outage {
                tower: 0,
                from_s,
                to_s,
                fix: fix_kind(&format!("{key}.fix"), &o.fix)?,
            });
        }
        Ok((antenna, rtk_rate, imu_rate, outages))
    }

    /// Position sigma (m) and heading sigma (rad).
    fn noise(&self) -> Result<(f64, f64), ScenarioError> {
        let s = self;
        Ok((
            range(
                "sprayer.sensor.position_sigma_m",
                s.position_sigma_m,
                0.0,
                5.0,
            )?,
            range(
                "sprayer.sensor.heading_sigma_deg",
                s.heading_sigma_deg,
                0.0,
                10.0,
            )?
            .to_radians(),
        ))
    }
}

/// A lever-arm component, m: finite, within ±10 m.
fn lever(key: &str, v: f64) -> Result<f64, ScenarioError> {
    range(key, v, -10.0, 10.0)
}
