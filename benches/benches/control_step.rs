//! Cost of one control step of the machine controllers (issue 7, control half).
//!
//! * `irrigator/<T>`: `IrrigatorController<PaperLaw>::step` for a machine of T towers in
//!   total (the main tower plus T − 1 sub-towers; T = 5 is seed 000's machine), with
//!   the path law, the cascade and the Table 1 drive map for every drive. T = 5, 20,
//!   100.
//! * `sprayer/pid`, `sprayer/neuron`: `SprayerController::step` in the middle of a
//!   spray row (route tracker, job FSM, lateral + heading law, 4WS inverse
//!   kinematics).
//!
//! Inputs cycle through a small precomputed set of slightly different poses so that
//! every step does real arithmetic on fresh values, and none of them trips a stop
//! (the bench asserts that before timing).
//!
//! After criterion's own output (wall time) the bench prints a short report: median
//! thread-CPU ns/step of each case over several batches, the 100-tower / 5-tower ratio and the cost
//! per extra tower. Targets (issue 7): 5 towers ≤ 1 µs, 100 towers ≤ 20 µs, linear in
//! the tower count. The report is skipped when criterion runs in `--test` or `--list`
//! mode.

use std::hint::black_box;

use criterion::{BenchmarkId, Criterion};
use rt_core::kinematics::Pose;
use rt_core::machine::{
    IrrigatorController, IrrigatorInput, IrrigatorParams, PaperLaw, SprayerController,
    SprayerInput, SprayerLawKind, SprayerParams, TowerSample,
};
use rt_core::route::{FieldPlan, Point, Route, Side};

const TOWER_COUNTS: [usize; 3] = [5, 20, 100];
const INPUTS: usize = 16;
/// Control period of the irrigator (seed 000, 1 Hz) and the sprayer (seed 001, 10 Hz), s.
const IRRIGATOR_DT: f64 = 1.0;
const SPRAYER_DT: f64 = 0.1;

struct IrrigatorCase {
    ctl: IrrigatorController<PaperLaw>,
    inputs: Vec<IrrigatorInput>,
    k: usize,
}

impl IrrigatorCase {
    fn new(towers: usize) -> Self {
        let mut p = IrrigatorParams::paper();
        p.cascade.n_towers = towers - 1;
        let mut ctl = IrrigatorController::new(PaperLaw::new(p).expect("paper params"));
        ctl.rearm();
        let span = 50.0; // m, seed 000 span length L (only the law's sync errors use x)
        let inputs = (0..INPUTS)
            .map(|j| {
                let phase = j as f64 / INPUTS as f64 * std::f64::consts::TAU;
                let mut input = IrrigatorInput {
                    time: j as f64,
                    v_s: 0.025,
                    towers: heapless::Vec::new(),
                };
                for i in 0..towers {
                    let wobble = (phase + 0.7 * i as f64).sin();
                    input
                        .towers
                        .push(TowerSample {
                            x: 10.0 + 0.02 * wobble,
                            y: if i == 0 {
                                0.05 * wobble
                            } else {
                                span * i as f64
                            },
                            heading_error: 0.002 * wobble,
                            valid: true,
                            age: 0.2,
                        })
                        .expect("tower count within MAX_TOWERS");
                }
                input
            })
            .collect();
        let mut case = Self { ctl, inputs, k: 0 };
        for _ in 0..INPUTS {
            let out = case.step();
            assert_eq!(out, None, "bench input stops the irrigator");
        }
        case
    }

    #[inline]
    fn step(&mut self) -> Option<rt_core::machine::StopReason> {
        let input = &self.inputs[self.k % INPUTS];
        self.k = self.k.wrapping_add(1);
        let out = self.ctl.step(black_box(input), IRRIGATOR_DT);
        let stop = out.stop;
        black_box(out);
        stop
    }
}

struct SprayerCase {
    ctl: SprayerController,
    inputs: [SprayerInput; INPUTS],
    k: usize,
}

impl SprayerCase {
    fn new(law: SprayerLawKind) -> Self {
        // one long row: the pose stays mid-row, so every step runs the whole chain
        let route = Route::plan(&FieldPlan::rectangle(
            Point::new(0.0, 0.0),
            0.0,
            1000.0,
            3.0,
            2,
            Side::Left,
        ))
        .expect("route");
        let ctl = SprayerController::new(SprayerParams::paper(law), route).expect("paper params");
        let inputs = core::array::from_fn(|j| {
            let phase = j as f64 / INPUTS as f64 * std::f64::consts::TAU;
            SprayerInput {
                pose: Pose::new(
                    500.0 + 0.01 * j as f64,
                    0.03 * phase.sin(),
                    0.01 * phase.cos(),
                ),
                valid: true,
                age: 0.05,
                run: true,
                fault: None,
                steer_angles: None,
            }
        });
        let mut case = Self { ctl, inputs, k: 0 };
        for _ in 0..INPUTS {
            assert!(case.step(), "bench input does not spray");
        }
        case
    }

    #[inline]
    fn step(&mut self) -> bool {
        let input = &self.inputs[self.k % INPUTS];
        self.k = self.k.wrapping_add(1);
        let out = self.ctl.step(black_box(input), SPRAYER_DT);
        let pump = out.pump;
        black_box(out);
        pump
    }
}

fn criterion_benches(c: &mut Criterion) {
    let mut g = c.benchmark_group("control_step/irrigator");
    for towers in TOWER_COUNTS {
        let mut case = IrrigatorCase::new(towers);
        g.bench_with_input(BenchmarkId::from_parameter(towers), &towers, |b, _| {
            b.iter(|| case.step())
        });
    }
    g.finish();
    let mut g = c.benchmark_group("control_step/sprayer");
    for (name, law) in [
        ("pid", SprayerLawKind::Pid),
        ("neuron", SprayerLawKind::Neuron),
    ] {
        let mut case = SprayerCase::new(law);
        g.bench_function(name, |b| b.iter(|| case.step()));
    }
    g.finish();
}

/// CPU time consumed by this thread, ns. Unlike wall time it does not count the time
/// the thread waits for a core, so the figure stays meaningful on a loaded machine.
fn thread_cpu_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; CLOCK_THREAD_CPUTIME_ID is always
    // available on Linux.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    assert_eq!(rc, 0, "clock_gettime(CLOCK_THREAD_CPUTIME_ID)");
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Median thread-CPU ns per call of `f` over `batches` batches of about 20 ms CPU each.
fn ns_per_step(mut f: impl FnMut(), batches: usize) -> f64 {
    // calibrate the batch size
    let mut n = 64u64;
    loop {
        let t = thread_cpu_ns();
        for _ in 0..n {
            f();
        }
        if thread_cpu_ns() - t >= 20_000_000 || n >= 1 << 26 {
            break;
        }
        n *= 2;
    }
    let mut per = Vec::with_capacity(batches);
    for _ in 0..batches {
        let t = thread_cpu_ns();
        for _ in 0..n {
            f();
        }
        per.push((thread_cpu_ns() - t) as f64 / n as f64);
    }
    per.sort_by(f64::total_cmp);
    per[batches / 2]
}

fn report() {
    const BATCHES: usize = 21;
    println!();
    println!("control_step report (thread CPU time, median of {BATCHES} batches of ~20 ms)");
    let mut irr = Vec::new();
    for towers in TOWER_COUNTS {
        let mut case = IrrigatorCase::new(towers);
        let ns = ns_per_step(
            || {
                black_box(case.step());
            },
            BATCHES,
        );
        println!(
            "  irrigator {towers:>3} towers: {ns:>9.1} ns/step  ({:.1} ns/tower)",
            ns / towers as f64
        );
        irr.push((towers, ns));
    }
    let (t5, n5) = irr[0];
    let (t20, n20) = irr[1];
    let (t100, n100) = irr[2];
    let per_tower = (n100 - n20) / (t100 - t20) as f64;
    let fixed = n20 - per_tower * t20 as f64;
    println!(
        "  ratio {t100}/{t5} towers: {:.2} (tower count ratio {})",
        n100 / n5,
        t100 / t5
    );
    println!(
        "  linear fit through {t20} and {t100}: {fixed:.1} ns + {per_tower:.1} ns/tower; \
         predicts {:.1} ns at {t5} (measured {n5:.1})",
        fixed + per_tower * t5 as f64
    );
    for (name, law) in [
        ("pid", SprayerLawKind::Pid),
        ("neuron", SprayerLawKind::Neuron),
    ] {
        let mut case = SprayerCase::new(law);
        let ns = ns_per_step(
            || {
                black_box(case.step());
            },
            BATCHES,
        );
        println!("  sprayer {name:<6}: {ns:>9.1} ns/step");
    }
    let ok = |b: bool| if b { "met" } else { "MISSED" };
    println!(
        "  targets: {t5} towers <= 1000 ns: {}; {t100} towers <= 20000 ns: {}",
        ok(n5 <= 1000.0),
        ok(n100 <= 20_000.0)
    );
}

fn main() {
    let mut c = Criterion::default().configure_from_args();
    criterion_benches(&mut c);
    c.final_summary();
    let args: Vec<String> = std::env::args().collect();
    if !args.iter().any(|a| a == "--test" || a == "--list") {
        report();
    }
}
