//! The `vfd-bridge` process loop: iceoryx2 in (`drive/<bus>/cmd`, `safety`), Modbus
//! RTU on one link (serial RS-485 or a TCP stream to a transparent DTU), iceoryx2 out
//! (`drive/<bus>/status`, `hb/vfd-bridge/<id>`).
//!
//! The loop never blocks longer than [`MAX_WAIT`] (a bounded `poll(2)` on the link),
//! so commands, safety changes and SIGTERM are seen within a few ms. On
//! SIGTERM/SIGINT every drive is written its stop command (bounded retries) before
//! the process exits; a drive that cannot be reached is logged.
//!
//! A held `Armed` safety state that no sample has refreshed for `safety_stale_ms`
//! (machine time) is obeyed as `SafeStopped`: every drive is written its stop, as on a
//! safety stop, until a fresh safety sample arrives ([`super::safety_watch`]). One
//! warning on the change, heartbeat health `STALE_INPUT | DEGRADED` meanwhile.
//!
//! An operator's fault reset (`fieldctl reset-faults`) reaches the bridge as a new
//! `fault_reset_seq` in the safety state; while that state is `SafeStopped` every
//! drive whose active fault is its map's comm-loss fault gets the map's fault-reset
//! command ([`VfdBus::on_fault_reset_seq`]). The first value a (re)started bridge sees
//! is its baseline, not an order. Each reset and each refusal is logged.
//!
//! The age check at the last point (`vfd_bus`): a run setpoint that could not be
//! acknowledged within `budget_ms` of its source epoch gets its drive's safe command
//! instead; counted in `DriveStatus.late_setpoints`, late acknowledgements in
//! `late_acks`, and heartbeat health `LATE_SETPOINT | DEGRADED` for 5 s after either.
//!
//! The first `DriveStatus` goes out once every drive's state is known (polled once,
//! or found offline; see `vfd_bus`), never the all-offline zero value.
//!
//! A serial bus is mastered by one process at a time (the serial open locks the
//! port): at start the bridge waits up to [`PORT_WAIT`] for a previous holder to exit
//! ([`port_lock::wait_until_free`]), heartbeating with `OK | STALE_INPUT`. So a
//! hot-swap replacement can be started while the old bridge still serves (the
//! supervisor's `port_lock`); it takes the bus the moment the old one has released
//! it. SIGTERM while waiting exits at once (no drive was driven).

use std::time::Duration;

use fieldctl_ipc::{
    DriveCommand, DriveStatus, Names, Role, SafetyMode, SafetyState, health, ports,
    time::monotonic_ns,
};
use iceoryx2::prelude::SignalHandlingMode;

use super::modbus::MAX_FRAME;
use super::port_lock;
use super::process::{BridgeError, Heartbeater};
use super::safety_watch::{self, SafetyWatch};
use super::vfd_bus::{BusCounters, ResetOrder, VfdBus};
use super::vfd_config::VfdConfig;
use crate::transport::{self, Link, ReadOutcome};

/// Longest single wait on the link.
pub const MAX_WAIT: Duration = Duration::from_millis(5);
/// Status is published at least this often even if nothing changed.
const STATUS_PERIOD_NS: u64 = 100_000_000;
// A request is a few ms on the wire; a peer that does not take it in 50 ms is stuck,
// and the loop (heartbeats, safety) must not wait on it longer.
const WRITE_TIMEOUT: Duration = Duration::from_millis(50);
/// Longest time spent stopping the drives after SIGTERM.
const SHUTDOWN_BUDGET_MS: u64 = 1200;
/// Longest wait at start for the serial port's previous holder to exit: its stop
/// (at most [`SHUTDOWN_BUDGET_MS`] after its SIGTERM) or the supervisor's SIGKILL after 1.5 s.
pub const PORT_WAIT: Duration = Duration::from_secs(3);

/// What the run ended with.
#[derive(Debug, Clone, Copy)]
pub struct RunSummary {
    pub counters: BusCounters,
    /// Times the held `Armed` safety state went stale (treated as `SafeStopped`).
    pub safety_stale_events: u64,
    /// Every drive acknowledged the final stop.
    pub all_stopped: bool,
}

/// One bus step; false if the link failed (closed, read or write error).
fn io_step(
    bus: &mut VfdBus,
    link: &mut dyn Link,
    out: &mut [u8; MAX_FRAME],
    rx: &mut [u8],
) -> bool {
    let now = monotonic_ns();
    if let Some(n) = bus.next_request(now, out) {
        // A late reply to an abandoned request must not be taken for this one.
        let _ = link.discard_input();
        if let Err(e) = link.write_all_timeout(&out[..n], WRITE_TIMEOUT) {
            tracing::debug!(error = %e, "write failed");
            bus.link_lost(monotonic_ns());
            std::thread::sleep(MAX_WAIT);
            return false;
        }
    }
    let now = monotonic_ns();
    let wait_ns = bus
        .next_wakeup_ns(now)
        .saturating_sub(now)
        .min(MAX_WAIT.as_nanos() as u64);
    match link.read_timeout(rx, Duration::from_nanos(wait_ns)) {
        Ok(ReadOutcome::Data(n)) => bus.on_bytes(&rx[..n], monotonic_ns()),
        Ok(ReadOutcome::Timeout) => bus.poll(monotonic_ns()),
        Ok(ReadOutcome::Closed) => {
            bus.link_lost(monotonic_ns());
            std::thread::sleep(MAX_WAIT);
            return false;
        }
        Err(e) => {
            tracing::debug!(error = %e, "read failed");
            bus.link_lost(monotonic_ns());
            std::thread::sleep(MAX_WAIT);
            return false;
        }
    }
    true
}

/// A serial port that failed (USB adapter unplugged, the emulator's pty gone) is
/// reopened at its configured path every [`REOPEN_PERIOD_NS`]; managed TCP links
/// reconnect by themselves.
struct Reopen {
    failures_in_row: u32,
    next_try_ns: u64,
}

const REOPEN_PERIOD_NS: u64 = 500_000_000;

impl Reopen {
    fn after_step(&mut self, ok: bool, cfg: &VfdConfig, link: &mut Box<dyn Link>) {
        if ok {
            self.failures_in_row = 0;
            return;
        }
        self.failures_in_row += 1;
        let now = monotonic_ns();
        if !matches!(cfg.transport, transport::TransportSpec::Serial(_))
            || self.failures_in_row < 3
            || now < self.next_try_ns
        {
            return;
        }
        self.next_try_ns = now + REOPEN_PERIOD_NS;
        match transport::open(&cfg.transport) {
            Ok(l) => {
                tracing::info!(link = %l.describe(), "serial link reopened");
                *link = l;
                self.failures_in_row = 0;
            }
            Err(e) => tracing::debug!(error = %e, "serial link reopen failed"),
        }
    }
}

fn log_reset_order(order: &ResetOrder) {
    match order {
        ResetOrder::Baseline(seq) => {
            tracing::debug!(fault_reset_seq = seq, "fault reset baseline (not an order)")
        }
        ResetOrder::Unchanged => {}
        ResetOrder::WhileArmed(seq) => tracing::warn!(
            fault_reset_seq = seq,
            "fault reset order while armed: ignored (drives are reset only while safe-stopped)"
        ),
        ResetOrder::Ordered(seq, drives) => {
            tracing::info!(
                fault_reset_seq = seq,
                faulted = drives.len(),
                "operator fault reset"
            );
            for d in drives {
                let code = format_args!("{:#06x}", d.code);
                if d.reset {
                    tracing::info!(drive = d.drive_id, slave = d.slave, code = %code,
                        "resetting comm-loss fault");
                } else {
                    tracing::warn!(drive = d.drive_id, slave = d.slave, code = %code,
                        "fault not reset: not a comm-loss fault (or the drive is offline); needs a person at the drive");
                }
            }
        }
    }
}

/// Run the bridge until SIGTERM/SIGINT. `k` is the time scale.
pub fn run(cfg: &VfdConfig, instance: &str, k: f64) -> Result<RunSummary, BridgeError> {
    let Some(mut lp) = VfdLoop::open(cfg, instance, k)? else {
        tracing::info!(
            "termination requested while waiting for the serial port; no drive was driven"
        );
        return Ok(RunSummary {
            counters: BusCounters::default(),
            safety_stale_events: 0,
            all_stopped: true,
        });
    };
    loop {
        if fieldctl_app::signals::terminate_requested() {
            break;
        }
        lp.drain_inputs();
        lp.step();
        lp.publish(false);
        lp.hb.tick(health_of(&lp.bus, &lp.watch, false), false);
        lp.log_counters_if_due();
    }
    Ok(lp.shut_down())
}

/// The heartbeat health of the bridge.
fn health_of(bus: &VfdBus, watch: &SafetyWatch, stopping: bool) -> u32 {
    let safety = watch.effective();
    let mut h = health::OK;
    if watch.is_stale() {
        // The safety input is lost: every drive is held stopped.
        h |= health::STALE_INPUT | health::DEGRADED;
    }
    if bus.any_offline() {
        h |= health::DEGRADED;
    }
    // a drive without its comm-loss protection is never run
    if bus.any_protection_failed() {
        h |= health::DEGRADED;
    }
    // a refused setpoint stops its drive; a bus refusing or failing more than a
    // tenth of its transactions over 5 s is unwell
    if bus.any_scaling_refused() || bus.refusing(monotonic_ns()) {
        h |= health::DEGRADED;
    }
    // a setpoint refused as too old for the budget (its drive got the safe command),
    // or a run write acknowledged late, within the last 5 s
    if bus.late_recently(monotonic_ns()) {
        h |= health::LATE_SETPOINT | health::DEGRADED;
    }
    if bus.any_fault() {
        h |= health::DEVICE_FAULT;
    }
    if safety.is_armed() && !bus.commanding() {
        h |= health::STALE_INPUT;
    }
    if watch.intruded(monotonic_ns()) {
        h |= health::FORGED_SAFETY | health::DEGRADED;
    }
    if stopping {
        h |= health::STOPPING;
    }
    h
}

/// The `vfd-bridge` loop's state between turns.
struct VfdLoop<'c> {
    cfg: &'c VfdConfig,
    cmd_sub: ports::Subscriber<DriveCommand>,
    safety_sub: ports::Subscriber<SafetyState>,
    status_pub: ports::Publisher<DriveStatus>,
    hb: Heartbeater,
    link: Box<dyn Link>,
    link_open_ns: u64,
    bus: VfdBus,
    reopen: Reopen,
    // What the supervisor last said, and whether it still says it (safety_watch).
    watch: SafetyWatch,
    cmd: Option<DriveCommand>,
    out: [u8; MAX_FRAME],
    rx: [u8; 512],
    last_publish: u64,
    last_log: u64,
    // Keeps the ports alive; dropped last.
    _node: ports::Node,
}

impl<'c> VfdLoop<'c> {
    /// Opens the iceoryx2 ports, waits for the serial port to be free, and opens the
    /// link. `None`: termination was requested while waiting (no drive was driven).
    fn open(cfg: &'c VfdConfig, instance: &str, k: f64) -> Result<Option<Self>, BridgeError> {
        let names = Names::for_instance(instance)?;
        let node = ports::open_node(
            &names,
            Role::VfdBridge,
            &cfg.id,
            SignalHandlingMode::Disabled,
        )?;
        // termination comes from our own latch (fieldctl_app::signals), never iceoryx2's
        fieldctl_app::signals::check().map_err(|e| BridgeError::Other(e.to_string()))?;
        let cmd_sub = ports::subscriber(&node, &names.drive_cmd(&cfg.bus)?)?;
        // Only states signed by this run's supervisor are obeyed (fieldctl_ipc::auth).
        let verifier = fieldctl_ipc::auth::SafetyVerifier::from_env(instance)?;
        let safety_sub = ports::subscriber(&node, &names.safety())?;
        let status_pub = ports::publisher(&node, &names.drive_status(&cfg.bus)?)?;
        let mut hb = Heartbeater::new(
            &node,
            &names,
            Role::VfdBridge,
            &cfg.id,
            cfg.timing.heartbeat_ms,
        )?;
        if let transport::TransportSpec::Serial(s) = &cfg.transport {
            // A hot-swap replacement heartbeats while it waits (the supervisor tells the
            // old bridge to stop on that) and says it is not serving yet.
            let waiting = health::OK | health::STALE_INPUT;
            let free = port_lock::wait_until_free(&s.path, PORT_WAIT, || {
                hb.tick(waiting, false);
                !fieldctl_app::signals::terminate_requested()
            })?;
            if !free {
                return Ok(None);
            }
        }
        let link = transport::open(&cfg.transport)?;
        let link_open_ns = monotonic_ns();
        let bus = VfdBus::new(&cfg.drives, cfg.baud, cfg.timing.wall(k))?;
        tracing::info!(
            bus = %cfg.bus, link = %link.describe(), drives = cfg.drives.len(), time_scale = k,
            safety_stale_ms = cfg.timing.safety_stale_ms,
            budget_ms = cfg.timing.budget_ms,
            write_ack_worst_ms = bus.write_ack_worst_ns() as f64 / 1e6,
            "vfd-bridge running"
        );
        if bus.budget_ns() <= bus.write_ack_worst_ns() {
            tracing::warn!(
                budget_wall_ms = bus.budget_ns() as f64 / 1e6,
                write_ack_worst_ms = bus.write_ack_worst_ns() as f64 / 1e6,
                "at this time scale the budget is shorter than a write: every run setpoint will be refused"
            );
        }
        let watch = SafetyWatch::new(
            safety_watch::wall_limit_ns(cfg.timing.safety_stale_ms, k),
            verifier,
        );
        Ok(Some(Self {
            cfg,
            cmd_sub,
            safety_sub,
            status_pub,
            hb,
            link,
            link_open_ns,
            bus,
            reopen: Reopen {
                failures_in_row: 0,
                next_try_ns: 0,
            },
            watch,
            cmd: None,
            out: [0u8; MAX_FRAME],
            rx: [0u8; 512],
            last_publish: 0,
            last_log: monotonic_ns(),
            _node: node,
        }))
    }

    /// Takes every safety sample (and the fault-reset orders they carry) and the
    /// newest command, and hands them to the bus.
    fn drain_inputs(&mut self) {
        // every sample is verified, not only the newest
        loop {
            match self.safety_sub.receive() {
                Ok(Some(s)) => {
                    let s = *s.payload();
                    // an operator's fault reset counts only from a verified state
                    if self.watch.offer(s, monotonic_ns()) {
                        let safe_stopped = s.mode == SafetyMode::SafeStopped as u8;
                        log_reset_order(
                            &self.bus.on_fault_reset_seq(s.fault_reset_seq, safe_stopped),
                        );
                    }
                }
                Ok(None) => break,
                Err(e) => {
                    tracing::warn!(error = ?e, "safety receive failed");
                    break;
                }
            }
        }
        match ports::drain_latest(&self.cmd_sub) {
            Ok((Some(c), _)) => self.cmd = Some(c),
            Ok((None, _)) => {}
            Err(e) => tracing::warn!(error = ?e, "command receive failed"),
        }
        // a forged or replayed command (or safety state) refused by the ports: the
        // epoch is spent here, before any write (fieldctl_ipc::mac)
        self.watch
            .note_intrusion(fieldctl_ipc::mac::last_intrusion_ns());
        let now = monotonic_ns();
        safety_watch::log_transition(self.watch.update(now), self.watch.limit_ns());
        self.bus
            .set_inputs(self.cmd.as_ref(), &self.watch.effective(), now);
    }

    /// One request/response step on the link; a failing serial link is reopened.
    fn step(&mut self) {
        let ok = io_step(&mut self.bus, &mut *self.link, &mut self.out, &mut self.rx);
        self.reopen.after_step(ok, self.cfg, &mut self.link);
    }

    /// Publishes the drive status if it changed, is due, or `force`.
    fn publish(&mut self, force: bool) {
        // Until every drive was polled once (or found offline) its feedback is the
        // zero value, "offline": publishing that would stop the kernel after every
        // restart and swap. The consumers' staleness limits cover the wait.
        if !self.bus.all_known() {
            return;
        }
        let now = monotonic_ns();
        let st = match self.bus.take_status(now) {
            Some(s) => Some(s),
            None if force || now.saturating_sub(self.last_publish) >= STATUS_PERIOD_NS => {
                Some(self.bus.status(now))
            }
            None => None,
        };
        if let Some(s) = st {
            if self.last_publish == 0 {
                tracing::info!(
                    after_ms = now.saturating_sub(self.link_open_ns) / 1_000_000,
                    "every drive known: first drive status"
                );
            }
            self.last_publish = now;
            if let Err(e) = ports::send(&self.status_pub, s) {
                tracing::warn!(error = ?e, "drive status not sent");
            }
        }
    }

    /// The bus counters every 10 s.
    fn log_counters_if_due(&mut self) {
        let now = monotonic_ns();
        if now - self.last_log > 10_000_000_000 {
            self.last_log = now;
            let c = self.bus.counters();
            tracing::info!(
                counters = ?c,
                safety_stale_events = self.watch.stale_events(),
                "bus counters"
            );
        }
    }

    /// Termination: writes every drive its stop within the shutdown budget, then
    /// publishes the final status.
    fn shut_down(mut self) -> RunSummary {
        tracing::info!("termination requested: stopping every drive");
        self.bus.begin_shutdown();
        self.hb.tick(health_of(&self.bus, &self.watch, true), true);
        // Enough for every drive to use all its attempts, but inside the supervisor's
        // SIGTERM grace (1.5 s): reachable drives are stopped within milliseconds either
        // way (round robin), only an unreachable one can use the time.
        let timing = &self.cfg.timing;
        let per_drive = timing.response_timeout_ms * (u64::from(timing.retries) + 1);
        let budget_ns =
            (per_drive * self.cfg.drives.len() as u64 + 100).min(SHUTDOWN_BUDGET_MS) * 1_000_000;
        let deadline = monotonic_ns() + budget_ns;
        while !self.bus.shutdown_complete() && monotonic_ns() < deadline {
            self.step();
            self.hb.tick(health_of(&self.bus, &self.watch, true), false);
        }
        self.publish(true);
        let all_stopped = self.bus.all_stopped_acked();
        let counters = self.bus.counters();
        let safety_stale_events = self.watch.stale_events();
        if all_stopped {
            tracing::info!(counters = ?counters, safety_stale_events, "all drives stopped; exiting");
        } else {
            tracing::error!(
                counters = ?counters,
                safety_stale_events,
                "not every drive acknowledged the stop"
            );
        }
        RunSummary {
            counters,
            safety_stale_events,
            all_stopped,
        }
    }
}
