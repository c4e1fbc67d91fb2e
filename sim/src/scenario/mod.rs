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

mod irrigator;
mod sprayer;

use irrigator::RawIrrigator;
pub use irrigator::{
    DriveRamp, IrrigatorScenario, IrrigatorVariant, Patch, RtkModel, STOP_SPEED_TAU_S, SafeStop,
    StopCheck, Stuck,
};
use sprayer::RawSprayer;
pub use sprayer::{FieldShape, GroundKind, SprayerScenario};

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
struct RawLink {
    sensor_delay_min_s: f64,
    sensor_delay_max_s: f64,
    command_delay_min_s: f64,
    command_delay_max_s: f64,
}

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
