//! The supervisor's iceoryx2 ports: it publishes the safety state and subscribes to every
//! heartbeat, the kernel status and latency snapshots, and the bridges' output topics.
//! Also dead-node detection and stale-resource cleanup via `Node::list`.

use fieldctl_ipc::auth::SafetySigner;
use fieldctl_ipc::ports;
use fieldctl_ipc::{
    DriveStatus, Heartbeat, ImuSample, IpcError, KernelStatus, LatencySnapshot, Names, Node,
    RecorderStatus, Role, RtkSample, SafetyState, SteeringStatus, Subscriber,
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
    safety: ports::SolePublisher<SafetyState>,
    signer: SafetySigner,
    pub kernel_status: Subscriber<KernelStatus>,
    pub kernel_latency: Subscriber<LatencySnapshot>,
    /// The flight recorder's status (current file, counts).
    pub recorder_status: Subscriber<RecorderStatus>,
}

pub fn role_of(slug: &str) -> Option<Role> {
    Role::ALL.iter().copied().find(|r| r.slug() == slug)
}

impl Link {
    /// Opens the supervisor's ports; the `safety` service is created here, before any
    /// other process of the stack starts.
    pub fn open(instance: &str, signer: SafetySigner) -> Result<Self, IpcError> {
        let names = Names::for_instance(instance)?;
        // the supervisor installs its own SIGINT/SIGTERM handling
        let node = ports::open_node(
            &names,
            Role::Supervisor,
            "main",
            SignalHandlingMode::Disabled,
        )?;
        let safety = ports::sole_publisher(&node, &names.safety())?;
        let kernel_status = ports::subscriber(&node, &names.kernel_status())?;
        let kernel_latency = ports::subscriber(&node, &names.latency(Role::Kernel, "main")?)?;
        let recorder_status = ports::subscriber(&node, &names.recorder_status())?;
        Ok(Link {
            names,
            node,
            safety,
            signer,
            kernel_status,
            kernel_latency,
            recorder_status,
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

    /// Signs and publishes `s`.
    pub fn publish_safety(&self, mut s: SafetyState) -> bool {
        self.signer.sign(&mut s);
        ports::send(&self.safety.publisher, s).is_ok()
    }

    /// The public key the consumers verify with ([`fieldctl_ipc::auth::PUBLIC_KEY_ENV`]).
    pub fn safety_public_key(&self) -> String {
        self.signer.public_hex()
    }

    /// Publishers on `safety` other than ours: (pid if known, publisher id).
    pub fn safety_intruders(&self) -> Vec<(Option<u32>, String)> {
        self.safety.others()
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
        fn d<T: fieldctl_ipc::wire::Wire + core::fmt::Debug>(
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
pub fn drain_all<T: fieldctl_ipc::wire::Wire + core::fmt::Debug>(s: &Subscriber<T>) -> Vec<T> {
    let mut v = Vec::new();
    while let Ok(Some(x)) = s.receive() {
        v.push(*x.payload());
    }
    v
}

/// Names of dead iceoryx2 nodes of `instance` (their process died without cleaning up),
/// after removing their stale resources. Returns (dead node names, cleaned count). Only
/// nodes of this instance are touched.
pub fn dead_nodes(instance: &str) -> (Vec<String>, usize) {
    let prefix = format!("fieldctl/{instance}/");
    let mut dead = Vec::new();
    let mut cleaned = 0;
    let _ = fieldctl_ipc::ports::Node::list(Config::global_config(), |state| {
        if let NodeState::Dead(view) = state
            && let Some(name) = view
                .details()
                .as_ref()
                .map(|d| d.name().as_str().to_string())
            && name.starts_with(&prefix)
        {
            if view.try_remove_stale_resources().is_ok() {
                cleaned += 1;
            }
            dead.push(name);
        }
        CallbackProgression::Continue
    });
    (dead, cleaned)
}

/// Scans for dead nodes on its own thread: removing a dead node's shared memory can take
/// hundreds of ms on a loaded machine and must never delay the safety loop.
pub struct NodeScanner {
    rx: std::sync::mpsc::Receiver<(Vec<String>, usize)>,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl NodeScanner {
    pub fn start(instance: &str, period: std::time::Duration) -> Self {
        let (tx, rx) = std::sync::mpsc::channel();
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let stop2 = stop.clone();
        let instance = instance.to_string();
        let thread = std::thread::Builder::new()
            .name("node-scan".into())
            .spawn(move || {
                while !stop2.load(std::sync::atomic::Ordering::Relaxed) {
                    let found = dead_nodes(&instance);
                    if (!found.0.is_empty() || found.1 > 0) && tx.send(found).is_err() {
                        return;
                    }
                    std::thread::sleep(period);
                }
            })
            .ok();
        NodeScanner { rx, stop, thread }
    }

    /// Every result since the last call.
    pub fn poll(&self) -> Vec<(Vec<String>, usize)> {
        self.rx.try_iter().collect()
    }
}

impl Drop for NodeScanner {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
