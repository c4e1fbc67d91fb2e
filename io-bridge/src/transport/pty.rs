//! Pseudo-terminal pairs: the emulator (or a test) holds the master, a bridge
//! opens the slave path as its "serial port".

use std::fs::File;
use std::io;
use std::os::fd::{AsFd, AsRawFd, BorrowedFd, FromRawFd, OwnedFd};
use std::path::{Path, PathBuf};
use std::time::Duration;

use super::{Link, ReadOutcome, TransportError, fd_read, fd_write_all, set_nonblocking};

/// A pseudo-terminal pair. The master side is for the emulator (or a test); the
/// slave path is what a bridge opens as its "serial port".
///
/// The pair keeps one slave descriptor open itself, in raw mode, so the master
/// never sees EIO while the bridge is between opens (restarts, reconnects).
pub struct PtyPair {
    master: File,
    _slave_hold: File,
    slave_path: PathBuf,
}

impl PtyPair {
    /// `posix_openpt` + `grantpt` + `unlockpt`, then the slave is opened and put
    /// into raw mode (no echo, no line editing, no CR/LF translation).
    pub fn open() -> Result<Self, TransportError> {
        let pty_err = |step| TransportError::Pty {
            step,
            source: io::Error::last_os_error(),
        };
        // SAFETY: plain libc calls; every return value is checked.
        let fd = unsafe { libc::posix_openpt(libc::O_RDWR | libc::O_NOCTTY | libc::O_CLOEXEC) };
        if fd < 0 {
            return Err(pty_err("posix_openpt"));
        }
        // SAFETY: fd was just returned by posix_openpt and is owned by nobody else.
        let master = unsafe { OwnedFd::from_raw_fd(fd) };
        // SAFETY: valid master fd.
        if unsafe { libc::grantpt(master.as_raw_fd()) } != 0 {
            return Err(pty_err("grantpt"));
        }
        // SAFETY: valid master fd.
        if unsafe { libc::unlockpt(master.as_raw_fd()) } != 0 {
            return Err(pty_err("unlockpt"));
        }
        let mut name = [0 as libc::c_char; 128];
        // SAFETY: buffer and its length are passed together.
        let r = unsafe { libc::ptsname_r(master.as_raw_fd(), name.as_mut_ptr(), name.len()) };
        if r != 0 {
            return Err(TransportError::Pty {
                step: "ptsname_r",
                source: io::Error::from_raw_os_error(r),
            });
        }
        // SAFETY: ptsname_r wrote a NUL-terminated string into `name`.
        let cname = unsafe { std::ffi::CStr::from_ptr(name.as_ptr()) };
        let slave_path = PathBuf::from(cname.to_string_lossy().into_owned());
        let slave = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .custom_flags_noctty()
            .open(&slave_path)
            .map_err(|source| TransportError::Pty {
                step: "open slave",
                source,
            })?;
        make_raw(slave.as_fd()).map_err(|source| TransportError::Pty {
            step: "tcsetattr slave",
            source,
        })?;
        let master = File::from(master);
        make_raw(master.as_fd()).map_err(|source| TransportError::Pty {
            step: "tcsetattr master",
            source,
        })?;
        set_nonblocking(master.as_fd()).map_err(|source| TransportError::Pty {
            step: "fcntl master",
            source,
        })?;
        Ok(Self {
            master,
            _slave_hold: slave,
            slave_path,
        })
    }

    /// Path of the slave side (e.g. `/dev/pts/7`), to give to a bridge.
    pub fn slave_path(&self) -> &Path {
        &self.slave_path
    }

    /// The master side as a [`Link`] (the emulator's end of the "cable").
    pub fn into_master_link(self) -> PtyMasterLink {
        PtyMasterLink { pair: self }
    }
}

trait NoCtty {
    fn custom_flags_noctty(&mut self) -> &mut Self;
}
impl NoCtty for std::fs::OpenOptions {
    fn custom_flags_noctty(&mut self) -> &mut Self {
        use std::os::unix::fs::OpenOptionsExt;
        self.custom_flags(libc::O_NOCTTY)
    }
}

fn make_raw(fd: BorrowedFd<'_>) -> io::Result<()> {
    let mut t = std::mem::MaybeUninit::<libc::termios>::uninit();
    // SAFETY: tcgetattr fills the struct on success; checked before use.
    if unsafe { libc::tcgetattr(fd.as_raw_fd(), t.as_mut_ptr()) } != 0 {
        return Err(io::Error::last_os_error());
    }
    // SAFETY: initialised by the successful tcgetattr above.
    let mut t = unsafe { t.assume_init() };
    // SAFETY: cfmakeraw only edits the struct.
    unsafe { libc::cfmakeraw(&mut t) };
    // SAFETY: valid fd and termios.
    if unsafe { libc::tcsetattr(fd.as_raw_fd(), libc::TCSANOW, &t) } != 0 {
        return Err(io::Error::last_os_error());
    }
    Ok(())
}

/// The master end of a [`PtyPair`].
pub struct PtyMasterLink {
    pair: PtyPair,
}

impl PtyMasterLink {
    pub fn slave_path(&self) -> &Path {
        &self.pair.slave_path
    }
}

/// The master descriptor, so an emulator can `poll(2)` several links at once.
impl AsFd for PtyMasterLink {
    fn as_fd(&self) -> BorrowedFd<'_> {
        self.pair.master.as_fd()
    }
}

impl Link for PtyMasterLink {
    fn read_timeout(
        &mut self,
        buf: &mut [u8],
        timeout: Duration,
    ) -> Result<ReadOutcome, TransportError> {
        fd_read(&mut self.pair.master, buf, timeout)
    }
    fn write_all_timeout(&mut self, data: &[u8], timeout: Duration) -> Result<(), TransportError> {
        fd_write_all(&mut self.pair.master, data, timeout)
    }
    fn is_connected(&self) -> bool {
        true
    }
    fn describe(&self) -> String {
        format!("pty master of {}", self.pair.slave_path.display())
    }
}
