//! The sprayer field: `crate::sprayer::SprayerPlant` behind an emulated RTK receiver
//! (ZED-F9P: UBX / NMEA), an slcan adapter with four CiA 402-style wheel nodes and a
//! WT901C485 on its own RS-485 bus, in scaled wall time.
//!
//! Frames: the route frame of `crate::sprayer` (origin at the first row's start, X
//! along the first row = path A -> B of `[site]`, Y left). CANopen wheel nodes are
//! front-left, front-right, rear-left, rear-right (`fieldctl_codecs::canopen`); the
//! plant's wheels are LF, LR, RR, RF (`rt_core::kinematics`), mapped physically.
//!
//! The plant owns the physics: the wheel nodes decode the commands (NMT, controlword,
//! target angle and speed) and report the plant's actual angles and speeds in their
//! TPDOs. A node that is not operational, not enabled, halted, or has had no command
//! for its comm-loss timeout brakes its wheel and holds its angle. The IMU, mounted
//! aligned, reports the chassis heading as yaw in degrees clockwise from north
//! (-180..180, as `ImuSample::yaw_deg` expects) plus the scenario's heading noise, and
//! the yaw rate.

use super::config::FieldConfig;
use super::endpoint::Endpoint;
use super::rtk::RtkTower;
use super::{
    Ending, FieldClock, FieldError, RunOptions, StepPacer, announce, open_endpoint, prepare_run,
    serve_device,
};
use crate::models::{Link, RtkReceiver, Stream, stream};
use crate::report::{Stats, paper_sprayer};
use crate::scenario::{Machine, SprayerScenario};
use crate::sprayer::{SprayerPlant, route};
use fieldctl_codecs::canopen::WHEELS;
use fieldctl_emulators::fieldbus::{SteerNode, SteerParams, VfdSlave, Wt901Device};
use fieldctl_emulators::gnss::{EmulatorConfig, RtkEmulator};
use rt_core::geodesy::{EnuFrame, NavFrame, true_deg_from_enu_heading, wrap_pi};
use rt_core::kinematics::{Pose, WheelCmd};
use rt_core::metrics::Line;
use rt_core::route::SegmentKind;
use serde_json::json;
use std::fmt::Write as _;
use std::path::Path;
use std::time::{Duration, Instant};

/// CANopen wheel index (FL, FR, RL, RR) -> plant wheel index (LF, LR, RR, RF).
pub const NODE_TO_PLANT: [usize; WHEELS] = [0, 3, 1, 2];

/// Tracking error of one route segment (true chassis centre, eq 15-16).
#[derive(Debug, Clone)]
pub struct FieldSegment {
    pub kind: SegmentKind,
    pub stats: Stats,
}

/// One row of the field's time series (every control period of the scenario): true
/// pose, the segment the report measures against, and per wheel (plant order LF, LR,
/// RR, RF) the actual and the commanded steering angle and speed as the nodes decoded
/// them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FieldRow {
    pub t: f64,
    pub x: f64,
    pub y: f64,
    pub theta: f64,
    pub segment: usize,
    pub kind: SegmentKind,
    /// Signed offset of the true pose from that segment's line, m.
    pub d: f64,
    pub steer: [f64; 4],
    pub speed: [f64; 4],
    pub cmd_steer: [f64; 4],
    pub cmd_speed: [f64; 4],
}

/// Result of a sprayer field run.
#[derive(Debug, Clone)]
pub struct SprayerOutcome {
    pub title: String,
    pub ending: Ending,
    pub law: String,
    pub completed: bool,
    pub sim_time_s: f64,
    pub wall_s: f64,
    pub time_scale: f64,
    pub segments: Vec<FieldSegment>,
    pub segments_reached: usize,
    pub rtk_epochs: u64,
    pub can_commands: u64,
    pub can_bad_lines: u64,
    pub imu_requests: u64,
    pub late_steps: u64,
    pub ground: crate::scenario::GroundKind,
    pub shape: crate::scenario::FieldShape,
    pub speed_mps: f64,
    /// Time series (bounded by the scenario's time limit).
    pub series: Vec<FieldRow>,
}

/// The route's end counts as reached this close before it (along the last segment), m:
/// the kernel's route tracker ends up to its `end_tolerance` (2 cm) short on its
/// *measured* position, which carries the receiver's noise (1 cm).
pub const ROUTE_END_TOLERANCE_M: f64 = 0.05;

/// A pose is handed to the next segment for being nearer to it only within this
/// distance of it, m (the kernel's off-route limit): far off the route, only passing
/// a segment's end moves on.
pub const SWITCH_RADIUS_M: f64 = 1.0;

/// Which route segment the true chassis centre is on, for the report's per-segment
/// errors. The kernel's route tracker moves on to the next segment on its *measured*
/// position, up to its end tolerance before a segment's end, so the true pose may turn
/// a corner a few centimetres short of it and never pass the end of the segment it
/// leaves. "Past the end" alone would then measure the next row against the line
/// change's line (metres of error that are not there). So a pose belongs to the next
/// segment as soon as it is past the current one's end or nearer to the next segment
/// (as a finite segment, and within [`SWITCH_RADIUS_M`] of it) than to the current one.
/// Progress only moves forward.
#[derive(Debug, Clone)]
pub struct SegmentFollower {
    segs: Vec<rt_core::route::Segment>,
    index: usize,
    done: bool,
}

impl SegmentFollower {
    pub fn new(segs: &[rt_core::route::Segment]) -> Self {
        Self {
            segs: segs.to_vec(),
            index: 0,
            done: segs.is_empty(),
        }
    }

    /// Along-track fraction of (x, y) on segment i (0 at its start, 1 at its end) and
    /// the distance to the segment (clamped to its ends), m.
    fn locate(&self, i: usize, x: f64, y: f64) -> (f64, f64) {
        let seg = &self.segs[i];
        let p = rt_core::route::Point::new(x, y);
        let len = seg.length();
        if len <= 0.0 {
            return (1.0, (p - seg.start).norm());
        }
        let (along, cross) = seg.project(p);
        let dist = if along < 0.0 {
            (p - seg.start).norm()
        } else if along > len {
            (p - seg.end).norm()
        } else {
            cross.abs()
        };
        (along / len, dist)
    }

    /// Update with the true position; returns the current segment index.
    pub fn update(&mut self, x: f64, y: f64) -> usize {
        if self.done || !(x.is_finite() && y.is_finite()) {
            return self.index;
        }
        while self.index + 1 < self.segs.len() {
            let (u, d) = self.locate(self.index, x, y);
            let (_, d_next) = self.locate(self.index + 1, x, y);
            if u >= 1.0 || (d_next < d && d_next <= SWITCH_RADIUS_M) {
                self.index += 1;
            } else {
                break;
            }
        }
        if self.index + 1 == self.segs.len() {
            let len = self.segs[self.index].length();
            let (u, _) = self.locate(self.index, x, y);
            if u * len >= len - ROUTE_END_TOLERANCE_M {
                self.done = true;
            }
        }
        self.index
    }

    pub fn index(&self) -> usize {
        self.index
    }

    /// The last segment's end has been reached.
    pub fn done(&self) -> bool {
        self.done
    }
}

fn is_line_change(k: SegmentKind) -> bool {
    matches!(k, SegmentKind::Translate | SegmentKind::Diagonal)
}

impl SprayerOutcome {
    pub fn to_text(&self) -> String {
        let (table, paper) = paper_sprayer(self.ground, self.shape);
        let (pp, pa) = if self.law == "pid" {
            (&paper.pid, paper.pid_avg)
        } else {
            (&paper.neuron, paper.neuron_avg)
        };
        let mut s = String::new();
        let _ = writeln!(s, "{}", self.title);
        let _ = writeln!(
            s,
            "sprayer, {} field on {} ground, {:.2} m/s, kernel law `{}` (SIMULATED, not field data); paper: seed 001 Table {table}",
            self.shape.as_str(),
            self.ground.as_str(),
            self.speed_mps,
            self.law
        );
        let _ = writeln!(
            s,
            "{} after {:.1} s simulated; segments reached {} of {}",
            match self.ending {
                Ending::Completed if self.completed => "route completed",
                Ending::Completed => "ended",
                Ending::TimeLimit => "TIME LIMIT reached",
                Ending::Interrupted => "INTERRUPTED (signal)",
            },
            self.sim_time_s,
            self.segments_reached,
            self.segments.len()
        );
        let _ = writeln!(s, "tracking error (eq 15-16 point-to-line, true pose) / cm");
        let _ = writeln!(
            s,
            "{:<4} {:<10} | {:>8} {:>8} | {:>8} {:>8}",
            "seg", "kind", "max|d|", "mean|d|", "paper", "paper"
        );
        let _ = writeln!(s, "{}", "-".repeat(58));
        let mut lc = 0;
        let (mut sum_max, mut sum_mean, mut n) = (0.0, 0.0, 0);
        for (i, seg) in self.segments.iter().enumerate() {
            let p = if is_line_change(seg.kind) {
                lc += 1;
                pp.get(lc - 1)
            } else {
                None
            };
            if is_line_change(seg.kind) && seg.stats.count() > 0 {
                sum_max += seg.stats.max_abs();
                sum_mean += seg.stats.mean_abs();
                n += 1;
            }
            let _ = writeln!(
                s,
                "{:<4} {:<10} | {:>8.2} {:>8.2} | {:>8} {:>8}",
                i + 1,
                format!("{:?}", seg.kind),
                seg.stats.max_abs() * 100.0,
                seg.stats.mean_abs() * 100.0,
                p.map_or("-".into(), |p| format!("{:.2}", p.0)),
                p.map_or("-".into(), |p| format!("{:.2}", p.1)),
            );
        }
        if n > 0 {
            let _ = writeln!(
                s,
                "line-change average | {:>8.2} {:>8.2} | {:>8.2} {:>8.2}",
                sum_max / n as f64 * 100.0,
                sum_mean / n as f64 * 100.0,
                pa.0,
                pa.1
            );
        }
        let _ = writeln!(
            s,
            "field: K = {}, {:.1} s wall, {} late steps; RTK epochs {}, CAN commands {}, bad slcan lines {}, IMU requests {}",
            self.time_scale,
            self.wall_s,
            self.late_steps,
            self.rtk_epochs,
            self.can_commands,
            self.can_bad_lines,
            self.imu_requests
        );
        s
    }

    /// The time series as CSV (angles rad, speeds m/s, wheel order LF, LR, RR, RF).
    pub fn to_csv(&self) -> String {
        let mut s = String::from("t_s,x_m,y_m,theta_rad,segment,kind,d_m");
        for what in ["steer", "speed", "cmd_steer", "cmd_speed"] {
            for w in ["lf", "lr", "rr", "rf"] {
                let _ = write!(s, ",{what}_{w}");
            }
        }
        s.push('\n');
        for r in &self.series {
            let _ = write!(
                s,
                "{},{},{},{},{},{:?},{}",
                r.t, r.x, r.y, r.theta, r.segment, r.kind, r.d
            );
            for v in r
                .steer
                .iter()
                .chain(&r.speed)
                .chain(&r.cmd_steer)
                .chain(&r.cmd_speed)
            {
                let _ = write!(s, ",{v}");
            }
            s.push('\n');
        }
        s
    }

    pub fn to_json(&self) -> serde_json::Value {
        json!({
            "machine": "sprayer",
            "simulated": true,
            "law": self.law,
            "shape": self.shape.as_str(),
            "ground": self.ground.as_str(),
            "speed_m_per_s": self.speed_mps,
            "completed": self.completed,
            "ending": match self.ending {
                Ending::Completed => "completed",
                Ending::TimeLimit => "time_limit",
                Ending::Interrupted => "interrupted",
            },
            "sim_time_s": self.sim_time_s,
            "segments_reached": self.segments_reached,
            "segments": self.segments.iter().map(|g| json!({
                "kind": format!("{:?}", g.kind),
                "samples": g.stats.count(),
                "max_abs_m": g.stats.max_abs(),
                "mean_abs_m": g.stats.mean_abs(),
            })).collect::<Vec<_>>(),
            "field": {
                "time_scale": self.time_scale,
                "wall_s": self.wall_s,
                "late_steps": self.late_steps,
                "rtk_epochs": self.rtk_epochs,
                "can_commands": self.can_commands,
                "can_bad_lines": self.can_bad_lines,
                "imu_requests": self.imu_requests,
            },
        })
    }
}

/// Run the sprayer field until the route is driven (or time limit / signal).
pub fn run(cfg: &FieldConfig, opts: &mut RunOptions) -> Result<SprayerOutcome, FieldError> {
    let Machine::Sprayer(sc) = &cfg.scenario.machine else {
        return Err(FieldError::WrongMachine {
            expected: "sprayer",
        });
    };
    let seed = cfg.scenario.seed;
    let setup = prepare_run(cfg, opts)?;
    let k_scale = setup.k_scale;
    let frames = NavFrame::from_lla(cfg.site_a, cfg.site_b).map_err(geo)?;

    let (segs, lines, start) = route_lines(sc)?;
    let plant = SprayerPlant::new(sc, seed, start).map_err(|e| FieldError::Plant(e.to_string()))?;
    let run_dir = &setup.run_dir;
    let rtk = open_rtk(cfg, sc, run_dir, seed)?;
    let steer = open_steer(cfg, sc, run_dir)?;
    let imu = open_imu(cfg, run_dir, &frames.1, plant.pose.theta)?;

    let endpoints = [
        rtk.as_ref().map(|r| &r.endpoint),
        steer.as_ref().map(|r| &r.0),
        imu.as_ref().map(|r| &r.0),
    ];
    let clock = announce(
        cfg,
        k_scale,
        &setup,
        opts.progress,
        endpoints.into_iter().flatten(),
    )?;

    let dt = cfg.plant_dt_s;
    let dt_us = (dt * 1e6).round() as u64;
    let mut imu_rng = Stream::new(seed, stream::IMU);
    let imu_next = imu_rng.uniform(0.0, sc.imu_period_s);
    let mut st = SprayerRun {
        cfg,
        sc,
        frames,
        prev_theta: plant.pose.theta,
        plant,
        rtk,
        steer,
        imu,
        last_cmd: [(0u64, f64::NEG_INFINITY); WHEELS],
        imu_rng,
        imu_next,
        yaw_rate: 0.0,
        stats_every: ((sc.control_period_s / dt).round() as u64).max(1),
        segments: segs
            .iter()
            .map(|s| FieldSegment {
                kind: s.kind,
                stats: Stats::default(),
            })
            .collect(),
        seg: 0,
        follower: SegmentFollower::new(&segs),
        segs,
        lines,
        route_done_at: None,
        series: Vec::new(),
    };
    let mut input = Vec::with_capacity(4096);
    let mut output = Vec::with_capacity(8192);
    let mut fds = Vec::new();
    let mut next_progress = Instant::now() + Duration::from_secs(10);

    let start_wall = clock.start;
    let mut pacer = StepPacer::new(start_wall, dt, k_scale);
    let mut k: u64 = 0;
    let ending = loop {
        // Serve the wires until this step is due.
        let served = pacer.serve_until_due(&mut fds, |now_us, fds| {
            st.serve(now_us, fds, &mut input, &mut output);
            if let Some(tick) = opts.tick.as_mut() {
                tick();
            }
        });
        if !served {
            break Ending::Interrupted;
        }

        pacer.advance();
        k += 1;
        let t = k as f64 * dt;
        st.command_wheels(k * dt_us, t, &mut output);
        st.step_plant(dt)?;
        st.step_imu(t)?;
        st.step_rtk(&clock, t)?;
        st.track(k, t, opts.progress);
        if let Some(tf) = st.route_done_at
            && (st.plant.still() || t - tf > cfg.end_hold_s)
        {
            break Ending::Completed;
        }
        if t > sc.time_limit_s {
            break Ending::TimeLimit;
        }
        if opts.progress && Instant::now() >= next_progress {
            next_progress += Duration::from_secs(10);
            st.progress_line(t);
        }
    };
    let wall_s = start_wall.elapsed().as_secs_f64();
    let _ = std::fs::remove_file(&setup.ready_path);
    Ok(st.outcome(k_scale, ending, k as f64 * dt, wall_s, pacer.late_steps))
}

/// The scenario's route: its segments, their lines and the start pose on it.
fn route_lines(
    sc: &SprayerScenario,
) -> Result<(Vec<rt_core::route::Segment>, Vec<Line>, Pose), FieldError> {
    let rt = route(sc).map_err(|e| FieldError::Route(e.to_string()))?;
    let segs = rt.segments().to_vec();
    let lines: Vec<Line> = segs
        .iter()
        .map(|s| Line::through((s.start.x, s.start.y), (s.end.x, s.end.y)))
        .collect::<Result<_, _>>()
        .map_err(|e| FieldError::Route(e.to_string()))?;
    let start = Pose::new(segs[0].start.x, segs[0].start.y, rt.body_heading());
    Ok((segs, lines, start))
}

fn geo(e: rt_core::geodesy::GeoError) -> FieldError {
    FieldError::Geo(e.to_string())
}

/// The receiver, if the field has one (the first `[[rtk]]`).
fn open_rtk(
    cfg: &FieldConfig,
    sc: &SprayerScenario,
    run_dir: &Path,
    seed: u64,
) -> Result<Option<RtkTower>, FieldError> {
    let Some(spec) = cfg.rtk.first() else {
        return Ok(None);
    };
    let ep = open_endpoint(run_dir, "rtk0", &spec.endpoint)?;
    let rx = RtkReceiver::new(
        cfg.rtk_period_s.unwrap_or(sc.rtk_period_s),
        sc.position_sigma_m,
        sc.position_sigma_m * 20.0,
        sc.heading_sigma_rad,
        sc.outages.clone(),
        Stream::new(seed, stream::RTK),
    );
    let emu = RtkEmulator::new(EmulatorConfig {
        outputs: spec.outputs,
        talker: spec.talker,
        heading_log: spec.heading_log,
        attitude_sentence: spec.attitude_sentence,
        ..EmulatorConfig::default()
    });
    let (lo, hi) = cfg
        .sensor_delay_s
        .unwrap_or((sc.link.sensor_min_s, sc.link.sensor_max_s));
    let link: Link<Vec<u8>> = Link::new(lo, hi, Stream::new(seed, stream::SENSOR_LINK));
    Ok(Some(RtkTower::new(
        0,
        ep,
        rx,
        emu,
        link,
        cfg.sensor_link_delay,
    )))
}

/// The four wheel nodes behind the slcan adapter, and their comm-loss timeout in s.
fn open_steer(
    cfg: &FieldConfig,
    sc: &SprayerScenario,
    run_dir: &Path,
) -> Result<Option<(Endpoint, SteerNode, f64)>, FieldError> {
    let Some(s) = &cfg.steer else {
        return Ok(None);
    };
    let ep = open_endpoint(run_dir, "steer", &s.endpoint)?;
    let node = SteerNode::new(SteerParams {
        comm_timeout_us: (s.comm_timeout_s * 1e6) as u64,
        tpdo_period_us: (s.tpdo_period_s * 1e6) as u64,
        max_angle_rad: sc.steer_limit_rad as f32,
        ..SteerParams::default()
    });
    Ok(Some((ep, node, s.comm_timeout_s)))
}

/// The WT901 on its own bus, and its slave address, resting at heading `theta_rad`.
fn open_imu(
    cfg: &FieldConfig,
    run_dir: &Path,
    nav: &NavFrame,
    theta_rad: f64,
) -> Result<Option<(Endpoint, VfdSlave, u8)>, FieldError> {
    let Some(s) = &cfg.imu else {
        return Ok(None);
    };
    let ep = open_endpoint(run_dir, "imu", &s.endpoint)?;
    let mut bus = VfdSlave::new(Vec::new(), None);
    // A WT901 reports its attitude from power-up, so a master's first read,
    // possibly before the plant's first step, gets the true resting heading.
    let mut dev = Wt901Device::new(s.slave);
    dev.yaw_deg = wt901_yaw_deg(nav, theta_rad).map_err(geo)?;
    bus.add_imu(dev);
    Ok(Some((ep, bus, s.slave)))
}

/// The state of a sprayer field run between plant steps: the plant, its devices and
/// the per-segment tracking of its true pose.
struct SprayerRun<'a> {
    cfg: &'a FieldConfig,
    sc: &'a SprayerScenario,
    frames: (EnuFrame, NavFrame),
    plant: SprayerPlant,
    rtk: Option<RtkTower>,
    /// The wheel nodes and their comm-loss timeout, s.
    steer: Option<(Endpoint, SteerNode, f64)>,
    /// The WT901's bus and slave address.
    imu: Option<(Endpoint, VfdSlave, u8)>,
    /// Per wheel node: its command count and the plant time it last changed, s.
    last_cmd: [(u64, f64); WHEELS],
    imu_rng: Stream,
    /// Plant time of the next IMU sample, s.
    imu_next: f64,
    prev_theta: f64,
    /// Filtered yaw rate, rad/s.
    yaw_rate: f64,
    /// Steps between samples (the control period).
    stats_every: u64,
    segs: Vec<rt_core::route::Segment>,
    lines: Vec<Line>,
    segments: Vec<FieldSegment>,
    seg: usize,
    follower: SegmentFollower,
    route_done_at: Option<f64>,
    series: Vec<FieldRow>,
}

impl SprayerRun<'_> {
    /// Serves the wires once: the wheel nodes and the IMU answer their masters;
    /// commands to the receiver (none are modelled) are read and dropped.
    fn serve(
        &mut self,
        now_us: u64,
        fds: &mut Vec<std::os::fd::RawFd>,
        input: &mut Vec<u8>,
        output: &mut Vec<u8>,
    ) {
        if let Some((ep, node, _)) = &mut self.steer {
            serve_device(ep, input, output, fds, |i, o| node.on_bytes(i, now_us, o));
        }
        if let Some((ep, bus, _)) = &mut self.imu {
            serve_device(ep, input, output, fds, |i, o| bus.on_bytes(i, now_us, o));
        }
        if let Some(r) = &mut self.rtk {
            input.clear();
            r.endpoint.service(input);
            r.endpoint.fds(fds);
        }
    }

    /// Steps the wheel nodes to machine time `now_us` (plant time `t`, s) and hands
    /// their commands to the plant's wheels: a node that is not enabled or has had no
    /// command for its comm-loss timeout brakes and holds its angle.
    fn command_wheels(&mut self, now_us: u64, t: f64, output: &mut Vec<u8>) {
        let Some((ep, node, comm_timeout)) = &mut self.steer else {
            return;
        };
        output.clear();
        node.step(now_us, output);
        ep.send(output);
        for (n, &j) in NODE_TO_PLANT.iter().enumerate() {
            let w = node.wheel(n);
            let last_cmd = &mut self.last_cmd;
            if w.commands != last_cmd[n].0 {
                last_cmd[n] = (w.commands, t);
            }
            let fresh = *comm_timeout <= 0.0 || t - last_cmd[n].1 <= *comm_timeout;
            let pw = &mut self.plant.wheels[j];
            pw.cmd = if w.enabled() && fresh {
                WheelCmd {
                    angle: f64::from(w.target_angle_rad),
                    speed: f64::from(w.target_speed_mps),
                }
            } else {
                // Brake and hold the last commanded angle.
                WheelCmd {
                    angle: pw.cmd.angle,
                    speed: 0.0,
                }
            };
        }
    }

    /// One plant step of `dt` s; the nodes report the wheels' actual angles and speeds.
    fn step_plant(&mut self, dt: f64) -> Result<(), FieldError> {
        self.plant
            .step(dt)
            .map_err(|e| FieldError::Plant(e.to_string()))?;
        let p = self.plant.pose;
        self.yaw_rate = 0.9 * self.yaw_rate + 0.1 * wrap_pi(p.theta - self.prev_theta) / dt;
        self.prev_theta = p.theta;
        if let Some((_, node, _)) = &mut self.steer {
            for (n, &j) in NODE_TO_PLANT.iter().enumerate() {
                let w = self.plant.wheels[j];
                node.set_actual(n, w.angle as f32, w.speed as f32);
            }
        }
        Ok(())
    }

    /// The IMU's attitude registers at plant time `t`, when its sample is due.
    fn step_imu(&mut self, t: f64) -> Result<(), FieldError> {
        if let Some((_, bus, slave)) = &mut self.imu
            && t + 1e-12 >= self.imu_next
        {
            self.imu_next += self.sc.imu_period_s;
            // An aligned sensor (`ImuSample::yaw_deg`): heading clockwise from north,
            // -180..180 as the WT901 encodes it; z rate positive counter-clockwise.
            let h = self.plant.pose.theta + self.sc.heading_sigma_rad * self.imu_rng.normal();
            let yaw_deg = wt901_yaw_deg(&self.frames.1, h).map_err(geo)?;
            if let Some(d) = bus.imu_mut(*slave) {
                d.yaw_deg = yaw_deg;
                d.rate_dps = [0.0, 0.0, self.yaw_rate.to_degrees()];
            }
        }
        Ok(())
    }

    /// The receiver's epoch at plant time `t`, when one is due, and what its sensor
    /// link delivers.
    fn step_rtk(&mut self, clock: &FieldClock, t: f64) -> Result<(), FieldError> {
        let Some(r) = &mut self.rtk else {
            return Ok(());
        };
        let p = self.plant.pose;
        if let Some(f) = r.poll(t, p.x, p.y, p.theta) {
            // Velocity of the chassis centre from the wheels' mean ground speed.
            let v = self.plant.wheels.iter().map(|w| w.speed).sum::<f64>() / 4.0;
            r.emit(self.cfg, clock, &self.frames, f, v, t)?;
        }
        r.flush(t);
        Ok(())
    }

    /// Follows the route with the true pose after step `k` (plant time `t`) and
    /// samples the segment's error and the time series every control period.
    fn track(&mut self, k: u64, t: f64, progress: bool) {
        let p = self.plant.pose;
        if self.route_done_at.is_none() {
            self.seg = self.follower.update(p.x, p.y);
            if self.follower.done() {
                self.route_done_at = Some(t);
                if progress {
                    eprintln!("fieldsim: route driven at t = {t:.1} s");
                }
            }
        }
        let seg = self.seg;
        let plant = &self.plant;
        let moving = plant.wheels.iter().any(|w| w.speed.abs() > 1e-4);
        if k.is_multiple_of(self.stats_every) {
            let d = self.lines[seg]
                .signed_offset((p.x, p.y))
                .unwrap_or(f64::NAN);
            if moving && self.route_done_at.is_none() && d.is_finite() {
                self.segments[seg].stats.add(d);
            }
            self.series.push(FieldRow {
                t,
                x: p.x,
                y: p.y,
                theta: p.theta,
                segment: seg,
                kind: self.segs[seg].kind,
                d,
                steer: plant.wheels.map(|w| w.angle),
                speed: plant.wheels.map(|w| w.speed),
                cmd_steer: plant.wheels.map(|w| w.cmd.angle),
                cmd_speed: plant.wheels.map(|w| w.cmd.speed),
            });
        }
    }

    fn progress_line(&self, t: f64) {
        let p = self.plant.pose;
        eprintln!(
            "fieldsim: t = {t:.0} s, segment {} of {}, pose ({:.2}, {:.2}) m",
            self.seg + 1,
            self.segs.len(),
            p.x,
            p.y
        );
    }

    /// The outcome of a run that ended with `ending` at plant time `sim_time_s`; the
    /// endpoints close with it.
    fn outcome(
        self,
        k_scale: f64,
        ending: Ending,
        sim_time_s: f64,
        wall_s: f64,
        late_steps: u64,
    ) -> SprayerOutcome {
        let (cfg, sc) = (self.cfg, self.sc);
        let (can_commands, can_bad_lines) = self.steer.as_ref().map_or((0, 0), |(_, n, _)| {
            ((0..WHEELS).map(|i| n.wheel(i).commands).sum(), n.bad_lines)
        });
        let imu_requests = self.imu.as_ref().map_or(0, |(_, b, _)| b.stats.requests);
        SprayerOutcome {
            title: format!("{} (field mode, K = {k_scale})", cfg.scenario.name),
            ending,
            law: cfg.law.clone(),
            completed: ending == Ending::Completed && self.route_done_at.is_some(),
            sim_time_s,
            wall_s,
            time_scale: k_scale,
            segments: self.segments,
            segments_reached: self.seg + 1,
            rtk_epochs: self.rtk.as_ref().map_or(0, |r| r.epochs),
            can_commands,
            can_bad_lines,
            imu_requests,
            late_steps,
            ground: sc.ground,
            shape: sc.shape,
            speed_mps: sc.speed_mps,
            series: self.series,
        }
    }
}

/// WT901 yaw of nav-frame heading `theta_rad`: degrees clockwise from north in
/// -180..180, as the sensor encodes it (`ImuSample::yaw_deg` of an aligned sensor).
fn wt901_yaw_deg(nav: &NavFrame, theta_rad: f64) -> Result<f64, rt_core::geodesy::GeoError> {
    let north_cw = true_deg_from_enu_heading(nav.enu_heading(theta_rad)?)?;
    Ok(if north_cw > 180.0 {
        north_cw - 360.0
    } else {
        north_cw
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rt_core::route::{FieldPlan, Point, Route, Side};

    /// The square field of `sprayer-square-hard.toml`: 2 m lead-in, 4 rows of 30 m,
    /// 6 m apart, to the left.
    fn square() -> Vec<rt_core::route::Segment> {
        let mut plan = FieldPlan::rectangle(Point::new(0.0, 0.0), 0.0, 30.0, 6.0, 4, Side::Left);
        plan.lead_in = 2.0;
        Route::plan(&plan).unwrap().segments().to_vec()
    }

    /// Per-segment max |d| of a polyline of true poses, sampled every 1 cm, as the
    /// field's report measures it.
    fn max_errors(path: &[(f64, f64)]) -> (Vec<f64>, SegmentFollower) {
        let segs = square();
        let lines: Vec<Line> = segs
            .iter()
            .map(|s| Line::through((s.start.x, s.start.y), (s.end.x, s.end.y)).unwrap())
            .collect();
        let mut f = SegmentFollower::new(&segs);
        let mut max = vec![0.0f64; segs.len()];
        for w in path.windows(2) {
            let ((x0, y0), (x1, y1)) = (w[0], w[1]);
            let n = ((x1 - x0).hypot(y1 - y0) / 0.01).ceil().max(1.0) as usize;
            for k in 0..=n {
                let a = k as f64 / n as f64;
                let (x, y) = (x0 + a * (x1 - x0), y0 + a * (y1 - y0));
                let i = f.update(x, y);
                if f.done() {
                    break;
                }
                let d = lines[i].signed_offset((x, y)).unwrap().abs();
                max[i] = max[i].max(d);
            }
        }
        (max, f)
    }

    #[test]
    fn a_corner_turned_short_of_the_line_change_end_is_measured_on_the_next_row() {
        // As in a whole-stack run: the row ends 2.7 cm past B, the translation runs
        // 3 cm right of its line and the kernel's tracker (on measured positions,
        // 2 cm end tolerance) turns into row 2 at y = 5.97, 3 cm short of the corner,
        // then drives row 2 (westwards) 3 cm right of it.
        let path = [
            (-2.0, 0.0),
            (30.027, 0.0),
            (30.03, 0.0),
            (30.03, 5.97),
            (25.0, 5.97),
        ];
        let (max, f) = max_errors(&path);
        assert_eq!(f.index(), 3, "on row 2 (segment 4 of 8)");
        // Segment 3 (translate) is measured against x = 30 only while the machine is
        // on it: 3 cm, not the 5 m driven along row 2 ("past its end" never happens).
        assert!(max[2] < 0.05, "translate max |d| {} m", max[2]);
        assert!(max[3] < 0.05, "row 2 max |d| {} m", max[3]);
        assert!(max[1] < 0.05, "row 1 max |d| {} m", max[1]);
    }

    #[test]
    fn an_offset_mid_segment_stays_on_its_segment_and_progress_never_goes_back() {
        let segs = square();
        let mut f = SegmentFollower::new(&segs);
        assert_eq!(f.update(-1.0, 0.0), 0);
        assert_eq!(f.update(15.0, 0.3), 1);
        // Past B and moving sideways 20 cm off the translate line: translate.
        assert_eq!(f.update(30.2, 0.5), 2);
        assert_eq!(f.update(29.8, 3.0), 2);
        // Near the translate's end with 10 cm error, still nearer to it than to row 2.
        assert_eq!(f.update(30.1, 5.8), 2);
        // Back towards row 1: progress stays.
        assert_eq!(f.update(20.0, 0.0), 2);
        assert!(!f.done());
        // Non-finite input changes nothing.
        assert_eq!(f.update(f64::NAN, 0.0), 2);
    }

    #[test]
    fn wheel_nodes_drive_the_plant_wheels_at_the_corners_they_name() {
        // CANopen nodes FL, FR, RL, RR as (front?, left?) of the body frame.
        let corners = [(true, true), (true, false), (false, true), (false, false)];
        let r = rt_core::kinematics::FourWs::new(rt_core::kinematics::FourWsParams::reference())
            .unwrap()
            .wheel_positions();
        for (n, &(front, left)) in corners.iter().enumerate() {
            let (x, y) = r[NODE_TO_PLANT[n]];
            assert_eq!((x > 0.0, y > 0.0), (front, left), "node wheel {n}");
        }
        let mut seen = NODE_TO_PLANT;
        seen.sort_unstable();
        assert_eq!(seen, [0, 1, 2, 3], "a permutation");
    }

    #[test]
    fn the_route_ends_within_the_tolerance_of_its_last_point() {
        let segs = square();
        let last = segs.last().unwrap();
        let mut f = SegmentFollower::new(&segs);
        // Drive every segment to its end point.
        for s in &segs[..segs.len() - 1] {
            f.update(s.end.x, s.end.y);
        }
        assert_eq!(f.index(), segs.len() - 1);
        let u = last.unit();
        let short = |m: f64| (last.end.x - u.x * m, last.end.y - u.y * m);
        let (x, y) = short(0.5);
        f.update(x, y);
        assert!(!f.done());
        // The kernel stops up to its 2 cm tolerance (plus noise) short: done.
        let (x, y) = short(0.03);
        f.update(x, y);
        assert!(f.done());
    }
}
