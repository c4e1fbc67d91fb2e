//! The 4WS boom sprayer plant (seed 001) and the closed-loop, route-driven run.
//!
//! Frame: the route's planar frame — origin at the first row's start A, X along A→B,
//! Y left; headings counter-clockwise from X (the body keeps the first row's heading 0
//! for the whole job). Wheel order LF, LR, RR, RF as in `rt_core::kinematics`.
//!
//! Plant (truth): every wheel's steering angle follows its command at a limited rate
//! (seed 001 Fig. 6: 90° in about 2.35 s, i.e. ~38°/s) along the shortest way and
//! settles with a per-wheel gain error (Fig. 6: ≤ 0.50° at 30°, ≤ 1.98° at 90°, about
//! 2.2 % of the angle; drawn once per wheel from the seed), and its
//! speed follows the command with a first-order lag. Each wheel's ground speed is its
//! speed times a slip factor (bounded random walk; larger on field than on hard ground).
//! The body twist is the least-squares fit of the four wheel vectors
//! (`rt_core::kinematics::FourWs::forward`), to which the ground adds a sideways drift
//! and a yaw disturbance (random walks: side slope, ruts, soft spots). The pose is
//! integrated along the exact arc.
//!
//! Sensors: an RTK position (ZED-F9P) at its rate with Gaussian noise and scheduled
//! outages, and an IMU heading (WT901C485) at its rate with Gaussian noise; both reach
//! the controller through a link delay. The steering encoders are read every tick.
//! Control: `rt_core::machine::SprayerController` (route + job FSM + PID or single-
//! neuron PID + 4WS inverse kinematics), unchanged from what the kernel runs.
//!
//! Errors: seed 001 eq 15-16 point-to-line distance of the *true* chassis centre to the
//! segment the controller is on, collected per route segment.

use crate::models::{Link, RtkFix, RtkReceiver, SlipProcess, Stream, stream};
use crate::record::{Progress, Recorder, Sinks};
use crate::report::{Stats, write_sprayer_row};
use crate::scenario::{FieldShape, FixKind, SlipWalk, SprayerScenario};
use rt_core::control::{NeuronGains, NeuronParams, PaperGains, PidGains};
use rt_core::job::JobState;
use rt_core::kinematics::{BodyTwist, FourWs, FourWsParams, Pose, WheelCmd, advance_body};
use rt_core::machine::{SprayerController, SprayerInput, SprayerParams};
use rt_core::metrics::Line;
use rt_core::route::{FieldPlan, Point, Route, SegmentKind, Side};
use std::f64::consts::PI;

pub use rt_core::machine::SprayerLawKind;

/// The sprayer run could not be set up.
#[derive(Debug, thiserror::Error)]
pub enum SprayerError {
    #[error("sprayer controller rejected its configuration: {0}")]
    Config(String),
    #[error("sprayer plant: {0}")]
    Plant(String),
    #[error("writing the time series: {0}")]
    Io(String),
}

/// Which law steers (both run on the same plant and seed for Tables 4-5).
pub const LAWS: [SprayerLawKind; 2] = [SprayerLawKind::Pid, SprayerLawKind::Neuron];

pub fn law_name(l: SprayerLawKind) -> &'static str {
    match l {
        SprayerLawKind::Pid => "pid",
        SprayerLawKind::Neuron => "neuron",
    }
}

fn wrap(a: f64) -> f64 {
    let mut a = a % (2.0 * PI);
    if a > PI {
        a -= 2.0 * PI;
    } else if a <= -PI {
        a += 2.0 * PI;
    }
    a
}

/// The route of the scenario's field (seed 001 Fig. 1a square, Fig. 1b oblique).
pub fn route(sc: &SprayerScenario) -> Result<Route, SprayerError> {
    let mut plan = FieldPlan::rectangle(
        Point::new(0.0, 0.0),
        0.0,
        sc.row_length_m,
        sc.row_spacing_m,
        sc.rows,
        Side::Left,
    );
    if sc.shape == FieldShape::Oblique {
        // A parallelogram field: both headland edges at the same angle.
        plan.start_edge_angle = sc.edge_angle_rad;
        plan.end_edge_angle = sc.edge_angle_rad;
    }
    plan.lead_in = sc.lead_in_m;
    Route::plan(&plan).map_err(|e| SprayerError::Config(e.to_string()))
}

/// Controller parameters: the paper's structure with the scenario's gains.
pub fn controller_params(sc: &SprayerScenario, law: SprayerLawKind) -> SprayerParams {
    let mut p = SprayerParams::paper(law);
    p.chassis = FourWsParams {
        track_m: sc.track_m,
        wheelbase_m: sc.wheelbase_m,
        max_steer_rad: sc.steer_limit_rad,
    };
    p.row_speed = sc.speed_mps;
    p.line_change_speed = sc.translate_speed_mps;
    p.max_sample_age = sc.stale_after_s;
    p.steer_rate = sc.steer_rate_rad_s;
    p.antenna_offset = sc.controller_antenna_offset_m;
    let g = PidGains::from_per_sample(sc.kp, sc.ki, sc.kd, PaperGains::SPRAYER_SAMPLE_PERIOD);
    p.lateral_pid.gains = g;
    p.heading_pid.gains = g;
    let ng = NeuronGains {
        k_c: sc.kc,
        eta_p: sc.eta_p,
        eta_i: sc.eta_i,
        eta_d: sc.eta_d,
    };
    let neuron = |n: NeuronParams| NeuronParams { gains: ng, ..n };
    p.lateral_neuron = neuron(p.lateral_neuron);
    p.heading_neuron = neuron(p.heading_neuron);
    p
}

/// One wheel's actuators.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Wheel {
    /// Actual steering angle, rad.
    pub angle: f64,
    /// Actual (signed) wheel speed before slip, m/s.
    pub speed: f64,
    pub cmd: WheelCmd,
}

/// The sprayer's true state.
#[derive(Debug, Clone)]
pub struct SprayerPlant {
    pub pose: Pose,
    pub wheels: [Wheel; 4],
    chassis: FourWs,
    steer_rate: f64,
    /// Per-wheel steady-state steering gain (1 + error).
    steer_gain: [f64; 4],
    tau: f64,
    slip: Vec<SlipProcess>,
    drift: SlipProcess,
    yaw: SlipProcess,
}

impl SprayerPlant {
    pub fn new(sc: &SprayerScenario, seed: u64, start: Pose) -> Result<Self, SprayerError> {
        let chassis = FourWs::new(FourWsParams {
            track_m: sc.track_m,
            wheelbase_m: sc.wheelbase_m,
            max_steer_rad: sc.steer_limit_rad,
        })
        .map_err(|e| SprayerError::Plant(e.to_string()))?;
        let walk = |sigma: f64| SlipWalk {
            sigma,
            tau_s: sc.slip.tau_s,
            bound: 3.0 * sigma,
        };
        let mut gain_rng = Stream::new(seed, stream::GROUND + 2);
        let steer_gain = [0; 4].map(|_| 1.0 + gain_rng.uniform(-sc.steer_error, sc.steer_error));
        Ok(Self {
            steer_gain,
            pose: start,
            wheels: [Wheel::default(); 4],
            chassis,
            steer_rate: sc.steer_rate_rad_s,
            tau: sc.wheel_speed_tau_s,
            slip: (0..4)
                .map(|k| SlipProcess::new(sc.slip, Stream::new(seed, stream::SLIP + k)))
                .collect(),
            drift: SlipProcess::new(
                walk(sc.lateral_drift_sigma_mps),
                Stream::new(seed, stream::GROUND),
            ),
            yaw: SlipProcess::new(
                walk(sc.yaw_disturbance_sigma_rad_s),
                Stream::new(seed, stream::GROUND + 1),
            ),
        })
    }

    /// Advance by `dt`.
    pub fn step(&mut self, dt: f64) -> Result<(), SprayerError> {
        let mut ground = [WheelCmd::default(); 4];
        for (k, w) in self.wheels.iter_mut().enumerate() {
            // Steering: rate-limited along the shortest way to the command.
            let d = wrap(w.cmd.angle * self.steer_gain[k] - w.angle);
            let step = self.steer_rate * dt;
            w.angle = wrap(w.angle + d.clamp(-step, step));
            // Wheel speed: first-order lag (hydraulic / motor drive).
            w.speed = if self.tau > 0.0 {
                w.speed + (w.cmd.speed - w.speed) * (1.0 - (-dt / self.tau).exp())
            } else {
                w.cmd.speed
            };
            self.slip[k].step(dt);
            ground[k] = WheelCmd {
                angle: w.angle,
                speed: w.speed * self.slip[k].factor(),
            };
        }
        self.drift.step(dt);
        self.yaw.step(dt);
        let fit = self
            .chassis
            .forward(&ground)
            .map_err(|e| SprayerError::Plant(e.to_string()))?;
        let moving = ground.iter().any(|w| w.speed.abs() > 1e-6);
        // The ground pushes only a machine that rolls.
        let (dvy, dw) = if moving {
            (self.drift.factor() - 1.0, self.yaw.factor() - 1.0)
        } else {
            (0.0, 0.0)
        };
        let t = BodyTwist::new(fit.twist.vx, fit.twist.vy + dvy, fit.twist.omega + dw);
        self.pose =
            advance_body(&self.pose, &t, dt).map_err(|e| SprayerError::Plant(e.to_string()))?;
        Ok(())
    }

    pub fn still(&self) -> bool {
        self.wheels
            .iter()
            .all(|w| w.speed.abs() < 1e-4 && w.cmd.speed == 0.0)
    }
}

/// Tracking statistics of one route segment.
#[derive(Debug, Clone)]
pub struct SegmentStats {
    pub index: usize,
    pub kind: SegmentKind,
    /// |d| (eq 15) of the true chassis centre, m.
    pub stats: Stats,
    /// Pump-on ticks while the controller was on this segment.
    pub pump_on_ticks: u64,
    pub ticks: u64,
}

/// One row of the sprayer time series.
#[derive(Debug, Clone, PartialEq)]
pub struct SprayerRow {
    pub t: f64,
    pub x: f64,
    pub y: f64,
    pub theta: f64,
    pub segment: usize,
    pub kind: SegmentKind,
    pub state: JobState,
    pub pump: bool,
    /// Signed offset of the true pose from the current segment's line, m.
    pub d: f64,
    pub steer: [f64; 4],
    pub speed: [f64; 4],
}

impl SprayerRow {
    /// The row at `t` of the plant's true state, on `segment` (index, kind) in job
    /// `state`.
    fn of(
        t: f64,
        plant: &SprayerPlant,
        segment: (usize, SegmentKind),
        state: JobState,
        pump: bool,
        d: f64,
    ) -> Self {
        let p = plant.pose;
        Self {
            t,
            x: p.x,
            y: p.y,
            theta: p.theta,
            segment: segment.0,
            kind: segment.1,
            state,
            pump,
            d,
            steer: plant.wheels.map(|w| w.angle),
            speed: plant.wheels.map(|w| w.speed),
        }
    }
}

/// Result of one law's run.
#[derive(Debug, Clone)]
pub struct SprayerRun {
    pub law: SprayerLawKind,
    pub completed: bool,
    pub final_state: JobState,
    pub stop_reason: Option<String>,
    pub stop_time_s: Option<f64>,
    pub sim_time_s: f64,
    pub segments: Vec<SegmentStats>,
    /// The time series, decimated to at most the sinks' `plot_rows` rows (the whole
    /// series went to the CSV sink, if any), the final state last.
    pub series: Vec<SprayerRow>,
    /// Rows recorded over the run (= rows written to the CSV sink).
    pub rows_recorded: u64,
    /// Ticks with the pump on while the controller was on a line change.
    pub pump_on_in_line_change: u64,
    /// Ticks the controller held the wheels because the steering had not arrived.
    pub waiting_ticks: u64,
    /// Of those, ticks held within a segment (not the turn on the spot at a corner):
    /// stop-and-go.
    pub mid_segment_wait_ticks: u64,
    /// Route segments (start, end) for plots.
    pub route: Vec<((f64, f64), (f64, f64))>,
}

impl SprayerRun {
    /// Line-change segments in route order (the paper's paths 1..rows-1).
    pub fn line_changes(&self) -> impl Iterator<Item = &SegmentStats> {
        self.segments
            .iter()
            .filter(|s| matches!(s.kind, SegmentKind::Translate | SegmentKind::Diagonal))
    }
    /// Spray rows in route order.
    pub fn rows(&self) -> impl Iterator<Item = &SegmentStats> {
        self.segments
            .iter()
            .filter(|s| s.kind == SegmentKind::Spray)
    }
    /// Average over the line-change paths of (max |d|, mean |d|), m (Table 4-5 "average").
    pub fn line_change_average(&self) -> (f64, f64) {
        let v: Vec<&SegmentStats> = self.line_changes().collect();
        if v.is_empty() {
            return (0.0, 0.0);
        }
        let n = v.len() as f64;
        (
            v.iter().map(|s| s.stats.max_abs()).sum::<f64>() / n,
            v.iter().map(|s| s.stats.mean_abs()).sum::<f64>() / n,
        )
    }
    /// The same over the spray rows.
    pub fn row_average(&self) -> (f64, f64) {
        let v: Vec<&SegmentStats> = self.rows().collect();
        if v.is_empty() {
            return (0.0, 0.0);
        }
        let n = v.len() as f64;
        (
            v.iter().map(|s| s.stats.max_abs()).sum::<f64>() / n,
            v.iter().map(|s| s.stats.mean_abs()).sum::<f64>() / n,
        )
    }
}

/// Run the scenario with one law, keeping a bounded series and no CSV.
pub fn run(
    sc: &SprayerScenario,
    seed: u64,
    law: SprayerLawKind,
) -> Result<SprayerRun, SprayerError> {
    run_with(sc, seed, law, Sinks::default())
}

/// [`run`] with the rows streamed to `sinks.csv` (without header, see
/// [`crate::report::SPRAYER_CSV_HEADER`]) and progress on stderr; bounded memory.
pub fn run_with(
    sc: &SprayerScenario,
    seed: u64,
    law: SprayerLawKind,
    sinks: Sinks<'_>,
) -> Result<SprayerRun, SprayerError> {
    let route = route(sc)?;
    let segs: Vec<_> = route.segments().to_vec();
    let lines: Vec<Line> = segs
        .iter()
        .map(|s| Line::through((s.start.x, s.start.y), (s.end.x, s.end.y)))
        .collect::<Result<_, _>>()
        .map_err(|e| SprayerError::Config(e.to_string()))?;
    let first = segs[0];
    let start = Pose::new(first.start.x, first.start.y, route.body_heading());
    let mut ctl = SprayerController::new(controller_params(sc, law), route.clone())
        .map_err(|e| SprayerError::Config(e.to_string()))?;
    let mut plant = SprayerPlant::new(sc, seed, start)?;

    let mut sensors = Sensors::new(sc, seed);
    let mut down: Link<[WheelCmd; 4]> = Link::new(
        sc.link.command_min_s,
        sc.link.command_max_s,
        Stream::new(seed, stream::COMMAND_LINK),
    );

    let dt = sc.plant_dt_s;
    let steps_per_tick = (sc.control_period_s / dt).round().max(1.0) as u64;
    let ctl_dt = steps_per_tick as f64 * dt;
    let mut tally = Tally::new(&segs);
    let mut series = Recorder::new(sinks.csv, sinks.plot_rows);
    let mut progress = Progress::new(sinks.progress_every);
    let mut ran = false;
    let mut stop_reason = None;
    let mut stop_time = None;
    let mut k: u64 = 0;
    let mut ticks: u64 = 0;
    let mut state = JobState::Start;
    loop {
        k += 1;
        let t = k as f64 * dt;
        while let Some((_, cmd)) = down.recv(t) {
            for (w, c) in plant.wheels.iter_mut().zip(cmd) {
                w.cmd = c;
            }
        }
        plant.step(dt)?;
        let p = plant.pose;
        sensors.sense(sc, t, p);

        if k.is_multiple_of(steps_per_tick) {
            ticks += 1;
            let input = sensors.input(t, plant.wheels.map(|w| w.angle));
            let out = ctl.step(&input, ctl_dt);
            state = out.job.state;
            down.send(t, out.wheels);
            let running = matches!(state, JobState::S1 | JobState::S2 | JobState::S3);
            if running {
                ran = true;
            }
            let seg = ctl.segment_index();
            let d = lines[seg].signed_offset((p.x, p.y)).unwrap_or(f64::NAN);
            tally.add(&out, seg, d, running);
            if state == JobState::Stop && stop_time.is_none() && ran {
                stop_time = Some(t);
                stop_reason = ctl.cause().map(|c| format!("{c:?}"));
            }
            if ticks % 2 == 1 || state == JobState::Stop {
                let row = SprayerRow::of(t, &plant, (seg, segs[seg].kind), state, out.pump, d);
                series.record(row, |r, w| write_sprayer_row(w, law, r));
            }
        }
        progress.tick(t, || {
            format!(
                "sprayer law {}, segment {} of {}",
                law_name(law),
                ctl.segment_index() + 1,
                segs.len()
            )
        });
        if state == JobState::Stop && plant.still() {
            break;
        }
        if t > sc.time_limit_s {
            if stop_reason.is_none() {
                stop_reason = Some(format!("time limit {} s reached", sc.time_limit_s));
                stop_time = Some(t);
            }
            break;
        }
    }
    let completed = stop_reason.as_deref() == Some("Done");
    let rows_recorded = series.rows();
    let (series, csv_error) = series.finish();
    if let Some(e) = csv_error {
        return Err(SprayerError::Io(e.to_string()));
    }
    Ok(SprayerRun {
        law,
        completed,
        final_state: state,
        stop_reason,
        stop_time_s: stop_time,
        sim_time_s: k as f64 * dt,
        segments: tally.segments,
        series,
        rows_recorded,
        pump_on_in_line_change: tally.pump_on_in_line_change,
        waiting_ticks: tally.waiting_ticks,
        mid_segment_wait_ticks: tally.mid_segment_wait_ticks,
        route: segs
            .iter()
            .map(|s| ((s.start.x, s.start.y), (s.end.x, s.end.y)))
            .collect(),
    })
}

/// The controller's sensors: the RTK receiver at the antenna and the IMU heading,
/// each over its sensor link, and the latest of each that arrived.
struct Sensors {
    rtk: RtkReceiver,
    imu_rng: Stream,
    /// Time of the next IMU sample, s.
    imu_next: f64,
    up_rtk: Link<RtkFix>,
    /// (sample time s, heading rad).
    up_imu: Link<(f64, f64)>,
    latest_fix: Option<RtkFix>,
    latest_heading: Option<f64>,
}

impl Sensors {
    fn new(sc: &SprayerScenario, seed: u64) -> Self {
        let rtk = RtkReceiver::new(
            sc.rtk_period_s,
            sc.position_sigma_m,
            sc.position_sigma_m * 20.0,
            0.0,
            sc.outages.clone(),
            Stream::new(seed, stream::RTK),
        );
        let mut imu_rng = Stream::new(seed, stream::IMU);
        let imu_next = imu_rng.uniform(0.0, sc.imu_period_s);
        let up_rtk: Link<RtkFix> = Link::new(
            sc.link.sensor_min_s,
            sc.link.sensor_max_s,
            Stream::new(seed, stream::SENSOR_LINK),
        );
        let up_imu: Link<(f64, f64)> = Link::new(
            sc.link.sensor_min_s,
            sc.link.sensor_max_s,
            Stream::new(seed, stream::SENSOR_LINK + 1),
        );
        Self {
            rtk,
            imu_rng,
            imu_next,
            up_rtk,
            up_imu,
            latest_fix: None,
            latest_heading: None,
        }
    }

    /// The sensors at time `t` of the true chassis pose `p`: what is due is sent, what
    /// arrived is kept.
    fn sense(&mut self, sc: &SprayerScenario, t: f64, p: Pose) {
        // The receiver measures its antenna, at the lever arm from the centre.
        let (sa, ca) = p.theta.sin_cos();
        let [lx, ly] = sc.antenna_offset_m;
        let (ax, ay) = (p.x + ca * lx - sa * ly, p.y + sa * lx + ca * ly);
        if let Some(fix) = self.rtk.poll(t, ax, ay, p.theta) {
            self.up_rtk.send(fix.t, fix);
        }
        if t + 1e-12 >= self.imu_next {
            let epoch = self.imu_next;
            self.imu_next += sc.imu_period_s;
            let h = wrap(p.theta + sc.heading_sigma_rad * self.imu_rng.normal());
            self.up_imu.send(epoch, (epoch, h));
        }
        while let Some((_, f)) = self.up_rtk.recv(t) {
            self.latest_fix = Some(f);
        }
        while let Some((_, (_, h))) = self.up_imu.recv(t) {
            self.latest_heading = Some(h);
        }
    }

    /// The controller's input at tick time `t`: the latest fix with the latest IMU
    /// heading (invalid until both arrived), and the wheels' steering angles.
    fn input(&self, t: f64, steer_angles: [f64; 4]) -> SprayerInput {
        let (pose, valid, age) = match (self.latest_fix, self.latest_heading) {
            (Some(f), Some(h)) => (Pose::new(f.x, f.y, h), f.fix == FixKind::Fixed, t - f.t),
            _ => (Pose::new(0.0, 0.0, 0.0), false, 0.0),
        };
        SprayerInput {
            pose,
            valid,
            age,
            run: true,
            fault: None,
            steer_angles: Some(steer_angles),
        }
    }
}

/// What a run counts per control tick: per-segment errors and pump ticks, pump ticks
/// in line changes, and ticks the wheels were held for steering.
struct Tally {
    segments: Vec<SegmentStats>,
    pump_on_in_line_change: u64,
    waiting_ticks: u64,
    mid_segment_wait_ticks: u64,
}

impl Tally {
    fn new(segs: &[rt_core::route::Segment]) -> Self {
        Self {
            segments: segs
                .iter()
                .enumerate()
                .map(|(index, s)| SegmentStats {
                    index,
                    kind: s.kind,
                    stats: Stats::default(),
                    pump_on_ticks: 0,
                    ticks: 0,
                })
                .collect(),
            pump_on_in_line_change: 0,
            waiting_ticks: 0,
            mid_segment_wait_ticks: 0,
        }
    }

    /// One tick's output `out` on segment `seg`, the true pose `d` m off its line; the
    /// errors count while the job runs.
    fn add(&mut self, out: &rt_core::machine::SprayerOutput, seg: usize, d: f64, running: bool) {
        if out.waiting_for_steering {
            self.waiting_ticks += 1;
            if !out.corner_turn {
                self.mid_segment_wait_ticks += 1;
            }
        }
        if running {
            let s = &mut self.segments[seg];
            s.stats.add(d);
            s.ticks += 1;
            if out.pump {
                s.pump_on_ticks += 1;
                if matches!(s.kind, SegmentKind::Translate | SegmentKind::Diagonal) {
                    self.pump_on_in_line_change += 1;
                }
            }
        }
    }
}
