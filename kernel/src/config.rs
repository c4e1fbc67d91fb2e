//! Kernel configuration: TOML parsed into raw serde structs (`deny_unknown_fields`),
//! then validated into typed values. Every error names the field (dotted TOML path)
//! and the allowed range.
//!
//! Units: durations in the file are *machine time* in milliseconds; the loop compares
//! them with wall time divided by the time scale K. Angles in degrees in the file,
//! radians inside. Speeds m/s, gains SI (see `docs/control.md`).

use std::path::{Path, PathBuf};

use serde::Deserialize;

use fieldctl_ipc::msg::{FixQuality, MAX_DRIVES, MAX_TOWERS};
use fieldctl_ipc::names::{Instance, validate_segment};

use rt_core::control::{CascadeParams, PathParams};
use rt_core::drive::{DriveError, DriveParams};
use rt_core::geodesy::{EnuFrame, Lla};
use rt_core::route::{FieldPlan, Point, Route, RouteError, Side};

/// Why a configuration was refused.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("reading {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// TOML syntax error, unknown field, missing field or wrong type.
    #[error("{0}")]
    Parse(String),
    /// A value outside its allowed range.
    #[error("config field `{field}` = {value}: allowed {allowed}")]
    Invalid {
        /// Dotted path of the field, e.g. `irrigator.gains.k_l`.
        field: String,
        /// The rejected value as written.
        value: String,
        /// The allowed range or set.
        allowed: String,
    },
    /// Speed × stop time that cannot keep a stuck neighbour inside the field limit at
    /// standstill (issue 12 item 1).
    #[error(
        "config keys {keys}: at {speed_m_per_min:.2} m/min a stuck neighbour would stand still at {worst_case_m:.3} m of sync, over the {budget_m:.3} m allowed (field limit less margin); allowed: {allowed}"
    )]
    StopTooLong {
        keys: String,
        speed_m_per_min: f64,
        worst_case_m: f64,
        budget_m: f64,
        allowed: String,
    },
}

fn invalid(
    field: impl Into<String>,
    value: impl ToString,
    allowed: impl Into<String>,
) -> ConfigError {
    ConfigError::Invalid {
        field: field.into(),
        value: value.to_string(),
        allowed: allowed.into(),
    }
}

fn range(field: &str, v: f64, min: f64, max: f64) -> Result<f64, ConfigError> {
    if v.is_finite() && v >= min && v <= max {
        Ok(v)
    } else {
        Err(invalid(field, v, format!("[{min}, {max}]")))
    }
}

fn range_u(field: &str, v: u64, min: u64, max: u64) -> Result<u64, ConfigError> {
    if (min..=max).contains(&v) {
        Ok(v)
    } else {
        Err(invalid(field, v, format!("{min}..={max}")))
    }
}

// ---------------------------------------------------------------- raw (serde) form

/// The file as written.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawConfig {
    /// iceoryx2 machine-instance prefix.
    pub instance: String,
    /// Time scale K >= 1 (simulated field runs K times faster than real time).
    #[serde(default = "one")]
    pub time_scale: f64,
    /// Loop rate, Hz (machine time).
    pub loop_rate_hz: f64,
    /// Heartbeat period, ms of wall time (not scaled).
    #[serde(default = "default_hb_ms")]
    pub heartbeat_period_ms: f64,
    /// `irrigator` or `sprayer`.
    pub machine: String,
    pub irrigator: Option<RawIrrigator>,
    pub sprayer: Option<RawSprayer>,
    #[serde(default)]
    pub staleness: RawStaleness,
    #[serde(default)]
    pub rt: RawRt,
    #[serde(default)]
    pub histograms: RawHistograms,
}

fn one() -> f64 {
    1.0
}
fn default_hb_ms() -> f64 {
    50.0
}

#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawLatLon {
    pub lat_deg: f64,
    pub lon_deg: f64,
    #[serde(default)]
    pub height_m: f64,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawIrrigator {
    /// Sub-towers N (the main tower is extra).
    pub sub_towers: u64,
    /// Main-tower track width W_s, m.
    pub track_width_m: f64,
    /// Set speed along A->B, m/s (negative drives B->A).
    pub set_speed_mps: f64,
    /// `paper` or `improved`.
    #[serde(default = "paper")]
    pub controller: String,
    /// VFD ramp settings (used by the `improved` law's drive model).
    #[serde(default)]
    pub vfd: RawVfd,
    #[serde(default)]
    pub gains: RawIrrigatorGains,
    #[serde(default = "default_heading_limit")]
    pub max_heading_error_deg: f64,
    #[serde(default = "default_yaw")]
    pub max_yaw_rate: f64,
    /// Measured |x_i - x_0| that stops the machine (latched), m.
    #[serde(default = "default_max_sync")]
    pub max_sync_m: f64,
    /// True |sync| that must hold at standstill after a stop, m.
    #[serde(default = "default_max_sync")]
    pub field_limit_m: f64,
    /// Taken off `field_limit_m` for noise and estimator lag: the predicted sync at
    /// standstill stops the machine beyond `field_limit_m - stop_margin_m`, m.
    #[serde(default = "default_stop_margin")]
    pub stop_margin_m: f64,
    /// `rtk_fixed`, `rtk_float`, `dgps` or `gps`.
    #[serde(default = "rtk_fixed")]
    pub min_fix: String,
    /// End of the run: the main tower's x along A->B, m from A, at which the job is
    /// done (every drive stopped, `KernelMode::Done`). None: the machine runs until
    /// stopped.
    #[serde(default)]
    pub end_x_m: Option<f64>,
    pub path: RawPath,
    pub drives: Vec<RawDrive>,
}

fn paper() -> String {
    "paper".into()
}
fn rtk_fixed() -> String {
    "rtk_fixed".into()
}
fn default_heading_limit() -> f64 {
    30.0
}
fn default_yaw() -> f64 {
    0.02
}
fn default_max_sync() -> f64 {
    0.30
}
fn default_stop_margin() -> f64 {
    0.08
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawVfd {
    /// Frequency the ramp times refer to, Hz.
    pub ramp_base_hz: f64,
    /// Acceleration time 0 -> `ramp_base_hz`, s (machine time).
    pub accel_time_s: f64,
    /// Deceleration time `ramp_base_hz` -> 0, s.
    pub decel_time_s: f64,
    /// How the drives stop on a safe stop: `ramp` (`decel_time_s`) or `quick` (the
    /// VFD's quick stop, `quick_stop_time_s`). Must match the vfd-bridge's `safe_stop`.
    #[serde(default = "ramp")]
    pub safe_stop: String,
    /// Quick-stop time `ramp_base_hz` -> 0, s (the drive's quick-stop deceleration).
    #[serde(default)]
    pub quick_stop_time_s: Option<f64>,
}

fn ramp() -> String {
    "ramp".into()
}

impl Default for RawVfd {
    fn default() -> Self {
        Self {
            ramp_base_hz: 50.0,
            accel_time_s: 10.0,
            decel_time_s: 10.0,
            safe_stop: ramp(),
            quick_stop_time_s: None,
        }
    }
}

#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawIrrigatorGains {
    pub k_l: f64,
    pub k_theta: f64,
    pub k_p: f64,
    pub k_i: f64,
}

impl Default for RawIrrigatorGains {
    fn default() -> Self {
        let g = rt_core::control::PaperGains::irrigator();
        Self {
            k_l: g.k_l,
            k_theta: g.k_theta,
            k_p: g.k_p,
            k_i: g.k_i,
        }
    }
}

#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawPath {
    pub a: RawLatLon,
    pub b: RawLatLon,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawDrive {
    /// Logical drive id (0 main-left, 1 main-right, 1+i sub-tower i).
    pub id: u64,
    /// Bus name (service segment).
    pub bus: String,
    /// Modbus slave address 1..=247.
    pub slave: u64,
    /// Highest frequency this drive may be commanded, Hz (its P0.xx max-frequency
    /// parameter and the vfd-bridge's `max_hz`); it is the top of the drive's map,
    /// so the law plans with it (setpoints are still clamped to it).
    #[serde(default)]
    pub max_hz: Option<f64>,
    /// Speed <-> frequency map by gear train (exclusive with `table`; default: seed
    /// 000 Table 1).
    #[serde(default)]
    pub gear: Option<RawGear>,
    /// Speed <-> frequency map as `[[hz, m_per_min], ...]` points (exclusive with
    /// `gear`).
    #[serde(default)]
    pub table: Option<Vec<[f64; 2]>>,
}

/// `gear = { motor_rpm_per_hz, ratio, wheel_diameter_m }`: speed = hz · rpm_per_hz /
/// ratio · π d / 60 m/s.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawGear {
    pub motor_rpm_per_hz: f64,
    pub ratio: f64,
    pub wheel_diameter_m: f64,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawSprayer {
    /// `pid` or `neuron`.
    pub controller: String,
    /// Start A and end B of the first row.
    pub row: RawPath,
    pub row_spacing_m: f64,
    pub rows: u64,
    /// `left` or `right` of A->B.
    pub side: String,
    /// `rectangle` (default) or `oblique` (seed 001 Fig. 1a / 1b).
    #[serde(default = "default_shape")]
    pub shape: String,
    /// Length of the first row from A towards B, m (default |AB|).
    pub row_length_m: Option<f64>,
    /// Headland edge angles from the perpendicular to the rows, deg (oblique only).
    #[serde(default)]
    pub start_edge_deg: f64,
    #[serde(default)]
    pub end_edge_deg: f64,
    /// `translation` or `diagonal` (default: the shape's, checked against it).
    pub line_change: Option<String>,
    /// Every other row in reverse with the body heading held (the planner's only mode).
    #[serde(default = "yes")]
    pub reverse_rows: bool,
    /// Lead-in before A with the pump off, m.
    #[serde(default)]
    pub lead_in_m: f64,
    /// RTK antenna on the body from the chassis centre.
    #[serde(default)]
    pub antenna: RawAntenna,
    /// Steering actuator rate (angle commands within a segment), deg/s.
    #[serde(default = "default_steer_rate")]
    pub steer_rate_deg_per_s: f64,
    #[serde(default = "default_row_speed")]
    pub row_speed_mps: f64,
    /// Steering bus (service segment).
    pub steer_bus: String,
    #[serde(default = "rtk_fixed")]
    pub min_fix: String,
}

fn default_row_speed() -> f64 {
    0.7
}
fn default_shape() -> String {
    "rectangle".to_string()
}
fn yes() -> bool {
    true
}
fn default_steer_rate() -> f64 {
    38.3
}

/// `antenna = { x_m, y_m }`: body x forward, y left of the chassis centre, m.
#[derive(Debug, Clone, Copy, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawAntenna {
    #[serde(default)]
    pub x_m: f64,
    #[serde(default)]
    pub y_m: f64,
}

#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawStaleness {
    /// Oldest usable RTK sample, ms machine time.
    pub rtk_ms: f64,
    /// Oldest usable drive/steering status, ms machine time.
    pub actuator_status_ms: f64,
    /// Oldest usable safety state, ms machine time.
    pub safety_ms: f64,
}

impl Default for RawStaleness {
    fn default() -> Self {
        Self {
            rtk_ms: 440.0,
            actuator_status_ms: 1000.0,
            safety_ms: 400.0,
        }
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawRt {
    /// SCHED_FIFO priority 1..=99, 0 = leave the scheduler alone.
    #[serde(default)]
    pub sched_fifo_priority: u64,
    #[serde(default = "warn")]
    pub sched_fifo_policy: String,
    #[serde(default)]
    pub mlockall: bool,
    #[serde(default = "warn")]
    pub mlockall_policy: String,
    /// CPU to pin the loop thread to; absent = no pinning.
    pub cpu: Option<u64>,
    #[serde(default = "warn")]
    pub cpu_policy: String,
}

fn warn() -> String {
    "warn".into()
}

impl Default for RawRt {
    fn default() -> Self {
        Self {
            sched_fifo_priority: 0,
            sched_fifo_policy: warn(),
            mlockall: false,
            mlockall_policy: warn(),
            cpu: None,
            cpu_policy: warn(),
        }
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawHistograms {
    /// Interval log path (relative: to the histogram directory).
    #[serde(default = "default_hlog")]
    pub hlog: String,
    /// Percentile output path (relative: to the histogram directory).
    #[serde(default = "default_hgrm")]
    pub hgrm: String,
    /// Snapshot / interval period, ms of wall time.
    #[serde(default = "default_snapshot_ms")]
    pub snapshot_period_ms: f64,
    /// Highest trackable value, ms (larger values are clamped and counted).
    #[serde(default = "default_highest_ms")]
    pub highest_ms: f64,
}

fn default_hlog() -> String {
    "kernel.hlog".into()
}
fn default_hgrm() -> String {
    "kernel.hgrm".into()
}
fn default_snapshot_ms() -> f64 {
    2000.0
}
fn default_highest_ms() -> f64 {
    10_000.0
}

impl Default for RawHistograms {
    fn default() -> Self {
        Self {
            hlog: default_hlog(),
            hgrm: default_hgrm(),
            snapshot_period_ms: default_snapshot_ms(),
            highest_ms: default_highest_ms(),
        }
    }
}

// ---------------------------------------------------------------- validated form

/// What to do when the host refuses an RT setting.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Policy {
    /// Log a warning, set `RT_DEGRADED` in the heartbeat and continue.
    Warn,
    /// Refuse to start.
    Strict,
}

fn policy(field: &str, s: &str) -> Result<Policy, ConfigError> {
    match s {
        "warn" => Ok(Policy::Warn),
        "strict" => Ok(Policy::Strict),
        _ => Err(invalid(field, s, "one of \"warn\", \"strict\"")),
    }
}

fn min_fix(field: &str, s: &str) -> Result<FixQuality, ConfigError> {
    match s {
        "rtk_fixed" => Ok(FixQuality::RtkFixed),
        "rtk_float" => Ok(FixQuality::RtkFloat),
        "dgps" => Ok(FixQuality::Dgps),
        "gps" => Ok(FixQuality::Gps),
        _ => Err(invalid(
            field,
            s,
            "one of \"rtk_fixed\", \"rtk_float\", \"dgps\", \"gps\"",
        )),
    }
}

/// True if `q` meets the required level (RTK fixed > float > DGPS > GPS; dead
/// reckoning and none never do).
pub fn fix_meets(q: u8, required: FixQuality) -> bool {
    let rank = |f: FixQuality| match f {
        FixQuality::RtkFixed => 4,
        FixQuality::RtkFloat => 3,
        FixQuality::Dgps => 2,
        FixQuality::Gps => 1,
        FixQuality::None | FixQuality::DeadReckoning => 0,
    };
    match FixQuality::try_from(q) {
        Ok(f) => rank(f) > 0 && rank(f) >= rank(required),
        Err(_) => false,
    }
}

/// RT settings.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RtSettings {
    /// 1..=99, or `None`.
    pub sched_fifo: Option<(u8, Policy)>,
    pub mlockall: Option<Policy>,
    pub cpu: Option<(usize, Policy)>,
}

/// One drive on a bus.
#[derive(Debug, Clone, PartialEq)]
pub struct DriveSlot {
    pub id: u8,
    pub bus: String,
    pub slave: u8,
    /// Setpoint ceiling, Hz (the top of `map`).
    pub max_hz: f64,
    /// The drive's speed <-> frequency map (validated; `f_max_hz` is `max_hz` or the
    /// top of the map's curve, whichever is lower).
    pub map: DriveParams,
}

/// Which irrigator law runs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum IrrigatorLawKind {
    /// Seed 000 eq 14-22 (`rt_core::machine::PaperLaw`).
    Paper,
    /// `rt_core::machine::improved::ImprovedLaw` with the VFD ramps of its drive model, Hz/s.
    Improved {
        ramp_up_hz_per_s: f64,
        ramp_down_hz_per_s: f64,
    },
}

/// Validated irrigator profile.
#[derive(Debug, Clone, PartialEq)]
pub struct IrrigatorConfig {
    /// N.
    pub sub_towers: usize,
    /// Set speed along A->B, m/s.
    pub set_speed_mps: f64,
    pub path_a: Lla,
    pub path_b: Lla,
    pub path: PathParams,
    pub cascade: CascadeParams,
    pub min_fix: FixQuality,
    pub law: IrrigatorLawKind,
    /// Sync-error stop limit, m.
    pub max_sync_m: f64,
    /// Deceleration of a safe stop (the VFD ramp-down or its quick stop), Hz/s: the
    /// controller decides stops on the sync error predicted at standstill under it
    /// (`machine::standstill`).
    pub stop_decel_hz_per_s: f64,
    /// Which stop `stop_decel_hz_per_s` is.
    pub safe_stop: SafeStopKind,
    /// The drives' running ramps (acceleration, deceleration), Hz/s.
    pub run_ramps_hz_per_s: (f64, f64),
    /// True |sync| that must hold at standstill, m.
    pub field_limit_m: f64,
    /// Margin off `field_limit_m` for the predicted standstill, m.
    pub stop_margin_m: f64,
    /// The job is done when the main tower's nav-frame x reaches this (moving in the
    /// direction of the set speed), m.
    pub end_x_m: Option<f64>,
    /// Drive id i at index i (all ids 0..=N+1 present).
    pub drives: Vec<DriveSlot>,
    /// Distinct bus names, in first-seen order.
    pub buses: Vec<String>,
}

/// How the drives stop on a safe stop.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SafeStopKind {
    /// The normal ramp-down (`irrigator.vfd.decel_time_s`).
    Ramp,
    /// The VFD's quick stop (`irrigator.vfd.quick_stop_time_s`).
    Quick,
}

/// Time constant of the standstill guard's speed estimate, s.
pub const STOP_SPEED_TAU_S: f64 = 3.0;
/// From the stop decision until the drives begin to decelerate, s (command path and
/// bus cycle, generous).
pub const STOP_DELAY_S: f64 = 0.4;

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
        // the ramp-down must hold from a tower catching up faster than the set speed
        let headroom = match self.safe_stop {
            SafeStopKind::Ramp => rt_core::machine::standstill::RAMP_SPEED_HEADROOM,
            SafeStopKind::Quick => 1.0,
        };
        let detect_s = rtk_stale_ms / 1000.0 + STOP_SPEED_TAU_S;
        let budget = self.field_limit_m - self.stop_margin_m;
        let mut worst = 0.0f64;
        let mut vmax = f64::INFINITY;
        for k in 0..self.drives.len() {
            let m = self.standstill_model(k);
            let map = m
                .validate()
                .map_err(|e| invalid(format!("irrigator.drives[id = {k}]"), e, "a valid map"))?;
            worst = worst.max(rt_core::machine::standstill::worst_case(
                &m,
                &map,
                v * headroom,
                detect_s,
            ));
            vmax = vmax.min(rt_core::machine::standstill::max_speed(&m, &map, detect_s) / headroom);
        }
        if worst <= budget {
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

/// Sprayer steering law.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SprayerLaw {
    Pid,
    Neuron,
}

/// Validated sprayer profile.
#[derive(Debug, Clone, PartialEq)]
pub struct SprayerConfig {
    pub law: SprayerLaw,
    pub row_a: Lla,
    pub row_b: Lla,
    pub row_spacing_m: f64,
    pub rows: usize,
    pub left: bool,
    /// First row length, m (|AB| unless `row_length_m` is given).
    pub row_length_m: Option<f64>,
    /// Start / end headland edge angles from the perpendicular, rad (0 = rectangle).
    pub start_edge_rad: f64,
    pub end_edge_rad: f64,
    /// Lead-in before A, m (0 = none).
    pub lead_in_m: f64,
    /// RTK antenna (body x forward, y left) from the chassis centre, m.
    pub antenna_offset_m: [f64; 2],
    /// Steering actuator rate, rad/s.
    pub steer_rate_rad_s: f64,
    pub row_speed_mps: f64,
    pub steer_bus: String,
    pub min_fix: FixQuality,
}

impl SprayerConfig {
    /// The local ENU frame at A and the planned route in it (seed 001 Fig. 1, the
    /// planner of [`rt_core::route`]).
    pub fn route(&self) -> Result<(EnuFrame, Route), RouteError> {
        let enu = EnuFrame::new(self.row_a);
        let b = enu.enu_from_lla(&self.row_b);
        let mut plan = FieldPlan::rectangle(
            Point::new(0.0, 0.0),
            libm::atan2(b.n, b.e),
            self.row_length_m.unwrap_or(libm::hypot(b.e, b.n)),
            self.row_spacing_m,
            self.rows,
            if self.left { Side::Left } else { Side::Right },
        );
        plan.start_edge_angle = self.start_edge_rad;
        plan.end_edge_angle = self.end_edge_rad;
        plan.lead_in = self.lead_in_m;
        Ok((enu, Route::plan(&plan)?))
    }
}

/// Machine profile.
#[derive(Debug, Clone, PartialEq)]
pub enum MachineConfig {
    Irrigator(IrrigatorConfig),
    Sprayer(SprayerConfig),
}

/// Staleness limits in *wall* nanoseconds (machine-time limit / K).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Staleness {
    pub rtk_ns: u64,
    pub actuator_status_ns: u64,
    pub safety_ns: u64,
}

/// Histogram output.
#[derive(Debug, Clone, PartialEq)]
pub struct HistConfig {
    pub hlog: PathBuf,
    pub hgrm: PathBuf,
    /// Wall ns.
    pub snapshot_period_ns: u64,
    pub highest_ns: u64,
}

/// The validated kernel configuration.
#[derive(Debug, Clone, PartialEq)]
pub struct KernelConfig {
    pub instance: Instance,
    pub time_scale: f64,
    /// Loop rate in machine time, Hz.
    pub loop_rate_hz: f64,
    /// Loop period in wall time (machine period / K), ns.
    pub period_ns: u64,
    /// Loop period in machine time, s.
    pub machine_period_s: f64,
    /// Heartbeat period, wall ns.
    pub heartbeat_period_ns: u64,
    pub machine: MachineConfig,
    pub staleness: Staleness,
    /// Staleness limit of RTK samples in machine time, s (passed to the laws).
    pub rtk_max_age_s: f64,
    pub rt: RtSettings,
    pub hist: HistConfig,
}

/// Command-line overrides (the process contract).
#[derive(Debug, Clone, Default)]
pub struct Overrides {
    pub instance: Option<String>,
    pub time_scale: Option<f64>,
    /// Directory relative histogram paths are resolved against (default: the working
    /// directory).
    pub hist_dir: Option<PathBuf>,
    /// Irrigator: `irrigator.end_x_m` (the course of a simulated run).
    pub end_x_m: Option<f64>,
}

impl KernelConfig {
    /// Read, parse and validate `path`. Relative histogram paths resolve against
    /// `ov.hist_dir`, else the working directory (a supervised kernel runs in its run
    /// directory, so its histograms land there and never next to the shipped configs).
    pub fn load(path: &Path, ov: &Overrides) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            path: path.to_owned(),
            source,
        })?;
        Self::parse(&text, ov, Path::new("."))
    }

    /// Parse and validate TOML text; relative histogram paths resolve against
    /// `ov.hist_dir` or else `base`.
    pub fn parse(text: &str, ov: &Overrides, base: &Path) -> Result<Self, ConfigError> {
        let raw: RawConfig = toml::from_str(text).map_err(|e| ConfigError::Parse(e.to_string()))?;
        Self::validate(raw, ov, base)
    }

    /// Validate a raw configuration.
    pub fn validate(mut raw: RawConfig, ov: &Overrides, base: &Path) -> Result<Self, ConfigError> {
        if let Some(i) = &ov.instance {
            raw.instance = i.clone();
        }
        if let Some(k) = ov.time_scale {
            raw.time_scale = k;
        }
        if let Some(x) = ov.end_x_m {
            match raw.irrigator.as_mut() {
                Some(irr) => irr.end_x_m = Some(x),
                None => {
                    return Err(invalid(
                        "--end-x-m",
                        x.to_string(),
                        "only an irrigator has an end of run on the path",
                    ));
                }
            }
        }
        let instance = Instance::new(&raw.instance).map_err(|e| {
            invalid(
                "instance",
                &raw.instance,
                format!(
                    "1..=32 chars of [a-z0-9_-] starting with [a-z0-9] ({})",
                    e.reason
                ),
            )
        })?;
        let k = range(
            "time_scale",
            raw.time_scale,
            fieldctl_app::TimeScale::MIN,
            fieldctl_app::TimeScale::MAX,
        )?;
        let rate = range("loop_rate_hz", raw.loop_rate_hz, 0.1, 2000.0)?;
        let period_ns = (1e9 / rate / k).round() as u64;
        if !(crate::timing::MIN_PERIOD_NS..=crate::timing::MAX_PERIOD_NS).contains(&period_ns) {
            return Err(invalid(
                "loop_rate_hz",
                rate,
                format!(
                    "loop_rate_hz * time_scale within [0.1, 10000] Hz (got {} Hz wall)",
                    rate * k
                ),
            ));
        }
        let hb = range("heartbeat_period_ms", raw.heartbeat_period_ms, 1.0, 1000.0)?;

        let machine = match raw.machine.as_str() {
            "irrigator" => {
                if raw.sprayer.is_some() {
                    return Err(invalid(
                        "sprayer",
                        "present",
                        "absent when machine = \"irrigator\"",
                    ));
                }
                let Some(ir) = raw.irrigator.as_ref() else {
                    return Err(invalid(
                        "irrigator",
                        "missing",
                        "an [irrigator] table when machine = \"irrigator\"",
                    ));
                };
                MachineConfig::Irrigator(validate_irrigator(ir)?)
            }
            "sprayer" => {
                if raw.irrigator.is_some() {
                    return Err(invalid(
                        "irrigator",
                        "present",
                        "absent when machine = \"sprayer\"",
                    ));
                }
                let Some(sp) = raw.sprayer.as_ref() else {
                    return Err(invalid(
                        "sprayer",
                        "missing",
                        "a [sprayer] table when machine = \"sprayer\"",
                    ));
                };
                MachineConfig::Sprayer(validate_sprayer(sp)?)
            }
            other => {
                return Err(invalid(
                    "machine",
                    other,
                    "one of \"irrigator\", \"sprayer\"",
                ));
            }
        };

        let s = &raw.staleness;
        let rtk_ms = range("staleness.rtk_ms", s.rtk_ms, 1.0, 10_000.0)?;
        let act_ms = range(
            "staleness.actuator_status_ms",
            s.actuator_status_ms,
            1.0,
            60_000.0,
        )?;
        let saf_ms = range("staleness.safety_ms", s.safety_ms, 1.0, 60_000.0)?;
        if let MachineConfig::Irrigator(ir) = &machine {
            ir.check_standstill(rtk_ms)?;
        }
        let wall = |ms: f64| (ms * 1e6 / k).round() as u64;
        let staleness = Staleness {
            rtk_ns: wall(rtk_ms),
            actuator_status_ns: wall(act_ms),
            safety_ns: wall(saf_ms),
        };

        let r = &raw.rt;
        let prio = range_u("rt.sched_fifo_priority", r.sched_fifo_priority, 0, 99)?;
        let prio_pol = policy("rt.sched_fifo_policy", &r.sched_fifo_policy)?;
        let mlock_pol = policy("rt.mlockall_policy", &r.mlockall_policy)?;
        let cpu_pol = policy("rt.cpu_policy", &r.cpu_policy)?;
        let cpu = match r.cpu {
            None => None,
            Some(c) => Some((range_u("rt.cpu", c, 0, 1023)? as usize, cpu_pol)),
        };
        let rt = RtSettings {
            sched_fifo: (prio > 0).then_some((prio as u8, prio_pol)),
            mlockall: r.mlockall.then_some(mlock_pol),
            cpu,
        };

        let h = &raw.histograms;
        let hist_base = ov.hist_dir.clone().unwrap_or_else(|| base.to_path_buf());
        let path_of = |field: &str, p: &str| -> Result<PathBuf, ConfigError> {
            if p.is_empty() {
                return Err(invalid(field, "\"\"", "a non-empty path"));
            }
            let p = PathBuf::from(p);
            Ok(if p.is_absolute() {
                p
            } else {
                hist_base.join(p)
            })
        };
        let hist = HistConfig {
            hlog: path_of("histograms.hlog", &h.hlog)?,
            hgrm: path_of("histograms.hgrm", &h.hgrm)?,
            snapshot_period_ns: (range(
                "histograms.snapshot_period_ms",
                h.snapshot_period_ms,
                100.0,
                60_000.0,
            )? * 1e6) as u64,
            highest_ns: (range("histograms.highest_ms", h.highest_ms, 1.0, 600_000.0)? * 1e6)
                as u64,
        };

        Ok(Self {
            instance,
            time_scale: k,
            loop_rate_hz: rate,
            period_ns,
            machine_period_s: 1.0 / rate,
            heartbeat_period_ns: (hb * 1e6) as u64,
            machine,
            staleness,
            rtk_max_age_s: rtk_ms / 1000.0,
            rt,
            hist,
        })
    }

    /// Number of RTK receivers (towers) the kernel subscribes to.
    pub fn n_towers(&self) -> usize {
        match &self.machine {
            MachineConfig::Irrigator(i) => i.sub_towers + 1,
            MachineConfig::Sprayer(_) => 1,
        }
    }
}

fn lla(field: &str, p: &RawLatLon) -> Result<Lla, ConfigError> {
    let lat = range(&format!("{field}.lat_deg"), p.lat_deg, -89.0, 89.0)?;
    let lon = range(&format!("{field}.lon_deg"), p.lon_deg, -180.0, 180.0)?;
    let h = range(&format!("{field}.height_m"), p.height_m, -1000.0, 10_000.0)?;
    Lla::from_deg(lat, lon, h).map_err(|e| invalid(field, format!("{lat}, {lon}"), e.to_string()))
}

fn path_ends(field: &str, p: &RawPath) -> Result<(Lla, Lla), ConfigError> {
    let a = lla(&format!("{field}.a"), &p.a)?;
    let b = lla(&format!("{field}.b"), &p.b)?;
    rt_core::geodesy::NavFrame::from_lla(a, b).map_err(|e| {
        invalid(
            field,
            "a -> b",
            format!(
                "a path of at least {} m ({e})",
                rt_core::geodesy::MIN_PATH_LENGTH_M
            ),
        )
    })?;
    Ok((a, b))
}

fn validate_irrigator(r: &RawIrrigator) -> Result<IrrigatorConfig, ConfigError> {
    let n = range_u(
        "irrigator.sub_towers",
        r.sub_towers,
        1,
        (MAX_TOWERS - 1) as u64,
    )? as usize;
    let w = range("irrigator.track_width_m", r.track_width_m, 0.1, 50.0)?;
    let v_s = range("irrigator.set_speed_mps", r.set_speed_mps, -1.0, 1.0)?;
    let base = range("irrigator.vfd.ramp_base_hz", r.vfd.ramp_base_hz, 1.0, 400.0)?;
    let acc = range(
        "irrigator.vfd.accel_time_s",
        r.vfd.accel_time_s,
        0.01,
        600.0,
    )?;
    let dec = range(
        "irrigator.vfd.decel_time_s",
        r.vfd.decel_time_s,
        0.01,
        600.0,
    )?;
    let (safe_stop, stop_decel) = match r.vfd.safe_stop.as_str() {
        "ramp" => (SafeStopKind::Ramp, base / dec),
        "quick" => {
            let Some(q) = r.vfd.quick_stop_time_s else {
                return Err(invalid(
                    "irrigator.vfd.quick_stop_time_s",
                    "missing",
                    "the drive's quick-stop time (s per ramp_base_hz) when safe_stop = \"quick\"",
                ));
            };
            let q = range("irrigator.vfd.quick_stop_time_s", q, 0.01, dec)?;
            (SafeStopKind::Quick, base / q)
        }
        other => {
            return Err(invalid(
                "irrigator.vfd.safe_stop",
                other,
                "one of \"ramp\", \"quick\"",
            ));
        }
    };
    if let Some(q) = r.vfd.quick_stop_time_s {
        range("irrigator.vfd.quick_stop_time_s", q, 0.01, dec)?;
    }
    let field_limit_m = range("irrigator.field_limit_m", r.field_limit_m, 0.01, 100.0)?;
    let stop_margin_m = range(
        "irrigator.stop_margin_m",
        r.stop_margin_m,
        0.0,
        field_limit_m * 0.9,
    )?;
    let law = match r.controller.as_str() {
        "paper" => IrrigatorLawKind::Paper,
        "improved" => IrrigatorLawKind::Improved {
            ramp_up_hz_per_s: base / acc,
            ramp_down_hz_per_s: base / dec,
        },
        other => {
            return Err(invalid(
                "irrigator.controller",
                other,
                "one of \"paper\", \"improved\"",
            ));
        }
    };
    let g = &r.gains;
    let path = PathParams {
        k_l: range("irrigator.gains.k_l", g.k_l, 1e-9, 10.0)?,
        k_theta: range("irrigator.gains.k_theta", g.k_theta, 1e-9, 10.0)?,
        track_width: w,
        max_yaw_rate: range("irrigator.max_yaw_rate", r.max_yaw_rate, 1e-6, 1.0)?,
        max_wheel_speed: PathParams::paper().max_wheel_speed,
        max_heading_error: range(
            "irrigator.max_heading_error_deg",
            r.max_heading_error_deg,
            1.0,
            80.0,
        )?
        .to_radians(),
    };
    let mut cascade = CascadeParams::paper();
    cascade.n_towers = n;
    cascade.k_p = range("irrigator.gains.k_p", g.k_p, 0.0, 100.0)?;
    cascade.k_i = range("irrigator.gains.k_i", g.k_i, 0.0, 100.0)?;
    path.validate().map_err(|e| {
        invalid(
            format!("irrigator.{}", e.field),
            e.value,
            format!("[{}, {}]", e.min, e.max),
        )
    })?;
    cascade.validate().map_err(|e| {
        invalid(
            format!("irrigator.{}", e.field),
            e.value,
            format!("[{}, {}]", e.min, e.max),
        )
    })?;
    let (a, b) = path_ends("irrigator.path", &r.path)?;
    let min_fix = min_fix("irrigator.min_fix", &r.min_fix)?;

    let n_drives = n + 2;
    if n_drives > MAX_DRIVES {
        return Err(invalid(
            "irrigator.sub_towers",
            n,
            format!("at most {} drives", MAX_DRIVES),
        ));
    }
    let mut slots: Vec<Option<DriveSlot>> = vec![None; n_drives];
    let mut buses: Vec<String> = Vec::new();
    for (k, d) in r.drives.iter().enumerate() {
        let f = |name: &str| format!("irrigator.drives[{k}].{name}");
        let id = range_u(&f("id"), d.id, 0, (n_drives - 1) as u64)? as usize;
        let slave = range_u(&f("slave"), d.slave, 1, 247)? as u8;
        let max_hz = range(&f("max_hz"), d.max_hz.unwrap_or(120.0), 6.0, 400.0)?;
        let map = drive_map(&f, d, max_hz)?;
        validate_segment("bus", &d.bus).map_err(|e| {
            invalid(
                f("bus"),
                &d.bus,
                format!("1..=32 chars of [a-z0-9_-] ({})", e.reason),
            )
        })?;
        if slots[id].is_some() {
            return Err(invalid(f("id"), id, "each drive id once"));
        }
        if slots
            .iter()
            .flatten()
            .any(|s| s.bus == d.bus && s.slave == slave)
        {
            return Err(invalid(
                f("slave"),
                slave,
                format!("a slave address not used twice on bus {:?}", d.bus),
            ));
        }
        if !buses.contains(&d.bus) {
            buses.push(d.bus.clone());
        }
        slots[id] = Some(DriveSlot {
            id: id as u8,
            bus: d.bus.clone(),
            slave,
            max_hz: map.f_max_hz,
            map,
        });
    }
    let mut drives = Vec::with_capacity(n_drives);
    for (id, s) in slots.into_iter().enumerate() {
        match s {
            Some(s) => drives.push(s),
            None => {
                return Err(invalid(
                    "irrigator.drives",
                    format!("drive id {id} missing"),
                    format!(
                        "one entry for every drive id 0..={} (0 main-left, 1 main-right, 1+i sub-tower i)",
                        n_drives - 1
                    ),
                ));
            }
        }
    }
    if matches!(law, IrrigatorLawKind::Improved { .. })
        && let Some(d) = drives[1..]
            .iter()
            .find(|d| !d.map.same_curve(&drives[0].map))
    {
        return Err(invalid(
            format!("irrigator.drives[id = {}]", d.id),
            "a map unlike drive 0's",
            "one speed/frequency curve for every drive with controller = \"improved\" (max_hz may differ); per-drive curves need controller = \"paper\"",
        ));
    }
    Ok(IrrigatorConfig {
        sub_towers: n,
        set_speed_mps: v_s,
        path_a: a,
        path_b: b,
        path,
        cascade,
        min_fix,
        law,
        max_sync_m: range("irrigator.max_sync_m", r.max_sync_m, 1e-3, 100.0)?,
        stop_decel_hz_per_s: stop_decel,
        safe_stop,
        run_ramps_hz_per_s: (base / acc, base / dec),
        field_limit_m,
        stop_margin_m,
        end_x_m: r
            .end_x_m
            .map(|x| range("irrigator.end_x_m", x, -100_000.0, 100_000.0))
            .transpose()?,
        drives,
        buses,
    })
}

/// The map of one drive: `gear`, `table` or the default (seed 000 Table 1), topped at
/// `max_hz`. Errors name the key (`irrigator.drives[k].table[i]`, `.gear.ratio`, ...).
fn drive_map(
    f: &dyn Fn(&str) -> String,
    d: &RawDrive,
    max_hz: f64,
) -> Result<DriveParams, ConfigError> {
    let named = |prefix: &str, e: DriveError| match e {
        DriveError::NonFinite { field } => {
            invalid(f(&field_key(prefix, field)), "NaN/inf", "finite")
        }
        DriveError::OutOfRange {
            field,
            value,
            min,
            max,
        } => invalid(
            f(&field_key(prefix, field)),
            value,
            if field == "max_hz" {
                format!("above the map's lowest run frequency {min} Hz, at most {max} Hz")
            } else {
                format!("[{min}, {max}]")
            },
        ),
        DriveError::NotMonotonic { index } => invalid(
            f(&format!("table[{index}]")),
            d.table
                .as_ref()
                .and_then(|t| t.get(index))
                .map_or("-".to_string(), |p| format!("[{}, {}]", p[0], p[1])),
            "hz and m_per_min > 0, each strictly above the point before",
        ),
    };
    match (&d.gear, &d.table) {
        (Some(_), Some(_)) => Err(invalid(f("gear"), "gear and table", "either gear or table")),
        (Some(g), None) => {
            DriveParams::from_gear(g.motor_rpm_per_hz, g.ratio, g.wheel_diameter_m, max_hz)
                .map_err(|e| named("gear", e))
        }
        (None, Some(t)) => {
            let pts: Vec<(f64, f64)> = t.iter().map(|p| (p[0], p[1])).collect();
            // Without max_hz the table's last point is the top.
            DriveParams::from_table(&pts, d.max_hz.unwrap_or(0.0)).map_err(|e| named("table", e))
        }
        (None, None) => DriveParams::reference()
            .with_max_hz(max_hz)
            .map_err(|e| named("", e)),
    }
}

fn field_key(prefix: &str, field: &str) -> String {
    match field {
        "max_hz" => "max_hz".to_string(),
        "table" => "table".to_string(),
        _ if prefix.is_empty() => field.to_string(),
        _ => format!("{prefix}.{field}"),
    }
}

fn validate_sprayer(r: &RawSprayer) -> Result<SprayerConfig, ConfigError> {
    let law = match r.controller.as_str() {
        "pid" => SprayerLaw::Pid,
        "neuron" => SprayerLaw::Neuron,
        other => {
            return Err(invalid(
                "sprayer.controller",
                other,
                "one of \"pid\", \"neuron\"",
            ));
        }
    };
    let (a, b) = path_ends("sprayer.row", &r.row)?;
    let left = match r.side.as_str() {
        "left" => true,
        "right" => false,
        other => return Err(invalid("sprayer.side", other, "one of \"left\", \"right\"")),
    };
    validate_segment("bus", &r.steer_bus).map_err(|e| {
        invalid(
            "sprayer.steer_bus",
            &r.steer_bus,
            format!("1..=32 chars of [a-z0-9_-] ({})", e.reason),
        )
    })?;
    // Field shape and line changes (seed 001 Fig. 1): the planner changes lines across
    // a square edge by translation and along an oblique edge diagonally.
    let edge = |key: &str, deg: f64| range(key, deg, -68.0, 68.0).map(f64::to_radians);
    let start_edge_rad = edge("sprayer.start_edge_deg", r.start_edge_deg)?;
    let end_edge_rad = edge("sprayer.end_edge_deg", r.end_edge_deg)?;
    let oblique = match r.shape.as_str() {
        "rectangle" => {
            for (key, v) in [
                ("sprayer.start_edge_deg", r.start_edge_deg),
                ("sprayer.end_edge_deg", r.end_edge_deg),
            ] {
                if v != 0.0 {
                    return Err(invalid(key, v, "0 when shape = \"rectangle\""));
                }
            }
            false
        }
        "oblique" => {
            if r.start_edge_deg == 0.0 && r.end_edge_deg == 0.0 {
                return Err(invalid(
                    "sprayer.end_edge_deg",
                    r.end_edge_deg,
                    "[-68, 68], not 0 with start_edge_deg also 0 when shape = \"oblique\"",
                ));
            }
            true
        }
        other => {
            return Err(invalid(
                "sprayer.shape",
                other,
                "one of \"rectangle\", \"oblique\"",
            ));
        }
    };
    match (r.line_change.as_deref(), oblique) {
        (None, _) | (Some("translation"), false) | (Some("diagonal"), true) => {}
        (Some(v @ ("translation" | "diagonal")), _) => {
            return Err(invalid(
                "sprayer.line_change",
                v,
                if oblique {
                    "\"diagonal\" when shape = \"oblique\" (lines change along the oblique edge)"
                } else {
                    "\"translation\" when shape = \"rectangle\""
                },
            ));
        }
        (Some(v), _) => {
            return Err(invalid(
                "sprayer.line_change",
                v,
                "one of \"translation\", \"diagonal\"",
            ));
        }
    }
    if !r.reverse_rows {
        return Err(invalid(
            "sprayer.reverse_rows",
            false,
            "true (the body heading is held: every other row is driven in reverse)",
        ));
    }
    let row_length_m = r
        .row_length_m
        .map(|v| range("sprayer.row_length_m", v, 1.0, 1e5))
        .transpose()?;
    let antenna_offset_m = [
        range("sprayer.antenna.x_m", r.antenna.x_m, -10.0, 10.0)?,
        range("sprayer.antenna.y_m", r.antenna.y_m, -10.0, 10.0)?,
    ];
    range(
        "sprayer.antenna",
        libm::hypot(antenna_offset_m[0], antenna_offset_m[1]),
        0.0,
        10.0,
    )
    .map_err(|_| {
        invalid(
            "sprayer.antenna",
            format!("({}, {})", antenna_offset_m[0], antenna_offset_m[1]),
            "a lever arm of at most 10 m",
        )
    })?;
    let cfg = SprayerConfig {
        law,
        row_a: a,
        row_b: b,
        row_spacing_m: range("sprayer.row_spacing_m", r.row_spacing_m, 0.1, 1000.0)?,
        rows: range_u("sprayer.rows", r.rows, 1, 100)? as usize,
        left,
        row_length_m,
        start_edge_rad,
        end_edge_rad,
        lead_in_m: range("sprayer.lead_in_m", r.lead_in_m, 0.0, 1000.0)?,
        antenna_offset_m,
        steer_rate_rad_s: range(
            "sprayer.steer_rate_deg_per_s",
            r.steer_rate_deg_per_s,
            1.0,
            720.0,
        )?
        .to_radians(),
        row_speed_mps: range("sprayer.row_speed_mps", r.row_speed_mps, 0.01, 5.0)?,
        steer_bus: r.steer_bus.clone(),
        min_fix: min_fix("sprayer.min_fix", &r.min_fix)?,
    };
    // Plan now: a field the planner cannot lay out is refused at load.
    cfg.route().map_err(|e| match e {
        RouteError::RowTooShort { row, length } => invalid(
            "sprayer.start_edge_deg/end_edge_deg",
            format!("{} / {}", r.start_edge_deg, r.end_edge_deg),
            format!(
                "edges that leave every row at least 1 m long (row {row} would be {length:.2} m with sprayer.rows = {} and sprayer.row_spacing_m = {})",
                cfg.rows, cfg.row_spacing_m
            ),
        ),
        RouteError::Param(p) => invalid(
            format!("sprayer ({})", p.field),
            p.value,
            format!("[{}, {}]", p.min, p.max),
        ),
        other => invalid("sprayer.rows", cfg.rows, other.to_string()),
    })?;
    Ok(cfg)
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) const IRRIGATOR: &str = r#"
instance = "irr-test"
loop_rate_hz = 100
machine = "irrigator"

[irrigator]
sub_towers = 2
track_width_m = 2.9
set_speed_mps = 0.016

[irrigator.path]
a = { lat_deg = 34.0, lon_deg = 108.0 }
b = { lat_deg = 34.001, lon_deg = 108.0 }

[[irrigator.drives]]
id = 0
bus = "bus0"
slave = 1
[[irrigator.drives]]
id = 1
bus = "bus0"
slave = 2
[[irrigator.drives]]
id = 2
bus = "bus0"
slave = 3
[[irrigator.drives]]
id = 3
bus = "bus1"
slave = 1
"#;

    pub(crate) const SPRAYER: &str = r#"
instance = "spr-test"
loop_rate_hz = 100
machine = "sprayer"

[sprayer]
controller = "neuron"
row = { a = { lat_deg = 34.2960, lon_deg = 108.0640 }, b = { lat_deg = 34.2962, lon_deg = 108.0640 } }
row_spacing_m = 3.0
rows = 4
side = "right"
steer_bus = "can0"
"#;

    fn sprayer_cfg(text: &str) -> Result<SprayerConfig, ConfigError> {
        match parse(text)?.machine {
            MachineConfig::Sprayer(c) => Ok(c),
            _ => panic!("sprayer"),
        }
    }

    /// Drive `route` with the kernel's controller on an ideal plant (the wheels reach
    /// their commands at once, the chassis moves by the commanded twist), measuring
    /// the antenna at `mount`; returns (done, ticks, worst true |cross-track| of the
    /// chassis centre).
    fn drive_ideal(cfg: &SprayerConfig, route: Route, mount: [f64; 2]) -> (bool, usize, f64) {
        use rt_core::kinematics::{Pose, advance_body};
        use rt_core::machine::{SprayerController, SprayerInput, SprayerLawKind, SprayerParams};
        let mut p = SprayerParams::paper(SprayerLawKind::Neuron);
        p.antenna_offset = cfg.antenna_offset_m;
        p.steer_rate = cfg.steer_rate_rad_s;
        let segs: std::vec::Vec<_> = route.segments().to_vec();
        let first = segs[0];
        let mut pose = Pose::new(first.start.x, first.start.y, route.body_heading());
        let mut ctl = SprayerController::new(p, route).unwrap();
        let mut angles = [0.0; 4];
        let mut last: Option<(usize, [f64; 4])> = None;
        let mut worst: f64 = 0.0;
        for k in 0..200_000 {
            let [lx, ly] = mount;
            let (sn, cs) = libm::sincos(pose.theta);
            let antenna = Pose::new(
                pose.x + cs * lx - sn * ly,
                pose.y + sn * lx + cs * ly,
                pose.theta,
            );
            let out = ctl.step(
                &SprayerInput {
                    pose: antenna,
                    valid: true,
                    age: 0.0,
                    run: true,
                    fault: None,
                    steer_angles: Some(angles),
                },
                0.1,
            );
            assert!(
                !out.waiting_for_steering || out.corner_turn,
                "held mid-segment at {k}"
            );
            if out.job.state == rt_core::job::JobState::Stop {
                return (ctl.cause() == Some(rt_core::job::StopCause::Done), k, worst);
            }
            // Within a segment the angle commands move at the steering rate at most.
            if let Some((_, prev)) =
                last.filter(|(seg, _)| !out.waiting_for_steering && *seg == out.errors.segment)
            {
                for (w, a) in out.wheels.iter().zip(prev) {
                    assert!((w.angle - a).abs() <= cfg.steer_rate_rad_s * 0.1 + 1e-9);
                }
            }
            if !out.waiting_for_steering {
                last = Some((out.errors.segment, out.wheels.map(|w| w.angle)));
            }
            let (_, d) = segs[out.errors.segment].project(Point::new(pose.x, pose.y));
            worst = worst.max(d.abs());
            angles = out.wheels.map(|w| w.angle);
            pose = advance_body(&pose, &out.twist, 0.1).unwrap();
        }
        (false, 200_000, worst)
    }

    #[test]
    fn sprayer_routes_come_from_config_and_run_to_completion() {
        use rt_core::route::{Direction, SegmentKind};
        // Today's rectangular config is still valid: translations, no lead-in.
        let c = sprayer_cfg(SPRAYER).unwrap();
        assert_eq!(
            (c.start_edge_rad, c.end_edge_rad, c.lead_in_m),
            (0.0, 0.0, 0.0)
        );
        assert_eq!(c.antenna_offset_m, [0.0, 0.0]);
        assert!((c.steer_rate_rad_s - 38.3f64.to_radians()).abs() < 1e-12);
        let (_, r) = c.route().unwrap();
        let kinds: std::vec::Vec<_> = r.segments().iter().map(|s| s.kind).collect();
        use SegmentKind::*;
        assert_eq!(
            kinds,
            [Spray, Translate, Spray, Translate, Spray, Translate, Spray]
        );
        let (done, _, worst) = drive_ideal(&c, r, [0.0, 0.0]);
        assert!(
            done && worst < 0.05,
            "rectangle: done {done}, worst {worst}"
        );

        // Oblique field, diagonal line changes, lead-in, explicit row length, reverse
        // rows, a 0.8 m / 0.3 m lever arm.
        let text = SPRAYER.replace(
            "steer_bus = \"can0\"\n",
            "steer_bus = \"can0\"\nshape = \"oblique\"\nstart_edge_deg = 30\nend_edge_deg = 30\n\
             line_change = \"diagonal\"\nreverse_rows = true\nlead_in_m = 2.5\nrow_length_m = 15\n\
             antenna = { x_m = 0.8, y_m = 0.3 }\nsteer_rate_deg_per_s = 40\n",
        );
        let c = sprayer_cfg(&text).unwrap();
        assert_eq!(c.antenna_offset_m, [0.8, 0.3]);
        let (_, r) = c.route().unwrap();
        let s = r.segments();
        assert_eq!(s.len(), 8);
        assert_eq!(s[0].kind, Transit);
        assert!((s[0].length() - 2.5).abs() < 1e-9);
        assert!((s[1].length() - 15.0).abs() < 1e-6);
        assert_eq!(
            s.iter().filter(|s| s.kind == Diagonal).count(),
            3,
            "every line change along the 30° edges"
        );
        assert_eq!(s[3].direction, Direction::Reverse);
        assert_eq!(s[5].direction, Direction::Forward);
        assert_eq!(s[7].direction, Direction::Reverse);
        let (done, _, worst) = drive_ideal(&c, r.clone(), [0.8, 0.3]);
        assert!(done && worst < 0.05, "oblique: done {done}, worst {worst}");
        // Without the lever arm the controller steers the antenna onto the line: the
        // centre runs 0.3 m beside the rows (and 0.8 m along them beside the changes).
        let wrong = SprayerConfig {
            antenna_offset_m: [0.0, 0.0],
            ..c.clone()
        };
        let (_, _, w_wrong) = drive_ideal(&wrong, r, [0.8, 0.3]);
        assert!(w_wrong > 0.25, "uncompensated lever arm: worst {w_wrong} m");

        // One oblique edge: diagonal at the end edge, translation at the start edge.
        let text = SPRAYER.replace(
            "steer_bus = \"can0\"\n",
            "steer_bus = \"can0\"\nshape = \"oblique\"\nend_edge_deg = -20\n",
        );
        let (_, r) = sprayer_cfg(&text).unwrap().route().unwrap();
        let kinds: std::vec::Vec<_> = r.segments().iter().map(|s| s.kind).collect();
        assert_eq!(
            kinds,
            [Spray, Diagonal, Spray, Translate, Spray, Diagonal, Spray]
        );
        assert_eq!(r.segments()[1].direction, Direction::Reverse);
    }

    #[test]
    fn shipped_sprayer_kernel_configs_stay_valid() {
        for text in [
            include_str!("../../configs/kernel-sprayer.toml"),
            include_str!("../../configs/kernel-sprayer-field.toml"),
        ] {
            let c = sprayer_cfg(text).unwrap();
            assert_eq!(c.antenna_offset_m, [0.0, 0.0]);
            assert_eq!(c.route().unwrap().1.segments().len(), 7);
        }
    }

    #[test]
    fn sprayer_route_errors_name_the_key() {
        let bad = |extra: &str| {
            field_of(
                sprayer_cfg(&SPRAYER.replace(
                    "steer_bus = \"can0\"\n",
                    &format!("steer_bus = \"can0\"\n{extra}\n"),
                ))
                .unwrap_err(),
            )
        };
        assert_eq!(bad("shape = \"round\""), "sprayer.shape");
        assert_eq!(bad("end_edge_deg = 10"), "sprayer.end_edge_deg");
        assert_eq!(bad("shape = \"oblique\""), "sprayer.end_edge_deg");
        assert_eq!(
            bad("shape = \"oblique\"\nstart_edge_deg = 70"),
            "sprayer.start_edge_deg"
        );
        assert_eq!(
            bad("shape = \"oblique\"\nend_edge_deg = 20\nline_change = \"translation\""),
            "sprayer.line_change"
        );
        assert_eq!(bad("line_change = \"diagonal\""), "sprayer.line_change");
        assert_eq!(bad("line_change = \"hop\""), "sprayer.line_change");
        assert_eq!(bad("reverse_rows = false"), "sprayer.reverse_rows");
        assert_eq!(bad("lead_in_m = -1"), "sprayer.lead_in_m");
        assert_eq!(bad("row_length_m = 0.5"), "sprayer.row_length_m");
        assert_eq!(bad("antenna = { x_m = 11.0 }"), "sprayer.antenna.x_m");
        assert_eq!(bad("antenna = { x_m = nan }"), "sprayer.antenna.x_m");
        assert_eq!(bad("antenna = { x_m = 8.0, y_m = 8.0 }"), "sprayer.antenna");
        assert_eq!(
            bad("steer_rate_deg_per_s = 0"),
            "sprayer.steer_rate_deg_per_s"
        );
        // edges that cross inside the field: 22.2 m rows, 4 rows 3 m apart, an end
        // edge at -68° runs back 7.4 m per row: row 3 would be shorter than 1 m
        assert_eq!(
            bad("shape = \"oblique\"\nend_edge_deg = -68"),
            "sprayer.start_edge_deg/end_edge_deg"
        );
    }

    fn parse(text: &str) -> Result<KernelConfig, ConfigError> {
        KernelConfig::parse(text, &Overrides::default(), Path::new("/base"))
    }

    fn field_of(e: ConfigError) -> String {
        match e {
            ConfigError::Invalid { field, .. } => field,
            other => panic!("expected Invalid, got {other}"),
        }
    }

    #[test]
    fn drive_maps_come_from_config_and_errors_name_the_key() {
        use rt_core::drive::DriveMap;
        let irr = |text: &str| match parse(text).map(|c| c.machine) {
            Ok(MachineConfig::Irrigator(ic)) => Ok(ic),
            Ok(_) => panic!("irrigator"),
            Err(e) => Err(e),
        };
        // Default: Table 1 to 120 Hz for every drive (the shipped configs).
        let ic = irr(IRRIGATOR).unwrap();
        assert!(ic.drives.iter().all(|d| d.map == DriveParams::reference()));
        // A gear train and a table, each with its max_hz.
        let ic = irr(&IRRIGATOR
            .replace(
                "slave = 3\n",
                "slave = 3\nmax_hz = 60\ngear = { motor_rpm_per_hz = 29.0, ratio = 3000.0, wheel_diameter_m = 1.2 }\n",
            )
            .replace(
                "bus = \"bus1\"\nslave = 1\n",
                "bus = \"bus1\"\nslave = 1\nmax_hz = 80\ntable = [[6, 0.5], [60, 3.6], [120, 7.3]]\n",
            ))
        .unwrap();
        let gear = DriveMap::new(ic.drives[2].map).unwrap();
        let want = 50.0 * 29.0 / 3000.0 * core::f64::consts::PI * 1.2 / 60.0;
        assert!((gear.freq_to_speed(50.0).unwrap() - want).abs() < 1e-12);
        assert_eq!(ic.drives[2].max_hz, 60.0);
        let table = DriveMap::new(ic.drives[3].map).unwrap();
        assert!((table.freq_to_speed(60.0).unwrap() - 3.6 / 60.0).abs() < 1e-12);
        assert_eq!(table.params().f_max_hz, 80.0);
        assert_eq!(ic.drives[3].max_hz, 80.0);
        // Errors name the key.
        let bad = |from: &str, to: &str| field_of(irr(&IRRIGATOR.replace(from, to)).unwrap_err());
        assert_eq!(
            bad("slave = 3\n", "slave = 3\ntable = [[6, 0.5], [60, 0.4]]\n"),
            "irrigator.drives[2].table[1]"
        );
        assert_eq!(
            bad(
                "slave = 3\n",
                "slave = 3\nmax_hz = 200\ntable = [[6, 0.5], [60, 3.6]]\n"
            ),
            "irrigator.drives[2].max_hz"
        );
        assert_eq!(
            bad(
                "slave = 3\n",
                "slave = 3\nmax_hz = 50\ngear = { motor_rpm_per_hz = 29.0, ratio = -1.0, wheel_diameter_m = 1.2 }\n"
            ),
            "irrigator.drives[2].gear.ratio"
        );
        assert_eq!(
            bad(
                "slave = 3\n",
                "slave = 3\ntable = [[6, 0.5], [60, 3.6]]\ngear = { motor_rpm_per_hz = 29.0, ratio = 1.0, wheel_diameter_m = 1.2 }\n"
            ),
            "irrigator.drives[2].gear"
        );
        assert_eq!(
            bad("slave = 3\n", "slave = 3\nmax_hz = 6\n"),
            "irrigator.drives[2].max_hz"
        );
        // The improved law converts with one curve: per-drive curves are refused.
        let improved = IRRIGATOR.replace(
            "set_speed_mps = 0.016",
            "set_speed_mps = 0.016\ncontroller = \"improved\"",
        );
        assert!(irr(&improved.replace("slave = 3\n", "slave = 3\nmax_hz = 60\n")).is_ok());
        assert_eq!(
            field_of(
                irr(&improved.replace("slave = 3\n", "slave = 3\ntable = [[6, 0.5], [60, 3.6]]\n"))
                    .unwrap_err()
            ),
            "irrigator.drives[id = 2]"
        );
    }

    #[test]
    fn example_parses_and_scales() {
        let c = parse(IRRIGATOR).unwrap();
        assert_eq!(c.period_ns, 10_000_000);
        assert_eq!(c.n_towers(), 3);
        assert_eq!(c.hist.hgrm, PathBuf::from("/base/kernel.hgrm"));
        let MachineConfig::Irrigator(i) = &c.machine else {
            panic!()
        };
        assert_eq!(i.buses, vec!["bus0".to_string(), "bus1".to_string()]);
        assert_eq!(i.drives[3].slave, 1);
        let ov = Overrides {
            time_scale: Some(10.0),
            instance: Some("other".into()),
            hist_dir: Some("/run".into()),
            end_x_m: Some(6.0),
        };
        let c = KernelConfig::parse(IRRIGATOR, &ov, Path::new("/base")).unwrap();
        assert_eq!(c.period_ns, 1_000_000);
        match &c.machine {
            MachineConfig::Irrigator(ic) => assert_eq!(ic.end_x_m, Some(6.0)),
            _ => panic!("irrigator expected"),
        }
        assert_eq!(c.staleness.rtk_ns, 44_000_000);
        assert_eq!(c.instance.as_str(), "other");
        assert_eq!(c.hist.hlog, PathBuf::from("/run/kernel.hlog"));
    }

    #[test]
    fn errors_name_field_and_range() {
        let e = parse(&IRRIGATOR.replace("loop_rate_hz = 100", "loop_rate_hz = 0")).unwrap_err();
        assert!(
            e.to_string().contains("loop_rate_hz") && e.to_string().contains("[0.1, 2000]"),
            "{e}"
        );
        let e = parse(&IRRIGATOR.replace("sub_towers = 2", "sub_towers = 9")).unwrap_err();
        assert_eq!(field_of(e), "irrigator.sub_towers");
        let e = parse(&IRRIGATOR.replace("slave = 3", "slave = 300")).unwrap_err();
        assert_eq!(field_of(e), "irrigator.drives[2].slave");
        let e = parse(&IRRIGATOR.replace("id = 3", "id = 2")).unwrap_err();
        assert_eq!(field_of(e), "irrigator.drives[3].id");
        let e = parse(&IRRIGATOR.replace("lat_deg = 34.001", "lat_deg = 34.0")).unwrap_err();
        assert_eq!(field_of(e), "irrigator.path");
        let e = parse(&IRRIGATOR.replace("instance = \"irr-test\"", "instance = \"Bad/Name\""))
            .unwrap_err();
        assert_eq!(field_of(e), "instance");
        let e = parse(&format!(
            "{IRRIGATOR}\n[rt]\nsched_fifo_policy = \"maybe\"\n"
        ))
        .unwrap_err();
        assert_eq!(field_of(e), "rt.sched_fifo_policy");
        let e = KernelConfig::parse(
            IRRIGATOR,
            &Overrides {
                time_scale: Some(0.5),
                ..Default::default()
            },
            Path::new("."),
        )
        .unwrap_err();
        assert_eq!(field_of(e), "time_scale");
        let e = parse(&IRRIGATOR.replace("slave = 2", "slave = 2\nmax_hz = 1000")).unwrap_err();
        assert_eq!(field_of(e), "irrigator.drives[1].max_hz");
        let e = parse(&IRRIGATOR.replace(
            "set_speed_mps = 0.016",
            "set_speed_mps = 0.016\nend_x_m = nan",
        ))
        .unwrap_err();
        assert_eq!(field_of(e), "irrigator.end_x_m");
        let c = parse(&IRRIGATOR.replace(
            "set_speed_mps = 0.016",
            "set_speed_mps = 0.016\nend_x_m = 40",
        ))
        .unwrap();
        let MachineConfig::Irrigator(ic) = &c.machine else {
            panic!("irrigator")
        };
        assert_eq!(ic.end_x_m, Some(40.0));
        assert!(ic.drives.iter().all(|d| d.max_hz == 120.0));
    }

    #[test]
    fn impossible_speed_and_stop_time_is_refused_naming_the_keys() {
        let with = |speed: &str, vfd: &str| {
            parse(&IRRIGATOR.replace(
                "set_speed_mps = 0.016",
                &format!("set_speed_mps = {speed}\nvfd = {{ {vfd} }}"),
            ))
        };
        let ramp10 = "ramp_base_hz = 50, accel_time_s = 10, decel_time_s = 10";
        // 1.0 m/min on a 10 s ramp fits: checked from a tower catching up at 1.5 m/min
        // (worst case ~0.20 m of 0.22 m)
        let c = with("0.0167", ramp10).unwrap();
        let MachineConfig::Irrigator(i) = &c.machine else {
            panic!()
        };
        let w = i.check_standstill(440.0).unwrap();
        assert!((0.15..=0.22).contains(&w), "{w}");
        assert_eq!(i.safe_stop, SafeStopKind::Ramp);
        assert!((i.stop_decel_hz_per_s - 5.0).abs() < 1e-12);
        // 1.5 m/min on the same ramp does not: at the set speed it would fit (~0.20 m),
        // from 1.5 × 1.5 m/min it does not
        let e = with("0.025", ramp10).unwrap_err();
        assert!(e.to_string().contains("1.5 × the set speed"), "{e}");
        let e = with("0.0333", ramp10).unwrap_err();
        let ConfigError::StopTooLong {
            keys,
            worst_case_m,
            budget_m,
            allowed,
            ..
        } = &e
        else {
            panic!("expected StopTooLong, got {e}")
        };
        assert!(keys.contains("irrigator.set_speed_mps"), "{keys}");
        assert!(keys.contains("irrigator.vfd.decel_time_s"), "{keys}");
        assert!(*worst_case_m > *budget_m, "{e}");
        assert!((budget_m - 0.22).abs() < 1e-12);
        assert!(allowed.contains("safe_stop = \"quick\""), "{allowed}");
        // the same speed either way (B->A) is refused too
        assert!(matches!(
            with("-0.0333", ramp10),
            Err(ConfigError::StopTooLong { .. })
        ));
        // the drives' quick stop makes it fit, and is what the guard then predicts with
        let quick = format!("{ramp10}, safe_stop = \"quick\", quick_stop_time_s = 2");
        let c = with("0.0333", &quick).unwrap();
        let MachineConfig::Irrigator(i) = &c.machine else {
            panic!()
        };
        assert_eq!(i.safe_stop, SafeStopKind::Quick);
        assert!((i.standstill_model(2).decel_hz_per_s - 25.0).abs() < 1e-12);
        // a quick stop that is not quick enough is refused, naming its key
        let slow = format!("{ramp10}, safe_stop = \"quick\", quick_stop_time_s = 9");
        match with("0.05", &slow) {
            Err(ConfigError::StopTooLong { keys, .. }) => {
                assert!(keys.contains("quick_stop_time_s"), "{keys}")
            }
            other => panic!("{other:?}"),
        }
        // quick without its time, and an unknown stop, name the key
        let e = with("0.02", &format!("{ramp10}, safe_stop = \"quick\"")).unwrap_err();
        assert_eq!(field_of(e), "irrigator.vfd.quick_stop_time_s");
        let e = with("0.02", &format!("{ramp10}, safe_stop = \"coast\"")).unwrap_err();
        assert_eq!(field_of(e), "irrigator.vfd.safe_stop");
        // a wider margin tightens the check
        let e = parse(&IRRIGATOR.replace(
            "set_speed_mps = 0.016",
            "set_speed_mps = 0.025\nstop_margin_m = 0.15",
        ))
        .unwrap_err();
        assert!(matches!(e, ConfigError::StopTooLong { .. }), "{e}");
    }

    #[test]
    fn every_shipped_kernel_config_loads_and_meets_the_field_limit() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let mut n = 0;
        let files = std::fs::read_dir(root.join("configs"))
            .unwrap()
            .map(|e| e.unwrap().path())
            .chain([root.join("deploy/etc/fieldctl/kernel.toml")]);
        for p in files {
            let name = p.file_name().unwrap().to_string_lossy().to_string();
            if !(name.starts_with("kernel") && name.ends_with(".toml")) {
                continue;
            }
            let c = KernelConfig::load(&p, &Overrides::default())
                .unwrap_or_else(|e| panic!("{name}: {e}"));
            if let MachineConfig::Irrigator(i) = &c.machine {
                assert!(i.check_standstill(440.0).unwrap() <= 0.22, "{name}");
            }
            n += 1;
        }
        assert!(n >= 5, "{n} kernel configs");
    }

    #[test]
    fn irrigator_law_choice() {
        let c = parse(&IRRIGATOR.replace(
            "set_speed_mps = 0.016",
            "set_speed_mps = 0.016\ncontroller = \"improved\"\nvfd = { ramp_base_hz = 50, accel_time_s = 10, decel_time_s = 5 }",
        ))
        .unwrap();
        let MachineConfig::Irrigator(i) = &c.machine else {
            panic!()
        };
        assert_eq!(
            i.law,
            IrrigatorLawKind::Improved {
                ramp_up_hz_per_s: 5.0,
                ramp_down_hz_per_s: 10.0
            }
        );
        let e = parse(&IRRIGATOR.replace(
            "set_speed_mps = 0.016",
            "set_speed_mps = 0.016\ncontroller = \"pid\"",
        ))
        .unwrap_err();
        assert_eq!(field_of(e), "irrigator.controller");
    }

    #[test]
    fn unknown_fields_are_refused() {
        let e =
            parse(&IRRIGATOR.replace("track_width_m = 2.9", "track_width_m = 2.9\nspan_ft = 3"))
                .unwrap_err();
        assert!(
            matches!(&e, ConfigError::Parse(s) if s.contains("span_ft")),
            "{e}"
        );
    }

    #[test]
    fn fix_ranking() {
        assert!(fix_meets(4, FixQuality::RtkFixed));
        assert!(!fix_meets(5, FixQuality::RtkFixed));
        assert!(fix_meets(5, FixQuality::RtkFloat));
        assert!(!fix_meets(6, FixQuality::Gps));
        assert!(!fix_meets(3, FixQuality::Gps));
    }
}
