//! The exact bytes of a message, for recordings and replay.
//!
//! Every message of [`crate::msg`] is `#[repr(C)]` plain old data with its padding
//! spelled out as `_reserved` fields (the layout tests pin the sizes), and every bit
//! pattern of every field is a valid value (flags and enums travel as `u8`). So a
//! message *is* its bytes: [`Wire::as_bytes`] borrows them, [`Wire::from_bytes`] copies
//! them back, and a recording that keeps them replays bit for bit. The decoded enums
//! are still checked where they are read (`TryFrom<u8>`), as for a live sample.
//!
//! [`for_each_message!`] lists every message type once, for code that handles all
//! of them (the recorder's channel table, replay's decoders).

use iceoryx2::prelude::ZeroCopySend;

/// A byte string that is not a message of the expected type.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("{type_name}: {got} bytes, expected {expected}")]
pub struct WireError {
    /// The message type it was decoded as.
    pub type_name: &'static str,
    /// `size_of` the type.
    pub expected: usize,
    /// Length of the byte string.
    pub got: usize,
}

/// A message whose bytes are its value.
///
/// # Safety
/// Implement only for `#[repr(C)]` types without implicit padding (padding is an
/// explicit `_reserved` field) whose every bit pattern is a valid value: integers,
/// floats and arrays of those.
pub unsafe trait Wire: Copy + ZeroCopySend + 'static {
    /// The versioned iceoryx2 type name (`fieldctl.RtkSample.v2`).
    fn type_name() -> &'static str {
        // SAFETY: type_name only returns the static string of the derive.
        unsafe { <Self as ZeroCopySend>::type_name() }
    }

    /// The message's bytes, in host (little-endian on every supported target) order.
    fn as_bytes(&self) -> &[u8] {
        // SAFETY: `Self` has no implicit padding (trait contract), so all
        // `size_of::<Self>()` bytes behind `self` are initialised.
        unsafe {
            core::slice::from_raw_parts((self as *const Self).cast::<u8>(), size_of::<Self>())
        }
    }

    /// The message these bytes are, or why they are not one.
    fn from_bytes(bytes: &[u8]) -> Result<Self, WireError> {
        if bytes.len() != size_of::<Self>() {
            return Err(WireError {
                type_name: <Self as Wire>::type_name(),
                expected: size_of::<Self>(),
                got: bytes.len(),
            });
        }
        // SAFETY: the length is checked above; every bit pattern is a valid `Self`
        // (trait contract); `read_unaligned` allows any alignment of `bytes`.
        Ok(unsafe { bytes.as_ptr().cast::<Self>().read_unaligned() })
    }
}

/// Calls `$m!(path::to::Type)` for every message type, in one place (a `$t:ty`
/// fragment matches it).
#[macro_export]
macro_rules! for_each_message {
    ($m:ident) => {
        $m!($crate::msg::RtkSample);
        $m!($crate::msg::ImuSample);
        $m!($crate::msg::DriveCommand);
        $m!($crate::msg::DriveStatus);
        $m!($crate::msg::SteeringCommand);
        $m!($crate::msg::SteeringStatus);
        $m!($crate::msg::PumpCommand);
        $m!($crate::msg::PumpStatus);
        $m!($crate::msg::SafetyState);
        $m!($crate::msg::Heartbeat);
        $m!($crate::msg::KernelStatus);
        $m!($crate::msg::LatencySnapshot);
        $m!($crate::msg::CycleTrace);
        $m!($crate::msg::RecorderStatus);
    };
}

macro_rules! impl_wire {
    ($t:ty) => {
        // SAFETY: every message of `crate::msg` is repr(C) plain old data of integers,
        // floats and arrays of those, padding spelled out (`msg/layout.rs` pins it).
        unsafe impl Wire for $t {}
    };
}

for_each_message!(impl_wire);

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msg::{Heartbeat, RtkSample};

    #[test]
    fn a_message_roundtrips_through_its_bytes_bit_for_bit() {
        let s = RtkSample {
            seq: 7,
            epoch_mono_ns: 1_234_567_890,
            lat_deg: 31.123_456_789_012_3,
            hdop: f32::NAN,
            fix_quality: 4,
            ..Default::default()
        };
        let b = s.as_bytes();
        assert_eq!(b.len(), 88);
        assert_eq!(&b[..8], &7u64.to_le_bytes());
        let back = RtkSample::from_bytes(b).unwrap();
        assert_eq!(back.as_bytes(), b, "NaN payloads survive too");
        assert_eq!(back.lat_deg.to_bits(), s.lat_deg.to_bits());
    }

    #[test]
    fn a_byte_string_of_the_wrong_length_is_refused() {
        let e = Heartbeat::from_bytes(&[0u8; 31]).unwrap_err();
        assert_eq!(e.expected, 88);
        assert_eq!(e.got, 31);
        assert_eq!(e.type_name, "fieldctl.Heartbeat.v2");
        assert!(e.to_string().contains("31 bytes, expected 88"));
    }

    #[test]
    fn every_message_type_has_its_versioned_name() {
        let mut names = Vec::new();
        macro_rules! push {
            ($t:ty) => {
                names.push(<$t as Wire>::type_name())
            };
        }
        for_each_message!(push);
        assert_eq!(names.len(), 14);
        assert!(
            names
                .iter()
                .all(|n| n.starts_with("fieldctl.") && n.contains(".v"))
        );
        let mut d = names.clone();
        d.sort();
        d.dedup();
        assert_eq!(d.len(), names.len(), "type names are unique");
    }
}
