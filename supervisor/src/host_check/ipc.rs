//! iceoryx2's shared memory: its root directory and systemd-logind's `RemoveIPC`, which
//! would delete it under a running stack.

use std::fs;
use std::path::{Path, PathBuf};

use super::{Finding, under};

pub(super) fn parse_bool(v: &str) -> Option<bool> {
    match v.trim().to_ascii_lowercase().as_str() {
        "1" | "yes" | "y" | "true" | "t" | "on" => Some(true),
        "0" | "no" | "n" | "false" | "f" | "off" => Some(false),
        _ => None,
    }
}

/// The last `RemoveIPC=` assignment in the `[Login]` section of one logind.conf file.
pub fn parse_remove_ipc(contents: &str) -> Option<bool> {
    let mut in_login = false;
    let mut value = None;
    for line in contents.lines() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') || line.starts_with(';') {
            continue;
        }
        if line.starts_with('[') {
            in_login = line == "[Login]";
            continue;
        }
        if !in_login {
            continue;
        }
        if let Some((k, v)) = line.split_once('=')
            && k.trim() == "RemoveIPC"
            && let Some(b) = parse_bool(v)
        {
            value = Some(b);
        }
    }
    value
}

/// Where `RemoveIPC` was decided.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RemoveIpc {
    pub enabled: bool,
    /// The file of the deciding assignment, or `None` for systemd's built-in default.
    pub source: Option<PathBuf>,
}

/// logind's effective `RemoveIPC`: the main file, then the drop-ins ordered by file name
/// (a drop-in in a higher-priority directory masks one of the same name), last wins.
/// systemd's default is `yes`.
pub fn effective_remove_ipc(root: &Path) -> RemoveIpc {
    let main_etc = root.join("etc/systemd/logind.conf");
    let main_usr = root.join("usr/lib/systemd/logind.conf");
    let mut files: Vec<PathBuf> = Vec::new();
    if main_etc.is_file() {
        files.push(main_etc);
    } else if main_usr.is_file() {
        files.push(main_usr);
    }
    // lowest priority first; a later directory masks an earlier one's same-named file
    let dirs = [
        "usr/lib/systemd/logind.conf.d",
        "usr/local/lib/systemd/logind.conf.d",
        "run/systemd/logind.conf.d",
        "etc/systemd/logind.conf.d",
    ];
    let mut dropins: std::collections::BTreeMap<String, PathBuf> = Default::default();
    for d in dirs {
        let Ok(rd) = fs::read_dir(root.join(d)) else {
            continue;
        };
        for e in rd.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if name.ends_with(".conf") {
                dropins.insert(name, e.path());
            }
        }
    }
    files.extend(dropins.into_values());
    let mut out = RemoveIpc {
        enabled: true,
        source: None,
    };
    for f in files {
        if let Ok(c) = fs::read_to_string(&f)
            && let Some(v) = parse_remove_ipc(&c)
        {
            out = RemoveIpc {
                enabled: v,
                source: Some(f),
            };
        }
    }
    out
}

/// `root-path` from the `[global]` table of an iceoryx2.toml.
pub fn parse_iceoryx2_root_path(contents: &str) -> Option<String> {
    let v: toml::Table = contents.parse().ok()?;
    v.get("global")?
        .get("root-path")?
        .as_str()
        .map(str::to_string)
}

/// iceoryx2's compiled-in root path on Linux.
pub const ICEORYX2_DEFAULT_ROOT: &str = "/tmp/iceoryx2/";

/// The iceoryx2 root directory: configured path, existence and permissions.
pub fn check_iceoryx2_root(root: &Path) -> Finding {
    use std::os::unix::fs::MetadataExt;
    let cfg_path = under(root, "/etc/iceoryx2/iceoryx2.toml");
    let configured = fs::read_to_string(&cfg_path)
        .ok()
        .and_then(|c| parse_iceoryx2_root_path(&c));
    let from = if configured.is_some() {
        "/etc/iceoryx2/iceoryx2.toml"
    } else {
        "default"
    };
    let dir_abs = configured.unwrap_or_else(|| ICEORYX2_DEFAULT_ROOT.to_string());
    let dir = under(root, &dir_abs);
    const FIX_MISSING: &str = "create it for the service: 'install -d -o fieldctl -g fieldctl \
                               -m 0770 DIR' (deploy/tmpfiles.d/fieldctl.conf does this at boot)";
    match fs::metadata(&dir) {
        Err(_) => {
            let parent = dir
                .parent()
                .map(Path::to_path_buf)
                .unwrap_or_else(|| root.to_path_buf());
            if writable(&parent) {
                Finding::ok(
                    "iceoryx2-root",
                    format!("{dir_abs} ({from}) absent; iceoryx2 will create it"),
                )
            } else {
                Finding::warn(
                    "iceoryx2-root",
                    format!("{dir_abs} ({from}) absent and its parent is not writable"),
                    FIX_MISSING.replace("DIR", &dir_abs),
                )
            }
        }
        Ok(m) if !m.is_dir() => Finding::warn(
            "iceoryx2-root",
            format!("{dir_abs} ({from}) is not a directory"),
            format!(
                "remove it; iceoryx2 needs a directory there. {}",
                FIX_MISSING.replace("DIR", &dir_abs)
            ),
        ),
        Ok(m) => {
            let mode = m.mode() & 0o7777;
            let detail = format!(
                "{dir_abs} ({from}) mode {mode:04o} uid {} gid {}",
                m.uid(),
                m.gid()
            );
            if !writable(&dir) {
                Finding::warn(
                    "iceoryx2-root",
                    detail + ": not writable by this user",
                    format!(
                        "make it belong to the service group: 'chgrp -R fieldctl {dir_abs} && \
                         chmod -R g+rwX {dir_abs}', or run as the fieldctl user"
                    ),
                )
            } else if mode & 0o002 != 0 && mode & 0o1000 == 0 {
                Finding::warn(
                    "iceoryx2-root",
                    detail + ": world-writable without the sticky bit",
                    format!("'chmod 0770 {dir_abs}' and give it to the fieldctl group"),
                )
            } else {
                Finding::ok("iceoryx2-root", detail)
            }
        }
    }
}

pub(super) fn writable(p: &Path) -> bool {
    use std::os::unix::ffi::OsStrExt;
    let Ok(c) = std::ffi::CString::new(p.as_os_str().as_bytes()) else {
        return false;
    };
    // SAFETY: access() reads a NUL-terminated path we own.
    unsafe { libc::access(c.as_ptr(), libc::W_OK | libc::X_OK) == 0 }
}

/// systemd-logind's `RemoveIPC`: with `yes`, logging out removes a regular user's
/// shared memory, which would pull the iceoryx2 segments from under a running stack.
pub fn check_remove_ipc(root: &Path) -> Finding {
    let r = effective_remove_ipc(root);
    let src = r
        .source
        .as_ref()
        .map(|p| {
            let rel = p.strip_prefix(root).unwrap_or(p);
            format!("/{}", rel.display())
        })
        .unwrap_or_else(|| "systemd default".to_string());
    if r.enabled {
        Finding::warn(
            "remove-ipc",
            format!("logind RemoveIPC=yes ({src}); safe only if fieldctl runs as a system user"),
            "install deploy/logind.conf.d/fieldctl.conf as /etc/systemd/logind.conf.d/fieldctl.conf \
             ([Login] RemoveIPC=no), 'systemctl restart systemd-logind', and run the stack as \
             the fieldctl system user",
        )
    } else {
        Finding::ok("remove-ipc", format!("logind RemoveIPC=no ({src})"))
    }
}
