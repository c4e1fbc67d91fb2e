//! Reading a recording (docs/recording.md, the issue-15 MCAP convention): the raw
//! channels (`/raw/<rel>`, message encoding `fieldctl-raw`, data = the message's exact
//! bytes), the `fieldctl` metadata and the attachments of every segment. All MCAP
//! reading of replay is here, so it can be swapped for the recorder's reader.
//!
//! A recording is a directory of segments `rec-<instance>-<utc>-<nnnn>.mcap` (read in
//! name order) or one `.mcap` file. Chunk CRCs are checked; a file that ends inside
//! a record (or lacks its end magic) is refused as truncated. Times are the
//! recording's `log_time`, ns.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use mcap::McapError;
use mcap::read::{ChunkFlattener, Options};
use mcap::records::Record;

/// The raw message encoding of the convention.
pub const RAW_ENCODING: &str = "fieldctl-raw";
/// The metadata record every segment carries.
pub const META_NAME: &str = "fieldctl";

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

/// The segments of `path` (a directory or one file), in name order.
pub fn segments(path: &Path) -> Result<Vec<PathBuf>, SourceError> {
    let io = |cause| SourceError::Io {
        path: path.to_owned(),
        cause,
    };
    let meta = std::fs::metadata(path).map_err(io)?;
    if !meta.is_dir() {
        return Ok(vec![path.to_owned()]);
    }
    let mut segs = Vec::new();
    for e in std::fs::read_dir(path).map_err(io)? {
        let p = e.map_err(io)?.path();
        if p.extension().is_some_and(|x| x == "mcap") {
            segs.push(p);
        }
    }
    if segs.is_empty() {
        return Err(SourceError::NoSegments {
            path: path.to_owned(),
        });
    }
    segs.sort();
    Ok(segs)
}

/// Read every segment of the recording at `path`.
pub fn read(path: &Path) -> Result<Recording, SourceError> {
    read_filtered(path, &|_| true)
}

/// Read every segment of the recording at `path`, keeping the messages of the raw
/// channels whose topic `keep` accepts (every segment is still read whole, so a
/// damaged one is refused either way).
pub fn read_filtered(path: &Path, keep: &dyn Fn(&str) -> bool) -> Result<Recording, SourceError> {
    let mut rec = Recording::default();
    for seg in segments(path)? {
        let bytes = std::fs::read(&seg).map_err(|cause| SourceError::Io {
            path: seg.clone(),
            cause,
        })?;
        read_segment(&seg, &bytes, keep, &mut rec)?;
        rec.segments.push(seg);
    }
    Ok(rec)
}

fn mcap_error(path: &Path, e: McapError) -> SourceError {
    let detail = e.to_string();
    let path = path.to_owned();
    match e {
        McapError::UnexpectedEof => SourceError::Truncated { path, detail },
        _ => SourceError::Corrupt { path, detail },
    }
}

/// Add one segment's raw messages, metadata and attachments to `rec`.
fn read_segment(
    path: &Path,
    bytes: &[u8],
    keep: &dyn Fn(&str) -> bool,
    rec: &mut Recording,
) -> Result<(), SourceError> {
    let first = rec.segments.is_empty();
    let reader = ChunkFlattener::new_with_options(bytes, Options::ValidateChunkCrcs.into())
        .map_err(|e| mcap_error(path, e))?;
    // Schema and channel ids are per segment.
    let mut schemas: BTreeMap<u16, String> = BTreeMap::new();
    let mut channels: BTreeMap<u16, String> = BTreeMap::new();
    let mut ended = false;
    for r in reader {
        match r.map_err(|e| mcap_error(path, e))? {
            Record::Schema { header, .. } => {
                schemas.insert(header.id, header.name);
            }
            Record::Channel(c) if c.message_encoding == RAW_ENCODING && keep(&c.topic) => {
                let ty = schemas.get(&c.schema_id).cloned().unwrap_or_default();
                let ch = rec.raw.entry(c.topic.clone()).or_default();
                if ch.type_name.is_empty() {
                    ch.type_name = ty;
                } else if ch.type_name != ty {
                    return Err(SourceError::TypeChanged {
                        path: path.to_owned(),
                        topic: c.topic,
                        expected: ch.type_name.clone(),
                        got: ty,
                    });
                }
                channels.insert(c.id, c.topic);
            }
            Record::Message { header, data } => {
                if let Some(topic) = channels.get(&header.channel_id)
                    && let Some(ch) = rec.raw.get_mut(topic)
                {
                    ch.messages.push(RawMessage {
                        log_time_ns: header.log_time,
                        data: data.into_owned(),
                    });
                }
            }
            Record::Metadata(m) if first && m.name == META_NAME => rec.metadata = m.metadata,
            Record::Attachment { header, data, .. } => {
                rec.attachments
                    .entry(header.name)
                    .or_insert_with(|| data.into_owned());
            }
            Record::Footer(_) => ended = true,
            _ => {}
        }
    }
    if !ended {
        return Err(SourceError::Truncated {
            path: path.to_owned(),
            detail: "no footer record".into(),
        });
    }
    Ok(())
}

/// Writes a segment after the same convention (raw channels only): for tests and
/// tools that make recordings without the recorder.
pub struct RawWriter {
    w: mcap::Writer<std::io::BufWriter<std::fs::File>>,
    instance: String,
    chans: BTreeMap<String, u16>,
}

impl RawWriter {
    /// A new segment at `path` for machine `instance`.
    pub fn create(path: &Path, instance: &str) -> Result<Self, SourceError> {
        let f = std::fs::File::create(path).map_err(|cause| SourceError::Io {
            path: path.to_owned(),
            cause,
        })?;
        let w = mcap::WriteOptions::new()
            .chunk_size(Some(64 * 1024))
            .create(std::io::BufWriter::new(f))
            .map_err(|e| mcap_error(path, e))?;
        Ok(Self {
            w,
            instance: instance.to_owned(),
            chans: BTreeMap::new(),
        })
    }

    fn err(e: McapError) -> SourceError {
        mcap_error(Path::new("(writing)"), e)
    }

    /// The `fieldctl` metadata record: `instance` and `kv`.
    pub fn metadata(&mut self, kv: &[(&str, String)]) -> Result<(), SourceError> {
        let mut metadata: BTreeMap<String, String> =
            kv.iter().map(|(k, v)| (k.to_string(), v.clone())).collect();
        metadata.insert("instance".into(), self.instance.clone());
        let m = mcap::records::Metadata {
            name: META_NAME.into(),
            metadata,
        };
        self.w.write_metadata(&m).map_err(Self::err)
    }

    /// An attachment (`kernel.toml`).
    pub fn attach(&mut self, name: &str, data: &[u8]) -> Result<(), SourceError> {
        let a = mcap::Attachment {
            log_time: 0,
            create_time: 0,
            name: name.into(),
            media_type: "application/octet-stream".into(),
            data: data.into(),
        };
        self.w.attach(&a).map_err(Self::err)
    }

    /// Message `m` of service `fieldctl/<instance>/<rel>` on `/raw/<rel>`.
    pub fn put<T: fieldctl_ipc::wire::Wire>(
        &mut self,
        rel: &str,
        log_time: u64,
        seq: u64,
        m: &T,
    ) -> Result<(), SourceError> {
        let name = <T as fieldctl_ipc::wire::Wire>::type_name();
        let id = match self.chans.get(rel) {
            Some(&id) => id,
            None => {
                let size = size_of::<T>().to_string();
                let data = format!("size={size}");
                let schema = self
                    .w
                    .add_schema(name, RAW_ENCODING, data.as_bytes())
                    .map_err(Self::err)?;
                let meta: BTreeMap<String, String> = [
                    ("service", format!("fieldctl/{}/{rel}", self.instance)),
                    ("type", name.to_string()),
                    ("size", size),
                ]
                .into_iter()
                .map(|(k, v)| (k.to_string(), v))
                .collect();
                let topic = format!("/raw/{rel}");
                let id = self
                    .w
                    .add_channel(schema, &topic, RAW_ENCODING, &meta)
                    .map_err(Self::err)?;
                self.chans.insert(rel.to_owned(), id);
                id
            }
        };
        let h = mcap::records::MessageHeader {
            channel_id: id,
            sequence: seq as u32,
            log_time,
            publish_time: log_time,
        };
        self.w
            .write_to_known_channel(&h, m.as_bytes())
            .map_err(Self::err)
    }

    /// Write the summary and footer.
    pub fn finish(mut self) -> Result<(), SourceError> {
        self.w.finish().map(|_| ()).map_err(Self::err)
    }
}
