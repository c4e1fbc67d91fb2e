//! Field mode (`fieldsim field --config <file>`): the simulator's plant run in wall time
//! scaled by K, behind protocol-speaking device emulators on real ptys and TCP sockets,
//! so the whole stack (bridges, kernel, supervisor) runs against it as against a field.
//!
//! - Time: a fixed plant step `dt` (default 10 ms machine time) on absolute wall
//!   deadlines `start + k dt / K`; simulated time is `k dt`. Every device sees machine
//!   time: receiver time stamps, VFD ramps and comm-loss watchdogs all run on `k dt`.
//! - RTK: one emulated dual-antenna receiver per configured tower (the
//!   `fieldctl_emulators::gnss`), fed with the plant's true tower pose plus the
//!   scenario's noise, fix-quality schedule and sensor link delay (`crate::models`).
//!   Positions are WGS-84 from the navigation frame of the configured path A -> B;
//!   heading is that of the tower's direction of travel, degrees clockwise from north.
//! - VFDs: one Modbus RTU slave bank (`fieldctl_emulators::fieldbus::VfdSlave`); each
//!   drive ramps its output frequency with the scenario's acceleration time, and the
//!   plant's wheel speed follows the *actual output frequency* through the seed 000
//!   Table 1 map, times the scenario's slip, soft patches and imbalance.
//! - Sprayer (`sprayer`): the 4WS plant behind an RTK receiver, an slcan adapter with
//!   four CiA 402-style wheel nodes (`fieldctl_emulators::fieldbus::SteerNode`) and a
//!   WT901C485 attitude sensor on its own Modbus bus.
//! - The run ends when the main tower has covered the scenario distance and the drives
//!   have stopped (or `end_hold_s` later), or at the scenario's time limit, or on
//!   SIGTERM/SIGINT; the accuracy report (seed 000 Table 3 shape) is computed from the
//!   plant's true poses.

pub mod config;
pub mod endpoint;
pub mod irrigator;
mod rtk;
mod signal;
pub mod sprayer;

pub use config::{FieldConfig, FieldConfigError};

use std::path::{Path, PathBuf};
use std::time::Instant;

use config::FaultKind;
use fieldctl_emulators::gnss::GnssTime;
use io_bridge::gnss::clock::{HostClocks, SimAnchor};

/// The field could not run.
#[derive(Debug, thiserror::Error)]
pub enum FieldError {
    #[error(transparent)]
    Config(#[from] FieldConfigError),
    #[error(transparent)]
    Endpoint(#[from] endpoint::EndpointError),
    #[error("geodesy: {0}")]
    Geo(String),
    #[error("the field's scenario is not a {expected} scenario (field.scenario)")]
    WrongMachine { expected: &'static str },
    #[error("route of the scenario: {0}")]
    Route(String),
    #[error("plant model: {0}")]
    Plant(String),
    #[error("cannot write {path}: {source}")]
    Write {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot install signal handlers: {0}")]
    Signal(std::io::Error),
}

/// Command-line overrides of a field run.
#[derive(Default)]
pub struct RunOptions {
    /// Called on every pass of the field loop (at least once per plant step), e.g. to
    /// publish the process heartbeat; it must not block.
    pub tick: Option<Box<dyn FnMut()>>,
    /// Directory for endpoints, the ready file and reports (default: the config's dir).
    pub run_dir: Option<PathBuf>,
    /// K (overrides `field.time_scale`).
    pub time_scale: Option<f64>,
    /// Ready-file name (overrides `field.name`).
    pub name: Option<String>,
    /// Print progress lines to stderr.
    pub progress: bool,
}

/// What both machines' field runs start from: the time scale, the run directory
/// (created) and the ready file path (any stale one removed), with signals installed.
pub(crate) struct RunSetup {
    pub k_scale: f64,
    pub run_dir: PathBuf,
    pub ready_path: PathBuf,
    /// `<run_dir>/<name>.clock`: the field's clock relation for the rtk-bridges.
    pub clock_path: PathBuf,
}

/// Unix ms of the GPS epoch 1980-01-06.
const GPS_EPOCH_UNIX_MS: i64 = 315_964_800_000;
const WEEK_MS: i64 = 604_800_000;

/// GPS time of a UTC instant (Unix ms) with `leap` GPS - UTC seconds.
pub fn gnss_time_of_unix_ms(utc_ms: i64, leap: u8) -> GnssTime {
    let gps = utc_ms - GPS_EPOCH_UNIX_MS + i64::from(leap) * 1000;
    GnssTime {
        gps_week: gps.div_euclid(WEEK_MS) as u16,
        gps_tow_ms: gps.rem_euclid(WEEK_MS) as u32,
        leap_seconds: leap,
    }
}

/// UTC (Unix ms) of a GPS time.
pub fn unix_ms_of_gnss_time(t: &GnssTime) -> i64 {
    i64::from(t.gps_week) * WEEK_MS + i64::from(t.gps_tow_ms) - i64::from(t.leap_seconds) * 1000
        + GPS_EPOCH_UNIX_MS
}

/// The plant's step clock, one for both machines: step k (machine time k·dt .. (k+1)·dt)
/// is due at `start + (k + 1)·dt / K` wall, and until then the wires are served. Steps
/// that start more than one step period after their deadline are counted late.
pub(crate) struct StepPacer {
    start: Instant,
    dt_s: f64,
    dt_us: u64,
    k_scale: f64,
    k: u64,
    /// Steps that started more than one step period after their wall deadline.
    pub late_steps: u64,
    /// Largest lateness of a step start, ms (wall).
    pub max_lateness_ms: f64,
}

impl StepPacer {
    pub fn new(start: Instant, dt_s: f64, k_scale: f64) -> Self {
        Self {
            start,
            dt_s,
            dt_us: (dt_s * 1e6).round() as u64,
            k_scale,
            k: 0,
            late_steps: 0,
            max_lateness_ms: 0.0,
        }
    }

    fn deadline(&self) -> Instant {
        self.start
            + std::time::Duration::from_secs_f64((self.k + 1) as f64 * self.dt_s / self.k_scale)
    }

    /// Machine time now, µs: the wall time × K, kept inside the current step (a device
    /// served between two steps never sees a time outside them).
    pub fn now_us(&self) -> u64 {
        let wall_us = (self.start.elapsed().as_secs_f64() * self.k_scale * 1e6) as u64;
        let t0 = self.k * self.dt_us;
        wall_us.clamp(t0, t0 + self.dt_us)
    }

    /// Serve the wires until the current step is due: `serve(now_us, fds)` handles what
    /// arrived and adds the descriptors to wait on; between passes the pacer sleeps in
    /// `poll(2)` on them until the deadline. False when termination was requested (the
    /// step is not taken).
    pub fn serve_until_due(
        &mut self,
        fds: &mut Vec<std::os::fd::RawFd>,
        mut serve: impl FnMut(u64, &mut Vec<std::os::fd::RawFd>),
    ) -> bool {
        loop {
            if signal::requested() {
                return false;
            }
            fds.clear();
            serve(self.now_us(), fds);
            let now = Instant::now();
            let deadline = self.deadline();
            if now >= deadline {
                let late = (now - deadline).as_secs_f64();
                self.max_lateness_ms = self.max_lateness_ms.max(late * 1e3);
                if late > self.dt_s / self.k_scale {
                    self.late_steps += 1;
                }
                return true;
            }
            endpoint::wait_any(fds, deadline - now);
        }
    }

    /// Take the step: plant time after it, s.
    pub fn advance(&mut self) -> f64 {
        self.k += 1;
        self.k as f64 * self.dt_s
    }
}

/// The field's clock: plant time `t` was measured at CLOCK_MONOTONIC
/// `anchor.mono_ns_t0 + t / K` and is stamped `gnss_t0 + t` by the receivers. The
/// relation is written to the clock file before the ready file, so a bridge that waits
/// for the ready file always finds it.
pub(crate) struct FieldClock {
    pub start: Instant,
    pub gnss_t0: GnssTime,
}

impl FieldClock {
    pub fn start(cfg: &FieldConfig, k_scale: f64, path: &Path) -> Result<Self, FieldError> {
        let host = HostClocks::now();
        let start = Instant::now();
        let gnss_t0 = if cfg.clock_from_host {
            gnss_time_of_unix_ms(
                host.realtime_ns.div_euclid(1_000_000),
                cfg.gnss_t0.leap_seconds,
            )
        } else {
            cfg.gnss_t0
        };
        let anchor = SimAnchor {
            mono_ns_t0: host.mono_ns,
            utc_ms_t0: unix_ms_of_gnss_time(&gnss_t0),
            time_scale: k_scale,
        };
        write_atomic(path, &anchor.to_text())?;
        Ok(Self { start, gnss_t0 })
    }

    /// The receiver time stamp of a fix of `tower` measured at plant time `t_s`, with
    /// any injected clock step.
    pub fn stamp(&self, cfg: &FieldConfig, tower: usize, t_s: f64) -> GnssTime {
        let step: f64 = cfg
            .faults
            .iter()
            .filter(|f| f.active(tower, t_s))
            .map(|f| match f.kind {
                FaultKind::ClockStep { step_ms } => step_ms,
                _ => 0.0,
            })
            .sum();
        let ms = (t_s * 1e3 + step).round().max(0.0);
        self.gnss_t0.plus_ms(ms as u32)
    }
}

/// The earliest arrival an injected link fault allows for a fix of `tower` sent at
/// plant time `t_s`: the end of an outage it falls in (the DTU holds it, then flushes),
/// or the send time plus an injected delay.
pub(crate) fn outage_end(cfg: &FieldConfig, tower: usize, t_s: f64) -> Option<f64> {
    cfg.faults
        .iter()
        .filter(|f| f.active(tower, t_s))
        .filter_map(|f| match f.kind {
            FaultKind::Outage => Some(f.at_s + f.duration_s),
            FaultKind::Delay { delay_s } => Some(t_s + delay_s),
            FaultKind::ClockStep { .. } => None,
        })
        .reduce(f64::max)
}

pub(crate) fn prepare_run(cfg: &FieldConfig, opts: &RunOptions) -> Result<RunSetup, FieldError> {
    let k_scale = opts.time_scale.unwrap_or(cfg.time_scale);
    let name = opts.name.clone().unwrap_or_else(|| cfg.name.clone());
    let run_dir = opts.run_dir.clone().unwrap_or_else(|| {
        cfg.scenario_path
            .parent()
            .map(PathBuf::from)
            .unwrap_or_default()
    });
    std::fs::create_dir_all(&run_dir).map_err(|source| FieldError::Write {
        path: run_dir.display().to_string(),
        source,
    })?;
    let ready_path = run_dir.join(format!("{name}.ready"));
    let _ = std::fs::remove_file(&ready_path);
    let clock_path = run_dir.join(format!("{name}.clock"));
    let _ = std::fs::remove_file(&clock_path);
    // an end file of an earlier run would tell the supervisor how *that* run ended
    let _ = std::fs::remove_file(run_dir.join(format!("{name}.{END_FILE_EXT}")));
    signal::install().map_err(FieldError::Signal)?;
    Ok(RunSetup {
        k_scale,
        run_dir,
        ready_path,
        clock_path,
    })
}

/// Exit status of a field run that reached the scenario's time limit.
pub const EXIT_TIME_LIMIT: i32 = 2;

/// Extension of the end file, `<run_dir>/<name>.end` ([`Outcome::end_text`]).
pub const END_FILE_EXT: &str = "end";

/// How a field run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ending {
    /// The distance was covered.
    Completed,
    /// The scenario's time limit passed first.
    TimeLimit,
    /// SIGTERM / SIGINT.
    Interrupted,
}

/// Resolve `p` against `base` unless it is absolute.
pub fn resolve(base: &Path, p: &Path) -> PathBuf {
    if p.is_absolute() {
        p.to_path_buf()
    } else {
        base.join(p)
    }
}

/// Write `text` to `path` atomically (temporary file + rename), so a reader never sees
/// half a file.
pub fn write_atomic(path: &Path, text: &str) -> Result<(), FieldError> {
    let err = |source| FieldError::Write {
        path: path.display().to_string(),
        source,
    };
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    std::fs::write(&tmp, text).map_err(err)?;
    std::fs::rename(&tmp, path).map_err(err)
}

/// The result of a field run, per machine.
#[derive(Debug, Clone)]
pub enum Outcome {
    Irrigator(Box<irrigator::FieldOutcome>),
    Sprayer(Box<sprayer::SprayerOutcome>),
}

impl Outcome {
    pub fn ending(&self) -> Ending {
        match self {
            Outcome::Irrigator(o) => o.ending,
            Outcome::Sprayer(o) => o.ending,
        }
    }
    pub fn to_text(&self) -> String {
        match self {
            Outcome::Irrigator(o) => o.to_text(),
            Outcome::Sprayer(o) => o.to_text(),
        }
    }
    pub fn to_json(&self) -> serde_json::Value {
        match self {
            Outcome::Irrigator(o) => o.to_json(),
            Outcome::Sprayer(o) => o.to_json(),
        }
    }
    /// Whether the course (irrigator: within `cfg.end_tolerance_m` of its end, true
    /// x) or the route (sprayer) was covered, whatever ended the run.
    pub fn covered(&self, cfg: &FieldConfig) -> bool {
        match self {
            Outcome::Irrigator(o) => {
                let i = &o.report.info;
                i.travelled_m >= i.distance_m - cfg.end_tolerance_m
            }
            Outcome::Sprayer(o) => o.completed,
        }
    }

    /// The process exit status of a field run ended so: 0 the course covered (the
    /// drives stopped or the end hold passed), 2 the time limit, 128 + N ended by
    /// signal N (SIGTERM: 143), as a shell reports a process killed by it. A field
    /// ended by a signal never exits 0, also after its course: it did not end by itself.
    pub fn exit_code(&self, signal: Option<i32>) -> i32 {
        match self.ending() {
            Ending::Completed => 0,
            Ending::TimeLimit => EXIT_TIME_LIMIT,
            Ending::Interrupted => 128 + signal.unwrap_or(libc::SIGTERM),
        }
    }

    /// The end file (`<run_dir>/<name>.end`, [`END_FILE_EXT`]): `key = value` lines
    /// saying how the run ended, read by the supervisor to judge the run's outcome.
    pub fn end_text(&self, cfg: &FieldConfig, signal: Option<i32>) -> String {
        use std::fmt::Write as _;
        let ending = match self.ending() {
            Ending::Completed => "completed",
            Ending::TimeLimit => "time_limit",
            Ending::Interrupted => "interrupted",
        };
        let mut s = String::from(
            "# fieldsim field: how the run ended (docs/simulator.md, \"Exit codes\")\n",
        );
        let _ = writeln!(s, "ending = {ending}");
        let _ = writeln!(s, "covered = {}", self.covered(cfg));
        let _ = writeln!(s, "exit_code = {}", self.exit_code(signal));
        if self.ending() == Ending::Interrupted {
            let _ = writeln!(s, "signal = {}", signal.unwrap_or(libc::SIGTERM));
        }
        if let Outcome::Irrigator(o) = self {
            let i = &o.report.info;
            let _ = writeln!(s, "x_m = {:.4}", i.travelled_m);
            let _ = writeln!(s, "distance_m = {}", i.distance_m);
            let _ = writeln!(s, "tolerance_m = {}", cfg.end_tolerance_m);
        }
        let _ = writeln!(s, "sim_time_s = {:.3}", self.sim_time_s());
        s
    }

    fn sim_time_s(&self) -> f64 {
        match self {
            Outcome::Irrigator(o) => o.report.info.sim_time_s,
            Outcome::Sprayer(o) => o.sim_time_s,
        }
    }

    /// CSV time series.
    pub fn csv(&self) -> String {
        match self {
            Outcome::Irrigator(o) => crate::report::irrigator_csv(&o.series),
            Outcome::Sprayer(o) => o.to_csv(),
        }
    }
}

/// Run the configured machine's field until its experiment ends.
pub fn run(cfg: &FieldConfig, opts: &mut RunOptions) -> Result<Outcome, FieldError> {
    match cfg.scenario.machine {
        crate::scenario::Machine::Irrigator(_) => {
            irrigator::run(cfg, opts).map(|o| Outcome::Irrigator(Box::new(o)))
        }
        crate::scenario::Machine::Sprayer(_) => {
            sprayer::run(cfg, opts).map(|o| Outcome::Sprayer(Box::new(o)))
        }
    }
}

/// Opens the endpoint of one device (a pty under the run directory or a TCP listener).
pub(crate) fn open_endpoint(
    run_dir: &Path,
    what: &str,
    ep: &config::EndpointSpec,
) -> Result<endpoint::Endpoint, FieldError> {
    Ok(match ep {
        config::EndpointSpec::Pty(p) => endpoint::Endpoint::pty(what, &resolve(run_dir, p))?,
        config::EndpointSpec::Tcp(a) => endpoint::Endpoint::tcp(what, a)?,
    })
}

/// Announces a run's endpoints: the clock file first (a bridge started on the ready
/// file reads it at once), then the ready file with one line per endpoint.
pub(crate) fn announce<'a>(
    cfg: &FieldConfig,
    k_scale: f64,
    setup: &RunSetup,
    progress: bool,
    endpoints: impl IntoIterator<Item = &'a endpoint::Endpoint>,
) -> Result<FieldClock, FieldError> {
    use std::fmt::Write as _;
    let mut ready = String::new();
    for ep in endpoints {
        let _ = writeln!(ready, "{}", ep.describe());
    }
    let clock = FieldClock::start(cfg, k_scale, &setup.clock_path)?;
    write_atomic(&setup.ready_path, &ready)?;
    if progress {
        eprint!("fieldsim: ready ({}):\n{ready}", setup.ready_path.display());
    }
    Ok(clock)
}

/// Serves one device endpoint: what arrived goes to `on_bytes(input, output)`, its
/// answer back out; the endpoint's descriptors are added to `fds`.
pub(crate) fn serve_device(
    ep: &mut endpoint::Endpoint,
    input: &mut Vec<u8>,
    output: &mut Vec<u8>,
    fds: &mut Vec<std::os::fd::RawFd>,
    on_bytes: impl FnOnce(&[u8], &mut Vec<u8>),
) {
    input.clear();
    ep.service(input);
    if !input.is_empty() {
        output.clear();
        on_bytes(input, output);
        ep.send(output);
    }
    ep.fds(fds);
}
