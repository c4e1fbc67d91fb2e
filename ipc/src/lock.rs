//! One process per (instance, role, id): an advisory `flock` on a file in the runtime
//! directory.
//!
//! iceoryx2 happily lets two kernels publish drive commands on the same service, which
//! would make two controllers fight over one machine. So every singleton process takes
//! this lock before opening any port. The kernel holds `fieldctl-<instance>-kernel.lock`.
//! The lock is released by the OS when the process exits, also on `SIGKILL`, so it is
//! never stale; the file holds the owner's pid for the error message.
//!
//! Runtime directory: `$FIELDCTL_RUNTIME_DIR`, else `$XDG_RUNTIME_DIR/fieldctl`, else
//! `/tmp/fieldctl-<uid>` (created with mode 0700).

use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, Write};
use std::os::fd::AsRawFd;
use std::os::unix::fs::{DirBuilderExt, OpenOptionsExt};
use std::path::{Path, PathBuf};

use crate::msg::Role;
use crate::names::{Instance, NameError, validate_segment};

/// Lock acquisition failure.
#[derive(Debug, thiserror::Error)]
pub enum LockError {
    #[error(
        "another {role} for instance {instance:?} is already running (pid {pid}); lock file {path}; \
         stop it first or choose another instance name"
    )]
    Held {
        instance: String,
        role: &'static str,
        pid: String,
        path: PathBuf,
    },
    #[error("lock file {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error(transparent)]
    Name(#[from] NameError),
}

/// The runtime directory for lock files.
pub fn runtime_dir() -> PathBuf {
    if let Some(d) = std::env::var_os("FIELDCTL_RUNTIME_DIR") {
        return PathBuf::from(d);
    }
    if let Some(d) = std::env::var_os("XDG_RUNTIME_DIR") {
        return PathBuf::from(d).join("fieldctl");
    }
    // SAFETY: getuid has no preconditions.
    let uid = unsafe { libc::getuid() };
    PathBuf::from(format!("/tmp/fieldctl-{uid}"))
}

/// A held singleton lock; released on drop or process exit.
#[derive(Debug)]
pub struct InstanceLock {
    file: File,
    path: PathBuf,
}

impl InstanceLock {
    /// Take the lock of (`instance`, `role`, `id`) in [`runtime_dir`]. `id` may be empty
    /// for a role that is unique per instance (kernel, supervisor).
    pub fn acquire(instance: &Instance, role: Role, id: &str) -> Result<Self, LockError> {
        Self::acquire_in(&runtime_dir(), instance, role, id)
    }

    /// As [`Self::acquire`], in `dir`.
    pub fn acquire_in(
        dir: &Path,
        instance: &Instance,
        role: Role,
        id: &str,
    ) -> Result<Self, LockError> {
        let io = |path: &Path| {
            let path = path.to_owned();
            move |source| LockError::Io { path, source }
        };
        std::fs::DirBuilder::new()
            .recursive(true)
            .mode(0o700)
            .create(dir)
            .map_err(io(dir))?;
        let file_name = if id.is_empty() {
            format!("fieldctl-{instance}-{}.lock", role.slug())
        } else {
            validate_segment("process id", id)?;
            format!("fieldctl-{instance}-{}-{id}.lock", role.slug())
        };
        let path = dir.join(file_name);
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .mode(0o600)
            .open(&path)
            .map_err(io(&path))?;
        // SAFETY: valid fd owned by `file`.
        let rc = unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) };
        if rc != 0 {
            let err = std::io::Error::last_os_error();
            if err.raw_os_error() == Some(libc::EWOULDBLOCK) {
                let mut pid = String::new();
                let _ = file.read_to_string(&mut pid);
                let pid = pid.trim();
                return Err(LockError::Held {
                    instance: instance.to_string(),
                    role: role.slug(),
                    pid: if pid.is_empty() {
                        "unknown".into()
                    } else {
                        pid.into()
                    },
                    path,
                });
            }
            return Err(io(&path)(err));
        }
        file.set_len(0).map_err(io(&path))?;
        file.rewind().map_err(io(&path))?;
        writeln!(file, "{}", std::process::id()).map_err(io(&path))?;
        file.flush().map_err(io(&path))?;
        Ok(Self { file, path })
    }

    /// The lock file.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

impl Drop for InstanceLock {
    fn drop(&mut self) {
        // Truncate before unlocking: a racing acquirer then never reads our pid as
        // the owner. The file itself stays (removing it would race with acquirers).
        let _ = self.file.set_len(0);
        // SAFETY: valid fd owned by `self.file`.
        unsafe { libc::flock(self.file.as_raw_fd(), libc::LOCK_UN) };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn second_lock_is_refused_until_the_first_drops() {
        let dir = tempfile::tempdir().unwrap();
        let inst = Instance::new("lock-test").unwrap();
        let a = InstanceLock::acquire_in(dir.path(), &inst, Role::Kernel, "").unwrap();
        let content = std::fs::read_to_string(a.path()).unwrap();
        assert_eq!(content.trim(), std::process::id().to_string());
        // flock locks belong to the open file description, so a second open in the
        // same process conflicts like another process would.
        match InstanceLock::acquire_in(dir.path(), &inst, Role::Kernel, "") {
            Err(LockError::Held { pid, role, .. }) => {
                assert_eq!(pid, std::process::id().to_string());
                assert_eq!(role, "kernel");
            }
            other => panic!("expected Held, got {other:?}"),
        }
        // Another role or instance is independent.
        let _b = InstanceLock::acquire_in(dir.path(), &inst, Role::Supervisor, "").unwrap();
        let other = Instance::new("lock-test-2").unwrap();
        let _c = InstanceLock::acquire_in(dir.path(), &other, Role::Kernel, "").unwrap();
        drop(a);
        let _d = InstanceLock::acquire_in(dir.path(), &inst, Role::Kernel, "").unwrap();
    }

    #[test]
    fn bad_id_is_rejected() {
        let dir = tempfile::tempdir().unwrap();
        let inst = Instance::new("x").unwrap();
        assert!(matches!(
            InstanceLock::acquire_in(dir.path(), &inst, Role::VfdBridge, "a/b"),
            Err(LockError::Name(_))
        ));
    }
}
