//! `fieldctl check-host`: what matters for real time on the target PC.
//!
//! Each check reads one thing the kernel loop depends on (PREEMPT_RT, the rtprio and
//! memlock limits, the CPU frequency governor, isolated CPUs, the iceoryx2 root
//! directory, systemd-logind's `RemoveIPC`) and says `ok` or `warn`, with how to fix a
//! warning. Every file is read below a filesystem root (normally `/`), so the parsers and
//! the checks run in tests against sample trees; the resource limits come from
//! `getrlimit(2)` for this process, or from `/proc/<pid>/limits` of a running service.
//!
//! Nothing here fails: a file that cannot be read is itself a finding.

use std::fmt;
use std::fs;
use std::path::{Path, PathBuf};

/// Verdict of one check.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Status {
    Ok,
    Warn,
}

impl fmt::Display for Status {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.pad(match self {
            Status::Ok => "ok",
            Status::Warn => "warn",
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
    /// How to fix it (present for every warning).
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
}

impl Default for Options {
    fn default() -> Self {
        Options {
            root: PathBuf::from("/"),
            rt_priority: 80,
            memlock_min_bytes: 256 * 1024 * 1024,
            kernel_cpus: Vec::new(),
            pid: None,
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
    vec![
        check_preempt_rt(root),
        rt,
        ml,
        check_governor(root),
        check_isolated(root, &opts.kernel_cpus),
        check_iceoryx2_root(root),
        check_remove_ipc(root),
    ]
}

/// The report as text: one line per check, a `fix:` line under each warning.
pub fn render(findings: &[Finding]) -> String {
    let mut s = String::new();
    for f in findings {
        s.push_str(&format!("{:<4}  {:<14} {}\n", f.status, f.check, f.detail));
        if let Some(fix) = &f.fix {
            s.push_str(&format!("{:<20} fix: {fix}\n", ""));
        }
    }
    let warns = findings.iter().filter(|f| f.status == Status::Warn).count();
    s.push_str(&format!("{} ok, {warns} warn\n", findings.len() - warns));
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
    /// Exit with status 1 when any check warns.
    #[arg(long)]
    pub strict: bool,
    /// Filesystem root to inspect (for checking a mounted target image).
    #[arg(long, default_value = "/")]
    pub root: PathBuf,
}

/// Run the checks, print the report, return the process exit status.
pub fn cli(args: &CheckHostArgs) -> i32 {
    let opts = Options {
        root: args.root.clone(),
        rt_priority: args.rt_priority,
        memlock_min_bytes: args.memlock_mib.saturating_mul(1 << 20),
        kernel_cpus: args.cpu.clone(),
        pid: args.pid,
    };
    let findings = run(&opts);
    print!("{}", render(&findings));
    let warned = findings.iter().any(|f| f.status == Status::Warn);
    i32::from(args.strict && warned)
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
        assert!(text.ends_with(&format!("{} ok, {warns} warn\n", 7 - warns)));
    }
}
