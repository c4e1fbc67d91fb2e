//! Building blocks shared by both plants: seeded random streams, the bounded slip walk,
//! the VFD output-frequency ramp, the RTK receiver model and the link delay queue.
//!
//! Every random quantity is drawn from its own ChaCha8 stream, keyed by (scenario seed,
//! component id), so adding a tower or a sensor does not change the draws of the others
//! and the same scenario and seed always give bit-identical runs. Time is simulated
//! seconds, positions are metres in the navigation frame, angles radians.

use crate::scenario::{DriveRamp, FixKind, Outage, SlipWalk};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use std::collections::VecDeque;

/// Stream ids: one block of 1000 per component kind, plus the tower/wheel index.
pub mod stream {
    pub const SLIP: u64 = 1000;
    pub const RTK: u64 = 2000;
    pub const SENSOR_LINK: u64 = 3000;
    pub const COMMAND_LINK: u64 = 4000;
    pub const IMU: u64 = 5000;
    pub const GROUND: u64 = 6000;
}

/// A seeded random stream.
#[derive(Debug, Clone)]
pub struct Stream(ChaCha8Rng);

impl Stream {
    pub fn new(seed: u64, id: u64) -> Self {
        let mut r = ChaCha8Rng::seed_from_u64(seed);
        r.set_stream(id);
        Self(r)
    }
    /// Standard normal draw.
    pub fn normal(&mut self) -> f64 {
        self.0.sample(StandardNormal)
    }
    /// Uniform draw in [lo, hi].
    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        if hi <= lo {
            lo
        } else {
            lo + (hi - lo) * self.0.random::<f64>()
        }
    }
}

/// Multiplicative ground-speed factor `1 + s(t)`: s is an Ornstein-Uhlenbeck process with
/// stationary deviation `sigma` and correlation time `tau_s`, clamped to +-`bound`
/// (slip and rolling resistance change slowly along a wheel track, never without bound).
#[derive(Debug, Clone)]
pub struct SlipProcess {
    p: SlipWalk,
    s: f64,
    rng: Stream,
}

impl SlipProcess {
    pub fn new(p: SlipWalk, mut rng: Stream) -> Self {
        // Start from the stationary distribution, not from zero.
        let s = (p.sigma * rng.normal()).clamp(-p.bound, p.bound);
        Self { p, s, rng }
    }
    pub fn factor(&self) -> f64 {
        1.0 + self.s
    }
    pub fn step(&mut self, dt: f64) {
        // Exact OU discretisation.
        let a = (-dt / self.p.tau_s).exp();
        let q = self.p.sigma * (1.0 - a * a).sqrt();
        self.s = (a * self.s + q * self.rng.normal()).clamp(-self.p.bound, self.p.bound);
    }
}

/// A VFD's output frequency: it follows the commanded frequency along a linear ramp of
/// `base_hz / accel_s` Hz/s up and `base_hz / decel_s` down (the acceleration and
/// deceleration time parameters of a general-purpose vector VFD are defined from 0 Hz to
/// the base frequency). A sign change passes through 0 Hz.
#[derive(Debug, Clone, Copy)]
pub struct VfdRamp {
    p: DriveRamp,
    /// Signed output frequency, Hz (negative = reverse).
    pub out_hz: f64,
    /// Signed commanded frequency, Hz.
    pub cmd_hz: f64,
    /// Quick stop commanded: ramp down at the quick-stop rate (`DriveRamp::quick_s`).
    pub quick: bool,
}

impl VfdRamp {
    pub fn new(p: DriveRamp) -> Self {
        Self {
            p,
            out_hz: 0.0,
            cmd_hz: 0.0,
            quick: false,
        }
    }
    pub fn step(&mut self, dt: f64) {
        let up = if self.p.accel_s > 0.0 {
            self.p.base_hz / self.p.accel_s * dt
        } else {
            f64::INFINITY
        };
        let decel_s = match self.p.quick_s {
            Some(q) if self.quick => q,
            _ => self.p.decel_s,
        };
        let down = if decel_s > 0.0 {
            self.p.base_hz / decel_s * dt
        } else {
            f64::INFINITY
        };
        let (o, c) = (self.out_hz, self.cmd_hz);
        // Magnitude rising in the same direction uses the accel rate, else decel.
        let rising = c.abs() > o.abs() && (o == 0.0 || o.signum() == c.signum());
        let rate = if rising { up } else { down };
        let diff = c - o;
        let mut next = if diff.abs() <= rate {
            c
        } else {
            o + rate * diff.signum()
        };
        if o != 0.0 && next != 0.0 && next.signum() != o.signum() {
            next = 0.0; // stop at zero before reversing
        }
        self.out_hz = next;
    }
}

/// What a receiver reports at one epoch.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RtkFix {
    /// Measurement epoch (simulated time), s.
    pub t: f64,
    pub x: f64,
    pub y: f64,
    pub heading: f64,
    pub fix: FixKind,
}

/// A dual-antenna RTK receiver: Gaussian position and heading noise, scheduled fix
/// outages (float: larger noise, none: no output).
#[derive(Debug, Clone)]
pub struct RtkReceiver {
    pub period_s: f64,
    pub sigma_fixed: f64,
    pub sigma_float: f64,
    pub sigma_heading: f64,
    outages: Vec<Outage>,
    next_t: f64,
    rng: Stream,
}

impl RtkReceiver {
    pub fn new(
        period_s: f64,
        sigma_fixed: f64,
        sigma_float: f64,
        sigma_heading: f64,
        outages: Vec<Outage>,
        mut rng: Stream,
    ) -> Self {
        // Receivers are not phase-locked to each other: random epoch phase.
        let next_t = rng.uniform(0.0, period_s);
        Self {
            period_s,
            sigma_fixed,
            sigma_float,
            sigma_heading,
            outages,
            next_t,
            rng,
        }
    }

    pub fn fix_at(&self, t: f64) -> FixKind {
        self.outages
            .iter()
            .find(|o| t >= o.from_s && t < o.to_s)
            .map_or(FixKind::Fixed, |o| o.fix)
    }

    /// Called every plant step with the true pose; returns a measurement when an epoch is due.
    pub fn poll(&mut self, t: f64, x: f64, y: f64, heading: f64) -> Option<RtkFix> {
        if t + 1e-12 < self.next_t {
            return None;
        }
        let epoch = self.next_t;
        self.next_t += self.period_s;
        // Draw the noise whatever the fix so an outage does not shift later draws.
        let (nx, ny, nh) = (self.rng.normal(), self.rng.normal(), self.rng.normal());
        let fix = self.fix_at(epoch);
        let sigma = match fix {
            FixKind::Fixed => self.sigma_fixed,
            FixKind::Float => self.sigma_float,
            FixKind::None => return None,
        };
        Some(RtkFix {
            t: epoch,
            x: x + sigma * nx,
            y: y + sigma * ny,
            heading: heading + self.sigma_heading * nh,
            fix,
        })
    }
}

/// One-way link with a uniform random delay in [min, max] per message and in-order
/// delivery (a message never arrives before the one sent ahead of it).
#[derive(Debug, Clone)]
pub struct Link<T> {
    min_s: f64,
    max_s: f64,
    queue: VecDeque<(f64, T)>,
    last_arrival: f64,
    rng: Stream,
}

impl<T> Link<T> {
    pub fn new(min_s: f64, max_s: f64, rng: Stream) -> Self {
        Self {
            min_s,
            max_s,
            queue: VecDeque::new(),
            last_arrival: f64::NEG_INFINITY,
            rng,
        }
    }
    pub fn send(&mut self, now: f64, msg: T) {
        self.send_not_before(now, msg, now);
    }

    /// Like [`Self::send`], but the message does not arrive before `floor` (a DTU that
    /// buffers through an outage and flushes at its end).
    pub fn send_not_before(&mut self, now: f64, msg: T, floor: f64) {
        let delay = if self.max_s > 0.0 {
            self.rng.uniform(self.min_s, self.max_s)
        } else {
            0.0
        };
        let arrival = (now + delay).max(self.last_arrival).max(floor);
        self.last_arrival = arrival;
        self.queue.push_back((arrival, msg));
    }
    /// Pop the next message that has arrived by `now`.
    pub fn recv(&mut self, now: f64) -> Option<(f64, T)> {
        if self.queue.front().is_some_and(|(a, _)| *a <= now + 1e-12) {
            self.queue.pop_front()
        } else {
            None
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ramp_is_linear_at_the_configured_rate() {
        let mut v = VfdRamp::new(DriveRamp {
            accel_s: 10.0,
            decel_s: 5.0,
            base_hz: 50.0,
            quick_s: None,
        });
        v.cmd_hz = 40.0;
        for _ in 0..20 {
            v.step(0.1);
        }
        assert!((v.out_hz - 10.0).abs() < 1e-9, "{}", v.out_hz); // 5 Hz/s for 2 s
        for _ in 0..100 {
            v.step(0.1);
        }
        assert_eq!(v.out_hz, 40.0);
        v.cmd_hz = -10.0;
        v.step(1.0); // decel 10 Hz/s
        assert!((v.out_hz - 30.0).abs() < 1e-9);
        // 30 -> 0 at 10 Hz/s (3 s), then 0 -> -10 at 5 Hz/s (2 s).
        for _ in 0..40 {
            v.step(0.1);
        }
        assert!((v.out_hz + 5.0).abs() < 1e-9, "{}", v.out_hz);
        for _ in 0..10 {
            v.step(0.1);
        }
        assert_eq!(v.out_hz, -10.0);
    }

    #[test]
    fn slip_stays_bounded_and_has_the_configured_spread() {
        let mut s = SlipProcess::new(
            SlipWalk {
                sigma: 0.02,
                tau_s: 5.0,
                bound: 0.03,
            },
            Stream::new(7, 1),
        );
        let mut sum2 = 0.0;
        let n = 200_000;
        for _ in 0..n {
            s.step(0.1);
            let d = s.factor() - 1.0;
            assert!(d.abs() <= 0.03 + 1e-15);
            sum2 += d * d;
        }
        let sd = (sum2 / n as f64).sqrt();
        assert!(sd > 0.012 && sd < 0.02, "sd {sd}");
    }

    #[test]
    fn link_keeps_order_and_delay_bounds() {
        let mut l = Link::new(0.1, 0.4, Stream::new(1, 2));
        for k in 0..100 {
            l.send(k as f64 * 0.05, k);
        }
        let mut got = Vec::new();
        let mut t = 0.0;
        while t < 10.0 {
            while let Some((a, m)) = l.recv(t) {
                let sent = m as f64 * 0.05;
                assert!(a - sent >= 0.1 - 1e-12 && a - sent <= 0.4 + 0.05 + 1e-12);
                got.push(m);
            }
            t += 0.01;
        }
        assert_eq!(got, (0..100).collect::<Vec<_>>());
    }

    #[test]
    fn streams_are_reproducible_and_independent() {
        let a: Vec<f64> = (0..5)
            .map(|_| 0.0)
            .scan(Stream::new(3, 1), |s, _| Some(s.normal()))
            .collect();
        let b: Vec<f64> = (0..5)
            .map(|_| 0.0)
            .scan(Stream::new(3, 1), |s, _| Some(s.normal()))
            .collect();
        let c: Vec<f64> = (0..5)
            .map(|_| 0.0)
            .scan(Stream::new(3, 2), |s, _| Some(s.normal()))
            .collect();
        assert_eq!(a, b);
        assert_ne!(a, c);
    }
}
