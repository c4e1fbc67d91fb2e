//! The config toolkit of the bridges (`vfd-bridge`, `can-bridge`, `imu-bridge`,
//! `rtk-bridge`): one error shape naming the dotted key, one range check (with an
//! optional unit in its message), the time-scale check (the one range of
//! `fieldctl_app::TimeScale`) and the name-segment check (the ipc crate's
//! `validate_segment`). Re-exported as `fieldbus::config`, its former path.

/// A config value outside what is allowed; `field` is the dotted key.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {message}")]
pub struct ConfigError {
    pub field: String,
    pub message: String,
}

impl ConfigError {
    pub fn new(field: impl Into<String>, message: impl Into<String>) -> Self {
        Self {
            field: field.into(),
            message: message.into(),
        }
    }
}

/// `v` (or `default` when the key is absent) within `lo..=hi`.
pub fn range_u64(
    field: &str,
    v: Option<u64>,
    default: u64,
    lo: u64,
    hi: u64,
) -> Result<u64, ConfigError> {
    range_u64_unit(field, v, default, lo, hi, "")
}

/// [`range_u64`] whose message names the unit (`"ms"`: "7 ms is out of range,
/// allowed 10..=100 ms"); an empty unit gives [`range_u64`]'s message.
pub fn range_u64_unit(
    field: &str,
    v: Option<u64>,
    default: u64,
    lo: u64,
    hi: u64,
    unit: &str,
) -> Result<u64, ConfigError> {
    let v = v.unwrap_or(default);
    if !(lo..=hi).contains(&v) {
        let u = if unit.is_empty() {
            String::new()
        } else {
            format!(" {unit}")
        };
        return Err(ConfigError::new(
            field,
            format!("{v}{u} is out of range, allowed {lo}..={hi}{u}"),
        ));
    }
    Ok(v)
}

/// Validate the time scale (`time_scale` key): the one range of
/// [`fieldctl_app::TimeScale`], 1..=1000.
pub fn validate_time_scale(field: &str, k: f64) -> Result<f64, ConfigError> {
    if fieldctl_app::TimeScale::check(k).is_err() {
        return Err(ConfigError::new(
            field,
            format!(
                "{k} is out of range, allowed {}..={}",
                fieldctl_app::TimeScale::MIN,
                fieldctl_app::TimeScale::MAX
            ),
        ));
    }
    Ok(k)
}

/// Bus / process names are iceoryx2 name segments: the ipc crate's one check
/// (`fieldctl_ipc::names::validate_segment`), its message under this file's key.
pub fn segment(field: &str, v: &str) -> Result<(), ConfigError> {
    fieldctl_ipc::names::validate_segment("name", v)
        .map_err(|e| ConfigError::new(field, e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn errors_name_key_and_range() {
        assert_eq!(range_u64("a.b", None, 5, 1, 10), Ok(5));
        let e = range_u64("a.b", Some(11), 5, 1, 10).unwrap_err();
        assert_eq!(e.field, "a.b");
        assert_eq!(e.message, "11 is out of range, allowed 1..=10");
        let e = range_u64_unit("a.b", Some(7), 50, 10, 100, "ms").unwrap_err();
        assert_eq!(
            e.to_string(),
            "a.b: 7 ms is out of range, allowed 10..=100 ms"
        );
        assert_eq!(validate_time_scale("time_scale", 1000.0), Ok(1000.0));
        let e = validate_time_scale("time_scale", 0.5).unwrap_err();
        assert!(e.message.contains("1..=1000"), "{e}");
        assert!(segment("bus", "rs485-0").is_ok());
        assert_eq!(segment("bus", "Bad").unwrap_err().field, "bus");
    }
}
