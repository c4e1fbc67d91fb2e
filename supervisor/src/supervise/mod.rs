//! The supervisor run loop: starts every process of the stack, watches them (OS exit,
//! iceoryx2 dead nodes, heartbeats with deadlines, sample ages, kernel status), drives the
//! safety latch, publishes the safety state, restarts crashed processes with backoff,
//! performs hot swaps, serves the control socket and prints progress and a final report.
//!
//! Time: the loop runs on absolute wall-clock deadlines every [`TICK`]; every budget is
//! the configured machine-time value divided by the time scale K (see
//! [`crate::config::StackConfig::wall`]). iceoryx2 stamps are CLOCK_MONOTONIC ns, the
//! same clock as [`Instant`], converted by [`Clock`].
//!
//! Here: the loop itself (tick, arming, the safety state, control requests). The rest by
//! seam: `processes` (spawn, reap, restart, hung and dead nodes), `ingest`
//! (heartbeats, data samples, kernel status), [`hot_swap`] (the swap as a pure state
//! machine) and `swap` (its I/O), `report` (status, progress line, final report).

use std::collections::BTreeMap;
use std::io::Write as _;
use std::os::unix::fs::PermissionsExt as _;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use fieldctl_ipc::Instance;
use fieldctl_ipc::lock::InstanceLock;
use fieldctl_ipc::time::monotonic_ns;
use fieldctl_ipc::{
    KernelStatus, LatencySnapshot, Role, SafetyMode, SafetyState as WireSafety, StopReason,
};

use crate::config::{ProcessKind, StackConfig, Vars, expand};
use crate::control::{self, Conn, Reply, Request, Server, SwapReport};
use crate::latency::{self, Set};
use crate::link::{self, Link};
use crate::outcome::{self, FieldEnd, FieldExit, KernelEnd, OutcomeInput};
use crate::process::{self, Backoff};
use crate::reset::{self, PendingReset, Progress};
use crate::safety::{ArmError, Cause, Latch, Limits, Monitor, SafetyState};

pub mod hot_swap;
mod ingest;
mod processes;
mod recording;
mod report;
mod swap;

pub use report::{Summary, epoch_source_label, final_report};

use processes::Proc;
use swap::{PendingSwap, Swap};

/// Supervisor loop period (wall clock).
pub const TICK: Duration = Duration::from_millis(2);
/// The safety state is re-published at least this often (wall clock).
pub const SAFETY_REPUBLISH: Duration = Duration::from_millis(20);
/// The histogram of intervals between safety publications (wall).
pub const SAFETY_INTERVAL: &str = "safety_republish";
/// How long a process gets to exit on SIGTERM before SIGKILL.
const STOP_GRACE: Duration = Duration::from_millis(1500);
/// How often dead iceoryx2 nodes are looked for.
const NODE_SCAN: Duration = Duration::from_millis(100);
/// `arm_on_start` arms only after the stack was ready this long without interruption.
const ARM_SETTLE: Duration = Duration::from_secs(1);
/// How long `arm_on_start` waits for a clear stack.
const ARM_WAIT: Duration = Duration::from_secs(60);

/// SIGTERM/SIGINT: the process latch (`fieldctl_app::signals`, installed first in
/// `main`; [`Supervisor::start_all`] installs it too for library callers).
pub(super) fn stop_requested() -> bool {
    fieldctl_app::signals::terminate_requested()
}

#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error("signal handling: {0}")]
    Signals(#[from] fieldctl_app::signals::SignalError),
    #[error("iceoryx2: {0}")]
    Ipc(#[from] fieldctl_ipc::IpcError),
    #[error(transparent)]
    Auth(#[from] fieldctl_ipc::auth::AuthError),
    #[error(transparent)]
    Mac(#[from] fieldctl_ipc::mac::MacError),
    #[error(transparent)]
    Control(#[from] control::ControlError),
    #[error(transparent)]
    Spawn(#[from] process::SpawnError),
    #[error("{0}")]
    Io(String),
    /// A stack exec refused by [`crate::exec_policy`]; nothing was started.
    #[error("{0}")]
    Exec(String),
    /// A child exited while the stack was starting (the run ends at once).
    #[error("{name} exited during start-up ({status}){log}")]
    StartupExit {
        name: String,
        /// `exit 1`, `signal 9`.
        status: String,
        /// The tail of its log, as `; last lines of <path>:\n  ...` (empty if none).
        log: String,
    },
    #[error("process {name}: waited {waited_s:.1} s for {path} to appear")]
    WaitPath {
        name: String,
        path: String,
        waited_s: f64,
    },
}

/// How the run is shown.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// Working directory for logs, ptys and reports; a fresh temp dir if None.
    pub run_dir: Option<PathBuf>,
    /// Print a progress line every this often (None: quiet).
    pub progress: Option<Duration>,
    /// Control socket (overrides the config).
    pub socket: Option<PathBuf>,
}

/// Converts CLOCK_MONOTONIC ns stamps to supervisor time.
#[derive(Debug, Clone, Copy)]
struct Clock {
    start: Instant,
    start_ns: u64,
}

impl Clock {
    fn new() -> Self {
        // Instant is CLOCK_MONOTONIC on Linux; take both as close together as possible
        Clock {
            start: Instant::now(),
            start_ns: monotonic_ns(),
        }
    }
    fn now(&self) -> Duration {
        self.start.elapsed()
    }
    fn of_ns(&self, ns: u64) -> Duration {
        Duration::from_nanos(ns.saturating_sub(self.start_ns))
    }
}

pub struct Supervisor {
    cfg: StackConfig,
    wall: crate::config::Budget,
    clock: Clock,
    run_dir: PathBuf,
    _lock: InstanceLock,
    _instance_lock: InstanceLock,
    link: Link,
    procs: Vec<Proc>,
    monitor: Monitor,
    latch: Latch,
    epoch: u64,
    seq: u64,
    last_safety_pub: Option<Instant>,
    server: Server,
    swap: Option<Swap>,
    pending_swap: Option<PendingSwap>,
    /// Where `swap --exec` binaries may come from (`[swap] exec_dirs` or its default).
    exec_dirs: Vec<PathBuf>,
    swaps: Vec<SwapReport>,
    hists: Set,
    kernel: Option<KernelStatus>,
    kernel_latency: Option<LatencySnapshot>,
    /// The recorder's last status and when it arrived.
    recorder: Option<(fieldctl_ipc::RecorderStatus, Instant)>,
    last_acks: BTreeMap<(usize, u8), u64>,
    job_done: bool,
    finished: bool,
    shutdown: bool,
    last_scan: Instant,
    scanner: link::NodeScanner,
    progress: Option<Duration>,
    last_progress: Instant,
    arm_pending: bool,
    /// While `arm_on_start` waits: why it cannot arm yet (the progress line shows it).
    arm_waiting: Option<String>,
    /// Since when nothing keeps the machine from being armed (for `arm_on_start`).
    clear_since: Option<Instant>,
    inputs_err: BTreeMap<String, u64>,
    /// Newest measurement epoch (supervisor clock) and its clock source, per RTK input.
    input_epochs: BTreeMap<String, (Duration, &'static str)>,
    /// The kernel's first plant time (receiver time), the origin of `plant_time_s`.
    plant_t0_ms: Option<u64>,
    /// +1 on every operator fault reset, published in the safety state.
    fault_reset_seq: u32,
    reset: Option<PendingReset>,
    failure: Option<String>,
    /// True while [`Supervisor::start_all`] runs: a child's exit then ends the start-up.
    starting: bool,
    startup_exit: Option<RunError>,
    /// The kernel's end of the job (`KernelMode::Done`), once it reported one.
    kernel_end: Option<KernelEnd>,
    /// How the `finish_with` process (the field) ended.
    field_exit: Option<FieldExit>,
    /// Children ended by a signal the supervisor did not send, named.
    foreign_signals: Vec<String>,
    /// Why the loop ended the run (the outcome line says it).
    ended_by: Option<String>,
}

fn wire_reason(c: &Cause, kind_of: impl Fn(&str) -> Option<ProcessKind>) -> (StopReason, u32) {
    match c {
        Cause::NotArmed => (StopReason::NotArmed, 0),
        Cause::Operator => (StopReason::Operator, 0),
        Cause::ProcessDown { process, .. } => match kind_of(process) {
            Some(ProcessKind::Kernel) => (StopReason::KernelLost, 0),
            _ => (StopReason::BridgeLost, 0),
        },
        Cause::StaleInput { age_ms, .. } => (StopReason::StaleSample, *age_ms),
        Cause::DriveFault { code, .. } => (StopReason::DriveFault, *code),
        Cause::RtkFixLost { lost_ms, .. } => (StopReason::FixLost, *lost_ms),
        Cause::LowDelivery { .. } => (StopReason::StaleSample, 0),
        Cause::ReceiverClockAhead { .. } => (StopReason::StaleSample, 0),
        Cause::SyncError { tower, .. } | Cause::SyncAtStandstill { tower, .. } => {
            (StopReason::SyncLimit, *tower)
        }
        Cause::LatencyOverBudget { latency_ms } => (StopReason::LatencyBudget, *latency_ms),
        Cause::KernelStop { code, detail } => (
            StopReason::try_from(*code as u8).unwrap_or(StopReason::Other),
            *detail,
        ),
        Cause::SwapFailed { .. } => (StopReason::BridgeLost, 1),
        Cause::SafetyIntrusion { .. } => (StopReason::SafetyIntrusion, 0),
        Cause::JobDone => (StopReason::JobDone, 0),
        Cause::Shutdown => (StopReason::Shutdown, 0),
    }
}

impl Supervisor {
    pub fn new(cfg: StackConfig, opts: &RunOptions) -> Result<Self, RunError> {
        // every exec is checked before anything exists or runs: a refused one starts
        // nothing (not half the stack)
        let execs = crate::exec_policy::check_stack(&cfg).map_err(RunError::Exec)?;
        let access = control::Access::of(&cfg).map_err(|e| RunError::Exec(e.to_string()))?;
        let exec_dirs = crate::exec_policy::exec_dirs(&cfg);
        let run_dir = opts
            .run_dir
            .clone()
            .unwrap_or_else(|| control::default_run_dir(&cfg.instance));
        std::fs::create_dir_all(&run_dir)
            .map_err(|e| RunError::Io(format!("{}: {e}", run_dir.display())))?;
        let run_dir = std::fs::canonicalize(&run_dir).unwrap_or(run_dir);
        let _ = std::fs::set_permissions(&run_dir, std::fs::Permissions::from_mode(0o700));
        let instance = Instance::new(&cfg.instance).map_err(|e| RunError::Io(e.to_string()))?;
        // One supervisor per instance, whatever its run dir: two would publish `safety`
        // for one machine and arm it against each other. Plus one per run dir, whose
        // socket and logs it owns. Both are released by the OS, also on SIGKILL.
        let instance_lock = InstanceLock::acquire(&instance, Role::Supervisor, "")
            .map_err(|e| RunError::Io(e.to_string()))?;
        let lock = InstanceLock::acquire_in(&run_dir, &instance, Role::Supervisor, "")
            .map_err(|e| RunError::Io(e.to_string()))?;
        // ready files of an earlier run would let us start bridges before their device exists
        if let Ok(rd) = std::fs::read_dir(&run_dir) {
            for e in rd.flatten() {
                if e.path().extension().is_some_and(|x| x == "ready") {
                    let _ = std::fs::remove_file(e.path());
                }
            }
        }
        let socket = opts
            .socket
            .clone()
            .or_else(|| cfg.socket.as_ref().map(|s| run_dir.join(s)))
            .unwrap_or_else(|| run_dir.join(control::SOCKET_NAME));
        let server = Server::bind_with(&socket, cfg.socket_mode, access)?;
        // iceoryx2 warns about its missing config file on first use; keep its log for
        // real errors unless IOX2_LOG_LEVEL says otherwise
        iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
        // stale resources of an earlier crashed run would block service creation
        let _ = link::dead_nodes(&cfg.instance);
        // The safety signing key lives in this process only: non-dumpable, so another
        // process of the same user can neither ptrace it nor read its memory or its
        // /proc files (prctl(2) PR_SET_DUMPABLE).
        // SAFETY: prctl with integer arguments has no memory-safety preconditions.
        unsafe { libc::prctl(libc::PR_SET_DUMPABLE, 0, 0, 0, 0) };
        let signer = fieldctl_ipc::auth::SafetySigner::generate(&cfg.instance)?;
        // the run key every child receives on an inherited descriptor (fieldctl_ipc::mac)
        fieldctl_ipc::mac::install_generated()?;
        let link = Link::open(&cfg.instance, signer)?;
        let wall = cfg.wall();
        let clock = Clock::new();
        let monitor = Monitor::new(Limits::from(wall));
        let mut procs = Vec::with_capacity(cfg.processes.len());
        for (spec, exec) in cfg.processes.iter().zip(execs) {
            let vars = Vars {
                instance: &cfg.instance,
                config_dir: &cfg.config_dir,
                run_dir: &run_dir,
                time_scale: cfg.time_scale,
                name: &spec.name,
                course_m: cfg.course_m,
            };
            let args = spec.args.iter().map(|a| expand(a, &vars)).collect();
            let hb = match &spec.heartbeat {
                Some((role, id)) => Some(link.heartbeat_sub(role, id)?),
                None => None,
            };
            let data = match &spec.data {
                Some(t) => Some(link.data_sub(t)?),
                None => None,
            };
            procs.push(Proc {
                exec,
                spec: spec.clone(),
                args,
                run: None,
                backoff: Backoff::new(cfg.restart),
                restart_at: None,
                gave_up: false,
                hb,
                data,
                last_hb: None,
                last_health: None,
                auth: None,
                last_data: None,
                last_seq: 0,
                exits: 0,
                swap_failed: false,
                signalled: false,
            });
        }
        let mut hists = Set::new();
        for h in [
            "sensor_to_actuator",
            "rtk_age_at_supervisor",
            "swap_gap",
            SAFETY_INTERVAL,
        ] {
            hists.insert(h.to_string(), latency::new_histogram());
        }
        let now = Instant::now();
        Ok(Supervisor {
            wall,
            clock,
            run_dir,
            _lock: lock,
            _instance_lock: instance_lock,
            link,
            procs,
            monitor,
            latch: Latch::new(),
            epoch: 0,
            seq: 0,
            last_safety_pub: None,
            server,
            swap: None,
            pending_swap: None,
            exec_dirs,
            swaps: Vec::new(),
            hists,
            kernel: None,
            kernel_latency: None,
            recorder: None,
            last_acks: BTreeMap::new(),
            job_done: false,
            finished: false,
            shutdown: false,
            last_scan: now,
            scanner: link::NodeScanner::start(&cfg.instance, NODE_SCAN),
            progress: opts.progress,
            last_progress: now,
            arm_pending: cfg.arm_on_start,
            arm_waiting: None,
            clear_since: None,
            inputs_err: BTreeMap::new(),
            input_epochs: BTreeMap::new(),
            plant_t0_ms: None,
            fault_reset_seq: 0,
            reset: None,
            failure: None,
            starting: false,
            startup_exit: None,
            kernel_end: None,
            field_exit: None,
            foreign_signals: Vec::new(),
            ended_by: None,
            cfg,
        })
    }

    pub fn socket_path(&self) -> &Path {
        self.server.path()
    }

    pub fn run_dir(&self) -> &Path {
        &self.run_dir
    }

    pub(super) fn say(&self, msg: &str) {
        if self.progress.is_some() {
            let t = self.clock.now().as_secs_f64();
            println!("[{t:8.3}] {msg}");
        }
    }

    /// Security-relevant events (refused requests, accepted swap binaries): printed also
    /// with `--quiet`.
    pub(super) fn audit(&self, msg: &str) {
        let t = self.clock.now().as_secs_f64();
        println!("[{t:8.3}] {msg}");
        let _ = std::io::stdout().flush();
    }

    /// Runs until the job is done, a shutdown request or a signal.
    pub fn run(mut self) -> Result<Summary, RunError> {
        let mut next = Instant::now();
        let t0 = Instant::now();
        loop {
            self.tick();
            if stop_requested() {
                self.say("signal: stopping the machine and shutting down");
                self.end_by(format!(
                    "the supervisor got {}",
                    fieldctl_app::signals::latch()
                        .terminated_by()
                        .map_or("a termination request".into(), |s| format!("signal {s}"))
                ));
                self.shutdown = true;
            }
            if let Some(max) = self.cfg.max_run
                && t0.elapsed() > max
            {
                self.say("max_run_s reached: stopping the machine and shutting down");
                self.end_by("max_run_s reached".into());
                self.shutdown = true;
            }
            if let Some(after) = self.cfg.end_after_stop
                && let SafetyState::SafeStopped { cause, since_ms } = self.latch.state()
                && *cause != Cause::NotArmed
                && !self.shutdown
                && self.clock.now() > Duration::from_millis(*since_ms) + after
            {
                let msg = format!(
                    "safe-stopped ({cause}) for {:.0} s and not re-armed (end_after_stop_s)",
                    after.as_secs_f64()
                );
                self.say(&format!("{msg}: ending the run"));
                self.end_by(msg);
                self.shutdown = true;
            }
            if self.shutdown || self.finished {
                break;
            }
            next += TICK;
            let now = Instant::now();
            if next > now {
                std::thread::sleep(next - now);
            } else {
                next = now; // overran: keep phase from here
            }
        }
        self.wind_down()
    }

    /// Notes the first reason the run ends for.
    pub(super) fn end_by(&mut self, why: String) {
        self.ended_by.get_or_insert(why);
    }

    /// Stops the machine and every started process (after a failed start-up).
    pub fn abort(self) -> Result<Summary, RunError> {
        self.wind_down()
    }

    fn wind_down(mut self) -> Result<Summary, RunError> {
        let now = self.clock.now();
        let cause = if self.finished {
            Cause::JobDone
        } else {
            Cause::Shutdown
        };
        if self.latch.stop(now, cause) {
            self.epoch += 1;
        }
        self.publish_safety(true);
        // give the bridges a moment to act on the stop before they are told to exit
        let until = Instant::now() + Duration::from_millis(50).max(self.wall.total / 4);
        while Instant::now() < until {
            self.publish_safety(false);
            std::thread::sleep(TICK);
        }
        if let Some(sw) = self.swap.take() {
            for r in [sw.old, sw.new].into_iter().flatten() {
                r.stop(STOP_GRACE);
            }
        }
        // reverse start order: bridges after the kernel, the simulator last
        for i in (0..self.procs.len()).rev() {
            if let Some(mut r) = self.procs[i].run.take() {
                let name = self.procs[i].spec.name.clone();
                let is_field = self.cfg.finish_with.as_deref() == Some(name.as_str());
                // exited by itself just now (not reaped yet): not stopped by us
                let by_itself = r.try_exit();
                let st = by_itself.or_else(|| r.stop(STOP_GRACE));
                if is_field && let Some(st) = &st {
                    self.field_exit = Some(FieldExit {
                        code: st.code(),
                        signal: std::os::unix::process::ExitStatusExt::signal(st),
                        before_kernel_done: !self.job_done,
                        stopped_by_supervisor: by_itself.is_none(),
                    });
                }
                self.say(&format!(
                    "stopped {name}: {}",
                    st.as_ref().map_or("?".into(), process::describe)
                ));
            }
            self.publish_safety(false);
        }
        let mut reports = Vec::new();
        for p in &self.procs {
            if let Some(r) = &p.spec.report_file {
                let path = self.vars_path(r, &p.spec.name);
                if let Ok(text) = std::fs::read_to_string(&path) {
                    reports.push((p.spec.name.clone(), text));
                }
            }
        }
        let _ = link::dead_nodes(&self.cfg.instance);
        let run_dir = self.run_dir.clone();
        // the recorder has written its last status before it exited
        self.drain_recorder();
        let last = self.status(self.clock.now());
        let outcome = outcome::judge(&self.outcome_input());
        let utc_at_start_ns =
            recording::realtime_ns().saturating_sub(self.clock.now().as_nanos() as u64);
        Ok(Summary {
            recording: last.recording.clone(),
            recording_files: self.recording_files(),
            utc_at_start_ns,
            events: self.latch.events().to_vec(),
            swaps: self.swaps.clone(),
            histograms: self.hists.clone(),
            kernel_latency: last.kernel_latency,
            kernel: last.kernel,
            reports,
            finished: self.finished,
            run_dir,
            uptime: self.clock.now(),
            failure: self.failure.take(),
            outcome,
        })
    }

    /// What the run's outcome is judged from, at its end (every process stopped).
    fn outcome_input(&self) -> OutcomeInput {
        let field = self
            .cfg
            .finish_with
            .as_ref()
            .and_then(|n| self.procs.iter().find(|p| &p.spec.name == n));
        let field_end = field.and_then(|p| p.spec.end_file.as_ref()).map(|f| {
            let path = self.vars_path(f, &field.map(|p| p.spec.name.clone()).unwrap_or_default());
            std::fs::read_to_string(&path)
                .map_err(|e| format!("{}: {e}", path.display()))
                .and_then(|t| FieldEnd::parse(&t).map_err(|e| format!("{}: {e}", path.display())))
        });
        OutcomeInput {
            field_name: field.map(|p| p.spec.name.clone()),
            kernel: self.kernel_end,
            field_exit: self.field_exit,
            field_end,
            foreign_signals: self.foreign_signals.clone(),
            ended_by: self.ended_by.clone().unwrap_or_else(|| {
                if self.finished {
                    "job done".into()
                } else {
                    "shutdown requested".into()
                }
            }),
            failure: self.failure.clone(),
        }
    }

    /// One supervisor cycle.
    pub fn tick(&mut self) {
        let now = self.clock.now();
        self.reap(now);
        self.drain(now);
        self.own_forged_input();
        self.judge_hung(now);
        self.advance_swap();
        // judge and publish before the slow parts of the tick (dead-node cleanup,
        // spawning), so a death seen by waitpid stops the machine in this tick
        let active = self.evaluate(now);
        let blocker = self.arm_refusal(now, &active);
        self.clear_since = if blocker.is_none() {
            self.clear_since.or(Some(Instant::now()))
        } else {
            None
        };
        let settled = self.clear_since.is_some_and(|t| t.elapsed() >= ARM_SETTLE);
        if self.arm_pending && !self.latch.state().is_armed() {
            // what the progress line shows instead of "not armed yet"
            self.arm_waiting = Some(match (&blocker, self.clear_since) {
                (Some(b), _) => b.clone(),
                (None, Some(t)) => format!(
                    "the stack is clear for {:.1} s of {:.1} s",
                    t.elapsed().as_secs_f64().min(ARM_SETTLE.as_secs_f64()),
                    ARM_SETTLE.as_secs_f64()
                ),
                (None, None) => "waiting".into(),
            });
            if settled || now > ARM_WAIT {
                match self.try_arm(now) {
                    Ok(()) => {
                        self.arm_pending = false;
                        self.say("armed (arm_on_start)");
                    }
                    Err(e) if now > ARM_WAIT => {
                        self.arm_pending = false;
                        self.say(&format!("arm_on_start gave up: {e}"));
                    }
                    Err(_) => {}
                }
            }
        }
        if !self.arm_pending || self.latch.state().is_armed() {
            self.arm_waiting = None;
        }
        self.publish_safety(false);
        while let Some((conn, req)) = self.server.poll() {
            self.handle(conn, req);
        }
        for line in self.server.take_refused() {
            self.audit(&line);
        }
        self.poll_pending_swap();
        if self.last_scan.elapsed() >= NODE_SCAN {
            self.last_scan = Instant::now();
            self.scan_nodes(now);
            self.evaluate(self.clock.now());
        }
        self.restarts();
        self.advance_reset();
        self.progress_line(now);
    }

    /// An operator fault reset: refused while armed; +1 on `fault_reset_seq` in the
    /// published state, the reply once the drives faulted now report no fault.
    fn start_reset(&mut self, mut conn: Conn, arm: bool) {
        let msg = if self.latch.state().is_armed() {
            Some("reset-faults refused: the machine is armed (drives are reset only while safe-stopped; `fieldctl stop` first)".to_string())
        } else if self.reset.is_some() {
            Some("reset-faults refused: a fault reset is in progress".to_string())
        } else {
            None
        };
        if let Some(message) = msg {
            conn.reply(&Reply::Error { message });
            return;
        }
        let faulted = self.monitor.drive_faults();
        self.fault_reset_seq = self.fault_reset_seq.wrapping_add(1);
        self.publish_safety(true);
        let what = faulted
            .iter()
            .map(|(d, c)| format!("{d} {c:#06x}"))
            .collect::<Vec<_>>()
            .join(", ");
        self.say(&format!(
            "fault reset {} by operator (drives faulted: {})",
            self.fault_reset_seq,
            if what.is_empty() { "none" } else { &what }
        ));
        self.reset = Some(PendingReset {
            conn,
            arm,
            faulted,
            seq: self.fault_reset_seq,
            started: Instant::now(),
            cleared: None,
        });
        self.advance_reset();
    }

    fn advance_reset(&mut self) {
        let faults = self.monitor.drive_faults();
        let Some(p) = &mut self.reset else { return };
        let progress = match &p.cleared {
            Some(m) => Progress::Cleared(m.clone()),
            None => p.progress(&faults, Instant::now()),
        };
        if let Progress::Cleared(m) = &progress {
            p.cleared.get_or_insert_with(|| m.clone());
        }
        let (arm, started) = (p.arm, p.started);
        let reply = match progress {
            Progress::Waiting => return,
            Progress::StillFaulted(message) => Reply::Error { message },
            Progress::Cleared(message) if !arm => Reply::Ok { message },
            Progress::Cleared(message) => match self.try_arm(self.clock.now()) {
                Ok(()) => {
                    self.arm_pending = false;
                    self.say("armed by operator (after a fault reset)");
                    Reply::Ok {
                        message: format!("{message}; armed"),
                    }
                }
                // The kernel and the supervisor see the cleared drives a cycle apart,
                // and the drives' input must then be healthy for a whole health
                // window: arming is retried until the order's deadline plus that.
                Err(_)
                    if started.elapsed()
                        < control::RESET_WAIT
                            + self.wall.health_window
                            + Duration::from_secs(1) =>
                {
                    return;
                }
                Err(e) => Reply::Error {
                    message: format!("{message}; {e}"),
                },
            },
        };
        let mut p = self.reset.take().expect("checked");
        match &reply {
            Reply::Ok { message } | Reply::Error { message } => self.say(message),
            _ => {}
        }
        p.conn.reply(&reply);
    }

    /// Arms if nothing keeps the machine from driving: no active stop cause, every
    /// process heartbeating since its (re)start, every input delivered, no swap running.
    fn try_arm(&mut self, now: Duration) -> Result<(), String> {
        if self.latch.state().is_armed() {
            return Ok(());
        }
        if self.swap.is_some() {
            return Err("re-arm refused: a hot swap is in progress".into());
        }
        let active = self.active(now);
        if active.is_empty()
            && let Some(why) = self.monitor.arm_blocker(now)
        {
            return Err(why);
        }
        self.latch.arm(now, &active).map_err(|e| match &e {
            ArmError::CausePersists(Cause::DriveFault { .. }) => {
                format!("{e}; {}", reset::DRIVE_FAULT_HINT)
            }
            _ => e.to_string(),
        })?;
        self.epoch += 1;
        self.publish_safety(true);
        Ok(())
    }

    /// Why arming would be refused now (None: it would be accepted), as `try_arm`
    /// says it: a swap, the first active cause, a process or input not ready, an input
    /// not healthy for a whole health window.
    pub(super) fn arm_refusal(&self, now: Duration, active: &[Cause]) -> Option<String> {
        if self.swap.is_some() {
            return Some("re-arm refused: a hot swap is in progress".into());
        }
        if let Some(c) = active.first() {
            return Some(ArmError::CausePersists(c.clone()).to_string());
        }
        self.monitor.arm_blocker(now)
    }

    /// Latches a safe stop on the first active cause (publishing it at once) and
    /// returns the active causes. Notes every input's health first (its health window
    /// for arming).
    fn evaluate(&mut self, now: Duration) -> Vec<Cause> {
        self.monitor.note_health(now);
        let active = self.active(now);
        if self.latch.update(now, &active) {
            self.epoch += 1;
            self.say(&format!("SAFE STOP: {}", active[0]));
            self.publish_safety(true);
        }
        active
    }

    pub(super) fn active(&self, now: Duration) -> Vec<Cause> {
        self.monitor.active(now)
    }

    pub(super) fn publish_safety(&mut self, force: bool) {
        // due when the next tick would be past the period: so the interval is 20 ms
        // plus the tick's lateness, not 20 ms rounded up to the next tick (22 ms)
        if !force
            && self
                .last_safety_pub
                .is_some_and(|t| t.elapsed() + TICK <= SAFETY_REPUBLISH)
        {
            return;
        }
        self.seq += 1;
        let kind_of = |n: &str| self.cfg.process(n).map(|p| p.kind);
        let mut w = WireSafety {
            seq: self.seq,
            issued_mono_ns: monotonic_ns(),
            epoch: self.epoch,
            ..Default::default()
        };
        w.fault_reset_seq = self.fault_reset_seq;
        w.issuer_role = Role::Supervisor.code();
        w.issuer_id = std::process::id();
        match self.latch.state() {
            SafetyState::Armed { .. } => {
                w.mode = SafetyMode::Armed.code();
                w.reason = StopReason::None.code();
            }
            SafetyState::SafeStopped { cause, .. } => {
                let (r, d) = wire_reason(cause, kind_of);
                w.mode = SafetyMode::SafeStopped.code();
                w.reason = r.code();
                w.detail = d;
                w.latched = 1;
            }
        }
        self.link.publish_safety(w);
        let now = Instant::now();
        if let Some(t) = self.last_safety_pub
            && let Some(h) = self.hists.get_mut(SAFETY_INTERVAL)
        {
            latency::record(h, now - t);
        }
        self.last_safety_pub = Some(now);
    }

    fn handle(&mut self, mut conn: Conn, req: Request) {
        let now = self.clock.now();
        match req {
            Request::Status => {
                let st = self.status(now);
                conn.reply(&Reply::Status(Box::new(st)));
            }
            Request::Arm => match self.try_arm(now) {
                Ok(()) => {
                    self.arm_pending = false;
                    self.say("armed by operator");
                    conn.reply(&Reply::Ok {
                        message: "armed".into(),
                    });
                }
                Err(e) => conn.reply(&Reply::Error { message: e }),
            },
            Request::Stop => {
                self.arm_pending = false;
                if self.latch.stop(now, Cause::Operator) {
                    self.epoch += 1;
                    self.publish_safety(true);
                    self.say("SAFE STOP: operator");
                }
                conn.reply(&Reply::Ok {
                    message: "safe-stopped (latched)".into(),
                });
            }
            Request::Swap { bridge, exec } => self.start_swap(conn, &bridge, exec),
            Request::Latency => match latency::hlog(&self.hists, now, now) {
                Ok(hlog) => conn.reply(&Reply::Latency {
                    hlog,
                    budget_ms: self.wall.total.as_secs_f64() * 1000.0,
                }),
                Err(e) => conn.reply(&Reply::Error {
                    message: e.to_string(),
                }),
            },
            Request::ResetFaults { arm } => self.start_reset(conn, arm),
            Request::Shutdown => {
                self.end_by("shutdown requested (fieldctl shutdown)".into());
                self.shutdown = true;
                conn.reply(&Reply::Ok {
                    message: "shutting down".into(),
                });
            }
        }
    }
}
