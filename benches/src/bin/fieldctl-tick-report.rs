//! `fieldctl-tick-report`: the supervisor's safety re-publish interval while idle
//! control-socket clients hang on (issue 21, item 6). Runs `supervisor run` on a small
//! stack of `ipc-test-bridge`s (a kernel and an RTK bridge speaking the real ipc
//! contract), arms it, connects `--silent` clients that send nothing and `--slow` ones
//! that send a request one byte a second, and for `--duration-s` records the interval
//! between consecutive safety publications from their `issued_mono_ns` stamps (a
//! subscriber's own scheduling does not enter). Also times a `status` request every
//! 250 ms meanwhile. Prints p50 / p99 / max, with the supervisor's own histogram of the
//! same interval (`fieldctl latency`'s `safety_republish` row).
//!
//!     cargo build --release --bins
//!     target/release/fieldctl-tick-report --silent 10 --slow 10 --duration-s 60
#![forbid(unsafe_code)]

use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context as _, bail};
use clap::Parser;
use fieldctl_tests::{ControlLoad, RepublishWatch};
use supervisor::control::{self, Reply, Request};

#[derive(Parser)]
#[command(about = "Safety re-publish interval of a supervisor with idle control clients")]
struct Cli {
    /// Clients that connect and send nothing.
    #[arg(long, default_value_t = 10)]
    silent: usize,
    /// Clients that send a request one byte a second (never completing it).
    #[arg(long, default_value_t = 10)]
    slow: usize,
    /// How long the load stays on, s.
    #[arg(long, default_value_t = 60.0)]
    duration_s: f64,
    /// Directory of `supervisor` and `ipc-test-bridge` (default: this program's).
    #[arg(long)]
    bin_dir: Option<PathBuf>,
}

fn request(socket: &std::path::Path, req: &Request) -> anyhow::Result<Reply> {
    Ok(control::request(socket, req, Duration::from_secs(10))?)
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    let bin_dir = match cli.bin_dir.clone() {
        Some(d) => d,
        None => std::env::current_exe()?
            .parent()
            .context("program directory")?
            .to_path_buf(),
    };
    let bridge = bin_dir.join("ipc-test-bridge");
    let sup = bin_dir.join("supervisor");
    for b in [&bridge, &sup] {
        if !b.is_file() {
            bail!(
                "{} is missing: build the workspace's binaries first (cargo build --release --bins)",
                b.display()
            );
        }
    }
    let instance = format!("tickrep-{}", std::process::id());
    let dir = tempfile::Builder::new().prefix("fctl-tick").tempdir()?;
    let b = bridge.display();
    let stack = format!(
        r#"
[stack]
name = "tick-report"
instance = "{instance}"
machine = "irrigator"

[budget]
total_ms = 440

[[process]]
name = "kernel"
kind = "kernel"
exec = "{b}"
args = ["--instance", "{{instance}}", "--role", "kernel", "--id", "main", "--data", "kernel", "--rate-hz", "50"]
heartbeat = "kernel/main"

[[process]]
name = "rtk0"
kind = "bridge"
transport = "tcp"
exec = "{b}"
args = ["--instance", "{{instance}}", "--role", "rtk-bridge", "--id", "tower0", "--data", "rtk/tower0"]
heartbeat = "rtk-bridge/tower0"
data = "rtk/tower0"
"#
    );
    let cfg = dir.path().join("stack.toml");
    std::fs::write(&cfg, stack)?;
    let out = std::fs::File::create(dir.path().join("supervisor.out"))?;
    let mut child = Command::new(&sup)
        .arg("run")
        .arg(&cfg)
        .arg("--run-dir")
        .arg(dir.path())
        .args(["--progress-s", "0"])
        .stdin(Stdio::null())
        .stdout(out.try_clone()?)
        .stderr(out)
        .spawn()
        .with_context(|| format!("starting {}", sup.display()))?;
    let socket = dir.path().join(control::SOCKET_NAME);
    let result = measure(&socket, &instance, &cli);
    let _ = request(&socket, &Request::Shutdown);
    let t0 = Instant::now();
    while child.try_wait()?.is_none() && t0.elapsed() < Duration::from_secs(20) {
        std::thread::sleep(Duration::from_millis(50));
    }
    let _ = child.kill();
    let _ = child.wait();
    if result.is_err() {
        eprintln!(
            "supervisor output:\n{}",
            std::fs::read_to_string(dir.path().join("supervisor.out")).unwrap_or_default()
        );
    }
    print!("{}", result?);
    Ok(())
}

fn measure(socket: &std::path::Path, instance: &str, cli: &Cli) -> anyhow::Result<String> {
    // up and armed
    let t0 = Instant::now();
    loop {
        if let Ok(Reply::Ok { .. }) = request(socket, &Request::Arm) {
            break;
        }
        if t0.elapsed() > Duration::from_secs(60) {
            bail!("the stack did not arm within 60 s");
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    let watch = RepublishWatch::start(instance);
    let load = ControlLoad::start(socket, cli.silent, cli.slow);
    std::thread::sleep(Duration::from_millis(200));
    watch.reset();
    let before = supervisor_hist(socket)?;
    let t0 = Instant::now();
    let mut status_ms: Vec<f64> = Vec::new();
    while t0.elapsed() < Duration::from_secs_f64(cli.duration_s) {
        let r0 = Instant::now();
        match request(socket, &Request::Status)? {
            Reply::Status(s) if s.safety.is_armed() => {}
            other => bail!("status under load: {other:?}"),
        }
        status_ms.push(r0.elapsed().as_secs_f64() * 1e3);
        std::thread::sleep(Duration::from_millis(250));
    }
    let iv = watch.intervals();
    let connects = load.stop();
    let after = supervisor_hist(socket)?;
    status_ms.sort_by(f64::total_cmp);
    let host = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    Ok(format!(
        "fieldctl-tick-report: {} silent + {} slow control clients for {:.0} s ({connects} connections; a client is cut {:.0} s after connecting without a complete request, and reconnects)\n\
         load average: {}\
         safety re-publish interval (subscriber, from issued_mono_ns): p50 {:.2} ms  p99 {:.2} ms  max {:.2} ms  ({} intervals, {} publications not received)\n\
         supervisor's own safety_republish histogram (whole run, before -> after the load): max {:.2} -> {:.2} ms, p99 {:.2} -> {:.2} ms, count {} -> {}\n\
         status round trip under load: p50 {:.2} ms  max {:.2} ms  ({} requests)\n",
        cli.silent,
        cli.slow,
        cli.duration_s,
        control::Limits::default().request_deadline.as_secs_f64(),
        host,
        iv.p50_ms,
        iv.p99_ms,
        iv.max_ms,
        iv.count,
        iv.lost,
        before.max_ms,
        after.max_ms,
        before.p99_ms,
        after.p99_ms,
        before.count,
        after.count,
        status_ms
            .get(status_ms.len() / 2)
            .copied()
            .unwrap_or(f64::NAN),
        status_ms.last().copied().unwrap_or(f64::NAN),
        status_ms.len(),
    ))
}

fn supervisor_hist(socket: &std::path::Path) -> anyhow::Result<control::HistSummary> {
    match request(socket, &Request::Status)? {
        Reply::Status(s) => s
            .safety_republish
            .context("the supervisor reports no safety_republish histogram"),
        other => bail!("status: {other:?}"),
    }
}
