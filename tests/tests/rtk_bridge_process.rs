//! `rtk-bridge` as a real process against `rtk-emulator` as a real process, over
//! a real pty and real TCP sockets, publishing over iceoryx2 to this test's
//! subscriber. Every test uses its own iceoryx2 instance and temp dir, so they run
//! in parallel. Timeouts are generous (loaded 2-core CI); nothing here asserts a
//! timing figure.

use fieldctl_ipc::mac::CommandExt as _;
use std::io::{BufRead, BufReader, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::os::fd::FromRawFd;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

use fieldctl_ipc::EpochSource;
use fieldctl_ipc::ports::{self, Subscriber};
use fieldctl_ipc::{FixQuality, Heartbeat, Names, ReceiverTimeBase, Role, RtkSample, health};
use iceoryx2::prelude::SignalHandlingMode;

// Two packages' binaries (io-bridge's rtk-bridge, fieldctl-emulators' rtk-emulator),
// so they are found (and built if stale) by the workspace helper, not `CARGO_BIN_EXE_`.
fn bridge_bin() -> std::path::PathBuf {
    fieldctl_tests::workspace_bin("rtk-bridge")
}
fn emulator_bin() -> std::path::PathBuf {
    fieldctl_tests::workspace_bin("rtk-emulator")
}
const WAIT: Duration = Duration::from_secs(30);

/// Kills (SIGKILL) the child if the test ends without stopping it.
struct Proc {
    child: Option<Child>,
    name: &'static str,
}

impl Proc {
    fn spawn(name: &'static str, cmd: &mut Command) -> Self {
        let child = cmd.spawn().unwrap_or_else(|e| panic!("spawn {name}: {e}"));
        Self {
            child: Some(child),
            name,
        }
    }
    fn child(&mut self) -> &mut Child {
        self.child.as_mut().expect("running")
    }
    fn alive(&mut self) -> bool {
        matches!(self.child().try_wait(), Ok(None))
    }
    /// SIGTERM, then wait; returns the exit status and stderr.
    fn terminate(mut self) -> (std::process::ExitStatus, String) {
        let mut c = self.child.take().expect("running");
        // SAFETY: plain kill(2) on our own child's pid.
        unsafe { libc::kill(c.id() as libc::pid_t, libc::SIGTERM) };
        let deadline = Instant::now() + WAIT;
        loop {
            if let Some(st) = c.try_wait().expect("wait") {
                let mut err = String::new();
                if let Some(mut e) = c.stderr.take() {
                    let _ = std::io::Read::read_to_string(&mut e, &mut err);
                }
                return (st, err);
            }
            assert!(
                Instant::now() < deadline,
                "{} ignored SIGTERM for {WAIT:?}",
                self.name
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }
    fn kill(mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Some(c) = self.child.as_mut() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn unique_instance(tag: &str) -> String {
    static N: AtomicU32 = AtomicU32::new(0);
    format!(
        "rtkt-{tag}-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    )
}

/// Starts the emulator and returns it with its first stdout line (`pty ...`,
/// `tcp <addr>`, `dial <addr>`).
fn emulator(args: &[&str]) -> (Proc, String) {
    let mut p = Proc::spawn(
        "rtk-emulator",
        Command::new(emulator_bin())
            .with_run_key(fieldctl_ipc::mac::install_generated().unwrap())
            .args(args)
            .stdout(Stdio::piped())
            .stderr(Stdio::null()),
    );
    let out = p.child().stdout.take().expect("stdout");
    let mut line = String::new();
    BufReader::new(out)
        .read_line(&mut line)
        .expect("ready line");
    assert!(!line.is_empty(), "emulator exited before it was ready");
    (p, line.trim().to_owned())
}

fn bridge(dir: &Path, instance: &str, config: &str) -> Proc {
    let path = dir.join("rtk-bridge.toml");
    std::fs::write(&path, config).unwrap();
    Proc::spawn(
        "rtk-bridge",
        Command::new(bridge_bin())
            .with_run_key(fieldctl_ipc::mac::install_generated().unwrap())
            .arg("--config")
            .arg(&path)
            .args(["--instance", instance])
            .env("RUST_LOG", "info")
            .stdout(Stdio::null())
            .stderr(Stdio::piped()),
    )
}

struct Listener {
    _node: fieldctl_ipc::Node,
    rtk: Subscriber<RtkSample>,
    hb: Subscriber<Heartbeat>,
}

fn listen(instance: &str, receiver: &str) -> Listener {
    let names = Names::for_instance(instance).unwrap();
    let node = ports::open_node(&names, Role::Cli, "test", SignalHandlingMode::Disabled).unwrap();
    let rtk = ports::subscriber(&node, &names.rtk(receiver).unwrap()).unwrap();
    let hb =
        ports::subscriber(&node, &names.heartbeat(Role::RtkBridge, receiver).unwrap()).unwrap();
    Listener {
        _node: node,
        rtk,
        hb,
    }
}

/// Collects samples until `pred` holds for `n` of them (or panics after WAIT).
fn wait_samples(
    l: &Listener,
    n: usize,
    bridge: &mut Proc,
    pred: impl Fn(&RtkSample) -> bool,
) -> Vec<RtkSample> {
    let deadline = Instant::now() + WAIT;
    let mut got = Vec::new();
    while got.len() < n {
        assert!(bridge.alive(), "rtk-bridge died");
        assert!(
            Instant::now() < deadline,
            "only {} matching samples in {WAIT:?}",
            got.len()
        );
        while let Some(s) = l.rtk.receive().unwrap() {
            if pred(s.payload()) {
                got.push(*s.payload());
            }
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    got
}

fn near_origin(s: &RtkSample) -> bool {
    s.fix_quality == FixQuality::RtkFixed.code()
        && (s.lat_deg - 34.2611).abs() < 1e-6
        && (s.lon_deg - 108.9422).abs() < 1e-6
}

fn check_samples(v: &[RtkSample], tower: u8) {
    for w in v.windows(2) {
        assert!(w[1].seq > w[0].seq, "seq must increase");
        assert!(w[1].receiver_time_ms > w[0].receiver_time_ms);
        assert!(w[1].receive_mono_ns >= w[0].receive_mono_ns);
    }
    for s in v {
        assert_eq!(s.tower_id, tower);
        assert_eq!(s.time_base, ReceiverTimeBase::UtcTimeOfDayMs.code());
        assert_eq!(s.satellites, 24);
        assert_eq!(s.heading_valid, 1);
        assert!((s.heading_deg - 90.0).abs() < 0.01, "{}", s.heading_deg);
        assert!(s.receive_mono_ns > 0);
        // The emulator stamps the host's real UTC and the bridge runs the deployment
        // clock (host-utc): the epoch lands just before the receive, never after it by
        // more than the clock tolerance.
        assert_eq!(s.epoch_source, EpochSource::ReceiverUtc.code());
        assert!(s.publish_mono_ns >= s.receive_mono_ns);
        let lead_ns = s.epoch_mono_ns as i64 - s.receive_mono_ns as i64;
        assert!(
            (-1_000_000_000..=50_000_000).contains(&lead_ns),
            "epoch {} ms from the receive",
            lead_ns as f64 / 1e6
        );
    }
}

fn drain_heartbeats(l: &Listener) -> Vec<Heartbeat> {
    let mut v = Vec::new();
    while let Some(h) = l.hb.receive().unwrap() {
        v.push(*h.payload());
    }
    v
}

#[test]
fn pty_stream_with_wire_faults_and_emulator_restart() {
    fieldctl_ipc::mac::install_generated().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let link = dir.path().join("rtk-tower0");
    let link_s = link.to_str().unwrap().to_owned();
    // Every 4th epoch corrupted (checksum), every 6th preceded by noise, every 9th cut.
    let emu_args = [
        "--pty",
        "--pty-link",
        &link_s,
        "--messages",
        "gga,hdt,gst",
        "--rate-hz",
        "20",
        "--corrupt-every",
        "4",
        "--noise-every",
        "6",
        "--truncate-every",
        "9",
    ];
    let (emu, _) = emulator(&emu_args);
    let instance = unique_instance("pty");
    let l = listen(&instance, "tower0");
    let mut br = bridge(
        dir.path(),
        &instance,
        &format!(
            r#"
tower_id = 0
[gnss]
messages = ["gga", "hdt", "gst"]
[transport]
kind = "serial"
path = "{link_s}"
baud = 115200
[timing]
link_timeout_ms = 500
reopen_wall_ms = 50
"#
        ),
    );
    let first = wait_samples(&l, 15, &mut br, near_origin);
    check_samples(&first, 0);
    let hbs = drain_heartbeats(&l);
    assert!(!hbs.is_empty(), "heartbeats");
    assert!(hbs.iter().all(|h| h.role == Role::RtkBridge.code()));
    assert!(hbs.iter().any(|h| h.health & health::OK != 0));

    // The receiver disappears: the bridge stays up and reports a degraded link.
    emu.kill();
    let deadline = Instant::now() + WAIT;
    loop {
        assert!(br.alive(), "rtk-bridge died when the pty closed");
        let hbs = drain_heartbeats(&l);
        if hbs.iter().any(|h| h.health & health::DEGRADED != 0) {
            break;
        }
        assert!(Instant::now() < deadline, "no degraded heartbeat");
        std::thread::sleep(Duration::from_millis(20));
    }
    // The bridge has closed the dead pty, so a decoy pty likely takes its freed
    // /dev/pts number and the stale symlink names a live but silent device. The
    // bridge must still find the new receiver when the path is re-pointed.
    std::thread::sleep(Duration::from_millis(100));
    let _decoy = io_bridge::transport::PtyPair::open().unwrap();
    std::thread::sleep(Duration::from_millis(300));
    // It comes back on a new pty behind the same path: samples resume.
    let (_emu2, _) = emulator(&emu_args);
    let last_seq = first.last().unwrap().seq;
    let again = wait_samples(&l, 10, &mut br, |s| near_origin(s) && s.seq > last_seq);
    check_samples(&again, 0);

    let (st, log) = br.terminate();
    assert!(st.success(), "exit {st:?}\n{log}");
    assert!(
        log.contains("checksum"),
        "checksum errors are logged:\n{log}"
    );
    assert!(log.contains("receiver link lost"), "{log}");
    assert!(log.contains("rtk-bridge stopped"), "{log}");
}

#[test]
fn tcp_client_reconnects_after_emulator_restart_ubx() {
    fieldctl_ipc::mac::install_generated().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let (emu, line) = emulator(&[
        "--tcp-listen",
        "127.0.0.1:0",
        "--messages",
        "nav-pvt,nav-relposned",
        "--rate-hz",
        "20",
    ]);
    let addr = line.strip_prefix("tcp ").expect("tcp line").to_owned();
    let instance = unique_instance("tcpc");
    let l = listen(&instance, "tower2");
    let mut br = bridge(
        dir.path(),
        &instance,
        &format!(
            r#"
tower_id = 2
[gnss]
messages = ["nav-pvt", "nav-relposned"]
[transport]
kind = "tcp-client"
addr = "{addr}"
backoff_initial_ms = 20
backoff_max_ms = 200
[timing]
link_timeout_ms = 500
"#
        ),
    );
    let first = wait_samples(&l, 10, &mut br, near_origin);
    check_samples(&first, 2);
    emu.kill();
    std::thread::sleep(Duration::from_millis(300));
    assert!(br.alive());
    // Same port again (std listeners set SO_REUSEADDR).
    let (_emu2, _) = emulator(&[
        "--tcp-listen",
        &addr,
        "--messages",
        "nav-pvt,nav-relposned",
        "--rate-hz",
        "20",
    ]);
    let last_seq = first.last().unwrap().seq;
    let again = wait_samples(&l, 10, &mut br, |s| near_origin(s) && s.seq > last_seq);
    check_samples(&again, 2);
    let (st, log) = br.terminate();
    assert!(st.success(), "exit {st:?}\n{log}");
}

/// A TCP stream from a chosen loopback source address (std cannot bind before
/// connect).
fn connect_from(src: [u8; 4], dst: SocketAddr) -> std::io::Result<TcpStream> {
    let SocketAddr::V4(dst) = dst else {
        panic!("v4 only")
    };
    // SAFETY: plain socket calls on a descriptor we own; sockaddr_in is fully
    // initialised; the fd is handed to TcpStream exactly once.
    unsafe {
        let fd = libc::socket(libc::AF_INET, libc::SOCK_STREAM | libc::SOCK_CLOEXEC, 0);
        if fd < 0 {
            return Err(std::io::Error::last_os_error());
        }
        let stream = TcpStream::from_raw_fd(fd);
        let mut a: libc::sockaddr_in = std::mem::zeroed();
        a.sin_family = libc::AF_INET as libc::sa_family_t;
        a.sin_addr.s_addr = u32::from_ne_bytes(src);
        let len = std::mem::size_of::<libc::sockaddr_in>() as libc::socklen_t;
        if libc::bind(fd, (&a as *const libc::sockaddr_in).cast(), len) != 0 {
            return Err(std::io::Error::last_os_error());
        }
        a.sin_addr.s_addr = u32::from_ne_bytes(dst.ip().octets());
        a.sin_port = dst.port().to_be();
        if libc::connect(fd, (&a as *const libc::sockaddr_in).cast(), len) != 0 {
            return Err(std::io::Error::last_os_error());
        }
        Ok(stream)
    }
}

#[test]
fn tcp_server_drops_a_peer_not_on_the_allowlist() {
    fieldctl_ipc::mac::install_generated().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let port = {
        let l = TcpListener::bind("127.0.0.1:0").unwrap();
        l.local_addr().unwrap().port()
    };
    let addr: SocketAddr = format!("127.0.0.1:{port}").parse().unwrap();
    let instance = unique_instance("tcps");
    let l = listen(&instance, "tower1");
    let mut br = bridge(
        dir.path(),
        &instance,
        &format!(
            r#"
tower_id = 1
[gnss]
messages = ["gga", "uniheadinga"]
[transport]
kind = "tcp-server"
listen = "127.0.0.1:{port}"
allowed_peers = ["127.0.0.1"]
"#
        ),
    );
    // A rogue peer from 127.0.0.2 with a well-formed fix somewhere else.
    let deadline = Instant::now() + WAIT;
    let mut rogue = loop {
        match connect_from([127, 0, 0, 2], addr) {
            Ok(s) => break s,
            Err(e) => {
                assert!(Instant::now() < deadline, "bridge never listened: {e}");
                assert!(br.alive(), "rtk-bridge died");
                std::thread::sleep(Duration::from_millis(50));
            }
        }
    };
    let gga = b"$GNGGA,092725.00,4717.11399,N,00833.91590,E,4,08,1.01,499.6,M,48.0,M,,*44\r\n";
    rogue
        .set_read_timeout(Some(Duration::from_millis(200)))
        .unwrap();
    let closed_at = Instant::now() + WAIT;
    let mut closed = false;
    while Instant::now() < closed_at {
        if rogue.write_all(gga).is_err() {
            closed = true;
            break;
        }
        let mut b = [0u8; 16];
        match std::io::Read::read(&mut rogue, &mut b) {
            Ok(0) => {
                closed = true;
                break;
            }
            Err(e) if e.kind() == std::io::ErrorKind::ConnectionReset => {
                closed = true;
                break;
            }
            _ => {}
        }
    }
    assert!(closed, "the bridge kept a non-allowlisted peer");
    // The allowed emulator dials in from 127.0.0.1 and its fixes arrive.
    let (_emu, _) = emulator(&[
        "--tcp-connect",
        &addr.to_string(),
        "--messages",
        "gga,uniheadinga",
        "--rate-hz",
        "20",
    ]);
    let got = wait_samples(&l, 10, &mut br, |_| true);
    assert!(
        got.iter().all(near_origin),
        "a sample came from the rogue peer: {got:?}"
    );
    check_samples(&got, 1);
    let (st, log) = br.terminate();
    assert!(st.success(), "exit {st:?}\n{log}");
    assert!(log.contains("not on the allowlist"), "{log}");
    assert!(log.contains("127.0.0.2"), "{log}");
}

/// Unicore `$GNHPR` dialect over TCP with scripted quality changes and a silent
/// receiver: fixed -> float (heading not valid by default) -> silent (link lost,
/// heartbeat degraded) -> fixed again, all in one bridge run.
#[test]
fn quality_changes_and_silence_are_reported() {
    fieldctl_ipc::mac::install_generated().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let (_emu, line) = emulator(&[
        "--tcp-listen",
        "127.0.0.1:0",
        "--messages",
        "gga,hpr",
        "--rate-hz",
        "20",
        "--event",
        "1.5:quality=float",
        "--event",
        "1.5:heading=float",
        "--event",
        "3:silent=2",
        "--event",
        "3:quality=fixed",
        "--event",
        "3:heading=fixed",
    ]);
    let addr = line.strip_prefix("tcp ").expect("tcp line").to_owned();
    let instance = unique_instance("qual");
    let l = listen(&instance, "tower0");
    let mut br = bridge(
        dir.path(),
        &instance,
        &format!(
            r#"
tower_id = 0
[gnss]
messages = ["gga", "hpr"]
[transport]
kind = "tcp-client"
addr = "{addr}"
backoff_initial_ms = 20
backoff_max_ms = 200
[timing]
link_timeout_ms = 400
"#
        ),
    );
    let fixed = wait_samples(&l, 3, &mut br, near_origin);
    check_samples(&fixed, 0);
    let float = wait_samples(&l, 3, &mut br, |s| {
        s.fix_quality == FixQuality::RtkFloat.code()
    });
    for s in &float {
        assert_eq!(s.heading_valid, 0, "float heading is not valid by default");
        assert!((s.lat_deg - 34.2611).abs() < 1e-6);
    }
    let deadline = Instant::now() + WAIT;
    loop {
        assert!(br.alive(), "rtk-bridge died");
        if drain_heartbeats(&l)
            .iter()
            .any(|h| h.health & health::DEGRADED != 0)
        {
            break;
        }
        assert!(Instant::now() < deadline, "silence not reported");
        std::thread::sleep(Duration::from_millis(20));
    }
    let last = float.last().unwrap().seq;
    let back = wait_samples(&l, 3, &mut br, |s| near_origin(s) && s.seq > last);
    check_samples(&back, 0);
    let (st, log) = br.terminate();
    assert!(st.success(), "exit {st:?}\n{log}");
    assert!(log.contains("Silent"), "{log}");
}

// ------------------------------------------------------------ peers and plausibility

/// A "DTU" written by the test itself: real receiver bytes (GGA + HDT from the
/// library's emulator, correct checksums) stamped with the host's UTC now, sent over
/// a real TCP socket, so the test chooses every fix (an intruder 1 deg north, an
/// altitude of 1e20 m, a 100 km jump).
struct Dtu {
    s: TcpStream,
    emu: fieldctl_emulators::gnss::RtkEmulator,
}

const LAT0: f64 = 34.2611;
const LON0: f64 = 108.9422;

fn gnss_now() -> fieldctl_emulators::gnss::GnssTime {
    let unix_ms = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .expect("clock after 1970")
        .as_millis() as u64;
    // GPS epoch 1980-01-06 is 315964800 s after the Unix epoch; 18 leap seconds.
    let gps_ms = unix_ms - 315_964_800_000 + 18_000;
    fieldctl_emulators::gnss::GnssTime {
        gps_week: (gps_ms / 604_800_000) as u16,
        gps_tow_ms: (gps_ms % 604_800_000) as u32,
        leap_seconds: 18,
    }
}

impl Dtu {
    /// Dials the bridge from 127.0.0.1, retrying until it listens.
    fn dial(addr: SocketAddr, bridge: &mut Proc) -> Self {
        let deadline = Instant::now() + WAIT;
        let s = loop {
            match connect_from([127, 0, 0, 1], addr) {
                Ok(s) => break s,
                Err(e) => {
                    assert!(Instant::now() < deadline, "bridge never listened: {e}");
                    assert!(bridge.alive(), "rtk-bridge died");
                    std::thread::sleep(Duration::from_millis(50));
                }
            }
        };
        s.set_nodelay(true).unwrap();
        s.set_write_timeout(Some(Duration::from_millis(500)))
            .unwrap();
        use fieldctl_emulators::gnss::{EmulatorConfig, RtkEmulator};
        use io_bridge::gnss::epoch::kinds;
        let emu = RtkEmulator::new(EmulatorConfig {
            outputs: kinds::GGA | kinds::HDT,
            ..EmulatorConfig::default()
        });
        Self { s, emu }
    }
    fn local(&self) -> SocketAddr {
        self.s.local_addr().unwrap()
    }
    /// One epoch at the given pose, time = now. Err once the bridge closed it.
    fn send(&mut self, lat: f64, lon: f64, height: f64) -> std::io::Result<()> {
        let truth = fieldctl_emulators::gnss::Truth {
            lat_deg: lat,
            lon_deg: lon,
            height_m: height,
            heading_deg: 90.0,
            pitch_deg: 0.0,
            vel_n_mps: 0.0,
            vel_e_mps: 0.0,
            vel_d_mps: 0.0,
        };
        let mut buf = [0u8; fieldctl_emulators::gnss::MAX_EPOCH_BYTES];
        let n = self
            .emu
            .epoch(&truth, gnss_now(), &mut buf)
            .expect("encodable epoch");
        self.s.write_all(&buf[..n])
    }
    /// Whether the bridge has closed this connection (EOF or reset on read).
    fn closed_by_peer(&mut self) -> bool {
        self.s
            .set_read_timeout(Some(Duration::from_millis(50)))
            .unwrap();
        let mut b = [0u8; 16];
        match std::io::Read::read(&mut self.s, &mut b) {
            Ok(0) => true,
            Ok(_) => false,
            Err(e) => !matches!(
                e.kind(),
                std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
            ),
        }
    }
}

fn free_port() -> u16 {
    let l = TcpListener::bind("127.0.0.1:0").unwrap();
    l.local_addr().unwrap().port()
}

fn server_bridge(dir: &Path, instance: &str, port: u16, extra: &str) -> Proc {
    bridge(
        dir,
        instance,
        &format!(
            r#"
tower_id = 1
[gnss]
messages = ["gga", "hdt"]
[transport]
kind = "tcp-server"
listen = "127.0.0.1:{port}"
allowed_peers = ["127.0.0.1"]
takeover_after_ms = 1000
{extra}
"#
        ),
    )
}

/// Drains published samples.
fn drain_samples(l: &Listener) -> Vec<RtkSample> {
    let mut v = Vec::new();
    while let Some(s) = l.rtk.receive().unwrap() {
        v.push(*s.payload());
    }
    v
}

/// Streams `dtu` at 20 Hz for `d`, collecting samples and heartbeats meanwhile.
fn stream_for(
    dtu: &mut Dtu,
    pose: (f64, f64, f64),
    d: Duration,
    l: &Listener,
    br: &mut Proc,
    samples: &mut Vec<RtkSample>,
    hbs: &mut Vec<Heartbeat>,
) {
    let end = Instant::now() + d;
    while Instant::now() < end {
        assert!(br.alive(), "rtk-bridge died");
        dtu.send(pose.0, pose.1, pose.2)
            .expect("the bridge keeps this peer");
        std::thread::sleep(Duration::from_millis(50));
        samples.extend(drain_samples(l));
        hbs.extend(drain_heartbeats(l));
    }
}

#[test]
fn tcp_server_refuses_a_second_allowed_connection_while_the_first_streams() {
    fieldctl_ipc::mac::install_generated().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let addr: SocketAddr = format!("127.0.0.1:{port}").parse().unwrap();
    let instance = unique_instance("peer");
    let l = listen(&instance, "tower1");
    let mut br = server_bridge(dir.path(), &instance, port, "");
    let mut first = Dtu::dial(addr, &mut br);
    let (mut samples, mut hbs) = (Vec::new(), Vec::new());
    let origin = (LAT0, LON0, 400.0);
    let deadline = Instant::now() + WAIT;
    while samples.iter().filter(|s| near_origin(s)).count() < 10 {
        assert!(
            Instant::now() < deadline,
            "first peer's fixes never published"
        );
        stream_for(
            &mut first,
            origin,
            Duration::from_millis(100),
            &l,
            &mut br,
            &mut samples,
            &mut hbs,
        );
    }
    let before = samples.last().unwrap().seq;
    // The intruder: same allowed address, its own socket, 20 epochs 1 deg further
    // north, interleaved with the first peer's.
    let mut intruder = Dtu::dial(addr, &mut br);
    let intruder_addr = intruder.local();
    let mut intruder_sent = 0;
    for _ in 0..20 {
        if intruder.send(LAT0 + 1.0, LON0, 400.0).is_ok() {
            intruder_sent += 1;
        }
        stream_for(
            &mut first,
            origin,
            Duration::from_millis(50),
            &l,
            &mut br,
            &mut samples,
            &mut hbs,
        );
    }
    stream_for(
        &mut first,
        origin,
        Duration::from_millis(500),
        &l,
        &mut br,
        &mut samples,
        &mut hbs,
    );
    assert!(
        intruder.closed_by_peer(),
        "the bridge kept the second connection"
    );
    let after: Vec<_> = samples.iter().filter(|s| s.seq > before).collect();
    assert!(
        after.iter().filter(|s| near_origin(s)).count() >= 10,
        "the first peer's fixes stopped being published: {} after the intruder",
        after.len()
    );
    assert!(
        samples
            .iter()
            .all(|s| (s.lat_deg - LAT0).abs() < 0.01 || s.lat_deg.is_nan()),
        "an intruder fix was published ({intruder_sent} sent)"
    );
    check_samples(&samples, 1);
    assert!(
        hbs.iter().all(|h| h.health & health::PEER_TAKEOVER == 0),
        "no takeover happened"
    );
    let first_addr = first.local();
    let (st, log) = br.terminate();
    assert!(st.success(), "exit {st:?}\n{log}");
    assert!(log.contains("new connection refused"), "{log}");
    assert!(
        log.contains(&first_addr.to_string()),
        "current peer named:\n{log}"
    );
    assert!(
        log.contains(&intruder_addr.to_string()),
        "new peer named:\n{log}"
    );
    assert!(log.contains("peer_busy_refusals=1"), "counted:\n{log}");
    assert!(!log.contains("takeover,"), "{log}");
}

#[test]
fn tcp_server_newcomer_takes_over_after_the_peer_is_silent_and_heartbeat_says_so() {
    fieldctl_ipc::mac::install_generated().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let addr: SocketAddr = format!("127.0.0.1:{port}").parse().unwrap();
    let instance = unique_instance("takeover");
    let l = listen(&instance, "tower1");
    let mut br = server_bridge(dir.path(), &instance, port, "");
    let mut first = Dtu::dial(addr, &mut br);
    let (mut samples, mut hbs) = (Vec::new(), Vec::new());
    let deadline = Instant::now() + WAIT;
    while samples.iter().filter(|s| near_origin(s)).count() < 5 {
        assert!(
            Instant::now() < deadline,
            "first peer's fixes never published"
        );
        stream_for(
            &mut first,
            (LAT0, LON0, 400.0),
            Duration::from_millis(100),
            &l,
            &mut br,
            &mut samples,
            &mut hbs,
        );
    }
    assert!(hbs.iter().all(|h| h.health & health::PEER_TAKEOVER == 0));
    // The first DTU goes silent with its socket left open (a radio drop), past
    // takeover_after_ms = 1000; then the re-dial comes, 1 m east of the first fix.
    std::thread::sleep(Duration::from_millis(1300));
    let first_addr = first.local();
    let mut second = Dtu::dial(addr, &mut br);
    let second_addr = second.local();
    let lon2 = LON0 + 1.0 / 92_000.0;
    let from_second = |s: &RtkSample| (s.lon_deg - lon2).abs() < 1e-7;
    let (mut got, mut hbs2) = (Vec::new(), Vec::new());
    let deadline = Instant::now() + WAIT;
    while got.iter().filter(|s| from_second(s)).count() < 5
        || !hbs2
            .iter()
            .any(|h: &Heartbeat| h.health & health::PEER_TAKEOVER != 0)
    {
        assert!(
            Instant::now() < deadline,
            "no takeover seen: {} samples",
            got.len()
        );
        stream_for(
            &mut second,
            (LAT0, lon2, 400.0),
            Duration::from_millis(100),
            &l,
            &mut br,
            &mut got,
            &mut hbs2,
        );
    }
    let tk = hbs2
        .iter()
        .find(|h| h.health & health::PEER_TAKEOVER != 0)
        .unwrap();
    assert!(
        tk.health & health::OK != 0,
        "a takeover is reported, the link works"
    );
    assert!(first.closed_by_peer(), "the old socket is closed");
    let (st, log) = br.terminate();
    assert!(st.success(), "exit {st:?}\n{log}");
    assert!(log.contains("peer takeover"), "{log}");
    assert!(log.contains(&format!("old={first_addr}")), "{log}");
    assert!(log.contains(&format!("new={second_addr}")), "{log}");
    assert!(log.contains("peer_takeovers=1"), "{log}");
}

#[test]
fn implausible_fixes_are_not_published_and_are_counted_and_flagged() {
    fieldctl_ipc::mac::install_generated().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let addr: SocketAddr = format!("127.0.0.1:{port}").parse().unwrap();
    let instance = unique_instance("plaus");
    let l = listen(&instance, "tower1");
    let mut br = server_bridge(dir.path(), &instance, port, "");
    let mut dtu = Dtu::dial(addr, &mut br);
    let origin = (LAT0, LON0, 400.0);
    let (mut samples, mut hbs) = (Vec::new(), Vec::new());
    let deadline = Instant::now() + WAIT;
    while samples.iter().filter(|s| near_origin(s)).count() < 10 {
        assert!(Instant::now() < deadline, "fixes never published");
        stream_for(
            &mut dtu,
            origin,
            Duration::from_millis(100),
            &l,
            &mut br,
            &mut samples,
            &mut hbs,
        );
    }
    assert!(
        hbs.iter()
            .all(|h| h.health & health::IMPLAUSIBLE_INPUT == 0)
    );
    // One fix at 1e20 m with fix 4, one 100 km north (0.9 deg) with fix 4.
    dtu.send(LAT0, LON0, 1e20).unwrap();
    std::thread::sleep(Duration::from_millis(50));
    dtu.send(LAT0 + 0.9, LON0, 400.0).unwrap();
    std::thread::sleep(Duration::from_millis(50));
    // A receiver that stays "teleported" for 1.5 s: nothing of it is published, so
    // the input goes stale for the kernel and the supervisor (440 ms).
    let before = samples.len();
    stream_for(
        &mut dtu,
        (LAT0 + 0.9, LON0, 400.0),
        Duration::from_millis(1500),
        &l,
        &mut br,
        &mut samples,
        &mut hbs,
    );
    let during = samples.len() - before;
    // The normal stream resumes publishing.
    let deadline = Instant::now() + WAIT;
    let mut resumed = 0;
    while resumed < 10 {
        assert!(Instant::now() < deadline, "publishing never resumed");
        let n = samples.len();
        stream_for(
            &mut dtu,
            origin,
            Duration::from_millis(100),
            &l,
            &mut br,
            &mut samples,
            &mut hbs,
        );
        resumed += samples[n..].iter().filter(|s| near_origin(s)).count();
    }
    // Wait for the heartbeat to clear.
    std::thread::sleep(Duration::from_millis(1200));
    stream_for(
        &mut dtu,
        origin,
        Duration::from_millis(300),
        &l,
        &mut br,
        &mut samples,
        &mut hbs,
    );
    for s in &samples {
        assert!(
            s.height_m.abs() < 1e4 || s.height_m.is_nan(),
            "published height {}",
            s.height_m
        );
        assert!(
            (s.lat_deg - LAT0).abs() < 1e-6,
            "published lat {}",
            s.lat_deg
        );
    }
    assert!(during <= 2, "{during} samples published while teleported");
    check_samples(&samples, 1);
    let flagged: Vec<_> = hbs
        .iter()
        .filter(|h| h.health & health::IMPLAUSIBLE_INPUT != 0)
        .collect();
    assert!(
        !flagged.is_empty(),
        "heartbeat never said IMPLAUSIBLE_INPUT"
    );
    assert!(
        flagged
            .iter()
            .all(|h| h.health & health::DEGRADED != 0 && h.health & health::OK == 0)
    );
    let last = hbs.last().unwrap();
    assert_eq!(
        last.health & health::IMPLAUSIBLE_INPUT,
        0,
        "flag clears: {:#x}",
        last.health
    );
    let (st, log) = br.terminate();
    assert!(st.success(), "exit {st:?}\n{log}");
    assert!(log.contains("implausible solution refused"), "{log}");
    assert!(log.contains("solutions plausible again"), "{log}");
    // One refusal of the height, 1 + ~30 of the jump; logged once per change of verdict.
    let refused_lines = log.matches("implausible solution").count();
    assert!(refused_lines <= 3, "{refused_lines} refusal lines:\n{log}");
    let total: u64 = log
        .lines()
        .find(|l| l.contains("rtk-bridge stopped"))
        .and_then(|l| l.split("implausible=").nth(1))
        .and_then(|t| t.split_whitespace().next())
        .and_then(|n| n.parse().ok())
        .expect("exit line counts refusals");
    assert!(total >= 20, "counted {total}:\n{log}");
    assert!(log.contains("reanchors=0"), "{log}");
}

/// A UBX NAV-PVT for `now` (iTOW of the GPS time now) whose UTC fields stay at
/// 12:00:00 whatever the time: pyubx2-made streams do this with validTime set.
fn pvt_frame(now: fieldctl_emulators::gnss::GnssTime) -> Vec<u8> {
    use fieldctl_codecs::gnss::ubx::{CarrSoln, NavPvt, encode_frame};
    let mut p = NavPvt {
        itow_ms: now.gps_tow_ms,
        year: 2026,
        month: 12,
        day: 18,
        hour: 12,
        min: 0,
        sec: 0,
        valid: 0x07,
        fix_type: 3,
        num_sv: 24,
        lat_1e7_deg: (LAT0 * 1e7).round() as i32,
        lon_1e7_deg: (LON0 * 1e7).round() as i32,
        height_mm: 400_000,
        hmsl_mm: 400_000,
        h_acc_mm: 14,
        v_acc_mm: 20,
        p_dop_0_01: 90,
        ..NavPvt::default()
    };
    p.set_solution(true, true, CarrSoln::Fixed);
    let mut out = vec![0u8; 128];
    let n = encode_frame(0x01, 0x07, &p.encode_payload(), &mut out).unwrap();
    out.truncate(n);
    out
}

#[test]
fn ubx_epochs_match_by_itow_and_drops_show_in_the_heartbeat() {
    fieldctl_ipc::mac::install_generated().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let addr: SocketAddr = format!("127.0.0.1:{port}").parse().unwrap();
    let instance = unique_instance("itow");
    let l = listen(&instance, "tower1");
    let mut br = bridge(
        dir.path(),
        &instance,
        &format!(
            r#"
tower_id = 1
[gnss]
messages = ["nav-pvt"]
[transport]
kind = "tcp-server"
listen = "127.0.0.1:{port}"
allowed_peers = ["127.0.0.1"]
"#
        ),
    );
    let mut dtu = Dtu::dial(addr, &mut br);
    let (mut samples, mut hbs) = (Vec::new(), Vec::new());
    // 60 epochs at 20 Hz, UTC fields standing still: one sample per iTOW
    let mut sent = 0;
    for _ in 0..60 {
        assert!(br.alive(), "rtk-bridge died");
        dtu.s.write_all(&pvt_frame(gnss_now())).unwrap();
        sent += 1;
        std::thread::sleep(Duration::from_millis(50));
        samples.extend(drain_samples(&l));
        hbs.extend(drain_heartbeats(&l));
    }
    std::thread::sleep(Duration::from_millis(200));
    samples.extend(drain_samples(&l));
    hbs.extend(drain_heartbeats(&l));
    let published = samples.iter().filter(|s| near_origin(s)).count();
    assert!(
        published * 10 >= sent * 9,
        "{published} of {sent} epochs published"
    );
    assert!(
        hbs.iter().all(|h| h.health & health::DROPPING_INPUT == 0),
        "an in-order stream is not dropping"
    );
    // Now every epoch is sent twice: half the messages are late for an epoch already
    // published. The heartbeat says so (and DEGRADED), and the log says it once.
    let mut flagged = None;
    let deadline = Instant::now() + Duration::from_secs(5);
    while flagged.is_none() && Instant::now() < deadline {
        let f = pvt_frame(gnss_now());
        dtu.s.write_all(&f).unwrap();
        std::thread::sleep(Duration::from_millis(5));
        dtu.s.write_all(&f).unwrap();
        std::thread::sleep(Duration::from_millis(45));
        flagged = drain_heartbeats(&l)
            .into_iter()
            .find(|h| h.health & health::DROPPING_INPUT != 0);
    }
    let h = flagged.expect("heartbeat never said DROPPING_INPUT");
    assert!(h.health & health::DEGRADED != 0 && h.health & health::OK == 0);
    // half delivered is below the default health.min_delivery_pct (80 %): the input
    // is stale for the safety chain
    let stale = Instant::now() + Duration::from_secs(3);
    let mut said_stale = h.health & health::STALE_INPUT != 0;
    while !said_stale && Instant::now() < stale {
        let f = pvt_frame(gnss_now());
        dtu.s.write_all(&f).unwrap();
        std::thread::sleep(Duration::from_millis(5));
        dtu.s.write_all(&f).unwrap();
        std::thread::sleep(Duration::from_millis(45));
        said_stale = drain_heartbeats(&l)
            .iter()
            .any(|h| h.health & health::STALE_INPUT != 0);
    }
    assert!(
        said_stale,
        "heartbeat never said STALE_INPUT at 50 % delivered"
    );
    let (st, log) = br.terminate();
    assert!(st.success(), "exit {st:?}\n{log}");
    assert_eq!(
        log.matches("dropping receiver messages").count(),
        1,
        "one throttled warning\n{log}"
    );
}

/// A pty bridge (host-utc clock) for `gga,hdt` at 10 Hz from `rtk-emulator` run with
/// `events`; returns both and the emulator's start on CLOCK_MONOTONIC (ns).
fn clock_rig(tag: &str, events: &[&str]) -> (tempfile::TempDir, Proc, Proc, Listener, u64) {
    let dir = tempfile::tempdir().unwrap();
    let link = dir.path().join("rtk-tower0");
    let link_s = link.to_str().unwrap().to_owned();
    let mut args = vec![
        "--pty",
        "--pty-link",
        &link_s,
        "--messages",
        "gga,hdt",
        "--rate-hz",
        "10",
    ];
    for e in events {
        args.extend(["--event", e]);
    }
    let (emu, _) = emulator(&args);
    let start = fieldctl_ipc::time::monotonic_ns();
    let instance = unique_instance(tag);
    let l = listen(&instance, "tower0");
    let br = bridge(
        dir.path(),
        &instance,
        &format!(
            r#"
tower_id = 0
[gnss]
messages = ["gga", "hdt"]
[transport]
kind = "serial"
path = "{link_s}"
baud = 115200
[timing]
reopen_wall_ms = 50
"#
        ),
    );
    (dir, emu, br, l, start)
}

/// Samples and heartbeats until `until_ns` (CLOCK_MONOTONIC).
fn collect_until(
    l: &Listener,
    br: &mut Proc,
    until_ns: u64,
    samples: &mut Vec<RtkSample>,
    hbs: &mut Vec<Heartbeat>,
) {
    while fieldctl_ipc::time::monotonic_ns() < until_ns {
        assert!(br.alive(), "rtk-bridge died");
        while let Some(s) = l.rtk.receive().unwrap() {
            samples.push(*s.payload());
        }
        hbs.extend(drain_heartbeats(l));
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn exit_count(log: &str, key: &str) -> u64 {
    log.lines()
        .find(|l| l.contains("rtk-bridge stopped"))
        .and_then(|l| l.split(&format!("{key}=")).nth(1))
        .and_then(|t| t.split_whitespace().next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("exit line has no {key}:\n{log}"))
}

const S: u64 = 1_000_000_000;

#[test]
fn a_receiver_clock_ahead_of_the_host_is_refused_counted_and_flagged() {
    // Right until 8 s, then 150 ms ahead, then 550 ms ahead, right again from 14 s.
    let (_dir, _emu, mut br, l, t0) =
        clock_rig("ahead", &["8:clock=150", "11:clock=550", "14:clock=0"]);
    let first = wait_samples(&l, 10, &mut br, near_origin);
    assert!(
        first[0].receive_mono_ns < t0 + 7 * S,
        "the bridge published only {:.1} s after the emulator started",
        (first[0].receive_mono_ns - t0) as f64 / 1e9
    );
    let (mut samples, mut hbs) = (first, Vec::new());
    collect_until(&l, &mut br, t0 + 19 * S, &mut samples, &mut hbs);
    // Every published sample is fresh and correctly placed (epoch at most the
    // clock tolerance after its receipt)...
    check_samples(&samples, 0);
    // ...so none of the receiver's ahead epochs was published: nothing in 8..14 s.
    let ahead = samples
        .iter()
        .filter(|s| (t0 + 17 * S / 2..t0 + 27 * S / 2).contains(&s.receive_mono_ns))
        .count();
    assert_eq!(
        ahead, 0,
        "{ahead} samples published while the clock was ahead"
    );
    let after = samples
        .iter()
        .filter(|s| s.receive_mono_ns > t0 + 15 * S)
        .count();
    assert!(after >= 20, "publishing resumed with only {after} samples");
    // Flagged: a persistent lead says CLOCK_AHEAD with IMPLAUSIBLE_INPUT | DEGRADED.
    let flagged: Vec<_> = hbs
        .iter()
        .filter(|h| h.health & health::CLOCK_AHEAD != 0)
        .collect();
    assert!(!flagged.is_empty(), "heartbeat never said CLOCK_AHEAD");
    assert!(
        flagged
            .iter()
            .all(|h| h.health & health::IMPLAUSIBLE_INPUT != 0
                && h.health & health::DEGRADED != 0
                && h.health & health::OK == 0)
    );
    let last = hbs.last().unwrap();
    assert_eq!(
        last.health & (health::CLOCK_AHEAD | health::IMPLAUSIBLE_INPUT),
        0,
        "flags clear once the clock is right: {:#x}",
        last.health
    );
    let (st, log) = br.terminate();
    assert!(st.success(), "exit {st:?}\n{log}");
    // 6 s at 10 Hz refused for the lead, and counted.
    let refused = exit_count(&log, "clock_ahead_refused");
    assert!((50..=62).contains(&refused), "counted {refused}:\n{log}");
    assert!(log.contains("solution refused, not published"), "{log}");
    assert!(log.contains("no longer ahead of the host clock"), "{log}");
}

#[test]
fn a_glitched_epoch_of_plus_1_h_or_minus_13_h_never_deafens_the_bridge() {
    let (_dir, _emu, mut br, l, t0) =
        clock_rig("glitch", &["8:glitch=3600000", "10:glitch=-46800000"]);
    let first = wait_samples(&l, 10, &mut br, near_origin);
    assert!(
        first[0].receive_mono_ns < t0 + 7 * S,
        "the bridge published only {:.1} s after the emulator started",
        (first[0].receive_mono_ns - t0) as f64 / 1e9
    );
    let (mut samples, mut hbs) = (first, Vec::new());
    collect_until(&l, &mut br, t0 + 13 * S, &mut samples, &mut hbs);
    check_samples(&samples, 0);
    // The epoch after each glitch is published: consecutive samples are at most two
    // receiver periods apart in receiver time (the glitched one missing).
    let mut skipped = 0;
    for w in samples.windows(2) {
        let dt = w[1].receiver_time_ms - w[0].receiver_time_ms;
        assert!(dt <= 200, "{dt} ms of receiver time without a sample");
        skipped += usize::from(dt > 100);
    }
    assert_eq!(skipped, 2, "exactly the two glitched epochs are missing");
    let late = samples
        .iter()
        .filter(|s| s.receive_mono_ns > t0 + 21 * S / 2)
        .count();
    assert!(late >= 15, "only {late} samples after the second glitch");
    // One glitch is not a persistent clock fault.
    assert!(hbs.iter().all(|h| h.health & health::CLOCK_AHEAD == 0));
    let (st, log) = br.terminate();
    assert!(st.success(), "exit {st:?}\n{log}");
    assert_eq!(exit_count(&log, "clock_ahead_refused"), 2, "{log}");
}
