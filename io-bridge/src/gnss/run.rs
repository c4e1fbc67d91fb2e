//! The `rtk-bridge` process loop: one receiver link in ([`RtkBridgeCore`]), iceoryx2 out
//! (`rtk/<receiver>` samples, `hb/rtk-bridge/<id>`).
//!
//! Each turn reads the link for at most [`POLL`] (the read is the loop's wait), places
//! every merged epoch on the epoch clock, checks its plausibility and publishes it;
//! then heartbeats every `heartbeat_ms` and logs a status line every
//! [`STATUS_PERIOD`]. SIGTERM/SIGINT (the process latch, [`fieldctl_app::signals`])
//! is looked at every turn; the last heartbeat says `STOPPING`. The bridge has no
//! actuator, so the safety state does not change what it does.
//!
//! Times: `*_ns` are host monotonic nanoseconds ([`monotonic_ns`]); the log throttles
//! use `Instant`.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use fieldctl_app::signals::Latch;
use fieldctl_ipc::ports::{self, Publisher};
use fieldctl_ipc::time::monotonic_ns;
use fieldctl_ipc::{EpochSource, Heartbeat, Names, Role, RtkSample, health};
use iceoryx2::prelude::SignalHandlingMode;

use super::DecodeError;
use super::bridge::{BridgeConfig, BridgeEvent, ClockSpec, RtkBridgeCore, SampleBuilder, Verdict};
use super::clock::{AnchorError, ClockSource, EpochClock, HostClocks, SimAnchor};
use super::epoch::Epoch;
use super::gate::{EpochGate, GateRefusal};
use super::plausible::{Accepted, Implausible, Plausibility, VerdictLine, VerdictLog};
use crate::health::{DROP_MIN, DROP_WINDOW_NS, DropWindow, Say, Throttle};

/// Longest single read of the link per turn.
pub const POLL: Duration = Duration::from_millis(10);
/// How often the status line is logged.
pub const STATUS_PERIOD: Duration = Duration::from_secs(10);
/// How long a refusal (clock or plausibility) keeps the heartbeat `DEGRADED`.
const REFUSAL_HEALTH_NS: u64 = 1_000_000_000;
/// How long a peer takeover stays on the heartbeat (`PEER_TAKEOVER`), so an operator
/// polling `fieldctl status` sees it.
const TAKEOVER_HEALTH_NS: u64 = 5_000_000_000;

/// Why the bridge could not start. Messages are written to read as the `anyhow`
/// chain the binary prints (`{:#}`): a variant with a source does not repeat it.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error(transparent)]
    Name(#[from] fieldctl_ipc::NameError),
    #[error(transparent)]
    Ipc(#[from] fieldctl_ipc::IpcError),
    #[error(transparent)]
    Signals(#[from] fieldctl_app::signals::SignalError),
    #[error("reading the field clock {}", path.display())]
    ReadClock {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}", path.display())]
    Clock {
        path: PathBuf,
        #[source]
        source: AnchorError,
    },
}

/// Opens the epoch clock the config names. The sim-field clock file is written by the
/// field before its ready file, which the supervisor waits for; a missing file is an
/// error at start, not a silent fallback to arrival time.
pub fn epoch_clock(cfg: &BridgeConfig) -> Result<EpochClock, RunError> {
    let source = match &cfg.clock {
        ClockSpec::HostUtc => ClockSource::HostUtc,
        ClockSpec::Arrival { assumed_delay } => ClockSource::Arrival {
            assumed_delay: *assumed_delay,
        },
        ClockSpec::SimField { file } => {
            let text = std::fs::read_to_string(file).map_err(|source| RunError::ReadClock {
                path: file.clone(),
                source,
            })?;
            ClockSource::SimField(SimAnchor::parse(&text).map_err(|source| RunError::Clock {
                path: file.clone(),
                source,
            })?)
        }
    };
    Ok(EpochClock::new(source, cfg.clock_max_ahead))
}

/// Runs the bridge until `latch` asks for termination.
pub fn run(cfg: &BridgeConfig, latch: &Latch) -> Result<(), RunError> {
    let mut lp = RtkLoop::open(cfg)?;
    // Our latch, looked at every poll (at most 10 ms of reading, plus one TCP connect
    // attempt of at most `connect_timeout_ms`); the read below is the wait.
    while !latch.terminate_requested() {
        lp.poll();
        let now = monotonic_ns();
        if now.saturating_sub(lp.last_hb) >= lp.hb_ns {
            lp.heartbeat(now);
        }
        if lp.last_status.elapsed() >= STATUS_PERIOD {
            lp.last_status = Instant::now();
            lp.log_status();
        }
    }
    lp.stop();
    Ok(())
}

/// Logs the first wire error of every second and counts the rest, so a noisy
/// line cannot flood the log.
struct ErrorLog {
    window_start: Instant,
    suppressed: u64,
}

impl ErrorLog {
    fn log(&mut self, e: &DecodeError) {
        if self.window_start.elapsed() >= Duration::from_secs(1) {
            if self.suppressed > 0 {
                tracing::warn!(
                    count = self.suppressed,
                    "further wire errors in the last second"
                );
            }
            self.window_start = Instant::now();
            self.suppressed = 0;
            tracing::warn!(error = %e, "wire error");
        } else {
            self.suppressed += 1;
            tracing::debug!(error = %e, "wire error");
        }
    }
}

/// One log line per change of the plausibility verdict (never per sample).
fn log_verdict(line: Option<VerdictLine>, why: Option<Implausible>, plaus: &Plausibility) {
    let c = plaus.counters();
    match line {
        Some(VerdictLine::Refusing(kind)) => match why {
            Some(why) => tracing::warn!(%why, ?kind, refused = c.refused(),
                "implausible solution refused, not published"),
            None => tracing::warn!(
                ?kind,
                refused = c.refused(),
                "implausible solutions refused, not published"
            ),
        },
        Some(VerdictLine::Plausible) => {
            tracing::info!(
                refused = c.refused(),
                "solutions plausible again, publishing"
            )
        }
        None => {}
    }
}

/// What the link's events touch: the epoch clock, plausibility, the sample builder and
/// the sample publisher. Apart from [`RtkLoop`]'s link core so both can be borrowed
/// at once while the core polls.
struct Samples {
    out: Publisher<RtkSample>,
    // The epoch clock, then plausibility: a well-formed solution that cannot be true
    // for this machine (or whose time is ahead of the host's) is refused and counted,
    // never published. While refusals go on the heartbeat says IMPLAUSIBLE_INPUT |
    // DEGRADED (and CLOCK_AHEAD for a persistent receiver clock lead), and the missing
    // samples make the input stale for the kernel and the supervisor, which stop the
    // machine.
    gate: EpochGate,
    source: EpochSource,
    builder: SampleBuilder,
    verdicts: VerdictLog,
    last_why: Option<Implausible>,
    last_implausible_ns: u64,
    // Refusals are logged once per second at most; health is DEGRADED while the last
    // refusal is recent (a receiver clock that jumped stays visible in `fieldctl status`).
    last_refusal_log: Instant,
    last_refusal_ns: u64,
    // Last refusal for a receiver clock ahead of the host's.
    last_lead_ns: u64,
    errors: ErrorLog,
}

impl Samples {
    fn on_event(&mut self, ev: BridgeEvent) -> Verdict {
        match ev {
            BridgeEvent::Epoch(e) => return self.on_epoch(&e),
            BridgeEvent::LinkUp => tracing::info!("receiver data flowing"),
            BridgeEvent::LinkDown(reason) => {
                tracing::warn!(?reason, "receiver link lost");
                // The next link may have another delay: a new time-lead reference.
                self.gate.link_reset();
            }
            BridgeEvent::WireError(e) => self.errors.log(&e),
        }
        Verdict::Published
    }

    /// Clock, then plausibility, then publish. A refused epoch is not published and
    /// does not become the merger's latest (the caller tells it).
    fn on_epoch(&mut self, e: &Epoch) -> Verdict {
        let run_before = self.gate.lead_run();
        match self.gate.judge(e, HostClocks::now()) {
            Ok((placed, accepted)) => {
                if let Accepted::Reanchored {
                    jump_m,
                    refused_for_ms,
                } = accepted
                {
                    tracing::warn!(
                        jump_m,
                        refused_for_ms,
                        reanchors = self.gate.plaus.counters().reanchors,
                        "refused solutions agreed with each other for the re-anchor \
                         window: re-anchored on the receiver's new position"
                    );
                }
                log_verdict(
                    self.verdicts.note(monotonic_ns(), None),
                    None,
                    &self.gate.plaus,
                );
                if run_before > 0 {
                    tracing::info!(
                        refused_in_a_row = run_before,
                        clock_ahead_refused = self.gate.lead_refusals(),
                        "receiver time no longer ahead of the host clock, publishing"
                    );
                }
                let mut s = self.builder.build(e, placed, self.source);
                s.publish_mono_ns = monotonic_ns();
                if let Err(err) = ports::send(&self.out, s) {
                    tracing::warn!(error = ?err, "publishing RtkSample failed");
                }
                Verdict::Published
            }
            Err(why) => {
                let now = monotonic_ns();
                if why.clock_ahead() {
                    self.last_lead_ns = now;
                }
                match why {
                    GateRefusal::Clock(why) => {
                        self.last_refusal_ns = now;
                        if self.last_refusal_log.elapsed() >= Duration::from_secs(1) {
                            self.last_refusal_log = Instant::now();
                            let c = self.gate.clock.counters();
                            tracing::warn!(%why, refused = c.refused(), refused_ahead = c.future,
                                "solution refused, not published");
                        }
                    }
                    GateRefusal::Implausible(why) => {
                        self.last_implausible_ns = now;
                        self.last_why = Some(why);
                        let line = self.verdicts.note(now, Some(why.kind()));
                        log_verdict(line, Some(why), &self.gate.plaus);
                    }
                }
                Verdict::Refused
            }
        }
    }
}

/// The loop's state between turns.
struct RtkLoop<'c> {
    cfg: &'c BridgeConfig,
    core: RtkBridgeCore,
    samples: Samples,
    hb: Publisher<Heartbeat>,
    seen_takeovers: u64,
    last_takeover_ns: u64,
    // Health from delivery: messages the merger had to drop (late for an epoch it
    // already emitted) against the messages decoded, over 5 s.
    drops: DropWindow,
    drop_log: Throttle,
    hb_seq: u64,
    last_hb: u64,
    hb_ns: u64,
    last_status: Instant,
    last_open_error: Instant,
    // Keeps the node (and so the ports) alive for the loop's lifetime.
    _node: ports::Node,
}

impl<'c> RtkLoop<'c> {
    /// Opens the iceoryx2 ports and the epoch clock; the receiver link opens on the
    /// first poll.
    fn open(cfg: &'c BridgeConfig) -> Result<Self, RunError> {
        let names = Names::for_instance(&cfg.instance)?;
        let node = ports::open_node(
            &names,
            Role::RtkBridge,
            &cfg.id,
            SignalHandlingMode::Disabled,
        )?;
        fieldctl_app::signals::check()?;
        let topic = names.rtk(&cfg.receiver)?;
        let out: Publisher<RtkSample> = ports::publisher(&node, &topic)?;
        let hb: Publisher<Heartbeat> =
            ports::publisher(&node, &names.heartbeat(Role::RtkBridge, &cfg.id)?)?;
        tracing::info!(service = topic.name(), tower = cfg.tower_id, k = cfg.time_scale,
            transport = ?cfg.transport, "rtk-bridge starting");

        let clock = epoch_clock(cfg)?;
        let source = clock.source().epoch_source();
        tracing::info!(clock = ?clock.source(), "epoch clock");
        let core = RtkBridgeCore::new(cfg);
        let samples = Samples {
            out,
            gate: EpochGate::new(clock, Plausibility::new(cfg.plausibility)),
            source,
            builder: SampleBuilder::new(cfg),
            verdicts: VerdictLog::default(),
            last_why: None,
            last_implausible_ns: 0,
            last_refusal_log: Instant::now() - Duration::from_secs(2),
            last_refusal_ns: 0,
            last_lead_ns: 0,
            errors: ErrorLog {
                window_start: Instant::now() - Duration::from_secs(2),
                suppressed: 0,
            },
        };
        Ok(Self {
            cfg,
            core,
            samples,
            hb,
            seen_takeovers: 0,
            last_takeover_ns: 0,
            drops: DropWindow::new(DROP_WINDOW_NS, cfg.health.max_drop, DROP_MIN),
            drop_log: Throttle::new(10_000_000_000),
            hb_seq: 0,
            last_hb: 0,
            hb_ns: cfg.heartbeat.as_nanos() as u64,
            last_status: Instant::now(),
            last_open_error: Instant::now() - Duration::from_secs(60),
            _node: node,
        })
    }

    /// One read of the link (at most [`POLL`]); its events go to [`Samples`]. Link
    /// errors are logged at most every 5 s.
    fn poll(&mut self) {
        let samples = &mut self.samples;
        let r = self.core.poll(POLL, &mut |ev| samples.on_event(ev));
        if let Err(e) = r
            && self.last_open_error.elapsed() >= Duration::from_secs(5)
        {
            tracing::warn!(error = %e, link = %self.core.describe_link(), "receiver link error");
            self.last_open_error = Instant::now();
        }
    }

    // instance_id: the tower id (docs/ipc.md, "Heartbeat fields")
    fn beat(&self, seq: u64, health: u32) -> Heartbeat {
        Heartbeat {
            seq,
            mono_ns: monotonic_ns(),
            health,
            ..Heartbeat::of(Role::RtkBridge, u32::from(self.cfg.tower_id))
        }
    }

    /// Publishes the heartbeat with the health of the last second (refusals, delivery,
    /// takeovers).
    fn heartbeat(&mut self, now: u64) {
        self.hb_seq += 1;
        self.last_hb = now;
        // Refused solutions within the last second: the receiver delivers, the
        // bridge does not; the supervisor shows it and stops on the staleness.
        let recent = |t: u64, window: u64| t != 0 && now.saturating_sub(t) < window;
        let refusing = recent(self.samples.last_refusal_ns, REFUSAL_HEALTH_NS);
        let implausible = recent(self.samples.last_implausible_ns, REFUSAL_HEALTH_NS);
        if let Some(ls) = self.core.link_stats()
            && ls.takeovers > self.seen_takeovers
        {
            self.seen_takeovers = ls.takeovers;
            self.last_takeover_ns = now;
        }
        let c = self.core.counters();
        let delivery = self.drops.observe(now, c.frames, c.late_messages);
        if delivery.degraded
            && let Say::Log { suppressed: held } = self.drop_log.hit(now)
        {
            tracing::warn!(
                dropped = delivery.dropped,
                offered = delivery.offered,
                held_back = held,
                "dropping receiver messages: {} of {} in the last 5 s came late for an \
                 epoch already published (check the receiver's message set and \
                 [timing] epoch_wait_ms)",
                delivery.dropped,
                delivery.offered
            );
        }
        let mut h = if self.core.link_up() && !refusing && !implausible && !delivery.degraded {
            health::OK
        } else {
            health::DEGRADED
        };
        if delivery.degraded {
            h |= health::DROPPING_INPUT;
        }
        // Delivering less than the configured share: the samples that do come
        // are not a sensor the safety chain can rely on (the supervisor stops).
        if delivery.dropped >= DROP_MIN && 1.0 - delivery.fraction() < self.cfg.health.min_delivery
        {
            h |= health::STALE_INPUT;
        }
        if implausible {
            h |= health::IMPLAUSIBLE_INPUT;
        }
        // Solutions refused in a row for a receiver clock ahead of the host's: the
        // supervisor stops the machine on it, with the clock as the cause.
        if recent(self.samples.last_lead_ns, REFUSAL_HEALTH_NS) {
            h |= health::IMPLAUSIBLE_INPUT;
            if self.samples.gate.clock_ahead() {
                h |= health::CLOCK_AHEAD;
            }
        }
        if recent(self.last_takeover_ns, TAKEOVER_HEALTH_NS) {
            h |= health::PEER_TAKEOVER;
        }
        // A verdict change inside the last second is logged once it is over.
        let s = &mut self.samples;
        log_verdict(s.verdicts.flush(now), s.last_why, &s.gate.plaus);
        let _ = ports::send(&self.hb, self.beat(self.hb_seq, h));
    }

    /// The periodic status line: every counter of the wire, the clock and plausibility.
    fn log_status(&self) {
        let c = self.core.counters();
        let s = &self.samples;
        tracing::info!(
            samples = s.builder.seq(),
            frames = c.frames,
            bad_checksum = c.bad_checksum,
            truncated = c.truncated,
            too_long = c.too_long,
            bad_field = c.bad_field,
            garbage_bytes = c.garbage_bytes,
            late = c.late_messages,
            link_losses = c.link_losses,
            clock_refused_future = s.gate.clock.counters().future,
            clock_ahead_refused = s.gate.lead_refusals(),
            clock_refused_backwards = s.gate.clock.counters().backwards,
            clock_refused_no_time = s.gate.clock.counters().no_time,
            implausible_height = s.gate.plaus.counters().height,
            implausible_jump = s.gate.plaus.counters().jump,
            implausible_time = s.gate.plaus.counters().time,
            implausible_hdop = s.gate.plaus.counters().hdop,
            implausible_sigma = s.gate.plaus.counters().sigma,
            implausible_non_finite = s.gate.plaus.counters().non_finite,
            reanchors = s.gate.plaus.counters().reanchors,
            peer_busy_refusals = self.core.link_stats().map_or(0, |l| l.busy_refusals),
            peer_takeovers = self.seen_takeovers,
            "status"
        );
    }

    /// The `STOPPING` heartbeat and the final counters.
    fn stop(self) {
        let _ = ports::send(&self.hb, self.beat(self.hb_seq + 1, health::STOPPING));
        let c = self.core.counters();
        let s = &self.samples;
        tracing::info!(
            samples = s.builder.seq(),
            frames = c.frames,
            errors = c.errors(),
            link_losses = c.link_losses,
            clock_refused = s.gate.clock.counters().refused(),
            clock_ahead_refused = s.gate.lead_refusals(),
            implausible = s.gate.plaus.counters().refused(),
            reanchors = s.gate.plaus.counters().reanchors,
            peer_busy_refusals = self.core.link_stats().map_or(0, |l| l.busy_refusals),
            peer_takeovers = self
                .core
                .link_stats()
                .map_or(self.seen_takeovers, |l| l.takeovers),
            "rtk-bridge stopped"
        );
    }
}
