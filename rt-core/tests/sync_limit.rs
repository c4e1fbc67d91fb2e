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
