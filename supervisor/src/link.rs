//! The supervisor's iceoryx2 ports: it publishes the safety state and subscribes to every
//! heartbeat, the kernel status and latency snapshots, and the bridges' output topics.
//! Also dead-node detection and stale-resource cleanup via `Node::list`.

use fieldctl_ipc::ports::{self, cleanup_dead_nodes};
use fieldctl_ipc::{
    DriveStatus, Heartbeat, ImuSample, IpcError, KernelStatus, LatencySnapshot, Names, Node,
    Publisher, Role, RtkSample, SafetyState, SteeringStatus, Subscriber,
};
use iceoryx2::node::{NodeState, NodeView};
use iceoryx2::prelude::{CallbackProgression, Config, SignalHandlingMode};

use crate::config::DataTopic;

/// Subscriber on a bridge's output topic.
pub enum DataSub {
    Rtk(Subscriber<RtkSample>),
    Imu(Subscriber<ImuSample>),
    Drive(Subscriber<DriveStatus>),
    Steer(Subscriber<SteeringStatus>),
}

/// One received data sample. Copies of the zero-copy payloads (the drive status is the
/// largest at ~800 bytes; boxing would allocate per sample).
#[derive(Debug, Clone, Copy)]
#[allow(clippy::large_enum_variant)]
pub enum Data {
    Rtk(RtkSample),
    Imu(ImuSample),
    Drive(DriveStatus),
    Steer(SteeringStatus),
}

pub struct Link {
    pub names: Names,
    pub node: Node,
    safety: Publisher<SafetyState>,
    pub kernel_status: Subscriber<KernelStatus>,
    pub kernel_latency: Subscriber<LatencySnapshot>,
}

pub fn role_of(slug: &str) -> Option<Role> {
    Role::ALL.iter().copied().find(|r| r.slug() == slug)
}

impl Link {
    pub fn open(instance: &str) -> Result<Self, IpcError> {
        let names = Names::for_instance(instance)?;
        // the supervisor installs its own SIGINT/SIGTERM handling
        let node = ports::open_node(
            &names,
            Role::Supervisor,
            "main",
            SignalHandlingMode::Disabled,
        )?;
        let safety = ports::publisher(&node, &names.safety())?;
        let kernel_status = ports::subscriber(&node, &names.kernel_status())?;
        let kernel_latency = ports::subscriber(&node, &names.latency(Role::Kernel, "main")?)?;
        Ok(Link {
            names,
            node,
            safety,
            kernel_status,
            kernel_latency,
        })
    }

    pub fn heartbeat_sub(&self, role: &str, id: &str) -> Result<Subscriber<Heartbeat>, IpcError> {
        let role = role_of(role).unwrap_or(Role::Bench);
        ports::subscriber(&self.node, &self.names.heartbeat(role, id)?)
    }

    pub fn data_sub(&self, t: &DataTopic) -> Result<DataSub, IpcError> {
        let n = &self.names;
        Ok(match t {
            DataTopic::Rtk(r) => DataSub::Rtk(ports::subscriber(&self.node, &n.rtk(r)?)?),
            DataTopic::Imu(r) => DataSub::Imu(ports::subscriber(&self.node, &n.imu(r)?)?),
            DataTopic::Drive(b) => {
                DataSub::Drive(ports::subscriber(&self.node, &n.drive_status(b)?)?)
            }
            DataTopic::Steer(b) => {
                DataSub::Steer(ports::subscriber(&self.node, &n.steer_status(b)?)?)
            }
        })
    }

    pub fn publish_safety(&self, s: SafetyState) -> bool {
        ports::send(&self.safety, s).is_ok()
    }
}

impl Data {
    /// The publisher's sequence number.
    pub fn seq(&self) -> u64 {
        match self {
            Data::Rtk(s) => s.seq,
            Data::Imu(s) => s.seq,
            Data::Drive(s) => s.seq,
            Data::Steer(s) => s.seq,
        }
    }
}

impl DataSub {
    /// Every pending sample, oldest first (bounded by the subscriber buffer).
    pub fn drain(&self, out: &mut Vec<Data>) {
        fn d<T: Copy + core::fmt::Debug + iceoryx2::prelude::ZeroCopySend>(
            s: &Subscriber<T>,
            out: &mut Vec<Data>,
            f: fn(T) -> Data,
        ) {
            while let Ok(Some(x)) = s.receive() {
                out.push(f(*x.payload()));
            }
        }
        match self {
            DataSub::Rtk(s) => d(s, out, Data::Rtk),
            DataSub::Imu(s) => d(s, out, Data::Imu),
            DataSub::Drive(s) => d(s, out, Data::Drive),
            DataSub::Steer(s) => d(s, out, Data::Steer),
        }
    }
}

/// Drains a subscriber, returning every pending sample.
pub fn drain_all<T: Copy + core::fmt::Debug + iceoryx2::prelude::ZeroCopySend>(
    s: &Subscriber<T>,
) -> Vec<T> {
    let mut v = Vec::new();
    while let Ok(Some(x)) = s.receive() {
        v.push(*x.payload());
    }
    v
}

/// Names of dead iceoryx2 nodes of `instance` (their process died without cleaning up),
/// then removes their stale resources. Returns (dead node names, cleaned count).
pub fn dead_nodes(instance: &str) -> (Vec<String>, usize) {
    let prefix = format!("fieldctl/{instance}/");
    let mut dead = Vec::new();
    let _ = fieldctl_ipc::ports::Node::list(Config::global_config(), |state| {
        if let NodeState::Dead(view) = &state
            && let Some(d) = view.details()
        {
            let name = d.name().as_str().to_string();
            if name.starts_with(&prefix) {
                dead.push(name);
            }
        }
        CallbackProgression::Continue
    });
    let cleaned = if dead.is_empty() {
        0
    } else {
        cleanup_dead_nodes()
    };
    (dead, cleaned)
}
