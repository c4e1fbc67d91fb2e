//! fieldctl supervisor: starts and watches every process of a machine's stack, enforces the
//! sensor-to-actuator latency budget, latches safe stops, hot-swaps bridges and serves the
//! operator CLI over a Unix socket.
//!
//! The pure parts ([`config`], [`safety`], [`latency`]) have no I/O; [`process`] and
//! [`control`] hold the OS glue.

pub mod config;
pub mod control;
pub mod exec_policy;
pub mod host_check;
pub mod latency;
pub mod link;
pub mod outcome;
pub mod process;
pub mod reset;
pub mod safety;
pub mod status_view;
pub mod supervise;
