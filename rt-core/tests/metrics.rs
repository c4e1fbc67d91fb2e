//! Metrics with hand-computed data: Table 3 statistics (seed 000), point-to-line
//! error (seed 001 eq 15-16) and improvement ratio (eq 17).

use rt_core::metrics::*;

fn close(a: f64, b: f64, tol: f64, what: &str) {
    assert!((a - b).abs() <= tol, "{what}: {a} vs {b} (tol {tol})");
}

#[test]
fn error_stats_hand_computed() {
    // e = 1, -2, 3, -4: mean|e| = 2.5, max|e| = 4, mean = -0.5,
    // deviations 1.5, -1.5, 3.5, -3.5 -> Σ² = 29 -> population std √(29/4) = 2.692 582,
    // sample std √(29/3) = 3.109 126; |e| = 1..4 -> std √1.25 = 1.118 034;
    // rms √(30/4) = 2.738 613.
    let mut s = ErrorStats::new();
    for e in [1.0, -2.0, 3.0, -4.0] {
        s.push(e).unwrap();
    }
    let m = s.summary().unwrap();
    assert_eq!(m.count, 4);
    close(m.mean_abs, 2.5, 1e-15, "mean abs");
    close(m.max_abs, 4.0, 0.0, "max abs");
    close(m.mean, -0.5, 1e-15, "mean");
    close(m.std, 2.692_582_403_567, 1e-12, "population std");
    close(
        s.std_sample().unwrap(),
        3.109_126_351_029,
        1e-12,
        "sample std",
    );
    close(m.std_abs, 1.118_033_988_750, 1e-12, "std of |e|");
    close(s.rms(), 2.738_612_787_526, 1e-12, "rms");
}

#[test]
fn empty_and_single_sample() {
    let mut s = ErrorStats::new();
    assert_eq!(s.summary(), None);
    assert_eq!(s.std(), 0.0);
    assert_eq!(s.std_sample(), None);
    s.push(-0.03).unwrap();
    let m = s.summary().unwrap();
    close(m.mean_abs, 0.03, 1e-15, "mean abs");
    close(m.max_abs, 0.03, 1e-15, "max");
    assert_eq!(m.std, 0.0);
    assert_eq!(s.std_sample(), None);
    s.reset();
    assert_eq!(s.count(), 0);
}

#[test]
fn non_finite_samples_are_rejected_and_not_counted() {
    let mut s = ErrorStats::new();
    s.push(1.0).unwrap();
    assert_eq!(
        s.push(f64::NAN),
        Err(MetricsError::NonFinite { field: "sample" })
    );
    assert!(s.push(f64::INFINITY).is_err());
    assert_eq!(s.count(), 1);
    close(s.mean(), 1.0, 0.0, "mean unchanged");
}

#[test]
fn welford_is_stable_with_a_large_offset() {
    // Naive Σx² - (Σx)²/n loses everything here; Welford keeps it.
    let mut s = ErrorStats::new();
    for k in 0..10_000 {
        s.push(1e6 + if k % 2 == 0 { 0.01 } else { -0.01 }).unwrap();
    }
    close(s.std(), 0.01, 1e-9, "std");
    close(s.mean(), 1e6, 1e-6, "mean");
}

#[test]
fn merge_equals_one_pass() {
    let data = [0.3, -1.2, 2.5, 0.0, -0.7, 4.1, -3.3, 0.9];
    let mut all = ErrorStats::new();
    let (mut a, mut b) = (ErrorStats::new(), ErrorStats::new());
    for (i, &e) in data.iter().enumerate() {
        all.push(e).unwrap();
        if i < 3 {
            a.push(e).unwrap()
        } else {
            b.push(e).unwrap()
        }
    }
    a.merge(&b);
    assert_eq!(a.count(), all.count());
    close(a.mean(), all.mean(), 1e-14, "mean");
    close(a.std(), all.std(), 1e-14, "std");
    close(a.mean_abs(), all.mean_abs(), 1e-14, "mean abs");
    close(a.std_abs(), all.std_abs(), 1e-14, "std abs");
    close(a.max_abs(), 4.1, 0.0, "max");
    let mut e = ErrorStats::new();
    e.merge(&all);
    assert_eq!(e, all);
}

#[test]
fn irrigator_table3_statistics() {
    let mut t = IrrigatorStats::new(2).unwrap();
    // Three cycles: e_l (m), e_θ (rad), e_s (m) of two sub-towers.
    t.push(0.01, 0.002, &[0.05, -0.02]).unwrap();
    t.push(-0.03, -0.004, &[0.01, 0.04]).unwrap();
    t.push(0.02, 0.0, &[-0.03, 0.01]).unwrap();
    close(t.lateral.mean_abs(), 0.02, 1e-15, "lateral mean abs");
    close(t.lateral.max_abs(), 0.03, 1e-15, "lateral max");
    // lateral: mean 0, Σe² = 0.0014 -> std √(0.0014/3) = 0.021 602.
    close(t.lateral.std(), 0.021_602_468_995, 1e-12, "lateral std");
    close(t.heading.max_abs(), 0.004, 1e-15, "heading max");
    close(t.sync()[0].mean_abs(), 0.03, 1e-15, "sync 1 mean abs");
    close(t.sync()[0].max_abs(), 0.05, 1e-15, "sync 1 max");
    close(t.sync()[1].mean_abs(), 0.07 / 3.0, 1e-15, "sync 2 mean abs");
    close(t.sync()[1].max_abs(), 0.04, 1e-15, "sync 2 max");
    // A bad sample adds nothing anywhere.
    assert_eq!(
        t.push(0.0, 0.0, &[0.0]),
        Err(MetricsError::WrongLength {
            field: "e_s",
            expected: 2,
            got: 1
        })
    );
    assert!(t.push(0.0, 0.0, &[0.0, f64::NAN]).is_err());
    assert!(t.push(f64::NAN, 0.0, &[0.0, 0.0]).is_err());
    assert_eq!(t.lateral.count(), 3);
    assert_eq!(t.sync()[0].count(), 3);
    t.reset();
    assert_eq!(t.sync().len(), 2);
    assert_eq!(t.sync()[1].count(), 0);
    assert!(IrrigatorStats::new(129).is_err());
}

#[test]
fn point_to_line_eq15_eq16() {
    // Line through (1, 1) and (4, 5): A = 4, B = -3, C = 4·(1-5) - 5·(1-4) = -1.
    let l = Line::through((1.0, 1.0), (4.0, 5.0)).unwrap();
    assert_eq!((l.a, l.b, l.c), (4.0, -3.0, -1.0));
    // (5, 1): |20 - 3 - 1| / 5 = 3.2, to the right of travel -> signed -3.2.
    close(l.distance((5.0, 1.0)).unwrap(), 3.2, 1e-15, "d");
    close(l.signed_offset((5.0, 1.0)).unwrap(), -3.2, 1e-15, "right");
    // (0, 3): |0 - 9 - 1| / 5 = 2, to the left -> +2.
    close(l.signed_offset((0.0, 3.0)).unwrap(), 2.0, 1e-15, "left");
    // On the line.
    close(l.distance((7.0, 9.0)).unwrap(), 0.0, 1e-15, "on line");
    // Reversing the direction flips the sign, not the distance.
    let r = Line::through((4.0, 5.0), (1.0, 1.0)).unwrap();
    close(
        r.signed_offset((0.0, 3.0)).unwrap(),
        -2.0,
        1e-15,
        "reversed",
    );
    assert_eq!(
        Line::through((2.0, 2.0), (2.0, 2.0)),
        Err(MetricsError::DegenerateLine)
    );
    assert!(Line::through((f64::NAN, 0.0), (1.0, 0.0)).is_err());
    assert!(l.distance((0.0, f64::INFINITY)).is_err());
}

#[test]
fn point_to_line_agrees_with_the_nav_frame() {
    use rt_core::geodesy::{Enu, NavFrame};
    let (p1, p2) = ((10.0, -4.0), (-20.0, 36.0));
    let l = Line::through(p1, p2).unwrap();
    let nav = NavFrame::new(Enu::new(p1.0, p1.1, 0.0), Enu::new(p2.0, p2.1, 0.0)).unwrap();
    for p in [(0.0, 0.0), (-30.0, 10.0), (5.5, 40.0)] {
        let (_, y) = nav.to_nav(&Enu::new(p.0, p.1, 0.0));
        close(
            l.signed_offset(p).unwrap(),
            y,
            1e-12,
            "signed offset = nav y",
        );
    }
}

#[test]
fn improvement_ratio_eq17_with_the_papers_numbers() {
    // Seed 001 §4: mean tracking error PID 4.27 cm -> single-neuron 3.24 cm: 24.1 %;
    // oblique field: max 7.38 -> 6.42: 13.0 %, mean 4.23 -> 3.17: 25.1 %.
    close(
        improvement_percent(4.27, 3.24).unwrap(),
        24.12,
        0.01,
        "mean, square",
    );
    close(
        improvement_percent(7.38, 6.42).unwrap(),
        13.01,
        0.01,
        "max, oblique",
    );
    close(
        improvement_percent(4.23, 3.17).unwrap(),
        25.06,
        0.01,
        "mean, oblique",
    );
    // The paper prints 15.9 % for max 7.63 -> 6.48, but eq 17 gives 15.07 %.
    close(
        improvement_percent(7.63, 6.48).unwrap(),
        15.072,
        0.001,
        "max, square",
    );
    assert!(improvement_percent(1.0, 1.5).unwrap() < 0.0);
    assert_eq!(
        improvement_percent(0.0, 1.0),
        Err(MetricsError::NonPositiveBaseline { value: 0.0 })
    );
    assert!(improvement_percent(f64::NAN, 1.0).is_err());
    assert!(improvement_percent(1.0, f64::NAN).is_err());
}
