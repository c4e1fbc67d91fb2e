//! The field file (`fieldsim field --config <file>`): which scenario the plant runs,
//! where the path lies on the globe, the time scale, and every device endpoint.
//!
//! Parsed raw (serde, `deny_unknown_fields`) and validated into [`FieldConfig`]; every
//! error names the dotted key and the allowed values. Durations are machine time (s or
//! ms as the key says), angles degrees, positions WGS-84 degrees and ellipsoidal metres.
//! Relative endpoint and report paths are resolved later against the run directory.

use crate::scenario::{IrrigatorVariant, Machine, Scenario, ScenarioError};
use fieldctl_codecs::drives::{DriveMap, DriveModel};
use fieldctl_codecs::gnss::Talker;
use fieldctl_codecs::gnss::nmea::AttitudeSentence;
use fieldctl_codecs::gnss::unicore::HeadingLog;
use fieldctl_emulators::gnss::GnssTime;
use rt_core::geodesy::Lla;
use serde::Deserialize;
use std::path::{Path, PathBuf};

/// A field file could not be used.
#[derive(Debug, thiserror::Error)]
pub enum FieldConfigError {
    #[error("cannot read field config {path}: {source}")]
    Read {
        path: String,
        #[source]
        source: std::io::Error,
    },
    /// TOML syntax, a missing key or an unknown key (the message names it).
    #[error("field config parse error: {0}")]
    Parse(String),
    #[error("field config key `{key}` = {value} is out of range: {allowed}")]
    Range {
        key: String,
        value: String,
        allowed: String,
    },
    #[error("field config key `{key}`: {reason}")]
    Invalid { key: String, reason: String },
    #[error("field config key `field.scenario` ({path}): {source}")]
    Scenario {
        path: String,
        #[source]
        source: ScenarioError,
    },
}

fn invalid(key: &str, reason: impl Into<String>) -> FieldConfigError {
    FieldConfigError::Invalid {
        key: key.to_string(),
        reason: reason.into(),
    }
}

fn range(key: &str, v: f64, lo: f64, hi: f64) -> Result<f64, FieldConfigError> {
    if v.is_finite() && v >= lo && v <= hi {
        Ok(v)
    } else {
        Err(FieldConfigError::Range {
            key: key.to_string(),
            value: format!("{v}"),
            allowed: format!("{lo} ..= {hi}"),
        })
    }
}

// ---------------------------------------------------------------------------------------
// Raw layout
// ---------------------------------------------------------------------------------------

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawField {
    field: RawFieldSection,
    site: RawSite,
    #[serde(default)]
    rtk: Vec<RawRtk>,
    vfd: Option<RawVfd>,
    steer: Option<RawSteer>,
    imu: Option<RawImu>,
    /// Injected faults of the sensor links and receiver clocks (tests, trials).
    #[serde(default)]
    fault: Vec<RawFault>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawFault {
    /// `"outage"`: the DTU buffers every fix from `at_s` for `duration_s`, then flushes
    /// them at once; `"delay"`: every fix sent from `at_s` (for `duration_s`, default
    /// forever) takes `delay_ms`; `"clock-step"`: the receiver's clock is off by
    /// `step_ms` from `at_s` on (for `duration_s`, default forever; negative: it went
    /// back).
    kind: String,
    /// Tower (receiver) it applies to; all when absent.
    #[serde(default)]
    tower: Option<u64>,
    at_s: f64,
    #[serde(default)]
    duration_s: Option<f64>,
    #[serde(default)]
    step_ms: Option<f64>,
    #[serde(default)]
    delay_ms: Option<f64>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSteer {
    #[serde(default)]
    pty: Option<String>,
    #[serde(default)]
    tcp: Option<String>,
    /// The wheel nodes halt when no command arrives for this long (machine ms; 0 = never).
    #[serde(default)]
    comm_timeout_ms: Option<f64>,
    /// TPDO (feedback) period, machine ms.
    #[serde(default)]
    tpdo_period_ms: Option<f64>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawImu {
    #[serde(default)]
    pty: Option<String>,
    #[serde(default)]
    tcp: Option<String>,
    #[serde(default)]
    slave: Option<u64>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawFieldSection {
    /// Names the ready file `<run_dir>/<name>.ready`.
    #[serde(default)]
    name: Option<String>,
    /// Scenario file of the plant and the experiment, relative to this file.
    scenario: String,
    #[serde(default)]
    time_scale: Option<f64>,
    #[serde(default)]
    plant_dt_ms: Option<f64>,
    /// Text report, relative to the run directory.
    #[serde(default)]
    report_file: Option<String>,
    /// JSON report, relative to the run directory.
    #[serde(default)]
    report_json_file: Option<String>,
    /// Label of the kernel's control law for the report (the law runs in the kernel).
    #[serde(default)]
    law: Option<String>,
    /// After the distance is covered, wait at most this long for the drives to stop, s.
    #[serde(default)]
    end_hold_s: Option<f64>,
    /// The course counts as covered this close to its end, m (default: 3 sigma of the
    /// scenario's RTK position noise, rounded up to whole cm).
    #[serde(default)]
    end_tolerance_m: Option<f64>,
    /// Apply the scenario's sensor link delay (4G DTU) to the RTK byte streams.
    #[serde(default)]
    sensor_link_delay: Option<bool>,
    /// Output rate of every emulated RTK receiver, Hz; overrides the scenario's.
    #[serde(default)]
    rtk_rate_hz: Option<f64>,
    /// `"host"` (default): simulated time 0 is the host's UTC when the field starts,
    /// so receivers stamp real UTC (at K = 1 the host clock and the field agree);
    /// `"fixed"`: time 0 is `gps_week` / `gps_tow_s`.
    #[serde(default)]
    clock: Option<String>,
    /// DTU delay range `[min, max]`, machine ms; overrides the scenario's sensor link.
    #[serde(default)]
    sensor_delay_ms: Option<[f64; 2]>,
    /// GPS week and time of week (s) of simulated time 0 (`clock = "fixed"`).
    #[serde(default)]
    gps_week: Option<u16>,
    #[serde(default)]
    gps_tow_s: Option<f64>,
    #[serde(default)]
    leap_seconds: Option<u8>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSite {
    a_lat_deg: f64,
    a_lon_deg: f64,
    a_height_m: f64,
    b_lat_deg: f64,
    b_lon_deg: f64,
    b_height_m: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawRtk {
    tower: u64,
    #[serde(default)]
    pty: Option<String>,
    #[serde(default)]
    tcp: Option<String>,
    #[serde(default)]
    messages: Option<Vec<String>>,
    #[serde(default)]
    talker: Option<String>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawVfd {
    #[serde(default)]
    pty: Option<String>,
    #[serde(default)]
    tcp: Option<String>,
    #[serde(default)]
    model: Option<String>,
    #[serde(default)]
    max_hz: Option<f64>,
    /// Address of the comm-loss timeout parameter, if the map has none built in.
    #[serde(default)]
    comm_timeout_reg: Option<u16>,
    /// Comm-loss timeout preset in the drives (as if set on the keypad), s; 0 = off.
    #[serde(default)]
    comm_loss_timeout_s: Option<f64>,
    #[serde(default)]
    drive: Vec<RawVfdDrive>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawVfdDrive {
    drive: u64,
    slave: u64,
}

// ---------------------------------------------------------------------------------------
// Validated
// ---------------------------------------------------------------------------------------

/// Where a device's bytes go.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum EndpointSpec {
    /// A pty pair whose slave end is symlinked at this path (relative: to the run dir).
    Pty(PathBuf),
    /// A TCP listener at this address (`host:port`; port 0 picks one, see the ready file).
    Tcp(String),
}

/// One emulated RTK receiver.
#[derive(Debug, Clone, PartialEq)]
pub struct RtkSpec {
    pub tower: usize,
    pub endpoint: EndpointSpec,
    /// Bit set of `io_bridge::gnss::epoch::kinds`.
    pub outputs: u16,
    pub heading_log: HeadingLog,
    pub attitude_sentence: AttitudeSentence,
    pub talker: Talker,
}

/// The emulated RS-485 bus of VFDs.
#[derive(Debug, Clone, PartialEq)]
pub struct VfdSpec {
    pub endpoint: EndpointSpec,
    pub map: DriveMap,
    /// (plant drive id, Modbus slave address), one per drive.
    pub drives: Vec<(usize, u8)>,
    /// Comm-loss timeout preset, s (None = off until a master writes it).
    pub comm_loss_timeout_s: Option<f64>,
}

/// The emulated slcan adapter with the four CiA 402-style wheel nodes (sprayer).
#[derive(Debug, Clone, PartialEq)]
pub struct SteerSpec {
    pub endpoint: EndpointSpec,
    /// Machine seconds; 0 = never.
    pub comm_timeout_s: f64,
    pub tpdo_period_s: f64,
}

/// The emulated WT901C485 on its own RS-485 bus (sprayer).
#[derive(Debug, Clone, PartialEq)]
pub struct ImuSpec {
    pub endpoint: EndpointSpec,
    pub slave: u8,
}

/// A validated field file.
#[derive(Debug, Clone)]
pub struct FieldConfig {
    pub name: String,
    pub scenario_path: PathBuf,
    pub scenario: Scenario,
    pub time_scale: f64,
    pub plant_dt_s: f64,
    pub report_file: Option<PathBuf>,
    pub report_json_file: Option<PathBuf>,
    /// Report label of the kernel's law: `paper`/`improved` (irrigator), `pid`/`neuron`
    /// (sprayer).
    pub law: String,
    pub end_hold_s: f64,
    /// Irrigator: the course counts as covered once the main tower's true x is within
    /// this of its end, m ([`FieldConfig::end_tolerance_m`]).
    pub end_tolerance_m: f64,
    pub sensor_link_delay: bool,
    /// Epoch period of every emulated RTK receiver, s: the field's `rtk_rate_hz` if
    /// given, else the scenario's.
    pub rtk_period_s: Option<f64>,
    pub gnss_t0: GnssTime,
    /// Take time 0 from the host's UTC at start (`field.clock = "host"`).
    pub clock_from_host: bool,
    /// DTU delay range override, s.
    pub sensor_delay_s: Option<(f64, f64)>,
    pub faults: Vec<LinkFault>,
    pub site_a: Lla,
    pub site_b: Lla,
    pub rtk: Vec<RtkSpec>,
    pub vfd: Option<VfdSpec>,
    pub steer: Option<SteerSpec>,
    pub imu: Option<ImuSpec>,
}

/// An injected sensor-link or receiver-clock fault.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FaultKind {
    /// Fixes sent in `[at_s, at_s + duration_s)` are held and flushed at its end.
    Outage,
    /// Fixes sent in the window take `delay_s` on the link.
    Delay { delay_s: f64 },
    /// The receiver's time stamps are off by `step_ms` in the window.
    ClockStep { step_ms: f64 },
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinkFault {
    /// `None`: every tower.
    pub tower: Option<usize>,
    pub at_s: f64,
    /// Length of the window, s (infinite: to the end of the run).
    pub duration_s: f64,
    pub kind: FaultKind,
}

impl LinkFault {
    /// The fault acts on `tower` at plant time `t_s`.
    pub fn active(&self, tower: usize, t_s: f64) -> bool {
        self.tower.is_none_or(|t| t == tower)
            && t_s >= self.at_s
            && t_s < self.at_s + self.duration_s
    }
}

/// Names accepted in `rtk.messages`: the rtk-bridge's names and their kind bits.
pub use io_bridge::gnss::bridge::MESSAGE_NAMES;

/// Default ready-file name.
pub const DEFAULT_NAME: &str = "field";

impl FieldConfig {
    /// Override the irrigator's course (`fieldsim field --distance-m`), 0.5 ..= 10 000 m.
    pub fn set_course(&mut self, distance_m: f64) -> Result<(), FieldConfigError> {
        let d = range("--distance-m", distance_m, 0.5, 10_000.0)?;
        match &mut self.scenario.machine {
            Machine::Irrigator(irr) => {
                irr.distance_m = d;
                Ok(())
            }
            _ => Err(invalid(
                "--distance-m",
                "only an irrigator field has a course",
            )),
        }
    }

    /// Read and validate a field file; the scenario path is relative to its directory.
    pub fn load(path: &Path) -> Result<Self, FieldConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| FieldConfigError::Read {
            path: path.display().to_string(),
            source,
        })?;
        let dir = path.parent().unwrap_or(Path::new("."));
        Self::from_toml(&text, dir)
    }

    /// Parse and validate; `config_dir` resolves a relative `field.scenario`.
    pub fn from_toml(text: &str, config_dir: &Path) -> Result<Self, FieldConfigError> {
        let raw: RawField =
            toml::from_str(text).map_err(|e| FieldConfigError::Parse(e.to_string()))?;
        raw.validate(config_dir)
    }
}

fn endpoint(
    key: &str,
    pty: &Option<String>,
    tcp: &Option<String>,
) -> Result<EndpointSpec, FieldConfigError> {
    match (pty, tcp) {
        (Some(p), None) => {
            if p.trim().is_empty() {
                return Err(invalid(&format!("{key}.pty"), "must not be empty"));
            }
            Ok(EndpointSpec::Pty(PathBuf::from(p)))
        }
        (None, Some(a)) => {
            let ok = a
                .rsplit_once(':')
                .is_some_and(|(h, p)| !h.is_empty() && p.parse::<u16>().is_ok());
            if !ok {
                return Err(invalid(
                    &format!("{key}.tcp"),
                    format!("{a:?} is not host:port (port 0..=65535)"),
                ));
            }
            Ok(EndpointSpec::Tcp(a.clone()))
        }
        (Some(_), Some(_)) => Err(invalid(
            key,
            "give exactly one of `pty` and `tcp`, not both",
        )),
        (None, None) => Err(invalid(key, "give exactly one of `pty` and `tcp`")),
    }
}

impl RawField {
    fn validate(self, config_dir: &Path) -> Result<FieldConfig, FieldConfigError> {
        // Section by section, in this order: the first bad key is the one reported.
        let f = &self.field;
        let name = f.name()?;
        let scenario_path = config_dir.join(&f.scenario);
        let scenario =
            Scenario::load(&scenario_path).map_err(|source| FieldConfigError::Scenario {
                path: scenario_path.display().to_string(),
                source,
            })?;
        let FieldTiming {
            time_scale,
            plant_dt_s,
            end_hold_s,
            rtk_period_s,
            gnss_t0,
            clock_from_host,
            sensor_delay_s,
        } = f.timing()?;
        let faults = validate_faults(&self.fault)?;
        let (site_a, site_b) = self.site.validate()?;

        let (towers, drives, law) = self.machine(&scenario)?;

        let rtk = validate_rtk(&self.rtk, towers)?;
        let end_tolerance_m = match f.end_tolerance_m {
            Some(v) => range("field.end_tolerance_m", v, 0.0, 1.0)?,
            None => default_end_tolerance_m(&scenario),
        };

        let vfd = match &self.vfd {
            None => None,
            Some(v) => Some(validate_vfd(v, drives)?),
        };
        let steer = self.steer.as_ref().map(RawSteer::validate).transpose()?;
        let imu = self.imu.as_ref().map(RawImu::validate).transpose()?;

        Ok(FieldConfig {
            name,
            scenario_path,
            scenario,
            time_scale,
            plant_dt_s,
            report_file: f.report_file.as_ref().map(PathBuf::from),
            report_json_file: f.report_json_file.as_ref().map(PathBuf::from),
            law,
            end_hold_s,
            end_tolerance_m,
            sensor_link_delay: f.sensor_link_delay.unwrap_or(true),
            rtk_period_s,
            gnss_t0,
            clock_from_host,
            sensor_delay_s,
            faults,
            site_a,
            site_b,
            rtk,
            vfd,
            steer,
            imu,
        })
    }

    /// Towers, drives and the law name of the scenario's machine; the sections of the
    /// other machine are refused.
    fn machine(&self, scenario: &Scenario) -> Result<(usize, usize, String), FieldConfigError> {
        let f = &self.field;
        Ok(match &scenario.machine {
            Machine::Irrigator(irr) => {
                if self.steer.is_some() || self.imu.is_some() {
                    return Err(invalid(
                        if self.steer.is_some() { "steer" } else { "imu" },
                        "only a sprayer field has steering and an IMU",
                    ));
                }
                let law = match f.law.as_deref() {
                    None => "paper",
                    Some(s) => IrrigatorVariant::parse("field.law", s)
                        .map_err(|_| {
                            invalid("field.law", format!("`{s}` is not one of paper, improved"))
                        })?
                        .as_str(),
                };
                (irr.sub_towers + 1, irr.sub_towers + 2, law.to_string())
            }
            Machine::Sprayer(_) => {
                if self.vfd.is_some() {
                    return Err(invalid("vfd", "a sprayer field has no VFD bus"));
                }
                let law = match f.law.as_deref() {
                    None | Some("neuron") => "neuron",
                    Some("pid") => "pid",
                    Some(s) => {
                        return Err(invalid(
                            "field.law",
                            format!("`{s}` is not one of pid, neuron"),
                        ));
                    }
                };
                (1, 0, law.to_string())
            }
        })
    }
}

/// Default `field.end_tolerance_m`: the kernel ends the job on its *measured* x, the
/// field judges on the true x; one fix is off by the receiver's position noise, so
/// 3 sigma of it (per axis, RTK fixed) rounded up to whole cm: 0.05 m for the shipped
/// receivers' 0.014 m. At least 0.01 m. The sprayer's route has no such end (0).
pub fn default_end_tolerance_m(sc: &Scenario) -> f64 {
    match &sc.machine {
        Machine::Irrigator(irr) => {
            let cm = (3.0 * irr.rtk.position_sigma_m * 100.0 - 1e-9)
                .ceil()
                .max(1.0);
            cm / 100.0
        }
        _ => 0.0,
    }
}

/// The time keys of `[field]`: scale, plant step and end hold (s), the receivers'
/// clock and the DTU delay override.
struct FieldTiming {
    time_scale: f64,
    plant_dt_s: f64,
    end_hold_s: f64,
    rtk_period_s: Option<f64>,
    gnss_t0: GnssTime,
    clock_from_host: bool,
    sensor_delay_s: Option<(f64, f64)>,
}

impl RawFieldSection {
    /// `field.name`, default [`DEFAULT_NAME`].
    fn name(&self) -> Result<String, FieldConfigError> {
        let f = self;
        let name = f.name.clone().unwrap_or_else(|| DEFAULT_NAME.to_string());
        if name.is_empty()
            || name.len() > 64
            || !name
                .bytes()
                .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_')
        {
            return Err(invalid(
                "field.name",
                format!("{name:?}: 1..=64 characters of [A-Za-z0-9_-]"),
            ));
        }
        Ok(name)
    }

    fn timing(&self) -> Result<FieldTiming, FieldConfigError> {
        let f = self;
        let time_scale = range(
            "field.time_scale",
            f.time_scale.unwrap_or(1.0),
            fieldctl_app::TimeScale::MIN,
            fieldctl_app::TimeScale::MAX,
        )?;
        let plant_dt_s = range(
            "field.plant_dt_ms",
            f.plant_dt_ms.unwrap_or(10.0),
            1.0,
            100.0,
        )? / 1e3;
        let end_hold_s = range(
            "field.end_hold_s",
            f.end_hold_s.unwrap_or(60.0),
            0.0,
            3600.0,
        )?;
        let rtk_period_s = match f.rtk_rate_hz {
            Some(hz) => Some(1.0 / range("field.rtk_rate_hz", hz, 0.1, 100.0)?),
            None => None,
        };
        let gps_tow_s = range(
            "field.gps_tow_s",
            f.gps_tow_s.unwrap_or(200_000.0),
            0.0,
            604_799.0,
        )?;
        let gnss_t0 = GnssTime {
            gps_week: f.gps_week.unwrap_or(2400),
            gps_tow_ms: (gps_tow_s * 1e3).round() as u32,
            leap_seconds: f.leap_seconds.unwrap_or(18),
        };
        if gnss_t0.gps_week > 9999 {
            return Err(FieldConfigError::Range {
                key: "field.gps_week".into(),
                value: gnss_t0.gps_week.to_string(),
                allowed: "0 ..= 9999".into(),
            });
        }

        let clock_from_host = match f.clock.as_deref().unwrap_or("host") {
            "host" => true,
            "fixed" => false,
            other => {
                return Err(invalid(
                    "field.clock",
                    format!("unknown clock {other:?}, allowed \"host\" or \"fixed\""),
                ));
            }
        };
        let sensor_delay_s = match f.sensor_delay_ms {
            None => None,
            Some([lo, hi]) => {
                let lo = range("field.sensor_delay_ms[0]", lo, 0.0, 10_000.0)?;
                let hi = range("field.sensor_delay_ms[1]", hi, lo, 10_000.0)?;
                Some((lo / 1e3, hi / 1e3))
            }
        };
        Ok(FieldTiming {
            time_scale,
            plant_dt_s,
            end_hold_s,
            rtk_period_s,
            gnss_t0,
            clock_from_host,
            sensor_delay_s,
        })
    }
}

impl RawSite {
    /// Path points A and B, refused when they make no navigation frame.
    fn validate(&self) -> Result<(Lla, Lla), FieldConfigError> {
        let s = self;
        let lla = |key: &str, lat: f64, lon: f64, h: f64| -> Result<Lla, FieldConfigError> {
            let lat = range(&format!("site.{key}_lat_deg"), lat, -89.0, 89.0)?;
            let lon = range(&format!("site.{key}_lon_deg"), lon, -180.0, 180.0)?;
            let h = range(&format!("site.{key}_height_m"), h, -500.0, 9000.0)?;
            Lla::from_deg(lat, lon, h).map_err(|e| invalid(&format!("site.{key}"), e.to_string()))
        };
        let site_a = lla("a", s.a_lat_deg, s.a_lon_deg, s.a_height_m)?;
        let site_b = lla("b", s.b_lat_deg, s.b_lon_deg, s.b_height_m)?;
        rt_core::geodesy::NavFrame::from_lla(site_a, site_b)
            .map_err(|e| invalid("site", format!("path A -> B: {e}")))?;
        Ok((site_a, site_b))
    }
}

impl RawSteer {
    /// The `[steer]` section: endpoint, comm-loss timeout and TPDO period (s).
    fn validate(&self) -> Result<SteerSpec, FieldConfigError> {
        let st = self;
        Ok(SteerSpec {
            endpoint: endpoint("steer", &st.pty, &st.tcp)?,
            comm_timeout_s: range(
                "steer.comm_timeout_ms",
                st.comm_timeout_ms.unwrap_or(500.0),
                0.0,
                60_000.0,
            )? / 1e3,
            tpdo_period_s: range(
                "steer.tpdo_period_ms",
                st.tpdo_period_ms.unwrap_or(50.0),
                5.0,
                1000.0,
            )? / 1e3,
        })
    }
}

impl RawImu {
    /// The `[imu]` section: Modbus slave (default 0x50) and endpoint.
    fn validate(&self) -> Result<ImuSpec, FieldConfigError> {
        let im = self;
        let slave = im.slave.unwrap_or(0x50);
        if !(1..=247).contains(&slave) {
            return Err(FieldConfigError::Range {
                key: "imu.slave".into(),
                value: slave.to_string(),
                allowed: "1 ..= 247".into(),
            });
        }
        Ok(ImuSpec {
            endpoint: endpoint("imu", &im.pty, &im.tcp)?,
            slave: slave as u8,
        })
    }
}

/// The `[[fault]]` sections.
fn validate_faults(raw_faults: &[RawFault]) -> Result<Vec<LinkFault>, FieldConfigError> {
    let mut faults = Vec::new();
    for (i, raw) in raw_faults.iter().enumerate() {
        let key = |k: &str| format!("fault[{i}].{k}");
        let at_s = range(&key("at_s"), raw.at_s, 0.0, 1e6)?;
        let tower = match raw.tower {
            None => None,
            Some(t) => Some(range(&key("tower"), t as f64, 0.0, 7.0)? as usize),
        };
        let duration = |required: bool| -> Result<f64, FieldConfigError> {
            match raw.duration_s {
                Some(d) => range(&key("duration_s"), d, 0.001, 1e6),
                None if required => Err(invalid(&key("duration_s"), "missing for an outage")),
                None => Ok(f64::INFINITY),
            }
        };
        let duration_s = duration(raw.kind == "outage")?;
        let kind = match raw.kind.as_str() {
            "outage" => FaultKind::Outage,
            "delay" => FaultKind::Delay {
                delay_s: range(
                    &key("delay_ms"),
                    raw.delay_ms
                        .ok_or_else(|| invalid(&key("delay_ms"), "missing for a delay"))?,
                    0.0,
                    60_000.0,
                )? / 1e3,
            },
            "clock-step" => FaultKind::ClockStep {
                step_ms: range(
                    &key("step_ms"),
                    raw.step_ms
                        .ok_or_else(|| invalid(&key("step_ms"), "missing for a clock-step"))?,
                    -86_400_000.0,
                    86_400_000.0,
                )?,
            },
            other => {
                return Err(invalid(
                    &key("kind"),
                    format!(
                        "unknown fault {other:?}, allowed \"outage\", \"delay\" or \"clock-step\""
                    ),
                ));
            }
        };
        faults.push(LinkFault {
            tower,
            at_s,
            duration_s,
            kind,
        });
    }

    Ok(faults)
}

/// The `[[rtk]]` sections against the scenario's `towers`.
fn validate_rtk(raw: &[RawRtk], towers: usize) -> Result<Vec<RtkSpec>, FieldConfigError> {
    let mut rtk = Vec::new();
    let mut seen = vec![false; towers];
    for (k, r) in raw.iter().enumerate() {
        let key = format!("rtk[{k}]");
        if r.tower as usize >= towers {
            return Err(FieldConfigError::Range {
                key: format!("{key}.tower"),
                value: r.tower.to_string(),
                allowed: format!("0 ..= {} (the scenario's towers)", towers - 1),
            });
        }
        let tower = r.tower as usize;
        if std::mem::replace(&mut seen[tower], true) {
            return Err(invalid(
                &format!("{key}.tower"),
                format!("tower {tower} listed twice"),
            ));
        }
        let endpoint = endpoint(&key, &r.pty, &r.tcp)?;
        let names = r
            .messages
            .clone()
            .unwrap_or_else(|| vec!["gga".into(), "hdt".into()]);
        if names.is_empty() {
            return Err(invalid(&format!("{key}.messages"), "must not be empty"));
        }
        let mut outputs = 0u16;
        let mut heading_log = HeadingLog::UniHeading;
        let mut attitude_sentence = AttitudeSentence::Hpr;
        for m in &names {
            let bit = MESSAGE_NAMES
                .iter()
                .find(|(n, _)| n == m)
                .map(|&(_, b)| b)
                .ok_or_else(|| {
                    let all: Vec<&str> = MESSAGE_NAMES.iter().map(|(n, _)| *n).collect();
                    invalid(
                        &format!("{key}.messages"),
                        format!("unknown message {m:?}; allowed {}", all.join(", ")),
                    )
                })?;
            match m.as_str() {
                "headinga" => heading_log = HeadingLog::Heading,
                "dualantennaheadinga" => heading_log = HeadingLog::DualAntennaHeading,
                "tra" => attitude_sentence = AttitudeSentence::Tra,
                _ => {}
            }
            outputs |= bit;
        }
        let talker = match r.talker.as_deref() {
            None => Talker::Gn,
            Some(t) if t.len() == 2 && t.bytes().all(|b| b.is_ascii_uppercase()) => {
                let b = t.as_bytes();
                Talker::from_bytes([b[0], b[1]])
            }
            Some(t) => {
                return Err(invalid(
                    &format!("{key}.talker"),
                    format!("{t:?}: two upper-case letters (GP, GN, GL, GA, GB, BD)"),
                ));
            }
        };
        rtk.push(RtkSpec {
            tower,
            endpoint,
            outputs,
            heading_log,
            attitude_sentence,
            talker,
        });
    }

    Ok(rtk)
}

/// The `[vfd]` section against the scenario's `drives`.
fn validate_vfd(v: &RawVfd, drives: usize) -> Result<VfdSpec, FieldConfigError> {
    let endpoint = endpoint("vfd", &v.pty, &v.tcp)?;
    let model = match v.model.as_deref().unwrap_or("ski600") {
        "ski600" => DriveModel::Ski600,
        "invt-gd" => DriveModel::InvtGd,
        "inovance-md" => DriveModel::InovanceMd,
        m => {
            return Err(invalid(
                "vfd.model",
                format!("`{m}` is not one of ski600, invt-gd, inovance-md"),
            ));
        }
    };
    let max_hz = range("vfd.max_hz", v.max_hz.unwrap_or(50.0), 10.0, 400.0)?;
    let mut map = DriveMap::builtin(model, max_hz as f32);
    if let Some(reg) = v.comm_timeout_reg {
        map.comm_timeout_reg = Some(reg);
    }
    let comm_loss_timeout_s = match v.comm_loss_timeout_s {
        None => None,
        Some(t) => {
            let t = range("vfd.comm_loss_timeout_s", t, 0.0, 60.0)?;
            if t > 0.0 && map.comm_timeout_reg.is_none() {
                return Err(invalid(
                    "vfd.comm_loss_timeout_s",
                    "this drive model has no comm-loss parameter: set vfd.comm_timeout_reg",
                ));
            }
            (t > 0.0).then_some(t)
        }
    };
    let mut list = Vec::new();
    if v.drive.is_empty() {
        // Default addresses: slave = drive id + 1 (address 0 is broadcast).
        list.extend((0..drives).map(|d| (d, d as u8 + 1)));
    } else {
        let mut seen_d = vec![false; drives];
        let mut seen_s = [false; 248];
        for (k, d) in v.drive.iter().enumerate() {
            let key = format!("vfd.drive[{k}]");
            if d.drive as usize >= drives {
                return Err(FieldConfigError::Range {
                    key: format!("{key}.drive"),
                    value: d.drive.to_string(),
                    allowed: format!(
                        "0 ..= {} (0/1 main left/right, 1 + i sub-tower i)",
                        drives - 1
                    ),
                });
            }
            if !(1..=247).contains(&d.slave) {
                return Err(FieldConfigError::Range {
                    key: format!("{key}.slave"),
                    value: d.slave.to_string(),
                    allowed: "1 ..= 247".into(),
                });
            }
            if std::mem::replace(&mut seen_d[d.drive as usize], true) {
                return Err(invalid(&format!("{key}.drive"), "drive listed twice"));
            }
            if std::mem::replace(&mut seen_s[d.slave as usize], true) {
                return Err(invalid(&format!("{key}.slave"), "slave address used twice"));
            }
            list.push((d.drive as usize, d.slave as u8));
        }
        if let Some(missing) = seen_d.iter().position(|s| !s) {
            return Err(invalid(
                "vfd.drive",
                format!("drive {missing} has no slave address (every drive needs one)"),
            ));
        }
    }
    Ok(VfdSpec {
        endpoint,
        map,
        drives: list,
        comm_loss_timeout_s,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use io_bridge::gnss::epoch::kinds;

    fn dir() -> PathBuf {
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("scenarios")
    }

    const BASE: &str = r#"
[field]
scenario = "irrigator-1.5.toml"
time_scale = 10

[site]
a_lat_deg = 34.2611
a_lon_deg = 108.9422
a_height_m = 400.0
b_lat_deg = 34.2611
b_lon_deg = 108.94437
b_height_m = 400.0

[[rtk]]
tower = 0
pty = "rtk0"

[[rtk]]
tower = 1
tcp = "127.0.0.1:0"
messages = ["gga", "uniheadinga"]

[vfd]
pty = "vfd0"
comm_timeout_reg = 0x0E04
comm_loss_timeout_s = 2.0
"#;

    #[test]
    fn base_file_validates_with_defaults() {
        let c = FieldConfig::from_toml(BASE, &dir()).unwrap();
        assert_eq!(c.name, "field");
        assert_eq!(c.time_scale, 10.0);
        assert_eq!(c.plant_dt_s, 0.01);
        assert_eq!(c.rtk.len(), 2);
        assert_eq!(c.rtk[0].outputs, kinds::GGA | kinds::HDT);
        assert_eq!(c.rtk[1].outputs, kinds::GGA | kinds::HEADING_LOG);
        assert_eq!(c.rtk[1].endpoint, EndpointSpec::Tcp("127.0.0.1:0".into()));
        let v = c.vfd.unwrap();
        assert_eq!(
            v.drives,
            (0..6).map(|d| (d, d as u8 + 1)).collect::<Vec<_>>()
        );
        assert_eq!(v.map.comm_timeout_reg, Some(0x0E04));
        assert_eq!(v.comm_loss_timeout_s, Some(2.0));
    }

    fn err(text: &str) -> String {
        FieldConfigError::to_string(&FieldConfig::from_toml(text, &dir()).unwrap_err())
    }

    #[test]
    fn bad_values_name_their_key() {
        let e = err(&BASE.replace("time_scale = 10", "time_scale = 0.5"));
        assert!(
            e.contains("field.time_scale") && e.contains("1 ..= 1000"),
            "{e}"
        );
        let e = err(&BASE.replace("tower = 1\n", "tower = 9\n"));
        assert!(e.contains("rtk[1].tower") && e.contains("0 ..= 4"), "{e}");
        let e = err(&BASE.replace("\"uniheadinga\"", "\"gsv\""));
        assert!(e.contains("rtk[1].messages") && e.contains("gsv"), "{e}");
        let e = err(&BASE.replace("tcp = \"127.0.0.1:0\"", "tcp = \"nowhere\""));
        assert!(e.contains("rtk[1].tcp"), "{e}");
        let e = err(&BASE.replace("pty = \"rtk0\"", "pty = \"rtk0\"\ntcp = \"127.0.0.1:1\""));
        assert!(e.contains("rtk[0]") && e.contains("not both"), "{e}");
        let e = err(&BASE.replace("time_scale = 10", "time_scale = 10\nend_tolerance_m = 2"));
        assert!(
            e.contains("field.end_tolerance_m") && e.contains("0 ..= 1"),
            "{e}"
        );
        let c = FieldConfig::from_toml(
            &BASE.replace("time_scale = 10", "time_scale = 10\nend_tolerance_m = 0.02"),
            &dir(),
        )
        .unwrap();
        assert_eq!(c.end_tolerance_m, 0.02);
        let e = err(&BASE.replace("time_scale = 10", "time_scale = 10\nspeed = 3"));
        assert!(e.contains("unknown field") && e.contains("speed"), "{e}");
        let e = err(&BASE.replace("comm_timeout_reg = 0x0E04\n", ""));
        assert!(e.contains("vfd.comm_loss_timeout_s"), "{e}");
        let e = err(&format!("{BASE}\n[[vfd.drive]]\ndrive = 0\nslave = 1\n"));
        assert!(e.contains("vfd.drive") && e.contains("drive 1"), "{e}");
        let e = err(&format!("{BASE}\n[[vfd.drive]]\ndrive = 0\nslave = 0\n"));
        assert!(
            e.contains("vfd.drive[0].slave") && e.contains("1 ..= 247"),
            "{e}"
        );
        let e = err(&BASE.replace("irrigator-1.5.toml", "missing.toml"));
        assert!(e.contains("field.scenario"), "{e}");
        let e = err(&BASE.replace("b_lon_deg = 108.94437", "b_lon_deg = 108.9422"));
        assert!(e.contains("site"), "{e}");
        let e = err(&format!("{BASE}\n[steer]\npty = \"can0\"\n"));
        assert!(e.contains("`steer`") && e.contains("sprayer"), "{e}");
        let e = err(&BASE.replace("time_scale = 10", "time_scale = 10\nlaw = \"pid\""));
        assert!(
            e.contains("field.law") && e.contains("paper, improved"),
            "{e}"
        );
    }

    const SPRAYER: &str = r#"
[field]
scenario = "sprayer-square-hard.toml"
law = "pid"

[site]
a_lat_deg = 34.2611
a_lon_deg = 108.9422
a_height_m = 400.0
b_lat_deg = 34.2611
b_lon_deg = 108.94437
b_height_m = 400.0

[[rtk]]
tower = 0
pty = "rtk0"
messages = ["nav-pvt"]

[steer]
pty = "can0"

[imu]
tcp = "127.0.0.1:0"
"#;

    #[test]
    fn shipped_field_configs_validate() {
        let configs = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../configs");
        let irr = FieldConfig::load(&configs.join("field-irrigator.toml")).unwrap();
        // 3 sigma of the shipped receivers' 0.014 m, rounded up to whole cm
        assert_eq!(irr.end_tolerance_m, 0.05);
        assert_eq!(irr.rtk.len(), 5);
        assert_eq!(irr.vfd.unwrap().drives.len(), 6);
        let spr = FieldConfig::load(&configs.join("field-sprayer.toml")).unwrap();
        assert!(spr.steer.is_some() && spr.imu.is_some());
        assert_eq!(spr.rtk.len(), 1);
    }

    #[test]
    fn sprayer_file_validates_and_refuses_irrigator_parts() {
        let c = FieldConfig::from_toml(SPRAYER, &dir()).unwrap();
        assert_eq!(c.law, "pid");
        let st = c.steer.unwrap();
        assert_eq!(st.comm_timeout_s, 0.5);
        assert_eq!(st.tpdo_period_s, 0.05);
        assert_eq!(c.imu.unwrap().slave, 0x50);
        let e = err(&SPRAYER.replace("tower = 0", "tower = 1"));
        assert!(e.contains("rtk[0].tower") && e.contains("0 ..= 0"), "{e}");
        let e = err(&format!("{SPRAYER}\n[vfd]\npty = \"v\"\n"));
        assert!(e.contains("`vfd`"), "{e}");
        let e = err(&SPRAYER.replace("law = \"pid\"", "law = \"paper\""));
        assert!(e.contains("pid, neuron"), "{e}");
        let e = err(&SPRAYER.replace("[imu]\n", "[imu]\nslave = 300\n"));
        assert!(e.contains("imu.slave") && e.contains("1 ..= 247"), "{e}");
        let e = err(&SPRAYER.replace("[steer]\n", "[steer]\ncomm_timeout_ms = -1\n"));
        assert!(e.contains("steer.comm_timeout_ms"), "{e}");
    }
}
