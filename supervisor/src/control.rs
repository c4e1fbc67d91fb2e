//! Operator control over a Unix domain socket: one JSON request line, one JSON reply line.
//! The socket is created with mode 0600 (or 0660 and the viewer group's gid when
//! `[control] viewer_group` / `operator_group` are set) and belongs to the service user;
//! there is no network control surface. Every request is authorised by the peer's
//! kernel-reported credentials (`SO_PEERCRED`, `SO_PEERGROUPS`), see [`Access`].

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
    /// Health bits of the newest heartbeat (`fieldctl_ipc::health`).
    #[serde(default)]
    pub health: Option<u32>,
    /// Samples the process refused as forged or replayed (message authentication).
    #[serde(default)]
    pub auth_refused: u32,
    /// Samples it refused as stale (sealed more than 2 s before receipt).
    #[serde(default)]
    pub auth_stale: u32,
    /// The service of its last refused forgery.
    #[serde(default)]
    pub auth_topic: Option<String>,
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
    /// The flight recorder, if the stack has one.
    #[serde(default)]
    pub recording: Option<RecordingView>,
    /// Intervals between the supervisor's publications of the safety state (wall):
    /// at most `SAFETY_REPUBLISH` (20 ms) plus the tick's lateness.
    #[serde(default)]
    pub safety_republish: Option<HistSummary>,
    /// Safe-stopped: why `fieldctl arm` would be refused now (None: it would be
    /// accepted, or the machine is armed).
    #[serde(default)]
    pub arm: Option<String>,
}

/// The flight recorder as `fieldctl status` shows it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecordingView {
    /// The recorder process's name in the stack.
    pub process: String,
    /// Its segment directory (`--out`), if the args name one.
    pub dir: Option<String>,
    /// The segment being written (from its last status).
    pub file: Option<String>,
    pub bytes_written: u64,
    pub messages: u64,
    /// Samples lost before the recorder got them (seq gaps).
    pub dropped: u64,
    pub write_errors: u64,
    /// Age of its last status, wall ms.
    pub status_age_ms: Option<u64>,
    /// What is wrong with the recording, if anything: the machine runs on, but the
    /// recording has a hole or is not being written.
    pub warning: Option<String>,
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
    /// The replacement's binary (symlink-free) and its SHA-256, when `--exec` was given.
    #[serde(default)]
    pub exec: Option<String>,
    #[serde(default)]
    pub sha256: Option<String>,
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

// ------------------------------------------------------------------ authorisation

/// Who is on the other end of a connection, as the kernel reports it at `connect`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Peer {
    pub pid: i32,
    pub uid: u32,
    pub gid: u32,
    /// Supplementary groups of the connecting process (`SO_PEERGROUPS`; else those of
    /// its uid from the group database).
    pub groups: Vec<u32>,
}

impl Peer {
    fn in_group(&self, gid: u32) -> bool {
        self.gid == gid || self.groups.contains(&gid)
    }
}

/// What a request needs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Level {
    /// Read only: `status`, `latency`.
    View,
    /// Everything that acts on the machine or the run.
    Operate,
}

impl Request {
    /// Reads are `View`; everything else, including requests added later, is `Operate`.
    pub fn level(&self) -> Level {
        match self {
            Request::Status | Request::Latency => Level::View,
            _ => Level::Operate,
        }
    }

    /// The command's name as the CLI spells it.
    pub fn name(&self) -> String {
        serde_json::to_value(self)
            .ok()
            .and_then(|v| v.get("cmd").and_then(|c| c.as_str()).map(str::to_string))
            .unwrap_or_else(|| "request".into())
    }
}

/// A group of the access rules: its name as configured and its gid.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct AccessGroup {
    pub name: String,
    pub gid: u32,
}

/// Who may do what over the socket. Root and the supervisor's own uid may do everything;
/// members of `viewer` may read; members of `operator` may read and act. With no groups,
/// only root and the supervisor's uid.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Access {
    pub own_uid: u32,
    pub viewer: Option<AccessGroup>,
    pub operator: Option<AccessGroup>,
}

impl Access {
    /// The rules of a stack file, for this process's uid; its groups are looked up in
    /// this host's group database (a missing group is an error naming the key).
    pub fn of(cfg: &crate::config::StackConfig) -> Result<Access, crate::config::ConfigError> {
        let g = |field: &str, g: &Option<String>| -> Result<_, crate::config::ConfigError> {
            g.as_deref()
                .map(|name| {
                    crate::config::resolve_group(field, name).map(|g| AccessGroup {
                        name: g.name,
                        gid: g.gid,
                    })
                })
                .transpose()
        };
        Ok(Access {
            own_uid: crate::exec_policy::own_uid(),
            viewer: g("control.viewer_group", &cfg.viewer_group)?,
            operator: g("control.operator_group", &cfg.operator_group)?,
        })
    }

    /// The group the socket file gets (viewers must be able to connect), if any.
    pub fn socket_gid(&self) -> Option<u32> {
        self.viewer
            .as_ref()
            .or(self.operator.as_ref())
            .map(|g| g.gid)
    }

    /// Ok, or the reply's reason, e.g. `swap needs group fieldctl-op; uid 1001 is not a
    /// member`.
    pub fn authorize(&self, peer: &Peer, req: &Request) -> Result<(), String> {
        if peer.uid == 0 || peer.uid == self.own_uid {
            return Ok(());
        }
        let member = |g: &Option<AccessGroup>| g.as_ref().is_some_and(|g| peer.in_group(g.gid));
        let ok = match req.level() {
            Level::View => member(&self.viewer) || member(&self.operator),
            Level::Operate => member(&self.operator),
        };
        if ok {
            return Ok(());
        }
        let cmd = req.name();
        let needs = match (req.level(), &self.viewer, &self.operator) {
            (Level::View, Some(v), Some(o)) => format!("group {} or {}", v.name, o.name),
            (Level::View, Some(g), None) | (_, _, Some(g)) => format!("group {}", g.name),
            (Level::Operate, _, None) | (Level::View, None, None) => {
                return Err(format!(
                    "{cmd} refused: uid {} is neither root nor the supervisor's uid {} \
                     and no [control] {} is configured",
                    peer.uid,
                    self.own_uid,
                    if req.level() == Level::View {
                        "viewer_group"
                    } else {
                        "operator_group"
                    }
                ));
            }
        };
        Err(format!(
            "{cmd} needs {needs}; uid {} is not a member",
            peer.uid
        ))
    }
}

/// `SO_PEERGROUPS` (Linux >= 4.13); the libc crate does not export it for every target.
#[cfg(not(any(target_arch = "sparc", target_arch = "sparc64")))]
const SO_PEERGROUPS: libc::c_int = 59;
#[cfg(any(target_arch = "sparc", target_arch = "sparc64"))]
const SO_PEERGROUPS: libc::c_int = 0x003d;

/// The credentials of the process that connected `stream` (at connect time).
pub fn peer_of(stream: &UnixStream) -> std::io::Result<Peer> {
    use std::os::fd::AsRawFd as _;
    let fd = stream.as_raw_fd();
    let mut cred = libc::ucred {
        pid: 0,
        uid: u32::MAX,
        gid: u32::MAX,
    };
    let mut len = std::mem::size_of::<libc::ucred>() as libc::socklen_t;
    // SAFETY: getsockopt writes at most `len` bytes into `cred`, a live local.
    let rc = unsafe {
        libc::getsockopt(
            fd,
            libc::SOL_SOCKET,
            libc::SO_PEERCRED,
            (&mut cred as *mut libc::ucred).cast(),
            &mut len,
        )
    };
    if rc != 0 {
        return Err(std::io::Error::last_os_error());
    }
    let mut groups = vec![0 as libc::gid_t; 256];
    let mut glen = (groups.len() * std::mem::size_of::<libc::gid_t>()) as libc::socklen_t;
    // SAFETY: getsockopt writes at most `glen` bytes into `groups`' buffer.
    let rc = unsafe {
        libc::getsockopt(
            fd,
            libc::SOL_SOCKET,
            SO_PEERGROUPS,
            groups.as_mut_ptr().cast(),
            &mut glen,
        )
    };
    if rc == 0 {
        groups.truncate(glen as usize / std::mem::size_of::<libc::gid_t>());
    } else {
        groups = groups_of_uid(cred.uid, cred.gid);
    }
    Ok(Peer {
        pid: cred.pid,
        uid: cred.uid,
        gid: cred.gid,
        groups,
    })
}

/// The groups of `uid` from the user and group databases (`getgrouplist`).
fn groups_of_uid(uid: u32, gid: u32) -> Vec<u32> {
    let mut buf = vec![0u8; 16 * 1024];
    // SAFETY: libc::passwd is plain old data; all-zero is a valid value.
    let mut pw: libc::passwd = unsafe { std::mem::zeroed() };
    let mut res: *mut libc::passwd = std::ptr::null_mut();
    // SAFETY: getpwuid_r fills `pw` with pointers into `buf` (its length passed); pw's
    // name is used only below, while buf lives.
    let rc =
        unsafe { libc::getpwuid_r(uid, &mut pw, buf.as_mut_ptr().cast(), buf.len(), &mut res) };
    if rc != 0 || res.is_null() {
        return vec![gid];
    }
    let mut n: libc::c_int = 64;
    loop {
        let mut groups = vec![0 as libc::gid_t; n as usize];
        let cap = n;
        // SAFETY: getgrouplist writes at most `n` gids into `groups` and sets n.
        let rc = unsafe { libc::getgrouplist(pw.pw_name, gid, groups.as_mut_ptr(), &mut n) };
        if rc >= 0 {
            groups.truncate(n as usize);
            return groups;
        }
        if n <= cap {
            n = cap * 2;
        }
        if n > 65_536 {
            return vec![gid];
        }
    }
}

mod serve;
pub use serve::Limits;

/// The control socket, served on its own thread ([`serve`]); the tick takes authorised
/// requests with [`Server::poll`], which never blocks.
pub struct Server {
    path: PathBuf,
    serving: serve::Handle,
    refused: Vec<String>,
    /// Requests taken off the channel by [`Server::take_refused`], for `poll`.
    pending: std::collections::VecDeque<(Conn, Request)>,
}

fn sock_err(path: &Path, e: impl std::fmt::Display) -> ControlError {
    ControlError::Socket {
        path: path.display().to_string(),
        reason: e.to_string(),
    }
}

impl Server {
    /// Binds the socket with `mode`; replaces a stale socket file, refuses a live one.
    /// Only root and this process's uid are let in (see [`Server::bind_with`]).
    pub fn bind(path: &Path, mode: u32) -> Result<Self, ControlError> {
        Self::bind_with(
            path,
            mode,
            Access {
                own_uid: crate::exec_policy::own_uid(),
                viewer: None,
                operator: None,
            },
        )
    }

    /// Binds the socket with `mode` and the access rules; with a viewer (else operator)
    /// group the socket and its directory get that group (mode 0660 and 0750), so its
    /// members can connect. Every request is then authorised by the peer's credentials.
    pub fn bind_with(path: &Path, mode: u32, access: Access) -> Result<Self, ControlError> {
        Self::bind_limited(path, mode, access, Limits::default())
    }

    /// As [`Server::bind_with`], with the serving thread's bounds.
    pub fn bind_limited(
        path: &Path,
        mode: u32,
        access: Access,
        limits: Limits,
    ) -> Result<Self, ControlError> {
        let gid = access.socket_gid();
        if let Some(dir) = path.parent()
            && !dir.as_os_str().is_empty()
        {
            std::fs::create_dir_all(dir).map_err(|e| sock_err(dir, e))?;
            // connecting needs search permission on the directory, never write
            let dmode = 0o700 | if mode & 0o060 != 0 { 0o050 } else { 0 };
            if let Some(g) = gid {
                chgrp(dir, g).map_err(|e| sock_err(dir, e))?;
            }
            let _ = std::fs::set_permissions(dir, std::fs::Permissions::from_mode(dmode));
        }
        if path.exists() {
            if UnixStream::connect(path).is_ok() {
                return Err(ControlError::InUse(path.display().to_string()));
            }
            std::fs::remove_file(path).map_err(|e| sock_err(path, e))?;
        }
        // umask so that the socket never exists with wider permissions, even briefly:
        // owner only until it has its group
        // SAFETY: umask has no preconditions; restored right after bind.
        let old = unsafe { libc::umask(0o177) };
        let bound = UnixListener::bind(path);
        // SAFETY: as above.
        unsafe { libc::umask(old) };
        let listener = bound.map_err(|e| sock_err(path, e))?;
        if let Some(g) = gid {
            chgrp(path, g).map_err(|e| sock_err(path, e))?;
        }
        std::fs::set_permissions(path, std::fs::Permissions::from_mode(mode))
            .map_err(|e| sock_err(path, e))?;
        listener
            .set_nonblocking(true)
            .map_err(|e| sock_err(path, e))?;
        let serving = serve::start(listener, access, limits).map_err(|e| sock_err(path, e))?;
        Ok(Server {
            path: path.to_path_buf(),
            serving,
            refused: Vec::new(),
            pending: std::collections::VecDeque::new(),
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Log lines of the requests and connections refused so far and not yet taken
    /// (who, what, why).
    pub fn take_refused(&mut self) -> Vec<String> {
        while let Ok(ev) = self.serving.events.try_recv() {
            match ev {
                serve::Event::Request(conn, req) => self.pending.push_back((conn, req)),
                serve::Event::Refused(line) => self.refused.push(line),
            }
        }
        std::mem::take(&mut self.refused)
    }

    /// The next authorised request, if one is waiting; never blocks. Malformed,
    /// unauthorised and over-limit requests were answered by the serving thread (the
    /// refusals are kept for [`Server::take_refused`]).
    pub fn poll(&mut self) -> Option<(Conn, Request)> {
        if let Some(x) = self.pending.pop_front() {
            return Some(x);
        }
        loop {
            match self.serving.events.try_recv().ok()? {
                serve::Event::Request(conn, req) => return Some((conn, req)),
                serve::Event::Refused(line) => self.refused.push(line),
            }
        }
    }
}

/// Gives `path` to group `gid` (owner unchanged).
fn chgrp(path: &Path, gid: u32) -> std::io::Result<()> {
    let c = std::ffi::CString::new(std::os::unix::ffi::OsStrExt::as_bytes(path.as_os_str()))
        .map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidInput, e))?;
    // SAFETY: chown(2) on a NUL-terminated path; uid -1 leaves the owner unchanged.
    if unsafe { libc::chown(c.as_ptr(), u32::MAX, gid) } != 0 {
        let e = std::io::Error::last_os_error();
        return Err(std::io::Error::new(
            e.kind(),
            format!(
                "cannot give it to gid {gid}: {e} (the supervisor's user must be a member of \
                 that group: SupplementaryGroups= in the unit)"
            ),
        ));
    }
    Ok(())
}

impl Drop for Server {
    fn drop(&mut self) {
        // `serving` stops and joins its thread when dropped (after this body): the
        // socket file goes first, so nobody connects to a listener about to close
        let _ = std::fs::remove_file(&self.path);
    }
}

/// A client connection waiting for its reply (the reply is written by the serving
/// thread). Dropped without a reply, the connection is closed.
pub struct Conn {
    id: u64,
    peer: Option<Peer>,
    out: Option<std::sync::mpsc::Sender<serve::Outgoing>>,
    waker: Option<std::sync::Arc<serve::Waker>>,
}

impl Conn {
    /// Who sent the request.
    pub fn peer(&self) -> Option<&Peer> {
        self.peer.as_ref()
    }

    /// Hands the reply to the serving thread (never blocks); a second reply is ignored.
    pub fn reply(&mut self, r: &Reply) {
        self.send(Some(serve::line(r)));
    }

    fn send(&mut self, bytes: Option<Vec<u8>>) {
        if let Some(out) = self.out.take() {
            let _ = out.send((self.id, bytes));
            if let Some(w) = &self.waker {
                w.wake();
            }
        }
    }
}

impl Drop for Conn {
    fn drop(&mut self) {
        self.send(None);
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
    use std::io::Read as _;
    use std::os::unix::fs::MetadataExt;

    #[test]
    fn socket_mode_and_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("sub/x.sock");
        let mut server = Server::bind(&path, 0o600).unwrap();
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

    /// Polls the server until a request comes (each `poll` must return at once, whoever
    /// else is connected) or `bound` passes.
    fn next_request(server: &mut Server, bound: Duration) -> Option<(Conn, Request)> {
        let t0 = std::time::Instant::now();
        while t0.elapsed() < bound {
            let p0 = std::time::Instant::now();
            let got = server.poll();
            // generous: the old in-tick reading took 200 ms per silent client
            assert!(p0.elapsed() < Duration::from_millis(100), "poll blocked");
            if got.is_some() {
                return got;
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        None
    }

    fn read_reply(s: UnixStream) -> String {
        s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        let mut r = String::new();
        BufReader::new(s).read_line(&mut r).unwrap();
        r
    }

    #[test]
    fn silent_and_slow_clients_never_hold_up_the_tick_or_other_clients() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("s.sock");
        let mut server = Server::bind(&path, 0o600).unwrap();
        let silent: Vec<_> = (0..5)
            .map(|_| UnixStream::connect(&path).unwrap())
            .collect();
        let mut slow = UnixStream::connect(&path).unwrap();
        slow.write_all(b"{\"cmd\":").unwrap();
        let p2 = path.clone();
        let client = std::thread::spawn(move || {
            request(&p2, &Request::Status, Duration::from_secs(5)).unwrap()
        });
        let (mut conn, req) = next_request(&mut server, Duration::from_secs(5)).expect("served");
        assert_eq!(req, Request::Status);
        conn.reply(&Reply::Ok {
            message: "fine".into(),
        });
        assert_eq!(
            client.join().unwrap(),
            Reply::Ok {
                message: "fine".into()
            }
        );
        // the slow one completes its request later and is served too
        slow.write_all(b"\"stop\"}\n").unwrap();
        let (conn, req) = next_request(&mut server, Duration::from_secs(5)).expect("slow one");
        assert_eq!(req, Request::Stop);
        // dropped without a reply: the client sees the connection closed, not a hang
        drop(conn);
        slow.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        let mut rest = Vec::new();
        assert_eq!(slow.read_to_end(&mut rest).unwrap(), 0);
        drop(silent);
    }

    #[test]
    fn over_limit_clients_and_requests_are_refused_with_a_reason() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("l.sock");
        let limits = Limits {
            max_clients: 2,
            max_request_bytes: 64,
            request_deadline: Duration::from_millis(300),
            reply_deadline: Duration::from_secs(5),
        };
        let own = crate::exec_policy::own_uid();
        let access = Access {
            own_uid: own,
            viewer: None,
            operator: None,
        };
        let mut server = Server::bind_limited(&path, 0o600, access, limits).unwrap();
        // a request line longer than the limit
        let mut big = UnixStream::connect(&path).unwrap();
        big.write_all(&[b'x'; 100]).unwrap();
        let r = read_reply(big);
        assert!(r.contains("longer than 64 bytes"), "{r}");
        // two silent clients fill the slots: a third is refused at once, named
        let a = UnixStream::connect(&path).unwrap();
        let b = UnixStream::connect(&path).unwrap();
        let t0 = std::time::Instant::now();
        let r = loop {
            // the first two may not be accepted yet: retry until the refusal comes
            let c = UnixStream::connect(&path).unwrap();
            c.set_read_timeout(Some(Duration::from_millis(100)))
                .unwrap();
            let mut r = String::new();
            let _ = BufReader::new(c).read_line(&mut r);
            if r.contains("too many") || t0.elapsed() > Duration::from_secs(5) {
                break r;
            }
        };
        assert!(
            r.contains("too many control clients: 2 connected (at most 2)"),
            "{r}"
        );
        // silent past the request deadline: told so and closed, the slots free again
        for s in [a, b] {
            let r = read_reply(s);
            assert!(r.contains("no complete request line within 0.3 s"), "{r}");
        }
        let p2 = path.clone();
        let client = std::thread::spawn(move || {
            request(&p2, &Request::Latency, Duration::from_secs(5)).unwrap()
        });
        let (mut conn, req) = next_request(&mut server, Duration::from_secs(5)).expect("served");
        assert_eq!(req, Request::Latency);
        conn.reply(&Reply::Ok {
            message: "ok".into(),
        });
        assert!(matches!(client.join().unwrap(), Reply::Ok { .. }));
        let log = server.take_refused();
        assert!(
            log.iter()
                .any(|l| l.contains("refused a connection from uid")),
            "{log:?}"
        );
    }

    fn access() -> Access {
        Access {
            own_uid: 990,
            viewer: Some(AccessGroup {
                name: "fieldctl-view".into(),
                gid: 2001,
            }),
            operator: Some(AccessGroup {
                name: "fieldctl-op".into(),
                gid: 2002,
            }),
        }
    }

    fn peer(uid: u32, gid: u32, groups: &[u32]) -> Peer {
        Peer {
            pid: 4242,
            uid,
            gid,
            groups: groups.to_vec(),
        }
    }

    fn swap() -> Request {
        Request::Swap {
            bridge: "rtk0".into(),
            exec: None,
        }
    }

    #[test]
    fn authorisation_by_peer_credentials() {
        let a = access();
        // root and the supervisor's own uid: everything
        for p in [peer(0, 0, &[]), peer(990, 990, &[])] {
            for r in [
                Request::Status,
                Request::Arm,
                Request::Stop,
                swap(),
                Request::Shutdown,
            ] {
                assert_eq!(a.authorize(&p, &r), Ok(()), "{p:?} {r:?}");
            }
        }
        // a viewer (supplementary group) reads, and may not act
        let viewer = peer(1001, 1001, &[1001, 2001]);
        assert_eq!(a.authorize(&viewer, &Request::Status), Ok(()));
        assert_eq!(a.authorize(&viewer, &Request::Latency), Ok(()));
        assert_eq!(
            a.authorize(&viewer, &swap()),
            Err("swap needs group fieldctl-op; uid 1001 is not a member".into())
        );
        assert_eq!(
            a.authorize(&viewer, &Request::Arm),
            Err("arm needs group fieldctl-op; uid 1001 is not a member".into())
        );
        // an operator (here as primary group) reads and acts
        let op = peer(1002, 2002, &[]);
        for r in [
            Request::Status,
            Request::Arm,
            Request::Stop,
            swap(),
            Request::Shutdown,
        ] {
            assert_eq!(a.authorize(&op, &r), Ok(()), "{r:?}");
        }
        // anyone else: not even status
        let other = peer(1003, 1003, &[1003, 27]);
        assert_eq!(
            a.authorize(&other, &Request::Status),
            Err("status needs group fieldctl-view or fieldctl-op; uid 1003 is not a member".into())
        );
        // no groups configured: root and the supervisor's uid only
        let none = Access {
            own_uid: 990,
            viewer: None,
            operator: None,
        };
        assert_eq!(none.authorize(&peer(0, 0, &[]), &swap()), Ok(()));
        let e = none.authorize(&op, &Request::Status).unwrap_err();
        assert!(
            e.contains("status refused: uid 1002") && e.contains("viewer_group"),
            "{e}"
        );
        let e = none.authorize(&op, &Request::Stop).unwrap_err();
        assert!(e.contains("operator_group"), "{e}");
        assert_eq!(Request::Shutdown.level(), Level::Operate);
        assert_eq!(swap().name(), "swap");
    }

    #[test]
    fn real_socket_reads_the_peers_credentials_and_refuses_with_a_reason() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.sock");
        let own = crate::exec_policy::own_uid();
        // a supervisor whose own uid is not ours, with groups we are not in: the test
        // process (root or not) is then an outsider unless it is root
        let mut server = Server::bind_with(
            &path,
            0o600,
            Access {
                own_uid: own.wrapping_add(12345),
                viewer: None,
                operator: Some(AccessGroup {
                    name: "nobody-op".into(),
                    gid: 4_000_000_000,
                }),
            },
        )
        .unwrap();
        let p2 = path.clone();
        let client = std::thread::spawn(move || {
            request(&p2, &Request::Stop, Duration::from_secs(5)).unwrap()
        });
        let t0 = std::time::Instant::now();
        let mut got = None;
        while !client.is_finished() && t0.elapsed() < Duration::from_secs(5) {
            if let Some((mut c, r)) = server.poll() {
                let p = c.peer().cloned().unwrap();
                c.reply(&Reply::Ok {
                    message: "stopped".into(),
                });
                got = Some((p, r));
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        let reply = client.join().unwrap();
        // SAFETY: getgid/getpid have no preconditions.
        let (gid, pid) = unsafe { (libc::getgid(), libc::getpid()) };
        if own == 0 {
            // root is always let in, with its real credentials
            let (p, r) = got.expect("root's request passed");
            assert_eq!((p.uid, p.gid, p.pid), (0, gid, pid));
            assert_eq!(r, Request::Stop);
            assert!(matches!(reply, Reply::Ok { .. }), "{reply:?}");
        } else {
            assert!(got.is_none());
            assert_eq!(
                reply,
                Reply::Error {
                    message: format!("stop needs group nobody-op; uid {own} is not a member")
                }
            );
            let log = server.take_refused();
            assert!(
                log[0].contains(&format!("uid {own} gid {gid} (pid {pid})")),
                "{log:?}"
            );
        }
        // the credentials as read from a real connection (a listener of our own: the
        // server's is its serving thread's)
        let raw = dir.path().join("raw.sock");
        let listener = UnixListener::bind(&raw).unwrap();
        let s2 = UnixStream::connect(&raw).unwrap();
        let (srv, _) = listener.accept().unwrap();
        let p = peer_of(&srv).unwrap();
        assert_eq!((p.uid, p.gid, p.pid), (own, gid, pid));
        // SAFETY: getgroups with size 0 returns the count only.
        let n = unsafe { libc::getgroups(0, std::ptr::null_mut()) };
        let mut mine = vec![0 as libc::gid_t; n.max(0) as usize];
        // SAFETY: writes at most n gids into mine.
        let n = unsafe { libc::getgroups(n, mine.as_mut_ptr()) };
        mine.truncate(n.max(0) as usize);
        for g in &mine {
            assert!(p.groups.contains(g), "{g} missing in {:?}", p.groups);
        }
        drop(s2);
    }

    #[test]
    fn group_socket_gets_the_group_and_a_searchable_directory() {
        let dir = tempfile::tempdir().unwrap();
        let sub = dir.path().join("run");
        let path = sub.join("c.sock");
        // SAFETY: getgid has no preconditions.
        let gid = unsafe { libc::getgid() };
        let a = Access {
            own_uid: crate::exec_policy::own_uid(),
            viewer: Some(AccessGroup {
                name: "mine".into(),
                gid,
            }),
            operator: None,
        };
        let _s = Server::bind_with(&path, 0o660, a).unwrap();
        let m = std::fs::metadata(&path).unwrap();
        assert_eq!((m.mode() & 0o777, m.gid()), (0o660, gid));
        let d = std::fs::metadata(&sub).unwrap();
        // group may search and list, never write (it could replace the socket)
        assert_eq!((d.mode() & 0o777, d.gid()), (0o750, gid));
    }

    #[test]
    fn group_mode() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("g.sock");
        let _s = Server::bind(&path, 0o660).unwrap();
        assert_eq!(std::fs::metadata(&path).unwrap().mode() & 0o777, 0o660);
        assert_eq!(std::fs::metadata(dir.path()).unwrap().mode() & 0o777, 0o750);
    }
}
