//! The kernel and the CPUs: PREEMPT_RT, the frequency governor, isolated CPUs.

use std::fs;
use std::path::Path;

use super::{Finding, under};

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
