//! Opening nodes, publishers and subscribers the same way in every process.
//!
//! iceoryx2 refuses to connect a port whose service was created with smaller limits
//! than the opener requests, so the limits live here, per topic class, and nobody
//! passes their own. The limits allow hot swap: a replacement bridge may open its
//! publisher while the old one still exists (`max_publishers` >= 2 everywhere), and
//! every subscriber gets the last sample on connect (`history` 1), so a new bridge or
//! a restarted kernel sees the current command / safety state at once.
//!
//! Buffers are 16 samples per subscriber in every class: the flight recorder
//! (`fieldctl-recorder`, normal priority) must hold every sample of the 100 Hz kernel
//! topics across a scheduling gap; with 4 (40 ms at 100 Hz) it lost ~1 % of them on a
//! loaded 2-core host (docs/recording.md, "Drops"). Every other consumer drains its
//! subscriber fully and keeps the newest sample, so a longer queue changes nothing
//! for it but the few hundred bytes of shared memory per subscriber.

use core::fmt::Debug;

use iceoryx2::node::NodeState;
use iceoryx2::prelude::{
    CallbackProgression, Config, NodeBuilder, NodeName, ServiceName, SignalHandlingMode,
    ZeroCopySend,
};
use iceoryx2::service::port_factory::PortFactory as _;

use core::cell::RefCell;

use crate::mac::{Counts, MacError, MsgAuth, Sealer, Verifier};
use crate::msg::{Heartbeat, Role};
use crate::names::{NameError, Names, Topic};
use crate::wire::Wire;

/// The iceoryx2 service flavour used by fieldctl (inter-process, single-threaded ports).
pub type Service = iceoryx2::prelude::ipc::Service;
/// A node of [`Service`].
pub type Node = iceoryx2::node::Node<Service>;
/// iceoryx2's publisher of `T` with the authentication header.
pub type RawPublisher<T> = iceoryx2::port::publisher::Publisher<Service, T, MsgAuth>;
/// iceoryx2's subscriber of `T` with the authentication header.
pub type RawSubscriber<T> = iceoryx2::port::subscriber::Subscriber<Service, T, MsgAuth>;

/// A publisher of `T` that seals every sample with this run's key ([`crate::mac`]).
pub struct Publisher<T: Wire + Debug> {
    inner: RawPublisher<T>,
    sealer: Sealer,
}

impl<T: Wire + Debug> Publisher<T> {
    /// Seals `value` and publishes it. Returns the number of subscribers reached.
    pub fn send(&self, mut value: T) -> Result<usize, iceoryx2::port::SendError> {
        let now = crate::time::monotonic_ns();
        // every heartbeat says what this process refused, so none can forget it
        if let Some(hb) = (&mut value as &mut dyn core::any::Any).downcast_mut::<Heartbeat>() {
            crate::mac::fill_heartbeat(hb, now);
        }
        let auth = self.sealer.seal(value.as_bytes(), now);
        let mut sample = self
            .inner
            .loan_uninit()
            .map_err(iceoryx2::port::SendError::from)?;
        *sample.user_header_mut() = auth;
        sample.write_payload(value).send()
    }

    /// Connects subscribers that joined since the last send (they get the history).
    pub fn update_connections(
        &self,
    ) -> Result<(), iceoryx2::port::update_connections::ConnectionFailure> {
        use iceoryx2::port::update_connections::UpdateConnections as _;
        self.inner.update_connections()
    }

    /// iceoryx2's id of this publisher.
    pub fn id(&self) -> iceoryx2::identifiers::UniquePublisherId {
        self.inner.id()
    }
}

/// A sample that passed authentication: a copy of the payload, taken before it was
/// verified (a sample changed in shared memory after the check is never seen).
#[derive(Debug, Clone, Copy)]
pub struct Received<T> {
    value: T,
    auth: MsgAuth,
}

impl<T> core::ops::Deref for Received<T> {
    type Target = T;
    fn deref(&self) -> &T {
        &self.value
    }
}

impl<T> Received<T> {
    /// The verified payload.
    pub fn payload(&self) -> &T {
        &self.value
    }
    /// Its authentication header (writer and send stamp).
    pub fn auth(&self) -> &MsgAuth {
        &self.auth
    }
}

/// A subscriber of `T` that returns only samples sealed with this run's key for this
/// service, each newer than the last of its writer ([`crate::mac`]). Refused samples
/// are counted here and in the process-wide record that heartbeats carry.
pub struct Subscriber<T: Wire + Debug> {
    inner: RawSubscriber<T>,
    /// None: an [`observer`], which verifies nothing.
    verifier: Option<RefCell<Verifier>>,
    /// Service name after `fieldctl/<instance>/`.
    topic: String,
}

impl<T: Wire + Debug> Subscriber<T> {
    /// The next verified sample, if any; refused samples are skipped (and counted).
    /// Never blocks, never allocates.
    pub fn receive(&self) -> Result<Option<Received<T>>, iceoryx2::port::ReceiveError> {
        while let Some(s) = self.inner.receive()? {
            let value: T = *s.payload();
            let auth = *s.user_header();
            drop(s);
            let Some(v) = &self.verifier else {
                return Ok(Some(Received { value, auth }));
            };
            let now = crate::time::monotonic_ns();
            match v.borrow_mut().check(&auth, value.as_bytes(), now) {
                Ok(()) => return Ok(Some(Received { value, auth })),
                Err(r) => crate::mac::record(&self.topic, r, now),
            }
        }
        Ok(None)
    }

    /// What this subscriber accepted and refused (all zero for an observer).
    pub fn auth_counts(&self) -> Counts {
        self.verifier
            .as_ref()
            .map_or_else(Counts::default, |v| v.borrow().counts())
    }

    /// The topic (service name after `fieldctl/<instance>/`).
    pub fn topic(&self) -> &str {
        &self.topic
    }
}

/// Limits of one topic class.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Qos {
    /// Samples a new subscriber receives on connect.
    pub history: usize,
    /// Samples queued per subscriber; the oldest is overwritten when full.
    pub buffer: usize,
    /// The service's deepest queue (`subscriber_max_buffer_size`), requested only by
    /// the flight recorder, which must not lose a sample while it is descheduled; the
    /// other subscribers keep the shallow `buffer` and drain it every cycle.
    pub recorder_buffer: usize,
    pub max_publishers: usize,
    pub max_subscribers: usize,
    pub max_nodes: usize,
    /// Samples a publisher may hold loaned at once.
    pub max_loans: usize,
}

impl Qos {
    /// Sensor samples and actuator feedback (rtk, imu, drive/steer/pump status).
    pub const SENSOR: Qos = Qos {
        history: 1,
        buffer: 8,
        recorder_buffer: 64,
        max_publishers: 4,
        max_subscribers: 8,
        max_nodes: 16,
        max_loans: 2,
    };
    /// Commands from the kernel (drive, steer, pump).
    pub const COMMAND: Qos = Qos {
        history: 1,
        buffer: 4,
        recorder_buffer: 64,
        max_publishers: 4,
        max_subscribers: 8,
        max_nodes: 16,
        max_loans: 2,
    };
    /// The supervisor's safety state: the supervisor is its first and only rightful
    /// publisher ([`sole_publisher`]); the second slot exists
    /// so that an intruder's publisher is seen and named by the supervisor instead of
    /// failing unseen (its states fail verification anyway, `crate::auth`).
    pub const SAFETY: Qos = Qos {
        history: 1,
        buffer: 4,
        recorder_buffer: 64,
        max_publishers: 2,
        max_subscribers: 16,
        max_nodes: 24,
        max_loans: 2,
    };
    /// The kernel's cycle trace, read only by the flight recorder: a deep queue, so a
    /// recorder descheduled for up to 2 s at the sprayer's K = 5 (500 Hz) loses no
    /// cycle of the trace replay needs (2 s at 500 Hz = 1 000 traces of 352 bytes).
    pub const TRACE: Qos = Qos {
        history: 1,
        buffer: 1024,
        recorder_buffer: 1024,
        max_publishers: 2,
        max_subscribers: 4,
        max_nodes: 8,
        max_loans: 2,
    };
    /// Heartbeats, kernel status, latency snapshots.
    pub const STATUS: Qos = Qos {
        history: 1,
        buffer: 4,
        recorder_buffer: 64,
        max_publishers: 2,
        max_subscribers: 8,
        max_nodes: 16,
        max_loans: 2,
    };
}

/// Failure to open a node or a port.
#[derive(Debug, thiserror::Error)]
pub enum IpcError {
    #[error(transparent)]
    Name(#[from] NameError),
    #[error("iceoryx2 rejected the name {name:?}: {detail}")]
    BadIceoryxName { name: String, detail: String },
    #[error("creating iceoryx2 node {name:?}: {detail}")]
    Node { name: String, detail: String },
    #[error("opening service {service:?}: {detail}")]
    Service { service: String, detail: String },
    #[error("creating {kind} on {service:?}: {detail}")]
    Port {
        kind: &'static str,
        service: String,
        detail: String,
    },
    #[error("receiving on {service:?}: {detail}")]
    Receive { service: String, detail: String },
    #[error("sending on {service:?}: {detail}")]
    Send { service: String, detail: String },
    #[error("opening {service:?}: {source}")]
    Key {
        service: String,
        #[source]
        source: MacError,
    },
}

/// Create the node of one process, named `fieldctl/<instance>/<role>/<id>`.
///
/// `signals`: stack processes pass `Disabled` and stop on their own latch
/// (`fieldctl_app::signals`); `HandleTerminationRequests` makes `node.wait()` return an
/// error on SIGTERM/SIGINT, but iceoryx2's flag behind it is one global that a later
/// signal overwrites and a read resets, so a SIGTERM can be lost (issue 14).
pub fn open_node(
    names: &Names,
    role: Role,
    id: &str,
    signals: SignalHandlingMode,
) -> Result<Node, IpcError> {
    // iceoryx2 warns on every start that no config file exists; keep its log for
    // real errors unless IOX2_LOG_LEVEL says otherwise.
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
    let name = names.node_name(role, id)?;
    let node_name = NodeName::new(&name).map_err(|e| IpcError::BadIceoryxName {
        name: name.clone(),
        detail: format!("{e:?}"),
    })?;
    NodeBuilder::new()
        .name(&node_name)
        .signal_handling_mode(signals)
        .create::<Service>()
        .map_err(|e| IpcError::Node {
            name,
            detail: format!("{e:?}"),
        })
}

fn service_name(topic_name: &str) -> Result<ServiceName, IpcError> {
    ServiceName::new(topic_name).map_err(|e| IpcError::BadIceoryxName {
        name: topic_name.to_owned(),
        detail: format!("{e:?}"),
    })
}

fn open_service<T: Debug + ZeroCopySend + 'static>(
    node: &Node,
    topic: &Topic<T>,
) -> Result<Factory<T>, IpcError> {
    let q = topic.qos();
    node.service_builder(&service_name(topic.name())?)
        .publish_subscribe::<T>()
        .user_header::<MsgAuth>()
        .enable_safe_overflow(true)
        .history_size(q.history)
        .subscriber_max_buffer_size(q.recorder_buffer.max(q.buffer))
        .subscriber_max_borrowed_samples(2)
        .max_publishers(q.max_publishers)
        .max_subscribers(q.max_subscribers)
        .max_nodes(q.max_nodes)
        .open_or_create()
        .map_err(|e| IpcError::Service {
            service: topic.name().to_owned(),
            detail: format!("{e:?}"),
        })
}

fn key_for<T>(topic: &Topic<T>) -> Result<&'static crate::mac::RunKey, IpcError> {
    crate::mac::process_key().map_err(|source| IpcError::Key {
        service: topic.name().to_owned(),
        source,
    })
}

/// The service name after `fieldctl/<instance>/` (what heartbeats and status name).
fn short_topic(name: &str) -> String {
    let mut parts = name.splitn(3, '/');
    match (parts.next(), parts.next(), parts.next()) {
        (Some("fieldctl"), Some(_), Some(rest)) => rest.to_owned(),
        _ => name.to_owned(),
    }
}

fn wrap_publisher<T: Wire + Debug>(
    inner: RawPublisher<T>,
    topic: &Topic<T>,
) -> Result<Publisher<T>, IpcError> {
    let sealer = key_for(topic)?.sealer(topic.name());
    Ok(Publisher { inner, sealer })
}

/// Open (or create) the topic's service and a publisher on it. Needs this process's
/// run key (`crate::mac::process_key`): a process without one cannot publish.
pub fn publisher<T: Wire + Debug>(node: &Node, topic: &Topic<T>) -> Result<Publisher<T>, IpcError> {
    key_for(topic)?;
    wrap_publisher(raw_publisher(node, topic)?, topic)
}

fn create_publisher<T: Wire + Debug>(
    factory: &Factory<T>,
    topic: &Topic<T>,
) -> Result<RawPublisher<T>, IpcError> {
    factory
        .publisher_builder()
        .max_loaned_samples(topic.qos().max_loans)
        .create()
        .map_err(|e| IpcError::Port {
            kind: "publisher",
            service: topic.name().to_owned(),
            detail: format!("{e:?}"),
        })
}

/// Port factory of a topic's service.
pub type Factory<T> =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<Service, T, MsgAuth>;

/// The publisher that must be the only one of its service: opening fails if the
/// service already has a publisher, and [`SolePublisher::others`] names every other
/// publisher that appears later. (A subscriber may have created the service first,
/// e.g. a monitoring tool; that is harmless, a publisher is not.)
pub struct SolePublisher<T: Wire + Debug> {
    factory: Factory<T>,
    pub publisher: Publisher<T>,
}

impl<T: Wire + Debug> SolePublisher<T> {
    /// Other publishers on the service: (their node's pid if known, publisher id).
    pub fn others(&self) -> Vec<(Option<u32>, String)> {
        let own = self.publisher.id();
        let mut v = Vec::new();
        self.factory.dynamic_config().list_publishers(|p| {
            if p.publisher_id != own {
                let pid = p.node_id.pid::<Service>().ok().map(|p| p.value() as u32);
                v.push((pid, format!("{:?}", p.publisher_id)));
            }
            CallbackProgression::Continue
        });
        v
    }
}

/// Open (or create) the topic's service and its only publisher; refused if anyone
/// else publishes on it already.
pub fn sole_publisher<T: Wire + Debug>(
    node: &Node,
    topic: &Topic<T>,
) -> Result<SolePublisher<T>, IpcError> {
    key_for(topic)?;
    let factory = open_service(node, topic)?;
    let mut before = Vec::new();
    factory.dynamic_config().list_publishers(|p| {
        before.push(p.node_id.pid::<Service>().ok().map(|p| p.value() as u32));
        CallbackProgression::Continue
    });
    if !before.is_empty() {
        let who: Vec<String> = before
            .iter()
            .map(|p| p.map_or_else(|| "pid unknown".to_string(), |p| format!("pid {p}")))
            .collect();
        return Err(IpcError::Service {
            service: topic.name().to_owned(),
            detail: format!(
                "another process already publishes on it ({}); only this process may",
                who.join(", ")
            ),
        });
    }
    let publisher = wrap_publisher(create_publisher(&factory, topic)?, topic)?;
    Ok(SolePublisher { factory, publisher })
}

/// Open (or create) the topic's service and a subscriber on it (with history).
///
/// The history sample arrives when the publisher next sends or calls
/// `UpdateConnections::update_connections`.
pub fn subscriber<T: Wire + Debug>(
    node: &Node,
    topic: &Topic<T>,
) -> Result<Subscriber<T>, IpcError> {
    let verifier = key_for(topic)?.verifier(topic.name());
    open_subscriber(node, topic, Some(verifier))
}

/// A subscriber that verifies nothing: for tools and tests that only watch (no key
/// needed). Nothing that acts on a sample may use one.
pub fn observer<T: Wire + Debug>(node: &Node, topic: &Topic<T>) -> Result<Subscriber<T>, IpcError> {
    open_subscriber(node, topic, None)
}

fn open_subscriber<T: Wire + Debug>(
    node: &Node,
    topic: &Topic<T>,
    verifier: Option<Verifier>,
) -> Result<Subscriber<T>, IpcError> {
    let svc = open_service(node, topic)?;
    let q = topic.qos();
    let inner = svc
        .subscriber_builder()
        .buffer_size(q.buffer)
        .history_request(q.history)
        .create()
        .map_err(|e| IpcError::Port {
            kind: "subscriber",
            service: topic.name().to_owned(),
            detail: format!("{e:?}"),
        })?;
    Ok(Subscriber {
        inner,
        verifier: verifier.map(RefCell::new),
        topic: short_topic(topic.name()),
    })
}

/// A publisher that seals nothing: sends whatever header it is given
/// ([`send_with_header`]). What any process of the user can do with iceoryx2 directly;
/// the attack tests use it to replay captured samples.
pub fn raw_publisher<T: Wire + Debug>(
    node: &Node,
    topic: &Topic<T>,
) -> Result<RawPublisher<T>, IpcError> {
    create_publisher(&open_service(node, topic)?, topic)
}

/// Sends `value` with the header `auth` as it is (a replay, or a forgery).
pub fn send_with_header<T: Wire + Debug>(
    publisher: &RawPublisher<T>,
    value: T,
    auth: MsgAuth,
) -> Result<usize, iceoryx2::port::SendError> {
    let mut sample = publisher
        .loan_uninit()
        .map_err(iceoryx2::port::SendError::from)?;
    *sample.user_header_mut() = auth;
    sample.write_payload(value).send()
}

/// Seal and publish a copy of `value`. Returns the number of subscribers reached.
pub fn send<T: Wire + Debug>(
    publisher: &Publisher<T>,
    value: T,
) -> Result<usize, iceoryx2::port::SendError> {
    publisher.send(value)
}

/// Drain `sub` without blocking and return the newest verified sample (if any) and
/// how many were accepted. Never blocks, never allocates.
pub fn drain_latest<T: Wire + Debug>(
    sub: &Subscriber<T>,
) -> Result<(Option<T>, usize), iceoryx2::port::ReceiveError> {
    let mut latest = None;
    let mut n = 0;
    while let Some(s) = sub.receive()? {
        latest = Some(*s.payload());
        n += 1;
    }
    Ok((latest, n))
}

/// Remove the iceoryx2 resources (shared memory, service tags) of dead processes, e.g.
/// after a `SIGKILL`. Returns how many dead nodes were cleaned. Safe to call at any
/// time; live nodes are not touched.
pub fn cleanup_dead_nodes() -> usize {
    let mut cleaned = 0;
    let _ = Node::list(Config::global_config(), |state| {
        if let NodeState::Dead(view) = state
            && view.try_remove_stale_resources().is_ok()
        {
            cleaned += 1;
        }
        CallbackProgression::Continue
    });
    cleaned
}

/// Whether any service whose name starts with `prefix` exists (used by tests and
/// the CLI to check for leftovers).
pub fn services_with_prefix(prefix: &str) -> Vec<String> {
    let mut out = Vec::new();
    let _ = <Service as iceoryx2::service::Service>::list(Config::global_config(), |s| {
        let name = s.static_details.name().as_str();
        if name.starts_with(prefix) {
            out.push(name.to_owned());
        }
        CallbackProgression::Continue
    });
    out
}
