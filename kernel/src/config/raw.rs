//! The configuration file as written: serde structs (`deny_unknown_fields`) with the
//! defaults of the optional keys. Units as in the file (ms, degrees, m, m/s).

use serde::Deserialize;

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
