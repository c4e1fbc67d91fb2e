//! `fieldsim field` as a real process: its ptys and TCP listener are read and written
//! with the io-bridge codecs (NMEA decoder, Modbus RTU master), exactly as the bridges do.
//!
//! Timing checks are one-sided bounds that a loaded machine cannot break: a slow field
//! only lags, so "the output frequency never rises faster than the configured ramp"
//! holds however late the field runs, and the waits are generous.

use fieldctl_codecs::gnss::nmea::Sentence;
use fieldctl_codecs::modbus::{self, ExceptionCode, Master, ModbusError, Request, Response};
use fieldctl_ipc::mac::CommandExt as _;
use io_bridge::gnss::{Decoder, FixQuality, Message};
use io_bridge::transport::{Readiness, wait_fd};
use std::fs::File;
use std::io::{Read, Write};
use std::net::TcpStream;
use std::os::fd::AsFd;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const K: f64 = 5.0;
/// Scenario drive ramp: 10 s (machine) from 0 to 50 Hz.
const RAMP_HZ_PER_S: f64 = 5.0;
const A_LAT: f64 = 34.2611;
const A_LON: f64 = 108.9422;

fn shipped_scenario() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/irrigator-1.5.toml")
}

fn config(dir: &Path) -> PathBuf {
    config_with(dir, &shipped_scenario())
}

fn config_with(dir: &Path, scenario: &Path) -> PathBuf {
    let text = format!(
        r#"
[field]
name = "testfield"
scenario = "{}"
time_scale = 1
report_file = "report.txt"
report_json_file = "report.json"
sensor_link_delay = false
end_hold_s = 600

[site]
a_lat_deg = {A_LAT}
a_lon_deg = {A_LON}
a_height_m = 400.0
b_lat_deg = {A_LAT}
b_lon_deg = 108.94437
b_height_m = 400.0

[[rtk]]
tower = 0
pty = "dev/rtk0"
messages = ["gga", "hdt", "gst"]

[[rtk]]
tower = 1
tcp = "127.0.0.1:0"

[vfd]
pty = "dev/vfd0"
comm_timeout_reg = 0x0E04
"#,
        scenario.display()
    );
    let p = dir.join("field.toml");
    std::fs::write(&p, text).unwrap();
    p
}

/// A unique iceoryx2 instance per field process, so parallel tests never share services.
fn unique_instance() -> String {
    static N: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
    let n = N.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
    format!("fieldtest{}-{n}", std::process::id())
}

struct Field {
    instance: String,
    child: Child,
    run_dir: PathBuf,
}

impl Field {
    fn start(dir: &Path) -> Self {
        Self::start_with(config(dir), K)
    }

    fn start_with(cfg: PathBuf, k: f64) -> Self {
        let dir = cfg.parent().unwrap();
        let instance = unique_instance();
        let run_dir = dir.join("run");
        let child = Command::new(env!("CARGO_BIN_EXE_fieldsim"))
            .with_run_key(fieldctl_ipc::mac::install_generated().unwrap())
            .args(["field", "--config"])
            .arg(&cfg)
            .arg("--run-dir")
            .arg(&run_dir)
            .args(["--time-scale", &k.to_string(), "--quiet"])
            .args(["--instance", &instance])
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        Self {
            instance,
            child,
            run_dir,
        }
    }

    fn wait_ready(&mut self) -> String {
        let ready = self.run_dir.join("testfield.ready");
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_secs(60) {
            if let Ok(s) = std::fs::read_to_string(&ready) {
                return s;
            }
            if let Some(st) = self.child.try_wait().unwrap() {
                panic!("fieldsim exited early: {st}");
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        panic!("no ready file after 60 s");
    }

    fn terminate(self) -> (std::process::ExitStatus, String) {
        // SAFETY: kill(2) on our own child's pid.
        unsafe { libc::kill(self.child.id() as i32, libc::SIGTERM) };
        self.wait_exit()
    }

    fn wait_exit(mut self) -> (std::process::ExitStatus, String) {
        let t0 = Instant::now();
        loop {
            if let Some(st) = self.child.try_wait().unwrap() {
                let mut out = String::new();
                self.child
                    .stdout
                    .take()
                    .unwrap()
                    .read_to_string(&mut out)
                    .unwrap();
                return (st, out);
            }
            assert!(
                t0.elapsed() < Duration::from_secs(30),
                "fieldsim did not exit"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Field {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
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

/// Read from `r` for up to `timeout`, feeding a decoder, until `enough` says so.
fn read_nmea<R: Read + AsFd>(
    r: &mut R,
    timeout: Duration,
    mut enough: impl FnMut(&[Message]) -> bool,
) -> (Vec<Message>, u64) {
    let mut dec = Decoder::new();
    let mut msgs = Vec::new();
    let mut errors = 0;
    let t0 = Instant::now();
    let mut buf = [0u8; 512];
    while t0.elapsed() < timeout && !enough(&msgs) {
        if wait_fd(r.as_fd(), false, Duration::from_millis(100)).unwrap() != Readiness::Ready {
            continue;
        }
        let n = r.read(&mut buf).unwrap();
        for m in dec.feed(&buf[..n]) {
            match m {
                Ok(m) => msgs.push(m),
                Err(_) => errors += 1,
            }
        }
    }
    (msgs, errors)
}

fn ggas(msgs: &[Message]) -> Vec<(f64, f64, FixQuality)> {
    msgs.iter()
        .filter_map(|m| match m {
            Message::Nmea(Sentence::Gga(g)) => Some((g.lat_deg?, g.lon_deg?, g.quality?)),
            _ => None,
        })
        .collect()
}

/// One Modbus transaction over the pty, framed by the io-bridge master.
fn transact(port: &mut File, req: &Request) -> Result<Response, ModbusError> {
    let mut m = Master::new(modbus::Link::Stream, 2_000_000);
    let mut tx = [0u8; modbus::MAX_FRAME];
    let t0 = Instant::now();
    let now = |t0: Instant| t0.elapsed().as_micros() as u64;
    let n = m.start(req, now(t0), &mut tx).unwrap();
    port.write_all(&tx[..n]).unwrap();
    let mut buf = [0u8; 256];
    loop {
        if wait_fd(port.as_fd(), false, Duration::from_millis(20)).unwrap() == Readiness::Ready {
            let k = port.read(&mut buf).unwrap();
            if let Some(r) = m.feed(&buf[..k], now(t0)) {
                return r;
            }
        }
        if let Some(r) = m.poll(now(t0)) {
            return r;
        }
    }
}

fn read_reg(port: &mut File, slave: u8, reg: u16) -> Result<u16, ModbusError> {
    transact(
        port,
        &Request::ReadHolding {
            slave,
            start: reg,
            count: 1,
        },
    )
    .map(|r| r.registers()[0])
}

#[test]
fn field_process_speaks_nmea_and_modbus_and_moves_as_commanded() {
    fieldctl_ipc::mac::install_generated().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let mut field = Field::start(dir.path());
    let ready = field.wait_ready();
    let lines: Vec<&str> = ready.lines().collect();
    assert_eq!(lines.len(), 3, "{ready}");
    assert!(lines[0].starts_with("rtk0 pty ") && lines[0].contains("dev/rtk0"));
    assert!(lines[2].starts_with("vfd pty "));
    let tcp_addr = lines[1]
        .strip_prefix("rtk1 tcp ")
        .expect(lines[1])
        .to_string();

    // The process heartbeat on hb/sim/testfield.
    {
        use fieldctl_ipc::{Names, Role, ports};
        let names = Names::for_instance(&field.instance).unwrap();
        let node = ports::open_node(
            &names,
            Role::Cli,
            "fieldtest",
            iceoryx2::prelude::SignalHandlingMode::Disabled,
        )
        .unwrap();
        let sub =
            ports::subscriber(&node, &names.heartbeat(Role::Sim, "testfield").unwrap()).unwrap();
        let t0 = Instant::now();
        let hb = loop {
            if let (Some(hb), _) = ports::drain_latest(&sub).unwrap() {
                break hb;
            }
            assert!(t0.elapsed() < Duration::from_secs(30), "no heartbeat");
            std::thread::sleep(Duration::from_millis(20));
        };
        assert_eq!(hb.role, Role::Sim as u8);
        assert_eq!(hb.pid, field.child.id());
    }

    // RTK over the pty: valid checksums, RTK fixed, at point A, not moving yet.
    let mut rtk0 = open_port(&field.run_dir.join("dev/rtk0"));
    let (msgs, errors) = read_nmea(&mut rtk0, Duration::from_secs(30), |m| ggas(m).len() >= 3);
    assert_eq!(errors, 0, "checksum / framing errors on a clean wire");
    let g = ggas(&msgs);
    assert!(g.len() >= 3, "{msgs:?}");
    let metres = |lat: f64, lon: f64| {
        let dn = (lat - A_LAT).to_radians() * 6_371_000.0;
        let de = (lon - A_LON).to_radians() * 6_371_000.0 * A_LAT.to_radians().cos();
        (de, dn)
    };
    for &(lat, lon, q) in &g {
        assert_eq!(q, FixQuality::RtkFixed);
        let (de, dn) = metres(lat, lon);
        assert!(
            de.abs() < 0.1 && dn.abs() < 0.1,
            "main tower at A: {de} {dn}"
        );
    }
    assert!(
        msgs.iter()
            .any(|m| matches!(m, Message::Nmea(Sentence::Hdt(_))))
    );
    assert!(
        msgs.iter()
            .any(|m| matches!(m, Message::Nmea(Sentence::Gst(_))))
    );

    // RTK over TCP (sub-tower 1, 50 m left of the path = north of A here).
    let mut tcp = TcpStream::connect(&tcp_addr).unwrap();
    let (msgs, errors) = read_nmea(&mut tcp, Duration::from_secs(30), |m| !ggas(m).is_empty());
    assert_eq!(errors, 0);
    let (lat, lon, _) = ggas(&msgs)[0];
    let (_, dn) = metres(lat, lon);
    assert!((dn - 50.0).abs() < 0.5, "sub-tower 1 at 50 m: {dn}");

    // Modbus: an unmapped register is answered with exception 02.
    let mut bus = open_port(&field.run_dir.join("dev/vfd0"));
    assert_eq!(
        read_reg(&mut bus, 1, 0x1234),
        Err(ModbusError::Exception {
            slave: 1,
            function: 3,
            code: ExceptionCode::ILLEGAL_DATA_ADDRESS
        })
    );
    // A slave that is not on the bus does not answer.
    assert_eq!(read_reg(&mut bus, 99, 0x3000), Err(ModbusError::Timeout));

    // Both main-tower drives (slaves 1, 2): 40 Hz forward. Setpoint 0.01 Hz units.
    for slave in [1, 2] {
        transact(
            &mut bus,
            &Request::write_multiple(slave, 0x2000, &[1, 4000]).unwrap(),
        )
        .unwrap();
    }
    let t_cmd = Instant::now();
    let mut seen = Vec::new();
    let mut prev = 0.0;
    while t_cmd.elapsed() < Duration::from_secs(60) {
        let hz = f64::from(read_reg(&mut bus, 1, 0x3000).unwrap()) * 0.01;
        // Never faster than the ramp (machine time = K x wall), 1 Hz margin.
        let bound = RAMP_HZ_PER_S * K * t_cmd.elapsed().as_secs_f64() + 1.0;
        assert!(
            hz <= bound,
            "{hz} Hz after {:?}: ramp bound {bound}",
            t_cmd.elapsed()
        );
        assert!(hz + 1e-9 >= prev, "ramp is monotone: {prev} -> {hz}");
        prev = hz;
        seen.push(hz);
        if (hz - 40.0).abs() < 1e-6 {
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    assert_eq!(prev, 40.0, "reached the setpoint: {seen:?}");
    assert!(
        seen.iter().any(|&h| h > 1.0 && h < 39.0),
        "passed through intermediate frequencies: {seen:?}"
    );
    // Sub-tower drive 1 (slave 3) was not commanded.
    assert_eq!(read_reg(&mut bus, 3, 0x3000), Ok(0));
    // Status register: running forward (1) vs stopped (3).
    assert_eq!(read_reg(&mut bus, 1, 0x2100), Ok(1));
    assert_eq!(read_reg(&mut bus, 3, 0x2100), Ok(3));

    // The main tower now moves east along AB (azimuth 90 deg): RTK longitude grows.
    let mut drain = [0u8; 4096];
    while wait_fd(rtk0.as_fd(), false, Duration::ZERO).unwrap() == Readiness::Ready {
        let _ = rtk0.read(&mut drain).unwrap();
    }
    let (msgs, _) = read_nmea(&mut rtk0, Duration::from_secs(30), |m| ggas(m).len() >= 2);
    let g = ggas(&msgs);
    let (e1, _) = metres(g[0].0, g[0].1);
    std::thread::sleep(Duration::from_secs(2));
    while wait_fd(rtk0.as_fd(), false, Duration::ZERO).unwrap() == Readiness::Ready {
        let _ = rtk0.read(&mut drain).unwrap();
    }
    let (msgs, _) = read_nmea(&mut rtk0, Duration::from_secs(30), |m| !ggas(m).is_empty());
    let g = ggas(&msgs);
    let (e2, _) = metres(g[0].0, g[0].1);
    // 40 Hz is about 4 m/min; 2 s wall at K = 5 is 10 s machine, about 0.6 m.
    assert!(e2 - e1 > 0.2, "moved east: {e1} -> {e2}");

    // Stop: ramp down to 0.
    for slave in [1, 2] {
        transact(
            &mut bus,
            &Request::WriteSingle {
                slave,
                addr: 0x2000,
                value: 5,
            },
        )
        .unwrap();
    }
    let t0 = Instant::now();
    while read_reg(&mut bus, 1, 0x3000).unwrap() != 0 {
        assert!(t0.elapsed() < Duration::from_secs(60), "drive did not stop");
        std::thread::sleep(Duration::from_millis(50));
    }

    // Comm-loss stop: slave 3 gets a 0.5 s (machine) timeout (P14.04, 0.1 s units),
    // runs, then hears nothing: it trips with fault 18 and refuses to run until reset.
    transact(
        &mut bus,
        &Request::WriteSingle {
            slave: 3,
            addr: 0x0E04,
            value: 5,
        },
    )
    .unwrap();
    transact(
        &mut bus,
        &Request::write_multiple(3, 0x2000, &[1, 2000]).unwrap(),
    )
    .unwrap();
    std::thread::sleep(Duration::from_secs(2)); // 10 s machine at K = 5
    assert_eq!(
        read_reg(&mut bus, 3, 0x2102),
        Ok(18),
        "comm-loss fault code"
    );
    assert_eq!(read_reg(&mut bus, 3, 0x2100), Ok(4), "status: faulted");
    assert_eq!(
        transact(
            &mut bus,
            &Request::WriteSingle {
                slave: 3,
                addr: 0x2000,
                value: 1,
            },
        ),
        Err(ModbusError::Exception {
            slave: 3,
            function: 6,
            code: ExceptionCode::SERVER_DEVICE_FAILURE
        })
    );

    let run_dir = field.run_dir.clone();
    let (status, stdout) = field.terminate();
    // ended by the signal, not by covering its course: 128 + 15, never 0
    assert_eq!(status.code(), Some(143), "{status}");
    let end = std::fs::read_to_string(run_dir.join("testfield.end")).unwrap();
    for l in [
        "ending = interrupted",
        "covered = false",
        "exit_code = 143",
        "signal = 15",
        "distance_m = 40",
        "tolerance_m = 0.05",
    ] {
        assert!(end.lines().any(|x| x == l), "{l:?} missing in\n{end}");
    }
    assert!(stdout.contains("main tower lateral error / cm"), "{stdout}");
    assert!(stdout.contains("slave 3 latched fault 18"), "{stdout}");
    assert!(stdout.contains("INTERRUPTED"), "{stdout}");
    assert!(
        !run_dir.join("testfield.ready").exists(),
        "ready file removed"
    );
    assert!(
        std::fs::symlink_metadata(run_dir.join("dev/rtk0")).is_err(),
        "symlink removed"
    );
    let report = std::fs::read_to_string(run_dir.join("report.txt")).unwrap();
    assert_eq!(report, stdout);
    let js: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("report.json")).unwrap())
            .unwrap();
    assert_eq!(js["ending"], "interrupted");
    assert!(js["field"]["modbus_requests"].as_u64().unwrap() > 10);
    assert!(js["travelled_m"].as_f64().unwrap() > 0.2);
}

#[test]
fn bad_field_config_is_refused_naming_the_key() {
    fieldctl_ipc::mac::install_generated().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path());
    let text = std::fs::read_to_string(&cfg)
        .unwrap()
        .replace("time_scale = 1\n", "time_scale = 0\n");
    std::fs::write(&cfg, text).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_fieldsim"))
        .with_run_key(fieldctl_ipc::mac::install_generated().unwrap())
        .args(["field", "--config"])
        .arg(&cfg)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("field.time_scale"), "{err}");
}

#[test]
fn experiment_ends_with_a_report_once_the_distance_is_covered_and_the_drives_stop() {
    fieldctl_ipc::mac::install_generated().unwrap();
    let dir = tempfile::tempdir().unwrap();
    // The shipped experiment, shortened to 0.3 m.
    let sc = std::fs::read_to_string(shipped_scenario())
        .unwrap()
        .replace("distance_m = 40.0", "distance_m = 0.3");
    assert!(sc.contains("distance_m = 0.3"));
    let sc_path = dir.path().join("short.toml");
    std::fs::write(&sc_path, sc).unwrap();
    let mut field = Field::start_with(config_with(dir.path(), &sc_path), 10.0);
    field.wait_ready();
    let mut bus = open_port(&field.run_dir.join("dev/vfd0"));
    // Every drive 50 Hz forward (slaves 1..=6): about 4.4 m/min.
    for slave in 1..=6 {
        transact(
            &mut bus,
            &Request::write_multiple(slave, 0x2000, &[1, 5000]).unwrap(),
        )
        .unwrap();
    }
    // 10 s machine of ramp plus 4 s to cover 0.3 m; 5 s wall at K = 10 is 50 s machine.
    std::thread::sleep(Duration::from_secs(5));
    assert!(
        field.child.try_wait().unwrap().is_none(),
        "ends only once the drives stop"
    );
    for slave in 1..=6 {
        transact(
            &mut bus,
            &Request::WriteSingle {
                slave,
                addr: 0x2000,
                value: 5,
            },
        )
        .unwrap();
    }
    let run_dir = field.run_dir.clone();
    let (status, stdout) = field.wait_exit();
    assert!(status.success(), "{status}");
    assert!(stdout.contains("run completed"), "{stdout}");
    let end = std::fs::read_to_string(run_dir.join("testfield.end")).unwrap();
    for l in ["ending = completed", "covered = true", "exit_code = 0"] {
        assert!(end.lines().any(|x| x == l), "{l:?} missing in\n{end}");
    }
    assert!(!end.contains("signal"), "{end}");
    let js: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("report.json")).unwrap())
            .unwrap();
    assert_eq!(js["ending"], "completed");
    assert_eq!(js["completed"], true);
    assert!(js["travelled_m"].as_f64().unwrap() >= 0.3);
    assert!(js["samples"].as_u64().unwrap() > 10, "{js}");
    assert_eq!(js["field"]["drives_running_at_end"], false);
    // Every drive ran at the same frequency: the towers stayed in line (initial offsets
    // up to 3 cm, slip up to 6 % of the distance driven).
    let sync = js["max_sync_cm"].as_f64().unwrap();
    assert!(
        sync < 10.0,
        "max sync error {sync} cm: a sub-tower did not follow"
    );
}
