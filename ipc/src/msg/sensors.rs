//! Sensor samples the bridges publish: RTK fixes and IMU readings.

use iceoryx2::prelude::ZeroCopySend;

use super::*;

/// One RTK receiver fix (one per tower on the irrigator, one on the sprayer).
///
/// Service: [`crate::names::Names::rtk`]. Published by the rtk bridge for every
/// position/heading solution it decodes whose time it could place (docs/ipc.md).
///
/// Three stamps on CLOCK_MONOTONIC split the sample's way to the kernel into stages:
/// `epoch_mono_ns` (the measurement) -> `receive_mono_ns` (link: receiver, DTU, 4G)
/// -> `publish_mono_ns` (bridge: decode and epoch merge). Staleness and the 440 ms
/// budget are counted from `epoch_mono_ns`.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("fieldctl.RtkSample.v2")]
pub struct RtkSample {
    pub seq: u64,
    /// The measurement epoch of the solution on this host's CLOCK_MONOTONIC (see
    /// `epoch_source` for how it was obtained).
    pub epoch_mono_ns: u64,
    /// When the bridge finished reading the solution from the wire (CLOCK_MONOTONIC).
    pub receive_mono_ns: u64,
    /// When the bridge published the sample (CLOCK_MONOTONIC).
    pub publish_mono_ns: u64,
    /// Receiver time of the solution, see `time_base`. Control uses this for dt.
    pub receiver_time_ms: u64,
    /// WGS-84 latitude, degrees, north positive.
    pub lat_deg: f64,
    /// WGS-84 longitude, degrees, east positive.
    pub lon_deg: f64,
    /// Ellipsoidal height, m.
    pub height_m: f64,
    /// Dual-antenna heading, degrees clockwise from true north, [0, 360).
    pub heading_deg: f64,
    /// Horizontal dilution of precision (NaN if unknown).
    pub hdop: f32,
    /// Heading standard deviation, degrees (NaN if unknown).
    pub heading_std_deg: f32,
    /// Tower index on the machine (0 = main tower).
    pub tower_id: u8,
    /// Receiver index within the bridge (for multi-receiver bridges).
    pub receiver_id: u8,
    /// [`FixQuality`] code.
    pub fix_quality: u8,
    /// Satellites used.
    pub satellites: u8,
    /// 1 if `heading_deg` is a valid dual-antenna heading.
    pub heading_valid: u8,
    /// [`ReceiverTimeBase`] code.
    pub time_base: u8,
    /// [`EpochSource`] code.
    pub epoch_source: u8,
    pub _reserved: [u8; 1],
}

/// Attitude sensor sample (sprayer WT901C485 or similar), degrees.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("fieldctl.ImuSample.v1")]
pub struct ImuSample {
    pub seq: u64,
    pub receive_mono_ns: u64,
    /// Roll, pitch, yaw, degrees (yaw clockwise from north if the sensor is aligned).
    pub roll_deg: f64,
    pub pitch_deg: f64,
    pub yaw_deg: f64,
    /// Angular rates about x, y, z, degrees/s.
    pub roll_rate_dps: f64,
    pub pitch_rate_dps: f64,
    pub yaw_rate_dps: f64,
    pub imu_id: u8,
    /// 1 if the values are valid.
    pub valid: u8,
    pub _reserved: [u8; 6],
}

impl RtkSample {
    /// Decoded fix quality.
    pub fn fix(&self) -> Result<FixQuality, UnknownCode> {
        FixQuality::try_from(self.fix_quality)
    }

    /// The measurement epoch on CLOCK_MONOTONIC, `None` for a sample whose producer
    /// did not place it (unknown source or a zero stamp): such a sample is never fresh.
    pub fn epoch_ns(&self) -> Option<u64> {
        match EpochSource::try_from(self.epoch_source) {
            Ok(EpochSource::Unknown) | Err(_) => None,
            Ok(_) if self.epoch_mono_ns == 0 => None,
            Ok(_) => Some(self.epoch_mono_ns),
        }
    }
}
