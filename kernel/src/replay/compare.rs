//! Recorded vs replayed commands: whole messages bit for bit, and per signal (drive
//! setpoints per drive, Hz signed by direction, 0 when not running; wheel angles, rad,
//! and speeds, m/s; pump on, 0/1) the differences in the signal's unit. Times are
//! wall seconds from the first replayed cycle's wake-up.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use fieldctl_histio::lines::{Series, document, panel};
use fieldctl_ipc::msg::{Direction, DriveCommand, PumpCommand, SteeringCommand};
use fieldctl_ipc::wire::Wire;

/// The first cycle whose commands differ.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Divergence {
    /// The cycle's (and its commands') `seq`.
    pub seq: u64,
    /// Wall seconds from the first replayed cycle.
    pub t_s: f64,
    /// The trace's `log_time` (recording time, ns), to find the moment in a viewer.
    pub log_time_ns: u64,
    /// What differs first: a signal (`drive/bus0/2 Hz`) or a message field.
    pub signal: String,
}

/// The differences of one signal over the replay.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct SignalDiff {
    pub signal: String,
    /// Cycles the signal was compared on.
    pub compared: u64,
    /// Of those, cycles where it differs.
    pub differing: u64,
    pub max_abs: f64,
    pub mean_abs: f64,
    pub rms: f64,
    /// When it first differs, wall s from the first replayed cycle.
    pub first_diff_s: Option<f64>,
}

#[derive(Default)]
struct Acc {
    compared: u64,
    differing: u64,
    max_abs: f64,
    sum_abs: f64,
    sum_sq: f64,
    first: Option<f64>,
    /// (t, recorded, replayed), when a plot is asked for.
    series: Vec<(f64, f64, f64)>,
}

/// Accumulates the comparison of every cycle.
#[derive(Default)]
pub(crate) struct Comparison {
    signals: BTreeMap<String, Acc>,
    keep_series: bool,
    pub compared: u64,
    pub differing: u64,
    pub unrecorded: u64,
    pub first: Option<Divergence>,
}

/// The named signals of a message, in the signal's unit.
fn drive_signals(bus: &str, m: &DriveCommand, out: &mut Vec<(String, f64)>) {
    for d in m.active() {
        let sign = if d.direction == Direction::Reverse.code() {
            -1.0
        } else {
            1.0
        };
        let v = if d.run == 1 {
            sign * f64::from(d.freq_hz)
        } else {
            0.0
        };
        out.push((format!("drive/{bus}/{} Hz", d.drive_id), v));
    }
}

fn steer_signals(m: &SteeringCommand, out: &mut Vec<(String, f64)>) {
    for (i, w) in m.wheels.iter().enumerate() {
        out.push((format!("wheel{i} angle rad"), f64::from(w.angle_rad)));
        out.push((format!("wheel{i} speed m/s"), f64::from(w.speed_mps)));
    }
}

fn pump_signals(m: &PumpCommand, out: &mut Vec<(String, f64)>) {
    out.push(("pump on".to_owned(), f64::from(m.on)));
}

/// One cycle's messages, recorded (None: not recorded) and replayed.
pub(crate) struct Cycle<'a> {
    pub seq: u64,
    pub t_s: f64,
    pub log_time_ns: u64,
    pub drive: &'a [(&'a str, Option<DriveCommand>, DriveCommand)],
    pub steer: Option<(Option<SteeringCommand>, SteeringCommand)>,
    pub pump: (Option<PumpCommand>, PumpCommand),
}

impl Comparison {
    pub fn new(keep_series: bool) -> Self {
        Self {
            keep_series,
            ..Default::default()
        }
    }

    /// Compare one cycle's commands (whole messages, then per signal).
    pub fn cycle(&mut self, c: &Cycle<'_>) {
        let (mut rec, mut rep) = (Vec::new(), Vec::new());
        let mut first_field: Option<String> = None;
        let mut whole = |name: &str, r: Option<&[u8]>, p: &[u8], s: &mut Self| {
            let Some(r) = r else {
                s.unrecorded += 1;
                return;
            };
            s.compared += 1;
            if r != p {
                s.differing += 1;
                first_field.get_or_insert_with(|| name.to_owned());
            }
        };
        for (bus, r, p) in c.drive {
            whole(
                &format!("drive/{bus}/cmd"),
                r.as_ref().map(Wire::as_bytes),
                p.as_bytes(),
                self,
            );
            if let Some(r) = r {
                drive_signals(bus, r, &mut rec);
                drive_signals(bus, p, &mut rep);
            }
        }
        if let Some((r, p)) = &c.steer {
            whole(
                "steer/cmd",
                r.as_ref().map(Wire::as_bytes),
                p.as_bytes(),
                self,
            );
            if let Some(r) = r {
                steer_signals(r, &mut rec);
                steer_signals(p, &mut rep);
            }
        }
        let (r, p) = &c.pump;
        whole(
            "pump/cmd",
            r.as_ref().map(Wire::as_bytes),
            p.as_bytes(),
            self,
        );
        if let Some(r) = r {
            pump_signals(r, &mut rec);
            pump_signals(p, &mut rep);
        }
        let mut first_signal = None;
        self.signals_of(c.t_s, &rec, &rep, &mut first_signal);
        if self.first.is_none()
            && let Some(field) = first_field
        {
            self.first = Some(Divergence {
                seq: c.seq,
                t_s: c.t_s,
                log_time_ns: c.log_time_ns,
                // a signal if one differs, else the message (a header field: seq,
                // stamps, epoch)
                signal: first_signal.unwrap_or(field),
            });
        }
    }

    fn signals_of(
        &mut self,
        t: f64,
        rec: &[(String, f64)],
        rep: &[(String, f64)],
        first: &mut Option<String>,
    ) {
        let rep: BTreeMap<&str, f64> = rep.iter().map(|(k, v)| (k.as_str(), *v)).collect();
        for (name, r) in rec {
            // a setpoint the replay does not have at all (another drive table) is NaN
            let p = rep.get(name.as_str()).copied().unwrap_or(f64::NAN);
            let a = self.signals.entry(name.clone()).or_default();
            let d = (p - r).abs();
            a.compared += 1;
            if p.to_bits() != r.to_bits() {
                a.differing += 1;
                a.first.get_or_insert(t);
                first.get_or_insert_with(|| name.clone());
            }
            if d.is_finite() {
                a.max_abs = a.max_abs.max(d);
                a.sum_abs += d;
                a.sum_sq += d * d;
            }
            if self.keep_series {
                a.series.push((t, *r, p));
            }
        }
    }

    /// The per-signal table, in signal order.
    pub fn signals(&self) -> Vec<SignalDiff> {
        self.signals
            .iter()
            .map(|(name, a)| {
                let n = a.compared.max(1) as f64;
                SignalDiff {
                    signal: name.clone(),
                    compared: a.compared,
                    differing: a.differing,
                    max_abs: a.max_abs,
                    mean_abs: a.sum_abs / n,
                    rms: (a.sum_sq / n).sqrt(),
                    first_diff_s: a.first,
                }
            })
            .collect()
    }

    /// The plot of the main signal recorded vs replayed: the one that differs most
    /// (else the first), over time. None without kept series.
    pub fn plot(&self) -> Option<String> {
        let (name, a) = self
            .signals
            .iter()
            .filter(|(_, a)| !a.series.is_empty())
            .max_by(|x, y| x.1.max_abs.total_cmp(&y.1.max_abs))?;
        let rec: Vec<(f64, f64)> = a.series.iter().map(|&(t, r, _)| (t, r)).collect();
        let rep: Vec<(f64, f64)> = a.series.iter().map(|&(t, _, p)| (t, p)).collect();
        let diff: Vec<(f64, f64)> = a.series.iter().map(|&(t, r, p)| (t, p - r)).collect();
        let mut body = String::new();
        let (unit, title) = match name.rsplit_once(' ') {
            Some((_, u)) => (u, name.as_str()),
            None => ("", name.as_str()),
        };
        panel(
            &mut body,
            (0.0, 0.0, 900.0, 340.0),
            &format!("{title}: recorded vs replayed"),
            "time from the first cycle, s (wall)",
            unit,
            &[
                Series {
                    label: "recorded".into(),
                    points: &rec,
                },
                Series {
                    label: "replayed".into(),
                    points: &rep,
                },
            ],
            false,
        );
        panel(
            &mut body,
            (0.0, 340.0, 900.0, 220.0),
            "replayed - recorded",
            "time from the first cycle, s (wall)",
            unit,
            &[Series {
                label: "difference".into(),
                points: &diff,
            }],
            false,
        );
        Some(document(900.0, 560.0, &body))
    }
}

/// The per-signal table as text.
pub fn table(signals: &[SignalDiff]) -> String {
    let mut s = String::new();
    let w = signals
        .iter()
        .map(|d| d.signal.len())
        .max()
        .unwrap_or(6)
        .max(6);
    let _ = writeln!(
        s,
        "{:<w$}  {:>8}  {:>8}  {:>10}  {:>10}  {:>10}  {:>10}",
        "signal", "cycles", "differ", "max|d|", "mean|d|", "rms", "first s"
    );
    for d in signals {
        let first = d.first_diff_s.map_or("-".to_owned(), |t| format!("{t:.2}"));
        let _ = writeln!(
            s,
            "{:<w$}  {:>8}  {:>8}  {:>10.4}  {:>10.4}  {:>10.4}  {:>10}",
            d.signal, d.compared, d.differing, d.max_abs, d.mean_abs, d.rms, first
        );
    }
    s
}
