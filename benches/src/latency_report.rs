//! `fieldctl-latency-report`: the kernel's loop timing on this host, beside cyclictest.
//!
//! The loop is the kernel's own ([`fieldctl_kernel::timing::PeriodicTimer`]: absolute
//! CLOCK_MONOTONIC deadlines, `clock_nanosleep(TIMER_ABSTIME)`, phase kept on late
//! wake-ups) with the kernel's real-time setup ([`fieldctl_kernel::rt::apply`]:
//! `mlockall`, CPU pinning, SCHED_FIFO). It runs `rate * duration` cycles without work
//! and records each wake-up's lateness (woke - deadline, ns). Overruns are cycles that
//! ended after the next deadline; missed periods are deadlines that passed without a
//! cycle.
//!
//! When `cyclictest` (rt-tests) is on `PATH`, it runs with the same interval,
//! priority, pinning and `mlockall` (`-m -N -v --threads=1 -d 0`), and its per-cycle
//! values in ns are read into a histogram of the same kind. The two **alternate in
//! short rounds** (`--rounds`, default 10; the order flips every round), so both see
//! the same noise of a shared host: the report gives the pooled percentiles side by
//! side and the ratio fieldctl / cyclictest pooled and per round (min / median /
//! max), which says whether a ratio is the loop or the host's stalls. Like cyclictest, the
//! report holds `/dev/cpu_dma_latency` at 0 while its loop runs (when permitted).

use std::fs::File;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use fieldctl_ipc::msg::HistogramKind;
use fieldctl_kernel::config::{Policy, RtSettings};
use fieldctl_kernel::timing::{LatencyHistogram, MAX_PERIOD_NS, MIN_PERIOD_NS, PeriodicTimer};
use hdrhistogram::Histogram;

use crate::summary::{self, Percentiles};

/// Command-line arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct LatencyReportArgs {
    /// Loop rate, Hz. The period must be a whole number of microseconds (cyclictest's
    /// interval unit) between 100 us and 10 s.
    #[arg(long, default_value_t = 1000.0)]
    pub rate: f64,
    /// Duration of each run, seconds (cycles = rate * duration).
    #[arg(long, default_value_t = 10.0)]
    pub duration: f64,
    /// SCHED_FIFO priority 1..=99 (default: SCHED_OTHER).
    #[arg(long, value_parser = clap::value_parser!(u8).range(1..=99))]
    pub prio: Option<u8>,
    /// Pin the loop (and cyclictest's thread) to this CPU.
    #[arg(long)]
    pub cpu: Option<usize>,
    /// Save the loop's lateness as an HdrHistogram `.hgrm` percentile file
    /// (cyclictest's goes beside it as `<stem>.cyclictest.hgrm`).
    #[arg(long)]
    pub hgrm: Option<PathBuf>,
    /// Save an SVG plot of the percentile distributions.
    #[arg(long)]
    pub svg: Option<PathBuf>,
    /// Do not run cyclictest even if it is installed.
    #[arg(long)]
    pub no_cyclictest: bool,
    /// The cyclictest executable.
    #[arg(long, default_value = "cyclictest")]
    pub cyclictest: PathBuf,
    /// Alternate the loop and cyclictest in this many rounds (each runs duration /
    /// rounds per round), 1..=1000.
    #[arg(long, default_value_t = 10)]
    pub rounds: u32,
}

/// Bad arguments or a failed run.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error("--rate {rate} Hz: must give a period of {min}..={max} us (whole microseconds)", min = MIN_PERIOD_NS / 1000, max = MAX_PERIOD_NS / 1000)]
    Rate { rate: f64 },
    #[error("--duration {duration} s at --rate {rate} Hz: must give 1..=100000000 cycles")]
    Duration { duration: f64, rate: f64 },
    #[error(
        "--rounds {rounds}: allowed 1..=1000, and at most one round per cycle ({cycles} cycles)"
    )]
    Rounds { rounds: u32, cycles: u64 },
    #[error("real-time setup: {0}")]
    Rt(#[from] fieldctl_kernel::rt::RtError),
    #[error("timer: {0}")]
    Timing(#[from] fieldctl_kernel::timing::TimingError),
    #[error("{what}: {source}")]
    Io {
        what: String,
        #[source]
        source: std::io::Error,
    },
    #[error("cyclictest failed: {0}")]
    Cyclictest(String),
    #[error("the loop thread panicked")]
    LoopPanicked,
}

/// Validated settings.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Settings {
    pub period_ns: u64,
    /// Cycles of one run (one round).
    pub cycles: u64,
    pub prio: Option<u8>,
    pub cpu: Option<usize>,
}

impl Settings {
    pub fn from_args(a: &LatencyReportArgs) -> Result<Self, ReportError> {
        let rate = a.rate;
        if !(rate.is_finite() && rate > 0.0) {
            return Err(ReportError::Rate { rate });
        }
        let period_us = 1e6 / rate;
        let whole = period_us.round();
        let period_ns = whole as u64 * 1000;
        if (period_us - whole).abs() > 1e-6 * whole.max(1.0)
            || !(MIN_PERIOD_NS..=MAX_PERIOD_NS).contains(&period_ns)
        {
            return Err(ReportError::Rate { rate });
        }
        let cycles = a.duration * rate;
        if !(cycles.is_finite() && (1.0..=1e8).contains(&cycles.round())) {
            return Err(ReportError::Duration {
                duration: a.duration,
                rate,
            });
        }
        Ok(Self {
            period_ns,
            cycles: cycles.round() as u64,
            prio: a.prio,
            cpu: a.cpu,
        })
    }

    /// The settings of one round of `rounds` (cycles split evenly, the remainder to
    /// the first rounds).
    pub fn round(self, k: u32, rounds: u32) -> Self {
        let r = u64::from(rounds.max(1));
        let base = self.cycles / r;
        let extra = u64::from(u64::from(k) < self.cycles % r);
        Self {
            cycles: base + extra,
            ..self
        }
    }
}

/// Result of the fieldctl loop.
#[derive(Debug, Clone)]
pub struct LoopResult {
    pub lateness: Histogram<u64>,
    /// Values above the histogram range (clamped).
    pub saturated: u64,
    pub overruns: u64,
    pub missed_periods: u64,
    /// What the host refused or granted.
    pub notes: Vec<String>,
}

/// Hold `/dev/cpu_dma_latency` at 0 us while the returned file is open (what
/// cyclictest does by default). `None` if not permitted / not present.
fn pm_qos_zero() -> Option<File> {
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .open("/dev/cpu_dma_latency")
        .ok()?;
    f.write_all(&0i32.to_ne_bytes()).ok()?;
    Some(f)
}

/// Run the kernel's loop timing for `s.cycles` periods on a dedicated thread.
pub fn run_loop(s: Settings) -> Result<LoopResult, ReportError> {
    // Clamp at 10 periods or 1 s, whichever is larger: enough for any stall we want
    // to see, and a fixed allocation.
    let highest = (s.period_ns * 10).max(1_000_000_000);
    let handle = std::thread::Builder::new()
        .name("latency-loop".into())
        .spawn(move || -> Result<LoopResult, ReportError> {
            let rep = fieldctl_kernel::rt::apply(&RtSettings {
                sched_fifo: s.prio.map(|p| (p, Policy::Warn)),
                mlockall: Some(Policy::Warn),
                cpu: s.cpu.map(|c| (c, Policy::Warn)),
            })?;
            let mut notes = rep.notes;
            let qos = pm_qos_zero();
            notes.push(if qos.is_some() {
                "/dev/cpu_dma_latency held at 0 us".into()
            } else {
                "/dev/cpu_dma_latency not writable (PM QoS not set)".into()
            });
            let mut hist = LatencyHistogram::new(HistogramKind::WakeLateness, highest)?;
            let mut timer = PeriodicTimer::start(s.period_ns)?;
            for _ in 0..s.cycles {
                let w = timer.wait();
                hist.record(w.lateness_ns);
                timer.finished(fieldctl_ipc::time::monotonic_ns());
            }
            drop(qos);
            let sch = timer.schedule();
            Ok(LoopResult {
                lateness: hist.histogram().clone(),
                saturated: hist.saturated(),
                overruns: sch.overruns(),
                missed_periods: sch.missed_periods(),
                notes,
            })
        })
        .map_err(|source| ReportError::Io {
            what: "starting the loop thread".into(),
            source,
        })?;
    handle.join().map_err(|_| ReportError::LoopPanicked)?
}

/// The cyclictest command line for the same settings.
pub fn cyclictest_args(s: Settings) -> Vec<String> {
    let mut a: Vec<String> = vec![
        "-m".into(),
        "-N".into(),
        "-v".into(),
        "--threads=1".into(),
        "-d".into(),
        "0".into(),
        "-i".into(),
        (s.period_ns / 1000).to_string(),
        "-l".into(),
        s.cycles.to_string(),
    ];
    match s.prio {
        Some(p) => a.extend(["--policy=fifo".into(), "-p".into(), p.to_string()]),
        None => a.push("--policy=other".into()),
    }
    if let Some(c) = s.cpu {
        a.extend(["-a".into(), c.to_string()]);
    }
    a
}

/// Parse cyclictest's verbose output (`-v`, lines `thread: cycle: value`, values in
/// ns with `-N`) into a histogram. Other lines (banner, `#` comments) are skipped.
/// Returns the histogram and the number of values.
pub fn parse_cyclictest_verbose(out: &str) -> Histogram<u64> {
    let mut h = summary::new_histogram();
    for line in out.lines() {
        let mut f = line.split(':').map(str::trim);
        let (Some(t), Some(c), Some(v), None) = (f.next(), f.next(), f.next(), f.next()) else {
            continue;
        };
        if t.parse::<u32>().is_err() || c.parse::<u64>().is_err() {
            continue;
        }
        if let Ok(v) = v.parse::<u64>() {
            summary::record(&mut h, v);
        }
    }
    h
}

/// Whether `exe` can be run (found on PATH or as a path).
pub fn cyclictest_available(exe: &Path) -> bool {
    Command::new(exe)
        .arg("--help")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok()
}

/// Run cyclictest with the same settings; kill it if it runs far past its duration.
pub fn run_cyclictest(exe: &Path, s: Settings) -> Result<Histogram<u64>, ReportError> {
    let io = |what: &str| {
        let what = what.to_string();
        move |source| ReportError::Io { what, source }
    };
    let mut child = Command::new(exe)
        .args(cyclictest_args(s))
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(io("starting cyclictest"))?;
    let expected = Duration::from_nanos(s.period_ns.saturating_mul(s.cycles));
    let limit = expected * 3 + Duration::from_secs(30);
    let mut stdout = child.stdout.take().expect("piped stdout");
    let reader = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = std::io::Read::read_to_string(&mut stdout, &mut s);
        s
    });
    let start = Instant::now();
    let status = loop {
        if let Some(st) = child.try_wait().map_err(io("waiting for cyclictest"))? {
            break st;
        }
        if start.elapsed() > limit {
            let _ = child.kill();
            let _ = child.wait();
            return Err(ReportError::Cyclictest(format!(
                "still running after {limit:?}; killed"
            )));
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let out = reader.join().unwrap_or_default();
    let mut err = String::new();
    if let Some(mut e) = child.stderr.take() {
        let _ = std::io::Read::read_to_string(&mut e, &mut err);
    }
    if !status.success() {
        return Err(ReportError::Cyclictest(format!(
            "exited with {status}: {}",
            err.trim()
        )));
    }
    let h = parse_cyclictest_verbose(&out);
    if h.is_empty() {
        return Err(ReportError::Cyclictest(format!(
            "no per-cycle values in its output: {}",
            err.trim()
        )));
    }
    Ok(h)
}

fn host_line() -> String {
    let read = |p: &str| std::fs::read_to_string(p).unwrap_or_default();
    let release = read("/proc/sys/kernel/osrelease");
    let version = read("/proc/sys/kernel/version");
    let rt = read("/sys/kernel/realtime").trim() == "1"
        || supervisor::host_check::is_preempt_rt(version.trim());
    format!(
        "host: Linux {} {} ({}), {} CPUs",
        release.trim(),
        version.trim(),
        if rt { "PREEMPT_RT" } else { "not PREEMPT_RT" },
        std::thread::available_parallelism().map_or(0, |n| n.get())
    )
}

/// The loop's results of several rounds pooled into one.
pub fn pool(rounds: &[LoopResult]) -> Option<LoopResult> {
    let mut it = rounds.iter();
    let mut all = it.next()?.clone();
    for r in it {
        // same bounds (same settings), so the add cannot fail
        let _ = all.lateness.add(&r.lateness);
        all.saturated += r.saturated;
        all.overruns += r.overruns;
        all.missed_periods += r.missed_periods;
    }
    Some(all)
}

/// Per-round ratios fieldctl / cyclictest of one percentile: (min, median, max).
pub fn ratio_spread(
    ours: &[LoopResult],
    cyc: &[Histogram<u64>],
    q: f64,
) -> Option<(f64, f64, f64)> {
    let mut v: Vec<f64> = ours
        .iter()
        .zip(cyc)
        .map(|(o, c)| {
            o.lateness.value_at_quantile(q) as f64 / (c.value_at_quantile(q) as f64).max(1.0)
        })
        .collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    Some((v[0], v[v.len() / 2], v[v.len() - 1]))
}

/// Side-by-side report text (`s.cycles` = the pooled cycles per side).
pub fn report(
    s: Settings,
    ours: &LoopResult,
    cyc: Option<&Histogram<u64>>,
    cyc_note: &str,
) -> String {
    use std::fmt::Write as _;
    let mut t = String::new();
    let _ = writeln!(
        t,
        "latency report: period {} us ({:.3} Hz), {} cycles, {}, {}",
        s.period_ns / 1000,
        1e9 / s.period_ns as f64,
        s.cycles,
        s.prio
            .map_or("SCHED_OTHER".to_string(), |p| format!("SCHED_FIFO {p}")),
        s.cpu.map_or("unpinned".to_string(), |c| format!("CPU {c}"))
    );
    let _ = writeln!(t, "{}", host_line());
    let _ = writeln!(t, "wake-up lateness (woke - deadline):");
    let p_ours = Percentiles::of(&ours.lateness);
    let mut rows = vec![("fieldctl loop", p_ours)];
    if let Some(c) = cyc {
        rows.push(("cyclictest", Percentiles::of(c)));
    }
    t.push_str(&summary::table(&rows));
    let _ = writeln!(
        t,
        "fieldctl loop: overruns {}, missed periods {}, clamped values {}",
        ours.overruns, ours.missed_periods, ours.saturated
    );
    if let Some(c) = cyc {
        let pc = Percentiles::of(c);
        let r = |a: u64, b: u64| summary::ratio(a as f64, b as f64);
        let _ = writeln!(
            t,
            "ratio fieldctl / cyclictest: p50 {}, p99 {}, p99.9 {} (target <= 1.1), p99.99 {}, max {}",
            r(p_ours.p50_ns, pc.p50_ns),
            r(p_ours.p99_ns, pc.p99_ns),
            r(p_ours.p999_ns, pc.p999_ns),
            r(p_ours.p9999_ns, pc.p9999_ns),
            r(p_ours.max_ns, pc.max_ns)
        );
        let _ = writeln!(t, "cyclictest {}", cyclictest_args(s).join(" "));
    } else {
        let _ = writeln!(t, "cyclictest: {cyc_note}");
    }
    for n in &ours.notes {
        let _ = writeln!(t, "note: {n}");
    }
    t
}

/// The whole command: validate, alternate the loop and cyclictest in rounds, print,
/// save files.
pub fn run(a: &LatencyReportArgs) -> Result<String, ReportError> {
    let s = Settings::from_args(a)?;
    if !(1..=1000).contains(&a.rounds) || u64::from(a.rounds) > s.cycles {
        return Err(ReportError::Rounds {
            rounds: a.rounds,
            cycles: s.cycles,
        });
    }
    let (with_cyc, note) = if a.no_cyclictest {
        (false, "skipped (--no-cyclictest)".to_string())
    } else if !cyclictest_available(&a.cyclictest) {
        (
            false,
            format!(
                "{} not found (Debian: apt install rt-tests)",
                a.cyclictest.display()
            ),
        )
    } else {
        (true, String::new())
    };
    let mut ours_rounds = Vec::new();
    let mut cyc_rounds = Vec::new();
    for k in 0..a.rounds {
        let sk = s.round(k, a.rounds);
        // the order flips every round: neither always runs after the other
        if with_cyc && k % 2 == 1 {
            cyc_rounds.push(run_cyclictest(&a.cyclictest, sk)?);
        }
        ours_rounds.push(run_loop(sk)?);
        if with_cyc && k % 2 == 0 {
            cyc_rounds.push(run_cyclictest(&a.cyclictest, sk)?);
        }
    }
    let ours = pool(&ours_rounds).ok_or(ReportError::LoopPanicked)?;
    let cyc = cyc_rounds.first().cloned().map(|mut all| {
        for c in &cyc_rounds[1..] {
            let _ = all.add(c);
        }
        all
    });
    let mut text = report(s, &ours, cyc.as_ref(), &note);
    {
        use std::fmt::Write as _;
        let _ = writeln!(
            text,
            "rounds: {} alternating (order flips each round), {} cycles per side in all",
            a.rounds, s.cycles
        );
        if with_cyc {
            for (name, q) in [("p99", 0.99), ("p99.9", 0.999)] {
                if let Some((lo, mid, hi)) = ratio_spread(&ours_rounds, &cyc_rounds, q) {
                    let _ = writeln!(
                        text,
                        "ratio {name} per round: min {lo:.2}, median {mid:.2}, max {hi:.2}"
                    );
                }
            }
        }
    }
    let write = |p: &Path, body: String| {
        std::fs::write(p, body).map_err(|source| ReportError::Io {
            what: format!("writing {}", p.display()),
            source,
        })
    };
    if let Some(p) = &a.hgrm {
        write(
            p,
            summary::hgrm("fieldctl loop wake-up lateness", &ours.lateness),
        )?;
        if let Some(c) = &cyc {
            let stem = p
                .file_stem()
                .map_or("latency".into(), |s| s.to_string_lossy());
            let cp = p.with_file_name(format!("{stem}.cyclictest.hgrm"));
            write(&cp, summary::hgrm("cyclictest latency", c))?;
        }
    }
    if let Some(p) = &a.svg {
        let mut series = vec![("fieldctl loop", &ours.lateness)];
        if let Some(c) = &cyc {
            series.push(("cyclictest", c));
        }
        let title = format!(
            "wake-up lateness, period {} us, {} cycles",
            s.period_ns / 1000,
            s.cycles
        );
        write(p, summary::svg(&title, &series))?;
    }
    Ok(text)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(rate: f64, duration: f64) -> LatencyReportArgs {
        LatencyReportArgs {
            rate,
            duration,
            prio: None,
            cpu: None,
            hgrm: None,
            svg: None,
            no_cyclictest: true,
            cyclictest: "cyclictest".into(),
            rounds: 10,
        }
    }

    #[test]
    fn rounds_split_the_cycles_and_pool_back() {
        let s = Settings::from_args(&args(1000.0, 1.003)).unwrap();
        assert_eq!(s.cycles, 1003);
        let per: Vec<u64> = (0..10).map(|k| s.round(k, 10).cycles).collect();
        assert_eq!(per.iter().sum::<u64>(), 1003);
        assert_eq!((per[0], per[2], per[3], per[9]), (101, 101, 100, 100));
        let mk = |v: u64, n: u64| {
            let mut h = Histogram::<u64>::new_with_bounds(1, 1_000_000_000, 3).unwrap();
            for _ in 0..n {
                h.record(v).unwrap();
            }
            LoopResult {
                lateness: h,
                saturated: 1,
                overruns: 2,
                missed_periods: 0,
                notes: vec![],
            }
        };
        let all = pool(&[mk(1000, 10), mk(5000, 30)]).unwrap();
        assert_eq!(all.lateness.len(), 40);
        assert_eq!((all.saturated, all.overruns), (2, 4));
        // per-round ratios: 2.0 and 0.5 -> spread (0.5, 2.0, 2.0)
        let cyc: Vec<Histogram<u64>> = [500u64, 10_000]
            .iter()
            .map(|&v| {
                let mut h = Histogram::<u64>::new_with_bounds(1, 1_000_000_000, 3).unwrap();
                h.record(v).unwrap();
                h
            })
            .collect();
        let (lo, _, hi) = ratio_spread(&[mk(1000, 1), mk(5000, 1)], &cyc, 0.99).unwrap();
        assert!(
            (lo - 0.5).abs() < 0.01 && (hi - 2.0).abs() < 0.01,
            "{lo} {hi}"
        );
    }

    #[test]
    fn settings_are_validated() {
        let s = Settings::from_args(&args(1000.0, 2.0)).unwrap();
        assert_eq!((s.period_ns, s.cycles), (1_000_000, 2000));
        assert_eq!(
            Settings::from_args(&args(400.0, 1.0)).unwrap().period_ns,
            2_500_000
        );
        // 3 kHz is 333.33 us: not a whole microsecond, cyclictest could not match it.
        assert!(matches!(
            Settings::from_args(&args(3000.0, 1.0)),
            Err(ReportError::Rate { .. })
        ));
        for bad in [0.0, -5.0, f64::NAN, 20_000.0, 0.05] {
            assert!(matches!(
                Settings::from_args(&args(bad, 1.0)),
                Err(ReportError::Rate { .. })
            ));
        }
        assert!(matches!(
            Settings::from_args(&args(1000.0, 0.0)),
            Err(ReportError::Duration { .. })
        ));
    }

    #[test]
    fn cyclictest_verbose_output_is_parsed() {
        let out = "Using 1 cpus.\n# /dev/cpu_dma_latency set to 0us\nThread 0 Interval: 1000\n       0:       0:   61186\n       0:       1:12620970\n       0:       2:   46001\ngarbage: x: 1\n";
        let h = parse_cyclictest_verbose(out);
        assert_eq!(h.len(), 3);
        assert!(h.max() >= 12_600_000);
        assert!(h.min() <= 46_001 && h.min() >= 45_900);
    }

    #[test]
    fn cyclictest_args_match_the_settings() {
        let s = Settings {
            period_ns: 500_000,
            cycles: 100,
            prio: Some(80),
            cpu: Some(1),
        };
        let a = cyclictest_args(s).join(" ");
        assert!(a.contains("-i 500 -l 100"), "{a}");
        assert!(a.contains("--policy=fifo -p 80"), "{a}");
        assert!(a.ends_with("-a 1"), "{a}");
        let s = Settings {
            prio: None,
            cpu: None,
            ..s
        };
        assert!(cyclictest_args(s).join(" ").contains("--policy=other"));
    }
}
