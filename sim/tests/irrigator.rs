//! Closed-loop irrigator runs of the shipped scenarios (seed 000 experiment).

use fieldctl_sim::irrigator::run;
use fieldctl_sim::report::irrigator_csv;
use fieldctl_sim::scenario::{IrrigatorScenario, IrrigatorVariant, Machine, Scenario};

fn scenario_text(speed: &str) -> String {
    let path = format!(
        "{}/scenarios/irrigator-{speed}.toml",
        env!("CARGO_MANIFEST_DIR")
    );
    std::fs::read_to_string(path).unwrap()
}

fn irrigator(text: &str) -> (IrrigatorScenario, u64) {
    let sc = Scenario::from_toml(text).unwrap();
    match sc.machine {
        Machine::Irrigator(i) => (i, sc.seed),
        _ => panic!("not an irrigator scenario"),
    }
}

#[test]
fn shipped_paper_scenarios_meet_the_field_requirement() {
    for speed in ["0.5", "1.0", "1.5"] {
        let (sc, seed) = irrigator(&scenario_text(speed));
        let r = run(&sc, seed, IrrigatorVariant::Paper).unwrap().report;
        assert!(r.info.completed, "{speed}: {:?}", r.info.stop_reason);
        assert!(r.info.travelled_m >= 40.0);
        assert!(
            r.max_sync() <= 0.30,
            "{speed} m/min: max sync {} m",
            r.max_sync()
        );
        // The run is not trivially quiet either: the disturbances show.
        assert!(
            r.max_sync() > 0.01,
            "{speed} m/min: max sync {} m",
            r.max_sync()
        );
        assert!(r.lateral.max_abs() < 0.30);
        assert!(r.sync.iter().all(|s| s.count() > 100));
    }
}

#[test]
fn improved_law_halves_the_paper_laws_max_sync_error_at_1_5() {
    let (sc, seed) = irrigator(&scenario_text("1.5"));
    let paper = run(&sc, seed, IrrigatorVariant::Paper).unwrap().report;
    let improved = run(&sc, seed, IrrigatorVariant::Improved).unwrap().report;
    assert!(improved.info.completed, "{:?}", improved.info.stop_reason);
    assert!(
        improved.max_sync() <= 0.5 * paper.max_sync(),
        "improved {} m vs paper {} m",
        improved.max_sync(),
        paper.max_sync()
    );
    // And it is not bought with a worse path: mean sync and lateral errors also drop.
    let mean = |r: &fieldctl_sim::report::IrrigatorReport| {
        r.sync.iter().map(|s| s.mean_abs()).sum::<f64>() / r.sync.len() as f64
    };
    assert!(mean(&improved) < mean(&paper));
    assert!(improved.lateral.mean_abs() <= paper.lateral.mean_abs());
}

#[test]
fn same_seed_gives_bit_identical_output_and_another_seed_does_not() {
    let text = scenario_text("1.5");
    let (sc, seed) = irrigator(&text);
    let a = run(&sc, seed, IrrigatorVariant::Paper).unwrap();
    let b = run(&sc, seed, IrrigatorVariant::Paper).unwrap();
    assert_eq!(irrigator_csv(&a.series), irrigator_csv(&b.series));
    assert_eq!(
        a.report.to_json().to_string(),
        b.report.to_json().to_string()
    );
    let c = run(&sc, seed + 1, IrrigatorVariant::Paper).unwrap();
    assert_ne!(irrigator_csv(&a.series), irrigator_csv(&c.series));
}

fn with_extra(text: &str, extra: &str) -> String {
    // Insert a table right after the [irrigator.sensor] block's keys.
    format!("{text}\n{extra}\n")
}

#[test]
fn dead_rtk_stops_the_machine_with_either_law() {
    let text = with_extra(
        &scenario_text("1.5"),
        "[[irrigator.sensor.outage]]\ntower = 2\nfrom_s = 300.0\nto_s = 100000.0\nfix = \"none\"",
    );
    let (sc, seed) = irrigator(&text);
    for v in [IrrigatorVariant::Paper, IrrigatorVariant::Improved] {
        let r = run(&sc, seed, v).unwrap();
        let info = &r.report.info;
        assert!(!info.completed, "{v}");
        let why = info.stop_reason.as_deref().unwrap();
        assert!(why.contains('2'), "{v}: {why}");
        let t_stop = info.stop_time_s.unwrap();
        // Newest sample at 300 s, stale after 1.5 s, plus a tick.
        assert!(
            t_stop > 300.0 && t_stop < 300.0 + 1.5 + 1.0,
            "{v}: stopped at {t_stop}"
        );
        // Everything ends still, not far from where the stop was commanded.
        let last = r.series.last().unwrap();
        assert!(
            last.out_hz.iter().all(|&h| h == 0.0),
            "{v}: {:?}",
            last.out_hz
        );
        // Stopping distance: the 10 s / 50 Hz decel ramp from ~41 Hz (~0.1 m) plus the
        // command link delay.
        let coast = info.travelled_m - info.stopped_at_x_m.unwrap();
        assert!(coast > 0.0 && coast < 0.2, "{v}: coasted {coast} m");
        assert!(info.travelled_m < 10.0);
    }
}

#[test]
fn stuck_drive_stops_either_law_before_the_field_limit() {
    let text = scenario_text("1.5").replace(
        "[irrigator.sensor]",
        "[[irrigator.disturbance.stuck]]\ntower = 3\nat_s = 200.0\n\n[irrigator.sensor]",
    );
    let (sc, seed) = irrigator(&text);
    for v in [IrrigatorVariant::Paper, IrrigatorVariant::Improved] {
        let r = run(&sc, seed, v).unwrap();
        let info = &r.report.info;
        assert!(!info.completed, "{v}");
        let why = info.stop_reason.as_deref().unwrap();
        let expected: &[&str] = match v {
            // The paper's law has no detection of its own: the controller's sync
            // limit (rt_core::machine::IrrigatorController::with_sync_limit) stops it.
            // limit (rt_core::machine::IrrigatorController::with_sync_limit) or its
            // predicted-standstill check (`with_standstill`) stops it.
            IrrigatorVariant::Paper => &["SyncLimit { index: 3", "StandstillSync { index: 3"],
            IrrigatorVariant::Improved => {
                &["DriveStuck", "SyncLimit", "ModelMismatch", "StandstillSync"]
            }
        };
        assert!(expected.iter().any(|e| why.contains(e)), "{v}: {why}");
        assert!(info.stop_time_s.unwrap() > 200.0);
        // The true sync error, including the coast down the decel ramp, stays within
        // the 30 cm field requirement.
        assert!(
            r.report.max_sync() <= 0.30,
            "{v}: drove on to {} m",
            r.report.max_sync()
        );
        let last = r.series.last().unwrap();
        assert!(last.out_hz.iter().all(|&h| h == 0.0));
        let e3 = last.e_s[2].abs();
        assert!(e3 <= 0.30, "{v}: ended {e3} m out of line");
    }
}

#[test]
fn long_run_keeps_a_bounded_series_and_streams_every_csv_row() {
    use fieldctl_sim::irrigator::run_with;
    use fieldctl_sim::record::Sinks;
    use fieldctl_sim::report::irrigator_csv_header;
    let (sc, seed) = irrigator(&scenario_text("0.5"));
    // Everything kept (the old behaviour), as the reference.
    let whole = run_with(
        &sc,
        seed,
        IrrigatorVariant::Paper,
        Sinks {
            plot_rows: usize::MAX,
            ..Sinks::default()
        },
    )
    .unwrap();
    let rows = whole.series.len() as u64;
    assert_eq!(whole.rows_recorded, rows);
    assert!(rows > 5_000, "{rows} rows: not a long run");
    // Streamed: at most 64 rows in memory, every row in the CSV.
    let mut csv = irrigator_csv_header(sc.sub_towers + 1, sc.sub_towers + 2).into_bytes();
    let r = run_with(
        &sc,
        seed,
        IrrigatorVariant::Paper,
        Sinks {
            csv: Some(&mut csv),
            plot_rows: 64,
            ..Sinks::default()
        },
    )
    .unwrap();
    assert!(
        r.max_rows_retained <= 64,
        "{} rows held",
        r.max_rows_retained
    );
    assert!(r.series.len() <= 64 && r.series.len() >= 32);
    assert_eq!(r.rows_recorded, rows);
    let csv = String::from_utf8(csv).unwrap();
    assert_eq!(csv.lines().count() as u64, rows + 1);
    assert_eq!(csv, irrigator_csv(&whole.series));
    // The decimated series spans the run and ends on the final state.
    assert_eq!(r.series.first(), whole.series.first());
    assert_eq!(r.series.last(), whole.series.last());
    // Statistics stream: the report does not depend on what is kept.
    assert_eq!(r.report.to_json(), whole.report.to_json());
}

#[test]
fn a_drive_limit_from_the_scenario_slows_the_machine_and_keeps_it_in_line() {
    // Sub-tower 2's VFD stops at 30 Hz (about 1.08 m/min on Table 1), below the set
    // 1.5 m/min: the law plans with it, so the whole machine runs at about 0.97 m/min
    // and the run completes in line instead of sub-tower 2 falling behind.
    let base = scenario_text("1.5");
    let text = base.replace(
        "ramp_base_hz = 50.0",
        "ramp_base_hz = 50.0\n\n[[irrigator.drive.limit]]\ndrive = 3\nmax_hz = 30.0",
    );
    assert_ne!(text, base);
    let (sc, seed) = irrigator(&text);
    let (free, _) = irrigator(&base);
    for v in [IrrigatorVariant::Paper, IrrigatorVariant::Improved] {
        let r = run(&sc, seed, v).unwrap().report;
        let f = run(&free, seed, v).unwrap().report;
        assert!(r.info.completed, "{v}: {:?}", r.info.stop_reason);
        assert!(r.max_sync() <= 0.15, "{v}: max sync {} m", r.max_sync());
        // 40 m at <= 0.97 m/min instead of 1.5 m/min.
        assert!(
            r.info.sim_time_s > 1.4 * f.info.sim_time_s,
            "{v}: {} s vs {} s",
            r.info.sim_time_s,
            f.info.sim_time_s
        );
    }
    // Errors name the key.
    let bad = base.replace(
        "ramp_base_hz = 50.0",
        "ramp_base_hz = 50.0\n\n[[irrigator.drive.limit]]\ndrive = 9\nmax_hz = 30.0",
    );
    let e = Scenario::from_toml(&bad).unwrap_err().to_string();
    assert!(e.contains("irrigator.drive.limit[0].drive"), "{e}");
    let bad = base.replace("ramp_base_hz = 50.0", "ramp_base_hz = 50.0\nmax_hz = 6.0");
    let e = Scenario::from_toml(&bad).unwrap_err().to_string();
    assert!(e.contains("irrigator.drive.max_hz"), "{e}");
}
