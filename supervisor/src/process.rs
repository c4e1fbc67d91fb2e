//! Child processes: spawn (own process group, parent-death signal, log file), non-blocking
//! reaping, restart with exponential backoff, and a stop that escalates from SIGTERM to
//! SIGKILL.

use std::fs::File;
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use crate::config::RestartPolicy;

#[derive(Debug, thiserror::Error)]
pub enum SpawnError {
    #[error("cannot start {name} ({exec}): {reason}")]
    Spawn {
        name: String,
        exec: String,
        reason: String,
    },
    #[error("cannot create log file {path}: {reason}")]
    Log { path: String, reason: String },
    #[error("cannot hand {name} its run key: {reason}")]
    Key { name: String, reason: String },
}

/// Finds a program: a path with a '/' is taken as it is; a bare name is looked up next to
/// the running executable (and its parent, for test executables in `deps/`), then in PATH.
pub fn resolve_exec(exec: &str) -> PathBuf {
    if exec.contains('/') {
        // children run in the run directory: pin a relative path to our cwd now
        let p = PathBuf::from(exec);
        return std::path::absolute(&p).unwrap_or(p);
    }
    if let Ok(me) = std::env::current_exe()
        && let Some(dir) = me.parent()
    {
        for d in [Some(dir), dir.parent()].into_iter().flatten() {
            let cand = d.join(exec);
            if cand.is_file() {
                return cand;
            }
        }
    }
    PathBuf::from(exec)
}

/// One running child.
#[derive(Debug)]
pub struct Running {
    pub child: Child,
    pub started: Instant,
    pub exec: PathBuf,
}

impl Running {
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Non-blocking reap.
    pub fn try_exit(&mut self) -> Option<ExitStatus> {
        self.child.try_wait().ok().flatten()
    }

    pub fn signal(&self, sig: libc::c_int) {
        // SAFETY: kill(2) on a pid we spawned and have not reaped yet (the Child is alive in
        // self, so the pid cannot have been recycled).
        unsafe {
            libc::kill(self.child.id() as libc::pid_t, sig);
        }
    }

    /// SIGTERM, wait up to `grace`, then SIGKILL; always reaps. Returns the exit status.
    pub fn stop(mut self, grace: Duration) -> Option<ExitStatus> {
        if let Some(st) = self.try_exit() {
            return Some(st);
        }
        self.signal(libc::SIGTERM);
        let deadline = Instant::now() + grace;
        while Instant::now() < deadline {
            if let Some(st) = self.try_exit() {
                return Some(st);
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        self.signal(libc::SIGKILL);
        self.child.wait().ok()
    }
}

/// Human form of an exit status ("exit 0", "signal 9").
pub fn describe(st: &ExitStatus) -> String {
    match (st.code(), st.signal()) {
        (Some(c), _) => format!("exit {c}"),
        (None, Some(s)) => format!("signal {s}"),
        _ => "unknown".into(),
    }
}

/// Spawns `exec args` with stdout/stderr appended to `log`, in its own process group (an
/// operator's Ctrl-C reaches only the supervisor, which stops everything in order) and with
/// SIGTERM as parent-death signal (a child never outlives a crashed supervisor; bridges stop
/// their drives on SIGTERM).
pub fn spawn(
    name: &str,
    exec: &Path,
    args: &[String],
    cwd: &Path,
    log: &Path,
    env: &[(String, String)],
) -> Result<Running, SpawnError> {
    let out = File::options()
        .create(true)
        .append(true)
        .open(log)
        .map_err(|e| SpawnError::Log {
            path: log.display().to_string(),
            reason: e.to_string(),
        })?;
    let err = out.try_clone().map_err(|e| SpawnError::Log {
        path: log.display().to_string(),
        reason: e.to_string(),
    })?;
    let mut cmd = Command::new(exec);
    cmd.args(args)
        .stdin(Stdio::null())
        .stdout(out)
        .stderr(err)
        .current_dir(cwd)
        .process_group(0);
    for (k, v) in env {
        cmd.env(k, v);
    }
    // the run key on an inherited pipe (never argv or environ): every sample the child
    // sends is sealed with it, every sample it acts on verified (fieldctl_ipc::mac)
    fieldctl_ipc::mac::process_key()
        .and_then(|k| k.hand_to(&mut cmd))
        .map_err(|e| SpawnError::Key {
            name: name.into(),
            reason: e.to_string(),
        })?;
    // SAFETY: the closure runs between fork and exec and calls only prctl(2), which is
    // async-signal-safe; it allocates nothing.
    unsafe {
        cmd.pre_exec(|| {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
            Ok(())
        });
    }
    let child = cmd.spawn().map_err(|e| SpawnError::Spawn {
        name: name.into(),
        exec: exec.display().to_string(),
        reason: e.to_string(),
    })?;
    Ok(Running {
        child,
        started: Instant::now(),
        exec: exec.to_path_buf(),
    })
}

/// Exponential restart backoff: initial, 2x, 4x ... capped; reset after a stable run.
#[derive(Debug, Clone)]
pub struct Backoff {
    policy: RestartPolicy,
    next: Duration,
    pub restarts: u32,
}

impl Backoff {
    /// Uptime after which a process counts as stable and its backoff resets.
    pub const STABLE: Duration = Duration::from_secs(5);

    pub fn new(policy: RestartPolicy) -> Self {
        Backoff {
            policy,
            next: policy.initial_backoff,
            restarts: 0,
        }
    }

    /// Delay before the next restart, or None once `max_restarts` is used up.
    pub fn on_exit(&mut self, uptime: Duration) -> Option<Duration> {
        if uptime >= Self::STABLE {
            self.next = self.policy.initial_backoff;
        }
        if self.restarts >= self.policy.max_restarts {
            return None;
        }
        self.restarts += 1;
        let d = self.next;
        self.next = (self.next * 2).min(self.policy.max_backoff);
        Some(d)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn policy(max: u32) -> RestartPolicy {
        RestartPolicy {
            initial_backoff: Duration::from_millis(50),
            max_backoff: Duration::from_millis(300),
            max_restarts: max,
        }
    }

    #[test]
    fn backoff_doubles_caps_and_resets() {
        let mut b = Backoff::new(policy(10));
        let ms = |d: Option<Duration>| d.map(|d| d.as_millis());
        let short = Duration::from_millis(10);
        assert_eq!(ms(b.on_exit(short)), Some(50));
        assert_eq!(ms(b.on_exit(short)), Some(100));
        assert_eq!(ms(b.on_exit(short)), Some(200));
        assert_eq!(ms(b.on_exit(short)), Some(300));
        assert_eq!(ms(b.on_exit(short)), Some(300));
        assert_eq!(ms(b.on_exit(Backoff::STABLE)), Some(50));
    }

    #[test]
    fn backoff_gives_up() {
        let mut b = Backoff::new(policy(2));
        assert!(b.on_exit(Duration::ZERO).is_some());
        assert!(b.on_exit(Duration::ZERO).is_some());
        assert!(b.on_exit(Duration::ZERO).is_none());
    }

    #[test]
    fn spawn_reap_and_stop_real_processes() {
        // spawn hands every child the run key: this test process holds one
        fieldctl_ipc::mac::install_generated().unwrap();
        let dir = tempfile::tempdir().unwrap();
        let log = dir.path().join("x.log");
        let mut p = spawn(
            "echo",
            Path::new("/bin/sh"),
            &["-c".into(), "pwd; exit 3".into()],
            dir.path(),
            &log,
            &[],
        )
        .unwrap();
        let st = loop {
            if let Some(st) = p.try_exit() {
                break st;
            }
            std::thread::sleep(Duration::from_millis(5));
        };
        assert_eq!(describe(&st), "exit 3");
        // runs in the given directory, output appended to the log
        let cwd = std::fs::canonicalize(dir.path()).unwrap();
        assert_eq!(
            std::fs::read_to_string(&log).unwrap(),
            format!("{}\n", cwd.display())
        );

        // a process that ignores SIGTERM is killed after the grace period
        let p = spawn(
            "stubborn",
            Path::new("/bin/sh"),
            &["-c".into(), "trap '' TERM; sleep 30".into()],
            dir.path(),
            &log,
            &[],
        )
        .unwrap();
        std::thread::sleep(Duration::from_millis(50));
        let t0 = Instant::now();
        let st = p.stop(Duration::from_millis(100)).unwrap();
        assert_eq!(describe(&st), "signal 9");
        assert!(t0.elapsed() < Duration::from_secs(5));

        let e = spawn(
            "nope",
            Path::new("/nonexistent/prog"),
            &[],
            dir.path(),
            &log,
            &[],
        )
        .unwrap_err();
        assert!(
            e.to_string().contains("nope") && e.to_string().contains("/nonexistent/prog"),
            "{e}"
        );
    }
}
