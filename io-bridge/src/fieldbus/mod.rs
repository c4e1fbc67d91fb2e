//! RS-485 and CAN field buses: Modbus RTU (VFDs and the WT901C485 attitude sensor),
//! slcan and SocketCAN (steering drives). The device emulators that speak the same
//! bytes are the `fieldctl-emulators` crate (a dev-dependency here).
//!
//! The pure wire codecs (Modbus RTU, slcan, the CAN frame, CANopen, WT901, the drive
//! register maps) live in [`fieldctl_codecs`] and are re-exported here as
//! `fieldbus::modbus`, `fieldbus::slcan`, `fieldbus::canopen`, `fieldbus::wt901`,
//! `fieldbus::drives` (and the frame types in `fieldbus::can`), so those paths stay.
//!
//! Every codec is sans-IO: bytes in, frames out, time passed in as monotonic
//! microseconds (`now_us: u64`). Nothing reads a clock or blocks; the bridge binaries
//! own the sockets, ptys and clocks.

pub mod can;
pub mod can_bridge;
pub mod config;
pub mod imu;
pub mod port_lock;
pub mod process;
pub mod safety_watch;
pub mod slcan_bus;
pub mod socketcan;
pub mod steer;
pub mod vfd_bridge;
pub mod vfd_bus;
pub mod vfd_config;

pub use fieldctl_codecs::{canopen, drives, modbus, slcan, wt901};

// The unit tests of the buses run against the emulators under their old path.
#[cfg(test)]
pub(crate) use fieldctl_emulators::fieldbus as emulator;
