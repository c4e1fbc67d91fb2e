//! Operator control over a Unix domain socket: one JSON request line, one JSON reply line.
//! The socket is created with mode 0600 (or 0660 for an operators' group) and belongs to
//! the service user; there is no network control surface.

use std::io::{BufRead, BufReader, Write};
use std::os::unix::fs::PermissionsExt;
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::safety::{Cause, SafetyState};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "cmd", rename_all = "snake_case")]
pub enum Request {
    Status,
    Arm,
    Stop,
    Swap {
        bridge: String,
        exec: Option<String>,
    },
    /// Histograms as an interval log.
    Latency,
    /// Stop the machine and end the run.
    Shutdown,
    /// Operator fault reset (safe-stopped only): +1 on the safety state's
    /// `fault_reset_seq`, so each drive bridge resets its drives' comm-loss faults;
    /// the reply comes when every drive faulted at the order reports no fault, or
    /// names those still faulted after [`RESET_WAIT`]. `arm`: then arm.
    ResetFaults {
        #[serde(default)]
        arm: bool,
    },
}

/// How long an operator fault reset waits for the faulted drives to report no fault
/// (wall): the bridge writes the reset within a few ms and polls the drive at once.
pub const RESET_WAIT: Duration = Duration::from_secs(3);

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "reply", rename_all = "snake_case")]
pub enum Reply {
    Status(Box<Status>),
    Ok { message: String },
    Error { message: String },
    Swap(SwapReport),
    Latency { hlog: String, budget_ms: f64 },
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProcStatus {
    pub name: String,
    pub kind: String,
    pub pid: Option<u32>,
    pub state: String,
    pub restarts: u32,
    pub heartbeat_age_ms: Option<u64>,
    pub exec: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InputStatus {
    pub name: String,
    pub age_ms: Option<u64>,
    pub fix: Option<String>,
    pub errors: u64,
    /// RTK inputs: how the epoch was timed (`receiver-utc`, `sim-field`, or
    /// `ASSUMED-DELAY` for a receiver without usable time).
    #[serde(default)]
    pub clock: Option<String>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TowerStatus {
    pub tower: u32,
    pub sync_error_m: Option<f64>,
    pub drive_hz: Option<f64>,
    pub fault: u32,
    pub sample_age_ms: Option<f64>,
    pub fix: Option<String>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HistSummary {
    pub kind: String,
    pub count: u64,
    pub p50_ms: f64,
    pub p99_ms: f64,
    pub p999_ms: f64,
    pub max_ms: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct KernelView {
    pub cycles: u64,
    pub overruns: u64,
    pub missed_periods: u64,
    pub lateral_error_m: Option<f64>,
    pub heading_error_deg: Option<f64>,
    pub stop_reason: Option<u32>,
    pub mode: String,
    /// Machine time since the kernel's first sample, s (starts at 0).
    pub plant_time_s: f64,
    /// Distance covered of the planned course, m.
    #[serde(default)]
    pub route_done_m: Option<f64>,
    #[serde(default)]
    pub route_total_m: Option<f64>,
    /// Machine ground speed, m/s.
    #[serde(default)]
    pub speed_mps: Option<f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Status {
    pub name: String,
    pub instance: String,
    pub machine: String,
    pub time_scale: f64,
    pub budget_ms: f64,
    pub uptime_ms: u64,
    pub safety: SafetyState,
    pub active: Vec<Cause>,
    pub processes: Vec<ProcStatus>,
    pub inputs: Vec<InputStatus>,
    pub towers: Vec<TowerStatus>,
    pub kernel: Option<KernelView>,
    pub swaps: Vec<SwapReport>,
    pub kernel_latency: Option<Vec<HistSummary>>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SwapReport {
    pub bridge: String,
    /// "make-before-break" or "break-before-make".
    pub mode: String,
    pub ok: bool,
    /// Longest interval without data from this bridge around the swap, wall ms.
    pub gap_ms: Option<f64>,
    /// From swap start until the replacement was healthy, wall ms.
    pub healthy_after_ms: Option<f64>,
    pub message: String,
}

#[derive(Debug, thiserror::Error)]
pub enum ControlError {
    #[error("control socket {path}: {reason}")]
    Socket { path: String, reason: String },
    #[error("another supervisor is listening on {0}")]
    InUse(String),
    #[error("bad reply: {0}")]
    BadReply(String),
}

/// Default run directory of an instance: `<runtime dir>/<instance>` (the runtime dir is
/// `$FIELDCTL_RUNTIME_DIR`, else `$XDG_RUNTIME_DIR/fieldctl`, else `/tmp/fieldctl-<uid>`;
/// see `fieldctl_ipc::lock::runtime_dir`).
pub fn default_run_dir(instance: &str) -> PathBuf {
    fieldctl_ipc::lock::runtime_dir().join(instance)
}

/// File name of the control socket inside the run directory.
pub const SOCKET_NAME: &str = "control.sock";

/// Default socket path for an instance: `<default run dir>/control.sock`.
pub fn default_socket(instance: &str) -> PathBuf {
    default_run_dir(instance).join(SOCKET_NAME)
}

pub struct Server {
    listener: UnixListener,
    path: PathBuf,
}

fn sock_err(path: &Path, e: impl std::fmt::Display) -> ControlError {
    ControlError::Socket {
        path: path.display().to_string(),
        reason: e.to_string(),
    }
}

impl Server {
    /// Binds the socket with `mode`; replaces a stale socket file, refuses a live one.
    pub fn bind(path: &Path, mode: u32) -> Result<Self, ControlError> {
        if let Some(dir) = path.parent()
            && !dir.as_os_str().is_empty()
        {
            std::fs::create_dir_all(dir).map_err(|e| sock_err(dir, e))?;
            let _ = std::fs::set_permissions(
                dir,
                std::fs::Permissions::from_mode(0o700 | (mode & 0o070)),
            );
        }
        if path.exists() {
            if UnixStream::connect(path).is_ok() {
                return Err(ControlError::InUse(path.display().to_string()));
            }
            std::fs::remove_file(path).map_err(|e| sock_err(path, e))?;
        }
        // umask so that the socket never exists with wider permissions, even briefly
        // SAFETY: umask has no preconditions; restored right after bind.
        let old = unsafe { libc::umask(0o177 & !(mode & 0o060) as libc::mode_t) };
        let bound = UnixListener::bind(path);
        // SAFETY: as above.
        unsafe { libc::umask(old) };
        let listener = bound.map_err(|e| sock_err(path, e))?;
        std::fs::set_permissions(path, std::fs::Permissions::from_mode(mode))
            .map_err(|e| sock_err(path, e))?;
        listener
            .set_nonblocking(true)
            .map_err(|e| sock_err(path, e))?;
        Ok(Server {
            listener,
            path: path.to_path_buf(),
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Accepts one pending connection and reads its request, without blocking when none is
    /// pending. A malformed request is answered here and skipped.
    pub fn poll(&self) -> Option<(Conn, Request)> {
        loop {
            let (stream, _) = self.listener.accept().ok()?;
            let _ = stream.set_nonblocking(false);
            let _ = stream.set_read_timeout(Some(Duration::from_millis(200)));
            let _ = stream.set_write_timeout(Some(Duration::from_millis(500)));
            let mut line = String::new();
            let mut r = BufReader::new(stream.try_clone().ok()?).take(64 * 1024);
            let mut conn = Conn { stream };
            match r.read_line(&mut line) {
                Ok(_) => match serde_json::from_str::<Request>(line.trim()) {
                    Ok(req) => return Some((conn, req)),
                    Err(e) => conn.reply(&Reply::Error {
                        message: format!("bad request: {e}"),
                    }),
                },
                Err(e) => conn.reply(&Reply::Error {
                    message: format!("read: {e}"),
                }),
            }
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

use std::io::Read as _;

/// A client connection waiting for its reply.
pub struct Conn {
    stream: UnixStream,
}

impl Conn {
    pub fn reply(&mut self, r: &Reply) {
        if let Ok(mut s) = serde_json::to_string(r) {
            s.push('\n');
            let _ = self.stream.write_all(s.as_bytes());
        }
    }
}

/// Sends one request and waits up to `timeout` for the reply.
pub fn request(path: &Path, req: &Request, timeout: Duration) -> Result<Reply, ControlError> {
    let mut s = UnixStream::connect(path).map_err(|e| sock_err(path, e))?;
    s.set_read_timeout(Some(timeout))
        .map_err(|e| sock_err(path, e))?;
    let mut line = serde_json::to_string(req).map_err(|e| ControlError::BadReply(e.to_string()))?;
    line.push('\n');
    s.write_all(line.as_bytes())
        .map_err(|e| sock_err(path, e))?;
    let mut reply = String::new();
    BufReader::new(s)
        .read_line(&mut reply)
        .map_err(|e| sock_err(path, e))?;
    serde_json::from_str(reply.trim())
        .map_err(|e| ControlError::BadReply(format!("{e}: {reply:?}")))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::fs::MetadataExt;

    #[test]
    fn socket_mode_and_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("sub/x.sock");
        let server = Server::bind(&path, 0o600).unwrap();
        assert_eq!(std::fs::metadata(&path).unwrap().mode() & 0o777, 0o600);
        // a second supervisor on the same socket is refused
        assert!(matches!(
            Server::bind(&path, 0o600),
            Err(ControlError::InUse(_))
        ));

        let p2 = path.clone();
        let client = std::thread::spawn(move || {
            request(
                &p2,
                &Request::Swap {
                    bridge: "rtk0".into(),
                    exec: None,
                },
                Duration::from_secs(5),
            )
            .unwrap()
        });
        let (mut conn, req) = loop {
            if let Some(x) = server.poll() {
                break x;
            }
            std::thread::sleep(Duration::from_millis(2));
        };
        assert_eq!(
            req,
            Request::Swap {
                bridge: "rtk0".into(),
                exec: None
            }
        );
        conn.reply(&Reply::Ok {
            message: "done".into(),
        });
        assert_eq!(
            client.join().unwrap(),
            Reply::Ok {
                message: "done".into()
            }
        );

        // garbage gets a specific error, and the server keeps serving
        let p3 = path.clone();
        let bad = std::thread::spawn(move || {
            let mut s = UnixStream::connect(&p3).unwrap();
            s.write_all(b"{\"cmd\":\"fly\"}\n").unwrap();
            let mut r = String::new();
            BufReader::new(s).read_line(&mut r).unwrap();
            r
        });
        let t0 = std::time::Instant::now();
        while !bad.is_finished() && t0.elapsed() < Duration::from_secs(5) {
            assert!(server.poll().is_none());
            std::thread::sleep(Duration::from_millis(2));
        }
        let r = bad.join().unwrap();
        assert!(r.contains("bad request") && r.contains("fly"), "{r}");
        drop(server);
        assert!(!path.exists());
    }

    #[test]
    fn group_mode() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("g.sock");
        let _s = Server::bind(&path, 0o660).unwrap();
        assert_eq!(std::fs::metadata(&path).unwrap().mode() & 0o777, 0o660);
    }
}
