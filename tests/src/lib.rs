//! Helpers for fieldctl's end-to-end tests over real processes: finding (and if needed
//! building) the workspace binaries, unique iceoryx2 instances, run directories, and
//! talking to a running supervisor over its control socket.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use supervisor::control::{self, Reply, Request, Status};

/// The profile directory the test executables live in (`target/<profile>`).
pub fn profile_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("current exe");
    // target/<profile>/deps/<test>-<hash>
    exe.parent()
        .and_then(Path::parent)
        .expect("target/<profile>")
        .to_path_buf()
}

static BUILD: Mutex<()> = Mutex::new(());

/// Path of workspace binary `bin` of package `pkg`, building it first if it is missing
/// (`cargo test -p fieldctl-tests` alone does not build other packages' binaries).
pub fn workspace_bin(pkg: &str, bin: &str) -> PathBuf {
    let path = profile_dir().join(bin);
    let _g = BUILD.lock().unwrap_or_else(|e| e.into_inner());
    if !path.is_file() {
        let dir = profile_dir();
        let target = dir.parent().expect("target dir");
        let mut cmd = Command::new(env!("CARGO"));
        cmd.args(["build", "-p", pkg, "--bin", bin, "--target-dir"])
            .arg(target);
        if dir.file_name().is_some_and(|n| n == "release") {
            cmd.arg("--release");
        }
        let st = cmd.status().expect("running cargo build");
        assert!(st.success(), "cargo build -p {pkg} --bin {bin} failed");
    }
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
        let run_dir = tempfile::Builder::new()
            .prefix("fctl")
            .tempdir()
            .expect("tempdir");
        let cfg = run_dir.path().join("stack.toml");
        std::fs::write(&cfg, stack_toml).expect("write stack");
        let stdout = run_dir.path().join("supervisor.out");
        let out = std::fs::File::create(&stdout).expect("stdout file");
        let err = out.try_clone().expect("clone");
        let child = Command::new(workspace_bin("supervisor", "supervisor"))
            .arg("run")
            .arg(&cfg)
            .arg("--run-dir")
            .arg(run_dir.path())
            .args(["--progress-s", "0"])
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
