//! A run's true outcome, pure: "completed" only when the kernel ended the job on its
//! planned course and the field (the `finish_with` process, a simulated world) agrees.
//!
//! - The kernel ends the job on its *measured* position (`KernelMode::Done`, with
//!   `route_done_m` at that moment); it goes on reporting the measured position while
//!   the machine stands.
//! - The field ends on its *true* position and says how in its end file
//!   (`<run_dir>/field.end`, the process's `end_file`: `ending`, `covered`, `x_m`,
//!   `distance_m`, `tolerance_m`, `signal`; docs/simulator.md) and its exit status (0
//!   course covered, 2 time limit, 128 + N ended by signal N).
//! - They agree when the field's true x and the kernel's measured x of the standing
//!   machine differ by at most the field's stated `tolerance_m` (3 sigma of the
//!   receivers' position noise: 0.05 m for the shipped scenario). Both stand at the
//!   same place then, so the difference is one fix's noise; the kernel's x at its end
//!   decision is shown too (the machine coasts a little after it).
//!
//! Anything else is not completed, and named: a field ended by a signal or exiting
//! before the kernel ended the job, a child ended by a signal the supervisor did not
//! send (a crash, an outside kill), a kernel that never ended the job, a disagreement.

use std::fmt;

/// The kernel's end of the job, from its status (`KernelMode::Done`).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct KernelEnd {
    /// Measured x (route done) when it reported Done, m.
    pub decided_x_m: Option<f64>,
    /// Its newest measured x, m (the standing machine at the end of the run).
    pub last_x_m: Option<f64>,
    /// The planned course (`route_total_m`), m.
    pub course_m: Option<f64>,
}

/// How the field process ended.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct FieldExit {
    pub code: Option<i32>,
    pub signal: Option<i32>,
    /// It exited before the kernel reported Done.
    pub before_kernel_done: bool,
    /// It was still running when the run ended and the supervisor stopped it.
    pub stopped_by_supervisor: bool,
}

/// The field's end file.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct FieldEnd {
    pub ending: String,
    pub covered: bool,
    pub x_m: Option<f64>,
    pub distance_m: Option<f64>,
    pub tolerance_m: Option<f64>,
    pub signal: Option<i32>,
}

/// The end file could not be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EndFileError {
    #[error("line {line}: {text:?} is not `key = value`")]
    Syntax { line: usize, text: String },
    #[error("{key} = {value:?}: {expected}")]
    Value {
        key: String,
        value: String,
        expected: &'static str,
    },
    #[error("no `ending` line")]
    NoEnding,
}

impl FieldEnd {
    /// Parses the field's end file (`key = value` lines, `#` comments; unknown keys
    /// are ignored so a newer field can say more).
    pub fn parse(text: &str) -> Result<Self, EndFileError> {
        let mut e = FieldEnd::default();
        let mut ending = None;
        for (n, raw) in text.lines().enumerate() {
            let l = raw.trim();
            if l.is_empty() || l.starts_with('#') {
                continue;
            }
            let Some((k, v)) = l.split_once('=') else {
                return Err(EndFileError::Syntax {
                    line: n + 1,
                    text: raw.to_string(),
                });
            };
            let (k, v) = (k.trim(), v.trim());
            let bad = |expected| EndFileError::Value {
                key: k.to_string(),
                value: v.to_string(),
                expected,
            };
            let num = || {
                v.parse::<f64>()
                    .ok()
                    .filter(|x| x.is_finite())
                    .ok_or_else(|| bad("a finite number"))
            };
            match k {
                "ending" => match v {
                    "completed" | "time_limit" | "interrupted" => ending = Some(v.to_string()),
                    _ => return Err(bad("completed, time_limit or interrupted")),
                },
                "covered" => {
                    e.covered = v.parse().map_err(|_| bad("true or false"))?;
                }
                "x_m" => e.x_m = Some(num()?),
                "distance_m" => e.distance_m = Some(num()?),
                "tolerance_m" => e.tolerance_m = Some(num()?),
                "signal" => {
                    e.signal = Some(
                        v.parse::<i32>()
                            .ok()
                            .filter(|s| (1..=64).contains(s))
                            .ok_or_else(|| bad("a signal number 1 ..= 64"))?,
                    );
                }
                _ => {}
            }
        }
        e.ending = ending.ok_or(EndFileError::NoEnding)?;
        Ok(e)
    }

    /// `0.41 of 40 m`, or empty without a position.
    fn at(&self) -> String {
        match (self.x_m, self.distance_m) {
            (Some(x), Some(d)) => format!(" at {x:.2} of {d} m"),
            (Some(x), None) => format!(" at x = {x:.3} m"),
            _ => String::new(),
        }
    }
}

/// What the run's end is judged from.
#[derive(Debug, Clone, Default)]
pub struct OutcomeInput {
    /// The `finish_with` process (the field), if the run is scripted to end with it.
    pub field_name: Option<String>,
    /// None: the kernel never reported Done.
    pub kernel: Option<KernelEnd>,
    /// How the field process ended (None: never started, or no field).
    pub field_exit: Option<FieldExit>,
    /// Its end file: None if the process has no `end_file`, Some(Err) if it is
    /// configured but missing or unreadable.
    pub field_end: Option<Result<FieldEnd, String>>,
    /// Children ended by a signal the supervisor did not send (a crash or an outside
    /// kill), each named (`rtk2 (signal 9) after 12.3 s`), the field excluded.
    pub foreign_signals: Vec<String>,
    /// Why the run ended (`job done`, `shutdown requested`, ...).
    pub ended_by: String,
    /// A failure the loop already named (e.g. a field that is not restarted).
    pub failure: Option<String>,
}

/// The outcome of a run.
#[derive(Debug, Clone, PartialEq)]
pub enum RunOutcome {
    /// The kernel ended the job on its course and the field agrees.
    Completed(String),
    /// A run that was not scripted to end (no `finish_with`) and ended without the job
    /// done: by shutdown or signal, as an operator ends a real machine's run.
    Ended(String),
    /// Not completed, and why.
    NotCompleted(String),
}

impl RunOutcome {
    pub fn completed(&self) -> bool {
        matches!(self, RunOutcome::Completed(_))
    }
    /// Whether the supervisor exits non-zero for it.
    pub fn failed(&self) -> bool {
        matches!(self, RunOutcome::NotCompleted(_))
    }
}

/// `outcome: completed: ...`: the report's outcome line (scripts grep for it).
impl fmt::Display for RunOutcome {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            RunOutcome::Completed(d) => write!(f, "outcome: completed: {d}"),
            RunOutcome::Ended(d) => write!(f, "outcome: ended: {d}"),
            RunOutcome::NotCompleted(d) => write!(f, "outcome: NOT COMPLETED: {d}"),
        }
    }
}

fn signal_name(s: i32) -> String {
    match s {
        libc::SIGTERM => "signal 15, SIGTERM".into(),
        libc::SIGKILL => "signal 9, SIGKILL".into(),
        libc::SIGINT => "signal 2, SIGINT".into(),
        libc::SIGSEGV => "signal 11, SIGSEGV".into(),
        libc::SIGABRT => "signal 6, SIGABRT".into(),
        s => format!("signal {s}"),
    }
}

/// Judges the run.
pub fn judge(i: &OutcomeInput) -> RunOutcome {
    use RunOutcome::*;
    let not = |s: String| NotCompleted(s);
    let Some(field) = &i.field_name else {
        // no field to agree with: the kernel's word
        if let Some(f) = &i.failure {
            return not(f.clone());
        }
        if !i.foreign_signals.is_empty() {
            return not(format!(
                "ended by a signal not sent by the supervisor: {}",
                i.foreign_signals.join(", ")
            ));
        }
        return match &i.kernel {
            Some(k) => Completed(match k.decided_x_m {
                Some(x) => format!("the kernel ended the job at x = {x:.3} m"),
                None => "the kernel ended the job".into(),
            }),
            None => Ended(format!("{} before the job was done", i.ended_by)),
        };
    };
    let end = match &i.field_end {
        Some(Ok(e)) => Some(e),
        _ => None,
    };
    let at = end.map(FieldEnd::at).unwrap_or_default();
    if let Some(x) = &i.field_exit
        && !x.stopped_by_supervisor
    {
        // the field ended by itself (or was killed from outside)
        let signal = x.signal.or_else(|| {
            // it caught the signal, wrote its end file and exited 128 + N
            x.code.filter(|c| *c > 128).and(end.and_then(|e| e.signal))
        });
        let when = if x.before_kernel_done || i.kernel.is_none() {
            " early"
        } else {
            " after the kernel ended the job"
        };
        if let Some(s) = signal {
            return not(format!("{field} exited{when} ({}){at}", signal_name(s)));
        }
        match x.code {
            Some(0) => {}
            Some(2) => return not(format!("{field} reached its time limit (exit 2){at}")),
            Some(c) => return not(format!("{field} exited{when} with status {c}{at}")),
            None => return not(format!("{field} ended without an exit status{at}")),
        }
        if x.before_kernel_done || i.kernel.is_none() {
            return not(format!(
                "{field} exited before the kernel ended the job{at}"
            ));
        }
    }
    if let Some(f) = &i.failure {
        return not(f.clone());
    }
    if !i.foreign_signals.is_empty() {
        return not(format!(
            "ended by a signal not sent by the supervisor: {}",
            i.foreign_signals.join(", ")
        ));
    }
    let Some(k) = &i.kernel else {
        return not(format!("the kernel did not end the job ({})", i.ended_by));
    };
    let decided = k
        .decided_x_m
        .map_or("?".to_string(), |x| format!("x = {x:.3} m"));
    // Where both say the machine stands: the kernel's newest measured x and the
    // field's true x.
    let agreement = match (end, k.last_x_m.or(k.decided_x_m)) {
        (Some(e), Some(kx)) => match (e.x_m, e.tolerance_m) {
            (Some(fx), Some(tol)) => {
                let d = (kx - fx).abs();
                if d > tol + 1e-9 {
                    return not(format!(
                        "kernel ended the job at {decided} (measured {kx:.3} m at the end), \
                         field at {fx:.3} m: disagree beyond {tol} m ({:.3} m apart)",
                        d
                    ));
                }
                Some(format!(
                    "kernel ended the job at {decided} (measured {kx:.3} m at the end), \
                     field at {fx:.3} m: agree within {tol} m"
                ))
            }
            _ => None,
        },
        _ => None,
    };
    match &i.field_end {
        Some(Err(e)) => return not(format!("{field} end file: {e}")),
        Some(Ok(e)) if !e.covered => {
            return not(format!(
                "kernel ended the job at {decided}, but {field} did not cover its course{at} \
                 (its ending: {})",
                e.ending
            ));
        }
        _ => {}
    }
    if let Some(x) = &i.field_exit
        && x.stopped_by_supervisor
    {
        return not(format!(
            "kernel ended the job at {decided}, but {field} did not end its run by itself \
             (stopped by the supervisor: {}){at}",
            i.ended_by
        ));
    }
    Completed(agreement.unwrap_or_else(|| format!("kernel ended the job at {decided}")))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn field_end(text: &str) -> Option<Result<FieldEnd, String>> {
        Some(FieldEnd::parse(text).map_err(|e| e.to_string()))
    }

    const DONE_3M: &str = "ending = completed\ncovered = true\nexit_code = 0\nx_m = 3.0040\ndistance_m = 3\ntolerance_m = 0.05\n";

    fn scripted() -> OutcomeInput {
        OutcomeInput {
            field_name: Some("field".into()),
            kernel: Some(KernelEnd {
                decided_x_m: Some(3.001),
                last_x_m: Some(3.012),
                course_m: Some(3.0),
            }),
            field_exit: Some(FieldExit {
                code: Some(0),
                ..Default::default()
            }),
            field_end: field_end(DONE_3M),
            ended_by: "job done".into(),
            ..Default::default()
        }
    }

    #[test]
    fn kernel_done_and_the_field_agreeing_is_completed() {
        let o = judge(&scripted());
        assert!(o.completed(), "{o}");
        assert_eq!(
            o.to_string(),
            "outcome: completed: kernel ended the job at x = 3.001 m (measured 3.012 m at the end), \
             field at 3.004 m: agree within 0.05 m"
        );
    }

    #[test]
    fn a_field_ended_by_sigterm_is_named_with_where_it_was() {
        let mut i = scripted();
        i.kernel = None;
        i.field_exit = Some(FieldExit {
            code: Some(143),
            before_kernel_done: true,
            ..Default::default()
        });
        i.field_end = field_end(
            "ending = interrupted\ncovered = false\nsignal = 15\nx_m = 0.4113\ndistance_m = 40\ntolerance_m = 0.05\n",
        );
        i.failure = Some("field (simulation) exited (exit 143) and is not restarted".into());
        let o = judge(&i);
        assert!(o.failed());
        assert_eq!(
            o.to_string(),
            "outcome: NOT COMPLETED: field exited early (signal 15, SIGTERM) at 0.41 of 40 m"
        );
        // killed outright (no end file): the OS's signal
        i.field_exit = Some(FieldExit {
            signal: Some(9),
            before_kernel_done: true,
            ..Default::default()
        });
        i.field_end = Some(Err("missing".into()));
        assert_eq!(
            judge(&i).to_string(),
            "outcome: NOT COMPLETED: field exited early (signal 9, SIGKILL)"
        );
    }

    #[test]
    fn a_field_that_exits_0_before_the_kernel_ends_the_job_is_not_completed() {
        let mut i = scripted();
        i.kernel = None;
        i.field_exit = Some(FieldExit {
            code: Some(0),
            before_kernel_done: true,
            ..Default::default()
        });
        i.field_end = field_end(
            "ending = completed\ncovered = true\nx_m = 2.9600\ndistance_m = 3\ntolerance_m = 0.05\n",
        );
        assert_eq!(
            judge(&i).to_string(),
            "outcome: NOT COMPLETED: field exited before the kernel ended the job at 2.96 of 3 m"
        );
    }

    #[test]
    fn the_kernel_and_the_field_disagreeing_is_named() {
        let mut i = scripted();
        // the kernel measured 3.004 at the end; the field stood at 2.950 (5.4 cm apart)
        i.kernel = Some(KernelEnd {
            decided_x_m: Some(3.0),
            last_x_m: Some(3.004),
            course_m: Some(3.0),
        });
        i.field_exit = Some(FieldExit {
            code: Some(143),
            stopped_by_supervisor: true,
            ..Default::default()
        });
        i.field_end = field_end(
            "ending = interrupted\ncovered = true\nsignal = 15\nx_m = 2.9500\ndistance_m = 3\ntolerance_m = 0.05\n",
        );
        i.ended_by = "a safe stop left unanswered (end_after_stop_s)".into();
        assert_eq!(
            judge(&i).to_string(),
            "outcome: NOT COMPLETED: kernel ended the job at x = 3.000 m (measured 3.004 m at the end), \
             field at 2.950 m: disagree beyond 0.05 m (0.054 m apart)"
        );
        // within the tolerance but the field never ended by itself: still not completed
        i.field_end = field_end(
            "ending = interrupted\ncovered = true\nsignal = 15\nx_m = 2.9800\ndistance_m = 3\ntolerance_m = 0.05\n",
        );
        let o = judge(&i);
        assert!(o.failed());
        assert!(
            o.to_string().contains("did not end its run by itself"),
            "{o}"
        );
    }

    #[test]
    fn the_2_9917_m_end_of_the_soak_is_a_completion_within_the_tolerance() {
        // the kernel ended on a measured 3.000 m; the field's true x 2.9917 m is 0.8 cm
        // short, inside the field's 5 cm: it covered its course and exited 0
        let mut i = scripted();
        i.kernel = Some(KernelEnd {
            decided_x_m: Some(3.0003),
            last_x_m: Some(3.0051),
            course_m: Some(3.0),
        });
        i.field_end = field_end(
            "ending = completed\ncovered = true\nx_m = 2.9917\ndistance_m = 3\ntolerance_m = 0.05\n",
        );
        assert!(judge(&i).completed(), "{}", judge(&i));
    }

    #[test]
    fn no_job_end_and_foreign_signals() {
        let mut i = scripted();
        i.kernel = None;
        i.field_exit = Some(FieldExit {
            code: Some(143),
            stopped_by_supervisor: true,
            ..Default::default()
        });
        i.ended_by = "shutdown requested".into();
        assert_eq!(
            judge(&i).to_string(),
            "outcome: NOT COMPLETED: the kernel did not end the job (shutdown requested)"
        );
        // a crashed bridge, even if the job then completed
        let mut i = scripted();
        i.foreign_signals = vec!["rtk2 (signal 11, SIGSEGV) after 12.3 s".into()];
        assert!(
            judge(&i).to_string().contains("rtk2 (signal 11"),
            "{}",
            judge(&i)
        );
        assert!(judge(&i).failed());
        // a real machine's run (no finish_with) ended by the operator: not a failure
        let i = OutcomeInput {
            ended_by: "shutdown requested".into(),
            ..Default::default()
        };
        let o = judge(&i);
        assert!(!o.failed() && !o.completed(), "{o}");
        assert_eq!(
            o.to_string(),
            "outcome: ended: shutdown requested before the job was done"
        );
    }

    #[test]
    fn end_file_errors_are_specific() {
        assert_eq!(
            FieldEnd::parse("covered = true\n"),
            Err(EndFileError::NoEnding)
        );
        assert!(
            FieldEnd::parse("ending = done\n")
                .unwrap_err()
                .to_string()
                .contains("completed, time_limit or interrupted")
        );
        assert!(
            FieldEnd::parse("ending = completed\nx_m = nan\n")
                .unwrap_err()
                .to_string()
                .starts_with("x_m = \"nan\"")
        );
        assert!(matches!(
            FieldEnd::parse("ending completed"),
            Err(EndFileError::Syntax { line: 1, .. })
        ));
        let e = FieldEnd::parse("# c\nending = time_limit\nnew_key = 1\nsignal = 15\n").unwrap();
        assert_eq!(e.ending, "time_limit");
        assert_eq!(e.signal, Some(15));
    }
}
