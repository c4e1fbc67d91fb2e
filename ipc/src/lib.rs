//! fieldctl's inter-process contract over iceoryx2.
//!
//! - [`msg`]: the versioned `#[repr(C)]` zero-copy messages (units in field names,
//!   CLOCK_MONOTONIC stamps in ns, `seq` on every message);
//! - [`names`]: service names `fieldctl/<instance>/...` and their validation;
//! - [`ports`]: nodes, publishers and subscribers opened with the shared QoS;
//! - [`lock`]: one process per instance and role;
//! - [`mac`]: authentication of every sample (run key, HMAC-SHA-256 tags, replay);
//! - [`time`]: CLOCK_MONOTONIC stamps, `time::monotonic_ns`;
//! - [`wire`]: a message as its exact bytes (recordings, replay);
//! - [`exit`]: how every binary ends (an error is one `error:` line, no backtrace).
//!
//! See `docs/ipc.md` for the service table and the rules of the contract.

pub mod auth;
pub mod exit;
pub mod lock;
pub mod mac;
pub mod msg;
pub mod names;
pub mod ports;
pub mod time;
pub mod wire;

pub use msg::*;
pub use names::{Instance, NameError, Names, Topic};
pub use ports::{IpcError, Node, Publisher, Qos, Subscriber};
