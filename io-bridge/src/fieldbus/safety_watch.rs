//! Staleness of the safety state a bridge holds, sans-IO (time passed in, CLOCK_MONOTONIC
//! ns, the clock of `SafetyState::issued_mono_ns`).
//!
//! The supervisor re-publishes the safety state every 20 ms (wall) and at once on a
//! change. A bridge whose held state is `Armed` and that has received no safety sample
//! for longer than its limit (`safety_stale_ms`) acts exactly as on `SafeStopped`: the
//! [`SafetyWatch::effective`] state it hands its engine is `SafeStopped` (same epoch),
//! so every drive stops, every wheel halts and holds. A silent publisher (alive but
//! hung, or an IPC fault) therefore cannot keep the machine driving on an old `Armed`.
//!
//! Only a safety sample ends it: nothing else (not a command, not a timer) makes the
//! held state fresh again. A fresh `Armed` of the same epoch lets commands of that epoch
//! drive again, as before the gap; a new epoch (the supervisor stopped and re-armed
//! meanwhile) drops the older commands by the existing epoch rule. A sample that is
//! already older than the limit when it is received (an iceoryx2 history sample of a
//! publisher that went silent) is held but does not count as fresh.
//!
//! Only states signed by this run's supervisor are held ([`SafetyWatch::offer`],
//! `fieldctl_ipc::auth`). A state that fails verification (a second publisher, a
//! replay) is refused and counted; the epoch held at that moment is spent (acted on as
//! `SafeStopped` until the supervisor issues a new one, i.e. an operator re-arms), and
//! for [`FORGED_HOLD_NS`] after the last one the heartbeat says `FORGED_SAFETY`, on
//! which the supervisor latches a safe stop.

use fieldctl_ipc::auth::SafetyVerifier;
use fieldctl_ipc::{SafetyMode, SafetyState};

/// How long after the last refused (forged) safety state a bridge reports it, wall ns.
pub const FORGED_HOLD_NS: u64 = 2_000_000_000;

/// Default `safety_stale_ms`: inside the 440 ms budget (a silent safety publisher must
/// end in a stop within it), 20 of the supervisor's 20 ms re-publish periods; the
/// kernel's `[staleness] safety_ms` in the shipped configs.
pub const DEFAULT_STALE_MS: u64 = 400;
/// Allowed `safety_stale_ms` (machine ms).
pub const STALE_MS_MIN: u64 = 100;
pub const STALE_MS_MAX: u64 = 10_000;
/// Floor of the wall-time limit under a time scale: the supervisor re-publishes every
/// 20 ms of wall time whatever the time scale, so a limit near that would trip on one
/// late supervisor tick.
pub const MIN_WALL_NS: u64 = 100_000_000;

/// Wall-time limit for `safety_stale_ms` (machine ms) at time scale `k`.
pub fn wall_limit_ns(stale_ms: u64, k: f64) -> u64 {
    let k = if k.is_finite() && k >= 1.0 { k } else { 1.0 };
    ((stale_ms as f64 * 1e6 / k) as u64).max(MIN_WALL_NS)
}

/// A change of the staleness verdict, reported once by [`SafetyWatch::update`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Transition {
    /// The held `Armed` state went stale; `silent_ns` since the last fresh sample.
    Stale { silent_ns: u64, epoch: u64 },
    /// A fresh safety sample arrived after a stale period.
    Fresh { armed: bool, epoch: u64 },
}

/// The safety state a bridge holds and when it was last received fresh.
#[derive(Debug, Clone)]
pub struct SafetyWatch {
    limit_ns: u64,
    verifier: SafetyVerifier,
    /// Last refused state: when, and in total.
    forged_at: Option<u64>,
    forged_total: u64,
    /// Last forged or replayed sample refused on another service (`note_intrusion`).
    input_forged_at: Option<u64>,
    /// The epoch held when a forged state came: never obeyed as Armed again.
    spent_epoch: Option<u64>,
    held: SafetyState,
    /// Receive time of the last sample that was fresh when it came; None: none yet.
    last_fresh_ns: Option<u64>,
    stale: bool,
    stale_events: u64,
    /// A verified sample was held at least once.
    heard: bool,
}

impl SafetyWatch {
    /// `limit_ns`: wall nanoseconds (see [`wall_limit_ns`]).
    pub fn new(limit_ns: u64, verifier: SafetyVerifier) -> Self {
        Self {
            limit_ns,
            verifier,
            forged_at: None,
            forged_total: 0,
            input_forged_at: None,
            spent_epoch: None,
            held: SafetyState::default(),
            last_fresh_ns: None,
            stale: false,
            stale_events: 0,
            heard: false,
        }
    }

    /// Whether a verified safety sample has been held at all since start.
    pub fn heard(&self) -> bool {
        self.heard
    }

    pub fn limit_ns(&self) -> u64 {
        self.limit_ns
    }

    /// A safety sample was received at `now_ns`: held if it verifies, else refused
    /// (logged once per episode) and the held epoch spent. Returns whether it was held.
    pub fn offer(&mut self, s: SafetyState, now_ns: u64) -> bool {
        match self.verifier.verify(&s) {
            Ok(()) => {
                let held = self.held;
                if s.mode != held.mode || s.epoch != held.epoch {
                    tracing::info!(armed = s.is_armed(), epoch = s.epoch, "safety state");
                }
                self.on_sample(s, now_ns);
                true
            }
            Err(e) => {
                if !self.intruded(now_ns) {
                    tracing::error!(
                        error = %e,
                        held_epoch = self.held.epoch,
                        refused_before = self.forged_total,
                        "safety state refused: not signed by this run's supervisor; acting as SafeStopped until it issues a new epoch"
                    );
                }
                self.forged_total += 1;
                self.forged_at = Some(now_ns);
                self.spent_epoch = Some(self.held.epoch);
                false
            }
        }
    }

    /// Whether a forged state came within [`FORGED_HOLD_NS`] of `now_ns`.
    pub fn intruded(&self, now_ns: u64) -> bool {
        self.forged_at
            .is_some_and(|t| now_ns.saturating_sub(t) <= FORGED_HOLD_NS)
    }

    /// This process's ports refused a forged or replayed sample at `at_ns` (the last
    /// intrusion of `fieldctl_ipc::mac`, e.g. a drive command nobody legitimate sent):
    /// the held epoch is spent, as for a forged safety state, so the devices stop at
    /// once, here, without waiting for the supervisor's stop. Returns whether this was
    /// a new intrusion.
    pub fn note_intrusion(&mut self, at_ns: Option<u64>) -> bool {
        let Some(t) = at_ns else { return false };
        if self.input_forged_at.is_some_and(|f| f >= t) {
            return false;
        }
        if self.spent_epoch != Some(self.held.epoch) {
            tracing::error!(
                held_epoch = self.held.epoch,
                refused = fieldctl_ipc::mac::intrusions(),
                topic = fieldctl_ipc::mac::topic_str(&fieldctl_ipc::mac::last_topic()),
                "refused a sample not sealed with this run's key (forged or replayed); acting as SafeStopped until the supervisor issues a new epoch"
            );
        }
        self.input_forged_at = Some(t);
        self.spent_epoch = Some(self.held.epoch);
        true
    }

    /// Safety states refused so far.
    pub fn forged_total(&self) -> u64 {
        self.forged_total
    }

    fn on_sample(&mut self, s: SafetyState, now_ns: u64) {
        self.held = s;
        self.heard = true;
        if now_ns.saturating_sub(s.issued_mono_ns) <= self.limit_ns {
            self.last_fresh_ns = Some(now_ns);
        }
    }

    /// The state as received (what the supervisor last said).
    pub fn held(&self) -> &SafetyState {
        &self.held
    }

    /// Whether the held state is `Armed` but no fresh sample came within the limit.
    fn judge(&self, now_ns: u64) -> bool {
        self.held.is_armed()
            && self
                .last_fresh_ns
                .is_none_or(|t| now_ns.saturating_sub(t) > self.limit_ns)
    }

    /// Re-judge at `now_ns`; returns the transition if the verdict changed.
    pub fn update(&mut self, now_ns: u64) -> Option<Transition> {
        let stale = self.judge(now_ns);
        if stale == self.stale {
            return None;
        }
        self.stale = stale;
        Some(if stale {
            self.stale_events += 1;
            Transition::Stale {
                silent_ns: self
                    .last_fresh_ns
                    .map_or(u64::MAX, |t| now_ns.saturating_sub(t)),
                epoch: self.held.epoch,
            }
        } else {
            Transition::Fresh {
                armed: self.held.is_armed(),
                epoch: self.held.epoch,
            }
        })
    }

    /// Stale as of the last [`Self::update`].
    pub fn is_stale(&self) -> bool {
        self.stale
    }

    /// Times the held state went stale.
    pub fn stale_events(&self) -> u64 {
        self.stale_events
    }

    /// What the bridge obeys: the held state, or `SafeStopped` (same epoch) while stale
    /// or when a forged state came under this epoch.
    pub fn effective(&self) -> SafetyState {
        if self.stale || self.spent_epoch == Some(self.held.epoch) {
            SafetyState {
                mode: SafetyMode::SafeStopped as u8,
                ..self.held
            }
        } else {
            self.held
        }
    }
}

/// One line per change of the staleness verdict (never per cycle).
pub fn log_transition(t: Option<Transition>, limit_ns: u64) {
    match t {
        Some(Transition::Stale { silent_ns, epoch }) => tracing::warn!(
            silent_ms = silent_ns / 1_000_000,
            limit_ms = limit_ns / 1_000_000,
            epoch,
            "safety state stale: no safety sample within the limit; acting as SafeStopped"
        ),
        Some(Transition::Fresh { armed, epoch }) => tracing::info!(
            armed,
            epoch,
            "fresh safety state again; obeyed (commands of an older epoch stay dropped)"
        ),
        None => {}
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn signer() -> fieldctl_ipc::auth::SafetySigner {
        fieldctl_ipc::auth::SafetySigner::from_seed("t", [3; 32])
    }

    fn state(armed: bool, epoch: u64, issued: u64) -> SafetyState {
        SafetyState {
            issued_mono_ns: issued,
            epoch,
            mode: if armed {
                SafetyMode::Armed as u8
            } else {
                SafetyMode::SafeStopped as u8
            },
            ..Default::default()
        }
    }

    #[test]
    fn armed_goes_stale_once_after_the_limit_and_only_a_sample_clears_it() {
        let mut w = SafetyWatch::new(1000 * MS, signer().verifier("t"));
        let t0 = 10_000 * MS;
        w.on_sample(state(true, 4, t0), t0);
        assert_eq!(w.update(t0), None);
        assert!(w.effective().is_armed());
        // At the limit: still fresh.
        assert_eq!(w.update(t0 + 1000 * MS), None);
        assert!(w.effective().is_armed());
        // Past it: one transition, SafeStopped of the same epoch.
        assert_eq!(
            w.update(t0 + 1001 * MS),
            Some(Transition::Stale {
                silent_ns: 1001 * MS,
                epoch: 4
            })
        );
        let e = w.effective();
        assert!(!e.is_armed());
        assert_eq!(e.epoch, 4);
        assert!(w.held().is_armed());
        // Reported once, however long it lasts.
        for ms in 1002..5000 {
            assert_eq!(w.update(t0 + ms * MS), None);
            assert!(!w.effective().is_armed());
        }
        assert_eq!(w.stale_events(), 1);
        // A fresh sample (same epoch) ends it.
        let t1 = t0 + 5000 * MS;
        w.on_sample(state(true, 4, t1), t1);
        assert_eq!(
            w.update(t1),
            Some(Transition::Fresh {
                armed: true,
                epoch: 4
            })
        );
        assert!(w.effective().is_armed());
        assert!(!w.is_stale());
    }

    #[test]
    fn safe_stopped_never_goes_stale_and_nothing_received_is_safe_stopped() {
        let mut w = SafetyWatch::new(100 * MS, signer().verifier("t"));
        assert_eq!(w.update(1_000_000 * MS), None);
        assert!(!w.effective().is_armed());
        assert!(!w.heard(), "nothing received yet");
        w.on_sample(state(false, 2, 5 * MS), 5 * MS);
        assert!(w.heard());
        assert_eq!(w.update(1_000_000 * MS), None);
        assert!(!w.effective().is_armed());
        assert_eq!(w.stale_events(), 0);
    }

    #[test]
    fn a_sample_already_old_when_received_does_not_count_as_fresh() {
        let mut w = SafetyWatch::new(1000 * MS, signer().verifier("t"));
        let now = 50_000 * MS;
        // A history sample of a publisher silent for 3 s: held, but stale at once.
        w.on_sample(state(true, 7, now - 3000 * MS), now);
        assert!(matches!(w.update(now), Some(Transition::Stale { .. })));
        assert!(!w.effective().is_armed());
        // A sample 900 ms old is fresh (within the limit); the clock runs from receipt.
        w.on_sample(state(true, 7, now + 100 * MS), now + 1000 * MS);
        assert!(matches!(
            w.update(now + 1000 * MS),
            Some(Transition::Fresh { .. })
        ));
        assert_eq!(w.update(now + 2000 * MS), None);
        assert!(matches!(
            w.update(now + 2001 * MS),
            Some(Transition::Stale { .. })
        ));
    }

    #[test]
    fn a_forged_state_is_refused_spends_the_epoch_and_only_a_new_epoch_arms() {
        let sg = signer();
        let mut w = SafetyWatch::new(1000 * MS, sg.verifier("t"));
        let signed = |seq: u64, armed: bool, epoch: u64, t: u64| {
            let mut s = SafetyState {
                seq,
                ..state(armed, epoch, t)
            };
            sg.sign(&mut s);
            s
        };
        let t0 = 10_000 * MS;
        assert!(w.offer(signed(1, true, 3, t0), t0));
        w.update(t0);
        assert!(w.effective().is_armed());
        // someone else's Armed with a higher epoch: refused, and the held epoch is spent
        let fake = SafetyState {
            seq: 99,
            ..state(true, 9, t0)
        };
        assert!(!w.offer(fake, t0 + MS));
        assert!(!w.effective().is_armed());
        assert_eq!(w.held().epoch, 3);
        assert!(w.intruded(t0 + MS));
        assert_eq!(w.forged_total(), 1);
        // the supervisor still says Armed under epoch 3: not obeyed
        assert!(w.offer(signed(2, true, 3, t0 + 20 * MS), t0 + 20 * MS));
        w.update(t0 + 20 * MS);
        assert!(!w.effective().is_armed());
        // a fake SafeStopped is not obeyed as a state either (no flip-flopping)
        let fake_stop = SafetyState {
            seq: 100,
            ..state(false, 3, t0)
        };
        assert!(!w.offer(fake_stop, t0 + 30 * MS));
        assert!(w.held().is_armed());
        // a replay of the genuine sample is refused too
        assert!(!w.offer(signed(2, true, 3, t0 + 20 * MS), t0 + 40 * MS));
        // the operator re-arms: a new epoch from the supervisor drives again
        let t1 = t0 + 3000 * MS;
        assert!(w.offer(signed(3, false, 4, t1), t1));
        assert!(w.offer(signed(4, true, 5, t1 + MS), t1 + MS));
        w.update(t1 + MS);
        assert!(w.effective().is_armed());
        assert!(!w.intruded(t1 + MS + FORGED_HOLD_NS));
    }

    #[test]
    fn wall_limit_is_scaled_and_floored() {
        assert_eq!(wall_limit_ns(1000, 1.0), 1000 * MS);
        assert_eq!(wall_limit_ns(1000, 5.0), 200 * MS);
        assert_eq!(wall_limit_ns(1000, 100.0), MIN_WALL_NS);
        assert_eq!(wall_limit_ns(1000, f64::NAN), 1000 * MS);
    }
}
