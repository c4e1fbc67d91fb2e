//! Operator fault reset (`fieldctl reset-faults`, `fieldctl arm --reset-faults`), pure.
//!
//! A drive bridge that died (kill, hang) leaves the drives it drove with their
//! comm-loss fault latched (the drive's own RS-485 watchdog), and the supervisor
//! refuses to arm while a drive reports a fault. Nothing resets it by itself: a reset
//! is an operator's order. The supervisor carries the order in the safety state
//! (`fault_reset_seq`, +1 per order, only while safe-stopped); each vfd-bridge resets
//! the drives whose active fault is their map's comm-loss fault and leaves every other
//! fault alone (it needs a person at the drive). The supervisor cannot tell one fault
//! code from another (the drive maps are the bridges'), so it reports what the drives
//! say after the order: the faults that cleared (the comm-loss faults the bridge reset)
//! and those still active after [`crate::control::RESET_WAIT`].

use std::time::Instant;

use crate::control::{Conn, RESET_WAIT};

/// Shown with an arm refused for a drive fault.
pub const DRIVE_FAULT_HINT: &str = "a drive's comm-loss fault (after a drive bridge failed) is reset by \
     `fieldctl reset-faults` (or `fieldctl arm --reset-faults`); any other fault needs a person at the drive";

/// An order waiting for the drives' answer.
pub struct PendingReset {
    pub conn: Conn,
    /// Arm once every drive reports no fault.
    pub arm: bool,
    /// Drives faulted when the order went out, with their codes.
    pub faulted: Vec<(String, u32)>,
    pub seq: u32,
    pub started: Instant,
    /// What the drives said when they first cleared (an arm after the reset then still
    /// waits for their health window; the reply keeps that first word).
    pub cleared: Option<String>,
}

/// Where a pending order stands, given the drives' faults now.
#[derive(Debug, Clone, PartialEq)]
pub enum Progress {
    Waiting,
    /// Every drive faulted at the order reports no fault any more.
    Cleared(String),
    /// Timed out: the drives still faulted, named.
    StillFaulted(String),
}

fn list(v: &[&(String, u32)]) -> String {
    v.iter()
        .map(|(d, c)| format!("drive {d} fault code {c:#06x}"))
        .collect::<Vec<_>>()
        .join(", ")
}

impl PendingReset {
    pub fn progress(&self, now_faults: &[(String, u32)], now: Instant) -> Progress {
        let still: Vec<&(String, u32)> = now_faults
            .iter()
            .filter(|(d, _)| self.faulted.iter().any(|(f, _)| f == d))
            .collect();
        let cleared: Vec<&(String, u32)> = self
            .faulted
            .iter()
            .filter(|(d, _)| !now_faults.iter().any(|(f, _)| f == d))
            .collect();
        let ms = now.saturating_duration_since(self.started).as_millis();
        if still.is_empty() {
            return Progress::Cleared(format!(
                "fault reset {}: comm-loss faults reset, no fault reported after {ms} ms: {}",
                self.seq,
                list(&cleared)
            ));
        }
        if now.saturating_duration_since(self.started) < RESET_WAIT {
            return Progress::Waiting;
        }
        let mut msg = format!(
            "fault reset {}: still faulted after {ms} ms: {} (not a comm-loss fault, or the \
             drive is offline: a person at the drive must clear it; see the vfd-bridge log)",
            self.seq,
            list(&still)
        );
        if !cleared.is_empty() {
            msg.push_str(&format!("; reset: {}", list(&cleared)));
        }
        Progress::StillFaulted(msg)
    }
}
