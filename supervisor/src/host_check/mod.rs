//! `fieldctl check-host`: what matters for real time on the target PC.
//!
//! Each check reads one thing the kernel loop depends on (PREEMPT_RT, the rtprio and
//! memlock limits, the CPU frequency governor, isolated CPUs, the iceoryx2 root
//! directory, systemd-logind's `RemoveIPC`, the clock discipline) and says `ok`, `warn`
//! or `fail`, with how to fix a warning. Every file is read below a filesystem root (normally `/`), so the parsers and
//! the checks run in tests against sample trees; the resource limits come from
//! `getrlimit(2)` for this process, or from `/proc/<pid>/limits` of a running service.
//!
//! The clock check reads the live kernel (`adjtimex(2)`, read only) and, when installed,
//! `chronyc -c tracking`; the latency budget is counted from the GNSS measurement epoch,
//! so a clock error that is large against the budget is a `fail`. It is the only check
//! that can fail; a file that cannot be read is itself a finding, not an error.

use std::fmt;
use std::fs;
use std::path::{Path, PathBuf};

mod clock;
mod ipc;
mod kernel;
mod limits;

pub use clock::*;
pub use ipc::*;
pub use kernel::*;
pub use limits::*;

/// Verdict of one check.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Status {
    Ok,
    Warn,
    /// Refused: the stack must not run on this host as it is.
    Fail,
}

impl fmt::Display for Status {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.pad(match self {
            Status::Ok => "ok",
            Status::Warn => "warn",
            Status::Fail => "fail",
        })
    }
}

/// One line of the report.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Finding {
    /// Short name of the check, e.g. `preempt-rt`.
    pub check: &'static str,
    pub status: Status,
    /// What was found.
    pub detail: String,
    /// How to fix it (present for every warning and failure).
    pub fix: Option<String>,
}

impl Finding {
    fn ok(check: &'static str, detail: impl Into<String>) -> Self {
        Finding {
            check,
            status: Status::Ok,
            detail: detail.into(),
            fix: None,
        }
    }

    fn warn(check: &'static str, detail: impl Into<String>, fix: impl Into<String>) -> Self {
        Finding {
            check,
            status: Status::Warn,
            detail: detail.into(),
            fix: Some(fix.into()),
        }
    }
}

/// What to check against.
#[derive(Debug, Clone)]
pub struct Options {
    /// Filesystem root under which `/proc`, `/sys` and `/etc` are read (normally `/`).
    pub root: PathBuf,
    /// SCHED_FIFO priority the kernel loop asks for.
    pub rt_priority: u32,
    /// Lowest acceptable `RLIMIT_MEMLOCK` in bytes (for `mlockall` of the kernel and the
    /// iceoryx2 segments it maps).
    pub memlock_min_bytes: u64,
    /// CPUs the kernel loop is pinned to; each should be isolated.
    pub kernel_cpus: Vec<usize>,
    /// Read the limits of this running process (`/proc/<pid>/limits`, e.g. the
    /// supervisor service) instead of this process's own `getrlimit`.
    pub pid: Option<u32>,
    /// Check the live clock discipline against these limits (`None`: not checked, e.g.
    /// when inspecting a mounted image).
    pub clock: Option<ClockLimits>,
}

impl Default for Options {
    fn default() -> Self {
        Options {
            root: PathBuf::from("/"),
            rt_priority: 80,
            memlock_min_bytes: 256 * 1024 * 1024,
            kernel_cpus: Vec::new(),
            pid: None,
            clock: None,
        }
    }
}

pub(super) fn under(root: &Path, abs: &str) -> PathBuf {
    root.join(abs.trim_start_matches('/'))
}

/// Run every check.
pub fn run(opts: &Options) -> Vec<Finding> {
    let root = opts.root.as_path();
    let (limits, cap_eff, who) = match opts.pid {
        Some(pid) => {
            let l = fs::read_to_string(under(root, &format!("/proc/{pid}/limits")))
                .map(|c| parse_proc_limits(&c))
                .unwrap_or_default();
            let cap = fs::read_to_string(under(root, &format!("/proc/{pid}/status")))
                .ok()
                .and_then(|c| parse_cap_eff(&c));
            (l, cap, format!("pid {pid}"))
        }
        None => {
            let l = ProcLimits {
                rtprio: own_limit(libc::RLIMIT_RTPRIO),
                memlock: own_limit(libc::RLIMIT_MEMLOCK),
            };
            let cap = fs::read_to_string(under(root, "/proc/self/status"))
                .ok()
                .and_then(|c| parse_cap_eff(&c));
            (l, cap, "this shell".to_string())
        }
    };
    let mut rt = evaluate_rtprio(limits.rtprio, cap_eff, opts.rt_priority);
    rt.detail = format!("{} [{who}]", rt.detail);
    let mut ml = evaluate_memlock(limits.memlock, cap_eff, opts.memlock_min_bytes);
    ml.detail = format!("{} [{who}]", ml.detail);
    let mut out = vec![
        check_preempt_rt(root),
        rt,
        ml,
        check_governor(root),
        check_isolated(root, &opts.kernel_cpus),
        check_iceoryx2_root(root),
        check_remove_ipc(root),
    ];
    if let Some(lim) = &opts.clock {
        out.extend(check_clock(lim));
    }
    out
}

/// The report as text: one line per check, a `fix:` line under each warning or failure.
pub fn render(findings: &[Finding]) -> String {
    let mut s = String::new();
    for f in findings {
        s.push_str(&format!("{:<4}  {:<14} {}\n", f.status, f.check, f.detail));
        if let Some(fix) = &f.fix {
            s.push_str(&format!("{:<20} fix: {fix}\n", ""));
        }
    }
    let count = |st| findings.iter().filter(|f| f.status == st).count();
    s.push_str(&format!(
        "{} ok, {} warn, {} fail\n",
        count(Status::Ok),
        count(Status::Warn),
        count(Status::Fail)
    ));
    s
}

/// Command-line arguments of `fieldctl check-host`.
#[derive(Debug, Clone, clap::Args)]
pub struct CheckHostArgs {
    /// SCHED_FIFO priority the kernel loop will ask for.
    #[arg(long, default_value_t = 80)]
    pub rt_priority: u32,
    /// CPUs the kernel loop is pinned to (comma-separated); each should be isolated.
    #[arg(long, value_delimiter = ',')]
    pub cpu: Vec<usize>,
    /// Check the limits of this running process (e.g. the fieldctl service's main PID)
    /// instead of this shell's.
    #[arg(long)]
    pub pid: Option<u32>,
    /// Lowest acceptable locked-memory limit in MiB.
    #[arg(long, default_value_t = 256)]
    pub memlock_mib: u64,
    /// Exit with status 1 when any check warns (a failed check always exits 1).
    #[arg(long)]
    pub strict: bool,
    /// Filesystem root to inspect (for checking a mounted target image; the live clock
    /// is then not checked).
    #[arg(long, default_value = "/")]
    pub root: PathBuf,
    /// Latency budget (ms) the clock error is judged against.
    #[arg(long, default_value_t = DEFAULT_BUDGET_MS, conflicts_with = "stack")]
    pub budget_ms: f64,
    /// Take the budget from this stack file's `[budget] total_ms`.
    #[arg(long)]
    pub stack: Option<PathBuf>,
}

/// Run the checks, print the report, return the process exit status: 1 when a check
/// failed, or warned under `--strict`; an unreadable `--stack` file is an error.
pub fn cli(args: &CheckHostArgs) -> anyhow::Result<i32> {
    use anyhow::Context as _;
    let budget_ms = match &args.stack {
        Some(p) => {
            let cfg = crate::config::StackConfig::load(p)
                .with_context(|| format!("stack file {}", p.display()))?;
            cfg.budget.total.as_secs_f64() * 1e3
        }
        None => args.budget_ms,
    };
    if !(budget_ms.is_finite() && budget_ms > 0.0) {
        anyhow::bail!("--budget-ms {budget_ms}: must be > 0");
    }
    let live = args.root == Path::new("/");
    let opts = Options {
        root: args.root.clone(),
        rt_priority: args.rt_priority,
        memlock_min_bytes: args.memlock_mib.saturating_mul(1 << 20),
        kernel_cpus: args.cpu.clone(),
        pid: args.pid,
        clock: live.then(|| ClockLimits::for_budget(budget_ms)),
    };
    let findings = run(&opts);
    print!("{}", render(&findings));
    std::io::Write::flush(&mut std::io::stdout())?;
    Ok(exit_status(&findings, args.strict))
}

/// 1 when a check failed, or warned under `strict`; else 0.
pub fn exit_status(findings: &[Finding], strict: bool) -> i32 {
    let worst = findings
        .iter()
        .map(|f| f.status)
        .max()
        .unwrap_or(Status::Ok);
    i32::from(worst == Status::Fail || (strict && worst == Status::Warn))
}

#[cfg(test)]
mod tests;
