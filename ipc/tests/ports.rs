//! Real iceoryx2 shared memory inside one process: the QoS the helpers set up.

use fieldctl_ipc::ports::{self, cleanup_dead_nodes, drain_latest, services_with_prefix};
use fieldctl_ipc::time::monotonic_ns;
use fieldctl_ipc::{DriveCommand, DriveSetpoint, Names, Role, RtkSample, SafetyState};
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::SignalHandlingMode;

fn names(test: &str) -> Names {
    Names::for_instance(&format!("t{}-{test}", std::process::id())).unwrap()
}

#[test]
fn late_subscriber_gets_history_and_drain_returns_newest() {
    let n = names("hist");
    let node = ports::open_node(&n, Role::Bench, "a", SignalHandlingMode::Disabled).unwrap();
    let topic = n.rtk_tower(2);
    let publ = ports::publisher(&node, &topic).unwrap();
    for seq in 1..=3u64 {
        let s = RtkSample {
            seq,
            receive_mono_ns: monotonic_ns(),
            lat_deg: 40.0 + seq as f64,
            tower_id: 2,
            ..Default::default()
        };
        ports::send(&publ, s).unwrap();
    }
    // Subscriber created after the samples: history 1 delivers only the last, once
    // the publisher updates its connections (every send does that too).
    let sub = ports::subscriber(&node, &topic).unwrap();
    assert_eq!(drain_latest(&sub).unwrap(), (None, 0));
    publ.update_connections().unwrap();
    let (latest, n_drained) = drain_latest(&sub).unwrap();
    assert_eq!(n_drained, 1);
    assert_eq!(latest.unwrap().seq, 3);
    assert_eq!(latest.unwrap().lat_deg, 43.0);
    // New samples arrive in order; drain returns the newest and empties the queue.
    for seq in 4..=6u64 {
        ports::send(
            &publ,
            RtkSample {
                seq,
                ..Default::default()
            },
        )
        .unwrap();
    }
    let (latest, n_drained) = drain_latest(&sub).unwrap();
    assert_eq!((latest.unwrap().seq, n_drained), (6, 3));
    assert_eq!(drain_latest(&sub).unwrap(), (None, 0));
}

#[test]
fn buffer_overflow_keeps_the_newest() {
    let n = names("ovf");
    let node = ports::open_node(&n, Role::Bench, "a", SignalHandlingMode::Disabled).unwrap();
    let topic = n.drive_cmd("bus0").unwrap();
    let sub = ports::subscriber(&node, &topic).unwrap();
    let publ = ports::publisher(&node, &topic).unwrap();
    for seq in 1..=20u64 {
        let mut c = DriveCommand {
            seq,
            count: 1,
            ..Default::default()
        };
        c.drives[0] = DriveSetpoint {
            freq_hz: seq as f32,
            run: 1,
            ..DriveSetpoint::stop(0, 1, 0)
        };
        ports::send(&publ, c).unwrap();
    }
    let mut seqs = Vec::new();
    while let Some(s) = sub.receive().unwrap() {
        seqs.push(s.seq);
    }
    assert_eq!(seqs.len(), topic.qos().buffer);
    assert_eq!(*seqs.last().unwrap(), 20);
}

#[test]
fn replacement_publisher_can_join_while_old_one_lives_and_nodes_share_limits() {
    let n = names("swap");
    let a = ports::open_node(&n, Role::Supervisor, "main", SignalHandlingMode::Disabled).unwrap();
    let b = ports::open_node(&n, Role::Kernel, "main", SignalHandlingMode::Disabled).unwrap();
    let topic = n.safety();
    let old = ports::publisher(&a, &topic).unwrap();
    let sub = ports::subscriber(&b, &topic).unwrap();
    let new = ports::publisher(&a, &topic).unwrap();
    ports::send(
        &old,
        SafetyState {
            seq: 1,
            ..Default::default()
        },
    )
    .unwrap();
    ports::send(
        &new,
        SafetyState {
            seq: 2,
            mode: 1,
            ..Default::default()
        },
    )
    .unwrap();
    let (latest, n_drained) = drain_latest(&sub).unwrap();
    assert_eq!(n_drained, 2);
    assert!(latest.unwrap().is_armed());
    assert!(!services_with_prefix(&format!("fieldctl/{}/", n.instance())).is_empty());
    drop((old, new, sub));
    drop((a, b));
    cleanup_dead_nodes();
    assert!(
        services_with_prefix(&format!("fieldctl/{}/", n.instance())).is_empty(),
        "services left behind"
    );
}
