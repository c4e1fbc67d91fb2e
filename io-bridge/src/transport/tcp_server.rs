//! TCP server side: [`TcpServerLink`] accepts one peer at a time from a
//! [`PeerRule`] allowlist, with takeover of a silent peer.

use std::io;
use std::net::{IpAddr, SocketAddr, TcpListener, TcpStream};
use std::os::fd::{AsFd, AsRawFd};
use std::time::{Duration, Instant};

use super::{
    Link, LinkStats, ReadOutcome, Readiness, TcpLink, TransportError, is_retry_error, resolve,
    wait_fd,
};

/// A peer allowed to connect to a [`TcpServerLink`]: an IP (any source port)
/// or an exact IP:port.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PeerRule {
    Ip(IpAddr),
    Exact(SocketAddr),
}

impl PeerRule {
    pub fn matches(&self, peer: SocketAddr) -> bool {
        match *self {
            PeerRule::Ip(ip) => canonical(peer.ip()) == canonical(ip),
            PeerRule::Exact(a) => {
                canonical(a.ip()) == canonical(peer.ip()) && a.port() == peer.port()
            }
        }
    }
}

fn canonical(ip: IpAddr) -> IpAddr {
    match ip {
        IpAddr::V6(v6) => v6.to_ipv4_mapped().map_or(ip, IpAddr::V4),
        v4 => v4,
    }
}

impl std::str::FromStr for PeerRule {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        if let Ok(a) = s.parse::<SocketAddr>() {
            return Ok(PeerRule::Exact(a));
        }
        s.parse::<IpAddr>().map(PeerRule::Ip).map_err(|_| {
            format!("{s:?} is neither an IP address nor an IP:port (e.g. \"10.0.0.7\" or \"10.0.0.7:4001\")")
        })
    }
}

/// What the current peer's socket holds when a newcomer arrives.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum PeerState {
    /// Unread bytes: it is delivering.
    Pending,
    /// Nothing unread: judged by the time of its last delivery.
    Idle,
    /// EOF or an error: it has left.
    Gone,
}

/// Default of `takeover_after` ([`TcpServerLink::bind`], `transport.takeover_after_ms`).
pub const DEFAULT_TAKEOVER_AFTER: Duration = Duration::from_millis(2000);

/// TCP server for a DTU that dials in. Only peers matching `allowed` are kept;
/// any other connection is logged and closed at once.
///
/// One active peer, and the server keeps it while it delivers: an allowed address
/// is not an identity (anyone on that address, or spoofing it on an unprotected
/// network, can dial in), so a second connection from an allowed address is
/// refused and closed at once while the current peer has delivered bytes within
/// `takeover_after`. Only when the current peer has been silent longer than that
/// does a newcomer take over (logged and counted as a takeover): that is the DTU
/// re-dialling after a radio drop, whose old socket is often left half-open. The
/// price is that a DTU that re-dials within `takeover_after` of its last byte is
/// refused once and gets in on its next attempt.
pub struct TcpServerLink {
    listener: TcpListener,
    local: SocketAddr,
    allowed: Vec<PeerRule>,
    link: Option<TcpLink>,
    /// When the current peer last delivered bytes (or was accepted).
    last_delivery: Instant,
    takeover_after: Duration,
    stats: LinkStats,
    last_rejected: Option<SocketAddr>,
}

impl TcpServerLink {
    /// Binds with the default `takeover_after` ([`DEFAULT_TAKEOVER_AFTER`]).
    pub fn bind(addr: &str, allowed: Vec<PeerRule>) -> Result<Self, TransportError> {
        Self::bind_with(addr, allowed, DEFAULT_TAKEOVER_AFTER)
    }

    /// Binds; a newcomer from an allowed address replaces the current peer only
    /// after that peer has been silent for `takeover_after` (wall time).
    pub fn bind_with(
        addr: &str,
        allowed: Vec<PeerRule>,
        takeover_after: Duration,
    ) -> Result<Self, TransportError> {
        let addrs = resolve(addr)?;
        let listener = TcpListener::bind(&addrs[..]).map_err(|source| TransportError::Listen {
            addr: addr.to_owned(),
            source,
        })?;
        listener.set_nonblocking(true)?;
        let local = listener.local_addr()?;
        Ok(Self {
            listener,
            local,
            allowed,
            link: None,
            last_delivery: Instant::now(),
            takeover_after,
            stats: LinkStats::default(),
            last_rejected: None,
        })
    }

    pub fn local_addr(&self) -> SocketAddr {
        self.local
    }
    pub fn stats(&self) -> LinkStats {
        self.stats
    }
    pub fn last_rejected(&self) -> Option<SocketAddr> {
        self.last_rejected
    }
    pub fn peer(&self) -> Option<SocketAddr> {
        self.link.as_ref().map(TcpLink::peer)
    }
    pub fn takeover_after(&self) -> Duration {
        self.takeover_after
    }

    fn refuse(stream: TcpStream) {
        let _ = stream.shutdown(std::net::Shutdown::Both);
        drop(stream);
    }

    /// Accepts every pending connection: keeps the current peer while it delivers,
    /// lets an allowed newcomer take over from a silent one, drops the rest.
    fn accept_pending(&mut self) -> Result<(), TransportError> {
        loop {
            match self.listener.accept() {
                Ok((stream, peer)) => {
                    if !self.allowed.iter().any(|r| r.matches(peer)) {
                        tracing::warn!(%peer, local = %self.local,
                            "tcp server: peer not on the allowlist, connection dropped");
                        self.stats.failures += 1;
                        self.last_rejected = Some(peer);
                        Self::refuse(stream);
                        continue;
                    }
                    let silent = self.last_delivery.elapsed();
                    // What the current socket holds unread: bytes are a delivery too
                    // (the bridge may not have read for a while); an EOF or an error
                    // means the current peer is already gone.
                    let mut probe = [0u8; 1];
                    let current_state =
                        self.link.as_ref().map(|l| match l.stream.peek(&mut probe) {
                            Ok(0) => PeerState::Gone,
                            Ok(_) => PeerState::Pending,
                            Err(e) if is_retry_error(&e) => PeerState::Idle,
                            Err(_) => PeerState::Gone,
                        });
                    if current_state == Some(PeerState::Gone)
                        && let Some(old) = self.link.take()
                    {
                        tracing::warn!(peer = %old.peer(), "tcp server lost its peer");
                        self.stats.disconnects += 1;
                    }
                    if let Some(current) = &self.link {
                        if current_state == Some(PeerState::Pending)
                            || silent <= self.takeover_after
                        {
                            self.stats.busy_refusals += 1;
                            self.last_rejected = Some(peer);
                            tracing::warn!(current = %current.peer(), new = %peer,
                                local = %self.local,
                                silent_ms = silent.as_millis() as u64,
                                takeover_after_ms = self.takeover_after.as_millis() as u64,
                                refused = self.stats.busy_refusals,
                                "tcp server: allowed address, but the current peer is delivering; \
                                 new connection refused");
                            Self::refuse(stream);
                            continue;
                        }
                        self.stats.takeovers += 1;
                        self.stats.disconnects += 1;
                        tracing::warn!(old = %current.peer(), new = %peer, local = %self.local,
                            silent_ms = silent.as_millis() as u64,
                            takeovers = self.stats.takeovers,
                            "tcp server: peer takeover, the current peer was silent");
                    }
                    let link = match TcpLink::new(stream) {
                        Ok(l) => l,
                        // The newcomer reset before we could set it up: keep going.
                        Err(e) => {
                            tracing::debug!(%peer, error = %e, "tcp server: accepted peer gone");
                            continue;
                        }
                    };
                    tracing::info!(%peer, local = %self.local, "tcp server accepted peer");
                    self.link = Some(link);
                    self.last_delivery = Instant::now();
                    self.stats.connects += 1;
                }
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => return Ok(()),
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                // A peer that reset before accept: not our problem.
                Err(e) if e.kind() == io::ErrorKind::ConnectionAborted => {}
                Err(e) => return Err(e.into()),
            }
        }
    }
}

impl Link for TcpServerLink {
    fn read_timeout(
        &mut self,
        buf: &mut [u8],
        timeout: Duration,
    ) -> Result<ReadOutcome, TransportError> {
        let deadline = Instant::now() + timeout;
        self.accept_pending()?;
        while self.link.is_none() {
            let remaining = deadline.saturating_duration_since(Instant::now());
            match wait_fd(self.listener.as_fd(), false, remaining)? {
                Readiness::Ready => self.accept_pending()?,
                _ => return Ok(ReadOutcome::Timeout),
            }
        }
        // Wait on the peer and the listener together, so a re-dial is seen.
        let remaining = deadline.saturating_duration_since(Instant::now());
        let link = self.link.as_mut().ok_or(TransportError::NotConnected)?;
        let mut fds = [
            libc::pollfd {
                fd: link.stream.as_raw_fd(),
                events: libc::POLLIN,
                revents: 0,
            },
            libc::pollfd {
                fd: self.listener.as_raw_fd(),
                events: libc::POLLIN,
                revents: 0,
            },
        ];
        let ms = remaining.as_micros().div_ceil(1000).min(i32::MAX as u128) as libc::c_int;
        // SAFETY: two valid pollfds, both fds live for the call.
        let r = unsafe { libc::poll(fds.as_mut_ptr(), 2, ms) };
        if r < 0 {
            let e = io::Error::last_os_error();
            if e.kind() == io::ErrorKind::Interrupted {
                return Ok(ReadOutcome::Timeout);
            }
            return Err(e.into());
        }
        if fds[1].revents != 0 {
            self.accept_pending()?;
        }
        if r == 0 || fds[0].revents == 0 {
            return Ok(ReadOutcome::Timeout);
        }
        let Some(link) = self.link.as_mut() else {
            return Ok(ReadOutcome::Timeout);
        };
        match link.read_timeout(buf, Duration::ZERO)? {
            ReadOutcome::Closed => {
                tracing::warn!(peer = %link.peer(), "tcp server lost its peer");
                self.link = None;
                self.stats.disconnects += 1;
                Ok(ReadOutcome::Closed)
            }
            ReadOutcome::Data(n) => {
                self.last_delivery = Instant::now();
                Ok(ReadOutcome::Data(n))
            }
            other => Ok(other),
        }
    }
    fn write_all_timeout(&mut self, data: &[u8], timeout: Duration) -> Result<(), TransportError> {
        self.accept_pending()?;
        let link = self.link.as_mut().ok_or(TransportError::NotConnected)?;
        let r = link.write_all_timeout(data, timeout);
        if matches!(r, Err(TransportError::NotConnected)) {
            self.link = None;
            self.stats.disconnects += 1;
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
        format!("tcp server on {}", self.local)
    }
}
