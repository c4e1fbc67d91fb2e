//! Stops that account for the stop: the sync error at *standstill*, predicted from the
//! towers' measured speeds and the drives' configured stop (issue 12 item 1).
//!
//! A stop decided at a measured sync error e_now does not end there: after the decision
//! the command still has to reach the drives (`stop_delay_s`), and then every VFD ramps
//! its output frequency down at `decel_hz_per_s` (its normal ramp-down, or the quick stop
//! a VFD offers). A tower moving at ground speed v (through the drive map at frequency
//! f(v)) covers
//!
//! ```text
//! d(v) = v · (stop_delay_s + t_stop / 2),   t_stop = f(v) / decel_hz_per_s
//! ```
//!
//! before it stands still (the map is close to proportional, so the linear frequency
//! ramp is a near-linear speed ramp). A stuck tower (v = 0) covers nothing. The
//! predicted sync error of sub-tower i at standstill is
//!
//! ```text
//! e_stop,i = (x_i + d(v_i)) − (x_0 + d(v_0))
//! ```
//!
//! with each x extrapolated from its sample's measurement time to now. Positions and
//! speeds come from an exponentially weighted least-squares line through each tower's
//! fixes (time constant `speed_tau_s`), so the estimate does not need a fixed sample
//! rate; until the fixes span two time constants the raw sample and zero speed are
//! used (the measured limit covers the start). The
//! controller trips when |e_stop,i| > `limit_m` − `margin_m`; the margin covers the
//! measurement noise of the prediction and the estimator's lag.
//!
//! A tower's estimated coast is clipped to the coast of its last command (it cannot
//! coast faster than it was driven; the clip removes the upward half of the speed
//! noise); a stuck tower's estimate is near zero whatever its command.
//!
//! [`worst_case`] is the configuration check: a neighbour stuck while the other tower
//! runs at v, detected after `detect_s`, must still stand still inside the limit:
//! v · (detect_s + stop_delay_s + t_stop(v) / 2) ≤ limit_m − margin_m, with v the set
//! speed for the quick stop and set speed × [`RAMP_SPEED_HEADROOM`] for the ramp-down.

use crate::control::{MAX_SUB_TOWERS, ParamError, check_param};
use crate::drive::{DriveMap, DriveParams};
use crate::kinematics::MAX_TOWERS;

use super::irrigator::{IrrigatorInput, StopReason};

/// How the drives stop and what the stop must achieve.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StandstillModel {
    /// True |sync| that must hold at standstill, m (the field limit, 0.30 m).
    pub limit_m: f64,
    /// Taken off the limit for measurement noise and estimator lag, m.
    pub margin_m: f64,
    /// From the stop decision until the drives begin to decelerate, s (command link,
    /// bus cycle).
    pub stop_delay_s: f64,
    /// Deceleration of the stop the drives will be given, Hz/s (normal ramp-down or
    /// quick stop).
    pub decel_hz_per_s: f64,
    /// Time constant of the speed estimate, s.
    pub speed_tau_s: f64,
    /// Drive map of the towers (speed -> frequency).
    pub drive: DriveParams,
    /// The drives' running ramps, Hz/s (acceleration, deceleration): the output
    /// frequency follows a command only at these rates, so a tower whose command just
    /// dropped still runs at its earlier output and coasts from there.
    pub ramp_up_hz_per_s: f64,
    pub ramp_down_hz_per_s: f64,
}

impl StandstillModel {
    /// The field limit of 0.30 m with a 0.08 m margin, 0.4 s stop delay, 3 s speed
    /// estimate, seed 000 drives; `decel_hz_per_s` from the drive configuration.
    pub fn field(decel_hz_per_s: f64) -> Self {
        Self {
            limit_m: 0.30,
            margin_m: 0.08,
            stop_delay_s: 0.4,
            decel_hz_per_s,
            speed_tau_s: 3.0,
            drive: DriveParams::reference(),
            ramp_up_hz_per_s: 5.0,
            ramp_down_hz_per_s: 5.0,
        }
    }

    /// Check every field.
    pub fn validate(&self) -> Result<DriveMap, ParamError> {
        check_param("standstill.limit_m", self.limit_m, 1e-3, 100.0)?;
        check_param("standstill.margin_m", self.margin_m, 0.0, self.limit_m)?;
        check_param("standstill.stop_delay_s", self.stop_delay_s, 0.0, 60.0)?;
        check_param(
            "standstill.decel_hz_per_s",
            self.decel_hz_per_s,
            1e-3,
            1.0e6,
        )?;
        check_param("standstill.speed_tau_s", self.speed_tau_s, 0.05, 600.0)?;
        check_param(
            "standstill.ramp_up_hz_per_s",
            self.ramp_up_hz_per_s,
            1e-3,
            1.0e6,
        )?;
        check_param(
            "standstill.ramp_down_hz_per_s",
            self.ramp_down_hz_per_s,
            1e-3,
            1.0e6,
        )?;
        DriveMap::new(self.drive).map_err(|_| ParamError {
            field: "standstill.drive",
            value: f64::NAN,
            min: f64::NAN,
            max: f64::NAN,
        })
    }

    /// Distance a tower moving at `v` m/s covers until it stands still, m (signed).
    pub fn stopping_distance(&self, map: &DriveMap, v: f64) -> f64 {
        if !v.is_finite() {
            return 0.0;
        }
        let f = map.speed_to_freq(v).map(|c| c.hz).unwrap_or(0.0);
        // a request below the drive's stop speed is already a stop
        let t_stop = f / self.decel_hz_per_s;
        v * (self.stop_delay_s + 0.5 * t_stop)
    }
}

/// How much faster than the set speed a law may drive a tower while it catches up
/// with a neighbour, as a factor on the set speed. The paper's PI drove a catching-up
/// tower of a 16-tower machine at up to 1.8× set speed for a few seconds; a stall that
/// comes during such a burst lets that tower coast from there, and a 10 s ramp-down
/// from 1.8× set speed coasts about three times as far as from the set speed
/// (docs/accuracy.md, "Stuck drives"). The configuration check therefore accepts the
/// normal ramp-down only where it still fits the limit from set speed × this factor;
/// beyond that the VFD's quick stop is required, which stops a tower within about a
/// second whatever its speed.
pub const RAMP_SPEED_HEADROOM: f64 = 1.5;

/// The deceleration the drives are given on a safe stop.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StopKind {
    /// The normal ramp-down (the VFD's `decel_time_s`).
    Ramp,
    /// The VFD's quick stop (`quick_stop_time_s`), for where the ramp cannot meet the
    /// field limit.
    Quick,
}

impl StopKind {
    /// Factor on the set speed the configuration check assumes for a stop of this
    /// kind: [`RAMP_SPEED_HEADROOM`] for the ramp-down (a tower catching up runs
    /// faster than the set speed and coasts from there), 1 for the quick stop (it
    /// stops a tower within about a second whatever its speed).
    pub fn headroom(self) -> f64 {
        match self {
            StopKind::Ramp => RAMP_SPEED_HEADROOM,
            StopKind::Quick => 1.0,
        }
    }
}

/// The configuration check of the standstill guard over every drive of a machine.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Assessment {
    /// Worst-case true |sync| at standstill over the drives, m.
    pub worst_case_m: f64,
    /// limit − margin, m.
    pub budget_m: f64,
    /// Fastest set speed whose worst case fits the budget on every drive, m/s.
    pub max_set_speed_mps: f64,
}

impl Assessment {
    /// The configuration meets the limit.
    pub fn fits(&self) -> bool {
        self.worst_case_m <= self.budget_m
    }
}

/// A neighbour stuck while the machine runs at `set_speed_mps`, detected `detect_s`
/// after it stalled, stopped with a stop of `kind`: the worst case over `drives`
/// (each drive's standstill model and validated map), from set speed ×
/// [`StopKind::headroom`]. The kernel's and the simulator's configuration checks
/// both decide with this; they differ only in the detection time and the models.
pub fn assess(
    set_speed_mps: f64,
    kind: StopKind,
    detect_s: f64,
    drives: impl IntoIterator<Item = (StandstillModel, DriveMap)>,
) -> Assessment {
    let headroom = kind.headroom();
    let v = libm::fabs(set_speed_mps) * headroom;
    let mut out = Assessment {
        worst_case_m: 0.0,
        budget_m: f64::INFINITY,
        max_set_speed_mps: f64::INFINITY,
    };
    for (model, map) in drives {
        out.budget_m = out.budget_m.min(model.limit_m - model.margin_m);
        out.worst_case_m = out.worst_case_m.max(worst_case(&model, &map, v, detect_s));
        out.max_set_speed_mps = out
            .max_set_speed_mps
            .min(max_speed(&model, &map, detect_s) / headroom);
    }
    out
}

/// Worst-case sync error at standstill for a neighbour stuck while the other tower runs
/// at `v` m/s (set speed × headroom), detected `detect_s` after it stalled:
/// v · (detect_s + stop_delay_s + t_stop(v) / 2), m. The configuration is acceptable
/// when this is ≤ limit − margin.
pub fn worst_case(model: &StandstillModel, map: &DriveMap, v: f64, detect_s: f64) -> f64 {
    let v = libm::fabs(v);
    v * detect_s + model.stopping_distance(map, v)
}

/// Fastest speed whose [`worst_case`] fits in limit − margin, m/s (bisection); divide by
/// the headroom the check applies to get the fastest set speed.
pub fn max_speed(model: &StandstillModel, map: &DriveMap, detect_s: f64) -> f64 {
    let budget = model.limit_m - model.margin_m;
    let (mut lo, mut hi) = (0.0, map.freq_to_speed(1.0e6).unwrap_or(1.0));
    if worst_case(model, map, hi, detect_s) <= budget {
        return hi;
    }
    for _ in 0..60 {
        let mid = 0.5 * (lo + hi);
        if worst_case(model, map, mid, detect_s) <= budget {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    lo
}

/// Exponentially weighted least-squares line through one tower's fixes. Times are
/// kept relative to the newest sample, positions relative to the first.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
struct SpeedEstimate {
    t_last: f64,
    t_first: f64,
    x_ref: f64,
    x_last: f64,
    /// Time between the last two fixes, s (0 until there are two).
    interval: f64,
    s0: f64,
    st: f64,
    sx: f64,
    stt: f64,
    stx: f64,
    started: bool,
}

impl SpeedEstimate {
    fn add(&mut self, t: f64, x: f64, tau: f64) {
        if !self.started {
            *self = Self {
                t_last: t,
                t_first: t,
                x_ref: x,
                x_last: x,
                s0: 1.0,
                started: true,
                ..Self::default()
            };
            return;
        }
        let d = t - self.t_last;
        if d <= 1e-6 {
            return; // the same fix again
        }
        self.interval = d;
        // shift the time origin to t, then decay the old samples
        self.stx -= d * self.sx;
        self.stt += -2.0 * d * self.st + d * d * self.s0;
        self.st -= d * self.s0;
        let w = libm::exp(-d / tau);
        self.s0 *= w;
        self.st *= w;
        self.sx *= w;
        self.stt *= w;
        self.stx *= w;
        let xr = x - self.x_ref;
        self.s0 += 1.0;
        self.sx += xr;
        self.t_last = t;
        self.x_last = x;
    }

    /// Smoothed position at the newest sample (the line's intercept), m; the raw
    /// sample until the estimate is ready.
    fn position(&self, tau: f64) -> f64 {
        let den = self.s0 * self.stt - self.st * self.st;
        if !self.started || den <= 1e-12 || self.t_last - self.t_first < 2.0 * tau {
            return self.x_last;
        }
        self.x_ref + (self.sx * self.stt - self.st * self.stx) / den
    }

    /// Slope, m/s; 0 until the samples span two time constants (a slope through a
    /// few noisy fixes is noise, and the measured limit covers the start).
    fn speed(&self, tau: f64) -> f64 {
        let den = self.s0 * self.stt - self.st * self.st;
        if !self.started || den <= 1e-12 || self.t_last - self.t_first < 2.0 * tau {
            return 0.0;
        }
        (self.s0 * self.stx - self.st * self.sx) / den
    }
}

/// The prediction of one step for the worst sub-tower.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Prediction {
    /// Sub-tower index (1-based).
    pub index: usize,
    /// Measured e_s,i now, m.
    pub e_s: f64,
    /// Predicted e_s,i at standstill, m.
    pub e_stop: f64,
    /// Predicted e_s,i at standstill if the stop were decided only on the next fix
    /// (one fix interval later, at the current relative speed), m: what the trip acts
    /// on, so that a fast-growing error is not first seen one interval too late.
    pub e_next: f64,
}

/// Per-tower speed estimates and the standstill prediction.
#[derive(Debug, Clone, PartialEq)]
pub struct StandstillGuard {
    model: StandstillModel,
    map: DriveMap,
    est: heapless::Vec<SpeedEstimate, MAX_TOWERS>,
    /// Each tower's drive output frequency as its ramps let it follow the commands,
    /// signed Hz (main tower: mean of its two wheel sets), and its ground speed through
    /// the map, m/s; empty until the first command.
    out_hz: heapless::Vec<f64, MAX_TOWERS>,
    cmd: heapless::Vec<f64, MAX_TOWERS>,
    /// Time of the last step and of the last ramp update, s.
    now: f64,
    t_cmd: Option<f64>,
    /// Predicted e_s,i at standstill of every tower of the last step (index 0, the main
    /// tower, is 0), m; empty when the last step had an invalid tower.
    pred: heapless::Vec<f64, MAX_TOWERS>,
    last: Option<Prediction>,
}

impl StandstillGuard {
    /// Validate the model.
    pub fn new(model: StandstillModel) -> Result<Self, ParamError> {
        let map = model.validate()?;
        Ok(Self {
            model,
            map,
            est: heapless::Vec::new(),
            out_hz: heapless::Vec::new(),
            cmd: heapless::Vec::new(),
            now: 0.0,
            t_cmd: None,
            pred: heapless::Vec::new(),
            last: None,
        })
    }

    /// The model in use.
    pub fn model(&self) -> &StandstillModel {
        &self.model
    }

    /// The last step's worst prediction.
    pub fn last(&self) -> Option<Prediction> {
        self.last
    }

    /// The last step's predicted sync error at standstill of tower `i` (1-based
    /// sub-tower index), m; None for the main tower, an unknown tower, or after a step
    /// with an invalid tower.
    pub fn predicted(&self, i: usize) -> Option<f64> {
        if i == 0 {
            return None;
        }
        self.pred.get(i).copied()
    }

    /// Forget the speed estimates.
    pub fn reset(&mut self) {
        self.est.clear();
        self.out_hz.clear();
        self.cmd.clear();
        self.t_cmd = None;
        self.pred.clear();
        self.last = None;
    }

    /// The drives' commands of this step. A tower does not coast faster than its drive
    /// runs, so an estimated speed above it (noise) is clipped to it; the drive's
    /// output is modelled through its ramps (a command that just dropped leaves the
    /// output high for a while, and the coast with it).
    pub fn commanded(&mut self, out: &super::irrigator::IrrigatorOutput) {
        let dt = match self.t_cmd {
            Some(t) if self.now > t => self.now - t,
            Some(_) => 0.0,
            None => 0.0,
        };
        self.t_cmd = Some(self.now);
        let n = out.sub.len() + 1;
        if self.out_hz.len() != n {
            // first command (or a new machine size): the drives start from standstill
            self.out_hz.clear();
            for _ in 0..n {
                let _ = self.out_hz.push(0.0);
            }
        }
        let (up, down) = (self.model.ramp_up_hz_per_s, self.model.ramp_down_hz_per_s);
        let follow = |f_out: f64, f_cmd: f64| {
            let rate = if f_out * f_cmd >= 0.0 && libm::fabs(f_cmd) > libm::fabs(f_out) {
                up
            } else {
                down
            };
            let step = rate * dt;
            f_out + (f_cmd - f_out).clamp(-step, step)
        };
        let main = 0.5 * (out.main_left.freq.signed_hz() + out.main_right.freq.signed_hz());
        self.out_hz[0] = follow(self.out_hz[0], main);
        for (k, d) in out.sub.iter().enumerate() {
            self.out_hz[k + 1] = follow(self.out_hz[k + 1], d.freq.signed_hz());
        }
        self.cmd.clear();
        for &f in &self.out_hz {
            let _ = self.cmd.push(self.map.freq_to_speed(f).unwrap_or(0.0));
        }
    }

    /// Take this step's samples; a stop when the predicted standstill sync error of
    /// some sub-tower is beyond limit − margin. Invalid towers are the law's to refuse.
    pub fn step(&mut self, input: &IrrigatorInput) -> Option<StopReason> {
        self.now = input.time;
        let n = input.towers.len().min(MAX_SUB_TOWERS + 1);
        if self.est.len() != n {
            self.est.clear();
            for _ in 0..n {
                let _ = self.est.push(SpeedEstimate::default());
            }
        }
        let mut ok = true;
        for (k, t) in input.towers.iter().take(n).enumerate() {
            if t.valid && t.x.is_finite() && t.age.is_finite() {
                self.est[k].add(input.time - t.age, t.x, self.model.speed_tau_s);
            } else {
                ok = false;
            }
        }
        self.pred.clear();
        if !ok || n < 2 {
            return None;
        }
        let now = input.time;
        let cmd = &self.cmd;
        // Where tower k stands still, (least, most) coast: the most is its drive's
        // output (a tower does not coast faster than its drive runs, which clips the
        // upward half of the estimate's noise), the least the speed estimate if lower
        // (a stuck tower's drive still runs). The estimate lags a stall by about
        // `speed_tau_s`, so each sync error takes the pair that makes it worst.
        let stand = |k: usize| {
            let e = &self.est[k];
            let v = e.speed(self.model.speed_tau_s);
            let here = e.position(self.model.speed_tau_s) + v * (now - e.t_last);
            let coast = self.model.stopping_distance(&self.map, v);
            let (lo, hi) = match cmd.get(k) {
                Some(&vc) => {
                    let dc = self.model.stopping_distance(&self.map, vc);
                    if coast * dc <= 0.0 {
                        // moving against its command (or one of them zero): it stops,
                        // it does not coast on
                        (0.0, dc)
                    } else if libm::fabs(coast) > libm::fabs(dc) {
                        (dc, dc)
                    } else {
                        (coast, dc)
                    }
                }
                None => (coast, coast),
            };
            let (lo, hi) = if lo <= hi { (lo, hi) } else { (hi, lo) };
            (here + lo, here + hi)
        };
        let x0 = input.towers[0].x;
        let (s0_lo, s0_hi) = stand(0);
        let mut worst = Prediction::default();
        let mut pred = heapless::Vec::<f64, MAX_TOWERS>::new();
        let _ = pred.push(0.0);
        let tau = self.model.speed_tau_s;
        let v0 = self.est[0].speed(tau);
        for i in 1..n {
            let (lo, hi) = stand(i);
            let ahead = hi - s0_lo;
            let behind = lo - s0_hi;
            let e_stop = if libm::fabs(ahead) >= libm::fabs(behind) {
                ahead
            } else {
                behind
            };
            // The next chance to stop is the next fix: where the error grows (the
            // relative speed points away from zero), act on where it will be then.
            // At 3 m/min and 2 Hz fixes a stall adds 2.5 cm per interval.
            let look = self.est[i]
                .interval
                .max(self.est[0].interval)
                .clamp(0.0, 2.0);
            let rate = self.est[i].speed(tau) - v0;
            let e_next = if rate * e_stop > 0.0 {
                e_stop + rate * look
            } else {
                e_stop
            };
            let _ = pred.push(e_stop);
            if i == 1 || libm::fabs(e_next) > libm::fabs(worst.e_next) {
                worst = Prediction {
                    index: i,
                    e_s: input.towers[i].x - x0,
                    e_stop,
                    e_next,
                };
            }
        }
        self.pred = pred;
        self.last = Some(worst);
        if libm::fabs(worst.e_next) > self.model.limit_m - self.model.margin_m {
            Some(StopReason::StandstillSync {
                index: worst.index,
                e_s: worst.e_s,
                e_stop: worst.e_stop,
            })
        } else {
            None
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn assessment_checks_the_ramp_from_the_headroom_and_takes_the_worst_drive() {
        // 10 s ramp from 50 Hz, 1 s quick stop; the second drive decelerates slower
        let ramp = StandstillModel::field(5.0);
        let slow = StandstillModel::field(2.5);
        let quick = StandstillModel::field(50.0);
        let map = ramp.validate().unwrap();
        let (v, detect) = (0.02, 3.5);
        let a = assess(v, StopKind::Ramp, detect, [(ramp, map), (slow, map)]);
        let expect = worst_case(&slow, &map, v * RAMP_SPEED_HEADROOM, detect);
        assert_eq!(
            a.worst_case_m, expect,
            "the slower drive at 1.5 x set speed"
        );
        assert!(a.worst_case_m > worst_case(&ramp, &map, v * RAMP_SPEED_HEADROOM, detect));
        assert_eq!(a.budget_m, 0.30 - 0.08);
        // the speed it allows fits, a little more does not
        let at = |s| assess(s, StopKind::Ramp, detect, [(ramp, map), (slow, map)]);
        assert!(at(a.max_set_speed_mps * 0.999).fits());
        assert!(!at(a.max_set_speed_mps * 1.01).fits());
        // the quick stop is checked at the set speed itself
        let q = assess(v, StopKind::Quick, detect, [(quick, map)]);
        assert_eq!(q.worst_case_m, worst_case(&quick, &map, v, detect));
        assert!(q.max_set_speed_mps > a.max_set_speed_mps);
    }

    #[test]
    fn speed_estimate_recovers_a_line() {
        let mut e = SpeedEstimate::default();
        for k in 0..40 {
            let t = 100.0 + k as f64 * 0.5;
            e.add(t, 7.0 + 0.05 * t, 3.0);
        }
        assert!((e.speed(3.0) - 0.05).abs() < 1e-9, "{}", e.speed(3.0));
        assert!((e.position(3.0) - (7.0 + 0.05 * 119.5)).abs() < 1e-9);
    }

    #[test]
    fn per_tower_predictions_follow_the_worst_and_clear_on_a_bad_step() {
        use super::super::irrigator::TowerSample;
        let mut g = StandstillGuard::new(StandstillModel::field(5.0)).unwrap();
        let tower = |x: f64, valid: bool| TowerSample {
            x,
            y: 0.0,
            heading_error: 0.0,
            valid,
            age: 0.0,
        };
        // main tower and sub-tower 1 at 1.5 m/min, sub-tower 2 stuck at x = 1.0
        let step = |g: &mut StandstillGuard, t: f64, valid2: bool| {
            let mut towers = heapless::Vec::new();
            let _ = towers.push(tower(1.0 + 0.025 * t, true));
            let _ = towers.push(tower(1.0 + 0.025 * t, true));
            let _ = towers.push(tower(1.0, valid2));
            g.step(&IrrigatorInput {
                time: t,
                v_s: 0.025,
                towers,
            })
        };
        for k in 0..=100 {
            let _ = step(&mut g, k as f64 * 0.1, true);
        }
        assert_eq!(g.predicted(0), None, "the main tower has no sync error");
        let p1 = g.predicted(1).unwrap();
        let p2 = g.predicted(2).unwrap();
        assert!(p1.abs() < 0.01, "moving with the main tower: {p1}");
        // stuck: 25 cm behind now, and the main tower still coasts ~10 cm
        assert!(p2 < -0.30, "{p2}");
        assert_eq!(g.last().map(|w| (w.index, w.e_stop)), Some((2, p2)));
        assert_eq!(g.predicted(3), None);
        let _ = step(&mut g, 10.1, false);
        assert_eq!(
            g.predicted(2),
            None,
            "a step with an invalid tower predicts nothing"
        );
    }

    #[test]
    fn a_dropped_command_still_coasts_from_the_ramped_output() {
        use super::super::irrigator::{DriveCommand, IrrigatorOutput, StopReason as R};
        let map = DriveMap::new(DriveParams::reference()).unwrap();
        let mut g = StandstillGuard::new(StandstillModel::field(5.0)).unwrap();
        let cmd = |hz: f64| DriveCommand {
            speed: map.freq_to_speed(hz).unwrap(),
            freq: crate::drive::FreqCommand {
                hz,
                ..crate::drive::FreqCommand::STOP
            },
        };
        let out = |main: f64, sub: f64| {
            let mut o = IrrigatorOutput::stopped(1, R::NotArmed);
            o.stop = None;
            o.main_left = cmd(main);
            o.main_right = cmd(main);
            o.sub[0] = cmd(sub);
            o
        };
        // 0.1 s steps at 60 Hz for 20 s: the output has ramped (5 Hz/s) to 60 Hz
        for k in 0..200 {
            g.now = k as f64 * 0.1;
            g.commanded(&out(30.0, 60.0));
        }
        assert!((g.out_hz[1] - 60.0).abs() < 1e-9, "{:?}", g.out_hz);
        assert!((g.out_hz[0] - 30.0).abs() < 1e-9, "{:?}", g.out_hz);
        // the sub-tower's command drops to 30 Hz: one second later its drive still
        // runs at 55 Hz, and the clip follows the drive, not the command
        for k in 200..210 {
            g.now = k as f64 * 0.1;
            g.commanded(&out(30.0, 30.0));
        }
        assert!((g.out_hz[1] - 55.0).abs() < 1e-6, "{:?}", g.out_hz);
        assert!((g.cmd[1] - map.freq_to_speed(55.0).unwrap()).abs() < 1e-12);
        // and from standstill a command is reached only at the ramp-up rate
        g.reset();
        g.now = 0.0;
        g.commanded(&out(30.0, 30.0));
        g.now = 2.0;
        g.commanded(&out(30.0, 30.0));
        assert!((g.out_hz[1] - 10.0).abs() < 1e-9, "{:?}", g.out_hz);
    }

    #[test]
    fn worst_case_of_seed000_drives() {
        let map = DriveMap::new(DriveParams::reference()).unwrap();
        // 10 s per 50 Hz: 3 m/min coasts ~0.41 m, 1.5 m/min ~0.10 m.
        let ramp = StandstillModel::field(5.0);
        let d3 = ramp.stopping_distance(&map, 0.05) - 0.05 * ramp.stop_delay_s;
        let d15 = ramp.stopping_distance(&map, 0.025) - 0.025 * ramp.stop_delay_s;
        assert!((0.38..0.44).contains(&d3), "{d3}");
        assert!((0.09..0.12).contains(&d15), "{d15}");
        assert!(worst_case(&ramp, &map, 0.05, 2.0) > 0.22);
        // quick stop 2 s per 50 Hz fits at 3 m/min
        let quick = StandstillModel::field(25.0);
        assert!(worst_case(&quick, &map, 0.05, 2.0) < 0.22);
        let vmax = max_speed(&ramp, &map, 2.0);
        assert!(worst_case(&ramp, &map, vmax, 2.0) <= 0.22 + 1e-9);
        assert!((0.025..0.05).contains(&vmax), "{vmax}");
    }
}
