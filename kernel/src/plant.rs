//! The kernel's machine adapter: RTK samples (WGS-84, CLOCK_MONOTONIC stamps) in,
//! rt-core machine controllers stepped in SI machine time, IPC command messages out.
//!
//! Irrigator: positions go into the navigation frame of path A-B (X along AB, Y left),
//! headings into e_θ; `rt_core::machine::IrrigatorController` gives the wheel speeds
//! and VFD frequencies. Sprayer: positions go into the ENU frame at row start A (the
//! route frame), the antenna is taken as the chassis centre; `SprayerController` gives
//! four wheel angles/speeds and the pump.
//!
//! Both controllers latch every stop until [`Plant::rearm`], which the kernel calls
//! only on a new `Armed` safety epoch: the kernel never resumes on its own.

use fieldctl_ipc::msg::{
    Direction, DriveCommand, DriveSetpoint, KernelStatus, MAX_WHEELS, RtkSample, SteeringCommand,
    SteeringStatus, StopReason, TowerStatus, WheelSetpoint,
};

use rt_core::control::{StepError, TowerFault};
use rt_core::geodesy::{EnuFrame, GeoError, Lla, NavFrame, enu_heading_from_true_deg};
use rt_core::job::{JobFault, JobState, StopCause};
use rt_core::machine::improved::ImprovedFault;
use rt_core::machine::setup::{self, LawChoice, LawSpec};
use rt_core::machine::{
    IrrigatorController, IrrigatorInput, IrrigatorLaw, IrrigatorOutput, SprayerController,
    SprayerInput, SprayerLawKind, SprayerOutput, SprayerParams, StopReason as MStop, TowerSample,
};

use crate::config::{
    IrrigatorConfig, IrrigatorLawKind, MachineConfig, SprayerConfig, SprayerLaw, fix_meets,
};

/// Detail codes of `StopReason::StaleSample` for inputs that are not towers.
pub use fieldctl_ipc::stop_detail as detail;

/// IPC wheel `i` (`SteeringCommand` / `SteeringStatus` order FL, FR, RL, RR) is
/// rt-core wheel `IPC_TO_MACHINE[i]` (`kinematics` order LF, LR, RR, RF).
pub const IPC_TO_MACHINE: [usize; 4] = [
    rt_core::kinematics::LF,
    rt_core::kinematics::RF,
    rt_core::kinematics::LR,
    rt_core::kinematics::RR,
];

/// Measured steering angles of a `SteeringStatus` in rt-core wheel order, rad.
pub fn machine_angles(st: &SteeringStatus) -> [f64; 4] {
    let mut a = [0.0; 4];
    for (ipc_i, &m_i) in IPC_TO_MACHINE.iter().enumerate() {
        a[m_i] = f64::from(st.wheels[ipc_i].angle_rad);
    }
    a
}

/// A machine controller could not be built.
#[derive(Debug, thiserror::Error)]
pub enum PlantError {
    #[error("machine controller: {0}")]
    Config(#[from] rt_core::machine::ConfigError),
    #[error("geodesy: {0}")]
    Geo(#[from] GeoError),
    #[error("route: {0}")]
    Route(#[from] rt_core::route::RouteError),
}

/// The inputs of one step.
#[derive(Debug, Clone, Copy)]
pub struct StepInput<'a> {
    /// Newest sample per tower (index = tower id).
    pub towers: &'a [Option<RtkSample>],
    /// Now, CLOCK_MONOTONIC ns.
    pub now_ns: u64,
    /// Time scale K (machine seconds per wall second).
    pub time_scale: f64,
    /// Fresh steering feedback (sprayer).
    pub steering: Option<&'a SteeringStatus>,
}

/// Why a step's output is a stop, in the IPC vocabulary.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Hold {
    pub reason: StopReason,
    pub detail: u32,
}

fn map_step_error(e: &StepError) -> Hold {
    match e {
        StepError::HeadingErrorTooLarge { .. } => Hold {
            reason: StopReason::TrackLimit,
            detail: 0,
        },
        StepError::InvalidTower { index, reason } => tower_hold(*index, *reason),
        _ => Hold {
            reason: StopReason::Other,
            detail: 0,
        },
    }
}

fn tower_hold(index: usize, fault: TowerFault) -> Hold {
    Hold {
        reason: match fault {
            TowerFault::Invalid => StopReason::FixLost,
            TowerFault::Stale => StopReason::StaleSample,
        },
        detail: index as u32,
    }
}

fn map_irrigator_stop(s: &MStop, external: Hold) -> Hold {
    match s {
        MStop::NotArmed => Hold {
            reason: StopReason::NotArmed,
            detail: 0,
        },
        MStop::SafeStop => external,
        MStop::Tower { index, fault } => tower_hold(*index, *fault),
        MStop::Step(e) => map_step_error(e),
        MStop::SyncLimit { index, .. } | MStop::StandstillSync { index, .. } => Hold {
            reason: StopReason::SyncLimit,
            detail: *index as u32,
        },
        MStop::Supervision(f) => match f {
            ImprovedFault::Tower { index, reason } => tower_hold(*index, *reason),
            ImprovedFault::SyncLimit { index, .. } => Hold {
                reason: StopReason::SyncLimit,
                detail: *index as u32,
            },
            ImprovedFault::DriveStuck { drive } => Hold {
                reason: StopReason::DriveFault,
                detail: (*drive as u32) << 16,
            },
            ImprovedFault::ModelMismatch { index, .. } => Hold {
                reason: StopReason::Other,
                detail: *index as u32,
            },
            ImprovedFault::Path(e) => map_step_error(e),
        },
    }
}

/// Machine time of a sample in seconds (receiver time).
fn receiver_s(s: &RtkSample) -> f64 {
    s.receiver_time_ms as f64 / 1000.0
}

/// Sample age in machine seconds, from its measurement epoch (infinite if the sample
/// carries none).
fn age_s(now_ns: u64, s: &RtkSample, k: f64) -> f64 {
    s.epoch_ns().map_or(f64::INFINITY, |e| {
        now_ns.saturating_sub(e) as f64 * 1e-9 * k
    })
}

/// Irrigator adapter.
pub struct Irrigator {
    cfg: IrrigatorConfig,
    enu: EnuFrame,
    nav: NavFrame,
    ctl: IrrigatorController<Box<dyn IrrigatorLaw>>,
    out: IrrigatorOutput,
    external: Hold,
    min_fix: fieldctl_ipc::msg::FixQuality,
    /// The main tower reached `end_x_m` (cleared by a re-arm).
    done: bool,
    /// Main tower x along A->B, m (NaN until known).
    main_x: f64,
    /// (receiver time s, x m) of the main tower, one per second, for the speed: over
    /// 10 s the RTK noise (2 cm) is under 0.2 m/min of a 1.5 m/min machine.
    track: [(f64, f64); SPEED_WINDOW],
    track_head: usize,
    /// Main tower speed along A->B, m/s (NaN until 10 s of track).
    speed: f64,
}

const SPEED_WINDOW: usize = 11;

/// Sprayer adapter.
pub struct Sprayer {
    cfg: SprayerConfig,
    enu: EnuFrame,
    ctl: SprayerController,
    out: Option<SprayerOutput>,
    external: Hold,
    held: bool,
}

/// One of the two machines.
pub enum Plant {
    Irrigator(Box<Irrigator>),
    Sprayer(Box<Sprayer>),
}

impl Plant {
    /// Build the controller of the configured machine. `max_age_s` is the RTK staleness
    /// limit in machine seconds.
    pub fn new(m: &MachineConfig, max_age_s: f64) -> Result<Self, PlantError> {
        match m {
            MachineConfig::Irrigator(c) => {
                let (enu, nav) = NavFrame::from_lla(c.path_a, c.path_b)?;
                let drives: std::vec::Vec<_> = c.drives.iter().map(|d| d.map).collect();
                let choice = match c.law {
                    IrrigatorLawKind::Paper => LawChoice::Paper,
                    IrrigatorLawKind::Improved {
                        ramp_up_hz_per_s,
                        ramp_down_hz_per_s,
                    } => LawChoice::Improved {
                        ramp_up_hz_per_s,
                        ramp_down_hz_per_s,
                        // the law's estimated-sync stop stays at its reference value
                        estimated_sync_stop_m: None,
                    },
                };
                // Each drive's own map (config `gear` / `table` / `max_hz`); the
                // improved law takes one curve for all (config refuses others), the
                // lowest max_hz enters through the speed limit below.
                let law = setup::irrigator_law(&LawSpec {
                    n_sub: c.sub_towers,
                    path: c.path,
                    cascade: c.cascade,
                    max_sample_age_s: max_age_s,
                    drives: &drives,
                    choice,
                })?;
                // Plan with the drives' limits: the set speed never asks a tower for
                // more than its map's top speed less the correction headroom.
                let maps = c
                    .drives
                    .iter()
                    .map(|d| rt_core::drive::DriveMap::new(d.map))
                    .collect::<Result<std::vec::Vec<_>, _>>()
                    .map_err(|e| PlantError::Config(e.into()))?;
                let limit = rt_core::drive::plan_speed_limit(&maps, rt_core::drive::PLAN_HEADROOM);
                // The prediction maps speed to frequency through the configured curve
                // (sub-tower 1's, as the improved law).
                let ctl = setup::irrigator_controller(
                    law.boxed(),
                    c.max_sync_m,
                    limit,
                    c.standstill_model(2),
                )
                .map_err(|e| PlantError::Config(rt_core::machine::ConfigError::Param(e)))?;
                let out = IrrigatorOutput::stopped(c.sub_towers, MStop::NotArmed);
                Ok(Plant::Irrigator(Box::new(Irrigator {
                    cfg: c.clone(),
                    enu,
                    nav,
                    ctl,
                    out,
                    external: Hold {
                        reason: StopReason::NotArmed,
                        detail: 0,
                    },
                    min_fix: c.min_fix,
                    done: false,
                    main_x: f64::NAN,
                    track: [(f64::NAN, f64::NAN); SPEED_WINDOW],
                    track_head: 0,
                    speed: f64::NAN,
                })))
            }
            MachineConfig::Sprayer(c) => {
                // Every route the planner makes: shape, edges, lead-in (config).
                let (enu, route) = c.route()?;
                let mut p = SprayerParams::paper(match c.law {
                    SprayerLaw::Pid => SprayerLawKind::Pid,
                    SprayerLaw::Neuron => SprayerLawKind::Neuron,
                });
                p.row_speed = c.row_speed_mps;
                p.max_sample_age = max_age_s;
                p.steer_rate = c.steer_rate_rad_s;
                p.antenna_offset = c.antenna_offset_m;
                let mut ctl = SprayerController::new(p, route)?;
                ctl.safe_stop();
                Ok(Plant::Sprayer(Box::new(Sprayer {
                    cfg: c.clone(),
                    enu,
                    ctl,
                    out: None,
                    external: Hold {
                        reason: StopReason::NotArmed,
                        detail: 0,
                    },
                    held: true,
                })))
            }
        }
    }

    /// Machine code of `KernelStatus::machine`.
    pub fn machine_code(&self) -> u8 {
        match self {
            Plant::Irrigator(_) => 0,
            Plant::Sprayer(_) => 1,
        }
    }

    /// Clear every latch and reset the laws (new arming epoch).
    pub fn rearm(&mut self) {
        match self {
            Plant::Irrigator(p) => {
                p.ctl.rearm();
                p.done = false;
            }
            Plant::Sprayer(p) => {
                p.ctl.rearm();
                p.held = false;
            }
        }
    }

    /// Latch a stop decided outside the controller (stale input, safe stop).
    pub fn hold(&mut self, why: Hold) {
        match self {
            Plant::Irrigator(p) => {
                p.external = why;
                p.ctl.stop(MStop::SafeStop);
                p.out = IrrigatorOutput::stopped(p.cfg.sub_towers, MStop::SafeStop);
            }
            Plant::Sprayer(p) => {
                p.external = why;
                p.ctl.safe_stop();
                p.held = true;
            }
        }
    }

    /// Step the controller on the current samples with `dt` machine seconds. Returns
    /// `None` when the output drives, or why it is a stop.
    pub fn step(&mut self, inp: &StepInput<'_>, dt: f64) -> Option<Hold> {
        match self {
            Plant::Irrigator(p) => p.step(inp, dt),
            Plant::Sprayer(p) => p.step(inp, dt),
        }
    }

    /// Fill the drive command of `bus` (irrigator; no-op for the sprayer).
    pub fn fill_drive(&self, bus: &str, source_ns: u64, cmd: &mut DriveCommand) {
        let Plant::Irrigator(p) = self else {
            return;
        };
        let stopped = p.out.stop.is_some();
        let mut n = 0;
        for slot in p.cfg.drives.iter().filter(|d| d.bus == bus) {
            let id = slot.id as usize;
            let d = match id {
                0 => Some(&p.out.main_left),
                1 => Some(&p.out.main_right),
                i => p.out.sub.get(i - 2),
            };
            cmd.drives[n] = match d {
                Some(d) if !stopped && d.freq.hz > 0.0 => DriveSetpoint {
                    source_mono_ns: source_ns,
                    // The drive (and its bridge) refuse more than their maximum; a
                    // clamped setpoint keeps a catching-up tower moving instead.
                    freq_hz: d.freq.hz.min(slot.max_hz) as f32,
                    drive_id: slot.id,
                    slave_addr: slot.slave,
                    direction: if d.freq.reverse {
                        Direction::Reverse.code()
                    } else {
                        Direction::Forward.code()
                    },
                    run: 1,
                },
                _ => DriveSetpoint::stop(slot.id, slot.slave, source_ns),
            };
            n += 1;
        }
        cmd.count = n as u8;
    }

    /// Fill the steering command (sprayer; all wheels held for the irrigator).
    pub fn fill_steer(&self, cmd: &mut SteeringCommand) {
        cmd.wheels = [WheelSetpoint::HOLD; MAX_WHEELS];
        let Plant::Sprayer(p) = self else {
            return;
        };
        let Some(out) = p.out.as_ref() else {
            return;
        };
        for (ipc_i, &m_i) in IPC_TO_MACHINE.iter().enumerate() {
            let w = out.wheels[m_i];
            let moving = !p.held && out.job.state != JobState::Stop;
            cmd.wheels[ipc_i] = WheelSetpoint {
                angle_rad: w.angle as f32,
                speed_mps: if moving { w.speed as f32 } else { 0.0 },
                hold: u8::from(!moving),
                _reserved: [0; 7],
            };
        }
    }

    /// Pump on?
    pub fn pump_on(&self) -> bool {
        match self {
            // The irrigator's water pump runs while the machine travels.
            Plant::Irrigator(p) => p.out.stop.is_none() && !p.out.all_stopped(),
            Plant::Sprayer(p) => !p.held && p.out.as_ref().is_some_and(|o| o.pump),
        }
    }

    /// Job state code for `KernelStatus::job_state` (sprayer FSM; 0 for the irrigator).
    pub fn job_state(&self) -> u8 {
        match self {
            Plant::Irrigator(_) => 0,
            Plant::Sprayer(p) => match p.ctl.state() {
                JobState::Start => 0,
                JobState::S1 => 1,
                JobState::S2 => 2,
                JobState::S3 => 3,
                JobState::Stop => 4,
            },
        }
    }

    /// The job is finished: the route (sprayer), the run's end along A->B (irrigator).
    pub fn done(&self) -> bool {
        match self {
            Plant::Irrigator(p) => p.done,
            Plant::Sprayer(p) => p.ctl.cause() == Some(StopCause::Done),
        }
    }

    /// Per-tower errors and commanded speeds into the status.
    pub fn fill_status(&self, st: &mut KernelStatus) {
        match self {
            Plant::Irrigator(p) => {
                st.route_done_m = p.main_x as f32;
                st.route_total_m = p.cfg.end_x_m.map_or(f32::NAN, |e| e as f32);
                st.speed_mps = p.speed as f32;
                let o = &p.out;
                let n = p.cfg.sub_towers + 1;
                // A stopped output carries placeholder zeros, not measured errors.
                let known = |v: f64| if o.stop.is_some() { f32::NAN } else { v as f32 };
                for i in 0..n.min(st.towers.len()) {
                    let t = &mut st.towers[i];
                    if i == 0 {
                        t.lateral_error_m = known(o.errors.e_l);
                        t.heading_error_rad = known(o.errors.e_theta);
                        t.sync_error_m = f32::NAN;
                        t.stop_sync_mm = fieldctl_ipc::msg::STOP_SYNC_UNKNOWN;
                        t.cmd_speed_mps = (0.5 * (o.main_left.speed + o.main_right.speed)) as f32;
                    } else {
                        t.lateral_error_m = f32::NAN;
                        t.heading_error_rad = f32::NAN;
                        t.sync_error_m =
                            known(o.errors.sync.get(i - 1).copied().unwrap_or(f64::NAN));
                        // What the supervisor's field limit watches; the guard does not
                        // step while the controller holds a stop, so none is shown then.
                        t.stop_sync_mm = TowerStatus::encode_stop_sync(
                            p.ctl
                                .standstill()
                                .filter(|_| o.stop.is_none())
                                .and_then(|g| g.predicted(i)),
                        );
                        t.cmd_speed_mps = o.sub.get(i - 1).map_or(0.0, |d| d.speed) as f32;
                    }
                }
            }
            Plant::Sprayer(p) => {
                st.route_done_m = f32::NAN;
                st.route_total_m = f32::NAN;
                st.speed_mps = match &p.out {
                    Some(o) if !p.held => libm::hypot(o.twist.vx, o.twist.vy) as f32,
                    Some(_) => 0.0,
                    None => f32::NAN,
                };
                let t = &mut st.towers[0];
                match &p.out {
                    Some(o) => {
                        t.lateral_error_m = o.errors.cross as f32;
                        t.heading_error_rad = o.errors.heading as f32;
                        t.cmd_speed_mps = if p.held {
                            0.0
                        } else {
                            libm::hypot(o.twist.vx, o.twist.vy) as f32
                        };
                    }
                    None => {
                        t.lateral_error_m = f32::NAN;
                        t.heading_error_rad = f32::NAN;
                        t.cmd_speed_mps = 0.0;
                    }
                }
                t.sync_error_m = f32::NAN;
                t.stop_sync_mm = fieldctl_ipc::msg::STOP_SYNC_UNKNOWN;
            }
        }
    }

    /// The IPC stop reason of the controller's current (latched) stop, if any.
    pub fn stop_reason(&self) -> Option<Hold> {
        match self {
            Plant::Irrigator(p) => p.ctl.latched().map(|s| map_irrigator_stop(&s, p.external)),
            Plant::Sprayer(p) => p.stop_reason(),
        }
    }
}

impl Irrigator {
    fn tower(&self, s: &RtkSample, index: usize, now_ns: u64, k: f64) -> TowerSample {
        let age = age_s(now_ns, s, k);
        let fix_ok = fix_meets(s.fix_quality, self.min_fix);
        let pos = Lla::from_deg(s.lat_deg, s.lon_deg, s.height_m)
            .map(|l| self.nav.to_nav(&self.enu.enu_from_lla(&l)));
        // Only the main tower's heading enters the laws (eq 14); sub-towers use x_i.
        let heading = if index == 0 {
            if s.heading_valid == 1 {
                self.nav.nav_heading_error(s.heading_deg).ok()
            } else {
                None
            }
        } else {
            Some(0.0)
        };
        match (fix_ok, pos, heading) {
            (true, Ok((x, y)), Some(h)) => TowerSample {
                x,
                y,
                heading_error: h,
                valid: true,
                age,
            },
            _ => TowerSample {
                x: f64::NAN,
                y: f64::NAN,
                heading_error: f64::NAN,
                valid: false,
                age,
            },
        }
    }

    fn step(&mut self, inp: &StepInput<'_>, dt: f64) -> Option<Hold> {
        let n = self.cfg.sub_towers + 1;
        let mut input = IrrigatorInput {
            time: 0.0,
            v_s: self.cfg.set_speed_mps,
            towers: heapless::Vec::new(),
        };
        for i in 0..n {
            let t = match inp.towers.get(i).copied().flatten() {
                Some(s) => {
                    if i == 0 {
                        input.time = receiver_s(&s);
                    }
                    self.tower(&s, i, inp.now_ns, inp.time_scale)
                }
                None => TowerSample {
                    valid: false,
                    age: f64::INFINITY,
                    ..Default::default()
                },
            };
            let _ = input.towers.push(t);
        }
        let main = input.towers.first().copied().unwrap_or_default();
        if main.valid && main.x.is_finite() {
            self.main_x = main.x;
            let (last_t, _) = self.track[self.track_head];
            if last_t.is_nan() || input.time - last_t >= 1.0 {
                self.track_head = (self.track_head + 1) % SPEED_WINDOW;
                self.track[self.track_head] = (input.time, main.x);
                let (t_old, x_old) = self.track[(self.track_head + 1) % SPEED_WINDOW];
                let span = input.time - t_old;
                // a time jump (re-arm after a long stop) restarts the window
                if span.is_finite() && span >= 2.0 && span < 3.0 * SPEED_WINDOW as f64 {
                    self.speed = (main.x - x_old) / span;
                }
            }
        }
        if let Some(end) = self.cfg.end_x_m
            && main.valid
            && (main.x - end) * self.cfg.set_speed_mps.signum() >= 0.0
        {
            // A finished run stops like a safe stop, latched, but names the job as done.
            self.done = true;
            self.external = Hold {
                reason: StopReason::JobDone,
                detail: 0,
            };
            self.ctl.stop(MStop::SafeStop);
            self.out = IrrigatorOutput::stopped(self.cfg.sub_towers, MStop::SafeStop);
            return Some(self.external);
        }
        self.out = self.ctl.step(&input, dt);
        self.out
            .stop
            .as_ref()
            .map(|s| map_irrigator_stop(s, self.external))
    }
}

impl Sprayer {
    fn stop_reason(&self) -> Option<Hold> {
        if self.ctl.state() != JobState::Stop {
            return None;
        }
        Some(match self.ctl.cause() {
            Some(StopCause::Done) => Hold {
                reason: StopReason::JobDone,
                detail: 0,
            },
            Some(StopCause::Fault(JobFault::SafeStop)) | None => self.external,
            Some(StopCause::Halted) => Hold {
                reason: StopReason::Operator,
                detail: 0,
            },
            Some(StopCause::Fault(JobFault::PositionLost)) => Hold {
                reason: StopReason::FixLost,
                detail: 0,
            },
            Some(StopCause::Fault(JobFault::OffRoute)) => Hold {
                reason: StopReason::TrackLimit,
                detail: 0,
            },
            Some(StopCause::Fault(_)) => Hold {
                reason: StopReason::Other,
                detail: 0,
            },
        })
    }

    fn step(&mut self, inp: &StepInput<'_>, dt: f64) -> Option<Hold> {
        let s = inp.towers.first().copied().flatten();
        let (pose, valid, age) = match s {
            Some(s) => {
                let age = age_s(inp.now_ns, &s, inp.time_scale);
                let fix_ok = fix_meets(s.fix_quality, self.cfg.min_fix) && s.heading_valid == 1;
                let pos = Lla::from_deg(s.lat_deg, s.lon_deg, s.height_m)
                    .map(|l| self.enu.enu_from_lla(&l));
                let th = enu_heading_from_true_deg(s.heading_deg);
                match (fix_ok, pos, th) {
                    (true, Ok(p), Ok(th)) => (
                        rt_core::kinematics::Pose {
                            x: p.e,
                            y: p.n,
                            theta: th,
                        },
                        true,
                        age,
                    ),
                    _ => (rt_core::kinematics::Pose::default(), false, age),
                }
            }
            None => (rt_core::kinematics::Pose::default(), false, 1e9),
        };
        let steer_angles = inp.steering.map(machine_angles);
        let out = self.ctl.step(
            &SprayerInput {
                pose,
                valid,
                age,
                run: !self.held,
                fault: None,
                steer_angles,
            },
            dt,
        );
        self.out = Some(out);
        if out.job.state == JobState::Stop {
            return self.stop_reason();
        }
        None
    }
}

/// Default status entry for a tower.
pub fn tower_status_default() -> TowerStatus {
    TowerStatus {
        lateral_error_m: f32::NAN,
        heading_error_rad: f32::NAN,
        sync_error_m: f32::NAN,
        stop_sync_mm: fieldctl_ipc::msg::STOP_SYNC_UNKNOWN,
        ..Default::default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rt_core::kinematics::{FourWs, FourWsParams};

    /// IPC order FL, FR, RL, RR as (front?, left?) of the body frame (x forward, y left).
    const IPC_CORNERS: [(bool, bool); 4] =
        [(true, true), (true, false), (false, true), (false, false)];

    #[test]
    fn ipc_wheels_map_onto_the_chassis_corners_they_name() {
        let r = FourWs::new(FourWsParams::reference())
            .unwrap()
            .wheel_positions();
        let mut seen = [false; 4];
        for (ipc_i, &(front, left)) in IPC_CORNERS.iter().enumerate() {
            let (x, y) = r[IPC_TO_MACHINE[ipc_i]];
            assert_eq!((x > 0.0, y > 0.0), (front, left), "IPC wheel {ipc_i}");
            seen[IPC_TO_MACHINE[ipc_i]] = true;
        }
        assert!(seen.iter().all(|&s| s), "a permutation");
    }

    #[test]
    fn feedback_is_read_back_through_the_same_map() {
        let mut st = SteeringStatus::default();
        for (i, w) in st.wheels.iter_mut().enumerate() {
            w.angle_rad = 0.1 * (i + 1) as f32;
        }
        let a = machine_angles(&st);
        for (ipc_i, &m_i) in IPC_TO_MACHINE.iter().enumerate() {
            assert_eq!(a[m_i], f64::from(st.wheels[ipc_i].angle_rad));
        }
        // FL is rt-core's LF, FR its RF.
        assert!((a[rt_core::kinematics::LF] - 0.1).abs() < 1e-6);
        assert!((a[rt_core::kinematics::RF] - 0.2).abs() < 1e-6);
    }
}
