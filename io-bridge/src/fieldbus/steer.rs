//! The `can-bridge` for the sprayer's four steered wheels: config and the sans-IO
//! steering engine. The process loop is [`super::can_bridge`] (re-exported as
//! [`run`]).
//!
//! Engine ([`SteerBus`]): every `tx_period_ms` (and at once on a new command) it
//! sends, per wheel, RPDO1 (controlword + target angle) and RPDO2 (controlword +
//! target wheel speed) of the CiA 402-style map (docs/protocols.md). A wheel is
//! driven (controlword 0x000F, commanded angle and speed) only while the safety state
//! is `Armed`, the newest `SteeringCommand` is younger than `command_timeout_ms`, of
//! the current safety epoch or newer, and its wheel entry has `hold = 0` with finite
//! values. Otherwise the wheel is halted (controlword 0x010F) at 0 m/s and its steering
//! holds the angle it had when the hold began. TPDO1/TPDO2 feedback fills
//! `SteeringStatus`; a wheel is online while feedback is younger than
//! `feedback_timeout_ms`. CAN has no write acknowledge: `ack_mono_ns` is when the
//! frames carrying a command were handed to the adapter without error.
//!
//! The age check at the last point: a frame set that would drive the wheels is sent
//! only if `now + worst send time <= source epoch + budget_ms` (K-scaled); otherwise
//! every wheel is halted and holds its angle (the `SafeStopped` command), counted once
//! per source (`late_setpoints`), logged (throttled) and flagged for 5 s. The worst
//! send time is the largest of `write_ack_worst_ms`, the wire time of a frame set
//! ([`can_wire_ns`]) and the longest of the last 32 sends. A driving set handed over
//! later than the budget after its epoch is counted as `late_acks`.
//!
//! A held `Armed` that no safety sample has refreshed for `safety_stale_ms` (machine
//! time) is obeyed as `SafeStopped`: every wheel halts and holds, as on a safety stop,
//! until a fresh safety sample arrives ([`super::safety_watch`]).
//!
//! Angles rad (positive = wheel turned left), speeds m/s; time CLOCK_MONOTONIC ns.

use std::time::Duration;

use serde::Deserialize;

use fieldctl_ipc::{MAX_WHEELS, SafetyState, SteeringCommand, SteeringStatus, WheelFeedback};

use super::can::{CanBus, CanFrame};
use super::canopen::{
    CW_ENABLE_OPERATION, CW_HALT, Feedback, FrameMap, HB_OPERATIONAL, NMT_START, SW_FAULT,
};
use super::config::{ConfigError, range_u64 as ms, segment as seg, validate_time_scale};
use super::process::BridgeError;
use super::safety_watch;
use crate::health::{Say, Throttle};

/// `[can]` as written.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum RawCan {
    /// Lawicel ASCII adapter on a serial port / pty.
    Slcan {
        path: String,
        /// Serial baud of the adapter link (USB CDC adapters ignore it); default 115200.
        #[serde(default)]
        baud: Option<u32>,
        /// CAN bit rate, bit/s; default 500000.
        #[serde(default)]
        bitrate: Option<u32>,
    },
    /// Linux SocketCAN interface.
    Socketcan { interface: String },
}

/// `[frame_map]` as written.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RawFrameMap {
    /// Node ids FL, FR, RL, RR (1..=127, distinct); default [1, 2, 3, 4].
    #[serde(default)]
    pub nodes: Option<[u8; MAX_WHEELS]>,
    /// Degrees per steering position count; default 0.01.
    #[serde(default)]
    pub angle_lsb_deg: Option<f32>,
    /// m/s per wheel velocity count; default 0.001.
    #[serde(default)]
    pub speed_lsb_mps: Option<f32>,
}

/// The `can-bridge` config file as written.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RawSteerConfig {
    #[serde(default)]
    pub instance: Option<String>,
    #[serde(default)]
    pub time_scale: Option<f64>,
    /// Services `steer/<bus>/cmd` and `steer/<bus>/status`.
    pub bus: String,
    #[serde(default)]
    pub id: Option<String>,
    pub can: RawCan,
    #[serde(default)]
    pub frame_map: Option<RawFrameMap>,
    /// Machine ms; older commands halt and hold (default 300, 20..=60000).
    #[serde(default)]
    pub command_timeout_ms: Option<u64>,
    /// Machine ms between command frame sets (default 20, 5..=1000).
    #[serde(default)]
    pub tx_period_ms: Option<u64>,
    /// Machine ms without feedback after which a wheel is offline (default 200).
    #[serde(default)]
    pub feedback_timeout_ms: Option<u64>,
    /// Wall ms between heartbeats (default 50, 10..=1000).
    #[serde(default)]
    pub heartbeat_ms: Option<u64>,
    /// Machine ms without a safety sample after which a held `Armed` counts as
    /// `SafeStopped` (default 1000, 100..=10000).
    #[serde(default)]
    pub safety_stale_ms: Option<u64>,
    /// Machine ms from a command's source epoch to its frames on the bus that a
    /// driving frame set must fit in (default 440, 20..=10000).
    #[serde(default)]
    pub budget_ms: Option<u64>,
    /// Wall ms a frame set may take to be handed to the adapter, at least (default 20,
    /// 1..budget_ms); the larger of this, the wire time and the measured one is used.
    #[serde(default)]
    pub write_ack_worst_ms: Option<u64>,
}

/// Validated CAN back-end.
#[derive(Debug, Clone, PartialEq)]
pub enum CanSpec {
    Slcan {
        path: String,
        baud: u32,
        bitrate: u32,
    },
    Socketcan {
        interface: String,
    },
}

/// Validated `can-bridge` config.
#[derive(Debug, Clone, PartialEq)]
pub struct SteerConfig {
    pub instance: Option<String>,
    pub time_scale: Option<f64>,
    pub bus: String,
    pub id: String,
    pub can: CanSpec,
    pub map: FrameMap,
    pub command_timeout_ms: u64,
    pub tx_period_ms: u64,
    pub feedback_timeout_ms: u64,
    pub heartbeat_ms: u64,
    pub safety_stale_ms: u64,
    /// Budget from source epoch to the frames on the bus, machine ms.
    pub budget_ms: u64,
    /// Configured worst send time of a frame set, wall ms.
    pub write_ack_worst_ms: u64,
}

/// Frames of one command set at most: an NMT start and two RPDOs per wheel.
const FRAMES_PER_SET: u64 = 1 + 2 * MAX_WHEELS as u64;

/// Wall ns one command set takes on the wire: slcan lines (`t` + id + dlc + 8 data
/// bytes in hex + CR = 22 characters of 10 bits) on the adapter's serial link, or
/// CAN frames of 8 data bytes (at most 135 bits with stuffing) at the bit rate.
pub fn can_wire_ns(can: &CanSpec) -> u64 {
    match can {
        CanSpec::Slcan { baud, .. } => {
            FRAMES_PER_SET * 22 * 10 * 1_000_000_000 / u64::from((*baud).max(1))
        }
        // SocketCAN's bit rate is the interface's; 125 kbit/s is the slowest in use
        CanSpec::Socketcan { .. } => FRAMES_PER_SET * 135 * 1_000_000_000 / 125_000,
    }
}

impl RawSteerConfig {
    pub fn parse(text: &str) -> Result<Self, ConfigError> {
        toml::from_str(text).map_err(|e| ConfigError::new("config", e.to_string()))
    }

    pub fn validate(&self) -> Result<SteerConfig, ConfigError> {
        seg("bus", &self.bus)?;
        let id = self.id.clone().unwrap_or_else(|| self.bus.clone());
        seg("id", &id)?;
        if let Some(i) = &self.instance {
            seg("instance", i)?;
        }
        let time_scale = match self.time_scale {
            Some(k) => Some(validate_time_scale("time_scale", k)?),
            None => None,
        };
        let can = match &self.can {
            RawCan::Slcan {
                path,
                baud,
                bitrate,
            } => {
                if path.trim().is_empty() {
                    return Err(ConfigError::new("can.path", "must name a serial device"));
                }
                let bitrate = bitrate.unwrap_or(500_000);
                if super::slcan::bitrate_code(bitrate).is_none() {
                    return Err(ConfigError::new(
                        "can.bitrate",
                        format!("{bitrate}, allowed {:?}", super::slcan::BITRATES),
                    ));
                }
                let baud = baud.unwrap_or(115_200);
                if !(1200..=4_000_000).contains(&baud) {
                    return Err(ConfigError::new(
                        "can.baud",
                        format!("{baud} is out of range, allowed 1200..=4000000"),
                    ));
                }
                CanSpec::Slcan {
                    path: path.clone(),
                    baud,
                    bitrate,
                }
            }
            RawCan::Socketcan { interface } => {
                if interface.is_empty() || interface.len() > 15 {
                    return Err(ConfigError::new(
                        "can.interface",
                        "must be a network interface name of 1..=15 characters",
                    ));
                }
                CanSpec::Socketcan {
                    interface: interface.clone(),
                }
            }
        };
        let budget_ms = ms(
            "budget_ms",
            self.budget_ms,
            super::vfd_config::DEFAULT_BUDGET_MS,
            20,
            10_000,
        )?;
        let mut map = FrameMap::default();
        if let Some(fm) = &self.frame_map {
            if let Some(nodes) = fm.nodes {
                for (i, &n) in nodes.iter().enumerate() {
                    if !(1..=127).contains(&n) {
                        return Err(ConfigError::new(
                            format!("frame_map.nodes[{i}]"),
                            format!("{n} is out of range, allowed 1..=127"),
                        ));
                    }
                    if nodes[..i].contains(&n) {
                        return Err(ConfigError::new(
                            format!("frame_map.nodes[{i}]"),
                            format!("node id {n} is used twice"),
                        ));
                    }
                }
                map.nodes = nodes;
            }
            if let Some(lsb) = fm.angle_lsb_deg {
                if !(lsb.is_finite() && lsb > 0.0 && lsb <= 10.0) {
                    return Err(ConfigError::new(
                        "frame_map.angle_lsb_deg",
                        format!("{lsb} is out of range, allowed (0, 10]"),
                    ));
                }
                map.angle_lsb_rad = lsb.to_radians();
            }
            if let Some(lsb) = fm.speed_lsb_mps {
                if !(lsb.is_finite() && lsb > 0.0 && lsb <= 1.0) {
                    return Err(ConfigError::new(
                        "frame_map.speed_lsb_mps",
                        format!("{lsb} is out of range, allowed (0, 1]"),
                    ));
                }
                map.speed_lsb_mps = lsb;
            }
        }
        Ok(SteerConfig {
            instance: self.instance.clone(),
            time_scale,
            bus: self.bus.clone(),
            id,
            can,
            map,
            command_timeout_ms: ms(
                "command_timeout_ms",
                self.command_timeout_ms,
                300,
                20,
                60_000,
            )?,
            tx_period_ms: ms("tx_period_ms", self.tx_period_ms, 20, 5, 1000)?,
            feedback_timeout_ms: ms(
                "feedback_timeout_ms",
                self.feedback_timeout_ms,
                200,
                20,
                60_000,
            )?,
            heartbeat_ms: ms("heartbeat_ms", self.heartbeat_ms, 50, 10, 1000)?,
            safety_stale_ms: ms(
                "safety_stale_ms",
                self.safety_stale_ms,
                safety_watch::DEFAULT_STALE_MS,
                safety_watch::STALE_MS_MIN,
                safety_watch::STALE_MS_MAX,
            )?,
            budget_ms,
            write_ack_worst_ms: ms(
                "write_ack_worst_ms",
                self.write_ack_worst_ms,
                super::vfd_config::DEFAULT_WRITE_ACK_WORST_MS.min(budget_ms - 1),
                1,
                budget_ms - 1,
            )?,
        })
    }
}

#[derive(Debug, Clone, Copy, Default)]
struct Wheel {
    driving: bool,
    hold_angle_rad: f32,
    /// `hold_angle_rad` is an angle the wheel reported (not a default or a target).
    hold_from_report: bool,
    target_angle_rad: f32,
    target_speed_mps: f32,
    angle_rad: Option<f32>,
    speed_mps: f32,
    statusword: u16,
    error_code: u16,
    nmt_state: u8,
    last_feedback_ns: u64,
    ack_mono_ns: u64,
    acked_source_mono_ns: u64,
    /// The acknowledged set drove this wheel.
    acked_run: bool,
    /// The set being sent drives this wheel.
    sent_run: bool,
}

/// Sends the measured worst send time is the maximum of.
const SEND_SAMPLES: usize = 32;
/// A refused set or a late one flags the health this long (wall).
pub const LATE_WINDOW_NS: u64 = 5_000_000_000;

/// The sans-IO steering engine.
pub struct SteerBus {
    map: FrameMap,
    command_timeout_ns: u64,
    tx_period_ns: u64,
    feedback_timeout_ns: u64,
    wheels: [Wheel; MAX_WHEELS],
    next_tx_ns: u64,
    next_nmt_ns: u64,
    last_cmd_seq: u64,
    pending_source: Option<u64>,
    commanding: bool,
    shutting_down: bool,
    /// When the engine first ran (the status is held back until every wheel reported
    /// or `feedback_timeout_ms` passed from here).
    started_ns: Option<u64>,
    reported_once: bool,
    seq: u64,
    pub range_errors: u64,
    /// No CAN adapter open (the process loop sets it; health).
    pub adapter_missing: bool,
    budget_ns: u64,
    write_ack_worst_ns: u64,
    wire_ns: u64,
    send_ns: [u64; SEND_SAMPLES],
    send_at: usize,
    /// When the set being sent was made (by [`Self::frames_due`]).
    set_started_ns: u64,
    /// Source epoch of the usable command (0: none).
    cmd_source: u64,
    /// Source epoch of the set being sent, if it drives a wheel.
    set_source: Option<u64>,
    /// Newest source refused as too old (counted once).
    late_source: u64,
    late_at_ns: u64,
    late_log: Throttle,
    /// Driving sets refused at the last point (one per source).
    pub late_setpoints: u64,
    /// Driving sets handed over later than the budget after their epoch.
    pub late_acks: u64,
}

impl SteerBus {
    /// Durations in machine time, `k` the time scale.
    pub fn new(cfg: &SteerConfig, k: f64) -> Self {
        let k = if k.is_finite() && k >= 1.0 { k } else { 1.0 };
        let scaled = |ms: u64| (ms as f64 * 1e6 / k) as u64;
        Self {
            map: cfg.map,
            command_timeout_ns: scaled(cfg.command_timeout_ms),
            tx_period_ns: scaled(cfg.tx_period_ms),
            feedback_timeout_ns: scaled(cfg.feedback_timeout_ms),
            wheels: [Wheel::default(); MAX_WHEELS],
            next_tx_ns: 0,
            next_nmt_ns: 0,
            last_cmd_seq: 0,
            pending_source: None,
            commanding: false,
            shutting_down: false,
            started_ns: None,
            reported_once: false,
            seq: 0,
            range_errors: 0,
            adapter_missing: false,
            budget_ns: scaled(cfg.budget_ms),
            write_ack_worst_ns: cfg.write_ack_worst_ms * 1_000_000,
            wire_ns: can_wire_ns(&cfg.can),
            send_ns: [0; SEND_SAMPLES],
            send_at: 0,
            set_started_ns: 0,
            cmd_source: 0,
            set_source: None,
            late_source: 0,
            late_at_ns: 0,
            late_log: Throttle::new(10_000_000_000),
            late_setpoints: 0,
            late_acks: 0,
        }
    }

    /// The worst send time the age check uses, wall ns.
    pub fn write_ack_worst_ns(&self) -> u64 {
        let measured = self.send_ns.iter().copied().max().unwrap_or(0);
        self.write_ack_worst_ns.max(self.wire_ns).max(measured)
    }

    /// The budget, wall ns (machine / K).
    pub fn budget_ns(&self) -> u64 {
        self.budget_ns
    }

    /// A set was refused as too old, or sent late, within [`LATE_WINDOW_NS`].
    pub fn late_recently(&self, now_ns: u64) -> bool {
        self.late_at_ns != 0 && now_ns.saturating_sub(self.late_at_ns) < LATE_WINDOW_NS
    }

    pub fn commanding(&self) -> bool {
        self.commanding
    }

    /// Recompute each wheel's target from the newest command and safety state.
    pub fn set_inputs(&mut self, cmd: Option<&SteeringCommand>, safety: &SafetyState, now_ns: u64) {
        let usable = cmd.filter(|c| {
            !self.shutting_down
                && safety.is_armed()
                // only the epoch of the verified state: not an older one, nor one the
                // supervisor never issued
                && c.safety_epoch == safety.epoch
                && now_ns.saturating_sub(c.issued_mono_ns) <= self.command_timeout_ns
        });
        self.commanding = usable.is_some();
        self.cmd_source = usable.map_or(0, |c| c.source_mono_ns);
        if let Some(c) = usable
            && c.seq != self.last_cmd_seq
        {
            self.last_cmd_seq = c.seq;
            self.pending_source = Some(c.source_mono_ns);
            // A new command goes out now, not at the next period.
            self.next_tx_ns = now_ns;
        }
        for (i, w) in self.wheels.iter_mut().enumerate() {
            let sp = usable.map(|c| c.wheels[i]);
            let drive =
                sp.filter(|s| s.hold == 0 && s.angle_rad.is_finite() && s.speed_mps.is_finite());
            match drive {
                Some(s) => {
                    w.driving = true;
                    w.hold_from_report = false;
                    w.target_angle_rad = s.angle_rad;
                    w.target_speed_mps = s.speed_mps;
                }
                None => {
                    if w.driving || !w.hold_from_report {
                        // Hold where the wheel is now: the angle it reports, from its
                        // first report on (before the first arm too), else the last
                        // target (a wheel that never reported is not commanded, see
                        // `frames_due`).
                        let was_reported = w.hold_from_report;
                        w.hold_angle_rad = w.angle_rad.unwrap_or(w.target_angle_rad);
                        w.hold_from_report = w.angle_rad.is_some();
                        if w.driving || (w.hold_from_report && !was_reported) {
                            self.next_tx_ns = now_ns;
                        }
                    }
                    w.driving = false;
                }
            }
        }
    }

    /// Halt and hold every wheel from now on.
    pub fn begin_shutdown(&mut self, now_ns: u64) {
        self.shutting_down = true;
        self.set_inputs(None, &SafetyState::default(), now_ns);
        self.next_tx_ns = now_ns;
    }

    /// Frames due at `now_ns` (NMT start when a node is not operational, then the
    /// command set). Returns how many were written into `out`.
    pub fn frames_due(&mut self, now_ns: u64, out: &mut [CanFrame; 1 + 2 * MAX_WHEELS]) -> usize {
        let mut n = 0;
        if now_ns >= self.next_nmt_ns && self.wheels.iter().any(|w| w.nmt_state != HB_OPERATIONAL) {
            out[n] = self.map.nmt(NMT_START, 0);
            n += 1;
            self.next_nmt_ns = now_ns + 1_000_000_000;
        }
        if now_ns < self.next_tx_ns {
            return n;
        }
        self.next_tx_ns = now_ns + self.tx_period_ns;
        self.set_started_ns = now_ns;
        let driving = self.wheels.iter().any(|w| w.driving);
        // The age check: a set that drives must be on the bus within the budget of its
        // source epoch (one without an epoch cannot be judged: refused too).
        let src = self.cmd_source;
        let late = driving
            && (src == 0
                || now_ns.saturating_add(self.write_ack_worst_ns())
                    > src.saturating_add(self.budget_ns));
        if late {
            self.late_at_ns = now_ns.max(1);
            if src > self.late_source || src == 0 {
                self.late_source = src;
                self.late_setpoints += 1;
                if let Say::Log { suppressed } = self.late_log.hit(now_ns) {
                    tracing::warn!(
                        age_ms = now_ns.saturating_sub(src) as f64 / 1e6,
                        write_ack_worst_ms = self.write_ack_worst_ns() as f64 / 1e6,
                        budget_ms = self.budget_ns as f64 / 1e6,
                        suppressed,
                        total = self.late_setpoints,
                        "steering command too old for the budget: wheels halted and held instead"
                    );
                }
            }
        }
        self.set_source = (driving && !late).then_some(src);
        for (i, w) in self.wheels.iter_mut().enumerate() {
            w.sent_run = false;
            if !w.driving && !w.hold_from_report {
                // Never reported and not driven: no target to hold yet, and a default
                // one (0 rad) would turn the wheel. The node keeps its own state.
                continue;
            }
            let (cw, angle, speed) = if w.driving && !late {
                w.sent_run = true;
                (CW_ENABLE_OPERATION, w.target_angle_rad, w.target_speed_mps)
            } else if w.driving {
                // refused as too old: halt where the wheel is
                let hold = w.angle_rad.unwrap_or(w.target_angle_rad);
                (CW_ENABLE_OPERATION | CW_HALT, hold, 0.0)
            } else {
                (CW_ENABLE_OPERATION | CW_HALT, w.hold_angle_rad, 0.0)
            };
            match (
                self.map.position_command(i, cw, angle),
                self.map.velocity_command(i, cw, speed),
            ) {
                (Ok(p), Ok(v)) => {
                    out[n] = p;
                    out[n + 1] = v;
                    n += 2;
                }
                _ => {
                    // Out of the frame's range: halt this wheel instead.
                    self.range_errors += 1;
                    if let (Ok(p), Ok(v)) = (
                        self.map.position_command(
                            i,
                            CW_ENABLE_OPERATION | CW_HALT,
                            w.hold_angle_rad,
                        ),
                        self.map
                            .velocity_command(i, CW_ENABLE_OPERATION | CW_HALT, 0.0),
                    ) {
                        out[n] = p;
                        out[n + 1] = v;
                        n += 2;
                    }
                }
            }
        }
        n
    }

    /// The frames returned by [`Self::frames_due`] were handed to the adapter.
    pub fn frames_sent(&mut self, now_ns: u64) {
        if self.set_started_ns != 0 {
            self.send_ns[self.send_at] = now_ns.saturating_sub(self.set_started_ns);
            self.send_at = (self.send_at + 1) % SEND_SAMPLES;
            self.set_started_ns = 0;
        }
        if let Some(src) = self.set_source.take()
            && now_ns.saturating_sub(src) > self.budget_ns
        {
            // the age check's miss: a send slower than its worst case
            self.late_acks += 1;
            self.late_at_ns = now_ns.max(1);
            tracing::error!(
                age_ms = now_ns.saturating_sub(src) as f64 / 1e6,
                budget_ms = self.budget_ns as f64 / 1e6,
                total = self.late_acks,
                "driving frame set on the bus later than the budget after its epoch"
            );
        }
        if let Some(src) = self.pending_source.take() {
            for w in &mut self.wheels {
                w.ack_mono_ns = now_ns;
                w.acked_source_mono_ns = src;
                w.acked_run = w.sent_run;
            }
        }
    }

    /// A received frame.
    pub fn on_frame(&mut self, f: &CanFrame, now_ns: u64) {
        match self.map.decode_feedback(f) {
            Some(Feedback::Position {
                wheel,
                statusword,
                angle_rad,
            }) => {
                let w = &mut self.wheels[wheel];
                w.angle_rad = Some(angle_rad);
                w.statusword = statusword;
                w.last_feedback_ns = now_ns;
                w.nmt_state = HB_OPERATIONAL;
            }
            Some(Feedback::Velocity {
                wheel,
                error_code,
                speed_mps,
            }) => {
                let w = &mut self.wheels[wheel];
                w.speed_mps = speed_mps;
                w.error_code = error_code;
                w.last_feedback_ns = now_ns;
            }
            Some(Feedback::Heartbeat { wheel, state }) => self.wheels[wheel].nmt_state = state,
            None => {}
        }
    }

    /// A new adapter (or node set) is on the wire: forget the nodes' NMT state so the
    /// start command goes out at once, and send the command set now.
    pub fn link_reset(&mut self, now_ns: u64) {
        for w in &mut self.wheels {
            w.nmt_state = 0;
        }
        self.next_nmt_ns = now_ns;
        self.next_tx_ns = now_ns;
    }

    fn online(&self, w: &Wheel, now_ns: u64) -> bool {
        w.last_feedback_ns != 0
            && now_ns.saturating_sub(w.last_feedback_ns) <= self.feedback_timeout_ns
    }

    pub fn status(&mut self, now_ns: u64) -> SteeringStatus {
        self.seq += 1;
        let mut st = SteeringStatus {
            seq: self.seq,
            publish_mono_ns: now_ns,
            late_setpoints: self.late_setpoints as u32,
            late_acks: self.late_acks as u32,
            ..Default::default()
        };
        for (dst, w) in st.wheels.iter_mut().zip(&self.wheels) {
            let fault = if w.error_code != 0 {
                w.error_code
            } else if w.statusword & SW_FAULT != 0 {
                // Fault bit without an error code: report a generic CiA 402 fault.
                0xFF00
            } else {
                0
            };
            *dst = WheelFeedback {
                ack_mono_ns: w.ack_mono_ns,
                acked_source_mono_ns: w.acked_source_mono_ns,
                angle_rad: w.angle_rad.unwrap_or(f32::NAN),
                speed_mps: w.speed_mps,
                fault_code: fault,
                online: u8::from(self.online(w, now_ns)),
                acked_run: u8::from(w.acked_run),
                ..Default::default()
            };
        }
        st
    }

    /// Whether a status may be published at `now_ns`. A fresh bridge (a start, a
    /// restart, a hot-swap replacement) publishes its first status only once every
    /// wheel has reported, or once `feedback_timeout_ms` has passed since it started:
    /// a status before the first feedback would call working wheels offline (and stop
    /// the machine), while a wheel that never reports is still reported offline after
    /// the timeout. Until then the consumers see a gap, which their staleness limits
    /// cover. After the first status every period publishes.
    pub fn status_due(&mut self, now_ns: u64) -> bool {
        if self.reported_once {
            return true;
        }
        let since = *self.started_ns.get_or_insert(now_ns);
        let all = self.wheels.iter().all(|w| w.last_feedback_ns != 0);
        if all || now_ns.saturating_sub(since) >= self.feedback_timeout_ns {
            self.reported_once = true;
        }
        self.reported_once
    }

    pub fn any_offline(&self, now_ns: u64) -> bool {
        self.wheels.iter().any(|w| !self.online(w, now_ns))
    }
}

/// Open the configured CAN back-end.
pub fn open_can(spec: &CanSpec) -> Result<Box<dyn CanBus>, BridgeError> {
    match spec {
        CanSpec::Slcan {
            path,
            baud,
            bitrate,
        } => {
            let link = crate::transport::SerialLink::open(&crate::transport::SerialSettings::new(
                path, *baud,
            ))?;
            let bus =
                super::slcan_bus::SlcanBus::open(Box::new(link), *bitrate, SLCAN_ANSWER_TIMEOUT)
                    .map_err(|e| BridgeError::Other(format!("slcan adapter {path}: {e}")))?;
            Ok(Box::new(bus))
        }
        CanSpec::Socketcan { interface } => Ok(Box::new(
            super::socketcan::SocketCanBus::open(interface)
                .map_err(|e| BridgeError::Other(e.to_string()))?,
        )),
    }
}

/// Wall time an slcan adapter has to answer each of `C`, `S`, `O`. A Lawicel-style
/// adapter answers within milliseconds; a silent one (not plugged in yet, wrong
/// device) costs at most `C` + `S` per attempt, short enough that the loop keeps
/// heartbeating within the supervisor's deadline while it retries.
const SLCAN_ANSWER_TIMEOUT: Duration = Duration::from_millis(100);

pub use super::can_bridge::run;

#[cfg(test)]
mod tests {
    use super::super::emulator::{SteerNode, SteerParams};
    use super::*;
    use fieldctl_ipc::{SafetyMode, WheelSetpoint};

    const MS: u64 = 1_000_000;

    fn cfg() -> SteerConfig {
        RawSteerConfig::parse("bus = \"can0\"\n[can]\nkind = \"slcan\"\npath = \"x\"\n")
            .unwrap()
            .validate()
            .unwrap()
    }

    fn armed() -> SafetyState {
        SafetyState {
            mode: SafetyMode::Armed as u8,
            epoch: 1,
            ..Default::default()
        }
    }

    fn cmd(seq: u64, now: u64, angle: f32, speed: f32) -> SteeringCommand {
        let w = WheelSetpoint {
            angle_rad: angle,
            speed_mps: speed,
            hold: 0,
            _reserved: [0; 7],
        };
        SteeringCommand {
            seq,
            issued_mono_ns: now,
            source_mono_ns: now - MS,
            safety_epoch: 1,
            wheels: [w; MAX_WHEELS],
        }
    }

    /// Engine against the emulated nodes, frames passed through slcan bytes. With
    /// `refresh` the command is re-issued every ms (a live kernel), else it ages.
    fn run(
        bus: &mut SteerBus,
        node: &mut SteerNode,
        now: &mut u64,
        ms: u64,
        c: Option<&SteeringCommand>,
        s: &SafetyState,
        refresh: bool,
    ) {
        let mut frames =
            [CanFrame::data_frame(super::super::can::CanId::Standard(0), &[]).unwrap(); 9];
        let mut dec = super::super::slcan::Decoder::new();
        let mut line = [0u8; super::super::slcan::MAX_LINE];
        let mut out = Vec::new();
        let mut c = c.copied();
        for _ in 0..ms {
            if refresh && let Some(k) = c.as_mut() {
                k.seq += 1;
                k.issued_mono_ns = *now;
                k.source_mono_ns = *now - MS;
            }
            bus.set_inputs(c.as_ref(), s, *now);
            let n = bus.frames_due(*now, &mut frames);
            for f in &frames[..n] {
                let k = super::super::slcan::encode_frame(f, &mut line);
                node.on_bytes(&line[..k], *now / 1000, &mut out);
            }
            bus.frames_sent(*now);
            node.step(*now / 1000, &mut out);
            for &b in &out {
                if let Some(Ok(super::super::slcan::Event::Frame(f))) = dec.push(b) {
                    bus.on_frame(&f, *now);
                }
            }
            out.clear();
            *now += MS;
        }
    }

    #[test]
    fn shipped_sprayer_config_validates() {
        let c = RawSteerConfig::parse(include_str!("../../../configs/can-sprayer.toml"))
            .unwrap()
            .validate()
            .unwrap();
        assert_eq!(c.map.nodes, [1, 2, 3, 4]);
        assert_eq!((c.budget_ms, c.write_ack_worst_ms), (440, 20));
        // at K = 5 the budget is 88 ms of wall time, the slcan set 17.2 ms of it
        let bus = SteerBus::new(&c, 5.0);
        assert_eq!(bus.budget_ns(), 88 * MS);
        assert_eq!(bus.write_ack_worst_ns(), 20 * MS);
        assert_eq!(
            c.safety_stale_ms, 1000,
            "the K = 5 sprayer stack keeps 200 ms wall"
        );
        assert!(matches!(
            c.can,
            CanSpec::Slcan {
                bitrate: 500_000,
                ..
            }
        ));
    }

    #[test]
    fn config_validation_names_fields() {
        let e = RawSteerConfig::parse(
            "bus = \"can0\"\n[can]\nkind = \"slcan\"\npath = \"x\"\nbitrate = 33\n",
        )
        .unwrap()
        .validate()
        .unwrap_err();
        assert_eq!(e.field, "can.bitrate");
        let e = RawSteerConfig::parse("bus = \"can0\"\n[can]\nkind = \"socketcan\"\ninterface = \"can0\"\n[frame_map]\nnodes = [1, 2, 2, 4]\n")
            .unwrap()
            .validate()
            .unwrap_err();
        assert_eq!(e.field, "frame_map.nodes[2]");
        assert!(
            RawSteerConfig::parse(
                "bus = \"can0\"\nfoo = 1\n[can]\nkind = \"socketcan\"\ninterface = \"can0\"\n"
            )
            .is_err()
        );
        assert_eq!(cfg().map.nodes, [1, 2, 3, 4]);
        assert_eq!(cfg().safety_stale_ms, 400);
        let e = RawSteerConfig::parse(
            "bus = \"can0\"\nsafety_stale_ms = 99\n[can]\nkind = \"slcan\"\npath = \"x\"\n",
        )
        .unwrap()
        .validate()
        .unwrap_err();
        assert_eq!(e.field, "safety_stale_ms");
        assert!(e.message.contains("100..=10000"), "{e}");
    }

    #[test]
    fn steers_then_holds_on_safety_stop_and_stale_commands() {
        let c = cfg();
        let mut bus = SteerBus::new(&c, 1.0);
        let mut node = SteerNode::new(SteerParams::default());
        // The adapter is open (SlcanBus does that on a real link).
        let mut out = Vec::new();
        node.on_bytes(b"S6\rO\r", 0, &mut out);
        let mut now = 1000 * MS;
        let target = 10f32.to_radians();
        let k = cmd(1, now, target, 0.5);
        run(
            &mut bus,
            &mut node,
            &mut now,
            1000,
            Some(&k),
            &armed(),
            true,
        );
        let k = cmd(2, now, target, 0.5);
        run(&mut bus, &mut node, &mut now, 500, Some(&k), &armed(), true);
        let w = node.wheel(0);
        assert!(w.enabled(), "{w:?}");
        assert!((w.angle_rad - target).abs() < 1e-3, "{w:?}");
        assert!(w.speed_mps > 0.4, "{w:?}");
        let st = bus.status(now);
        assert!(st.wheels.iter().all(|f| f.online == 1));
        assert!((st.wheels[0].angle_rad - target).abs() < 1e-3);
        assert_eq!(st.wheels[0].acked_source_mono_ns, now - 2 * MS);

        // Safety stop: halt, speed decays, the steering holds its angle.
        let k = cmd(3, now, -target, 0.5);
        run(
            &mut bus,
            &mut node,
            &mut now,
            1500,
            Some(&k),
            &SafetyState::default(),
            true,
        );
        let w = node.wheel(0);
        assert!(!w.enabled());
        assert!(w.speed_mps.abs() < 0.01, "{w:?}");
        assert!((w.angle_rad - target).abs() < 1e-3, "held at {w:?}");

        // Re-armed and driving, then the commands stop: stale -> halt.
        let k = cmd(4, now, target, 0.5);
        run(&mut bus, &mut node, &mut now, 200, Some(&k), &armed(), true);
        assert!(node.wheel(1).enabled());
        run(
            &mut bus,
            &mut node,
            &mut now,
            400,
            Some(&k),
            &armed(),
            false,
        );
        assert!(!node.wheel(1).enabled());
        assert!(!bus.commanding());

        // Shutdown: halted.
        bus.begin_shutdown(now);
        run(&mut bus, &mut node, &mut now, 50, Some(&k), &armed(), true);
        assert!(!node.wheel(2).enabled());
    }

    #[test]
    fn first_status_waits_for_every_wheel_or_the_feedback_timeout() {
        let c = cfg();
        let mut bus = SteerBus::new(&c, 1.0);
        let mut node = SteerNode::new(SteerParams::default());
        let mut out = Vec::new();
        node.on_bytes(b"S6\rO\r", 0, &mut out);
        let mut now = 1000 * MS;
        // Nothing reported yet: a status now would call four working wheels offline.
        assert!(!bus.status_due(now));
        run(
            &mut bus,
            &mut node,
            &mut now,
            200,
            None,
            &SafetyState::default(),
            false,
        );
        assert!(bus.status_due(now), "every wheel reported");
        let st = bus.status(now);
        assert!(st.wheels.iter().all(|f| f.online == 1), "{st:?}");
        assert!(
            bus.status_due(now + 10 * MS),
            "publishes every period from then on"
        );

        // A wheel that never reports: the status is held only until the timeout, then
        // it is reported offline (a dead node still stops the machine).
        let mut bus = SteerBus::new(&c, 1.0);
        let t0 = 5000 * MS;
        assert!(!bus.status_due(t0));
        let mut dec = super::super::slcan::Decoder::new();
        let mut node = SteerNode::new(SteerParams::default());
        node.on_bytes(b"S6\rO\r", 0, &mut out);
        // NMT start and the command set go out, the nodes answer
        let mut frames =
            [CanFrame::data_frame(super::super::can::CanId::Standard(0), &[]).unwrap(); 9];
        let mut line = [0u8; super::super::slcan::MAX_LINE];
        bus.set_inputs(None, &SafetyState::default(), t0);
        let n = bus.frames_due(t0, &mut frames);
        for f in &frames[..n] {
            let k = super::super::slcan::encode_frame(f, &mut line);
            node.on_bytes(&line[..k], t0 / 1000, &mut out);
        }
        out.clear();
        for ms in 0..50 {
            node.step(t0 / 1000 + ms * 1000, &mut out);
        }
        // feedback of wheel 0 only
        for &b in &out {
            if let Some(Ok(super::super::slcan::Event::Frame(f))) = dec.push(b)
                && matches!(
                    bus.map.decode_feedback(&f),
                    Some(Feedback::Position { wheel: 0, .. })
                        | Some(Feedback::Velocity { wheel: 0, .. })
                )
            {
                bus.on_frame(&f, t0);
            }
        }
        let fb = c.feedback_timeout_ms * MS;
        assert!(
            !bus.status_due(t0 + fb - MS),
            "three wheels silent, within the timeout"
        );
        assert!(bus.status_due(t0 + fb));
        let st = bus.status(t0 + fb);
        assert_eq!(st.wheels[0].online, 1);
        assert!(st.wheels[1..].iter().all(|f| f.online == 0), "{st:?}");
    }

    /// Before the first arm the hold target is the angle each wheel reports (5 deg
    /// here), not 0: the first held command set never turns a wheel; before a wheel
    /// reported, no target goes to it at all.
    #[test]
    fn hold_target_follows_the_reported_angles_before_the_first_arm() {
        let c = cfg();
        let mut bus = SteerBus::new(&c, 1.0);
        let mut node = SteerNode::new(SteerParams::default());
        let mut out = Vec::new();
        node.on_bytes(b"S6\rO\r", 0, &mut out);
        let five = 5f32.to_radians();
        for w in 0..MAX_WHEELS {
            node.set_actual(w, five, 0.0);
        }
        let mut now = 1000 * MS;
        // Before any feedback: NMT start only, no RPDO (nothing to hold yet).
        let mut frames =
            [CanFrame::data_frame(super::super::can::CanId::Standard(0), &[]).unwrap(); 9];
        bus.set_inputs(None, &SafetyState::default(), now);
        assert_eq!(bus.frames_due(now, &mut frames), 1, "NMT start alone");
        let mut line = [0u8; super::super::slcan::MAX_LINE];
        let k = super::super::slcan::encode_frame(&frames[0], &mut line);
        node.on_bytes(&line[..k], now / 1000, &mut out);
        run(
            &mut bus,
            &mut node,
            &mut now,
            500,
            None,
            &SafetyState::default(),
            false,
        );
        for w in 0..MAX_WHEELS {
            let st = node.wheel(w);
            assert!(
                (st.target_angle_rad - five).abs() < 1e-3,
                "wheel {w} held at {} deg, reported 5 deg",
                st.target_angle_rad.to_degrees()
            );
        }
        // Armed and driving to 10 deg, then stopped: held where it is then.
        let k = cmd(1, now, 10f32.to_radians(), 0.3);
        run(
            &mut bus,
            &mut node,
            &mut now,
            1000,
            Some(&k),
            &armed(),
            true,
        );
        run(
            &mut bus,
            &mut node,
            &mut now,
            300,
            Some(&k),
            &SafetyState::default(),
            true,
        );
        let held = node.wheel(0).target_angle_rad;
        assert!(
            (held - 10f32.to_radians()).abs() < 1e-2,
            "{}",
            held.to_degrees()
        );
    }

    #[test]
    fn the_age_check_drives_a_command_just_inside_the_budget_and_holds_one_just_outside() {
        let c = cfg();
        assert_eq!((c.budget_ms, c.write_ack_worst_ms), (440, 20));
        let mut bus = SteerBus::new(&c, 1.0);
        // slcan at 115200 baud: 9 lines of 22 characters, 17.2 ms < 20 ms
        assert_eq!(bus.write_ack_worst_ns(), 20 * MS);
        let mut out =
            [CanFrame::data_frame(super::super::can::CanId::Standard(0), &[]).unwrap(); 9];
        let m = c.map;
        let drive = |i| {
            (
                m.position_command(i, CW_ENABLE_OPERATION, 0.1).unwrap(),
                m.velocity_command(i, CW_ENABLE_OPERATION, 0.5).unwrap(),
            )
        };
        let halt = |i| {
            (
                m.position_command(i, CW_ENABLE_OPERATION | CW_HALT, 0.1)
                    .unwrap(),
                m.velocity_command(i, CW_ENABLE_OPERATION | CW_HALT, 0.0)
                    .unwrap(),
            )
        };
        let mut now = 10_000 * MS;
        // just inside: 419 ms old (+ 20 <= 440)
        let mut k = cmd(1, now, 0.1, 0.5);
        k.source_mono_ns = now - 419 * MS;
        bus.set_inputs(Some(&k), &armed(), now);
        let n = bus.frames_due(now, &mut out);
        for i in 0..MAX_WHEELS {
            let (p, v) = drive(i);
            assert!(
                out[..n].contains(&p) && out[..n].contains(&v),
                "wheel {i} driven"
            );
        }
        bus.frames_sent(now);
        let st = bus.status(now);
        assert!(st.wheels.iter().all(|w| w.acked_run == 1));
        assert_eq!((st.late_setpoints, st.late_acks), (0, 0));
        assert!(!bus.late_recently(now));

        // just outside: 421 ms old: every wheel halts and holds (the SafeStopped set)
        now += 30 * MS;
        let mut k = cmd(2, now, 0.1, 0.5);
        k.source_mono_ns = now - 421 * MS;
        bus.set_inputs(Some(&k), &armed(), now);
        let n = bus.frames_due(now, &mut out);
        for i in 0..MAX_WHEELS {
            let (p, v) = halt(i);
            assert!(
                out[..n].contains(&p) && out[..n].contains(&v),
                "wheel {i} held"
            );
            let (p, _) = drive(i);
            assert!(!out[..n].contains(&p));
        }
        bus.frames_sent(now);
        let st = bus.status(now);
        assert!(st.wheels.iter().all(|w| w.acked_run == 0));
        assert_eq!(st.wheels[0].acked_source_mono_ns, k.source_mono_ns);
        assert_eq!((st.late_setpoints, st.late_acks), (1, 0));
        assert!(bus.late_recently(now));
        // re-sent every period while it stays the command: held, counted once
        now += 30 * MS;
        bus.set_inputs(Some(&k), &armed(), now);
        let n = bus.frames_due(now, &mut out);
        assert!(out[..n].contains(&halt(0).0));
        assert_eq!(bus.late_setpoints, 1);
        // a fresh command drives again
        let mut k = cmd(3, now, 0.1, 0.5);
        k.source_mono_ns = now - 5 * MS;
        bus.set_inputs(Some(&k), &armed(), now);
        let n = bus.frames_due(now, &mut out);
        assert!(out[..n].contains(&drive(0).0));
        // handed over only 500 ms after its epoch (a stalled adapter): a late ack
        bus.frames_sent(now + 495 * MS);
        assert_eq!(bus.status(now).late_acks, 1);
        assert_eq!(bus.late_setpoints, 1);
        // the stall is now the measured worst case
        assert!(bus.write_ack_worst_ns() >= 495 * MS);
    }

    #[test]
    fn steering_budget_keys_are_validated_naming_the_key() {
        let base = "bus = \"can0\"\n[can]\nkind = \"slcan\"\npath = \"x\"\n";
        let bad = |keys: &str| {
            RawSteerConfig::parse(&format!("{keys}\n{base}"))
                .unwrap()
                .validate()
                .unwrap_err()
        };
        let e = bad("budget_ms = 5");
        assert_eq!(e.field, "budget_ms");
        assert!(e.message.contains("20..=10000"), "{e}");
        let e = bad("budget_ms = 100\nwrite_ack_worst_ms = 100");
        assert_eq!(e.field, "write_ack_worst_ms");
        assert!(e.message.contains("1..=99"), "{e}");
        let ok =
            RawSteerConfig::parse(&format!("budget_ms = 200\nwrite_ack_worst_ms = 30\n{base}"))
                .unwrap()
                .validate()
                .unwrap();
        assert_eq!((ok.budget_ms, ok.write_ack_worst_ms), (200, 30));
    }
}
