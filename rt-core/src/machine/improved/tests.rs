use super::*;

fn samples(xs: &[f64], age: f64) -> [TowerSample; 5] {
    let mut s = [TowerSample::default(); 5];
    for (k, t) in s.iter_mut().enumerate() {
        *t = TowerSample {
            x: xs[k],
            y: 0.0,
            heading_error: 0.0,
            age,
            valid: true,
        };
    }
    s
}

const V: f64 = 0.025;

#[test]
fn lagging_tower_is_sped_up_and_leading_tower_slowed() {
    let mut law = ImprovedLaw::new(ImprovedParams::reference(4, 10.0)).unwrap();
    let out = law
        .step(&samples(&[0.0, -0.05, 0.0, 0.05, 0.0], 0.2), V, 0.1)
        .unwrap();
    assert!(out.fault.is_none());
    let main = 0.5 * (out.speeds[0] + out.speeds[1]);
    assert!(
        out.speeds[2] > main + 1e-4,
        "lagging tower 1 must speed up: {:?}",
        &out.speeds[..6]
    );
    assert!(
        out.speeds[4] < main - 1e-4,
        "leading tower 3 must slow down"
    );
    assert!((out.speeds[3] - main).abs() < 0.05 * 0.05 + 1e-9);
    assert!(out.freq[2].hz > out.freq[0].hz);
}

#[test]
fn invalid_or_stale_tower_stops_every_drive() {
    let mut law = ImprovedLaw::new(ImprovedParams::reference(4, 10.0)).unwrap();
    let mut s = samples(&[0.0; 5], 0.2);
    assert!(law.step(&s, V, 0.1).unwrap().fault.is_none());
    s[3].valid = false;
    let out = law.step(&s, V, 0.1).unwrap();
    assert_eq!(
        out.fault,
        Some(ImprovedFault::Tower {
            index: 3,
            reason: TowerFault::Invalid
        })
    );
    assert!(out.freq.iter().all(|f| f.hz == 0.0));
    s[3].valid = true;
    s[0].age = 5.0;
    let out = law.step(&s, V, 0.1).unwrap();
    assert_eq!(
        out.fault,
        Some(ImprovedFault::Tower {
            index: 0,
            reason: TowerFault::Stale
        })
    );
}

#[test]
fn non_finite_input_is_rejected_before_any_state_change() {
    let mut law = ImprovedLaw::new(ImprovedParams::reference(4, 10.0)).unwrap();
    law.step(&samples(&[0.0; 5], 0.2), V, 0.1).unwrap();
    let before = law.clone();
    let mut s = samples(&[0.0; 5], 0.2);
    s[2].x = f64::NAN;
    assert!(matches!(
        law.step(&s, V, 0.1),
        Err(StepError::NonFinite { .. })
    ));
    assert!(matches!(
        law.step(&samples(&[0.0; 5], 0.2), V, 0.0),
        Err(StepError::BadDt { .. })
    ));
    assert_eq!(law.xh, before.xh);
    assert_eq!(law.now, before.now);
    assert_eq!(law.cmd_hz, before.cmd_hz);
}

#[test]
fn old_sample_is_judged_against_the_prediction_at_its_epoch() {
    // Towers really move at the modelled speed; samples arrive 0.5 s old. With the
    // epoch taken into account the innovations stay ~0 and no bias is learnt; a law
    // that used the samples as fresh would see every tower 0.5 s behind.
    let mut law = ImprovedLaw::new(ImprovedParams::reference(4, 0.01)).unwrap();
    let dt = 0.1;
    let mut t = 0.0;
    let mut truth = [0.0f64; 5];
    let mut speeds = [0.0f64; 6];
    let mut hist: [[f64; 5]; 8] = [[0.0; 5]; 8];
    for k in 0..600 {
        t += dt;
        for i in 0..5 {
            let v = if i == 0 {
                0.5 * (speeds[0] + speeds[1])
            } else {
                speeds[i + 1]
            };
            truth[i] += v * dt;
        }
        hist[k % 8] = truth;
        let old = hist[(k + 8 - 5) % 8]; // 0.5 s ago
        let out = law
            .step(&samples(&old, if k >= 5 { 0.5 } else { 0.0 }), V, dt)
            .unwrap();
        assert!(out.fault.is_none());
        for d in 0..6 {
            speeds[d] = law.map.command_speed(&out.freq[d]).unwrap();
        }
    }
    for b in &law.dh[..5] {
        assert!(
            b.abs() < 2e-4,
            "bias learnt from a mere delay: {:?}",
            &law.dh[..5]
        );
    }
    // The estimate is of the present position, not of the delayed sample's.
    for i in 0..5 {
        assert!(
            (law.xh[i] - truth[i]).abs() < 2e-3,
            "tower {i}: {} vs {}",
            law.xh[i],
            truth[i]
        );
    }
    assert!(t > 59.0);
}

#[test]
fn stuck_drive_stops_the_machine() {
    let mut law = ImprovedLaw::new(ImprovedParams::reference(1, 0.01)).unwrap();
    let dt = 0.1;
    let (mut x0, mut x1) = (0.0, 0.0);
    let mut v0 = 0.0;
    for _ in 0..3000 {
        x0 += v0 * dt; // sub-tower 1 never moves
        let s = [
            TowerSample {
                x: x0,
                valid: true,
                ..Default::default()
            },
            TowerSample {
                x: x1,
                valid: true,
                ..Default::default()
            },
        ];
        let out = law.step(&s, V, dt).unwrap();
        if let Some(f) = out.fault {
            assert!(
                matches!(
                    f,
                    ImprovedFault::DriveStuck { drive: 2 }
                        | ImprovedFault::SyncLimit { index: 1, .. }
                        | ImprovedFault::ModelMismatch { index: 1, .. }
                ),
                "{f:?}"
            );
            assert!((x1 - x0).abs() <= 0.31, "stopped only at {} m", x1 - x0);
            return;
        }
        v0 = 0.5
            * (law.map.command_speed(&out.freq[0]).unwrap()
                + law.map.command_speed(&out.freq[1]).unwrap());
        x1 += 0.0;
    }
    panic!("a stuck drive was never detected");
}

#[test]
fn chi_square_quantiles_match_the_tables() {
    // Tabulated: chi2(1) 10.828 at 1e-3, 23.928 at 1e-6; chi2(10) 29.588 at 1e-3,
    // 47.05 (approx.) at 1e-6.
    assert!((chi2_quantile(1, 1e-3) - 10.828).abs() < 0.05);
    assert!((chi2_quantile(1, 1e-6) - 23.928).abs() < 0.1);
    assert!((chi2_quantile(10, 1e-3) - 29.588).abs() < 0.3);
    assert!((chi2_quantile(10, 1e-6) - 47.05).abs() < 1.0);
    assert!(chi2_quantile(10, 1e-9) > chi2_quantile(10, 1e-6));
}

/// Deterministic standard normal samples (LCG + Box-Muller).
struct Gauss(u64);
impl Gauss {
    fn uniform(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((self.0 >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }
    fn next(&mut self) -> f64 {
        let (u, v) = (self.uniform(), self.uniform());
        libm::sqrt(-2.0 * libm::log(u)) * libm::cos(core::f64::consts::TAU * v)
    }
}

/// Towers that move exactly as the drive model says, sampled at 2 Hz with
/// `sigma` per-axis noise; `jump` adds a one-off offset to tower 2 at sample 2000.
fn noisy_run(sigma: f64, samples: usize, jump: f64) -> Option<(usize, ImprovedFault)> {
    noisy_law(sigma, samples, jump).0
}

fn noisy_law(
    sigma: f64,
    samples: usize,
    jump: f64,
) -> (Option<(usize, ImprovedFault)>, ImprovedLaw) {
    let mut law = ImprovedLaw::new(ImprovedParams::reference(4, 0.01)).unwrap();
    let mut g = Gauss(7);
    let dt = 0.1;
    let mut truth = [0.0f64; 5];
    let mut speeds = [0.0f64; 6];
    let mut s = samples_at(&truth, 0.0);
    for k in 0..samples * 5 {
        for i in 0..5 {
            let v = if i == 0 {
                0.5 * (speeds[0] + speeds[1])
            } else {
                speeds[i + 1]
            };
            truth[i] += v * dt;
        }
        if k % 5 == 0 {
            s = samples_at(&truth, 0.0);
            for t in s.iter_mut() {
                t.x += sigma * g.next();
            }
            if k / 5 == 2000 {
                s[2].x += jump;
            }
        } else {
            for t in s.iter_mut() {
                t.age += dt;
            }
        }
        let out = law.step(&s, V, dt).unwrap();
        if let Some(f) = out.fault {
            return (Some((k / 5, f)), law);
        }
        for d in 0..6 {
            speeds[d] = law.map.command_speed(&out.freq[d]).unwrap();
        }
    }
    (None, law)
}

fn samples_at(xs: &[f64; 5], age: f64) -> [TowerSample; 5] {
    samples(xs, age)
}

#[test]
fn ordinary_noise_never_trips_the_gate_but_a_receiver_jump_does() {
    // 2 cm per axis: the innovation σ is ~2.1 cm, so a fixed 8 cm gate (3.8 σ) trips
    // about once in 7000 samples; here are 5 × 6000.
    assert_eq!(noisy_run(0.02, 6000, 0.0), None);
    assert_eq!(noisy_run(0.014, 6000, 0.0), None);
    // A 40 cm jump of one receiver is a mismatch at once.
    match noisy_run(0.02, 2100, 0.4) {
        Some((
            2000,
            ImprovedFault::ModelMismatch {
                index: 2,
                nis,
                limit,
                ..
            },
        )) => {
            assert!(nis > limit)
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn the_noise_estimate_follows_the_receivers_within_its_bounds() {
    let (fault, law) = noisy_law(0.01, 4000, 0.0);
    assert_eq!(fault, None);
    for k in 0..5 {
        let sg = law.noise_sigma(k);
        assert!(sg > 0.007 && sg < 0.014, "tower {k}: σ̂ = {sg}");
    }
    let p = ImprovedParams {
        noise_sigma_max: 0.001,
        ..ImprovedParams::reference(4, 0.01)
    };
    assert!(matches!(
        ImprovedLaw::new(p),
        Err(ParamError {
            field: "noise_sigma_max",
            ..
        })
    ));
}

#[test]
fn measured_sync_backstop_is_widened_by_the_estimated_noise() {
    let (fault, law) = noisy_law(0.02, 3000, 0.0);
    assert_eq!(fault, None);
    // z (6.1 at p = 1e-9) · √2 · σ̂ (~2 cm): a raw 2 cm-per-axis difference cannot
    // reach the measured limit plus this; a lost estimator still can.
    for i in 1..=4 {
        let m = IrrigatorLaw::measured_sync_margin(&law, i);
        assert!(m > 0.10 && m < 0.30, "sub-tower {i}: margin {m}");
    }
    assert_eq!(IrrigatorLaw::measured_sync_margin(&law, 0), 0.0);
    assert_eq!(IrrigatorLaw::measured_sync_margin(&law, 5), 0.0);
}

#[test]
fn runs_behind_the_common_interface_and_latch() {
    use crate::machine::{IrrigatorController, IrrigatorInput, StopReason};
    let law = ImprovedLaw::new(ImprovedParams::reference(4, 10.0)).unwrap();
    let mut ctl = IrrigatorController::new(law);
    let mut input = IrrigatorInput {
        time: 0.0,
        v_s: V,
        towers: heapless::Vec::new(),
    };
    for t in samples(&[0.0, -0.05, 0.0, 0.0, 0.0], 0.2) {
        input.towers.push(t).unwrap();
    }
    assert_eq!(ctl.step(&input, 0.1).stop, Some(StopReason::NotArmed));
    ctl.rearm();
    let out = ctl.step(&input, 0.1);
    assert_eq!(out.stop, None);
    assert_eq!(out.sub.len(), 4);
    assert!(
        out.sub[0].speed > out.sub[1].speed,
        "lagging tower 1 sped up"
    );
    assert!(out.main_left.freq.hz > 0.0);
    // An invalid tower may carry NaN: it is a stop, not a refused step.
    input.towers[2].valid = false;
    input.towers[2].x = f64::NAN;
    let out = ctl.step(&input, 0.1);
    assert!(out.all_stopped());
    assert_eq!(
        out.stop,
        Some(StopReason::Tower {
            index: 2,
            fault: TowerFault::Invalid
        })
    );
    input.towers[2].valid = true;
    input.towers[2].x = 0.0;
    assert!(
        ctl.step(&input, 0.1).all_stopped(),
        "latched until re-armed"
    );
}
