//! Inter-process latency: one iceoryx2 hop and a bridge -> kernel -> bridge round trip
//! between real processes, against the same exchange over a Unix domain socket, and a
//! reference ping-pong modelled on iceoryx2's own publish-subscribe benchmark.
//!
//! Every exchange is a ping-pong timed on CLOCK_MONOTONIC around each round trip:
//!
//! * `iox-ref`: iceoryx2's benchmark setup (`benchmarks/publish-subscribe` in the
//!   iceoryx2 repository): two threads of one process, `ipc::Service`, services `a2b`
//!   and `b2a` with history 0, buffer 1, safe overflow, busy-polling `receive()`. Its
//!   figure is the round trip / 2. The payload here is a `u64` sequence number (their
//!   default is an 8 KiB slice sent without writing it; zero-copy makes the size
//!   irrelevant to the hop).
//! * `iox-hop`: two processes; the "bridge" publishes an `RtkSample` through the
//!   fieldctl ports (`fieldctl_ipc::ports`, sensor QoS) on `rtk/ping`, the peer
//!   republishes it on `rtk/pong`; figure = round trip / 2.
//! * `uds-hop`: the same `RtkSample` exchange over a `SOCK_STREAM` Unix socket with
//!   blocking reads; figure = round trip / 2.
//! * `iox-rt`: bridge -> kernel -> bridge: the bridge process publishes an `RtkSample`
//!   on `rtk/tower0`, the kernel process turns it into a `DriveCommand` (setpoints
//!   carrying the sample's stamp, as the kernel's plant does) on `drive/bus0/cmd`, and
//!   the bridge process receives it; figure = full round trip. The rtk and vfd bridge
//!   sides share one process so that only two processes spin on a 2-CPU machine.
//! * `uds-rt`: the same exchange over a Unix socket, blocking reads.
//!
//! Both sides busy-poll iceoryx2 (as iceoryx2's benchmark does); the Unix-socket
//! baseline blocks in `read(2)`, which is how a socket is normally used. Replies are
//! checked (sequence number and echoed stamp), so a broken exchange fails the run
//! instead of producing a figure.
//!
//! The peer process is this same executable started again with [`CHILD_ENV`] set;
//! executables that use this module call [`child_main_if_requested`] first thing.

use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use fieldctl_ipc::msg::{DriveCommand, DriveSetpoint, MAX_DRIVES, RtkSample};
use fieldctl_ipc::time::monotonic_ns;
use hdrhistogram::Histogram;

use crate::summary::{self, Percentiles};

mod iox;
mod uds;

use iox::{child_iox, run_iox, run_iox_ref};
use uds::{child_uds, run_uds};

/// Environment variable that turns the executable into the peer process.
pub const CHILD_ENV: &str = "FIELDCTL_BENCH_CHILD";
const ENV_INSTANCE: &str = "FIELDCTL_BENCH_INSTANCE";
const ENV_SOCKET: &str = "FIELDCTL_BENCH_SOCKET";
const ENV_CPU: &str = "FIELDCTL_BENCH_CPU";
const ENV_PRIO: &str = "FIELDCTL_BENCH_PRIO";
const ENV_TIMEOUT_MS: &str = "FIELDCTL_BENCH_TIMEOUT_MS";

/// Sequence number that tells the peer to exit.
const STOP_SEQ: u64 = u64::MAX;

/// Failures of a bench run.
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    #[error(transparent)]
    Ipc(#[from] fieldctl_ipc::IpcError),
    #[error(transparent)]
    Name(#[from] fieldctl_ipc::NameError),
    #[error("iceoryx2 {what}: {detail}")]
    Iceoryx { what: &'static str, detail: String },
    #[error("{what}: {source}")]
    Io {
        what: &'static str,
        #[source]
        source: std::io::Error,
    },
    #[error("no reply from the peer within {timeout:?} ({mode}, iteration {iteration})")]
    Timeout {
        mode: &'static str,
        iteration: u64,
        timeout: Duration,
    },
    #[error("{mode}: reply does not match the request (sent seq {sent}, got seq {got})")]
    Mismatch {
        mode: &'static str,
        sent: u64,
        got: u64,
    },
    #[error("peer process of {mode} failed: {detail}")]
    Peer { mode: &'static str, detail: String },
    #[error("bad {name}={value:?}: {detail}")]
    Env {
        name: &'static str,
        value: String,
        detail: &'static str,
    },
}

fn iox<E: core::fmt::Debug>(what: &'static str) -> impl FnOnce(E) -> BenchError {
    move |e| BenchError::Iceoryx {
        what,
        detail: format!("{e:?}"),
    }
}

fn io(what: &'static str) -> impl FnOnce(std::io::Error) -> BenchError {
    move |source| BenchError::Io { what, source }
}

/// Which exchange.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, clap::ValueEnum)]
pub enum Mode {
    IoxRef,
    IoxHop,
    UdsHop,
    IoxRt,
    UdsRt,
}

impl Mode {
    pub const ALL: [Mode; 5] = [
        Mode::IoxRef,
        Mode::IoxHop,
        Mode::UdsHop,
        Mode::IoxRt,
        Mode::UdsRt,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Mode::IoxRef => "iox-ref",
            Mode::IoxHop => "iox-hop",
            Mode::UdsHop => "uds-hop",
            Mode::IoxRt => "iox-rt",
            Mode::UdsRt => "uds-rt",
        }
    }

    fn from_name(s: &str) -> Option<Mode> {
        Mode::ALL.into_iter().find(|m| m.name() == s)
    }

    /// Hops report round trip / 2, round trips the whole round trip.
    pub fn is_hop(self) -> bool {
        matches!(self, Mode::IoxRef | Mode::IoxHop | Mode::UdsHop)
    }

    /// What the figure is.
    pub fn label(self) -> &'static str {
        match self {
            Mode::IoxRef => "iceoryx2 benchmark model, 2 threads (rtt/2)",
            Mode::IoxHop => "iceoryx2 hop, 2 processes (rtt/2)",
            Mode::UdsHop => "unix socket hop, 2 processes (rtt/2)",
            Mode::IoxRt => "iceoryx2 bridge->kernel->bridge",
            Mode::UdsRt => "unix socket bridge->kernel->bridge",
        }
    }
}

/// Settings of a run.
#[derive(Debug, Clone, clap::Args)]
pub struct IpcBenchArgs {
    /// Measured round trips per mode.
    #[arg(long, default_value_t = 20_000)]
    pub iterations: u64,
    /// Unmeasured round trips before measuring.
    #[arg(long, default_value_t = 1_000)]
    pub warmup: u64,
    /// CPU of the measuring side (the "bridge"); the iceoryx2 benchmark uses 0.
    #[arg(long, default_value_t = 0)]
    pub cpu_a: usize,
    /// CPU of the peer (the "kernel"); the iceoryx2 benchmark uses 1.
    #[arg(long, default_value_t = 1)]
    pub cpu_b: usize,
    /// Do not pin the two sides to CPUs.
    #[arg(long)]
    pub no_pin: bool,
    /// SCHED_FIFO priority for both sides (1..=99). Both sides busy-poll, so this
    /// can starve other work on those CPUs; off by default.
    #[arg(long, value_parser = clap::value_parser!(u8).range(1..=99))]
    pub prio: Option<u8>,
    /// Give up when a reply takes longer than this (seconds).
    #[arg(long, default_value_t = 10.0)]
    pub timeout_s: f64,
    /// Modes to run (default: all).
    #[arg(long, value_enum, value_delimiter = ',')]
    pub modes: Vec<Mode>,
    /// Write one `.hgrm` file per mode into this directory.
    #[arg(long)]
    pub hgrm_dir: Option<PathBuf>,
    /// Write an SVG plot of all modes' percentile distributions.
    #[arg(long)]
    pub svg: Option<PathBuf>,
}

impl Default for IpcBenchArgs {
    fn default() -> Self {
        Self {
            iterations: 20_000,
            warmup: 1_000,
            cpu_a: 0,
            cpu_b: 1,
            no_pin: false,
            prio: None,
            timeout_s: 10.0,
            modes: Vec::new(),
            hgrm_dir: None,
            svg: None,
        }
    }
}

/// Where and how a side runs.
#[derive(Debug, Clone, Copy)]
struct Placement {
    cpu: Option<usize>,
    prio: Option<u8>,
}

impl Placement {
    /// Apply to the calling thread; returns notes for what the host refused.
    fn apply(self) -> Vec<String> {
        let mut notes = Vec::new();
        if let Some(cpu) = self.cpu
            && !core_affinity::set_for_current(core_affinity::CoreId { id: cpu })
        {
            notes.push(format!("pinning to CPU {cpu} refused"));
        }
        if let Some(p) = self.prio {
            let param = libc::sched_param {
                sched_priority: i32::from(p),
            };
            // SAFETY: valid parameters for the calling thread.
            let rc = unsafe {
                libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &param)
            };
            if rc != 0 {
                notes.push(format!(
                    "SCHED_FIFO {p} refused: {}",
                    std::io::Error::from_raw_os_error(rc)
                ));
            }
        }
        notes
    }
}

/// Result of one mode.
#[derive(Debug, Clone)]
pub struct ModeResult {
    pub mode: Mode,
    /// Per-exchange figures, ns (hops: rtt/2).
    pub hist: Histogram<u64>,
    /// Total measured time / exchanges (iceoryx2's benchmark figure for hops).
    pub mean_ns: f64,
    /// What the host refused (pinning, priority).
    pub notes: Vec<String>,
}

impl ModeResult {
    pub fn percentiles(&self) -> Percentiles {
        Percentiles::of(&self.hist)
    }
}

/// The sample the bridge side sends.
fn rtk_sample(seq: u64) -> RtkSample {
    RtkSample {
        seq,
        epoch_mono_ns: monotonic_ns(),
        receive_mono_ns: monotonic_ns(),
        publish_mono_ns: monotonic_ns(),
        receiver_time_ms: seq.wrapping_mul(100),
        lat_deg: 34.123_456_789,
        lon_deg: 108.654_321,
        height_m: 412.5,
        heading_deg: (seq % 360) as f64,
        hdop: 0.8,
        heading_std_deg: 0.1,
        tower_id: 0,
        receiver_id: 0,
        fix_quality: 4,
        satellites: 18,
        heading_valid: 1,
        time_base: 0,
        epoch_source: fieldctl_ipc::EpochSource::ReceiverUtc.code(),
        _reserved: [0; 1],
    }
}

/// What the kernel side makes of a sample: two running drives whose setpoints carry
/// the sample's receive stamp (the kernel's plant does the same, so the vfd bridge
/// can measure sensor-to-actuator latency). The control law itself is benched
/// separately (`control_step`).
fn kernel_command(s: &RtkSample) -> DriveCommand {
    let mut drives = [DriveSetpoint::stop(0, 0, 0); MAX_DRIVES];
    for (i, d) in drives.iter_mut().take(2).enumerate() {
        *d = DriveSetpoint {
            source_mono_ns: s.epoch_mono_ns,
            freq_hz: 30.0 + (s.heading_deg as f32) * 0.01,
            drive_id: i as u8,
            slave_addr: i as u8 + 1,
            direction: 0,
            run: 1,
        };
    }
    DriveCommand {
        seq: s.seq,
        issued_mono_ns: monotonic_ns(),
        safety_epoch: 0,
        count: 2,
        _reserved: [0; 7],
        drives,
    }
}

fn check_command(cmd: &DriveCommand, sent: &RtkSample) -> Result<(), BenchError> {
    if cmd.seq != sent.seq || cmd.count != 2 || cmd.drives[0].source_mono_ns != sent.epoch_mono_ns {
        return Err(BenchError::Mismatch {
            mode: "round trip",
            sent: sent.seq,
            got: cmd.seq,
        });
    }
    Ok(())
}

struct Ctx<'a> {
    args: &'a IpcBenchArgs,
    timeout: Duration,
    here: Placement,
    peer: Placement,
}

impl Ctx<'_> {
    fn timeout_ns(&self) -> u64 {
        self.timeout.as_nanos() as u64
    }
}

fn unique_instance() -> String {
    use std::sync::atomic::{AtomicU32, Ordering};
    static N: AtomicU32 = AtomicU32::new(0);
    let n = N.fetch_add(1, Ordering::Relaxed);
    let t = monotonic_ns() % 1_000_000_000;
    format!("bench-{}-{t}-{n}", std::process::id())
}

/// Start the peer: this executable again, with the child environment.
fn spawn_peer(
    ctx: &Ctx<'_>,
    mode: Mode,
    instance: &str,
    socket: &Path,
) -> Result<Child, BenchError> {
    let exe = std::env::current_exe().map_err(io("locating the bench executable"))?;
    let mut cmd = Command::new(exe);
    // the peer seals and verifies with the key of this run, as a stack child would
    fieldctl_ipc::mac::install_generated()
        .and_then(|k| k.hand_to(&mut cmd))
        .map_err(|e| BenchError::Peer {
            mode: mode.name(),
            detail: format!("handing the run key: {e}"),
        })?;
    cmd.env(CHILD_ENV, mode.name())
        .env(ENV_INSTANCE, instance)
        .env(ENV_SOCKET, socket)
        .env(ENV_TIMEOUT_MS, ctx.timeout.as_millis().to_string());
    if let Some(cpu) = ctx.peer.cpu {
        cmd.env(ENV_CPU, cpu.to_string());
    }
    if let Some(p) = ctx.peer.prio {
        cmd.env(ENV_PRIO, p.to_string());
    }
    cmd.spawn().map_err(io("starting the peer process"))
}

/// Wait for the peer to exit (it does after the stop message); kill it if it does not
/// within the timeout.
fn reap(mut child: Child, mode: Mode, timeout: Duration) -> Result<(), BenchError> {
    let end = Instant::now() + timeout;
    loop {
        match child.try_wait().map_err(io("waiting for the peer"))? {
            Some(st) if st.success() => return Ok(()),
            Some(st) => {
                return Err(BenchError::Peer {
                    mode: mode.name(),
                    detail: format!("exited with {st}"),
                });
            }
            None if Instant::now() > end => {
                let _ = child.kill();
                let _ = child.wait();
                return Err(BenchError::Peer {
                    mode: mode.name(),
                    detail: "did not exit after the stop message; killed".into(),
                });
            }
            None => std::thread::sleep(Duration::from_millis(5)),
        }
    }
}

/// Run the requested modes in order and return their results.
pub fn run(args: &IpcBenchArgs) -> Result<Vec<ModeResult>, BenchError> {
    let pin = |cpu| (!args.no_pin).then_some(cpu);
    let ctx = Ctx {
        args,
        timeout: Duration::from_secs_f64(args.timeout_s.clamp(0.1, 3600.0)),
        here: Placement {
            cpu: pin(args.cpu_a),
            prio: args.prio,
        },
        peer: Placement {
            cpu: pin(args.cpu_b),
            prio: args.prio,
        },
    };
    let modes: Vec<Mode> = if args.modes.is_empty() {
        Mode::ALL.to_vec()
    } else {
        args.modes.clone()
    };
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
    let mut out = Vec::new();
    for mode in modes {
        out.push(match mode {
            Mode::IoxRef => run_iox_ref(&ctx)?,
            Mode::IoxHop | Mode::IoxRt => run_iox(&ctx, mode)?,
            Mode::UdsHop | Mode::UdsRt => run_uds(&ctx, mode)?,
        });
    }
    Ok(out)
}

/// Times `n` round trips of `exchange(seq)`; the first `warmup` are not recorded.
fn measure(
    ctx: &Ctx<'_>,
    mode: Mode,
    mut exchange: impl FnMut(u64) -> Result<(), BenchError>,
) -> Result<(Histogram<u64>, f64), BenchError> {
    let a = ctx.args;
    let mut hist = summary::new_histogram();
    let mut total = 0u64;
    for i in 0..a.warmup + a.iterations {
        let seq = i + 1;
        let t0 = monotonic_ns();
        exchange(seq)?;
        let rtt = monotonic_ns() - t0;
        if i >= a.warmup {
            total += rtt;
            summary::record(&mut hist, if mode.is_hop() { rtt / 2 } else { rtt });
        }
    }
    let div = if mode.is_hop() { 2.0 } else { 1.0 };
    let mean = if a.iterations > 0 {
        total as f64 / (a.iterations as f64 * div)
    } else {
        0.0
    };
    Ok((hist, mean))
}

fn env_parse<T: std::str::FromStr>(name: &'static str) -> Result<Option<T>, BenchError> {
    match std::env::var(name) {
        Err(_) => Ok(None),
        Ok(v) => v.parse().map(Some).map_err(|_| BenchError::Env {
            name,
            value: v,
            detail: "not a number",
        }),
    }
}

/// If this process was started as a bench peer, run the peer and return its exit code;
/// otherwise `None`.
pub fn child_main_if_requested() -> Option<i32> {
    let mode = std::env::var(CHILD_ENV).ok()?;
    let r = (|| {
        let mode = Mode::from_name(&mode).ok_or(BenchError::Env {
            name: CHILD_ENV,
            value: mode.clone(),
            detail: "unknown mode",
        })?;
        let timeout = Duration::from_millis(env_parse::<u64>(ENV_TIMEOUT_MS)?.unwrap_or(10_000));
        let place = Placement {
            cpu: env_parse(ENV_CPU)?,
            prio: env_parse(ENV_PRIO)?,
        };
        for n in place.apply() {
            eprintln!("bench peer: {n}");
        }
        match mode {
            Mode::IoxHop | Mode::IoxRt => {
                let instance = std::env::var(ENV_INSTANCE).unwrap_or_default();
                child_iox(mode, &instance, timeout)
            }
            Mode::UdsHop | Mode::UdsRt => {
                let path = std::env::var_os(ENV_SOCKET).unwrap_or_default();
                child_uds(mode, Path::new(&path), timeout)
            }
            Mode::IoxRef => Err(BenchError::Env {
                name: CHILD_ENV,
                value: mode.name().into(),
                detail: "runs in threads, not as a peer process",
            }),
        }
    })();
    Some(match r {
        Ok(()) => 0,
        Err(e) => {
            eprintln!("bench peer: {e}");
            1
        }
    })
}

/// The report: table, ratios against the targets of the issue, notes.
pub fn report(results: &[ModeResult]) -> String {
    use std::fmt::Write as _;
    let rows: Vec<(&str, Percentiles)> = results
        .iter()
        .map(|r| (r.mode.name(), r.percentiles()))
        .collect();
    let mut s = summary::table(&rows);
    let _ = writeln!(s);
    for r in results {
        let _ = writeln!(
            s,
            "{:<8} {} ; mean over the run {:.0} ns",
            r.mode.name(),
            r.mode.label(),
            r.mean_ns
        );
    }
    let get = |m: Mode| {
        results
            .iter()
            .find(|r| r.mode == m)
            .map(|r| r.percentiles())
    };
    let _ = writeln!(s);
    if let (Some(hop), Some(refp)) = (get(Mode::IoxHop), get(Mode::IoxRef)) {
        let _ = writeln!(
            s,
            "iox-hop p50 / iox-ref p50      = {} (target <= 2)",
            summary::ratio(hop.p50_ns as f64, refp.p50_ns as f64)
        );
    }
    if let (Some(uds), Some(hop)) = (get(Mode::UdsHop), get(Mode::IoxHop)) {
        let _ = writeln!(
            s,
            "uds-hop / iox-hop              = {} at p50, {} at p99",
            summary::ratio(uds.p50_ns as f64, hop.p50_ns as f64),
            summary::ratio(uds.p99_ns as f64, hop.p99_ns as f64)
        );
    }
    if let (Some(uds), Some(rt)) = (get(Mode::UdsRt), get(Mode::IoxRt)) {
        let _ = writeln!(
            s,
            "uds-rt / iox-rt                = {} at p50, {} at p99 (target >= 10)",
            summary::ratio(uds.p50_ns as f64, rt.p50_ns as f64),
            summary::ratio(uds.p99_ns as f64, rt.p99_ns as f64)
        );
    }
    for r in results {
        for n in &r.notes {
            let _ = writeln!(s, "note ({}): {n}", r.mode.name());
        }
    }
    s
}

/// Run, print the report, write the optional files. For the bench binaries.
pub fn run_and_report(args: &IpcBenchArgs) -> Result<Vec<ModeResult>, BenchError> {
    let results = run(args)?;
    print!("{}", report(&results));
    if let Some(dir) = &args.hgrm_dir {
        std::fs::create_dir_all(dir).map_err(io("creating the hgrm directory"))?;
        for r in &results {
            let p = dir.join(format!("{}.hgrm", r.mode.name()));
            std::fs::write(&p, summary::hgrm(r.mode.label(), &r.hist))
                .map_err(io("writing an hgrm file"))?;
        }
    }
    if let Some(p) = &args.svg {
        let series: Vec<(&str, &Histogram<u64>)> =
            results.iter().map(|r| (r.mode.name(), &r.hist)).collect();
        std::fs::write(p, summary::svg("IPC latency", &series))
            .map_err(io("writing the svg file"))?;
    }
    Ok(results)
}

#[cfg(test)]
mod tests {
    use super::uds::bytes_of;
    use super::*;

    #[test]
    fn kernel_command_carries_the_sample_stamp_and_check_catches_a_wrong_one() {
        let s = rtk_sample(7);
        let mut c = kernel_command(&s);
        assert!(check_command(&c, &s).is_ok());
        c.drives[0].source_mono_ns += 1;
        assert!(matches!(
            check_command(&c, &s),
            Err(BenchError::Mismatch { sent: 7, .. })
        ));
    }

    #[test]
    fn plain_bytes_round_trip() {
        let s = rtk_sample(42);
        let b = bytes_of(&s);
        assert_eq!(b.len(), 88);
        // SAFETY: 88 bytes of an RtkSample.
        let back: RtkSample = unsafe { core::ptr::read_unaligned(b.as_ptr().cast()) };
        assert_eq!(back, s);
    }

    #[test]
    fn mode_names_round_trip() {
        for m in Mode::ALL {
            assert_eq!(Mode::from_name(m.name()), Some(m));
        }
        assert_eq!(Mode::from_name("nope"), None);
    }
}
