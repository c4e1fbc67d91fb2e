//! `fieldctl-recorder`: the flight recorder. It subscribes to every iceoryx2 service of
//! one instance and writes MCAP segments (docs/recording.md):
//!
//! - [`format`]: the file and channel convention (topics, encodings, names, UTC);
//! - [`json`]: JSON + JSON Schema of each message type (Foxglove without a plugin);
//! - [`writer`]: segments rotated by size and time under a total cap, metadata and
//!   attachments per segment;
//! - [`reader`]: a recording (directory or file) back as raw messages, refusing a
//!   truncated or corrupt file with a clear error;
//! - [`raw`]: a raw-only segment writer for tests and tools;
//! - [`gaps`]: dropped samples from `seq` gaps per publisher;
//! - [`discover`]: the instance's services, matched to the message types;
//! - [`config`]: the validated config file; [`run`]: the process loop.

pub mod config;
pub mod discover;
pub mod format;
pub mod gaps;
pub mod json;
pub mod raw;
pub mod reader;
pub mod run;
pub mod writer;
