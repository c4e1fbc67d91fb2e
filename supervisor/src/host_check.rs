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

/// A soft/hard resource limit; `None` is `RLIM_INFINITY` ("unlimited").
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limit {
    pub soft: Option<u64>,
    pub hard: Option<u64>,
}

/// The two limits that matter here, from `/proc/<pid>/limits`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ProcLimits {
    pub rtprio: Option<Limit>,
    pub memlock: Option<Limit>,
}

/// `CAP_IPC_LOCK`: lifts RLIMIT_MEMLOCK.
pub const CAP_IPC_LOCK: u32 = 14;
/// `CAP_SYS_NICE`: lifts RLIMIT_RTPRIO.
pub const CAP_SYS_NICE: u32 = 23;

// ---------------------------------------------------------------------------------------
// Parsers (pure, unit-tested on sample file contents)
// ---------------------------------------------------------------------------------------

/// Whether a kernel version string (`uname -v`, `/proc/sys/kernel/version`) names a
/// fully preemptible kernel. `PREEMPT_DYNAMIC` and plain `PREEMPT` are not RT.
pub fn is_preempt_rt(version: &str) -> bool {
    version
        .split(|c: char| c.is_whitespace())
        .any(|w| w == "PREEMPT_RT" || w == "PREEMPT-RT")
        || version.contains("PREEMPT RT")
}

/// `/sys/kernel/realtime` holds `1` on a PREEMPT_RT kernel (the file is absent
/// otherwise).
pub fn parse_realtime_flag(contents: &str) -> Option<bool> {
    match contents.trim() {
        "1" => Some(true),
        "0" => Some(false),
        _ => None,
    }
}

/// Error in a kernel CPU list such as `2-3,6`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CpuListError {
    #[error("bad CPU number {0:?} in CPU list")]
    BadNumber(String),
    #[error("bad CPU range {0:?} (start after end)")]
    BadRange(String),
}

/// Parse the kernel's CPU list format (`/sys/devices/system/cpu/isolated`, `isolcpus=`):
/// comma-separated CPUs and inclusive ranges, optionally with a `:used/group` stride.
/// An empty list is valid and means none.
pub fn parse_cpu_list(contents: &str) -> Result<Vec<usize>, CpuListError> {
    let mut cpus = Vec::new();
    for part in contents
        .trim()
        .split(',')
        .map(str::trim)
        .filter(|p| !p.is_empty())
    {
        let (range, stride) = match part.split_once(':') {
            Some((r, s)) => (r, Some(s)),
            None => (part, None),
        };
        let num = |s: &str| {
            s.trim()
                .parse::<usize>()
                .map_err(|_| CpuListError::BadNumber(part.to_string()))
        };
        let (lo, hi) = match range.split_once('-') {
            Some((a, b)) => (num(a)?, num(b)?),
            None => {
                let c = num(range)?;
                (c, c)
            }
        };
        if lo > hi {
            return Err(CpuListError::BadRange(part.to_string()));
        }
        let (used, group) = match stride {
            None => (1, 1),
            Some(s) => {
                let (u, g) = s
                    .split_once('/')
                    .ok_or_else(|| CpuListError::BadNumber(part.to_string()))?;
                let (u, g) = (num(u)?, num(g)?);
                if u == 0 || g == 0 || u > g {
                    return Err(CpuListError::BadRange(part.to_string()));
                }
                (u, g)
            }
        };
        let mut c = lo;
        while c <= hi {
            for k in 0..used {
                if c + k <= hi {
                    cpus.push(c + k);
                }
            }
            c += group;
        }
    }
    cpus.sort_unstable();
    cpus.dedup();
    Ok(cpus)
}

fn parse_limit_value(s: &str) -> Option<Option<u64>> {
    if s == "unlimited" {
        Some(None)
    } else {
        s.parse::<u64>().ok().map(Some)
    }
}

/// Parse `/proc/<pid>/limits` for the realtime-priority and locked-memory rows.
pub fn parse_proc_limits(contents: &str) -> ProcLimits {
    let mut out = ProcLimits::default();
    for line in contents.lines() {
        let (slot, rest) = if let Some(rest) = line.strip_prefix("Max realtime priority") {
            (&mut out.rtprio, rest)
        } else if let Some(rest) = line.strip_prefix("Max locked memory") {
            (&mut out.memlock, rest)
        } else {
            continue;
        };
        let mut fields = rest.split_whitespace();
        let soft = fields.next().and_then(parse_limit_value);
        let hard = fields.next().and_then(parse_limit_value);
        if let (Some(soft), Some(hard)) = (soft, hard) {
            *slot = Some(Limit { soft, hard });
        }
    }
    out
}

/// The effective capability set (`CapEff:` in `/proc/<pid>/status`).
pub fn parse_cap_eff(status: &str) -> Option<u64> {
    status
        .lines()
        .find_map(|l| l.strip_prefix("CapEff:"))
        .and_then(|v| u64::from_str_radix(v.trim(), 16).ok())
}

fn parse_bool(v: &str) -> Option<bool> {
    match v.trim().to_ascii_lowercase().as_str() {
        "1" | "yes" | "y" | "true" | "t" | "on" => Some(true),
        "0" | "no" | "n" | "false" | "f" | "off" => Some(false),
        _ => None,
    }
}

/// The last `RemoveIPC=` assignment in the `[Login]` section of one logind.conf file.
pub fn parse_remove_ipc(contents: &str) -> Option<bool> {
    let mut in_login = false;
    let mut value = None;
    for line in contents.lines() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') || line.starts_with(';') {
            continue;
        }
        if line.starts_with('[') {
            in_login = line == "[Login]";
            continue;
        }
        if !in_login {
            continue;
        }
        if let Some((k, v)) = line.split_once('=')
            && k.trim() == "RemoveIPC"
            && let Some(b) = parse_bool(v)
        {
            value = Some(b);
        }
    }
    value
}

/// Where `RemoveIPC` was decided.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RemoveIpc {
    pub enabled: bool,
    /// The file of the deciding assignment, or `None` for systemd's built-in default.
    pub source: Option<PathBuf>,
}

/// logind's effective `RemoveIPC`: the main file, then the drop-ins ordered by file name
/// (a drop-in in a higher-priority directory masks one of the same name), last wins.
/// systemd's default is `yes`.
pub fn effective_remove_ipc(root: &Path) -> RemoveIpc {
    let main_etc = root.join("etc/systemd/logind.conf");
    let main_usr = root.join("usr/lib/systemd/logind.conf");
    let mut files: Vec<PathBuf> = Vec::new();
    if main_etc.is_file() {
        files.push(main_etc);
    } else if main_usr.is_file() {
        files.push(main_usr);
    }
    // lowest priority first; a later directory masks an earlier one's same-named file
    let dirs = [
        "usr/lib/systemd/logind.conf.d",
        "usr/local/lib/systemd/logind.conf.d",
        "run/systemd/logind.conf.d",
        "etc/systemd/logind.conf.d",
    ];
    let mut dropins: std::collections::BTreeMap<String, PathBuf> = Default::default();
    for d in dirs {
        let Ok(rd) = fs::read_dir(root.join(d)) else {
            continue;
        };
        for e in rd.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if name.ends_with(".conf") {
                dropins.insert(name, e.path());
            }
        }
    }
    files.extend(dropins.into_values());
    let mut out = RemoveIpc {
        enabled: true,
        source: None,
    };
    for f in files {
        if let Ok(c) = fs::read_to_string(&f)
            && let Some(v) = parse_remove_ipc(&c)
        {
            out = RemoveIpc {
                enabled: v,
                source: Some(f),
            };
        }
    }
    out
}

/// `root-path` from the `[global]` table of an iceoryx2.toml.
pub fn parse_iceoryx2_root_path(contents: &str) -> Option<String> {
    let v: toml::Table = contents.parse().ok()?;
    v.get("global")?
        .get("root-path")?
        .as_str()
        .map(str::to_string)
}

/// iceoryx2's compiled-in root path on Linux.
pub const ICEORYX2_DEFAULT_ROOT: &str = "/tmp/iceoryx2/";

// ---------------------------------------------------------------------------------------
// Checks
// ---------------------------------------------------------------------------------------

fn under(root: &Path, abs: &str) -> PathBuf {
    root.join(abs.trim_start_matches('/'))
}

fn fmt_limit(v: Option<u64>) -> String {
    v.map_or_else(|| "unlimited".to_string(), |v| v.to_string())
}

fn fmt_bytes(v: Option<u64>) -> String {
    match v {
        None => "unlimited".to_string(),
        Some(b) if b >= 1 << 20 => format!("{} MiB", b >> 20),
        Some(b) => format!("{} KiB", b >> 10),
    }
}

/// PREEMPT_RT from the version string and `/sys/kernel/realtime`.
pub fn check_preempt_rt(root: &Path) -> Finding {
    const FIX: &str = "install a PREEMPT_RT kernel (Debian: apt install linux-image-rt-amd64), \
                       reboot into it; see docs/deployment.md";
    let version = fs::read_to_string(under(root, "/proc/sys/kernel/version")).unwrap_or_default();
    let flag = fs::read_to_string(under(root, "/sys/kernel/realtime"))
        .ok()
        .and_then(|c| parse_realtime_flag(&c));
    let v = version.trim();
    match (is_preempt_rt(v), flag) {
        (_, Some(true)) => Finding::ok("preempt-rt", format!("PREEMPT_RT kernel ({v})")),
        (true, _) => Finding::ok("preempt-rt", format!("PREEMPT_RT in version ({v})")),
        (false, _) => Finding::warn(
            "preempt-rt",
            format!("not a PREEMPT_RT kernel ({v}); wake-up latency tails are unbounded"),
            FIX,
        ),
    }
}

fn has_cap(cap_eff: Option<u64>, cap: u32) -> bool {
    cap_eff.is_some_and(|c| c & (1 << cap) != 0)
}

/// The permitted SCHED_FIFO priority against the one asked for.
pub fn evaluate_rtprio(limit: Option<Limit>, cap_eff: Option<u64>, wanted: u32) -> Finding {
    const FIX: &str = "run as the fieldctl service (LimitRTPRIO=90 in fieldctl.service), or add \
                       '@fieldctl - rtprio 90' to /etc/security/limits.d/fieldctl.conf";
    if has_cap(cap_eff, CAP_SYS_NICE) {
        return Finding::ok(
            "rtprio",
            "CAP_SYS_NICE held: any SCHED_FIFO priority is permitted",
        );
    }
    match limit {
        None => Finding::warn("rtprio", "RLIMIT_RTPRIO unknown", FIX),
        Some(l) => {
            let soft_ok = l.soft.is_none_or(|s| s >= u64::from(wanted));
            let hard_ok = l.hard.is_none_or(|h| h >= u64::from(wanted));
            let detail = format!(
                "RLIMIT_RTPRIO soft {} hard {}, kernel asks for {wanted}",
                fmt_limit(l.soft),
                fmt_limit(l.hard)
            );
            if soft_ok {
                Finding::ok("rtprio", detail)
            } else if hard_ok {
                Finding::warn(
                    "rtprio",
                    detail + " (hard limit allows it; raise the soft limit)",
                    FIX,
                )
            } else {
                Finding::warn("rtprio", detail, FIX)
            }
        }
    }
}

/// The locked-memory limit for `mlockall`.
pub fn evaluate_memlock(limit: Option<Limit>, cap_eff: Option<u64>, min_bytes: u64) -> Finding {
    const FIX: &str = "run as the fieldctl service (LimitMEMLOCK=infinity in fieldctl.service), \
                       or add '@fieldctl - memlock unlimited' to /etc/security/limits.d/fieldctl.conf";
    if has_cap(cap_eff, CAP_IPC_LOCK) {
        return Finding::ok("memlock", "CAP_IPC_LOCK held: mlockall is not limited");
    }
    match limit {
        None => Finding::warn("memlock", "RLIMIT_MEMLOCK unknown", FIX),
        Some(l) => {
            let detail = format!(
                "RLIMIT_MEMLOCK soft {} hard {}, need at least {}",
                fmt_bytes(l.soft),
                fmt_bytes(l.hard),
                fmt_bytes(Some(min_bytes))
            );
            if l.soft.is_none_or(|s| s >= min_bytes) {
                Finding::ok("memlock", detail)
            } else {
                Finding::warn("memlock", detail, FIX)
            }
        }
    }
}

fn own_limit(resource: libc::__rlimit_resource_t) -> Option<Limit> {
    let mut rl = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: getrlimit writes one rlimit struct we own.
    if unsafe { libc::getrlimit(resource, &mut rl) } != 0 {
        return None;
    }
    let conv = |v: libc::rlim_t| {
        if v == libc::RLIM_INFINITY {
            None
        } else {
            Some(v)
        }
    };
    Some(Limit {
        soft: conv(rl.rlim_cur),
        hard: conv(rl.rlim_max),
    })
}

/// CPU frequency governors: every CPU should run `performance`.
pub fn check_governor(root: &Path) -> Finding {
    const FIX: &str = "set the governor to performance: \
                       'echo performance | tee /sys/devices/system/cpu/cpu*/cpufreq/scaling_governor' \
                       (persist with cpufrequtils GOVERNOR=performance or the kernel option \
                       cpufreq.default_governor=performance), and disable deep C-states in the BIOS";
    let cpu_dir = under(root, "/sys/devices/system/cpu");
    let mut governors: Vec<(String, String)> = Vec::new();
    if let Ok(rd) = fs::read_dir(&cpu_dir) {
        for e in rd.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            let is_cpu = name
                .strip_prefix("cpu")
                .is_some_and(|n| !n.is_empty() && n.bytes().all(|b| b.is_ascii_digit()));
            if !is_cpu {
                continue;
            }
            if let Ok(g) = fs::read_to_string(e.path().join("cpufreq/scaling_governor")) {
                governors.push((name, g.trim().to_string()));
            }
        }
    }
    governors.sort();
    if governors.is_empty() {
        return Finding::ok(
            "cpu-governor",
            "no cpufreq interface (fixed frequency, or a VM); check BIOS power settings",
        );
    }
    let slow: Vec<String> = governors
        .iter()
        .filter(|(_, g)| g != "performance")
        .map(|(c, g)| format!("{c}={g}"))
        .collect();
    if slow.is_empty() {
        Finding::ok(
            "cpu-governor",
            format!("performance on all {} CPUs", governors.len()),
        )
    } else {
        Finding::warn(
            "cpu-governor",
            format!("not performance: {}", slow.join(" ")),
            FIX,
        )
    }
}

/// Isolated CPUs, and whether the kernel loop's CPUs are among them.
pub fn check_isolated(root: &Path, kernel_cpus: &[usize]) -> Finding {
    const FIX: &str = "isolate a CPU for the kernel loop: add 'isolcpus=managed_irq,domain,N \
                       nohz_full=N rcu_nocbs=N irqaffinity=<others>' to GRUB_CMDLINE_LINUX, \
                       update-grub, reboot, and set CPUAffinity/rt.cpu accordingly";
    let path = under(root, "/sys/devices/system/cpu/isolated");
    let contents = match fs::read_to_string(&path) {
        Ok(c) => c,
        Err(e) => {
            return Finding::warn(
                "isolated-cpus",
                format!("cannot read {}: {e}", path.display()),
                FIX,
            );
        }
    };
    let isolated = match parse_cpu_list(&contents) {
        Ok(v) => v,
        Err(e) => return Finding::warn("isolated-cpus", e.to_string(), FIX),
    };
    if isolated.is_empty() {
        return Finding::warn("isolated-cpus", "no isolated CPUs", FIX);
    }
    let shown = contents.trim();
    let outside: Vec<String> = kernel_cpus
        .iter()
        .filter(|c| !isolated.contains(c))
        .map(|c| c.to_string())
        .collect();
    if outside.is_empty() {
        Finding::ok("isolated-cpus", format!("isolated: {shown}"))
    } else {
        Finding::warn(
            "isolated-cpus",
            format!(
                "isolated: {shown}, but the kernel loop is pinned to {}",
                outside.join(",")
            ),
            "pin the kernel loop (rt.cpu in the kernel config) to an isolated CPU",
        )
    }
}

/// The iceoryx2 root directory: configured path, existence and permissions.
pub fn check_iceoryx2_root(root: &Path) -> Finding {
    use std::os::unix::fs::MetadataExt;
    let cfg_path = under(root, "/etc/iceoryx2/iceoryx2.toml");
    let configured = fs::read_to_string(&cfg_path)
        .ok()
        .and_then(|c| parse_iceoryx2_root_path(&c));
    let from = if configured.is_some() {
        "/etc/iceoryx2/iceoryx2.toml"
    } else {
        "default"
    };
    let dir_abs = configured.unwrap_or_else(|| ICEORYX2_DEFAULT_ROOT.to_string());
    let dir = under(root, &dir_abs);
    const FIX_MISSING: &str = "create it for the service: 'install -d -o fieldctl -g fieldctl \
                               -m 0770 DIR' (deploy/tmpfiles.d/fieldctl.conf does this at boot)";
    match fs::metadata(&dir) {
        Err(_) => {
            let parent = dir
                .parent()
                .map(Path::to_path_buf)
                .unwrap_or_else(|| root.to_path_buf());
            if writable(&parent) {
                Finding::ok(
                    "iceoryx2-root",
                    format!("{dir_abs} ({from}) absent; iceoryx2 will create it"),
                )
            } else {
                Finding::warn(
                    "iceoryx2-root",
                    format!("{dir_abs} ({from}) absent and its parent is not writable"),
                    FIX_MISSING.replace("DIR", &dir_abs),
                )
            }
        }
        Ok(m) if !m.is_dir() => Finding::warn(
            "iceoryx2-root",
            format!("{dir_abs} ({from}) is not a directory"),
            format!(
                "remove it; iceoryx2 needs a directory there. {}",
                FIX_MISSING.replace("DIR", &dir_abs)
            ),
        ),
        Ok(m) => {
            let mode = m.mode() & 0o7777;
            let detail = format!(
                "{dir_abs} ({from}) mode {mode:04o} uid {} gid {}",
                m.uid(),
                m.gid()
            );
            if !writable(&dir) {
                Finding::warn(
                    "iceoryx2-root",
                    detail + ": not writable by this user",
                    format!(
                        "make it belong to the service group: 'chgrp -R fieldctl {dir_abs} && \
                         chmod -R g+rwX {dir_abs}', or run as the fieldctl user"
                    ),
                )
            } else if mode & 0o002 != 0 && mode & 0o1000 == 0 {
                Finding::warn(
                    "iceoryx2-root",
                    detail + ": world-writable without the sticky bit",
                    format!("'chmod 0770 {dir_abs}' and give it to the fieldctl group"),
                )
            } else {
                Finding::ok("iceoryx2-root", detail)
            }
        }
    }
}

fn writable(p: &Path) -> bool {
    use std::os::unix::ffi::OsStrExt;
    let Ok(c) = std::ffi::CString::new(p.as_os_str().as_bytes()) else {
        return false;
    };
    // SAFETY: access() reads a NUL-terminated path we own.
    unsafe { libc::access(c.as_ptr(), libc::W_OK | libc::X_OK) == 0 }
}

/// systemd-logind's `RemoveIPC`: with `yes`, logging out removes a regular user's
/// shared memory, which would pull the iceoryx2 segments from under a running stack.
pub fn check_remove_ipc(root: &Path) -> Finding {
    let r = effective_remove_ipc(root);
    let src = r
        .source
        .as_ref()
        .map(|p| {
            let rel = p.strip_prefix(root).unwrap_or(p);
            format!("/{}", rel.display())
        })
        .unwrap_or_else(|| "systemd default".to_string());
    if r.enabled {
        Finding::warn(
            "remove-ipc",
            format!("logind RemoveIPC=yes ({src}); safe only if fieldctl runs as a system user"),
            "install deploy/logind.conf.d/fieldctl.conf as /etc/systemd/logind.conf.d/fieldctl.conf \
             ([Login] RemoveIPC=no), 'systemctl restart systemd-logind', and run the stack as \
             the fieldctl system user",
        )
    } else {
        Finding::ok("remove-ipc", format!("logind RemoveIPC=no ({src})"))
    }
}

// ---------------------------------------------------------------------------------------
// Clock discipline: the latency budget is counted from the receiver's measurement epoch,
// so CLOCK_REALTIME must agree with GNSS time (docs/deployment.md, "Clock discipline").
// ---------------------------------------------------------------------------------------

/// `adjtimex(2)` return values (the clock state) and `status` bits, from
/// `<linux/timex.h>` (kernel ABI; the same on every architecture).
pub mod timex {
    pub const TIME_OK: i32 = 0;
    pub const TIME_INS: i32 = 1;
    pub const TIME_DEL: i32 = 2;
    pub const TIME_OOP: i32 = 3;
    pub const TIME_WAIT: i32 = 4;
    pub const TIME_ERROR: i32 = 5;

    pub const STA_PLL: i32 = 0x0001;
    pub const STA_PPSFREQ: i32 = 0x0002;
    pub const STA_PPSTIME: i32 = 0x0004;
    pub const STA_FLL: i32 = 0x0008;
    pub const STA_INS: i32 = 0x0010;
    pub const STA_DEL: i32 = 0x0020;
    pub const STA_UNSYNC: i32 = 0x0040;
    pub const STA_FREQHOLD: i32 = 0x0080;
    pub const STA_PPSSIGNAL: i32 = 0x0100;
    pub const STA_PPSJITTER: i32 = 0x0200;
    pub const STA_PPSWANDER: i32 = 0x0400;
    pub const STA_PPSERROR: i32 = 0x0800;
    pub const STA_CLOCKERR: i32 = 0x1000;
    pub const STA_NANO: i32 = 0x2000;

    /// The PPS-related bits, by name.
    pub const PPS_BITS: [(i32, &str); 6] = [
        (STA_PPSSIGNAL, "PPSSIGNAL"),
        (STA_PPSFREQ, "PPSFREQ"),
        (STA_PPSTIME, "PPSTIME"),
        (STA_PPSJITTER, "PPSJITTER"),
        (STA_PPSWANDER, "PPSWANDER"),
        (STA_PPSERROR, "PPSERROR"),
    ];
}

/// The kernel's NTP state, as `adjtimex(2)` with `modes = 0` (read only) reports it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KernelClock {
    /// Return value of `adjtimex`: `TIME_OK` .. `TIME_ERROR`.
    pub state: i32,
    /// `timex.status` bits (`STA_*`).
    pub status: i32,
    /// Phase offset still to be corrected, ns (µs in the struct unless `STA_NANO`).
    pub offset_ns: i64,
    /// Maximum error bound set by the time daemon and grown by the kernel (500 ppm), µs.
    pub maxerror_us: i64,
    /// Estimated error, µs.
    pub esterror_us: i64,
    /// Frequency correction, ppm.
    pub freq_ppm: f64,
    /// PPS jitter, ns (kernel PPS discipline only).
    pub pps_jitter_ns: i64,
    /// PPS calibration intervals / errors / jitter limit exceeded / stability exceeded.
    pub pps_counts: [i64; 4],
}

impl KernelClock {
    /// From a `timex` filled by `adjtimex(2)` and its return value.
    // `c_long` is `i64` here but `i32` on 32-bit targets
    #[allow(clippy::useless_conversion)]
    pub fn from_timex(state: libc::c_int, tx: &libc::timex) -> Self {
        let nano = tx.status & timex::STA_NANO != 0;
        let to_ns = |v: i64| if nano { v } else { v.saturating_mul(1000) };
        KernelClock {
            state,
            status: tx.status,
            offset_ns: to_ns(i64::from(tx.offset)),
            maxerror_us: i64::from(tx.maxerror),
            esterror_us: i64::from(tx.esterror),
            freq_ppm: tx.freq as f64 / 65536.0,
            pps_jitter_ns: to_ns(i64::from(tx.jitter)),
            pps_counts: [
                i64::from(tx.calcnt),
                i64::from(tx.errcnt),
                i64::from(tx.jitcnt),
                i64::from(tx.stbcnt),
            ],
        }
    }

    /// The kernel says the clock is not synchronised.
    pub fn unsynchronised(&self) -> bool {
        self.status & timex::STA_UNSYNC != 0
    }

    /// Error bound of CLOCK_REALTIME, ms: the maximum error plus the offset still to be
    /// slewed.
    pub fn error_ms(&self) -> f64 {
        self.maxerror_us as f64 / 1e3 + (self.offset_ns as f64 / 1e6).abs()
    }

    /// A leap second is announced (`STA_INS`/`STA_DEL`) or being inserted.
    pub fn leap(&self) -> Option<&'static str> {
        match self.state {
            timex::TIME_OOP => return Some("leap second in progress"),
            timex::TIME_WAIT => return Some("leap second just occurred"),
            _ => {}
        }
        if self.status & timex::STA_INS != 0 {
            Some("leap second insertion pending at the end of the UTC day")
        } else if self.status & timex::STA_DEL != 0 {
            Some("leap second deletion pending at the end of the UTC day")
        } else {
            None
        }
    }
}

/// Read the kernel's NTP state (`adjtimex` with `modes = 0`: changes nothing, needs no
/// privilege).
pub fn read_kernel_clock() -> Result<KernelClock, String> {
    // SAFETY: an all-zero timex is a valid value (modes = 0: read only).
    let mut tx: libc::timex = unsafe { std::mem::zeroed() };
    // SAFETY: adjtimex fills the one timex struct we own.
    let state = unsafe { libc::adjtimex(&mut tx) };
    if state < 0 {
        return Err(format!("adjtimex: {}", std::io::Error::last_os_error()));
    }
    Ok(KernelClock::from_timex(state, &tx))
}

/// Clock error limits against the latency budget.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClockLimits {
    /// Sensor-epoch-to-drive-ack budget, ms.
    pub budget_ms: f64,
    /// Above this the clock check warns, ms.
    pub warn_ms: f64,
    /// Above this the clock check fails, ms.
    pub fail_ms: f64,
}

/// Default budget, ms (`[budget] total_ms`).
pub const DEFAULT_BUDGET_MS: f64 = 440.0;

impl ClockLimits {
    /// `warn` above budget / 44 (10 ms of 440 ms, 2.3 %), `fail` above budget / 10
    /// (44 ms of 440 ms).
    pub fn for_budget(budget_ms: f64) -> Self {
        ClockLimits {
            budget_ms,
            warn_ms: budget_ms / 44.0,
            fail_ms: budget_ms / 10.0,
        }
    }

    fn describe(&self) -> String {
        format!(
            "warn > {:.1} ms, fail > {:.1} ms of the {:.0} ms budget",
            self.warn_ms, self.fail_ms, self.budget_ms
        )
    }

    fn grade(&self, error_ms: f64) -> Status {
        if !error_ms.is_finite() || error_ms > self.fail_ms {
            Status::Fail
        } else if error_ms > self.warn_ms {
            Status::Warn
        } else {
            Status::Ok
        }
    }
}

const CLOCK_FIX: &str = "discipline the clock to the RTK receiver: chrony with the receiver's NMEA \
                         and PPS as refclocks (deploy/etc/chrony/conf.d/fieldctl-gnss.conf, \
                         docs/deployment.md 'Clock discipline'); a receiver without usable time \
                         needs [clock] source = \"arrival\" in its rtk-bridge config";

fn fmt_ms(ms: f64) -> String {
    if ms.abs() < 1.0 {
        format!("{:.3} ms", ms)
    } else {
        format!("{:.1} ms", ms)
    }
}

/// The kernel's clock state against the limits: `fail` when unsynchronised or the error
/// bound is above `fail_ms`, `warn` above `warn_ms`, on `TIME_ERROR` (e.g. a PPS
/// discipline without its signal) and on a pending leap second.
pub fn evaluate_kernel_clock(k: &KernelClock, lim: &ClockLimits) -> Finding {
    const CHECK: &str = "clock-sync";
    let mut parts = Vec::new();
    parts.push(if k.unsynchronised() {
        "NOT synchronised (STA_UNSYNC)".to_string()
    } else {
        "synchronised".to_string()
    });
    parts.push(format!(
        "max error {}, est. error {}, offset {}, freq {:+.3} ppm",
        fmt_ms(k.maxerror_us as f64 / 1e3),
        fmt_ms(k.esterror_us as f64 / 1e3),
        fmt_ms(k.offset_ns as f64 / 1e6),
        k.freq_ppm
    ));
    let pps: Vec<&str> = timex::PPS_BITS
        .iter()
        .filter(|(b, _)| k.status & b != 0)
        .map(|(_, n)| *n)
        .collect();
    if !pps.is_empty() || k.pps_counts.iter().any(|&c| c != 0) {
        let bits = if pps.is_empty() {
            "no PPS bits".to_string()
        } else {
            pps.join("|")
        };
        parts.push(format!(
            "kernel PPS: {bits}, jitter {}, cal/err/jit/stb {}/{}/{}/{}",
            fmt_ms(k.pps_jitter_ns as f64 / 1e6),
            k.pps_counts[0],
            k.pps_counts[1],
            k.pps_counts[2],
            k.pps_counts[3]
        ));
    }
    let mut status = if k.unsynchronised() {
        Status::Fail
    } else {
        lim.grade(k.error_ms())
    };
    if k.state == timex::TIME_ERROR && !k.unsynchronised() {
        parts.push("clock state TIME_ERROR".to_string());
        status = status.max(Status::Warn);
    }
    if let Some(l) = k.leap() {
        parts.push(l.to_string());
        status = status.max(Status::Warn);
    }
    parts.push(lim.describe());
    let detail = parts.join("; ");
    match status {
        Status::Ok => Finding::ok(CHECK, detail),
        s => Finding {
            check: CHECK,
            status: s,
            detail,
            fix: Some(CLOCK_FIX.to_string()),
        },
    }
}

/// Leap status of `chronyc tracking`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ChronyLeap {
    Normal,
    InsertSecond,
    DeleteSecond,
    NotSynchronised,
    Other(String),
}

impl ChronyLeap {
    fn parse(s: &str) -> Self {
        match s.trim().to_ascii_lowercase().as_str() {
            "normal" => ChronyLeap::Normal,
            "insert second" => ChronyLeap::InsertSecond,
            "delete second" => ChronyLeap::DeleteSecond,
            "not synchronised" | "not synchronized" | "unsynchronised" | "unsynchronized" => {
                ChronyLeap::NotSynchronised
            }
            _ => ChronyLeap::Other(s.trim().to_string()),
        }
    }
}

/// One `chronyc -c tracking` line (seconds and ppm as chrony prints them).
#[derive(Debug, Clone, PartialEq)]
pub struct ChronyTracking {
    pub ref_id: u32,
    /// Reference name or address (`NMEA`, `PPS`, `192.0.2.1`); may be empty.
    pub name: String,
    pub stratum: u32,
    /// Time of the last measurement, s since the Unix epoch.
    pub ref_time_s: f64,
    /// Current offset of the system clock (chrony's sign: positive = slow), s.
    pub system_offset_s: f64,
    pub last_offset_s: f64,
    pub rms_offset_s: f64,
    pub freq_ppm: f64,
    pub residual_freq_ppm: f64,
    pub skew_ppm: f64,
    pub root_delay_s: f64,
    pub root_dispersion_s: f64,
    pub update_interval_s: f64,
    pub leap: ChronyLeap,
}

impl ChronyTracking {
    /// |system time offset| + RMS offset, ms.
    pub fn error_ms(&self) -> f64 {
        (self.system_offset_s.abs() + self.rms_offset_s.abs()) * 1e3
    }
}

/// Parse the CSV of `chronyc -c tracking`: RefID (hex), name/IP, stratum, ref time
/// (epoch s), system time offset, last offset, RMS offset (s), frequency, residual
/// frequency, skew (ppm), root delay, root dispersion, update interval (s), leap status.
/// The first non-empty line counts; a name containing commas is tolerated (the other 13
/// fields are taken from both ends).
pub fn parse_chrony_tracking(csv: &str) -> Result<ChronyTracking, String> {
    let line = csv
        .lines()
        .map(str::trim)
        .find(|l| !l.is_empty())
        .ok_or("empty output")?;
    let f: Vec<&str> = line.split(',').map(str::trim).collect();
    if f.len() < 14 {
        return Err(format!(
            "{} fields, expected 14 in {line:?} (chronyc -c tracking)",
            f.len()
        ));
    }
    let n = f.len();
    let tail = &f[n - 12..];
    let num = |i: usize, what: &str| -> Result<f64, String> {
        tail[i]
            .parse::<f64>()
            .map_err(|_| format!("bad {what} {:?} in {line:?}", tail[i]))
    };
    Ok(ChronyTracking {
        ref_id: u32::from_str_radix(f[0], 16)
            .map_err(|_| format!("bad reference ID {:?} in {line:?}", f[0]))?,
        name: f[1..n - 12].join(","),
        stratum: tail[0]
            .parse()
            .map_err(|_| format!("bad stratum {:?} in {line:?}", tail[0]))?,
        ref_time_s: num(1, "reference time")?,
        system_offset_s: num(2, "system time offset")?,
        last_offset_s: num(3, "last offset")?,
        rms_offset_s: num(4, "RMS offset")?,
        freq_ppm: num(5, "frequency")?,
        residual_freq_ppm: num(6, "residual frequency")?,
        skew_ppm: num(7, "skew")?,
        root_delay_s: num(8, "root delay")?,
        root_dispersion_s: num(9, "root dispersion")?,
        update_interval_s: num(10, "update interval")?,
        leap: ChronyLeap::parse(tail[11]),
    })
}

/// chrony's tracking against the limits: `fail` / `warn` when |offset| + RMS offset is
/// above the limits, `warn` when chronyd is not synchronised or a leap second is pending.
pub fn evaluate_chrony(t: &ChronyTracking, lim: &ClockLimits) -> Finding {
    const CHECK: &str = "chrony";
    let name = if t.name.is_empty() {
        format!("{:08X}", t.ref_id)
    } else {
        t.name.clone()
    };
    let mut detail = format!(
        "reference {name} stratum {}, system offset {}, RMS offset {}, root delay {}, \
         root dispersion {}, leap {}",
        t.stratum,
        fmt_ms(t.system_offset_s * 1e3),
        fmt_ms(t.rms_offset_s * 1e3),
        fmt_ms(t.root_delay_s * 1e3),
        fmt_ms(t.root_dispersion_s * 1e3),
        match &t.leap {
            ChronyLeap::Normal => "normal",
            ChronyLeap::InsertSecond => "insert second pending",
            ChronyLeap::DeleteSecond => "delete second pending",
            ChronyLeap::NotSynchronised => "not synchronised",
            ChronyLeap::Other(s) => s.as_str(),
        }
    );
    let status = match t.leap {
        ChronyLeap::NotSynchronised => Status::Warn,
        ChronyLeap::InsertSecond | ChronyLeap::DeleteSecond | ChronyLeap::Other(_) => {
            lim.grade(t.error_ms()).max(Status::Warn)
        }
        ChronyLeap::Normal => lim.grade(t.error_ms()),
    };
    if t.stratum > 1 && t.leap != ChronyLeap::NotSynchronised {
        detail.push_str(" (a network server, not a local GNSS refclock)");
    }
    detail.push_str(&format!(
        "; |offset| + RMS {}; {}",
        fmt_ms(t.error_ms()),
        lim.describe()
    ));
    match status {
        Status::Ok => Finding::ok(CHECK, detail),
        s => Finding {
            check: CHECK,
            status: s,
            detail,
            fix: Some(CLOCK_FIX.to_string()),
        },
    }
}

/// How long `chronyc` may take before it is killed.
pub const CHRONYC_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(2);

/// `program` found in a `PATH`-style list of directories.
pub fn find_in_path(program: &str, path: &std::ffi::OsStr) -> Option<PathBuf> {
    use std::os::unix::fs::PermissionsExt;
    std::env::split_paths(path)
        .map(|d| d.join(program))
        .find(|p| fs::metadata(p).is_ok_and(|m| m.is_file() && m.permissions().mode() & 0o111 != 0))
}

/// Run `<chronyc> -n -c tracking`, killed after `timeout`; returns its stdout.
pub fn run_chronyc(chronyc: &Path, timeout: std::time::Duration) -> Result<String, String> {
    use std::process::{Command, Stdio};
    let spawn = || {
        Command::new(chronyc)
            .args(["-n", "-c", "tracking"])
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
    };
    // a just-written executable can be busy while another thread forks (ETXTBSY)
    let mut child = {
        let mut tries = 0;
        loop {
            match spawn() {
                Err(e) if e.raw_os_error() == Some(libc::ETXTBSY) && tries < 20 => {
                    tries += 1;
                    std::thread::sleep(std::time::Duration::from_millis(10));
                }
                r => break r.map_err(|e| format!("cannot run {}: {e}", chronyc.display()))?,
            }
        }
    };
    let start = std::time::Instant::now();
    loop {
        match child.try_wait() {
            Ok(Some(_)) => break,
            Ok(None) if start.elapsed() >= timeout => {
                let _ = child.kill();
                let _ = child.wait();
                return Err(format!(
                    "{} did not answer within {:.1} s (killed)",
                    chronyc.display(),
                    timeout.as_secs_f64()
                ));
            }
            Ok(None) => std::thread::sleep(std::time::Duration::from_millis(20)),
            Err(e) => return Err(format!("waiting for {}: {e}", chronyc.display())),
        }
    }
    let out = child
        .wait_with_output()
        .map_err(|e| format!("reading {}: {e}", chronyc.display()))?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        let err = err
            .lines()
            .map(str::trim)
            .find(|l| !l.is_empty())
            .unwrap_or("");
        return Err(format!(
            "{} failed ({}): {err}",
            chronyc.display(),
            out.status
        ));
    }
    Ok(String::from_utf8_lossy(&out.stdout).into_owned())
}

/// The `chrony` finding: absent is fine (the kernel state is the verdict), a chronyc
/// that fails or hangs is a warning.
pub fn check_chrony(chronyc: Option<&Path>, lim: &ClockLimits) -> Finding {
    const CHECK: &str = "chrony";
    let Some(chronyc) = chronyc else {
        return Finding::ok(
            CHECK,
            "chronyc not on PATH: no chrony tracking (the kernel state above is the verdict)",
        );
    };
    match run_chronyc(chronyc, CHRONYC_TIMEOUT).and_then(|o| parse_chrony_tracking(&o)) {
        Ok(t) => evaluate_chrony(&t, lim),
        Err(e) => Finding::warn(
            CHECK,
            e,
            "start chronyd ('systemctl enable --now chrony') and check 'chronyc tracking'",
        ),
    }
}

/// Both clock findings for this host.
pub fn check_clock(lim: &ClockLimits) -> Vec<Finding> {
    let kernel = match read_kernel_clock() {
        Ok(k) => evaluate_kernel_clock(&k, lim),
        Err(e) => Finding::warn("clock-sync", e, CLOCK_FIX),
    };
    let path = std::env::var_os("PATH").unwrap_or_default();
    let chronyc = find_in_path("chronyc", &path);
    vec![kernel, check_chrony(chronyc.as_deref(), lim)]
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
mod tests {
    use super::*;

    const LIMITS_DEFAULT: &str = "\
Limit                     Soft Limit           Hard Limit           Units     
Max cpu time              unlimited            unlimited            seconds   
Max locked memory         8388608              8388608              bytes     
Max nice priority         0                    0                    
Max realtime priority     0                    0                    
Max realtime timeout      unlimited            unlimited            us        
";

    const LIMITS_SERVICE: &str = "\
Limit                     Soft Limit           Hard Limit           Units     
Max locked memory         unlimited            unlimited            bytes     
Max realtime priority     90                   90                   
";

    #[test]
    fn preempt_rt_version_strings() {
        assert!(is_preempt_rt(
            "#1 SMP PREEMPT_RT Debian 6.1.158-1 (2025-11-09)"
        ));
        assert!(is_preempt_rt(
            "#1 SMP PREEMPT RT Fri Jan 1 00:00:00 UTC 2021"
        ));
        assert!(!is_preempt_rt(
            "#1 SMP PREEMPT_DYNAMIC Debian 6.1.158-1 (2025-11-09)"
        ));
        assert!(!is_preempt_rt("#1 SMP PREEMPT Debian 6.1.158-1"));
        assert!(!is_preempt_rt(""));
        assert_eq!(parse_realtime_flag("1\n"), Some(true));
        assert_eq!(parse_realtime_flag("0"), Some(false));
        assert_eq!(parse_realtime_flag("yes"), None);
    }

    #[test]
    fn cpu_lists() {
        assert_eq!(parse_cpu_list("\n"), Ok(vec![]));
        assert_eq!(parse_cpu_list("3\n"), Ok(vec![3]));
        assert_eq!(parse_cpu_list("2-3,6"), Ok(vec![2, 3, 6]));
        assert_eq!(parse_cpu_list("0-7:2/4"), Ok(vec![0, 1, 4, 5]));
        assert_eq!(parse_cpu_list("5,1-2,2"), Ok(vec![1, 2, 5]));
        assert!(matches!(
            parse_cpu_list("3-1"),
            Err(CpuListError::BadRange(_))
        ));
        assert!(matches!(
            parse_cpu_list("a"),
            Err(CpuListError::BadNumber(_))
        ));
        assert!(matches!(
            parse_cpu_list("0-7:3/2"),
            Err(CpuListError::BadRange(_))
        ));
    }

    #[test]
    fn proc_limits_rows() {
        let d = parse_proc_limits(LIMITS_DEFAULT);
        assert_eq!(
            d.rtprio,
            Some(Limit {
                soft: Some(0),
                hard: Some(0)
            })
        );
        assert_eq!(
            d.memlock,
            Some(Limit {
                soft: Some(8 << 20),
                hard: Some(8 << 20)
            })
        );
        let s = parse_proc_limits(LIMITS_SERVICE);
        assert_eq!(
            s.rtprio,
            Some(Limit {
                soft: Some(90),
                hard: Some(90)
            })
        );
        assert_eq!(
            s.memlock,
            Some(Limit {
                soft: None,
                hard: None
            })
        );
        assert_eq!(parse_proc_limits("garbage"), ProcLimits::default());
    }

    #[test]
    fn cap_eff_bits() {
        let st = "Name:\tx\nCapInh:\t0000000000000000\nCapEff:\t0000000000800000\n";
        let c = parse_cap_eff(st);
        assert_eq!(c, Some(1 << CAP_SYS_NICE));
        assert!(has_cap(c, CAP_SYS_NICE));
        assert!(!has_cap(c, CAP_IPC_LOCK));
        assert_eq!(parse_cap_eff("Name: x\n"), None);
    }

    #[test]
    fn rtprio_evaluation() {
        let zero = Some(Limit {
            soft: Some(0),
            hard: Some(0),
        });
        assert_eq!(evaluate_rtprio(zero, Some(0), 80).status, Status::Warn);
        assert!(evaluate_rtprio(zero, Some(0), 80).fix.is_some());
        let ninety = Some(Limit {
            soft: Some(90),
            hard: Some(90),
        });
        assert_eq!(evaluate_rtprio(ninety, Some(0), 80).status, Status::Ok);
        assert_eq!(evaluate_rtprio(ninety, Some(0), 95).status, Status::Warn);
        let soft_low = Some(Limit {
            soft: Some(0),
            hard: Some(99),
        });
        let f = evaluate_rtprio(soft_low, Some(0), 80);
        assert_eq!(f.status, Status::Warn);
        assert!(f.detail.contains("soft limit"), "{}", f.detail);
        // CAP_SYS_NICE overrides a zero limit
        assert_eq!(
            evaluate_rtprio(zero, Some(1 << CAP_SYS_NICE), 80).status,
            Status::Ok
        );
        // but CAP_IPC_LOCK does not
        assert_eq!(
            evaluate_rtprio(zero, Some(1 << CAP_IPC_LOCK), 80).status,
            Status::Warn
        );
    }

    #[test]
    fn memlock_evaluation() {
        let eight = Some(Limit {
            soft: Some(8 << 20),
            hard: Some(8 << 20),
        });
        assert_eq!(
            evaluate_memlock(eight, Some(0), 256 << 20).status,
            Status::Warn
        );
        assert_eq!(evaluate_memlock(eight, Some(0), 4 << 20).status, Status::Ok);
        let inf = Some(Limit {
            soft: None,
            hard: None,
        });
        assert_eq!(evaluate_memlock(inf, Some(0), 256 << 20).status, Status::Ok);
        assert_eq!(
            evaluate_memlock(eight, Some(1 << CAP_IPC_LOCK), 256 << 20).status,
            Status::Ok
        );
        assert_eq!(
            evaluate_memlock(eight, Some(1 << CAP_SYS_NICE), 256 << 20).status,
            Status::Warn
        );
    }

    #[test]
    fn remove_ipc_file_parsing() {
        let debian_default = "[Login]\n#NAutoVTs=6\n#RemoveIPC=yes\n";
        assert_eq!(parse_remove_ipc(debian_default), None);
        assert_eq!(parse_remove_ipc("[Login]\nRemoveIPC=no\n"), Some(false));
        assert_eq!(
            parse_remove_ipc("[Login]\nRemoveIPC = yes\nRemoveIPC=false\n"),
            Some(false)
        );
        // a key outside [Login] does not count
        assert_eq!(parse_remove_ipc("[Other]\nRemoveIPC=no\n"), None);
        assert_eq!(parse_remove_ipc("[Login]\nRemoveIPC=maybe\n"), None);
    }

    fn write(root: &Path, rel: &str, contents: &str) {
        let p = root.join(rel);
        fs::create_dir_all(p.parent().unwrap()).unwrap();
        fs::write(p, contents).unwrap();
    }

    #[test]
    fn remove_ipc_dropin_order() {
        let t = tempfile::tempdir().unwrap();
        let r = t.path();
        // default: yes
        assert_eq!(
            effective_remove_ipc(r),
            RemoveIpc {
                enabled: true,
                source: None
            }
        );
        assert_eq!(check_remove_ipc(r).status, Status::Warn);
        write(r, "etc/systemd/logind.conf", "[Login]\n#RemoveIPC=yes\n");
        write(
            r,
            "usr/lib/systemd/logind.conf.d/50-vendor.conf",
            "[Login]\nRemoveIPC=no\n",
        );
        assert!(!effective_remove_ipc(r).enabled);
        // a later file name wins
        write(
            r,
            "etc/systemd/logind.conf.d/90-site.conf",
            "[Login]\nRemoveIPC=yes\n",
        );
        assert!(effective_remove_ipc(r).enabled);
        // a same-named file in /etc masks the vendor's
        write(
            r,
            "etc/systemd/logind.conf.d/50-vendor.conf",
            "[Login]\nRemoveIPC=yes\n",
        );
        write(r, "etc/systemd/logind.conf.d/90-site.conf", "[Login]\n");
        let e = effective_remove_ipc(r);
        assert!(e.enabled);
        assert!(
            e.source
                .unwrap()
                .ends_with("etc/systemd/logind.conf.d/50-vendor.conf")
        );
        write(
            r,
            "etc/systemd/logind.conf.d/fieldctl.conf",
            "[Login]\nRemoveIPC=no\n",
        );
        let f = check_remove_ipc(r);
        assert_eq!(f.status, Status::Ok);
        assert!(
            f.detail
                .contains("/etc/systemd/logind.conf.d/fieldctl.conf"),
            "{}",
            f.detail
        );
    }

    #[test]
    fn preempt_rt_check_on_trees() {
        let t = tempfile::tempdir().unwrap();
        let r = t.path();
        write(
            r,
            "proc/sys/kernel/version",
            "#1 SMP PREEMPT_DYNAMIC Debian 6.1.158-1\n",
        );
        assert_eq!(check_preempt_rt(r).status, Status::Warn);
        write(r, "sys/kernel/realtime", "1\n");
        assert_eq!(check_preempt_rt(r).status, Status::Ok);
    }

    #[test]
    fn governor_and_isolation_on_trees() {
        let t = tempfile::tempdir().unwrap();
        let r = t.path();
        let cpu = "sys/devices/system/cpu";
        // no cpufreq at all: fixed frequency or VM
        fs::create_dir_all(r.join(cpu).join("cpu0")).unwrap();
        assert_eq!(check_governor(r).status, Status::Ok);
        write(
            r,
            &format!("{cpu}/cpu0/cpufreq/scaling_governor"),
            "performance\n",
        );
        write(
            r,
            &format!("{cpu}/cpu1/cpufreq/scaling_governor"),
            "powersave\n",
        );
        write(
            r,
            &format!("{cpu}/cpufreq/policy0/scaling_governor"),
            "powersave\n",
        );
        let g = check_governor(r);
        assert_eq!(g.status, Status::Warn);
        assert_eq!(g.detail, "not performance: cpu1=powersave");
        write(
            r,
            &format!("{cpu}/cpu1/cpufreq/scaling_governor"),
            "performance\n",
        );
        assert_eq!(check_governor(r).status, Status::Ok);

        assert_eq!(check_isolated(r, &[]).status, Status::Warn); // file absent
        write(r, &format!("{cpu}/isolated"), "\n");
        assert_eq!(check_isolated(r, &[]).status, Status::Warn);
        write(r, &format!("{cpu}/isolated"), "2-3\n");
        assert_eq!(check_isolated(r, &[3]).status, Status::Ok);
        let w = check_isolated(r, &[1, 3]);
        assert_eq!(w.status, Status::Warn);
        assert!(w.detail.ends_with("pinned to 1"), "{}", w.detail);
    }

    #[test]
    fn iceoryx2_root_on_trees() {
        use std::os::unix::fs::PermissionsExt;
        let t = tempfile::tempdir().unwrap();
        let r = t.path();
        fs::create_dir_all(r.join("tmp")).unwrap();
        let f = check_iceoryx2_root(r);
        assert_eq!(f.status, Status::Ok);
        assert!(
            f.detail.contains("/tmp/iceoryx2/ (default) absent"),
            "{}",
            f.detail
        );

        assert_eq!(
            parse_iceoryx2_root_path("[global]\nroot-path = '/run/iox2/'\nprefix = 'iox2_'\n"),
            Some("/run/iox2/".to_string())
        );
        assert_eq!(parse_iceoryx2_root_path("[defaults]\n"), None);
        assert_eq!(parse_iceoryx2_root_path("not toml ["), None);

        write(
            r,
            "etc/iceoryx2/iceoryx2.toml",
            "[global]\nroot-path = '/run/iox2/'\n",
        );
        fs::create_dir_all(r.join("run/iox2")).unwrap();
        fs::set_permissions(r.join("run/iox2"), fs::Permissions::from_mode(0o777)).unwrap();
        let f = check_iceoryx2_root(r);
        assert_eq!(f.status, Status::Warn);
        assert!(
            f.detail
                .contains("/run/iox2/ (/etc/iceoryx2/iceoryx2.toml) mode 0777"),
            "{}",
            f.detail
        );
        fs::set_permissions(r.join("run/iox2"), fs::Permissions::from_mode(0o1777)).unwrap();
        assert_eq!(check_iceoryx2_root(r).status, Status::Ok);
        fs::set_permissions(r.join("run/iox2"), fs::Permissions::from_mode(0o770)).unwrap();
        assert_eq!(check_iceoryx2_root(r).status, Status::Ok);

        write(
            r,
            "etc/iceoryx2/iceoryx2.toml",
            "[global]\nroot-path = '/run/file'\n",
        );
        write(r, "run/file", "");
        assert_eq!(check_iceoryx2_root(r).status, Status::Warn);
    }

    #[test]
    fn run_with_pid_reads_its_limits_and_renders() {
        let t = tempfile::tempdir().unwrap();
        let r = t.path();
        write(r, "proc/4242/limits", LIMITS_SERVICE);
        write(r, "proc/4242/status", "CapEff:\t0000000000000000\n");
        let opts = Options {
            root: r.to_path_buf(),
            pid: Some(4242),
            ..Options::default()
        };
        let f = run(&opts);
        assert_eq!(f.len(), 7);
        let rt = f.iter().find(|f| f.check == "rtprio").unwrap();
        assert_eq!(rt.status, Status::Ok, "{rt:?}");
        assert!(rt.detail.contains("soft 90 hard 90") && rt.detail.contains("pid 4242"));
        let ml = f.iter().find(|f| f.check == "memlock").unwrap();
        assert_eq!(ml.status, Status::Ok);
        write(r, "proc/4242/limits", LIMITS_DEFAULT);
        let f = run(&opts);
        let text = render(&f);
        assert!(text.contains("warn  rtprio"), "{text}");
        assert!(text.contains("fix: run as the fieldctl service"), "{text}");
        let warns = f.iter().filter(|f| f.status == Status::Warn).count();
        assert!(text.ends_with(&format!("{} ok, {warns} warn, 0 fail\n", 7 - warns)));
        assert_eq!(exit_status(&f, false), 0);
        assert_eq!(exit_status(&f, true), i32::from(warns > 0));
    }

    fn synced() -> KernelClock {
        KernelClock {
            state: timex::TIME_OK,
            status: timex::STA_PLL | timex::STA_NANO,
            offset_ns: -12_000,
            maxerror_us: 1_500,
            esterror_us: 20,
            freq_ppm: -6.25,
            pps_jitter_ns: 0,
            pps_counts: [0; 4],
        }
    }

    #[test]
    fn clock_limits_follow_the_budget() {
        let l = ClockLimits::for_budget(440.0);
        assert!((l.warn_ms - 10.0).abs() < 1e-9 && (l.fail_ms - 44.0).abs() < 1e-9);
        assert_eq!(l.grade(0.5), Status::Ok);
        assert_eq!(l.grade(10.0), Status::Ok);
        assert_eq!(l.grade(10.1), Status::Warn);
        assert_eq!(l.grade(44.1), Status::Fail);
        assert_eq!(l.grade(f64::NAN), Status::Fail);
        let k5 = ClockLimits::for_budget(88.0);
        assert_eq!(k5.grade(8.9), Status::Fail);
    }

    #[test]
    fn kernel_clock_synced_is_ok_with_thresholds_shown() {
        let lim = ClockLimits::for_budget(440.0);
        let f = evaluate_kernel_clock(&synced(), &lim);
        assert_eq!(f.status, Status::Ok, "{f:?}");
        assert_eq!(f.check, "clock-sync");
        assert!(
            f.detail.starts_with("synchronised; max error 1.5 ms"),
            "{}",
            f.detail
        );
        assert!(f.detail.contains("offset -0.012 ms"), "{}", f.detail);
        assert!(
            f.detail
                .ends_with("warn > 10.0 ms, fail > 44.0 ms of the 440 ms budget"),
            "{}",
            f.detail
        );
        assert!(!f.detail.contains("PPS"), "{}", f.detail);
        assert!(f.fix.is_none());
    }

    #[test]
    fn kernel_clock_unsynced_fails() {
        let lim = ClockLimits::for_budget(440.0);
        // what a host without a time daemon reports: 16 s max error, TIME_ERROR
        let k = KernelClock {
            state: timex::TIME_ERROR,
            status: timex::STA_UNSYNC,
            maxerror_us: 16_000_000,
            esterror_us: 16_000_000,
            ..synced()
        };
        let f = evaluate_kernel_clock(&k, &lim);
        assert_eq!(f.status, Status::Fail);
        assert!(
            f.detail.starts_with("NOT synchronised (STA_UNSYNC)"),
            "{}",
            f.detail
        );
        assert!(f.fix.as_deref().unwrap().contains("chrony"));
        // unsynchronised fails even with a small (stale) error figure
        let k = KernelClock {
            status: timex::STA_UNSYNC,
            ..synced()
        };
        assert_eq!(evaluate_kernel_clock(&k, &lim).status, Status::Fail);
    }

    #[test]
    fn kernel_clock_large_error_warns_then_fails() {
        let lim = ClockLimits::for_budget(440.0);
        let warn = KernelClock {
            maxerror_us: 12_000,
            ..synced()
        };
        assert_eq!(evaluate_kernel_clock(&warn, &lim).status, Status::Warn);
        let fail = KernelClock {
            maxerror_us: 45_000,
            ..synced()
        };
        assert_eq!(evaluate_kernel_clock(&fail, &lim).status, Status::Fail);
        // the offset still to be slewed counts on top of the max error
        let off = KernelClock {
            maxerror_us: 8_000,
            offset_ns: -3_000_000,
            ..synced()
        };
        assert_eq!(evaluate_kernel_clock(&off, &lim).status, Status::Warn);
        // a tighter budget (K = 5: 88 ms) tightens the limits
        let tight = ClockLimits::for_budget(88.0);
        assert_eq!(evaluate_kernel_clock(&synced(), &tight).status, Status::Ok);
        let f = evaluate_kernel_clock(&warn, &tight);
        assert_eq!(f.status, Status::Fail);
        assert!(
            f.detail.contains("fail > 8.8 ms of the 88 ms budget"),
            "{}",
            f.detail
        );
    }

    #[test]
    fn kernel_clock_pps_and_leap() {
        let lim = ClockLimits::for_budget(440.0);
        let pps = KernelClock {
            status: timex::STA_PLL
                | timex::STA_PPSFREQ
                | timex::STA_PPSTIME
                | timex::STA_PPSSIGNAL
                | timex::STA_NANO,
            maxerror_us: 30,
            esterror_us: 1,
            pps_jitter_ns: 850,
            pps_counts: [12, 0, 1, 0],
            ..synced()
        };
        let f = evaluate_kernel_clock(&pps, &lim);
        assert_eq!(f.status, Status::Ok, "{f:?}");
        assert!(
            f.detail.contains(
                "kernel PPS: PPSSIGNAL|PPSFREQ|PPSTIME, jitter 0.001 ms, cal/err/jit/stb 12/0/1/0"
            ),
            "{}",
            f.detail
        );
        // PPS discipline asked for but the signal is gone: TIME_ERROR
        let lost = KernelClock {
            state: timex::TIME_ERROR,
            status: timex::STA_PLL | timex::STA_PPSTIME | timex::STA_NANO,
            ..pps
        };
        let f = evaluate_kernel_clock(&lost, &lim);
        assert_eq!(f.status, Status::Warn);
        assert!(f.detail.contains("TIME_ERROR"), "{}", f.detail);
        // a leap second announced
        let leap = KernelClock {
            state: timex::TIME_INS,
            status: timex::STA_PLL | timex::STA_INS,
            ..synced()
        };
        let f = evaluate_kernel_clock(&leap, &lim);
        assert_eq!(f.status, Status::Warn);
        assert!(
            f.detail.contains("leap second insertion pending"),
            "{}",
            f.detail
        );
        let oop = KernelClock {
            state: timex::TIME_OOP,
            ..synced()
        };
        assert_eq!(evaluate_kernel_clock(&oop, &lim).status, Status::Warn);
    }

    #[test]
    fn kernel_clock_from_a_captured_timex() {
        // SAFETY: all-zero is a valid timex
        let mut tx: libc::timex = unsafe { std::mem::zeroed() };
        tx.status = timex::STA_PLL; // microsecond units
        tx.offset = -250; // µs
        tx.maxerror = 2_000;
        tx.esterror = 40;
        tx.freq = -409_600; // -6.25 ppm in 16.16
        tx.jitter = 3;
        tx.calcnt = 4;
        let k = KernelClock::from_timex(timex::TIME_OK, &tx);
        assert_eq!(k.offset_ns, -250_000);
        assert_eq!(k.pps_jitter_ns, 3_000);
        assert_eq!(k.maxerror_us, 2_000);
        assert!((k.freq_ppm + 6.25).abs() < 1e-9);
        assert!((k.error_ms() - 2.25).abs() < 1e-9);
        assert_eq!(k.pps_counts, [4, 0, 0, 0]);
        tx.status |= timex::STA_NANO;
        tx.offset = -250;
        let k = KernelClock::from_timex(timex::TIME_OK, &tx);
        assert_eq!(k.offset_ns, -250);
        // the live read works unprivileged (modes = 0)
        let live = read_kernel_clock().expect("adjtimex");
        assert!((timex::TIME_OK..=timex::TIME_ERROR).contains(&live.state));
    }

    // `chronyc -c tracking` lines in chrony's CSV format
    const CHRONY_PPS: &str = "50505300,PPS,1,1717171717.123456789,-0.000000412,-0.000000380,0.000000950,-6.262,-0.001,0.021,0.000000001,0.000011047,16.0,Normal\n";
    const CHRONY_NMEA: &str = "4E4D4541,NMEA,1,1717171717.000000000,0.006500000,0.004100000,0.004800000,-6.262,0.010,0.350,0.000000001,0.001500000,16.0,Normal\n";
    const CHRONY_NTP: &str = "A29FC87B,162.159.200.123,3,1588789023.380350540,0.000064372,0.000019315,0.000131244,-6.262,-0.001,0.021,0.015039681,0.000811047,1031.0,Normal\n";
    const CHRONY_UNSYNC: &str = "00000000,,0,0.000000000,0.000000000,0.000000000,0.000000000,0.000,0.000,0.000,1.000000000,1.000000000,0.0,Not synchronised\n";

    #[test]
    fn chrony_tracking_csv_parses() {
        let t = parse_chrony_tracking(CHRONY_NTP).unwrap();
        assert_eq!(t.ref_id, 0xA29F_C87B);
        assert_eq!(t.name, "162.159.200.123");
        assert_eq!(t.stratum, 3);
        assert!((t.ref_time_s - 1_588_789_023.380_350_5).abs() < 1e-3);
        assert!((t.system_offset_s - 64.372e-6).abs() < 1e-12);
        assert!((t.last_offset_s - 19.315e-6).abs() < 1e-12);
        assert!((t.rms_offset_s - 131.244e-6).abs() < 1e-12);
        assert!((t.freq_ppm + 6.262).abs() < 1e-9);
        assert!((t.root_delay_s - 0.015_039_681).abs() < 1e-12);
        assert!((t.update_interval_s - 1031.0).abs() < 1e-9);
        assert_eq!(t.leap, ChronyLeap::Normal);

        let u = parse_chrony_tracking(CHRONY_UNSYNC).unwrap();
        assert_eq!((u.ref_id, u.name.as_str(), u.stratum), (0, "", 0));
        assert_eq!(u.leap, ChronyLeap::NotSynchronised);
        // CRLF, leading blank line, spaces, other leap spellings
        let p = parse_chrony_tracking(&format!(
            "\n{}",
            CHRONY_PPS.replace(",Normal\n", ", Insert second\r\n")
        ))
        .unwrap();
        assert_eq!(p.name, "PPS");
        assert_eq!(p.leap, ChronyLeap::InsertSecond);
        let d = parse_chrony_tracking(&CHRONY_PPS.replace("Normal", "Delete second")).unwrap();
        assert_eq!(d.leap, ChronyLeap::DeleteSecond);
        // a name with a comma in it
        let c = parse_chrony_tracking(&CHRONY_NMEA.replace(",NMEA,", ",GPS,A,")).unwrap();
        assert_eq!(c.name, "GPS,A");
        assert_eq!(c.stratum, 1);
        // refused
        assert!(parse_chrony_tracking("").is_err());
        assert!(parse_chrony_tracking("506 Cannot talk to daemon\n").is_err());
        assert!(parse_chrony_tracking(&CHRONY_NTP.replace("A29FC87B", "xyz")).is_err());
        let e = parse_chrony_tracking(&CHRONY_NTP.replace(",3,", ",three,")).unwrap_err();
        assert!(e.contains("stratum"), "{e}");
        let e = parse_chrony_tracking(&CHRONY_NTP.replace("0.000131244", "n/a")).unwrap_err();
        assert!(e.contains("RMS offset"), "{e}");
    }

    #[test]
    fn chrony_tracking_evaluation() {
        let lim = ClockLimits::for_budget(440.0);
        let f = evaluate_chrony(&parse_chrony_tracking(CHRONY_PPS).unwrap(), &lim);
        assert_eq!(f.status, Status::Ok, "{f:?}");
        assert!(
            f.detail
                .starts_with("reference PPS stratum 1, system offset -0.000 ms"),
            "{}",
            f.detail
        );
        // NMEA only: 6.5 + 4.8 ms = 11.3 ms > 10 ms
        let f = evaluate_chrony(&parse_chrony_tracking(CHRONY_NMEA).unwrap(), &lim);
        assert_eq!(f.status, Status::Warn, "{f:?}");
        assert!(f.detail.contains("|offset| + RMS 11.3 ms"), "{}", f.detail);
        let f = evaluate_chrony(&parse_chrony_tracking(CHRONY_NTP).unwrap(), &lim);
        assert_eq!(f.status, Status::Ok, "{f:?}");
        assert!(
            f.detail.contains("not a local GNSS refclock"),
            "{}",
            f.detail
        );
        let f = evaluate_chrony(&parse_chrony_tracking(CHRONY_UNSYNC).unwrap(), &lim);
        assert_eq!(f.status, Status::Warn);
        assert!(f.detail.contains("leap not synchronised"), "{}", f.detail);
        let leap = parse_chrony_tracking(&CHRONY_PPS.replace("Normal", "Insert second")).unwrap();
        assert_eq!(evaluate_chrony(&leap, &lim).status, Status::Warn);
        let mut big = parse_chrony_tracking(CHRONY_PPS).unwrap();
        big.system_offset_s = -0.050;
        assert_eq!(evaluate_chrony(&big, &lim).status, Status::Fail);
    }

    fn script(dir: &Path, name: &str, body: &str) -> PathBuf {
        use std::os::unix::fs::PermissionsExt;
        let p = dir.join(name);
        fs::write(&p, format!("#!/bin/sh\n{body}\n")).unwrap();
        fs::set_permissions(&p, fs::Permissions::from_mode(0o755)).unwrap();
        p
    }

    #[test]
    fn chronyc_is_found_run_and_killed_when_it_hangs() {
        let t = tempfile::tempdir().unwrap();
        let lim = ClockLimits::for_budget(440.0);
        assert_eq!(find_in_path("chronyc", t.path().as_os_str()), None);
        let f = check_chrony(None, &lim);
        assert_eq!(f.status, Status::Ok);
        assert!(f.detail.starts_with("chronyc not on PATH"), "{}", f.detail);

        let good = script(
            t.path(),
            "chronyc",
            &format!(
                "[ \"$*\" = \"-n -c tracking\" ] || exit 3\nprintf '%s' '{}'",
                CHRONY_PPS.trim()
            ),
        );
        let path = std::env::join_paths([Path::new("/nonexistent"), t.path()]).unwrap();
        assert_eq!(find_in_path("chronyc", &path), Some(good.clone()));
        let f = check_chrony(Some(&good), &lim);
        assert_eq!(f.status, Status::Ok, "{f:?}");
        assert!(f.detail.starts_with("reference PPS"), "{}", f.detail);

        let down = script(
            t.path(),
            "chronyc-down",
            "echo '506 Cannot talk to daemon' >&2; exit 1",
        );
        let f = check_chrony(Some(&down), &lim);
        assert_eq!(f.status, Status::Warn);
        assert!(
            f.detail.contains("506 Cannot talk to daemon"),
            "{}",
            f.detail
        );

        let hang = script(t.path(), "chronyc-hang", "exec sleep 30");
        let start = std::time::Instant::now();
        let e = run_chronyc(&hang, std::time::Duration::from_millis(200)).unwrap_err();
        assert!(start.elapsed() < std::time::Duration::from_secs(5));
        assert!(e.contains("did not answer within 0.2 s"), "{e}");
    }

    #[test]
    fn clock_findings_join_the_report_and_fail_the_exit_status() {
        let lim = ClockLimits::for_budget(440.0);
        let mut f = vec![
            Finding::ok("preempt-rt", "x"),
            evaluate_kernel_clock(&synced(), &lim),
        ];
        assert_eq!(exit_status(&f, true), 0);
        f.push(evaluate_kernel_clock(
            &KernelClock {
                status: timex::STA_UNSYNC,
                ..synced()
            },
            &lim,
        ));
        assert_eq!(exit_status(&f, false), 1);
        let text = render(&f);
        assert!(
            text.contains("fail  clock-sync     NOT synchronised"),
            "{text}"
        );
        assert!(text.ends_with("2 ok, 0 warn, 1 fail\n"), "{text}");
        // the live checks run and give two findings
        let live = check_clock(&lim);
        assert_eq!(
            live.iter().map(|f| f.check).collect::<Vec<_>>(),
            ["clock-sync", "chrony"]
        );
    }
}
