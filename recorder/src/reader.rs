//! A recording read back: its segments in name order, their raw messages by channel,
//! their metadata and attachments.
//!
//! A file that is not MCAP, a segment cut short (no footer: the recorder was
//! killed) and a damaged record are each a [`ReadError`] naming the file, never a
//! panic. [`ReadMode::Lenient`] reads a segment cut short up to its last whole chunk
//! instead (what a killed recorder leaves); the default [`ReadMode::Strict`] refuses
//! it, so a replay never silently runs on part of a file.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use mcap::read::{LinearReader, MessageStream, Options};
use mcap::records::Record;

use crate::format;

/// Why a recording cannot be read.
#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    #[error("reading {path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: no recording segments (rec-*.mcap) in this directory")]
    Empty { path: String },
    #[error("{path}: not an MCAP file (bad magic: it does not start with \\x89MCAP0)")]
    NotMcap { path: String },
    #[error(
        "{path}: truncated (the file ends without its footer, after {messages} messages): the recorder was stopped before it closed the file; read it leniently to use the part before the cut"
    )]
    Truncated { path: String, messages: u64 },
    #[error("{path}: corrupt after {messages} messages: {detail}")]
    Corrupt {
        path: String,
        messages: u64,
        detail: String,
    },
    #[error("{path}: channel {topic}: {detail}")]
    BadChannel {
        path: String,
        topic: String,
        detail: String,
    },
}

/// Whether a segment cut short is refused or read up to its last whole chunk.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ReadMode {
    #[default]
    Strict,
    Lenient,
}

/// A metadata record: (segment index, name, key/values).
pub type MetadataRecord = (usize, String, BTreeMap<String, String>);

/// One raw (`/raw/<rel>`) message.
#[derive(Debug, Clone, Copy)]
pub struct RawMessage<'a> {
    /// `<rel>` of the service (`rtk/tower1`).
    pub rel: &'a str,
    /// Full iceoryx2 service name (channel metadata `service`).
    pub service: &'a str,
    /// Versioned type name (`fieldctl.RtkSample.v2`).
    pub type_name: &'a str,
    pub sequence: u32,
    /// Recorder receive time, ns since the Unix epoch.
    pub log_time: u64,
    pub publish_time: u64,
    /// `T::as_bytes()` exactly.
    pub data: &'a [u8],
    /// Index of the segment in [`Recording::segments`].
    pub segment: usize,
}

/// What a read went through.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ReadSummary {
    pub segments: usize,
    pub raw_messages: u64,
    /// Segments read only up to a cut (lenient mode).
    pub truncated: Vec<String>,
}

/// A recording: a directory of segments or one segment file.
#[derive(Debug, Clone)]
pub struct Recording {
    pub segments: Vec<PathBuf>,
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> ReadError + '_ {
    move |source| ReadError::Io {
        path: path.display().to_string(),
        source,
    }
}

fn disp(p: &Path) -> String {
    p.display().to_string()
}

impl Recording {
    /// `path`: a directory (its `rec-*.mcap` files, in name order) or one file.
    pub fn open(path: &Path) -> Result<Self, ReadError> {
        let meta = std::fs::metadata(path).map_err(io_err(path))?;
        if !meta.is_dir() {
            return Ok(Self {
                segments: vec![path.to_owned()],
            });
        }
        let segments: Vec<PathBuf> = crate::writer::list_segments(path)
            .map_err(io_err(path))?
            .into_iter()
            .map(|(p, _)| p)
            .collect();
        if segments.is_empty() {
            return Err(ReadError::Empty { path: disp(path) });
        }
        Ok(Self { segments })
    }

    /// Call `f` for every raw message of every segment, in file order.
    pub fn for_each_raw(
        &self,
        mode: ReadMode,
        mut f: impl FnMut(&RawMessage<'_>),
    ) -> Result<ReadSummary, ReadError> {
        let mut sum = ReadSummary::default();
        for (i, p) in self.segments.iter().enumerate() {
            let buf = std::fs::read(p).map_err(io_err(p))?;
            let truncated = read_segment(p, &buf, i, mode, &mut sum.raw_messages, &mut f)?;
            if truncated {
                sum.truncated.push(disp(p));
            }
            sum.segments += 1;
        }
        Ok(sum)
    }

    /// Metadata records of every segment: (segment index, name, key/values).
    pub fn metadata(&self, mode: ReadMode) -> Result<Vec<MetadataRecord>, ReadError> {
        let mut v = Vec::new();
        self.top_level(mode, |i, r| {
            if let Record::Metadata(m) = r {
                v.push((i, m.name.clone(), m.metadata.clone()));
            }
        })?;
        Ok(v)
    }

    /// Attachments of the first segment that has them: (name, bytes).
    pub fn attachments(&self, mode: ReadMode) -> Result<Vec<(String, Vec<u8>)>, ReadError> {
        let mut v: Vec<(usize, String, Vec<u8>)> = Vec::new();
        self.top_level(mode, |i, r| {
            if let Record::Attachment { header, data, .. } = r {
                v.push((i, header.name.clone(), data.to_vec()));
            }
        })?;
        let first = v.first().map(|a| a.0);
        Ok(v.into_iter()
            .filter(|a| Some(a.0) == first)
            .map(|a| (a.1, a.2))
            .collect())
    }

    fn top_level(
        &self,
        mode: ReadMode,
        mut f: impl FnMut(usize, &Record<'_>),
    ) -> Result<(), ReadError> {
        for (i, p) in self.segments.iter().enumerate() {
            let buf = std::fs::read(p).map_err(io_err(p))?;
            let ends = check_magic(p, &buf, mode)?;
            let opts = read_options(ends);
            let r = LinearReader::new_with_options(&buf, opts).map_err(|e| corrupt(p, 0, e))?;
            for rec in r {
                match rec {
                    Ok(rec) => f(i, &rec),
                    Err(_) if !ends => break, // the cut, in lenient mode
                    Err(e) => return Err(corrupt(p, 0, e)),
                }
            }
        }
        Ok(())
    }
}

fn corrupt(p: &Path, messages: u64, e: mcap::McapError) -> ReadError {
    ReadError::Corrupt {
        path: disp(p),
        messages,
        detail: e.to_string(),
    }
}

/// Chunk CRCs are always checked (a flipped bit in an uncompressed chunk is an
/// error, not a wrong value); a file without its end magic is read up to the cut.
fn read_options(ends: bool) -> enumset::EnumSet<Options> {
    let mut o: enumset::EnumSet<Options> = Options::ValidateChunkCrcs.into();
    if !ends {
        o |= Options::IgnoreEndMagic;
    }
    o
}

/// Checks the start magic; returns whether the end magic is there too (a closed
/// file). A file without it is refused in strict mode.
fn check_magic(p: &Path, buf: &[u8], mode: ReadMode) -> Result<bool, ReadError> {
    if !buf.starts_with(mcap::MAGIC) {
        return Err(ReadError::NotMcap { path: disp(p) });
    }
    let ends = buf.len() >= 2 * mcap::MAGIC.len() && buf.ends_with(mcap::MAGIC);
    if !ends && mode == ReadMode::Strict {
        // count what precedes the cut, for the message
        let mut n = 0;
        if let Ok(s) = MessageStream::new_with_options(buf, Options::IgnoreEndMagic.into()) {
            n = s.take_while(Result::is_ok).count() as u64;
        }
        return Err(ReadError::Truncated {
            path: disp(p),
            messages: n,
        });
    }
    Ok(ends)
}

fn read_segment(
    p: &Path,
    buf: &[u8],
    segment: usize,
    mode: ReadMode,
    count: &mut u64,
    f: &mut impl FnMut(&RawMessage<'_>),
) -> Result<bool, ReadError> {
    let ends = check_magic(p, buf, mode)?;
    let opts = read_options(ends);
    let stream = MessageStream::new_with_options(buf, opts).map_err(|e| corrupt(p, *count, e))?;
    for (seen, m) in stream.enumerate() {
        let m = match m {
            Ok(m) => m,
            Err(_) if !ends => return Ok(true), // lenient: stop at the cut
            Err(e) => return Err(corrupt(p, seen as u64, e)),
        };
        let Some(rel) = format::rel_of_raw_topic(&m.channel.topic) else {
            continue;
        };
        let ch = &m.channel;
        let bad = |detail: &str| ReadError::BadChannel {
            path: disp(p),
            topic: ch.topic.clone(),
            detail: detail.to_owned(),
        };
        if ch.message_encoding != format::RAW_ENCODING {
            return Err(bad("raw channel without the fieldctl-raw encoding"));
        }
        let type_name = ch
            .schema
            .as_ref()
            .map(|s| s.name.as_str())
            .ok_or_else(|| bad("no schema"))?;
        let service = ch.metadata.get("service").map_or("", String::as_str);
        *count += 1;
        f(&RawMessage {
            rel,
            service,
            type_name,
            sequence: m.sequence,
            log_time: m.log_time,
            publish_time: m.publish_time,
            data: &m.data,
            segment,
        });
    }
    Ok(!ends)
}

#[cfg(test)]
mod tests;
