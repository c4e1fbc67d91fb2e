//! Service and node naming with a machine-instance prefix.
//!
//! Every service of one machine lives under `fieldctl/<instance>/`, so two machines
//! (or two test runs) on one PC never share a service. Names are built here only; see
//! `docs/ipc.md` for the full table.
//!
//! A *segment* (instance, receiver, bus, process id) is 1..=32 characters of
//! `[a-z0-9_-]`, starting with a letter or digit.

use core::fmt;
use core::marker::PhantomData;

use crate::msg::{
    CycleTrace, DriveCommand, DriveStatus, Heartbeat, ImuSample, KernelStatus, LatencySnapshot,
    PumpCommand, PumpStatus, RecorderStatus, Role, RtkSample, SafetyState, SteeringCommand,
    SteeringStatus,
};
use crate::ports::Qos;

/// Root of every fieldctl service name.
pub const ROOT: &str = "fieldctl";
/// Longest allowed segment.
pub const MAX_SEGMENT_LEN: usize = 32;

/// A name segment that failed validation.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("invalid {what} {value:?}: {reason} (allowed: 1..={max} chars of [a-z0-9_-], starting with [a-z0-9])", max = MAX_SEGMENT_LEN)]
pub struct NameError {
    /// Which segment (`instance`, `bus`, ...).
    pub what: &'static str,
    /// The rejected value.
    pub value: String,
    /// Why.
    pub reason: &'static str,
}

/// Validate one path segment.
pub fn validate_segment(what: &'static str, value: &str) -> Result<(), NameError> {
    let err = |reason| NameError {
        what,
        value: value.to_owned(),
        reason,
    };
    if value.is_empty() {
        return Err(err("empty"));
    }
    if value.len() > MAX_SEGMENT_LEN {
        return Err(err("too long"));
    }
    let first = value.as_bytes()[0];
    if !(first.is_ascii_lowercase() || first.is_ascii_digit()) {
        return Err(err("must start with a lowercase letter or digit"));
    }
    if !value
        .bytes()
        .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'_' || b == b'-')
    {
        return Err(err("contains a character outside [a-z0-9_-]"));
    }
    Ok(())
}

/// A validated machine-instance name (e.g. `pivot-north`).
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct Instance(String);

impl Instance {
    /// Validate `name`.
    pub fn new(name: &str) -> Result<Self, NameError> {
        validate_segment("instance", name)?;
        Ok(Self(name.to_owned()))
    }

    /// The name.
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl fmt::Display for Instance {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

/// A typed service: its full name and the QoS every participant opens it with.
pub struct Topic<T> {
    name: String,
    qos: Qos,
    _payload: PhantomData<fn() -> T>,
}

impl<T> Topic<T> {
    fn new(name: String, qos: Qos) -> Self {
        Self {
            name,
            qos,
            _payload: PhantomData,
        }
    }

    /// Full service name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Quality of service of this topic.
    pub fn qos(&self) -> Qos {
        self.qos
    }
}

impl<T> Clone for Topic<T> {
    fn clone(&self) -> Self {
        Self::new(self.name.clone(), self.qos)
    }
}

impl<T> fmt::Debug for Topic<T> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Topic")
            .field("name", &self.name)
            .field("qos", &self.qos)
            .finish()
    }
}

/// Builds every service and node name of one machine instance.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Names {
    instance: Instance,
}

impl Names {
    /// Names under `fieldctl/<instance>/`.
    pub fn new(instance: Instance) -> Self {
        Self { instance }
    }

    /// Validate `instance` and build.
    pub fn for_instance(instance: &str) -> Result<Self, NameError> {
        Ok(Self::new(Instance::new(instance)?))
    }

    /// The instance.
    pub fn instance(&self) -> &Instance {
        &self.instance
    }

    fn path(&self, rest: &str) -> String {
        format!("{ROOT}/{}/{rest}", self.instance)
    }

    /// `fieldctl/<instance>/rtk/<receiver>`: one RTK receiver.
    pub fn rtk(&self, receiver: &str) -> Result<Topic<RtkSample>, NameError> {
        validate_segment("receiver", receiver)?;
        Ok(Topic::new(
            self.path(&format!("rtk/{receiver}")),
            Qos::SENSOR,
        ))
    }

    /// The receiver name of tower `i` by convention: `tower<i>` (0 = main tower; the
    /// sprayer's single receiver is `tower0` too).
    pub fn tower_receiver(i: usize) -> String {
        format!("tower{i}")
    }

    /// `fieldctl/<instance>/rtk/tower<i>`.
    pub fn rtk_tower(&self, i: usize) -> Topic<RtkSample> {
        Topic::new(self.path(&format!("rtk/tower{i}")), Qos::SENSOR)
    }

    /// `fieldctl/<instance>/imu/<id>`.
    pub fn imu(&self, id: &str) -> Result<Topic<ImuSample>, NameError> {
        validate_segment("imu", id)?;
        Ok(Topic::new(self.path(&format!("imu/{id}")), Qos::SENSOR))
    }

    /// `fieldctl/<instance>/drive/<bus>/cmd`: setpoints of every VFD on `bus`.
    pub fn drive_cmd(&self, bus: &str) -> Result<Topic<DriveCommand>, NameError> {
        validate_segment("bus", bus)?;
        Ok(Topic::new(
            self.path(&format!("drive/{bus}/cmd")),
            Qos::COMMAND,
        ))
    }

    /// `fieldctl/<instance>/drive/<bus>/status`.
    pub fn drive_status(&self, bus: &str) -> Result<Topic<DriveStatus>, NameError> {
        validate_segment("bus", bus)?;
        Ok(Topic::new(
            self.path(&format!("drive/{bus}/status")),
            Qos::SENSOR,
        ))
    }

    /// `fieldctl/<instance>/steer/<bus>/cmd`.
    pub fn steer_cmd(&self, bus: &str) -> Result<Topic<SteeringCommand>, NameError> {
        validate_segment("bus", bus)?;
        Ok(Topic::new(
            self.path(&format!("steer/{bus}/cmd")),
            Qos::COMMAND,
        ))
    }

    /// `fieldctl/<instance>/steer/<bus>/status`.
    pub fn steer_status(&self, bus: &str) -> Result<Topic<SteeringStatus>, NameError> {
        validate_segment("bus", bus)?;
        Ok(Topic::new(
            self.path(&format!("steer/{bus}/status")),
            Qos::SENSOR,
        ))
    }

    /// `fieldctl/<instance>/pump/cmd`.
    pub fn pump_cmd(&self) -> Topic<PumpCommand> {
        Topic::new(self.path("pump/cmd"), Qos::COMMAND)
    }

    /// `fieldctl/<instance>/pump/status`.
    pub fn pump_status(&self) -> Topic<PumpStatus> {
        Topic::new(self.path("pump/status"), Qos::SENSOR)
    }

    /// `fieldctl/<instance>/safety`: the supervisor's safety state.
    pub fn safety(&self) -> Topic<SafetyState> {
        Topic::new(self.path("safety"), Qos::SAFETY)
    }

    /// `fieldctl/<instance>/hb/<role>/<id>`.
    pub fn heartbeat(&self, role: Role, id: &str) -> Result<Topic<Heartbeat>, NameError> {
        validate_segment("process id", id)?;
        Ok(Topic::new(
            self.path(&format!("hb/{}/{id}", role.slug())),
            Qos::STATUS,
        ))
    }

    /// `fieldctl/<instance>/kernel/status`.
    pub fn kernel_status(&self) -> Topic<KernelStatus> {
        Topic::new(self.path("kernel/status"), Qos::STATUS)
    }

    /// `fieldctl/<instance>/kernel/trace`: what each kernel cycle consumed (replay).
    pub fn kernel_trace(&self) -> Topic<CycleTrace> {
        Topic::new(self.path("kernel/trace"), Qos::TRACE)
    }

    /// `fieldctl/<instance>/recorder/status`: the flight recorder's current file and
    /// counts.
    pub fn recorder_status(&self) -> Topic<RecorderStatus> {
        Topic::new(self.path("recorder/status"), Qos::STATUS)
    }

    /// `fieldctl/<instance>/latency/<role>/<id>`.
    pub fn latency(&self, role: Role, id: &str) -> Result<Topic<LatencySnapshot>, NameError> {
        validate_segment("process id", id)?;
        Ok(Topic::new(
            self.path(&format!("latency/{}/{id}", role.slug())),
            Qos::STATUS,
        ))
    }

    /// Node name `fieldctl/<instance>/<role>/<id>` (iceoryx2 node names are for
    /// diagnostics; uniqueness of a role is enforced by [`crate::lock::InstanceLock`]).
    pub fn node_name(&self, role: Role, id: &str) -> Result<String, NameError> {
        validate_segment("process id", id)?;
        Ok(self.path(&format!("{}/{id}", role.slug())))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn segments_are_validated() {
        assert!(Instance::new("pivot-north_2").is_ok());
        assert!(Instance::new("0abc").is_ok());
        for bad in ["", "Pivot", "a/b", "-x", "_x", "a b", "ä", &"x".repeat(33)] {
            let e = Instance::new(bad).unwrap_err();
            assert_eq!(e.what, "instance");
            assert!(e.to_string().contains("[a-z0-9_-]"), "{e}");
        }
        assert!(Instance::new(&"x".repeat(32)).is_ok());
    }

    #[test]
    fn service_names_follow_the_scheme() {
        let n = Names::for_instance("m1").unwrap();
        assert_eq!(n.rtk("tower3").unwrap().name(), "fieldctl/m1/rtk/tower3");
        assert_eq!(n.rtk_tower(3).name(), "fieldctl/m1/rtk/tower3");
        assert_eq!(
            n.drive_cmd("rs485-0").unwrap().name(),
            "fieldctl/m1/drive/rs485-0/cmd"
        );
        assert_eq!(
            n.drive_status("rs485-0").unwrap().name(),
            "fieldctl/m1/drive/rs485-0/status"
        );
        assert_eq!(
            n.steer_cmd("can0").unwrap().name(),
            "fieldctl/m1/steer/can0/cmd"
        );
        assert_eq!(n.safety().name(), "fieldctl/m1/safety");
        assert_eq!(n.pump_cmd().name(), "fieldctl/m1/pump/cmd");
        assert_eq!(
            n.heartbeat(Role::VfdBridge, "bus0").unwrap().name(),
            "fieldctl/m1/hb/vfd-bridge/bus0"
        );
        assert_eq!(n.kernel_status().name(), "fieldctl/m1/kernel/status");
        assert_eq!(n.kernel_trace().name(), "fieldctl/m1/kernel/trace");
        assert_eq!(
            n.latency(Role::Kernel, "main").unwrap().name(),
            "fieldctl/m1/latency/kernel/main"
        );
        assert_eq!(
            n.node_name(Role::Kernel, "main").unwrap(),
            "fieldctl/m1/kernel/main"
        );
        assert!(n.drive_cmd("Bus/0").is_err());
        assert!(n.rtk("").is_err());
        // Two instances never share a name.
        let m = Names::for_instance("m2").unwrap();
        assert_ne!(n.safety().name(), m.safety().name());
    }

    #[test]
    fn longest_names_fit_iceoryx2_limits() {
        let long = "x".repeat(MAX_SEGMENT_LEN);
        let n = Names::for_instance(&long).unwrap();
        assert!(n.drive_status(&long).unwrap().name().len() <= 255);
        assert!(n.node_name(Role::Supervisor, &long).unwrap().len() <= 128);
        assert!(n.latency(Role::Supervisor, &long).unwrap().name().len() <= 255);
    }
}
