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

use std::io::{Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use fieldctl_ipc::msg::{DriveCommand, DriveSetpoint, MAX_DRIVES, Role, RtkSample};
use fieldctl_ipc::names::{Names, Topic};
use fieldctl_ipc::ports::{self, Publisher, Subscriber};
use fieldctl_ipc::time::monotonic_ns;
use hdrhistogram::Histogram;
use iceoryx2::prelude::*;

use crate::summary::{self, Percentiles};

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

/// Messages copied byte for byte over the Unix socket.
///
/// # Safety
/// Implementors are `#[repr(C)]`, have no padding bytes, and every bit pattern is a
/// valid value (integers and floats only).
unsafe trait Plain: Copy {
    fn seq(&self) -> u64;
}

// SAFETY: repr(C) u64/f64/f32/u8 fields with explicit reserved bytes, 72 bytes, no
// padding (checked below); any bits are valid.
unsafe impl Plain for RtkSample {
    fn seq(&self) -> u64 {
        self.seq
    }
}
// SAFETY: repr(C), 32-byte header + 16 x 16-byte setpoints, no padding (checked
// below); integers and floats only.
unsafe impl Plain for DriveCommand {
    fn seq(&self) -> u64 {
        self.seq
    }
}
const _: () = assert!(core::mem::size_of::<RtkSample>() == 88);
const _: () = assert!(core::mem::size_of::<DriveSetpoint>() == 16);
const _: () = assert!(core::mem::size_of::<DriveCommand>() == 32 + 16 * MAX_DRIVES);

fn bytes_of<T: Plain>(v: &T) -> &[u8] {
    // SAFETY: `Plain` types have no padding, so all size_of::<T>() bytes are
    // initialised.
    unsafe { core::slice::from_raw_parts((v as *const T).cast::<u8>(), size_of::<T>()) }
}

fn read_plain<T: Plain>(s: &mut UnixStream, buf: &mut [u8]) -> std::io::Result<T> {
    let buf = &mut buf[..size_of::<T>()];
    s.read_exact(buf)?;
    // SAFETY: `buf` holds size_of::<T>() bytes and any bit pattern is a valid `T`.
    Ok(unsafe { core::ptr::read_unaligned(buf.as_ptr().cast::<T>()) })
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

/// Busy-poll `sub` until a sample with `seq >= want` arrives (older ones are stale
/// duplicates from the handshake). Checks the clock only every 1024 polls.
fn spin_receive<T: core::fmt::Debug + ZeroCopySend + Copy + 'static>(
    sub: &Subscriber<T>,
    seq_of: impl Fn(&T) -> u64,
    want: u64,
    deadline_ns: u64,
) -> Result<Option<T>, BenchError> {
    let mut polls: u32 = 0;
    loop {
        if let Some(s) = sub.receive().map_err(iox("receive"))? {
            let v = *s.payload();
            if seq_of(&v) >= want {
                return Ok(Some(v));
            }
            continue;
        }
        polls = polls.wrapping_add(1);
        if polls.is_multiple_of(1024) && monotonic_ns() > deadline_ns {
            return Ok(None);
        }
    }
}

fn send<T: core::fmt::Debug + ZeroCopySend + Copy + 'static>(
    p: &Publisher<T>,
    v: T,
) -> Result<(), BenchError> {
    ports::send(p, v).map(|_| ()).map_err(iox("send"))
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

fn run_iox_ref(ctx: &Ctx<'_>) -> Result<ModeResult, BenchError> {
    type S = ipc::Service;
    let instance = unique_instance();
    let node = NodeBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<S>()
        .map_err(iox("node"))?;
    let svc = |name: &str| {
        let n = ServiceName::new(&format!("{instance}/{name}")).map_err(iox("service name"))?;
        node.service_builder(&n)
            .publish_subscribe::<u64>()
            .max_publishers(1)
            .max_subscribers(1)
            .history_size(0)
            .subscriber_max_buffer_size(1)
            .enable_safe_overflow(true)
            .create()
            .map_err(iox("service"))
    };
    let a2b = svc("a2b")?;
    let b2a = svc("b2a")?;
    let timeout_ns = ctx.timeout_ns();
    let iterations = ctx.args.warmup + ctx.args.iterations;
    let barrier = std::sync::Barrier::new(2);
    let peer = ctx.peer;

    std::thread::scope(|sc| {
        let echo = sc.spawn(|| -> Result<Vec<String>, BenchError> {
            let notes = peer.apply();
            let tx = b2a.publisher_builder().create().map_err(iox("publisher"))?;
            let rx = a2b
                .subscriber_builder()
                .create()
                .map_err(iox("subscriber"))?;
            barrier.wait();
            for i in 0..iterations {
                let deadline = monotonic_ns() + timeout_ns;
                let mut polls = 0u32;
                loop {
                    if let Some(s) = rx.receive().map_err(iox("receive"))? {
                        let v = *s.payload();
                        drop(s);
                        tx.send_copy(v).map_err(iox("send"))?;
                        break;
                    }
                    polls = polls.wrapping_add(1);
                    if polls.is_multiple_of(1024) && monotonic_ns() > deadline {
                        return Err(BenchError::Timeout {
                            mode: "iox-ref peer",
                            iteration: i,
                            timeout: ctx.timeout,
                        });
                    }
                }
            }
            Ok(notes)
        });

        let mut notes = ctx.here.apply();
        let tx = a2b.publisher_builder().create().map_err(iox("publisher"))?;
        let rx = b2a
            .subscriber_builder()
            .create()
            .map_err(iox("subscriber"))?;
        barrier.wait();
        let r = measure(ctx, Mode::IoxRef, |seq| {
            tx.send_copy(seq).map_err(iox("send"))?;
            let deadline = monotonic_ns() + timeout_ns;
            let mut polls = 0u32;
            loop {
                if let Some(s) = rx.receive().map_err(iox("receive"))? {
                    return if *s.payload() == seq {
                        Ok(())
                    } else {
                        Err(BenchError::Mismatch {
                            mode: "iox-ref",
                            sent: seq,
                            got: *s.payload(),
                        })
                    };
                }
                polls = polls.wrapping_add(1);
                if polls.is_multiple_of(1024) && monotonic_ns() > deadline {
                    return Err(BenchError::Timeout {
                        mode: "iox-ref",
                        iteration: seq,
                        timeout: ctx.timeout,
                    });
                }
            }
        });
        let peer_notes = echo.join().map_err(|_| BenchError::Peer {
            mode: "iox-ref",
            detail: "echo thread panicked".into(),
        })??;
        let (hist, mean_ns) = r?;
        notes.extend(peer_notes.into_iter().map(|n| format!("peer: {n}")));
        Ok(ModeResult {
            mode: Mode::IoxRef,
            hist,
            mean_ns,
            notes,
        })
    })
}

/// The two topics of an iceoryx2 mode.
struct IoxTopics {
    ping: Topic<RtkSample>,
    pong_rtk: Option<Topic<RtkSample>>,
    pong_cmd: Option<Topic<DriveCommand>>,
}

fn iox_topics(names: &Names, mode: Mode) -> Result<IoxTopics, BenchError> {
    Ok(match mode {
        Mode::IoxHop => IoxTopics {
            ping: names.rtk("ping")?,
            pong_rtk: Some(names.rtk("pong")?),
            pong_cmd: None,
        },
        _ => IoxTopics {
            ping: names.rtk_tower(0),
            pong_rtk: None,
            pong_cmd: Some(names.drive_cmd("bus0")?),
        },
    })
}

fn run_iox(ctx: &Ctx<'_>, mode: Mode) -> Result<ModeResult, BenchError> {
    let instance = unique_instance();
    let names = Names::for_instance(&instance)?;
    let topics = iox_topics(&names, mode)?;
    let node = ports::open_node(&names, Role::Bench, "bridge", SignalHandlingMode::Disabled)?;
    let tx = ports::publisher(&node, &topics.ping)?;
    let rx_rtk = topics
        .pong_rtk
        .as_ref()
        .map(|t| ports::subscriber(&node, t))
        .transpose()?;
    let rx_cmd = topics
        .pong_cmd
        .as_ref()
        .map(|t| ports::subscriber(&node, t))
        .transpose()?;
    let notes = ctx.here.apply();
    let child = spawn_peer(ctx, mode, &instance, Path::new(""))?;

    let result = (|| {
        // Handshake: ping seq 0 until the peer answers (its subscriber may connect
        // after our first send).
        let start = monotonic_ns();
        loop {
            send(&tx, rtk_sample(0))?;
            let deadline = monotonic_ns() + 20_000_000;
            let got = match (&rx_rtk, &rx_cmd) {
                (Some(r), _) => spin_receive(r, |s| s.seq, 0, deadline)?.is_some(),
                (_, Some(r)) => spin_receive(r, |c| c.seq, 0, deadline)?.is_some(),
                _ => unreachable!("one reply topic per mode"),
            };
            if got {
                break;
            }
            if monotonic_ns() - start > ctx.timeout_ns() {
                return Err(BenchError::Timeout {
                    mode: mode.name(),
                    iteration: 0,
                    timeout: ctx.timeout,
                });
            }
        }
        let timeout_ns = ctx.timeout_ns();
        let r = measure(ctx, mode, |seq| {
            let s = rtk_sample(seq);
            send(&tx, s)?;
            let deadline = monotonic_ns() + timeout_ns;
            let timeout = || BenchError::Timeout {
                mode: mode.name(),
                iteration: seq,
                timeout: ctx.timeout,
            };
            match (&rx_rtk, &rx_cmd) {
                (Some(r), _) => {
                    let back = spin_receive(r, |s| s.seq, seq, deadline)?.ok_or_else(timeout)?;
                    if back != s {
                        return Err(BenchError::Mismatch {
                            mode: mode.name(),
                            sent: seq,
                            got: back.seq,
                        });
                    }
                }
                (_, Some(r)) => {
                    let cmd = spin_receive(r, |c| c.seq, seq, deadline)?.ok_or_else(timeout)?;
                    check_command(&cmd, &s)?;
                }
                _ => unreachable!("one reply topic per mode"),
            }
            Ok(())
        });
        send(&tx, rtk_sample(STOP_SEQ))?;
        r
    })();
    if result.is_err() {
        // Best effort: make the peer exit before reaping it.
        let _ = send(&tx, rtk_sample(STOP_SEQ));
    }
    let reaped = reap(child, mode, ctx.timeout);
    let (hist, mean_ns) = result?;
    reaped?;
    Ok(ModeResult {
        mode,
        hist,
        mean_ns,
        notes,
    })
}

fn run_uds(ctx: &Ctx<'_>, mode: Mode) -> Result<ModeResult, BenchError> {
    let dir = tempfile::tempdir().map_err(io("creating the socket directory"))?;
    let path = dir.path().join("bench.sock");
    let listener = UnixListener::bind(&path).map_err(io("binding the unix socket"))?;
    listener
        .set_nonblocking(true)
        .map_err(io("configuring the unix socket"))?;
    let notes = ctx.here.apply();
    let child = spawn_peer(ctx, mode, "", &path)?;

    let result = (|| {
        let end = Instant::now() + ctx.timeout;
        let mut s = loop {
            match listener.accept() {
                Ok((s, _)) => break s,
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                    if Instant::now() > end {
                        return Err(BenchError::Timeout {
                            mode: mode.name(),
                            iteration: 0,
                            timeout: ctx.timeout,
                        });
                    }
                    std::thread::sleep(Duration::from_millis(1));
                }
                Err(e) => return Err(io("accepting the peer")(e)),
            }
        };
        s.set_nonblocking(false)
            .map_err(io("configuring the stream"))?;
        s.set_read_timeout(Some(ctx.timeout))
            .map_err(io("configuring the stream"))?;
        let mut buf = [0u8; size_of::<DriveCommand>()];
        let r = measure(ctx, mode, |seq| {
            let sample = rtk_sample(seq);
            s.write_all(bytes_of(&sample))
                .map_err(io("writing to the peer"))?;
            if mode == Mode::UdsHop {
                let back: RtkSample =
                    read_plain(&mut s, &mut buf).map_err(io("reading from the peer"))?;
                if back != sample {
                    return Err(BenchError::Mismatch {
                        mode: mode.name(),
                        sent: seq,
                        got: back.seq,
                    });
                }
            } else {
                let cmd: DriveCommand =
                    read_plain(&mut s, &mut buf).map_err(io("reading from the peer"))?;
                check_command(&cmd, &sample)?;
            }
            Ok(())
        });
        let _ = s.write_all(bytes_of(&rtk_sample(STOP_SEQ)));
        r
    })();
    let reaped = reap(child, mode, ctx.timeout);
    let (hist, mean_ns) = result?;
    reaped?;
    Ok(ModeResult {
        mode,
        hist,
        mean_ns,
        notes,
    })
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

fn child_iox(mode: Mode, instance: &str, timeout: Duration) -> Result<(), BenchError> {
    let names = Names::for_instance(instance)?;
    let topics = iox_topics(&names, mode)?;
    let node = ports::open_node(&names, Role::Bench, "kernel", SignalHandlingMode::Disabled)?;
    let rx = ports::subscriber(&node, &topics.ping)?;
    let tx_rtk = topics
        .pong_rtk
        .as_ref()
        .map(|t| ports::publisher(&node, t))
        .transpose()?;
    let tx_cmd = topics
        .pong_cmd
        .as_ref()
        .map(|t| ports::publisher(&node, t))
        .transpose()?;
    let timeout_ns = timeout.as_nanos() as u64;
    let mut n = 0;
    loop {
        let Some(s) = spin_receive(&rx, |s| s.seq, 0, monotonic_ns() + timeout_ns)? else {
            return Err(BenchError::Timeout {
                mode: mode.name(),
                iteration: n,
                timeout,
            });
        };
        if s.seq == STOP_SEQ {
            return Ok(());
        }
        match (&tx_rtk, &tx_cmd) {
            (Some(p), _) => send(p, s)?,
            (_, Some(p)) => send(p, kernel_command(&s))?,
            _ => unreachable!("one reply topic per mode"),
        }
        n += 1;
    }
}

fn child_uds(mode: Mode, path: &Path, timeout: Duration) -> Result<(), BenchError> {
    let mut s = UnixStream::connect(path).map_err(io("connecting to the bench"))?;
    s.set_read_timeout(Some(timeout))
        .map_err(io("configuring the stream"))?;
    let mut buf = [0u8; size_of::<RtkSample>()];
    loop {
        let sample: RtkSample = read_plain(&mut s, &mut buf).map_err(io("reading a sample"))?;
        if sample.seq() == STOP_SEQ {
            return Ok(());
        }
        if mode == Mode::UdsHop {
            s.write_all(bytes_of(&sample))
        } else {
            s.write_all(bytes_of(&kernel_command(&sample)))
        }
        .map_err(io("writing the reply"))?;
    }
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
