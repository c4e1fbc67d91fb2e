//! Issue 12 item 4: the 30° oblique field (6 rows × 25 m, field ground) over 10 seeds,
//! the antenna lever arm and the speed profile near segment ends. The figures printed
//! here (`cargo test -p fieldctl-sim --test sprayer_oblique -- --nocapture`) are the
//! ones in docs/accuracy.md.

use fieldctl_sim::scenario::{Machine, Scenario, SprayerScenario};
use fieldctl_sim::sprayer::{SprayerLawKind, SprayerRun, run};

fn scenario(name: &str) -> (SprayerScenario, u64) {
    let path = format!("{}/scenarios/sprayer-{name}.toml", env!("CARGO_MANIFEST_DIR"));
    let sc = Scenario::load(std::path::Path::new(&path)).unwrap();
    match sc.machine {
        Machine::Sprayer(s) => (s, sc.seed),
        _ => panic!("not a sprayer scenario"),
    }
}

/// (worst single line change, worst spray row), m.
fn worst(r: &SprayerRun) -> (f64, f64) {
    let lc = r.line_changes().map(|s| s.stats.max_abs()).fold(0.0, f64::max);
    let row = r.rows().map(|s| s.stats.max_abs()).fold(0.0, f64::max);
    (lc, row)
}

fn held_s(sc: &SprayerScenario, r: &SprayerRun) -> f64 {
    r.waiting_ticks as f64 * sc.control_period_s
}

#[test]
fn oblique_6x25_field_ten_seeds_meet_the_line_change_and_row_targets() {
    let (sc, seed0) = scenario("oblique-6x25-field");
    let mut worst_lc: f64 = 0.0;
    let mut worst_row: f64 = 0.0;
    for law in [SprayerLawKind::Pid, SprayerLawKind::Neuron] {
        for k in 0..10 {
            let seed = seed0 + k;
            let r = run(&sc, seed, law).unwrap();
            assert!(r.completed, "{law:?} seed {seed}: {:?}", r.stop_reason);
            let (lc, row) = worst(&r);
            println!(
                "{law:?} seed {seed}: worst line change {:.2} cm, spray-row max {:.2} cm, held {:.1} s (mid-segment {:.1} s) of {:.1} s",
                lc * 100.0,
                row * 100.0,
                held_s(&sc, &r),
                r.mid_segment_wait_ticks as f64 * sc.control_period_s,
                r.sim_time_s
            );
            if law == SprayerLawKind::Neuron {
                worst_lc = worst_lc.max(lc);
                worst_row = worst_row.max(row);
            }
        }
    }
    println!(
        "neuron over 10 seeds: worst line change {:.2} cm, spray-row max {:.2} cm",
        worst_lc * 100.0,
        worst_row * 100.0
    );
    assert!(worst_lc <= 0.086, "worst line change {worst_lc} m");
    assert!(worst_row <= 0.10, "spray-row max {worst_row} m");
}
