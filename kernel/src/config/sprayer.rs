//! The sprayer profile: rows, headland shape, antenna offset, steering. Errors name
//! the dotted key (`sprayer.rows`, ...) and the range.

use fieldctl_ipc::msg::FixQuality;
use fieldctl_ipc::names::validate_segment;
use rt_core::geodesy::{EnuFrame, Lla};
use rt_core::route::{FieldPlan, Point, Route, RouteError, Side};

use super::{ConfigError, RawSprayer, invalid, min_fix, path_ends, range, range_u};

/// Sprayer steering law.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SprayerLaw {
    Pid,
    Neuron,
}

/// Validated sprayer profile.
#[derive(Debug, Clone, PartialEq)]
pub struct SprayerConfig {
    pub law: SprayerLaw,
    pub row_a: Lla,
    pub row_b: Lla,
    pub row_spacing_m: f64,
    pub rows: usize,
    pub left: bool,
    /// First row length, m (|AB| unless `row_length_m` is given).
    pub row_length_m: Option<f64>,
    /// Start / end headland edge angles from the perpendicular, rad (0 = rectangle).
    pub start_edge_rad: f64,
    pub end_edge_rad: f64,
    /// Lead-in before A, m (0 = none).
    pub lead_in_m: f64,
    /// RTK antenna (body x forward, y left) from the chassis centre, m.
    pub antenna_offset_m: [f64; 2],
    /// Steering actuator rate, rad/s.
    pub steer_rate_rad_s: f64,
    pub row_speed_mps: f64,
    pub steer_bus: String,
    pub min_fix: FixQuality,
}

impl SprayerConfig {
    /// The local ENU frame at A and the planned route in it (seed 001 Fig. 1, the
    /// planner of [`rt_core::route`]).
    pub fn route(&self) -> Result<(EnuFrame, Route), RouteError> {
        let enu = EnuFrame::new(self.row_a);
        let b = enu.enu_from_lla(&self.row_b);
        let mut plan = FieldPlan::rectangle(
            Point::new(0.0, 0.0),
            libm::atan2(b.n, b.e),
            self.row_length_m.unwrap_or(libm::hypot(b.e, b.n)),
            self.row_spacing_m,
            self.rows,
            if self.left { Side::Left } else { Side::Right },
        );
        plan.start_edge_angle = self.start_edge_rad;
        plan.end_edge_angle = self.end_edge_rad;
        plan.lead_in = self.lead_in_m;
        Ok((enu, Route::plan(&plan)?))
    }
}

pub(super) fn validate_sprayer(r: &RawSprayer) -> Result<SprayerConfig, ConfigError> {
    let law = match r.controller.as_str() {
        "pid" => SprayerLaw::Pid,
        "neuron" => SprayerLaw::Neuron,
        other => {
            return Err(invalid(
                "sprayer.controller",
                other,
                "one of \"pid\", \"neuron\"",
            ));
        }
    };
    let (a, b) = path_ends("sprayer.row", &r.row)?;
    let left = match r.side.as_str() {
        "left" => true,
        "right" => false,
        other => return Err(invalid("sprayer.side", other, "one of \"left\", \"right\"")),
    };
    validate_segment("bus", &r.steer_bus).map_err(|e| {
        invalid(
            "sprayer.steer_bus",
            &r.steer_bus,
            format!("1..=32 chars of [a-z0-9_-] ({})", e.reason),
        )
    })?;
    let (start_edge_rad, end_edge_rad) = field_shape(r)?;
    if !r.reverse_rows {
        return Err(invalid(
            "sprayer.reverse_rows",
            false,
            "true (the body heading is held: every other row is driven in reverse)",
        ));
    }
    let row_length_m = r
        .row_length_m
        .map(|v| range("sprayer.row_length_m", v, 1.0, 1e5))
        .transpose()?;
    let antenna_offset_m = [
        range("sprayer.antenna.x_m", r.antenna.x_m, -10.0, 10.0)?,
        range("sprayer.antenna.y_m", r.antenna.y_m, -10.0, 10.0)?,
    ];
    range(
        "sprayer.antenna",
        libm::hypot(antenna_offset_m[0], antenna_offset_m[1]),
        0.0,
        10.0,
    )
    .map_err(|_| {
        invalid(
            "sprayer.antenna",
            format!("({}, {})", antenna_offset_m[0], antenna_offset_m[1]),
            "a lever arm of at most 10 m",
        )
    })?;
    let cfg = SprayerConfig {
        law,
        row_a: a,
        row_b: b,
        row_spacing_m: range("sprayer.row_spacing_m", r.row_spacing_m, 0.1, 1000.0)?,
        rows: range_u("sprayer.rows", r.rows, 1, 100)? as usize,
        left,
        row_length_m,
        start_edge_rad,
        end_edge_rad,
        lead_in_m: range("sprayer.lead_in_m", r.lead_in_m, 0.0, 1000.0)?,
        antenna_offset_m,
        steer_rate_rad_s: range(
            "sprayer.steer_rate_deg_per_s",
            r.steer_rate_deg_per_s,
            1.0,
            720.0,
        )?
        .to_radians(),
        row_speed_mps: range("sprayer.row_speed_mps", r.row_speed_mps, 0.01, 5.0)?,
        steer_bus: r.steer_bus.clone(),
        min_fix: min_fix("sprayer.min_fix", &r.min_fix)?,
    };
    // Plan now: a field the planner cannot lay out is refused at load.
    cfg.route().map_err(|e| match e {
        RouteError::RowTooShort { row, length } => invalid(
            "sprayer.start_edge_deg/end_edge_deg",
            format!("{} / {}", r.start_edge_deg, r.end_edge_deg),
            format!(
                "edges that leave every row at least 1 m long (row {row} would be {length:.2} m with sprayer.rows = {} and sprayer.row_spacing_m = {})",
                cfg.rows, cfg.row_spacing_m
            ),
        ),
        RouteError::Param(p) => invalid(
            format!("sprayer ({})", p.field),
            p.value,
            format!("[{}, {}]", p.min, p.max),
        ),
        other => invalid("sprayer.rows", cfg.rows, other.to_string()),
    })?;
    Ok(cfg)
}

/// The field's edges and how lines change across them (seed 001 Fig. 1): the planner
/// changes lines across a square edge by translation and along an oblique edge
/// diagonally. Returns the start and end edge angles, rad.
fn field_shape(r: &RawSprayer) -> Result<(f64, f64), ConfigError> {
    let edge = |key: &str, deg: f64| range(key, deg, -68.0, 68.0).map(f64::to_radians);
    let start_edge_rad = edge("sprayer.start_edge_deg", r.start_edge_deg)?;
    let end_edge_rad = edge("sprayer.end_edge_deg", r.end_edge_deg)?;
    let oblique = match r.shape.as_str() {
        "rectangle" => {
            for (key, v) in [
                ("sprayer.start_edge_deg", r.start_edge_deg),
                ("sprayer.end_edge_deg", r.end_edge_deg),
            ] {
                if v != 0.0 {
                    return Err(invalid(key, v, "0 when shape = \"rectangle\""));
                }
            }
            false
        }
        "oblique" => {
            if r.start_edge_deg == 0.0 && r.end_edge_deg == 0.0 {
                return Err(invalid(
                    "sprayer.end_edge_deg",
                    r.end_edge_deg,
                    "[-68, 68], not 0 with start_edge_deg also 0 when shape = \"oblique\"",
                ));
            }
            true
        }
        other => {
            return Err(invalid(
                "sprayer.shape",
                other,
                "one of \"rectangle\", \"oblique\"",
            ));
        }
    };
    match (r.line_change.as_deref(), oblique) {
        (None, _) | (Some("translation"), false) | (Some("diagonal"), true) => {}
        (Some(v @ ("translation" | "diagonal")), _) => {
            return Err(invalid(
                "sprayer.line_change",
                v,
                if oblique {
                    "\"diagonal\" when shape = \"oblique\" (lines change along the oblique edge)"
                } else {
                    "\"translation\" when shape = \"rectangle\""
                },
            ));
        }
        (Some(v), _) => {
            return Err(invalid(
                "sprayer.line_change",
                v,
                "one of \"translation\", \"diagonal\"",
            ));
        }
    }
    Ok((start_edge_rad, end_edge_rad))
}
