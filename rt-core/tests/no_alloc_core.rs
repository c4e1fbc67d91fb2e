//! Proves that the per-cycle functions of geodesy, drive, kinematics and metrics do not
//! allocate, on their success and their error paths: a counting global allocator wraps
//! the system allocator (thread-local counter, so parallel tests cannot disturb it).

use std::hint::black_box;

use rt_core::drive::{DriveMap, DriveParams};
use rt_core::geodesy::{
    Enu, EnuFrame, Lla, NavFrame, enu_heading_from_true_deg, true_deg_from_enu_heading,
};
use rt_core::kinematics::{
    BodyTwist, FourWs, FourWsParams, LateralInput, LateralMachine, LateralParams, Pose, PoseRate,
    WheelCmd, advance_body, lateral_rates,
};
use rt_core::metrics::{ErrorStats, IrrigatorStats, Line, improvement_percent};

#[path = "support/counting.rs"]
mod counting;
use counting::count;

#[test]
fn counter_sees_allocations() {
    assert!(count(|| drop(black_box(vec![1u8, 2, 3]))) >= 1);
}

#[test]
fn geodesy_does_not_allocate() {
    let a = Lla::from_deg(34.03, 113.85, 85.0).unwrap();
    let n = count(|| {
        for k in 0..1000 {
            let frame = EnuFrame::new(a);
            let p = Lla::from_deg(34.03 + k as f64 * 1e-6, 113.86, 80.0).unwrap();
            let e = frame.enu_from_lla(&p);
            let back = black_box(frame.lla_from_enu(&e).unwrap());
            let nav = NavFrame::new(Enu::new(0.0, 0.0, 0.0), Enu::new(40.0, 3.0, 0.0)).unwrap();
            black_box(nav.to_nav(&e));
            black_box(nav.from_nav(1.0, 2.0));
            black_box(nav.nav_heading_error(93.0).unwrap());
            black_box(frame.enu_heading_at(&back, 12.0).unwrap());
            black_box(enu_heading_from_true_deg(271.0).unwrap());
            black_box(true_deg_from_enu_heading(0.3).unwrap());
            // error paths
            black_box(Lla::from_deg(f64::NAN, 0.0, 0.0).unwrap_err());
            black_box(NavFrame::new(e, e).unwrap_err());
        }
    });
    assert_eq!(n, 0);
}

#[test]
fn drive_map_does_not_allocate() {
    let m = DriveMap::new(DriveParams::reference()).unwrap();
    let n = count(|| {
        for k in 0..1000 {
            let v = (k as f64 - 500.0) * 1e-4;
            let c = black_box(m.speed_to_freq(v).unwrap());
            black_box(m.command_speed(&c).unwrap());
            black_box(m.freq_to_speed(k as f64 * 0.15).unwrap());
            black_box(m.speed_to_freq(f64::NAN).unwrap_err());
        }
    });
    assert_eq!(n, 0);
}

#[test]
fn kinematics_steps_do_not_allocate() {
    let p = LateralParams {
        n_sub: 128,
        span_m: 50.0,
        track_m: 2.9,
    };
    let mut m = LateralMachine::new(p, Pose::default()).unwrap();
    let sub = [0.025; 128];
    let bad = [f64::NAN; 128];
    let mut out = [PoseRate::default(); 129];
    let c = FourWs::new(FourWsParams::reference()).unwrap();
    let mut prev = [WheelCmd::default(); 4];
    let n = count(|| {
        for k in 0..200 {
            let input = LateralInput {
                v_left: 0.024,
                v_right: 0.026,
                sub_speeds: &sub,
            };
            m.step(&input, 0.1).unwrap();
            m.rates(&input, &mut out).unwrap();
            lateral_rates(&p, m.poses(), &input, &mut out).unwrap();
            let bad_in = LateralInput {
                sub_speeds: &bad,
                ..input
            };
            black_box(m.step(&bad_in, 0.1).unwrap_err());
            let t = BodyTwist::new(0.7 * (k as f64 * 0.1).cos(), 0.3, 0.05);
            black_box(c.inverse(&t).unwrap());
            prev = c.inverse_near(&t, &prev).unwrap();
            black_box(c.forward(&prev).unwrap());
            black_box(advance_body(&Pose::default(), &t, 0.02).unwrap());
            black_box(c.inverse(&BodyTwist::new(f64::NAN, 0.0, 0.0)).unwrap_err());
        }
    });
    assert_eq!(n, 0);
}

#[test]
fn metrics_do_not_allocate() {
    let mut s = ErrorStats::new();
    let mut t = IrrigatorStats::new(4).unwrap();
    let l = Line::through((0.0, 0.0), (40.0, 1.0)).unwrap();
    let n = count(|| {
        for k in 0..1000 {
            let e = (k as f64 * 0.37).sin() * 0.03;
            s.push(e).unwrap();
            t.push(e, e * 0.1, &[e, -e, 2.0 * e, 0.5 * e]).unwrap();
            black_box(t.push(e, e, &[e]).unwrap_err());
            black_box(l.signed_offset((k as f64, e)).unwrap());
            black_box(s.summary());
            black_box(improvement_percent(4.27, 3.24).unwrap());
        }
    });
    assert_eq!(n, 0);
}
