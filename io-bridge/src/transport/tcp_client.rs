//! TCP client side: plain [`TcpLink`], the stop-aware connect, and the managed
//! [`TcpClientLink`] that reconnects with exponential [`Backoff`].

use std::io;
use std::net::{SocketAddr, TcpStream, ToSocketAddrs};
use std::os::fd::{AsFd, AsRawFd, FromRawFd, OwnedFd};
use std::time::{Duration, Instant};

use super::{Link, ReadOutcome, Readiness, TransportError, fd_read, fd_write_all, wait_fd};

/// Exponential back-off between reconnect attempts: `initial`, doubled after
/// each failure, capped at `max`; back to `initial` after a success.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Backoff {
    pub initial: Duration,
    pub max: Duration,
    current: Duration,
}

impl Backoff {
    pub fn new(initial: Duration, max: Duration) -> Self {
        let initial = initial.max(Duration::from_millis(1));
        let max = max.max(initial);
        Self {
            initial,
            max,
            current: initial,
        }
    }
    /// Delay to wait after a failure; advances the sequence.
    pub fn next_delay(&mut self) -> Duration {
        let d = self.current;
        self.current = (self.current * 2).min(self.max);
        d
    }
    pub fn reset(&mut self) {
        self.current = self.initial;
    }
}

/// A connected TCP stream as a plain [`Link`] (no reconnect).
pub struct TcpLink {
    pub(super) stream: TcpStream,
    peer: SocketAddr,
    closed: bool,
}

impl TcpLink {
    pub fn new(stream: TcpStream) -> Result<Self, TransportError> {
        let peer = stream.peer_addr()?;
        stream.set_nonblocking(true)?;
        // Small frames, latency matters more than throughput.
        stream.set_nodelay(true)?;
        Ok(Self {
            stream,
            peer,
            closed: false,
        })
    }
    pub fn peer(&self) -> SocketAddr {
        self.peer
    }
}

impl Link for TcpLink {
    fn read_timeout(
        &mut self,
        buf: &mut [u8],
        timeout: Duration,
    ) -> Result<ReadOutcome, TransportError> {
        if self.closed {
            return Ok(ReadOutcome::Closed);
        }
        let r = fd_read(&mut self.stream, buf, timeout)?;
        if r == ReadOutcome::Closed {
            self.closed = true;
        }
        Ok(r)
    }
    fn write_all_timeout(&mut self, data: &[u8], timeout: Duration) -> Result<(), TransportError> {
        if self.closed {
            return Err(TransportError::NotConnected);
        }
        let r = fd_write_all(&mut self.stream, data, timeout);
        if matches!(r, Err(TransportError::NotConnected)) {
            self.closed = true;
        }
        r
    }
    fn is_connected(&self) -> bool {
        !self.closed
    }
    fn describe(&self) -> String {
        format!("tcp {}", self.peer)
    }
}

/// `TcpStream::connect_timeout`, but a termination request of the process
/// ([`fieldctl_app::signals`]) ends the attempt within [`fieldctl_app::signals::MAX_WAIT`]
/// (as `Interrupted`): a connect towards a peer that does not answer may take the whole
/// `connect_timeout_ms` (up to 60 s), longer than the supervisor's SIGTERM grace.
/// Same handshake as std's: one non-blocking connect, then `poll(2)` for writability.
pub fn connect_timeout_or_stop(addr: &SocketAddr, timeout: Duration) -> io::Result<TcpStream> {
    let family = match addr {
        SocketAddr::V4(_) => libc::AF_INET,
        SocketAddr::V6(_) => libc::AF_INET6,
    };
    // SAFETY: socket(2) with constant arguments; the fd is owned at once.
    let raw = unsafe {
        libc::socket(
            family,
            libc::SOCK_STREAM | libc::SOCK_NONBLOCK | libc::SOCK_CLOEXEC,
            0,
        )
    };
    if raw < 0 {
        return Err(io::Error::last_os_error());
    }
    // SAFETY: `raw` is a fresh descriptor nobody else owns.
    let fd = unsafe { OwnedFd::from_raw_fd(raw) };
    // SAFETY: zeroed sockaddr_storage is valid; we fill the family's fields below.
    let mut ss: libc::sockaddr_storage = unsafe { std::mem::zeroed() };
    let len = match addr {
        SocketAddr::V4(a) => {
            // SAFETY: sockaddr_storage is large and aligned enough for sockaddr_in.
            let sin = unsafe { &mut *(&raw mut ss).cast::<libc::sockaddr_in>() };
            sin.sin_family = libc::AF_INET as libc::sa_family_t;
            sin.sin_port = a.port().to_be();
            sin.sin_addr.s_addr = u32::from_ne_bytes(a.ip().octets());
            std::mem::size_of::<libc::sockaddr_in>()
        }
        SocketAddr::V6(a) => {
            // SAFETY: sockaddr_storage is large and aligned enough for sockaddr_in6.
            let sin6 = unsafe { &mut *(&raw mut ss).cast::<libc::sockaddr_in6>() };
            sin6.sin6_family = libc::AF_INET6 as libc::sa_family_t;
            sin6.sin6_port = a.port().to_be();
            sin6.sin6_addr.s6_addr = a.ip().octets();
            sin6.sin6_flowinfo = a.flowinfo();
            sin6.sin6_scope_id = a.scope_id();
            std::mem::size_of::<libc::sockaddr_in6>()
        }
    } as libc::socklen_t;
    // SAFETY: `ss` holds a valid address of `len` bytes; the fd is open.
    let r = unsafe { libc::connect(fd.as_raw_fd(), (&raw const ss).cast(), len) };
    if r != 0 {
        let e = io::Error::last_os_error();
        if e.raw_os_error() != Some(libc::EINPROGRESS) {
            return Err(e);
        }
        let deadline = Instant::now() + timeout;
        loop {
            if fieldctl_app::signals::terminate_requested() {
                return Err(io::Error::new(
                    io::ErrorKind::Interrupted,
                    "connect abandoned: termination requested",
                ));
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(io::Error::new(
                    io::ErrorKind::TimedOut,
                    "connection timed out",
                ));
            }
            match wait_fd(fd.as_fd(), true, left.min(fieldctl_app::signals::MAX_WAIT))? {
                Readiness::TimedOut => continue,
                Readiness::Ready | Readiness::HungUp => break,
            }
        }
        let mut err: libc::c_int = 0;
        let mut elen = std::mem::size_of::<libc::c_int>() as libc::socklen_t;
        // SAFETY: SO_ERROR into a c_int of the given length.
        let r = unsafe {
            libc::getsockopt(
                fd.as_raw_fd(),
                libc::SOL_SOCKET,
                libc::SO_ERROR,
                (&raw mut err).cast(),
                &mut elen,
            )
        };
        if r != 0 {
            return Err(io::Error::last_os_error());
        }
        if err != 0 {
            return Err(io::Error::from_raw_os_error(err));
        }
    }
    let stream = TcpStream::from(fd);
    // std's connect_timeout hands back a blocking stream; so do we
    stream.set_nonblocking(false)?;
    Ok(stream)
}

pub(super) fn resolve(addr: &str) -> Result<Vec<SocketAddr>, TransportError> {
    let v: Vec<SocketAddr> = addr
        .to_socket_addrs()
        .map_err(|e| TransportError::Resolve {
            addr: addr.to_owned(),
            reason: e.to_string(),
        })?
        .collect();
    if v.is_empty() {
        return Err(TransportError::Resolve {
            addr: addr.to_owned(),
            reason: "no addresses".into(),
        });
    }
    Ok(v)
}

/// Counters of a managed link, for heartbeats and status.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LinkStats {
    /// Successful connects / accepted allowed peers.
    pub connects: u64,
    /// Links lost after having been up.
    pub disconnects: u64,
    /// Failed connect attempts (client) or refused peers (server).
    pub failures: u64,
    /// Server: connections from an allowed address refused because the current
    /// peer was still delivering (within `takeover_after`).
    pub busy_refusals: u64,
    /// Server: connections from an allowed address that replaced a current peer
    /// silent for longer than `takeover_after`.
    pub takeovers: u64,
}

/// TCP client that reconnects with back-off after the device goes away.
///
/// `read_timeout` on a down link waits for the next attempt time (within the
/// caller's timeout), tries once, and returns `Timeout` if still down.
pub struct TcpClientLink {
    addr: String,
    connect_timeout: Duration,
    backoff: Backoff,
    next_attempt: Instant,
    link: Option<TcpLink>,
    stats: LinkStats,
}

impl TcpClientLink {
    /// Does not connect yet; the first read or write does.
    pub fn new(addr: impl Into<String>, connect_timeout: Duration, backoff: Backoff) -> Self {
        Self {
            addr: addr.into(),
            connect_timeout,
            backoff,
            next_attempt: Instant::now(),
            link: None,
            stats: LinkStats::default(),
        }
    }

    pub fn stats(&self) -> LinkStats {
        self.stats
    }

    /// One connect attempt if its time has come. Ok(true) when connected.
    pub fn try_connect(&mut self) -> Result<bool, TransportError> {
        if self.link.is_some() {
            return Ok(true);
        }
        if Instant::now() < self.next_attempt {
            return Ok(false);
        }
        let addrs = resolve(&self.addr)?;
        let mut last = None;
        for a in addrs {
            match connect_timeout_or_stop(&a, self.connect_timeout) {
                Ok(s) => {
                    let link = TcpLink::new(s)?;
                    tracing::info!(peer = %link.peer(), "tcp client connected");
                    self.link = Some(link);
                    self.backoff.reset();
                    self.stats.connects += 1;
                    return Ok(true);
                }
                Err(e) => last = Some(e),
            }
        }
        self.stats.failures += 1;
        let delay = self.backoff.next_delay();
        self.next_attempt = Instant::now() + delay;
        if let Some(e) = last {
            tracing::debug!(addr = %self.addr, error = %e, retry_in_ms = delay.as_millis() as u64,
                "tcp connect failed");
        }
        Ok(false)
    }

    fn drop_link(&mut self) {
        if self.link.take().is_some() {
            self.stats.disconnects += 1;
            tracing::warn!(addr = %self.addr, "tcp client lost its peer");
            self.next_attempt = Instant::now() + self.backoff.next_delay();
        }
    }
}

impl Link for TcpClientLink {
    fn read_timeout(
        &mut self,
        buf: &mut [u8],
        timeout: Duration,
    ) -> Result<ReadOutcome, TransportError> {
        let deadline = Instant::now() + timeout;
        if self.link.is_none() {
            let wait = self.next_attempt.saturating_duration_since(Instant::now());
            if wait > timeout {
                std::thread::sleep(timeout);
                return Ok(ReadOutcome::Timeout);
            }
            std::thread::sleep(wait);
            if !self.try_connect()? {
                return Ok(ReadOutcome::Timeout);
            }
        }
        let remaining = deadline.saturating_duration_since(Instant::now());
        let link = self.link.as_mut().ok_or(TransportError::NotConnected)?;
        match link.read_timeout(buf, remaining)? {
            ReadOutcome::Closed => {
                self.drop_link();
                Ok(ReadOutcome::Closed)
            }
            other => Ok(other),
        }
    }
    fn write_all_timeout(&mut self, data: &[u8], timeout: Duration) -> Result<(), TransportError> {
        if !self.try_connect()? {
            return Err(TransportError::NotConnected);
        }
        let link = self.link.as_mut().ok_or(TransportError::NotConnected)?;
        let r = link.write_all_timeout(data, timeout);
        if matches!(r, Err(TransportError::NotConnected)) {
            self.drop_link();
        }
        r
    }
    fn is_connected(&self) -> bool {
        self.link.is_some()
    }
    fn link_stats(&self) -> Option<LinkStats> {
        Some(self.stats)
    }
    fn describe(&self) -> String {
        format!("tcp client to {}", self.addr)
    }
}
