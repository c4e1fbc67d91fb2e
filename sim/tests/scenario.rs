//! Scenario parsing and validation: every shipped file loads, bad keys and values are
//! refused with the key named.

use fieldctl_sim::scenario::{Scenario, ScenarioError};

fn shipped() -> Vec<std::path::PathBuf> {
    let dir = format!("{}/scenarios", env!("CARGO_MANIFEST_DIR"));
    let mut v: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .collect();
    v.sort();
    v
}

fn base() -> String {
    std::fs::read_to_string(format!(
        "{}/scenarios/irrigator-1.5.toml",
        env!("CARGO_MANIFEST_DIR")
    ))
    .unwrap()
}

#[test]
fn every_shipped_scenario_validates() {
    let files = shipped();
    assert!(files.len() >= 3);
    for f in files {
        Scenario::load(&f).unwrap_or_else(|e| panic!("{}: {e}", f.display()));
    }
}

#[test]
fn unknown_key_is_an_error_naming_it() {
    let t = base().replace("plant_dt_s = 0.05", "plant_dt_s = 0.05\nplant_dts = 0.1");
    let e = Scenario::from_toml(&t).unwrap_err();
    assert!(
        matches!(e, ScenarioError::Parse(ref m) if m.contains("plant_dts")),
        "{e}"
    );
}

#[test]
fn out_of_range_value_names_the_key_and_range() {
    let t = base().replace("speed_m_per_min = 1.5", "speed_m_per_min = 30.0");
    match Scenario::from_toml(&t).unwrap_err() {
        ScenarioError::Range { key, allowed, .. } => {
            assert_eq!(key, "irrigator.run.speed_m_per_min");
            assert!(allowed.contains("3"));
        }
        e => panic!("{e}"),
    }
    let t = base().replace("sensor_delay_max_s = 0.40", "sensor_delay_max_s = 0.10");
    match Scenario::from_toml(&t).unwrap_err() {
        ScenarioError::Invalid { key, .. } => assert_eq!(key, "irrigator.link.sensor_delay_max_s"),
        e => panic!("{e}"),
    }
    let t = base().replace(
        "initial_offset_m = [0.02, -0.01, 0.03, -0.02]",
        "initial_offset_m = [0.0]",
    );
    match Scenario::from_toml(&t).unwrap_err() {
        ScenarioError::Invalid { key, .. } => {
            assert_eq!(key, "irrigator.disturbance.initial_offset_m")
        }
        e => panic!("{e}"),
    }
    let t = base().replace("tower = 4", "tower = 9");
    match Scenario::from_toml(&t).unwrap_err() {
        ScenarioError::Range { key, .. } => assert_eq!(key, "irrigator.disturbance.patch[0].tower"),
        e => panic!("{e}"),
    }
    let t = base().replace("variant = \"paper\"", "variant = \"fuzzy\"");
    match Scenario::from_toml(&t).unwrap_err() {
        ScenarioError::Invalid { key, .. } => assert_eq!(key, "irrigator.controller.variant"),
        e => panic!("{e}"),
    }
    let t = base().replace("position_sigma_m = 0.014", "position_sigma_m = nan");
    assert!(
        matches!(Scenario::from_toml(&t).unwrap_err(), ScenarioError::Range { key, .. } if key == "irrigator.sensor.position_sigma_m")
    );
}

#[test]
fn missing_key_is_an_error_naming_it() {
    let t = base().replace("stale_after_s = 1.5", "");
    let e = Scenario::from_toml(&t).unwrap_err();
    assert!(e.to_string().contains("stale_after_s"), "{e}");
}

#[test]
fn sprayer_keys_are_checked_and_named() {
    let base = std::fs::read_to_string(format!(
        "{}/scenarios/sprayer-oblique-field.toml",
        env!("CARGO_MANIFEST_DIR")
    ))
    .unwrap();
    let t = base.replace(
        "wheel_speed_tau_s = 0.3",
        "wheel_speed_tau_s = 0.3\nwheel_tau = 1.0",
    );
    let e = Scenario::from_toml(&t).unwrap_err();
    assert!(e.to_string().contains("wheel_tau"), "{e}");
    let t = base.replace("steer_error_percent = 2.2", "steer_error_percent = 45.0");
    match Scenario::from_toml(&t).unwrap_err() {
        ScenarioError::Range { key, allowed, .. } => {
            assert_eq!(key, "sprayer.chassis.steer_error_percent");
            assert_eq!(allowed, "0 ..= 20");
        }
        e => panic!("{e}"),
    }
    let t = base.replace("edge_angle_deg = 20.0", "edge_angle_deg = 0.0");
    match Scenario::from_toml(&t).unwrap_err() {
        ScenarioError::Invalid { key, .. } => assert_eq!(key, "sprayer.field.edge_angle_deg"),
        e => panic!("{e}"),
    }
    let t = base.replace("kind = \"field\"", "kind = \"ice\"");
    match Scenario::from_toml(&t).unwrap_err() {
        ScenarioError::Invalid { key, .. } => assert_eq!(key, "sprayer.ground.kind"),
        e => panic!("{e}"),
    }
}
