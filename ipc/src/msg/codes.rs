//! Wire codes: the `u8` enums every message carries (fix quality, epoch source,
//! roles, modes, stop reasons, histogram kinds) and the heartbeat health bits.

/// A `u8` that is not a known code of the enum `kind`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("unknown {kind} code {code}")]
pub struct UnknownCode {
    /// Enum name.
    pub kind: &'static str,
    /// The code received.
    pub code: u8,
}

u8_enum! {
    /// GNSS fix quality, the NMEA GGA quality indicator values.
    pub enum FixQuality {
        None = 0,
        Gps = 1,
        Dgps = 2,
        RtkFixed = 4,
        RtkFloat = 5,
        DeadReckoning = 6,
    }
}

u8_enum! {
    /// What [`RtkSample::receiver_time_ms`] counts.
    pub enum ReceiverTimeBase {
        /// Receiver gave no time.
        None = 0,
        /// GPS time of week, ms (wraps weekly).
        GpsTowMs = 1,
        /// UTC, ms since the Unix epoch.
        UnixUtcMs = 2,
        /// UTC time of day, ms since midnight (NMEA without a date).
        UtcTimeOfDayMs = 3,
        /// Plant time of the simulator, ms since the scenario start.
        SimMs = 4,
    }
}

u8_enum! {
    /// How [`RtkSample::epoch_mono_ns`] was obtained (docs/deployment.md, "Clock
    /// discipline").
    pub enum EpochSource {
        /// Not set (a producer that predates epoch stamps); treat the sample as unusable.
        Unknown = 0,
        /// The receiver's UTC of the solution, mapped onto CLOCK_MONOTONIC through the
        /// host's GNSS-disciplined CLOCK_REALTIME.
        ReceiverUtc = 1,
        /// The receiver's time of the solution, mapped through the simulated field's
        /// published clock relation (exact by construction).
        SimField = 2,
        /// No usable receiver time: arrival time minus a configured worst-case link
        /// delay.
        AssumedDelay = 3,
    }
}

u8_enum! {
    /// Drive direction. Forward moves the machine along A->B (irrigator) or forward
    /// (sprayer wheel).
    pub enum Direction {
        Forward = 0,
        Reverse = 1,
    }
}

u8_enum! {
    /// The supervisor's verdict, obeyed by every bridge and the kernel.
    pub enum SafetyMode {
        /// Everything stopped, pump off, steering held. The power-on state.
        SafeStopped = 0,
        /// An operator armed the machine; commands may drive.
        Armed = 1,
    }
}

u8_enum! {
    /// Why the machine stopped (or is stopping). Shared by [`SafetyState`] and
    /// [`KernelStatus`].
    pub enum StopReason {
        /// Not stopped.
        None = 0,
        /// Never armed since start.
        NotArmed = 1,
        /// Operator requested a stop.
        Operator = 2,
        /// Emergency stop input.
        EmergencyStop = 3,
        /// A sensor sample is older than its limit (detail: tower/sensor index).
        StaleSample = 4,
        /// RTK fix quality dropped below the required level (detail: tower index).
        FixLost = 5,
        /// Sub-tower sync error beyond the field limit (detail: tower index).
        SyncLimit = 6,
        /// Lateral/heading error beyond the limit.
        TrackLimit = 7,
        /// Sensor-to-actuator latency beyond the budget (detail: latency ms).
        LatencyBudget = 8,
        /// A bridge process died or stopped its heartbeat (detail: role code).
        BridgeLost = 9,
        /// A drive reported a fault (detail: drive id << 16 | fault code).
        DriveFault = 10,
        /// The kernel stopped its heartbeat or overran badly.
        KernelLost = 11,
        /// Job finished (route done).
        JobDone = 12,
        /// Shutdown of the stack (SIGTERM).
        Shutdown = 13,
        /// Drive or steering status shows it is not executing commands (offline).
        ActuatorOffline = 14,
        /// A safety state that is not this run's supervisor's was seen (a second
        /// publisher on `safety`, a forged or replayed state).
        SafetyIntrusion = 15,
        /// Anything else; see detail.
        Other = 255,
    }
}

u8_enum! {
    /// Process roles, used in heartbeats, node names and service names.
    pub enum Role {
        Kernel = 1,
        Supervisor = 2,
        RtkBridge = 3,
        ImuBridge = 4,
        VfdBridge = 5,
        CanBridge = 6,
        Sim = 7,
        Cli = 8,
        Bench = 9,
        /// The flight recorder (`fieldctl-recorder`): subscribes only.
        Recorder = 10,
    }
}

impl Role {
    /// The path segment used in names (`kernel`, `rtk-bridge`, ...).
    pub const fn slug(self) -> &'static str {
        match self {
            Role::Kernel => "kernel",
            Role::Supervisor => "supervisor",
            Role::RtkBridge => "rtk-bridge",
            Role::ImuBridge => "imu-bridge",
            Role::VfdBridge => "vfd-bridge",
            Role::CanBridge => "can-bridge",
            Role::Sim => "sim",
            Role::Cli => "cli",
            Role::Bench => "bench",
            Role::Recorder => "recorder",
        }
    }
}

u8_enum! {
    /// The kernel's own operating mode.
    pub enum KernelMode {
        /// Ports open, waiting for first samples / arming.
        Starting = 0,
        /// Computing commands from fresh samples.
        Running = 1,
        /// Commanding stop because an input is stale or invalid (see stop reason).
        Holding = 2,
        /// Commanding stop because the supervisor's safety state is SafeStopped.
        SafeStopped = 3,
        /// Job finished, commanding stop.
        Done = 4,
        /// Shutting down.
        Stopping = 5,
    }
}

u8_enum! {
    /// Histograms of a [`LatencySnapshot`].
    pub enum HistogramKind {
        /// Wake-up lateness of the periodic loop vs its absolute deadline.
        WakeLateness = 0,
        /// Compute time of one step (drain + estimate + control + publish).
        StepCompute = 1,
        /// Age of the sensor sample when the kernel used it.
        SampleAge = 2,
        /// Sensor sample measurement epoch to drive/steering write acknowledgement (the
        /// end-to-end figure the budget applies to).
        SensorToActuator = 3,
        /// Bridge: request to response on the field bus.
        BusRoundTrip = 4,
        /// Anything a bench measures.
        Custom = 7,
        /// Stage 1 of the budget: measurement epoch -> bridge receive (receiver
        /// output, DTU, 4G link, serial line).
        StageLink = 8,
        /// Stage 2: bridge receive -> publish (decode, epoch merge).
        StageBridge = 9,
        /// Stage 3: bridge publish -> the kernel cycle that used the sample (IPC and
        /// the wait for the kernel's next period).
        StageIpcWait = 10,
        /// Stage 5: kernel command publish -> the drive's write acknowledgement (bridge
        /// wait and bus write). Stage 4, the kernel's step, is `StepCompute`.
        StageBus = 11,
    }
}

/// Health flag bits of [`Heartbeat::health`].
pub mod health {
    /// Process works normally.
    pub const OK: u32 = 1 << 0;
    /// Process has lost (part of) its field device or input.
    pub const DEGRADED: u32 = 1 << 1;
    /// RT setup (priority, mlockall, pinning) was refused and continued under Warn.
    pub const RT_DEGRADED: u32 = 1 << 2;
    /// Loop overran since the last heartbeat.
    pub const OVERRUN: u32 = 1 << 3;
    /// An input is stale.
    pub const STALE_INPUT: u32 = 1 << 4;
    /// A field device reports a fault.
    pub const DEVICE_FAULT: u32 = 1 << 5;
    /// Process is shutting down.
    pub const STOPPING: u32 = 1 << 6;
    /// A safety state failed verification (not signed by this run's supervisor, or
    /// a replayed epoch): someone else publishes on `safety`. The process acts as on
    /// `SafeStopped` and the supervisor latches a safe stop.
    pub const FORGED_SAFETY: u32 = 1 << 7;
    /// Input samples are being refused as implausible for the configured machine
    /// (height band, position jump, time, DOP/sigma). Refused samples are never
    /// published.
    pub const IMPLAUSIBLE_INPUT: u32 = 1 << 8;
    /// A network input's peer was replaced (a takeover) within the last few seconds.
    pub const PEER_TAKEOVER: u32 = 1 << 9;
    /// The device delivers, the bridge drops or the device refuses: over the last
    /// window (5 s) more than 5 % (and at least 3) of what was offered was dropped
    /// (late or unmatched messages, exception replies). Comes with `DEGRADED`.
    pub const DROPPING_INPUT: u32 = 1 << 10;
    /// An actuator bridge refused a run setpoint at the last point within the last
    /// window (5 s): its source epoch plus the device's worst write-and-acknowledge
    /// time would have exceeded the latency budget, so the device's safe command was
    /// written instead. Comes with `DEGRADED`.
    pub const LATE_SETPOINT: u32 = 1 << 11;
    /// A sample on one of the process's subscriptions failed message authentication
    /// (not sealed with this run's key for that service, or a replay; `crate::mac`)
    /// within the last 2 s. The sample was refused; the supervisor latches a stop
    /// naming the process and `Heartbeat::auth_topic`.
    pub const FORGED_INPUT: u32 = 1 << 15;
    /// An rtk-bridge refuses solutions whose receiver time is ahead of the host clock
    /// by more than the clock-discipline tolerance (`[clock] max_lead_ms`), or
    /// stepped ahead, for several epochs in a row with none published in between
    /// (a single glitch does not set it). Comes with `IMPLAUSIBLE_INPUT | DEGRADED`;
    /// the supervisor stops the machine on it (cause `receiver_clock_ahead`).
    pub const CLOCK_AHEAD: u32 = 1 << 12;
}
