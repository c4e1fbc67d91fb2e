//! The irrigator field: `crate::irrigator::IrrigatorPlant` between the emulated RTK
//! receivers (one per tower) and the emulated VFD bus, in scaled wall time.
//!
//! Drive ids as in `docs/ipc.md`: 0/1 main tower left/right, `1 + i` sub-tower i. The
//! plant's own ramp is disabled (zero ramp time): the ramp lives in the emulated drives,
//! and the plant integrates the drives' actual output frequency.

use super::config::FieldConfig;
use super::endpoint::Endpoint;
use super::rtk::RtkTower;
use super::{
    Ending, FieldClock, FieldError, RunOptions, StepPacer, announce, open_endpoint, prepare_run,
    serve_device,
};
use crate::irrigator::{IrrigatorPlant, IrrigatorRunInfo, TowerPose};
use crate::models::{Link, RtkReceiver, Stream, stream};
use crate::report::{IrrigatorReport, Stats, TimeRow};
use crate::scenario::{DriveRamp, IrrigatorScenario, Machine};
use fieldctl_codecs::modbus::{MAX_FRAME, Request};
use fieldctl_emulators::fieldbus::{VfdParams, VfdSlave};
use fieldctl_emulators::gnss::{EmulatorConfig, RtkEmulator};
use rt_core::geodesy::{EnuFrame, NavFrame, wrap_pi};
use serde_json::json;
use std::fmt::Write as _;
use std::path::Path;
use std::time::{Duration, Instant};

/// Figures of the field itself (not of the controller).
#[derive(Debug, Clone, Default)]
pub struct FieldSummary {
    pub time_scale: f64,
    pub plant_dt_s: f64,
    pub wall_s: f64,
    pub steps: u64,
    /// Steps that started more than one step period after their wall deadline.
    pub late_steps: u64,
    pub max_lateness_ms: f64,
    pub rtk_epochs: Vec<(usize, u64)>,
    pub modbus_requests: u64,
    pub modbus_replies: u64,
    pub modbus_crc_errors: u64,
    pub modbus_noise_bytes: u64,
    pub bytes_dropped: u64,
    /// Drives still turning when the run ended (end hold expired).
    pub drives_running_at_end: bool,
    /// Drive faults as they latched: (Modbus slave, fault code, machine time s).
    pub drive_faults: Vec<(u8, u16, f64)>,
}

impl FieldSummary {
    pub fn to_text(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "field: K = {}, plant step {} ms, {:.1} s wall, {} steps, {} late (max {:.1} ms behind)",
            self.time_scale,
            self.plant_dt_s * 1e3,
            self.wall_s,
            self.steps,
            self.late_steps,
            self.max_lateness_ms
        );
        let epochs: Vec<String> = self
            .rtk_epochs
            .iter()
            .map(|(t, n)| format!("tower{t} {n}"))
            .collect();
        let _ = writeln!(s, "field: RTK epochs sent: {}", epochs.join(", "));
        let _ = writeln!(
            s,
            "field: Modbus requests {}, replies {}, CRC errors {}, noise bytes {}; output dropped (unread) {} bytes",
            self.modbus_requests,
            self.modbus_replies,
            self.modbus_crc_errors,
            self.modbus_noise_bytes,
            self.bytes_dropped
        );
        for (slave, code, t) in &self.drive_faults {
            let _ = writeln!(
                s,
                "field: drive at slave {slave} latched fault {code}{} at t = {t:.1} s",
                if *code == fieldctl_emulators::fieldbus::COMM_LOSS_FAULT {
                    " (comm loss: no request within its timeout)"
                } else {
                    ""
                }
            );
        }
        if self.drives_running_at_end {
            let _ = writeln!(s, "field: drives were still running when the run ended");
        }
        s
    }

    pub fn to_json(&self) -> serde_json::Value {
        json!({
            "time_scale": self.time_scale,
            "plant_dt_s": self.plant_dt_s,
            "wall_s": self.wall_s,
            "steps": self.steps,
            "late_steps": self.late_steps,
            "max_lateness_ms": self.max_lateness_ms,
            "rtk_epochs": self.rtk_epochs.iter().map(|(t, n)| json!({"tower": t, "epochs": n})).collect::<Vec<_>>(),
            "modbus_requests": self.modbus_requests,
            "modbus_replies": self.modbus_replies,
            "modbus_crc_errors": self.modbus_crc_errors,
            "modbus_noise_bytes": self.modbus_noise_bytes,
            "bytes_dropped": self.bytes_dropped,
            "drives_running_at_end": self.drives_running_at_end,
            "drive_faults": self.drive_faults.iter().map(|(s, c, t)| json!({"slave": s, "code": c, "t_s": t})).collect::<Vec<_>>(),
        })
    }
}

/// Result of a field run.
#[derive(Debug, Clone)]
pub struct FieldOutcome {
    pub title: String,
    pub ending: Ending,
    pub report: IrrigatorReport,
    pub summary: FieldSummary,
    pub series: Vec<TimeRow>,
}

impl FieldOutcome {
    pub fn to_text(&self) -> String {
        let mut s = self.report.to_text(&self.title);
        if self.ending == Ending::Interrupted {
            s.push_str("run INTERRUPTED (signal) before the distance was covered\n");
        }
        s.push_str(&self.summary.to_text());
        s
    }
    pub fn to_json(&self) -> serde_json::Value {
        let mut v = self.report.to_json();
        v["field"] = self.summary.to_json();
        v["ending"] = json!(match self.ending {
            Ending::Completed => "completed",
            Ending::TimeLimit => "time_limit",
            Ending::Interrupted => "interrupted",
        });
        v
    }
}

/// The emulated VFD bus: its endpoint, the drives' slaves, and the (drive id, slave)
/// pairs.
type VfdBus = (Endpoint, VfdSlave, Vec<(usize, u8)>);

/// Run the irrigator field until the experiment ends. The ready file exists while the
/// endpoints do.
pub fn run(cfg: &FieldConfig, opts: &mut RunOptions) -> Result<FieldOutcome, FieldError> {
    let Machine::Irrigator(irr) = &cfg.scenario.machine else {
        return Err(FieldError::WrongMachine {
            expected: "irrigator",
        });
    };
    let seed = cfg.scenario.seed;
    let setup = prepare_run(cfg, opts)?;
    let k_scale = setup.k_scale;

    let frames =
        NavFrame::from_lla(cfg.site_a, cfg.site_b).map_err(|e| FieldError::Geo(e.to_string()))?;
    let dt = cfg.plant_dt_s;
    let mut st = IrrigatorRun {
        cfg,
        irr,
        plant: field_plant(irr, seed),
        towers: open_towers(cfg, irr, &setup.run_dir, seed)?,
        vfd: open_vfd(cfg, irr, &setup.run_dir)?,
        stats_every: ((irr.control_period_s / dt).round() as u64).max(1),
        series_every: ((0.5 / dt).round() as u64).max(1),
        lateral: Stats::default(),
        heading: Stats::default(),
        sync: vec![Stats::default(); irr.sub_towers],
        series: Vec::new(),
        summary: FieldSummary {
            time_scale: k_scale,
            plant_dt_s: dt,
            ..FieldSummary::default()
        },
        moving_since: None,
        finished_at: None,
        standstill_at: None,
    };

    // Every endpoint exists: announce them.
    let endpoints = st.towers.iter().map(|t| &t.endpoint);
    let vfd_ep = st.vfd.as_ref().map(|(ep, _, _)| ep);
    let clock = announce(cfg, k_scale, &setup, opts.progress, endpoints.chain(vfd_ep))?;

    let dt_us = (dt * 1e6).round() as u64;
    let mut input = Vec::with_capacity(4096);
    let mut output = Vec::with_capacity(4096);
    let mut fds = Vec::new();
    let mut next_progress = Instant::now() + Duration::from_secs(10);

    let start = clock.start;
    let mut pacer = StepPacer::new(start, dt, k_scale);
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
        st.step_drives(k * dt_us, t, opts.progress);
        st.plant.step(t, dt);
        let poses = st.plant.poses();
        st.step_receivers(&clock, &frames, &poses, t)?;
        if let Some(end) = st.after_step(k, t, &poses, opts.progress) {
            break end;
        }
        if opts.progress && Instant::now() >= next_progress {
            next_progress += Duration::from_secs(10);
            st.progress_line(t, &poses);
        }
    };
    st.summary.wall_s = start.elapsed().as_secs_f64();
    st.summary.late_steps = pacer.late_steps;
    st.summary.max_lateness_ms = pacer.max_lateness_ms;
    st.summary.steps = k;
    let _ = std::fs::remove_file(&setup.ready_path);
    Ok(st.outcome(k_scale, ending, k as f64 * dt))
}

/// The plant of a field run: the ramp lives in the emulated drives, so the plant's
/// own is disabled and it takes their output as is.
fn field_plant(irr: &IrrigatorScenario, seed: u64) -> IrrigatorPlant {
    let mut plant_sc: IrrigatorScenario = irr.clone();
    plant_sc.drive = DriveRamp {
        accel_s: 0.0,
        decel_s: 0.0,
        base_hz: irr.drive.base_hz,
        quick_s: None,
    };
    IrrigatorPlant::new(&plant_sc, seed)
}

/// The state of an irrigator field run between plant steps: the plant, the devices
/// and what is measured of the plant's true poses.
struct IrrigatorRun<'a> {
    cfg: &'a FieldConfig,
    irr: &'a IrrigatorScenario,
    plant: IrrigatorPlant,
    towers: Vec<RtkTower>,
    vfd: Option<VfdBus>,
    /// Steps between statistics samples (the control period) and time-series rows
    /// (0.5 s).
    stats_every: u64,
    series_every: u64,
    lateral: Stats,
    heading: Stats,
    sync: Vec<Stats>,
    series: Vec<TimeRow>,
    summary: FieldSummary,
    /// Plant times of the first motion, of the distance covered and of the standstill
    /// after it, s.
    moving_since: Option<f64>,
    finished_at: Option<f64>,
    standstill_at: Option<f64>,
}

impl IrrigatorRun<'_> {
    /// Serves the wires once: the VFD bus answers its master; commands to the
    /// receivers (none are modelled) are read and dropped.
    fn serve(
        &mut self,
        now_us: u64,
        fds: &mut Vec<std::os::fd::RawFd>,
        input: &mut Vec<u8>,
        output: &mut Vec<u8>,
    ) {
        if let Some((ep, bus, _)) = &mut self.vfd {
            serve_device(ep, input, output, fds, |i, o| bus.on_bytes(i, now_us, o));
        }
        for t in &mut self.towers {
            input.clear();
            t.endpoint.service(input);
            t.endpoint.fds(fds);
        }
    }

    /// Steps the drives to machine time `now_us` (plant time `t`, s): the plant's
    /// wheels take their output frequency; newly latched faults are recorded.
    fn step_drives(&mut self, now_us: u64, t: f64, progress: bool) {
        let Some((_, bus, drives)) = &mut self.vfd else {
            return;
        };
        bus.step(now_us);
        for &(drive, slave) in drives.iter() {
            self.plant.vfd[drive].cmd_hz = f64::from(bus.output_hz(slave).unwrap_or(0.0));
            let code = bus.drive(slave).map_or(0, |d| d.fault_code());
            let faults = &mut self.summary.drive_faults;
            let known = faults.iter().rev().find(|f| f.0 == slave);
            if code != 0 && known.is_none_or(|f| f.1 != code) {
                faults.push((slave, code, t));
                if progress {
                    eprintln!(
                        "fieldsim: drive at slave {slave} latched fault {code} at t = {t:.1} s"
                    );
                }
            }
        }
    }

    /// Each receiver reports its tower's pose when a fix is due and sends what its
    /// sensor link delivers.
    fn step_receivers(
        &mut self,
        clock: &FieldClock,
        frames: &(EnuFrame, NavFrame),
        poses: &[TowerPose],
        t: f64,
    ) -> Result<(), FieldError> {
        for tw in &mut self.towers {
            let i = tw.tower;
            let p = poses[i];
            let speed = if i == 0 {
                0.5 * (self.plant.wheel_speed[0] + self.plant.wheel_speed[1])
            } else {
                self.plant.wheel_speed[i + 1]
            };
            if let Some(f) = tw.poll(t, p.x, p.y, p.heading) {
                tw.emit(self.cfg, clock, frames, f, speed, t)?;
            }
            tw.flush(t);
        }
        Ok(())
    }

    /// Records step `k` (plant time `t`) and decides whether the run ends after it:
    /// `Completed` once the drives stand still after the distance (or the end hold
    /// expired), `TimeLimit` past the scenario's limit.
    fn after_step(
        &mut self,
        k: u64,
        t: f64,
        poses: &[TowerPose],
        progress: bool,
    ) -> Option<Ending> {
        let any_motion = self.plant.wheel_speed.iter().any(|v| v.abs() > 1e-9);
        if self.moving_since.is_none() && any_motion {
            self.moving_since = Some(t);
        }
        // Only while the machine moves: a stop (safe stop, waiting for re-arm) would
        // otherwise freeze its last errors into the statistics.
        let recording = any_motion && self.finished_at.is_none();
        if recording && k.is_multiple_of(self.stats_every) {
            self.lateral.add(poses[0].y);
            self.heading.add(wrap_pi(poses[0].heading));
            for (i, s) in self.sync.iter_mut().enumerate() {
                s.add(poses[i + 1].x - poses[0].x);
            }
        }
        if k.is_multiple_of(self.series_every) {
            let bus = self.vfd.as_ref().map(|(_, b, d)| (b, d));
            self.series.push(row(t, poses, &self.plant, bus));
        }
        // The kernel ends the job on its measured x, which is off the true x by the
        // receivers' noise: the course counts as covered within the end tolerance.
        if self.finished_at.is_none()
            && self.plant.main.x >= self.irr.distance_m - self.cfg.end_tolerance_m
        {
            self.finished_at = Some(t);
            if progress {
                eprintln!(
                    "fieldsim: distance {} m covered (within {} m) at t = {t:.1} s, x = {:.4} m; \
                     waiting for the drives to stop",
                    self.irr.distance_m, self.cfg.end_tolerance_m, self.plant.main.x
                );
            }
        }
        if let Some(tf) = self.finished_at {
            let still = !any_motion
                && self.plant.vfd.iter().all(|v| v.out_hz == 0.0)
                && self
                    .vfd
                    .as_ref()
                    .is_none_or(|(_, b, _)| b.drives().iter().all(|d| d.output_hz() == 0.0));
            if still {
                self.standstill_at = Some(t);
                return Some(Ending::Completed);
            }
            if t - tf > self.cfg.end_hold_s {
                self.summary.drives_running_at_end = true;
                return Some(Ending::Completed);
            }
        }
        if t > self.irr.time_limit_s {
            return Some(Ending::TimeLimit);
        }
        None
    }

    fn progress_line(&self, t: f64, poses: &[TowerPose]) {
        let worst = poses[1..]
            .iter()
            .map(|p| (p.x - poses[0].x).abs())
            .fold(0.0, f64::max);
        eprintln!(
            "fieldsim: t = {t:.0} s, x0 = {:.2} m of {} m, |e_l| = {:.1} cm, max |sync| = {:.1} cm",
            poses[0].x,
            self.irr.distance_m,
            poses[0].y.abs() * 100.0,
            worst * 100.0
        );
    }

    /// The outcome of a run that ended with `ending` at plant time `sim_time_s`; the
    /// endpoints close with it.
    fn outcome(mut self, k_scale: f64, ending: Ending, sim_time_s: f64) -> FieldOutcome {
        let (cfg, irr) = (self.cfg, self.irr);
        let summary = &mut self.summary;
        summary.rtk_epochs = self.towers.iter().map(|t| (t.tower, t.epochs)).collect();
        summary.bytes_dropped = self
            .towers
            .iter()
            .map(|t| t.endpoint.stats.bytes_dropped)
            .sum();
        if let Some((ep, bus, _)) = &self.vfd {
            summary.modbus_requests = bus.stats.requests;
            summary.modbus_replies = bus.stats.replies;
            let c = bus.codec_stats();
            summary.modbus_crc_errors = c.crc_errors;
            summary.modbus_noise_bytes = c.noise_bytes;
            summary.bytes_dropped += ep.stats.bytes_dropped;
        }

        let plant = &self.plant;
        let poses = plant.poses();
        let completed = ending == Ending::Completed && self.finished_at.is_some();
        let stop_reason = match ending {
            Ending::Completed => None,
            Ending::TimeLimit => Some(format!("time limit {} s reached", irr.time_limit_s)),
            Ending::Interrupted => Some("interrupted by a signal".to_string()),
        };
        let report = IrrigatorReport {
            info: IrrigatorRunInfo {
                variant: crate::scenario::IrrigatorVariant::parse("field.law", &cfg.law)
                    .unwrap_or(crate::scenario::IrrigatorVariant::Paper),
                speed_mps: irr.speed_mps,
                distance_m: irr.distance_m,
                travelled_m: plant.main.x,
                sim_time_s,
                armed_at_s: self.moving_since.unwrap_or(sim_time_s),
                completed,
                stop_reason: stop_reason.clone(),
                stop_time_s: stop_reason.as_ref().map(|_| sim_time_s),
                stopped_at_x_m: stop_reason.as_ref().map(|_| plant.main.x),
                final_x_m: poses.iter().map(|p| p.x).collect(),
                // the drives all at 0 Hz after the course (None: a signal or the time limit
                // ended the run first)
                standstill_s: self.standstill_at,
                final_sync_m: poses[1..].iter().map(|p| p.x - poses[0].x).collect(),
                after_stop_max_sync_m: 0.0,
                safe_stop: irr.safe_stop,
            },
            lateral: self.lateral,
            heading: self.heading,
            sync: self.sync,
        };
        FieldOutcome {
            title: format!("{} (field mode, K = {k_scale})", cfg.scenario.name),
            ending,
            report,
            summary: self.summary,
            series: self.series,
        }
    }
}

/// One emulated receiver per configured tower, each behind its endpoint and sensor link.
fn open_towers(
    cfg: &FieldConfig,
    irr: &IrrigatorScenario,
    run_dir: &Path,
    seed: u64,
) -> Result<Vec<RtkTower>, FieldError> {
    let mut towers = Vec::new();
    for spec in &cfg.rtk {
        let i = spec.tower;
        let endpoint = open_endpoint(run_dir, &format!("rtk{i}"), &spec.endpoint)?;
        let rx = RtkReceiver::new(
            cfg.rtk_period_s.unwrap_or(irr.rtk.period_s),
            irr.rtk.position_sigma_m,
            irr.rtk.float_sigma_m,
            irr.rtk.heading_sigma_rad,
            irr.outages
                .iter()
                .filter(|o| o.tower == i)
                .copied()
                .collect(),
            Stream::new(seed, stream::RTK + i as u64),
        );
        let emu = RtkEmulator::new(EmulatorConfig {
            outputs: spec.outputs,
            talker: spec.talker,
            heading_log: spec.heading_log,
            attitude_sentence: spec.attitude_sentence,
            baseline_m: irr.antenna_baseline_m,
            ..EmulatorConfig::default()
        });
        let (lo, hi) = cfg
            .sensor_delay_s
            .unwrap_or((irr.link.sensor_min_s, irr.link.sensor_max_s));
        let link = Link::new(lo, hi, Stream::new(seed, stream::SENSOR_LINK + i as u64));
        towers.push(RtkTower::new(
            i,
            endpoint,
            rx,
            emu,
            link,
            cfg.sensor_link_delay,
        ));
    }

    Ok(towers)
}

/// The emulated VFD bus, if the field has one.
fn open_vfd(
    cfg: &FieldConfig,
    irr: &IrrigatorScenario,
    run_dir: &Path,
) -> Result<Option<VfdBus>, FieldError> {
    Ok(match &cfg.vfd {
        None => None,
        Some(v) => {
            let endpoint = open_endpoint(run_dir, "vfd", &v.endpoint)?;
            let to_max = v.map.max_hz as f64 / irr.drive.base_hz;
            let params = v
                .drives
                .iter()
                .map(|&(_, slave)| VfdParams {
                    slave,
                    map: v.map,
                    accel_s: (irr.drive.accel_s * to_max) as f32,
                    decel_s: (irr.drive.decel_s * to_max) as f32,
                    quick_s: irr.drive.quick_s.map(|q| (q * to_max) as f32),
                })
                .collect();
            // Stream framing (length + CRC): the bus runs on machine time, in which the
            // wall-clock gaps a 3.5-character silence is made of mean nothing.
            let mut bus = VfdSlave::new(params, None);
            if let (Some(t), Some(reg)) = (v.comm_loss_timeout_s, v.map.comm_timeout_reg) {
                // Preset the drives' own comm-loss parameter, as set on the keypad.
                let value = (t / v.map.comm_timeout_lsb_s as f64).round() as u16;
                let mut frame = [0u8; MAX_FRAME];
                let mut scratch = Vec::new();
                for &(_, slave) in &v.drives {
                    let req = Request::WriteSingle {
                        slave,
                        addr: reg,
                        value,
                    };
                    if let Ok(n) = req.encode(&mut frame) {
                        bus.on_bytes(&frame[..n], 0, &mut scratch);
                    }
                }
                bus.stats = Default::default();
            }
            Some((endpoint, bus, v.drives.clone()))
        }
    })
}

fn row(
    t: f64,
    poses: &[TowerPose],
    plant: &IrrigatorPlant,
    bus: Option<(&VfdSlave, &Vec<(usize, u8)>)>,
) -> TimeRow {
    let mut cmd_hz = vec![0.0; plant.vfd.len()];
    if let Some((b, drives)) = bus {
        for &(drive, slave) in drives {
            if let Some(d) = b.drive(slave)
                && d.is_running()
            {
                cmd_hz[drive] = f64::from(d.setpoint_hz());
            }
        }
    }
    TimeRow {
        t,
        x: poses.iter().map(|p| p.x).collect(),
        y: poses.iter().map(|p| p.y).collect(),
        e_l: poses[0].y,
        e_theta: wrap_pi(poses[0].heading),
        e_s: poses[1..].iter().map(|p| p.x - poses[0].x).collect(),
        cmd_hz,
        out_hz: plant.vfd.iter().map(|v| v.out_hz).collect(),
    }
}
