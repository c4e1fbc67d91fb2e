//! Real-time setup of the loop thread: SCHED_FIFO priority, `mlockall`, CPU pinning.
//! Each has a policy: `Strict` refuses to start when the host refuses the setting,
//! `Warn` logs, marks the process `RT_DEGRADED` and goes on (a developer laptop or CI
//! runner without `CAP_SYS_NICE` / `RLIMIT_MEMLOCK`).

use crate::config::{Policy, RtSettings};

/// A Strict RT setting the host refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum RtError {
    #[error("rt.sched_fifo_priority = {priority} refused by the host: {detail} (policy strict)")]
    SchedFifo { priority: u8, detail: String },
    #[error("rt.mlockall refused by the host: {detail} (policy strict)")]
    Mlockall { detail: String },
    #[error("rt.cpu = {cpu} refused: {detail} (policy strict)")]
    Cpu { cpu: usize, detail: String },
}

/// What was applied.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RtReport {
    /// Some Warn setting was refused.
    pub degraded: bool,
    /// Human-readable outcome of each setting.
    pub notes: Vec<String>,
}

fn os_err(rc: i32) -> String {
    std::io::Error::from_raw_os_error(rc).to_string()
}

/// Apply the settings to the calling thread (and `mlockall` to the process).
pub fn apply(rt: &RtSettings) -> Result<RtReport, RtError> {
    let mut rep = RtReport::default();
    let warn = |rep: &mut RtReport, msg: String| {
        tracing::warn!("{msg}; continuing (policy warn)");
        rep.degraded = true;
        rep.notes.push(msg);
    };

    if let Some(pol) = rt.mlockall {
        // SAFETY: plain syscall.
        let rc = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
        if rc != 0 {
            let detail = std::io::Error::last_os_error().to_string();
            match pol {
                Policy::Strict => return Err(RtError::Mlockall { detail }),
                Policy::Warn => warn(&mut rep, format!("mlockall refused: {detail}")),
            }
        } else {
            rep.notes.push("mlockall(MCL_CURRENT|MCL_FUTURE) ok".into());
        }
    }

    if let Some((cpu, pol)) = rt.cpu {
        let known = core_affinity::get_core_ids()
            .map(|ids| ids.iter().any(|c| c.id == cpu))
            .unwrap_or(false);
        let ok = known && core_affinity::set_for_current(core_affinity::CoreId { id: cpu });
        if !ok {
            let detail = if known {
                "sched_setaffinity failed".to_string()
            } else {
                format!("no CPU {cpu} available to this process")
            };
            match pol {
                Policy::Strict => return Err(RtError::Cpu { cpu, detail }),
                Policy::Warn => warn(&mut rep, format!("pinning to CPU {cpu} refused: {detail}")),
            }
        } else {
            rep.notes.push(format!("pinned to CPU {cpu}"));
        }
    }

    if let Some((priority, pol)) = rt.sched_fifo {
        let param = libc::sched_param {
            sched_priority: priority as i32,
        };
        // SAFETY: valid param for the calling thread.
        let rc =
            unsafe { libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &param) };
        if rc != 0 {
            let detail = os_err(rc);
            match pol {
                Policy::Strict => return Err(RtError::SchedFifo { priority, detail }),
                Policy::Warn => warn(&mut rep, format!("SCHED_FIFO {priority} refused: {detail}")),
            }
        } else {
            rep.notes.push(format!("SCHED_FIFO priority {priority}"));
        }
    }
    Ok(rep)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nothing_requested_is_not_degraded() {
        let rep = apply(&RtSettings {
            sched_fifo: None,
            mlockall: None,
            cpu: None,
        })
        .unwrap();
        assert!(!rep.degraded);
    }

    #[test]
    fn impossible_cpu_strict_fails_warn_degrades() {
        let s = RtSettings {
            sched_fifo: None,
            mlockall: None,
            cpu: Some((1000, Policy::Strict)),
        };
        assert!(matches!(apply(&s), Err(RtError::Cpu { cpu: 1000, .. })));
        // Run the Warn case on a scratch thread so the test thread's affinity is untouched.
        let rep = std::thread::spawn(|| {
            apply(&RtSettings {
                sched_fifo: None,
                mlockall: None,
                cpu: Some((1000, Policy::Warn)),
            })
        })
        .join()
        .unwrap()
        .unwrap();
        assert!(rep.degraded);
    }
}
