//! fieldctl I/O bridges: sans-IO field-bus codecs and the glue that runs them.
//!
//! Codecs take bytes in and give frames out; time is passed in, never read. Every
//! decoder is total: arbitrary bytes give frames or structured errors, never a
//! panic, and buffers are fixed-size.

// Config toolkit of every bridge: the error naming the dotted key, range checks.
pub mod config;
// RTK path: NMEA 0183, Unicore ASCII, u-blox UBX, and the receiver emulator.
pub mod gnss;
// RS-485 / CAN path: Modbus RTU, slcan, SocketCAN, drive register maps, WT901C485.
pub mod fieldbus;
// Health from delivery: dropped/refused share over a window, throttled logs.
pub mod health;
// Serial, TCP (client with back-off, server with allowlist), pty pairs.
pub mod transport;
