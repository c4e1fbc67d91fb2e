//! Which programs the supervisor may run, and the checks every one of them passes before
//! it is started: the stack file's execs (in `supervisor check` and before `run` starts
//! anything) and every `fieldctl swap --exec` binary.
//!
//! A program is run only if it
//! - exists and is a regular file with an execute bit the supervisor may use;
//! - is owned, like every directory from it up to `/` (after resolving symlinks), by
//!   root or by the supervisor's own uid, and none of them is writable by group or others
//!   unless it is *sticky* (`/tmp`, mode 1777): in a sticky directory only an entry's
//!   owner (here: root or us, checked one level down) can rename or remove it, so the
//!   trusted path below it cannot be swapped by another user. The file itself must never
//!   be writable by group or others.
//!   So only root (or the service user itself, which could run the program anyway) can
//!   have put it there or can replace it; a program another local user wrote never runs
//!   with the supervisor's identity.
//!
//! A `swap --exec` binary must in addition lie under one of `[swap] exec_dirs` (default:
//! the directories of the stack file's own execs). The swap is started with the checked,
//! symlink-free path, and its path and SHA-256 are logged.

use std::fs::Metadata;
use std::os::unix::fs::{FileTypeExt as _, MetadataExt as _};
use std::path::{Path, PathBuf};

use crate::config::StackConfig;

/// Why a program is refused. Every message starts with `exec <path>:`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ExecError {
    #[error("exec {path}: not found")]
    NotFound { path: String },
    #[error("exec {path}: is a directory")]
    Directory { path: String },
    #[error("exec {path}: not a regular file ({kind})")]
    NotRegular { path: String, kind: &'static str },
    #[error("exec {path}: not executable (mode {mode:04o})")]
    NotExecutable { path: String, mode: u32 },
    #[error("exec {path}: not executable by uid {uid} (mode {mode:04o}, owner uid {owner})")]
    NotExecutableByUs {
        path: String,
        mode: u32,
        uid: u32,
        owner: u32,
    },
    #[error("exec {path}: not an absolute path or a bare program name")]
    Relative { path: String },
    #[error("exec {path}: not in [swap] exec_dirs ({dirs})")]
    NotInExecDirs { path: String, dirs: String },
    #[error("exec {path}: {what} {at} is writable by {by} (mode {mode:04o})")]
    Writable {
        path: String,
        what: &'static str,
        at: String,
        by: &'static str,
        mode: u32,
    },
    #[error(
        "exec {path}: {what} {at} belongs to uid {owner}, not root or the supervisor's uid {uid}"
    )]
    Owner {
        path: String,
        what: &'static str,
        at: String,
        owner: u32,
        uid: u32,
    },
    #[error("exec {path}: {reason}")]
    Io { path: String, reason: String },
}

/// The supervisor's effective uid.
pub fn own_uid() -> u32 {
    // SAFETY: geteuid has no preconditions and cannot fail.
    unsafe { libc::geteuid() }
}

fn disp(p: &Path) -> String {
    p.display().to_string()
}

/// Where a program name leads: a path with a '/' as it is (relative to the supervisor's
/// working directory), a bare name next to the supervisor (or its parent, for test
/// executables in `deps/`), then on `PATH` — the lookup `spawn` does.
pub fn locate(exec: &str) -> Result<PathBuf, ExecError> {
    if exec.contains('/') {
        return Ok(crate::process::resolve_exec(exec));
    }
    let next_to_us = crate::process::resolve_exec(exec);
    if next_to_us.is_absolute() {
        return Ok(next_to_us);
    }
    let path = std::env::var_os("PATH").unwrap_or_default();
    for dir in std::env::split_paths(&path) {
        let cand = dir.join(exec);
        if cand.is_file() && dir.is_absolute() {
            return Ok(cand);
        }
    }
    Err(ExecError::NotFound { path: exec.into() })
}

fn kind(m: &Metadata) -> &'static str {
    let t = m.file_type();
    if t.is_symlink() {
        "symlink"
    } else if t.is_fifo() {
        "fifo"
    } else if t.is_socket() {
        "socket"
    } else if t.is_block_device() {
        "block device"
    } else if t.is_char_device() {
        "character device"
    } else {
        "special file"
    }
}

/// Existing regular file with an execute bit for this process (follows symlinks).
pub fn check_file(path: &Path) -> Result<(), ExecError> {
    let p = disp(path);
    let m = match std::fs::metadata(path) {
        Ok(m) => m,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(ExecError::NotFound { path: p });
        }
        Err(e) => {
            return Err(ExecError::Io {
                path: p,
                reason: e.to_string(),
            });
        }
    };
    if m.is_dir() {
        return Err(ExecError::Directory { path: p });
    }
    if !m.is_file() {
        return Err(ExecError::NotRegular {
            path: p,
            kind: kind(&m),
        });
    }
    let mode = m.mode() & 0o7777;
    if mode & 0o111 == 0 {
        return Err(ExecError::NotExecutable { path: p, mode });
    }
    let c = std::ffi::CString::new(std::os::unix::ffi::OsStrExt::as_bytes(path.as_os_str()))
        .map_err(|_| ExecError::Io {
            path: p.clone(),
            reason: "path contains a NUL byte".into(),
        })?;
    // SAFETY: access(2) reads the NUL-terminated path; no other memory is touched.
    if unsafe { libc::access(c.as_ptr(), libc::X_OK) } != 0 {
        return Err(ExecError::NotExecutableByUs {
            path: p,
            mode,
            uid: own_uid(),
            owner: m.uid(),
        });
    }
    Ok(())
}

/// `canon` (symlink-free, absolute) and every directory above it up to `/`: owned by
/// root or `uid`, not writable by group or others.
pub fn check_owners(canon: &Path, uid: u32) -> Result<(), ExecError> {
    let p = disp(canon);
    let mut at = Some(canon);
    let mut what = "file";
    while let Some(dir) = at {
        if dir.as_os_str().is_empty() {
            break;
        }
        let m = std::fs::symlink_metadata(dir).map_err(|e| ExecError::Io {
            path: p.clone(),
            reason: format!("{}: {e}", dir.display()),
        })?;
        let mode = m.mode() & 0o7777;
        if m.uid() != 0 && m.uid() != uid {
            return Err(ExecError::Owner {
                path: p,
                what,
                at: disp(dir),
                owner: m.uid(),
                uid,
            });
        }
        // A sticky directory protects the (trusted, checked above) entry below it.
        let sticky_dir = what == "directory" && mode & 0o1000 != 0;
        if mode & 0o022 != 0 && !sticky_dir {
            return Err(ExecError::Writable {
                path: p,
                what,
                at: disp(dir),
                by: match (mode & 0o020 != 0, mode & 0o002 != 0) {
                    (true, true) => "group and others",
                    (true, false) => "group",
                    _ => "others",
                },
                mode,
            });
        }
        at = dir.parent();
        what = "directory";
    }
    Ok(())
}

fn canonical(path: &Path) -> Result<PathBuf, ExecError> {
    std::fs::canonicalize(path).map_err(|e| match e.kind() {
        std::io::ErrorKind::NotFound => ExecError::NotFound { path: disp(path) },
        _ => ExecError::Io {
            path: disp(path),
            reason: e.to_string(),
        },
    })
}

/// The checks of a stack file's exec: found, a regular executable file, trusted owners
/// all the way up. Returns the symlink-free path the process is started with.
pub fn check_exec(exec: &str) -> Result<PathBuf, ExecError> {
    let path = locate(exec)?;
    check_file(&path)?;
    let canon = canonical(&path)?;
    check_owners(&canon, own_uid())?;
    Ok(canon)
}

/// The checks of a `swap --exec` binary: an absolute path or a bare name, the checks of
/// [`check_exec`], and under one of `dirs` (each resolved through its symlinks).
pub fn check_swap_exec(exec: &str, dirs: &[PathBuf]) -> Result<PathBuf, ExecError> {
    let given = Path::new(exec);
    if exec.contains('/') && !given.is_absolute() {
        return Err(ExecError::Relative { path: exec.into() });
    }
    let path = locate(exec)?;
    check_file(&path)?;
    let canon = canonical(&path)?;
    let inside = dirs.iter().any(|d| {
        let d = std::fs::canonicalize(d).unwrap_or_else(|_| d.clone());
        canon.starts_with(&d) && canon != d
    });
    if !inside {
        return Err(ExecError::NotInExecDirs {
            path: disp(&canon),
            dirs: dirs.iter().map(|d| disp(d)).collect::<Vec<_>>().join(", "),
        });
    }
    check_owners(&canon, own_uid())?;
    Ok(canon)
}

/// `[swap] exec_dirs`, or by default the directories holding the stack's own execs
/// (symlink-free; an exec that cannot be found contributes nothing).
pub fn exec_dirs(cfg: &StackConfig) -> Vec<PathBuf> {
    if let Some(d) = &cfg.exec_dirs {
        return d.clone();
    }
    let mut out: Vec<PathBuf> = Vec::new();
    for p in &cfg.processes {
        if let Ok(path) = locate(&p.exec)
            && let Ok(c) = std::fs::canonicalize(&path)
            && let Some(dir) = c.parent()
            && !out.iter().any(|d| d == dir)
        {
            out.push(dir.to_path_buf());
        }
    }
    out
}

/// Every process's exec of the stack checked ([`check_exec`]); all refusals in one error,
/// one `process <name>: exec ...: reason` per line part, joined by "; ".
pub fn check_stack(cfg: &StackConfig) -> Result<Vec<PathBuf>, String> {
    let mut ok = Vec::new();
    let mut bad = Vec::new();
    for p in &cfg.processes {
        match check_exec(&p.exec) {
            Ok(c) => ok.push(c),
            Err(e) => bad.push(format!("process {}: {e}", p.name)),
        }
    }
    if bad.is_empty() {
        Ok(ok)
    } else {
        Err(bad.join("; "))
    }
}

/// SHA-256 of a file, lowercase hex.
pub fn sha256_file(path: &Path) -> std::io::Result<String> {
    use sha2::Digest as _;
    use std::io::Read as _;
    let mut f = std::fs::File::open(path)?;
    let mut h = sha2::Sha256::new();
    let mut buf = vec![0u8; 256 * 1024];
    loop {
        let n = f.read(&mut buf)?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(h.finalize()
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect::<String>())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::fs::PermissionsExt as _;

    fn chmod(p: &Path, mode: u32) {
        std::fs::set_permissions(p, std::fs::Permissions::from_mode(mode)).unwrap();
    }

    /// A directory under the target dir (not /tmp, which is world-writable).
    fn safe_dir() -> tempfile::TempDir {
        let base = Path::new(env!("CARGO_MANIFEST_DIR")).join("../target/exec-policy-tests");
        std::fs::create_dir_all(&base).unwrap();
        chmod(&base, 0o755);
        let base = std::fs::canonicalize(base).unwrap();
        let d = tempfile::Builder::new()
            .prefix("ep")
            .tempdir_in(&base)
            .unwrap();
        chmod(d.path(), 0o755);
        d
    }

    fn script(dir: &Path, name: &str, mode: u32) -> PathBuf {
        let p = dir.join(name);
        std::fs::write(&p, "#!/bin/sh\nexit 0\n").unwrap();
        chmod(&p, mode);
        p
    }

    #[test]
    fn file_checks_name_the_reason() {
        let d = safe_dir();
        let e = check_exec(&d.path().display().to_string()).unwrap_err();
        assert_eq!(
            e.to_string(),
            format!("exec {}: is a directory", d.path().display())
        );
        let f = script(d.path(), "plain", 0o644);
        let e = check_exec(&f.display().to_string()).unwrap_err();
        assert_eq!(
            e.to_string(),
            format!("exec {}: not executable (mode 0644)", f.display())
        );
        let missing = d.path().join("missing");
        let e = check_exec(&missing.display().to_string()).unwrap_err();
        assert_eq!(
            e.to_string(),
            format!("exec {}: not found", missing.display())
        );
        let e = check_exec("no-such-program-anywhere-fieldctl").unwrap_err();
        assert_eq!(
            e.to_string(),
            "exec no-such-program-anywhere-fieldctl: not found"
        );
        let e = check_exec("/dev/null").unwrap_err();
        assert!(
            e.to_string()
                .contains("not a regular file (character device)"),
            "{e}"
        );
        let good = script(d.path(), "good", 0o755);
        assert_eq!(
            check_exec(&good.display().to_string()).unwrap(),
            std::fs::canonicalize(&good).unwrap()
        );
    }

    #[test]
    fn writable_file_or_directory_is_refused() {
        let d = safe_dir();
        let f = script(d.path(), "gw", 0o775);
        let e = check_exec(&f.display().to_string()).unwrap_err();
        assert!(
            e.to_string().contains("file") && e.to_string().contains("writable by group"),
            "{e}"
        );
        let sub = d.path().join("open");
        std::fs::create_dir(&sub).unwrap();
        chmod(&sub, 0o777);
        let f = script(&sub, "x", 0o755);
        let e = check_exec(&f.display().to_string()).unwrap_err();
        assert!(
            e.to_string().contains(&format!(
                "directory {} is writable by group and others",
                sub.display()
            )),
            "{e}"
        );
        // a sticky world-writable directory (like /tmp) keeps a trusted entry below it
        // ours: accepted; without the sticky bit it is refused
        let sticky = d.path().join("sticky");
        std::fs::create_dir(&sticky).unwrap();
        let inner = sticky.join("ours");
        std::fs::create_dir(&inner).unwrap();
        chmod(&inner, 0o755);
        let f = script(&inner, "x", 0o755);
        chmod(&sticky, 0o1777);
        assert!(check_exec(&f.display().to_string()).is_ok());
        chmod(&sticky, 0o0777);
        let e = check_exec(&f.display().to_string()).unwrap_err();
        assert!(
            e.to_string().contains(&format!(
                "directory {} is writable by group and others",
                sticky.display()
            )),
            "{e}"
        );
        chmod(&sticky, 0o755);
        // a file directly in a sticky directory must itself not be writable
        let t = tempfile::tempdir().unwrap();
        chmod(t.path(), 0o755);
        let f = script(t.path(), "x", 0o757);
        let e = check_exec(&f.display().to_string()).unwrap_err();
        assert!(e.to_string().contains("writable by others"), "{e}");
    }

    #[test]
    fn swap_exec_must_be_in_exec_dirs_and_absolute() {
        let d = safe_dir();
        let f = script(d.path(), "bridge2", 0o755);
        let dirs = vec![d.path().to_path_buf()];
        assert!(check_swap_exec(&f.display().to_string(), &dirs).is_ok());
        let other = safe_dir();
        let g = script(other.path(), "bridge3", 0o755);
        let e = check_swap_exec(&g.display().to_string(), &dirs).unwrap_err();
        assert!(e.to_string().contains("not in [swap] exec_dirs"), "{e}");
        let e = check_swap_exec("./bridge2", &dirs).unwrap_err();
        assert_eq!(
            e.to_string(),
            "exec ./bridge2: not an absolute path or a bare program name"
        );
        // a symlink inside an exec dir to a binary outside is judged by its target
        let link = d.path().join("link");
        std::os::unix::fs::symlink(&g, &link).unwrap();
        let e = check_swap_exec(&link.display().to_string(), &dirs).unwrap_err();
        assert!(e.to_string().contains("not in [swap] exec_dirs"), "{e}");
    }

    #[test]
    fn owner_must_be_root_or_us() {
        if own_uid() != 0 {
            return; // only root can give a file away
        }
        let d = safe_dir();
        let f = script(d.path(), "foreign", 0o755);
        let c = std::ffi::CString::new(f.display().to_string()).unwrap();
        // SAFETY: chown(2) on a NUL-terminated path.
        assert_eq!(unsafe { libc::chown(c.as_ptr(), 4242, 4242) }, 0);
        let e = check_exec(&f.display().to_string()).unwrap_err();
        assert!(
            e.to_string().contains("belongs to uid 4242, not root"),
            "{e}"
        );
    }

    #[test]
    fn sha256_of_a_file() {
        let d = safe_dir();
        let p = d.path().join("abc");
        std::fs::write(&p, "abc").unwrap();
        assert_eq!(
            sha256_file(&p).unwrap(),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
    }
}
