//! placeholder, filled by its issue

pub mod host_check;
