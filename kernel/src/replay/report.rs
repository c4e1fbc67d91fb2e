//! The replay report as text: summary, first divergence, the per-signal table when
//! commands differ, and the replay speed.

use std::fmt::Write as _;

use super::{ReplayReport, table};

/// The report for a terminal.
pub fn text_report(r: &ReplayReport) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "replayed {} cycles ({} kernel run(s), {} segment(s), config: {})",
        r.cycles, r.runs, r.segments, r.config
    );
    if r.starts_mid_run {
        let _ = writeln!(
            s,
            "warning: the recording starts after the kernel did (first cycle is not 1): the core's state at the start is not known"
        );
    }
    if r.trace_gaps > 0 {
        let _ = writeln!(
            s,
            "warning: {} cycle trace(s) missing (recorder drops)",
            r.trace_gaps
        );
    }
    let _ = writeln!(
        s,
        "commands compared: {} (differing: {}, not recorded: {})",
        r.commands_compared, r.commands_differing, r.commands_unrecorded
    );
    match &r.first_divergence {
        None if r.identical => {
            let _ = writeln!(s, "result: IDENTICAL (every command bit for bit)");
        }
        None => {
            let _ = writeln!(
                s,
                "result: NOTHING COMPARED (no recorded command matches a trace)"
            );
        }
        Some(d) => {
            let _ = writeln!(
                s,
                "result: DIFFERENT; first divergence at cycle seq {} (t = {:.3} s, log_time {} ns): {}",
                d.seq, d.t_s, d.log_time_ns, d.signal
            );
            s.push('\n');
            s.push_str(&table(&r.signals));
            s.push('\n');
        }
    }
    let _ = writeln!(
        s,
        "speed: {:.0} cycles/s, {:.1} s of recording in {:.3} s ({:.0}x real time; reading the files took {:.3} s more)",
        r.cycles_per_s, r.recorded_s, r.replay_s, r.speedup, r.read_s
    );
    s
}
