//! What the flight recorder (`fieldctl-recorder`) publishes: the file it writes now
//! and its counts, for the supervisor's status and final report.

use iceoryx2::prelude::ZeroCopySend;

/// Bytes of [`RecorderStatus::file_name`].
pub const RECORDER_FILE_NAME_LEN: usize = 96;

/// [`RecorderStatus::state`] codes.
pub mod recorder_state {
    /// Writing.
    pub const RECORDING: u8 = 0;
    /// The last write failed (disk full, permissions); the recorder retries with a
    /// new segment and keeps counting what it could not write as dropped.
    pub const FAILING: u8 = 1;
    /// Closing its files (last status before exit).
    pub const STOPPING: u8 = 2;
}

/// The flight recorder's status, published about once a second (history 1).
///
/// Service: [`crate::names::Names::recorder_status`].
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("fieldctl.RecorderStatus.v1")]
pub struct RecorderStatus {
    pub seq: u64,
    pub mono_ns: u64,
    /// Bytes written to every segment since the recorder started (deleted ones too).
    pub bytes_written: u64,
    /// Messages written (raw channel records; the JSON twin is not counted again).
    pub messages: u64,
    /// Samples lost before they reached the recorder (seq gaps per publisher, i.e.
    /// subscriber buffer overflows), summed over every channel.
    pub dropped: u64,
    /// Messages received but not written (write errors).
    pub write_errors: u64,
    /// Index of the current segment (0 = first of this run).
    pub segment_index: u32,
    /// Segments deleted to keep the total under its cap.
    pub segments_deleted: u32,
    /// iceoryx2 services being recorded.
    pub channels: u16,
    /// [`recorder_state`] code.
    pub state: u8,
    pub _reserved: [u8; 5],
    /// The current segment's file name (no directory), UTF-8, NUL-padded.
    pub file_name: [u8; RECORDER_FILE_NAME_LEN],
}

impl RecorderStatus {
    /// Store `name`, cut at a character boundary to fit.
    pub fn set_file_name(&mut self, name: &str) {
        self.file_name = [0; RECORDER_FILE_NAME_LEN];
        let mut end = name.len().min(RECORDER_FILE_NAME_LEN);
        while !name.is_char_boundary(end) {
            end -= 1;
        }
        self.file_name[..end].copy_from_slice(&name.as_bytes()[..end]);
    }

    /// The file name (up to the first NUL; invalid UTF-8 is replaced).
    pub fn file_name(&self) -> String {
        let end = self
            .file_name
            .iter()
            .position(|&b| b == 0)
            .unwrap_or(RECORDER_FILE_NAME_LEN);
        String::from_utf8_lossy(&self.file_name[..end]).into_owned()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn file_name_roundtrips_and_is_cut_at_a_char_boundary() {
        let mut s = RecorderStatus::default();
        s.set_file_name("rec-irrigator-20261218T093000Z-0003.mcap");
        assert_eq!(s.file_name(), "rec-irrigator-20261218T093000Z-0003.mcap");
        let long = "é".repeat(60); // 120 bytes
        s.set_file_name(&long);
        assert_eq!(s.file_name(), "é".repeat(48));
        s.set_file_name("");
        assert_eq!(s.file_name(), "");
    }
}
