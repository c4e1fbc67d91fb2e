//! Configuration of the `vfd-bridge` process: one RS-485 bus (or a TCP stream to a
//! transparent DTU) with several VFDs by slave address.
//!
//! Parsed raw ([`RawVfdConfig`], serde, unknown keys rejected) and validated into
//! [`VfdConfig`]; every error names the key and the allowed range. Durations:
//! `command_timeout_ms`, `poll_period_ms`, `write_period_ms`, `refresh_period_ms` and
//! `safety_stale_ms` are machine time
//! (divided by the time scale K); `response_timeout_ms`, `offline_after_ms` and
//! `heartbeat_ms` are wall time, because the bus and the IPC run in real time even when
//! the field is sped up.
//!
//! The age check at the last point: `budget_ms` (machine, the stack's sensor-to-actuator
//! budget) and `write_ack_worst_ms` (wall, the longest a drive's setpoint write may take
//! from the request to its reply). The engine uses the largest of that key, the wire
//! time of a write transaction at the RTU baud rate ([`write_ack_wire_ns`]) and the
//! longest write it measured over its last writes (`vfd_bus`).

use serde::Deserialize;

use super::drives::{DriveMap, DriveModel, SetpointScale};
use crate::transport::{RawTransport, TransportSpec};

// The error shape and the checks shared by the field-bus configs (re-exported here,
// where they used to live).
pub use super::config::{ConfigError, validate_time_scale};
use super::config::{range_u64, segment};

/// `[[drive]]` as written.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RawDrive {
    /// Logical drive id of the kernel's `DriveSetpoint::drive_id`.
    pub drive_id: u8,
    /// Modbus slave address, 1..=247.
    pub slave: u8,
    /// Register map; default `ski600`.
    #[serde(default)]
    pub model: Option<DriveModel>,
    /// Highest frequency the drive accepts, Hz (default 50).
    #[serde(default)]
    pub max_hz: Option<f32>,
    /// Communication-loss timeout written to the drive at start-up, s (0.1..=60).
    #[serde(default)]
    pub comm_timeout_s: Option<f32>,
    /// Per-register overrides of the model's map.
    #[serde(default)]
    pub registers: Option<RawRegisters>,
    /// What a safe stop writes to this drive: `"ramp"` (its stop command, the drive's
    /// deceleration time) or `"quick"` (its map's quick stop); default the bus's
    /// `safe_stop`, else `"ramp"`.
    #[serde(default)]
    pub safe_stop: Option<SafeStop>,
}

/// What the bridge writes a drive on a safe stop.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SafeStop {
    /// The ramp-down stop command (`cmd_stop`), as on every other stop.
    #[default]
    Ramp,
    /// The map's quick stop (`cmd_quick_stop`).
    Quick,
}

/// Register overrides (holding-register addresses and values).
#[derive(Debug, Clone, Default, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RawRegisters {
    pub control: Option<u16>,
    pub run_forward: Option<u16>,
    pub run_reverse: Option<u16>,
    pub stop: Option<u16>,
    /// Quick-stop command value; 0 = the drive has none.
    pub quick_stop: Option<u16>,
    pub fault_reset: Option<u16>,
    /// Fault code of the drive's comm-loss fault (the one an operator reset clears).
    pub comm_loss_fault: Option<u16>,
    pub setpoint: Option<u16>,
    /// Hz per count of the setpoint register (switches to plain Hz scaling).
    pub setpoint_lsb_hz: Option<f32>,
    pub status: Option<u16>,
    pub status_forward: Option<u16>,
    pub status_reverse: Option<u16>,
    pub status_stopped: Option<u16>,
    pub status_fault: Option<u16>,
    pub output_freq: Option<u16>,
    pub output_freq_lsb_hz: Option<f32>,
    pub fault: Option<u16>,
    pub comm_timeout: Option<u16>,
    pub comm_timeout_lsb_s: Option<f32>,
}

/// The whole `vfd-bridge` config file as written.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RawVfdConfig {
    /// iceoryx2 machine instance (overridden by `--instance`).
    #[serde(default)]
    pub instance: Option<String>,
    /// Time scale K >= 1 (overridden by `--time-scale`).
    #[serde(default)]
    pub time_scale: Option<f64>,
    /// Bus name: services `drive/<bus>/cmd` and `drive/<bus>/status`.
    pub bus: String,
    /// Process id in heartbeat and node names (default: the bus name).
    #[serde(default)]
    pub id: Option<String>,
    pub transport: RawTransport,
    /// `"rtu"` (serial default: 3.5-character silences from the baud rate) or
    /// `"stream"` (TCP default: framing by length and CRC only; also for a pty to an
    /// emulator, which has no line timing).
    #[serde(default)]
    pub framing: Option<Framing>,
    /// Wall ms to wait for a reply (default 100, 5..=5000).
    #[serde(default)]
    pub response_timeout_ms: Option<u64>,
    /// Extra attempts after a failed transaction (default 2, 0..=5).
    #[serde(default)]
    pub retries: Option<u8>,
    /// Consecutive failed transactions (each with its retries) before a drive is
    /// reported offline (default 3, 1..=20).
    #[serde(default)]
    pub offline_after_failures: Option<u8>,
    /// Wall ms: a failed transaction reports the drive offline at once when its last
    /// good reply is older than this (default 1000, response_timeout_ms..=60000).
    #[serde(default)]
    pub offline_after_ms: Option<u64>,
    /// Machine ms after which a command is stale and the drives stop (default 500).
    #[serde(default)]
    pub command_timeout_ms: Option<u64>,
    /// Machine ms between status polls of one drive (default 200).
    #[serde(default)]
    pub poll_period_ms: Option<u64>,
    /// Machine ms between setpoint writes to one drive (default 100); a stop after a
    /// run is written at once.
    #[serde(default)]
    pub write_period_ms: Option<u64>,
    /// Machine ms after which an unchanged setpoint is written again (default 1000).
    #[serde(default)]
    pub refresh_period_ms: Option<u64>,
    /// Wall ms between heartbeats (default 50, 10..=1000).
    #[serde(default)]
    pub heartbeat_ms: Option<u64>,
    /// Machine ms without a safety sample after which a held `Armed` counts as
    /// `SafeStopped` (default 1000, 100..=10000; see `safety_watch`).
    #[serde(default)]
    pub safety_stale_ms: Option<u64>,
    /// Default `safe_stop` of every drive on this bus (`"ramp"` | `"quick"`).
    #[serde(default)]
    pub safe_stop: Option<SafeStop>,
    /// Machine ms from a setpoint's source epoch to its write acknowledgement that a run
    /// write must fit in (default 440, the stacks' budget; 20..=10000).
    #[serde(default)]
    pub budget_ms: Option<u64>,
    /// Wall ms a setpoint write may take from request to reply on this bus, at least
    /// (default 20, 1..budget_ms); the bridge uses the larger of this, the RTU wire time
    /// and what it measures.
    #[serde(default)]
    pub write_ack_worst_ms: Option<u64>,
    pub drive: Vec<RawDrive>,
}

/// How replies are framed on the link.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Framing {
    Rtu,
    Stream,
}

/// One validated drive.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriveSpec {
    pub drive_id: u8,
    pub slave: u8,
    pub map: DriveMap,
    /// Raw value for the comm-loss parameter, written at start-up (register, value).
    pub comm_timeout: Option<(u16, u16)>,
    /// What a safe stop writes (validated: `Quick` only with a map quick stop).
    pub safe_stop: SafeStop,
}

/// Validated bus timing, machine time as configured.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BusTiming {
    pub response_timeout_ms: u64,
    pub retries: u8,
    pub offline_after_failures: u8,
    pub offline_after_ms: u64,
    pub command_timeout_ms: u64,
    pub poll_period_ms: u64,
    pub write_period_ms: u64,
    pub refresh_period_ms: u64,
    pub heartbeat_ms: u64,
    /// Held `Armed` without a safety sample for longer: treated as `SafeStopped`.
    pub safety_stale_ms: u64,
    /// Sensor-to-actuator budget (machine ms) a run write must be acknowledged within.
    pub budget_ms: u64,
    /// Configured worst write-and-acknowledge time (wall ms), the floor of the engine's.
    pub write_ack_worst_ms: u64,
}

/// Default `budget_ms`: the shipped stacks' 440 ms.
pub const DEFAULT_BUDGET_MS: u64 = 440;
/// Default `write_ack_worst_ms`: a write and its reply take 2-7 ms on the shipped
/// stacks' bus (docs/latency.md), 20 ms leaves room for a loaded host.
pub const DEFAULT_WRITE_ACK_WORST_MS: u64 = 20;

/// Wall ns of the longest setpoint write transaction on an RTU line of `baud`: an FC16
/// of two registers (13 bytes) and its 8-byte reply, 11 bits a character, and the
/// 3.5-character silence before each frame (1.75 ms above 19200 baud, as the master
/// keeps it). The drive's own turnaround is not in it.
pub fn write_ack_wire_ns(baud: u32) -> u64 {
    let baud = u64::from(baud.max(1));
    let chars = 13 + 8;
    let frames_ns = chars * 11 * 1_000_000_000 / baud;
    let silence_ns = if baud > 19_200 {
        1_750_000
    } else {
        // 3.5 characters of 11 bits
        77 * 1_000_000_000 / (2 * baud)
    };
    frames_ns + 2 * silence_ns
}

impl Default for BusTiming {
    fn default() -> Self {
        Self {
            response_timeout_ms: 100,
            retries: 2,
            offline_after_failures: 3,
            offline_after_ms: 1000,
            command_timeout_ms: 500,
            poll_period_ms: 200,
            write_period_ms: 100,
            refresh_period_ms: 1000,
            heartbeat_ms: 50,
            safety_stale_ms: super::safety_watch::DEFAULT_STALE_MS,
            budget_ms: DEFAULT_BUDGET_MS,
            write_ack_worst_ms: DEFAULT_WRITE_ACK_WORST_MS,
        }
    }
}

impl BusTiming {
    /// Wall-clock timing for time scale `k` (machine durations divided by K).
    pub fn wall(&self, k: f64) -> WallTiming {
        let k = if k.is_finite() && k >= 1.0 { k } else { 1.0 };
        let scaled = |ms: u64| ((ms as f64 * 1e6) / k) as u64;
        WallTiming {
            response_timeout_ns: self.response_timeout_ms * 1_000_000,
            retries: self.retries,
            offline_after_failures: self.offline_after_failures,
            offline_after_ns: self.offline_after_ms * 1_000_000,
            command_timeout_ns: scaled(self.command_timeout_ms),
            poll_period_ns: scaled(self.poll_period_ms),
            write_period_ns: scaled(self.write_period_ms),
            refresh_period_ns: scaled(self.refresh_period_ms),
            budget_ns: scaled(self.budget_ms),
            write_ack_worst_ns: self.write_ack_worst_ms * 1_000_000,
        }
    }
}

/// Timing the bus engine runs on, wall nanoseconds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WallTiming {
    pub response_timeout_ns: u64,
    pub retries: u8,
    /// Consecutive failed transactions that make a drive offline.
    pub offline_after_failures: u8,
    /// Age of the last good reply beyond which one failed transaction does.
    pub offline_after_ns: u64,
    pub command_timeout_ns: u64,
    pub poll_period_ns: u64,
    pub write_period_ns: u64,
    pub refresh_period_ns: u64,
    /// The budget from source epoch to write acknowledgement (machine ms / K).
    pub budget_ns: u64,
    /// Configured worst write-and-acknowledge time (wall, not scaled: the bus runs in
    /// real time).
    pub write_ack_worst_ns: u64,
}

/// The validated config.
#[derive(Debug, Clone, PartialEq)]
pub struct VfdConfig {
    pub instance: Option<String>,
    pub time_scale: Option<f64>,
    pub bus: String,
    pub id: String,
    pub transport: TransportSpec,
    /// Baud rate if the transport is a serial line (RTU silences), None for streams.
    pub baud: Option<u32>,
    pub timing: BusTiming,
    pub drives: Vec<DriveSpec>,
}

fn positive(field: &str, v: f32, hi: f32) -> Result<f32, ConfigError> {
    if !v.is_finite() || v <= 0.0 || v > hi {
        return Err(ConfigError::new(
            field,
            format!("{v} is out of range, allowed (0, {hi}]"),
        ));
    }
    Ok(v)
}

impl RawDrive {
    fn validate(
        &self,
        i: usize,
        bus_safe_stop: Option<SafeStop>,
    ) -> Result<DriveSpec, ConfigError> {
        let f = |k: &str| format!("drive[{i}].{k}");
        if !(1..=247).contains(&self.slave) {
            return Err(ConfigError::new(
                f("slave"),
                format!("{} is out of range, allowed 1..=247", self.slave),
            ));
        }
        let max_hz = positive(&f("max_hz"), self.max_hz.unwrap_or(50.0), 650.0)?;
        let mut map = DriveMap::builtin(self.model.unwrap_or(DriveModel::Ski600), max_hz);
        if let Some(r) = &self.registers {
            let set = |dst: &mut u16, v: Option<u16>| {
                if let Some(v) = v {
                    *dst = v;
                }
            };
            set(&mut map.control_reg, r.control);
            set(&mut map.cmd_run_forward, r.run_forward);
            set(&mut map.cmd_run_reverse, r.run_reverse);
            set(&mut map.cmd_stop, r.stop);
            if let Some(q) = r.quick_stop {
                map.cmd_quick_stop = (q != 0).then_some(q);
            }
            set(&mut map.cmd_fault_reset, r.fault_reset);
            set(&mut map.comm_loss_fault, r.comm_loss_fault);
            set(&mut map.setpoint_reg, r.setpoint);
            set(&mut map.status_reg, r.status);
            set(&mut map.status_forward, r.status_forward);
            set(&mut map.status_reverse, r.status_reverse);
            set(&mut map.status_stopped, r.status_stopped);
            set(&mut map.output_freq_reg, r.output_freq);
            set(&mut map.fault_reg, r.fault);
            if r.status_fault.is_some() {
                map.status_fault = r.status_fault;
            }
            if r.comm_timeout.is_some() {
                map.comm_timeout_reg = r.comm_timeout;
            }
            if let Some(lsb) = r.setpoint_lsb_hz {
                map.setpoint = SetpointScale::Hz {
                    lsb_hz: positive(&f("registers.setpoint_lsb_hz"), lsb, 10.0)?,
                };
            }
            if let Some(lsb) = r.output_freq_lsb_hz {
                map.output_freq_lsb_hz = positive(&f("registers.output_freq_lsb_hz"), lsb, 10.0)?;
            }
            if let Some(lsb) = r.comm_timeout_lsb_s {
                map.comm_timeout_lsb_s = positive(&f("registers.comm_timeout_lsb_s"), lsb, 10.0)?;
            }
        }
        let cmds = [
            map.cmd_run_forward,
            map.cmd_run_reverse,
            map.cmd_stop,
            map.cmd_fault_reset,
        ];
        for (a, b) in [(0, 1), (0, 2), (1, 2), (0, 3), (1, 3), (2, 3)] {
            if cmds[a] == cmds[b] {
                return Err(ConfigError::new(
                    f("registers"),
                    "run_forward, run_reverse, stop and fault_reset must be distinct values",
                ));
            }
        }
        if let Some(q) = map.cmd_quick_stop
            && cmds.contains(&q)
        {
            return Err(ConfigError::new(
                f("registers.quick_stop"),
                format!(
                    "{q} is also a run, stop or fault-reset value; a quick stop must be its own command"
                ),
            ));
        }
        let safe_stop = self.safe_stop.or(bus_safe_stop).unwrap_or_default();
        if safe_stop == SafeStop::Quick && map.cmd_quick_stop.is_none() {
            return Err(ConfigError::new(
                if self.safe_stop.is_some() {
                    f("safe_stop")
                } else {
                    "safe_stop".to_string()
                },
                "\"quick\": this drive's map has no quick-stop command (registers.quick_stop = 0); allowed \"ramp\", or set registers.quick_stop",
            ));
        }
        if map.setpoint_reg == map.control_reg {
            return Err(ConfigError::new(
                f("registers.setpoint"),
                "must differ from the control register",
            ));
        }
        let comm_timeout = match self.comm_timeout_s {
            None => None,
            Some(s) => {
                let Some(reg) = map.comm_timeout_reg else {
                    return Err(ConfigError::new(
                        f("comm_timeout_s"),
                        "this model has no built-in comm-loss parameter; set registers.comm_timeout",
                    ));
                };
                let raw = map
                    .encode_comm_timeout(s)
                    .map_err(|e| ConfigError::new(f("comm_timeout_s"), e.to_string()))?;
                Some((reg, raw))
            }
        };
        Ok(DriveSpec {
            drive_id: self.drive_id,
            slave: self.slave,
            map,
            comm_timeout,
            safe_stop,
        })
    }
}

impl RawVfdConfig {
    /// Parse TOML text.
    pub fn parse(text: &str) -> Result<Self, ConfigError> {
        toml::from_str(text).map_err(|e| ConfigError::new("config", e.to_string()))
    }

    pub fn validate(&self) -> Result<VfdConfig, ConfigError> {
        segment("bus", &self.bus)?;
        let id = self.id.clone().unwrap_or_else(|| self.bus.clone());
        segment("id", &id)?;
        if let Some(i) = &self.instance {
            segment("instance", i)?;
        }
        let time_scale = match self.time_scale {
            Some(k) => Some(validate_time_scale("time_scale", k)?),
            None => None,
        };
        let transport = self
            .transport
            .validate()
            .map_err(|e| ConfigError::new(format!("transport.{}", e.field), e.message))?;
        let baud = match (&transport, self.framing) {
            (TransportSpec::Serial(s), None | Some(Framing::Rtu)) => Some(s.baud),
            (_, Some(Framing::Rtu)) => {
                return Err(ConfigError::new(
                    "framing",
                    "\"rtu\" needs a serial transport; a TCP stream has no line timing (use \"stream\")",
                ));
            }
            _ => None,
        };
        let d = BusTiming::default();
        let response_timeout_ms = range_u64(
            "response_timeout_ms",
            self.response_timeout_ms,
            d.response_timeout_ms,
            5,
            5000,
        )?;
        let timing = BusTiming {
            response_timeout_ms,
            retries: {
                let r = self.retries.unwrap_or(d.retries);
                if r > 5 {
                    return Err(ConfigError::new(
                        "retries",
                        format!("{r} is out of range, allowed 0..=5"),
                    ));
                }
                r
            },
            offline_after_failures: {
                let n = self
                    .offline_after_failures
                    .unwrap_or(d.offline_after_failures);
                if !(1..=20).contains(&n) {
                    return Err(ConfigError::new(
                        "offline_after_failures",
                        format!("{n} is out of range, allowed 1..=20"),
                    ));
                }
                n
            },
            // Shorter than one reply timeout would make a single late reply "offline".
            offline_after_ms: range_u64(
                "offline_after_ms",
                self.offline_after_ms,
                d.offline_after_ms.max(response_timeout_ms),
                response_timeout_ms,
                60_000,
            )?,
            command_timeout_ms: range_u64(
                "command_timeout_ms",
                self.command_timeout_ms,
                d.command_timeout_ms,
                20,
                60_000,
            )?,
            poll_period_ms: range_u64(
                "poll_period_ms",
                self.poll_period_ms,
                d.poll_period_ms,
                10,
                10_000,
            )?,
            write_period_ms: range_u64(
                "write_period_ms",
                self.write_period_ms,
                d.write_period_ms,
                5,
                10_000,
            )?,
            refresh_period_ms: range_u64(
                "refresh_period_ms",
                self.refresh_period_ms,
                d.refresh_period_ms,
                50,
                60_000,
            )?,
            heartbeat_ms: range_u64("heartbeat_ms", self.heartbeat_ms, d.heartbeat_ms, 10, 1000)?,
            safety_stale_ms: range_u64(
                "safety_stale_ms",
                self.safety_stale_ms,
                d.safety_stale_ms,
                super::safety_watch::STALE_MS_MIN,
                super::safety_watch::STALE_MS_MAX,
            )?,
            budget_ms: range_u64("budget_ms", self.budget_ms, d.budget_ms, 20, 10_000)?,
            write_ack_worst_ms: 0,
        };
        // The check refuses a setpoint older than budget - worst at its write: a worst
        // time of the whole budget would refuse every one.
        let mut timing = timing;
        timing.write_ack_worst_ms = range_u64(
            "write_ack_worst_ms",
            self.write_ack_worst_ms,
            d.write_ack_worst_ms.min(timing.budget_ms - 1),
            1,
            timing.budget_ms - 1,
        )?;
        if self.drive.is_empty() {
            return Err(ConfigError::new(
                "drive",
                "at least one [[drive]] is required",
            ));
        }
        if self.drive.len() > fieldctl_ipc::MAX_DRIVES {
            return Err(ConfigError::new(
                "drive",
                format!(
                    "{} drives, allowed 1..={} per bus",
                    self.drive.len(),
                    fieldctl_ipc::MAX_DRIVES
                ),
            ));
        }
        let mut drives = Vec::with_capacity(self.drive.len());
        for (i, raw) in self.drive.iter().enumerate() {
            let spec = raw.validate(i, self.safe_stop)?;
            if drives.iter().any(|d: &DriveSpec| d.slave == spec.slave) {
                return Err(ConfigError::new(
                    format!("drive[{i}].slave"),
                    format!("slave address {} is used twice", spec.slave),
                ));
            }
            if drives
                .iter()
                .any(|d: &DriveSpec| d.drive_id == spec.drive_id)
            {
                return Err(ConfigError::new(
                    format!("drive[{i}].drive_id"),
                    format!("drive id {} is used twice", spec.drive_id),
                ));
            }
            drives.push(spec);
        }
        Ok(VfdConfig {
            instance: self.instance.clone(),
            time_scale,
            bus: self.bus.clone(),
            id,
            transport,
            baud,
            timing,
            drives,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOOD: &str = r#"
bus = "rs485-0"
[transport]
kind = "serial"
path = "vfd0"
baud = 19200
[[drive]]
drive_id = 0
slave = 1
[[drive]]
drive_id = 1
slave = 2
model = "inovance-md"
comm_timeout_s = 1.5
"#;

    #[test]
    fn good_config_validates_with_defaults() {
        let c = RawVfdConfig::parse(GOOD).unwrap().validate().unwrap();
        assert_eq!(c.id, "rs485-0");
        assert_eq!(c.baud, Some(19200));
        assert_eq!(c.timing, BusTiming::default());
        assert_eq!(c.drives[0].map.control_reg, 0x2000);
        assert_eq!(c.drives[0].map.setpoint_reg, 0x2001);
        assert_eq!(c.drives[0].comm_timeout, None);
        assert_eq!(c.drives[1].comm_timeout, Some((0xFD04, 15)));
        let w = c.timing.wall(10.0);
        assert_eq!(w.command_timeout_ns, 50_000_000);
        assert_eq!(w.response_timeout_ns, 100_000_000);
    }

    #[test]
    fn errors_name_the_field_and_range() {
        let bad = |from: &str, to: &str| {
            RawVfdConfig::parse(&GOOD.replace(from, to))
                .and_then(|r| r.validate())
                .unwrap_err()
        };
        let e = bad("slave = 2", "slave = 0");
        assert_eq!(e.field, "drive[1].slave");
        assert!(e.message.contains("1..=247"), "{e}");
        let e = bad("slave = 2", "slave = 1");
        assert!(e.message.contains("used twice"), "{e}");
        let e = bad("comm_timeout_s = 1.5", "comm_timeout_s = 99.0");
        assert_eq!(e.field, "drive[1].comm_timeout_s");
        let e = bad("bus = \"rs485-0\"", "bus = \"RS485\"");
        assert_eq!(e.field, "bus");
        let e = bad("baud = 19200", "baud = 12345");
        assert_eq!(e.field, "transport.baud");
        let e = bad("bus = \"rs485-0\"", "retries = 9\nbus = \"rs485-0\"");
        assert_eq!(e.field, "retries");
        let e = bad(
            "bus = \"rs485-0\"",
            "offline_after_failures = 0\nbus = \"rs485-0\"",
        );
        assert_eq!(e.field, "offline_after_failures");
        assert!(e.message.contains("1..=20"), "{e}");
        let e = bad(
            "bus = \"rs485-0\"",
            "response_timeout_ms = 200\noffline_after_ms = 150\nbus = \"rs485-0\"",
        );
        assert_eq!(e.field, "offline_after_ms");
        assert!(e.message.contains("200..=60000"), "{e}");
        let e = bad(
            "bus = \"rs485-0\"",
            "safety_stale_ms = 50\nbus = \"rs485-0\"",
        );
        assert_eq!(e.field, "safety_stale_ms");
        assert!(e.message.contains("100..=10000"), "{e}");
        let e = bad(
            "bus = \"rs485-0\"",
            "safety_stale_ms = 20000\nbus = \"rs485-0\"",
        );
        assert_eq!(e.field, "safety_stale_ms");
        let e = bad("baud = 19200", "baud = 19200\nframing = \"rs232\"");
        assert_eq!(e.field, "config");
        let ok = RawVfdConfig::parse(&GOOD.replace("bus = ", "framing = \"stream\"\nbus = "))
            .unwrap()
            .validate()
            .unwrap();
        assert_eq!(ok.baud, None);
        let e = bad("slave = 1\n", "slave = 1\nbogus = 3\n");
        assert!(e.message.contains("bogus"), "{e}");
        // The SKI600 map has no built-in comm-loss parameter.
        let e = bad("model = \"inovance-md\"\n", "");
        assert!(e.message.contains("registers.comm_timeout"), "{e}");
        let e = bad("model = \"inovance-md\"", "model = \"acme\"");
        assert_eq!(e.field, "config");
    }

    #[test]
    fn budget_and_worst_write_ack_are_validated_naming_the_key() {
        let with = |keys: &str| {
            RawVfdConfig::parse(&GOOD.replace("bus = ", &format!("{keys}\nbus = ")))
                .and_then(|r| r.validate())
        };
        let c = with("").unwrap();
        assert_eq!((c.timing.budget_ms, c.timing.write_ack_worst_ms), (440, 20));
        let e = with("budget_ms = 10").unwrap_err();
        assert_eq!(e.field, "budget_ms");
        assert!(e.message.contains("20..=10000"), "{e}");
        let e = with("write_ack_worst_ms = 440").unwrap_err();
        assert_eq!(e.field, "write_ack_worst_ms");
        assert!(e.message.contains("1..=439"), "{e}");
        let e = with("write_ack_worst_ms = 0").unwrap_err();
        assert_eq!(e.field, "write_ack_worst_ms");
        let e = with("budget_ms = 30\nwrite_ack_worst_ms = 30").unwrap_err();
        assert_eq!(e.field, "write_ack_worst_ms");
        assert!(e.message.contains("1..=29"), "{e}");
        // a short budget lowers the default worst time with it
        let c = with("budget_ms = 20").unwrap();
        assert_eq!(c.timing.write_ack_worst_ms, 19);
        let w = with("budget_ms = 300\nwrite_ack_worst_ms = 35")
            .unwrap()
            .timing
            .wall(2.0);
        assert_eq!(
            (w.budget_ns, w.write_ack_worst_ns),
            (150_000_000, 35_000_000)
        );
        // RTU wire time of a write: 19200 baud 12.0 + 2 x 2.0 ms; above, 1.75 ms silences
        assert_eq!(write_ack_wire_ns(19_200) / 100_000, 160);
        assert_eq!(write_ack_wire_ns(115_200) / 100_000, 55);
    }

    #[test]
    fn shipped_irrigator_config_validates() {
        let c = RawVfdConfig::parse(include_str!("../../../configs/vfd-irrigator.toml"))
            .unwrap()
            .validate()
            .unwrap();
        assert_eq!(c.bus, "rs485-0");
        assert_eq!(c.drives.len(), 6);
        assert_eq!(c.timing.safety_stale_ms, 400);
        // the stack's budget, and the worst write time the age check starts from
        assert_eq!((c.timing.budget_ms, c.timing.write_ack_worst_ms), (440, 20));
        assert!(
            c.drives
                .iter()
                .all(|d| d.comm_timeout == Some((0x0E04, 10)))
        );
    }

    #[test]
    fn register_overrides_apply() {
        let text = GOOD.replace(
            "slave = 1\n",
            "slave = 1\n[drive.registers]\nsetpoint = 0x3001\nsetpoint_lsb_hz = 0.1\ncomm_timeout = 0x0F09\n",
        );
        let c = RawVfdConfig::parse(&text).unwrap().validate().unwrap();
        let m = c.drives[0].map;
        assert_eq!(m.setpoint_reg, 0x3001);
        assert_eq!(m.encode_setpoint(12.3).unwrap(), 123);
        assert_eq!(m.comm_timeout_reg, Some(0x0F09));
    }

    #[test]
    fn safe_stop_per_drive_and_bus_with_refusals_naming_the_key() {
        let c = RawVfdConfig::parse(GOOD).unwrap().validate().unwrap();
        assert!(
            c.drives.iter().all(|d| d.safe_stop == SafeStop::Ramp),
            "default ramp"
        );
        let bus = GOOD.replace(
            "bus = \"rs485-0\"\n",
            "bus = \"rs485-0\"\nsafe_stop = \"quick\"\n",
        );
        let c = RawVfdConfig::parse(&bus).unwrap().validate().unwrap();
        assert!(c.drives.iter().all(|d| d.safe_stop == SafeStop::Quick));
        // a drive's own key wins over the bus's
        let one = bus.replace("slave = 1\n", "slave = 1\nsafe_stop = \"ramp\"\n");
        let c = RawVfdConfig::parse(&one).unwrap().validate().unwrap();
        assert_eq!(c.drives[0].safe_stop, SafeStop::Ramp);
        assert_eq!(c.drives[1].safe_stop, SafeStop::Quick);
        // a map without a quick stop: refused, naming the key that asked for it
        let none = "slave = 1\nsafe_stop = \"quick\"\n[drive.registers]\nquick_stop = 0\n";
        let e = RawVfdConfig::parse(&GOOD.replace("slave = 1\n", none))
            .unwrap()
            .validate()
            .unwrap_err();
        assert_eq!(e.field, "drive[0].safe_stop");
        assert!(e.message.contains("allowed \"ramp\""), "{e}");
        let via_bus = bus.replace(
            "slave = 1\n",
            "slave = 1\n[drive.registers]\nquick_stop = 0\n",
        );
        let e = RawVfdConfig::parse(&via_bus)
            .unwrap()
            .validate()
            .unwrap_err();
        assert_eq!(e.field, "safe_stop");
        // a quick stop that is another command's value
        let clash = GOOD.replace(
            "slave = 1\n",
            "slave = 1\n[drive.registers]\nquick_stop = 5\n",
        );
        let e = RawVfdConfig::parse(&clash).unwrap().validate().unwrap_err();
        assert_eq!(e.field, "drive[0].registers.quick_stop");
        assert!(
            RawVfdConfig::parse(&GOOD.replace("slave = 1\n", "slave = 1\nsafe_stop = \"coast\"\n"))
                .is_err()
        );
    }
}
