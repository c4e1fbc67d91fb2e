//! Unit tests of the bus engine against the emulated drives.

use super::*;
use crate::fieldbus::drives::{DriveMap, DriveModel};
use crate::fieldbus::emulator::{FaultInjection, VfdParams, VfdSlave};
use crate::fieldbus::modbus::{ExceptionCode, MAX_FRAME};
use crate::fieldbus::vfd_config::BusTiming;
use fieldctl_ipc::{DriveSetpoint, SafetyMode};

const MS: u64 = 1_000_000;

fn specs() -> Vec<DriveSpec> {
    vec![
        DriveSpec {
            drive_id: 0,
            slave: 1,
            map: DriveMap::builtin(DriveModel::Ski600, 50.0),
            comm_timeout: None,
            safe_stop: SafeStop::Ramp,
        },
        DriveSpec {
            drive_id: 1,
            slave: 2,
            map: DriveMap::builtin(DriveModel::InovanceMd, 50.0),
            comm_timeout: Some((0xFD04, 10)),
            safe_stop: SafeStop::Ramp,
        },
    ]
}

fn emulator(specs: &[DriveSpec]) -> VfdSlave {
    VfdSlave::new(
        specs
            .iter()
            .map(|s| VfdParams {
                slave: s.slave,
                map: s.map,
                accel_s: 1.0,
                decel_s: 1.0,
                quick_s: None,
            })
            .collect(),
        None,
    )
}

struct Rig {
    bus: VfdBus,
    emu: VfdSlave,
    now: u64,
}

impl Rig {
    fn new() -> Self {
        Self::with_timing(BusTiming::default())
    }

    fn with_timing(t: BusTiming) -> Self {
        let s = specs();
        Self {
            bus: VfdBus::new(&s, None, t.wall(1.0)).unwrap(),
            emu: emulator(&s),
            now: 1_000 * MS,
        }
    }

    /// `run` in 1 ms slices, collecting every status the bus lets out.
    fn run_collect(
        &mut self,
        ms: u64,
        cmd: Option<&DriveCommand>,
        safety: &SafetyState,
    ) -> Vec<(u64, DriveStatus)> {
        let mut v = Vec::new();
        for _ in 0..ms {
            self.run(1, cmd, safety);
            if let Some(st) = self.bus.take_status(self.now) {
                v.push((self.now, st));
            }
        }
        v
    }

    /// Run the bus for `ms` in 1 ms steps with the emulator answering in-memory.
    fn run(&mut self, ms: u64, cmd: Option<&DriveCommand>, safety: &SafetyState) {
        let mut out = [0u8; MAX_FRAME];
        let mut reply = Vec::new();
        for _ in 0..ms {
            self.bus.set_inputs(cmd, safety, self.now);
            if let Some(n) = self.bus.next_request(self.now, &mut out) {
                reply.clear();
                self.emu.on_bytes(&out[..n], self.now / 1000, &mut reply);
                if !reply.is_empty() {
                    self.bus.on_bytes(&reply, self.now + 200_000);
                }
            }
            self.now += MS;
            self.emu.step(self.now / 1000);
            self.bus.poll(self.now);
        }
    }
}

fn armed(epoch: u64) -> SafetyState {
    SafetyState {
        mode: SafetyMode::Armed as u8,
        epoch,
        ..Default::default()
    }
}

fn command(seq: u64, now: u64, epoch: u64, hz: f32) -> DriveCommand {
    let mut c = DriveCommand {
        seq,
        issued_mono_ns: now,
        safety_epoch: epoch,
        count: 2,
        ..Default::default()
    };
    c.drives[0] = DriveSetpoint {
        source_mono_ns: now - 5 * MS,
        freq_hz: hz,
        drive_id: 0,
        slave_addr: 1,
        direction: Direction::Forward as u8,
        run: 1,
    };
    c.drives[1] = DriveSetpoint {
        source_mono_ns: now - 5 * MS,
        freq_hz: hz / 2.0,
        drive_id: 1,
        slave_addr: 2,
        direction: Direction::Reverse as u8,
        run: 1,
    };
    c
}

#[test]
fn read_groups_merge_close_registers() {
    let s = specs();
    let (g, n) = read_groups(&s[0]);
    // INVT layout: 0x2100 status, 0x2102 fault, 0x3000 freq: no adjacent pair.
    assert_eq!(&g[..n], &[(0x2100, 1), (0x2102, 1), (0x3000, 1)]);
    let mut adj = s[0];
    adj.map.fault_reg = 0x2101;
    let (g, n) = read_groups(&adj);
    assert_eq!(&g[..n], &[(0x2100, 2), (0x3000, 1)]);
    let (g, n) = read_groups(&s[1]);
    assert_eq!(&g[..n], &[(0x1001, 1), (0x3000, 1), (0x8000, 1)]);
}

#[test]
fn command_runs_drives_and_feedback_acks_it() {
    let mut rig = Rig::new();
    let safety = armed(1);
    // Start-up: stop written to both drives, comm timeout written to drive 2.
    rig.run(50, None, &safety);
    assert!(rig.bus.all_stopped_acked());
    assert_eq!(rig.emu.drive(2).unwrap().comm_timeout_s(), 1.0);
    let c = command(7, rig.now, 1, 40.0);
    // Within one write period (100 ms) of the start-up stop.
    rig.run(130, Some(&c), &safety);
    let d1 = rig.emu.drive(1).unwrap();
    assert!(
        d1.is_running(),
        "{:?} {:?} {:?}",
        rig.bus.counters(),
        rig.bus.status(rig.now),
        rig.emu.stats
    );
    assert!((d1.setpoint_hz() - 40.0).abs() < 0.01);
    let d2 = rig.emu.drive(2).unwrap();
    assert!((d2.setpoint_hz() - 20.0).abs() < 0.01);
    // Let the ramps run and the polls report.
    let mut st = None;
    for _ in 0..10 {
        let c = command(8, rig.now, 1, 40.0);
        rig.run(40, Some(&c), &safety);
        if let Some(s) = rig.bus.take_status(rig.now) {
            st = Some(s);
        }
    }
    let st = st.unwrap();
    let f = st.active();
    assert_eq!(f[0].acked_cmd_seq, 8);
    assert!(f[0].ack_mono_ns > f[0].acked_source_mono_ns);
    assert_eq!(f[0].online, 1);
    assert!(f[0].actual_freq_hz > 5.0, "{:?}", f[0]);
    assert_eq!(f[1].direction, Direction::Reverse as u8);
    assert!(rig.emu.output_hz(2).unwrap() < -3.0);
}

#[test]
fn safety_stop_stale_and_old_epoch_stop_the_drives() {
    let mut rig = Rig::new();
    let c = command(1, rig.now, 1, 30.0);
    rig.run(40, Some(&c), &armed(1));
    assert!(rig.emu.drive(1).unwrap().is_running());
    // Safety stop (default state = SafeStopped), command still fresh.
    let c = command(2, rig.now, 1, 30.0);
    rig.run(20, Some(&c), &SafetyState::default());
    assert!(!rig.emu.drive(1).unwrap().is_running());
    assert!(!rig.emu.drive(2).unwrap().is_running());
    // Re-armed under epoch 3: a command of epoch 1 is dropped.
    let c = command(3, rig.now, 1, 30.0);
    rig.run(20, Some(&c), &armed(3));
    assert!(!rig.emu.drive(1).unwrap().is_running());
    assert!(rig.bus.counters().old_epoch_commands >= 1);
    // Fresh command of the new epoch runs; then it goes stale (no new command).
    let c = command(4, rig.now, 3, 30.0);
    rig.run(150, Some(&c), &armed(3));
    assert!(rig.emu.drive(1).unwrap().is_running());
    rig.run(600, Some(&c), &armed(3));
    assert!(!rig.emu.drive(1).unwrap().is_running());
    assert!(!rig.bus.commanding());
    // A command under an epoch the supervisor never issued (4 > 3) is not executed.
    let c = command(5, rig.now, 4, 30.0);
    rig.run(40, Some(&c), &armed(3));
    assert!(!rig.emu.drive(1).unwrap().is_running());
    assert!(rig.bus.counters().unissued_epoch_commands >= 1);
}

#[test]
fn a_stale_safety_state_stops_the_drives_like_a_safety_stop() {
    use crate::fieldbus::safety_watch::SafetyWatch;
    let mut rig = Rig::new();
    let signer = fieldctl_ipc::auth::SafetySigner::from_seed("t", [1; 32]);
    let mut watch = SafetyWatch::new(500 * MS, signer.verifier("t"));
    let mut seq = 0;
    let mut sample = |now: u64| {
        seq += 1;
        let mut s = SafetyState {
            seq,
            issued_mono_ns: now,
            ..armed(1)
        };
        signer.sign(&mut s);
        s
    };
    // Armed, samples every 20 ms, fresh commands every 10 ms: running.
    for k in 0..30u64 {
        if k % 2 == 0 {
            assert!(watch.offer(sample(rig.now), rig.now));
        }
        watch.update(rig.now);
        let c = command(k + 1, rig.now, 1, 30.0);
        rig.run(10, Some(&c), &watch.effective());
    }
    assert!(rig.emu.drive(1).unwrap().is_running());
    // The samples stop; the commands do not.
    let last = rig.now - 10 * MS;
    let mut stopped_at = None;
    for k in 0..150u64 {
        watch.update(rig.now);
        let c = command(100 + k, rig.now, 1, 30.0);
        rig.run(10, Some(&c), &watch.effective());
        let (d1, d2) = (rig.emu.drive(1).unwrap(), rig.emu.drive(2).unwrap());
        if stopped_at.is_none() && !d1.is_running() && !d2.is_running() {
            assert_eq!(d1.setpoint_hz(), 0.0);
            stopped_at = Some(rig.now);
        }
        if let Some(t) = stopped_at {
            assert!(!d1.is_running() && !d2.is_running(), "restarted at {t}");
        }
    }
    let after_ms = (stopped_at.expect("stopped") - last) / MS;
    // Judged every 10 ms here: past 500 ms, the stop out within one more step.
    assert!((500..=530).contains(&after_ms), "{after_ms} ms");
    assert!(!rig.bus.commanding());
    assert_eq!(watch.stale_events(), 1);
    // A fresh Armed of the same epoch: the same epoch's commands run again.
    assert!(watch.offer(sample(rig.now), rig.now));
    watch.update(rig.now);
    let c = command(999, rig.now, 1, 30.0);
    rig.run(20, Some(&c), &watch.effective());
    assert!(rig.emu.drive(1).unwrap().is_running());
}

#[test]
fn a_100_hz_kernel_does_not_starve_the_polls() {
    let mut rig = Rig::new();
    let safety = armed(1);
    let t0 = rig.now;
    for k in 0..200u64 {
        // A new setpoint every 10 ms, from a sensor sample of 10 Hz.
        let mut c = command(k + 1, rig.now, 1, 20.0 + (k % 10) as f32);
        for d in &mut c.drives[..2] {
            d.source_mono_ns = t0 + (k / 10) * 100 * MS;
        }
        rig.run(10, Some(&c), &safety);
    }
    let c = rig.bus.counters();
    // 2 s: polls every 200 ms per drive; writes once per new sample (20) plus at
    // most every 100 ms per drive for same-sample setpoints.
    assert!(c.polls_done >= 2 * 8, "{c:?}");
    assert!(c.writes_acked <= 2 * (20 + 2000 / 100 + 2), "{c:?}");
    assert!(c.writes_acked >= 2 * 15, "{c:?}");
}

#[test]
fn a_new_sample_is_written_at_once_and_acked_once() {
    let mut rig = Rig::new();
    let safety = armed(1);
    let c = command(1, rig.now, 1, 20.0);
    // (the sample stays inside the 440 ms budget: 5 + 100 + 300 ms old at the end)
    rig.run(100, Some(&c), &safety);
    let first = rig.bus.status(rig.now).active()[0];
    assert_eq!(first.acked_source_mono_ns, c.drives[0].source_mono_ns);
    // Same sample, new setpoints for 300 ms: written, but the ack stays the first.
    for k in 0..30u64 {
        let mut c2 = command(2 + k, rig.now, 1, 21.0 + k as f32 * 0.1);
        c2.drives[0].source_mono_ns = c.drives[0].source_mono_ns;
        c2.drives[1].source_mono_ns = c.drives[1].source_mono_ns;
        rig.run(10, Some(&c2), &safety);
    }
    let same = rig.bus.status(rig.now).active()[0];
    assert_eq!(same.ack_mono_ns, first.ack_mono_ns);
    assert!(rig.emu.drive(1).unwrap().setpoint_hz() > 22.0);
    // A newer sample: written within a few ms, not a write period later.
    let c3 = command(99, rig.now, 1, 25.0);
    rig.run(5, Some(&c3), &safety);
    let f = rig.bus.status(rig.now).active()[0];
    assert_eq!(f.acked_source_mono_ns, c3.drives[0].source_mono_ns);
    assert!(f.ack_mono_ns - c3.issued_mono_ns <= 5 * MS, "{f:?}");
}

#[test]
fn an_operator_reset_clears_only_comm_loss_faults_and_only_when_safe_stopped() {
    let mut rig = Rig::new();
    let c = command(1, rig.now, 1, 30.0);
    rig.run(300, Some(&c), &armed(1));
    assert!(rig.emu.drive(2).unwrap().is_running());
    // The bridge dies: no request for 1.5 s. Drive 2 (Inovance, 1 s comm-loss
    // timeout) latches Err16 = 0x0010; drive 1 has a fault of its own (0x0007).
    for _ in 0..1500 {
        rig.now += MS;
        rig.emu.step(rig.now / 1000);
    }
    assert_eq!(rig.emu.drive(2).unwrap().fault_code(), 0x0010);
    rig.emu.inject(
        1,
        FaultInjection {
            fault_code: 0x0007,
            ..Default::default()
        },
    );
    // A restarted bridge: its first value is the baseline, whatever it is.
    rig.bus = VfdBus::new(&specs(), None, BusTiming::default().wall(1.0)).unwrap();
    let stopped = SafetyState::default();
    assert_eq!(rig.bus.on_fault_reset_seq(5, true), ResetOrder::Baseline(5));
    rig.run(300, None, &stopped);
    let f = rig.bus.status(rig.now);
    assert_eq!((f.drives[0].fault_code, f.drives[1].fault_code), (7, 0x10));
    assert_eq!(rig.bus.on_fault_reset_seq(5, true), ResetOrder::Unchanged);
    // A new value while armed is never an order.
    assert_eq!(
        rig.bus.on_fault_reset_seq(6, false),
        ResetOrder::WhileArmed(6)
    );
    assert_eq!(rig.bus.resets_pending(), 0);
    rig.run(100, None, &stopped);
    assert_eq!(rig.emu.drive(2).unwrap().resets, 0);
    // Safe-stopped: the comm-loss fault is reset, the other one refused.
    let order = rig.bus.on_fault_reset_seq(7, true);
    let ResetOrder::Ordered(7, v) = order else {
        panic!("{order:?}")
    };
    assert_eq!(
        v,
        vec![
            DriveReset {
                drive_id: 0,
                slave: 1,
                code: 7,
                reset: false
            },
            DriveReset {
                drive_id: 1,
                slave: 2,
                code: 0x10,
                reset: true
            },
        ]
    );
    let t0 = rig.now;
    let mut cleared = None;
    for _ in 0..200 {
        rig.run(1, None, &stopped);
        if cleared.is_none() && rig.bus.status(rig.now).drives[1].fault_code == 0 {
            cleared = Some((rig.now - t0) / MS);
        }
    }
    let ms = cleared.expect("comm-loss fault cleared");
    assert!(ms <= 20, "reported cleared after {ms} ms");
    assert_eq!(rig.emu.drive(2).unwrap().resets, 1);
    assert_eq!(rig.emu.drive(1).unwrap().resets, 0, "never written");
    assert_eq!(rig.bus.status(rig.now).drives[0].fault_code, 7);
    // the stop follows the reset command
    assert_eq!(rig.emu.drive(2).unwrap().control_word(), 6);
    // and the drive runs again once armed
    let c = command(2, rig.now, 9, 30.0);
    rig.run(200, Some(&c), &armed(9));
    assert!(rig.emu.drive(2).unwrap().is_running());
}

#[test]
fn shutdown_writes_stop_to_every_drive() {
    let mut rig = Rig::new();
    let c = command(1, rig.now, 1, 30.0);
    rig.run(40, Some(&c), &armed(1));
    rig.bus.begin_shutdown();
    for _ in 0..50 {
        rig.run(1, Some(&c), &armed(1));
        if rig.bus.shutdown_complete() {
            break;
        }
    }
    assert!(rig.bus.shutdown_complete());
    assert!(!rig.emu.drive(1).unwrap().is_running());
    assert!(!rig.emu.drive(2).unwrap().is_running());
}

#[test]
fn exception_and_dead_drive_are_reported_and_bounded() {
    let mut rig = Rig::new();
    rig.emu.inject(
        2,
        FaultInjection {
            exception: Some(ExceptionCode::ILLEGAL_DATA_ADDRESS),
            ..Default::default()
        },
    );
    rig.emu.inject(
        1,
        FaultInjection {
            no_reply: true,
            ..Default::default()
        },
    );
    rig.run(1500, None, &armed(1));
    let st = rig.bus.status(rig.now);
    let f = st.active();
    assert_eq!(f[0].online, 0);
    assert_eq!(f[1].online, 1);
    assert_eq!(f[1].fault_code & 0xFF, 0x02);
    assert_ne!(f[1].fault_code & EXCEPTION_FAULT_BASE, 0);
    let c = rig.bus.counters();
    assert!(c.wire.timeouts >= 3, "{c:?}");
    assert!(c.wire.exceptions >= 3, "{c:?}");
    // Bounded: one failed job per drive per poll period (200 ms) at most, each
    // with 1 + retries attempts.
    assert!(c.failed_jobs <= 2 * (1500 / 200 + 2), "{c:?}");
    // The drive comes back: reported online again.
    rig.emu.inject(1, FaultInjection::default());
    rig.run(600, None, &armed(1));
    assert_eq!(rig.bus.status(rig.now).active()[0].online, 1);
}

#[test]
fn crc_errors_are_retried_and_counted() {
    let mut rig = Rig::new();
    rig.emu.inject(
        1,
        FaultInjection {
            corrupt_crc: true,
            ..Default::default()
        },
    );
    rig.run(450, None, &armed(1));
    assert!(rig.bus.counters().wire.crc_errors >= 3);
    assert!(rig.bus.counters().retries >= 2);
    // One failed transaction (1 + 2 attempts) is not "offline" yet ...
    assert!(rig.bus.counters().missed_transactions >= 1);
    assert_eq!(rig.bus.counters().offline_reports, 0);
    // ... three in a row are (at most ~1.5 s: 3 x 300 ms + 2 skipped poll periods).
    rig.run(1200, None, &armed(1));
    assert_eq!(rig.bus.status(rig.now).active()[0].online, 0);
    assert_eq!(rig.bus.counters().offline_reports, 1);
}

#[test]
fn no_status_before_every_drive_was_polled() {
    let mut rig = Rig::new();
    let safety = armed(1);
    assert!(!rig.bus.all_known());
    assert!(!rig.bus.any_offline(), "unpolled drives are not offline");
    let mut first = None;
    for ms in 0..200 {
        rig.run(1, None, &safety);
        if let Some(st) = rig.bus.take_status(rig.now) {
            first = Some((ms, st));
            break;
        }
        // Writes acknowledged, polls still running: nothing is published.
        assert!(!rig.bus.all_known() || rig.bus.take_status(rig.now).is_some());
    }
    let (ms, st) = first.expect("a status within 200 ms");
    assert!(rig.bus.all_known());
    assert!(
        rig.bus.counters().polls_done >= 2,
        "{:?}",
        rig.bus.counters()
    );
    assert!(
        st.active()
            .iter()
            .all(|f| f.online == 1 && f.read_mono_ns > 0)
    );
    // Start-up stop writes, comm-loss parameter, then 2 polls of 3 reads: ~10
    // transactions of a few simulated ms each.
    assert!(ms < 100, "first status after {ms} ms");
}

#[test]
fn a_dead_drive_at_start_is_published_offline_not_held_back_forever() {
    let mut rig = Rig::new();
    rig.emu.inject(
        1,
        FaultInjection {
            no_reply: true,
            ..Default::default()
        },
    );
    let got = rig.run_collect(2000, None, &armed(1));
    let (t, st) = got.first().expect("a status");
    let after_ms = (t - 1_000 * MS) / MS;
    // Third failed transaction: 3 x 300 ms + 2 x 200 ms skipped, plus the start-up.
    assert!((1000..=1500).contains(&after_ms), "{after_ms} ms");
    assert_eq!(st.active()[0].online, 0);
    assert_eq!(st.active()[1].online, 1);
    assert!(rig.bus.any_offline());
    assert_eq!(rig.bus.counters().offline_reports, 1);
}

#[test]
fn isolated_timeouts_keep_a_drive_online() {
    let mut rig = Rig::new();
    let safety = armed(1);
    let mut statuses = rig.run_collect(300, None, &safety);
    let c0 = rig.bus.counters();
    // The drive does not answer for 400 ms (a stalled host), twice; in between it
    // answers a poll. Each stall fails at most one transaction (3 x 100 ms).
    for _ in 0..2 {
        rig.emu.inject(
            1,
            FaultInjection {
                no_reply: true,
                ..Default::default()
            },
        );
        statuses.extend(rig.run_collect(400, None, &safety));
        rig.emu.inject(1, FaultInjection::default());
        statuses.extend(rig.run_collect(600, None, &safety));
    }
    let c = rig.bus.counters();
    assert!(c.missed_transactions >= c0.missed_transactions + 2, "{c:?}");
    assert!(c.retries >= c0.retries + 4, "{c:?}");
    assert_eq!(c.offline_reports, 0, "{c:?}");
    assert!(statuses.len() > 10);
    assert!(
        statuses
            .iter()
            .all(|(_, st)| st.active().iter().all(|f| f.online == 1)),
        "a drive reported offline"
    );
}

#[test]
fn silence_beyond_the_limit_is_offline_before_the_count() {
    let mut rig = Rig::with_timing(BusTiming {
        offline_after_failures: 20,
        offline_after_ms: 500,
        ..BusTiming::default()
    });
    let safety = armed(1);
    rig.run(300, None, &safety);
    assert!(rig.bus.all_known());
    rig.emu.inject(
        1,
        FaultInjection {
            no_reply: true,
            ..Default::default()
        },
    );
    let t0 = rig.now;
    let mut offline_at = None;
    for _ in 0..3000 {
        rig.run(1, None, &safety);
        if rig.bus.status(rig.now).active()[0].online == 0 {
            offline_at = Some(rig.now);
            break;
        }
    }
    let ms = (offline_at.expect("offline") - t0) / MS;
    // The last reply came up to a poll period (200 ms) before the stall; each
    // failed transaction takes 3 x 100 ms. Offline at the first failure that ends
    // more than 500 ms after the last reply (the first or the second), long before
    // 20 failures.
    assert!((300..=1000).contains(&ms), "{ms} ms");
    let c = rig.bus.counters();
    assert!(c.missed_transactions <= 1, "{c:?}");
    assert_eq!(c.offline_reports, 1, "{c:?}");
}

/// A `quick` drive gets its map's quick stop on a safe stop (safety stop, stale
/// command) and its ramp stop on the kernel's own stop entry; a `ramp` drive always
/// the ramp stop.
#[test]
fn quick_drives_get_the_quick_stop_on_a_safe_stop_and_the_ramp_otherwise() {
    let mut s = specs();
    s[0].safe_stop = SafeStop::Quick; // SKI600: ramp 5, quick 6
    let mut rig = Rig {
        bus: VfdBus::new(&s, None, BusTiming::default().wall(1.0)).unwrap(),
        emu: emulator(&s),
        now: 1_000 * MS,
    };
    let (ski, ino) = (s[0].map, s[1].map);
    assert_eq!((ski.cmd_stop, ski.cmd_quick_stop), (5, Some(6)));
    let cw = |rig: &Rig, slave| rig.emu.drive(slave).unwrap().control_word();
    let mut seq = 1;
    let mut drive = |rig: &mut Rig, ms| {
        for _ in 0..ms / 10 {
            seq += 1;
            let c = command(seq, rig.now, 1, 30.0);
            rig.run(10, Some(&c), &armed(1));
        }
    };
    drive(&mut rig, 300);
    assert_eq!(cw(&rig, 1), ski.cmd_run_forward);
    // The kernel's own stop (run = 0 entries of a fresh, armed command): the ramp.
    for _ in 0..30 {
        let mut c = command(1000 + rig.now / MS, rig.now, 1, 30.0);
        c.drives[0].run = 0;
        c.drives[1].run = 0;
        rig.run(10, Some(&c), &armed(1));
    }
    assert_eq!(cw(&rig, 1), ski.cmd_stop, "a kernel stop entry ramps");
    assert_eq!(cw(&rig, 2), ino.cmd_stop);
    // The supervisor's safe stop now: the ramp-down turns into the quick stop.
    let c = command(5000, rig.now, 1, 30.0);
    rig.run(20, Some(&c), &SafetyState::default());
    assert_eq!(cw(&rig, 1), 6, "quick stop on a safe stop");
    assert_eq!(
        cw(&rig, 2),
        ino.cmd_stop,
        "a ramp drive keeps its ramp stop"
    );

    // Running, then the commands stop coming (stale while armed): quick as well.
    let mut rig2 = Rig {
        bus: VfdBus::new(&s, None, BusTiming::default().wall(1.0)).unwrap(),
        emu: emulator(&s),
        now: 1_000 * MS,
    };
    let mut seq = 1;
    for _ in 0..30 {
        seq += 1;
        let c = command(seq, rig2.now, 1, 30.0);
        rig2.run(10, Some(&c), &armed(1));
    }
    assert_eq!(cw(&rig2, 1), ski.cmd_run_forward);
    let c = command(seq + 1, rig2.now, 1, 30.0);
    rig2.run(700, Some(&c), &armed(1));
    assert_eq!(cw(&rig2, 1), 6, "stale command: quick stop");
    assert_eq!(cw(&rig2, 2), ino.cmd_stop);
    // Bridge shutdown: a quick drive is quick-stopped too.
    rig2.bus.begin_shutdown();
    let mut rig3 = rig2;
    for _ in 0..200 {
        rig3.run(1, None, &SafetyState::default());
    }
    assert!(rig3.bus.shutdown_complete());
    assert_eq!(cw(&rig3, 1), 6);
}

/// (slave, function, register, value) of each request: FC06 value, FC16 first
/// value, FC03 count.
fn decode_req(b: &[u8]) -> (u8, u8, u16, u16) {
    let reg = u16::from_be_bytes([b[2], b[3]]);
    let v = match b[1] {
        0x10 => u16::from_be_bytes([b[7], b[8]]),
        _ => u16::from_be_bytes([b[4], b[5]]),
    };
    (b[0], b[1], reg, v)
}

/// Run in 1 ms steps like [`Rig::run`], logging every request.
fn run_logged(rig: &mut Rig, ms: u64, epoch: u64, log: &mut Vec<(u8, u8, u16, u16)>) {
    let mut out = [0u8; MAX_FRAME];
    let mut reply = Vec::new();
    let mut c = command(10, rig.now, epoch, 30.0);
    for k in 0..ms {
        // a 100 Hz kernel
        if k % 10 == 0 {
            c = command(10 + k, rig.now, epoch, 30.0);
        }
        rig.bus.set_inputs(Some(&c), &armed(epoch), rig.now);
        if let Some(n) = rig.bus.next_request(rig.now, &mut out) {
            log.push(decode_req(&out[..n]));
            reply.clear();
            rig.emu.on_bytes(&out[..n], rig.now / 1000, &mut reply);
            if !reply.is_empty() {
                rig.bus.on_bytes(&reply, rig.now + 200_000);
            }
        }
        rig.now += MS;
        rig.emu.step(rig.now / 1000);
        rig.bus.poll(rig.now);
    }
}

fn is_run(m: &DriveMap, (_, fc, reg, v): (u8, u8, u16, u16)) -> bool {
    (fc == 0x06 || fc == 0x10)
        && reg == m.control_reg
        && (v == m.cmd_run_forward || v == m.cmd_run_reverse)
}

/// Armed and commanded from the first millisecond: the comm-loss parameter of
/// drive 2 is written (FC06) and read back (FC03) before its first run command;
/// the drive without one configured runs at once.
#[test]
fn protection_is_written_and_read_back_before_the_first_run_command() {
    let s = specs();
    let mut rig = Rig::new();
    let mut log = Vec::new();
    run_logged(&mut rig, 400, 1, &mut log);
    let (reg, val) = s[1].comm_timeout.unwrap();
    let write = log
        .iter()
        .position(|&(sl, fc, r, v)| sl == 2 && fc == 0x06 && r == reg && v == val)
        .expect("comm-loss parameter written");
    let read = log
        .iter()
        .position(|&(sl, fc, r, _)| sl == 2 && fc == 0x03 && r == reg)
        .expect("comm-loss parameter read back");
    let run2 = log
        .iter()
        .position(|&q| q.0 == 2 && is_run(&s[1].map, q))
        .expect("drive 2 runs once protected");
    assert!(
        write < read && read < run2,
        "order {write} {read} {run2}: {log:x?}"
    );
    assert!(log.iter().any(|&q| q.0 == 1 && is_run(&s[0].map, q)));
    assert_eq!(
        rig.bus.protection().map(|p| p.2).collect::<Vec<_>>(),
        [Protection::NotConfigured, Protection::Verified]
    );
    assert!(
        rig.bus.counters().unprotected_runs_refused > 0,
        "the early runs were held"
    );
    assert_eq!(rig.bus.counters().protection_failures, 0);
    assert!(rig.emu.drive(2).unwrap().is_running());
}

/// A drive that refuses its comm-loss parameter (exception) is never run; the
/// failure is counted and the other drive runs.
#[test]
fn a_drive_refusing_its_protection_never_gets_a_run_command() {
    let s = specs();
    // the emulated drive 2 has no such register: exception 02 on write and read
    let mut emu_specs = s.clone();
    emu_specs[1].map.comm_timeout_reg = None;
    let mut rig = Rig {
        bus: VfdBus::new(&s, None, BusTiming::default().wall(1.0)).unwrap(),
        emu: emulator(&emu_specs),
        now: 1_000 * MS,
    };
    let mut log = Vec::new();
    run_logged(&mut rig, 1500, 1, &mut log);
    assert!(
        !log.iter().any(|&q| q.0 == 2 && is_run(&s[1].map, q)),
        "{log:x?}"
    );
    assert!(!rig.emu.drive(2).unwrap().is_running());
    assert!(rig.emu.drive(1).unwrap().is_running());
    assert_eq!(rig.bus.counters().protection_failures, 1);
    assert!(rig.bus.any_protection_failed());
    assert_eq!(rig.bus.protection().nth(1).unwrap().2, Protection::Failed);
    // and the drive status says so (DriveStatus.v2); drive 1 has none configured
    let st = rig.bus.status(rig.now);
    assert_eq!(
        [st.drives[0].protection, st.drives[1].protection],
        [
            fieldctl_ipc::msg::protection::NOT_CONFIGURED,
            fieldctl_ipc::msg::protection::FAILED
        ]
    );
}

/// A setpoint above `max_hz` stops that drive and is counted once per command
/// (not per loop pass); the bus shows it while it lasts.
#[test]
fn a_setpoint_above_max_hz_is_counted_and_shown() {
    let mut rig = Rig::new();
    for k in 0..30 {
        let c = command(1 + k, rig.now, 1, 30.0);
        rig.run(10, Some(&c), &armed(1));
    }
    assert!(rig.emu.drive(1).unwrap().is_running());
    assert!(!rig.bus.any_scaling_refused());
    // 60 Hz for drive 0 (max 50), 30 Hz for drive 1: 5 commands, 10 passes each
    for k in 0..5 {
        let c = command(100 + k, rig.now, 1, 60.0);
        rig.run(10, Some(&c), &armed(1));
    }
    assert_eq!(rig.bus.counters().scaling_errors, 5);
    assert!(rig.bus.any_scaling_refused());
    rig.run(300, Some(&command(200, rig.now, 1, 60.0)), &armed(1));
    assert!(
        !rig.emu.drive(1).unwrap().is_running(),
        "the refused drive is stopped"
    );
    assert!(rig.emu.drive(2).unwrap().is_running(), "the other one runs");
    assert_eq!(rig.bus.counters().scaling_errors, 6);
    for k in 0..5 {
        let c = command(300 + k, rig.now, 1, 30.0);
        rig.run(10, Some(&c), &armed(1));
    }
    assert!(
        !rig.bus.any_scaling_refused(),
        "cleared with a valid setpoint"
    );
    assert_eq!(rig.bus.counters().scaling_errors, 6);
}

/// A drive that answers its polls with exceptions: counted, and the bus is
/// `refusing` (health) while they exceed a tenth of the transactions; a clean bus
/// is not.
#[test]
fn exceptions_above_a_fraction_of_requests_show_in_health() {
    let mut rig = Rig::new();
    rig.run(1000, None, &SafetyState::default());
    assert!(!rig.bus.refusing(rig.now));
    assert_eq!(rig.bus.counters().exceptions, 0);
    let s = specs();
    let mut emu_specs = s.clone();
    // the emulated drive 1 has its fault register elsewhere: every poll of 0x2102
    // is refused with exception 02
    emu_specs[0].map.fault_reg = 0x2105;
    let mut rig = Rig {
        bus: VfdBus::new(&s, None, BusTiming::default().wall(1.0)).unwrap(),
        emu: emulator(&emu_specs),
        now: 1_000 * MS,
    };
    rig.run(2000, None, &SafetyState::default());
    let c = rig.bus.counters();
    assert!(c.exceptions >= 5, "{c:?}");
    assert!(rig.bus.refusing(rig.now), "{c:?}");
}

/// `command` with every entry's source epoch `age_ms` before `now`.
fn aged(seq: u64, now: u64, age_ms: u64, hz: f32) -> DriveCommand {
    let mut c = command(seq, now, 1, hz);
    for d in &mut c.drives[..2] {
        d.source_mono_ns = now - age_ms * MS;
    }
    c
}

/// One drive (SKI600, no comm-loss parameter), started up and stopped, for the age
/// check's tests.
fn one_drive_rig(safe_stop: SafeStop) -> Rig {
    let mut s = specs();
    s.truncate(1);
    s[0].safe_stop = safe_stop;
    let mut rig = Rig {
        bus: VfdBus::new(&s, None, BusTiming::default().wall(1.0)).unwrap(),
        emu: emulator(&s),
        now: 1_000 * MS,
    };
    rig.run(50, None, &armed(1));
    assert!(rig.bus.all_stopped_acked());
    rig
}

/// One request at `rig.now` under `cmd` (armed, epoch 1); its reply is delivered
/// `reply_after_ms` later (None: never, the response timeout passes). Returns the
/// request as [`decode_req`] reads it.
fn exchange(
    rig: &mut Rig,
    cmd: &DriveCommand,
    reply_after_ms: Option<u64>,
) -> Option<(u8, u8, u16, u16)> {
    let mut out = [0u8; MAX_FRAME];
    rig.bus.set_inputs(Some(cmd), &armed(1), rig.now);
    let n = rig.bus.next_request(rig.now, &mut out)?;
    let req = decode_req(&out[..n]);
    let mut reply = Vec::new();
    rig.emu.on_bytes(&out[..n], rig.now / 1000, &mut reply);
    match reply_after_ms {
        Some(ms) => {
            rig.now += ms * MS;
            rig.bus.on_bytes(&reply, rig.now);
        }
        None => {
            rig.now += 101 * MS;
            rig.bus.poll(rig.now);
        }
    }
    Some(req)
}

#[test]
fn the_age_check_runs_a_setpoint_just_inside_the_budget_and_stops_one_just_outside() {
    // budget 440 ms, worst write-and-ack 20 ms (the defaults): a setpoint may be at most
    // 420 ms old when its write starts
    let t = BusTiming::default();
    assert_eq!((t.budget_ms, t.write_ack_worst_ms), (440, 20));
    let mut rig = one_drive_rig(SafeStop::Quick);
    let m = DriveMap::builtin(DriveModel::Ski600, 50.0);
    // just inside: 419 ms old at its write
    let c = aged(2, rig.now, 419, 30.0);
    let req = exchange(&mut rig, &c, Some(1)).expect("a write");
    assert_eq!(
        req,
        (1, 0x10, m.control_reg, m.cmd_run_forward),
        "run written"
    );
    assert!(rig.emu.drive(1).unwrap().is_running());
    let st = rig.bus.status(rig.now);
    assert_eq!(st.drives[0].acked_run, 1);
    assert_eq!(
        st.drives[0].acked_source_mono_ns,
        c.drives[0].source_mono_ns
    );
    assert_eq!((st.late_setpoints, st.late_acks), (0, 0));
    assert!(!rig.bus.late_recently(rig.now));

    // just outside, from a newer sample 10 ms later: 421 ms old (+ 20 ms > 440 ms): the
    // drive's safe command (its quick stop, as on SafeStopped) is written instead,
    // stamped with that epoch
    rig.now += 10 * MS;
    let c = aged(3, rig.now, 421, 30.0);
    let req = exchange(&mut rig, &c, Some(1)).expect("a write");
    assert_eq!(
        req,
        (1, 0x10, m.control_reg, m.cmd_quick_stop.unwrap()),
        "the safe command"
    );
    assert!(!rig.emu.drive(1).unwrap().is_running());
    let st = rig.bus.status(rig.now);
    assert_eq!(st.drives[0].acked_run, 0);
    assert_eq!(
        st.drives[0].acked_source_mono_ns,
        c.drives[0].source_mono_ns
    );
    assert_eq!(st.drives[0].acked_cmd_seq, 3);
    assert_eq!((st.late_setpoints, st.late_acks), (1, 0));
    assert_eq!(rig.bus.counters().late_setpoints, 1);
    assert!(rig.bus.late_recently(rig.now));

    // the refused source is not tried again (nor counted again) ...
    rig.run(150, Some(&c), &armed(1));
    assert!(!rig.emu.drive(1).unwrap().is_running());
    assert_eq!(rig.bus.counters().late_setpoints, 1);
    // ... a newer, young one runs at once
    let c = aged(4, rig.now, 10, 30.0);
    rig.run(5, Some(&c), &armed(1));
    assert!(rig.emu.drive(1).unwrap().is_running());
    assert_eq!(rig.bus.counters().late_setpoints, 1);
    assert_eq!(rig.bus.counters().late_acks, 0);
    // the health flag ends with its window
    rig.run(LATE_WINDOW_NS / MS, None, &SafetyState::default());
    assert!(!rig.bus.late_recently(rig.now));
}

#[test]
fn a_ramp_drive_gets_its_ramp_stop_for_a_setpoint_too_old() {
    let mut rig = one_drive_rig(SafeStop::Ramp);
    let m = DriveMap::builtin(DriveModel::Ski600, 50.0);
    // arrived already over the budget
    let c = aged(2, rig.now, 500, 30.0);
    assert_eq!(exchange(&mut rig, &c, Some(1)).unwrap().3, m.cmd_stop);
    assert!(!rig.emu.drive(1).unwrap().is_running());
    assert_eq!(rig.bus.counters().late_setpoints, 1);
    // a young one runs
    let c = aged(3, rig.now, 5, 30.0);
    assert_eq!(
        exchange(&mut rig, &c, Some(1)).unwrap().3,
        m.cmd_run_forward
    );
    assert!(rig.emu.drive(1).unwrap().is_running());
    assert_eq!(rig.bus.counters().late_setpoints, 1);
}

#[test]
fn a_run_write_acknowledged_after_the_budget_is_counted_late() {
    let mut rig = one_drive_rig(SafeStop::Ramp);
    // passes the check (400 + 20 <= 440), but the drive answers 50 ms later
    let c = aged(2, rig.now, 400, 30.0);
    exchange(&mut rig, &c, Some(50)).expect("a write");
    let st = rig.bus.status(rig.now);
    assert_eq!(st.drives[0].acked_run, 1);
    assert_eq!((st.late_setpoints, st.late_acks), (0, 1));
    assert!(rig.bus.late_recently(rig.now));
    // ... and that slow write is now the bus's measured worst case
    assert!(rig.bus.write_ack_worst_ns() >= 50 * MS);
    // so a setpoint that the configured 20 ms would have let through (400 + 20 <=
    // 440) is refused: 400 + 50 > 440
    let c = aged(3, rig.now, 400, 20.0);
    let m = DriveMap::builtin(DriveModel::Ski600, 50.0);
    assert_eq!(exchange(&mut rig, &c, Some(1)).unwrap().3, m.cmd_stop);
    assert_eq!(rig.bus.counters().late_setpoints, 1);
    assert_eq!(rig.bus.counters().late_acks, 1);
}

#[test]
fn a_retry_is_checked_again_and_becomes_the_safe_command() {
    let mut rig = one_drive_rig(SafeStop::Ramp);
    let m = DriveMap::builtin(DriveModel::Ski600, 50.0);
    // 300 ms old: the first attempt goes out as a run, and its reply is lost
    let c = aged(2, rig.now, 300, 30.0);
    assert_eq!(exchange(&mut rig, &c, None).unwrap().3, m.cmd_run_forward);
    assert_eq!(rig.bus.counters().retries, 1);
    // the retry starts 401 ms after the epoch (+ 20 <= 440): still the run; lost too
    assert_eq!(exchange(&mut rig, &c, None).unwrap().3, m.cmd_run_forward);
    assert_eq!(rig.bus.counters().retries, 2);
    // the last attempt starts at 502 ms: refused
    let req = exchange(&mut rig, &c, Some(1)).expect("the last attempt");
    assert_eq!(req.3, m.cmd_stop, "502 ms old: the stop, not the run");
    assert_eq!(rig.bus.counters().late_setpoints, 1);
    assert_eq!(rig.bus.counters().late_acks, 0);
    assert!(!rig.emu.drive(1).unwrap().is_running());
}

#[test]
fn the_worst_write_time_is_at_least_the_rtu_wire_time() {
    let s = specs();
    let t = BusTiming::default().wall(1.0);
    let stream = VfdBus::new(&s, None, t).unwrap();
    assert_eq!(stream.write_ack_worst_ns(), 20 * MS, "the configured one");
    // 9600 baud: 21 characters of 11 bits (24.1 ms) and two 3.5-character silences
    // (8.0 ms)
    let slow = VfdBus::new(&s, Some(9600), t).unwrap();
    let w = slow.write_ack_worst_ns();
    assert!((32 * MS..33 * MS).contains(&w), "{w}");
    let fast = VfdBus::new(&s, Some(115_200), t).unwrap();
    assert_eq!(
        fast.write_ack_worst_ns(),
        20 * MS,
        "wire time 5.5 ms < 20 ms"
    );
    // at K = 10 the 440 ms machine budget is 44 ms of wall time
    assert_eq!(
        VfdBus::new(&s, None, BusTiming::default().wall(10.0))
            .unwrap()
            .budget_ns(),
        44 * MS
    );
}
