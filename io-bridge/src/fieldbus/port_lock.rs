//! Waiting for a serial port that another process holds.
//!
//! A serial bus has one master: the serial open (`transport::SerialLink`, the
//! `serialport` crate) takes an exclusive `flock(2)` on the device and sets
//! `TIOCEXCL`, and fails while another process holds the port. The kernel drops the
//! lock when the holder exits, also on SIGKILL. [`wait_until_free`] probes that same
//! lock (on the path's target inode, so a symlink and its target are one lock) until
//! it is free, so a hot-swap replacement can start while its predecessor still stops
//! the drives: it sets up its IPC, waits here, and opens the bus the moment the old
//! process has exited. It never puts a request on a bus another master owns, because
//! the open itself still refuses a held port. (`TIOCEXCL` alone would not do: root
//! ignores it.)
//!
//! A device held with `TIOCEXCL` by a non-root process refuses even the probe's open
//! with `EBUSY`; that counts as "held" too.

use std::fs::File;
use std::os::fd::AsRawFd;
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Why the lock could not be taken.
#[derive(Debug, thiserror::Error)]
pub enum PortLockError {
    #[error("serial port {path} is held by another process (still locked after {waited_ms} ms)")]
    Held { path: String, waited_ms: u64 },
    #[error("serial port {path}: {source}")]
    Open {
        path: String,
        #[source]
        source: std::io::Error,
    },
}

/// A held probe lock; released on drop (or process exit).
#[derive(Debug)]
pub struct PortLock {
    _file: File,
    path: PathBuf,
}

/// How often a held lock is tried again while waiting.
const RETRY: Duration = Duration::from_millis(2);

impl PortLock {
    /// One attempt: `Ok(None)` if another process holds the port.
    pub fn try_acquire(path: &Path) -> Result<Option<PortLock>, PortLockError> {
        let open_err = |source| PortLockError::Open {
            path: path.display().to_string(),
            source,
        };
        // O_NONBLOCK: a modem line without carrier must not block the open; O_NOCTTY:
        // never become our controlling terminal.
        let file = match std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .custom_flags(libc::O_NOCTTY | libc::O_NONBLOCK | libc::O_CLOEXEC)
            .open(path)
        {
            Ok(f) => f,
            Err(e) if e.raw_os_error() == Some(libc::EBUSY) => return Ok(None),
            Err(e) => return Err(open_err(e)),
        };
        // SAFETY: flock on a descriptor we own; no memory is passed.
        let rc = unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) };
        if rc == 0 {
            return Ok(Some(PortLock {
                _file: file,
                path: path.to_path_buf(),
            }));
        }
        let e = std::io::Error::last_os_error();
        if e.raw_os_error() == Some(libc::EWOULDBLOCK) {
            Ok(None)
        } else {
            Err(open_err(e))
        }
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// Wait up to `wait` until no other process holds the port at `path`; `Ok(true)` when
/// it is free, `Ok(false)` if `keep_waiting` (called every few ms while the port is
/// held: heartbeats, termination requests) returned false. The probe's own lock is
/// released before this returns: the caller's serial open takes the port.
pub fn wait_until_free(
    path: &Path,
    wait: Duration,
    mut keep_waiting: impl FnMut() -> bool,
) -> Result<bool, PortLockError> {
    let t0 = Instant::now();
    let mut logged = false;
    loop {
        if PortLock::try_acquire(path)?.is_some() {
            if logged {
                tracing::info!(
                    path = %path.display(),
                    waited_ms = t0.elapsed().as_millis() as u64,
                    "serial port released by its previous holder"
                );
            }
            return Ok(true);
        }
        if !keep_waiting() {
            return Ok(false);
        }
        if t0.elapsed() >= wait {
            return Err(PortLockError::Held {
                path: path.display().to_string(),
                waited_ms: t0.elapsed().as_millis() as u64,
            });
        }
        if !logged {
            logged = true;
            tracing::info!(path = %path.display(), "serial port held by another process; waiting");
        }
        std::thread::sleep(RETRY);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::transport::{PtyPair, SerialLink, SerialSettings};

    #[test]
    fn waits_until_the_serial_holder_releases() {
        let pair = PtyPair::open().unwrap();
        let dir = tempfile::tempdir().unwrap();
        let link = dir.path().join("bus0");
        std::os::unix::fs::symlink(pair.slave_path(), &link).unwrap();
        // The holder is a real serial open, as in a running bridge.
        let held = SerialLink::open(&SerialSettings::new(&link, 115200)).unwrap();
        // Through the symlink or the device path: the same lock.
        assert!(PortLock::try_acquire(pair.slave_path()).unwrap().is_none());
        let e = wait_until_free(&link, Duration::from_millis(30), || true).unwrap_err();
        assert!(matches!(e, PortLockError::Held { .. }), "{e}");
        let mut calls = 0;
        let cancelled = wait_until_free(&link, Duration::from_secs(10), || {
            calls += 1;
            calls < 3
        });
        assert!(!cancelled.unwrap());
        assert_eq!(calls, 3);
        // A second serial open is refused while it is held.
        assert!(SerialLink::open(&SerialSettings::new(&link, 115200)).is_err());
        let release = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(50));
            drop(held);
        });
        let t0 = Instant::now();
        assert!(wait_until_free(&link, Duration::from_secs(10), || true).unwrap());
        assert!(t0.elapsed() >= Duration::from_millis(40));
        release.join().unwrap();
        // Free, and the probe let go of it: the serial open succeeds.
        SerialLink::open(&SerialSettings::new(&link, 115200)).unwrap();
    }

    #[test]
    fn missing_device_is_an_open_error() {
        let e =
            wait_until_free(Path::new("/nonexistent/tty"), Duration::ZERO, || true).unwrap_err();
        assert!(matches!(e, PortLockError::Open { .. }), "{e}");
    }
}
