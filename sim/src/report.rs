//! Reports: seed 000 Table 3 (irrigator) and seed 001 Tables 4-5 (sprayer) shapes, with
//! the paper's figures printed beside the simulated ones; JSON and CSV forms.
//!
//! Errors are computed from the simulator's *true* poses (not the noisy RTK samples the
//! controller sees). Units in the printed tables are the papers': cm and degrees.

use crate::irrigator::IrrigatorRunInfo;
use crate::scenario::{FieldShape, GroundKind};
use crate::sprayer::{SprayerRun, law_name};
use serde_json::{Value, json};
use std::fmt::Write as _;

/// Streaming statistics of seed 000 Table 3: mean |e|, max |e| and the population
/// standard deviation of e.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Stats {
    n: u64,
    sum_abs: f64,
    max_abs: f64,
    mean: f64,
    m2: f64,
}

impl Stats {
    pub fn add(&mut self, e: f64) {
        self.n += 1;
        self.sum_abs += e.abs();
        self.max_abs = self.max_abs.max(e.abs());
        // Welford.
        let d = e - self.mean;
        self.mean += d / self.n as f64;
        self.m2 += d * (e - self.mean);
    }
    pub fn count(&self) -> u64 {
        self.n
    }
    pub fn mean_abs(&self) -> f64 {
        if self.n == 0 {
            0.0
        } else {
            self.sum_abs / self.n as f64
        }
    }
    pub fn max_abs(&self) -> f64 {
        self.max_abs
    }
    pub fn std(&self) -> f64 {
        if self.n == 0 {
            0.0
        } else {
            (self.m2 / self.n as f64).sqrt()
        }
    }
}

/// One row of the time series (CSV).
#[derive(Debug, Clone, PartialEq)]
pub struct TimeRow {
    pub t: f64,
    pub x: Vec<f64>,
    pub y: Vec<f64>,
    pub e_l: f64,
    pub e_theta: f64,
    pub e_s: Vec<f64>,
    pub cmd_hz: Vec<f64>,
    pub out_hz: Vec<f64>,
}

/// Seed 000 Table 3, field figures: (mean |e|, max |e|, std) per row; rows are lateral
/// (cm), heading (deg), sub-towers 1-4 sync (cm); columns 0.5, 1.0, 1.5 m/min.
pub const PAPER_TABLE3: [(f64, [[f64; 3]; 6]); 3] = [
    (
        0.5,
        [
            [1.09, 2.65, 1.07],
            [0.32, 1.03, 0.35],
            [0.69, 5.37, 0.94],
            [0.65, 3.97, 0.84],
            [0.79, 3.67, 0.99],
            [0.95, 5.66, 1.20],
        ],
    ),
    (
        1.0,
        [
            [0.91, 2.92, 1.06],
            [0.74, 1.65, 0.33],
            [1.40, 5.69, 1.81],
            [1.49, 6.02, 1.84],
            [1.71, 7.15, 2.15],
            [1.91, 6.87, 2.37],
        ],
    ),
    (
        1.5,
        [
            [1.40, 3.26, 1.14],
            [0.35, 1.49, 0.39],
            [1.93, 8.95, 2.46],
            [2.04, 7.15, 2.48],
            [2.54, 9.30, 3.13],
            [3.47, 13.07, 4.20],
        ],
    ),
];

/// The paper's Table 3 column for a speed (m/min), if the paper ran it.
pub fn paper_table3(speed_mpm: f64) -> Option<&'static [[f64; 3]; 6]> {
    PAPER_TABLE3
        .iter()
        .find(|(s, _)| (s - speed_mpm).abs() < 1e-6)
        .map(|(_, t)| t)
}

/// Report of one irrigator run.
#[derive(Debug, Clone)]
pub struct IrrigatorReport {
    pub info: IrrigatorRunInfo,
    /// Main-tower lateral error e_l, m.
    pub lateral: Stats,
    /// Main-tower heading error e_theta, rad.
    pub heading: Stats,
    /// Sync error e_s,i, m, index 0 = sub-tower 1.
    pub sync: Vec<Stats>,
}

impl IrrigatorReport {
    /// Worst max |e_s,i| over all sub-towers, m.
    pub fn max_sync(&self) -> f64 {
        self.sync.iter().map(|s| s.max_abs()).fold(0.0, f64::max)
    }

    /// Worst true |e_s,i| at the end of the run (standstill), m.
    pub fn final_sync(&self) -> f64 {
        self.info
            .final_sync_m
            .iter()
            .map(|e| e.abs())
            .fold(0.0, f64::max)
    }

    fn safe_stop_name(&self) -> &'static str {
        match self.info.safe_stop {
            crate::scenario::SafeStop::Ramp => "ramp",
            crate::scenario::SafeStop::Quick => "quick",
        }
    }

    fn rows(&self) -> Vec<(String, [f64; 3])> {
        let mut rows = vec![
            (
                "main tower lateral error / cm".to_string(),
                [
                    self.lateral.mean_abs() * 100.0,
                    self.lateral.max_abs() * 100.0,
                    self.lateral.std() * 100.0,
                ],
            ),
            (
                "main tower heading error / deg".to_string(),
                [
                    self.heading.mean_abs().to_degrees(),
                    self.heading.max_abs().to_degrees(),
                    self.heading.std().to_degrees(),
                ],
            ),
        ];
        for (i, s) in self.sync.iter().enumerate() {
            rows.push((
                format!("sub-tower {} sync error / cm", i + 1),
                [s.mean_abs() * 100.0, s.max_abs() * 100.0, s.std() * 100.0],
            ));
        }
        rows
    }

    /// Text table in the shape of seed 000 Table 3, paper beside.
    pub fn to_text(&self, title: &str) -> String {
        let speed_mpm = self.info.speed_mps * 60.0;
        let paper = paper_table3(speed_mpm);
        let mut s = String::new();
        let _ = writeln!(s, "{title}");
        let _ = writeln!(
            s,
            "irrigator, law `{}`, {:.1} m/min, {:.1} m planned, {:.2} m travelled, {:.1} s simulated (SIMULATED, not field data)",
            self.info.variant,
            speed_mpm,
            self.info.distance_m,
            self.info.travelled_m,
            self.info.sim_time_s
        );
        let standstill = match self.info.standstill_s {
            Some(t) => format!("{t:.1} s"),
            None => "- (not reached)".to_string(),
        };
        match &self.info.stop_reason {
            Some(r) => {
                let _ = writeln!(
                    s,
                    "STOPPED by the controller at t = {:.1} s, x0 = {:.2} m: {r}",
                    self.info.stop_time_s.unwrap_or(0.0),
                    self.info.stopped_at_x_m.unwrap_or(self.info.travelled_m)
                );
                let _ = writeln!(
                    s,
                    "stop decided at t = {:.1} s ({r}), {} stop, standstill at t = {standstill}, max |sync| until standstill {:.2} cm (after the decision {:.2} cm, at standstill {:.2} cm)",
                    self.info.stop_time_s.unwrap_or(0.0),
                    self.safe_stop_name(),
                    self.max_sync() * 100.0,
                    self.info.after_stop_max_sync_m * 100.0,
                    self.final_sync() * 100.0
                );
            }
            None => {
                let _ = writeln!(
                    s,
                    "run completed, standstill at t = {standstill}, max |sync| until standstill {:.2} cm",
                    self.max_sync() * 100.0
                );
            }
        }
        let _ = writeln!(
            s,
            "{:<32} | {:>9} {:>9} {:>9} | {:>9} {:>9} {:>9}",
            "", "mean|e|", "max|e|", "std", "paper", "paper", "paper"
        );
        let _ = writeln!(
            s,
            "{:<32} | {:>9} {:>9} {:>9} | {:>9} {:>9} {:>9}",
            "", "sim", "sim", "sim", "mean|e|", "max|e|", "std"
        );
        let _ = writeln!(s, "{}", "-".repeat(97));
        for (k, (name, v)) in self.rows().iter().enumerate() {
            let p = paper.and_then(|p| p.get(k));
            let ps = match p {
                Some(p) => format!("{:>9.2} {:>9.2} {:>9.2}", p[0], p[1], p[2]),
                None => format!("{:>9} {:>9} {:>9}", "-", "-", "-"),
            };
            let _ = writeln!(
                s,
                "{name:<32} | {:>9.2} {:>9.2} {:>9.2} | {ps}",
                v[0], v[1], v[2]
            );
        }
        s
    }

    pub fn to_json(&self) -> Value {
        let speed_mpm = self.info.speed_mps * 60.0;
        let paper = paper_table3(speed_mpm);
        let rows: Vec<Value> = self
            .rows()
            .iter()
            .enumerate()
            .map(|(k, (name, v))| {
                json!({
                    "quantity": name,
                    "mean_abs": v[0],
                    "max_abs": v[1],
                    "std": v[2],
                    "paper": paper.and_then(|p| p.get(k)).map(|p| json!({"mean_abs": p[0], "max_abs": p[1], "std": p[2]})),
                })
            })
            .collect();
        json!({
            "machine": "irrigator",
            "simulated": true,
            "variant": self.info.variant.as_str(),
            "speed_m_per_min": speed_mpm,
            "distance_m": self.info.distance_m,
            "travelled_m": self.info.travelled_m,
            "sim_time_s": self.info.sim_time_s,
            "completed": self.info.completed,
            "stop_reason": self.info.stop_reason,
            "stop_time_s": self.info.stop_time_s,
            "standstill_s": self.info.standstill_s,
            "safe_stop": self.safe_stop_name(),
            "after_stop_max_sync_cm": self.info.after_stop_max_sync_m * 100.0,
            "standstill_max_sync_cm": self.final_sync() * 100.0,
            "samples": self.lateral.count(),
            "max_sync_cm": self.max_sync() * 100.0,
            "table3": rows,
        })
    }
}

/// CSV header of an irrigator time series for `towers` towers and `drives` drives.
pub fn irrigator_csv_header(towers: usize, drives: usize) -> String {
    let mut s = String::from("t_s,e_l_m,e_theta_rad");
    for i in 0..towers {
        let _ = write!(s, ",x{i}_m,y{i}_m");
    }
    for i in 1..towers {
        let _ = write!(s, ",e_s{i}_m");
    }
    for k in 0..drives {
        let _ = write!(s, ",cmd{k}_hz,out{k}_hz");
    }
    s.push('\n');
    s
}

/// One CSV line of an irrigator time series (see [`irrigator_csv_header`]).
pub fn write_irrigator_row(w: &mut dyn std::io::Write, r: &TimeRow) -> std::io::Result<()> {
    write!(w, "{},{},{}", r.t, r.e_l, r.e_theta)?;
    for (x, y) in r.x.iter().zip(&r.y) {
        write!(w, ",{x},{y}")?;
    }
    for e in &r.e_s {
        write!(w, ",{e}")?;
    }
    for (c, o) in r.cmd_hz.iter().zip(&r.out_hz) {
        write!(w, ",{c},{o}")?;
    }
    writeln!(w)
}

/// CSV of an irrigator time series held in memory (header and every row).
pub fn irrigator_csv(series: &[TimeRow]) -> String {
    let Some(first) = series.first() else {
        return String::new();
    };
    let mut out = irrigator_csv_header(first.x.len(), first.cmd_hz.len()).into_bytes();
    for r in series {
        // writing into a Vec cannot fail
        let _ = write_irrigator_row(&mut out, r);
    }
    String::from_utf8(out).unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stats_match_hand_computed_values() {
        let mut s = Stats::default();
        for e in [1.0, -3.0, 2.0, 0.0] {
            s.add(e);
        }
        assert_eq!(s.mean_abs(), 1.5);
        assert_eq!(s.max_abs(), 3.0);
        // mean 0, population variance (1 + 9 + 4 + 0) / 4 = 3.5
        assert!((s.std() - 3.5f64.sqrt()).abs() < 1e-12);
    }

    #[test]
    fn paper_table_lookup() {
        assert_eq!(paper_table3(1.5).unwrap()[5][1], 13.07);
        assert!(paper_table3(0.7).is_none());
    }
}

// ---------------------------------------------------------------------------------------
// Sprayer: seed 001 Tables 4-5
// ---------------------------------------------------------------------------------------

/// One block of seed 001 Table 4 / 5: (max, mean |d|) in cm for paths 1-3 and their
/// average, per law.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PaperSprayerBlock {
    pub pid: [(f64, f64); 3],
    pub pid_avg: (f64, f64),
    pub neuron: [(f64, f64); 3],
    pub neuron_avg: (f64, f64),
    /// Eq 17 improvement (max, mean), %.
    pub improvement: (f64, f64),
}

/// Seed 001 Table 4 (hard flat ground), square field.
pub const PAPER_T4_SQUARE: PaperSprayerBlock = PaperSprayerBlock {
    pid: [(7.41, 4.15), (7.52, 4.21), (7.97, 4.45)],
    pid_avg: (7.63, 4.27),
    neuron: [(6.52, 3.15), (6.23, 3.21), (6.68, 3.35)],
    neuron_avg: (6.48, 3.24),
    improvement: (15.9, 24.1),
};
/// Seed 001 Table 4, irregular (oblique) field.
pub const PAPER_T4_OBLIQUE: PaperSprayerBlock = PaperSprayerBlock {
    pid: [(7.06, 4.21), (7.63, 4.22), (7.46, 4.25)],
    pid_avg: (7.38, 4.23),
    neuron: [(6.24, 3.11), (6.46, 3.18), (6.55, 3.24)],
    neuron_avg: (6.42, 3.17),
    improvement: (13.0, 25.1),
};
/// Seed 001 Table 5 (field), square field.
pub const PAPER_T5_SQUARE: PaperSprayerBlock = PaperSprayerBlock {
    pid: [(10.41, 6.35), (11.66, 7.18), (10.97, 6.45)],
    pid_avg: (11.01, 6.66),
    neuron: [(8.88, 4.85), (8.23, 4.21), (8.68, 4.35)],
    neuron_avg: (8.60, 4.47),
    improvement: (21.8, 32.8),
};
/// Seed 001 Table 5, irregular (oblique) field (6.28 is a printed figure, not 2π).
#[allow(clippy::approx_constant)]
pub const PAPER_T5_OBLIQUE: PaperSprayerBlock = PaperSprayerBlock {
    pid: [(10.61, 6.49), (10.47, 6.28), (11.66, 7.11)],
    pid_avg: (10.91, 6.63),
    neuron: [(8.19, 4.15), (8.85, 4.36), (8.86, 4.75)],
    neuron_avg: (8.63, 4.42),
    improvement: (20.9, 33.3),
};

/// The paper's block for a ground and field shape, and its table number.
pub fn paper_sprayer(ground: GroundKind, shape: FieldShape) -> (u8, &'static PaperSprayerBlock) {
    match (ground, shape) {
        (GroundKind::Hard, FieldShape::Square) => (4, &PAPER_T4_SQUARE),
        (GroundKind::Hard, FieldShape::Oblique) => (4, &PAPER_T4_OBLIQUE),
        (GroundKind::Field, FieldShape::Square) => (5, &PAPER_T5_SQUARE),
        (GroundKind::Field, FieldShape::Oblique) => (5, &PAPER_T5_OBLIQUE),
    }
}

/// Eq 17, M = (S - M) / S · 100 %, or `None` when the baseline is zero.
pub fn eq17(pid: f64, neuron: f64) -> Option<f64> {
    rt_core::metrics::improvement_percent(pid, neuron).ok()
}

/// PID and single-neuron PID on the same plant and seed.
#[derive(Debug, Clone)]
pub struct SprayerReport {
    pub ground: GroundKind,
    pub shape: FieldShape,
    pub speed_mps: f64,
    pub control_period_s: f64,
    pub pid: SprayerRun,
    pub neuron: SprayerRun,
}

fn cm(v: f64) -> f64 {
    v * 100.0
}

fn opt(v: Option<f64>) -> String {
    v.map_or("-".to_string(), |x| format!("{x:.1}"))
}

impl SprayerReport {
    /// Eq 17 on the line-change averages (max, mean), %.
    pub fn improvement(&self) -> (Option<f64>, Option<f64>) {
        let (pm, pa) = self.pid.line_change_average();
        let (nm, na) = self.neuron.line_change_average();
        (eq17(pm, nm), eq17(pa, na))
    }

    pub fn to_text(&self, title: &str) -> String {
        let (table, paper) = paper_sprayer(self.ground, self.shape);
        let mut s = String::new();
        let _ = writeln!(s, "{title}");
        let _ = writeln!(
            s,
            "sprayer, {} field on {} ground, {:.2} m/s (SIMULATED, not field data); paper: seed 001 Table {table}",
            self.shape.as_str(),
            self.ground.as_str(),
            self.speed_mps
        );
        for r in [&self.pid, &self.neuron] {
            let _ = writeln!(
                s,
                "  law {:<6}: {} after {:.1} s simulated ({}), pump on in line changes: {} ticks, wheels held for steering: {:.1} s ({:.1} s within segments)",
                law_name(r.law),
                if r.completed {
                    "route completed"
                } else {
                    "STOPPED"
                },
                r.sim_time_s,
                r.stop_reason.as_deref().unwrap_or("-"),
                r.pump_on_in_line_change,
                r.waiting_ticks as f64 * self.control_period_s,
                r.mid_segment_wait_ticks as f64 * self.control_period_s
            );
        }
        let _ = writeln!(
            s,
            "line-change tracking error (eq 15-16 point-to-line, true pose) / cm"
        );
        let _ = writeln!(
            s,
            "{:<8} {:<7} | {:>8} {:>8} | {:>8} {:>8}",
            "law", "path", "max|d|", "mean|d|", "paper", "paper"
        );
        let _ = writeln!(s, "{}", "-".repeat(58));
        for (r, pp, pa) in [
            (&self.pid, &paper.pid, paper.pid_avg),
            (&self.neuron, &paper.neuron, paper.neuron_avg),
        ] {
            for (k, seg) in r.line_changes().enumerate() {
                let p = pp.get(k);
                let _ = writeln!(
                    s,
                    "{:<8} {:<7} | {:>8.2} {:>8.2} | {:>8} {:>8}",
                    law_name(r.law),
                    k + 1,
                    cm(seg.stats.max_abs()),
                    cm(seg.stats.mean_abs()),
                    p.map_or("-".into(), |p| format!("{:.2}", p.0)),
                    p.map_or("-".into(), |p| format!("{:.2}", p.1)),
                );
            }
            let (m, a) = r.line_change_average();
            let _ = writeln!(
                s,
                "{:<8} {:<7} | {:>8.2} {:>8.2} | {:>8.2} {:>8.2}",
                law_name(r.law),
                "average",
                cm(m),
                cm(a),
                pa.0,
                pa.1
            );
        }
        let (im, ia) = self.improvement();
        let _ = writeln!(
            s,
            "eq 17 improvement neuron vs pid: max {} %, mean {} %   (paper: {:.1} %, {:.1} %)",
            opt(im),
            opt(ia),
            paper.improvement.0,
            paper.improvement.1
        );
        let _ = writeln!(s, "spray rows (not in the paper's tables) / cm");
        for r in [&self.pid, &self.neuron] {
            let (m, a) = r.row_average();
            let rows: Vec<String> = r
                .rows()
                .map(|x| format!("{:.2}/{:.2}", cm(x.stats.max_abs()), cm(x.stats.mean_abs())))
                .collect();
            let _ = writeln!(
                s,
                "{:<8} rows max/mean: {}  average {:.2}/{:.2}",
                law_name(r.law),
                rows.join("  "),
                cm(m),
                cm(a)
            );
        }
        s
    }

    pub fn to_json(&self) -> Value {
        let (table, paper) = paper_sprayer(self.ground, self.shape);
        let law = |r: &SprayerRun, pp: &[(f64, f64); 3], pa: (f64, f64)| {
            let paths: Vec<Value> = r
                .line_changes()
                .enumerate()
                .map(|(k, seg)| {
                    json!({
                        "path": k + 1,
                        "segment": seg.index,
                        "max_abs_cm": cm(seg.stats.max_abs()),
                        "mean_abs_cm": cm(seg.stats.mean_abs()),
                        "paper": pp.get(k).map(|p| json!({"max_abs_cm": p.0, "mean_abs_cm": p.1})),
                    })
                })
                .collect();
            let rows: Vec<Value> = r
                .rows()
                .map(|seg| {
                    json!({
                        "segment": seg.index,
                        "max_abs_cm": cm(seg.stats.max_abs()),
                        "mean_abs_cm": cm(seg.stats.mean_abs()),
                        "pump_on_ticks": seg.pump_on_ticks,
                        "ticks": seg.ticks,
                    })
                })
                .collect();
            let (m, a) = r.line_change_average();
            json!({
                "law": law_name(r.law),
                "completed": r.completed,
                "stop_reason": r.stop_reason,
                "stop_time_s": r.stop_time_s,
                "sim_time_s": r.sim_time_s,
                "pump_on_in_line_change_ticks": r.pump_on_in_line_change,
                "steering_wait_ticks": r.waiting_ticks,
                "steering_wait_mid_segment_ticks": r.mid_segment_wait_ticks,
                "line_changes": paths,
                "average": {"max_abs_cm": cm(m), "mean_abs_cm": cm(a),
                            "paper": {"max_abs_cm": pa.0, "mean_abs_cm": pa.1}},
                "rows": rows,
            })
        };
        let (im, ia) = self.improvement();
        json!({
            "machine": "sprayer",
            "simulated": true,
            "paper_table": table,
            "ground": self.ground.as_str(),
            "field": self.shape.as_str(),
            "speed_m_per_s": self.speed_mps,
            "pid": law(&self.pid, &paper.pid, paper.pid_avg),
            "neuron": law(&self.neuron, &paper.neuron, paper.neuron_avg),
            "eq17_improvement_percent": {"max": im, "mean": ia,
                "paper": {"max": paper.improvement.0, "mean": paper.improvement.1}},
        })
    }
}

/// CSV header of the sprayer time series (column `law`).
pub const SPRAYER_CSV_HEADER: &str = "law,t_s,x_m,y_m,theta_rad,segment,kind,state,pump,d_m,steer_lf_rad,steer_lr_rad,steer_rr_rad,steer_rf_rad,speed_lf_mps,speed_lr_mps,speed_rr_mps,speed_rf_mps\n";

/// One CSV line of a sprayer run (see [`SPRAYER_CSV_HEADER`]).
pub fn write_sprayer_row(
    w: &mut dyn std::io::Write,
    law: crate::sprayer::SprayerLawKind,
    row: &crate::sprayer::SprayerRow,
) -> std::io::Result<()> {
    write!(
        w,
        "{},{},{},{},{},{},{:?},{:?},{},{}",
        law_name(law),
        row.t,
        row.x,
        row.y,
        row.theta,
        row.segment,
        row.kind,
        row.state,
        u8::from(row.pump),
        row.d
    )?;
    for a in row.steer {
        write!(w, ",{a}")?;
    }
    for v in row.speed {
        write!(w, ",{v}")?;
    }
    writeln!(w)
}

/// CSV of both sprayer runs' kept series (column `law`).
pub fn sprayer_csv(runs: &[&SprayerRun]) -> String {
    let mut out = SPRAYER_CSV_HEADER.as_bytes().to_vec();
    for r in runs {
        for row in &r.series {
            // writing into a Vec cannot fail
            let _ = write_sprayer_row(&mut out, r.law, row);
        }
    }
    String::from_utf8(out).unwrap_or_default()
}
