//! Scenario files: the TOML that fully describes one simulated run.
//!
//! A file is parsed raw (serde, `deny_unknown_fields`, so a misspelt key is an error that
//! names it) and then validated into typed, SI-unit values ([`Scenario`]); every range
//! error names the dotted key and the allowed range. Units in the file are the units the
//! seeds and datasheets use (m/min for the irrigator speed, degrees for angles, Hz, s);
//! everything after validation is SI (m, s, rad, m/s).
//!
//! The full key reference is in `docs/simulator.md`.

use serde::Deserialize;
use std::fmt;

/// A scenario file could not be used.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ScenarioError {
    /// The TOML did not parse or had an unknown / missing key (the message names it).
    #[error("scenario parse error: {0}")]
    Parse(String),
    /// A value is outside its allowed range.
    #[error("scenario key `{key}` = {value} is out of range: {allowed}")]
    Range {
        key: String,
        value: String,
        allowed: String,
    },
    /// A stuck drive at this speed cannot be stopped inside the field limit with the
    /// configured stop (issue 12 item 1).
    #[error(
        "scenario keys {keys}: at {speed_m_per_min} m/min a stuck neighbour would stand still at {worst_case_m:.3} m of sync, over the {budget_m:.3} m allowed (field limit less margin); allowed: {allowed}"
    )]
    StopTooLong {
        keys: String,
        speed_m_per_min: f64,
        worst_case_m: f64,
        budget_m: f64,
        allowed: String,
    },
    /// A combination of keys is inconsistent.
    #[error("scenario key `{key}`: {reason}")]
    Invalid { key: String, reason: String },
}

fn range(key: &str, v: f64, lo: f64, hi: f64) -> Result<f64, ScenarioError> {
    if v.is_finite() && v >= lo && v <= hi {
        Ok(v)
    } else {
        Err(ScenarioError::Range {
            key: key.to_string(),
            value: format!("{v}"),
            allowed: format!("{lo} ..= {hi}"),
        })
    }
}

fn range_u(key: &str, v: u64, lo: u64, hi: u64) -> Result<u64, ScenarioError> {
    if v >= lo && v <= hi {
        Ok(v)
    } else {
        Err(ScenarioError::Range {
            key: key.to_string(),
            value: format!("{v}"),
            allowed: format!("{lo} ..= {hi}"),
        })
    }
}

fn invalid(key: &str, reason: impl Into<String>) -> ScenarioError {
    ScenarioError::Invalid {
        key: key.to_string(),
        reason: reason.into(),
    }
}

// ---------------------------------------------------------------------------------------
// Raw file layout
// ---------------------------------------------------------------------------------------

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawFile {
    name: String,
    machine: String,
    seed: u64,
    irrigator: Option<RawIrrigator>,
    sprayer: Option<RawSprayer>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawIrrigator {
    run: RawIrrRun,
    geometry: RawIrrGeometry,
    controller: RawIrrController,
    drive: RawDrive,
    disturbance: RawIrrDisturbance,
    sensor: RawRtk,
    link: RawLink,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawIrrRun {
    distance_m: f64,
    speed_m_per_min: f64,
    plant_dt_s: f64,
    control_rate_hz: f64,
    /// Abort a run that has not covered the distance after this long (simulated time).
    time_limit_s: Option<f64>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawIrrGeometry {
    sub_towers: u64,
    spacing_m: f64,
    track_width_m: f64,
    antenna_baseline_m: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawIrrController {
    variant: String,
    k_l: f64,
    k_theta: f64,
    k_p: f64,
    k_i: f64,
    stale_after_s: f64,
    /// Measured |sync error| that stops the machine, m (any law).
    max_sync_m: f64,
    /// True |sync| that must hold at standstill, m (default 0.30, the field limit).
    #[serde(default)]
    field_limit_m: Option<f64>,
    /// Taken off `field_limit_m` for noise and estimator lag, m (default 0.08).
    #[serde(default)]
    stop_margin_m: Option<f64>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawDrive {
    accel_time_s: f64,
    decel_time_s: f64,
    ramp_base_hz: f64,
    /// The VFD's quick-stop deceleration time `ramp_base_hz` -> 0, s (optional).
    #[serde(default)]
    quick_stop_time_s: Option<f64>,
    /// Every drive's highest run frequency, Hz (default: Table 1's 120 Hz).
    #[serde(default)]
    max_hz: Option<f64>,
    /// Per-drive max_hz overrides.
    #[serde(default)]
    limit: Vec<RawDriveLimit>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawDriveLimit {
    /// Drive id: 0 main left, 1 main right, 1 + i sub-tower i.
    drive: u64,
    max_hz: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawIrrDisturbance {
    slip_walk_sigma: f64,
    slip_walk_tau_s: f64,
    slip_bound: f64,
    main_imbalance: f64,
    initial_offset_m: Vec<f64>,
    #[serde(default)]
    patch: Vec<RawPatch>,
    #[serde(default)]
    stuck: Vec<RawStuck>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawPatch {
    tower: u64,
    from_m: f64,
    to_m: f64,
    speed_factor: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawStuck {
    tower: u64,
    at_s: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawRtk {
    rate_hz: f64,
    position_sigma_m: f64,
    heading_sigma_deg_per_m: f64,
    float_sigma_m: f64,
    #[serde(default)]
    outage: Vec<RawOutage>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawOutage {
    tower: u64,
    from_s: f64,
    to_s: f64,
    fix: String,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawLink {
    sensor_delay_min_s: f64,
    sensor_delay_max_s: f64,
    command_delay_min_s: f64,
    command_delay_max_s: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSprayer {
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

/// A validated scenario.
#[derive(Debug, Clone, PartialEq)]
pub struct Scenario {
    pub name: String,
    pub seed: u64,
    pub machine: Machine,
}

/// Which machine the scenario simulates.
#[derive(Debug, Clone, PartialEq)]
pub enum Machine {
    Irrigator(IrrigatorScenario),
    Sprayer(SprayerScenario),
}

/// Irrigator control variant.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum IrrigatorVariant {
    /// Seed 000 eq 14-22 with the paper's gains (`rt_core::control` path law + cascade PI).
    Paper,
    /// `rt_core::machine::improved::ImprovedLaw`.
    Improved,
}

impl IrrigatorVariant {
    pub fn parse(key: &str, s: &str) -> Result<Self, ScenarioError> {
        match s {
            "paper" => Ok(Self::Paper),
            "improved" => Ok(Self::Improved),
            _ => Err(invalid(key, format!("`{s}` is not one of paper, improved"))),
        }
    }
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Paper => "paper",
            Self::Improved => "improved",
        }
    }
}

impl fmt::Display for IrrigatorVariant {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct IrrigatorScenario {
    pub distance_m: f64,
    /// Path speed v_s, m/s.
    pub speed_mps: f64,
    pub plant_dt_s: f64,
    pub control_period_s: f64,
    pub time_limit_s: f64,
    pub sub_towers: usize,
    pub spacing_m: f64,
    pub track_width_m: f64,
    pub antenna_baseline_m: f64,
    pub variant: IrrigatorVariant,
    /// Paper-unit gains as written in seed 000 (K_l, K_theta, K_p, K_i; m/min based).
    pub k_l: f64,
    pub k_theta: f64,
    pub k_p: f64,
    pub k_i: f64,
    pub stale_after_s: f64,
    /// Measured |e_s,i| beyond which the controller stops the machine, m.
    pub max_sync_m: f64,
    /// True |sync| that must hold at standstill, m.
    pub field_limit_m: f64,
    /// Taken off the field limit by the standstill prediction, m.
    pub stop_margin_m: f64,
    /// How a safe stop brings the drives down (chosen at validation).
    pub safe_stop: SafeStop,
    pub drive: DriveRamp,
    /// Speed <-> frequency map of each drive (Table 1 to its `max_hz`), drive id order:
    /// 0 main left, 1 main right, 1 + i sub-tower i. The plant and the law use the same.
    pub drive_maps: Vec<rt_core::drive::DriveParams>,
    pub slip: SlipWalk,
    /// Main tower left/right imbalance: right wheels run (1 + m/2), left (1 - m/2).
    pub main_imbalance: f64,
    /// Initial sync offset of each sub-tower (x_i - x_0), m, index 0 = sub-tower 1.
    pub initial_offset_m: Vec<f64>,
    pub patches: Vec<Patch>,
    pub stuck: Vec<Stuck>,
    pub rtk: RtkModel,
    pub outages: Vec<Outage>,
    pub link: LinkModel,
}

impl IrrigatorScenario {
    /// The standstill check of this scenario's stop (validated at load).
    pub fn stop_check(&self) -> StopCheck {
        StopCheck {
            speed_mps: self.speed_mps,
            drive: self.drive,
            field_limit_m: self.field_limit_m,
            stop_margin_m: self.stop_margin_m,
            control_period_s: self.control_period_s,
            rtk_period_s: self.rtk.period_s,
            sensor_max_s: self.link.sensor_max_s,
            command_max_s: self.link.command_max_s,
        }
    }
}

/// Linear output-frequency ramp of a VFD: `ramp_base_hz` is reached from 0 in `accel_s`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriveRamp {
    pub accel_s: f64,
    pub decel_s: f64,
    pub base_hz: f64,
    /// Quick-stop deceleration time `base_hz` -> 0, s, if the VFD offers one.
    pub quick_s: Option<f64>,
}

/// The deceleration every drive is given on a safe stop: the ramp-down
/// (`decel_time_s`) where it meets the field limit at this speed, else the VFD quick
/// stop (`quick_stop_time_s`). The control core's kind, so the simulator and the
/// kernel check a stop the same way.
pub use rt_core::machine::standstill::StopKind as SafeStop;

impl DriveRamp {
    /// Deceleration of a safe stop of this kind, Hz/s.
    pub fn stop_hz_per_s(&self, kind: SafeStop) -> f64 {
        let t = match kind {
            SafeStop::Ramp => self.decel_s,
            SafeStop::Quick => self.quick_s.unwrap_or(self.decel_s),
        };
        self.base_hz / t.max(1e-3)
    }
}

/// Bounded random walk (Ornstein-Uhlenbeck, clamped) of a multiplicative speed factor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SlipWalk {
    /// Stationary standard deviation of the factor (0.02 = 2 %).
    pub sigma: f64,
    /// Correlation time, s.
    pub tau_s: f64,
    /// Hard bound of the factor's deviation from 1.
    pub bound: f64,
}

/// A soft patch: the tower's ground speed is multiplied by `speed_factor` while the
/// tower's distance along the path is in [from_m, to_m).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Patch {
    /// 0 = main tower (both sides), 1..=N sub-tower.
    pub tower: usize,
    pub from_m: f64,
    pub to_m: f64,
    pub speed_factor: f64,
}

/// From `at_s` on, the tower's wheels do not turn whatever the drive outputs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stuck {
    pub tower: usize,
    pub at_s: f64,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RtkModel {
    pub period_s: f64,
    /// Per-axis standard deviation of the horizontal position with RTK fixed, m.
    pub position_sigma_m: f64,
    /// Heading standard deviation, rad (the per-metre figure divided by the baseline).
    pub heading_sigma_rad: f64,
    /// Per-axis standard deviation while in RTK float, m.
    pub float_sigma_m: f64,
}

/// Fix quality a receiver reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FixKind {
    Fixed,
    Float,
    /// No solution: the receiver sends nothing.
    None,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Outage {
    /// Tower index (irrigator: 0 main, 1..=N); 0 for the sprayer.
    pub tower: usize,
    pub from_s: f64,
    pub to_s: f64,
    pub fix: FixKind,
}

/// Uniformly distributed one-way delay per message, in [min, max]; messages of one
/// tower never overtake each other (a TCP stream through a 4G DTU).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinkModel {
    pub sensor_min_s: f64,
    pub sensor_max_s: f64,
    pub command_min_s: f64,
    pub command_max_s: f64,
}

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

impl Scenario {
    /// Parse and validate a scenario from TOML text.
    pub fn from_toml(text: &str) -> Result<Self, ScenarioError> {
        let raw: RawFile = toml::from_str(text).map_err(|e| ScenarioError::Parse(e.to_string()))?;
        raw.validate()
    }

    /// Read, parse and validate a scenario file.
    pub fn load(path: &std::path::Path) -> Result<Self, ScenarioError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| ScenarioError::Parse(format!("{}: {e}", path.display())))?;
        Self::from_toml(&text)
    }
}

impl RawFile {
    fn validate(self) -> Result<Scenario, ScenarioError> {
        if self.name.trim().is_empty() {
            return Err(invalid("name", "must not be empty"));
        }
        let machine = match self.machine.as_str() {
            "irrigator" => {
                if self.sprayer.is_some() {
                    return Err(invalid("sprayer", "present in an irrigator scenario"));
                }
                let r = self
                    .irrigator
                    .ok_or_else(|| invalid("irrigator", "missing table for machine = irrigator"))?;
                Machine::Irrigator(r.validate()?)
            }
            "sprayer" => {
                if self.irrigator.is_some() {
                    return Err(invalid("irrigator", "present in a sprayer scenario"));
                }
                let r = self
                    .sprayer
                    .ok_or_else(|| invalid("sprayer", "missing table for machine = sprayer"))?;
                Machine::Sprayer(r.validate()?)
            }
            other => {
                return Err(invalid(
                    "machine",
                    format!("`{other}` is not one of irrigator, sprayer"),
                ));
            }
        };
        Ok(Scenario {
            name: self.name,
            seed: self.seed,
            machine,
        })
    }
}

fn fix_kind(key: &str, s: &str) -> Result<FixKind, ScenarioError> {
    match s {
        "float" => Ok(FixKind::Float),
        "none" => Ok(FixKind::None),
        "fixed" => Ok(FixKind::Fixed),
        _ => Err(invalid(
            key,
            format!("`{s}` is not one of fixed, float, none"),
        )),
    }
}

impl RawLink {
    fn validate(&self, p: &str) -> Result<LinkModel, ScenarioError> {
        let sensor_min_s = range(
            &format!("{p}.sensor_delay_min_s"),
            self.sensor_delay_min_s,
            0.0,
            5.0,
        )?;
        let sensor_max_s = range(
            &format!("{p}.sensor_delay_max_s"),
            self.sensor_delay_max_s,
            0.0,
            5.0,
        )?;
        let command_min_s = range(
            &format!("{p}.command_delay_min_s"),
            self.command_delay_min_s,
            0.0,
            5.0,
        )?;
        let command_max_s = range(
            &format!("{p}.command_delay_max_s"),
            self.command_delay_max_s,
            0.0,
            5.0,
        )?;
        if sensor_max_s < sensor_min_s {
            return Err(invalid(
                &format!("{p}.sensor_delay_max_s"),
                "must be >= sensor_delay_min_s",
            ));
        }
        if command_max_s < command_min_s {
            return Err(invalid(
                &format!("{p}.command_delay_max_s"),
                "must be >= command_delay_min_s",
            ));
        }
        Ok(LinkModel {
            sensor_min_s,
            sensor_max_s,
            command_min_s,
            command_max_s,
        })
    }
}

fn slip(p: &str, sigma: f64, tau: f64, bound: f64) -> Result<SlipWalk, ScenarioError> {
    Ok(SlipWalk {
        sigma: range(&format!("{p}.slip_walk_sigma"), sigma, 0.0, 0.5)?,
        tau_s: range(&format!("{p}.slip_walk_tau_s"), tau, 0.1, 3600.0)?,
        bound: range(&format!("{p}.slip_bound"), bound, 0.0, 0.9)?,
    })
}

impl RawIrrigator {
    fn validate(self) -> Result<IrrigatorScenario, ScenarioError> {
        let run = &self.run;
        let distance_m = range("irrigator.run.distance_m", run.distance_m, 0.1, 10_000.0)?;
        let speed_mpm = range(
            "irrigator.run.speed_m_per_min",
            run.speed_m_per_min,
            0.05,
            3.0,
        )?;
        let plant_dt_s = range("irrigator.run.plant_dt_s", run.plant_dt_s, 0.001, 0.5)?;
        let rate = range(
            "irrigator.run.control_rate_hz",
            run.control_rate_hz,
            0.1,
            200.0,
        )?;
        let control_period_s = 1.0 / rate;
        if control_period_s < plant_dt_s {
            return Err(invalid(
                "irrigator.run.control_rate_hz",
                "control period must not be shorter than plant_dt_s",
            ));
        }
        let nominal_time = distance_m / (speed_mpm / 60.0);
        let time_limit_s = match run.time_limit_s {
            Some(t) => range("irrigator.run.time_limit_s", t, 1.0, 1.0e6)?,
            None => 2.0 * nominal_time + 120.0,
        };

        let g = &self.geometry;
        let sub_towers = range_u("irrigator.geometry.sub_towers", g.sub_towers, 1, 64)? as usize;
        let spacing_m = range("irrigator.geometry.spacing_m", g.spacing_m, 5.0, 200.0)?;
        let track_width_m = range(
            "irrigator.geometry.track_width_m",
            g.track_width_m,
            0.5,
            10.0,
        )?;
        let antenna_baseline_m = range(
            "irrigator.geometry.antenna_baseline_m",
            g.antenna_baseline_m,
            0.2,
            10.0,
        )?;

        let c = &self.controller;
        let variant = IrrigatorVariant::parse("irrigator.controller.variant", &c.variant)?;
        let k_l = range("irrigator.controller.k_l", c.k_l, 0.0, 100.0)?;
        let k_theta = range("irrigator.controller.k_theta", c.k_theta, 0.0, 100.0)?;
        let k_p = range("irrigator.controller.k_p", c.k_p, 0.0, 1000.0)?;
        let k_i = range("irrigator.controller.k_i", c.k_i, 0.0, 1000.0)?;
        let stale_after_s = range(
            "irrigator.controller.stale_after_s",
            c.stale_after_s,
            0.05,
            10.0,
        )?;

        let max_sync_m = range("irrigator.controller.max_sync_m", c.max_sync_m, 0.01, 2.0)?;
        let d = &self.drive;
        let drive = DriveRamp {
            accel_s: range("irrigator.drive.accel_time_s", d.accel_time_s, 0.0, 600.0)?,
            decel_s: range("irrigator.drive.decel_time_s", d.decel_time_s, 0.0, 600.0)?,
            base_hz: range("irrigator.drive.ramp_base_hz", d.ramp_base_hz, 10.0, 400.0)?,
            quick_s: match d.quick_stop_time_s {
                Some(q) => Some(range("irrigator.drive.quick_stop_time_s", q, 0.1, 600.0)?),
                None => None,
            },
        };
        let drive_max = |key: &str, hz: f64| {
            let hz = range(key, hz, 6.0, 400.0)?;
            rt_core::drive::DriveParams::reference()
                .with_max_hz(hz)
                .map_err(|_| ScenarioError::Range {
                    key: key.to_string(),
                    value: format!("{hz}"),
                    allowed: "above 6 Hz (Table 1's lowest), at most 400".to_string(),
                })
        };
        let all = drive_max("irrigator.drive.max_hz", d.max_hz.unwrap_or(120.0))?;
        let mut drive_maps = vec![all; sub_towers + 2];
        for (k, l) in d.limit.iter().enumerate() {
            let key = format!("irrigator.drive.limit[{k}]");
            let id = l.drive as usize;
            range_u(
                &format!("{key}.drive"),
                l.drive,
                0,
                (drive_maps.len() - 1) as u64,
            )?;
            drive_maps[id] = drive_max(&format!("{key}.max_hz"), l.max_hz)?;
        }

        let dist = &self.disturbance;
        let slip = slip(
            "irrigator.disturbance",
            dist.slip_walk_sigma,
            dist.slip_walk_tau_s,
            dist.slip_bound,
        )?;
        let main_imbalance = range(
            "irrigator.disturbance.main_imbalance",
            dist.main_imbalance,
            -0.5,
            0.5,
        )?;
        if dist.initial_offset_m.len() != sub_towers {
            return Err(invalid(
                "irrigator.disturbance.initial_offset_m",
                format!(
                    "has {} entries, needs one per sub-tower ({sub_towers})",
                    dist.initial_offset_m.len()
                ),
            ));
        }
        let mut initial_offset_m = Vec::with_capacity(sub_towers);
        for (i, &o) in dist.initial_offset_m.iter().enumerate() {
            initial_offset_m.push(range(
                &format!("irrigator.disturbance.initial_offset_m[{i}]"),
                o,
                -2.0,
                2.0,
            )?);
        }
        let mut patches = Vec::new();
        for (k, p) in dist.patch.iter().enumerate() {
            let key = format!("irrigator.disturbance.patch[{k}]");
            let tower = range_u(&format!("{key}.tower"), p.tower, 0, sub_towers as u64)? as usize;
            let from_m = range(&format!("{key}.from_m"), p.from_m, -1.0e4, 1.0e4)?;
            let to_m = range(&format!("{key}.to_m"), p.to_m, -1.0e4, 1.0e4)?;
            if to_m <= from_m {
                return Err(invalid(
                    &format!("{key}.to_m"),
                    "must be greater than from_m",
                ));
            }
            let speed_factor = range(&format!("{key}.speed_factor"), p.speed_factor, 0.0, 2.0)?;
            patches.push(Patch {
                tower,
                from_m,
                to_m,
                speed_factor,
            });
        }
        let mut stuck = Vec::new();
        for (k, s) in dist.stuck.iter().enumerate() {
            let key = format!("irrigator.disturbance.stuck[{k}]");
            stuck.push(Stuck {
                tower: range_u(&format!("{key}.tower"), s.tower, 0, sub_towers as u64)? as usize,
                at_s: range(&format!("{key}.at_s"), s.at_s, 0.0, 1.0e6)?,
            });
        }

        let s = &self.sensor;
        let rtk_rate = range("irrigator.sensor.rate_hz", s.rate_hz, 0.1, 100.0)?;
        let heading_per_m = range(
            "irrigator.sensor.heading_sigma_deg_per_m",
            s.heading_sigma_deg_per_m,
            0.0,
            10.0,
        )?;
        let rtk = RtkModel {
            period_s: 1.0 / rtk_rate,
            position_sigma_m: range(
                "irrigator.sensor.position_sigma_m",
                s.position_sigma_m,
                0.0,
                5.0,
            )?,
            heading_sigma_rad: (heading_per_m / antenna_baseline_m).to_radians(),
            float_sigma_m: range("irrigator.sensor.float_sigma_m", s.float_sigma_m, 0.0, 50.0)?,
        };
        let mut outages = Vec::new();
        for (k, o) in s.outage.iter().enumerate() {
            let key = format!("irrigator.sensor.outage[{k}]");
            let tower = range_u(&format!("{key}.tower"), o.tower, 0, sub_towers as u64)? as usize;
            let from_s = range(&format!("{key}.from_s"), o.from_s, 0.0, 1.0e6)?;
            let to_s = range(&format!("{key}.to_s"), o.to_s, 0.0, 1.0e6)?;
            if to_s <= from_s {
                return Err(invalid(
                    &format!("{key}.to_s"),
                    "must be greater than from_s",
                ));
            }
            outages.push(Outage {
                tower,
                from_s,
                to_s,
                fix: fix_kind(&format!("{key}.fix"), &o.fix)?,
            });
        }
        let link = self.link.validate("irrigator.link")?;
        let field_limit_m = range(
            "irrigator.controller.field_limit_m",
            c.field_limit_m.unwrap_or(0.30),
            0.05,
            2.0,
        )?;
        let stop_margin_m = range(
            "irrigator.controller.stop_margin_m",
            c.stop_margin_m.unwrap_or(0.08),
            0.0,
            field_limit_m * 0.9,
        )?;
        let stop = StopCheck {
            speed_mps: speed_mpm / 60.0,
            drive,
            field_limit_m,
            stop_margin_m,
            control_period_s,
            rtk_period_s: 1.0 / rtk_rate,
            sensor_max_s: link.sensor_max_s,
            command_max_s: link.command_max_s,
        };
        let safe_stop = stop.choose()?;

        Ok(IrrigatorScenario {
            distance_m,
            speed_mps: speed_mpm / 60.0,
            plant_dt_s,
            control_period_s,
            time_limit_s,
            sub_towers,
            spacing_m,
            track_width_m,
            antenna_baseline_m,
            variant,
            k_l,
            k_theta,
            k_p,
            k_i,
            stale_after_s,
            max_sync_m,
            field_limit_m,
            stop_margin_m,
            safe_stop,
            drive,
            drive_maps,
            slip,
            main_imbalance,
            initial_offset_m,
            patches,
            stuck,
            rtk,
            outages,
            link,
        })
    }
}

impl RawSprayer {
    fn validate(self) -> Result<SprayerScenario, ScenarioError> {
        let r = &self.run;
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
        let f = &self.field;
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
        let time_limit_s = match r.time_limit_s {
            Some(t) => range("sprayer.run.time_limit_s", t, 1.0, 1.0e6)?,
            None => {
                let path = rows as f64 * row_length_m
                    + (rows as f64 - 1.0) * row_spacing_m / edge_angle_deg.to_radians().cos();
                3.0 * path / speed_mps.min(translate_speed_mps) + 60.0
            }
        };
        let g = &self.geometry;
        let c = &self.controller;
        let ch = &self.chassis;
        let gr = &self.ground;
        let ground = match gr.kind.as_str() {
            "hard" => GroundKind::Hard,
            "field" => GroundKind::Field,
            s => {
                return Err(invalid(
                    "sprayer.ground.kind",
                    format!("`{s}` is not one of hard, field"),
                ));
            }
        };
        let s = &self.sensor;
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
            lead_in_m: range("sprayer.field.lead_in_m", f.lead_in_m, 0.0, 100.0)?,
            track_m: range("sprayer.geometry.track_m", g.track_m, 0.3, 10.0)?,
            wheelbase_m: range("sprayer.geometry.wheelbase_m", g.wheelbase_m, 0.3, 10.0)?,
            steer_limit_rad: range(
                "sprayer.geometry.steer_limit_deg",
                g.steer_limit_deg,
                90.0,
                180.0,
            )?
            .to_radians(),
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
            steer_rate_rad_s: range(
                "sprayer.chassis.steer_rate_deg_per_s",
                ch.steer_rate_deg_per_s,
                1.0,
                720.0,
            )?
            .to_radians(),
            steer_error: range(
                "sprayer.chassis.steer_error_percent",
                ch.steer_error_percent,
                0.0,
                20.0,
            )? / 100.0,
            wheel_speed_tau_s: range(
                "sprayer.chassis.wheel_speed_tau_s",
                ch.wheel_speed_tau_s,
                0.0,
                10.0,
            )?,
            ground,
            slip: slip(
                "sprayer.ground",
                gr.slip_walk_sigma,
                gr.slip_walk_tau_s,
                gr.slip_bound,
            )?,
            lateral_drift_sigma_mps: range(
                "sprayer.ground.lateral_drift_sigma_m_per_s",
                gr.lateral_drift_sigma_m_per_s,
                0.0,
                1.0,
            )?,
            yaw_disturbance_sigma_rad_s: range(
                "sprayer.ground.yaw_disturbance_sigma_deg_per_s",
                gr.yaw_disturbance_sigma_deg_per_s,
                0.0,
                30.0,
            )?
            .to_radians(),
            rtk_period_s: 1.0 / rtk_rate,
            position_sigma_m: range(
                "sprayer.sensor.position_sigma_m",
                s.position_sigma_m,
                0.0,
                5.0,
            )?,
            imu_period_s: 1.0 / imu_rate,
            heading_sigma_rad: range(
                "sprayer.sensor.heading_sigma_deg",
                s.heading_sigma_deg,
                0.0,
                10.0,
            )?
            .to_radians(),
            antenna_offset_m: antenna,
            controller_antenna_offset_m: [
                lever(
                    "sprayer.controller.antenna_x_m",
                    c.antenna_x_m.unwrap_or(antenna[0]),
                )?,
                lever(
                    "sprayer.controller.antenna_y_m",
                    c.antenna_y_m.unwrap_or(antenna[1]),
                )?,
            ],
            outages,
            link: self.link.validate("sprayer.link")?,
        })
    }
}

/// A lever-arm component, m: finite, within ±10 m.
fn lever(key: &str, v: f64) -> Result<f64, ScenarioError> {
    range(key, v, -10.0, 10.0)
}

/// The configuration check of issue 12 item 1: a neighbour stuck at full speed must
/// still stand still inside `field_limit_m` (see `rt_core::machine::standstill`).
#[derive(Debug, Clone, Copy)]
pub struct StopCheck {
    pub speed_mps: f64,
    pub drive: DriveRamp,
    pub field_limit_m: f64,
    pub stop_margin_m: f64,
    pub control_period_s: f64,
    pub rtk_period_s: f64,
    pub sensor_max_s: f64,
    pub command_max_s: f64,
}

/// Time constant of the standstill prediction's speed estimate, s.
pub const STOP_SPEED_TAU_S: f64 = 2.0;

impl StopCheck {
    /// The standstill model of a safe stop of `kind`.
    pub fn model(&self, kind: SafeStop) -> rt_core::machine::standstill::StandstillModel {
        rt_core::machine::standstill::StandstillModel {
            limit_m: self.field_limit_m,
            margin_m: self.stop_margin_m,
            stop_delay_s: self.command_max_s + self.control_period_s,
            decel_hz_per_s: self.drive.stop_hz_per_s(kind),
            speed_tau_s: STOP_SPEED_TAU_S,
            drive: rt_core::drive::DriveParams::reference(),
            ramp_up_hz_per_s: self.drive.base_hz / self.drive.accel_s,
            ramp_down_hz_per_s: self.drive.base_hz / self.drive.decel_s,
        }
    }

    /// From the stall to the stop decision, worst case, s: one fix period, the sensor
    /// link, and the speed estimate's time constant.
    pub fn detect_s(&self) -> f64 {
        self.rtk_period_s + self.sensor_max_s + STOP_SPEED_TAU_S
    }

    /// The check of a stop of `kind` on the simulated drive (one map for every
    /// drive, the reference machine's).
    pub fn assess(&self, kind: SafeStop) -> rt_core::machine::standstill::Assessment {
        rt_core::machine::standstill::assess(
            self.speed_mps,
            kind,
            self.detect_s(),
            [(self.model(kind), crate::law::drive_map())],
        )
    }

    /// Worst-case true |sync| at standstill for a stop of `kind`, m.
    pub fn worst_case(&self, kind: SafeStop) -> f64 {
        self.assess(kind).worst_case_m
    }

    /// The ramp if it meets the limit, else the quick stop if configured and it does;
    /// else an error naming the keys and the fastest speed each stop allows.
    pub fn choose(&self) -> Result<SafeStop, ScenarioError> {
        let ramp = self.assess(SafeStop::Ramp);
        let quick = self.drive.quick_s.map(|_| self.assess(SafeStop::Quick));
        if ramp.fits() {
            return Ok(SafeStop::Ramp);
        }
        if quick.is_some_and(|q| q.fits()) {
            return Ok(SafeStop::Quick);
        }
        let vmax = |a: rt_core::machine::standstill::Assessment| a.max_set_speed_mps * 60.0;
        let mut allowed = format!(
            "with decel_time_s = {} s at most {:.2} m/min",
            self.drive.decel_s,
            vmax(ramp)
        );
        match self.drive.quick_s.zip(quick) {
            Some((q, quick)) => {
                let _ = std::fmt::Write::write_fmt(
                    &mut allowed,
                    format_args!(
                        ", with quick_stop_time_s = {q} s at most {:.2} m/min",
                        vmax(quick)
                    ),
                );
            }
            None => allowed.push_str(", or set irrigator.drive.quick_stop_time_s"),
        }
        Err(ScenarioError::StopTooLong {
            keys: "irrigator.run.speed_m_per_min × irrigator.drive.decel_time_s / quick_stop_time_s (irrigator.drive.ramp_base_hz, irrigator.controller.field_limit_m, stop_margin_m, irrigator.link.*)".to_string(),
            speed_m_per_min: self.speed_mps * 60.0,
            worst_case_m: ramp
                .worst_case_m
                .min(quick.map_or(f64::INFINITY, |q| q.worst_case_m)),
            budget_m: ramp.budget_m,
            allowed,
        })
    }
}
