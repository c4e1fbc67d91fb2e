//! What a run shows: the `fieldctl status` answer, the progress line and the final
//! report.

use std::io::Write as _;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use fieldctl_ipc::{EpochSource, FixQuality, KernelMode};

use crate::control::{self, KernelView, ProcStatus, Status, SwapReport};
use crate::latency::{self, Set};
use crate::process::Running;
use crate::safety::SafetyState;

use super::Supervisor;

/// What a run ends with.
#[derive(Debug, Clone)]
pub struct Summary {
    pub events: Vec<crate::safety::Event>,
    pub swaps: Vec<SwapReport>,
    pub histograms: Set,
    pub reports: Vec<(String, String)>,
    pub finished: bool,
    pub run_dir: PathBuf,
    /// Wall time from supervisor start to the end of the run.
    pub uptime: Duration,
    /// The kernel's last latency snapshot (its own histograms, wall clock).
    pub kernel_latency: Option<Vec<control::HistSummary>>,
    /// The kernel's last counters: cycles, overruns, missed periods.
    pub kernel: Option<KernelView>,
    /// Why the run ended in failure, if not by a stop the operator can answer (a
    /// crashed field that is not restarted).
    pub failure: Option<String>,
    /// The run's true outcome ([`crate::outcome`]): the supervisor exits non-zero when
    /// it is not completed.
    pub outcome: crate::outcome::RunOutcome,
    /// The flight recorder at the end of the run, if the stack has one.
    pub recording: Option<control::RecordingView>,
    /// Its segment files, in name (= time) order.
    pub recording_files: Vec<String>,
    /// CLOCK_REALTIME (UTC, ns) of supervisor time 0: an event at `at_ms` is at
    /// `utc_at_start_ns + at_ms` in the recording's log_time terms.
    pub utc_at_start_ns: u64,
}

impl Supervisor {
    pub(super) fn status(&self, now: Duration) -> Status {
        let processes = self
            .procs
            .iter()
            .map(|p| {
                // the recorder is not watched by the safety monitor: healthy = beating
                let healthy = if p.spec.kind == crate::config::ProcessKind::Recorder {
                    p.last_hb
                        .is_some_and(|t| t.elapsed() < Duration::from_secs(2))
                } else {
                    self.monitor.healthy(&p.spec.name, now)
                };
                let state = match (&p.run, p.restart_at, p.gave_up) {
                    (Some(_), _, _) if healthy => "running",
                    (Some(_), _, _) => "unhealthy",
                    (None, Some(_), _) => "restarting",
                    (None, None, true) => "stopped",
                    (None, None, false) => "down",
                };
                let swapping = self
                    .swap
                    .as_ref()
                    .is_some_and(|s| self.procs[s.idx].spec.name == p.spec.name);
                ProcStatus {
                    name: p.spec.name.clone(),
                    kind: format!("{:?}", p.spec.kind).to_lowercase(),
                    pid: p.run.as_ref().map(Running::pid),
                    state: if swapping {
                        "swapping".into()
                    } else {
                        state.into()
                    },
                    restarts: p.backoff.restarts,
                    heartbeat_age_ms: p.last_hb.map(|t| t.elapsed().as_millis() as u64),
                    health: p.last_health,
                    auth_refused: p.auth.map_or(0, |a| a.0),
                    auth_stale: p.auth.map_or(0, |a| a.1),
                    auth_topic: p
                        .auth
                        .filter(|a| a.0 > 0)
                        .map(|a| fieldctl_ipc::mac::topic_str(&a.2).to_owned()),
                    exec: p.exec.display().to_string(),
                }
            })
            .collect();
        let inputs = self
            .procs
            .iter()
            .filter_map(|p| p.spec.data.as_ref().map(|d| (p, d.label())))
            .map(|(p, label)| {
                let epoch = self.input_epochs.get(&label);
                control::InputStatus {
                    // RTK: age of the newest measurement (epoch -> now); others: arrival.
                    age_ms: match epoch {
                        Some((e, _)) => Some(now.saturating_sub(*e).as_millis() as u64),
                        None => p.last_data.map(|t| t.elapsed().as_millis() as u64),
                    },
                    fix: None,
                    errors: self.inputs_err.get(&label).copied().unwrap_or(0),
                    clock: epoch.map(|(_, s)| (*s).to_string()),
                    name: label,
                }
            })
            .collect();
        let towers = self
            .kernel
            .map(|k| {
                k.active_towers()
                    .iter()
                    .enumerate()
                    .map(|(i, t)| control::TowerStatus {
                        tower: i as u32,
                        sync_error_m: t.sync_error_m.is_finite().then_some(t.sync_error_m as f64),
                        drive_hz: None,
                        fault: 0,
                        sample_age_ms: Some(t.sample_age_ms as f64),
                        fix: FixQuality::try_from(t.fix_quality)
                            .ok()
                            .map(|f| f.as_str().to_string()),
                    })
                    .collect()
            })
            .unwrap_or_default();
        let kernel = self.kernel.map(|k| {
            let t0 = k.active_towers().first();
            KernelView {
                cycles: k.cycle_count,
                overruns: k.overruns,
                missed_periods: k.missed_periods,
                lateral_error_m: t0
                    .map(|t| t.lateral_error_m as f64)
                    .filter(|v| v.is_finite()),
                heading_error_deg: t0
                    .map(|t| (t.heading_error_rad as f64).to_degrees())
                    .filter(|v| v.is_finite()),
                stop_reason: Some(k.stop_reason as u32),
                mode: KernelMode::try_from(k.mode)
                    .map(|m| m.as_str().to_string())
                    .unwrap_or_default(),
                plant_time_s: self
                    .plant_t0_ms
                    .map_or(0.0, |t0| k.plant_time_ms.saturating_sub(t0) as f64 / 1000.0),
                route_done_m: finite(k.route_done_m),
                route_total_m: finite(k.route_total_m),
                speed_mps: finite(k.speed_mps),
            }
        });
        Status {
            name: self.cfg.name.clone(),
            instance: self.cfg.instance.clone(),
            machine: format!("{:?}", self.cfg.machine).to_lowercase(),
            time_scale: self.cfg.time_scale,
            budget_ms: self.wall.total.as_secs_f64() * 1000.0,
            uptime_ms: now.as_millis() as u64,
            safety: self.latch.state().clone(),
            active: self.active(now),
            processes,
            inputs,
            towers,
            kernel,
            swaps: self.swaps.clone(),
            kernel_latency: self.kernel_latency.map(|l| {
                l.active()
                    .iter()
                    .map(|h| control::HistSummary {
                        kind: fieldctl_ipc::HistogramKind::try_from(h.kind)
                            .map(|k| k.as_str().to_string())
                            .unwrap_or_else(|_| format!("kind{}", h.kind)),
                        count: h.count,
                        p50_ms: h.p50_ns as f64 / 1e6,
                        p99_ms: h.p99_ns as f64 / 1e6,
                        p999_ms: h.p999_ns as f64 / 1e6,
                        max_ms: h.max_ns as f64 / 1e6,
                    })
                    .collect()
            }),
            recording: self.recording_view(),
            safety_republish: self
                .hists
                .get(super::SAFETY_INTERVAL)
                .filter(|h| !h.is_empty())
                .map(|h| {
                    let q = |p: f64| h.value_at_quantile(p) as f64 / latency::US_PER_MS;
                    control::HistSummary {
                        kind: super::SAFETY_INTERVAL.to_string(),
                        count: h.len(),
                        p50_ms: q(0.5),
                        p99_ms: q(0.99),
                        p999_ms: q(0.999),
                        max_ms: h.max() as f64 / latency::US_PER_MS,
                    }
                }),
            arm: match self.latch.state() {
                SafetyState::Armed { .. } => None,
                SafetyState::SafeStopped { .. } => self.arm_refusal(now, &self.active(now)),
            },
        }
    }

    pub(super) fn progress_line(&mut self, now: Duration) {
        let Some(every) = self.progress else { return };
        if self.last_progress.elapsed() < every {
            return;
        }
        self.last_progress = Instant::now();
        let st = self.status(now);
        let safety = match &st.safety {
            SafetyState::Armed { .. } => "ARMED".to_string(),
            SafetyState::SafeStopped { cause, .. } => match &self.arm_waiting {
                Some(why) => format!("SAFE-STOPPED (arm_on_start waits: {why})"),
                None => format!("SAFE-STOPPED ({cause})"),
            },
        };
        let mut line = format!("[{:8.3}] {safety}", now.as_secs_f64());
        if let Some(k) = &st.kernel {
            line += &format!(" | kernel {}", k.mode);
            match (k.route_done_m, k.route_total_m) {
                (Some(d), Some(t)) => line += &format!(" {d:.2}/{t:.1} m"),
                (Some(d), None) => line += &format!(" {d:.2} m"),
                _ => {}
            }
            if let Some(v) = k.speed_mps {
                line += &format!(" {:.2} m/min", v * 60.0);
                if let (Some(d), Some(t)) = (k.route_done_m, k.route_total_m)
                    && v > 1e-4
                    && t > d
                {
                    // machine time left, shown as wall time
                    let left = (t - d) / v / st.time_scale;
                    line += &format!(" {:.0}:{:02.0} left", (left / 60.0).floor(), left % 60.0);
                }
            }
            if let Some(e) = k.lateral_error_m {
                line += &format!(" e_l={:+.1}cm", e * 100.0);
            }
            if let Some(e) = k.heading_error_deg {
                line += &format!(" e_h={:+.2}deg", e);
            }
        }
        let syncs: Vec<String> = st
            .towers
            .iter()
            .filter_map(|t| t.sync_error_m.map(|s| format!("{:+.1}", s * 100.0)))
            .collect();
        if !syncs.is_empty() {
            line += &format!(" sync[cm]={}", syncs.join(","));
        }
        let down: Vec<&str> = st
            .processes
            .iter()
            .filter(|p| p.state != "running")
            .map(|p| p.name.as_str())
            .collect();
        if !down.is_empty() {
            line += &format!(" | not running: {}", down.join(","));
        }
        println!("{line}");
        let _ = std::io::stdout().flush();
    }
}

fn finite(v: f32) -> Option<f64> {
    v.is_finite().then_some(f64::from(v))
}

/// How an input's epochs are timed, as `fieldctl status` shows it.
pub fn epoch_source_label(e: EpochSource) -> &'static str {
    match e {
        EpochSource::ReceiverUtc => "receiver-utc",
        EpochSource::SimField => "sim-field",
        EpochSource::AssumedDelay => "ASSUMED-DELAY",
        EpochSource::Unknown => "unknown",
    }
}

/// The final report: safety events, swaps, latency table and the processes' reports.
pub fn final_report(s: &Summary, budget_ms: f64) -> String {
    use std::fmt::Write as _;
    let mut out = String::new();
    let _ = writeln!(
        out,
        "\n==================== fieldctl run report ===================="
    );
    if let Some(f) = &s.failure {
        let _ = writeln!(out, "RUN FAILED: {f}");
    }
    let _ = writeln!(out, "{}", s.outcome);
    for (name, text) in &s.reports {
        let _ = writeln!(out, "--- {name} report ---\n{}", text.trim_end());
    }
    let _ = writeln!(
        out,
        "--- latency, whole run (supervisor view, wall clock; budget {budget_ms:.1} ms; \
         sensor_to_actuator = measurement epoch -> drive/steering write ack) ---"
    );
    out += &latency::table(&s.histograms);
    if let Some(k) = &s.kernel_latency {
        out += crate::status_view::kernel_latency(k).trim_start_matches('\n');
    }
    if let Some(k) = &s.kernel {
        let _ = writeln!(
            out,
            "kernel: {} cycles, {} overruns, {} missed periods, last mode {}",
            k.cycles, k.overruns, k.missed_periods, k.mode
        );
    }
    let _ = writeln!(out, "--- safety events ---");
    for e in &s.events {
        let what = match &e.state {
            SafetyState::Armed { .. } => "armed".to_string(),
            SafetyState::SafeStopped { cause, .. } => format!("safe stop: {cause}"),
        };
        let utc = s.utc_at_start_ns + e.at_ms * 1_000_000;
        let _ = writeln!(
            out,
            "{:>10.3} s  {}  {what}",
            e.at_ms as f64 / 1000.0,
            utc_text(utc)
        );
    }
    if !s.swaps.is_empty() {
        let _ = writeln!(out, "--- hot swaps ---");
        for w in &s.swaps {
            let _ = writeln!(
                out,
                "{} {} {} gap {} ms",
                w.bridge,
                w.mode,
                if w.ok { "ok" } else { "FAILED" },
                w.gap_ms.map_or("-".into(), |g| format!("{g:.1}"))
            );
        }
    }
    out += &recording_section(s);
    let _ = writeln!(out, "logs: {}", s.run_dir.display());
    out
}

/// `2026-12-18T09:30:05.042Z`: the recording's log_time (UTC) of a report time.
pub fn utc_text(utc_ns: u64) -> String {
    let secs = utc_ns / 1_000_000_000;
    let (y, mo, d) = civil_from_days((secs / 86_400) as i64);
    let t = secs % 86_400;
    format!(
        "{y:04}-{mo:02}-{d:02}T{:02}:{:02}:{:02}.{:03}Z",
        t / 3600,
        t % 3600 / 60,
        t % 60,
        utc_ns % 1_000_000_000 / 1_000_000
    )
}

/// (year, month, day) of days since 1970-01-01 (H. Hinnant's civil_from_days).
fn civil_from_days(z: i64) -> (i64, u32, u32) {
    let z = z + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    (yoe + era * 400 + i64::from(m <= 2), m, d)
}

fn recording_section(s: &Summary) -> String {
    use std::fmt::Write as _;
    let Some(r) = &s.recording else {
        return String::new();
    };
    let mut out = String::from("--- recording (times above are its log_time, UTC) ---\n");
    let _ = writeln!(
        out,
        "dir: {}\n{} messages, {} dropped, {} not written, {:.1} MB",
        r.dir.as_deref().unwrap_or("?"),
        r.messages,
        r.dropped,
        r.write_errors,
        r.bytes_written as f64 / 1e6
    );
    for f in &s.recording_files {
        let _ = writeln!(out, "  {f}");
    }
    if s.recording_files.is_empty() {
        let _ = writeln!(out, "WARNING: no recording files");
    }
    if let Some(w) = &r.warning {
        let _ = writeln!(out, "WARNING: {w}");
    }
    out
}
