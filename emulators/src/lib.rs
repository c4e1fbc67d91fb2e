//! fieldctl device emulators: library components that speak the real wire protocols
//! (the [`fieldctl_codecs`] codecs), for the simulator's plant and the process tests.
//!
//! - [`fieldbus`]: a Modbus RTU bus of VFD slaves with WT901C485 attitude sensors
//!   ([`fieldbus::VfdSlave`]), an slcan adapter with four CANopen steering nodes
//!   ([`fieldbus::SteerNode`]), and [`fieldbus::Served`] to serve either on a pty or
//!   TCP link;
//! - [`gnss`]: a dual-antenna RTK receiver ([`gnss::RtkEmulator`]) writing NMEA,
//!   Unicore and UBX epochs into a caller buffer;
//! - the `rtk-emulator` binary: that receiver on a pty or TCP, scripted from the
//!   command line.
//!
//! Time is monotonic microseconds passed in; nothing here reads a clock except the
//! binary.

#![forbid(unsafe_code)]

pub mod fieldbus;
pub mod gnss;
