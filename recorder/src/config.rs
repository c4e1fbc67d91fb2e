//! The recorder's config file (TOML, flat keys; docs/configuration.md, "Recorder").
//! Every value is checked against its range; an error names the key and the range.
//! Sizes in MB (10^6 bytes), times in ms or s as the key says.

use serde::Deserialize;

/// A config value outside what is allowed; `field` is the key.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {message}")]
pub struct ConfigError {
    pub field: String,
    pub message: String,
}

/// As written (every key optional).
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawConfig {
    pub instance: Option<String>,
    /// Directory of the segments (`--out` overrides).
    pub dir: Option<String>,
    pub segment_max_mb: Option<u64>,
    pub segment_max_s: Option<u64>,
    pub total_cap_mb: Option<u64>,
    /// `"zstd"` or `"none"`.
    pub compression: Option<String>,
    pub chunk_kb: Option<u64>,
    pub flush_ms: Option<u64>,
    pub poll_ms: Option<u64>,
    pub discover_ms: Option<u64>,
    pub status_ms: Option<u64>,
    pub heartbeat_ms: Option<u64>,
}

/// Validated.
#[derive(Debug, Clone, PartialEq)]
pub struct Config {
    pub instance: Option<String>,
    pub dir: Option<String>,
    pub segment_max_bytes: u64,
    pub segment_max_s: u64,
    pub total_cap_bytes: u64,
    pub compress: bool,
    pub chunk_bytes: u64,
    pub flush_ms: u64,
    pub poll_ms: u64,
    pub discover_ms: u64,
    pub status_ms: u64,
    pub heartbeat_ms: u64,
}

/// Default total cap: a 12 h working day of the irrigator stack at the measured
/// ~300 MB/h (docs/recording.md, "Size") is ~3.7 GB; 4 GB keeps it whole.
pub const DEFAULT_TOTAL_CAP_MB: u64 = 5_000;
/// Default segment size.
pub const DEFAULT_SEGMENT_MAX_MB: u64 = 64;
/// Default segment duration.
pub const DEFAULT_SEGMENT_MAX_S: u64 = 900;
/// Longest poll period: the kernel publishes commands at 100 Hz into subscriber
/// buffers of 4 (ipc `Qos::COMMAND`), so the recorder must look at least every
/// 40 ms; 20 ms leaves half of that for a late wake-up at normal priority.
pub const MAX_POLL_MS: u64 = 20;

fn range(
    field: &str,
    v: Option<u64>,
    default: u64,
    lo: u64,
    hi: u64,
    unit: &str,
) -> Result<u64, ConfigError> {
    let v = v.unwrap_or(default);
    if (lo..=hi).contains(&v) {
        Ok(v)
    } else {
        Err(ConfigError {
            field: field.into(),
            message: format!("{v} {unit} is out of range, allowed {lo}..={hi} {unit}"),
        })
    }
}

impl RawConfig {
    pub fn parse(text: &str) -> Result<Self, ConfigError> {
        toml::from_str(text).map_err(|e| ConfigError {
            field: e.span().map_or_else(
                || "(file)".into(),
                |s| format!("(bytes {}..{})", s.start, s.end),
            ),
            message: e.message().to_owned(),
        })
    }

    pub fn validate(self) -> Result<Config, ConfigError> {
        if let Some(i) = &self.instance {
            fieldctl_ipc::names::validate_segment("instance", i).map_err(|e| ConfigError {
                field: "instance".into(),
                message: e.to_string(),
            })?;
        }
        let seg_mb = range(
            "segment_max_mb",
            self.segment_max_mb,
            DEFAULT_SEGMENT_MAX_MB,
            1,
            4096,
            "MB",
        )?;
        let cap_mb = range(
            "total_cap_mb",
            self.total_cap_mb,
            DEFAULT_TOTAL_CAP_MB,
            2 * seg_mb,
            10_000_000,
            "MB",
        )
        .map_err(|mut e| {
            e.message
                .push_str(" (at least two segments, 2 x segment_max_mb)");
            e
        })?;
        let compress = match self.compression.as_deref().unwrap_or("zstd") {
            "zstd" => true,
            "none" => false,
            other => {
                return Err(ConfigError {
                    field: "compression".into(),
                    message: format!("{other:?}: allowed \"zstd\" or \"none\""),
                });
            }
        };
        Ok(Config {
            instance: self.instance,
            dir: self.dir,
            segment_max_bytes: seg_mb * 1_000_000,
            segment_max_s: range(
                "segment_max_s",
                self.segment_max_s,
                DEFAULT_SEGMENT_MAX_S,
                10,
                86_400,
                "s",
            )?,
            total_cap_bytes: cap_mb * 1_000_000,
            compress,
            chunk_bytes: range("chunk_kb", self.chunk_kb, 512, 16, 8192, "kB")? * 1000,
            flush_ms: range("flush_ms", self.flush_ms, 1000, 100, 10_000, "ms")?,
            poll_ms: range("poll_ms", self.poll_ms, 5, 1, MAX_POLL_MS, "ms")?,
            discover_ms: range("discover_ms", self.discover_ms, 1000, 100, 10_000, "ms")?,
            status_ms: range("status_ms", self.status_ms, 1000, 100, 10_000, "ms")?,
            heartbeat_ms: range("heartbeat_ms", self.heartbeat_ms, 100, 10, 1000, "ms")?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_and_errors_name_key_and_range() {
        let c = RawConfig::parse("").unwrap().validate().unwrap();
        assert_eq!(c.segment_max_bytes, 64_000_000);
        assert_eq!(c.total_cap_bytes, DEFAULT_TOTAL_CAP_MB * 1_000_000);
        assert!(c.compress);
        assert_eq!(c.poll_ms, 5);
        let e = RawConfig::parse("poll_ms = 50")
            .unwrap()
            .validate()
            .unwrap_err();
        assert_eq!(
            e.to_string(),
            "poll_ms: 50 ms is out of range, allowed 1..=20 ms"
        );
        let e = RawConfig::parse("segment_max_mb = 100\ntotal_cap_mb = 150")
            .unwrap()
            .validate()
            .unwrap_err();
        assert_eq!(e.field, "total_cap_mb");
        assert!(e.message.contains("allowed 200..="), "{e}");
        let e = RawConfig::parse("compression = \"lz4\"")
            .unwrap()
            .validate()
            .unwrap_err();
        assert_eq!(e.field, "compression");
        let e = RawConfig::parse("instance = \"Bad/x\"")
            .unwrap()
            .validate()
            .unwrap_err();
        assert_eq!(e.field, "instance");
        assert!(
            RawConfig::parse("bogus = 1").is_err(),
            "unknown keys are refused"
        );
    }
}
