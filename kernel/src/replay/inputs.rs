//! The recorded samples by identity ([`SampleRef`]: publisher `seq` + publish stamp)
//! and the recorded commands by cycle `seq`, split into kernel runs (a restarted
//! kernel numbers its cycles from 1 again).

use std::collections::HashMap;

use fieldctl_ipc::msg::{
    CycleTrace, DriveCommand, DriveStatus, PumpCommand, RtkSample, SafetyState, SampleRef,
    SteeringCommand, SteeringStatus,
};
use fieldctl_ipc::wire::Wire;

use super::ReplayError;
use super::source::{RawChannel, Recording};

/// A recorded input message with an identity.
pub(crate) trait Sample: Wire {
    fn id(&self) -> SampleRef;
}

macro_rules! sample {
    ($t:ty, $stamp:ident) => {
        impl Sample for $t {
            fn id(&self) -> SampleRef {
                SampleRef {
                    seq: self.seq,
                    stamp_mono_ns: self.$stamp,
                }
            }
        }
    };
}
sample!(RtkSample, publish_mono_ns);
sample!(SafetyState, issued_mono_ns);
sample!(DriveStatus, publish_mono_ns);
sample!(SteeringStatus, publish_mono_ns);

/// Decode every message of a raw channel as `T`.
pub(crate) fn decode<T: Wire>(topic: &str, ch: &RawChannel) -> Result<Vec<(u64, T)>, ReplayError> {
    if ch.type_name != <T as Wire>::type_name() {
        return Err(ReplayError::WrongType {
            topic: topic.to_owned(),
            expected: <T as Wire>::type_name(),
            got: ch.type_name.clone(),
        });
    }
    ch.messages
        .iter()
        .map(|m| {
            T::from_bytes(&m.data)
                .map(|v| (m.log_time_ns, v))
                .map_err(|cause| ReplayError::BadMessage {
                    topic: topic.to_owned(),
                    cause,
                })
        })
        .collect()
}

/// One input slot's recorded samples, by identity.
pub(crate) struct Slot<T> {
    /// The slot's name in messages (`rtk/tower1`).
    pub name: String,
    by_id: HashMap<SampleRef, T>,
}

impl<T: Sample> Slot<T> {
    /// The samples of `/raw/<rel>` (none if the channel was not recorded).
    pub fn new(rec: &Recording, rel: &str) -> Result<Self, ReplayError> {
        let mut by_id = HashMap::new();
        if let Some(ch) = rec.raw(rel) {
            for (_, s) in decode::<T>(&format!("/raw/{rel}"), ch)? {
                by_id.insert(s.id(), s);
            }
        }
        Ok(Self {
            name: rel.to_owned(),
            by_id,
        })
    }

    /// The sample `r` names in cycle `cycle` (None for [`SampleRef::NONE`]).
    pub fn get(&self, r: SampleRef, cycle: u64) -> Result<Option<T>, ReplayError> {
        if !r.is_some() {
            return Ok(None);
        }
        match self.by_id.get(&r) {
            Some(s) => Ok(Some(*s)),
            None => Err(ReplayError::MissingSample {
                cycle,
                slot: self.name.clone(),
                seq: r.seq,
                stamp_mono_ns: r.stamp_mono_ns,
            }),
        }
    }
}

/// The messages of one topic split into runs at each restart of `seq`, by seq.
pub(crate) struct Runs<T> {
    runs: Vec<HashMap<u64, T>>,
}

/// The `seq` of a kernel output.
pub(crate) trait Numbered: Wire {
    fn seq(&self) -> u64;
}

macro_rules! numbered {
    ($($t:ty),+) => {$(
        impl Numbered for $t {
            fn seq(&self) -> u64 {
                self.seq
            }
        }
    )+};
}
numbered!(DriveCommand, SteeringCommand, PumpCommand, CycleTrace);

impl<T: Numbered> Runs<T> {
    /// The messages of `/raw/<rel>` (no runs if it was not recorded).
    pub fn new(rec: &Recording, rel: &str) -> Result<Self, ReplayError> {
        let mut runs: Vec<HashMap<u64, T>> = Vec::new();
        let mut prev = u64::MAX;
        if let Some(ch) = rec.raw(rel) {
            for (_, m) in decode::<T>(&format!("/raw/{rel}"), ch)? {
                if runs.is_empty() || m.seq() < prev {
                    runs.push(HashMap::new());
                }
                prev = m.seq();
                if let Some(r) = runs.last_mut() {
                    r.insert(m.seq(), m);
                }
            }
        }
        Ok(Self { runs })
    }

    /// The message of run `run` numbered `seq`.
    pub fn get(&self, run: usize, seq: u64) -> Option<&T> {
        self.runs.get(run).and_then(|r| r.get(&seq))
    }
}

/// The traces in recorded order, split into kernel runs (a new run where the seq
/// goes back), each sorted by seq, with the trace's `log_time`.
pub(crate) fn trace_runs(rec: &Recording) -> Result<Vec<Vec<(u64, CycleTrace)>>, ReplayError> {
    let Some(ch) = rec.raw("kernel/trace").filter(|c| !c.messages.is_empty()) else {
        return Err(ReplayError::NoTraces);
    };
    let mut runs: Vec<Vec<(u64, CycleTrace)>> = Vec::new();
    let mut prev = u64::MAX;
    for (t, m) in decode::<CycleTrace>("/raw/kernel/trace", ch)? {
        if runs.is_empty() || m.seq < prev {
            runs.push(Vec::new());
        }
        prev = m.seq;
        if let Some(r) = runs.last_mut() {
            r.push((t, m));
        }
    }
    for r in &mut runs {
        r.sort_by_key(|(_, m)| m.seq);
        r.dedup_by_key(|(_, m)| m.seq);
    }
    Ok(runs)
}
