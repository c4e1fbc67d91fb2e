//! RS-485 and CAN field buses: Modbus RTU (VFDs and the WT901C485 attitude sensor),
//! slcan and SocketCAN (steering drives), per-model drive register maps, and device
//! emulators that speak the same bytes.
//!
//! Every codec here is sans-IO: bytes in, frames out, time passed in as monotonic
//! microseconds (`now_us: u64`). Nothing reads a clock or blocks; the bridge binaries
//! own the sockets, ptys and clocks.

pub mod can;
pub mod canopen;
pub mod drives;
pub mod emulator;
pub mod modbus;
pub mod slcan;
pub mod socketcan;
pub mod wt901;
