//! The kernel process around its loop: instance lock, ports opened before the loop,
//! the reporter thread, the real-time settings, the exit report. The loop itself is
//! [`cycle`]: drain -> the deterministic [`core`] (decide ([`decide`], pure) -> step
//! -> fill) -> publish, on absolute-deadline periodic wake-ups. Times are CLOCK_MONOTONIC ns (wall); limits
//! from the config are already divided by the time scale K.

pub mod core;
mod cycle;
mod decide;
mod reporter;

use ::core::sync::atomic::{AtomicBool, Ordering};
use std::fs::File;
use std::path::PathBuf;

use fieldctl_ipc::Names;
use fieldctl_ipc::lock::{InstanceLock, LockError};
use fieldctl_ipc::msg::{
    CycleTrace, DriveCommand, DriveStatus, Heartbeat, KernelStatus, PumpCommand, Role, RtkSample,
    SafetyState, SteeringCommand, SteeringStatus,
};
use fieldctl_ipc::ports::{self, IpcError, Publisher, Subscriber};
use fieldctl_ipc::time::monotonic_ns;
use iceoryx2::prelude::SignalHandlingMode;

use crate::alloc;
use crate::config::{KernelConfig, MachineConfig};
use crate::hist::{self, Handoff};
use crate::plant::{Plant, PlantError};
use crate::rt::{self, RtError};
use crate::timing::TimingError;

/// The process id segment of the kernel's heartbeat and latency services.
pub const KERNEL_ID: &str = "main";

/// Why the kernel could not run.
#[derive(Debug, thiserror::Error)]
pub enum KernelError {
    #[error(transparent)]
    Lock(#[from] LockError),
    #[error(transparent)]
    Ipc(#[from] IpcError),
    #[error(transparent)]
    Rt(#[from] RtError),
    #[error(transparent)]
    Timing(#[from] TimingError),
    #[error(transparent)]
    Plant(#[from] PlantError),
    #[error(transparent)]
    Auth(#[from] fieldctl_ipc::auth::AuthError),
    #[error("signal handling: {0}")]
    Signals(String),
    #[error("histogram output {path}: {source}")]
    Output {
        path: PathBuf,
        source: std::io::Error,
    },
}

/// Shutdown and dump requests: the process's signal latch
/// ([`fieldctl_app::signals`]): SIGTERM/SIGINT stop the loop, SIGUSR1 writes the
/// `.hgrm` now. Tests may run the kernel on a latch of their own.
pub type Control = fieldctl_app::signals::Latch;

/// Figures at exit.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ExitReport {
    pub cycles: u64,
    pub overruns: u64,
    pub missed_periods: u64,
    /// Allocations on the loop thread over `counted_cycles` steady-state cycles.
    pub loop_allocs: u64,
    pub counted_cycles: u64,
    /// Of those, served by the system allocator because the arena was full.
    pub arena_fallbacks: u64,
    /// Arena fallbacks of the loop thread over the whole run (warm-up and stop
    /// cycles included).
    pub arena_fallbacks_all: u64,
    /// System-allocator blocks the loop thread freed over the `counted_cycles`
    /// (deferred to the reporter thread, never freed on the loop; see `alloc`).
    pub deferred_frees: u64,
    pub receive_errors: u64,
    pub send_errors: u64,
    /// Safety states refused by verification (not signed by the supervisor, replayed).
    pub forged_safety: u64,
    pub rt_notes: Vec<String>,
    /// Resident / peak resident memory at exit, KiB.
    pub rss_kib: u64,
    pub peak_rss_kib: u64,
}

impl ExitReport {
    /// Steady-state allocations per cycle.
    pub fn allocs_per_cycle(&self) -> f64 {
        if self.counted_cycles == 0 {
            0.0
        } else {
            self.loop_allocs as f64 / self.counted_cycles as f64
        }
    }
}

struct Ports {
    rtk: Vec<Subscriber<RtkSample>>,
    safety: Subscriber<SafetyState>,
    drive_status: Vec<Subscriber<DriveStatus>>,
    steer_status: Option<Subscriber<SteeringStatus>>,
    drive_cmd: Vec<Publisher<DriveCommand>>,
    steer_cmd: Option<Publisher<SteeringCommand>>,
    pump_cmd: Publisher<PumpCommand>,
    status: Publisher<KernelStatus>,
    heartbeat: Publisher<Heartbeat>,
    trace: Publisher<CycleTrace>,
}

/// The drive buses in config order, and the steering bus.
pub(crate) fn buses(cfg: &KernelConfig) -> (Vec<String>, Option<String>) {
    match &cfg.machine {
        MachineConfig::Irrigator(i) => (i.buses.clone(), None),
        MachineConfig::Sprayer(s) => (Vec::new(), Some(s.steer_bus.clone())),
    }
}

fn open_ports(node: &ports::Node, names: &Names, cfg: &KernelConfig) -> Result<Ports, IpcError> {
    let (drive_buses, steer_bus) = buses(cfg);
    let mut rtk = Vec::new();
    for i in 0..cfg.n_towers() {
        rtk.push(ports::subscriber(node, &names.rtk_tower(i))?);
    }
    let mut drive_status = Vec::new();
    let mut drive_cmd = Vec::new();
    for b in &drive_buses {
        drive_status.push(ports::subscriber(node, &names.drive_status(b)?)?);
        drive_cmd.push(ports::publisher(node, &names.drive_cmd(b)?)?);
    }
    let (steer_status, steer_cmd) = match &steer_bus {
        Some(b) => (
            Some(ports::subscriber(node, &names.steer_status(b)?)?),
            Some(ports::publisher(node, &names.steer_cmd(b)?)?),
        ),
        None => (None, None),
    };
    Ok(Ports {
        rtk,
        safety: ports::subscriber(node, &names.safety())?,
        drive_status,
        steer_status,
        drive_cmd,
        steer_cmd,
        pump_cmd: ports::publisher(node, &names.pump_cmd())?,
        status: ports::publisher(node, &names.kernel_status())?,
        heartbeat: ports::publisher(node, &names.heartbeat(Role::Kernel, KERNEL_ID)?)?,
        trace: ports::publisher(node, &names.kernel_trace())?,
    })
}

/// Run the kernel until `ctl` says terminate. Blocks the calling thread, which
/// becomes the RT loop thread.
pub fn run(cfg: &KernelConfig, ctl: &Control) -> Result<ExitReport, KernelError> {
    let names = Names::new(cfg.instance.clone());
    let _lock = InstanceLock::acquire(&cfg.instance, Role::Kernel, "")?;
    let node = ports::open_node(
        &names,
        Role::Kernel,
        KERNEL_ID,
        SignalHandlingMode::Disabled,
    )?;
    // our handler is still the one in place (iceoryx2 never took SIGTERM over)
    fieldctl_app::signals::check().map_err(|e| KernelError::Signals(e.to_string()))?;
    // Only states signed by this run's supervisor are obeyed (fieldctl_ipc::auth).
    let verifier = fieldctl_ipc::auth::SafetyVerifier::from_env(cfg.instance.as_str())?;
    let ports = open_ports(&node, &names, cfg)?;
    let plant = Plant::new(&cfg.machine, cfg.rtk_max_age_s)?;

    let open = |p: &PathBuf| {
        if let Some(d) = p.parent() {
            let _ = std::fs::create_dir_all(d);
        }
        File::create(p).map_err(|source| KernelError::Output {
            path: p.clone(),
            source,
        })
    };
    let hlog = open(&cfg.hist.hlog)?;
    // Fail early if the .hgrm cannot be written; it is rewritten at exit.
    drop(open(&cfg.hist.hgrm)?);

    let handoff = Handoff::new(cfg.hist.highest_ns, monotonic_ns())?;
    let (loop_side, reader_side) = hist::split(&handoff);
    let reporter_stop = AtomicBool::new(false);

    std::thread::scope(|s| {
        let reporter =
            s.spawn(|| reporter::reporter(cfg, &names, reader_side, hlog, &reporter_stop, ctl));
        // RT settings after spawning the reporter so it keeps the normal policy.
        let result = rt::apply(&cfg.rt)
            .map_err(KernelError::from)
            .and_then(|rep| {
                cycle::run_loop(cfg, ctl, &ports, plant, verifier, loop_side, rep.degraded).map(
                    |mut r| {
                        r.rt_notes = rep.notes;
                        r
                    },
                )
            });
        reporter_stop.store(true, Ordering::Release);
        let _ = reporter.join();
        // The loop has given the arena up: what it deferred after the reporter's last
        // pass is freed here.
        alloc::reclaim_deferred();
        result.map(|mut r| {
            if let Some((rss, hwm)) = hist::resident_kib() {
                r.rss_kib = rss;
                r.peak_rss_kib = hwm;
            }
            r
        })
    })
}
