//! The RTK bridge's logic without its IPC: configuration, the read loop over a
//! [`Link`], decoding, epoch merging, link supervision and wire-error counters.
//! The `rtk-bridge` binary adds the iceoryx2 publishers around it.
//!
//! Receive times are CLOCK_MONOTONIC nanoseconds taken right after the read
//! that returned a message's last byte.

use std::time::Duration;

use serde::Deserialize;

use super::DecodeError;
use super::epoch::{Epoch, EpochMerger, MergeConfig, kinds};
use super::stream::Decoder;
use crate::transport::{Link, RawTransport, ReadOutcome, TransportError, TransportSpec};

/// CLOCK_MONOTONIC now, in nanoseconds.
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: valid pointer to a timespec; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    (ts.tv_sec as u64) * 1_000_000_000 + ts.tv_nsec as u64
}

/// `rtk-bridge` configuration as written (TOML).
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RawBridgeConfig {
    /// Process instance name, unique per machine (e.g. "rtk-tower0").
    pub instance: String,
    /// Receiver / tower id carried in every sample.
    pub receiver_id: u16,
    /// Machine-instance prefix of the IPC service names.
    #[serde(default)]
    pub machine: Option<String>,
    pub receiver: RawReceiver,
    pub transport: RawTransport,
    #[serde(default)]
    pub timing: RawTiming,
}

/// What the receiver sends.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RawReceiver {
    /// Messages the receiver is configured to send every epoch, e.g.
    /// `["gga", "hdt"]`, `["gga", "uniheadinga"]`, `["nav-pvt", "nav-relposned"]`.
    pub messages: Vec<String>,
    /// GPS - UTC leap seconds until the receiver reports them.
    #[serde(default)]
    pub leap_seconds: Option<u8>,
}

#[derive(Debug, Clone, Default, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RawTiming {
    /// Emit an incomplete epoch this long after its first message.
    pub epoch_wait_ms: Option<u64>,
    /// The link counts as down after this long without a byte.
    pub link_timeout_ms: Option<u64>,
    /// Heartbeat period.
    pub heartbeat_ms: Option<u64>,
}

/// A configuration value out of range.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ConfigError {
    #[error("{field}: {message}")]
    Field {
        field: &'static str,
        message: String,
    },
    #[error(transparent)]
    Transport(#[from] crate::transport::TransportConfigError),
    #[error("cannot parse config: {0}")]
    Parse(String),
}

fn field(field: &'static str, message: impl Into<String>) -> ConfigError {
    ConfigError::Field {
        field,
        message: message.into(),
    }
}

/// Validated bridge configuration.
#[derive(Debug, Clone, PartialEq)]
pub struct BridgeConfig {
    pub instance: String,
    pub receiver_id: u16,
    pub machine: String,
    pub transport: TransportSpec,
    pub merge: MergeConfig,
    pub link_timeout: Duration,
    pub heartbeat: Duration,
}

/// Names accepted in `receiver.messages` and the kind bit each sets.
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

fn valid_name(s: &str) -> bool {
    !s.is_empty()
        && s.len() <= 32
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
    let v = v.unwrap_or(default);
    if !(lo..=hi).contains(&v) {
        return Err(field(
            name,
            format!("{v} ms is out of range, allowed {lo}..={hi} ms"),
        ));
    }
    Ok(Duration::from_millis(v))
}

impl RawBridgeConfig {
    pub fn from_toml(text: &str) -> Result<Self, ConfigError> {
        toml::from_str(text).map_err(|e| ConfigError::Parse(e.to_string()))
    }

    pub fn validate(&self) -> Result<BridgeConfig, ConfigError> {
        if !valid_name(&self.instance) {
            return Err(field(
                "instance",
                format!(
                    "{:?}: 1..=32 characters of a-z, 0-9, '-' or '_'",
                    self.instance
                ),
            ));
        }
        let machine = self.machine.clone().unwrap_or_else(|| "fieldctl".into());
        if !valid_name(&machine) {
            return Err(field(
                "machine",
                format!("{machine:?}: 1..=32 characters of a-z, 0-9, '-' or '_'"),
            ));
        }
        if self.receiver_id > 255 {
            return Err(field(
                "receiver_id",
                format!("{} is out of range, allowed 0..=255", self.receiver_id),
            ));
        }
        let mut expected = 0u16;
        for m in &self.receiver.messages {
            let bit = MESSAGE_NAMES
                .iter()
                .find(|(n, _)| n == m)
                .map(|&(_, b)| b)
                .ok_or_else(|| {
                    let names: Vec<_> = MESSAGE_NAMES.iter().map(|(n, _)| *n).collect();
                    field(
                        "receiver.messages",
                        format!("unknown message {m:?}, allowed {names:?}"),
                    )
                })?;
            expected |= bit;
        }
        if expected & (kinds::GGA | kinds::NAV_PVT) == 0 {
            return Err(field(
                "receiver.messages",
                "must include a position message (\"gga\" or \"nav-pvt\")",
            ));
        }
        let leap = self.receiver.leap_seconds.unwrap_or(18);
        if leap > 60 {
            return Err(field(
                "receiver.leap_seconds",
                format!("{leap} is out of range, allowed 0..=60"),
            ));
        }
        let wait = ms(
            "timing.epoch_wait_ms",
            self.timing.epoch_wait_ms,
            60,
            5,
            1000,
        )?;
        let link_timeout = ms(
            "timing.link_timeout_ms",
            self.timing.link_timeout_ms,
            1000,
            100,
            60_000,
        )?;
        let heartbeat = ms(
            "timing.heartbeat_ms",
            self.timing.heartbeat_ms,
            100,
            10,
            5000,
        )?;
        Ok(BridgeConfig {
            instance: self.instance.clone(),
            receiver_id: self.receiver_id,
            machine,
            transport: self.transport.validate()?,
            merge: MergeConfig {
                expected,
                max_wait_ns: wait.as_nanos() as u64,
                keyless_window_ns: wait.as_nanos() as u64,
                default_leap_seconds: leap,
            },
            link_timeout,
            heartbeat,
        })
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

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LinkDownReason {
    Closed,
    Silent,
}

/// Bridge state over one link.
pub struct RtkBridgeCore {
    link: Box<dyn Link>,
    decoder: Decoder,
    merger: EpochMerger,
    counters: WireCounters,
    link_timeout_ns: u64,
    up: bool,
    last_byte_ns: Option<u64>,
    buf: [u8; 1024],
}

impl RtkBridgeCore {
    pub fn new(link: Box<dyn Link>, cfg: &BridgeConfig) -> Self {
        Self {
            link,
            decoder: Decoder::new(),
            merger: EpochMerger::new(cfg.merge),
            counters: WireCounters::default(),
            link_timeout_ns: cfg.link_timeout.as_nanos() as u64,
            up: false,
            last_byte_ns: None,
            buf: [0; 1024],
        }
    }

    pub fn counters(&self) -> WireCounters {
        self.counters
    }
    pub fn link_up(&self) -> bool {
        self.up
    }
    pub fn describe_link(&self) -> String {
        self.link.describe()
    }

    fn go_down(&mut self, reason: LinkDownReason, emit: &mut dyn FnMut(BridgeEvent)) {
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
            self.counters.epochs += 1;
            emit(BridgeEvent::Epoch(e));
        }
        self.merger.reset();
        emit(BridgeEvent::LinkDown(reason));
    }

    /// Reads for at most `timeout`, handles whatever arrived, and reports events
    /// through `emit`.
    pub fn poll(
        &mut self,
        timeout: Duration,
        emit: &mut dyn FnMut(BridgeEvent),
    ) -> Result<(), TransportError> {
        let r = self.link.read_timeout(&mut self.buf, timeout)?;
        let now = monotonic_ns();
        match r {
            ReadOutcome::Data(n) => {
                self.counters.bytes += n as u64;
                self.last_byte_ns = Some(now);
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
                for ev in decoder.feed(&buf[..n]) {
                    match ev {
                        Ok(msg) => {
                            for e in merger.push(&msg, now).into_iter().flatten() {
                                counters.epochs += 1;
                                emit(BridgeEvent::Epoch(e));
                            }
                        }
                        Err(e) => {
                            count(counters, &e);
                            emit(BridgeEvent::WireError(e));
                        }
                    }
                }
            }
            ReadOutcome::Closed => self.go_down(LinkDownReason::Closed, emit),
            ReadOutcome::Timeout => {
                if self.up
                    && self
                        .last_byte_ns
                        .is_some_and(|t| now.saturating_sub(t) > self.link_timeout_ns)
                {
                    self.go_down(LinkDownReason::Silent, emit);
                }
            }
        }
        if let Some(e) = self.merger.poll(now) {
            self.counters.epochs += 1;
            emit(BridgeEvent::Epoch(e));
        }
        let ds = self.decoder.stats();
        self.counters.frames = ds.frames;
        self.counters.garbage_bytes = ds.garbage_bytes;
        self.counters.late_messages = self.merger.stats().late_messages;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const CFG: &str = r#"
instance = "rtk-tower0"
receiver_id = 0
[receiver]
messages = ["gga", "hdt"]
[transport]
kind = "serial"
path = "/dev/ttyUSB0"
baud = 115200
"#;

    #[test]
    fn config_validates_and_names_fields() {
        let c = RawBridgeConfig::from_toml(CFG).unwrap().validate().unwrap();
        assert_eq!(c.merge.expected, kinds::GGA | kinds::HDT);
        assert_eq!(c.link_timeout, Duration::from_millis(1000));
        let bad = CFG.replace("\"hdt\"", "\"hdx\"");
        match RawBridgeConfig::from_toml(&bad).unwrap().validate() {
            Err(ConfigError::Field { field, .. }) => assert_eq!(field, "receiver.messages"),
            other => panic!("{other:?}"),
        }
        let bad = CFG.replace("\"gga\", ", "");
        assert!(matches!(
            RawBridgeConfig::from_toml(&bad).unwrap().validate(),
            Err(ConfigError::Field {
                field: "receiver.messages",
                ..
            })
        ));
        let bad = format!("{CFG}\n[timing]\nlink_timeout_ms = 5\n");
        assert!(matches!(
            RawBridgeConfig::from_toml(&bad).unwrap().validate(),
            Err(ConfigError::Field {
                field: "timing.link_timeout_ms",
                ..
            })
        ));
        let bad = CFG.replace("receiver_id = 0", "receiver_id = 0\ncolour = 1");
        assert!(matches!(
            RawBridgeConfig::from_toml(&bad),
            Err(ConfigError::Parse(_))
        ));
        let bad = CFG.replace("rtk-tower0", "RTK tower");
        assert!(matches!(
            RawBridgeConfig::from_toml(&bad).unwrap().validate(),
            Err(ConfigError::Field {
                field: "instance",
                ..
            })
        ));
    }
}
