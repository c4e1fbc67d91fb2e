//! fieldctl's sans-IO wire codecs, `no_std` and allocation-free: NMEA 0183, Unicore
//! ASCII and u-blox UBX ([`gnss`]), Modbus RTU frames, master and slave ([`modbus`]),
//! slcan ([`slcan`]), the classic CAN frame ([`can`]), the steering drives' CANopen
//! mapping ([`canopen`]), the VFDs' Modbus register maps ([`drives`]) and the
//! WT901C485 attitude sensor ([`wt901`]).
//!
//! # The one shape
//!
//! Every message follows the same two rules:
//!
//! - **parse**: bytes in, a typed message or a structured error out
//!   (`fn parse_x(&[u8]) -> Result<X, Error>`); never a panic, whatever the bytes;
//! - **emit**: a typed message written into a buffer the caller owns, the length
//!   written or a structured error out (`fn encode_x(&X, &mut [u8]) -> Result<usize,
//!   Error>`); nothing allocates.
//!
//! Time is passed in as monotonic microseconds (`now_us: u64`) where a state machine
//! needs it (the Modbus master's timeouts, the RTU silences); nothing here reads a
//! clock, blocks or touches a file descriptor. The I/O (serial ports, TCP, ptys,
//! SocketCAN, the `CanBus` trait) lives in `io-bridge`.
//!
//! Where a codec differs from the shape today, and why:
//!
//! - byte-at-a-time framers ([`slcan::Decoder::push`], [`modbus::SlaveCodec::push`],
//!   [`modbus::Master::feed`]) return `Option<..>`: "no complete frame yet" is not an
//!   error. The slave codec counts bad frames in its stats instead of returning them
//!   (a slave stays silent on a bad frame, per the serial-line spec);
//! - encoders whose output has a fixed upper bound take a fixed-size array and cannot
//!   fail on length ([`slcan::encode_frame`], [`modbus::serve`],
//!   [`modbus::encode_exception`] return `usize`; [`modbus::Request::encode`] takes
//!   `&mut [u8; MAX_FRAME]`); UBX payloads are returned by value
//!   ([`gnss::ubx::NavPvt::encode_payload`]) and framed by [`gnss::ubx::encode_frame`];
//! - register- and frame-level maps are not byte codecs: [`wt901::decode`] takes
//!   registers and returns `Option`, [`canopen::FrameMap`] builds and matches
//!   [`can::CanFrame`]s (`decode_*` return `Option`: a frame for another node is not
//!   an error).
//!
//! Floats use [`libm`] where `core` has no method (`floor`, `round`), with the same
//! results as the `std` methods they replace.

#![cfg_attr(not(test), no_std)]
#![forbid(unsafe_code)]

pub mod can;
pub mod canopen;
pub mod drives;
pub mod gnss;
pub mod modbus;
pub mod slcan;
pub mod wt901;
