//! The irrigator's scenario: raw keys, validated values, and the standstill check.

use super::*;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct RawIrrigator {
    run: RawIrrRun,
    geometry: RawIrrGeometry,
    controller: RawIrrController,
    drive: RawDrive,
    disturbance: RawIrrDisturbance,
    sensor: RawRtk,
    link: RawLink,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawIrrRun {
    distance_m: f64,
    speed_m_per_min: f64,
    plant_dt_s: f64,
    control_rate_hz: f64,
    /// Abort a run that has not covered the distance after this long (simulated time).
    time_limit_s: Option<f64>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawIrrGeometry {
    sub_towers: u64,
    spacing_m: f64,
    track_width_m: f64,
    antenna_baseline_m: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawIrrController {
    variant: String,
    k_l: f64,
    k_theta: f64,
    k_p: f64,
    k_i: f64,
    stale_after_s: f64,
    /// Measured |sync error| that stops the machine, m (any law).
    max_sync_m: f64,
    /// True |sync| that must hold at standstill, m (default 0.30, the field limit).
    #[serde(default)]
    field_limit_m: Option<f64>,
    /// Taken off `field_limit_m` for noise and estimator lag, m (default 0.08).
    #[serde(default)]
    stop_margin_m: Option<f64>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawDrive {
    accel_time_s: f64,
    decel_time_s: f64,
    ramp_base_hz: f64,
    /// The VFD's quick-stop deceleration time `ramp_base_hz` -> 0, s (optional).
    #[serde(default)]
    quick_stop_time_s: Option<f64>,
    /// Every drive's highest run frequency, Hz (default: Table 1's 120 Hz).
    #[serde(default)]
    max_hz: Option<f64>,
    /// Per-drive max_hz overrides.
    #[serde(default)]
    limit: Vec<RawDriveLimit>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawDriveLimit {
    /// Drive id: 0 main left, 1 main right, 1 + i sub-tower i.
    drive: u64,
    max_hz: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawIrrDisturbance {
    slip_walk_sigma: f64,
    slip_walk_tau_s: f64,
    slip_bound: f64,
    main_imbalance: f64,
    initial_offset_m: Vec<f64>,
    #[serde(default)]
    patch: Vec<RawPatch>,
    #[serde(default)]
    stuck: Vec<RawStuck>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawPatch {
    tower: u64,
    from_m: f64,
    to_m: f64,
    speed_factor: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawStuck {
    tower: u64,
    at_s: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawRtk {
    rate_hz: f64,
    position_sigma_m: f64,
    heading_sigma_deg_per_m: f64,
    float_sigma_m: f64,
    #[serde(default)]
    outage: Vec<RawOutage>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawOutage {
    tower: u64,
    from_s: f64,
    to_s: f64,
    fix: String,
}

/// Irrigator control variant.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum IrrigatorVariant {
    /// Seed 000 eq 14-22 with the paper's gains (`rt_core::control` path law + cascade PI).
    Paper,
    /// `rt_core::machine::improved::ImprovedLaw`.
    Improved,
}

impl IrrigatorVariant {
    pub fn parse(key: &str, s: &str) -> Result<Self, ScenarioError> {
        match s {
            "paper" => Ok(Self::Paper),
            "improved" => Ok(Self::Improved),
            _ => Err(invalid(key, format!("`{s}` is not one of paper, improved"))),
        }
    }
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Paper => "paper",
            Self::Improved => "improved",
        }
    }
}

impl fmt::Display for IrrigatorVariant {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct IrrigatorScenario {
    pub distance_m: f64,
    /// Path speed v_s, m/s.
    pub speed_mps: f64,
    pub plant_dt_s: f64,
    pub control_period_s: f64,
    pub time_limit_s: f64,
    pub sub_towers: usize,
    pub spacing_m: f64,
    pub track_width_m: f64,
    pub antenna_baseline_m: f64,
    pub variant: IrrigatorVariant,
    /// Paper-unit gains as written in seed 000 (K_l, K_theta, K_p, K_i; m/min based).
    pub k_l: f64,
    pub k_theta: f64,
    pub k_p: f64,
    pub k_i: f64,
    pub stale_after_s: f64,
    /// Measured |e_s,i| beyond which the controller stops the machine, m.
    pub max_sync_m: f64,
    /// True |sync| that must hold at standstill, m.
    pub field_limit_m: f64,
    /// Taken off the field limit by the standstill prediction, m.
    pub stop_margin_m: f64,
    /// How a safe stop brings the drives down (chosen at validation).
    pub safe_stop: SafeStop,
    pub drive: DriveRamp,
    /// Speed <-> frequency map of each drive (Table 1 to its `max_hz`), drive id order:
    /// 0 main left, 1 main right, 1 + i sub-tower i. The plant and the law use the same.
    pub drive_maps: Vec<rt_core::drive::DriveParams>,
    pub slip: SlipWalk,
    /// Main tower left/right imbalance: right wheels run (1 + m/2), left (1 - m/2).
    pub main_imbalance: f64,
    /// Initial sync offset of each sub-tower (x_i - x_0), m, index 0 = sub-tower 1.
    pub initial_offset_m: Vec<f64>,
    pub patches: Vec<Patch>,
    pub stuck: Vec<Stuck>,
    pub rtk: RtkModel,
    pub outages: Vec<Outage>,
    pub link: LinkModel,
}

impl IrrigatorScenario {
    /// The standstill check of this scenario's stop (validated at load).
    pub fn stop_check(&self) -> StopCheck {
        StopCheck {
            speed_mps: self.speed_mps,
            drive: self.drive,
            field_limit_m: self.field_limit_m,
            stop_margin_m: self.stop_margin_m,
            control_period_s: self.control_period_s,
            rtk_period_s: self.rtk.period_s,
            sensor_max_s: self.link.sensor_max_s,
            command_max_s: self.link.command_max_s,
        }
    }
}

/// Linear output-frequency ramp of a VFD: `ramp_base_hz` is reached from 0 in `accel_s`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriveRamp {
    pub accel_s: f64,
    pub decel_s: f64,
    pub base_hz: f64,
    /// Quick-stop deceleration time `base_hz` -> 0, s, if the VFD offers one.
    pub quick_s: Option<f64>,
}

/// The deceleration every drive is given on a safe stop: the ramp-down
/// (`decel_time_s`) where it meets the field limit at this speed, else the VFD quick
/// stop (`quick_stop_time_s`). The control core's kind, so the simulator and the
/// kernel check a stop the same way.
pub use rt_core::machine::standstill::StopKind as SafeStop;

impl DriveRamp {
    /// Deceleration of a safe stop of this kind, Hz/s.
    pub fn stop_hz_per_s(&self, kind: SafeStop) -> f64 {
        let t = match kind {
            SafeStop::Ramp => self.decel_s,
            SafeStop::Quick => self.quick_s.unwrap_or(self.decel_s),
        };
        self.base_hz / t.max(1e-3)
    }
}

/// A soft patch: the tower's ground speed is multiplied by `speed_factor` while the
/// tower's distance along the path is in [from_m, to_m).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Patch {
    /// 0 = main tower (both sides), 1..=N sub-tower.
    pub tower: usize,
    pub from_m: f64,
    pub to_m: f64,
    pub speed_factor: f64,
}

/// From `at_s` on, the tower's wheels do not turn whatever the drive outputs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stuck {
    pub tower: usize,
    pub at_s: f64,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RtkModel {
    pub period_s: f64,
    /// Per-axis standard deviation of the horizontal position with RTK fixed, m.
    pub position_sigma_m: f64,
    /// Heading standard deviation, rad (the per-metre figure divided by the baseline).
    pub heading_sigma_rad: f64,
    /// Per-axis standard deviation while in RTK float, m.
    pub float_sigma_m: f64,
}

impl RawIrrigator {
    pub(super) fn validate(self) -> Result<IrrigatorScenario, ScenarioError> {
        // Section by section, in this order: the first bad key is the one reported.
        let IrrRun {
            distance_m,
            speed_mpm,
            plant_dt_s,
            control_period_s,
            time_limit_s,
        } = self.run.validate()?;
        let IrrGeometry {
            sub_towers,
            spacing_m,
            track_width_m,
            antenna_baseline_m,
        } = self.geometry.validate()?;
        let c = &self.controller;
        let IrrGains {
            variant,
            k_l,
            k_theta,
            k_p,
            k_i,
            stale_after_s,
            max_sync_m,
        } = c.gains()?;
        let (drive, drive_maps) = self.drive.validate(sub_towers)?;
        let IrrDisturbance {
            slip,
            main_imbalance,
            initial_offset_m,
            patches,
            stuck,
        } = self.disturbance.validate(sub_towers)?;
        let (rtk, outages) = self.sensor.validate(sub_towers, antenna_baseline_m)?;
        let link = self.link.validate("irrigator.link")?;
        let (field_limit_m, stop_margin_m, safe_stop) =
            c.stop_limits(speed_mpm, drive, control_period_s, rtk.period_s, &link)?;

        Ok(IrrigatorScenario {
            distance_m,
            speed_mps: speed_mpm / 60.0,
            plant_dt_s,
            control_period_s,
            time_limit_s,
            sub_towers,
            spacing_m,
            track_width_m,
            antenna_baseline_m,
            variant,
            k_l,
            k_theta,
            k_p,
            k_i,
            stale_after_s,
            max_sync_m,
            field_limit_m,
            stop_margin_m,
            safe_stop,
            drive,
            drive_maps,
            slip,
            main_imbalance,
            initial_offset_m,
            patches,
            stuck,
            rtk,
            outages,
            link,
        })
    }
}

/// `[irrigator.run]`: the speed in m/min as written, periods in s.
struct IrrRun {
    distance_m: f64,
    speed_mpm: f64,
    plant_dt_s: f64,
    control_period_s: f64,
    time_limit_s: f64,
}

impl RawIrrRun {
    fn validate(&self) -> Result<IrrRun, ScenarioError> {
        let run = self;
        let distance_m = range("irrigator.run.distance_m", run.distance_m, 0.1, 10_000.0)?;
        let speed_mpm = range(
            "irrigator.run.speed_m_per_min",
            run.speed_m_per_min,
            0.05,
            3.0,
        )?;
        let plant_dt_s = range("irrigator.run.plant_dt_s", run.plant_dt_s, 0.001, 0.5)?;
        let rate = range(
            "irrigator.run.control_rate_hz",
            run.control_rate_hz,
            0.1,
            200.0,
        )?;
        let control_period_s = 1.0 / rate;
        if control_period_s < plant_dt_s {
            return Err(invalid(
                "irrigator.run.control_rate_hz",
                "control period must not be shorter than plant_dt_s",
            ));
        }
        let nominal_time = distance_m / (speed_mpm / 60.0);
        let time_limit_s = match run.time_limit_s {
            Some(t) => range("irrigator.run.time_limit_s", t, 1.0, 1.0e6)?,
            None => 2.0 * nominal_time + 120.0,
        };

        Ok(IrrRun {
            distance_m,
            speed_mpm,
            plant_dt_s,
            control_period_s,
            time_limit_s,
        })
    }
}

/// `[irrigator.geometry]`, m.
struct IrrGeometry {
    sub_towers: usize,
    spacing_m: f64,
    track_width_m: f64,
    antenna_baseline_m: f64,
}

impl RawIrrGeometry {
    fn validate(&self) -> Result<IrrGeometry, ScenarioError> {
        let g = self;
        let sub_towers = range_u("irrigator.geometry.sub_towers", g.sub_towers, 1, 64)? as usize;
        let spacing_m = range("irrigator.geometry.spacing_m", g.spacing_m, 5.0, 200.0)?;
        let track_width_m = range(
            "irrigator.geometry.track_width_m",
            g.track_width_m,
            0.5,
            10.0,
        )?;
        let antenna_baseline_m = range(
            "irrigator.geometry.antenna_baseline_m",
            g.antenna_baseline_m,
            0.2,
            10.0,
        )?;

        Ok(IrrGeometry {
            sub_towers,
            spacing_m,
            track_width_m,
            antenna_baseline_m,
        })
    }
}

/// The control law's keys of `[irrigator.controller]` (the stop limits are checked
/// after the sensor and link sections, see [`RawIrrController::stop_limits`]).
struct IrrGains {
    variant: IrrigatorVariant,
    k_l: f64,
    k_theta: f64,
    k_p: f64,
    k_i: f64,
    stale_after_s: f64,
    max_sync_m: f64,
}

impl RawIrrController {
    fn gains(&self) -> Result<IrrGains, ScenarioError> {
        let c = self;
        let variant = IrrigatorVariant::parse("irrigator.controller.variant", &c.variant)?;
        let k_l = range("irrigator.controller.k_l", c.k_l, 0.0, 100.0)?;
        let k_theta = range("irrigator.controller.k_theta", c.k_theta, 0.0, 100.0)?;
        let k_p = range("irrigator.controller.k_p", c.k_p, 0.0, 1000.0)?;
        let k_i = range("irrigator.controller.k_i", c.k_i, 0.0, 1000.0)?;
        let stale_after_s = range(
            "irrigator.controller.stale_after_s",
            c.stale_after_s,
            0.05,
            10.0,
        )?;

        let max_sync_m = range("irrigator.controller.max_sync_m", c.max_sync_m, 0.01, 2.0)?;
        Ok(IrrGains {
            variant,
            k_l,
            k_theta,
            k_p,
            k_i,
            stale_after_s,
            max_sync_m,
        })
    }

    /// The field limit and stop margin (m), and the safe stop that meets them.
    fn stop_limits(
        &self,
        speed_mpm: f64,
        drive: DriveRamp,
        control_period_s: f64,
        rtk_period_s: f64,
        link: &LinkModel,
    ) -> Result<(f64, f64, SafeStop), ScenarioError> {
        let c = self;
        let field_limit_m = range(
            "irrigator.controller.field_limit_m",
            c.field_limit_m.unwrap_or(0.30),
            0.05,
            2.0,
        )?;
        let stop_margin_m = range(
            "irrigator.controller.stop_margin_m",
            c.stop_margin_m.unwrap_or(0.08),
            0.0,
            field_limit_m * 0.9,
        )?;
        let stop = StopCheck {
            speed_mps: speed_mpm / 60.0,
            drive,
            field_limit_m,
            stop_margin_m,
            control_period_s,
            rtk_period_s,
            sensor_max_s: link.sensor_max_s,
            command_max_s: link.command_max_s,
        };
        let safe_stop = stop.choose()?;
        Ok((field_limit_m, stop_margin_m, safe_stop))
    }
}

impl RawDrive {
    /// The drives' ramp and each drive's map (drive id order).
    fn validate(
        &self,
        sub_towers: usize,
    ) -> Result<(DriveRamp, Vec<rt_core::drive::DriveParams>), ScenarioError> {
        let d = self;
        let drive = DriveRamp {
            accel_s: range("irrigator.drive.accel_time_s", d.accel_time_s, 0.0, 600.0)?,
            decel_s: range("irrigator.drive.decel_time_s", d.decel_time_s, 0.0, 600.0)?,
            base_hz: range("irrigator.drive.ramp_base_hz", d.ramp_base_hz, 10.0, 400.0)?,
            quick_s: match d.quick_stop_time_s {
                Some(q) => Some(range("irrigator.drive.quick_stop_time_s", q, 0.1, 600.0)?),
                None => None,
            },
        };
        let drive_max = |key: &str, hz: f64| {
            let hz = range(key, hz, 6.0, 400.0)?;
            rt_core::drive::DriveParams::reference()
                .with_max_hz(hz)
                .map_err(|_| ScenarioError::Range {
                    key: key.to_string(),
                    value: format!("{hz}"),
                    allowed: "above 6 Hz (Table 1's lowest), at most 400".to_string(),
                })
        };
        let all = drive_max("irrigator.drive.max_hz", d.max_hz.unwrap_or(120.0))?;
        let mut drive_maps = vec![all; sub_towers + 2];
        for (k, l) in d.limit.iter().enumerate() {
            let key = format!("irrigator.drive.limit[{k}]");
            let id = l.drive as usize;
            range_u(
                &format!("{key}.drive"),
                l.drive,
                0,
                (drive_maps.len() - 1) as u64,
            )?;
            drive_maps[id] = drive_max(&format!("{key}.max_hz"), l.max_hz)?;
        }
        Ok((drive, drive_maps))
    }
}

/// `[irrigator.disturbance]`.
struct IrrDisturbance {
    slip: SlipWalk,
    main_imbalance: f64,
    initial_offset_m: Vec<f64>,
    patches: Vec<Patch>,
    stuck: Vec<Stuck>,
}

impl RawIrrDisturbance {
    fn validate(&self, sub_towers: usize) -> Result<IrrDisturbance, ScenarioError> {
        let dist = self;
        let slip = slip(
            "irrigator.disturbance",
            dist.slip_walk_sigma,
            dist.slip_walk_tau_s,
            dist.slip_bound,
        )?;
        let main_imbalance = range(
            "irrigator.disturbance.main_imbalance",
            dist.main_imbalance,
            -0.5,
            0.5,
        )?;
        if dist.initial_offset_m.len() != sub_towers {
            return Err(invalid(
                "irrigator.disturbance.initial_offset_m",
                format!(
                    "has {} entries, needs one per sub-tower ({sub_towers})",
                    dist.initial_offset_m.len()
                ),
            ));
        }
        let mut initial_offset_m = Vec::with_capacity(sub_towers);
        for (i, &o) in dist.initial_offset_m.iter().enumerate() {
            initial_offset_m.push(range(
                &format!("irrigator.disturbance.initial_offset_m[{i}]"),
                o,
                -2.0,
                2.0,
            )?);
        }
        let mut patches = Vec::new();
        for (k, p) in dist.patch.iter().enumerate() {
            let key = format!("irrigator.disturbance.patch[{k}]");
            let tower = range_u(&format!("{key}.tower"), p.tower, 0, sub_towers as u64)? as usize;
            let from_m = range(&format!("{key}.from_m"), p.from_m, -1.0e4, 1.0e4)?;
            let to_m = range(&format!("{key}.to_m"), p.to_m, -1.0e4, 1.0e4)?;
            if to_m <= from_m {
                return Err(invalid(
                    &format!("{key}.to_m"),
                    "must be greater than from_m",
                ));
            }
            let speed_factor = range(&format!("{key}.speed_factor"), p.speed_factor, 0.0, 2.0)?;
            patches.push(Patch {
                tower,
                from_m,
                to_m,
                speed_factor,
            });
        }
        let mut stuck = Vec::new();
        for (k, s) in dist.stuck.iter().enumerate() {
            let key = format!("irrigator.disturbance.stuck[{k}]");
            stuck.push(Stuck {
                tower: range_u(&format!("{key}.tower"), s.tower, 0, sub_towers as u64)? as usize,
                at_s: range(&format!("{key}.at_s"), s.at_s, 0.0, 1.0e6)?,
            });
        }
        Ok(IrrDisturbance {
            slip,
            main_imbalance,
            initial_offset_m,
            patches,
            stuck,
        })
    }
}

impl RawRtk {
    /// The receiver model (heading sigma over the antenna baseline, m) and the
    /// scripted outages.
    fn validate(
        &self,
        sub_towers: usize,
        antenna_baseline_m: f64,
    ) -> Result<(RtkModel, Vec<Outage>), ScenarioError> {
        let s = self;
        let rtk_rate = range("irrigator.sensor.rate_hz", s.rate_hz, 0.1, 100.0)?;
        let heading_per_m = range(
            "irrigator.sensor.heading_sigma_deg_per_m",
            s.heading_sigma_deg_per_m,
            0.0,
            10.0,
        )?;
        let rtk = RtkModel {
            period_s: 1.0 / rtk_rate,
            position_sigma_m: range(
                "irrigator.sensor.position_sigma_m",
                s.position_sigma_m,
                0.0,
                5.0,
            )?,
            heading_sigma_rad: (heading_per_m / antenna_baseline_m).to_radians(),
            float_sigma_m: range("irrigator.sensor.float_sigma_m", s.float_sigma_m, 0.0, 50.0)?,
        };
        let mut outages = Vec::new();
        for (k, o) in s.outage.iter().enumerate() {
            let key = format!("irrigator.sensor.outage[{k}]");
            let tower = range_u(&format!("{key}.tower"), o.tower, 0, sub_towers as u64)? as usize;
            let from_s = range(&format!("{key}.from_s"), o.from_s, 0.0, 1.0e6)?;
            let to_s = range(&format!("{key}.to_s"), o.to_s, 0.0, 1.0e6)?;
            if to_s <= from_s {
                return Err(invalid(
                    &format!("{key}.to_s"),
                    "must be greater than from_s",
                ));
            }
            outages.push(Outage {
                tower,
                from_s,
                to_s,
                fix: fix_kind(&format!("{key}.fix"), &o.fix)?,
            });
        }
        Ok((rtk, outages))
    }
}

/// The configuration check of issue 12 item 1: a neighbour stuck at full speed must
/// still stand still inside `field_limit_m` (see `rt_core::machine::standstill`).
#[derive(Debug, Clone, Copy)]
pub struct StopCheck {
    pub speed_mps: f64,
    pub drive: DriveRamp,
    pub field_limit_m: f64,
    pub stop_margin_m: f64,
    pub control_period_s: f64,
    pub rtk_period_s: f64,
    pub sensor_max_s: f64,
    pub command_max_s: f64,
}

/// Time constant of the standstill prediction's speed estimate, s.
pub const STOP_SPEED_TAU_S: f64 = 2.0;

impl StopCheck {
    /// The standstill model of a safe stop of `kind`.
    pub fn model(&self, kind: SafeStop) -> rt_core::machine::standstill::StandstillModel {
        rt_core::machine::standstill::StandstillModel {
            limit_m: self.field_limit_m,
            margin_m: self.stop_margin_m,
            stop_delay_s: self.command_max_s + self.control_period_s,
            decel_hz_per_s: self.drive.stop_hz_per_s(kind),
            speed_tau_s: STOP_SPEED_TAU_S,
            drive: rt_core::drive::DriveParams::reference(),
            ramp_up_hz_per_s: self.drive.base_hz / self.drive.accel_s,
            ramp_down_hz_per_s: self.drive.base_hz / self.drive.decel_s,
        }
    }

    /// From the stall to the stop decision, worst case, s: one fix period, the sensor
    /// link, and the speed estimate's time constant.
    pub fn detect_s(&self) -> f64 {
        self.rtk_period_s + self.sensor_max_s + STOP_SPEED_TAU_S
    }

    /// The check of a stop of `kind` on the simulated drive (one map for every
    /// drive, the reference machine's).
    pub fn assess(&self, kind: SafeStop) -> rt_core::machine::standstill::Assessment {
        rt_core::machine::standstill::assess(
            self.speed_mps,
            kind,
            self.detect_s(),
            [(self.model(kind), crate::law::drive_map())],
        )
    }

    /// Worst-case true |sync| at standstill for a stop of `kind`, m.
    pub fn worst_case(&self, kind: SafeStop) -> f64 {
        self.assess(kind).worst_case_m
    }

    /// The ramp if it meets the limit, else the quick stop if configured and it does;
    /// else an error naming the keys and the fastest speed each stop allows.
    pub fn choose(&self) -> Result<SafeStop, ScenarioError> {
        let ramp = self.assess(SafeStop::Ramp);
        let quick = self.drive.quick_s.map(|_| self.assess(SafeStop::Quick));
        if ramp.fits() {
            return Ok(SafeStop::Ramp);
        }
        if quick.is_some_and(|q| q.fits()) {
            return Ok(SafeStop::Quick);
        }
        let vmax = |a: rt_core::machine::standstill::Assessment| a.max_set_speed_mps * 60.0;
        let mut allowed = format!(
            "with decel_time_s = {} s at most {:.2} m/min",
            self.drive.decel_s,
            vmax(ramp)
        );
        match self.drive.quick_s.zip(quick) {
            Some((q, quick)) => {
                let _ = std::fmt::Write::write_fmt(
                    &mut allowed,
                    format_args!(
                        ", with quick_stop_time_s = {q} s at most {:.2} m/min",
                        vmax(quick)
                    ),
                );
            }
            None => allowed.push_str(", or set irrigator.drive.quick_stop_time_s"),
        }
        Err(ScenarioError::StopTooLong {
            keys: "irrigator.run.speed_m_per_min × irrigator.drive.decel_time_s / quick_stop_time_s (irrigator.drive.ramp_base_hz, irrigator.controller.field_limit_m, stop_margin_m, irrigator.link.*)".to_string(),
            speed_m_per_min: self.speed_mps * 60.0,
            worst_case_m: ramp
                .worst_case_m
                .min(quick.map_or(f64::INFINITY, |q| q.worst_case_m)),
            budget_m: ramp.budget_m,
            allowed,
        })
    }
}
