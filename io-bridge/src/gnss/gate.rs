//! What an epoch must pass before it is published: the epoch clock (placed on the
//! host clock, not ahead of it by more than the clock-discipline tolerance, not going
//! back) and then plausibility. Sans-IO: the host clocks are passed in.
//!
//! Refusals for a receiver clock ahead of the host (the epoch clock's `Future`, the
//! plausibility's `TimeLead`) are counted apart; [`CLOCK_AHEAD_AFTER`] of them in a row
//! with none published in between is a persistent clock fault, which the bridge's
//! heartbeat reports (`CLOCK_AHEAD`) and the supervisor stops on. A refused epoch
//! must also be reported to the merger ([`super::bridge::Verdict::Refused`]) so a
//! glitched time never becomes its "latest".

use super::clock::{EpochClock, HostClocks, Placed, Refusal};
use super::epoch::Epoch;
use super::plausible::{Accepted, Implausible, Plausibility};

/// Consecutive epochs refused for a receiver clock ahead of the host (none published
/// in between) that make the clock fault persistent: a few receiver periods, so one
/// glitched epoch never stops the machine.
pub const CLOCK_AHEAD_AFTER: u64 = 3;

/// Why an epoch was not published.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum GateRefusal {
    #[error(transparent)]
    Clock(Refusal),
    #[error(transparent)]
    Implausible(Implausible),
}

impl GateRefusal {
    /// The receiver's time is ahead of the host's (over the host clock, or stepped
    /// ahead of the fastest delivery).
    pub fn clock_ahead(&self) -> bool {
        matches!(
            self,
            GateRefusal::Clock(Refusal::Future { .. })
                | GateRefusal::Implausible(Implausible::TimeLead { .. })
        )
    }
}

/// The epoch clock and the plausibility filter of one receiver.
#[derive(Debug, Clone)]
pub struct EpochGate {
    pub clock: EpochClock,
    pub plaus: Plausibility,
    lead_run: u64,
    lead_refusals: u64,
}

impl EpochGate {
    pub fn new(clock: EpochClock, plaus: Plausibility) -> Self {
        Self {
            clock,
            plaus,
            lead_run: 0,
            lead_refusals: 0,
        }
    }

    /// Places and checks epoch `e`; `now` is a reading of the host clocks taken after
    /// its last byte was read.
    pub fn judge(&mut self, e: &Epoch, now: HostClocks) -> Result<(Placed, Accepted), GateRefusal> {
        let r = self
            .clock
            .place(e.utc_ms_of_day, e.last_rx_ns, now)
            .map_err(GateRefusal::Clock)
            .and_then(|placed| {
                self.plaus
                    .check(e, placed.utc_ms, e.last_rx_ns)
                    .map(|a| (placed, a))
                    .map_err(GateRefusal::Implausible)
            });
        match &r {
            Ok(_) => self.lead_run = 0,
            Err(why) if why.clock_ahead() => {
                self.lead_run += 1;
                self.lead_refusals += 1;
            }
            Err(_) => {}
        }
        r
    }

    /// Refusals for a receiver clock ahead since the last published epoch.
    pub fn lead_run(&self) -> u64 {
        self.lead_run
    }

    /// Every refusal for a receiver clock ahead.
    pub fn lead_refusals(&self) -> u64 {
        self.lead_refusals
    }

    /// The receiver's clock has been refused as ahead [`CLOCK_AHEAD_AFTER`] times in a
    /// row: a persistent fault, not a glitch.
    pub fn clock_ahead(&self) -> bool {
        self.lead_run >= CLOCK_AHEAD_AFTER
    }

    /// A new link: the time-lead reference starts again (another route, another delay).
    pub fn link_reset(&mut self) {
        self.plaus.link_reset();
    }
}

#[cfg(test)]
mod tests {
    //! The read path sans-IO: emulator bytes -> decoder -> merger -> gate, with the
    //! verdict fed back to the merger exactly as the core does ([`feed_bytes`]).
    use super::*;
    use crate::gnss::bridge::{BridgeEvent, Verdict, WireCounters, feed_bytes};
    use crate::gnss::clock::ClockSource;
    use crate::gnss::emulator::{EmulatorConfig, GnssTime, RtkEmulator, Truth};
    use crate::gnss::epoch::{EpochMerger, MergeConfig, kinds};
    use crate::gnss::plausible::PlausibilityConfig;
    use crate::gnss::stream::Decoder;
    use std::time::Duration;

    /// 2026-12-17 09:27:25.000 UTC, ms since the Unix epoch.
    const UTC0: i64 = 1_797_499_645_000;
    const MONO0: u64 = 50_000_000_000;
    const PERIOD_MS: i64 = 100;
    /// Serial link: the last byte arrives 20 ms after the epoch.
    const LINK_MS: i64 = 20;
    const HOUR: i64 = 3_600_000;
    const DAY: i64 = 24 * HOUR;

    fn gnss(utc_ms: i64) -> GnssTime {
        let gps = utc_ms - 315_964_800_000 + 18_000;
        GnssTime {
            gps_week: (gps / 604_800_000) as u16,
            gps_tow_ms: (gps % 604_800_000) as u32,
            leap_seconds: 18,
        }
    }

    /// What happened to epoch `k` of the stream.
    #[derive(Debug, Clone, Copy, PartialEq)]
    enum Fate {
        /// Published, with its age at receipt (host rx minus placed epoch), ms.
        Published {
            utc_ms: i64,
            age_ms: i64,
        },
        Refused(GateRefusal),
        /// Never emitted by the merger (a message for an epoch already emitted).
        Dropped,
    }

    struct Rig {
        emu: RtkEmulator,
        decoder: Decoder,
        merger: EpochMerger,
        counters: WireCounters,
        gate: EpochGate,
    }

    impl Rig {
        fn new() -> Self {
            let clock = EpochClock::new(ClockSource::HostUtc, Duration::from_millis(44));
            Self {
                emu: RtkEmulator::new(EmulatorConfig {
                    outputs: kinds::GGA | kinds::HDT,
                    ..EmulatorConfig::default()
                }),
                decoder: Decoder::new(),
                merger: EpochMerger::new(MergeConfig::default()),
                counters: WireCounters::default(),
                gate: EpochGate::new(clock, Plausibility::new(PlausibilityConfig::default())),
            }
        }

        /// Epoch `k` of a 10 Hz receiver whose clock is off by `offset_ms`, received
        /// `LINK_MS` later on a host whose clock is right.
        fn epoch(&mut self, k: i64, offset_ms: i64) -> Fate {
            let truth = Truth {
                lat_deg: 34.2611,
                lon_deg: 108.9422,
                height_m: 400.0,
                heading_deg: 90.0,
                pitch_deg: 0.0,
                vel_n_mps: 0.0,
                vel_e_mps: 0.0,
                vel_d_mps: 0.0,
            };
            let true_utc = UTC0 + k * PERIOD_MS;
            let mut buf = [0u8; 1024];
            let n = self
                .emu
                .epoch(&truth, gnss(true_utc + offset_ms), &mut buf)
                .unwrap();
            let rx = MONO0 + ((k * PERIOD_MS + LINK_MS) * 1_000_000) as u64;
            let now = HostClocks {
                mono_ns: rx,
                realtime_ns: (true_utc + LINK_MS) * 1_000_000,
            };
            let mut fate = Fate::Dropped;
            let gate = &mut self.gate;
            feed_bytes(
                &mut self.decoder,
                &mut self.merger,
                &mut self.counters,
                &buf[..n],
                rx,
                &mut |ev| match ev {
                    BridgeEvent::Epoch(e) => match gate.judge(&e, now) {
                        Ok((p, _)) => {
                            fate = Fate::Published {
                                utc_ms: p.utc_ms.unwrap(),
                                age_ms: (rx as i64 - p.epoch_mono_ns as i64) / 1_000_000,
                            };
                            Verdict::Published
                        }
                        Err(why) => {
                            fate = Fate::Refused(why);
                            Verdict::Refused
                        }
                    },
                    _ => Verdict::Published,
                },
            );
            fate
        }
    }

    fn fresh(f: Fate, k: i64) -> bool {
        f == Fate::Published {
            utc_ms: UTC0 + k * PERIOD_MS,
            age_ms: LINK_MS,
        }
    }

    #[test]
    fn a_glitched_epoch_never_deafens_the_next_correct_one_publishes() {
        for glitch in [
            100,
            600,
            HOUR,
            DAY,
            -13 * HOUR,
            -DAY,
            -100,
            -600,
            12 * HOUR + 1,
            DAY - 300,
        ] {
            let mut r = Rig::new();
            for k in 0..10 {
                assert!(fresh(r.epoch(k, 0), k), "glitch {glitch}: epoch {k}");
            }
            let g = r.epoch(10, glitch);
            match g {
                // A whole day is the same time of day (GGA carries no date): that
                // epoch is correct as it reads.
                Fate::Published { .. } => assert!(fresh(g, 10), "glitch {glitch}: {g:?}"),
                Fate::Refused(_) | Fate::Dropped => {}
            }
            if glitch.rem_euclid(DAY) != 0 {
                assert!(!fresh(g, 10), "glitch {glitch} published as fresh: {g:?}");
            }
            // The very next correct epoch (one receiver period later) publishes, and
            // so does every one after it.
            for k in 11..40 {
                let f = r.epoch(k, 0);
                assert!(fresh(f, k), "glitch {glitch}: epoch {k} after it: {f:?}");
            }
            // One glitch is not a persistent clock fault.
            assert!(!r.gate.clock_ahead(), "glitch {glitch}");
            assert_eq!(r.gate.lead_run(), 0);
        }
    }

    #[test]
    fn a_run_of_glitches_is_refused_and_the_stream_after_it_publishes() {
        let mut r = Rig::new();
        for k in 0..10 {
            assert!(fresh(r.epoch(k, 0), k));
        }
        // Five epochs 1 h ahead: refused, counted, persistent.
        for k in 10..15 {
            assert!(matches!(
                r.epoch(k, HOUR),
                Fate::Refused(GateRefusal::Clock(Refusal::Future { .. }))
            ));
        }
        assert!(r.gate.clock_ahead());
        assert_eq!(r.gate.lead_refusals(), 5);
        assert!(fresh(r.epoch(15, 0), 15));
        assert!(!r.gate.clock_ahead());
    }

    #[test]
    fn a_receiver_clock_persistently_ahead_is_refused_counted_and_flagged() {
        // -13 h reads as 11 h ahead (the day is resolved within half a day of the host).
        for off in [100, 150, 550, 1000, HOUR, 11 * HOUR, -13 * HOUR] {
            let mut r = Rig::new();
            for k in 0..10 {
                assert!(fresh(r.epoch(k, 0), k));
            }
            for k in 10..40 {
                let f = r.epoch(k, off);
                assert!(
                    matches!(f, Fate::Refused(why) if why.clock_ahead()),
                    "offset {off}: epoch {k}: {f:?}"
                );
                assert_eq!(r.gate.clock_ahead(), k - 10 + 1 >= CLOCK_AHEAD_AFTER as i64);
            }
            assert_eq!(r.gate.lead_refusals(), 30, "offset {off}");
            assert_eq!(r.gate.clock.counters().future, 30, "offset {off}");
        }
    }

    #[test]
    fn a_receiver_clock_persistently_behind_is_never_published_as_fresh() {
        for off in [-100, -150, -600, -1000, -HOUR, -11 * HOUR] {
            let mut r = Rig::new();
            for k in 0..10 {
                assert!(fresh(r.epoch(k, 0), k));
            }
            let mut published = 0;
            for k in 10..200 {
                match r.epoch(k, off) {
                    // Published only as old as it is: stale for the kernel and the
                    // supervisor once older than the budget.
                    Fate::Published { utc_ms, age_ms } => {
                        assert_eq!(utc_ms, UTC0 + k * PERIOD_MS + off, "offset {off}");
                        assert_eq!(age_ms, LINK_MS - off, "offset {off}");
                        published += 1;
                    }
                    Fate::Refused(GateRefusal::Clock(Refusal::Backwards { .. }))
                    | Fate::Dropped => {}
                    f => panic!("offset {off}: epoch {k}: {f:?}"),
                }
            }
            // Behind by less than the 19 s of the run: the receiver's time passes
            // the last accepted epoch again and publishes (old); further behind it
            // never does.
            if -off < 19_000 {
                assert!(published > 0, "offset {off}");
            } else {
                assert_eq!(published, 0, "offset {off}");
            }
            assert!(!r.gate.clock_ahead());
        }
    }
}
