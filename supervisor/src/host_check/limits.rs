//! The process's limits: rtprio and memlock (`getrlimit(2)` or `/proc/<pid>/limits`),
//! and the capabilities that lift them.

use super::Finding;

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

pub(super) fn parse_limit_value(s: &str) -> Option<Option<u64>> {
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

pub(super) fn fmt_limit(v: Option<u64>) -> String {
    v.map_or_else(|| "unlimited".to_string(), |v| v.to_string())
}

pub(super) fn fmt_bytes(v: Option<u64>) -> String {
    match v {
        None => "unlimited".to_string(),
        Some(b) if b >= 1 << 20 => format!("{} MiB", b >> 20),
        Some(b) => format!("{} KiB", b >> 10),
    }
}

pub(super) fn has_cap(cap_eff: Option<u64>, cap: u32) -> bool {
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

pub(super) fn own_limit(resource: libc::__rlimit_resource_t) -> Option<Limit> {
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
