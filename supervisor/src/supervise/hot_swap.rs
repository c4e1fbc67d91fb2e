//! The hot-swap state machine, pure: events in (ticks, heartbeats and data samples of
//! the swapped bridge, spawn results), [`Action`]s out. No I/O and no clock read: every
//! event carries its time (`Instant`, wall clock, as the supervisor loop reads it), and
//! the processes themselves are driven by the caller (`supervise::swap`).
//!
//! Two ways through:
//! - make-before-break (TCP bridges) and break-before-make with `port_lock` (a serial
//!   bridge that waits for its port): the replacement starts while the old one serves;
//!   the old one is told to stop once the replacement heartbeats healthy (and, for
//!   make-before-break with a data topic, delivers too);
//! - plain break-before-make: the old one is told to stop first, the replacement starts
//!   when it has exited.
//!
//! From the moment the old one is told to stop the replacement is responsible for data:
//! it must be healthy and deliver within the deadline (`swap_healthy`, or the input's
//! staleness window when that is longer). If the machine was armed when the swap began,
//! the verdict waits one staleness window more ([`Phase::Settling`]).

use std::time::{Duration, Instant};

use crate::config::ProcessKind;
use crate::safety::Cause;

/// How long a make-before-break replacement may take to come up while the old one still
/// serves (it is not responsible for data yet).
pub const MBB_START: Duration = Duration::from_secs(5);
/// Added to a swapped input's staleness window before an armed swap's verdict: the
/// kernel's status carrying a stop reaches the supervisor within a few of its periods.
pub const SWAP_SETTLE_MARGIN: Duration = Duration::from_millis(100);

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    /// mbb: the new process starts while the old one serves.
    NewStarting,
    /// The old process was told to stop; waiting for it to exit.
    OldStopping,
    /// bbm: the new process is starting after the old one exited.
    NewAfterOld,
    /// Waiting for the first data sample (or heartbeat) from the new process alone.
    AwaitData,
    /// The replacement delivers; the machine was armed when the swap began: the verdict
    /// waits one staleness window of the swapped input, so a stop the swap caused (a
    /// consumer that read the handover as a fault) fails the swap.
    Settling,
}

/// How the old process is told to go.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Signal {
    /// The bridge's handover signal (`handover = true`): it hands its device over.
    Handover,
    /// SIGTERM.
    Terminate,
    /// SIGKILL: it did not exit within the stop grace.
    Kill,
}

/// What the caller does for the machine.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Action {
    /// Spawn the replacement; answer with [`SwapMachine::on_spawn`].
    SpawnNew,
    /// Signal the old process.
    SignalOld(Signal),
    /// The swap is over (`ok`: the process side went through; `msg`: why not).
    Finish { ok: bool, msg: String },
}

/// What a swap is set up with (all wall-clock durations).
#[derive(Debug, Clone, Copy)]
pub struct Params {
    /// Make-before-break (TCP transport).
    pub mbb: bool,
    /// The bridge's `port_lock` as configured (break-before-make with the replacement
    /// started first applies only without `mbb`).
    pub port_lock: bool,
    /// The bridge has `handover = true`.
    pub handover: bool,
    /// The bridge publishes a data topic.
    pub has_data: bool,
    /// The machine was armed when the swap began.
    pub armed: bool,
    /// `seq` of the old publisher's newest sample.
    pub last_seq: u64,
    /// The swap's healthy budget (`swap_healthy`, wall).
    pub healthy: Duration,
    /// The swapped input's staleness window (wall).
    pub stale: Duration,
    /// How long the old process gets to exit on its signal before SIGKILL.
    pub stop_grace: Duration,
}

/// What the replacement's exit looked like, for the failure message.
#[derive(Debug, Clone)]
pub struct Exit {
    /// "status 1", "signal 9".
    pub status: String,
    /// How long it ran.
    pub ran: Duration,
}

/// What one loop tick saw of the processes.
#[derive(Debug, Clone)]
pub struct Tick {
    pub now: Instant,
    /// The replacement exited (reaped this tick).
    pub new_exited: Option<Exit>,
    /// The old process exited (asked for only while [`SwapMachine::awaits_old_exit`]).
    pub old_exited: bool,
    /// The machine is armed now.
    pub armed: bool,
}

/// What became of the old process after a failed swap.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OldFate {
    /// Make-before-break, or never told to stop: the old bridge still serves; keep it.
    Keep,
    /// Told to stop but not gone: stop it and restart the known-good binary.
    StopAndRestart,
    /// Gone: restart the known-good binary.
    Restart,
}

/// The verdict of a finished swap.
#[derive(Debug, Clone, PartialEq)]
pub struct Verdict {
    pub ok: bool,
    pub message: String,
    /// Longest gap between two samples of the swapped input (None: no data topic).
    pub gap: Option<Duration>,
    pub healthy_after: Option<Duration>,
}

#[derive(Debug, Clone)]
pub struct SwapMachine {
    p: Params,
    /// `port_lock` in effect: break-before-make with the replacement started first.
    port_lock: bool,
    phase: Phase,
    started: Instant,
    /// When the new process became responsible for data (deadline origin).
    responsible_from: Option<Instant>,
    healthy_at: Option<Instant>,
    /// Highest `seq` of the old publisher; a sample with a lower one is the new one's
    /// (every publisher counts from 1).
    old_seq: u64,
    /// The replacement published data while the old one still served (make-before-break),
    /// or before the old one was reaped (port_lock).
    new_data_seen: bool,
    max_gap: Duration,
    /// End of the [`Phase::Settling`] window.
    settle_until: Option<Instant>,
    old_running: bool,
    new_running: bool,
}

/// Why a swap request is refused now, if it is: `target` is the named process's kind and
/// whether it runs (None: no such process), `busy` a swap already under way.
pub fn refusal(bridge: &str, target: Option<(ProcessKind, bool)>, busy: bool) -> Option<String> {
    let Some((kind, running)) = target else {
        return Some(format!("no process named {bridge:?}"));
    };
    if kind != ProcessKind::Bridge {
        return Some(format!(
            "{bridge} is not a bridge; only bridges are hot-swapped"
        ));
    }
    if busy {
        return Some("a swap is already in progress".into());
    }
    if !running {
        return Some(format!("{bridge} is not running"));
    }
    None
}

impl SwapMachine {
    /// A swap starting at `now` with the old process running.
    pub fn begin(p: Params, now: Instant) -> (Self, Action) {
        let port_lock = !p.mbb && p.port_lock;
        let mut m = SwapMachine {
            p,
            port_lock,
            phase: Phase::NewStarting,
            started: now,
            responsible_from: None,
            healthy_at: None,
            // port_lock: the old publisher's newest seq so far
            old_seq: if p.port_lock { p.last_seq } else { 0 },
            new_data_seen: false,
            max_gap: Duration::ZERO,
            settle_until: None,
            old_running: true,
            new_running: false,
        };
        // A bridge that waits for its serial port (port_lock) is started while the old
        // one still serves; the old one is told to stop once the new one heartbeats
        // (exec and IPC set-up done, waiting for the port), so only the old one's stop
        // and the new one's port open and first poll are in the gap. The bus itself
        // stays break-before-make: the serial open is refused until the old process has
        // exited.
        if p.mbb || p.port_lock {
            return (m, Action::SpawnNew);
        }
        m.responsible_from = Some(now);
        m.phase = Phase::OldStopping;
        let signal = m.stop_signal();
        (m, Action::SignalOld(signal))
    }

    pub fn phase(&self) -> Phase {
        self.phase
    }

    pub fn mbb(&self) -> bool {
        self.p.mbb
    }

    pub fn started(&self) -> Instant {
        self.started
    }

    /// The caller reaps the old process only in this phase (it is told to stop then).
    pub fn awaits_old_exit(&self) -> bool {
        self.phase == Phase::OldStopping
    }

    /// The caller's [`Action::SpawnNew`] went through (Ok) or not (Err: why).
    pub fn on_spawn(&mut self, result: Result<(), String>, now: Instant) -> Vec<Action> {
        if let Err(e) = result {
            return vec![finish(false, e)];
        }
        self.new_running = true;
        if self.phase == Phase::OldStopping {
            self.phase = Phase::NewAfterOld;
        }
        self.deadline(now).into_iter().collect()
    }

    /// A heartbeat of the replacement (its pid), `ok`: its health has the OK bit.
    pub fn on_heartbeat(&mut self, ok: bool, now: Instant) {
        if self.healthy_at.is_none() && ok {
            self.healthy_at = Some(now);
        }
    }

    /// A data sample of the swapped input (from either process), arrived `at`; `prev`
    /// the arrival of the one before.
    pub fn on_sample(&mut self, seq: u64, at: Instant, prev: Option<Instant>) -> Vec<Action> {
        let track = match self.phase {
            Phase::NewStarting => true,
            // break-before-make with port_lock: the replacement is up and publishes as
            // soon as the old one released the port, maybe before the old one is reaped;
            // a lower seq is its sample
            Phase::OldStopping | Phase::NewAfterOld => !self.p.mbb && self.port_lock,
            _ => false,
        };
        if track {
            if self.old_seq > 0 && seq < self.old_seq {
                self.new_data_seen = true;
            } else {
                self.old_seq = self.old_seq.max(seq);
            }
        }
        if let Some(last) = prev {
            self.max_gap = self.max_gap.max(at.saturating_duration_since(last));
        }
        let through = match self.phase {
            Phase::AwaitData => true,
            // the old one is reaped; the replacement's first sample
            Phase::NewAfterOld => self.port_lock && self.new_data_seen,
            _ => false,
        };
        if through {
            // first sample from the replacement alone: the swap is through, and
            // settles for one staleness window if the machine was armed
            self.through(at)
        } else {
            Vec::new()
        }
    }

    /// One loop tick.
    pub fn on_tick(&mut self, t: Tick) -> Vec<Action> {
        let now = t.now;
        // the replacement died during the swap
        if let Some(e) = t.new_exited {
            self.new_running = false;
            return vec![finish(
                false,
                format!(
                    "replacement exited with {} after {:.1} ms",
                    e.status,
                    e.ran.as_secs_f64() * 1000.0
                ),
            )];
        }
        let mut out = Vec::new();
        match self.phase {
            Phase::Settling => {
                if !t.armed || self.settle_until.is_none_or(|u| now >= u) {
                    out.push(finish(true, String::new()));
                }
                return out;
            }
            Phase::NewStarting => {
                // with a data topic, the old one serves until the new one delivers too;
                // break-before-make (port_lock): the new one cannot deliver before the
                // old one released the port; its heartbeat is the signal
                let ready = self.healthy_at.is_some()
                    && (!self.p.mbb || self.new_data_seen || !self.p.has_data);
                if ready {
                    out.push(Action::SignalOld(self.stop_signal()));
                    self.responsible_from = Some(now);
                    self.phase = Phase::OldStopping;
                } else if now.saturating_duration_since(self.started) > MBB_START {
                    return vec![finish(false, self.start_timeout(now))];
                }
            }
            Phase::OldStopping => {
                if t.old_exited {
                    self.old_running = false;
                    if self.p.mbb {
                        self.phase = Phase::AwaitData;
                    } else if self.new_running {
                        // started before the old one was told to stop (port_lock)
                        self.phase = Phase::NewAfterOld;
                    } else {
                        // the deadline is judged once the spawn's result is in
                        return vec![Action::SpawnNew];
                    }
                } else if self
                    .responsible_from
                    .is_some_and(|r| now.saturating_duration_since(r) > self.p.stop_grace)
                    && self.old_running
                {
                    out.push(Action::SignalOld(Signal::Kill));
                }
            }
            Phase::NewAfterOld => {
                if self.port_lock && self.new_data_seen {
                    // its first sample came while the old one was being reaped
                    return self.through(now);
                }
                if self.healthy_at.is_some() {
                    self.phase = Phase::AwaitData;
                }
            }
            Phase::AwaitData => {
                if !self.p.has_data && self.healthy_at.is_some() {
                    return self.through(now);
                }
            }
        }
        out.extend(self.deadline(now));
        out
    }

    /// What a swap that finishes `now` reports, with `ok`/`msg` of its
    /// [`Action::Finish`], `stop` the latched stop cause if the machine is safe-stopped
    /// and `last_data` the newest sample's arrival.
    pub fn verdict(
        &self,
        ok: bool,
        msg: &str,
        stop: Option<&Cause>,
        last_data: Option<Instant>,
        now: Instant,
    ) -> Verdict {
        // the open gap since the last sample counts too
        let mut gap = self.max_gap;
        if let Some(last) = last_data
            && !ok
        {
            gap = gap.max(now.saturating_duration_since(last.max(self.started)));
        }
        // the process side went through, but the machine did not stay armed: a failed
        // swap (the replacement is kept; the stop is latched already). The job ending
        // during the settle window is not a stop the swap caused.
        let stopped_by = match stop {
            Some(cause) if ok && self.p.armed && *cause != Cause::JobDone => {
                Some(format!("the machine stopped during the swap: {cause}"))
            }
            _ => None,
        };
        Verdict {
            ok: ok && stopped_by.is_none(),
            message: match (stopped_by, ok) {
                (Some(why), _) => why,
                (None, true) => "ok".into(),
                (None, false) => msg.to_string(),
            },
            gap: self.p.has_data.then_some(gap),
            healthy_after: self
                .healthy_at
                .map(|t| t.saturating_duration_since(self.started)),
        }
    }

    /// What becomes of the old process when the swap failed.
    pub fn old_fate(&self) -> OldFate {
        match self.old_running {
            true if self.p.mbb || self.responsible_from.is_none() => OldFate::Keep,
            true => OldFate::StopAndRestart,
            false => OldFate::Restart,
        }
    }

    fn stop_signal(&self) -> Signal {
        if self.p.handover {
            Signal::Handover
        } else {
            Signal::Terminate
        }
    }

    /// The replacement alone delivers. If the machine was armed when the swap began,
    /// the verdict waits one staleness window of the input (wall, plus a margin for the
    /// kernel's status to reach us): a consumer that reads the handover as a fault
    /// stops the machine within it, and that fails the swap.
    fn through(&mut self, now: Instant) -> Vec<Action> {
        if !self.p.armed {
            return vec![finish(true, String::new())];
        }
        self.phase = Phase::Settling;
        self.settle_until = Some(now + self.p.stale + SWAP_SETTLE_MARGIN);
        Vec::new()
    }

    /// Healthy within the budget; its first sample within the input's own staleness
    /// limit when that is longer (a 2 Hz receiver cannot deliver within 440 ms).
    fn deadline_len(&self) -> Duration {
        if self.p.has_data {
            self.p.healthy.max(self.p.stale)
        } else {
            self.p.healthy
        }
    }

    fn deadline(&self, now: Instant) -> Option<Action> {
        let t = self.responsible_from?;
        let deadline = self.deadline_len();
        let took = now.saturating_duration_since(t);
        if took <= deadline {
            return None;
        }
        let took = took.as_millis();
        let limit = format!("{:.1} ms", deadline.as_secs_f64() * 1000.0);
        let msg = if self.old_running {
            format!("old process still running {took} ms after SIGTERM (deadline {limit})")
        } else if !self.new_running {
            format!("no replacement running {took} ms after the old one stopped (deadline {limit})")
        } else {
            match self.healthy_at {
                None => format!(
                    "replacement sent no healthy heartbeat in {took} ms after taking over \
                     (deadline {limit})"
                ),
                Some(h) => format!(
                    "replacement healthy after {} ms but published no data in {took} ms \
                     after taking over (deadline {limit})",
                    h.saturating_duration_since(self.started).as_millis()
                ),
            }
        };
        Some(finish(false, msg))
    }

    fn start_timeout(&self, now: Instant) -> String {
        let waited = now.saturating_duration_since(self.started).as_millis();
        match self.healthy_at {
            None => format!(
                "replacement sent no healthy heartbeat in {waited} ms while the old \
                 bridge served (limit {} ms)",
                MBB_START.as_millis()
            ),
            Some(h) => format!(
                "replacement healthy after {} ms but published no data in {waited} ms \
                 while the old bridge served (limit {} ms)",
                h.saturating_duration_since(self.started).as_millis(),
                MBB_START.as_millis()
            ),
        }
    }
}

fn finish(ok: bool, msg: String) -> Action {
    Action::Finish { ok, msg }
}

#[cfg(test)]
mod tests;
