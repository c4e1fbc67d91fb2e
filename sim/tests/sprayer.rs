//! Closed-loop sprayer runs (seed 001 experiment): route + job FSM driven, both laws.
//! Short fields (fewer, shorter rows) keep the suite fast; the shipped files are run in
//! full by the CLI for docs/accuracy.md.

use fieldctl_sim::report::sprayer_csv;
use fieldctl_sim::scenario::{Machine, Scenario, SprayerScenario};
use fieldctl_sim::sprayer::{LAWS, SprayerLawKind, run};
use rt_core::job::JobState;
use rt_core::route::SegmentKind;

fn text(name: &str) -> String {
    std::fs::read_to_string(format!(
        "{}/scenarios/sprayer-{name}.toml",
        env!("CARGO_MANIFEST_DIR")
    ))
    .unwrap()
}

fn sprayer(text: &str) -> (SprayerScenario, u64) {
    let sc = Scenario::from_toml(text).unwrap();
    match sc.machine {
        Machine::Sprayer(s) => (s, sc.seed),
        _ => panic!("not a sprayer scenario"),
    }
}

/// The shipped field shortened to 3 rows of 12 m (two line changes).
fn short(name: &str) -> String {
    text(name)
        .replace("rows = 4 ", "rows = 3 ")
        .replace("row_length_m = 30.0", "row_length_m = 12.0")
}

#[test]
fn both_laws_complete_the_route_and_the_pump_is_off_in_every_line_change() {
    for name in ["square-hard", "oblique-field"] {
        let (sc, seed) = sprayer(&short(name));
        assert_eq!(sc.rows, 3);
        for law in LAWS {
            let r = run(&sc, seed, law).unwrap();
            assert!(r.completed, "{name} {law:?}: {:?}", r.stop_reason);
            assert_eq!(r.final_state, JobState::Stop);
            // lead-in + 3 rows + 2 line changes
            assert_eq!(r.segments.len(), 6, "{name}");
            assert_eq!(r.line_changes().count(), 2);
            let want = if name.starts_with("oblique") {
                SegmentKind::Diagonal
            } else {
                SegmentKind::Translate
            };
            assert!(r.line_changes().all(|s| s.kind == want));
            assert_eq!(r.pump_on_in_line_change, 0, "{name} {law:?}");
            for s in r.line_changes() {
                assert!(s.ticks > 0);
                assert_eq!(s.pump_on_ticks, 0);
            }
            // ... and on along every spray row, off on the lead-in.
            for s in r.rows() {
                assert!(
                    s.pump_on_ticks > s.ticks / 2,
                    "{name} {law:?} row {}",
                    s.index
                );
            }
            assert_eq!(r.segments[0].kind, SegmentKind::Transit);
            assert_eq!(r.segments[0].pump_on_ticks, 0);
            // The time series agrees: pump never on outside S2.
            assert!(r.series.iter().all(|p| !p.pump || p.state == JobState::S2));
            // Tracking stays in the range a sprayer needs (seed 001 reports up to 12 cm).
            let (max, _) = r.line_change_average();
            assert!(max > 0.001 && max < 0.12, "{name} {law:?}: {max} m");
            // The machine ends still.
            let last = r.series.last().unwrap();
            assert!(
                last.speed.iter().all(|v| v.abs() < 1e-3),
                "{:?}",
                last.speed
            );
        }
    }
}

#[test]
fn same_seed_is_bit_identical_and_another_seed_differs() {
    let (sc, seed) = sprayer(&short("square-field"));
    let a = run(&sc, seed, SprayerLawKind::Neuron).unwrap();
    let b = run(&sc, seed, SprayerLawKind::Neuron).unwrap();
    assert_eq!(sprayer_csv(&[&a]), sprayer_csv(&[&b]));
    let c = run(&sc, seed + 1, SprayerLawKind::Neuron).unwrap();
    assert_ne!(sprayer_csv(&[&a]), sprayer_csv(&[&c]));
}

#[test]
fn dead_rtk_stops_the_job_with_the_pump_off() {
    let t = short("square-hard").replace(
        "[sprayer.link]",
        "[[sprayer.sensor.outage]]\nfrom_s = 20.0\nto_s = 100000.0\nfix = \"none\"\n\n[sprayer.link]",
    );
    let (sc, seed) = sprayer(&t);
    for law in LAWS {
        let r = run(&sc, seed, law).unwrap();
        assert!(!r.completed);
        assert_eq!(r.final_state, JobState::Stop);
        assert_eq!(r.stop_reason.as_deref(), Some("Fault(PositionLost)"));
        let t_stop = r.stop_time_s.unwrap();
        // Last fix just before 20 s, stale after 0.44 s, plus link delay and a tick.
        assert!(
            t_stop > 20.0 && t_stop < 20.0 + 0.44 + 0.3,
            "{law:?}: {t_stop}"
        );
        let last = r.series.last().unwrap();
        assert!(!last.pump);
        assert!(last.speed.iter().all(|v| v.abs() < 1e-3));
        // Stopped near where the fix was lost: 0.7 m/s for < 0.8 s plus the wheel lag.
        let at_loss = r.series.iter().rfind(|p| p.t <= 20.0).unwrap();
        let moved = ((last.x - at_loss.x).powi(2) + (last.y - at_loss.y).powi(2)).sqrt();
        assert!(moved < 0.9, "{law:?}: coasted {moved} m");
    }
}

#[test]
fn on_field_ground_the_plain_pid_has_the_lower_max_line_change_error() {
    // Measured property of this plant (docs/accuracy.md). Before the speed profile of
    // issue 12 item 4 the neuron had the lower max (2.83 vs 4.27 cm here): the plain
    // PID's higher gain made it stop and go more near segment ends (136 s held vs
    // 71 s). Without the stop-and-go the PID's line changes are the better ones
    // (1.85 vs 2.81 cm): the paper's gain of the neuron is not reproduced.
    let (sc, seed) = sprayer(&text("square-field"));
    let pid = run(&sc, seed, SprayerLawKind::Pid).unwrap();
    let neuron = run(&sc, seed, SprayerLawKind::Neuron).unwrap();
    let (pm, _) = pid.line_change_average();
    let (nm, _) = neuron.line_change_average();
    assert!(pm < nm, "pid {pm} m vs neuron {nm} m");
    assert_eq!(
        pid.mid_segment_wait_ticks + neuron.mid_segment_wait_ticks,
        0
    );
}
