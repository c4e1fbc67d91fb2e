//! `IrrigatorController::with_sync_limit`: a sub-tower left behind stops any law.

use rt_core::machine::{
    IrrigatorController, IrrigatorInput, IrrigatorParams, PaperLaw, StopReason, TowerSample,
};

fn input(xs: &[f64]) -> IrrigatorInput {
    let mut i = IrrigatorInput {
        time: 0.0,
        v_s: 0.025,
        ..IrrigatorInput::default()
    };
    for (k, &x) in xs.iter().enumerate() {
        i.towers
            .push(TowerSample {
                x,
                y: 50.0 * k as f64,
                valid: true,
                age: 0.1,
                ..TowerSample::default()
            })
            .unwrap();
    }
    i
}

#[test]
fn sync_error_beyond_the_limit_latches_a_stop() {
    let law = PaperLaw::new(IrrigatorParams::paper()).unwrap();
    let mut ctl = IrrigatorController::new(law).with_sync_limit(0.30).unwrap();
    ctl.rearm();
    let ok = ctl.step(&input(&[1.0, 1.1, 0.9, 1.29, 0.75]), 0.1);
    assert_eq!(ok.stop, None, "0.29 m is within the limit");
    assert!(!ok.all_stopped());
    let out = ctl.step(&input(&[1.0, 1.1, 0.9, 0.69, 1.0]), 0.1);
    assert!(out.all_stopped());
    match out.stop {
        Some(StopReason::SyncLimit { index: 3, e_s }) => assert!((e_s + 0.31).abs() < 1e-12),
        other => panic!("{other:?}"),
    }
    // latched until re-armed
    assert!(ctl.step(&input(&[1.0; 5]), 0.1).all_stopped());
    ctl.rearm();
    assert_eq!(ctl.step(&input(&[1.0; 5]), 0.1).stop, None);
}

#[test]
fn without_a_limit_the_paper_law_drives_on_and_bad_limits_are_refused() {
    let law = PaperLaw::new(IrrigatorParams::paper()).unwrap();
    let mut ctl = IrrigatorController::new(law.clone());
    ctl.rearm();
    assert_eq!(ctl.step(&input(&[1.0, 1.0, 1.0, 0.5, 1.0]), 0.1).stop, None);
    let e = IrrigatorController::new(law.clone())
        .with_sync_limit(0.0)
        .unwrap_err();
    assert_eq!(e.field, "max_sync");
    assert!(
        IrrigatorController::new(law)
            .with_sync_limit(f64::NAN)
            .is_err()
    );
}

/// `with_standstill`: a stuck sub-tower at 3 m/min is stopped on the sync error
/// predicted at standstill (the other towers still coast the ramp), long before the
/// measured error reaches the limit; uniform motion never trips it.
#[test]
fn predicted_standstill_trips_on_a_stuck_tower_before_the_measured_limit() {
    use rt_core::machine::standstill::StandstillModel;
    let law = PaperLaw::new(IrrigatorParams::paper()).unwrap();
    // the 10 s per 50 Hz ramp: a tower at 3 m/min coasts ~0.41 m
    let mut ctl = IrrigatorController::new(law)
        .with_sync_limit(0.30)
        .unwrap()
        .with_standstill(StandstillModel::field(5.0))
        .unwrap();
    ctl.rearm();
    let v = 0.05;
    let stall = 30.0;
    let mut tripped = None;
    for k in 0..400 {
        let t = k as f64 * 0.1;
        // fixes at 5 Hz, 0.1 s old when they are first used
        let epoch = (t / 0.2).floor() * 0.2;
        let mut inp = input(&[0.0; 5]);
        inp.v_s = v; // the towers move as commanded
        inp.time = t + 0.1;
        for (i, s) in inp.towers.iter_mut().enumerate() {
            let moving_until = if i == 3 { epoch.min(stall) } else { epoch };
            s.x = v * moving_until;
            s.age = inp.time - epoch;
        }
        let out = ctl.step(&inp, 0.1);
        if let Some(r) = out.stop {
            tripped = Some((t, r));
            break;
        }
    }
    let (t, r) = tripped.expect("the stuck tower was never caught");
    assert!(t > stall, "tripped at {t} s on uniform motion: {r:?}");
    match r {
        StopReason::StandstillSync { index, e_s, e_stop } => {
            assert_eq!(index, 3);
            // a prediction without the coast would wait for a measured 0.22 m
            assert!(
                e_s.abs() < 0.15,
                "measured {e_s} m: the coast was not predicted"
            );
            assert!(e_stop < -0.22, "predicted {e_stop} m");
        }
        other => panic!("{other:?}"),
    }
    assert!(t < stall + 3.0, "caught {} s after the stall", t - stall);
}

/// The kernel's controller: measured limit, planning speed limit and the standstill
/// guard composed. The guard still catches the stuck tower; the set speed the law
/// sees is the limited one (lower main-drive frequency than without the limit), and
/// the guard's coast is that of the limited command.
#[test]
fn speed_limit_and_standstill_guard_compose() {
    use rt_core::machine::standstill::StandstillModel;
    let build = |limit: Option<f64>| {
        let law = PaperLaw::new(IrrigatorParams::paper()).unwrap();
        let ctl = IrrigatorController::new(law).with_sync_limit(0.30).unwrap();
        let ctl = match limit {
            Some(l) => ctl.with_speed_limit(l).unwrap(),
            None => ctl,
        };
        let mut ctl = ctl.with_standstill(StandstillModel::field(5.0)).unwrap();
        ctl.rearm();
        ctl
    };
    let mut ctl = build(Some(0.04));
    let mut free = build(None);
    assert_eq!(ctl.speed_limit(), Some(0.04));
    assert!(ctl.standstill().is_some());
    let v = 0.05;
    let stall = 30.0;
    let mut tripped = None;
    for k in 0..400 {
        let t = k as f64 * 0.1;
        let epoch = (t / 0.2).floor() * 0.2;
        let mut inp = input(&[0.0; 5]);
        inp.v_s = v;
        inp.time = t + 0.1;
        for (i, s) in inp.towers.iter_mut().enumerate() {
            let moving_until = if i == 3 { epoch.min(stall) } else { epoch };
            // the machine moves at the limited speed it is commanded
            s.x = 0.04 * moving_until;
            s.age = inp.time - epoch;
        }
        let out = ctl.step(&inp, 0.1);
        let out_free = free.step(&inp, 0.1);
        if t > 10.0 && t < stall && out.stop.is_none() && out_free.stop.is_none() {
            assert!(
                out.main_left.freq.hz < out_free.main_left.freq.hz,
                "{t} s: {} Hz limited, {} Hz free",
                out.main_left.freq.hz,
                out_free.main_left.freq.hz
            );
        }
        if let Some(r) = out.stop {
            tripped = Some((t, r));
            break;
        }
    }
    let (t, r) = tripped.expect("the stuck tower was never caught");
    assert!(t > stall, "tripped at {t} s on uniform motion: {r:?}");
    assert!(
        matches!(r, StopReason::StandstillSync { index: 3, .. }),
        "{r:?}"
    );
    // slower than the free 0.05 m/s, so the coast is shorter and the trip later
    assert!(t < stall + 5.0, "caught {} s after the stall", t - stall);
}
