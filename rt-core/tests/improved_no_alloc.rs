//! Proves that the improved irrigator law's `step` does not allocate, directly and
//! behind `IrrigatorController` with the sync limit (the kernel's path): a counting
//! global allocator (thread-local counter) wraps the system allocator.

use rt_core::machine::improved::{ImprovedLaw, ImprovedParams, TowerSample};
use rt_core::machine::{IrrigatorController, IrrigatorInput};

#[path = "support/counting.rs"]
mod counting;
use counting::count;

#[test]
fn counter_sees_allocations() {
    let n = count(|| drop(std::hint::black_box(vec![1u8, 2, 3])));
    assert!(n >= 1);
}

/// Closed loop: every tower moves at the ground speed its drive was commanded (a
/// VFD with an almost instant ramp, which the law's drive model is told).
#[test]
fn improved_law_steps_do_not_allocate() {
    let p = ImprovedParams::reference(4, 0.01);
    let mut law = ImprovedLaw::new(p).unwrap();
    let mut ctl = IrrigatorController::new(ImprovedLaw::new(p).unwrap())
        .with_sync_limit(0.15)
        .unwrap();
    ctl.rearm();
    let mut a = [TowerSample {
        valid: true,
        age: 0.1,
        ..TowerSample::default()
    }; 5];
    for (i, t) in a.iter_mut().enumerate() {
        t.y = 50.0 * i as f64;
    }
    let mut b = a;
    let mut input = IrrigatorInput {
        v_s: 0.025,
        ..IrrigatorInput::default()
    };
    for t in b {
        input.towers.push(t).unwrap();
    }
    let dt = 0.1;
    let n = count(|| {
        for _ in 0..2000 {
            let out = law.step(&a, 0.025, dt).unwrap();
            assert!(out.fault.is_none(), "{:?}", out.fault);
            a[0].x += 0.5 * (out.speeds[0] + out.speeds[1]) * dt;
            for (t, v) in a[1..].iter_mut().zip(&out.speeds[2..]) {
                t.x += v * dt;
            }
            for (dst, src) in input.towers.iter_mut().zip(b.iter()) {
                *dst = *src;
            }
            let out = ctl.step(&input, dt);
            assert!(out.stop.is_none(), "{:?}", out.stop);
            b[0].x += 0.5 * (out.main_left.speed + out.main_right.speed) * dt;
            for (i, d) in out.sub.iter().enumerate() {
                b[i + 1].x += d.speed * dt;
            }
        }
    });
    assert_eq!(n, 0, "{n} allocations in 4000 steps");
    assert!(
        a[0].x > 4.0 && b[0].x > 4.0,
        "the machine moved: {} {}",
        a[0].x,
        b[0].x
    );
}
