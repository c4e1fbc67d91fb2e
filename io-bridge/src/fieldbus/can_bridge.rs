//! The `can-bridge` process loop: iceoryx2 in (`steer/<bus>/cmd`, `safety`), the
//! [`SteerBus`] engine on one CAN adapter (slcan or SocketCAN), iceoryx2 out
//! (`steer/<bus>/status`, `hb/can-bridge/<id>`).
//!
//! Each turn drains the safety samples and the newest command, reopens a lost adapter
//! once its back-off has passed, sends the frames due and drains feedback for up to
//! 2 ms, then publishes the status (when due) and the heartbeat. SIGTERM/SIGINT halts
//! every wheel (the halt set three times); the handover signal leaves the wheels on
//! their last command (hot swap). Time CLOCK_MONOTONIC ns.

use std::time::Duration;

use fieldctl_ipc::{
    MAX_WHEELS, Names, Role, SafetyState, SteeringCommand, SteeringStatus, health, ports,
    time::monotonic_ns,
};
use iceoryx2::prelude::SignalHandlingMode;

use super::can::{CanBus, CanFrame};
use super::process::{BridgeError, Heartbeater};
use super::safety_watch::{self, SafetyWatch};
use super::steer::{SteerBus, SteerConfig, open_can};
use crate::health::{Say, Throttle};

/// First retry after a lost adapter, then doubling up to [`REOPEN_MAX`] (wall time).
const REOPEN_INITIAL: Duration = Duration::from_millis(100);
const REOPEN_MAX: Duration = Duration::from_secs(2);
/// Command sets that failed to go out in a row before the adapter counts as lost
/// (SocketCAN has no hang-up; a downed interface only fails its writes).
const LOST_AFTER_SEND_FAILURES: u32 = 5;

/// Run the `can-bridge` until SIGTERM/SIGINT; on exit every wheel is halted and its
/// steering held (the halt set is sent three times).
pub fn run(cfg: &SteerConfig, instance: &str, k: f64) -> Result<(), BridgeError> {
    let mut lp = CanLoop::open(cfg, instance, k)?;
    loop {
        if fieldctl_app::signals::terminate_requested()
            || fieldctl_app::signals::handover_requested()
        {
            break;
        }
        let now = lp.drain_inputs();
        lp.reopen_if_due(now);
        lp.exchange(now);
        lp.publish();
    }
    if fieldctl_app::signals::handover_requested() {
        lp.hand_over();
    } else {
        lp.shut_down();
    }
    Ok(())
}

/// The heartbeat health of the bridge.
fn health_of(bus: &SteerBus, watch: &SafetyWatch, stopping: bool, now: u64) -> u32 {
    let safety = watch.effective();
    let mut h = health::OK;
    if bus.adapter_missing {
        h |= health::DEGRADED;
    }
    if watch.is_stale() {
        // The safety input is lost: every wheel is halted and held.
        h |= health::STALE_INPUT | health::DEGRADED;
    }
    if bus.any_offline(now) {
        h |= health::DEGRADED;
    }
    if safety.is_armed() && !bus.commanding() {
        h |= health::STALE_INPUT;
    }
    if watch.intruded(now) {
        h |= health::FORGED_SAFETY | health::DEGRADED;
    }
    // a command refused as too old for the budget (wheels halted and held), or a
    // driving set sent late, within the last 5 s
    if bus.late_recently(now) {
        h |= health::LATE_SETPOINT | health::DEGRADED;
    }
    if stopping {
        h |= health::STOPPING;
    }
    h
}

/// Sends a command set, stopping at the first failure (counted in `send_errors`);
/// `true` if every frame went out.
fn send_all(
    can: &mut Box<dyn CanBus>,
    bus: &mut SteerBus,
    frames: &[CanFrame],
    send_errors: &mut u64,
) -> bool {
    let mut ok = true;
    for f in frames {
        if let Err(e) = can.send(f) {
            ok = false;
            *send_errors += 1;
            tracing::debug!(error = %e, "CAN send failed");
            break;
        }
    }
    if ok {
        bus.frames_sent(monotonic_ns());
    }
    ok
}

/// The `can-bridge` loop's state between turns.
struct CanLoop<'c> {
    cfg: &'c SteerConfig,
    cmd_sub: ports::Subscriber<SteeringCommand>,
    safety_sub: ports::Subscriber<SafetyState>,
    status_pub: ports::Publisher<SteeringStatus>,
    hb: Heartbeater,
    bus: SteerBus,
    // A lost adapter (unplugged USB-CAN, closed pty) is dropped and reopened at its
    // configured path; meanwhile the wheels' feedback times out, so the status reports
    // them offline and the kernel holds. Wall time: a property of the hardware.
    can: Option<Box<dyn CanBus>>,
    reopen: crate::transport::Backoff,
    next_open_ns: u64,
    open_fail_log: Throttle,
    send_failures_in_row: u32,
    reopens: u64,
    // What the supervisor last said, and whether it still says it (safety_watch).
    watch: SafetyWatch,
    cmd: Option<SteeringCommand>,
    frames: [CanFrame; 1 + 2 * MAX_WHEELS],
    status_period_ns: u64,
    next_status: u64,
    send_errors: u64,
    started_ns: u64,
    // Keeps the ports alive; dropped last.
    _node: ports::Node,
}

impl<'c> CanLoop<'c> {
    /// Opens the iceoryx2 ports and, if it is there, the CAN adapter.
    fn open(cfg: &'c SteerConfig, instance: &str, k: f64) -> Result<Self, BridgeError> {
        let names = Names::for_instance(instance)?;
        let node = ports::open_node(
            &names,
            Role::CanBridge,
            &cfg.id,
            SignalHandlingMode::Disabled,
        )?;
        // termination comes from our own latch (fieldctl_app::signals), never iceoryx2's
        fieldctl_app::signals::check().map_err(|e| BridgeError::Other(e.to_string()))?;
        let cmd_sub = ports::subscriber(&node, &names.steer_cmd(&cfg.bus)?)?;
        // Only states signed by this run's supervisor are obeyed (fieldctl_ipc::auth).
        let verifier = fieldctl_ipc::auth::SafetyVerifier::from_env(instance)?;
        let safety_sub = ports::subscriber(&node, &names.safety())?;
        let status_pub = ports::publisher(&node, &names.steer_status(&cfg.bus)?)?;
        let mut hb = Heartbeater::new(&node, &names, Role::CanBridge, &cfg.id, cfg.heartbeat_ms)?;
        // A missing or silent adapter at start is retried like a lost one (below): USB
        // adapters plugged in after boot are normal in the field. Meanwhile no wheel
        // reports, so the status (after `feedback_timeout_ms`) says offline, the kernel
        // holds and the heartbeat is DEGRADED.
        hb.tick(health::OK | health::DEGRADED, true);
        let mut reopen = crate::transport::Backoff::new(REOPEN_INITIAL, REOPEN_MAX);
        let mut next_open_ns = 0u64;
        let mut open_fail_log = Throttle::new(10_000_000_000);
        let can = match open_can(&cfg.can) {
            Ok(c) => Some(c),
            Err(e) => {
                let d = reopen.next_delay();
                tracing::warn!(
                    error = %e,
                    retry_in = ?d,
                    "CAN adapter not available at start; retrying with back-off (up to {} s), \
                     wheels reported offline and steering not ready meanwhile",
                    REOPEN_MAX.as_secs()
                );
                let _ = open_fail_log.hit(monotonic_ns());
                next_open_ns = monotonic_ns() + d.as_nanos() as u64;
                None
            }
        };
        let bus = SteerBus::new(cfg, k);
        tracing::info!(
            bus = %cfg.bus,
            can = %can.as_ref().map_or(String::new(), |c| c.describe()),
            time_scale = k,
            safety_stale_ms = cfg.safety_stale_ms,
            budget_ms = cfg.budget_ms,
            write_ack_worst_ms = bus.write_ack_worst_ns() as f64 / 1e6,
            "can-bridge running"
        );
        let watch = SafetyWatch::new(
            safety_watch::wall_limit_ns(cfg.safety_stale_ms, k),
            verifier,
        );
        let frames = [CanFrame::data_frame(super::can::CanId::Standard(0), &[])
            .unwrap_or_else(|_| unreachable!()); 1 + 2 * MAX_WHEELS];
        Ok(Self {
            cfg,
            cmd_sub,
            safety_sub,
            status_pub,
            hb,
            bus,
            can,
            reopen,
            next_open_ns,
            open_fail_log,
            send_failures_in_row: 0,
            reopens: 0,
            watch,
            cmd: None,
            frames,
            status_period_ns: (cfg.tx_period_ms as f64 * 1e6 / k.max(1.0)) as u64,
            next_status: 0,
            send_errors: 0,
            started_ns: monotonic_ns(),
            _node: node,
        })
    }

    /// Takes every safety sample and the newest command; returns the time they were
    /// applied at.
    fn drain_inputs(&mut self) -> u64 {
        // every sample is verified, not only the newest
        while let Ok(Some(s)) = self.safety_sub.receive() {
            self.watch.offer(*s.payload(), monotonic_ns());
        }
        if let Ok((Some(c), _)) = ports::drain_latest(&self.cmd_sub) {
            self.cmd = Some(c);
        }
        // a forged or replayed command (or safety state) refused by the ports: the
        // epoch is spent here, before any write (fieldctl_ipc::mac)
        self.watch
            .note_intrusion(fieldctl_ipc::mac::last_intrusion_ns());
        let now = monotonic_ns();
        safety_watch::log_transition(self.watch.update(now), self.watch.limit_ns());
        self.bus
            .set_inputs(self.cmd.as_ref(), &self.watch.effective(), now);
        now
    }

    /// Without an adapter: tries to open it once its back-off has passed.
    fn reopen_if_due(&mut self, now: u64) {
        if self.can.is_none() && now >= self.next_open_ns {
            match open_can(&self.cfg.can) {
                Ok(c) => {
                    self.reopens += 1;
                    tracing::info!(
                        can = %c.describe(),
                        reopens = self.reopens,
                        failed_attempts = self.open_fail_log.total(),
                        "CAN adapter opened"
                    );
                    self.open_fail_log = Throttle::new(10_000_000_000);
                    self.reopen.reset();
                    self.send_failures_in_row = 0;
                    self.bus.link_reset(now);
                    self.can = Some(c);
                }
                Err(e) => {
                    let d = self.reopen.next_delay();
                    if let Say::Log { suppressed } = self.open_fail_log.hit(now) {
                        tracing::warn!(
                            error = %e,
                            retry_in = ?d,
                            failed_attempts = self.open_fail_log.total(),
                            suppressed,
                            "CAN adapter still not available"
                        );
                    }
                    self.next_open_ns = monotonic_ns() + d.as_nanos() as u64;
                }
            }
        }
        self.bus.adapter_missing = self.can.is_none();
    }

    /// Sends the frames due, drains feedback for up to 2 ms, and drops an adapter
    /// that is lost. Without an adapter it only sleeps 2 ms (no spinning).
    fn exchange(&mut self, now: u64) {
        // Until the supervisor has been heard (its first sample, at most one staleness
        // limit), send no commands: "nothing received" reads as SafeStopped, and a
        // replacement after a hot swap would halt the wheels its predecessor left
        // running. The wheels' own command watchdog covers the wait; after the limit
        // a silent supervisor is a stale state like any other.
        let heard =
            self.watch.heard() || now.saturating_sub(self.started_ns) > self.watch.limit_ns();
        let Some(c) = self.can.as_mut() else {
            // Nothing to wait on without an adapter: do not spin.
            std::thread::sleep(Duration::from_millis(2));
            return;
        };
        let n = if heard {
            self.bus.frames_due(now, &mut self.frames)
        } else {
            0
        };
        if n > 0 {
            if send_all(c, &mut self.bus, &self.frames[..n], &mut self.send_errors) {
                self.send_failures_in_row = 0;
            } else {
                self.send_failures_in_row += 1;
            }
        }
        // Drain feedback for up to 2 ms.
        let until = monotonic_ns() + 2_000_000;
        loop {
            let left = until.saturating_sub(monotonic_ns());
            match c.recv(Duration::from_nanos(left)) {
                Ok(Some(f)) => self.bus.on_frame(&f, monotonic_ns()),
                Ok(None) => break,
                Err(e) => {
                    tracing::debug!(error = %e, "CAN receive failed");
                    std::thread::sleep(Duration::from_millis(2));
                    break;
                }
            }
            if left == 0 {
                break;
            }
        }
        if c.is_lost() || self.send_failures_in_row >= LOST_AFTER_SEND_FAILURES {
            tracing::warn!(
                can = %c.describe(),
                send_failures_in_row = self.send_failures_in_row,
                "CAN adapter lost; wheels go offline until it is reopened"
            );
            self.can = None;
            self.next_open_ns = monotonic_ns() + self.reopen.next_delay().as_nanos() as u64;
        }
    }

    /// The steering status when due, and the heartbeat.
    fn publish(&mut self) {
        let now = monotonic_ns();
        if now >= self.next_status && self.bus.status_due(now) {
            self.next_status = now + self.status_period_ns;
            if let Err(e) = ports::send(&self.status_pub, self.bus.status(now)) {
                tracing::warn!(error = ?e, "steering status not sent");
            }
        }
        self.hb
            .tick(health_of(&self.bus, &self.watch, false, now), false);
    }

    /// A hot swap: the replacement takes the adapter over. The wheels keep the last
    /// command set they received (angles held, speeds kept) until it does, or until
    /// their own command watchdog halts them; no final status is published, so the
    /// kernel sees a gap within its staleness limit instead of a halted machine.
    fn hand_over(mut self) {
        tracing::info!(
            "handover requested (hot swap): wheels left on their last command, no final status"
        );
        self.hb.tick(
            health_of(&self.bus, &self.watch, true, monotonic_ns()),
            true,
        );
    }

    /// Termination: the halt set three times, the final status and heartbeat.
    fn shut_down(mut self) {
        tracing::info!("termination requested: halting every wheel, steering held");
        let now = monotonic_ns();
        self.bus.begin_shutdown(now);
        if let Some(c) = self.can.as_mut() {
            for i in 0..3 {
                let n = self
                    .bus
                    .frames_due(monotonic_ns() + i * 1_000_000_000, &mut self.frames);
                send_all(c, &mut self.bus, &self.frames[..n], &mut self.send_errors);
                std::thread::sleep(Duration::from_millis(10));
            }
        } else {
            tracing::warn!("no CAN adapter at exit: the nodes' own command timeout halts them");
        }
        let now = monotonic_ns();
        let _ = ports::send(&self.status_pub, self.bus.status(now));
        self.hb
            .tick(health_of(&self.bus, &self.watch, true, now), true);
        if self.send_errors > 0 {
            tracing::warn!(
                send_errors = self.send_errors,
                "CAN send errors during the run"
            );
        }
        if self.watch.stale_events() > 0 {
            tracing::warn!(
                safety_stale_events = self.watch.stale_events(),
                "the safety state went stale during the run"
            );
        }
    }
}
