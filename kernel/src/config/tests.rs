use rt_core::drive::DriveParams;
use rt_core::route::{Point, Route};

use super::*;

pub(crate) const IRRIGATOR: &str = r#"
instance = "irr-test"
loop_rate_hz = 100
machine = "irrigator"

[irrigator]
sub_towers = 2
track_width_m = 2.9
set_speed_mps = 0.016

[irrigator.path]
a = { lat_deg = 34.0, lon_deg = 108.0 }
b = { lat_deg = 34.001, lon_deg = 108.0 }

[[irrigator.drives]]
id = 0
bus = "bus0"
slave = 1
[[irrigator.drives]]
id = 1
bus = "bus0"
slave = 2
[[irrigator.drives]]
id = 2
bus = "bus0"
slave = 3
[[irrigator.drives]]
id = 3
bus = "bus1"
slave = 1
"#;

pub(crate) const SPRAYER: &str = r#"
instance = "spr-test"
loop_rate_hz = 100
machine = "sprayer"

[sprayer]
controller = "neuron"
row = { a = { lat_deg = 34.2960, lon_deg = 108.0640 }, b = { lat_deg = 34.2962, lon_deg = 108.0640 } }
row_spacing_m = 3.0
rows = 4
side = "right"
steer_bus = "can0"
"#;

fn sprayer_cfg(text: &str) -> Result<SprayerConfig, ConfigError> {
    match parse(text)?.machine {
        MachineConfig::Sprayer(c) => Ok(c),
        _ => panic!("sprayer"),
    }
}

/// Drive `route` with the kernel's controller on an ideal plant (the wheels reach
/// their commands at once, the chassis moves by the commanded twist), measuring
/// the antenna at `mount`; returns (done, ticks, worst true |cross-track| of the
/// chassis centre).
fn drive_ideal(cfg: &SprayerConfig, route: Route, mount: [f64; 2]) -> (bool, usize, f64) {
    use rt_core::kinematics::{Pose, advance_body};
    use rt_core::machine::{SprayerController, SprayerInput, SprayerLawKind, SprayerParams};
    let mut p = SprayerParams::paper(SprayerLawKind::Neuron);
    p.antenna_offset = cfg.antenna_offset_m;
    p.steer_rate = cfg.steer_rate_rad_s;
    let segs: std::vec::Vec<_> = route.segments().to_vec();
    let first = segs[0];
    let mut pose = Pose::new(first.start.x, first.start.y, route.body_heading());
    let mut ctl = SprayerController::new(p, route).unwrap();
    let mut angles = [0.0; 4];
    let mut last: Option<(usize, [f64; 4])> = None;
    let mut worst: f64 = 0.0;
    for k in 0..200_000 {
        let [lx, ly] = mount;
        let (sn, cs) = libm::sincos(pose.theta);
        let antenna = Pose::new(
            pose.x + cs * lx - sn * ly,
            pose.y + sn * lx + cs * ly,
            pose.theta,
        );
        let out = ctl.step(
            &SprayerInput {
                pose: antenna,
                valid: true,
                age: 0.0,
                run: true,
                fault: None,
                steer_angles: Some(angles),
            },
            0.1,
        );
        assert!(
            !out.waiting_for_steering || out.corner_turn,
            "held mid-segment at {k}"
        );
        if out.job.state == rt_core::job::JobState::Stop {
            return (ctl.cause() == Some(rt_core::job::StopCause::Done), k, worst);
        }
        // Within a segment the angle commands move at the steering rate at most.
        if let Some((_, prev)) =
            last.filter(|(seg, _)| !out.waiting_for_steering && *seg == out.errors.segment)
        {
            for (w, a) in out.wheels.iter().zip(prev) {
                assert!((w.angle - a).abs() <= cfg.steer_rate_rad_s * 0.1 + 1e-9);
            }
        }
        if !out.waiting_for_steering {
            last = Some((out.errors.segment, out.wheels.map(|w| w.angle)));
        }
        let (_, d) = segs[out.errors.segment].project(Point::new(pose.x, pose.y));
        worst = worst.max(d.abs());
        angles = out.wheels.map(|w| w.angle);
        pose = advance_body(&pose, &out.twist, 0.1).unwrap();
    }
    (false, 200_000, worst)
}

#[test]
fn sprayer_routes_come_from_config_and_run_to_completion() {
    use rt_core::route::{Direction, SegmentKind};
    // Today's rectangular config is still valid: translations, no lead-in.
    let c = sprayer_cfg(SPRAYER).unwrap();
    assert_eq!(
        (c.start_edge_rad, c.end_edge_rad, c.lead_in_m),
        (0.0, 0.0, 0.0)
    );
    assert_eq!(c.antenna_offset_m, [0.0, 0.0]);
    assert!((c.steer_rate_rad_s - 38.3f64.to_radians()).abs() < 1e-12);
    let (_, r) = c.route().unwrap();
    let kinds: std::vec::Vec<_> = r.segments().iter().map(|s| s.kind).collect();
    use SegmentKind::*;
    assert_eq!(
        kinds,
        [Spray, Translate, Spray, Translate, Spray, Translate, Spray]
    );
    let (done, _, worst) = drive_ideal(&c, r, [0.0, 0.0]);
    assert!(
        done && worst < 0.05,
        "rectangle: done {done}, worst {worst}"
    );

    // Oblique field, diagonal line changes, lead-in, explicit row length, reverse
    // rows, a 0.8 m / 0.3 m lever arm.
    let text = SPRAYER.replace(
        "steer_bus = \"can0\"\n",
        "steer_bus = \"can0\"\nshape = \"oblique\"\nstart_edge_deg = 30\nend_edge_deg = 30\n\
         line_change = \"diagonal\"\nreverse_rows = true\nlead_in_m = 2.5\nrow_length_m = 15\n\
         antenna = { x_m = 0.8, y_m = 0.3 }\nsteer_rate_deg_per_s = 40\n",
    );
    let c = sprayer_cfg(&text).unwrap();
    assert_eq!(c.antenna_offset_m, [0.8, 0.3]);
    let (_, r) = c.route().unwrap();
    let s = r.segments();
    assert_eq!(s.len(), 8);
    assert_eq!(s[0].kind, Transit);
    assert!((s[0].length() - 2.5).abs() < 1e-9);
    assert!((s[1].length() - 15.0).abs() < 1e-6);
    assert_eq!(
        s.iter().filter(|s| s.kind == Diagonal).count(),
        3,
        "every line change along the 30° edges"
    );
    assert_eq!(s[3].direction, Direction::Reverse);
    assert_eq!(s[5].direction, Direction::Forward);
    assert_eq!(s[7].direction, Direction::Reverse);
    let (done, _, worst) = drive_ideal(&c, r.clone(), [0.8, 0.3]);
    assert!(done && worst < 0.05, "oblique: done {done}, worst {worst}");
    // Without the lever arm the controller steers the antenna onto the line: the
    // centre runs 0.3 m beside the rows (and 0.8 m along them beside the changes).
    let wrong = SprayerConfig {
        antenna_offset_m: [0.0, 0.0],
        ..c.clone()
    };
    let (_, _, w_wrong) = drive_ideal(&wrong, r, [0.8, 0.3]);
    assert!(w_wrong > 0.25, "uncompensated lever arm: worst {w_wrong} m");

    // One oblique edge: diagonal at the end edge, translation at the start edge.
    let text = SPRAYER.replace(
        "steer_bus = \"can0\"\n",
        "steer_bus = \"can0\"\nshape = \"oblique\"\nend_edge_deg = -20\n",
    );
    let (_, r) = sprayer_cfg(&text).unwrap().route().unwrap();
    let kinds: std::vec::Vec<_> = r.segments().iter().map(|s| s.kind).collect();
    assert_eq!(
        kinds,
        [Spray, Diagonal, Spray, Translate, Spray, Diagonal, Spray]
    );
    assert_eq!(r.segments()[1].direction, Direction::Reverse);
}

#[test]
fn shipped_sprayer_kernel_configs_stay_valid() {
    for text in [
        include_str!("../../../configs/kernel-sprayer.toml"),
        include_str!("../../../configs/kernel-sprayer-field.toml"),
    ] {
        let c = sprayer_cfg(text).unwrap();
        assert_eq!(c.antenna_offset_m, [0.0, 0.0]);
        assert_eq!(c.route().unwrap().1.segments().len(), 7);
    }
}

#[test]
fn sprayer_route_errors_name_the_key() {
    let bad = |extra: &str| {
        field_of(
            sprayer_cfg(&SPRAYER.replace(
                "steer_bus = \"can0\"\n",
                &format!("steer_bus = \"can0\"\n{extra}\n"),
            ))
            .unwrap_err(),
        )
    };
    assert_eq!(bad("shape = \"round\""), "sprayer.shape");
    assert_eq!(bad("end_edge_deg = 10"), "sprayer.end_edge_deg");
    assert_eq!(bad("shape = \"oblique\""), "sprayer.end_edge_deg");
    assert_eq!(
        bad("shape = \"oblique\"\nstart_edge_deg = 70"),
        "sprayer.start_edge_deg"
    );
    assert_eq!(
        bad("shape = \"oblique\"\nend_edge_deg = 20\nline_change = \"translation\""),
        "sprayer.line_change"
    );
    assert_eq!(bad("line_change = \"diagonal\""), "sprayer.line_change");
    assert_eq!(bad("line_change = \"hop\""), "sprayer.line_change");
    assert_eq!(bad("reverse_rows = false"), "sprayer.reverse_rows");
    assert_eq!(bad("lead_in_m = -1"), "sprayer.lead_in_m");
    assert_eq!(bad("row_length_m = 0.5"), "sprayer.row_length_m");
    assert_eq!(bad("antenna = { x_m = 11.0 }"), "sprayer.antenna.x_m");
    assert_eq!(bad("antenna = { x_m = nan }"), "sprayer.antenna.x_m");
    assert_eq!(bad("antenna = { x_m = 8.0, y_m = 8.0 }"), "sprayer.antenna");
    assert_eq!(
        bad("steer_rate_deg_per_s = 0"),
        "sprayer.steer_rate_deg_per_s"
    );
    // edges that cross inside the field: 22.2 m rows, 4 rows 3 m apart, an end
    // edge at -68° runs back 7.4 m per row: row 3 would be shorter than 1 m
    assert_eq!(
        bad("shape = \"oblique\"\nend_edge_deg = -68"),
        "sprayer.start_edge_deg/end_edge_deg"
    );
}

fn parse(text: &str) -> Result<KernelConfig, ConfigError> {
    KernelConfig::parse(text, &Overrides::default(), Path::new("/base"))
}

fn field_of(e: ConfigError) -> String {
    match e {
        ConfigError::Invalid { field, .. } => field,
        other => panic!("expected Invalid, got {other}"),
    }
}

#[test]
fn drive_maps_come_from_config_and_errors_name_the_key() {
    use rt_core::drive::DriveMap;
    let irr = |text: &str| match parse(text).map(|c| c.machine) {
        Ok(MachineConfig::Irrigator(ic)) => Ok(ic),
        Ok(_) => panic!("irrigator"),
        Err(e) => Err(e),
    };
    // Default: Table 1 to 120 Hz for every drive (the shipped configs).
    let ic = irr(IRRIGATOR).unwrap();
    assert!(ic.drives.iter().all(|d| d.map == DriveParams::reference()));
    // A gear train and a table, each with its max_hz.
    let ic = irr(&IRRIGATOR
        .replace(
            "slave = 3\n",
            "slave = 3\nmax_hz = 60\ngear = { motor_rpm_per_hz = 29.0, ratio = 3000.0, wheel_diameter_m = 1.2 }\n",
        )
        .replace(
            "bus = \"bus1\"\nslave = 1\n",
            "bus = \"bus1\"\nslave = 1\nmax_hz = 80\ntable = [[6, 0.5], [60, 3.6], [120, 7.3]]\n",
        ))
    .unwrap();
    let gear = DriveMap::new(ic.drives[2].map).unwrap();
    let want = 50.0 * 29.0 / 3000.0 * core::f64::consts::PI * 1.2 / 60.0;
    assert!((gear.freq_to_speed(50.0).unwrap() - want).abs() < 1e-12);
    assert_eq!(ic.drives[2].max_hz, 60.0);
    let table = DriveMap::new(ic.drives[3].map).unwrap();
    assert!((table.freq_to_speed(60.0).unwrap() - 3.6 / 60.0).abs() < 1e-12);
    assert_eq!(table.params().f_max_hz, 80.0);
    assert_eq!(ic.drives[3].max_hz, 80.0);
    // Errors name the key.
    let bad = |from: &str, to: &str| field_of(irr(&IRRIGATOR.replace(from, to)).unwrap_err());
    assert_eq!(
        bad("slave = 3\n", "slave = 3\ntable = [[6, 0.5], [60, 0.4]]\n"),
        "irrigator.drives[2].table[1]"
    );
    assert_eq!(
        bad(
            "slave = 3\n",
            "slave = 3\nmax_hz = 200\ntable = [[6, 0.5], [60, 3.6]]\n"
        ),
        "irrigator.drives[2].max_hz"
    );
    assert_eq!(
        bad(
            "slave = 3\n",
            "slave = 3\nmax_hz = 50\ngear = { motor_rpm_per_hz = 29.0, ratio = -1.0, wheel_diameter_m = 1.2 }\n"
        ),
        "irrigator.drives[2].gear.ratio"
    );
    assert_eq!(
        bad(
            "slave = 3\n",
            "slave = 3\ntable = [[6, 0.5], [60, 3.6]]\ngear = { motor_rpm_per_hz = 29.0, ratio = 1.0, wheel_diameter_m = 1.2 }\n"
        ),
        "irrigator.drives[2].gear"
    );
    assert_eq!(
        bad("slave = 3\n", "slave = 3\nmax_hz = 6\n"),
        "irrigator.drives[2].max_hz"
    );
    // The improved law converts with one curve: per-drive curves are refused.
    let improved = IRRIGATOR.replace(
        "set_speed_mps = 0.016",
        "set_speed_mps = 0.016\ncontroller = \"improved\"",
    );
    assert!(irr(&improved.replace("slave = 3\n", "slave = 3\nmax_hz = 60\n")).is_ok());
    assert_eq!(
        field_of(
            irr(&improved.replace("slave = 3\n", "slave = 3\ntable = [[6, 0.5], [60, 3.6]]\n"))
                .unwrap_err()
        ),
        "irrigator.drives[id = 2]"
    );
}

#[test]
fn example_parses_and_scales() {
    let c = parse(IRRIGATOR).unwrap();
    assert_eq!(c.period_ns, 10_000_000);
    assert_eq!(c.n_towers(), 3);
    assert_eq!(c.hist.hgrm, PathBuf::from("/base/kernel.hgrm"));
    let MachineConfig::Irrigator(i) = &c.machine else {
        panic!()
    };
    assert_eq!(i.buses, vec!["bus0".to_string(), "bus1".to_string()]);
    assert_eq!(i.drives[3].slave, 1);
    let ov = Overrides {
        time_scale: Some(10.0),
        instance: Some("other".into()),
        hist_dir: Some("/run".into()),
        end_x_m: Some(6.0),
    };
    let c = KernelConfig::parse(IRRIGATOR, &ov, Path::new("/base")).unwrap();
    assert_eq!(c.period_ns, 1_000_000);
    match &c.machine {
        MachineConfig::Irrigator(ic) => assert_eq!(ic.end_x_m, Some(6.0)),
        _ => panic!("irrigator expected"),
    }
    assert_eq!(c.staleness.rtk_ns, 44_000_000);
    assert_eq!(c.instance.as_str(), "other");
    assert_eq!(c.hist.hlog, PathBuf::from("/run/kernel.hlog"));
}

#[test]
fn errors_name_field_and_range() {
    let e = parse(&IRRIGATOR.replace("loop_rate_hz = 100", "loop_rate_hz = 0")).unwrap_err();
    assert!(
        e.to_string().contains("loop_rate_hz") && e.to_string().contains("[0.1, 2000]"),
        "{e}"
    );
    let e = parse(&IRRIGATOR.replace("sub_towers = 2", "sub_towers = 9")).unwrap_err();
    assert_eq!(field_of(e), "irrigator.sub_towers");
    let e = parse(&IRRIGATOR.replace("slave = 3", "slave = 300")).unwrap_err();
    assert_eq!(field_of(e), "irrigator.drives[2].slave");
    let e = parse(&IRRIGATOR.replace("id = 3", "id = 2")).unwrap_err();
    assert_eq!(field_of(e), "irrigator.drives[3].id");
    let e = parse(&IRRIGATOR.replace("lat_deg = 34.001", "lat_deg = 34.0")).unwrap_err();
    assert_eq!(field_of(e), "irrigator.path");
    let e = parse(&IRRIGATOR.replace("instance = \"irr-test\"", "instance = \"Bad/Name\""))
        .unwrap_err();
    assert_eq!(field_of(e), "instance");
    let e = parse(&format!(
        "{IRRIGATOR}\n[rt]\nsched_fifo_policy = \"maybe\"\n"
    ))
    .unwrap_err();
    assert_eq!(field_of(e), "rt.sched_fifo_policy");
    let e = KernelConfig::parse(
        IRRIGATOR,
        &Overrides {
            time_scale: Some(0.5),
            ..Default::default()
        },
        Path::new("."),
    )
    .unwrap_err();
    assert_eq!(field_of(e), "time_scale");
    let e = parse(&IRRIGATOR.replace("slave = 2", "slave = 2\nmax_hz = 1000")).unwrap_err();
    assert_eq!(field_of(e), "irrigator.drives[1].max_hz");
    let e = parse(&IRRIGATOR.replace(
        "set_speed_mps = 0.016",
        "set_speed_mps = 0.016\nend_x_m = nan",
    ))
    .unwrap_err();
    assert_eq!(field_of(e), "irrigator.end_x_m");
    let c = parse(&IRRIGATOR.replace(
        "set_speed_mps = 0.016",
        "set_speed_mps = 0.016\nend_x_m = 40",
    ))
    .unwrap();
    let MachineConfig::Irrigator(ic) = &c.machine else {
        panic!("irrigator")
    };
    assert_eq!(ic.end_x_m, Some(40.0));
    assert!(ic.drives.iter().all(|d| d.max_hz == 120.0));
}

#[test]
fn impossible_speed_and_stop_time_is_refused_naming_the_keys() {
    let with = |speed: &str, vfd: &str| {
        parse(&IRRIGATOR.replace(
            "set_speed_mps = 0.016",
            &format!("set_speed_mps = {speed}\nvfd = {{ {vfd} }}"),
        ))
    };
    let ramp10 = "ramp_base_hz = 50, accel_time_s = 10, decel_time_s = 10";
    // 1.0 m/min on a 10 s ramp fits: checked from a tower catching up at 1.5 m/min
    // (worst case ~0.20 m of 0.22 m)
    let c = with("0.0167", ramp10).unwrap();
    let MachineConfig::Irrigator(i) = &c.machine else {
        panic!()
    };
    let w = i.check_standstill(440.0).unwrap();
    assert!((0.15..=0.22).contains(&w), "{w}");
    assert_eq!(i.safe_stop, SafeStopKind::Ramp);
    assert!((i.stop_decel_hz_per_s - 5.0).abs() < 1e-12);
    // 1.5 m/min on the same ramp does not: at the set speed it would fit (~0.20 m),
    // from 1.5 × 1.5 m/min it does not
    let e = with("0.025", ramp10).unwrap_err();
    assert!(e.to_string().contains("1.5 × the set speed"), "{e}");
    let e = with("0.0333", ramp10).unwrap_err();
    let ConfigError::StopTooLong {
        keys,
        worst_case_m,
        budget_m,
        allowed,
        ..
    } = &e
    else {
        panic!("expected StopTooLong, got {e}")
    };
    assert!(keys.contains("irrigator.set_speed_mps"), "{keys}");
    assert!(keys.contains("irrigator.vfd.decel_time_s"), "{keys}");
    assert!(*worst_case_m > *budget_m, "{e}");
    assert!((budget_m - 0.22).abs() < 1e-12);
    assert!(allowed.contains("safe_stop = \"quick\""), "{allowed}");
    // the same speed either way (B->A) is refused too
    assert!(matches!(
        with("-0.0333", ramp10),
        Err(ConfigError::StopTooLong { .. })
    ));
    // the drives' quick stop makes it fit, and is what the guard then predicts with
    let quick = format!("{ramp10}, safe_stop = \"quick\", quick_stop_time_s = 2");
    let c = with("0.0333", &quick).unwrap();
    let MachineConfig::Irrigator(i) = &c.machine else {
        panic!()
    };
    assert_eq!(i.safe_stop, SafeStopKind::Quick);
    assert!((i.standstill_model(2).decel_hz_per_s - 25.0).abs() < 1e-12);
    // a quick stop that is not quick enough is refused, naming its key
    let slow = format!("{ramp10}, safe_stop = \"quick\", quick_stop_time_s = 9");
    match with("0.05", &slow) {
        Err(ConfigError::StopTooLong { keys, .. }) => {
            assert!(keys.contains("quick_stop_time_s"), "{keys}")
        }
        other => panic!("{other:?}"),
    }
    // quick without its time, and an unknown stop, name the key
    let e = with("0.02", &format!("{ramp10}, safe_stop = \"quick\"")).unwrap_err();
    assert_eq!(field_of(e), "irrigator.vfd.quick_stop_time_s");
    let e = with("0.02", &format!("{ramp10}, safe_stop = \"coast\"")).unwrap_err();
    assert_eq!(field_of(e), "irrigator.vfd.safe_stop");
    // a wider margin tightens the check
    let e = parse(&IRRIGATOR.replace(
        "set_speed_mps = 0.016",
        "set_speed_mps = 0.025\nstop_margin_m = 0.15",
    ))
    .unwrap_err();
    assert!(matches!(e, ConfigError::StopTooLong { .. }), "{e}");
}

#[test]
fn every_shipped_kernel_config_loads_and_meets_the_field_limit() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let mut n = 0;
    let files = std::fs::read_dir(root.join("configs"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .chain([root.join("deploy/etc/fieldctl/kernel.toml")]);
    for p in files {
        let name = p.file_name().unwrap().to_string_lossy().to_string();
        if !(name.starts_with("kernel") && name.ends_with(".toml")) {
            continue;
        }
        let c =
            KernelConfig::load(&p, &Overrides::default()).unwrap_or_else(|e| panic!("{name}: {e}"));
        if let MachineConfig::Irrigator(i) = &c.machine {
            assert!(i.check_standstill(440.0).unwrap() <= 0.22, "{name}");
        }
        n += 1;
    }
    assert!(n >= 5, "{n} kernel configs");
}

#[test]
fn irrigator_law_choice() {
    let c = parse(&IRRIGATOR.replace(
        "set_speed_mps = 0.016",
        "set_speed_mps = 0.016\ncontroller = \"improved\"\nvfd = { ramp_base_hz = 50, accel_time_s = 10, decel_time_s = 5 }",
    ))
    .unwrap();
    let MachineConfig::Irrigator(i) = &c.machine else {
        panic!()
    };
    assert_eq!(
        i.law,
        IrrigatorLawKind::Improved {
            ramp_up_hz_per_s: 5.0,
            ramp_down_hz_per_s: 10.0
        }
    );
    let e = parse(&IRRIGATOR.replace(
        "set_speed_mps = 0.016",
        "set_speed_mps = 0.016\ncontroller = \"pid\"",
    ))
    .unwrap_err();
    assert_eq!(field_of(e), "irrigator.controller");
}

#[test]
fn unknown_fields_are_refused() {
    let e = parse(&IRRIGATOR.replace("track_width_m = 2.9", "track_width_m = 2.9\nspan_ft = 3"))
        .unwrap_err();
    assert!(
        matches!(&e, ConfigError::Parse(s) if s.contains("span_ft")),
        "{e}"
    );
}

#[test]
fn fix_ranking() {
    assert!(fix_meets(4, FixQuality::RtkFixed));
    assert!(!fix_meets(5, FixQuality::RtkFixed));
    assert!(fix_meets(5, FixQuality::RtkFloat));
    assert!(!fix_meets(6, FixQuality::Gps));
    assert!(!fix_meets(3, FixQuality::Gps));
}
