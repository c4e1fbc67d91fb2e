//! Rotated MCAP segments in one directory, under a total size cap.
//!
//! A segment is closed (summary, indexes, footer: a valid file) and the next one
//! opened when it reaches `segment_max_bytes` or `segment_max_s`; before a new one
//! opens, the oldest segments of the directory are deleted until the closed ones
//! plus one full segment fit `total_cap_bytes`, so the newest data is kept. Each
//! segment carries every channel, the `fieldctl` metadata and the attachments, so
//! it can be read alone. [`SegmentWriter::flush`] finishes the chunk in progress:
//! a recorder killed afterwards leaves a file readable up to there (no footer).
//! Sizes in bytes, times in ns since the Unix epoch (the recorder's log time).

use std::cell::Cell;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::rc::Rc;

use mcap::records::{MessageHeader, Metadata};
use mcap::{Attachment, WriteOptions, Writer};
use serde_json::json;

use crate::format::{self, utc_rfc3339};
use crate::json::Codec;

/// Writer settings (validated by [`crate::config`]).
#[derive(Debug, Clone)]
pub struct WriterConfig {
    pub dir: PathBuf,
    pub instance: String,
    pub segment_max_bytes: u64,
    pub segment_max_ns: u64,
    pub total_cap_bytes: u64,
    /// zstd chunks (else uncompressed).
    pub compress: bool,
    /// Target chunk size before compression.
    pub chunk_bytes: u64,
    /// `--meta KEY=VALUE`, in every segment's `fieldctl` metadata.
    pub meta: BTreeMap<String, String>,
    /// `--attach NAME=PATH`: (name, bytes), in every segment.
    pub attachments: Vec<(String, Vec<u8>)>,
}

/// A failed file operation, naming the file.
#[derive(Debug, thiserror::Error)]
pub enum WriteError {
    #[error("{op} {path}: {source}")]
    Io {
        op: &'static str,
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("writing MCAP {path}: {source}")]
    Mcap {
        path: String,
        #[source]
        source: mcap::McapError,
    },
    #[error("no segment open (the last one failed)")]
    NoSegment,
}

/// One recorded iceoryx2 service.
#[derive(Debug, Clone)]
pub struct ChannelSpec {
    /// `<rel>` of `fieldctl/<instance>/<rel>`.
    pub rel: String,
    pub service: String,
    pub type_name: String,
    pub size: usize,
    /// Its JSON twin, if the type has a codec.
    pub json: Option<&'static Codec>,
}

/// Index of a channel in [`SegmentWriter::add_channel`] order.
pub type ChannelId = usize;

/// Counts of one channel.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ChannelCounts {
    pub messages: u64,
    pub dropped: u64,
}

/// A position-tracking file: the MCAP writer seeks back to patch lengths, so the
/// file's size is the highest position written.
struct Counted {
    f: BufWriter<File>,
    pos: u64,
    size: Rc<Cell<u64>>,
}

impl Write for Counted {
    fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
        let n = self.f.write(b)?;
        self.pos += n as u64;
        self.size.set(self.size.get().max(self.pos));
        Ok(n)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.f.flush()
    }
}

impl Seek for Counted {
    fn seek(&mut self, p: SeekFrom) -> std::io::Result<u64> {
        self.pos = self.f.seek(p)?;
        Ok(self.pos)
    }
}

struct Segment {
    w: Writer<Counted>,
    path: PathBuf,
    size: Rc<Cell<u64>>,
    started_ns: u64,
    /// (raw channel id, json channel id) per [`ChannelId`]; None until first use.
    ids: Vec<Option<(u16, Option<u16>)>>,
    stats_id: Option<u16>,
    counts: Vec<ChannelCounts>,
}

/// The segments of one recording.
pub struct SegmentWriter {
    cfg: WriterConfig,
    channels: Vec<ChannelSpec>,
    totals: Vec<ChannelCounts>,
    seg: Option<Segment>,
    index: u32,
    /// Bytes of the segments already closed (deleted ones too).
    closed_bytes: u64,
    deleted: u32,
    files: Vec<String>,
}

fn io<'a>(op: &'static str, path: &'a Path) -> impl FnOnce(std::io::Error) -> WriteError + 'a {
    move |source| WriteError::Io {
        op,
        path: path.display().to_string(),
        source,
    }
}

fn mc(path: &Path) -> impl FnOnce(mcap::McapError) -> WriteError + '_ {
    move |source| WriteError::Mcap {
        path: path.display().to_string(),
        source,
    }
}

impl SegmentWriter {
    /// Create the directory and open the first segment, started at `now_ns`.
    pub fn create(cfg: WriterConfig, now_ns: u64) -> Result<Self, WriteError> {
        std::fs::create_dir_all(&cfg.dir).map_err(io("creating", &cfg.dir))?;
        let mut w = Self {
            cfg,
            channels: Vec::new(),
            totals: Vec::new(),
            seg: None,
            index: 0,
            closed_bytes: 0,
            deleted: 0,
            files: Vec::new(),
        };
        w.open_segment(now_ns)?;
        Ok(w)
    }

    /// Register a channel (written to every segment from its first message on).
    pub fn add_channel(&mut self, spec: ChannelSpec) -> ChannelId {
        self.channels.push(spec);
        self.totals.push(ChannelCounts::default());
        if let Some(s) = &mut self.seg {
            s.ids.push(None);
            s.counts.push(ChannelCounts::default());
        }
        self.channels.len() - 1
    }

    pub fn channels(&self) -> &[ChannelSpec] {
        &self.channels
    }

    fn open_segment(&mut self, now_ns: u64) -> Result<(), WriteError> {
        self.enforce_cap()?;
        let name = format::segment_file_name(&self.cfg.instance, now_ns, self.index);
        let path = self.cfg.dir.join(&name);
        let f = File::create(&path).map_err(io("creating", &path))?;
        let size = Rc::new(Cell::new(0));
        let counted = Counted {
            f: BufWriter::with_capacity(256 * 1024, f),
            pos: 0,
            size: size.clone(),
        };
        let compression = self.cfg.compress.then_some(mcap::Compression::Zstd);
        let mut w = WriteOptions::new()
            .profile(format::PROFILE)
            .library(format!("fieldctl-recorder {}", format::RECORDER_VERSION))
            .compression(compression)
            .chunk_size(Some(self.cfg.chunk_bytes))
            .create(counted)
            .map_err(mc(&path))?;
        let mut meta = self.cfg.meta.clone();
        meta.insert("instance".into(), self.cfg.instance.clone());
        meta.insert("recorder_version".into(), format::RECORDER_VERSION.into());
        meta.insert("segment_index".into(), self.index.to_string());
        meta.insert("started_utc".into(), utc_rfc3339(now_ns));
        meta.insert("started_ns".into(), now_ns.to_string());
        w.write_metadata(&Metadata {
            name: format::META_NAME.into(),
            metadata: meta,
        })
        .map_err(mc(&path))?;
        for (n, data) in &self.cfg.attachments {
            let media = if n.ends_with(".toml") {
                "application/toml"
            } else {
                "application/octet-stream"
            };
            w.attach(&Attachment {
                log_time: now_ns,
                create_time: now_ns,
                name: n.clone(),
                media_type: media.into(),
                data: data.as_slice().into(),
            })
            .map_err(mc(&path))?;
        }
        self.files.push(name);
        let n = self.channels.len();
        self.seg = Some(Segment {
            w,
            path,
            size,
            started_ns: now_ns,
            ids: vec![None; n],
            stats_id: None,
            counts: vec![ChannelCounts::default(); n],
        });
        Ok(())
    }

    /// Delete the oldest segment files of the directory until they plus one full
    /// segment fit the cap (the open segment, if any, is never deleted).
    fn enforce_cap(&mut self) -> Result<(), WriteError> {
        let mut files = list_segments(&self.cfg.dir).map_err(io("listing", &self.cfg.dir))?;
        let current = self.seg.as_ref().map(|s| s.path.clone());
        files.retain(|(p, _)| Some(p) != current.as_ref());
        let mut total: u64 = files.iter().map(|(_, n)| n).sum();
        let mut i = 0;
        while total + self.cfg.segment_max_bytes > self.cfg.total_cap_bytes && i < files.len() {
            let (p, n) = &files[i];
            std::fs::remove_file(p).map_err(io("deleting", p))?;
            tracing::info!(file = %p.display(), bytes = n, "segment deleted (total cap)");
            total -= n;
            self.deleted += 1;
            i += 1;
        }
        Ok(())
    }

    fn rotate_if_due(&mut self, log_ns: u64) -> Result<(), WriteError> {
        let due = match &self.seg {
            Some(s) => {
                s.size.get() >= self.cfg.segment_max_bytes
                    || log_ns.saturating_sub(s.started_ns) >= self.cfg.segment_max_ns
            }
            None => true,
        };
        if due {
            self.close_segment()?;
            self.index += 1;
            self.open_segment(log_ns)?;
        }
        Ok(())
    }

    fn ids(&mut self, ch: ChannelId) -> Result<(u16, Option<u16>), WriteError> {
        let spec = &self.channels[ch];
        let s = self.seg.as_mut().ok_or(WriteError::NoSegment)?;
        if let Some(ids) = s.ids[ch] {
            return Ok(ids);
        }
        let path = s.path.clone();
        let mut meta = BTreeMap::new();
        meta.insert("service".to_string(), spec.service.clone());
        meta.insert("type".to_string(), spec.type_name.clone());
        meta.insert("size".to_string(), spec.size.to_string());
        let text = format!("size={}", spec.size);
        let sid =
            s.w.add_schema(&spec.type_name, format::RAW_ENCODING, text.as_bytes())
                .map_err(mc(&path))?;
        let raw =
            s.w.add_channel(
                sid,
                &format::raw_topic(&spec.rel),
                format::RAW_ENCODING,
                &meta,
            )
            .map_err(mc(&path))?;
        let json = match spec.json {
            Some(c) => {
                let schema = serde_json::to_vec(&(c.schema)()).unwrap_or_default();
                let jid =
                    s.w.add_schema(&spec.type_name, format::JSONSCHEMA_ENCODING, &schema)
                        .map_err(mc(&path))?;
                Some(
                    s.w.add_channel(
                        jid,
                        &format::json_topic(&spec.rel),
                        format::JSON_ENCODING,
                        &meta,
                    )
                    .map_err(mc(&path))?,
                )
            }
            None => None,
        };
        s.ids[ch] = Some((raw, json));
        Ok((raw, json))
    }

    /// Write one sample: its exact bytes on the raw channel and its JSON twin.
    pub fn write(
        &mut self,
        ch: ChannelId,
        seq: u64,
        log_ns: u64,
        publish_ns: u64,
        bytes: &[u8],
    ) -> Result<(), WriteError> {
        self.rotate_if_due(log_ns)?;
        let (raw, json) = self.ids(ch)?;
        let codec = self.channels[ch].json;
        let s = self.seg.as_mut().ok_or(WriteError::NoSegment)?;
        let mut header = MessageHeader {
            channel_id: raw,
            sequence: seq as u32,
            log_time: log_ns,
            publish_time: publish_ns,
        };
        s.w.write_to_known_channel(&header, bytes)
            .map_err(mc(&s.path))?;
        if let (Some(jid), Some(c)) = (json, codec)
            && let Some(v) = (c.to_json)(bytes)
        {
            header.channel_id = jid;
            let text = serde_json::to_vec(&v).unwrap_or_default();
            s.w.write_to_known_channel(&header, &text)
                .map_err(mc(&s.path))?;
        }
        s.counts[ch].messages += 1;
        self.totals[ch].messages += 1;
        Ok(())
    }

    /// Count `n` samples of `ch` lost before the recorder got them.
    pub fn add_dropped(&mut self, ch: ChannelId, n: u64) {
        self.totals[ch].dropped += n;
        if let Some(s) = &mut self.seg {
            s.counts[ch].dropped += n;
        }
    }

    /// The per-channel counts as JSON (`{"rtk/tower0": {"messages": .., "dropped": ..}}`).
    pub fn stats_json(&self) -> serde_json::Value {
        let mut m = serde_json::Map::new();
        for (c, t) in self.channels.iter().zip(&self.totals) {
            m.insert(
                c.rel.clone(),
                json!({"messages": t.messages, "dropped": t.dropped}),
            );
        }
        json!({
            "channels": m,
            "messages": self.messages(),
            "dropped": self.dropped(),
            "bytes_written": self.bytes_written(),
            "segment_index": self.index,
            "segments_deleted": self.deleted,
        })
    }

    /// Write the counts to [`format::STATS_TOPIC`].
    pub fn write_stats(&mut self, log_ns: u64) -> Result<(), WriteError> {
        self.rotate_if_due(log_ns)?;
        let v = self.stats_json();
        let s = self.seg.as_mut().ok_or(WriteError::NoSegment)?;
        let id = match s.stats_id {
            Some(id) => id,
            None => {
                let schema = json!({
                    "$schema": "https://json-schema.org/draft/2020-12/schema",
                    "title": format::STATS_SCHEMA,
                    "type": "object",
                    "properties": {
                        "channels": {"type": "object"}, "messages": {"type": "integer"},
                        "dropped": {"type": "integer"}, "bytes_written": {"type": "integer"},
                        "segment_index": {"type": "integer"},
                        "segments_deleted": {"type": "integer"}
                    }
                });
                let sid =
                    s.w.add_schema(
                        format::STATS_SCHEMA,
                        format::JSONSCHEMA_ENCODING,
                        schema.to_string().as_bytes(),
                    )
                    .map_err(mc(&s.path))?;
                let id =
                    s.w.add_channel(
                        sid,
                        format::STATS_TOPIC,
                        format::JSON_ENCODING,
                        &BTreeMap::new(),
                    )
                    .map_err(mc(&s.path))?;
                s.stats_id = Some(id);
                id
            }
        };
        let header = MessageHeader {
            channel_id: id,
            sequence: 0,
            log_time: log_ns,
            publish_time: log_ns,
        };
        s.w.write_to_known_channel(&header, v.to_string().as_bytes())
            .map_err(mc(&s.path))
    }

    /// Finish the chunk in progress and flush it to the file.
    pub fn flush(&mut self) -> Result<(), WriteError> {
        let s = self.seg.as_mut().ok_or(WriteError::NoSegment)?;
        s.w.flush().map_err(mc(&s.path))
    }

    fn close_segment(&mut self) -> Result<(), WriteError> {
        let Some(mut s) = self.seg.take() else {
            return Ok(());
        };
        let mut meta = BTreeMap::new();
        for (c, n) in self.channels.iter().zip(&s.counts) {
            meta.insert(format!("{}.messages", c.rel), n.messages.to_string());
            meta.insert(format!("{}.dropped", c.rel), n.dropped.to_string());
        }
        meta.insert("dropped_total".into(), self.dropped().to_string());
        meta.insert("messages_total".into(), self.messages().to_string());
        let r =
            s.w.write_metadata(&Metadata {
                name: format::STATS_META_NAME.into(),
                metadata: meta,
            })
            .and_then(|()| s.w.finish().map(drop))
            .map_err(mc(&s.path));
        let flushed = s.w.into_inner().f.into_inner().map_err(|e| e.into_error());
        self.closed_bytes += s.size.get();
        r?;
        let f = flushed.map_err(io("writing", &s.path))?;
        f.sync_all().map_err(io("syncing", &s.path))
    }

    /// Close the current segment (a valid file with summary and index). After a
    /// failed write the writer has no segment; [`Self::reopen`] starts a new one.
    pub fn close(&mut self) -> Result<(), WriteError> {
        self.close_segment()
    }

    /// Drop a failed segment (keeping what its file holds) and open the next.
    pub fn reopen(&mut self, now_ns: u64) -> Result<(), WriteError> {
        if let Some(s) = self.seg.take() {
            self.closed_bytes += s.size.get();
            // its Writer's drop tries to finish the file; errors are ignored there
        }
        self.index += 1;
        self.open_segment(now_ns)
    }

    pub fn has_segment(&self) -> bool {
        self.seg.is_some()
    }

    /// File name of the open segment (else of the last one).
    pub fn current_file_name(&self) -> &str {
        self.files.last().map_or("", String::as_str)
    }

    /// Every segment file name this writer opened, in order.
    pub fn files(&self) -> &[String] {
        &self.files
    }

    pub fn segment_index(&self) -> u32 {
        self.index
    }

    pub fn segments_deleted(&self) -> u32 {
        self.deleted
    }

    pub fn bytes_written(&self) -> u64 {
        self.closed_bytes + self.seg.as_ref().map_or(0, |s| s.size.get())
    }

    pub fn messages(&self) -> u64 {
        self.totals.iter().map(|t| t.messages).sum()
    }

    pub fn dropped(&self) -> u64 {
        self.totals.iter().map(|t| t.dropped).sum()
    }

    pub fn counts(&self, ch: ChannelId) -> ChannelCounts {
        self.totals[ch]
    }
}

/// Segment files of `dir` with their sizes, oldest (by name) first.
pub fn list_segments(dir: &Path) -> std::io::Result<Vec<(PathBuf, u64)>> {
    let mut v = Vec::new();
    for e in std::fs::read_dir(dir)? {
        let e = e?;
        let name = e.file_name();
        if name.to_str().is_some_and(format::is_segment_file_name) {
            v.push((e.path(), e.metadata()?.len()));
        }
    }
    v.sort();
    Ok(v)
}

#[cfg(test)]
mod tests;
