//! Reading a recording (docs/recording.md, the issue-15 MCAP convention): the raw
//! channels (`/raw/<rel>`, message encoding `fieldctl-raw`, data = the message's exact
//! bytes), the `fieldctl` metadata and the attachments of every segment, through the
//! recorder's own reader (`fieldctl_recorder::reader`, strict mode): one reader of
//! the format in the product.
//!
//! A recording is a directory of segments `rec-<instance>-<utc>-<nnnn>.mcap` (read in
//! name order) or one `.mcap` file. Chunk CRCs are checked; a file that ends inside
//! a record (or lacks its end magic) is refused as truncated. Times are the
//! recording's `log_time`, ns.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use fieldctl_recorder::format::{self, META_NAME};
use fieldctl_recorder::reader::{self as rec_reader, ReadError, ReadMode};

/// Why a recording cannot be read.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    // `cause`, not `source`: the message says it once (no source chain to repeat it)
    #[error("recording {path}: {cause}")]
    Io {
        path: PathBuf,
        cause: std::io::Error,
    },
    #[error("recording {path}: no .mcap segment in the directory")]
    NoSegments { path: PathBuf },
    #[error(
        "recording {path}: truncated (the file ends inside a record or before its end magic: {detail})"
    )]
    Truncated { path: PathBuf, detail: String },
    #[error("recording {path}: corrupt ({detail})")]
    Corrupt { path: PathBuf, detail: String },
    #[error("recording {path}: raw channel {topic} carries {got}, an earlier segment {expected}")]
    TypeChanged {
        path: PathBuf,
        topic: String,
        expected: String,
        got: String,
    },
}

/// One raw message: when it was recorded and its exact bytes.
#[derive(Debug, Clone)]
pub struct RawMessage {
    pub log_time_ns: u64,
    pub data: Vec<u8>,
}

/// One raw channel over the whole recording.
#[derive(Debug, Clone, Default)]
pub struct RawChannel {
    /// The message type name (schema name, `fieldctl.RtkSample.v2`).
    pub type_name: String,
    pub messages: Vec<RawMessage>,
}

/// What replay reads of a recording.
#[derive(Debug, Clone, Default)]
pub struct Recording {
    /// The segments read, in order.
    pub segments: Vec<PathBuf>,
    /// By topic (`/raw/kernel/trace`).
    pub raw: BTreeMap<String, RawChannel>,
    /// The `fieldctl` metadata of the first segment.
    pub metadata: BTreeMap<String, String>,
    /// Attachments by name (the first segment's wins).
    pub attachments: BTreeMap<String, Vec<u8>>,
}

impl Recording {
    /// The raw channel `/raw/<rel>`, if recorded.
    pub fn raw(&self, rel: &str) -> Option<&RawChannel> {
        self.raw.get(&format!("/raw/{rel}"))
    }
}

impl From<ReadError> for SourceError {
    fn from(e: ReadError) -> Self {
        match e {
            ReadError::Io { path, source } => Self::Io {
                path: path.into(),
                cause: source,
            },
            ReadError::Empty { path } => Self::NoSegments { path: path.into() },
            ReadError::NotMcap { path } => Self::Corrupt {
                path: path.into(),
                detail: "not an MCAP file (bad magic)".into(),
            },
            ReadError::Truncated { path, messages } => Self::Truncated {
                path: path.into(),
                detail: format!(
                    "no footer after {messages} messages: the recorder was stopped before it closed the file"
                ),
            },
            ReadError::Corrupt {
                path,
                messages,
                detail,
            } => Self::Corrupt {
                path: path.into(),
                detail: format!("after {messages} messages: {detail}"),
            },
            ReadError::BadChannel {
                path,
                topic,
                detail,
            } => Self::Corrupt {
                path: path.into(),
                detail: format!("channel {topic}: {detail}"),
            },
        }
    }
}

/// Read every segment of the recording at `path`.
pub fn read(path: &Path) -> Result<Recording, SourceError> {
    read_filtered(path, &|_| true)
}

/// Read every segment of the recording at `path`, keeping the messages of the raw
/// channels whose topic `keep` accepts (every segment is still read whole, so a
/// damaged one is refused either way).
pub fn read_filtered(path: &Path, keep: &dyn Fn(&str) -> bool) -> Result<Recording, SourceError> {
    let segs = rec_reader::Recording::open(path)?;
    let mut rec = Recording {
        segments: segs.segments.clone(),
        ..Default::default()
    };
    let mut changed = None;
    let mut topic = String::new();
    segs.for_each_raw(ReadMode::Strict, |m| {
        topic.clear();
        topic.push_str(format::RAW_PREFIX);
        topic.push_str(m.rel);
        if !keep(&topic) {
            return;
        }
        let ch = rec.raw.entry(topic.clone()).or_default();
        if ch.type_name.is_empty() {
            ch.type_name = m.type_name.to_owned();
        } else if ch.type_name != m.type_name {
            changed.get_or_insert_with(|| SourceError::TypeChanged {
                path: segs.segments[m.segment].clone(),
                topic: topic.clone(),
                expected: ch.type_name.clone(),
                got: m.type_name.to_owned(),
            });
            return;
        }
        ch.messages.push(RawMessage {
            log_time_ns: m.log_time,
            data: m.data.to_vec(),
        });
    })?;
    if let Some(e) = changed {
        return Err(e);
    }
    rec.metadata = segs
        .metadata(ReadMode::Strict)?
        .into_iter()
        .find(|(seg, name, _)| *seg == 0 && name == META_NAME)
        .map(|(_, _, kv)| kv)
        .unwrap_or_default();
    for (name, data) in segs.attachments(ReadMode::Strict)? {
        rec.attachments.entry(name).or_insert(data);
    }
    Ok(rec)
}
