//! The flight recorder as the supervisor sees it: its last `RecorderStatus`, whether
//! its process runs, and what is wrong with the recording (never a safety cause: a
//! recorder failure is a warning in `fieldctl status` and the final report).

use std::time::Instant;

use fieldctl_ipc::RecorderStatus;
use fieldctl_ipc::msg::recorder_state;

use crate::config::ProcessKind;
use crate::control::RecordingView;
use crate::link;

use super::Supervisor;

/// A status older than this (wall) means the recorder is not recording.
const STALE_MS: u64 = 3000;

impl Supervisor {
    pub(super) fn drain_recorder(&mut self) {
        if let Some(s) = link::drain_all(&self.link.recorder_status).pop() {
            self.recorder = Some((s, Instant::now()));
        }
    }

    /// The recording dir: the recorder's `--out` argument, expanded.
    pub(super) fn recording_dir(&self) -> Option<std::path::PathBuf> {
        let p = self
            .procs
            .iter()
            .find(|p| p.spec.kind == ProcessKind::Recorder)?;
        let i = p.spec.args.iter().position(|a| a == "--out")?;
        let out = p.spec.args.get(i + 1)?;
        Some(self.vars_path(out, &p.spec.name))
    }

    pub(super) fn recording_view(&self) -> Option<RecordingView> {
        let p = self
            .procs
            .iter()
            .find(|p| p.spec.kind == ProcessKind::Recorder)?;
        let last = self.recorder.as_ref();
        let st: RecorderStatus = last.map(|l| l.0).unwrap_or_default();
        let age = last.map(|l| l.1.elapsed().as_millis() as u64);
        let mut warn = Vec::new();
        let ending = self.shutdown || self.finished;
        if p.run.is_none() && !ending {
            warn.push(format!("recorder {} is not running", p.spec.name));
        } else if age.is_none_or(|a| a > STALE_MS) && !ending {
            warn.push(format!(
                "no recorder status for {}",
                age.map_or("the whole run".into(), |a| format!(
                    "{:.1} s",
                    a as f64 / 1000.0
                ))
            ));
        }
        if st.state == recorder_state::FAILING {
            warn.push("recorder cannot write (see its log)".into());
        }
        if st.write_errors > 0 {
            warn.push(format!("{} samples not written", st.write_errors));
        }
        if st.dropped > 0 {
            warn.push(format!(
                "{} samples dropped before the recorder",
                st.dropped
            ));
        }
        Some(RecordingView {
            process: p.spec.name.clone(),
            dir: self.recording_dir().map(|d| d.display().to_string()),
            file: last.map(|l| l.0.file_name()).filter(|f| !f.is_empty()),
            bytes_written: st.bytes_written,
            messages: st.messages,
            dropped: st.dropped,
            write_errors: st.write_errors,
            status_age_ms: age,
            warning: (!warn.is_empty()).then(|| warn.join("; ")),
        })
    }

    /// The segment files in the recording dir at the end of the run, in name order.
    pub(super) fn recording_files(&self) -> Vec<String> {
        let Some(dir) = self.recording_dir() else {
            return Vec::new();
        };
        let mut v: Vec<String> = std::fs::read_dir(&dir)
            .into_iter()
            .flatten()
            .flatten()
            .filter_map(|e| e.file_name().into_string().ok())
            .filter(|n| n.starts_with("rec-") && n.ends_with(".mcap"))
            .collect();
        v.sort();
        v
    }
}

/// CLOCK_REALTIME now, ns since the Unix epoch.
pub(super) fn realtime_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

#[cfg(test)]
mod tests {
    use super::super::report::{Summary, final_report, utc_text};
    use crate::control::RecordingView;
    use crate::safety::{Cause, Event, SafetyState};

    #[test]
    fn the_report_names_the_recording_and_gives_event_times_in_utc() {
        // 2026-12-18T09:30:05Z
        assert_eq!(
            utc_text(1_797_586_205_042_000_000),
            "2026-12-18T09:30:05.042Z"
        );
        assert_eq!(
            utc_text(951_782_400_000_000_000),
            "2000-02-29T00:00:00.000Z"
        );
        let s = Summary {
            events: vec![Event {
                at_ms: 1_500,
                state: SafetyState::SafeStopped {
                    cause: Cause::Operator,
                    since_ms: 1_500,
                },
            }],
            swaps: vec![],
            histograms: Default::default(),
            reports: vec![],
            finished: false,
            run_dir: "/run/x".into(),
            uptime: std::time::Duration::from_secs(2),
            kernel_latency: None,
            kernel: None,
            failure: None,
            outcome: crate::outcome::RunOutcome::NotCompleted(
                "the kernel did not end the job (shutdown requested)".into(),
            ),
            recording: Some(RecordingView {
                process: "recorder".into(),
                dir: Some("/run/x/recording".into()),
                file: Some("rec-m1-20261218T093003Z-0000.mcap".into()),
                bytes_written: 2_500_000,
                messages: 1234,
                dropped: 3,
                write_errors: 0,
                status_age_ms: Some(100),
                warning: Some("3 samples dropped before the recorder".into()),
            }),
            recording_files: vec!["rec-m1-20261218T093003Z-0000.mcap".into()],
            utc_at_start_ns: 1_797_586_203_000_000_000,
        };
        let r = final_report(&s, 440.0);
        assert!(
            r.contains("1.500 s  2026-12-18T09:30:04.500Z  safe stop"),
            "{r}"
        );
        assert!(r.contains("dir: /run/x/recording"), "{r}");
        // the line scripts/soak-main-job.sh reads
        assert!(
            r.lines().any(|l| l
                == "outcome: NOT COMPLETED: the kernel did not end the job (shutdown requested)"),
            "{r}"
        );
        assert!(r.contains("  rec-m1-20261218T093003Z-0000.mcap"), "{r}");
        assert!(r.contains("1234 messages, 3 dropped"), "{r}");
        assert!(r.contains("WARNING: 3 samples dropped"), "{r}");
        let none = Summary {
            recording_files: vec![],
            ..s
        };
        assert!(final_report(&none, 440.0).contains("WARNING: no recording files"));
    }
}
