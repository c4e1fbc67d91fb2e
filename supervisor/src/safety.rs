//! The latched safety state machine, pure: no clock, no I/O. Time is passed in as a
//! [`Duration`] since supervisor start (wall clock; budgets are already divided by K).
//!
//! [`Monitor`] turns observations (process liveness, heartbeats, sample ages, drive faults,
//! fix quality, sync errors) into the set of *active* stop conditions. [`Latch`] holds the
//! safety state: the first active condition while armed latches `SafeStopped(cause)`; it
//! stays latched until an operator re-arms, and re-arming is refused while any condition
//! is still active, and until every input has been healthy for a whole health window
//! since its last fault ([`Monitor::note_health`], [`Monitor::unsettled`]): a bridge's
//! delivery verdict lags its input by up to its 5 s window.

use std::collections::BTreeMap;
use std::fmt;
use std::time::Duration;

/// Why the machine is (or would be) stopped.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "cause", rename_all = "snake_case")]
pub enum Cause {
    /// Start-up: nothing has been armed yet.
    NotArmed,
    /// An operator asked for a stop.
    Operator,
    /// A supervised process is dead (or hung) and not back within the allowed time.
    ProcessDown { process: String, down_ms: u32 },
    /// An input's newest sample is older than the budget.
    StaleInput { input: String, age_ms: u32 },
    /// A drive reports a fault code.
    DriveFault { drive: String, code: u32 },
    /// RTK fixed solution lost beyond the grace period.
    RtkFixLost { input: String, lost_ms: u32 },
    /// A sub-tower's sync error beyond the field limit.
    SyncError { tower: u32, error_mm: i32 },
    /// A sensor bridge (rtk, imu) delivers less than its share of the device's
    /// messages (heartbeat `STALE_INPUT`): its input counts as stale.
    LowDelivery { input: String },
    /// An rtk-bridge refuses epoch after epoch because the receiver's time is ahead of
    /// the host clock by more than the clock-discipline tolerance (heartbeat
    /// `CLOCK_AHEAD`): the receiver's stamps would hide link delay.
    ReceiverClockAhead { input: String },
    /// A sub-tower's sync error predicted at standstill (the kernel's standstill guard:
    /// if every drive stopped now) beyond the field limit less the stop margin.
    SyncAtStandstill { tower: u32, predicted_mm: i32 },
    /// Sensor-to-actuator latency over the budget.
    LatencyOverBudget { latency_ms: u32 },
    /// The kernel itself stopped the machine and says why.
    KernelStop { code: u32, detail: u32 },
    /// A hot swap failed; `reason` says how (measured).
    SwapFailed {
        bridge: String,
        #[serde(default)]
        reason: String,
    },
    /// A safety state not from this supervisor: a second publisher on `safety`, or
    /// a process that refused forged states.
    SafetyIntrusion { what: String },
    /// The job finished (simulated run done).
    JobDone,
    /// The stack is shutting down.
    Shutdown,
}

impl Cause {
    /// Stable numeric code, carried in the iceoryx2 SafetyState.
    pub fn code(&self) -> u32 {
        match self {
            Cause::NotArmed => 1,
            Cause::Operator => 2,
            Cause::ProcessDown { .. } => 3,
            Cause::StaleInput { .. } => 4,
            Cause::DriveFault { .. } => 5,
            Cause::RtkFixLost { .. } => 6,
            Cause::SyncError { .. } => 7,
            Cause::LatencyOverBudget { .. } => 8,
            Cause::KernelStop { .. } => 9,
            Cause::SwapFailed { .. } => 10,
            Cause::JobDone => 11,
            Cause::Shutdown => 12,
            Cause::SafetyIntrusion { .. } => 13,
            Cause::SyncAtStandstill { .. } => 14,
            Cause::LowDelivery { .. } => 15,
            Cause::ReceiverClockAhead { .. } => 16,
        }
    }

    /// Same kind of condition on the same subject (ignores the measured figure), used to
    /// decide whether a latched cause still persists.
    pub fn same_subject(&self, other: &Cause) -> bool {
        use Cause::*;
        match (self, other) {
            (ProcessDown { process: a, .. }, ProcessDown { process: b, .. }) => a == b,
            (StaleInput { input: a, .. }, StaleInput { input: b, .. }) => a == b,
            (DriveFault { drive: a, .. }, DriveFault { drive: b, .. }) => a == b,
            (RtkFixLost { input: a, .. }, RtkFixLost { input: b, .. }) => a == b,
            (SyncError { tower: a, .. }, SyncError { tower: b, .. }) => a == b,
            (SyncAtStandstill { tower: a, .. }, SyncAtStandstill { tower: b, .. }) => a == b,
            (LowDelivery { input: a }, LowDelivery { input: b }) => a == b,
            (ReceiverClockAhead { input: a }, ReceiverClockAhead { input: b }) => a == b,
            (SwapFailed { bridge: a, .. }, SwapFailed { bridge: b, .. }) => a == b,
            (SafetyIntrusion { what: a }, SafetyIntrusion { what: b }) => a == b,
            (a, b) => std::mem::discriminant(a) == std::mem::discriminant(b),
        }
    }
}

impl fmt::Display for Cause {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Cause::NotArmed => write!(f, "not armed yet"),
            Cause::Operator => write!(f, "operator stop"),
            Cause::ProcessDown { process, down_ms } => {
                write!(f, "process {process} down for {down_ms} ms")
            }
            Cause::StaleInput { input, age_ms } => {
                write!(f, "input {input} stale: newest sample {age_ms} ms old")
            }
            Cause::DriveFault { drive, code } => write!(f, "drive {drive} fault code {code:#06x}"),
            Cause::RtkFixLost { input, lost_ms } => {
                write!(f, "RTK fixed solution of {input} lost for {lost_ms} ms")
            }
            Cause::SyncError { tower, error_mm } => {
                write!(f, "tower {tower} sync error {error_mm} mm beyond limit")
            }
            Cause::LowDelivery { input } => write!(
                f,
                "input {input} stale: its bridge delivers less than its minimum share of the device's messages"
            ),
            Cause::ReceiverClockAhead { input } => write!(
                f,
                "input {input} refused: the receiver's clock is ahead of the host clock \
                 beyond the clock-discipline tolerance ([clock] max_lead_ms)"
            ),
            Cause::SyncAtStandstill {
                tower,
                predicted_mm,
            } => write!(
                f,
                "tower {tower} would stand still at {predicted_mm} mm of sync error, beyond the field limit less the stop margin"
            ),
            Cause::LatencyOverBudget { latency_ms } => {
                write!(f, "sensor-to-actuator latency {latency_ms} ms over budget")
            }
            Cause::KernelStop { code, detail } => write!(
                f,
                "kernel stopped the machine: {}",
                fieldctl_ipc::StopText {
                    reason: *code as u8,
                    detail: *detail
                }
            ),
            Cause::SwapFailed { bridge, reason } => {
                write!(f, "hot swap of {bridge} failed: {reason}")
            }
            Cause::SafetyIntrusion { what } => write!(f, "safety intrusion: {what}"),
            Cause::JobDone => write!(f, "job done"),
            Cause::Shutdown => write!(f, "shutdown"),
        }
    }
}

/// The safety state.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "state", rename_all = "snake_case")]
pub enum SafetyState {
    Armed { since_ms: u64 },
    SafeStopped { cause: Cause, since_ms: u64 },
}

impl SafetyState {
    pub fn is_armed(&self) -> bool {
        matches!(self, SafetyState::Armed { .. })
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ArmError {
    #[error("re-arm refused: {0} (still active)")]
    CausePersists(Cause),
}

fn ms(d: Duration) -> u64 {
    d.as_millis() as u64
}

fn ms32(d: Duration) -> u32 {
    d.as_millis().min(u32::MAX as u128) as u32
}

/// Latched safety state.
#[derive(Debug, Clone)]
pub struct Latch {
    state: SafetyState,
    /// Every transition, for the final report.
    events: Vec<Event>,
}

#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Event {
    pub at_ms: u64,
    pub state: SafetyState,
}

impl Default for Latch {
    fn default() -> Self {
        Self::new()
    }
}

impl Latch {
    pub fn new() -> Self {
        Latch {
            state: SafetyState::SafeStopped {
                cause: Cause::NotArmed,
                since_ms: 0,
            },
            events: Vec::new(),
        }
    }

    pub fn state(&self) -> &SafetyState {
        &self.state
    }

    pub fn events(&self) -> &[Event] {
        &self.events
    }

    fn set(&mut self, now: Duration, state: SafetyState) {
        self.events.push(Event {
            at_ms: ms(now),
            state: state.clone(),
        });
        self.state = state;
    }

    /// Feeds the active conditions; returns true if this call latched a safe stop.
    /// While stopped, new conditions do not replace the first cause.
    pub fn update(&mut self, now: Duration, active: &[Cause]) -> bool {
        if self.state.is_armed()
            && let Some(c) = active.first()
        {
            self.set(
                now,
                SafetyState::SafeStopped {
                    cause: c.clone(),
                    since_ms: ms(now),
                },
            );
            return true;
        }
        false
    }

    /// Operator stop; always accepted. Returns true if it changed the state.
    pub fn stop(&mut self, now: Duration, cause: Cause) -> bool {
        if self.state.is_armed() {
            self.set(
                now,
                SafetyState::SafeStopped {
                    cause,
                    since_ms: ms(now),
                },
            );
            true
        } else {
            false
        }
    }

    /// Operator re-arm; refused while any stop condition is active.
    pub fn arm(&mut self, now: Duration, active: &[Cause]) -> Result<(), ArmError> {
        if let Some(c) = active.first() {
            return Err(ArmError::CausePersists(c.clone()));
        }
        if !self.state.is_armed() {
            self.set(now, SafetyState::Armed { since_ms: ms(now) });
        }
        Ok(())
    }
}

/// Thresholds in wall-clock time.
#[derive(Debug, Clone, Copy)]
pub struct Limits {
    pub budget: Duration,
    pub process_return: Duration,
    pub heartbeat_deadline: Duration,
    pub rtk_fix_grace: Duration,
    pub sync_limit_m: f64,
    /// Predicted sync at standstill trips at `sync_limit_m` less this, m.
    pub sync_stop_margin_m: f64,
    /// A (re)started process must send its first heartbeat within this, else it is
    /// killed and restarted. Not scaled by K.
    pub startup_grace: Duration,
    /// Arming needs every input healthy for this long since its last fault (wall, not
    /// scaled by K: the bridges judge delivery over real time).
    pub health_window: Duration,
}

/// Default [`Limits::startup_grace`].
pub const STARTUP_GRACE: Duration = Duration::from_secs(10);

impl From<crate::config::Budget> for Limits {
    fn from(b: crate::config::Budget) -> Self {
        Limits {
            budget: b.total,
            process_return: b.bridge_return,
            heartbeat_deadline: b.heartbeat_deadline,
            rtk_fix_grace: b.rtk_fix_grace,
            sync_limit_m: b.sync_limit_m,
            sync_stop_margin_m: b.sync_stop_margin_m,
            startup_grace: STARTUP_GRACE,
            health_window: b.health_window,
        }
    }
}

#[derive(Debug, Clone, Default)]
struct ProcWatch {
    alive: bool,
    last_heartbeat: Option<Duration>,
    /// When the process was last seen dead or hung; None while healthy.
    down_since: Option<Duration>,
    /// It cannot be back within the return window (no restart, a longer backoff, or
    /// hung and killed): the stop condition holds at once.
    lost: bool,
    /// Liveness is not judged while a swap is in progress (the swap has its own deadline).
    exempt: bool,
    /// The process publishes heartbeats.
    hb_expected: bool,
    /// A heartbeat arrived since the process was (re)started (arming needs it).
    hb_seen: bool,
    /// When the process was (re)started.
    started_at: Duration,
}

#[derive(Debug, Clone, Default)]
struct InputWatch {
    /// Wall time at which the newest sample was received (by its bridge).
    newest_rx: Option<Duration>,
    fixed: bool,
    fix_lost_since: Option<Duration>,
    /// Only GNSS inputs have a fix.
    has_fix: bool,
    /// At least one sample arrived (arming needs it).
    seen: bool,
    /// Staleness limit; None = the budget.
    limit: Option<Duration>,
    /// Supervisor time of its first sample: the start of its first health window.
    first_at: Option<Duration>,
}

/// An input's health for arming: the last time it was seen unhealthy, and why.
#[derive(Debug, Clone, Default)]
struct InputHealth {
    last_bad: Option<(Duration, String)>,
}

/// An input not yet healthy for a full health window: arming waits for it.
#[derive(Debug, Clone, PartialEq)]
pub struct Unsettled {
    pub input: String,
    /// Healthy (delivering at its thresholds) for this long.
    pub healthy_for: Duration,
    pub window: Duration,
    /// Its last fault, None if it never had one (its first window since delivering).
    pub last_fault: Option<String>,
}

impl Unsettled {
    pub fn left(&self) -> Duration {
        self.window.saturating_sub(self.healthy_for)
    }
}

impl fmt::Display for Unsettled {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{} healthy for {:.1} s of the {:.1} s window, {:.1} s left",
            self.input,
            self.healthy_for.as_secs_f64(),
            self.window.as_secs_f64(),
            self.left().as_secs_f64()
        )?;
        match &self.last_fault {
            Some(w) => write!(f, " (last fault: {w})"),
            None => write!(f, " (since its first sample)"),
        }
    }
}

/// Evaluates the stop conditions from observations. Pure.
#[derive(Debug, Clone)]
pub struct Monitor {
    limits: Limits,
    procs: BTreeMap<String, ProcWatch>,
    inputs: BTreeMap<String, InputWatch>,
    drive_faults: BTreeMap<String, u32>,
    sync_errors_m: BTreeMap<u32, f64>,
    /// Predicted sync error at standstill per tower, m (only while the kernel has one).
    stop_sync_m: BTreeMap<u32, f64>,
    /// Inputs whose bridge says it delivers too little.
    undelivered: std::collections::BTreeSet<String>,
    /// Inputs whose bridge refuses them for a receiver clock ahead of the host's.
    clock_ahead: std::collections::BTreeSet<String>,
    worst_latency: Option<Duration>,
    kernel_stop: Option<(u32, u32)>,
    /// (bridge, reason) of a failed swap.
    swap_failed: Option<(String, String)>,
    /// Safety intrusions by key (a second publisher, forged states seen by a process).
    intrusions: BTreeMap<String, String>,
    /// Conditions that keep arming off without being stop causes (e.g. a drive that has
    /// not answered its first poll yet), by key.
    pending: BTreeMap<String, String>,
    /// Per input: the process whose bridge delivers it (its death is the input's fault).
    input_process: BTreeMap<String, String>,
    /// Inputs whose bridge flags implausible solutions (heartbeat `IMPLAUSIBLE_INPUT`).
    implausible: std::collections::BTreeSet<String>,
    /// Per input: its last fault, for the health window of arming.
    health: BTreeMap<String, InputHealth>,
}

impl Monitor {
    pub fn new(limits: Limits) -> Self {
        Monitor {
            limits,
            procs: BTreeMap::new(),
            inputs: BTreeMap::new(),
            drive_faults: BTreeMap::new(),
            sync_errors_m: BTreeMap::new(),
            stop_sync_m: BTreeMap::new(),
            undelivered: std::collections::BTreeSet::new(),
            clock_ahead: std::collections::BTreeSet::new(),
            worst_latency: None,
            kernel_stop: None,
            swap_failed: None,
            intrusions: BTreeMap::new(),
            pending: BTreeMap::new(),
            input_process: BTreeMap::new(),
            implausible: std::collections::BTreeSet::new(),
            health: BTreeMap::new(),
        }
    }

    pub fn limits(&self) -> Limits {
        self.limits
    }

    /// Registers a process to watch; `now` starts its first heartbeat deadline. A process
    /// without a heartbeat is judged by OS liveness alone.
    pub fn watch_process(&mut self, name: &str, now: Duration, heartbeats: bool) {
        self.procs.insert(
            name.to_string(),
            ProcWatch {
                alive: true,
                last_heartbeat: heartbeats.then_some(now),
                down_since: None,
                lost: false,
                exempt: false,
                hb_expected: heartbeats,
                hb_seen: !heartbeats,
                started_at: now,
            },
        );
    }

    /// Whether the process is running and (if it heartbeats) on time.
    pub fn healthy(&self, name: &str, now: Duration) -> bool {
        self.procs.get(name).is_some_and(|p| {
            p.alive
                && p.down_since.is_none()
                && p.last_heartbeat
                    .is_none_or(|t| now.saturating_sub(t) <= self.limits.heartbeat_deadline)
        })
    }

    pub fn unwatch_process(&mut self, name: &str) {
        self.procs.remove(name);
    }

    /// The OS reports the process (or its iceoryx2 node) dead.
    pub fn process_died(&mut self, name: &str, now: Duration) {
        if let Some(p) = self.procs.get_mut(name) {
            p.alive = false;
            p.down_since.get_or_insert(now);
        }
    }

    /// The process died and cannot be back within the return window (no restart, or a
    /// restart backoff longer than the window): the stop condition holds at once.
    pub fn process_lost(&mut self, name: &str, now: Duration) {
        if let Some(p) = self.procs.get_mut(name) {
            p.alive = false;
            p.down_since.get_or_insert(now);
            p.lost = true;
        }
    }

    /// A hung process (heartbeat deadline missed while the OS says it runs) is being
    /// killed: down since its last heartbeat, and not back within the window.
    pub fn process_hung(&mut self, name: &str, now: Duration) {
        if let Some(p) = self.procs.get_mut(name) {
            let seen = if p.hb_seen { p.last_heartbeat } else { None };
            let since = seen.unwrap_or(p.started_at).min(now);
            p.alive = false;
            p.down_since = Some(p.down_since.map_or(since, |d| d.min(since)));
            p.lost = true;
        }
    }

    /// A (re)started process; it must heartbeat to count as back.
    pub fn process_started(&mut self, name: &str, now: Duration) {
        if let Some(p) = self.procs.get_mut(name) {
            p.alive = true;
            p.hb_seen = !p.hb_expected;
            p.started_at = now;
        }
    }

    pub fn heartbeat(&mut self, name: &str, now: Duration) {
        if let Some(p) = self.procs.get_mut(name) {
            p.last_heartbeat = Some(now);
            p.hb_seen = true;
            if p.alive {
                p.down_since = None;
                p.lost = false;
            }
        }
    }

    /// A process without heartbeats counts as back as soon as it runs.
    pub fn process_running(&mut self, name: &str) {
        if let Some(p) = self.procs.get_mut(name)
            && p.last_heartbeat.is_none()
        {
            p.alive = true;
            p.down_since = None;
            p.lost = false;
        }
    }

    pub fn set_exempt(&mut self, name: &str, exempt: bool, now: Duration) {
        if let Some(p) = self.procs.get_mut(name) {
            p.exempt = exempt;
            if !exempt {
                // the swap handed over: the new process must keep heartbeating from here
                if p.last_heartbeat.is_some() {
                    p.last_heartbeat = Some(now);
                }
                p.down_since = None;
                p.lost = false;
                p.alive = true;
            }
        }
    }

    /// Name of every process whose heartbeat is overdue while the OS says it runs (hung).
    pub fn hung(&self, now: Duration) -> Vec<String> {
        self.procs
            .iter()
            .filter(|(_, p)| {
                p.alive
                    && !p.exempt
                    && p.hb_expected
                    && if p.hb_seen {
                        p.last_heartbeat
                            .is_some_and(|t| now.saturating_sub(t) > self.limits.heartbeat_deadline)
                    } else {
                        // still starting up: a first heartbeat may take a while (ports,
                        // devices), the machine is stopped meanwhile anyway
                        now.saturating_sub(p.started_at) > self.limits.startup_grace
                    }
            })
            .map(|(n, _)| n.clone())
            .collect()
    }

    /// An input sample, with its receive time converted to supervisor wall time.
    pub fn sample(&mut self, input: &str, rx: Duration, rtk_fixed: Option<bool>, now: Duration) {
        let w = self.inputs.entry(input.to_string()).or_default();
        w.seen = true;
        w.first_at.get_or_insert(now);
        if w.newest_rx.is_none_or(|t| rx > t) {
            w.newest_rx = Some(rx);
        }
        if let Some(fixed) = rtk_fixed {
            w.has_fix = true;
            if fixed {
                w.fix_lost_since = None;
            } else if w.fixed || w.fix_lost_since.is_none() {
                w.fix_lost_since.get_or_insert(now);
            }
            w.fixed = fixed;
        }
    }

    /// Declares an input that must deliver; its age counts from `now` until its first
    /// sample. `limit`: its staleness limit (wall), None = the budget.
    pub fn expect_input(&mut self, input: &str, now: Duration, limit: Option<Duration>) {
        let w = self.inputs.entry(input.to_string()).or_default();
        w.newest_rx.get_or_insert(now);
        w.limit = limit;
    }

    /// The drives that report a fault now, with their codes.
    pub fn drive_faults(&self) -> Vec<(String, u32)> {
        self.drive_faults
            .iter()
            .map(|(d, c)| (d.clone(), *c))
            .collect()
    }

    pub fn drive_fault(&mut self, drive: &str, code: u32) {
        if code == 0 {
            self.drive_faults.remove(drive);
        } else {
            self.drive_faults.insert(drive.to_string(), code);
        }
    }

    pub fn sync_error(&mut self, tower: u32, error_m: f64) {
        self.sync_errors_m.insert(tower, error_m);
    }

    /// Whether the bridge of `input` delivers less than its configured share.
    pub fn undelivered(&mut self, input: &str, low: bool) {
        if low {
            self.undelivered.insert(input.to_string());
        } else {
            self.undelivered.remove(input);
        }
    }

    /// Whether the bridge of `input` says its receiver's clock is ahead of the host's
    /// (heartbeat `CLOCK_AHEAD`).
    pub fn receiver_clock_ahead(&mut self, input: &str, ahead: bool) {
        if ahead {
            self.clock_ahead.insert(input.to_string());
        } else {
            self.clock_ahead.remove(input);
        }
    }

    /// The kernel's predicted sync error at standstill of `tower` (None: no prediction
    /// now, e.g. while stopped; a stale figure must not hold a stop after it).
    pub fn sync_at_standstill(&mut self, tower: u32, predicted_m: Option<f64>) {
        match predicted_m {
            Some(v) => {
                self.stop_sync_m.insert(tower, v);
            }
            None => {
                self.stop_sync_m.remove(&tower);
            }
        }
    }

    pub fn latency(&mut self, worst: Option<Duration>) {
        self.worst_latency = worst;
    }

    /// Sets (Some) or clears (None) a safety intrusion under `key`.
    pub fn set_intrusion(&mut self, key: &str, what: Option<String>) {
        match what {
            Some(w) => {
                self.intrusions.insert(key.to_string(), w);
            }
            None => {
                self.intrusions.remove(key);
            }
        }
    }

    /// The intrusion under `key`, if active.
    pub fn intrusion(&self, key: &str) -> Option<String> {
        self.intrusions.get(key).cloned()
    }

    /// The kernel's own stop: (reason code, detail), or None.
    pub fn kernel_stop(&mut self, code: Option<(u32, u32)>) {
        self.kernel_stop = code;
    }

    /// A failed swap of `bridge` with its reason (or None: cleared).
    pub fn swap_failed(&mut self, failed: Option<(String, String)>) {
        self.swap_failed = failed;
    }

    /// What still keeps the stack from being armable although no stop condition is
    /// active: a process without its first heartbeat since (re)start, or an input that
    /// never delivered.
    /// Sets (Some) or clears (None) a readiness condition under `key`.
    pub fn set_pending(&mut self, key: &str, reason: Option<String>) {
        match reason {
            Some(r) => {
                self.pending.insert(key.to_string(), r);
            }
            None => {
                self.pending.remove(key);
            }
        }
    }

    /// `input` is delivered by process `process` (its bridge): while that is down or
    /// has not heartbeated since its restart, the input counts as unhealthy.
    pub fn input_of(&mut self, input: &str, process: &str) {
        self.input_process
            .insert(input.to_string(), process.to_string());
    }

    /// The bridge of `input` flags implausible solutions (or stopped flagging them).
    pub fn implausible(&mut self, input: &str, flagged: bool) {
        if flagged {
            self.implausible.insert(input.to_string());
        } else {
            self.implausible.remove(input);
        }
    }

    /// Every input unhealthy at `now`, with the first reason: stale, without an RTK
    /// fixed solution, delivering below its share, flagged implausible, a drive or
    /// wheel of it faulted or offline, or its bridge down. Not all of these are stop
    /// causes (a fix lost within its grace is not), but none is a sensor to arm on.
    pub fn unhealthy_inputs(&self, now: Duration) -> BTreeMap<String, String> {
        let l = &self.limits;
        let mut out = BTreeMap::new();
        let mut bad = |input: &str, why: String| {
            out.entry(input.to_string()).or_insert(why);
        };
        for (name, w) in &self.inputs {
            if let Some(rx) = w.newest_rx
                && w.seen
            {
                let age = now.saturating_sub(rx);
                if age > w.limit.unwrap_or(l.budget) {
                    bad(name, format!("stale: newest sample {} ms old", ms32(age)));
                }
            }
            if w.has_fix && w.fix_lost_since.is_some() {
                bad(name, "no RTK fixed solution".into());
            }
        }
        for input in &self.undelivered {
            bad(
                input,
                "its bridge delivers less than its minimum share of the device's messages".into(),
            );
        }
        for input in &self.implausible {
            bad(input, "its bridge refused implausible solutions".into());
        }
        // drives and wheels are keyed `<input>#<id>`
        for (drive, code) in &self.drive_faults {
            if let Some((input, _)) = drive.split_once('#') {
                bad(input, format!("drive {drive} fault code {code:#06x}"));
            }
        }
        for (key, why) in &self.pending {
            if let Some((input, _)) = key.split_once('#') {
                bad(input, why.clone());
            }
        }
        for (input, process) in &self.input_process {
            if let Some(p) = self.procs.get(process)
                && !p.exempt
                && (!p.alive || p.down_since.is_some() || !p.hb_seen)
            {
                bad(input, format!("its bridge {process} is down or restarting"));
            }
        }
        out
    }

    /// Notes the inputs unhealthy at `now` (called every supervisor tick): each one's
    /// health window starts again.
    pub fn note_health(&mut self, now: Duration) {
        for (input, why) in self.unhealthy_inputs(now) {
            self.health.entry(input).or_default().last_bad = Some((now, why));
        }
    }

    /// The input that keeps arming off longest because it has not been healthy for a
    /// whole [`Limits::health_window`] since its last fault (or since its first
    /// sample); None when every input has.
    pub fn unsettled(&self, now: Duration) -> Option<Unsettled> {
        let window = self.limits.health_window;
        let mut names: std::collections::BTreeSet<&String> = self.inputs.keys().collect();
        names.extend(self.health.keys());
        names
            .into_iter()
            .filter_map(|name| {
                let last = self.health.get(name).and_then(|h| h.last_bad.as_ref());
                let first = self.inputs.get(name).and_then(|w| w.first_at);
                // healthy from the later of its first sample and its last fault
                let from = match (last, first) {
                    (Some((t, _)), Some(f)) => (*t).max(f),
                    (Some((t, _)), None) => *t,
                    (None, Some(f)) => f,
                    (None, None) => return None, // not delivering: not_ready says so
                };
                let healthy_for = now.saturating_sub(from);
                (healthy_for < window).then(|| Unsettled {
                    input: name.clone(),
                    healthy_for,
                    window,
                    last_fault: last.map(|(_, w)| w.clone()),
                })
            })
            .max_by_key(Unsettled::left)
    }

    /// What keeps arming off besides an active stop cause, as the refusal says it:
    /// a process or input not ready, or an input not healthy for a whole window.
    pub fn arm_blocker(&self, now: Duration) -> Option<String> {
        if let Some(what) = self.not_ready() {
            return Some(format!("re-arm refused: {what}"));
        }
        self.unsettled(now).map(|u| format!("arm refused: {u}"))
    }

    pub fn not_ready(&self) -> Option<String> {
        if let Some(r) = self.pending.values().next() {
            return Some(r.clone());
        }
        for (name, p) in &self.procs {
            if !p.exempt && !p.hb_seen {
                return Some(format!("process {name} has not sent its first heartbeat"));
            }
        }
        for (name, w) in &self.inputs {
            if !w.seen {
                return Some(format!("input {name} has not delivered a sample yet"));
            }
        }
        None
    }

    /// Every stop condition active at `now`, most fundamental first.
    pub fn active(&self, now: Duration) -> Vec<Cause> {
        let l = &self.limits;
        let mut out = Vec::new();
        // first: an intrusion names the stop even when it also made inputs stale
        for what in self.intrusions.values() {
            out.push(Cause::SafetyIntrusion { what: what.clone() });
        }
        if let Some((b, r)) = &self.swap_failed {
            out.push(Cause::SwapFailed {
                bridge: b.clone(),
                reason: r.clone(),
            });
        }
        for (name, p) in &self.procs {
            if p.exempt {
                continue;
            }
            let hb_due = p.last_heartbeat.map(|t| t + l.heartbeat_deadline);
            let down = match (p.down_since, hb_due) {
                // dead: it may come back (restart) within the allowed time; the figure
                // is the time since it was last seen alive (its last heartbeat, else
                // when it was seen dead), not the window
                (Some(d), _) if p.lost || now.saturating_sub(d) >= l.process_return => {
                    let alive_at = match p.last_heartbeat {
                        Some(h) if p.hb_expected => h.min(d),
                        _ => d,
                    };
                    Some(now.saturating_sub(alive_at))
                }
                (Some(_), _) => None,
                // alive but silent past its deadline (hung, SIGSTOP): stop at once
                (None, Some(h)) if p.hb_seen && now > h => {
                    p.last_heartbeat.map(|t| now.saturating_sub(t))
                }
                _ => None,
            };
            if let Some(down) = down {
                out.push(Cause::ProcessDown {
                    process: name.clone(),
                    down_ms: ms32(down),
                });
            }
        }
        for (name, w) in &self.inputs {
            if let Some(rx) = w.newest_rx {
                let age = now.saturating_sub(rx);
                if age > w.limit.unwrap_or(l.budget) {
                    out.push(Cause::StaleInput {
                        input: name.clone(),
                        age_ms: ms32(age),
                    });
                }
            }
            if w.has_fix
                && let Some(since) = w.fix_lost_since
            {
                let lost = now.saturating_sub(since);
                if lost > l.rtk_fix_grace {
                    out.push(Cause::RtkFixLost {
                        input: name.clone(),
                        lost_ms: ms32(lost),
                    });
                }
            }
        }
        for (drive, code) in &self.drive_faults {
            out.push(Cause::DriveFault {
                drive: drive.clone(),
                code: *code,
            });
        }
        for (tower, e) in &self.sync_errors_m {
            if !e.is_finite() || e.abs() > l.sync_limit_m {
                let mm = if e.is_finite() {
                    (e * 1000.0).round() as i32
                } else {
                    i32::MAX
                };
                out.push(Cause::SyncError {
                    tower: *tower,
                    error_mm: mm,
                });
            }
        }
        for input in &self.undelivered {
            out.push(Cause::LowDelivery {
                input: input.clone(),
            });
        }
        for input in &self.clock_ahead {
            out.push(Cause::ReceiverClockAhead {
                input: input.clone(),
            });
        }
        let stop_limit = l.sync_limit_m - l.sync_stop_margin_m;
        for (tower, e) in &self.stop_sync_m {
            if !e.is_finite() || e.abs() > stop_limit {
                out.push(Cause::SyncAtStandstill {
                    tower: *tower,
                    predicted_mm: if e.is_finite() {
                        (e * 1000.0).round() as i32
                    } else {
                        i32::MAX
                    },
                });
            }
        }
        if let Some(lat) = self.worst_latency
            && lat > l.budget
        {
            out.push(Cause::LatencyOverBudget {
                latency_ms: ms32(lat),
            });
        }
        if let Some((code, detail)) = self.kernel_stop {
            out.push(Cause::KernelStop { code, detail });
        }

        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(ms: u64) -> Duration {
        Duration::from_millis(ms)
    }

    fn limits() -> Limits {
        Limits {
            budget: t(440),
            process_return: t(220),
            heartbeat_deadline: t(100),
            rtk_fix_grace: t(2000),
            sync_limit_m: 0.30,
            sync_stop_margin_m: 0.04,
            startup_grace: t(1000),
            health_window: t(3000),
        }
    }

    #[test]
    fn starts_stopped_and_arms_when_clear() {
        let mut l = Latch::new();
        assert_eq!(
            l.state(),
            &SafetyState::SafeStopped {
                cause: Cause::NotArmed,
                since_ms: 0
            }
        );
        l.arm(t(5), &[]).unwrap();
        assert!(l.state().is_armed());
    }

    #[test]
    fn latches_first_cause_and_refuses_rearm_while_it_persists() {
        let mut l = Latch::new();
        l.arm(t(0), &[]).unwrap();
        let fault = Cause::DriveFault {
            drive: "vfd1".into(),
            code: 0x21,
        };
        assert!(l.update(t(10), std::slice::from_ref(&fault)));
        // a second cause does not replace the first
        assert!(!l.update(t(20), &[Cause::Operator]));
        assert_eq!(
            l.state(),
            &SafetyState::SafeStopped {
                cause: fault.clone(),
                since_ms: 10
            }
        );
        assert_eq!(
            l.arm(t(30), std::slice::from_ref(&fault)),
            Err(ArmError::CausePersists(fault.clone()))
        );
        assert!(!l.state().is_armed());
        // the cause cleared: still latched until the operator re-arms
        assert!(!l.update(t(40), &[]));
        assert!(!l.state().is_armed());
        l.arm(t(50), &[]).unwrap();
        assert!(l.state().is_armed());
        assert_eq!(l.events().len(), 3);
    }

    #[test]
    fn process_death_trips_only_after_return_window() {
        let mut m = Monitor::new(limits());
        m.watch_process("rtk0", t(0), true);
        m.heartbeat("rtk0", t(50));
        m.process_died("rtk0", t(60));
        assert!(m.active(t(279)).is_empty());
        let a = m.active(t(281));
        // silent since its heartbeat at 50: 231 ms
        assert_eq!(
            a,
            vec![Cause::ProcessDown {
                process: "rtk0".into(),
                down_ms: 231
            }]
        );
        // restarted and heartbeating again: clear
        m.process_started("rtk0", t(290));
        m.heartbeat("rtk0", t(300));
        assert!(m.active(t(301)).is_empty());
    }

    #[test]
    fn a_process_that_cannot_be_back_in_time_trips_at_once() {
        let mut m = Monitor::new(limits());
        m.watch_process("rtk0", t(0), true);
        m.heartbeat("rtk0", t(990));
        m.process_lost("rtk0", t(1000));
        // the measured time since its last heartbeat, not the 220 ms window
        assert_eq!(
            m.active(t(1003)),
            vec![Cause::ProcessDown {
                process: "rtk0".into(),
                down_ms: 13
            }]
        );
        // it comes back after all: the condition clears with its first heartbeat
        m.process_started("rtk0", t(2000));
        m.heartbeat("rtk0", t(2100));
        assert!(m.active(t(2101)).is_empty());
    }

    #[test]
    fn back_in_time_is_no_stop() {
        let mut m = Monitor::new(limits());
        m.watch_process("vfd", t(0), true);
        m.process_died("vfd", t(100));
        m.process_started("vfd", t(150));
        m.heartbeat("vfd", t(250));
        m.heartbeat("vfd", t(340));
        assert!(m.active(t(400)).is_empty());
    }

    #[test]
    fn stopped_process_detected_by_heartbeat_deadline() {
        let mut m = Monitor::new(limits());
        m.watch_process("kernel", t(0), true);
        m.heartbeat("kernel", t(1000));
        assert!(m.hung(t(1100)).is_empty());
        assert_eq!(m.hung(t(1101)), vec!["kernel".to_string()]);
        // a hung process is not coming back by itself: the deadline miss trips at once
        assert!(m.active(t(1100)).is_empty());
        assert_eq!(
            m.active(t(1101)),
            vec![Cause::ProcessDown {
                process: "kernel".into(),
                down_ms: 101
            }]
        );
        // killed: still down since its last heartbeat, at once
        m.process_hung("kernel", t(1102));
        m.process_died("kernel", t(1104));
        assert_eq!(
            m.active(t(1110)),
            vec![Cause::ProcessDown {
                process: "kernel".into(),
                down_ms: 110
            }]
        );
    }

    #[test]
    fn not_ready_until_first_heartbeat_and_sample() {
        let mut m = Monitor::new(limits());
        m.watch_process("rtk0", t(0), true);
        m.watch_process("sim", t(0), false);
        m.expect_input("rtk/tower0", t(0), None);
        assert!(m.active(t(10)).is_empty());
        assert!(m.not_ready().unwrap().contains("rtk0"));
        m.heartbeat("rtk0", t(20));
        assert!(m.not_ready().unwrap().contains("rtk/tower0"));
        m.sample("rtk/tower0", t(25), Some(true), t(30));
        assert_eq!(m.not_ready(), None);
        m.set_pending("drive#1", Some("drive 1 offline".into()));
        assert_eq!(m.not_ready().as_deref(), Some("drive 1 offline"));
        m.set_pending("drive#1", None);
        assert_eq!(m.not_ready(), None);
        // a restarted process needs a new heartbeat; it is not hung while starting up
        m.process_died("rtk0", t(40));
        m.process_started("rtk0", t(300));
        assert!(m.not_ready().unwrap().contains("rtk0"));
        assert!(m.hung(t(1299)).is_empty());
        assert_eq!(m.hung(t(1301)), vec!["rtk0".to_string()]);
    }

    #[test]
    fn stale_input_over_budget() {
        let mut m = Monitor::new(limits());
        m.sample("rtk0", t(1000), Some(true), t(1010));
        assert!(m.active(t(1440)).is_empty());
        let a = m.active(t(1441));
        assert_eq!(
            a,
            vec![Cause::StaleInput {
                input: "rtk0".into(),
                age_ms: 441
            }]
        );
        // an older sample arriving late does not make the input fresh
        m.sample("rtk0", t(900), Some(true), t(1450));
        assert!(!m.active(t(1450)).is_empty());
        // a slow sensor with its own limit
        m.expect_input("rtk0", t(0), Some(t(1000)));
        assert!(m.active(t(1999)).is_empty());
        assert!(!m.active(t(2001)).is_empty());
    }

    #[test]
    fn rtk_fix_grace() {
        let mut m = Monitor::new(limits());
        m.sample("rtk0", t(0), Some(true), t(0));
        m.sample("rtk0", t(100), Some(false), t(100));
        for k in 2..=21 {
            m.sample("rtk0", t(k * 100), Some(false), t(k * 100));
        }
        assert!(m.active(t(2100)).is_empty(), "{:?}", m.active(t(2100)));
        m.sample("rtk0", t(2200), Some(false), t(2200));
        assert!(matches!(
            &m.active(t(2200))[..],
            [Cause::RtkFixLost { lost_ms: 2100, .. }]
        ));
        m.sample("rtk0", t(2300), Some(true), t(2300));
        assert!(m.active(t(2300)).is_empty());
    }

    #[test]
    fn sync_error_limit_both_signs_and_nan() {
        let mut m = Monitor::new(limits());
        m.sync_error(1, 0.29);
        m.sync_error(2, -0.29);
        assert!(m.active(t(0)).is_empty());
        m.sync_error(2, -0.31);
        assert_eq!(
            m.active(t(0)),
            vec![Cause::SyncError {
                tower: 2,
                error_mm: -310
            }]
        );
        m.sync_error(2, f64::NAN);
        assert!(matches!(
            &m.active(t(0))[..],
            [Cause::SyncError { tower: 2, .. }]
        ));
    }

    #[test]
    fn an_rtk_bridge_delivering_too_little_is_a_stale_input() {
        let mut m = Monitor::new(limits());
        m.undelivered("rtk/tower2", true);
        let a = m.active(t(0));
        assert_eq!(
            a,
            vec![Cause::LowDelivery {
                input: "rtk/tower2".into()
            }]
        );
        assert!(a[0].to_string().contains("rtk/tower2 stale"), "{}", a[0]);
        m.undelivered("rtk/tower2", false);
        assert!(m.active(t(0)).is_empty());
    }

    #[test]
    fn a_receiver_clock_ahead_stops_latches_and_refuses_rearm_while_it_lasts() {
        let mut m = Monitor::new(limits());
        let mut latch = Latch::new();
        latch.arm(t(0), &m.active(t(0))).unwrap();
        m.receiver_clock_ahead("rtk/tower1", true);
        let a = m.active(t(1));
        assert_eq!(
            a,
            vec![Cause::ReceiverClockAhead {
                input: "rtk/tower1".into()
            }]
        );
        assert_eq!(a[0].code(), 16);
        let text = a[0].to_string();
        assert!(
            text.contains("rtk/tower1") && text.contains("clock"),
            "{text}"
        );
        latch.update(t(1), &a);
        assert!(matches!(
            latch.state(),
            SafetyState::SafeStopped {
                cause: Cause::ReceiverClockAhead { .. },
                ..
            }
        ));
        // Re-arm is refused while the bridge still says so, allowed once it stops.
        assert!(latch.arm(t(2), &m.active(t(2))).is_err());
        m.receiver_clock_ahead("rtk/tower1", false);
        assert!(m.active(t(3)).is_empty());
        latch.arm(t(3), &m.active(t(3))).unwrap();
        assert!(latch.state().is_armed());
    }

    #[test]
    fn field_limit_acts_on_the_predicted_standstill() {
        let mut m = Monitor::new(limits());
        // measured well inside, but the coast would carry tower 3 to 27 cm
        m.sync_error(3, 0.12);
        m.sync_at_standstill(3, Some(0.25));
        assert!(m.active(t(0)).is_empty(), "0.25 is inside 0.30 - 0.04");
        m.sync_at_standstill(3, Some(-0.27));
        assert_eq!(
            m.active(t(0)),
            vec![Cause::SyncAtStandstill {
                tower: 3,
                predicted_mm: -270
            }]
        );
        assert!(
            m.active(t(0))[0].to_string().contains("-270 mm"),
            "{}",
            m.active(t(0))[0]
        );
        // no prediction (machine stopped): the figure of before does not persist
        m.sync_at_standstill(3, None);
        assert!(m.active(t(0)).is_empty());
    }

    #[test]
    fn drive_fault_and_latency() {
        let mut m = Monitor::new(limits());
        m.drive_fault("vfd0", 7);
        m.latency(Some(t(300)));
        assert_eq!(
            m.active(t(0)),
            vec![Cause::DriveFault {
                drive: "vfd0".into(),
                code: 7
            }]
        );
        m.drive_fault("vfd0", 0);
        m.latency(Some(t(441)));
        assert_eq!(
            m.active(t(0)),
            vec![Cause::LatencyOverBudget { latency_ms: 441 }]
        );
    }

    #[test]
    fn exempt_process_not_judged() {
        let mut m = Monitor::new(limits());
        m.watch_process("rtk0", t(0), true);
        m.set_exempt("rtk0", true, t(0));
        m.process_died("rtk0", t(10));
        assert!(m.active(t(1000)).is_empty());
        assert!(m.hung(t(1000)).is_empty());
        m.set_exempt("rtk0", false, t(1000));
        assert!(m.active(t(1100)).is_empty());
    }

    /// Feeds `inputs` a fresh sample every 50 ms from `from` to `to` (ms) and notes the
    /// health every tick, as the supervisor loop does.
    fn deliver(m: &mut Monitor, inputs: &[&str], from: u64, to: u64) {
        let mut now = from;
        while now <= to {
            for i in inputs {
                m.sample(i, t(now), Some(true), t(now));
            }
            m.note_health(t(now));
            now += 50;
        }
    }

    #[test]
    fn arming_waits_a_whole_health_window_after_an_input_fault() {
        let mut m = Monitor::new(limits());
        m.expect_input("rtk/tower2", t(0), None);
        deliver(&mut m, &["rtk/tower2"], 0, 1000);
        // the first window counts from the first sample
        let u = m.unsettled(t(1000)).expect("inside the first window");
        assert_eq!(u.input, "rtk/tower2");
        assert_eq!(u.healthy_for, t(1000));
        assert!(u.to_string().ends_with("(since its first sample)"), "{u}");
        deliver(&mut m, &["rtk/tower2"], 1050, 4000);
        assert_eq!(m.unsettled(t(4000)), None);
        assert_eq!(m.arm_blocker(t(4000)), None);

        // the bridge says it delivers too little for 500 ms, then recovers
        m.undelivered("rtk/tower2", true);
        deliver(&mut m, &["rtk/tower2"], 4050, 4500);
        m.undelivered("rtk/tower2", false);
        deliver(&mut m, &["rtk/tower2"], 4550, 5700);
        assert!(m.active(t(5700)).is_empty(), "the fault itself is over");
        let refusal = m.arm_blocker(t(5700)).expect("refused inside the window");
        assert_eq!(
            refusal,
            "arm refused: rtk/tower2 healthy for 1.2 s of the 3.0 s window, 1.8 s left \
             (last fault: its bridge delivers less than its minimum share of the device's messages)"
        );
        // the latch takes the arm once the window is over, not before
        let mut latch = Latch::new();
        assert!(m.arm_blocker(t(7450)).is_some());
        deliver(&mut m, &["rtk/tower2"], 5750, 7550);
        assert_eq!(
            m.arm_blocker(t(7500)),
            None,
            "3.0 s after the last fault at 4.5 s"
        );
        latch.arm(t(7500), &m.active(t(7500))).unwrap();
        assert!(latch.state().is_armed());
    }

    #[test]
    fn a_second_input_faulting_resets_only_its_own_window() {
        let mut m = Monitor::new(limits());
        let both = ["rtk/tower1", "rtk/tower2"];
        deliver(&mut m, &both, 0, 3000);
        // tower1 goes stale (no sample 1000 ms) at 3.0 s; tower2 keeps delivering
        deliver(&mut m, &["rtk/tower2"], 3050, 4000);
        deliver(&mut m, &both, 4050, 5000);
        let u = m.unsettled(t(5000)).expect("tower1 inside its window");
        assert_eq!(u.input, "rtk/tower1");
        assert!(u.last_fault.as_deref().unwrap().starts_with("stale"), "{u}");
        // tower2 loses its fix at 6.0 s for 100 ms (inside the grace: no stop)
        deliver(&mut m, &both, 5050, 5950);
        m.sample("rtk/tower2", t(6000), Some(false), t(6000));
        m.note_health(t(6000));
        m.sample("rtk/tower2", t(6100), Some(true), t(6100));
        deliver(&mut m, &both, 6100, 7000);
        assert!(m.active(t(7000)).is_empty());
        // tower1's window (last fault at 4.0 s) ends at 7.0 s; tower2's at 9.0 s
        let u = m.unsettled(t(7000)).expect("tower2 inside its window");
        assert_eq!(u.input, "rtk/tower2");
        assert_eq!(u.left(), t(2000));
        assert_eq!(u.last_fault.as_deref(), Some("no RTK fixed solution"));
        deliver(&mut m, &both, 7050, 9000);
        assert_eq!(m.unsettled(t(9000)), None);
    }

    #[test]
    fn a_faulted_drive_or_a_restarting_bridge_is_an_unhealthy_input() {
        let mut m = Monitor::new(limits());
        m.watch_process("vfd", t(0), true);
        m.input_of("drive/rs485-0", "vfd");
        m.heartbeat("vfd", t(10));
        m.sample("drive/rs485-0", t(10), None, t(10));
        m.drive_fault("drive/rs485-0#3", 0x12);
        let bad = m.unhealthy_inputs(t(20));
        assert_eq!(
            bad.get("drive/rs485-0").map(String::as_str),
            Some("drive drive/rs485-0#3 fault code 0x0012")
        );
        m.drive_fault("drive/rs485-0#3", 0);
        assert!(m.unhealthy_inputs(t(30)).is_empty());
        // the bridge restarts: unhealthy until its first heartbeat
        m.process_died("vfd", t(40));
        m.process_started("vfd", t(50));
        m.sample("drive/rs485-0", t(60), None, t(60));
        assert!(m.unhealthy_inputs(t(60))["drive/rs485-0"].contains("bridge vfd"));
        m.heartbeat("vfd", t(70));
        assert!(m.unhealthy_inputs(t(70)).is_empty());
        // an implausible solution flagged by its bridge
        m.implausible("rtk/tower0", true);
        assert_eq!(
            m.unhealthy_inputs(t(80))
                .get("rtk/tower0")
                .map(String::as_str),
            Some("its bridge refused implausible solutions")
        );
    }
}
