//! SocketCAN back-end through the `socketcan` crate (Linux `can0`, `vcan0`, ...).
//!
//! Frame conversion is unit-tested here; opening an interface needs a CAN netdev,
//! which a plain VM has none of (no `vcan` module), so the end-to-end tests run the
//! can-bridge over slcan instead.

use std::io;
use std::time::Duration;

use socketcan::{EmbeddedFrame, ExtendedId, Id, Socket, StandardId};

use super::can::{CanBus, CanFrame, CanId};

/// Our frame to the socketcan crate's. Infallible: ids and lengths are validated.
pub fn to_socketcan(f: &CanFrame) -> socketcan::CanFrame {
    let id: Id = match f.id() {
        CanId::Standard(v) => Id::Standard(StandardId::new(v).unwrap_or(StandardId::ZERO)),
        CanId::Extended(v) => Id::Extended(ExtendedId::new(v).unwrap_or(ExtendedId::ZERO)),
    };
    let frame = if f.is_remote() {
        socketcan::CanFrame::new_remote(id, f.len())
    } else {
        socketcan::CanFrame::new(id, f.data())
    };
    // Both constructors accept every validated (id, len <= 8).
    frame.unwrap_or_else(|| unreachable!("validated CAN frame rejected"))
}

/// The socketcan crate's frame to ours; error frames give `None`.
pub fn from_socketcan(f: &socketcan::CanFrame) -> Option<CanFrame> {
    if let socketcan::CanFrame::Error(_) = f {
        return None;
    }
    let id = match f.id() {
        Id::Standard(s) => CanId::Standard(s.as_raw()),
        Id::Extended(e) => CanId::Extended(e.as_raw()),
    };
    if f.is_remote_frame() {
        CanFrame::remote_frame(id, f.dlc().min(8) as u8).ok()
    } else {
        CanFrame::data_frame(id, f.data()).ok()
    }
}

/// A raw CAN socket bound to one interface.
pub struct SocketCanBus {
    sock: socketcan::CanSocket,
    ifname: String,
}

impl SocketCanBus {
    pub fn open(ifname: &str) -> io::Result<Self> {
        let sock = socketcan::CanSocket::open(ifname)
            .map_err(|e| io::Error::new(e.kind(), format!("SocketCAN interface {ifname}: {e}")))?;
        Ok(Self {
            sock,
            ifname: ifname.to_owned(),
        })
    }
}

impl CanBus for SocketCanBus {
    fn send(&mut self, frame: &CanFrame) -> io::Result<()> {
        self.sock.write_frame(&to_socketcan(frame))
    }

    fn recv(&mut self, timeout: Duration) -> io::Result<Option<CanFrame>> {
        match self.sock.read_frame_timeout(timeout) {
            Ok(f) => Ok(from_socketcan(&f)),
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::TimedOut | io::ErrorKind::WouldBlock
                ) =>
            {
                Ok(None)
            }
            Err(e) => Err(e),
        }
    }

    fn describe(&self) -> String {
        format!("socketcan {}", self.ifname)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn conversion_round_trips() {
        let ours = [
            CanFrame::data_frame(CanId::Standard(0x182), &[1, 2, 3, 4, 5, 6]).unwrap(),
            CanFrame::data_frame(CanId::Extended(0x1ABC_DEF0), &[0xFF]).unwrap(),
            CanFrame::remote_frame(CanId::Standard(0x701), 1).unwrap(),
            CanFrame::data_frame(CanId::Standard(0), &[]).unwrap(),
        ];
        for f in ours {
            let s = to_socketcan(&f);
            assert_eq!(s.is_extended(), matches!(f.id(), CanId::Extended(_)));
            assert_eq!(from_socketcan(&s), Some(f));
        }
    }

    #[test]
    fn error_frames_are_dropped() {
        let e = socketcan::CanErrorFrame::new_error(0x0000_0004, &[0; 8]).unwrap();
        assert_eq!(from_socketcan(&socketcan::CanFrame::Error(e)), None);
    }

    #[test]
    fn missing_interface_is_a_clear_error() {
        // This machine has no CAN netdev (and no vcan module); opening must fail with
        // the interface named, not panic.
        let err = SocketCanBus::open("fieldctl-nocan0")
            .err()
            .expect("no such interface");
        assert!(err.to_string().contains("fieldctl-nocan0"), "{err}");
    }
}
