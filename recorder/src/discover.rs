//! The instance's services, found by listing iceoryx2's services under
//! `fieldctl/<instance>/` and matching each one's payload type name to a type of
//! `fieldctl_ipc::for_each_message!`; and the subscriber that drains one of them.
//!
//! The recorder only *opens* services that exist (never creates one, so it cannot
//! change the limits a publisher later opens with) and subscribes with the
//! service's own maximum buffer (the class buffer of `fieldctl_ipc::ports::Qos`).
//! It relists periodically, so a bridge started later or a hot-swapped one is
//! picked up (a swapped bridge publishes on the same service: the subscriber stays).

use std::fmt::Debug;

use fieldctl_ipc::ports::{Node, Service};
use fieldctl_ipc::wire::Wire;
use iceoryx2::prelude::{CallbackProgression, Config, ServiceName};
use iceoryx2::service::port_factory::PortFactory as _;
use iceoryx2::service::static_config::messaging_pattern::MessagingPattern;

/// One sample drained from a service.
#[derive(Debug, Clone, Copy)]
pub struct Sample<'a> {
    /// `T::as_bytes()`.
    pub bytes: &'a [u8],
    /// The message's `seq` (every message starts with `seq: u64`).
    pub seq: u64,
    /// The iceoryx2 id of the publisher that sent it.
    pub publisher: u128,
}

/// A subscriber of one service, whatever its type.
pub trait Source {
    /// Hand every waiting sample to `f`; the number handed over.
    fn drain(&mut self, f: &mut dyn FnMut(Sample<'_>)) -> Result<usize, String>;
}

/// The raw subscriber: the recorder keeps every sample as it was sent, forged ones
/// included (evidence), without verifying its authentication header; what the stack's
/// processes accepted is what their cycle traces and statuses say.
struct Sub<T: Wire + Debug> {
    sub: fieldctl_ipc::ports::RawSubscriber<T>,
}

impl<T: Wire + Debug> Source for Sub<T> {
    fn drain(&mut self, f: &mut dyn FnMut(Sample<'_>)) -> Result<usize, String> {
        let mut n = 0;
        while let Some(s) = self.sub.receive().map_err(|e| format!("{e:?}"))? {
            let publisher = s.origin().value();
            let m: T = *s.payload();
            drop(s); // hand the slot back before writing
            let bytes = m.as_bytes();
            f(Sample {
                bytes,
                seq: seq_of(bytes),
                publisher,
            });
            n += 1;
        }
        Ok(n)
    }
}

/// `seq` of a message's bytes: its first field (docs/ipc.md; pinned by a test).
pub fn seq_of(bytes: &[u8]) -> u64 {
    bytes
        .get(..8)
        .and_then(|b| b.try_into().ok())
        .map_or(0, u64::from_le_bytes)
}

/// Opens a subscriber of one type on a service (by full name).
pub type Opener = fn(&Node, &str) -> Result<Box<dyn Source>, String>;

/// A message type the recorder can subscribe to.
#[derive(Clone, Copy)]
pub struct TypeEntry {
    pub type_name: &'static str,
    pub size: usize,
    pub open: Opener,
}

fn open_sub<T: Wire + Debug>(node: &Node, service: &str) -> Result<Box<dyn Source>, String> {
    let name = ServiceName::new(service).map_err(|e| format!("{e:?}"))?;
    // open, never create; no limits requested: the service's own ones apply
    let factory = node
        .service_builder(&name)
        .publish_subscribe::<T>()
        .user_header::<fieldctl_ipc::mac::MsgAuth>()
        .open()
        .map_err(|e| format!("{e:?}"))?;
    let buffer = factory.static_config().subscriber_max_buffer_size();
    let sub = factory
        .subscriber_builder()
        .buffer_size(buffer)
        .create()
        .map_err(|e| format!("{e:?}"))?;
    Ok(Box::new(Sub { sub }))
}

/// Every message type of `for_each_message!`.
pub fn types() -> Vec<TypeEntry> {
    let mut v = Vec::new();
    macro_rules! push {
        ($t:ty) => {
            v.push(TypeEntry {
                type_name: <$t as Wire>::type_name(),
                size: size_of::<$t>(),
                open: open_sub::<$t>,
            })
        };
    }
    fieldctl_ipc::for_each_message!(push);
    v
}

/// A publish-subscribe service that exists now.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Listed {
    pub name: String,
    pub type_name: String,
    pub size: usize,
}

/// The publish-subscribe services whose name starts with `prefix`.
pub fn list(prefix: &str) -> Vec<Listed> {
    let mut out = Vec::new();
    let _ = <Service as iceoryx2::service::Service>::list(Config::global_config(), |s| {
        let name = s.static_details.name().as_str();
        if name.starts_with(prefix)
            && let MessagingPattern::PublishSubscribe(c) = s.static_details.messaging_pattern()
        {
            let p = &c.message_type_details().payload;
            out.push(Listed {
                name: name.to_owned(),
                type_name: p.type_name().to_string(),
                size: p.size(),
            });
        }
        CallbackProgression::Continue
    });
    out
}

/// The entry of a listed service's type (name and size must both match).
pub fn match_type<'a>(types: &'a [TypeEntry], l: &Listed) -> Option<&'a TypeEntry> {
    types
        .iter()
        .find(|t| t.type_name == l.type_name && t.size == l.size)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_message_starts_with_its_seq() {
        macro_rules! check {
            ($t:ty) => {{
                assert_eq!(
                    core::mem::offset_of!($t, seq),
                    0,
                    "{}",
                    <$t as Wire>::type_name()
                );
                let mut m = <$t>::default();
                m.seq = 0x0102_0304_0506_0708;
                assert_eq!(seq_of(m.as_bytes()), 0x0102_0304_0506_0708);
            }};
        }
        fieldctl_ipc::for_each_message!(check);
        assert_eq!(seq_of(&[1, 2]), 0, "too short: no seq");
    }

    #[test]
    fn types_are_matched_by_name_and_size() {
        let t = types();
        assert_eq!(t.len(), {
            let mut n = 0;
            macro_rules! count {
                ($t:ty) => {
                    n += 1
                };
            }
            fieldctl_ipc::for_each_message!(count);
            n
        });
        let l = Listed {
            name: "fieldctl/x/rtk/tower0".into(),
            type_name: "fieldctl.RtkSample.v2".into(),
            size: 88,
        };
        assert_eq!(
            match_type(&t, &l).unwrap().type_name,
            "fieldctl.RtkSample.v2"
        );
        let other_size = Listed {
            size: 80,
            ..l.clone()
        };
        assert!(match_type(&t, &other_size).is_none());
        let other = Listed {
            type_name: "fieldctl.RtkSample.v1".into(),
            ..l
        };
        assert!(match_type(&t, &other).is_none());
    }
}
