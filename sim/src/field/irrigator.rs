//! The irrigator field: `crate::irrigator::IrrigatorPlant` between the emulated RTK
//! receivers (one per tower) and the emulated VFD bus, in scaled wall time.
//!
//! Drive ids as in `docs/ipc.md`: 0/1 main tower left/right, `1 + i` sub-tower i. The
//! plant's own ramp is disabled (zero ramp time): the ramp lives in the emulated drives,
//! and the plant integrates the drives' actual output frequency.

use super::config::{FieldConfig, RtkSpec};
use super::endpoint::Endpoint;
use super::{
    Ending, FieldClock, FieldError, RunOptions, RunSetup, StepPacer, open_endpoint, outage_end,
    prepare_run, write_atomic,
};
use crate::irrigator::{IrrigatorPlant, IrrigatorRunInfo, TowerPose};
use crate::models::{Link, RtkFix, RtkReceiver, Stream, stream};
use crate::report::{IrrigatorReport, Stats, TimeRow};
use crate::scenario::{DriveRamp, FixKind, IrrigatorScenario, Machine};
use fieldctl_codecs::gnss::FixQuality;
use fieldctl_codecs::modbus::{MAX_FRAME, Request};
use fieldctl_emulators::fieldbus::{VfdParams, VfdSlave};
use fieldctl_emulators::gnss::{EmulatorConfig, MAX_EPOCH_BYTES, RtkEmulator, Truth};
use rt_core::geodesy::{Enu, EnuFrame, NavFrame, true_deg_from_enu_heading, wrap_pi};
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

struct Tower {
    spec: RtkSpec,
    endpoint: Endpoint,
    rx: RtkReceiver,
    emu: RtkEmulator,
    link: Link<Vec<u8>>,
    delay: bool,
    last_nofix_t: f64,
    epochs: u64,
}

/// Run the irrigator field until the experiment ends. The ready file exists while the
/// endpoints do.
pub fn run(cfg: &FieldConfig, opts: &mut RunOptions) -> Result<FieldOutcome, FieldError> {
    let Machine::Irrigator(irr) = &cfg.scenario.machine else {
        return Err(FieldError::WrongMachine {
            expected: "irrigator",
        });
    };
    let seed = cfg.scenario.seed;
    let RunSetup {
        k_scale,
        run_dir,
        ready_path,
        clock_path,
    } = prepare_run(cfg, opts)?;

    let (enu, nav) =
        NavFrame::from_lla(cfg.site_a, cfg.site_b).map_err(|e| FieldError::Geo(e.to_string()))?;

    // The ramp lives in the emulated drives; the plant takes their output as is.
    let mut plant_sc: IrrigatorScenario = irr.clone();
    plant_sc.drive = DriveRamp {
        accel_s: 0.0,
        decel_s: 0.0,
        base_hz: irr.drive.base_hz,
        quick_s: None,
    };
    let mut plant = IrrigatorPlant::new(&plant_sc, seed);
    let n_towers = irr.sub_towers + 1;

    let mut towers = open_towers(cfg, irr, &run_dir, seed)?;
    let mut vfd = open_vfd(cfg, irr, &run_dir)?;

    // Every endpoint exists: announce them.
    let mut ready = String::new();
    for t in &towers {
        let _ = writeln!(ready, "{}", t.endpoint.describe());
    }
    if let Some((ep, _, _)) = &vfd {
        let _ = writeln!(ready, "{}", ep.describe());
    }
    // The clock file first: a bridge started on the ready file reads it at once.
    let clock = FieldClock::start(cfg, k_scale, &clock_path)?;
    write_atomic(&ready_path, &ready)?;
    if opts.progress {
        eprint!("fieldsim: ready ({}):\n{ready}", ready_path.display());
    }

    let dt = cfg.plant_dt_s;
    let dt_us = (dt * 1e6).round() as u64;
    let stats_every = ((irr.control_period_s / dt).round() as u64).max(1);
    let series_every = ((0.5 / dt).round() as u64).max(1);
    let mut lateral = Stats::default();
    let mut heading = Stats::default();
    let mut sync = vec![Stats::default(); irr.sub_towers];
    let mut series = Vec::new();
    let mut summary = FieldSummary {
        time_scale: k_scale,
        plant_dt_s: dt,
        ..FieldSummary::default()
    };
    let mut moving_since: Option<f64> = None;
    let mut finished_at: Option<f64> = None;
    let mut standstill_at: Option<f64> = None;
    let mut ending = Ending::Completed;
    let mut input = Vec::with_capacity(4096);
    let mut output = Vec::with_capacity(4096);
    let mut fds = Vec::new();
    let mut epoch_buf = vec![0u8; MAX_EPOCH_BYTES];
    let mut next_progress = Instant::now() + Duration::from_secs(10);

    let start = clock.start;
    let mut pacer = StepPacer::new(start, dt, k_scale);
    let mut k: u64 = 0;
    loop {
        // Serve the wires until this step is due.
        let served = pacer.serve_until_due(&mut fds, |now_us, fds| {
            if let Some((ep, bus, _)) = &mut vfd {
                input.clear();
                ep.service(&mut input);
                if !input.is_empty() {
                    output.clear();
                    bus.on_bytes(&input, now_us, &mut output);
                    ep.send(&output);
                }
                ep.fds(fds);
            }
            for t in &mut towers {
                // Commands to the receiver (none are modelled) are read and dropped.
                input.clear();
                t.endpoint.service(&mut input);
                t.endpoint.fds(fds);
            }
            if let Some(tick) = opts.tick.as_mut() {
                tick();
            }
        });
        if !served {
            ending = Ending::Interrupted;
            break;
        }

        pacer.advance();
        k += 1;
        let t = k as f64 * dt;
        if let Some((_, bus, drives)) = &mut vfd {
            bus.step(k * dt_us);
            for &(drive, slave) in drives.iter() {
                plant.vfd[drive].cmd_hz = f64::from(bus.output_hz(slave).unwrap_or(0.0));
                let code = bus.drive(slave).map_or(0, |d| d.fault_code());
                let known = summary.drive_faults.iter().rev().find(|f| f.0 == slave);
                if code != 0 && known.is_none_or(|f| f.1 != code) {
                    summary.drive_faults.push((slave, code, t));
                    if opts.progress {
                        eprintln!(
                            "fieldsim: drive at slave {slave} latched fault {code} at t = {t:.1} s"
                        );
                    }
                }
            }
        }
        plant.step(t, dt);
        let poses = plant.poses();

        for tw in &mut towers {
            let i = tw.spec.tower;
            let p = poses[i];
            let speed = if i == 0 {
                0.5 * (plant.wheel_speed[0] + plant.wheel_speed[1])
            } else {
                plant.wheel_speed[i + 1]
            };
            let fix = match tw.rx.poll(t, p.x, p.y, p.heading) {
                Some(f) => Some(f),
                None if tw.rx.fix_at(t) == FixKind::None
                    && t - tw.last_nofix_t >= tw.rx.period_s - 1e-9 =>
                {
                    tw.last_nofix_t = t;
                    Some(RtkFix {
                        t,
                        x: p.x,
                        y: p.y,
                        heading: p.heading,
                        fix: FixKind::None,
                    })
                }
                None => None,
            };
            if let Some(f) = fix {
                let q = match f.fix {
                    FixKind::Fixed => FixQuality::RtkFixed,
                    FixKind::Float => FixQuality::RtkFloat,
                    FixKind::None => FixQuality::NoFix,
                };
                tw.emu.set_quality(q);
                tw.emu.set_heading_quality(q);
                let truth = truth_of(&enu, &nav, f, speed)?;
                let when = clock.stamp(cfg, i, f.t);
                if let Ok(n) = tw.emu.epoch(&truth, when, &mut epoch_buf) {
                    tw.epochs += 1;
                    let bytes = epoch_buf[..n].to_vec();
                    let held = outage_end(cfg, i, t);
                    if tw.delay || held.is_some() {
                        tw.link.send_not_before(t, bytes, held.unwrap_or(t));
                    } else {
                        tw.endpoint.send(&bytes);
                    }
                }
            }
            while let Some((_, bytes)) = tw.link.recv(t) {
                tw.endpoint.send(&bytes);
            }
        }

        let any_motion = plant.wheel_speed.iter().any(|v| v.abs() > 1e-9);
        if moving_since.is_none() && any_motion {
            moving_since = Some(t);
        }
        // Only while the machine moves: a stop (safe stop, waiting for re-arm) would
        // otherwise freeze its last errors into the statistics.
        let recording = any_motion && finished_at.is_none();
        if recording && k.is_multiple_of(stats_every) {
            lateral.add(poses[0].y);
            heading.add(wrap_pi(poses[0].heading));
            for (i, s) in sync.iter_mut().enumerate() {
                s.add(poses[i + 1].x - poses[0].x);
            }
        }
        if k.is_multiple_of(series_every) {
            series.push(row(t, &poses, &plant, vfd.as_ref().map(|(_, b, d)| (b, d))));
        }
        if finished_at.is_none() && plant.main.x >= irr.distance_m {
            finished_at = Some(t);
            if opts.progress {
                eprintln!(
                    "fieldsim: distance {} m covered at t = {t:.1} s; waiting for the drives to stop",
                    irr.distance_m
                );
            }
        }
        if let Some(tf) = finished_at {
            let still = !any_motion
                && plant.vfd.iter().all(|v| v.out_hz == 0.0)
                && vfd
                    .as_ref()
                    .is_none_or(|(_, b, _)| b.drives().iter().all(|d| d.output_hz() == 0.0));
            if still {
                standstill_at = Some(t);
                break;
            }
            if t - tf > cfg.end_hold_s {
                summary.drives_running_at_end = true;
                break;
            }
        }
        if t > irr.time_limit_s {
            ending = Ending::TimeLimit;
            break;
        }
        if opts.progress && Instant::now() >= next_progress {
            next_progress += Duration::from_secs(10);
            let worst = poses[1..]
                .iter()
                .map(|p| (p.x - poses[0].x).abs())
                .fold(0.0, f64::max);
            eprintln!(
                "fieldsim: t = {t:.0} s, x0 = {:.2} m of {} m, |e_l| = {:.1} cm, max |sync| = {:.1} cm",
                poses[0].x,
                irr.distance_m,
                poses[0].y.abs() * 100.0,
                worst * 100.0
            );
        }
    }
    summary.wall_s = start.elapsed().as_secs_f64();
    summary.late_steps = pacer.late_steps;
    summary.max_lateness_ms = pacer.max_lateness_ms;
    summary.steps = k;
    summary.rtk_epochs = towers.iter().map(|t| (t.spec.tower, t.epochs)).collect();
    summary.bytes_dropped = towers.iter().map(|t| t.endpoint.stats.bytes_dropped).sum();
    if let Some((ep, bus, _)) = &vfd {
        summary.modbus_requests = bus.stats.requests;
        summary.modbus_replies = bus.stats.replies;
        let c = bus.codec_stats();
        summary.modbus_crc_errors = c.crc_errors;
        summary.modbus_noise_bytes = c.noise_bytes;
        summary.bytes_dropped += ep.stats.bytes_dropped;
    }

    let poses = plant.poses();
    let completed = ending == Ending::Completed && finished_at.is_some();
    let sim_time_s = k as f64 * dt;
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
            armed_at_s: moving_since.unwrap_or(sim_time_s),
            completed,
            stop_reason: stop_reason.clone(),
            stop_time_s: stop_reason.as_ref().map(|_| sim_time_s),
            stopped_at_x_m: stop_reason.as_ref().map(|_| plant.main.x),
            final_x_m: poses.iter().map(|p| p.x).collect(),
            // the drives all at 0 Hz after the course (None: a signal or the time limit
            // ended the run first)
            standstill_s: standstill_at,
            final_sync_m: poses[1..].iter().map(|p| p.x - poses[0].x).collect(),
            after_stop_max_sync_m: 0.0,
            safe_stop: irr.safe_stop,
        },
        lateral,
        heading,
        sync,
    };
    let _ = std::fs::remove_file(&ready_path);
    drop(towers);
    drop(vfd);
    let _ = n_towers;
    Ok(FieldOutcome {
        title: format!("{} (field mode, K = {k_scale})", cfg.scenario.name),
        ending,
        report,
        summary,
        series,
    })
}

/// One emulated receiver per configured tower, each behind its endpoint and sensor link.
fn open_towers(
    cfg: &FieldConfig,
    irr: &IrrigatorScenario,
    run_dir: &Path,
    seed: u64,
) -> Result<Vec<Tower>, FieldError> {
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
        towers.push(Tower {
            spec: spec.clone(),
            endpoint,
            rx,
            emu,
            link,
            delay: cfg.sensor_link_delay,
            last_nofix_t: f64::NEG_INFINITY,
            epochs: 0,
        });
    }

    Ok(towers)
}

/// The emulated VFD bus, if the field has one: its endpoint, the drives' slaves, and
/// the (drive id, slave) pairs.
#[allow(clippy::type_complexity)]
fn open_vfd(
    cfg: &FieldConfig,
    irr: &IrrigatorScenario,
    run_dir: &Path,
) -> Result<Option<(Endpoint, VfdSlave, Vec<(usize, u8)>)>, FieldError> {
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

/// The receiver's view of a (noisy) tower pose: WGS-84 position, heading of travel in
/// degrees clockwise from north, velocity along it.
fn truth_of(enu: &EnuFrame, nav: &NavFrame, f: RtkFix, speed: f64) -> Result<Truth, FieldError> {
    let geo = |e: rt_core::geodesy::GeoError| FieldError::Geo(e.to_string());
    let p = nav.from_nav(f.x, f.y);
    let lla = enu.lla_from_enu(&Enu::new(p.e, p.n, 0.0)).map_err(geo)?;
    let h_enu = nav.enu_heading(f.heading).map_err(geo)?;
    let heading_deg = true_deg_from_enu_heading(h_enu).map_err(geo)?;
    Ok(Truth {
        lat_deg: lla.lat_deg(),
        lon_deg: lla.lon_deg(),
        height_m: lla.alt,
        heading_deg,
        pitch_deg: 0.0,
        vel_n_mps: speed * h_enu.sin(),
        vel_e_mps: speed * h_enu.cos(),
        vel_d_mps: 0.0,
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
