//! Real iceoryx2 shared memory inside one process: the QoS the helpers set up.

use fieldctl_ipc::ports::{self, cleanup_dead_nodes, drain_latest, services_with_prefix};
use fieldctl_ipc::time::monotonic_ns;
use fieldctl_ipc::{DriveCommand, DriveSetpoint, Names, Role, RtkSample, SafetyState};
use iceoryx2::prelude::SignalHandlingMode;

fn names(test: &str) -> Names {
    // this test process holds a run key of its own, as a stack process would
    fieldctl_ipc::mac::install_generated().unwrap();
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

/// Message authentication through real iceoryx2 ports: a sample sealed with another
/// key, a replayed genuine one and a changed one are refused, counted, and named in
/// the next heartbeat; genuine samples pass.
#[test]
fn forged_and_replayed_samples_are_refused_and_reported() {
    use fieldctl_ipc::mac::{self, MsgAuth, RunKey};
    use fieldctl_ipc::{Heartbeat, health};
    let n = names("mac");
    let node = ports::open_node(&n, Role::Bench, "a", SignalHandlingMode::Disabled).unwrap();
    let topic = n.drive_cmd("bus0").unwrap();
    let sub = ports::subscriber(&node, &topic).unwrap();
    let watch = ports::observer(&node, &topic).unwrap();
    let genuine = ports::publisher(&node, &topic).unwrap();
    let raw = ports::raw_publisher(&node, &topic).unwrap();
    let cmd = |seq: u64| DriveCommand {
        seq,
        count: 1,
        ..Default::default()
    };
    let before = mac::intrusions();

    ports::send(&genuine, cmd(1)).unwrap();
    assert_eq!(sub.receive().unwrap().map(|s| s.seq), Some(1));
    let captured = watch.receive().unwrap().unwrap();
    assert_eq!(captured.seq, 1);

    // 1. sealed with another key (a process of the same user without this run's key)
    let other = RunKey::from_bytes([0x5a; mac::KEY_LEN]).sealer(topic.name());
    let c = cmd(2);
    let a = other.seal(
        fieldctl_ipc::wire::Wire::as_bytes(&c),
        fieldctl_ipc::time::monotonic_ns(),
    );
    ports::send_with_header(&raw, c, a).unwrap();
    // 2. the captured genuine sample sent again, header and all
    ports::send_with_header(&raw, *captured.payload(), *captured.auth()).unwrap();
    // 3. a genuine header over a changed payload
    let mut changed = *captured.payload();
    changed.drives[0].freq_hz = 50.0;
    changed.drives[0].run = 1;
    ports::send_with_header(&raw, changed, *captured.auth()).unwrap();
    // 4. no header at all
    ports::send_with_header(&raw, cmd(3), MsgAuth::default()).unwrap();
    ports::send(&genuine, cmd(4)).unwrap();

    let got: Vec<u64> = std::iter::from_fn(|| sub.receive().unwrap().map(|s| s.seq)).collect();
    assert_eq!(got, vec![4], "only the genuine sample passes");
    let counts = sub.auth_counts();
    assert_eq!((counts.accepted, counts.intrusions), (2, 4), "{counts:?}");
    assert!(mac::intrusions() >= before + 4);
    // (no other test of this binary is refused anything)
    assert_eq!(mac::topic_str(&mac::last_topic()), "drive/bus0/cmd");
    // the observer sees everything (it verifies nothing)
    assert_eq!(std::iter::from_fn(|| watch.receive().unwrap()).count(), 5);

    // the next heartbeat of this process says so, whoever builds it
    let hb_topic = n.heartbeat(Role::Bench, "a").unwrap();
    let hb_sub = ports::subscriber(&node, &hb_topic).unwrap();
    let hb_pub = ports::publisher(&node, &hb_topic).unwrap();
    ports::send(&hb_pub, Heartbeat::of(Role::Bench, 0)).unwrap();
    let hb = hb_sub.receive().unwrap().unwrap();
    assert!(hb.health & health::FORGED_INPUT != 0, "{hb:?}");
    assert!(u64::from(hb.auth_refused) >= before + 4);
}
