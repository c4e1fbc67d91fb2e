//! The recorder process loop: rediscover the instance's services, drain every
//! subscriber, write each sample with its log time, count seq gaps as drops,
//! publish a heartbeat and [`RecorderStatus`], flush chunks, rotate segments.
//!
//! It only subscribes (plus its own heartbeat and status, which nobody waits on), at
//! normal priority, and never blocks on a publisher. A write failure (disk full)
//! does not stop it: it reports `FAILING`, counts what it could not write and tries
//! a new segment every second.

use std::collections::{BTreeMap, HashSet};
use std::path::PathBuf;
use std::time::Duration;

use fieldctl_ipc::lock::InstanceLock;
use fieldctl_ipc::msg::recorder_state;
use fieldctl_ipc::ports;
use fieldctl_ipc::time::monotonic_ns;
use fieldctl_ipc::{Heartbeat, Instance, Names, RecorderStatus, Role, health};
use iceoryx2::prelude::SignalHandlingMode;

use crate::config::Config;
use crate::discover::{self, Source, TypeEntry};
use crate::format::{self, Clock};
use crate::gaps::Gaps;
use crate::json;
use crate::writer::{ChannelId, ChannelSpec, SegmentWriter, WriteError, WriterConfig};

/// Failures that stop the recorder before it records.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error(transparent)]
    Ipc(#[from] fieldctl_ipc::IpcError),
    #[error(transparent)]
    Name(#[from] fieldctl_ipc::NameError),
    #[error(transparent)]
    Lock(#[from] fieldctl_ipc::lock::LockError),
    #[error(transparent)]
    Write(#[from] WriteError),
}

/// What to record where.
#[derive(Debug, Clone)]
pub struct Plan {
    pub instance: String,
    pub dir: PathBuf,
    pub meta: BTreeMap<String, String>,
    pub attachments: Vec<(String, Vec<u8>)>,
}

/// The outcome, printed by the binary.
#[derive(Debug, Clone)]
pub struct Outcome {
    pub dir: PathBuf,
    pub files: Vec<String>,
    pub messages: u64,
    pub dropped: u64,
    pub bytes: u64,
    pub write_errors: u64,
}

struct Chan {
    id: ChannelId,
    src: Box<dyn Source>,
    gaps: Gaps<u128>,
    publish_mono: Option<fn(&[u8]) -> u64>,
}

struct State {
    w: SegmentWriter,
    chans: Vec<Chan>,
    known: HashSet<String>,
    clock: Clock,
    write_errors: u64,
    failing_since: Option<u64>,
}

const RETRY_NS: u64 = 1_000_000_000;

impl State {
    fn discover(&mut self, node: &ports::Node, types: &[TypeEntry], instance: &str) {
        let prefix = format!("{}/{instance}/", fieldctl_ipc::names::ROOT);
        for l in discover::list(&prefix) {
            if self.known.contains(&l.name) {
                continue;
            }
            let Some(rel) = format::rel_of_service(&l.name, instance) else {
                continue;
            };
            let Some(t) = discover::match_type(types, &l) else {
                tracing::warn!(service = %l.name, r#type = %l.type_name, "not a fieldctl message type; not recorded");
                self.known.insert(l.name);
                continue;
            };
            match (t.open)(node, &l.name) {
                Ok(src) => {
                    let codec = json::codec(t.type_name);
                    let id = self.w.add_channel(ChannelSpec {
                        rel: rel.to_owned(),
                        service: l.name.clone(),
                        type_name: t.type_name.to_owned(),
                        size: t.size,
                        json: codec,
                    });
                    tracing::info!(service = %l.name, r#type = t.type_name, "recording");
                    self.chans.push(Chan {
                        id,
                        src,
                        gaps: Gaps::new(),
                        publish_mono: codec.map(|c| c.publish_mono_ns),
                    });
                    self.known.insert(l.name);
                }
                // e.g. the service is being removed; the next round tries again
                Err(e) => tracing::debug!(service = %l.name, error = %e, "cannot subscribe yet"),
            }
        }
    }

    fn drain_all(&mut self) {
        let now = monotonic_ns();
        for c in &mut self.chans {
            let log = self.clock.to_utc(now);
            let w = &mut self.w;
            let clock = &self.clock;
            let failing = &mut self.failing_since;
            let errors = &mut self.write_errors;
            let r = c.src.drain(&mut |s| {
                let lost = c.gaps.observe(s.publisher, s.seq);
                if lost > 0 {
                    w.add_dropped(c.id, lost);
                }
                if failing.is_some() {
                    *errors += 1;
                    return;
                }
                let pm = c.publish_mono.map_or(0, |f| f(s.bytes));
                let publish = if pm == 0 { log } else { clock.to_utc(pm) };
                if let Err(e) = w.write(c.id, s.seq, log, publish, s.bytes) {
                    tracing::error!(error = %e, "recording failed; retrying with a new segment");
                    *failing = Some(now);
                    *errors += 1;
                }
            });
            if let Err(e) = r {
                tracing::warn!(error = %e, "receive failed");
            }
        }
    }

    fn retry(&mut self) {
        let now = monotonic_ns();
        if let Some(t) = self.failing_since
            && now.saturating_sub(t) >= RETRY_NS
        {
            match self.w.reopen(self.clock.to_utc(now)) {
                Ok(()) => self.failing_since = None,
                Err(e) => {
                    tracing::error!(error = %e, "new segment failed");
                    self.failing_since = Some(now);
                }
            }
        }
    }

    fn status(&self, seq: u64, state: u8) -> RecorderStatus {
        let mut s = RecorderStatus {
            seq,
            mono_ns: monotonic_ns(),
            bytes_written: self.w.bytes_written(),
            messages: self.w.messages(),
            dropped: self.w.dropped(),
            write_errors: self.write_errors,
            segment_index: self.w.segment_index(),
            segments_deleted: self.w.segments_deleted(),
            channels: self.chans.len().min(u16::MAX as usize) as u16,
            state: if self.failing_since.is_some() {
                recorder_state::FAILING
            } else {
                state
            },
            ..Default::default()
        };
        s.set_file_name(self.w.current_file_name());
        s
    }

    fn on_write(&mut self, r: Result<(), WriteError>) {
        if let Err(e) = r {
            tracing::error!(error = %e, "recording failed; retrying with a new segment");
            self.failing_since = Some(monotonic_ns());
        }
    }
}

/// Periodic deadline.
struct Every {
    period_ns: u64,
    next_ns: u64,
}

impl Every {
    fn ms(ms: u64) -> Self {
        Self {
            period_ns: ms * 1_000_000,
            next_ns: 0,
        }
    }
    fn due(&mut self, now: u64) -> bool {
        if now < self.next_ns {
            return false;
        }
        self.next_ns = now + self.period_ns;
        true
    }
}

/// Record until SIGTERM/SIGINT.
pub fn run(cfg: &Config, plan: Plan) -> Result<Outcome, RunError> {
    let instance = Instance::new(&plan.instance)?;
    let _lock = InstanceLock::acquire(&instance, Role::Recorder, "main")?;
    let names = Names::new(instance);
    let node = ports::open_node(&names, Role::Recorder, "main", SignalHandlingMode::Disabled)?;
    let hb_pub = ports::publisher(&node, &names.heartbeat(Role::Recorder, "main")?)?;
    let st_pub = ports::publisher(&node, &names.recorder_status())?;
    let clock = Clock::start();
    let wcfg = WriterConfig {
        dir: plan.dir.clone(),
        instance: plan.instance.clone(),
        segment_max_bytes: cfg.segment_max_bytes,
        segment_max_ns: cfg.segment_max_s * 1_000_000_000,
        total_cap_bytes: cfg.total_cap_bytes,
        compress: cfg.compress,
        chunk_bytes: cfg.chunk_bytes,
        meta: plan.meta.clone(),
        attachments: plan.attachments.clone(),
    };
    let w = SegmentWriter::create(wcfg, clock.now_utc())?;
    tracing::info!(dir = %plan.dir.display(), file = w.current_file_name(), "recorder started");
    let mut st = State {
        w,
        chans: Vec::new(),
        known: HashSet::new(),
        clock,
        write_errors: 0,
        failing_since: None,
    };
    let types = discover::types();
    let (mut disc, mut flush, mut stat, mut hb) = (
        Every::ms(cfg.discover_ms),
        Every::ms(cfg.flush_ms),
        Every::ms(cfg.status_ms),
        Every::ms(cfg.heartbeat_ms),
    );
    let (mut hb_seq, mut st_seq) = (0u64, 0u64);
    let hb_proto = Heartbeat::of(Role::Recorder, 0);
    while !fieldctl_app::signals::terminate_requested() {
        let now = monotonic_ns();
        if disc.due(now) {
            st.discover(&node, &types, &plan.instance);
        }
        st.drain_all();
        st.retry();
        if flush.due(now) && st.failing_since.is_none() {
            let r = st.w.flush();
            st.on_write(r);
        }
        if stat.due(now) {
            if st.failing_since.is_none() {
                let r = st.w.write_stats(st.clock.to_utc(now));
                st.on_write(r);
            }
            st_seq += 1;
            let _ = ports::send(&st_pub, st.status(st_seq, recorder_state::RECORDING));
        }
        if hb.due(now) {
            hb_seq += 1;
            let bits = if st.failing_since.is_some() {
                health::DEGRADED
            } else {
                health::OK
            };
            let beat = Heartbeat {
                seq: hb_seq,
                mono_ns: now,
                health: bits,
                ..hb_proto
            };
            let _ = ports::send(&hb_pub, beat);
        }
        fieldctl_app::signals::sleep(Duration::from_millis(cfg.poll_ms));
    }
    // what arrived up to the stop (the final safe state) is written too
    st.drain_all();
    st_seq += 1;
    let last = st.status(st_seq, recorder_state::STOPPING);
    let _ = ports::send(&st_pub, last);
    let _ = ports::send(
        &hb_pub,
        Heartbeat {
            seq: hb_seq + 1,
            mono_ns: monotonic_ns(),
            health: health::STOPPING,
            ..hb_proto
        },
    );
    if st.failing_since.is_none() {
        let now = st.clock.now_utc();
        st.w.write_stats(now)?;
        st.w.close()?;
    }
    Ok(Outcome {
        dir: plan.dir,
        files: st.w.files().to_vec(),
        messages: st.w.messages(),
        dropped: st.w.dropped(),
        bytes: st.w.bytes_written(),
        write_errors: st.write_errors,
    })
}
