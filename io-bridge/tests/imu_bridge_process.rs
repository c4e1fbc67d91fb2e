//! `imu-bridge` as a real process against the emulated WT901C485 (Modbus RTU slave
//! 0x50) on a real pty at 9600 baud RTU framing, over real iceoryx2 (unique
//! instance). Generous timeouts; no timing figure is asserted.

use fieldctl_ipc::mac::CommandExt as _;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use fieldctl_emulators::fieldbus::{FaultInjection, Served, VfdSlave, Wt901Device};
use fieldctl_ipc::{Heartbeat, ImuSample, Names, Role, health, ports, time::monotonic_ns};
use iceoryx2::prelude::SignalHandlingMode;
use io_bridge::fieldbus::modbus::RtuTiming;
use io_bridge::transport::PtyPair;

const WAIT: Duration = Duration::from_secs(15);

fn until(what: &str, mut done: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !done() {
        assert!(t0.elapsed() < WAIT, "timed out waiting for: {what}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn imu_bridge_publishes_attitude_and_reports_a_silent_sensor() {
    fieldctl_ipc::mac::install_generated().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let instance = format!(
        "t-imu-{}-{}",
        std::process::id(),
        monotonic_ns() % 1_000_000_000
    );
    let pty = PtyPair::open().unwrap();
    let cfg = dir.path().join("imu.toml");
    std::fs::write(
        &cfg,
        format!(
            "id = \"imu0\"\nimu_index = 3\npoll_period_ms = 50\n[transport]\nkind = \"serial\"\npath = \"{}\"\nbaud = 9600\n",
            pty.slave_path().display()
        ),
    )
    .unwrap();

    let mut bank = VfdSlave::new(Vec::new(), Some(RtuTiming::for_baud(9600).unwrap()));
    let mut dev = Wt901Device::new(0x50);
    dev.roll_deg = 12.5;
    dev.pitch_deg = -3.25;
    dev.yaw_deg = 170.0;
    dev.rate_dps = [0.0, 0.0, 15.0];
    bank.add_imu(dev);
    let served = Arc::new(Mutex::new(Served::new(
        bank,
        Box::new(pty.into_master_link()),
    )));
    let stop = Arc::new(AtomicBool::new(false));
    let emu = {
        let served = served.clone();
        let stop = stop.clone();
        std::thread::spawn(move || {
            while !stop.load(Ordering::Relaxed) {
                let now_us = monotonic_ns() / 1000;
                if served
                    .lock()
                    .unwrap()
                    .poll_io(now_us, Duration::from_millis(2))
                    .is_err()
                {
                    std::thread::sleep(Duration::from_millis(2));
                }
                std::thread::yield_now();
            }
        })
    };

    let names = Names::for_instance(&instance).unwrap();
    let node = ports::open_node(&names, Role::Sim, "test", SignalHandlingMode::Disabled).unwrap();
    let samples = ports::subscriber::<ImuSample>(&node, &names.imu("imu0").unwrap()).unwrap();
    let hb =
        ports::subscriber::<Heartbeat>(&node, &names.heartbeat(Role::ImuBridge, "imu0").unwrap())
            .unwrap();
    let mut bridge: Child = Command::new(env!("CARGO_BIN_EXE_imu-bridge"))
        .with_run_key(fieldctl_ipc::mac::install_generated().unwrap())
        .args(["--config", cfg.to_str().unwrap(), "--instance", &instance])
        .stdin(Stdio::null())
        .spawn()
        .expect("spawn imu-bridge");

    let mut last = None;
    until("attitude sample", || {
        if let (Some(s), _) = ports::drain_latest(&samples).unwrap() {
            last = Some(s);
        }
        last.is_some()
    });
    let s = last.unwrap();
    assert_eq!(s.valid, 1);
    assert_eq!(s.imu_id, 3);
    assert!((s.roll_deg - 12.5).abs() < 0.01, "{s:?}");
    assert!((s.pitch_deg + 3.25).abs() < 0.01, "{s:?}");
    assert!((s.yaw_deg - 170.0).abs() < 0.01, "{s:?}");
    assert!((s.yaw_rate_dps - 15.0).abs() < 0.1, "{s:?}");

    // The attitude changes: samples follow.
    served
        .lock()
        .unwrap()
        .device
        .imu_mut(0x50)
        .unwrap()
        .roll_deg = -30.0;
    until(
        "new roll",
        || matches!(ports::drain_latest(&samples).unwrap(), (Some(s), _) if (s.roll_deg + 30.0).abs() < 0.01),
    );

    // The sensor goes silent: the heartbeat says DEGRADED; back again: OK.
    let silent = FaultInjection {
        no_reply: true,
        ..Default::default()
    };
    served.lock().unwrap().device.inject(0x50, silent);
    until(
        "degraded heartbeat",
        || matches!(ports::drain_latest(&hb).unwrap(), (Some(h), _) if h.health & health::DEGRADED != 0),
    );
    served
        .lock()
        .unwrap()
        .device
        .inject(0x50, FaultInjection::default());
    until("healthy heartbeat and samples again", || {
        let fresh = matches!(ports::drain_latest(&samples).unwrap(), (Some(_), _));
        fresh
            && matches!(ports::drain_latest(&hb).unwrap(), (Some(h), _) if h.health & health::DEGRADED == 0)
    });

    assert_eq!(
        // SAFETY: kill(2) on our own child.
        unsafe { libc::kill(bridge.id() as libc::pid_t, libc::SIGTERM) },
        0
    );
    let t0 = Instant::now();
    let status = loop {
        if let Some(st) = bridge.try_wait().unwrap() {
            break st;
        }
        if t0.elapsed() > WAIT {
            let _ = bridge.kill();
            panic!("imu-bridge did not exit after SIGTERM");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(status.success());
    stop.store(true, Ordering::Relaxed);
    emu.join().unwrap();
}
