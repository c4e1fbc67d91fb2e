//! The recording convention shared by the recorder and replay (docs/recording.md).
//!
//! A recording is a directory of segments `rec-<instance>-<UTC yyyymmddThhmmssZ>-<nnnn>.mcap`
//! read in name order. Per iceoryx2 service `fieldctl/<instance>/<rel>` carrying type `T`
//! two channels: `/raw/<rel>` (exact bytes, encoding [`RAW_ENCODING`]) and `/<rel>`
//! (JSON with a JSON Schema, for Foxglove). Times: ns since the Unix epoch (UTC).

use std::time::{SystemTime, UNIX_EPOCH};

/// Message and schema encoding of the raw channels: the message is `T::as_bytes()`.
pub const RAW_ENCODING: &str = "fieldctl-raw";
/// Message encoding of the JSON channels.
pub const JSON_ENCODING: &str = "json";
/// Schema encoding of the JSON channels.
pub const JSONSCHEMA_ENCODING: &str = "jsonschema";
/// MCAP header profile.
pub const PROFILE: &str = "fieldctl";
/// Per-segment metadata record (instance, version, segment index, `--meta` pairs).
pub const META_NAME: &str = "fieldctl";
/// Metadata record written at segment close: per-channel message and drop counts.
pub const STATS_META_NAME: &str = "fieldctl.stats";
/// The recorder's own periodic JSON channel of counts.
pub const STATS_TOPIC: &str = "/recorder/stats";
/// Schema name of [`STATS_TOPIC`].
pub const STATS_SCHEMA: &str = "fieldctl.RecorderStats.v1";
/// Raw topic prefix.
pub const RAW_PREFIX: &str = "/raw/";
/// Segment file extension.
pub const EXTENSION: &str = "mcap";
/// This recorder's version, in every segment's metadata.
pub const RECORDER_VERSION: &str = env!("CARGO_PKG_VERSION");

/// `/raw/<rel>`.
pub fn raw_topic(rel: &str) -> String {
    format!("{RAW_PREFIX}{rel}")
}

/// `/<rel>`.
pub fn json_topic(rel: &str) -> String {
    format!("/{rel}")
}

/// The `<rel>` of a raw topic, `None` for any other topic.
pub fn rel_of_raw_topic(topic: &str) -> Option<&str> {
    topic.strip_prefix(RAW_PREFIX)
}

/// `<rel>` of `fieldctl/<instance>/<rel>`, `None` for another instance's service.
pub fn rel_of_service<'a>(service: &'a str, instance: &str) -> Option<&'a str> {
    service
        .strip_prefix(fieldctl_ipc::names::ROOT)?
        .strip_prefix('/')?
        .strip_prefix(instance)?
        .strip_prefix('/')
        .filter(|r| !r.is_empty())
}

/// `rec-<instance>-<yyyymmddThhmmssZ>-<nnnn>.mcap` for a segment started at
/// `utc_ns` (ns since the Unix epoch).
pub fn segment_file_name(instance: &str, utc_ns: u64, index: u32) -> String {
    format!(
        "rec-{instance}-{}-{index:04}.{EXTENSION}",
        utc_compact(utc_ns)
    )
}

/// Whether `name` is a segment file name of this convention (any instance).
pub fn is_segment_file_name(name: &str) -> bool {
    name.starts_with("rec-") && name.ends_with(".mcap")
}

/// (year, month, day) of a day count since 1970-01-01 (H. Hinnant's civil_from_days).
fn civil_from_days(z: i64) -> (i64, u32, u32) {
    let z = z + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    (yoe + era * 400 + i64::from(m <= 2), m, d)
}

fn utc_parts(utc_ns: u64) -> (i64, u32, u32, u64, u64, u64, u64) {
    let secs = utc_ns / 1_000_000_000;
    let (y, mo, d) = civil_from_days((secs / 86_400) as i64);
    let s = secs % 86_400;
    (
        y,
        mo,
        d,
        s / 3600,
        s % 3600 / 60,
        s % 60,
        utc_ns % 1_000_000_000,
    )
}

/// `yyyymmddThhmmssZ`.
pub fn utc_compact(utc_ns: u64) -> String {
    let (y, mo, d, h, mi, s, _) = utc_parts(utc_ns);
    format!("{y:04}{mo:02}{d:02}T{h:02}{mi:02}{s:02}Z")
}

/// RFC 3339 with milliseconds: `2026-12-18T09:30:00.123Z`.
pub fn utc_rfc3339(utc_ns: u64) -> String {
    let (y, mo, d, h, mi, s, ns) = utc_parts(utc_ns);
    format!(
        "{y:04}-{mo:02}-{d:02}T{h:02}:{mi:02}:{s:02}.{:03}Z",
        ns / 1_000_000
    )
}

/// CLOCK_REALTIME now, ns since the Unix epoch (0 if the clock is before 1970).
pub fn realtime_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

/// Maps CLOCK_MONOTONIC stamps onto UTC with one offset taken at start, so log
/// times are monotonic (a later step of the wall clock does not reorder them).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Clock {
    pub realtime_at_start_ns: u64,
    pub mono_at_start_ns: u64,
}

impl Clock {
    /// Aligned now.
    pub fn start() -> Self {
        Self {
            realtime_at_start_ns: realtime_ns(),
            mono_at_start_ns: fieldctl_ipc::time::monotonic_ns(),
        }
    }

    /// UTC ns of a CLOCK_MONOTONIC stamp (saturating at 0).
    pub fn to_utc(&self, mono_ns: u64) -> u64 {
        let delta = i128::from(mono_ns) - i128::from(self.mono_at_start_ns);
        (i128::from(self.realtime_at_start_ns) + delta).clamp(0, i128::from(u64::MAX)) as u64
    }

    /// UTC ns now, on this mapping.
    pub fn now_utc(&self) -> u64 {
        self.to_utc(fieldctl_ipc::time::monotonic_ns())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_and_topics_follow_the_convention() {
        assert_eq!(raw_topic("rtk/tower1"), "/raw/rtk/tower1");
        assert_eq!(json_topic("rtk/tower1"), "/rtk/tower1");
        assert_eq!(
            rel_of_raw_topic("/raw/kernel/status"),
            Some("kernel/status")
        );
        assert_eq!(rel_of_raw_topic("/kernel/status"), None);
        assert_eq!(
            rel_of_service("fieldctl/irrigator/rtk/tower1", "irrigator"),
            Some("rtk/tower1")
        );
        assert_eq!(
            rel_of_service("fieldctl/irrigator2/rtk/tower1", "irrigator"),
            None
        );
        assert_eq!(rel_of_service("fieldctl/irrigator/", "irrigator"), None);
        // 2026-12-18T09:30:05Z
        let t = 1_797_586_205_000_000_000 + 42_000_000;
        assert_eq!(utc_compact(t), "20261218T093005Z");
        assert_eq!(utc_rfc3339(t), "2026-12-18T09:30:05.042Z");
        assert_eq!(
            segment_file_name("irrigator", t, 3),
            "rec-irrigator-20261218T093005Z-0003.mcap"
        );
        assert!(is_segment_file_name(
            "rec-irrigator-20261218T093005Z-0003.mcap"
        ));
        assert_eq!(utc_rfc3339(0), "1970-01-01T00:00:00.000Z");
        assert_eq!(utc_compact(951_782_400_000_000_000), "20000229T000000Z");
    }

    #[test]
    fn clock_maps_monotonic_onto_utc_with_one_offset() {
        let c = Clock {
            realtime_at_start_ns: 1_000_000_000_000,
            mono_at_start_ns: 5_000,
        };
        assert_eq!(c.to_utc(5_000), 1_000_000_000_000);
        assert_eq!(c.to_utc(6_000), 1_000_000_001_000);
        assert_eq!(c.to_utc(0), 999_999_995_000);
        let z = Clock {
            realtime_at_start_ns: 10,
            mono_at_start_ns: 1_000,
        };
        assert_eq!(z.to_utc(0), 0, "saturates instead of wrapping");
    }
}
