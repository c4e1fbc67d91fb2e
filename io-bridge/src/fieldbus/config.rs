//! The config toolkit of the field-bus bridges, shared with the rtk-bridge: it
//! lives in [`crate::config`]; this path stays for the field-bus code.

pub use crate::config::{ConfigError, range_u64, range_u64_unit, segment, validate_time_scale};
