//! Deterministic replay of a recording through the kernel's core
//! ([`crate::run::core::Core`]): for every recorded [`CycleTrace`] the samples it
//! names (by identity) are put in the core's input slots, the cycle runs on the
//! trace's clock readings, and the commands it computes (drive per bus, steering,
//! pump) are compared, whole message bit for bit, with the recorded ones of the same
//! `seq`. No clock and no IPC: it runs as fast as the core computes. See
//! docs/replay.md.
//!
//! The kernel configuration is the recording's `kernel.toml` attachment with its
//! `kernel.*` metadata overrides (`kernel.time_scale`, `kernel.end_x_m`), or another
//! file (`ReplayOptions::config`, the same overrides applied: the time scale is the
//! recording's, whatever the file says).

mod compare;
mod inputs;
mod report;
pub mod source;

use std::path::{Path, PathBuf};
use std::time::Instant;

use fieldctl_ipc::msg::{
    CycleTrace, DriveCommand, DriveStatus, PumpCommand, RtkSample, SafetyState, SteeringCommand,
    SteeringStatus,
};
use fieldctl_ipc::wire::WireError;

pub use compare::{Divergence, SignalDiff, table};
pub use report::text_report;
pub use source::SourceError;

use self::compare::{Comparison, Cycle};
use self::inputs::{Runs, Slot, trace_runs};
use crate::config::{ConfigError, KernelConfig, Overrides};
use crate::plant::{Plant, PlantError};
use crate::run::core::Core;

/// The attachment holding the kernel's configuration file.
pub const CONFIG_ATTACHMENT: &str = "kernel.toml";

/// Why a recording cannot be replayed.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error(transparent)]
    Source(#[from] SourceError),
    #[error(
        "the recording holds no kernel cycle traces (/raw/kernel/trace): was the kernel recorded, and is it a version that publishes kernel/trace?"
    )]
    NoTraces,
    #[error("the recording has no {CONFIG_ATTACHMENT} attachment: pass --config")]
    NoConfig,
    #[error("recorded {CONFIG_ATTACHMENT} is not UTF-8")]
    ConfigText,
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error("recording metadata {key} = {value:?} is not a number")]
    BadMeta { key: String, value: String },
    #[error(transparent)]
    Plant(#[from] PlantError),
    #[error("channel {topic}: type {got:?}, expected {expected}")]
    WrongType {
        topic: String,
        expected: &'static str,
        got: String,
    },
    #[error("channel {topic}: {cause}")]
    BadMessage { topic: String, cause: WireError },
    #[error(
        "cycle {cycle} used {slot} sample seq {seq} (published at {stamp_mono_ns} ns), which the recording does not hold (dropped by the recorder?)"
    )]
    MissingSample {
        cycle: u64,
        slot: String,
        seq: u64,
        stamp_mono_ns: u64,
    },
}

/// How to replay.
#[derive(Debug, Clone, Default)]
pub struct ReplayOptions {
    /// Another kernel configuration file (default: the recorded one).
    pub config: Option<PathBuf>,
    /// Keep the signals' series for [`ReplayReport::plot`].
    pub plot: bool,
}

/// The outcome of a replay.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ReplayReport {
    pub segments: usize,
    /// Where the configuration came from.
    pub config: String,
    /// Kernel runs in the recording (a restarted kernel starts a new run).
    pub runs: usize,
    pub cycles: u64,
    /// Some run's first trace is not cycle 1: the recording starts after the kernel
    /// did, the core's state at its start is not known and commands may differ.
    pub starts_mid_run: bool,
    /// Cycles missing between recorded traces (recorder drops).
    pub trace_gaps: u64,
    /// Command messages compared, differing, and computed but not recorded.
    pub commands_compared: u64,
    pub commands_differing: u64,
    pub commands_unrecorded: u64,
    /// Every compared command identical (and at least one compared).
    pub identical: bool,
    pub first_divergence: Option<Divergence>,
    pub signals: Vec<SignalDiff>,
    /// Wall time of reading the recording, s ([`replay`] only).
    pub read_s: f64,
    /// Wall time of the replayed cycles, s, and of the recording they span.
    pub replay_s: f64,
    pub recorded_s: f64,
    pub cycles_per_s: f64,
    /// recorded_s / replay_s: how many times faster than real time.
    pub speedup: f64,
    /// The SVG plot of the main signal, recorded vs replayed (with
    /// [`ReplayOptions::plot`]).
    #[serde(skip)]
    pub plot: Option<String>,
}

/// Replay the recording at `path` (a directory of segments or one `.mcap` file).
pub fn replay(path: &Path, opts: &ReplayOptions) -> Result<ReplayReport, ReplayError> {
    let t0 = Instant::now();
    // only what replay reads: the kernel's inputs, its commands and its traces
    let keep = |topic: &str| {
        let rel = topic.strip_prefix("/raw/").unwrap_or(topic);
        ["rtk/", "drive/", "steer/"]
            .iter()
            .any(|p| rel.starts_with(p))
            || ["safety", "pump/cmd", "kernel/trace"].contains(&rel)
    };
    let rec = source::read_filtered(path, &keep)?;
    let read_s = t0.elapsed().as_secs_f64();
    let mut r = replay_recording(&rec, path, opts)?;
    r.read_s = read_s;
    Ok(r)
}

/// The kernel configuration: `opts.config` or the recorded one, with the recorded
/// overrides.
fn config(
    rec: &source::Recording,
    path: &Path,
    opts: &ReplayOptions,
) -> Result<(KernelConfig, String), ReplayError> {
    let num = |key: &str| -> Result<Option<f64>, ReplayError> {
        rec.metadata
            .get(key)
            .map(|v| {
                v.trim().parse::<f64>().map_err(|_| ReplayError::BadMeta {
                    key: key.to_owned(),
                    value: v.clone(),
                })
            })
            .transpose()
    };
    let ov = Overrides {
        instance: rec.metadata.get("instance").cloned(),
        time_scale: num("kernel.time_scale")?,
        hist_dir: None,
        end_x_m: num("kernel.end_x_m")?,
    };
    let base = path.parent().unwrap_or(Path::new("."));
    match &opts.config {
        Some(f) => Ok((KernelConfig::load(f, &ov)?, f.display().to_string())),
        None => {
            let bytes = rec
                .attachments
                .get(CONFIG_ATTACHMENT)
                .ok_or(ReplayError::NoConfig)?;
            let text = std::str::from_utf8(bytes).map_err(|_| ReplayError::ConfigText)?;
            let cfg = KernelConfig::parse(text, &ov, base)?;
            Ok((cfg, format!("recorded {CONFIG_ATTACHMENT}")))
        }
    }
}

/// The recorded inputs and outputs of the configured machine.
struct Channels {
    towers: Vec<Slot<RtkSample>>,
    safety: Slot<SafetyState>,
    drive_status: Vec<Slot<DriveStatus>>,
    steer_status: Option<Slot<SteeringStatus>>,
    drive_cmd: Vec<Runs<DriveCommand>>,
    steer_cmd: Option<Runs<SteeringCommand>>,
    pump_cmd: Runs<PumpCommand>,
}

impl Channels {
    fn new(rec: &source::Recording, cfg: &KernelConfig) -> Result<Self, ReplayError> {
        let (buses, steer_bus) = crate::run::buses(cfg);
        let towers = (0..cfg.n_towers())
            .map(|i| Slot::new(rec, &format!("rtk/tower{i}")))
            .collect::<Result<_, _>>()?;
        let drive_status = buses
            .iter()
            .map(|b| Slot::new(rec, &format!("drive/{b}/status")))
            .collect::<Result<_, _>>()?;
        let drive_cmd = buses
            .iter()
            .map(|b| Runs::new(rec, &format!("drive/{b}/cmd")))
            .collect::<Result<_, _>>()?;
        let (steer_status, steer_cmd) = match &steer_bus {
            Some(b) => (
                Some(Slot::new(rec, &format!("steer/{b}/status"))?),
                Some(Runs::new(rec, &format!("steer/{b}/cmd"))?),
            ),
            None => (None, None),
        };
        Ok(Self {
            towers,
            safety: Slot::new(rec, "safety")?,
            drive_status,
            steer_status,
            drive_cmd,
            steer_cmd,
            pump_cmd: Runs::new(rec, "pump/cmd")?,
        })
    }

    /// Put the samples `t` names into the core's slots.
    fn hold(&self, core: &mut Core, t: &CycleTrace) -> Result<(), ReplayError> {
        let h = core.held_mut();
        for (i, slot) in self.towers.iter().enumerate() {
            h.towers[i] = slot.get(t.towers[i], t.seq)?;
        }
        h.safety = self.safety.get(t.safety, t.seq)?;
        for (b, slot) in self.drive_status.iter().enumerate() {
            let r = t.drive_status.get(b).copied().unwrap_or_default();
            h.drive_status[b] = slot.get(r, t.seq)?;
        }
        if let Some(slot) = &self.steer_status {
            h.steer_status = slot.get(t.steering, t.seq)?;
        }
        h.forged_at = (t.forged_at_mono_ns != 0).then_some(t.forged_at_mono_ns);
        Ok(())
    }
}

/// Replay an already read recording (`path` names it in the report and resolves the
/// recorded config's relative paths).
pub fn replay_recording(
    rec: &source::Recording,
    path: &Path,
    opts: &ReplayOptions,
) -> Result<ReplayReport, ReplayError> {
    let (cfg, config_from) = config(rec, path, opts)?;
    let runs = trace_runs(rec)?;
    let ch = Channels::new(rec, &cfg)?;
    let mut cmp = Comparison::new(opts.plot);
    let mut rep = ReplayReport {
        segments: rec.segments.len(),
        config: config_from,
        runs: runs.len(),
        cycles: 0,
        starts_mid_run: runs
            .iter()
            .any(|r| r.first().is_some_and(|(_, t)| t.seq != 1)),
        trace_gaps: 0,
        commands_compared: 0,
        commands_differing: 0,
        commands_unrecorded: 0,
        identical: false,
        first_divergence: None,
        signals: Vec::new(),
        read_s: 0.0,
        replay_s: 0.0,
        recorded_s: 0.0,
        cycles_per_s: 0.0,
        speedup: 0.0,
        plot: None,
    };
    let t0_wake = runs[0][0].1.wake_mono_ns;
    let started = Instant::now();
    for (run, traces) in runs.iter().enumerate() {
        let mut core = Core::new(&cfg, Plant::new(&cfg.machine, cfg.rtk_max_age_s)?);
        replay_run(&mut core, &ch, run, traces, t0_wake, &mut cmp, &mut rep)?;
        if let (Some(a), Some(b)) = (traces.first(), traces.last()) {
            rep.recorded_s += (b.1.wake_mono_ns.saturating_sub(a.1.wake_mono_ns)) as f64 * 1e-9;
        }
    }
    rep.replay_s = started.elapsed().as_secs_f64();
    rep.cycles_per_s = rep.cycles as f64 / rep.replay_s.max(1e-9);
    rep.speedup = rep.recorded_s / rep.replay_s.max(1e-9);
    rep.commands_compared = cmp.compared;
    rep.commands_differing = cmp.differing;
    rep.commands_unrecorded = cmp.unrecorded;
    rep.identical = cmp.compared > 0 && cmp.differing == 0;
    rep.first_divergence = cmp.first.clone();
    rep.signals = cmp.signals();
    rep.plot = if opts.plot { cmp.plot() } else { None };
    Ok(rep)
}

/// Replay the traces of one kernel run on a fresh core.
fn replay_run(
    core: &mut Core,
    ch: &Channels,
    run: usize,
    traces: &[(u64, CycleTrace)],
    t0_wake: u64,
    cmp: &mut Comparison,
    rep: &mut ReplayReport,
) -> Result<(), ReplayError> {
    let buses: Vec<String> = core.drive_buses().to_vec();
    let mut drive: Vec<(&str, Option<DriveCommand>, DriveCommand)> = Vec::new();
    let mut prev_seq = None;
    for (log_time, t) in traces {
        if let Some(p) = prev_seq {
            rep.trace_gaps += t.seq.saturating_sub(p + 1);
        }
        prev_seq = Some(t.seq);
        ch.hold(core, t)?;
        // the core numbers its cycles; after a gap it follows the recorded numbering
        core.seq = t.seq.saturating_sub(1);
        core.replay_cycle(t);
        let out = core.commands();
        drive.clear();
        for (b, bus) in buses.iter().enumerate() {
            drive.push((bus, ch.drive_cmd[b].get(run, t.seq).copied(), out.drive[b]));
        }
        let (steer, pump) = (out.steer, out.pump);
        cmp.cycle(&Cycle {
            seq: t.seq,
            t_s: t.wake_mono_ns.saturating_sub(t0_wake) as f64 * 1e-9,
            log_time_ns: *log_time,
            drive: &drive,
            steer: ch
                .steer_cmd
                .as_ref()
                .map(|r| (r.get(run, t.seq).copied(), steer)),
            pump: (ch.pump_cmd.get(run, t.seq).copied(), pump),
        });
        rep.cycles += 1;
    }
    Ok(())
}

#[cfg(test)]
mod tests;
