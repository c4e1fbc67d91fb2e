//! Byte transports for the bridges: serial ports, TCP client with reconnect,
//! TCP server with a peer allowlist, and pseudo-terminal pairs.
//!
//! Everything here is plain blocking I/O bounded by explicit timeouts (`poll(2)`
//! on the file descriptor), so a bridge loop never hangs on a dead peer. The
//! codecs stay sans-IO; this module only moves bytes.
//!
//! All links implement [`Link`]:
//! - [`Link::read_timeout`] waits at most `timeout` and returns
//!   [`ReadOutcome::Data`], [`ReadOutcome::Timeout`] or [`ReadOutcome::Closed`].
//! - [`Link::write_all_timeout`] writes every byte or fails with
//!   [`TransportError::WriteTimeout`].
//!
//! The managed links ([`TcpClientLink`], [`TcpServerLink`]) keep going after a
//! lost peer: `Closed` is reported once, and the next calls reconnect (client,
//! with exponential back-off) or accept the next allowed peer (server).
//!
//! Configuration is parsed raw ([`RawTransport`], serde, unknown fields denied)
//! and validated into a [`TransportSpec`]; [`open`] turns a spec into a boxed link.

use std::io::{self, Read, Write};
use std::os::fd::{AsRawFd, BorrowedFd};
use std::time::{Duration, Instant};

/// Errors of the transport layer. Each names what failed and where.
#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    #[error("cannot open serial port {path}: {source}")]
    SerialOpen {
        path: String,
        #[source]
        source: serialport::Error,
    },
    #[error("cannot connect to {addr}: {source}")]
    Connect {
        addr: String,
        #[source]
        source: io::Error,
    },
    #[error("cannot resolve address {addr:?}: {reason}")]
    Resolve { addr: String, reason: String },
    #[error("cannot listen on {addr}: {source}")]
    Listen {
        addr: String,
        #[source]
        source: io::Error,
    },
    #[error("pseudo-terminal {step} failed: {source}")]
    Pty {
        step: &'static str,
        #[source]
        source: io::Error,
    },
    #[error("write of {len} bytes timed out after {written} bytes")]
    WriteTimeout { len: usize, written: usize },
    #[error("link is not connected")]
    NotConnected,
    #[error("i/o error: {0}")]
    Io(#[from] io::Error),
}

/// Result of one bounded read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReadOutcome {
    /// `n > 0` bytes were placed at the start of the buffer.
    Data(usize),
    /// Nothing arrived within the timeout; the link is still up.
    Timeout,
    /// The peer went away (EOF, hang-up, reset). Managed links reconnect on the
    /// following calls; plain links stay closed.
    Closed,
}

/// A bidirectional byte link with bounded waits.
pub trait Link: Send {
    /// Waits at most `timeout` for bytes.
    fn read_timeout(
        &mut self,
        buf: &mut [u8],
        timeout: Duration,
    ) -> Result<ReadOutcome, TransportError>;
    /// Writes all of `data` within `timeout`.
    fn write_all_timeout(&mut self, data: &[u8], timeout: Duration) -> Result<(), TransportError>;
    /// Drops bytes already received and not yet read (e.g. a late reply before a
    /// new Modbus request). Returns how many were dropped.
    fn discard_input(&mut self) -> Result<usize, TransportError> {
        let mut scratch = [0u8; 256];
        let mut dropped = 0;
        loop {
            match self.read_timeout(&mut scratch, Duration::ZERO)? {
                ReadOutcome::Data(n) => dropped += n,
                ReadOutcome::Timeout | ReadOutcome::Closed => return Ok(dropped),
            }
        }
    }
    /// Whether the link currently has a peer (always true for serial ports).
    fn is_connected(&self) -> bool;
    /// Connection counters of a managed link (TCP client or server); `None` for
    /// links that do not manage peers (serial ports, ptys, a plain TCP stream).
    fn link_stats(&self) -> Option<LinkStats> {
        None
    }
    /// Human-readable description for logs ("serial /dev/ttyUSB0", "tcp 10.0.0.5:502").
    fn describe(&self) -> String;
}

/// What `poll(2)` said about a descriptor.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Readiness {
    Ready,
    TimedOut,
    /// POLLHUP / POLLERR / POLLNVAL without POLLIN: the peer is gone.
    HungUp,
}

/// Waits until `fd` is readable (`write == false`) or writable, at most `timeout`.
/// Retries on EINTR with the remaining time, so the bound holds.
pub fn wait_fd(fd: BorrowedFd<'_>, write: bool, timeout: Duration) -> io::Result<Readiness> {
    let deadline = Instant::now() + timeout;
    let events = if write { libc::POLLOUT } else { libc::POLLIN };
    loop {
        let remaining = deadline.saturating_duration_since(Instant::now());
        // Round up so a 0.5 ms timeout does not become a busy 0 ms poll.
        let ms = remaining.as_micros().div_ceil(1000).min(i32::MAX as u128) as libc::c_int;
        let mut pfd = libc::pollfd {
            fd: fd.as_raw_fd(),
            events,
            revents: 0,
        };
        // SAFETY: one valid pollfd, count 1; the fd is borrowed for the call.
        let r = unsafe { libc::poll(&mut pfd, 1, ms) };
        if r < 0 {
            let e = io::Error::last_os_error();
            if e.kind() == io::ErrorKind::Interrupted {
                continue;
            }
            return Err(e);
        }
        if r == 0 {
            return Ok(Readiness::TimedOut);
        }
        if pfd.revents & events != 0 {
            return Ok(Readiness::Ready);
        }
        if pfd.revents & (libc::POLLHUP | libc::POLLERR | libc::POLLNVAL) != 0 {
            return Ok(Readiness::HungUp);
        }
    }
}

fn is_closed_error(e: &io::Error) -> bool {
    matches!(
        e.kind(),
        io::ErrorKind::BrokenPipe
            | io::ErrorKind::ConnectionReset
            | io::ErrorKind::ConnectionAborted
            | io::ErrorKind::UnexpectedEof
            | io::ErrorKind::NotConnected
    ) || e.raw_os_error() == Some(libc::EIO)
}

fn is_retry_error(e: &io::Error) -> bool {
    matches!(
        e.kind(),
        io::ErrorKind::WouldBlock | io::ErrorKind::Interrupted | io::ErrorKind::TimedOut
    )
}

/// Bounded read on any fd-backed reader (poll first, then one `read`).
fn fd_read<T: Read + AsRawFd>(
    inner: &mut T,
    buf: &mut [u8],
    timeout: Duration,
) -> Result<ReadOutcome, TransportError> {
    if buf.is_empty() {
        return Ok(ReadOutcome::Timeout);
    }
    // SAFETY: `inner` owns the fd and outlives this borrow.
    let fd = unsafe { BorrowedFd::borrow_raw(inner.as_raw_fd()) };
    match wait_fd(fd, false, timeout)? {
        Readiness::TimedOut => return Ok(ReadOutcome::Timeout),
        Readiness::HungUp => return Ok(ReadOutcome::Closed),
        Readiness::Ready => {}
    }
    match inner.read(buf) {
        Ok(0) => Ok(ReadOutcome::Closed),
        Ok(n) => Ok(ReadOutcome::Data(n)),
        Err(e) if is_retry_error(&e) => Ok(ReadOutcome::Timeout),
        Err(e) if is_closed_error(&e) => Ok(ReadOutcome::Closed),
        Err(e) => Err(e.into()),
    }
}

/// Bounded write-all on any fd-backed writer.
fn fd_write_all<T: Write + AsRawFd>(
    inner: &mut T,
    data: &[u8],
    timeout: Duration,
) -> Result<(), TransportError> {
    let deadline = Instant::now() + timeout;
    let mut written = 0;
    while written < data.len() {
        let remaining = deadline.saturating_duration_since(Instant::now());
        // SAFETY: `inner` owns the fd and outlives this borrow.
        let fd = unsafe { BorrowedFd::borrow_raw(inner.as_raw_fd()) };
        match wait_fd(fd, true, remaining)? {
            Readiness::Ready => {}
            Readiness::TimedOut => {
                return Err(TransportError::WriteTimeout {
                    len: data.len(),
                    written,
                });
            }
            Readiness::HungUp => return Err(TransportError::NotConnected),
        }
        match inner.write(&data[written..]) {
            Ok(0) => return Err(TransportError::NotConnected),
            Ok(n) => written += n,
            Err(e) if is_retry_error(&e) => {}
            Err(e) if is_closed_error(&e) => return Err(TransportError::NotConnected),
            Err(e) => return Err(e.into()),
        }
    }
    Ok(())
}

fn set_nonblocking(fd: BorrowedFd<'_>) -> io::Result<()> {
    // SAFETY: fcntl on a valid borrowed fd.
    let flags = unsafe { libc::fcntl(fd.as_raw_fd(), libc::F_GETFL) };
    if flags < 0 {
        return Err(io::Error::last_os_error());
    }
    // SAFETY: as above.
    if unsafe { libc::fcntl(fd.as_raw_fd(), libc::F_SETFL, flags | libc::O_NONBLOCK) } < 0 {
        return Err(io::Error::last_os_error());
    }
    Ok(())
}

mod config;
mod pty;
mod serial;
mod tcp_client;
mod tcp_server;

pub use config::{RawTransport, TransportConfigError, TransportSpec};
pub use pty::{PtyMasterLink, PtyPair};
pub use serial::{Parity, SerialLink, SerialSettings};
use tcp_client::resolve;
pub use tcp_client::{Backoff, LinkStats, TcpClientLink, TcpLink, connect_timeout_or_stop};
pub use tcp_server::{DEFAULT_TAKEOVER_AFTER, PeerRule, TcpServerLink};

/// Opens the link a spec describes. A TCP client does not connect yet (its
/// first read does, and reconnects later), so a device that is down at start-up
/// is not an error; a serial port that cannot be opened is.
pub fn open(spec: &TransportSpec) -> Result<Box<dyn Link>, TransportError> {
    Ok(match spec {
        TransportSpec::Serial(s) => Box::new(SerialLink::open(s)?),
        TransportSpec::TcpClient {
            addr,
            connect_timeout,
            backoff,
        } => Box::new(TcpClientLink::new(addr.clone(), *connect_timeout, *backoff)),
        TransportSpec::TcpServer {
            listen,
            allowed,
            takeover_after,
        } => Box::new(TcpServerLink::bind_with(
            listen,
            allowed.clone(),
            *takeover_after,
        )?),
    })
}

#[cfg(test)]
mod tests;
