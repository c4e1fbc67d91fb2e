//! Transport section of a bridge config: raw TOML ([`RawTransport`]) validated
//! into a [`TransportSpec`]. Durations are written in milliseconds.

use std::path::PathBuf;
use std::time::Duration;

use serde::Deserialize;

use super::{Backoff, DEFAULT_TAKEOVER_AFTER, Parity, PeerRule, SerialSettings};

/// Transport section of a bridge config, as written (TOML).
///
/// ```toml
/// [transport]
/// kind = "serial"          # or "tcp-client", "tcp-server"
/// path = "/dev/ttyUSB0"
/// baud = 115200
/// ```
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum RawTransport {
    Serial {
        path: String,
        baud: u32,
        #[serde(default)]
        data_bits: Option<u8>,
        #[serde(default)]
        parity: Option<Parity>,
        #[serde(default)]
        stop_bits: Option<u8>,
    },
    TcpClient {
        /// host:port
        addr: String,
        #[serde(default)]
        connect_timeout_ms: Option<u64>,
        #[serde(default)]
        backoff_initial_ms: Option<u64>,
        #[serde(default)]
        backoff_max_ms: Option<u64>,
    },
    TcpServer {
        /// host:port to listen on
        listen: String,
        /// IPs or IP:ports allowed to connect; must not be empty.
        allowed_peers: Vec<String>,
        /// A new allowed connection replaces the current peer only after that peer
        /// has been silent this long (wall ms, default 2000).
        #[serde(default)]
        takeover_after_ms: Option<u64>,
    },
}

/// A config value out of range; names the field and what is allowed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("transport.{field}: {message}")]
pub struct TransportConfigError {
    pub field: &'static str,
    pub message: String,
}

/// Validated transport.
#[derive(Debug, Clone, PartialEq)]
pub enum TransportSpec {
    Serial(SerialSettings),
    TcpClient {
        addr: String,
        connect_timeout: Duration,
        backoff: Backoff,
    },
    TcpServer {
        listen: String,
        allowed: Vec<PeerRule>,
        /// Wall time.
        takeover_after: Duration,
    },
}

const STANDARD_BAUDS: [u32; 12] = [
    1200, 2400, 4800, 9600, 19200, 38400, 57600, 115200, 230400, 460800, 921600, 1_000_000,
];

fn ms_in(
    field: &'static str,
    v: Option<u64>,
    default: u64,
    lo: u64,
    hi: u64,
) -> Result<Duration, TransportConfigError> {
    // the bridges' one range check; the key is prefixed `transport.` by the Display
    crate::config::range_u64_unit(field, v, default, lo, hi, "ms")
        .map(Duration::from_millis)
        .map_err(|e| TransportConfigError {
            field,
            message: e.message,
        })
}

impl RawTransport {
    pub fn validate(&self) -> Result<TransportSpec, TransportConfigError> {
        match self {
            RawTransport::Serial {
                path,
                baud,
                data_bits,
                parity,
                stop_bits,
            } => {
                if path.trim().is_empty() {
                    return Err(TransportConfigError {
                        field: "path",
                        message: "must name a serial device".into(),
                    });
                }
                if !STANDARD_BAUDS.contains(baud) {
                    return Err(TransportConfigError {
                        field: "baud",
                        message: format!(
                            "{baud} is not a standard rate, allowed {STANDARD_BAUDS:?}"
                        ),
                    });
                }
                let data_bits = data_bits.unwrap_or(8);
                if !(7..=8).contains(&data_bits) {
                    return Err(TransportConfigError {
                        field: "data_bits",
                        message: format!("{data_bits}, allowed 7 or 8"),
                    });
                }
                let stop_bits = stop_bits.unwrap_or(1);
                if !(1..=2).contains(&stop_bits) {
                    return Err(TransportConfigError {
                        field: "stop_bits",
                        message: format!("{stop_bits}, allowed 1 or 2"),
                    });
                }
                Ok(TransportSpec::Serial(SerialSettings {
                    path: PathBuf::from(path),
                    baud: *baud,
                    data_bits,
                    parity: parity.unwrap_or(Parity::None),
                    stop_bits,
                }))
            }
            RawTransport::TcpClient {
                addr,
                connect_timeout_ms,
                backoff_initial_ms,
                backoff_max_ms,
            } => {
                if addr
                    .rsplit_once(':')
                    .and_then(|(_, p)| p.parse::<u16>().ok())
                    .is_none()
                {
                    return Err(TransportConfigError {
                        field: "addr",
                        message: format!("{addr:?} must be host:port"),
                    });
                }
                let connect_timeout =
                    ms_in("connect_timeout_ms", *connect_timeout_ms, 1000, 10, 60_000)?;
                let initial = ms_in("backoff_initial_ms", *backoff_initial_ms, 100, 1, 60_000)?;
                let max = ms_in("backoff_max_ms", *backoff_max_ms, 5000, 1, 600_000)?;
                if max < initial {
                    return Err(TransportConfigError {
                        field: "backoff_max_ms",
                        message: format!(
                            "{} ms is below backoff_initial_ms ({} ms)",
                            max.as_millis(),
                            initial.as_millis()
                        ),
                    });
                }
                Ok(TransportSpec::TcpClient {
                    addr: addr.clone(),
                    connect_timeout,
                    backoff: Backoff::new(initial, max),
                })
            }
            RawTransport::TcpServer {
                listen,
                allowed_peers,
                takeover_after_ms,
            } => {
                if listen
                    .rsplit_once(':')
                    .and_then(|(_, p)| p.parse::<u16>().ok())
                    .is_none()
                {
                    return Err(TransportConfigError {
                        field: "listen",
                        message: format!("{listen:?} must be host:port"),
                    });
                }
                if allowed_peers.is_empty() {
                    return Err(TransportConfigError {
                        field: "allowed_peers",
                        message: "must list at least one peer; an open server would accept anyone"
                            .into(),
                    });
                }
                let allowed = allowed_peers
                    .iter()
                    .map(|p| p.parse::<PeerRule>())
                    .collect::<Result<Vec<_>, _>>()
                    .map_err(|message| TransportConfigError {
                        field: "allowed_peers",
                        message,
                    })?;
                // Below 100 ms a DTU's normal gaps (one epoch per 100-1000 ms, 4G
                // jitter) would count as silence and any allowed dialler could take
                // over; above a minute a dead half-open socket blocks the re-dial too long.
                let takeover_after = ms_in(
                    "takeover_after_ms",
                    *takeover_after_ms,
                    DEFAULT_TAKEOVER_AFTER.as_millis() as u64,
                    100,
                    60_000,
                )?;
                Ok(TransportSpec::TcpServer {
                    listen: listen.clone(),
                    allowed,
                    takeover_after,
                })
            }
        }
    }
}
