//! The hot-swap driver: the I/O around the pure [`super::hot_swap`] state machine
//! (checking and hashing the binary, spawning and signalling the processes, the
//! operator's reply, the report and what the safety monitor is told).

use std::collections::VecDeque;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use crate::config::Transport;
use crate::control::{Conn, Reply, SwapReport};
use crate::latency;
use crate::process::{Backoff, Running};
use crate::safety::SafetyState;

use super::hot_swap::{self, Action, Exit, OldFate, Params, Signal, SwapMachine, Tick};
use super::{STOP_GRACE, Supervisor};

/// What a swap sends the old process of a `handover = true` bridge instead of SIGTERM:
/// the one definition the bridges latch (`fieldctl_app::signals`).
const HANDOVER_SIGNAL: libc::c_int = fieldctl_app::signals::HANDOVER_SIGNAL;

/// A swap under way: the state machine and the processes and reply it drives.
pub(super) struct Swap {
    pub(super) idx: usize,
    pub(super) m: SwapMachine,
    pub(super) old: Option<Running>,
    pub(super) new: Option<Running>,
    new_exec: PathBuf,
    old_exec: PathBuf,
    conn: Option<Conn>,
    /// SHA-256 of `new_exec`, as checked before the swap started.
    sha256: Option<String>,
}

/// A swap whose binary is being checked and hashed off the loop thread (a large binary
/// takes tens of ms to hash; the loop ticks every 2 ms).
pub(super) struct PendingSwap {
    conn: Conn,
    bridge: String,
    check: std::thread::JoinHandle<Result<(PathBuf, String), String>>,
}

fn mode(mbb: bool) -> &'static str {
    if mbb {
        "make-before-break"
    } else {
        "break-before-make"
    }
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1000.0
}

impl Supervisor {
    /// The process a swap request names, if it can be swapped now.
    fn swap_target(&self, bridge: &str) -> Result<usize, String> {
        let idx = self.procs.iter().position(|p| p.spec.name == bridge);
        let target = idx.map(|i| (self.procs[i].spec.kind, self.procs[i].run.is_some()));
        let busy = self.swap.is_some() || self.pending_swap.is_some();
        match (hot_swap::refusal(bridge, target, busy), idx) {
            (None, Some(i)) => Ok(i),
            (Some(why), _) => Err(why),
            (None, None) => Err(format!("no process named {bridge:?}")),
        }
    }

    /// A swap request: the binary (`--exec`, else the bridge's own) is checked
    /// ([`crate::exec_policy`]) and hashed on a helper thread; the swap itself starts in
    /// [`Self::poll_pending_swap`].
    pub(super) fn start_swap(&mut self, conn: Conn, bridge: &str, exec: Option<String>) {
        let mut conn = conn;
        let idx = match self.swap_target(bridge) {
            Ok(i) => i,
            Err(message) => {
                conn.reply(&Reply::Error { message });
                return;
            }
        };
        let current = self.procs[idx].exec.display().to_string();
        let dirs = self.exec_dirs.clone();
        let check = std::thread::spawn(move || {
            use crate::exec_policy as ep;
            let path = match &exec {
                Some(e) => ep::check_swap_exec(e, &dirs),
                None => ep::check_exec(&current),
            }
            .map_err(|e| e.to_string())?;
            let sha = ep::sha256_file(&path).map_err(|e| {
                format!(
                    "exec {}: cannot read it for its SHA-256: {e}",
                    path.display()
                )
            })?;
            Ok((path, sha))
        });
        self.pending_swap = Some(PendingSwap {
            conn,
            bridge: bridge.to_string(),
            check,
        });
    }

    /// Starts the swap whose binary check finished, or answers its refusal.
    pub(super) fn poll_pending_swap(&mut self) {
        if !self
            .pending_swap
            .as_ref()
            .is_some_and(|p| p.check.is_finished())
        {
            return;
        }
        let Some(p) = self.pending_swap.take() else {
            return;
        };
        let mut conn = p.conn;
        let who = conn.peer().map_or("unknown peer".into(), |c| {
            format!("uid {} pid {}", c.uid, c.pid)
        });
        let verdict = p
            .check
            .join()
            .unwrap_or_else(|_| Err("the exec check panicked".into()));
        let (path, sha) = match verdict {
            Ok(v) => v,
            Err(reason) => {
                self.audit(&format!(
                    "swap {} refused (requested by {who}): {reason}",
                    p.bridge
                ));
                conn.reply(&Reply::Error {
                    message: format!("swap {} refused: {reason}", p.bridge),
                });
                return;
            }
        };
        let idx = match self.swap_target(&p.bridge) {
            Ok(i) => i,
            Err(message) => {
                conn.reply(&Reply::Error { message });
                return;
            }
        };
        self.audit(&format!(
            "swap {}: exec {} sha256 {sha} (requested by {who})",
            p.bridge,
            path.display()
        ));
        self.begin_swap(conn, idx, path, sha);
    }

    fn begin_swap(&mut self, conn: Conn, idx: usize, new_exec: PathBuf, sha256: String) {
        let bridge = self.procs[idx].spec.name.clone();
        let Some(old) = self.procs[idx].run.take() else {
            let mut conn = conn;
            conn.reply(&Reply::Error {
                message: format!("{bridge} is not running"),
            });
            return;
        };
        let spec = &self.procs[idx].spec;
        let params = Params {
            mbb: spec.transport == Transport::Tcp,
            port_lock: spec.port_lock,
            handover: spec.handover,
            has_data: self.procs[idx].data.is_some(),
            armed: self.latch.state().is_armed(),
            last_seq: self.procs[idx].last_seq,
            healthy: self.wall.swap_healthy,
            stale: Duration::from_secs_f64(spec.stale.as_secs_f64() / self.cfg.time_scale),
            stop_grace: STOP_GRACE,
        };
        let now = self.clock.now();
        self.monitor.set_exempt(&bridge, true, now);
        let (m, first) = SwapMachine::begin(params, Instant::now());
        self.say(&format!(
            "swap {bridge}: {} to {}",
            mode(params.mbb),
            new_exec.display()
        ));
        self.swap = Some(Swap {
            idx,
            m,
            old: Some(old),
            new: None,
            old_exec: self.procs[idx].exec.clone(),
            new_exec,
            conn: Some(conn),
            sha256: Some(sha256),
        });
        self.apply_swap(vec![first]);
    }

    /// Carries out the state machine's actions (a spawn's result is fed back to it).
    pub(super) fn apply_swap(&mut self, actions: Vec<Action>) {
        let mut todo = VecDeque::from(actions);
        while let Some(a) = todo.pop_front() {
            let Some(sw) = &mut self.swap else { return };
            match a {
                Action::SpawnNew => {
                    let (idx, exec) = (sw.idx, sw.new_exec.clone());
                    let result = match self.spawn_idx(idx, &exec) {
                        Ok(r) => {
                            if let Some(sw) = &mut self.swap {
                                sw.new = Some(r);
                            }
                            Ok(())
                        }
                        Err(e) => Err(e.to_string()),
                    };
                    if let Some(sw) = &mut self.swap {
                        todo.extend(sw.m.on_spawn(result, Instant::now()));
                    }
                }
                Action::SignalOld(s) => {
                    let sig = match s {
                        Signal::Handover => HANDOVER_SIGNAL,
                        Signal::Terminate => libc::SIGTERM,
                        Signal::Kill => libc::SIGKILL,
                    };
                    if let Some(o) = &sw.old {
                        o.signal(sig);
                    }
                }
                Action::Finish { ok, msg } => {
                    self.finish_swap(ok, &msg);
                    return;
                }
            }
        }
    }

    /// One tick of a swap: reaps what the state machine waits for and advances it.
    pub(super) fn advance_swap(&mut self) {
        let Some(sw) = &mut self.swap else { return };
        let new_exited = sw.new.as_mut().and_then(|n| {
            n.try_exit().map(|st| Exit {
                status: exit_text(&st),
                ran: n.started.elapsed(),
            })
        });
        let old_exited = new_exited.is_none()
            && sw.m.awaits_old_exit()
            && sw.old.as_mut().is_none_or(|o| o.try_exit().is_some());
        if new_exited.is_some() {
            sw.new = None;
        }
        if old_exited {
            sw.old = None;
        }
        let tick = Tick {
            now: Instant::now(),
            new_exited,
            old_exited,
            armed: self.latch.state().is_armed(),
        };
        let actions = sw.m.on_tick(tick);
        self.apply_swap(actions);
    }

    pub(super) fn finish_swap(&mut self, ok: bool, msg: &str) {
        let Some(mut sw) = self.swap.take() else {
            return;
        };
        let idx = sw.idx;
        let name = self.procs[idx].spec.name.clone();
        let now = self.clock.now();
        let stop = match self.latch.state() {
            SafetyState::SafeStopped { cause, .. } => Some(cause),
            SafetyState::Armed { .. } => None,
        };
        let v =
            sw.m.verdict(ok, msg, stop, self.procs[idx].last_data, Instant::now());
        let report = SwapReport {
            bridge: name.clone(),
            mode: mode(sw.m.mbb()).into(),
            ok: v.ok,
            gap_ms: v.gap.map(ms),
            healthy_after_ms: v.healthy_after.map(ms),
            message: v.message,
            exec: Some(sw.new_exec.display().to_string()),
            sha256: sw.sha256.clone(),
        };
        if ok {
            self.procs[idx].run = sw.new.take();
            self.procs[idx].exec = sw.new_exec.clone();
            self.procs[idx].backoff = Backoff::new(self.cfg.restart);
            if let Some(gap) = v.gap
                && let Some(h) = self.hists.get_mut("swap_gap")
            {
                latency::record(h, gap);
            }
        } else {
            if let Some(n) = sw.new.take() {
                n.stop(Duration::from_millis(200));
            }
            self.procs[idx].swap_failed = true;
            self.monitor
                .swap_failed(Some((name.clone(), msg.to_string())));
            let active = self.monitor.active(now);
            if self.latch.update(now, &active) {
                self.epoch += 1;
                self.publish_safety(true);
            }
            self.say(&format!("SAFE STOP: swap of {name} failed: {msg}"));
            let old = sw.old.take();
            match sw.m.old_fate() {
                OldFate::Keep => self.procs[idx].run = old,
                OldFate::StopAndRestart | OldFate::Restart => {
                    if let Some(o) = old {
                        o.stop(Duration::from_millis(200));
                    }
                    // back to the known-good binary
                    self.procs[idx].exec = sw.old_exec.clone();
                    self.procs[idx].restart_at = Some(Instant::now());
                }
            }
        }
        self.monitor.set_exempt(&name, false, now);
        if self.procs[idx].run.is_none() {
            self.monitor.process_died(&name, now);
        } else {
            self.monitor.process_started(&name, now);
        }
        self.say(&format!(
            "swap {name}: {}; gap {} ms",
            if report.ok {
                "ok".to_string()
            } else {
                format!("FAILED ({})", report.message)
            },
            report.gap_ms.map_or("-".into(), |g| format!("{g:.1}"))
        ));
        self.swaps.push(report.clone());
        if let Some(mut c) = sw.conn.take() {
            c.reply(&Reply::Swap(report));
        }
    }
}

/// "status 1" or "signal 9", as a swap's failure cause says it.
fn exit_text(st: &std::process::ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt as _;
    match (st.code(), st.signal()) {
        (Some(c), _) => format!("status {c}"),
        (None, Some(s)) => format!("signal {s}"),
        _ => "an unknown status".into(),
    }
}
