//! Proves that no controller's `step` allocates: a counting global allocator wraps the
//! system allocator, and every step runs many times between two reads of the counter.
//!
//! The counter is thread-local so that the test harness (which runs tests in parallel
//! threads and allocates for its own bookkeeping) cannot disturb a measurement.

use rt_core::control::{
    CascadeParams, NeuronParams, NeuronPid, PaperGains, PathInput, PathLaw, PathParams, Pid,
    PidParams, RecursiveCascade, SubTowerCascade, project_by_heading,
};

#[path = "support/counting.rs"]
mod counting;
use counting::count;

#[test]
fn counter_sees_allocations() {
    // The harness itself must be able to fail: a Vec push is counted.
    let n = count(|| {
        let v: Vec<u64> = std::hint::black_box(vec![1, 2, 3]);
        drop(v);
    });
    assert!(n >= 1);
}

#[test]
fn path_law_step_does_not_allocate() {
    let mut law = PathLaw::new(PathParams::paper()).unwrap();
    let n = count(|| {
        for k in 0..1000 {
            let x = k as f64 * 1e-3;
            let _ = std::hint::black_box(law.step(
                PathInput {
                    e_l: 0.5 - x,
                    e_theta: 0.01 * x,
                    v_s: 0.025,
                },
                0.1,
            ));
            let _ = std::hint::black_box(law.step(
                PathInput {
                    e_l: f64::NAN,
                    e_theta: 0.0,
                    v_s: 0.0,
                },
                0.1,
            ));
        }
        law.reset();
    });
    assert_eq!(n, 0);
}

#[test]
fn cascade_steps_do_not_allocate() {
    let p = CascadeParams {
        n_towers: 128,
        ..CascadeParams::paper()
    };
    let mut c = SubTowerCascade::new(p).unwrap();
    let mut r = RecursiveCascade::new(p).unwrap();
    let errs = [0.05f64; 128];
    let n = count(|| {
        for _ in 0..200 {
            let _ = std::hint::black_box(c.step(0.02, &errs, 0.5));
            let _ = std::hint::black_box(r.step(0.02, &errs, 0.5));
            let _ = std::hint::black_box(c.step(0.02, &errs[..3], 0.5));
        }
        c.reset();
        r.reset();
    });
    assert_eq!(n, 0);
}

#[test]
fn pid_and_neuron_steps_do_not_allocate() {
    let mut pid = Pid::new(PidParams {
        gains: PaperGains::sprayer_pid(),
        out_min: -1.0,
        out_max: 1.0,
    })
    .unwrap();
    let mut neuron = NeuronPid::new(NeuronParams::sprayer(1.0)).unwrap();
    let n = count(|| {
        for k in 0..1000 {
            let e = ((k % 17) as f64 - 8.0) * 0.01;
            let _ = std::hint::black_box(pid.step(e, 0.1));
            let _ = std::hint::black_box(neuron.step(e, 0.1));
            let _ = std::hint::black_box(project_by_heading(e, 0.3));
            let _ = std::hint::black_box(neuron.step(f64::INFINITY, 0.1));
        }
        pid.reset();
        neuron.reset();
    });
    assert_eq!(n, 0);
}

#[test]
fn route_tracker_and_job_fsm_do_not_allocate() {
    use rt_core::job::{JobFsm, JobInput};
    use rt_core::route::{FieldPlan, Point, Route, RouteTracker, Side, TrackerParams};
    let route = Route::plan(&FieldPlan::rectangle(
        Point::new(0.0, 0.0),
        0.0,
        20.0,
        3.0,
        4,
        Side::Left,
    ))
    .unwrap();
    let mut tracker = RouteTracker::new(TrackerParams::default()).unwrap();
    let mut fsm = JobFsm::new();
    let n = count(|| {
        for k in 0..400 {
            let x = (k as f64 * 0.1) % 20.0;
            let p = tracker.update(&route, Point::new(x, 0.0)).unwrap();
            let o = fsm.step(&JobInput {
                run: true,
                position_valid: true,
                kind: p.segment.kind,
                direction: p.segment.direction,
                route_done: p.done,
                fault: None,
            });
            std::hint::black_box(o);
        }
        tracker.reset();
        fsm.reset();
    });
    assert_eq!(n, 0);
}

#[test]
fn machine_controller_steps_do_not_allocate() {
    use rt_core::job::JobFault;
    use rt_core::kinematics::Pose;
    use rt_core::machine::{
        IrrigatorController, IrrigatorInput, IrrigatorParams, PaperLaw, SprayerController,
        SprayerInput, SprayerLawKind, SprayerParams, TowerSample,
    };
    use rt_core::route::{FieldPlan, Point, Route, Side};

    // irrigator at the largest tower count
    let mut p = IrrigatorParams::paper();
    p.cascade.n_towers = rt_core::control::MAX_SUB_TOWERS;
    let mut irr = IrrigatorController::new(PaperLaw::new(p).unwrap());
    let mut input = IrrigatorInput {
        time: 0.0,
        v_s: 0.02,
        towers: heapless::Vec::new(),
    };
    for i in 0..=p.cascade.n_towers {
        input
            .towers
            .push(TowerSample {
                x: 0.01 * (i % 3) as f64,
                y: 50.0 * i as f64,
                heading_error: 0.001,
                valid: true,
                age: 0.1,
            })
            .unwrap();
    }
    let mut stale = input.clone();
    stale.towers[7].age = 1.0;

    let route = Route::plan(&FieldPlan::rectangle(
        Point::new(0.0, 0.0),
        0.0,
        20.0,
        3.0,
        4,
        Side::Left,
    ))
    .unwrap();
    let mut pid =
        SprayerController::new(SprayerParams::paper(SprayerLawKind::Pid), route.clone()).unwrap();
    let mut neuron =
        SprayerController::new(SprayerParams::paper(SprayerLawKind::Neuron), route).unwrap();
    let mut s_in = SprayerInput {
        pose: Pose::new(1.0, 0.05, 0.01),
        valid: true,
        age: 0.05,
        run: true,
        fault: None,
        steer_angles: None,
    };

    let n = count(|| {
        irr.rearm();
        for k in 0..200 {
            input.time = k as f64;
            std::hint::black_box(irr.step(&input, 1.0));
        }
        std::hint::black_box(irr.step(&stale, 1.0));
        for k in 0..400 {
            s_in.pose.x = 1.0 + (k as f64) * 0.07;
            std::hint::black_box(pid.step(&s_in, 0.1));
            std::hint::black_box(neuron.step(&s_in, 0.1));
        }
        s_in.fault = Some(JobFault::Actuator);
        std::hint::black_box(pid.step(&s_in, 0.1));
        pid.rearm();
        neuron.restart();
    });
    assert_eq!(n, 0);
}
