//! The safety state the supervisor publishes (signed), the stop texts, and the
//! heartbeat every process sends.

use iceoryx2::prelude::ZeroCopySend;

use super::*;

/// The supervisor's safety state. Published by the supervisor (periodically, and at
/// once on change) and obeyed by every bridge and the kernel: in `SafeStopped` all
/// drives stop, the pump is off and steering holds, whatever commands say.
///
/// Service: [`crate::names::Names::safety`].
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("fieldctl.SafetyState.v2")]
pub struct SafetyState {
    pub seq: u64,
    pub issued_mono_ns: u64,
    /// +1 on every arm or stop transition. Commands carry the epoch they were computed
    /// under.
    pub epoch: u64,
    /// Reason-specific detail (see [`StopReason`]).
    pub detail: u32,
    /// Instance id of the issuer.
    pub issuer_id: u32,
    /// [`SafetyMode`] code.
    pub mode: u8,
    /// [`StopReason`] code (`None` when armed).
    pub reason: u8,
    /// 1 if the stop is latched until an operator re-arms.
    pub latched: u8,
    /// [`Role`] code of the issuer.
    pub issuer_role: u8,
    /// +1 on every operator fault reset (`fieldctl reset-faults`). A drive bridge
    /// resets its drives' comm-loss faults once per new value, only while
    /// `SafeStopped`.
    pub fault_reset_seq: u32,
    /// Ed25519 signature by this run's supervisor over every other byte of the
    /// message and the instance name (`fieldctl_ipc::auth`). Consumers refuse a state
    /// that does not verify.
    pub signature: [u8; 64],
}

/// Liveness of one process, published at a fixed rate (kernel: every cycle or every
/// few cycles; bridges: >= 10 Hz).
///
/// Service: [`crate::names::Names::heartbeat`].
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("fieldctl.Heartbeat.v2")]
pub struct Heartbeat {
    /// 1 for the first heartbeat of a process, +1 for each one after (a restarted
    /// process starts at 1 again).
    pub seq: u64,
    /// CLOCK_MONOTONIC when the heartbeat was sent, ns (wall time, not scaled by K).
    pub mono_ns: u64,
    /// [`health`] bits.
    pub health: u32,
    /// The sender's process id.
    pub pid: u32,
    /// The number of the device the process serves within its role, where the role
    /// numbers its devices: the tower id for an rtk-bridge (= `RtkSample.tower_id`).
    /// 0 for every other process (kernel, vfd-, can-, imu-bridge, field, test
    /// bridges), which the `<id>` of `hb/<role>/<id>` names. Never the pid.
    pub instance_id: u32,
    /// [`Role`] code.
    pub role: u8,
    pub _reserved: [u8; 3],
    /// Samples this process refused as intrusions so far (bad tag, replay; all
    /// services; `crate::mac`). Filled in by `ports::send`.
    pub auth_refused: u32,
    /// Samples it refused as stale (older than `mac::MAX_AGE_NS` when received).
    pub auth_stale: u32,
    /// The topic of the last intrusion (service name after `fieldctl/<instance>/`),
    /// NUL-padded ASCII.
    pub auth_topic: [u8; crate::mac::TOPIC_LEN],
}

impl Heartbeat {
    /// The heartbeat of this process in `role` (pid filled, `seq` 0: the sender sets
    /// `seq`, `mono_ns` and `health` on each send).
    pub fn of(role: Role, instance_id: u32) -> Self {
        Self {
            pid: std::process::id(),
            instance_id,
            role: role.code(),
            ..Default::default()
        }
    }
}

impl SafetyState {
    /// Decoded mode; an unknown code is treated as `SafeStopped` by [`Self::is_armed`].
    pub fn mode(&self) -> Result<SafetyMode, UnknownCode> {
        SafetyMode::try_from(self.mode)
    }

    /// True only for a well-formed `Armed` state.
    pub fn is_armed(&self) -> bool {
        self.mode == SafetyMode::Armed as u8
    }
}

/// How the kernel encodes `stop_detail` beyond a plain tower/drive index.
pub mod stop_detail {
    /// Drive/steering status of bus `b`: `ACTUATOR + b`.
    pub const ACTUATOR: u32 = 0x100;
    /// The safety state.
    pub const SAFETY: u32 = 0x200;
}

/// A stop reason with its detail, printed for people:
/// `stale sample (tower 2)`, `drive fault (drive 3, code 0x0012)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StopText {
    pub reason: u8,
    pub detail: u32,
}

impl core::fmt::Display for StopText {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        use stop_detail::{ACTUATOR, SAFETY};
        let d = self.detail;
        let Ok(r) = StopReason::try_from(self.reason) else {
            return write!(f, "unknown stop reason {} (detail {d})", self.reason);
        };
        match r {
            StopReason::None => f.write_str("none"),
            StopReason::NotArmed => f.write_str("not armed"),
            StopReason::Operator => f.write_str("operator stop"),
            StopReason::EmergencyStop => f.write_str("emergency stop"),
            StopReason::StaleSample => match d {
                SAFETY => f.write_str("stale sample (safety state)"),
                ACTUATOR..SAFETY => {
                    write!(f, "stale sample (actuator status, bus {})", d - ACTUATOR)
                }
                _ => write!(f, "stale sample (tower {d})"),
            },
            StopReason::FixLost => write!(f, "RTK fix lost (tower {d})"),
            StopReason::SyncLimit => write!(f, "sync limit (tower {d})"),
            StopReason::TrackLimit => f.write_str("track limit"),
            StopReason::LatencyBudget => write!(f, "latency budget ({d} ms)"),
            StopReason::BridgeLost => write!(f, "bridge lost (role {d})"),
            StopReason::DriveFault => {
                write!(
                    f,
                    "drive fault (drive {}, code {:#06x})",
                    d >> 16,
                    d & 0xffff
                )
            }
            StopReason::KernelLost => f.write_str("kernel lost"),
            StopReason::JobDone => f.write_str("job done"),
            StopReason::Shutdown => f.write_str("shutdown"),
            StopReason::ActuatorOffline => write!(f, "actuator offline (drive/wheel {d})"),
            StopReason::SafetyIntrusion => f.write_str("safety state not from the supervisor"),
            StopReason::Other => write!(f, "other (detail {d})"),
        }
    }
}
