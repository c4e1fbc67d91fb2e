//! The RTK bridge's logic without its IPC: configuration, the read loop over a
//! [`Link`], decoding, epoch merging, link supervision and wire-error counters.
//! The `rtk-bridge` binary adds the iceoryx2 publishers around it.
//!
//! Receive times are CLOCK_MONOTONIC nanoseconds taken right after the read
//! that returned a message's last byte.

use std::time::Duration;

use fieldctl_ipc::time::monotonic_ns;
use fieldctl_ipc::{FixQuality as IpcFix, ReceiverTimeBase, RtkSample};
use serde::Deserialize;

use super::epoch::{Epoch, EpochMerger, MergeConfig, kinds};
use super::plausible::{PlausibilityConfig, RawPlausibility};
use super::stream::Decoder;
use super::{DecodeError, FixQuality};
use crate::config::range_u64;
use crate::transport::{Link, RawTransport, ReadOutcome, TransportError, TransportSpec};

/// `rtk-bridge` configuration as written (TOML). Durations are machine time
/// (divided by the time scale K to get wall time) unless the key says `wall`.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RawBridgeConfig {
    /// Machine-instance prefix of the iceoryx2 service names (`--instance` overrides).
    #[serde(default)]
    pub instance: Option<String>,
    /// Tower index on the machine (0 = main tower), carried in every sample.
    pub tower_id: u8,
    /// Receiver index within the bridge, carried in every sample (default 0).
    #[serde(default)]
    pub receiver_id: Option<u8>,
    /// Receiver segment of the output service `rtk/<receiver>` (default `tower<tower_id>`).
    #[serde(default)]
    pub receiver: Option<String>,
    /// Process id in the heartbeat service `hb/rtk-bridge/<id>` (default = receiver).
    #[serde(default)]
    pub id: Option<String>,
    /// Time scale K >= 1 (`--time-scale` overrides; default 1 = real hardware).
    #[serde(default)]
    pub time_scale: Option<f64>,
    #[serde(rename = "gnss")]
    pub gnss: RawReceiver,
    pub transport: RawTransport,
    #[serde(default)]
    pub timing: RawTiming,
    #[serde(default)]
    pub clock: RawClock,
    /// What a solution must satisfy to be published (docs/configuration.md,
    /// "Plausibility").
    #[serde(default)]
    pub plausibility: RawPlausibility,
    /// Health from delivery (docs/configuration.md, rtk-bridge `[health]`).
    #[serde(default)]
    pub health: RawHealth,
}

/// `[health]`: what share of the receiver's messages the bridge must deliver.
#[derive(Debug, Clone, Copy, Default, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RawHealth {
    /// Dropped share over the 5 s window above which the heartbeat says
    /// `DROPPING_INPUT | DEGRADED`, percent.
    pub max_drop_pct: Option<f64>,
    /// Delivered share below which the input counts as stale for the safety chain
    /// (heartbeat `STALE_INPUT`; the supervisor stops on it), percent.
    pub min_delivery_pct: Option<f64>,
}

/// Validated `[health]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HealthConfig {
    /// Dropped share that degrades, 0..1.
    pub max_drop: f64,
    /// Delivered share below which the input is stale, 0..1.
    pub min_delivery: f64,
}

impl Default for HealthConfig {
    fn default() -> Self {
        Self {
            max_drop: 0.05,
            min_delivery: 0.8,
        }
    }
}

impl RawHealth {
    pub fn validate(&self) -> Result<HealthConfig, ConfigError> {
        let pct = |name: &'static str, v: Option<f64>, default: f64, lo: f64, hi: f64| {
            let v = v.unwrap_or(default);
            if v.is_finite() && (lo..=hi).contains(&v) {
                Ok(v / 100.0)
            } else {
                Err(field(
                    name,
                    format!("{v} % is out of range, allowed {lo}..={hi} %"),
                ))
            }
        };
        let max_drop = pct("health.max_drop_pct", self.max_drop_pct, 5.0, 0.1, 50.0)?;
        let min_delivery = pct(
            "health.min_delivery_pct",
            self.min_delivery_pct,
            80.0,
            0.0,
            99.9,
        )?;
        if 1.0 - min_delivery < max_drop {
            return Err(field(
                "health.min_delivery_pct",
                format!(
                    "{} % delivered is above 100 % - health.max_drop_pct ({} %): the input would be stale before the bridge says it drops",
                    min_delivery * 100.0,
                    max_drop * 100.0
                ),
            ));
        }
        Ok(HealthConfig {
            max_drop,
            min_delivery,
        })
    }
}

/// How solution times are placed on the host clock (docs/deployment.md, "Clock
/// discipline").
#[derive(Debug, Clone, Default, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RawClock {
    /// `"host-utc"` (default: the host clock is disciplined to GNSS time),
    /// `"sim-field"` (the simulated field's clock file) or `"arrival"` (no usable
    /// receiver time: arrival minus `assumed_link_delay_ms`).
    pub source: Option<String>,
    /// `sim-field`: the field's clock file (`--sim-clock` overrides).
    pub file: Option<std::path::PathBuf>,
    /// `arrival`: worst-case delay from measurement to arrival (machine ms).
    pub assumed_link_delay_ms: Option<u64>,
    /// The clock-discipline tolerance (machine ms, default 44 = the 440 ms budget / 10,
    /// the limit `fieldctl check-host` verifies the host clock against): the largest
    /// lead of a solution time over the host clock still accepted.
    pub max_lead_ms: Option<u64>,
    /// Deprecated alias of `max_lead_ms` (same meaning, same range).
    pub max_ahead_ms: Option<u64>,
}

/// Validated [`RawClock`].
#[derive(Debug, Clone, PartialEq)]
pub enum ClockSpec {
    HostUtc,
    SimField {
        file: std::path::PathBuf,
    },
    /// Delay in wall time.
    Arrival {
        assumed_delay: Duration,
    },
}

/// What the receiver sends.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RawReceiver {
    /// Messages the receiver is configured to send every epoch, e.g.
    /// `["gga", "hdt"]`, `["gga", "uniheadinga"]`, `["nav-pvt", "nav-relposned"]`.
    pub messages: Vec<String>,
    /// GPS - UTC leap seconds until the receiver reports them (default 18).
    #[serde(default)]
    pub leap_seconds: Option<u8>,
    /// Whether an RTK-float heading counts as valid (default false: fixed only).
    #[serde(default)]
    pub heading_accept_float: Option<bool>,
}

#[derive(Debug, Clone, Default, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RawTiming {
    /// Emit an incomplete epoch this long after its first message (machine ms).
    pub epoch_wait_ms: Option<u64>,
    /// The link counts as down after this long without a byte (machine ms).
    pub link_timeout_ms: Option<u64>,
    /// Reopen a lost serial port this often (wall ms).
    pub reopen_wall_ms: Option<u64>,
    /// Heartbeat period (wall ms).
    pub heartbeat_wall_ms: Option<u64>,
}

/// A configuration the bridge refuses: a value out of range (the bridges' one
/// error shape, [`crate::config::ConfigError`], naming the dotted key), a bad
/// transport section, or TOML that does not parse.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    #[error(transparent)]
    Field(#[from] crate::config::ConfigError),
    #[error(transparent)]
    Transport(#[from] crate::transport::TransportConfigError),
    #[error("cannot parse config: {0}")]
    Parse(String),
}

fn field(field: &'static str, message: impl Into<String>) -> ConfigError {
    ConfigError::Field(crate::config::ConfigError::new(field, message))
}

/// Validated bridge configuration.
#[derive(Debug, Clone, PartialEq)]
pub struct BridgeConfig {
    pub instance: String,
    pub tower_id: u8,
    pub receiver_id: u8,
    pub receiver: String,
    pub id: String,
    pub time_scale: f64,
    pub heading_accept_float: bool,
    pub transport: TransportSpec,
    /// Merger windows already in wall time.
    pub merge: MergeConfig,
    /// Wall time.
    pub link_timeout: Duration,
    pub reopen: Duration,
    pub heartbeat: Duration,
    pub clock: ClockSpec,
    /// `clock.max_lead_ms`, the clock-discipline tolerance; machine time (the
    /// sim-field relation scales it by itself).
    pub clock_max_ahead: Duration,
    pub plausibility: PlausibilityConfig,
    pub health: HealthConfig,
}

/// Names accepted in `gnss.messages` and the kind bit each sets.
pub const MESSAGE_NAMES: [(&str, u16); 12] = [
    ("gga", kinds::GGA),
    ("rmc", kinds::RMC),
    ("vtg", kinds::VTG),
    ("hdt", kinds::HDT),
    ("gst", kinds::GST),
    ("hpr", kinds::HPR),
    ("tra", kinds::HPR),
    ("headinga", kinds::HEADING_LOG),
    ("uniheadinga", kinds::HEADING_LOG),
    ("dualantennaheadinga", kinds::HEADING_LOG),
    ("nav-pvt", kinds::NAV_PVT),
    ("nav-relposned", kinds::RELPOSNED),
];

/// Same rule as the ipc name segments: 1..=32 of `[a-z0-9_-]`, first `[a-z0-9]`.
fn valid_name(s: &str) -> bool {
    !s.is_empty()
        && s.len() <= 32
        && s.as_bytes()[0].is_ascii_alphanumeric()
        && s.bytes()
            .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'-' || b == b'_')
}

fn ms(
    name: &'static str,
    v: Option<u64>,
    default: u64,
    lo: u64,
    hi: u64,
) -> Result<Duration, ConfigError> {
    let v = crate::config::range_u64_unit(name, v, default, lo, hi, "ms")?;
    Ok(Duration::from_millis(v))
}

/// Smallest wall-clock epoch wait, whatever the time scale.
pub const MIN_EPOCH_WAIT_WALL: Duration = Duration::from_millis(2);
/// Smallest wall-clock link timeout, whatever the time scale.
pub const MIN_LINK_TIMEOUT_WALL: Duration = Duration::from_millis(50);

/// Largest time scale accepted (the one range, [`fieldctl_app::TimeScale`]).
pub const MAX_TIME_SCALE: f64 = fieldctl_app::TimeScale::MAX;
/// Most towers of one machine (`ipc::MAX_TOWERS`).
pub const MAX_TOWERS: u8 = 8;

/// Command-line values that override the file.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Overrides {
    pub instance: Option<String>,
    pub time_scale: Option<f64>,
    /// `--sim-clock`: the simulated field's clock file.
    pub sim_clock: Option<std::path::PathBuf>,
    /// `--addr`: the address a `tcp-client` transport dials (the supervisor passes the
    /// simulated field's OS-chosen port this way).
    pub addr: Option<String>,
}

impl RawBridgeConfig {
    pub fn from_toml(text: &str) -> Result<Self, ConfigError> {
        toml::from_str(text).map_err(|e| ConfigError::Parse(e.to_string()))
    }

    pub fn validate(&self, ov: &Overrides) -> Result<BridgeConfig, ConfigError> {
        let (instance, receiver, id) = self.names(ov)?;
        let k = ov.time_scale.or(self.time_scale).unwrap_or(1.0);
        crate::config::validate_time_scale("time_scale", k)?;
        let expected = self.expected_messages()?;
        let leap = range_u64(
            "gnss.leap_seconds",
            self.gnss.leap_seconds.map(u64::from),
            18,
            0,
            60,
        )? as u8;
        let wall = |d: Duration| Duration::from_secs_f64(d.as_secs_f64() / k);
        // At large K the scaled windows would drop below what a loaded host can
        // schedule; the floors keep an epoch's sentences together and a busy
        // reader from declaring the link dead.
        let wait = MIN_EPOCH_WAIT_WALL.max(wall(ms(
            "timing.epoch_wait_ms",
            self.timing.epoch_wait_ms,
            60,
            5,
            1000,
        )?));
        let link_timeout = MIN_LINK_TIMEOUT_WALL.max(wall(ms(
            "timing.link_timeout_ms",
            self.timing.link_timeout_ms,
            1000,
            100,
            60_000,
        )?));
        let reopen = ms(
            "timing.reopen_wall_ms",
            self.timing.reopen_wall_ms,
            200,
            10,
            10_000,
        )?;
        let heartbeat = ms(
            "timing.heartbeat_wall_ms",
            self.timing.heartbeat_wall_ms,
            50,
            10,
            100,
        )?;
        let clock = self.clock_spec(ov, k)?;
        let clock_max_ahead = self.clock_max_lead()?;
        let plausibility = self
            .plausibility
            .validate(k)
            .map_err(|e| field(e.field, e.message))?;
        let health = self.health.validate()?;
        Ok(BridgeConfig {
            health,
            plausibility,
            clock,
            clock_max_ahead,
            instance,
            tower_id: self.tower_id,
            receiver_id: self.receiver_id.unwrap_or(0),
            receiver,
            id,
            time_scale: k,
            heading_accept_float: self.gnss.heading_accept_float.unwrap_or(false),
            transport: self.transport_with(ov)?.validate()?,
            merge: MergeConfig {
                expected,
                max_wait_ns: wait.as_nanos() as u64,
                keyless_window_ns: wait.as_nanos() as u64,
                default_leap_seconds: leap,
            },
            link_timeout,
            reopen,
            heartbeat,
        })
    }

    /// The transport section with `--addr` applied (a `tcp-client` only).
    fn transport_with(&self, ov: &Overrides) -> Result<RawTransport, ConfigError> {
        let Some(a) = &ov.addr else {
            return Ok(self.transport.clone());
        };
        match &self.transport {
            RawTransport::TcpClient {
                connect_timeout_ms,
                backoff_initial_ms,
                backoff_max_ms,
                ..
            } => Ok(RawTransport::TcpClient {
                addr: a.clone(),
                connect_timeout_ms: *connect_timeout_ms,
                backoff_initial_ms: *backoff_initial_ms,
                backoff_max_ms: *backoff_max_ms,
            }),
            _ => Err(field(
                "transport.kind",
                "--addr is given, but the transport is not \"tcp-client\" (it dials nothing)",
            )),
        }
    }

    /// Instance (command line over file), receiver (default `tower<N>`) and process
    /// id (default the receiver), each a valid name; and the tower id in range.
    fn names(&self, ov: &Overrides) -> Result<(String, String, String), ConfigError> {
        let instance = ov
            .instance
            .clone()
            .or_else(|| self.instance.clone())
            .ok_or_else(|| field("instance", "missing: set it in the file or pass --instance"))?;
        if !valid_name(&instance) {
            return Err(field(
                "instance",
                format!("{instance:?}: 1..=32 characters of a-z, 0-9, '-' or '_'"),
            ));
        }
        if self.tower_id >= MAX_TOWERS {
            return Err(field(
                "tower_id",
                format!(
                    "{} is out of range, allowed 0..={}",
                    self.tower_id,
                    MAX_TOWERS - 1
                ),
            ));
        }
        let receiver = self
            .receiver
            .clone()
            .unwrap_or_else(|| format!("tower{}", self.tower_id));
        if !valid_name(&receiver) {
            return Err(field(
                "receiver",
                format!("{receiver:?}: 1..=32 characters of a-z, 0-9, '-' or '_'"),
            ));
        }
        let id = self.id.clone().unwrap_or_else(|| receiver.clone());
        if !valid_name(&id) {
            return Err(field(
                "id",
                format!("{id:?}: 1..=32 characters of a-z, 0-9, '-' or '_'"),
            ));
        }
        Ok((instance, receiver, id))
    }

    /// The kinds bits of `gnss.messages`; a position message is required.
    fn expected_messages(&self) -> Result<u16, ConfigError> {
        let mut expected = 0u16;
        for m in &self.gnss.messages {
            let bit = MESSAGE_NAMES
                .iter()
                .find(|(n, _)| n == m)
                .map(|&(_, b)| b)
                .ok_or_else(|| {
                    let names: Vec<_> = MESSAGE_NAMES.iter().map(|(n, _)| *n).collect();
                    field(
                        "gnss.messages",
                        format!("unknown message {m:?}, allowed {names:?}"),
                    )
                })?;
            expected |= bit;
        }
        if expected & (kinds::GGA | kinds::NAV_PVT) == 0 {
            return Err(field(
                "gnss.messages",
                "must include a position message (\"gga\" or \"nav-pvt\")",
            ));
        }
        Ok(expected)
    }

    /// `clock.max_lead_ms` (or its deprecated alias `max_ahead_ms`): the
    /// clock-discipline tolerance, checked against the budget.
    fn clock_max_lead(&self) -> Result<Duration, ConfigError> {
        use fieldctl_app::clock_discipline as cd;
        let (name, v) = match (self.clock.max_lead_ms, self.clock.max_ahead_ms) {
            (Some(_), Some(_)) => {
                return Err(field(
                    "clock.max_ahead_ms",
                    "deprecated alias of clock.max_lead_ms: set only clock.max_lead_ms",
                ));
            }
            (None, Some(v)) => ("clock.max_ahead_ms", Some(v)),
            (v, None) => ("clock.max_lead_ms", v),
        };
        let v = v.unwrap_or(cd::DEFAULT_MAX_LEAD_MS);
        if !(cd::MIN_LEAD_MS..=cd::MAX_LEAD_LIMIT_MS).contains(&v) {
            return Err(field(
                name,
                format!(
                    "{v} ms is out of range, allowed {} ..= {} ms (below a quarter of the \
                     {} ms budget; the clock discipline fieldctl check-host verifies \
                     is {} ms)",
                    cd::MIN_LEAD_MS,
                    cd::MAX_LEAD_LIMIT_MS,
                    cd::BUDGET_MS,
                    cd::DEFAULT_MAX_LEAD_MS
                ),
            ));
        }
        Ok(Duration::from_millis(v))
    }

    /// The `[clock]` section: where the solutions' UTC comes from.
    fn clock_spec(&self, ov: &Overrides, k: f64) -> Result<ClockSpec, ConfigError> {
        let wall = |d: Duration| Duration::from_secs_f64(d.as_secs_f64() / k);
        let clock = match self.clock.source.as_deref().unwrap_or("host-utc") {
            "host-utc" => {
                if k != 1.0 {
                    return Err(field(
                        "clock.source",
                        format!(
                            "\"host-utc\" needs time_scale 1 (K = {k}: a time-scaled field \
                             runs its own clock, use \"sim-field\")"
                        ),
                    ));
                }
                ClockSpec::HostUtc
            }
            "sim-field" => ClockSpec::SimField {
                file: ov
                    .sim_clock
                    .clone()
                    .or_else(|| self.clock.file.clone())
                    .ok_or_else(|| {
                        field(
                            "clock.file",
                            "missing: \"sim-field\" needs the field's clock file \
                             (set it or pass --sim-clock)",
                        )
                    })?,
            },
            "arrival" => {
                let d = self.clock.assumed_link_delay_ms.ok_or_else(|| {
                    field(
                        "clock.assumed_link_delay_ms",
                        "missing: \"arrival\" needs the worst-case link delay",
                    )
                })?;
                ClockSpec::Arrival {
                    assumed_delay: wall(ms("clock.assumed_link_delay_ms", Some(d), 0, 0, 10_000)?),
                }
            }
            other => {
                return Err(field(
                    "clock.source",
                    format!(
                        "unknown source {other:?}, allowed \"host-utc\", \"sim-field\", \"arrival\""
                    ),
                ));
            }
        };
        Ok(clock)
    }
}

/// Wire and link counters, exposed in the heartbeat and the status line.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct WireCounters {
    pub frames: u64,
    pub epochs: u64,
    pub bad_checksum: u64,
    pub truncated: u64,
    pub too_long: u64,
    pub bad_field: u64,
    pub garbage_bytes: u64,
    pub late_messages: u64,
    pub link_losses: u64,
    pub bytes: u64,
}

impl WireCounters {
    /// Sum of every wire error (for a single "errors" figure).
    pub fn errors(&self) -> u64 {
        self.bad_checksum + self.truncated + self.too_long + self.bad_field
    }
}

fn count(c: &mut WireCounters, e: &DecodeError) {
    match e {
        DecodeError::BadChecksum { .. }
        | DecodeError::MissingChecksum { .. }
        | DecodeError::MalformedChecksum { .. } => c.bad_checksum += 1,
        DecodeError::Truncated { .. } => c.truncated += 1,
        DecodeError::TooLong { .. } | DecodeError::UbxLengthTooLarge { .. } => c.too_long += 1,
        DecodeError::BadField { .. } | DecodeError::BadLength { .. } => c.bad_field += 1,
        // Counted from the decoder's byte counter.
        DecodeError::Garbage { .. } => {}
    }
}

/// What happened during one [`RtkBridgeCore::poll`].
// Handed to the callback on the stack and never stored in a collection, so the
// size difference costs nothing; boxing would allocate once per epoch.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum BridgeEvent {
    Epoch(Epoch),
    /// First bytes after start or after a loss.
    LinkUp,
    /// The peer closed, or nothing arrived for `link_timeout`.
    LinkDown(LinkDownReason),
    /// A wire error (already counted).
    WireError(DecodeError),
}

/// What the caller did with a [`BridgeEvent::Epoch`]: a refused epoch (clock,
/// plausibility) must not become the merger's "latest" (docs in [`super::epoch`]).
/// Other events' answers are ignored.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    Published,
    Refused,
}

/// Hands one merged epoch to `emit` and tells the merger the verdict.
fn emit_epoch(
    merger: &mut EpochMerger,
    counters: &mut WireCounters,
    e: Epoch,
    emit: &mut dyn FnMut(BridgeEvent) -> Verdict,
) {
    counters.epochs += 1;
    match emit(BridgeEvent::Epoch(e)) {
        Verdict::Published => merger.accepted(&e),
        Verdict::Refused => merger.refused(&e),
    }
}

/// Decodes `bytes` (received at `now`), merges the messages and hands every epoch
/// and wire error to `emit`: the core's read path, sans-IO.
pub fn feed_bytes(
    decoder: &mut Decoder,
    merger: &mut EpochMerger,
    counters: &mut WireCounters,
    bytes: &[u8],
    now: u64,
    emit: &mut dyn FnMut(BridgeEvent) -> Verdict,
) {
    for ev in decoder.feed(bytes) {
        match ev {
            Ok(msg) => {
                for e in merger.push(&msg, now).into_iter().flatten() {
                    emit_epoch(merger, counters, e, emit);
                }
            }
            Err(e) => {
                count(counters, &e);
                emit(BridgeEvent::WireError(e));
            }
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LinkDownReason {
    Closed,
    Silent,
}

/// Bridge state over one link. A serial port that hangs up (USB unplugged, the
/// emulator's pty closed) is dropped and reopened every `reopen` until it is back;
/// TCP links reconnect by themselves (see [`crate::transport`]).
pub struct RtkBridgeCore {
    spec: TransportSpec,
    link: Option<Box<dyn Link>>,
    decoder: Decoder,
    merger: EpochMerger,
    counters: WireCounters,
    link_timeout_ns: u64,
    reopen: Duration,
    next_open_ns: u64,
    open_failures: u64,
    up: bool,
    last_byte_ns: Option<u64>,
    /// Last byte or (re)open, whichever is later: a serial port silent this long
    /// is reopened.
    last_activity_ns: u64,
    buf: [u8; 1024],
}

impl RtkBridgeCore {
    /// Opens the link now if it can; a device that is not there yet is retried
    /// by [`Self::poll`], so a bridge started before its receiver is not an error.
    pub fn new(cfg: &BridgeConfig) -> Self {
        let mut core = Self::new_unopened(cfg);
        let _ = core.ensure_open(monotonic_ns());
        core
    }

    /// Wraps an already open link (tests, or a caller that opens links itself).
    pub fn with_link(link: Box<dyn Link>, cfg: &BridgeConfig) -> Self {
        let mut core = Self::new_unopened(cfg);
        core.link = Some(link);
        core.last_activity_ns = monotonic_ns();
        core
    }

    fn new_unopened(cfg: &BridgeConfig) -> Self {
        Self {
            spec: cfg.transport.clone(),
            link: None,
            decoder: Decoder::new(),
            merger: EpochMerger::new(cfg.merge),
            counters: WireCounters::default(),
            link_timeout_ns: cfg.link_timeout.as_nanos() as u64,
            reopen: cfg.reopen,
            next_open_ns: 0,
            open_failures: 0,
            up: false,
            last_byte_ns: None,
            last_activity_ns: 0,
            buf: [0; 1024],
        }
    }

    pub fn counters(&self) -> WireCounters {
        self.counters
    }
    /// Bytes arrived recently (within the link timeout).
    pub fn link_up(&self) -> bool {
        self.up
    }
    /// Failed attempts to open the device since the last success.
    pub fn open_failures(&self) -> u64 {
        self.open_failures
    }
    /// Connection counters of a managed TCP link (peers accepted, refused, taken
    /// over); `None` for a serial port or while no link is open.
    pub fn link_stats(&self) -> Option<crate::transport::LinkStats> {
        self.link.as_ref().and_then(|l| l.link_stats())
    }
    pub fn describe_link(&self) -> String {
        match &self.link {
            Some(l) => l.describe(),
            None => format!("{:?} (not open)", self.spec),
        }
    }

    fn ensure_open(&mut self, now: u64) -> Result<(), TransportError> {
        if self.link.is_some() || now < self.next_open_ns {
            return Ok(());
        }
        match crate::transport::open(&self.spec) {
            Ok(l) => {
                tracing::info!(link = %l.describe(), "receiver link open");
                self.link = Some(l);
                self.open_failures = 0;
                self.last_activity_ns = now;
                Ok(())
            }
            Err(e) => {
                self.open_failures += 1;
                self.next_open_ns = now + self.reopen.as_nanos() as u64;
                Err(e)
            }
        }
    }

    fn go_down(&mut self, reason: LinkDownReason, emit: &mut dyn FnMut(BridgeEvent) -> Verdict) {
        if !self.up {
            return;
        }
        self.up = false;
        self.counters.link_losses += 1;
        if let Some(e) = self.decoder.reset() {
            count(&mut self.counters, &e);
            emit(BridgeEvent::WireError(e));
        }
        if let Some(e) = self.merger.poll(u64::MAX) {
            emit_epoch(&mut self.merger, &mut self.counters, e, emit);
        }
        self.merger.reset();
        emit(BridgeEvent::LinkDown(reason));
    }

    /// Reads for at most `timeout`, handles whatever arrived, and reports events
    /// through `emit`. Transport errors are returned after the link state is
    /// updated (a failing serial port is closed and will be reopened), so the
    /// caller only logs them.
    pub fn poll(
        &mut self,
        timeout: Duration,
        emit: &mut dyn FnMut(BridgeEvent) -> Verdict,
    ) -> Result<(), TransportError> {
        let opened = self.ensure_open(monotonic_ns());
        let Some(link) = self.link.as_mut() else {
            std::thread::sleep(timeout);
            self.finish_poll(monotonic_ns(), emit);
            return opened;
        };
        let r = link.read_timeout(&mut self.buf, timeout);
        let now = monotonic_ns();
        let r = match r {
            Ok(r) => r,
            Err(e) => {
                // A device error (EIO on an unplugged adapter): treat as closed.
                self.drop_if_plain();
                self.go_down(LinkDownReason::Closed, emit);
                self.finish_poll(now, emit);
                return Err(e);
            }
        };
        match r {
            ReadOutcome::Data(n) => {
                self.counters.bytes += n as u64;
                self.last_byte_ns = Some(now);
                self.last_activity_ns = now;
                if !self.up {
                    self.up = true;
                    emit(BridgeEvent::LinkUp);
                }
                let Self {
                    decoder,
                    merger,
                    buf,
                    counters,
                    ..
                } = self;
                feed_bytes(decoder, merger, counters, &buf[..n], now, emit);
            }
            ReadOutcome::Closed => {
                self.drop_if_plain();
                self.go_down(LinkDownReason::Closed, emit);
                if self.link.is_none() {
                    // Do not spin on a port that hung up: wait out the rest.
                    self.next_open_ns = now + self.reopen.as_nanos() as u64;
                }
            }
            ReadOutcome::Timeout => {
                if self.up
                    && self
                        .last_byte_ns
                        .is_some_and(|t| now.saturating_sub(t) > self.link_timeout_ns)
                {
                    self.go_down(LinkDownReason::Silent, emit);
                }
                // A serial path can be re-pointed (a pty symlink after an emulator
                // restart, a USB adapter re-enumerated) while the old device stays
                // open but dead: reopen a port that has been silent too long.
                if matches!(self.spec, TransportSpec::Serial(_))
                    && now.saturating_sub(self.last_activity_ns) > self.link_timeout_ns
                    && self.link.take().is_some()
                {
                    tracing::warn!("serial port silent; reopening");
                }
            }
        }
        self.finish_poll(now, emit);
        Ok(())
    }

    /// Serial ports do not reconnect by themselves: close so the next poll reopens.
    fn drop_if_plain(&mut self) {
        if matches!(self.spec, TransportSpec::Serial(_)) && self.link.take().is_some() {
            tracing::warn!("serial port hung up; reopening");
        }
    }

    fn finish_poll(&mut self, now: u64, emit: &mut dyn FnMut(BridgeEvent) -> Verdict) {
        if let Some(e) = self.merger.poll(now) {
            emit_epoch(&mut self.merger, &mut self.counters, e, emit);
        }
        let ds = self.decoder.stats();
        self.counters.frames = ds.frames;
        self.counters.garbage_bytes = ds.garbage_bytes;
        self.counters.late_messages = self.merger.stats().late_messages;
    }
}

/// Turns merged epochs into [`RtkSample`]s: sequence numbers, fix quality
/// mapping, heading validity, and receiver time unwrapped across UTC midnight.
#[derive(Debug, Clone)]
pub struct SampleBuilder {
    tower_id: u8,
    receiver_id: u8,
    heading_accept_float: bool,
    seq: u64,
    day_offset_ms: u64,
    last_tod_ms: Option<u32>,
}

const DAY_MS: u64 = 86_400_000;

/// Receiver fix quality to the ipc code. PPS counts as an autonomous fix; manual
/// input and simulator mode are not fixes.
pub fn ipc_fix(q: FixQuality) -> IpcFix {
    match q {
        FixQuality::Autonomous | FixQuality::Pps => IpcFix::Gps,
        FixQuality::Differential => IpcFix::Dgps,
        FixQuality::RtkFixed => IpcFix::RtkFixed,
        FixQuality::RtkFloat => IpcFix::RtkFloat,
        FixQuality::DeadReckoning => IpcFix::DeadReckoning,
        FixQuality::NoFix | FixQuality::Manual | FixQuality::Simulation => IpcFix::None,
    }
}

impl SampleBuilder {
    pub fn new(cfg: &BridgeConfig) -> Self {
        Self {
            tower_id: cfg.tower_id,
            receiver_id: cfg.receiver_id,
            heading_accept_float: cfg.heading_accept_float,
            seq: 0,
            day_offset_ms: 0,
            last_tod_ms: None,
        }
    }

    /// Samples built so far.
    pub fn seq(&self) -> u64 {
        self.seq
    }

    /// One sample per epoch. An epoch without position gives a sample with fix
    /// `None` and NaN coordinates, so a lost fix is seen at once, not as staleness.
    /// `placed` is where [`super::clock::EpochClock`] put the solution.
    pub fn build(
        &mut self,
        e: &Epoch,
        placed: super::clock::Placed,
        source: fieldctl_ipc::EpochSource,
    ) -> RtkSample {
        self.seq += 1;
        let (time_ms, base) = match e.utc_ms_of_day {
            Some(tod) => {
                // A step back of more than half a day is midnight, not a glitch.
                if let Some(last) = self.last_tod_ms
                    && u64::from(last) > u64::from(tod) + DAY_MS / 2
                {
                    self.day_offset_ms += DAY_MS;
                }
                self.last_tod_ms = Some(tod);
                (
                    self.day_offset_ms + u64::from(tod),
                    ReceiverTimeBase::UtcTimeOfDayMs,
                )
            }
            None => (0, ReceiverTimeBase::None),
        };
        let mut s = RtkSample {
            seq: self.seq,
            epoch_mono_ns: placed.epoch_mono_ns,
            receive_mono_ns: e.last_rx_ns,
            publish_mono_ns: 0,
            receiver_time_ms: time_ms,
            lat_deg: f64::NAN,
            lon_deg: f64::NAN,
            height_m: f64::NAN,
            heading_deg: f64::NAN,
            hdop: f32::NAN,
            heading_std_deg: f32::NAN,
            tower_id: self.tower_id,
            receiver_id: self.receiver_id,
            fix_quality: IpcFix::None.code(),
            satellites: 0,
            heading_valid: 0,
            time_base: base.code(),
            epoch_source: source.code(),
            _reserved: [0; 1],
        };
        if let Some(p) = &e.position {
            s.fix_quality = ipc_fix(p.quality).code();
            if p.quality.has_position() {
                s.lat_deg = p.lat_deg;
                s.lon_deg = p.lon_deg;
                s.height_m = p.height_m.unwrap_or(f64::NAN);
            }
            s.satellites = p.num_sats.unwrap_or(0);
            s.hdop = p.hdop.map_or(f32::NAN, |h| h as f32);
        }
        if let Some(h) = &e.heading {
            let ok = match h.quality {
                // HDT has no quality; receivers leave the field empty when invalid.
                None => true,
                Some(FixQuality::RtkFixed) => true,
                Some(FixQuality::RtkFloat) => self.heading_accept_float,
                Some(_) => false,
            };
            if ok && h.heading_deg.is_finite() {
                s.heading_deg = h.heading_deg.rem_euclid(360.0);
                s.heading_valid = 1;
                s.heading_std_deg = h.sd_deg.map_or(f32::NAN, |d| d as f32);
            }
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gnss::epoch::{HeadingFix, PositionFix};

    const CFG: &str = r#"
instance = "irr"
tower_id = 0
[gnss]
messages = ["gga", "hdt"]
[transport]
kind = "serial"
path = "/dev/ttyUSB0"
baud = 115200
"#;

    fn cfg(text: &str) -> Result<BridgeConfig, ConfigError> {
        RawBridgeConfig::from_toml(text)?.validate(&Overrides::default())
    }

    fn field_of(r: Result<BridgeConfig, ConfigError>) -> String {
        match r {
            Err(ConfigError::Field(e)) => e.field,
            other => panic!("expected a field error, got {other:?}"),
        }
    }

    #[test]
    fn config_defaults_and_overrides() {
        let c = cfg(CFG).unwrap();
        assert_eq!(c.merge.expected, kinds::GGA | kinds::HDT);
        assert_eq!(c.link_timeout, Duration::from_millis(1000));
        assert_eq!((c.receiver.as_str(), c.id.as_str()), ("tower0", "tower0"));
        assert_eq!(c.heartbeat, Duration::from_millis(50));
        assert_eq!(
            c.plausibility,
            crate::gnss::plausible::PlausibilityConfig::default()
        );
        // A time-scaled run needs the field's clock (host-utc is K = 1 only).
        let raw = RawBridgeConfig::from_toml(&format!(
            "{CFG}\n[clock]\nsource = \"sim-field\"\nfile = \"field.clock\"\n"
        ))
        .unwrap();
        let c = raw
            .validate(&Overrides {
                instance: Some("other".into()),
                time_scale: Some(10.0),
                sim_clock: None,
                addr: None,
            })
            .unwrap();
        assert_eq!(c.instance, "other");
        // Machine-time durations shrink by K; wall ones do not.
        assert_eq!(c.link_timeout, Duration::from_millis(100));
        assert_eq!(c.merge.max_wait_ns, 6_000_000);
        assert_eq!(c.heartbeat, Duration::from_millis(50));
        let c = raw
            .validate(&Overrides {
                instance: None,
                time_scale: Some(1000.0),
                sim_clock: None,
                addr: None,
            })
            .unwrap();
        assert_eq!(c.link_timeout, MIN_LINK_TIMEOUT_WALL);
        assert_eq!(c.merge.max_wait_ns, MIN_EPOCH_WAIT_WALL.as_nanos() as u64);
    }

    #[test]
    fn addr_override_replaces_a_tcp_clients_address_only() {
        let ov = Overrides {
            addr: Some("127.0.0.1:40999".into()),
            ..Overrides::default()
        };
        // a serial receiver dials nothing: the override is an error naming the key
        assert_eq!(field_of(cfg_ov(CFG, &ov)), "transport.kind");
        let tcp = CFG.replace(
            "kind = \"serial\"\npath = \"/dev/ttyUSB0\"",
            "kind = \"tcp-client\"\naddr = \"127.0.0.1:47101\"\nconnect_timeout_ms = 250",
        );
        assert_ne!(tcp, CFG);
        let tcp = tcp.replace("baud = 115200\n", "");
        let c = cfg_ov(&tcp, &ov).unwrap();
        let TransportSpec::TcpClient {
            addr,
            connect_timeout,
            ..
        } = c.transport
        else {
            panic!("{:?}", c.transport)
        };
        assert_eq!(addr, "127.0.0.1:40999");
        assert_eq!(connect_timeout, Duration::from_millis(250));
        // a bad address is refused like one in the file
        let bad = Overrides {
            addr: Some("nowhere".into()),
            ..Overrides::default()
        };
        assert!(
            cfg_ov(&tcp, &bad)
                .unwrap_err()
                .to_string()
                .contains("transport.addr")
        );
    }

    fn cfg_ov(text: &str, ov: &Overrides) -> Result<BridgeConfig, ConfigError> {
        RawBridgeConfig::from_toml(text)?.validate(ov)
    }

    /// Every shipped rtk config validates and leaves `[plausibility]` at the defaults,
    /// which fit the simulated fields (ellipsoidal height 400 m, < 1 m/s) and real ones.
    #[test]
    fn shipped_rtk_configs_validate_with_default_plausibility() {
        let shipped = [
            include_str!("../../../configs/rtk-irrigator-tower0.toml"),
            include_str!("../../../configs/rtk-irrigator-tower1.toml"),
            include_str!("../../../configs/rtk-irrigator-tower2.toml"),
            include_str!("../../../configs/rtk-irrigator-tower3.toml"),
            include_str!("../../../configs/rtk-irrigator-tower4.toml"),
            include_str!("../../../configs/rtk-sprayer.toml"),
            include_str!("../../../deploy/etc/fieldctl/rtk-tower0.toml"),
            include_str!("../../../deploy/etc/fieldctl/rtk-tower1.toml"),
            include_str!("../../../deploy/etc/fieldctl/rtk-tower2.toml"),
            include_str!("../../../deploy/etc/fieldctl/rtk-tower3.toml"),
            include_str!("../../../deploy/etc/fieldctl/rtk-tower4.toml"),
        ];
        for text in shipped {
            let c = RawBridgeConfig::from_toml(text)
                .and_then(|r| {
                    r.validate(&Overrides {
                        instance: Some("irr".into()),
                        sim_clock: Some("field.clock".into()),
                        ..Overrides::default()
                    })
                })
                .unwrap_or_else(|e| panic!("{e}\n{text}"));
            let p = c.plausibility;
            assert!(p.height_min_m < 400.0 && 400.0 < p.height_max_m);
            assert!(p.max_speed_mps >= 1.0);
            if let TransportSpec::TcpServer { takeover_after, .. } = c.transport {
                assert_eq!(takeover_after, crate::transport::DEFAULT_TAKEOVER_AFTER);
            }
        }
    }

    #[test]
    fn config_errors_name_the_field() {
        assert_eq!(
            field_of(cfg(&format!("{CFG}\n[health]\nmax_drop_pct = 80\n"))),
            "health.max_drop_pct"
        );
        assert_eq!(
            field_of(cfg(&format!(
                "{CFG}\n[health]\nmax_drop_pct = 30\nmin_delivery_pct = 90\n"
            ))),
            "health.min_delivery_pct"
        );
        assert_eq!(
            field_of(cfg(&CFG.replace("\"hdt\"", "\"hdx\""))),
            "gnss.messages"
        );
        assert_eq!(
            field_of(cfg(&CFG.replace("\"gga\", ", ""))),
            "gnss.messages"
        );
        assert_eq!(
            field_of(cfg(&format!("{CFG}\n[timing]\nlink_timeout_ms = 5\n"))),
            "timing.link_timeout_ms"
        );
        assert_eq!(
            field_of(cfg(&format!("{CFG}\n[timing]\nheartbeat_wall_ms = 500\n"))),
            "timing.heartbeat_wall_ms"
        );
        assert_eq!(
            field_of(cfg(&CFG.replace("tower_id = 0", "tower_id = 8"))),
            "tower_id"
        );
        assert_eq!(
            field_of(cfg(
                &CFG.replace("tower_id = 0", "tower_id = 0\ntime_scale = 0.5")
            )),
            "time_scale"
        );
        assert_eq!(
            field_of(cfg(&CFG.replace("\"irr\"", "\"Irr X\""))),
            "instance"
        );
        assert_eq!(
            field_of(cfg(&CFG.replace("instance = \"irr\"", ""))),
            "instance"
        );
        assert_eq!(
            field_of(cfg(&format!("{CFG}\n[plausibility]\nmax_speed_mps = 0\n"))),
            "plausibility.max_speed_mps"
        );
        assert!(matches!(
            cfg(&format!("{CFG}\n[plausibility]\nmax_speed = 1\n")),
            Err(ConfigError::Parse(_))
        ));
        assert!(matches!(
            cfg(&CFG.replace("tower_id = 0", "tower_id = 0\ncolour = 1")),
            Err(ConfigError::Parse(_))
        ));
        assert!(matches!(
            cfg(&CFG.replace("baud = 115200", "baud = 12345")),
            Err(ConfigError::Transport(_))
        ));
    }

    fn epoch(tod: u32, q: FixQuality, hq: Option<FixQuality>) -> Epoch {
        Epoch {
            utc_ms_of_day: Some(tod),
            position: Some(PositionFix {
                lat_deg: 34.5,
                lon_deg: 108.9,
                height_m: Some(400.0),
                quality: q,
                num_sats: Some(21),
                hdop: Some(0.7),
                sigma_h_m: None,
                diff_age_s: None,
                rx_ns: 5,
            }),
            heading: Some(HeadingFix {
                heading_deg: 361.5,
                pitch_deg: None,
                quality: hq,
                sd_deg: Some(0.1),
                baseline_m: None,
                rx_ns: 6,
            }),
            velocity: None,
            seen: kinds::GGA | kinds::HPR,
            first_rx_ns: 5,
            last_rx_ns: 6,
            complete: true,
        }
    }

    fn bld(b: &mut SampleBuilder, e: &Epoch) -> RtkSample {
        let placed = crate::gnss::clock::Placed {
            epoch_mono_ns: 4,
            utc_ms: None,
        };
        b.build(e, placed, fieldctl_ipc::EpochSource::ReceiverUtc)
    }

    #[test]
    fn clock_config_sources_and_errors() {
        assert_eq!(cfg(CFG).unwrap().clock, ClockSpec::HostUtc);
        let c = cfg(&format!(
            "{CFG}\n[clock]\nsource = \"arrival\"\nassumed_link_delay_ms = 400\n"
        ))
        .unwrap();
        assert_eq!(
            c.clock,
            ClockSpec::Arrival {
                assumed_delay: Duration::from_millis(400)
            }
        );
        let e = |extra: &str, ov: Overrides| {
            RawBridgeConfig::from_toml(&format!("{CFG}\n[clock]\n{extra}\n"))
                .and_then(|r| r.validate(&ov))
        };
        assert_eq!(
            field_of(e("source = \"arrival\"", Overrides::default())),
            "clock.assumed_link_delay_ms"
        );
        assert_eq!(
            field_of(e("source = \"gps\"", Overrides::default())),
            "clock.source"
        );
        assert_eq!(
            field_of(e("source = \"sim-field\"", Overrides::default())),
            "clock.file"
        );
        assert_eq!(
            field_of(e("max_ahead_ms = 0", Overrides::default())),
            "clock.max_ahead_ms"
        );
        // The clock-discipline tolerance: tens of ms, below a quarter of the budget.
        let c = cfg(CFG).unwrap();
        assert_eq!(c.clock_max_ahead, Duration::from_millis(44));
        assert_eq!(c.plausibility.max_time_lead_ms, 440);
        let c = e("max_lead_ms = 60", Overrides::default()).unwrap();
        assert_eq!(c.clock_max_ahead, Duration::from_millis(60));
        // The deprecated alias still reads, but not together with the new key.
        let c = e("max_ahead_ms = 30", Overrides::default()).unwrap();
        assert_eq!(c.clock_max_ahead, Duration::from_millis(30));
        assert_eq!(
            field_of(e(
                "max_ahead_ms = 30\nmax_lead_ms = 30",
                Overrides::default()
            )),
            "clock.max_ahead_ms"
        );
        for bad in ["max_lead_ms = 110", "max_lead_ms = 5000", "max_lead_ms = 5"] {
            let err = e(bad, Overrides::default()).unwrap_err().to_string();
            assert!(err.starts_with("clock.max_lead_ms"), "{err}");
            assert!(err.contains("allowed 10 ..= 109 ms"), "{err}");
            assert!(err.contains("440 ms budget"), "{err}");
        }
        assert!(e("max_lead_ms = 109", Overrides::default()).is_ok());
        // The old seconds-scale plausibility lead is refused and points to the key.
        let err = RawBridgeConfig::from_toml(&format!(
            "{CFG}\n[plausibility]\nmax_time_lead_ms = 5000\n"
        ))
        .and_then(|r| r.validate(&Overrides::default()))
        .unwrap_err()
        .to_string();
        assert!(err.starts_with("plausibility.max_time_lead_ms"), "{err}");
        assert!(err.contains("clock.max_lead_ms"), "{err}");
        // host-utc on a time-scaled field would read every fix as from the future.
        let k5 = Overrides {
            time_scale: Some(5.0),
            ..Overrides::default()
        };
        assert_eq!(
            field_of(e("source = \"host-utc\"", k5.clone())),
            "clock.source"
        );
        let sim = e(
            "source = \"sim-field\"",
            Overrides {
                sim_clock: Some("/run/x/field.clock".into()),
                ..k5
            },
        )
        .unwrap();
        assert_eq!(
            sim.clock,
            ClockSpec::SimField {
                file: "/run/x/field.clock".into()
            }
        );
    }

    #[test]
    fn samples_map_quality_heading_and_time() {
        let c = cfg(&CFG.replace("tower_id = 0", "tower_id = 3")).unwrap();
        let mut b = SampleBuilder::new(&c);
        let s = bld(
            &mut b,
            &epoch(86_399_900, FixQuality::RtkFixed, Some(FixQuality::RtkFixed)),
        );
        assert_eq!((s.seq, s.tower_id, s.satellites), (1, 3, 21));
        assert_eq!(s.fix_quality, IpcFix::RtkFixed.code());
        assert_eq!(s.receive_mono_ns, 6);
        assert_eq!(s.epoch_mono_ns, 4);
        assert_eq!(s.epoch_ns(), Some(4));
        assert_eq!(
            s.epoch_source,
            fieldctl_ipc::EpochSource::ReceiverUtc.code()
        );
        assert_eq!(s.receiver_time_ms, 86_399_900);
        assert_eq!(s.time_base, ReceiverTimeBase::UtcTimeOfDayMs.code());
        assert_eq!(s.heading_valid, 1);
        assert!((s.heading_deg - 1.5).abs() < 1e-9);
        // Midnight: time keeps counting up.
        let s = bld(
            &mut b,
            &epoch(100, FixQuality::RtkFloat, Some(FixQuality::RtkFloat)),
        );
        assert_eq!(s.receiver_time_ms, 86_400_100);
        assert_eq!(s.fix_quality, IpcFix::RtkFloat.code());
        assert_eq!(s.heading_valid, 0, "float heading rejected by default");
        // No position: fix None, NaN coordinates, still a sample.
        let mut e = epoch(200, FixQuality::NoFix, None);
        e.position.as_mut().unwrap().quality = FixQuality::NoFix;
        let s = bld(&mut b, &e);
        assert_eq!(s.fix_quality, IpcFix::None.code());
        assert!(s.lat_deg.is_nan());
        assert_eq!(s.heading_valid, 1, "HDT heading carries no quality");
        assert_eq!(s.seq, 3);
    }
}
