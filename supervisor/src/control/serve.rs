//! The control socket's own thread: it accepts connections, reads each request line with
//! non-blocking I/O under `poll(2)`, checks the peer's credentials, and hands authorised
//! requests to the supervisor's tick through a bounded channel; the tick's replies come
//! back through a channel and are written here. The tick therefore never reads, writes
//! or waits on a client: a client that connects and sends nothing, or one byte a second,
//! costs the tick nothing (it used to cost a 200 ms read timeout per connection).
//!
//! Bounds (all wall time): at most [`Limits::max_clients`] connections at once (one more
//! is answered `too many control clients` and closed), a request line of at most
//! [`Limits::max_request_bytes`] bytes, complete within [`Limits::request_deadline`] of
//! the connect; a reply the client does not take within [`Limits::reply_deadline`] is
//! dropped with the connection.

use std::io::{ErrorKind, Read as _, Write as _};
use std::os::fd::AsRawFd as _;
use std::os::unix::net::{UnixListener, UnixStream};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, Sender, SyncSender, TrySendError};
use std::time::{Duration, Instant};

use super::{Access, Conn, Peer, Reply, Request, peer_of};

/// What the serving thread bounds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    /// Connections served at once (reading, waiting for the tick, or being answered).
    pub max_clients: usize,
    /// Longest request line, bytes (newline included).
    pub max_request_bytes: usize,
    /// A request line must be complete this long after the connect.
    pub request_deadline: Duration,
    /// A reply must be taken by the client within this long.
    pub reply_deadline: Duration,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_clients: 32,
            max_request_bytes: 64 * 1024,
            request_deadline: Duration::from_secs(10),
            reply_deadline: Duration::from_secs(5),
        }
    }
}

/// From the serving thread to the tick.
pub(super) enum Event {
    Request(Conn, Request),
    /// A refused request or connection, for the audit log.
    Refused(String),
}

/// From a [`Conn`] to the serving thread: the reply's bytes, or `None` (dropped without a
/// reply: close the connection).
pub(super) type Outgoing = (u64, Option<Vec<u8>>);

/// Wakes the serving thread out of `poll(2)` (a non-blocking socket pair; a full pipe
/// means a wake-up is pending already).
#[derive(Debug)]
pub(super) struct Waker {
    tx: UnixStream,
}

impl Waker {
    pub(super) fn wake(&self) {
        let _ = (&self.tx).write(&[1]);
    }
}

/// The tick's side of a running serving thread.
pub(super) struct Handle {
    pub(super) events: Receiver<Event>,
    pub(super) waker: Arc<Waker>,
    pub(super) stop: Arc<AtomicBool>,
    pub(super) thread: Option<std::thread::JoinHandle<()>>,
}

impl Drop for Handle {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Release);
        self.waker.wake();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

enum State {
    /// Reading the request line: bytes so far.
    Reading(Vec<u8>),
    /// Handed to the tick; its reply is awaited.
    Waiting,
    /// Writing a reply: bytes and how many are written.
    Writing(Vec<u8>, usize),
}

struct Client {
    id: u64,
    stream: UnixStream,
    peer: std::io::Result<Peer>,
    since: Instant,
    state: State,
}

/// Starts the serving thread on `listener` (non-blocking already).
pub(super) fn start(
    listener: UnixListener,
    access: Access,
    limits: Limits,
) -> std::io::Result<Handle> {
    let (wake_tx, wake_rx) = UnixStream::pair()?;
    wake_tx.set_nonblocking(true)?;
    wake_rx.set_nonblocking(true)?;
    let waker = Arc::new(Waker { tx: wake_tx });
    // one slot per client plus the refusals of a burst: a full channel refuses
    let (ev_tx, ev_rx) = std::sync::mpsc::sync_channel(limits.max_clients + 16);
    let (out_tx, out_rx) = std::sync::mpsc::channel();
    let stop = Arc::new(AtomicBool::new(false));
    let mut srv = Serving {
        listener,
        access,
        limits,
        wake_rx,
        events: ev_tx,
        out_tx,
        out_rx,
        waker: waker.clone(),
        stop: stop.clone(),
        clients: Vec::new(),
        next_id: 0,
    };
    let thread = std::thread::Builder::new()
        .name("control".into())
        .spawn(move || srv.run())?;
    Ok(Handle {
        events: ev_rx,
        waker,
        stop,
        thread: Some(thread),
    })
}

struct Serving {
    listener: UnixListener,
    access: Access,
    limits: Limits,
    wake_rx: UnixStream,
    events: SyncSender<Event>,
    out_tx: Sender<Outgoing>,
    out_rx: Receiver<Outgoing>,
    waker: Arc<Waker>,
    stop: Arc<AtomicBool>,
    clients: Vec<Client>,
    next_id: u64,
}

impl Serving {
    fn run(&mut self) {
        let mut fds: Vec<libc::pollfd> = Vec::new();
        while !self.stop.load(Ordering::Acquire) {
            fds.clear();
            let pfd = |fd, events| libc::pollfd {
                fd,
                events,
                revents: 0,
            };
            fds.push(pfd(self.listener.as_raw_fd(), libc::POLLIN));
            fds.push(pfd(self.wake_rx.as_raw_fd(), libc::POLLIN));
            for c in &self.clients {
                // a waiting client is not polled at all: its hang-up would be reported
                // (POLLHUP) on every round until the tick answers
                let (fd, ev) = match c.state {
                    State::Reading(_) => (c.stream.as_raw_fd(), libc::POLLIN),
                    State::Waiting => (-1, 0),
                    State::Writing(..) => (c.stream.as_raw_fd(), libc::POLLOUT),
                };
                fds.push(pfd(fd, ev));
            }
            let timeout = self.next_deadline().map_or(1000, |d| {
                d.saturating_duration_since(Instant::now())
                    .as_millis()
                    .clamp(1, 1000) as libc::c_int
            });
            // SAFETY: the pointer and length describe the live vector of pollfds.
            unsafe { libc::poll(fds.as_mut_ptr(), fds.len() as libc::nfds_t, timeout) };
            let mut sink = [0u8; 64];
            while matches!((&self.wake_rx).read(&mut sink), Ok(n) if n > 0) {}
            self.take_replies();
            self.accept();
            self.service();
        }
    }

    fn next_deadline(&self) -> Option<Instant> {
        self.clients
            .iter()
            .filter_map(|c| match c.state {
                State::Reading(_) => Some(c.since + self.limits.request_deadline),
                State::Writing(..) => Some(c.since + self.limits.reply_deadline),
                State::Waiting => None,
            })
            .min()
    }

    fn take_replies(&mut self) {
        while let Ok((id, bytes)) = self.out_rx.try_recv() {
            let Some(i) = self.clients.iter().position(|c| c.id == id) else {
                continue;
            };
            match bytes {
                Some(b) => {
                    let c = &mut self.clients[i];
                    c.state = State::Writing(b, 0);
                    // the reply deadline counts from here
                    c.since = Instant::now();
                }
                None => {
                    self.clients.swap_remove(i);
                }
            }
        }
    }

    fn accept(&mut self) {
        loop {
            let stream = match self.listener.accept() {
                Ok((s, _)) => s,
                Err(e) if e.kind() == ErrorKind::Interrupted => continue,
                Err(_) => return,
            };
            if stream.set_nonblocking(true).is_err() {
                continue;
            }
            let peer = peer_of(&stream);
            if self.clients.len() >= self.limits.max_clients {
                let message = format!(
                    "too many control clients: {} connected (at most {}); try again",
                    self.clients.len(),
                    self.limits.max_clients
                );
                let who = match &peer {
                    Ok(p) => format!("uid {} gid {} (pid {})", p.uid, p.gid, p.pid),
                    Err(_) => "an unknown peer".into(),
                };
                self.refuse_log(format!(
                    "control: refused a connection from {who}: {message}"
                ));
                // best effort: the socket's buffer takes one short line
                let _ = (&stream).write(&line(&Reply::Error { message }));
                continue;
            }
            self.next_id += 1;
            self.clients.push(Client {
                id: self.next_id,
                stream,
                peer,
                since: Instant::now(),
                state: State::Reading(Vec::new()),
            });
        }
    }

    fn refuse_log(&self, msg: String) {
        // a full channel (the tick is far behind) loses the log line, never blocks
        let _ = self.events.try_send(Event::Refused(msg));
    }

    fn service(&mut self) {
        let now = Instant::now();
        let mut i = 0;
        while i < self.clients.len() {
            let keep = match self.clients[i].state {
                State::Reading(_) => self.read(i, now),
                State::Waiting => true,
                State::Writing(..) => self.write(i, now),
            };
            if keep {
                i += 1;
            } else {
                self.clients.swap_remove(i);
            }
        }
    }

    /// Reads what arrived; on a complete line, judges it. False: close the connection.
    fn read(&mut self, i: usize, now: Instant) -> bool {
        enum Next {
            Keep,
            Close,
            Answer(String),
            Judge(String),
        }
        let max = self.limits.max_request_bytes;
        let deadline = self.limits.request_deadline;
        let c = &mut self.clients[i];
        let since = c.since;
        let State::Reading(got) = &mut c.state else {
            return true;
        };
        let mut buf = [0u8; 4096];
        let mut eof = false;
        loop {
            match (&c.stream).read(&mut buf) {
                Ok(0) => {
                    eof = true;
                    break;
                }
                Ok(n) => {
                    got.extend_from_slice(&buf[..n]);
                    if got.len() > max || got.contains(&b'\n') {
                        break;
                    }
                }
                Err(e) if e.kind() == ErrorKind::Interrupted => {}
                Err(e) if e.kind() == ErrorKind::WouldBlock => break,
                Err(_) => return false,
            }
        }
        let lossy = |b: &[u8]| String::from_utf8_lossy(b).into_owned();
        let next = match got.iter().position(|&b| b == b'\n') {
            Some(n) if n < max => Next::Judge(lossy(&got[..n])),
            _ if got.len() >= max => {
                Next::Answer(format!("request refused: longer than {max} bytes"))
            }
            // a client may send its request and shut its side down without a newline
            None if eof && !got.is_empty() => Next::Judge(lossy(got)),
            None if eof => Next::Close,
            None if now.duration_since(since) > deadline => Next::Answer(format!(
                "request refused: no complete request line within {:.1} s of connecting",
                deadline.as_secs_f64()
            )),
            _ => Next::Keep,
        };
        match next {
            Next::Keep => {}
            Next::Close => return false,
            Next::Answer(message) => self.answer(i, &Reply::Error { message }),
            Next::Judge(text) => self.judge(i, text.trim()),
        }
        true
    }

    /// Parses and authorises one request: to the tick, or answered here.
    fn judge(&mut self, i: usize, text: &str) {
        let req = match serde_json::from_str::<Request>(text) {
            Ok(r) => r,
            Err(e) => {
                let message = format!("bad request: {e}");
                self.answer(i, &Reply::Error { message });
                return;
            }
        };
        let c = &self.clients[i];
        let verdict = match &c.peer {
            Err(e) => Err(format!(
                "{} refused: cannot read the peer's credentials: {e}",
                req.name()
            )),
            Ok(p) => self.access.authorize(p, &req),
        };
        if let Err(message) = verdict {
            self.refuse_log(match &c.peer {
                Ok(p) => format!(
                    "control: refused {} from uid {} gid {} (pid {}): {message}",
                    req.name(),
                    p.uid,
                    p.gid,
                    p.pid
                ),
                Err(_) => format!("control: {message}"),
            });
            self.answer(i, &Reply::Error { message });
            return;
        }
        let conn = Conn {
            id: c.id,
            peer: c.peer.as_ref().ok().cloned(),
            out: Some(self.out_tx.clone()),
            waker: Some(self.waker.clone()),
        };
        match self.events.try_send(Event::Request(conn, req)) {
            Ok(()) => self.clients[i].state = State::Waiting,
            Err(TrySendError::Full(Event::Request(mut conn, _))) => {
                // answered here; the Conn must not also close it
                conn.out = None;
                let message = "request refused: the supervisor is busy (too many requests \
                               queued); try again"
                    .to_string();
                self.answer(i, &Reply::Error { message });
            }
            Err(_) => self.stop.store(true, Ordering::Release),
        }
    }

    /// Queues a reply written here (the next `poll` finds the socket writable).
    fn answer(&mut self, i: usize, r: &Reply) {
        let c = &mut self.clients[i];
        c.state = State::Writing(line(r), 0);
        c.since = Instant::now();
    }

    /// Writes what the socket takes. False: done (or failed, or too late): close.
    fn write(&mut self, i: usize, now: Instant) -> bool {
        let deadline = self.limits.reply_deadline;
        let c = &mut self.clients[i];
        let State::Writing(bytes, off) = &mut c.state else {
            return true;
        };
        while *off < bytes.len() {
            match (&c.stream).write(&bytes[*off..]) {
                Ok(0) => return false,
                Ok(n) => *off += n,
                Err(e) if e.kind() == ErrorKind::Interrupted => {}
                Err(e) if e.kind() == ErrorKind::WouldBlock => {
                    return now.duration_since(c.since) <= deadline;
                }
                Err(_) => return false,
            }
        }
        false
    }
}

/// One reply as its JSON line.
pub(super) fn line(r: &Reply) -> Vec<u8> {
    let mut s = serde_json::to_string(r).unwrap_or_else(|e| {
        format!("{{\"reply\":\"error\",\"message\":\"reply not encodable: {e}\"}}")
    });
    s.push('\n');
    s.into_bytes()
}
