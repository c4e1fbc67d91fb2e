//! Text rendering for the operator CLI: the `status` view, the kernel's latency summaries
//! and a percentile table from a `.hgrm` file. Latencies in ms, errors in cm.

use std::fmt::Write as _;

use crate::control::{HistSummary, Status};
use crate::latency::LatencyError;
use crate::safety::SafetyState;

/// Names of the heartbeat health bits set in `bits` (`fieldctl_ipc::health`), comma
/// separated; bits this view does not know are shown in hex.
pub fn health_names(bits: u32) -> String {
    use fieldctl_ipc::health as h;
    const NAMES: [(u32, &str); 14] = [
        (h::OK, "ok"),
        (h::DEGRADED, "degraded"),
        (h::RT_DEGRADED, "rt-degraded"),
        (h::OVERRUN, "overrun"),
        (h::STALE_INPUT, "stale-input"),
        (h::DEVICE_FAULT, "device-fault"),
        (h::STOPPING, "stopping"),
        (h::FORGED_SAFETY, "forged-safety"),
        (h::FORGED_INPUT, "forged-input"),
        (h::IMPLAUSIBLE_INPUT, "implausible-input"),
        (h::DROPPING_INPUT, "dropping-input"),
        (h::PEER_TAKEOVER, "peer-takeover"),
        (h::LATE_SETPOINT, "late-setpoint"),
        (h::CLOCK_AHEAD, "clock-ahead"),
    ];
    let mut out: Vec<String> = NAMES
        .iter()
        .filter(|(b, _)| bits & b != 0)
        .map(|(_, n)| (*n).to_string())
        .collect();
    let known = NAMES.iter().fold(0, |a, (b, _)| a | b);
    if bits & !known != 0 {
        out.push(format!("{:#x}", bits & !known));
    }
    out.join(", ")
}

/// The `fieldctl status` screen.
pub fn render(st: &Status) -> String {
    let mut s = String::new();
    let safety = match &st.safety {
        SafetyState::Armed { since_ms } => format!("ARMED since {:.1} s", *since_ms as f64 / 1e3),
        SafetyState::SafeStopped { cause, since_ms } => {
            format!(
                "SAFE-STOPPED (latched) since {:.1} s: {cause}",
                *since_ms as f64 / 1e3
            )
        }
    };
    let _ = writeln!(
        s,
        "{} [{}] {}  K={}  budget {:.1} ms wall  up {:.1} s",
        st.name,
        st.instance,
        st.machine,
        st.time_scale,
        st.budget_ms,
        st.uptime_ms as f64 / 1e3
    );
    let _ = writeln!(s, "safety: {safety}");
    if let Some(why) = &st.arm {
        let _ = writeln!(s, "arming: {why}");
    }
    if st.active.is_empty() {
        let _ = writeln!(
            s,
            "active stop causes: none{}",
            if st.arm.is_none() {
                " (arming allowed)"
            } else {
                ""
            }
        );
    } else {
        for c in &st.active {
            let _ = writeln!(s, "active stop cause: {c}");
        }
    }
    let _ = writeln!(
        s,
        "\n{:<14} {:<7} {:>8} {:<11} {:>8} {:>8}  exec",
        "process", "kind", "pid", "state", "restarts", "hb age"
    );
    for p in &st.processes {
        let _ = writeln!(
            s,
            "{:<14} {:<7} {:>8} {:<11} {:>8} {:>8}  {}",
            p.name,
            p.kind,
            p.pid.map_or("-".into(), |x| x.to_string()),
            p.state,
            p.restarts,
            p.heartbeat_age_ms.map_or("-".into(), |x| format!("{x} ms")),
            p.exec
        );
        // Anything besides OK on the newest heartbeat, by name, on its own line so
        // the table stays as it is (an input refusing implausible fixes, a peer
        // takeover, a degraded link...).
        if let Some(h) = p.health.filter(|h| h & !fieldctl_ipc::health::OK != 0) {
            let _ = writeln!(s, "{:<14} health: {}", "", health_names(h));
        }
        // message authentication: what the process refused (a forger on one of its
        // services, or old samples), by count and service
        if p.auth_refused > 0 || p.auth_stale > 0 {
            let _ = writeln!(
                s,
                "{:<14} refused: {} forged/replayed (last on {}), {} stale",
                "",
                p.auth_refused,
                p.auth_topic.as_deref().unwrap_or("-"),
                p.auth_stale
            );
        }
    }
    if !st.inputs.is_empty() {
        let _ = writeln!(
            s,
            "\n{:<20} {:>10} {:>8}  epoch clock",
            "input", "age", "errors"
        );
        for i in &st.inputs {
            let _ = writeln!(
                s,
                "{:<20} {:>10} {:>8}  {}",
                i.name,
                i.age_ms.map_or("-".into(), |x| format!("{x} ms")),
                i.errors,
                i.clock.as_deref().unwrap_or("-")
            );
        }
    }
    if let Some(k) = &st.kernel {
        let _ = writeln!(
            s,
            "\nkernel: {} plant t={:.1} s  cycles {}  overruns {}  missed periods {}{}{}",
            k.mode,
            k.plant_time_s,
            k.cycles,
            k.overruns,
            k.missed_periods,
            k.lateral_error_m
                .map_or(String::new(), |e| format!("  e_lat {:+.1} cm", e * 100.0)),
            k.heading_error_deg
                .map_or(String::new(), |e| format!("  e_head {e:+.2} deg")),
        );
    }
    if !st.towers.is_empty() {
        let _ = writeln!(
            s,
            "{:<6} {:>10} {:>12} {:<10}",
            "tower", "age", "sync err", "fix"
        );
        for t in &st.towers {
            let _ = writeln!(
                s,
                "{:<6} {:>10} {:>12} {:<10}",
                t.tower,
                t.sample_age_ms.map_or("-".into(), |x| format!("{x:.1} ms")),
                t.sync_error_m
                    .map_or("-".into(), |e| format!("{:+.1} cm", e * 100.0)),
                t.fix.as_deref().unwrap_or("-"),
            );
        }
    }
    if let Some(k) = &st.kernel_latency {
        s += &kernel_latency(k);
    }
    if let Some(h) = &st.safety_republish {
        let _ = writeln!(
            s,
            "\nsafety re-publish interval (every 20 ms): p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms ({} publications)",
            h.p50_ms, h.p99_ms, h.max_ms, h.count
        );
    }
    if !st.swaps.is_empty() {
        let _ = writeln!(s, "\nhot swaps:");
        for w in &st.swaps {
            let _ = writeln!(
                s,
                "  {} {} {} gap {} ms{}",
                w.bridge,
                w.mode,
                if w.ok { "ok" } else { "FAILED" },
                w.gap_ms.map_or("-".into(), |g| format!("{g:.1}")),
                if w.ok {
                    String::new()
                } else {
                    format!(" ({})", w.message)
                }
            );
        }
    }
    if let Some(r) = &st.recording {
        s += &recording(r);
    }
    s
}

/// The flight recorder's line: current file, counts, and what is wrong.
pub fn recording(r: &crate::control::RecordingView) -> String {
    let mut s = format!(
        "\nrecording: {} ({} messages, {} dropped, {:.1} MB) in {}\n",
        r.file.as_deref().unwrap_or("-"),
        r.messages,
        r.dropped,
        r.bytes_written as f64 / 1e6,
        r.dir.as_deref().unwrap_or("?"),
    );
    if let Some(w) = &r.warning {
        s += &format!("  WARNING: {w}\n");
    }
    s
}

/// The kernel's last `LatencySnapshot`, one row per histogram.
pub fn kernel_latency(k: &[HistSummary]) -> String {
    // (wire kind, label), in the order a sample travels; the stages' distributions are
    // recorded separately, so their percentiles do not add up to the end-to-end row.
    const ROWS: [(&str, &str); 8] = [
        ("WakeLateness", "loop wake-up lateness"),
        ("StepCompute", "4 kernel step"),
        ("StageLink", "1 link: epoch -> bridge rx"),
        ("StageBridge", "2 bridge: rx -> publish"),
        ("StageIpcWait", "3 IPC + kernel wait"),
        ("StageBus", "5 bus: command -> drive ack"),
        ("SampleAge", "sample age at use"),
        ("SensorToActuator", "END TO END: epoch -> ack"),
    ];
    let mut s = String::new();
    let _ = writeln!(
        s,
        "\nkernel histograms, whole run (since the kernel's first cycle), ms\n{:<30} {:>9} {:>9} {:>9} {:>9} {:>10}",
        "", "p50", "p99", "p99.9", "max", "count"
    );
    let row = |s: &mut String, label: &str, h: &HistSummary| {
        let _ = writeln!(
            s,
            "{:<30} {:>9.3} {:>9.3} {:>9.3} {:>9.3} {:>10}",
            label, h.p50_ms, h.p99_ms, h.p999_ms, h.max_ms, h.count
        );
    };
    for (kind, label) in ROWS {
        if let Some(h) = k.iter().find(|h| h.kind == kind) {
            row(&mut s, label, h);
        }
    }
    for h in k
        .iter()
        .filter(|h| ROWS.iter().all(|(kind, _)| *kind != h.kind))
    {
        row(&mut s, &h.kind, h);
    }
    s
}

/// Percentile table from a `.hgrm` percentile distribution (`Value Percentile TotalCount
/// 1/(1-Percentile)` rows, values in the file's unit).
pub fn hgrm_table(name: &str, text: &str) -> Result<String, LatencyError> {
    let mut rows: Vec<(f64, f64, u64)> = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let l = line.trim();
        if l.is_empty() || l.starts_with('#') || l.starts_with("Value") {
            continue;
        }
        let mut it = l.split_whitespace();
        let parse = || LatencyError::Log {
            line: i + 1,
            reason: format!("not a percentile row: {l:?}"),
        };
        let v: f64 = it.next().and_then(|x| x.parse().ok()).ok_or_else(parse)?;
        let p: f64 = it.next().and_then(|x| x.parse().ok()).ok_or_else(parse)?;
        let n: u64 = it.next().and_then(|x| x.parse().ok()).ok_or_else(parse)?;
        if !(0.0..=1.0).contains(&p) {
            return Err(parse());
        }
        rows.push((v, p, n));
    }
    let Some(last) = rows.last().copied() else {
        return Err(LatencyError::Log {
            line: 0,
            reason: "no percentile rows".into(),
        });
    };
    let at = |q: f64| rows.iter().find(|r| r.1 >= q).map_or(last.0, |r| r.0);
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{:<28} {:>9} {:>9} {:>9} {:>9} {:>9} {:>10}",
        "histogram", "p50", "p90", "p99", "p99.9", "max", "count"
    );
    let _ = writeln!(
        s,
        "{:<28} {:>9.3} {:>9.3} {:>9.3} {:>9.3} {:>9.3} {:>10}",
        name,
        at(0.5),
        at(0.9),
        at(0.99),
        at(0.999),
        last.0,
        last.2
    );
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::latency;

    #[test]
    fn hgrm_table_reads_our_own_hgrm() {
        let mut h = latency::new_histogram();
        for i in 1..=1000u64 {
            h.record(i * 100).unwrap();
        }
        let t = hgrm_table("x", &latency::hgrm(&h)).unwrap();
        let row: Vec<&str> = t.lines().nth(1).unwrap().split_whitespace().collect();
        let p50: f64 = row[1].parse().unwrap();
        let p99: f64 = row[3].parse().unwrap();
        assert!((p50 - 50.0).abs() < 0.5, "{t}");
        assert!((p99 - 99.0).abs() < 0.5, "{t}");
        assert_eq!(row[6], "1000");
    }

    #[test]
    fn kernel_table_names_the_window_and_lists_stages_in_path_order() {
        let h = |kind: &str, p50_ms: f64| HistSummary {
            kind: kind.into(),
            count: 10,
            p50_ms,
            p99_ms: p50_ms,
            p999_ms: p50_ms,
            max_ms: p50_ms,
        };
        // wire order as the kernel publishes it, plus a kind this view does not know
        let k = [
            h("WakeLateness", 0.1),
            h("StepCompute", 0.02),
            h("SampleAge", 200.0),
            h("SensorToActuator", 260.0),
            h("StageLink", 170.0),
            h("StageBridge", 0.02),
            h("StageIpcWait", 6.0),
            h("StageBus", 2.8),
            h("kind42", 1.0),
        ];
        let t = kernel_latency(&k);
        assert!(t.contains("whole run"), "{t}");
        let pos = |label: &str| t.find(label).unwrap_or_else(|| panic!("{label} in\n{t}"));
        assert!(pos("1 link") < pos("2 bridge"));
        assert!(pos("2 bridge") < pos("3 IPC"));
        assert!(pos("3 IPC") < pos("5 bus"));
        assert!(pos("5 bus") < pos("END TO END"));
        assert!(pos("END TO END") < pos("kind42"));
        let e2e = t.lines().find(|l| l.starts_with("END TO END")).unwrap();
        assert!(e2e.contains("260.000"), "{e2e}");
    }

    #[test]
    fn health_bits_are_named_and_shown_under_their_process() {
        use fieldctl_ipc::health as h;
        assert_eq!(
            health_names(h::DEGRADED | h::IMPLAUSIBLE_INPUT),
            "degraded, implausible-input"
        );
        assert_eq!(health_names(h::OK | h::PEER_TAKEOVER), "ok, peer-takeover");
        assert_eq!(
            health_names(h::DEGRADED | h::LATE_SETPOINT),
            "degraded, late-setpoint"
        );
        assert_eq!(health_names(1 << 20), "0x100000");
        let proc = |name: &str, health| crate::control::ProcStatus {
            name: name.into(),
            kind: "bridge".into(),
            pid: Some(7),
            state: "running".into(),
            restarts: 0,
            heartbeat_age_ms: Some(10),
            exec: "rtk-bridge".into(),
            health,
            auth_refused: 0,
            auth_stale: 0,
            auth_topic: None,
        };
        let st = Status {
            name: "t".into(),
            instance: "i".into(),
            machine: "irrigator".into(),
            time_scale: 1.0,
            budget_ms: 440.0,
            uptime_ms: 1,
            safety: SafetyState::SafeStopped {
                cause: crate::safety::Cause::NotArmed,
                since_ms: 0,
            },
            active: vec![],
            processes: vec![
                proc("rtk0", Some(h::OK)),
                proc("rtk1", Some(h::DEGRADED | h::IMPLAUSIBLE_INPUT)),
                proc("rtk2", Some(h::OK | h::PEER_TAKEOVER)),
            ],
            inputs: vec![],
            towers: vec![],
            kernel: None,
            swaps: vec![],
            kernel_latency: None,
            recording: None,
            safety_republish: None,
            arm: Some(
                "arm refused: rtk/tower1 healthy for 1.0 s of the 5.0 s window, 4.0 s left".into(),
            ),
        };
        let t = render(&st);
        let lines: Vec<&str> = t.lines().collect();
        let at = |name: &str| lines.iter().position(|l| l.starts_with(name)).unwrap();
        assert!(
            t.contains("arming: arm refused: rtk/tower1 healthy for 1.0 s")
                && !t.contains("(arming allowed)"),
            "{t}"
        );
        assert!(!lines[at("rtk0") + 1].contains("health"), "{t}");
        assert!(
            lines[at("rtk1") + 1].contains("health: degraded, implausible-input"),
            "{t}"
        );
        assert!(
            lines[at("rtk2") + 1].contains("health: ok, peer-takeover"),
            "{t}"
        );
        assert!(!t.contains("forged/replayed"), "{t}");
        let mut st = st;
        st.processes[0] = crate::control::ProcStatus {
            auth_refused: 12,
            auth_stale: 1,
            auth_topic: Some("drive/rs485-0/cmd".into()),
            ..proc("vfd", Some(h::OK | h::FORGED_INPUT))
        };
        let t = render(&st);
        assert!(t.contains("health: ok, forged-input"), "{t}");
        assert!(
            t.contains("refused: 12 forged/replayed (last on drive/rs485-0/cmd), 1 stale"),
            "{t}"
        );
    }

    #[test]
    fn hgrm_table_rejects_garbage() {
        assert!(hgrm_table("x", "hello world\n").is_err());
        assert!(hgrm_table("x", "# only comments\n").is_err());
        assert!(hgrm_table("x", "1.0 7.0 3\n").is_err());
    }
}
