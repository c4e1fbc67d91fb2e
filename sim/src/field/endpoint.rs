//! Device endpoints of the emulated field: a pty pair whose slave end is symlinked at a
//! configured path (a "serial port" for a bridge), or a TCP listener (a 4G DTU or a
//! serial server the bridge dials).
//!
//! Everything is non-blocking: the field loop waits on all descriptors at once with
//! `poll(2)` ([`wait_any`]) until its next plant step. A TCP endpoint serves every
//! connected client (so a hot-swapped bridge can connect before the old one is gone):
//! received bytes from any client go to the device, device output goes to all of them,
//! and a client that does not drain its socket is dropped rather than block the field.

use io_bridge::transport::{Link, PtyMasterLink, PtyPair, ReadOutcome, TransportError};
use std::io::{self, Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::os::fd::{AsFd, AsRawFd, RawFd};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// An endpoint could not be set up.
#[derive(Debug, thiserror::Error)]
pub enum EndpointError {
    #[error("{what}: pty: {source}")]
    Pty {
        what: String,
        #[source]
        source: TransportError,
    },
    #[error("{what}: cannot symlink {link} -> {target}: {source}")]
    Symlink {
        what: String,
        link: String,
        target: String,
        #[source]
        source: io::Error,
    },
    #[error("{what}: cannot listen on {addr}: {source}")]
    Listen {
        what: String,
        addr: String,
        #[source]
        source: io::Error,
    },
}

/// Most TCP clients served at once per endpoint.
pub const MAX_CLIENTS: usize = 4;

/// Bytes waiting in a pty's input queue beyond which nobody is reading it: the queue
/// is flushed so that a bridge that opens the port later sees fresh data, as on a
/// real serial line (which does not store bytes while nobody listens).
const PTY_STALE_BYTES: i32 = 2048;

enum Kind {
    Pty {
        link: PtyMasterLink,
        /// Our own descriptor of the slave side, to measure and flush its input queue.
        probe: std::fs::File,
        symlink: PathBuf,
    },
    Tcp {
        listener: TcpListener,
        addr: SocketAddr,
        clients: Vec<(TcpStream, SocketAddr)>,
    },
}

/// Counters of one endpoint.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct EndpointStats {
    pub bytes_in: u64,
    pub bytes_out: u64,
    /// Output dropped because nobody read it (pty queue flushed, slow client).
    pub bytes_dropped: u64,
    pub connections: u64,
}

/// One device endpoint.
pub struct Endpoint {
    what: String,
    kind: Kind,
    pub stats: EndpointStats,
}

impl Endpoint {
    /// A pty pair; the slave is symlinked at `symlink` (an existing symlink or file there
    /// is replaced, a stale one from an earlier run being the usual case).
    pub fn pty(what: &str, symlink: &Path) -> Result<Self, EndpointError> {
        let pair = PtyPair::open().map_err(|source| EndpointError::Pty {
            what: what.to_string(),
            source,
        })?;
        let target = pair.slave_path().to_path_buf();
        let sym_err = |source| EndpointError::Symlink {
            what: what.to_string(),
            link: symlink.display().to_string(),
            target: target.display().to_string(),
            source,
        };
        if let Some(dir) = symlink.parent()
            && !dir.as_os_str().is_empty()
        {
            std::fs::create_dir_all(dir).map_err(sym_err)?;
        }
        match std::fs::symlink_metadata(symlink) {
            Ok(m) if m.is_dir() => {
                return Err(sym_err(io::Error::new(
                    io::ErrorKind::AlreadyExists,
                    "a directory is in the way",
                )));
            }
            Ok(_) => std::fs::remove_file(symlink).map_err(sym_err)?,
            Err(_) => {}
        }
        std::os::unix::fs::symlink(&target, symlink).map_err(sym_err)?;
        let probe = {
            use std::os::unix::fs::OpenOptionsExt;
            std::fs::OpenOptions::new()
                .read(true)
                .write(true)
                .custom_flags(libc::O_NOCTTY | libc::O_NONBLOCK)
                .open(&target)
                .map_err(|source| EndpointError::Pty {
                    what: what.to_string(),
                    source: TransportError::Io(source),
                })?
        };
        Ok(Self {
            what: what.to_string(),
            kind: Kind::Pty {
                link: pair.into_master_link(),
                probe,
                symlink: symlink.to_path_buf(),
            },
            stats: EndpointStats::default(),
        })
    }

    /// A TCP listener on `addr` (`host:port`).
    pub fn tcp(what: &str, addr: &str) -> Result<Self, EndpointError> {
        let err = |source| EndpointError::Listen {
            what: what.to_string(),
            addr: addr.to_string(),
            source,
        };
        let listener = TcpListener::bind(addr).map_err(err)?;
        listener.set_nonblocking(true).map_err(err)?;
        let local = listener.local_addr().map_err(err)?;
        Ok(Self {
            what: what.to_string(),
            kind: Kind::Tcp {
                listener,
                addr: local,
                clients: Vec::new(),
            },
            stats: EndpointStats::default(),
        })
    }

    /// One line for the ready file: `<what> pty <symlink> <slave>` or `<what> tcp <addr>`.
    pub fn describe(&self) -> String {
        match &self.kind {
            Kind::Pty { link, symlink, .. } => format!(
                "{} pty {} {}",
                self.what,
                symlink.display(),
                link.slave_path().display()
            ),
            Kind::Tcp { addr, .. } => format!("{} tcp {addr}", self.what),
        }
    }

    /// Descriptors to wait on for input.
    pub fn fds(&self, out: &mut Vec<RawFd>) {
        match &self.kind {
            Kind::Pty { link, .. } => out.push(link.as_fd().as_raw_fd()),
            Kind::Tcp {
                listener, clients, ..
            } => {
                out.push(listener.as_raw_fd());
                out.extend(clients.iter().map(|(s, _)| s.as_raw_fd()));
            }
        }
    }

    /// Accept new clients and read whatever arrived; never blocks. Bytes are appended
    /// to `input`.
    pub fn service(&mut self, input: &mut Vec<u8>) {
        let mut buf = [0u8; 1024];
        match &mut self.kind {
            Kind::Pty { link, .. } => {
                while let Ok(ReadOutcome::Data(n)) = link.read_timeout(&mut buf, Duration::ZERO) {
                    input.extend_from_slice(&buf[..n]);
                    self.stats.bytes_in += n as u64;
                    if n < buf.len() {
                        break;
                    }
                }
            }
            Kind::Tcp {
                listener, clients, ..
            } => {
                while let Ok((s, peer)) = listener.accept() {
                    if clients.len() >= MAX_CLIENTS {
                        eprintln!(
                            "fieldsim: {}: refusing {peer}: {MAX_CLIENTS} clients already",
                            self.what
                        );
                        continue;
                    }
                    if s.set_nonblocking(true).is_ok() {
                        let _ = s.set_nodelay(true);
                        eprintln!("fieldsim: {}: client {peer} connected", self.what);
                        self.stats.connections += 1;
                        clients.push((s, peer));
                    }
                }
                let what = &self.what;
                let stats = &mut self.stats;
                clients.retain_mut(|(s, peer)| {
                    loop {
                        match s.read(&mut buf) {
                            Ok(0) => {
                                eprintln!("fieldsim: {what}: client {peer} closed");
                                return false;
                            }
                            Ok(n) => {
                                input.extend_from_slice(&buf[..n]);
                                stats.bytes_in += n as u64;
                            }
                            Err(e) if e.kind() == io::ErrorKind::WouldBlock => return true,
                            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                            Err(e) => {
                                eprintln!("fieldsim: {what}: client {peer}: {e}");
                                return false;
                            }
                        }
                    }
                });
            }
        }
    }

    /// Send device output; never blocks. Output nobody can take is dropped and counted.
    pub fn send(&mut self, data: &[u8]) {
        if data.is_empty() {
            return;
        }
        match &mut self.kind {
            Kind::Pty { link, probe, .. } => {
                let mut pending: libc::c_int = 0;
                // SAFETY: FIONREAD writes one c_int through the valid pointer.
                let r = unsafe { libc::ioctl(probe.as_raw_fd(), libc::FIONREAD, &mut pending) };
                if r == 0 && pending > PTY_STALE_BYTES {
                    // SAFETY: tcflush on our own valid descriptor of the slave.
                    unsafe { libc::tcflush(probe.as_raw_fd(), libc::TCIFLUSH) };
                    self.stats.bytes_dropped += pending as u64;
                }
                match link.write_all_timeout(data, Duration::ZERO) {
                    Ok(()) => self.stats.bytes_out += data.len() as u64,
                    Err(TransportError::WriteTimeout { len, written }) => {
                        self.stats.bytes_out += written as u64;
                        self.stats.bytes_dropped += (len - written) as u64;
                    }
                    Err(_) => self.stats.bytes_dropped += data.len() as u64,
                }
            }
            Kind::Tcp { clients, .. } => {
                let what = &self.what;
                let stats = &mut self.stats;
                clients.retain_mut(|(s, peer)| {
                    let mut off = 0;
                    while off < data.len() {
                        match s.write(&data[off..]) {
                            Ok(0) => return false,
                            Ok(n) => off += n,
                            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                            Err(e) => {
                                // WouldBlock: the client does not read; a partial frame
                                // is on its wire already, so it must reconnect anyway.
                                eprintln!("fieldsim: {what}: dropping client {peer}: {e}");
                                stats.bytes_out += off as u64;
                                stats.bytes_dropped += (data.len() - off) as u64;
                                return false;
                            }
                        }
                    }
                    stats.bytes_out += data.len() as u64;
                    true
                });
            }
        }
    }

    /// Remove the symlink of a pty endpoint (on exit).
    pub fn remove_symlink(&self) {
        if let Kind::Pty { symlink, link, .. } = &self.kind
            && std::fs::read_link(symlink).is_ok_and(|t| t == link.slave_path())
        {
            let _ = std::fs::remove_file(symlink);
        }
    }
}

/// Waits until any of `fds` is readable or `timeout` passed (EINTR counts as a wake-up:
/// the caller re-checks its signal flag and deadline).
pub fn wait_any(fds: &[RawFd], timeout: Duration) {
    let mut pfds: Vec<libc::pollfd> = fds
        .iter()
        .map(|&fd| libc::pollfd {
            fd,
            events: libc::POLLIN,
            revents: 0,
        })
        .collect();
    // ppoll: a plant step at large K is well under a millisecond, poll(2)'s resolution.
    let t = timeout.min(Duration::from_secs(1));
    let ts = libc::timespec {
        tv_sec: t.as_secs() as libc::time_t,
        tv_nsec: t.subsec_nanos() as libc::c_long,
    };
    // SAFETY: the pointer and length describe the live vector; ts outlives the call; a
    // null signal mask leaves the mask unchanged.
    unsafe {
        libc::ppoll(
            pfds.as_mut_ptr(),
            pfds.len() as libc::nfds_t,
            &ts,
            std::ptr::null(),
        )
    };
}

impl Drop for Endpoint {
    fn drop(&mut self) {
        self.remove_symlink();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pty_endpoint_symlinks_and_moves_bytes_both_ways() {
        let dir = tempfile::tempdir().unwrap();
        let link = dir.path().join("dev/ttyFIELD0");
        // A stale symlink from an earlier run is replaced.
        std::fs::create_dir_all(link.parent().unwrap()).unwrap();
        std::os::unix::fs::symlink("/nonexistent", &link).unwrap();
        let mut ep = Endpoint::pty("test", &link).unwrap();
        assert!(ep.describe().starts_with("test pty "));
        let mut port = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .open(&link)
            .unwrap();
        ep.send(b"$GNGGA\r\n");
        let mut got = [0u8; 8];
        port.read_exact(&mut got).unwrap();
        assert_eq!(&got, b"$GNGGA\r\n");
        port.write_all(&[1, 3, 0, 0]).unwrap();
        let mut input = Vec::new();
        for _ in 0..200 {
            ep.service(&mut input);
            if input.len() == 4 {
                break;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        assert_eq!(input, [1, 3, 0, 0]);
        drop(ep);
        assert!(std::fs::symlink_metadata(&link).is_err(), "symlink removed");
    }

    #[test]
    fn unread_pty_output_is_flushed_not_hoarded() {
        let dir = tempfile::tempdir().unwrap();
        let link = dir.path().join("tty");
        let mut ep = Endpoint::pty("test", &link).unwrap();
        // 20 kB at an RTK-like pace with nobody reading.
        for _ in 0..200 {
            ep.send(&[b'x'; 100]);
            std::thread::sleep(Duration::from_millis(1));
        }
        assert!(ep.stats.bytes_dropped > 0);
        std::thread::sleep(Duration::from_millis(50));
        // A reader that opens now finds little more than the bytes since the last flush.
        let mut port = std::fs::OpenOptions::new()
            .read(true)
            .custom_flags_nonblock()
            .open(&link)
            .unwrap();
        let mut buf = vec![0u8; 65536];
        let mut n = 0;
        while let Ok(k) = port.read(&mut buf) {
            if k == 0 {
                break;
            }
            n += k;
        }
        assert!(n <= 2 * PTY_STALE_BYTES as usize, "{n} stale bytes");
    }

    trait NonBlock {
        fn custom_flags_nonblock(&mut self) -> &mut Self;
    }
    impl NonBlock for std::fs::OpenOptions {
        fn custom_flags_nonblock(&mut self) -> &mut Self {
            use std::os::unix::fs::OpenOptionsExt;
            self.custom_flags(libc::O_NONBLOCK | libc::O_NOCTTY)
        }
    }

    #[test]
    fn tcp_endpoint_serves_several_clients() {
        let mut ep = Endpoint::tcp("test", "127.0.0.1:0").unwrap();
        let addr = ep.describe().rsplit(' ').next().unwrap().to_string();
        let mut a = TcpStream::connect(&addr).unwrap();
        let mut b = TcpStream::connect(&addr).unwrap();
        let mut input = Vec::new();
        for _ in 0..200 {
            ep.service(&mut input);
            if ep.stats.connections == 2 {
                break;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        assert_eq!(ep.stats.connections, 2);
        ep.send(b"hello");
        let mut got = [0u8; 5];
        a.read_exact(&mut got).unwrap();
        assert_eq!(&got, b"hello");
        b.read_exact(&mut got).unwrap();
        assert_eq!(&got, b"hello");
        b.write_all(b"req").unwrap();
        for _ in 0..200 {
            ep.service(&mut input);
            if !input.is_empty() {
                break;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        assert_eq!(input, b"req");
    }
}
