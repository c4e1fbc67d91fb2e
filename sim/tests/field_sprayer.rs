//! `fieldsim field` with the sprayer as a real process: slcan steering over a pty, the
//! WT901C485 over Modbus RTU on a pty, UBX NAV-PVT from the RTK receiver, all through
//! the io-bridge codecs. Timing checks are one-sided (a slow field only lags).
//!
//! SocketCAN is not used here: the field speaks slcan (Lawicel ASCII) on a pty, the
//! USB-CAN adapter case; there is no vcan module on the test machines.

use fieldctl_codecs::can::CanFrame;
use fieldctl_codecs::canopen::{self, Feedback, FrameMap};
use fieldctl_codecs::modbus::{self, Master, ModbusError, Response};
use fieldctl_codecs::slcan::{self, Event};
use fieldctl_codecs::wt901;
use fieldctl_ipc::mac::CommandExt as _;
use io_bridge::gnss::stream::UbxMessage;
use io_bridge::gnss::{Decoder, Message};
use io_bridge::transport::{Readiness, wait_fd};
use std::fs::File;
use std::io::{Read, Write};
use std::os::fd::AsFd;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const K: f64 = 5.0;
/// Seed 001 Fig. 6: 90 deg in about 2.35 s (scenario steer rate), deg/s, with margin.
const STEER_RATE_BOUND_DPS: f64 = 45.0;
const A_LAT: f64 = 34.2611;
const A_LON: f64 = 108.9422;

fn config(dir: &Path) -> PathBuf {
    let scenario = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/sprayer-square-hard.toml");
    let text = format!(
        r#"
[field]
name = "spray"
scenario = "{}"
report_file = "report.txt"
sensor_link_delay = false
law = "neuron"

[site]
a_lat_deg = {A_LAT}
a_lon_deg = {A_LON}
a_height_m = 400.0
b_lat_deg = {A_LAT}
b_lon_deg = 108.94437
b_height_m = 400.0

[[rtk]]
tower = 0
pty = "rtk0"
messages = ["nav-pvt"]

[steer]
pty = "can0"
comm_timeout_ms = 60000

[imu]
pty = "imu0"
"#,
        scenario.display()
    );
    let p = dir.join("field.toml");
    std::fs::write(&p, text).unwrap();
    p
}

struct Field(Child);

impl Drop for Field {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn open_port(p: &Path) -> File {
    use std::os::unix::fs::OpenOptionsExt;
    std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .custom_flags(libc::O_NOCTTY)
        .open(p)
        .unwrap()
}

fn send_frame(port: &mut File, f: &CanFrame) {
    let mut line = [0u8; slcan::MAX_LINE];
    let n = slcan::encode_frame(f, &mut line);
    port.write_all(&line[..n]).unwrap();
}

/// Read slcan lines until `done` returns true for a decoded feedback, or the timeout.
fn read_feedback(
    port: &mut File,
    dec: &mut slcan::Decoder,
    map: &FrameMap,
    timeout: Duration,
    mut done: impl FnMut(Feedback) -> bool,
) -> bool {
    let t0 = Instant::now();
    let mut buf = [0u8; 1024];
    while t0.elapsed() < timeout {
        if wait_fd(port.as_fd(), false, Duration::from_millis(50)).unwrap() != Readiness::Ready {
            continue;
        }
        let n = port.read(&mut buf).unwrap();
        for &b in &buf[..n] {
            if let Some(Ok(Event::Frame(f))) = dec.push(b)
                && let Some(fb) = map.decode_feedback(&f)
                && done(fb)
            {
                return true;
            }
        }
    }
    false
}

/// The first NAV-PVT after dropping whatever had queued up (the newest epoch).
fn pvt_lonlat(port: &mut File, timeout: Duration) -> Option<(f64, f64)> {
    let mut buf = [0u8; 4096];
    while wait_fd(port.as_fd(), false, Duration::ZERO).unwrap() == Readiness::Ready {
        let _ = port.read(&mut buf).unwrap();
    }
    let mut dec = Decoder::new();
    let t0 = Instant::now();
    while t0.elapsed() < timeout {
        if wait_fd(port.as_fd(), false, Duration::from_millis(50)).unwrap() != Readiness::Ready {
            continue;
        }
        let n = port.read(&mut buf).unwrap();
        for m in dec.feed(&buf[..n]) {
            if let Ok(Message::Ubx(UbxMessage::NavPvt(p))) = m {
                return Some((p.lat_deg(), p.lon_deg()));
            }
        }
    }
    None
}

fn imu_yaw(port: &mut File) -> Result<f64, ModbusError> {
    let mut m = Master::new(modbus::Link::Stream, 2_000_000);
    let mut tx = [0u8; modbus::MAX_FRAME];
    let t0 = Instant::now();
    let now = |t0: Instant| t0.elapsed().as_micros() as u64;
    let n = m
        .start(&wt901::request(wt901::DEFAULT_SLAVE), now(t0), &mut tx)
        .unwrap();
    port.write_all(&tx[..n]).unwrap();
    let mut buf = [0u8; 256];
    let r: Response = loop {
        if wait_fd(port.as_fd(), false, Duration::from_millis(20)).unwrap() == Readiness::Ready {
            let k = port.read(&mut buf).unwrap();
            if let Some(r) = m.feed(&buf[..k], now(t0)) {
                break r?;
            }
        }
        if let Some(r) = m.poll(now(t0)) {
            break r?;
        }
    };
    Ok(wt901::decode(r.registers()).unwrap().yaw_deg)
}

#[test]
fn sprayer_field_steers_at_the_rate_limit_and_drives_over_slcan() {
    fieldctl_ipc::mac::install_generated().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let mut field = Field(
        Command::new(env!("CARGO_BIN_EXE_fieldsim"))
            .with_run_key(fieldctl_ipc::mac::install_generated().unwrap())
            .args(["field", "--config"])
            .arg(config(dir.path()))
            .arg("--run-dir")
            .arg(&run_dir)
            .args(["--time-scale", &K.to_string(), "--quiet"])
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap(),
    );
    let t0 = Instant::now();
    let ready = loop {
        if let Ok(s) = std::fs::read_to_string(run_dir.join("spray.ready")) {
            break s;
        }
        assert!(
            field.0.try_wait().unwrap().is_none(),
            "fieldsim exited early"
        );
        assert!(t0.elapsed() < Duration::from_secs(60), "no ready file");
        std::thread::sleep(Duration::from_millis(20));
    };
    assert_eq!(ready.lines().count(), 3, "{ready}");

    // IMU: yaw = heading clockwise from north; the first row runs east (A -> B).
    let mut imu = open_port(&run_dir.join("imu0"));
    let yaw = imu_yaw(&mut imu).unwrap();
    assert!((yaw - 90.0).abs() < 2.0, "yaw at rest {yaw}");

    // slcan: bit rate, open, NMT start of all nodes.
    let mut can = open_port(&run_dir.join("can0"));
    can.write_all(b"S6\rO\r").unwrap();
    let mut ack = [0u8; 2];
    can.read_exact(&mut ack).unwrap();
    assert_eq!(&ack, b"\r\r");
    let map = FrameMap::default();
    send_frame(&mut can, &map.nmt(canopen::NMT_START, 0));
    // Front-left wheel: steer to 60 deg, wheels at rest.
    send_frame(
        &mut can,
        &map.position_command(0, canopen::CW_ENABLE_OPERATION, 60f32.to_radians())
            .unwrap(),
    );
    let t_cmd = Instant::now();
    let mut dec = slcan::Decoder::new();
    let mut prev = 0.0;
    let mut mid = false;
    let reached = read_feedback(&mut can, &mut dec, &map, Duration::from_secs(60), |fb| {
        if let Feedback::Position {
            wheel: 0,
            angle_rad,
            ..
        } = fb
        {
            let a = f64::from(angle_rad).to_degrees();
            let bound = STEER_RATE_BOUND_DPS * K * t_cmd.elapsed().as_secs_f64() + 1.0;
            assert!(
                a <= bound,
                "{a} deg after {:?}: rate bound {bound}",
                t_cmd.elapsed()
            );
            assert!(a + 0.05 >= prev, "monotone {prev} -> {a}");
            prev = a;
            mid |= a > 5.0 && a < 55.0;
            return (a - 60.0).abs() < 3.0; // within the Fig. 6 gain error
        }
        false
    });
    assert!(reached, "front-left wheel reached 60 deg (last {prev})");
    assert!(mid, "passed through intermediate angles");

    // Steer back to 0, then all wheels 0.5 m/s forward: the RTK position moves east.
    send_frame(
        &mut can,
        &map.position_command(0, canopen::CW_ENABLE_OPERATION, 0.0)
            .unwrap(),
    );
    assert!(read_feedback(
        &mut can,
        &mut dec,
        &map,
        Duration::from_secs(60),
        |fb| {
            matches!(fb, Feedback::Position { wheel: 0, angle_rad, .. } if angle_rad.to_degrees().abs() < 2.0)
        }
    ));
    let mut rtk = open_port(&run_dir.join("rtk0"));
    let (_, lon0) = pvt_lonlat(&mut rtk, Duration::from_secs(30)).expect("NAV-PVT");
    for w in 0..4 {
        send_frame(
            &mut can,
            &map.velocity_command(w, canopen::CW_ENABLE_OPERATION, 0.5)
                .unwrap(),
        );
    }
    std::thread::sleep(Duration::from_secs(2));
    let (_, lon1) = pvt_lonlat(&mut rtk, Duration::from_secs(30)).expect("NAV-PVT");
    let de = (lon1 - lon0).to_radians() * 6_371_000.0 * A_LAT.to_radians().cos();
    assert!(de > 1.0, "drove east {de} m");
    let mut speed_seen = false;
    assert!(read_feedback(
        &mut can,
        &mut dec,
        &map,
        Duration::from_secs(30),
        |fb| {
            if let Feedback::Velocity {
                wheel: 1,
                speed_mps,
                ..
            } = fb
            {
                speed_seen = (speed_mps - 0.5).abs() < 0.05;
            }
            speed_seen
        }
    ));

    // SIGTERM: a report, and exit 128 + 15 (ended by the signal, not by its route).
    // SAFETY: kill(2) on our own child's pid.
    unsafe { libc::kill(field.0.id() as i32, libc::SIGTERM) };
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = field.0.try_wait().unwrap() {
            break s;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "no exit after SIGTERM"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    assert_eq!(status.code(), Some(143), "{status}");
    let end = std::fs::read_to_string(run_dir.join("spray.end")).unwrap();
    for l in [
        "ending = interrupted",
        "covered = false",
        "exit_code = 143",
        "signal = 15",
    ] {
        assert!(end.lines().any(|x| x == l), "{l:?} missing in\n{end}");
    }
    let mut out = String::new();
    field
        .0
        .stdout
        .take()
        .unwrap()
        .read_to_string(&mut out)
        .unwrap();
    assert!(out.contains("INTERRUPTED"), "{out}");
    assert!(out.contains("tracking error"), "{out}");
    assert_eq!(
        std::fs::read_to_string(run_dir.join("report.txt")).unwrap(),
        out
    );
}
