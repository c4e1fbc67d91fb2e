//! SIGTERM reaches `rtk-bridge` in every state (issue 14: one bridge, UBX over a TCP
//! client link whose peer had just closed, ignored SIGTERM for an hour). A real
//! `rtk-bridge` process against real TCP peers (this test's own sockets, or
//! `rtk-emulator`), each state several times; every run must exit with status 0
//! within [`BOUND`] of the signal.
//!
//! Several runs also send SIGCONT right after SIGTERM, as `timeout(1)` does: with
//! iceoryx2's signal flag (one global, overwritten by the next signal and swapped out
//! when read) that SIGTERM is lost and the run fails the bound; with the latch of
//! `fieldctl_app::signals` it is not.
//!
//! The states: `starting-early` (SIGTERM 0-30 ms after spawn: the handler is installed
//! first thing in `main`, a signal before that ends the process by its default action,
//! the one documented exception to status 0), `starting` (connected, no byte yet),
//! `running` (UBX flowing), `link-down` (the peer just closed), `link-refused` +
//! `backoff` (connects refused, SIGTERM between two attempts), `reconnecting` (SIGTERM
//! during a connect attempt that hangs: a listener whose accept queue is full).

use fieldctl_ipc::mac::CommandExt as _;
use std::io::{BufRead, BufReader};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::os::unix::process::ExitStatusExt as _;
use std::path::Path;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, channel};
use std::time::{Duration, Instant};

// Two packages' binaries (io-bridge's rtk-bridge, fieldctl-emulators' rtk-emulator),
// so they are found (and built if stale) by the workspace helper, not `CARGO_BIN_EXE_`.
fn bridge_bin() -> std::path::PathBuf {
    fieldctl_tests::workspace_bin("rtk-bridge")
}
fn emulator_bin() -> std::path::PathBuf {
    fieldctl_tests::workspace_bin("rtk-emulator")
}
/// How long after SIGTERM the bridge must be gone.
const BOUND: Duration = Duration::from_secs(2);
/// How long a state may take to be reached (loaded 2-core CI).
const SETUP: Duration = Duration::from_secs(30);
const RUNS: usize = 5;

fn unique_instance(tag: &str) -> String {
    static N: AtomicU32 = AtomicU32::new(0);
    format!(
        "rtks-{tag}-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    )
}

/// The bridge, with its stderr lines on a channel.
struct Bridge {
    child: Child,
    lines: Receiver<String>,
    seen: Vec<String>,
}

impl Drop for Bridge {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Bridge {
    fn spawn(dir: &Path, addr: &str, extra: &str) -> Self {
        let path = dir.join("rtk-bridge.toml");
        std::fs::write(
            &path,
            format!(
                r#"
tower_id = 2
[gnss]
messages = ["nav-pvt", "nav-relposned"]
[transport]
kind = "tcp-client"
addr = "{addr}"
{extra}
[timing]
link_timeout_ms = 500
"#
            ),
        )
        .unwrap();
        let mut child = Command::new(bridge_bin())
            .with_run_key(fieldctl_ipc::mac::install_generated().unwrap())
            .arg("--config")
            .arg(&path)
            .args(["--instance", &unique_instance("b")])
            // `tcp connect failed` is a debug line
            .env("RUST_LOG", "info,io_bridge::transport=debug")
            .env("NO_COLOR", "1")
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn rtk-bridge");
        let err = child.stderr.take().unwrap();
        let (tx, lines) = channel();
        std::thread::spawn(move || {
            for l in BufReader::new(err).lines().map_while(Result::ok) {
                if tx.send(l).is_err() {
                    break;
                }
            }
        });
        Self {
            child,
            lines,
            seen: Vec::new(),
        }
    }

    /// Waits for a stderr line containing `needle`.
    fn wait_line(&mut self, needle: &str) {
        let deadline = Instant::now() + SETUP;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.lines.recv_timeout(left) {
                Ok(l) => {
                    let hit = l.contains(needle);
                    self.seen.push(l);
                    if hit {
                        return;
                    }
                }
                Err(RecvTimeoutError::Timeout) => {
                    panic!("no {needle:?} in {SETUP:?}; log:\n{}", self.seen.join("\n"))
                }
                Err(RecvTimeoutError::Disconnected) => panic!(
                    "rtk-bridge ended before {needle:?}: {:?}; log:\n{}",
                    self.child.try_wait(),
                    self.seen.join("\n")
                ),
            }
        }
    }

    /// Sends SIGTERM (and SIGCONT right after it when `cont`, as `timeout(1)` does) and
    /// returns the exit status and how long the exit took, or panics after `BOUND`
    /// (plus a margin, to report the time).
    fn terminate(&mut self, cont: bool) -> (ExitStatus, Duration) {
        let pid = self.child.id() as libc::pid_t;
        let t0 = Instant::now();
        // SAFETY: kill(2) on our own child's pid.
        unsafe {
            libc::kill(pid, libc::SIGTERM);
            if cont {
                libc::kill(pid, libc::SIGCONT);
            }
        }
        loop {
            if let Some(st) = self.child.try_wait().unwrap() {
                let took = t0.elapsed();
                while let Ok(l) = self.lines.recv_timeout(Duration::from_millis(200)) {
                    self.seen.push(l);
                }
                return (st, took);
            }
            if t0.elapsed() > BOUND * 3 {
                while let Ok(l) = self.lines.try_recv() {
                    self.seen.push(l);
                }
                panic!(
                    "rtk-bridge still running {:?} after SIGTERM (cont = {cont}); log:\n{}",
                    t0.elapsed(),
                    self.seen.join("\n")
                );
            }
            std::thread::sleep(Duration::from_millis(2));
        }
    }

    fn drain(&mut self) {
        while let Ok(l) = self.lines.try_recv() {
            self.seen.push(l);
        }
    }

    fn log(&self) -> String {
        self.seen.join("\n")
    }
}

/// One state's figures, printed at the end of its test (`--nocapture` shows them).
#[derive(Default)]
struct Tally {
    runs: usize,
    /// Runs ended by SIGTERM's default action (only allowed for `starting-early`).
    killed: usize,
    max: Duration,
}

impl Tally {
    fn note(&mut self, state: &str, b: &Bridge, st: ExitStatus, took: Duration) {
        self.note_with(state, b, st, took, false)
    }
    fn note_with(&mut self, state: &str, b: &Bridge, st: ExitStatus, took: Duration, early: bool) {
        let killed_early = early && st.signal() == Some(libc::SIGTERM);
        assert!(
            st.success() || killed_early,
            "{state}: exit {st:?} after SIGTERM; log:\n{}",
            b.log()
        );
        assert!(
            took <= BOUND,
            "{state}: exit took {took:?} (bound {BOUND:?}); log:\n{}",
            b.log()
        );
        self.runs += 1;
        self.killed += usize::from(killed_early);
        self.max = self.max.max(took);
    }
    fn report(&self, state: &str) {
        eprintln!(
            "sigterm {state}: {} runs, {} exit 0, {} ended by SIGTERM's default action \
             (before the handler was installed), max exit time {:.1} ms",
            self.runs,
            self.runs - self.killed,
            self.killed,
            self.max.as_secs_f64() * 1e3
        );
    }
}

/// An address nothing listens on (connects are refused).
fn refused_addr() -> SocketAddr {
    let l = TcpListener::bind("127.0.0.1:0").unwrap();
    l.local_addr().unwrap()
}

#[test]
fn sigterm_while_starting() {
    fieldctl_ipc::mac::install_generated().unwrap();
    let dir = tempfile::tempdir().unwrap();
    // early: at any point of start-up
    let mut early = Tally::default();
    for (i, delay_ms) in [0u64, 1, 3, 10, 30, 60].into_iter().enumerate() {
        let peer = TcpListener::bind("127.0.0.1:0").unwrap();
        let mut b = Bridge::spawn(dir.path(), &peer.local_addr().unwrap().to_string(), "");
        std::thread::sleep(Duration::from_millis(delay_ms));
        let (st, took) = b.terminate(i % 2 == 1);
        early.note_with("starting-early", &b, st, took, true);
    }
    early.report("starting-early (0-60 ms after spawn)");
    // started, connected, nothing received yet (before the first sample)
    let mut t = Tally::default();
    for i in 0..RUNS {
        let peer = TcpListener::bind("127.0.0.1:0").unwrap();
        let mut b = Bridge::spawn(dir.path(), &peer.local_addr().unwrap().to_string(), "");
        b.wait_line("rtk-bridge starting");
        let (_conn, _) = peer.accept().unwrap();
        b.wait_line("tcp client connected");
        let (st, took) = b.terminate(i % 2 == 1);
        t.note("starting", &b, st, took);
        assert!(b.log().contains("rtk-bridge stopped"), "{}", b.log());
    }
    t.report("starting (connected, no sample yet)");
}

fn emulator() -> (Child, String) {
    let mut c = Command::new(emulator_bin())
        .with_run_key(fieldctl_ipc::mac::install_generated().unwrap())
        .args([
            "--tcp-listen",
            "127.0.0.1:0",
            "--messages",
            "nav-pvt,nav-relposned",
            "--rate-hz",
            "20",
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("spawn rtk-emulator");
    let mut line = String::new();
    BufReader::new(c.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let addr = line
        .trim()
        .strip_prefix("tcp ")
        .expect("tcp line")
        .to_owned();
    (c, addr)
}

#[test]
fn sigterm_while_running_and_after_the_peer_closed() {
    fieldctl_ipc::mac::install_generated().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let mut running = Tally::default();
    let mut down = Tally::default();
    for i in 0..RUNS {
        // running: UBX flowing
        let (mut emu, addr) = emulator();
        let mut b = Bridge::spawn(dir.path(), &addr, "backoff_initial_ms = 20");
        b.wait_line("receiver data flowing");
        let (st, took) = b.terminate(i % 2 == 0);
        running.note("running", &b, st, took);
        drop(b);
        // link down: UBX flowing, then the peer closes (the issue's case), SIGTERM
        // right after the bridge saw it
        let mut b = Bridge::spawn(dir.path(), &addr, "backoff_initial_ms = 20");
        b.wait_line("receiver data flowing");
        // the emulator takes the same latch: SIGTERM ends it with status 0
        let t0 = Instant::now();
        // SAFETY: kill(2) on our own child's pid.
        unsafe { libc::kill(emu.id() as libc::pid_t, libc::SIGTERM) };
        let st = emu.wait().unwrap();
        assert!(st.success(), "rtk-emulator after SIGTERM: {st:?}");
        assert!(
            t0.elapsed() <= BOUND,
            "rtk-emulator took {:?}",
            t0.elapsed()
        );
        b.wait_line("tcp client lost its peer");
        let (st, took) = b.terminate(i % 2 == 0);
        down.note("link-down", &b, st, took);
    }
    // link down without a byte: our own peer accepts and closes at once
    for i in 0..RUNS {
        let peer = TcpListener::bind("127.0.0.1:0").unwrap();
        let mut b = Bridge::spawn(
            dir.path(),
            &peer.local_addr().unwrap().to_string(),
            "backoff_initial_ms = 20\nbackoff_max_ms = 50",
        );
        drop(peer.accept().unwrap());
        b.wait_line("tcp client lost its peer");
        let (st, took) = b.terminate(i % 2 == 1);
        down.note("link-down", &b, st, took);
    }
    running.report("running (UBX flowing)");
    down.report("link-down (peer closed)");
}

#[test]
fn sigterm_while_refused_and_in_backoff() {
    fieldctl_ipc::mac::install_generated().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let mut refused = Tally::default();
    let mut backoff = Tally::default();
    for i in 0..RUNS {
        // refused, retried quickly: SIGTERM lands anywhere in the retry cycle
        let addr = refused_addr().to_string();
        let mut b = Bridge::spawn(
            dir.path(),
            &addr,
            "backoff_initial_ms = 5\nbackoff_max_ms = 20",
        );
        b.wait_line("tcp connect failed");
        std::thread::sleep(Duration::from_millis(7 * i as u64));
        let (st, took) = b.terminate(i % 2 == 0);
        refused.note("link-refused", &b, st, took);
        // backoff: the next attempt is 5 s away, longer than the bound
        let mut b = Bridge::spawn(
            dir.path(),
            &addr,
            "backoff_initial_ms = 5000\nbackoff_max_ms = 5000",
        );
        b.wait_line("tcp connect failed");
        std::thread::sleep(Duration::from_millis(50 * i as u64));
        let (st, took) = b.terminate(i % 2 == 1);
        backoff.note("backoff", &b, st, took);
    }
    refused.report("link-refused (retrying every 5-20 ms)");
    backoff.report("backoff (next attempt 5 s away)");
}

/// A listener whose accept queue is full: a further connect gets no answer (its SYN is
/// dropped) and hangs until the connector's timeout.
fn full_listener() -> (std::os::fd::OwnedFd, SocketAddr, Vec<TcpStream>) {
    use std::os::fd::FromRawFd as _;
    // SAFETY: plain socket calls with initialised arguments; the fd is owned below.
    let (fd, addr) = unsafe {
        let fd = libc::socket(libc::AF_INET, libc::SOCK_STREAM | libc::SOCK_CLOEXEC, 0);
        assert!(fd >= 0);
        let mut sa: libc::sockaddr_in = std::mem::zeroed();
        sa.sin_family = libc::AF_INET as libc::sa_family_t;
        sa.sin_addr.s_addr = u32::from_ne_bytes([127, 0, 0, 1]);
        let len = std::mem::size_of::<libc::sockaddr_in>() as libc::socklen_t;
        assert_eq!(libc::bind(fd, (&raw const sa).cast(), len), 0);
        assert_eq!(libc::listen(fd, 0), 0);
        let mut len = len;
        assert_eq!(libc::getsockname(fd, (&raw mut sa).cast(), &mut len), 0);
        let port = u16::from_be(sa.sin_port);
        (
            std::os::fd::OwnedFd::from_raw_fd(fd),
            SocketAddr::from(([127, 0, 0, 1], port)),
        )
    };
    // fill the queue (backlog 0 holds one; a few more to be sure)
    let mut fillers = Vec::new();
    for _ in 0..4 {
        match TcpStream::connect_timeout(&addr, Duration::from_millis(200)) {
            Ok(s) => fillers.push(s),
            Err(_) => break,
        }
    }
    (fd, addr, fillers)
}

#[test]
fn sigterm_while_reconnecting() {
    fieldctl_ipc::mac::install_generated().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let mut t = Tally::default();
    for i in 0..RUNS {
        let (_fd, addr, _fillers) = full_listener();
        // a connect attempt of up to 10 s: SIGTERM must not wait for it
        let mut b = Bridge::spawn(
            dir.path(),
            &addr.to_string(),
            "connect_timeout_ms = 10000\nbackoff_initial_ms = 5\nbackoff_max_ms = 5",
        );
        b.wait_line("rtk-bridge starting");
        std::thread::sleep(Duration::from_millis(100 + 40 * i as u64));
        b.drain();
        assert!(
            !b.log().contains("tcp client connected"),
            "the full listener took the bridge's connect:\n{}",
            b.log()
        );
        let (st, took) = b.terminate(i % 2 == 0);
        t.note("reconnecting", &b, st, took);
    }
    t.report("reconnecting (inside a hanging connect attempt)");
}
