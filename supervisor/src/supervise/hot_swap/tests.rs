//! The swap state machine driven by hand: each test plays the events the supervisor
//! loop would feed it and checks the phases, the actions and the verdict.

use super::*;

fn ms(n: u64) -> Duration {
    Duration::from_millis(n)
}

/// A TCP bridge with a data topic, machine not armed, 300 ms healthy budget, 100 ms
/// staleness window.
fn mbb() -> Params {
    Params {
        mbb: true,
        port_lock: false,
        handover: false,
        has_data: true,
        armed: false,
        last_seq: 0,
        healthy: ms(300),
        stale: ms(100),
        stop_grace: ms(1500),
    }
}

/// A serial bridge without port_lock.
fn bbm() -> Params {
    Params {
        mbb: false,
        ..mbb()
    }
}

fn tick(now: Instant) -> Tick {
    Tick {
        now,
        new_exited: None,
        old_exited: false,
        armed: false,
    }
}

fn exited(now: Instant) -> Tick {
    Tick {
        old_exited: true,
        ..tick(now)
    }
}

fn ok() -> Vec<Action> {
    vec![Action::Finish {
        ok: true,
        msg: String::new(),
    }]
}

fn failed(actions: &[Action]) -> &str {
    match actions {
        [Action::Finish { ok: false, msg }] => msg,
        other => panic!("expected one failed finish, got {other:?}"),
    }
}

#[test]
fn make_before_break_hands_over_after_the_replacement_delivers() {
    let t0 = Instant::now();
    let (mut m, first) = SwapMachine::begin(mbb(), t0);
    assert_eq!(first, Action::SpawnNew);
    assert_eq!(m.phase(), Phase::NewStarting);
    assert!(m.on_spawn(Ok(()), t0).is_empty());
    // the old publisher's samples: seq grows
    assert!(m.on_sample(40, t0 + ms(5), None).is_empty());
    assert!(m.on_sample(41, t0 + ms(15), Some(t0 + ms(5))).is_empty());
    m.on_heartbeat(true, t0 + ms(20));
    // healthy but not delivering yet: the old one keeps serving
    assert!(m.on_tick(tick(t0 + ms(22))).is_empty());
    assert_eq!(m.phase(), Phase::NewStarting);
    // a lower seq is the replacement's sample
    assert!(m.on_sample(1, t0 + ms(25), Some(t0 + ms(15))).is_empty());
    assert_eq!(
        m.on_tick(tick(t0 + ms(26))),
        vec![Action::SignalOld(Signal::Terminate)]
    );
    assert_eq!(m.phase(), Phase::OldStopping);
    assert!(m.awaits_old_exit());
    assert!(m.on_tick(exited(t0 + ms(40))).is_empty());
    assert_eq!(m.phase(), Phase::AwaitData);
    // the first sample from the replacement alone ends an unarmed swap
    assert_eq!(m.on_sample(2, t0 + ms(45), Some(t0 + ms(25))), ok());
    let v = m.verdict(true, "", None, Some(t0 + ms(45)), t0 + ms(45));
    assert!(v.ok);
    assert_eq!(v.message, "ok");
    // longest gap between two samples: 25 -> 45
    assert_eq!(v.gap, Some(ms(20)));
    assert_eq!(v.healthy_after, Some(ms(20)));
}

#[test]
fn make_before_break_without_data_hands_over_on_the_heartbeat() {
    let t0 = Instant::now();
    let p = Params {
        has_data: false,
        handover: true,
        ..mbb()
    };
    let (mut m, _) = SwapMachine::begin(p, t0);
    m.on_spawn(Ok(()), t0);
    m.on_heartbeat(false, t0 + ms(5));
    assert!(m.on_tick(tick(t0 + ms(6))).is_empty(), "not healthy yet");
    m.on_heartbeat(true, t0 + ms(10));
    assert_eq!(
        m.on_tick(tick(t0 + ms(11))),
        vec![Action::SignalOld(Signal::Handover)]
    );
    assert!(m.on_tick(exited(t0 + ms(20))).is_empty());
    assert_eq!(m.on_tick(tick(t0 + ms(22))), ok());
    let v = m.verdict(true, "", None, None, t0 + ms(22));
    assert_eq!(v.gap, None, "no data topic, no gap");
}

#[test]
fn make_before_break_replacement_that_never_comes_up_fails_and_keeps_the_old_one() {
    let t0 = Instant::now();
    let (mut m, _) = SwapMachine::begin(mbb(), t0);
    m.on_spawn(Ok(()), t0);
    assert!(
        m.on_tick(tick(t0 + MBB_START)).is_empty(),
        "limit not passed yet"
    );
    let a = m.on_tick(tick(t0 + MBB_START + ms(1)));
    assert_eq!(
        failed(&a),
        "replacement sent no healthy heartbeat in 5001 ms while the old bridge served \
         (limit 5000 ms)"
    );
    assert_eq!(m.old_fate(), OldFate::Keep);
}

#[test]
fn make_before_break_replacement_healthy_but_silent_fails() {
    let t0 = Instant::now();
    let (mut m, _) = SwapMachine::begin(mbb(), t0);
    m.on_spawn(Ok(()), t0);
    m.on_heartbeat(true, t0 + ms(30));
    let a = m.on_tick(tick(t0 + ms(5100)));
    assert_eq!(
        failed(&a),
        "replacement healthy after 30 ms but published no data in 5100 ms while the old \
         bridge served (limit 5000 ms)"
    );
    assert_eq!(m.old_fate(), OldFate::Keep);
}

#[test]
fn replacement_exit_fails_the_swap() {
    let t0 = Instant::now();
    let (mut m, _) = SwapMachine::begin(mbb(), t0);
    m.on_spawn(Ok(()), t0);
    let a = m.on_tick(Tick {
        new_exited: Some(Exit {
            status: "status 3".into(),
            ran: Duration::from_micros(12_340),
        }),
        ..tick(t0 + ms(13))
    });
    assert_eq!(failed(&a), "replacement exited with status 3 after 12.3 ms");
}

#[test]
fn spawn_failure_fails_the_swap_with_its_error() {
    let t0 = Instant::now();
    let (mut m, _) = SwapMachine::begin(mbb(), t0);
    let a = m.on_spawn(Err("exec: no such file".into()), t0);
    assert_eq!(failed(&a), "exec: no such file");
    assert_eq!(
        m.old_fate(),
        OldFate::Keep,
        "the old one was never told to stop"
    );
}

#[test]
fn break_before_make_stops_the_old_one_first_then_starts_the_replacement() {
    let t0 = Instant::now();
    let (mut m, first) = SwapMachine::begin(bbm(), t0);
    assert_eq!(first, Action::SignalOld(Signal::Terminate));
    assert_eq!(m.phase(), Phase::OldStopping);
    assert!(m.on_tick(tick(t0 + ms(10))).is_empty());
    assert_eq!(m.on_tick(exited(t0 + ms(20))), vec![Action::SpawnNew]);
    assert!(m.on_spawn(Ok(()), t0 + ms(21)).is_empty());
    assert_eq!(m.phase(), Phase::NewAfterOld);
    assert!(!m.awaits_old_exit());
    m.on_heartbeat(true, t0 + ms(60));
    assert!(m.on_tick(tick(t0 + ms(61))).is_empty());
    assert_eq!(m.phase(), Phase::AwaitData);
    assert_eq!(m.on_sample(1, t0 + ms(70), Some(t0 - ms(5))), ok());
    let v = m.verdict(true, "", None, Some(t0 + ms(70)), t0 + ms(70));
    assert_eq!(v.gap, Some(ms(75)));
    assert_eq!(v.message, "ok");
}

#[test]
fn break_before_make_kills_an_old_process_that_outlives_the_grace() {
    let t0 = Instant::now();
    let p = Params {
        healthy: ms(5000),
        stop_grace: ms(200),
        ..bbm()
    };
    let (mut m, _) = SwapMachine::begin(p, t0);
    assert!(m.on_tick(tick(t0 + ms(200))).is_empty());
    assert_eq!(
        m.on_tick(tick(t0 + ms(201))),
        vec![Action::SignalOld(Signal::Kill)]
    );
    // and again every tick until it is gone
    assert_eq!(
        m.on_tick(tick(t0 + ms(203))),
        vec![Action::SignalOld(Signal::Kill)]
    );
}

#[test]
fn break_before_make_old_process_past_the_deadline_fails_and_is_replaced_by_the_old_binary() {
    let t0 = Instant::now();
    let (mut m, _) = SwapMachine::begin(bbm(), t0);
    let a = m.on_tick(tick(t0 + ms(301)));
    assert_eq!(
        failed(&a),
        "old process still running 301 ms after SIGTERM (deadline 300.0 ms)"
    );
    assert_eq!(m.old_fate(), OldFate::StopAndRestart);
}

#[test]
fn break_before_make_replacement_not_healthy_in_time_fails_back_to_the_old_binary() {
    let t0 = Instant::now();
    let (mut m, _) = SwapMachine::begin(bbm(), t0);
    m.on_tick(exited(t0 + ms(20)));
    // the spawn's result is judged against the deadline too
    assert!(m.on_spawn(Ok(()), t0 + ms(21)).is_empty());
    assert!(
        m.on_tick(tick(t0 + ms(300))).is_empty(),
        "deadline not passed yet"
    );
    let a = m.on_tick(tick(t0 + ms(305)));
    assert_eq!(
        failed(&a),
        "replacement sent no healthy heartbeat in 305 ms after taking over (deadline 300.0 ms)"
    );
    assert_eq!(m.old_fate(), OldFate::Restart);
}

#[test]
fn a_slow_input_gets_its_staleness_window_as_the_deadline() {
    let t0 = Instant::now();
    let p = Params {
        stale: ms(500),
        ..bbm()
    };
    let (mut m, _) = SwapMachine::begin(p, t0);
    m.on_tick(exited(t0 + ms(20)));
    m.on_spawn(Ok(()), t0 + ms(21));
    m.on_heartbeat(true, t0 + ms(50));
    assert!(m.on_tick(tick(t0 + ms(400))).is_empty(), "500 ms, not 300");
    let a = m.on_tick(tick(t0 + ms(501)));
    assert_eq!(
        failed(&a),
        "replacement healthy after 50 ms but published no data in 501 ms after taking over \
         (deadline 500.0 ms)"
    );
    // without a data topic the healthy budget alone counts
    let p = Params {
        stale: ms(500),
        has_data: false,
        ..bbm()
    };
    let (mut m, _) = SwapMachine::begin(p, t0);
    m.on_tick(exited(t0 + ms(20)));
    m.on_spawn(Ok(()), t0 + ms(21));
    assert!(!failed(&m.on_tick(tick(t0 + ms(301)))).is_empty());
}

#[test]
fn spawn_after_the_deadline_fails_at_once() {
    let t0 = Instant::now();
    let (mut m, _) = SwapMachine::begin(bbm(), t0);
    assert_eq!(m.on_tick(exited(t0 + ms(350))), vec![Action::SpawnNew]);
    let a = m.on_spawn(Ok(()), t0 + ms(351));
    assert_eq!(
        failed(&a),
        "replacement sent no healthy heartbeat in 351 ms after taking over (deadline 300.0 ms)"
    );
}

#[test]
fn port_lock_starts_the_replacement_first_and_tells_its_samples_by_seq() {
    let t0 = Instant::now();
    let p = Params {
        port_lock: true,
        last_seq: 900,
        ..bbm()
    };
    let (mut m, first) = SwapMachine::begin(p, t0);
    assert_eq!(first, Action::SpawnNew, "started while the old one serves");
    m.on_spawn(Ok(()), t0);
    // the replacement heartbeats (waiting for the port): the old one is told to go
    m.on_heartbeat(true, t0 + ms(30));
    assert_eq!(
        m.on_tick(tick(t0 + ms(31))),
        vec![Action::SignalOld(Signal::Terminate)]
    );
    // the old one's last sample, then the replacement's first before the old is reaped
    assert!(m.on_sample(901, t0 + ms(35), Some(t0 + ms(25))).is_empty());
    assert!(m.on_sample(1, t0 + ms(45), Some(t0 + ms(35))).is_empty());
    assert!(m.on_tick(exited(t0 + ms(50))).is_empty());
    assert_eq!(m.phase(), Phase::NewAfterOld);
    assert_eq!(m.on_tick(tick(t0 + ms(52))), ok());
}

#[test]
fn without_port_lock_a_low_seq_during_the_stop_is_not_the_replacement() {
    let t0 = Instant::now();
    let p = Params {
        last_seq: 900,
        ..bbm()
    };
    let (mut m, _) = SwapMachine::begin(p, t0);
    assert!(m.on_sample(1, t0 + ms(5), None).is_empty());
    m.on_tick(exited(t0 + ms(10)));
    m.on_spawn(Ok(()), t0 + ms(11));
    assert!(
        m.on_tick(tick(t0 + ms(12))).is_empty(),
        "no heartbeat yet: not through"
    );
    assert_eq!(m.phase(), Phase::NewAfterOld);
}

#[test]
fn an_armed_swap_settles_one_staleness_window_before_its_verdict() {
    let t0 = Instant::now();
    let p = Params {
        armed: true,
        ..bbm()
    };
    let (mut m, _) = SwapMachine::begin(p, t0);
    m.on_tick(exited(t0 + ms(10)));
    m.on_spawn(Ok(()), t0 + ms(11));
    m.on_heartbeat(true, t0 + ms(20));
    m.on_tick(tick(t0 + ms(21)));
    assert!(m.on_sample(1, t0 + ms(30), None).is_empty(), "settles");
    assert_eq!(m.phase(), Phase::Settling);
    let armed = |now| Tick {
        armed: true,
        ..tick(now)
    };
    // stale 100 ms + margin 100 ms from the first sample
    assert!(m.on_tick(armed(t0 + ms(229))).is_empty());
    assert_eq!(m.on_tick(armed(t0 + ms(230))), ok());
}

#[test]
fn a_stop_during_the_settle_window_ends_it_and_fails_the_verdict() {
    let t0 = Instant::now();
    let p = Params {
        armed: true,
        has_data: false,
        ..mbb()
    };
    let (mut m, _) = SwapMachine::begin(p, t0);
    m.on_spawn(Ok(()), t0);
    m.on_heartbeat(true, t0 + ms(10));
    m.on_tick(tick(t0 + ms(11)));
    m.on_tick(exited(t0 + ms(20)));
    assert!(m.on_tick(tick(t0 + ms(21))).is_empty());
    assert_eq!(m.phase(), Phase::Settling);
    // the machine stopped: the settle window ends at once, the process side is ok
    assert_eq!(m.on_tick(tick(t0 + ms(22))), ok());
    let cause = Cause::StaleInput {
        input: "rtk/0".into(),
        age_ms: 120,
    };
    let v = m.verdict(true, "", Some(&cause), None, t0 + ms(22));
    assert!(!v.ok);
    assert_eq!(
        v.message,
        format!("the machine stopped during the swap: {cause}")
    );
    // the job ending is not a stop the swap caused
    let v = m.verdict(true, "", Some(&Cause::JobDone), None, t0 + ms(22));
    assert!(v.ok);
}

#[test]
fn a_stop_while_not_armed_at_start_does_not_fail_the_verdict() {
    let t0 = Instant::now();
    let (m, _) = SwapMachine::begin(mbb(), t0);
    let v = m.verdict(true, "", Some(&Cause::NotArmed), None, t0);
    assert!(v.ok);
}

#[test]
fn a_failed_verdict_counts_the_open_gap_since_the_last_sample() {
    let t0 = Instant::now();
    let (mut m, _) = SwapMachine::begin(bbm(), t0);
    m.on_sample(5, t0 + ms(10), Some(t0 + ms(0)));
    let v = m.verdict(false, "boom", None, Some(t0 + ms(10)), t0 + ms(400));
    assert!(!v.ok);
    assert_eq!(v.message, "boom");
    assert_eq!(v.gap, Some(ms(390)));
    // a last sample from before the swap counts from the swap's start
    let v = m.verdict(false, "boom", None, Some(t0 - ms(50)), t0 + ms(400));
    assert_eq!(v.gap, Some(ms(400)));
    // a successful one does not
    let v = m.verdict(true, "", None, Some(t0 + ms(10)), t0 + ms(400));
    assert_eq!(v.gap, Some(ms(10)));
}

#[test]
fn swap_requests_are_refused_for_what_cannot_be_swapped() {
    assert_eq!(
        refusal("gps", None, false).as_deref(),
        Some("no process named \"gps\"")
    );
    assert_eq!(
        refusal("kernel", Some((ProcessKind::Kernel, true)), false).as_deref(),
        Some("kernel is not a bridge; only bridges are hot-swapped")
    );
    assert_eq!(
        refusal("rtk", Some((ProcessKind::Bridge, true)), true).as_deref(),
        Some("a swap is already in progress")
    );
    assert_eq!(
        refusal("rtk", Some((ProcessKind::Bridge, false)), false).as_deref(),
        Some("rtk is not running")
    );
    assert_eq!(
        refusal("rtk", Some((ProcessKind::Bridge, true)), false),
        None
    );
}
