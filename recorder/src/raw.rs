//! A segment of raw channels only, written after the recorder's convention
//! ([`crate::format`]): for tests and tools that make a recording without the
//! recorder process (replay's tests feed the kernel's core from one). The recorder
//! itself writes with [`crate::writer::SegmentWriter`].

use std::collections::BTreeMap;
use std::path::Path;

use mcap::McapError;

use crate::format::{self, META_NAME, RAW_ENCODING};
use crate::writer::WriteError;

/// Writes a segment after the same convention (raw channels only): for tests and
/// tools that make recordings without the recorder.
pub struct RawWriter {
    w: mcap::Writer<std::io::BufWriter<std::fs::File>>,
    instance: String,
    chans: BTreeMap<String, u16>,
}

impl RawWriter {
    /// A new segment at `path` for machine `instance`.
    pub fn create(path: &Path, instance: &str) -> Result<Self, WriteError> {
        let f = std::fs::File::create(path).map_err(|source| WriteError::Io {
            op: "creating",
            path: path.display().to_string(),
            source,
        })?;
        let w = mcap::WriteOptions::new()
            .chunk_size(Some(64 * 1024))
            .create(std::io::BufWriter::new(f))
            .map_err(|source| WriteError::Mcap {
                path: path.display().to_string(),
                source,
            })?;
        Ok(Self {
            w,
            instance: instance.to_owned(),
            chans: BTreeMap::new(),
        })
    }

    fn err(source: McapError) -> WriteError {
        WriteError::Mcap {
            path: "(raw segment)".into(),
            source,
        }
    }

    /// The `fieldctl` metadata record: `instance` and `kv`.
    pub fn metadata(&mut self, kv: &[(&str, String)]) -> Result<(), WriteError> {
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
    pub fn attach(&mut self, name: &str, data: &[u8]) -> Result<(), WriteError> {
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
    ) -> Result<(), WriteError> {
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
                    (
                        "service",
                        format!("{}/{}/{rel}", fieldctl_ipc::names::ROOT, self.instance),
                    ),
                    ("type", name.to_string()),
                    ("size", size),
                ]
                .into_iter()
                .map(|(k, v)| (k.to_string(), v))
                .collect();
                let topic = format::raw_topic(rel);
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
    pub fn finish(mut self) -> Result<(), WriteError> {
        self.w.finish().map(|_| ()).map_err(Self::err)
    }
}
