//! Helpers for fieldctl's end-to-end tests over real processes: finding (and if needed
//! building) the workspace binaries, unique iceoryx2 instances, run directories, and
//! talking to a running supervisor over its control socket.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use supervisor::control::{self, Reply, Request, Status, SwapReport};

/// The profile directory the test executables live in (`target/<profile>`).
pub fn profile_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("current exe");
    // target/<profile>/deps/<test>-<hash>
    exe.parent()
        .and_then(Path::parent)
        .expect("target/<profile>")
        .to_path_buf()
}

static BUILT: std::sync::OnceLock<()> = std::sync::OnceLock::new();

/// Path of the workspace binary `bin` in this profile directory. The first call per test
/// process runs `cargo build --bins` on the workspace's default members (a no-op when up
/// to date; CI builds the binaries before the tests), so a test never runs a stale binary
/// of another package.
pub fn workspace_bin(bin: &str) -> PathBuf {
    BUILT.get_or_init(|| {
        let dir = profile_dir();
        let target = dir.parent().expect("target dir");
        let mut cmd = Command::new(env!("CARGO"));
        let manifest = Path::new(env!("CARGO_MANIFEST_DIR")).join("../Cargo.toml");
        cmd.arg("build").arg("--manifest-path").arg(manifest);
        cmd.args(["--bins", "--target-dir"]).arg(target);
        if dir.file_name().is_some_and(|n| n == "release") {
            cmd.arg("--release");
        }
        let st = cmd.status().expect("running cargo build");
        assert!(st.success(), "cargo build --bins failed");
    });
    let path = profile_dir().join(bin);
    assert!(
        path.is_file(),
        "{} is missing after the build",
        path.display()
    );
    path
}

/// A unique iceoryx2 instance name for one test (parallel tests never share services).
pub fn unique_instance(tag: &str) -> String {
    use std::sync::atomic::{AtomicU32, Ordering};
    static N: AtomicU32 = AtomicU32::new(0);
    let n = N.fetch_add(1, Ordering::Relaxed);
    format!("t{}-{}-{n}", std::process::id(), tag)
}

/// A supervisor process under test.
pub struct Stack {
    pub child: Child,
    pub run_dir: tempfile::TempDir,
    pub socket: PathBuf,
    pub stdout: PathBuf,
}

impl Stack {
    /// Writes `stack_toml` into a fresh run dir and starts `supervisor run` on it.
    pub fn start(stack_toml: &str) -> Stack {
        Self::start_with(stack_toml, &[])
    }

    /// As [`Self::start`], with more files in the run dir (`{config_dir}` is the run dir).
    pub fn start_with(stack_toml: &str, files: &[(String, String)]) -> Stack {
        Self::start_args(stack_toml, files, &[])
    }

    /// As [`Self::start_with`], with more `supervisor run` arguments.
    pub fn start_args(stack_toml: &str, files: &[(String, String)], args: &[&str]) -> Stack {
        let run_dir = tempfile::Builder::new()
            .prefix("fctl")
            .tempdir()
            .expect("tempdir");
        for (name, text) in files {
            std::fs::write(run_dir.path().join(name), text).expect("write config");
        }
        let cfg = run_dir.path().join("stack.toml");
        std::fs::write(&cfg, stack_toml).expect("write stack");
        let stdout = run_dir.path().join("supervisor.out");
        let out = std::fs::File::create(&stdout).expect("stdout file");
        let err = out.try_clone().expect("clone");
        let child = Command::new(workspace_bin("supervisor"))
            .arg("run")
            .arg(&cfg)
            .arg("--run-dir")
            .arg(run_dir.path())
            .args(["--progress-s", "0"])
            .args(args)
            .stdin(Stdio::null())
            .stdout(out)
            .stderr(err)
            .spawn()
            .expect("spawn supervisor");
        let socket = run_dir.path().join(control::SOCKET_NAME);
        Stack {
            child,
            run_dir,
            socket,
            stdout,
        }
    }

    pub fn output(&self) -> String {
        std::fs::read_to_string(&self.stdout).unwrap_or_default()
    }

    pub fn request(&self, req: &Request) -> Result<Reply, control::ControlError> {
        control::request(&self.socket, req, Duration::from_secs(30))
    }

    /// Hot-swaps `bridge` (its own executable) and returns the report, which must say
    /// the swap succeeded; `i` numbers the swap in the panic message.
    pub fn swap_ok(&self, bridge: &str, i: usize) -> SwapReport {
        let r = self
            .request(&Request::Swap {
                bridge: bridge.into(),
                exec: None,
            })
            .expect("swap request");
        let Reply::Swap(r) = r else {
            panic!("swap {i}: {r:?}\n{}", self.output())
        };
        assert!(
            r.ok,
            "swap {i} of {bridge} failed: {r:?}\n{}",
            self.output()
        );
        r
    }

    pub fn status(&self) -> Status {
        match self.request(&Request::Status) {
            Ok(Reply::Status(s)) => *s,
            other => panic!("status: {other:?}\n{}", self.output()),
        }
    }

    /// Polls `f` on the status until it holds or `timeout` passes.
    pub fn wait_for(&self, what: &str, timeout: Duration, f: impl Fn(&Status) -> bool) -> Status {
        let t0 = Instant::now();
        loop {
            if self.socket.exists()
                && let Ok(Reply::Status(s)) = self.request(&Request::Status)
                && f(&s)
            {
                return *s;
            }
            if t0.elapsed() > timeout {
                let last = self.request(&Request::Status);
                panic!(
                    "timed out waiting for {what}; last status {last:?}\n{}",
                    self.output()
                );
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// pid of a supervised process.
    pub fn pid(&self, name: &str) -> u32 {
        let st = self.status();
        st.processes
            .iter()
            .find(|p| p.name == name)
            .and_then(|p| p.pid)
            .unwrap_or_else(|| panic!("{name} has no pid: {st:?}"))
    }

    /// Asks the supervisor to shut down and waits for it to exit.
    pub fn shutdown(mut self) -> String {
        let _ = self.request(&Request::Shutdown);
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_secs(30) {
            if let Ok(Some(_)) = self.child.try_wait() {
                return self.output();
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
        panic!("supervisor did not exit after shutdown\n{}", self.output());
    }
}

impl Drop for Stack {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            // SIGTERM: the supervisor stops the machine and its children in order
            // SAFETY: kill(2) on our own unreaped child.
            unsafe { libc::kill(self.child.id() as libc::pid_t, libc::SIGTERM) };
            let t0 = Instant::now();
            while t0.elapsed() < Duration::from_secs(10) {
                if let Ok(Some(_)) = self.child.try_wait() {
                    return;
                }
                std::thread::sleep(Duration::from_millis(20));
            }
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// Sends `sig` to `pid`.
pub fn signal(pid: u32, sig: i32) {
    // SAFETY: kill(2) has no memory-safety preconditions.
    unsafe { libc::kill(pid as libc::pid_t, sig) };
}

/// One change of the safety state as a subscriber saw it.
#[derive(Debug, Clone, Copy)]
pub struct SafetySeen {
    /// CLOCK_MONOTONIC when this process received it.
    pub rx_ns: u64,
    pub armed: bool,
    pub reason: u8,
    pub epoch: u64,
}

/// Subscribes to the instance's `safety` topic from a background thread (the way a bridge
/// does) and records every change of mode, with its receive time.
pub struct SafetyWatch {
    seen: std::sync::Arc<Mutex<Vec<SafetySeen>>>,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl SafetyWatch {
    pub fn start(instance: &str) -> SafetyWatch {
        use fieldctl_ipc::ports;
        use std::sync::atomic::Ordering;
        let seen = std::sync::Arc::new(Mutex::new(Vec::new()));
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let (seen2, stop2) = (seen.clone(), stop.clone());
        let instance = instance.to_string();
        let (tx, rx) = std::sync::mpsc::channel();
        let thread = std::thread::spawn(move || {
            let names = fieldctl_ipc::Names::for_instance(&instance).expect("instance");
            let node = ports::open_node(
                &names,
                fieldctl_ipc::Role::Cli,
                "test-watch",
                iceoryx2::prelude::SignalHandlingMode::Disabled,
            )
            .expect("node");
            let sub = ports::observer(&node, &names.safety()).expect("safety subscriber");
            let _ = tx.send(());
            let mut last: Option<(bool, u64)> = None;
            while !stop2.load(Ordering::Relaxed) {
                while let Ok(Some(s)) = sub.receive() {
                    let rx_ns = fieldctl_ipc::time::monotonic_ns();
                    let p = *s.payload();
                    let key = (p.is_armed(), p.epoch);
                    if last != Some(key) {
                        last = Some(key);
                        seen2
                            .lock()
                            .unwrap_or_else(|e| e.into_inner())
                            .push(SafetySeen {
                                rx_ns,
                                armed: p.is_armed(),
                                reason: p.reason,
                                epoch: p.epoch,
                            });
                    }
                }
                std::thread::sleep(Duration::from_micros(500));
            }
        });
        let _ = rx.recv_timeout(Duration::from_secs(30));
        SafetyWatch {
            seen,
            stop,
            thread: Some(thread),
        }
    }

    pub fn events(&self) -> Vec<SafetySeen> {
        self.seen.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }

    /// The first safe stop received at or after `since_ns`, if any.
    pub fn stop_after(&self, since_ns: u64) -> Option<SafetySeen> {
        self.events()
            .into_iter()
            .find(|e| !e.armed && e.rx_ns >= since_ns)
    }

    /// Waits up to `timeout` for a safe stop received at or after `since_ns`.
    pub fn wait_stop_after(&self, since_ns: u64, timeout: Duration) -> Option<SafetySeen> {
        let t0 = Instant::now();
        while t0.elapsed() < timeout {
            if let Some(e) = self.stop_after(since_ns) {
                return Some(e);
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        None
    }

    /// Whether the last state seen is armed.
    pub fn armed(&self) -> bool {
        self.events().last().is_some_and(|e| e.armed)
    }
}

impl Drop for SafetyWatch {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Arms the stack, retrying while the supervisor refuses (e.g. a restarted process has not
/// heartbeated yet). Panics after `timeout`.
pub fn arm(stack: &Stack, timeout: Duration) {
    let t0 = Instant::now();
    loop {
        match stack.request(&Request::Arm) {
            Ok(Reply::Ok { .. }) => return,
            other => {
                if t0.elapsed() > timeout {
                    panic!("could not arm: {other:?}\n{}", stack.output());
                }
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Like [`arm`], as an operator does after a drive bridge died: resets the drives'
/// comm-loss faults (`fieldctl arm --reset-faults`) and arms, retrying while refused.
pub fn reset_faults_and_arm(stack: &Stack, timeout: Duration) {
    let t0 = Instant::now();
    loop {
        match stack.request(&Request::ResetFaults { arm: true }) {
            Ok(Reply::Ok { .. }) => return,
            other => {
                if t0.elapsed() > timeout {
                    panic!(
                        "could not reset faults and arm: {other:?}\n{}",
                        stack.output()
                    );
                }
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// The repository's `configs/` directory.
pub fn configs_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs")
}

/// A TCP port that was free a moment ago (bind to port 0, read, close).
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("free port")
}

/// The shipped configs, rewritten for a private run: unique instance (the field's TCP
/// ports are chosen by the OS),
/// the scenario path made absolute, K and restart policy as given; `field_edit` rewrites
/// the field file (faults, link delays).
pub fn irrigator_stack_files(
    instance: &str,
    k: f64,
    field_restart: bool,
    field_edit: impl Fn(String) -> String,
) -> (String, Vec<(String, String)>) {
    let dir = configs_dir();
    let read =
        |n: &str| std::fs::read_to_string(dir.join(n)).unwrap_or_else(|e| panic!("{n}: {e}"));
    let mut files = Vec::new();
    let mut field = read("field-irrigator.toml");
    let scenario = std::fs::canonicalize(dir.join("../sim/scenarios/irrigator-1.5.toml")).unwrap();
    field = field.replace(
        "scenario = \"../sim/scenarios/irrigator-1.5.toml\"",
        &format!("scenario = \"{}\"", scenario.display()),
    );
    // the field's DTU listeners take OS-chosen ports (`tcp = "127.0.0.1:0"`), which the
    // supervisor hands to the bridges (`--addr {endpoint:rtk1}`): nothing to rewrite
    assert!(
        field.contains("tcp = \"127.0.0.1:0\"") && !field.contains("tcp = \"127.0.0.1:47"),
        "the shipped field listens on fixed ports again"
    );
    files.push(("field-irrigator.toml".to_string(), field_edit(field)));
    for i in 0..5 {
        let name = format!("rtk-irrigator-tower{i}.toml");
        files.push((name.clone(), read(&name)));
    }
    // These tests are about processes, not about tracking: the machine creeps at
    // 0.12 m/min so the sync errors stay far from the 30 cm limit during a test.
    let kernel = read("kernel-irrigator-field.toml");
    assert!(kernel.contains("set_speed_mps = 0.025"));
    let kernel = kernel.replace("set_speed_mps = 0.025", "set_speed_mps = 0.002");
    files.push(("kernel-irrigator-field.toml".into(), kernel));
    // A killed vfd-bridge is restarted after the backoff plus a (debug, loaded) start;
    // the drives' own 1 s comm-loss watchdog would latch fault 18 meanwhile and keep the
    // machine from re-arming (correctly, the drive faulted). Give the watchdog 10 s.
    let vfd = read("vfd-irrigator.toml");
    assert!(vfd.contains("comm_timeout_s = 1.0"));
    let vfd = vfd.replace("comm_timeout_s = 1.0", "comm_timeout_s = 10.0");
    files.push(("vfd-irrigator.toml".into(), vfd));
    files.push(("recorder.toml".into(), read("recorder.toml")));
    let shipped = read("stack-irrigator.toml");
    assert!(shipped.contains("\ntime_scale = 1\n"), "shipped K changed");
    assert!(shipped.contains("\nend_after_stop_s = 30\n"));
    let mut stack = shipped
        .replace(
            "instance = \"irrigator\"",
            &format!("instance = \"{instance}\""),
        )
        .replace("\ntime_scale = 1\n", &format!("\ntime_scale = {k}\n"))
        .replace("arm_on_start = true", "arm_on_start = false")
        .replace("finish_with = \"field\"\n", "")
        // these tests stop the machine on purpose and re-arm it
        .replace("\nend_after_stop_s = 30\n", "\n");
    stack.push_str("\n[restart]\ninitial_backoff_ms = 500\nmax_backoff_ms = 1000\n");
    // debug binaries of ten processes on a 2-core CI machine: a 250 ms heartbeat gap
    // happens without any fault, so the hung-process deadline is 1 s here (the default
    // 250 ms stays in the shipped file)
    stack = stack.replace("[budget]\n", "[budget]\nheartbeat_deadline_ms = 1000\n");
    if field_restart {
        stack = stack.replace("kind = \"sim\"\n", "kind = \"sim\"\nrestart = true\n");
    }
    (stack, files)
}

/// Control-socket clients that never complete a request: `silent` ones connect and send
/// nothing, `slow` ones send `{"cmd":"status"}` one byte a second. Whenever the
/// supervisor closes one (its request deadline), it connects again; so the load stays
/// on for as long as this runs (one background thread).
pub struct ControlLoad {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    thread: Option<std::thread::JoinHandle<u64>>,
}

impl ControlLoad {
    pub fn start(socket: &Path, silent: usize, slow: usize) -> ControlLoad {
        use std::io::{Read as _, Write as _};
        use std::os::unix::net::UnixStream;
        use std::sync::atomic::Ordering;
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let stop2 = stop.clone();
        let socket = socket.to_path_buf();
        let thread = std::thread::spawn(move || {
            const REQ: &[u8] = b"{\"cmd\":\"status\"}\n";
            let connect = || {
                let s = UnixStream::connect(&socket).ok()?;
                s.set_nonblocking(true).ok()?;
                Some(s)
            };
            let mut connects = 0u64;
            // (stream, bytes of REQ sent, last send, slow?)
            let mut clients: Vec<(Option<UnixStream>, usize, Instant, bool)> = (0..silent + slow)
                .map(|i| (None, 0, Instant::now(), i >= silent))
                .collect();
            let mut buf = [0u8; 4096];
            while !stop2.load(Ordering::Relaxed) {
                for (s, sent, last, slow) in &mut clients {
                    let closed = match s {
                        None => true,
                        // the server answers (a refusal) only when it gives up on us
                        Some(st) => match st.read(&mut buf) {
                            Ok(_) => true,
                            Err(e) => e.kind() != std::io::ErrorKind::WouldBlock,
                        },
                    };
                    if closed {
                        *s = connect();
                        connects += u64::from(s.is_some());
                        *sent = 0;
                        *last = Instant::now();
                        continue;
                    }
                    if *slow
                        && last.elapsed() >= Duration::from_secs(1)
                        && let Some(st) = s
                    {
                        // never the newline: the request stays incomplete
                        let b = REQ[*sent % (REQ.len() - 1)];
                        if st.write(&[b]).is_err() {
                            *s = None;
                        }
                        *sent += 1;
                        *last = Instant::now();
                    }
                }
                std::thread::sleep(Duration::from_millis(20));
            }
            connects
        });
        ControlLoad {
            stop,
            thread: Some(thread),
        }
    }

    /// Stops the load; the number of connections it made.
    pub fn stop(mut self) -> u64 {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        self.thread.take().map_or(0, |t| t.join().unwrap_or(0))
    }
}

impl Drop for ControlLoad {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Intervals between the supervisor's publications of the safety state, from their
/// `issued_mono_ns` stamps (the publisher's clock: a subscriber's own scheduling does
/// not enter), counted only between consecutive `seq`s.
pub struct RepublishWatch {
    intervals: std::sync::Arc<Mutex<(Vec<u64>, u64)>>,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

/// Percentiles of the intervals, ms.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intervals {
    pub count: usize,
    /// Publications not received (a `seq` gap; their interval is not counted).
    pub lost: u64,
    pub p50_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
}

impl RepublishWatch {
    pub fn start(instance: &str) -> RepublishWatch {
        use fieldctl_ipc::ports;
        use std::sync::atomic::Ordering;
        let intervals = std::sync::Arc::new(Mutex::new((Vec::new(), 0)));
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let (iv, stop2) = (intervals.clone(), stop.clone());
        let instance = instance.to_string();
        let (tx, rx) = std::sync::mpsc::channel();
        let thread = std::thread::spawn(move || {
            let names = fieldctl_ipc::Names::for_instance(&instance).expect("instance");
            let node = ports::open_node(
                &names,
                fieldctl_ipc::Role::Cli,
                "republish-watch",
                iceoryx2::prelude::SignalHandlingMode::Disabled,
            )
            .expect("node");
            let sub = ports::observer(&node, &names.safety()).expect("safety subscriber");
            let _ = tx.send(());
            let mut last: Option<(u64, u64)> = None;
            while !stop2.load(Ordering::Relaxed) {
                while let Ok(Some(s)) = sub.receive() {
                    let p = *s.payload();
                    let mut g = iv.lock().unwrap_or_else(|e| e.into_inner());
                    match last {
                        Some((seq, ns)) if p.seq == seq + 1 => {
                            g.0.push(p.issued_mono_ns.saturating_sub(ns))
                        }
                        Some((seq, _)) if p.seq > seq + 1 => g.1 += p.seq - seq - 1,
                        _ => {}
                    }
                    last = Some((p.seq, p.issued_mono_ns));
                }
                std::thread::sleep(Duration::from_millis(1));
            }
        });
        let _ = rx.recv_timeout(Duration::from_secs(30));
        RepublishWatch {
            intervals,
            stop,
            thread: Some(thread),
        }
    }

    /// Forgets what was seen so far (e.g. the start-up).
    pub fn reset(&self) {
        *self.intervals.lock().unwrap_or_else(|e| e.into_inner()) = (Vec::new(), 0);
    }

    pub fn intervals(&self) -> Intervals {
        let g = self.intervals.lock().unwrap_or_else(|e| e.into_inner());
        let mut v = g.0.clone();
        v.sort_unstable();
        let q = |p: f64| {
            v.get(((v.len() as f64 * p) as usize).min(v.len().saturating_sub(1)))
                .map_or(f64::NAN, |&ns| ns as f64 / 1e6)
        };
        Intervals {
            count: v.len(),
            lost: g.1,
            p50_ms: q(0.5),
            p99_ms: q(0.99),
            max_ms: v.last().map_or(f64::NAN, |&ns| ns as f64 / 1e6),
        }
    }
}

impl Drop for RepublishWatch {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
