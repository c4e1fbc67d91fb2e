//! The irrigator profile: validated drives, VFD ramps and stop kind, control law and
//! gains. Errors name the dotted key (`irrigator.drives[k].slave`, ...) and the range.

use fieldctl_ipc::msg::{FixQuality, MAX_DRIVES, MAX_TOWERS};
use fieldctl_ipc::names::validate_segment;
use rt_core::control::{CascadeParams, PathParams};
use rt_core::drive::{DriveError, DriveParams};
use rt_core::geodesy::Lla;

use super::{ConfigError, RawDrive, RawIrrigator, invalid, min_fix, path_ends, range, range_u};

/// One drive on a bus.
#[derive(Debug, Clone, PartialEq)]
pub struct DriveSlot {
    pub id: u8,
    pub bus: String,
    pub slave: u8,
    /// Setpoint ceiling, Hz (the top of `map`).
    pub max_hz: f64,
    /// The drive's speed <-> frequency map (validated; `f_max_hz` is `max_hz` or the
    /// top of the map's curve, whichever is lower).
    pub map: DriveParams,
}

/// Which irrigator law runs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum IrrigatorLawKind {
    /// Seed 000 eq 14-22 (`rt_core::machine::PaperLaw`).
    Paper,
    /// `rt_core::machine::improved::ImprovedLaw` with the VFD ramps of its drive model, Hz/s.
    Improved {
        ramp_up_hz_per_s: f64,
        ramp_down_hz_per_s: f64,
    },
}

/// Validated irrigator profile.
#[derive(Debug, Clone, PartialEq)]
pub struct IrrigatorConfig {
    /// N.
    pub sub_towers: usize,
    /// Set speed along A->B, m/s.
    pub set_speed_mps: f64,
    pub path_a: Lla,
    pub path_b: Lla,
    pub path: PathParams,
    pub cascade: CascadeParams,
    pub min_fix: FixQuality,
    pub law: IrrigatorLawKind,
    /// Sync-error stop limit, m.
    pub max_sync_m: f64,
    /// Deceleration of a safe stop (the VFD ramp-down or its quick stop), Hz/s: the
    /// controller decides stops on the sync error predicted at standstill under it
    /// (`machine::standstill`).
    pub stop_decel_hz_per_s: f64,
    /// Which stop `stop_decel_hz_per_s` is.
    pub safe_stop: SafeStopKind,
    /// The drives' running ramps (acceleration, deceleration), Hz/s.
    pub run_ramps_hz_per_s: (f64, f64),
    /// True |sync| that must hold at standstill, m.
    pub field_limit_m: f64,
    /// Margin off `field_limit_m` for the predicted standstill, m.
    pub stop_margin_m: f64,
    /// The job is done when the main tower's nav-frame x reaches this (moving in the
    /// direction of the set speed), m.
    pub end_x_m: Option<f64>,
    /// Drive id i at index i (all ids 0..=N+1 present).
    pub drives: Vec<DriveSlot>,
    /// Distinct bus names, in first-seen order.
    pub buses: Vec<String>,
}

/// How the drives stop on a safe stop: the normal ramp-down
/// (`irrigator.vfd.decel_time_s`) or the VFD's quick stop
/// (`irrigator.vfd.quick_stop_time_s`). The control core's kind, so the kernel and the
/// simulator check a stop the same way (`rt_core::machine::standstill::assess`).
pub use rt_core::machine::standstill::StopKind as SafeStopKind;

/// Time constant of the standstill guard's speed estimate, s.
pub const STOP_SPEED_TAU_S: f64 = 3.0;
/// From the stop decision until the drives begin to decelerate, s (command path and
/// bus cycle, generous).
pub const STOP_DELAY_S: f64 = 0.4;

pub(super) fn validate_irrigator(r: &RawIrrigator) -> Result<IrrigatorConfig, ConfigError> {
    let n = range_u(
        "irrigator.sub_towers",
        r.sub_towers,
        1,
        (MAX_TOWERS - 1) as u64,
    )? as usize;
    let w = range("irrigator.track_width_m", r.track_width_m, 0.1, 50.0)?;
    let v_s = range("irrigator.set_speed_mps", r.set_speed_mps, -1.0, 1.0)?;
    let base = range("irrigator.vfd.ramp_base_hz", r.vfd.ramp_base_hz, 1.0, 400.0)?;
    let acc = range(
        "irrigator.vfd.accel_time_s",
        r.vfd.accel_time_s,
        0.01,
        600.0,
    )?;
    let dec = range(
        "irrigator.vfd.decel_time_s",
        r.vfd.decel_time_s,
        0.01,
        600.0,
    )?;
    let (safe_stop, stop_decel) = vfd_stop(r, base, dec)?;
    let field_limit_m = range("irrigator.field_limit_m", r.field_limit_m, 0.01, 100.0)?;
    let stop_margin_m = range(
        "irrigator.stop_margin_m",
        r.stop_margin_m,
        0.0,
        field_limit_m * 0.9,
    )?;
    let law = irrigator_law(r, base, acc, dec)?;
    let (path, cascade) = irrigator_gains(r, n, w)?;
    let (a, b) = path_ends("irrigator.path", &r.path)?;
    let min_fix = min_fix("irrigator.min_fix", &r.min_fix)?;

    let (drives, buses) = irrigator_drives(r, n)?;
    check_improved_curves(&law, &drives)?;
    Ok(IrrigatorConfig {
        sub_towers: n,
        set_speed_mps: v_s,
        path_a: a,
        path_b: b,
        path,
        cascade,
        min_fix,
        law,
        max_sync_m: range("irrigator.max_sync_m", r.max_sync_m, 1e-3, 100.0)?,
        stop_decel_hz_per_s: stop_decel,
        safe_stop,
        run_ramps_hz_per_s: (base / acc, base / dec),
        field_limit_m,
        stop_margin_m,
        end_x_m: r
            .end_x_m
            .map(|x| range("irrigator.end_x_m", x, -100_000.0, 100_000.0))
            .transpose()?,
        drives,
        buses,
    })
}

/// How the drives stop on a safe stop, and the stop's deceleration, Hz/s. The quick-stop
/// time, when given, is checked whichever stop is chosen.
fn vfd_stop(r: &RawIrrigator, base: f64, dec: f64) -> Result<(SafeStopKind, f64), ConfigError> {
    let stop = match r.vfd.safe_stop.as_str() {
        "ramp" => (SafeStopKind::Ramp, base / dec),
        "quick" => {
            let Some(q) = r.vfd.quick_stop_time_s else {
                return Err(invalid(
                    "irrigator.vfd.quick_stop_time_s",
                    "missing",
                    "the drive's quick-stop time (s per ramp_base_hz) when safe_stop = \"quick\"",
                ));
            };
            let q = range("irrigator.vfd.quick_stop_time_s", q, 0.01, dec)?;
            (SafeStopKind::Quick, base / q)
        }
        other => {
            return Err(invalid(
                "irrigator.vfd.safe_stop",
                other,
                "one of \"ramp\", \"quick\"",
            ));
        }
    };
    if let Some(q) = r.vfd.quick_stop_time_s {
        range("irrigator.vfd.quick_stop_time_s", q, 0.01, dec)?;
    }
    Ok(stop)
}

/// The law named by `controller`; the improved law gets the VFD run ramps, Hz/s.
fn irrigator_law(
    r: &RawIrrigator,
    base: f64,
    acc: f64,
    dec: f64,
) -> Result<IrrigatorLawKind, ConfigError> {
    Ok(match r.controller.as_str() {
        "paper" => IrrigatorLawKind::Paper,
        "improved" => IrrigatorLawKind::Improved {
            ramp_up_hz_per_s: base / acc,
            ramp_down_hz_per_s: base / dec,
        },
        other => {
            return Err(invalid(
                "irrigator.controller",
                other,
                "one of \"paper\", \"improved\"",
            ));
        }
    })
}

/// The path-tracking and cascade (sync) parameters from the gains and limits.
fn irrigator_gains(
    r: &RawIrrigator,
    n: usize,
    w: f64,
) -> Result<(PathParams, CascadeParams), ConfigError> {
    let g = &r.gains;
    let path = PathParams {
        k_l: range("irrigator.gains.k_l", g.k_l, 1e-9, 10.0)?,
        k_theta: range("irrigator.gains.k_theta", g.k_theta, 1e-9, 10.0)?,
        track_width: w,
        max_yaw_rate: range("irrigator.max_yaw_rate", r.max_yaw_rate, 1e-6, 1.0)?,
        max_wheel_speed: PathParams::paper().max_wheel_speed,
        max_heading_error: range(
            "irrigator.max_heading_error_deg",
            r.max_heading_error_deg,
            1.0,
            80.0,
        )?
        .to_radians(),
    };
    let mut cascade = CascadeParams::paper();
    cascade.n_towers = n;
    cascade.k_p = range("irrigator.gains.k_p", g.k_p, 0.0, 100.0)?;
    cascade.k_i = range("irrigator.gains.k_i", g.k_i, 0.0, 100.0)?;
    path.validate().map_err(|e| {
        invalid(
            format!("irrigator.{}", e.field),
            e.value,
            format!("[{}, {}]", e.min, e.max),
        )
    })?;
    cascade.validate().map_err(|e| {
        invalid(
            format!("irrigator.{}", e.field),
            e.value,
            format!("[{}, {}]", e.min, e.max),
        )
    })?;
    Ok((path, cascade))
}

/// One slot per drive id (0 main-left, 1 main-right, 1+i sub-tower i), each id and
/// each (bus, slave) once; and the buses in first-use order.
fn irrigator_drives(
    r: &RawIrrigator,
    n: usize,
) -> Result<(Vec<DriveSlot>, Vec<String>), ConfigError> {
    let n_drives = n + 2;
    if n_drives > MAX_DRIVES {
        return Err(invalid(
            "irrigator.sub_towers",
            n,
            format!("at most {} drives", MAX_DRIVES),
        ));
    }
    let mut slots: Vec<Option<DriveSlot>> = vec![None; n_drives];
    let mut buses: Vec<String> = Vec::new();
    for (k, d) in r.drives.iter().enumerate() {
        let f = |name: &str| format!("irrigator.drives[{k}].{name}");
        let id = range_u(&f("id"), d.id, 0, (n_drives - 1) as u64)? as usize;
        let slave = range_u(&f("slave"), d.slave, 1, 247)? as u8;
        let max_hz = range(&f("max_hz"), d.max_hz.unwrap_or(120.0), 6.0, 400.0)?;
        let map = drive_map(&f, d, max_hz)?;
        validate_segment("bus", &d.bus).map_err(|e| {
            invalid(
                f("bus"),
                &d.bus,
                format!("1..=32 chars of [a-z0-9_-] ({})", e.reason),
            )
        })?;
        if slots[id].is_some() {
            return Err(invalid(f("id"), id, "each drive id once"));
        }
        if slots
            .iter()
            .flatten()
            .any(|s| s.bus == d.bus && s.slave == slave)
        {
            return Err(invalid(
                f("slave"),
                slave,
                format!("a slave address not used twice on bus {:?}", d.bus),
            ));
        }
        if !buses.contains(&d.bus) {
            buses.push(d.bus.clone());
        }
        slots[id] = Some(DriveSlot {
            id: id as u8,
            bus: d.bus.clone(),
            slave,
            max_hz: map.f_max_hz,
            map,
        });
    }
    let mut drives = Vec::with_capacity(n_drives);
    for (id, s) in slots.into_iter().enumerate() {
        match s {
            Some(s) => drives.push(s),
            None => {
                return Err(invalid(
                    "irrigator.drives",
                    format!("drive id {id} missing"),
                    format!(
                        "one entry for every drive id 0..={} (0 main-left, 1 main-right, 1+i sub-tower i)",
                        n_drives - 1
                    ),
                ));
            }
        }
    }
    Ok((drives, buses))
}

/// The improved law takes one speed/frequency curve for all drives.
fn check_improved_curves(law: &IrrigatorLawKind, drives: &[DriveSlot]) -> Result<(), ConfigError> {
    if matches!(*law, IrrigatorLawKind::Improved { .. })
        && let Some(d) = drives[1..]
            .iter()
            .find(|d| !d.map.same_curve(&drives[0].map))
    {
        return Err(invalid(
            format!("irrigator.drives[id = {}]", d.id),
            "a map unlike drive 0's",
            "one speed/frequency curve for every drive with controller = \"improved\" (max_hz may differ); per-drive curves need controller = \"paper\"",
        ));
    }
    Ok(())
}

/// The map of one drive: `gear`, `table` or the default (seed 000 Table 1), topped at
/// `max_hz`. Errors name the key (`irrigator.drives[k].table[i]`, `.gear.ratio`, ...).
fn drive_map(
    f: &dyn Fn(&str) -> String,
    d: &RawDrive,
    max_hz: f64,
) -> Result<DriveParams, ConfigError> {
    let named = |prefix: &str, e: DriveError| match e {
        DriveError::NonFinite { field } => {
            invalid(f(&field_key(prefix, field)), "NaN/inf", "finite")
        }
        DriveError::OutOfRange {
            field,
            value,
            min,
            max,
        } => invalid(
            f(&field_key(prefix, field)),
            value,
            if field == "max_hz" {
                format!("above the map's lowest run frequency {min} Hz, at most {max} Hz")
            } else {
                format!("[{min}, {max}]")
            },
        ),
        DriveError::NotMonotonic { index } => invalid(
            f(&format!("table[{index}]")),
            d.table
                .as_ref()
                .and_then(|t| t.get(index))
                .map_or("-".to_string(), |p| format!("[{}, {}]", p[0], p[1])),
            "hz and m_per_min > 0, each strictly above the point before",
        ),
    };
    match (&d.gear, &d.table) {
        (Some(_), Some(_)) => Err(invalid(f("gear"), "gear and table", "either gear or table")),
        (Some(g), None) => {
            DriveParams::from_gear(g.motor_rpm_per_hz, g.ratio, g.wheel_diameter_m, max_hz)
                .map_err(|e| named("gear", e))
        }
        (None, Some(t)) => {
            let pts: Vec<(f64, f64)> = t.iter().map(|p| (p[0], p[1])).collect();
            // Without max_hz the table's last point is the top.
            DriveParams::from_table(&pts, d.max_hz.unwrap_or(0.0)).map_err(|e| named("table", e))
        }
        (None, None) => DriveParams::reference()
            .with_max_hz(max_hz)
            .map_err(|e| named("", e)),
    }
}

fn field_key(prefix: &str, field: &str) -> String {
    match field {
        "max_hz" => "max_hz".to_string(),
        "table" => "table".to_string(),
        _ if prefix.is_empty() => field.to_string(),
        _ => format!("{prefix}.{field}"),
    }
}
