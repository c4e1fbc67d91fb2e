//! GNSS receiver glue: a streaming decoder over NMEA 0183, Unicore ASCII and u-blox
//! UBX, the epoch merger, the plausibility gate, the receiver clock and the bridge.
//! The receiver emulator is `fieldctl_emulators::gnss`.
//!
//! The wire codecs themselves live in [`fieldctl_codecs::gnss`] and are re-exported
//! here (modules `nmea`, `unicore`, `ubx` and the shared types), so
//! `io_bridge::gnss::nmea::...` and `io_bridge::gnss::DecodeError` stay the paths.
//!
//! Units: angles in degrees as the receivers send them (latitude/longitude
//! positive north/east, heading clockwise from true north, 0..360), distances in
//! metres, speeds in m/s unless a field name says otherwise (`_knots`, `_kmh`).
//! Conversion to radians and to the local navigation frame happens downstream.
//!
//! Decoding never allocates and never panics: every decoder is total over its
//! input and reports structured [`DecodeError`]s. Frames are bounded by
//! [`stream::MAX_ASCII_LINE`] and [`stream::MAX_UBX_PAYLOAD`].

pub mod bridge;
pub mod clock;
pub mod epoch;
pub mod gate;
pub mod plausible;
pub mod run;
pub mod stream;

pub use fieldctl_codecs::gnss::{
    Date, DecodeError, EncodeError, ErrorClass, FixQuality, MessageKind, Protocol, Talker, UtcTime,
    nmea, ubx, unicore,
};
pub use stream::{Decoder, Message};

// The unit tests here run against the receiver emulator under its old path.
#[cfg(test)]
pub(crate) use fieldctl_emulators::gnss as emulator;
