//! The lateral-move irrigator plant and the closed-loop run.
//!
//! Frame: the navigation frame of seed 000 eq 9-11 — origin at path point A, X along AB
//! (direction of travel), Y left of travel; the sub-towers stand on the +Y side at
//! nominal y = i L. Headings are radians counter-clockwise from X.
//!
//! Plant (truth): the main tower is a differential drive (eq 2) integrated as an exact
//! arc; sub-tower i is joined to tower i-1 by a rigid span of length L, so its position
//! is tower i-1's plus L (-sin th_i, cos th_i) and its heading rate is eq 4 without the
//! small-angle step: (v_{i-1} . h_i - v_i) / L with h_i its heading unit vector and
//! v_{i-1} the joint's velocity vector. Each drive's ground speed is its VFD output
//! frequency (linear ramp) through the Table 1 map of `rt_core::drive`, times a slip
//! factor, a soft-patch factor and (main tower) the left/right imbalance.
//!
//! Loop: RTK epochs per tower -> sensor link (delay) -> the control law of rt-core at
//! its fixed rate -> command link (delay) -> VFD command. Everything runs in simulated
//! time with a fixed plant step.

use crate::law::{self, LawError, Obs};
use crate::models::{Link, RtkFix, RtkReceiver, SlipProcess, Stream, VfdRamp, stream};
use crate::record::{Progress, Recorder, Sinks};
use crate::report::{IrrigatorReport, Stats, TimeRow, write_irrigator_row};
use crate::scenario::{FixKind, IrrigatorScenario, IrrigatorVariant, Patch, SafeStop, Stuck};

/// True state of one tower.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TowerPose {
    pub x: f64,
    pub y: f64,
    pub heading: f64,
}

/// The irrigator's true state and actuators.
#[derive(Debug, Clone)]
pub struct IrrigatorPlant {
    pub spacing: f64,
    pub track: f64,
    /// Main tower pose.
    pub main: TowerPose,
    /// Headings of the sub-towers (1..=N at index 0..N).
    pub span_heading: Vec<f64>,
    /// VFDs: 0 main left, 1 main right, 1 + i sub-tower i.
    pub vfd: Vec<VfdRamp>,
    pub slip: Vec<SlipProcess>,
    /// Multipliers fixed for the run (main-tower imbalance).
    pub fixed_factor: Vec<f64>,
    /// Ground speed of each drive at the last step, m/s.
    pub wheel_speed: Vec<f64>,
    /// Drives whose wheels are stuck.
    pub stuck: Vec<bool>,
    /// Each drive's map (`IrrigatorScenario::drive_maps`): the VFD cannot exceed its
    /// `max_hz`.
    maps: Vec<rt_core::drive::DriveMap>,
    /// The field's soft patches (speed factors by tower and along-track range).
    patches: Vec<Patch>,
    /// Drives that get stuck, and when (machine time, s).
    stuck_at: Vec<Stuck>,
}

impl IrrigatorPlant {
    pub fn new(sc: &IrrigatorScenario, seed: u64) -> Self {
        let n = sc.sub_towers;
        let l = sc.spacing_m;
        // Initial offsets x_i - x_0 give the span headings: x_i - x_{i-1} = -L sin th_i.
        let mut span_heading = Vec::with_capacity(n);
        let mut prev = 0.0;
        for &o in &sc.initial_offset_m {
            span_heading.push((-(o - prev) / l).asin());
            prev = o;
        }
        let drives = n + 2;
        let slip = (0..drives)
            .map(|k| SlipProcess::new(sc.slip, Stream::new(seed, stream::SLIP + k as u64)))
            .collect();
        let mut fixed_factor = vec![1.0; drives];
        fixed_factor[0] = 1.0 - sc.main_imbalance / 2.0;
        fixed_factor[1] = 1.0 + sc.main_imbalance / 2.0;
        Self {
            spacing: l,
            track: sc.track_width_m,
            main: TowerPose {
                x: 0.0,
                y: 0.0,
                heading: 0.0,
            },
            span_heading,
            vfd: vec![VfdRamp::new(sc.drive); drives],
            slip,
            fixed_factor,
            wheel_speed: vec![0.0; drives],
            stuck: vec![false; drives],
            maps: law::drive_maps(sc),
            patches: sc.patches.clone(),
            stuck_at: sc.stuck.clone(),
        }
    }

    /// Poses of all towers, main first.
    pub fn poses(&self) -> Vec<TowerPose> {
        let mut out = Vec::with_capacity(self.span_heading.len() + 1);
        out.push(self.main);
        let (mut x, mut y) = (self.main.x, self.main.y);
        for &th in &self.span_heading {
            x += -self.spacing * th.sin();
            y += self.spacing * th.cos();
            out.push(TowerPose { x, y, heading: th });
        }
        out
    }

    /// Advance from `t - dt` to `t` (machine time, s) with the field's disturbances:
    /// the stuck drives whose time has come stop for good (a stuck main tower stops
    /// both its drives), and each drive's ground speed takes the soft patches under
    /// its tower. The simulation and the field mode step the same plant this way.
    pub fn step(&mut self, t: f64, dt: f64) {
        for s in &self.stuck_at {
            if t >= s.at_s {
                if s.tower == 0 {
                    self.stuck[0] = true;
                    self.stuck[1] = true;
                } else {
                    self.stuck[s.tower + 1] = true;
                }
            }
        }
        let patches = &self.patches;
        let patch = |tower: usize, x: f64| {
            patches
                .iter()
                .filter(|p| p.tower == tower && x >= p.from_m && x < p.to_m)
                .fold(1.0, |f, p| f * p.speed_factor)
        };
        let poses = self.poses();
        for k in 0..self.vfd.len() {
            self.vfd[k].step(dt);
            self.slip[k].step(dt);
            let tower = k.saturating_sub(1);
            let hz = self.vfd[k].out_hz;
            let v = self.maps[k].freq_to_speed(hz).unwrap_or(0.0);
            self.wheel_speed[k] = if self.stuck[k] {
                0.0
            } else {
                v * self.slip[k].factor() * self.fixed_factor[k] * patch(tower, poses[tower].x)
            };
        }
        // Main tower, eq 2, exact arc.
        let (vl, vr) = (self.wheel_speed[0], self.wheel_speed[1]);
        let v0 = 0.5 * (vr + vl);
        let w0 = (vr - vl) / self.track;
        let th = self.main.heading;
        let mut joint_v = (v0 * th.cos(), v0 * th.sin());
        if w0.abs() < 1e-12 {
            self.main.x += v0 * dt * th.cos();
            self.main.y += v0 * dt * th.sin();
        } else {
            let th2 = th + w0 * dt;
            self.main.x += v0 / w0 * (th2.sin() - th.sin());
            self.main.y -= v0 / w0 * (th2.cos() - th.cos());
        }
        self.main.heading = th + w0 * dt;
        // Sub-towers: rigid spans, eq 4 exact.
        for i in 0..self.span_heading.len() {
            let th = self.span_heading[i];
            let h = (th.cos(), th.sin());
            let s = (-th.sin(), th.cos());
            let vi = self.wheel_speed[i + 2];
            let v_perp = joint_v.0 * h.0 + joint_v.1 * h.1;
            let v_span = joint_v.0 * s.0 + joint_v.1 * s.1;
            let rate = (v_perp - vi) / self.spacing;
            self.span_heading[i] = th + rate * dt;
            joint_v = (vi * h.0 + v_span * s.0, vi * h.1 + v_span * s.1);
        }
    }
}

/// Result of one run.
#[derive(Debug, Clone)]
pub struct IrrigatorRun {
    pub report: IrrigatorReport,
    /// The time series, decimated to at most the sinks' `plot_rows` rows (the whole
    /// series went to the CSV sink, if any), the final state last.
    pub series: Vec<TimeRow>,
    /// Rows recorded over the run (= rows written to the CSV sink).
    pub rows_recorded: u64,
    /// Most rows held in memory at any time.
    pub max_rows_retained: usize,
}

/// Run the scenario with a control variant (overrides the file's variant), keeping
/// a bounded series and no CSV.
pub fn run(
    sc: &IrrigatorScenario,
    seed: u64,
    variant: IrrigatorVariant,
) -> Result<IrrigatorRun, LawError> {
    run_with(sc, seed, variant, Sinks::default())
}

/// [`run`] with the rows streamed to `sinks.csv` (without header, see
/// [`crate::report::irrigator_csv_header`]) and progress on stderr. Memory is bounded
/// whatever the run length.
pub fn run_with(
    sc: &IrrigatorScenario,
    seed: u64,
    variant: IrrigatorVariant,
    sinks: Sinks<'_>,
) -> Result<IrrigatorRun, LawError> {
    let n = sc.sub_towers;
    let towers = n + 1;
    let mut plant = IrrigatorPlant::new(sc, seed);
    let mut law = law::irrigator_law(sc, variant)?;

    let (mut rtk, mut up, mut down) = links(sc, seed, towers);
    let mut latest: Vec<Option<(f64, RtkFix)>> = vec![None; towers];

    let dt = sc.plant_dt_s;
    let steps_per_tick = (sc.control_period_s / dt).round().max(1.0) as u64;
    let ctl_dt = steps_per_tick as f64 * dt;
    let mut stats = IrrigatorStats::new(n);
    let mut series = Recorder::new(sinks.csv, sinks.plot_rows);
    let mut max_retained = 0usize;
    let mut progress = Progress::new(sinks.progress_every);
    let mut c = Course::new(n);
    let mut k: u64 = 0;
    let mut obs = vec![Obs::default(); towers];
    let mut ticks = 0u64;
    let mut hz = vec![0.0; n + 2];

    loop {
        k += 1;
        let t = k as f64 * dt;
        apply_commands(&mut down, &mut plant, t);
        plant.step(t, dt);
        let poses = plant.poses();
        sense(&mut rtk, &mut up, &mut latest, &poses, t);

        if k.is_multiple_of(steps_per_tick) {
            ticks += 1;
            observe(&latest, &mut obs, t);
            c.arm(&obs, sc.stale_after_s, t);
            let out = c.decide(law.as_mut(), &obs, sc, ctl_dt, t, plant.main.x);
            hz.copy_from_slice(&out.drive_hz);
            // A stop decided by the controller is a safe stop: the drives get the
            // scenario's safe-stop deceleration (the quick stop where the ramp cannot
            // meet the field limit, `IrrigatorScenario::safe_stop`).
            let quick = c.stop_reason.is_some() && sc.safe_stop == SafeStop::Quick;
            down[0].send(t, (hz[0], hz[1], quick));
            for i in 1..towers {
                down[i].send(t, (hz[i + 1], 0.0, quick));
            }
            // Truth errors (eq 13) from arming until the machine stands still: the
            // ramp-down after a stop or the end of the course is counted.
            let e_l = poses[0].y;
            let e_th = wrap(poses[0].heading);
            if c.armed && c.standstill_at.is_none() {
                stats.add(e_l, e_th, &poses);
                if c.stop_reason.is_some() {
                    worst_sync(&mut c.after_stop_max, &poses);
                }
            }
            if ticks % 5 == 1 || c.finished {
                let row = time_row(t, &poses, hz.clone(), &plant);
                series.record(row, |r, w| write_irrigator_row(w, r));
                max_retained = max_retained.max(series.retained());
            }
            if plant.main.x >= sc.distance_m && !c.finished {
                c.finished = true;
            }
        }
        progress.tick(t, || {
            format!("irrigator x0 = {:.1} / {} m", plant.main.x, sc.distance_m)
        });
        let all_still = plant.wheel_speed.iter().all(|v| v.abs() < 1e-9)
            && plant.vfd.iter().all(|v| v.out_hz == 0.0 && v.cmd_hz == 0.0);
        if (c.finished || c.stop_reason.is_some()) && all_still {
            c.standstill_at = Some(t);
            // the standstill pose is counted too
            let poses = plant.poses();
            stats.add(poses[0].y, wrap(poses[0].heading), &poses);
            if c.stop_reason.is_some() {
                worst_sync(&mut c.after_stop_max, &poses);
            }
            break;
        }
        if t > sc.time_limit_s {
            if c.stop_reason.is_none() && !c.finished {
                c.stop_reason = Some(format!("time limit {} s reached", sc.time_limit_s));
                c.stop_time = Some(t);
            }
            break;
        }
    }
    let final_t = k as f64 * dt;
    let poses = plant.poses();
    let cmd_hz = plant.vfd.iter().map(|v| v.cmd_hz).collect();
    let row = time_row(final_t, &poses, cmd_hz, &plant);
    series.record(row, |r, w| write_irrigator_row(w, r));
    max_retained = max_retained.max(series.retained());
    let rows_recorded = series.rows();
    let (series, csv_error) = series.finish();
    if let Some(e) = csv_error {
        return Err(LawError::Io(e.to_string()));
    }
    let report = stats.finish(c.info(variant, sc, plant.main.x, final_t, &poses));
    Ok(IrrigatorRun {
        report,
        series,
        rows_recorded,
        max_rows_retained: max_retained,
    })
}

/// How a closed-loop run goes: arming, the end of the course, a stop and why, and the
/// standstill after it (machine times, s; positions m).
struct Course {
    armed: bool,
    armed_at: f64,
    finished: bool,
    stop_reason: Option<String>,
    stop_time: Option<f64>,
    stopped_at_x: Option<f64>,
    standstill_at: Option<f64>,
    /// Worst true |e_s,i| per sub-tower from the stop decision to standstill.
    after_stop_max: Vec<f64>,
}

impl Course {
    fn new(n_sub: usize) -> Self {
        Self {
            armed: false,
            armed_at: 0.0,
            finished: false,
            stop_reason: None,
            stop_time: None,
            stopped_at_x: None,
            standstill_at: None,
            after_stop_max: vec![0.0f64; n_sub],
        }
    }

    /// The operator arms the machine once every tower reports an RTK fixed pose.
    fn arm(&mut self, obs: &[Obs], stale_after_s: f64, t: f64) {
        if !self.armed {
            self.armed = obs
                .iter()
                .all(|o| o.present && o.fixed && o.age_s <= stale_after_s);
            if self.armed {
                self.armed_at = t;
            }
        }
    }

    /// The drive frequencies at tick time `t` (main tower at `main_x`): the law's
    /// while the machine moves, else all stopped; a stop the law decides is recorded.
    fn decide(
        &mut self,
        law: &mut dyn law::SimLaw,
        obs: &[Obs],
        sc: &IrrigatorScenario,
        ctl_dt: f64,
        t: f64,
        main_x: f64,
    ) -> law::LawOutput {
        let n = sc.sub_towers;
        let moving = self.armed && !self.finished && self.stop_reason.is_none();
        let out = if !self.armed {
            law::LawOutput::stopped(n, "waiting for every tower's RTK fix")
        } else if moving {
            law.step(obs, sc.speed_mps, ctl_dt)
        } else {
            law::LawOutput::stopped(n, "run complete")
        };
        match &out.stop {
            Some(reason) if moving && self.armed => {
                self.stop_reason = Some(reason.clone());
                self.stop_time = Some(t);
                self.stopped_at_x = Some(main_x);
            }
            _ => {}
        }
        out
    }

    /// The run's figures for the report, the main tower at `travelled_m` and the
    /// towers at `poses` when it ended at `final_t`.
    fn info(
        self,
        variant: IrrigatorVariant,
        sc: &IrrigatorScenario,
        travelled_m: f64,
        final_t: f64,
        poses: &[TowerPose],
    ) -> IrrigatorRunInfo {
        IrrigatorRunInfo {
            variant,
            speed_mps: sc.speed_mps,
            distance_m: sc.distance_m,
            travelled_m,
            sim_time_s: final_t,
            armed_at_s: self.armed_at,
            completed: self.finished && self.stop_reason.is_none(),
            stop_reason: self.stop_reason,
            stop_time_s: self.stop_time,
            stopped_at_x_m: self.stopped_at_x,
            final_x_m: poses.iter().map(|p| p.x).collect(),
            standstill_s: self.standstill_at,
            final_sync_m: poses[1..].iter().map(|p| p.x - poses[0].x).collect(),
            after_stop_max_sync_m: self.after_stop_max.iter().copied().fold(0.0, f64::max),
            safe_stop: sc.safe_stop,
        }
    }
}

/// Per tower: the receiver, the sensor link to the controller and the command link
/// back ((left, right) Hz for the main tower, (Hz, _) for a sub-tower, and the quick
/// stop flag).
#[allow(clippy::type_complexity)]
fn links(
    sc: &IrrigatorScenario,
    seed: u64,
    towers: usize,
) -> (
    Vec<RtkReceiver>,
    Vec<Link<RtkFix>>,
    Vec<Link<(f64, f64, bool)>>,
) {
    let rtk: Vec<RtkReceiver> = (0..towers)
        .map(|i| {
            RtkReceiver::new(
                sc.rtk.period_s,
                sc.rtk.position_sigma_m,
                sc.rtk.float_sigma_m,
                sc.rtk.heading_sigma_rad,
                sc.outages
                    .iter()
                    .filter(|o| o.tower == i)
                    .copied()
                    .collect(),
                Stream::new(seed, stream::RTK + i as u64),
            )
        })
        .collect();
    let up: Vec<Link<RtkFix>> = (0..towers)
        .map(|i| {
            Link::new(
                sc.link.sensor_min_s,
                sc.link.sensor_max_s,
                Stream::new(seed, stream::SENSOR_LINK + i as u64),
            )
        })
        .collect();
    // Command messages per tower: (left, right) for the main tower, (hz, _) for a sub-tower.
    let down: Vec<Link<(f64, f64, bool)>> = (0..towers)
        .map(|i| {
            Link::new(
                sc.link.command_min_s,
                sc.link.command_max_s,
                Stream::new(seed, stream::COMMAND_LINK + i as u64),
            )
        })
        .collect();
    (rtk, up, down)
}

/// Commands that arrived by `t` go to the drives.
fn apply_commands(down: &mut [Link<(f64, f64, bool)>], plant: &mut IrrigatorPlant, t: f64) {
    for (i, link) in down.iter_mut().enumerate() {
        while let Some((_, (a, b, quick))) = link.recv(t) {
            if i == 0 {
                plant.vfd[0].cmd_hz = a;
                plant.vfd[1].cmd_hz = b;
                plant.vfd[0].quick = quick;
                plant.vfd[1].quick = quick;
            } else {
                plant.vfd[i + 1].cmd_hz = a;
                plant.vfd[i + 1].quick = quick;
            }
        }
    }
}

/// Each tower's receiver reports its pose when due; the latest fix that arrived over
/// the sensor link (and its arrival time) is kept.
fn sense(
    rtk: &mut [RtkReceiver],
    up: &mut [Link<RtkFix>],
    latest: &mut [Option<(f64, RtkFix)>],
    poses: &[TowerPose],
    t: f64,
) {
    for i in 0..rtk.len() {
        let p = poses[i];
        if let Some(fix) = rtk[i].poll(t, p.x, p.y, p.heading) {
            up[i].send(fix.t, fix);
        }
        while let Some((arr, fix)) = up[i].recv(t) {
            latest[i] = Some((arr, fix));
        }
    }
}

/// The controller's observations at tick time `t`: the latest fix per tower, aged.
fn observe(latest: &[Option<(f64, RtkFix)>], obs: &mut [Obs], t: f64) {
    for (o, l) in obs.iter_mut().zip(latest) {
        *o = match *l {
            Some((_, f)) => Obs {
                x: f.x,
                y: f.y,
                heading: f.heading,
                age_s: t - f.t,
                fixed: f.fix == FixKind::Fixed,
                present: true,
            },
            None => Obs::default(),
        };
    }
}

/// Worst true |e_s,i| per sub-tower so far, with the poses now.
fn worst_sync(after_stop_max: &mut [f64], poses: &[TowerPose]) {
    for (m, p) in after_stop_max.iter_mut().zip(&poses[1..]) {
        *m = f64::max(*m, (p.x - poses[0].x).abs());
    }
}

/// The time-series row of the true poses at `t` with the commanded frequencies.
fn time_row(t: f64, poses: &[TowerPose], cmd_hz: Vec<f64>, plant: &IrrigatorPlant) -> TimeRow {
    TimeRow {
        t,
        x: poses.iter().map(|p| p.x).collect(),
        y: poses.iter().map(|p| p.y).collect(),
        e_l: poses[0].y,
        e_theta: wrap(poses[0].heading),
        e_s: poses[1..].iter().map(|p| p.x - poses[0].x).collect(),
        cmd_hz,
        out_hz: plant.vfd.iter().map(|v| v.out_hz).collect(),
    }
}

fn wrap(a: f64) -> f64 {
    let mut a = a % std::f64::consts::TAU;
    if a > std::f64::consts::PI {
        a -= std::f64::consts::TAU;
    } else if a <= -std::f64::consts::PI {
        a += std::f64::consts::TAU;
    }
    a
}

/// Facts about the run other than the error statistics.
#[derive(Debug, Clone)]
pub struct IrrigatorRunInfo {
    pub variant: IrrigatorVariant,
    pub speed_mps: f64,
    pub distance_m: f64,
    pub travelled_m: f64,
    pub sim_time_s: f64,
    /// When every tower first had a fixed pose and the law took over, s.
    pub armed_at_s: f64,
    pub completed: bool,
    pub stop_reason: Option<String>,
    pub stop_time_s: Option<f64>,
    pub stopped_at_x_m: Option<f64>,
    pub final_x_m: Vec<f64>,
    /// When every drive stood still after the stop or the end of the course, s.
    pub standstill_s: Option<f64>,
    /// True e_s,i at the end of the run (standstill), m.
    pub final_sync_m: Vec<f64>,
    /// Worst true |e_s,i| from the stop decision to standstill, m (0 without a stop).
    pub after_stop_max_sync_m: f64,
    /// The deceleration the drives were given on a safe stop.
    pub safe_stop: SafeStop,
}

struct IrrigatorStats {
    lateral: Stats,
    heading: Stats,
    sync: Vec<Stats>,
}

impl IrrigatorStats {
    fn new(n: usize) -> Self {
        Self {
            lateral: Stats::default(),
            heading: Stats::default(),
            sync: vec![Stats::default(); n],
        }
    }
    fn add(&mut self, e_l: f64, e_th: f64, poses: &[TowerPose]) {
        self.lateral.add(e_l);
        self.heading.add(e_th);
        for (i, s) in self.sync.iter_mut().enumerate() {
            s.add(poses[i + 1].x - poses[0].x);
        }
    }
    fn finish(self, info: IrrigatorRunInfo) -> IrrigatorReport {
        IrrigatorReport {
            info,
            lateral: self.lateral,
            heading: self.heading,
            sync: self.sync,
        }
    }
}
