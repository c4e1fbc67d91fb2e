//! The message contract: `#[repr(C)]`, zero-copy payloads exchanged over iceoryx2.
//!
//! Rules every type here follows:
//! - plain old data only (integers, floats, fixed arrays), no pointers, no `bool`
//!   (a flag is a `u8`, 0 or 1, so a foreign writer cannot create an invalid value);
//! - enums travel as `u8` codes; decode them with the `TryFrom<u8>` impls, which reject
//!   unknown codes instead of guessing;
//! - every message has `seq: u64` (per publisher, +1 per sample, starts at 1) and the
//!   CLOCK_MONOTONIC stamps it needs, in nanoseconds ([`crate::time::monotonic_ns`]);
//! - the iceoryx2 type name carries a version (`fieldctl.RtkSample.v1`). iceoryx2 only
//!   compares name, size and alignment when a port connects, so **any layout change
//!   must bump the version in the name** ([`layout`] tests pin size and alignment);
//! - units are in the field names where they are not SI (`_deg`, `_hz`, `_ms`, `_ns`).
//!
//! By family: `codes` (the `u8` enums and health bits), `sensors` (RTK, IMU),
//! `actuators` (drives, steering, pump), `safety` (safety state, stop texts,
//! heartbeat), `kernel` (kernel status, latency snapshot, cycle trace), `recorder`
//! (the flight recorder's status); all re-exported here, so
//! every type is `fieldctl_ipc::msg::X` (and `fieldctl_ipc::X`). The message structs are
//! layout tables: each field is part of the wire format.

/// Most towers (RTK receivers) one machine carries: main tower + up to 7 sub-towers.
pub const MAX_TOWERS: usize = 8;
/// Most VFDs one drive bus carries in one [`DriveCommand`] / [`DriveStatus`].
pub const MAX_DRIVES: usize = 16;
/// Steered wheels of the 4WS sprayer.
pub const MAX_WHEELS: usize = 4;
/// Histogram summaries one [`LatencySnapshot`] carries.
pub const MAX_HISTOGRAMS: usize = 8;

macro_rules! u8_enum {
    ($(#[$m:meta])* pub enum $name:ident { $($(#[$vm:meta])* $var:ident = $val:expr),+ $(,)? }) => {
        $(#[$m])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
        #[repr(u8)]
        pub enum $name { $($(#[$vm])* $var = $val),+ }

        impl $name {
            /// All variants, in code order.
            pub const ALL: &'static [$name] = &[$($name::$var),+];

            /// The wire code.
            #[inline]
            pub const fn code(self) -> u8 { self as u8 }

            /// A short lowercase name for logs and the CLI.
            pub const fn as_str(self) -> &'static str {
                match self { $($name::$var => stringify!($var)),+ }
            }
        }

        impl TryFrom<u8> for $name {
            type Error = UnknownCode;
            fn try_from(v: u8) -> Result<Self, UnknownCode> {
                match v {
                    $($val => Ok($name::$var),)+
                    _ => Err(UnknownCode { kind: stringify!($name), code: v }),
                }
            }
        }

        impl From<$name> for u8 {
            fn from(v: $name) -> u8 { v as u8 }
        }
    };
}

/// `Default` impls are the zero state, except for the messages that are safe states.
macro_rules! zeroed_default {
    ($($t:ty),+) => {$(
        impl Default for $t {
            fn default() -> Self {
                // SAFETY: the type is repr(C) plain old data of integers, floats and
                // arrays of those; the all-zero bit pattern is a valid value.
                unsafe { core::mem::zeroed() }
            }
        }
    )+};
}

mod actuators;
mod codes;
mod kernel;
mod recorder;
mod safety;
mod sensors;

pub use actuators::*;
pub use codes::*;
pub use kernel::*;
pub use recorder::*;
pub use safety::*;
pub use sensors::*;

zeroed_default!(
    RtkSample,
    ImuSample,
    DriveSetpoint,
    DriveCommand,
    DriveFeedback,
    DriveStatus,
    WheelSetpoint,
    SteeringCommand,
    WheelFeedback,
    SteeringStatus,
    PumpCommand,
    PumpStatus,
    SafetyState,
    Heartbeat,
    TowerStatus,
    KernelStatus,
    HistogramSummary,
    LatencySnapshot,
    CycleTrace,
    RecorderStatus
);

#[cfg(test)]
mod layout;
