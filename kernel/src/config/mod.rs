//! Kernel configuration: TOML parsed into raw serde structs (`deny_unknown_fields`),
//! then validated into typed values. Every error names the field (dotted TOML path)
//! and the allowed range.
//!
//! Units: durations in the file are *machine time* in milliseconds; the loop compares
//! them with wall time divided by the time scale K. Angles in degrees in the file,
//! radians inside. Speeds m/s, gains SI (see `docs/control.md`).
//!
//! * [`raw`]: the serde form, as written (defaults of optional keys);
//! * this module: the validated form shared by both machines, [`KernelConfig`];
//! * [`irrigator`] / [`sprayer`]: each machine's profile and its validation;
//! * [`standstill`]: the irrigator's stop-time check (speed x stop time within the
//!   field limit).

mod irrigator;
mod raw;
mod sprayer;
mod standstill;

pub use irrigator::{
    DriveSlot, IrrigatorConfig, IrrigatorLawKind, STOP_DELAY_S, STOP_SPEED_TAU_S, SafeStopKind,
};
pub use raw::*;
pub use sprayer::{SprayerConfig, SprayerLaw};

use irrigator::validate_irrigator;
use sprayer::validate_sprayer;

use std::path::{Path, PathBuf};

use fieldctl_ipc::msg::FixQuality;
use fieldctl_ipc::names::Instance;

use rt_core::geodesy::Lla;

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
        apply_overrides(&mut raw, ov)?;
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

        let machine = validate_machine(&raw)?;

        let (staleness, rtk_ms) = validate_staleness(&raw.staleness, &machine, k)?;

        let rt = validate_rt(&raw.rt)?;
        let hist = validate_hist(&raw.histograms, ov, base)?;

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

/// The command line over the file: instance, time scale, the irrigator's end of run.
fn apply_overrides(raw: &mut RawConfig, ov: &Overrides) -> Result<(), ConfigError> {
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
    Ok(())
}

/// The machine profile named by `machine`, and only its table.
fn validate_machine(raw: &RawConfig) -> Result<MachineConfig, ConfigError> {
    Ok(match raw.machine.as_str() {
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
    })
}

/// Staleness limits in wall ns (machine-time ms / K), and the RTK limit in ms; the
/// irrigator's stop must fit the field limit with the RTK limit as detection time.
fn validate_staleness(
    s: &RawStaleness,
    machine: &MachineConfig,
    k: f64,
) -> Result<(Staleness, f64), ConfigError> {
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
    Ok((staleness, rtk_ms))
}

fn validate_rt(r: &RawRt) -> Result<RtSettings, ConfigError> {
    let prio = range_u("rt.sched_fifo_priority", r.sched_fifo_priority, 0, 99)?;
    let prio_pol = policy("rt.sched_fifo_policy", &r.sched_fifo_policy)?;
    let mlock_pol = policy("rt.mlockall_policy", &r.mlockall_policy)?;
    let cpu_pol = policy("rt.cpu_policy", &r.cpu_policy)?;
    let cpu = match r.cpu {
        None => None,
        Some(c) => Some((range_u("rt.cpu", c, 0, 1023)? as usize, cpu_pol)),
    };
    Ok(RtSettings {
        sched_fifo: (prio > 0).then_some((prio as u8, prio_pol)),
        mlockall: r.mlockall.then_some(mlock_pol),
        cpu,
    })
}

/// Histogram output; relative paths resolve against `ov.hist_dir`, else `base`.
fn validate_hist(
    h: &RawHistograms,
    ov: &Overrides,
    base: &Path,
) -> Result<HistConfig, ConfigError> {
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
    Ok(HistConfig {
        hlog: path_of("histograms.hlog", &h.hlog)?,
        hgrm: path_of("histograms.hgrm", &h.hgrm)?,
        snapshot_period_ns: (range(
            "histograms.snapshot_period_ms",
            h.snapshot_period_ms,
            100.0,
            60_000.0,
        )? * 1e6) as u64,
        highest_ns: (range("histograms.highest_ms", h.highest_ms, 1.0, 600_000.0)? * 1e6) as u64,
    })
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

#[cfg(test)]
mod tests;
