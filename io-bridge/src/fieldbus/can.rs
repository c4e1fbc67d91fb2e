//! The bus trait the can-bridge drives, over the classic CAN 2.0 frame of
//! [`fieldctl_codecs::can`] (re-exported here, so `fieldbus::can::CanFrame` stays the
//! path).

use std::time::Duration;

pub use fieldctl_codecs::can::*;

/// A CAN interface with bounded waits (SocketCAN or an slcan adapter).
pub trait CanBus: Send {
    fn send(&mut self, frame: &CanFrame) -> std::io::Result<()>;
    /// Waits at most `timeout`; `Ok(None)` on timeout.
    fn recv(&mut self, timeout: Duration) -> std::io::Result<Option<CanFrame>>;
    fn describe(&self) -> String;
    /// The interface is gone (adapter unplugged, pty closed): every further call fails
    /// or returns nothing, and only reopening it can help.
    fn is_lost(&self) -> bool {
        false
    }
}
