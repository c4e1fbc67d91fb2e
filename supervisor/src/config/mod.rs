//! Stack configuration: one TOML file describes a machine's whole stack (kernel, bridges,
//! optionally the simulator with its device emulators), the latency budget and the safety
//! limits, restart policy and the control socket.
//!
//! Parsing is two-stage: [`RawStack`] mirrors the file (serde, unknown keys refused), then
//! [`StackConfig::from_raw`] validates every value into typed, SI quantities and names the
//! offending field and its allowed range on error.
//!
//! Units: durations in the file are milliseconds (`*_ms`), lengths metres (`*_m`). All
//! durations in [`StackConfig`] are *machine time*; [`StackConfig::wall`] divides them by
//! the time scale K for a simulated field that runs K times faster than real time.

use std::path::{Path, PathBuf};
use std::time::Duration;

use serde::Deserialize;

mod validate;

/// How errors name the one time-scale range ([`fieldctl_app::TimeScale`]).
const TIME_SCALE_RANGE: &str = "1 ..= 1000";

/// A TOML error as one line, `line L, column C: <message>` (the parser's own `Display`
/// quotes the source over several lines).
fn toml_error(text: &str, e: &toml::de::Error) -> String {
    let msg = e.message().trim();
    match e.span().and_then(|s| text.get(..s.start)) {
        Some(before) => {
            let line = before.matches('\n').count() + 1;
            let col = before.len() - before.rfind('\n').map_or(0, |i| i + 1) + 1;
            format!("TOML error at line {line}, column {col}: {msg}")
        }
        None => format!("TOML error: {msg}"),
    }
}

/// A validation or parse error; every variant names the field.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ConfigError {
    #[error("cannot read {path}: {reason}")]
    Read { path: String, reason: String },
    #[error("{0}")]
    Parse(String),
    #[error("`{field}` = {value} is out of range: allowed {allowed}")]
    OutOfRange {
        field: String,
        value: String,
        allowed: String,
    },
    #[error("`{field}`: {reason}")]
    Invalid { field: String, reason: String },
}

fn range<T: std::fmt::Display>(field: &str, value: T, allowed: &str) -> ConfigError {
    ConfigError::OutOfRange {
        field: field.into(),
        value: value.to_string(),
        allowed: allowed.into(),
    }
}

fn invalid(field: impl Into<String>, reason: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        field: field.into(),
        reason: reason.into(),
    }
}

// ---------------------------------------------------------------- raw file layout

/// The file as written. See `docs/configuration.md` for every key.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawStack {
    pub stack: RawStackSection,
    #[serde(default)]
    pub budget: RawBudget,
    #[serde(default)]
    pub restart: RawRestart,
    #[serde(default)]
    pub control: RawControl,
    #[serde(default)]
    pub swap: RawSwap,
    #[serde(default, rename = "process")]
    pub processes: Vec<RawProcess>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawStackSection {
    pub name: String,
    /// iceoryx2 service prefix of this machine instance.
    pub instance: String,
    pub machine: String,
    #[serde(default)]
    pub time_scale: Option<f64>,
    /// Length of the simulated course, m: `{course_m}` in process arguments (the
    /// field's distance and the kernel's end of run). `--course-m` overrides it.
    #[serde(default)]
    pub course_m: Option<f64>,
    #[serde(default)]
    pub arm_on_start: bool,
    /// Name of the process whose clean exit ends the run (e.g. the simulator).
    #[serde(default)]
    pub finish_with: Option<String>,
    /// Hard limit on the run, wall-clock seconds (0 = none).
    #[serde(default)]
    pub max_run_s: Option<f64>,
    /// Unattended runs (a simulated field): end the run, with its report, this many
    /// wall-clock seconds after a safe stop that nobody re-armed. None: wait for the
    /// operator (a real machine).
    #[serde(default)]
    pub end_after_stop_s: Option<f64>,
}

#[derive(Debug, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct RawBudget {
    pub total_ms: Option<f64>,
    pub bridge_return_ms: Option<f64>,
    pub heartbeat_deadline_ms: Option<f64>,
    pub rtk_fix_grace_ms: Option<f64>,
    pub sync_limit_m: Option<f64>,
    pub sync_stop_margin_m: Option<f64>,
    pub swap_healthy_ms: Option<f64>,
    pub health_window_ms: Option<f64>,
}

#[derive(Debug, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct RawRestart {
    pub initial_backoff_ms: Option<f64>,
    pub max_backoff_ms: Option<f64>,
    pub max_restarts: Option<u32>,
}

#[derive(Debug, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct RawControl {
    pub socket: Option<String>,
    pub mode: Option<u32>,
    /// Group (name or number) whose members may read: `status`, `latency`.
    pub viewer_group: Option<String>,
    /// Group (name or number) whose members may act: `arm`, `stop`, `swap`, `shutdown`
    /// and every other request (and read).
    pub operator_group: Option<String>,
}

#[derive(Debug, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct RawSwap {
    /// Absolute directories a `swap --exec` binary must lie in (after resolving
    /// symlinks). Default: the directories of the stack's own process execs.
    pub exec_dirs: Option<Vec<String>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawProcess {
    pub name: String,
    pub kind: String,
    pub exec: String,
    #[serde(default)]
    pub args: Vec<String>,
    #[serde(default)]
    pub transport: Option<String>,
    #[serde(default)]
    pub wait_path: Option<String>,
    #[serde(default)]
    pub restart: Option<bool>,
    /// `<role>/<id>` of the process's iceoryx2 heartbeat service, e.g. `rtk-bridge/tower0`.
    #[serde(default)]
    pub heartbeat: Option<String>,
    /// The bridge's output topic: `rtk/<receiver>`, `imu/<id>`, `drive/<bus>` or `steer/<bus>`.
    #[serde(default)]
    pub data: Option<String>,
    /// A text report the process writes; printed in the final report.
    #[serde(default)]
    pub report_file: Option<String>,
    /// The simulated field's end file (`key = value`: how its run ended, where the
    /// machine stands); the run's outcome is judged with it.
    #[serde(default)]
    pub end_file: Option<String>,
    /// Staleness limit of `data`, ms machine time (default `budget.total_ms`).
    #[serde(default)]
    pub stale_ms: Option<f64>,
    /// A serial bridge that locks its port and waits for it at start (vfd-bridge): a
    /// hot swap starts the replacement at once instead of after the old one exited.
    #[serde(default)]
    pub port_lock: Option<bool>,
    /// A bridge that understands a hot-swap handover (can-bridge): on `fieldctl swap`
    /// the old process gets SIGUSR1 instead of SIGTERM and exits without the actions
    /// of a real stop (the wheels are not halted, no final status is published).
    #[serde(default)]
    pub handover: Option<bool>,
}

// ---------------------------------------------------------------- validated

/// Which machine the stack drives.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Machine {
    Irrigator,
    Sprayer,
}

/// What a supervised process is; decides how its death is judged.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ProcessKind {
    /// The control kernel.
    Kernel,
    /// An I/O bridge; hot-swappable.
    Bridge,
    /// The simulator hosting the device emulators (the "field").
    Sim,
    /// The flight recorder (`fieldctl-recorder`): only subscribes. Its death never
    /// stops the machine (it is restarted and named in the status and the report);
    /// list it first so it starts before and stops after everything else.
    Recorder,
}

/// How a bridge reaches its device; decides the hot-swap order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Transport {
    /// TCP: a second connection can exist, so the new process starts before the old stops.
    Tcp,
    /// Serial port / pty: exclusive, so the old process stops before the new starts.
    Serial,
    /// No device link (kernel, simulator).
    None,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Budget {
    /// Sensor receive time to drive write-ack, machine time.
    pub total: Duration,
    /// A dead process must be back (heartbeating) within this, else safe stop. < total.
    pub bridge_return: Duration,
    /// A process that sent no heartbeat for this long is hung (e.g. SIGSTOPped). Wall
    /// clock, never scaled by K (heartbeat rates are real-time properties).
    pub heartbeat_deadline: Duration,
    /// RTK fixed solution may be lost for this long before a safe stop.
    pub rtk_fix_grace: Duration,
    /// |sync error| of any tower beyond this is a safe stop, metres.
    pub sync_limit_m: f64,
    /// The kernel's predicted sync error at standstill beyond `sync_limit_m` less this
    /// is a safe stop, metres.
    pub sync_stop_margin_m: f64,
    /// A swapped-in bridge must be healthy within this, else safe stop. <= total.
    pub swap_healthy: Duration,
    /// Arming needs every input healthy for this long since its last fault. Wall
    /// clock, never scaled by K: the bridges judge their delivery over a 5 s window
    /// of real time (`io_bridge::health::DROP_WINDOW_NS`).
    pub health_window: Duration,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RestartPolicy {
    pub initial_backoff: Duration,
    pub max_backoff: Duration,
    pub max_restarts: u32,
}

#[derive(Debug, Clone, PartialEq)]
pub struct ProcessSpec {
    pub name: String,
    pub kind: ProcessKind,
    /// As written; resolved at spawn time (next to `fieldctl`, then `PATH`).
    pub exec: String,
    /// Placeholders not yet expanded (see [`expand`]).
    pub args: Vec<String>,
    pub transport: Transport,
    pub wait_path: Option<String>,
    pub restart: bool,
    pub heartbeat: Option<(String, String)>,
    pub data: Option<DataTopic>,
    pub report_file: Option<String>,
    /// `kind = "sim"` only: its end file, read when the run ends ([`crate::outcome`]).
    pub end_file: Option<String>,
    /// Staleness limit of `data`, machine time.
    pub stale: Duration,
    /// The process locks its serial port and waits for it (see [`RawProcess`]).
    pub port_lock: bool,
    /// A swap tells the old process with SIGUSR1 (a handover), not SIGTERM.
    pub handover: bool,
}

/// A bridge output the supervisor subscribes to (sample ages, fix, faults, swap gaps).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum DataTopic {
    Rtk(String),
    Imu(String),
    Drive(String),
    Steer(String),
}

impl DataTopic {
    pub fn label(&self) -> String {
        match self {
            DataTopic::Rtk(r) => format!("rtk/{r}"),
            DataTopic::Imu(r) => format!("imu/{r}"),
            DataTopic::Drive(b) => format!("drive/{b}"),
            DataTopic::Steer(b) => format!("steer/{b}"),
        }
    }
}

/// Heartbeat roles a process may declare (the ipc role slugs).
pub const ROLES: [&str; 8] = [
    "kernel",
    "rtk-bridge",
    "imu-bridge",
    "vfd-bridge",
    "can-bridge",
    "sim",
    "bench",
    "recorder",
];

/// Lowercase name segment as the ipc contract requires: `[a-z0-9][a-z0-9_-]{0,31}`.
fn check_segment(field: &str, s: &str) -> Result<(), ConfigError> {
    let ok_first = s
        .as_bytes()
        .first()
        .is_some_and(|c| c.is_ascii_lowercase() || c.is_ascii_digit());
    let ok = s.len() <= 32
        && ok_first
        && s.bytes()
            .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == b'-' || c == b'_');
    if ok {
        Ok(())
    } else {
        Err(invalid(
            field,
            format!("{s:?}: allowed 1..=32 characters of [a-z0-9_-], starting with [a-z0-9]"),
        ))
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct StackConfig {
    pub name: String,
    pub instance: String,
    pub machine: Machine,
    /// K: simulated time runs K times faster than wall time (1 on a real machine).
    pub time_scale: f64,
    /// `{course_m}`, m.
    pub course_m: Option<f64>,
    pub arm_on_start: bool,
    pub finish_with: Option<String>,
    pub max_run: Option<Duration>,
    pub end_after_stop: Option<Duration>,
    pub budget: Budget,
    pub restart: RestartPolicy,
    pub socket: Option<PathBuf>,
    pub socket_mode: u32,
    /// `[control] viewer_group` / `operator_group` as written (a name or a gid); resolved
    /// on the host that runs the stack ([`resolve_group`]: `supervisor check` and `run`).
    pub viewer_group: Option<String>,
    pub operator_group: Option<String>,
    /// `[swap] exec_dirs`; None: the directories of the processes' execs.
    pub exec_dirs: Option<Vec<PathBuf>>,
    pub processes: Vec<ProcessSpec>,
    /// Directory of the config file, for `{config_dir}`.
    pub config_dir: PathBuf,
}

fn ms(
    field: &str,
    v: Option<f64>,
    default: f64,
    lo: f64,
    hi: f64,
) -> Result<Duration, ConfigError> {
    // every figure derived from these (causes, wire details, reports) is whole ms: a
    // fraction in the file would be silently rounded somewhere, so it is refused
    if let Some(x) = v
        && x.is_finite()
        && x.fract() != 0.0
    {
        return Err(invalid(field, format!("{x} must be a whole number of ms")));
    }
    let v = v.unwrap_or(default);
    if !v.is_finite() || v < lo || v > hi {
        return Err(range(field, v, &format!("{lo} ..= {hi} ms")));
    }
    Ok(Duration::from_secs_f64(v / 1000.0))
}

/// A Unix group of the control socket's access rules.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Group {
    /// As written in the file.
    pub name: String,
    pub gid: u32,
}

/// Resolves a group name (or a decimal gid) from the system's group database.
pub fn resolve_group(field: &str, name: &str) -> Result<Group, ConfigError> {
    if let Ok(gid) = name.parse::<u32>() {
        return Ok(Group {
            name: name.to_string(),
            gid,
        });
    }
    let c = std::ffi::CString::new(name)
        .map_err(|_| invalid(field, format!("{name:?}: not a group name")))?;
    let mut buf = vec![0u8; 16 * 1024];
    // SAFETY: libc::group is plain old data; all-zero is a valid value.
    let mut grp: libc::group = unsafe { std::mem::zeroed() };
    let mut result: *mut libc::group = std::ptr::null_mut();
    // SAFETY: getgrnam_r writes into `grp` and `buf` (its length passed) and sets
    // `result` to null or to &grp; only gr_gid (a copy) is used, before buf is dropped.
    let rc = unsafe {
        libc::getgrnam_r(
            c.as_ptr(),
            &mut grp,
            buf.as_mut_ptr().cast(),
            buf.len(),
            &mut result,
        )
    };
    if rc != 0 || result.is_null() {
        return Err(invalid(
            field,
            format!("group {name:?} does not exist on this host"),
        ));
    }
    Ok(Group {
        name: name.to_string(),
        gid: grp.gr_gid,
    })
}

/// Instance names go into iceoryx2 service names and file names.
fn check_ident(field: &str, s: &str) -> Result<(), ConfigError> {
    if s.is_empty() || s.len() > 32 {
        return Err(range(field, format!("{s:?}"), "1 ..= 32 characters"));
    }
    if !s
        .chars()
        .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
    {
        return Err(invalid(
            field,
            format!("{s:?} may contain only ASCII letters, digits, '-' and '_'"),
        ));
    }
    Ok(())
}

impl StackConfig {
    /// Reads, parses and validates a stack file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError::Read {
            path: path.display().to_string(),
            reason: e.to_string(),
        })?;
        let dir = path.parent().map(Path::to_path_buf).unwrap_or_default();
        let dir = if dir.as_os_str().is_empty() {
            PathBuf::from(".")
        } else {
            dir
        };
        // processes run in the run directory: `{config_dir}` must not depend on the cwd
        let dir = std::fs::canonicalize(&dir).unwrap_or(dir);
        Self::parse(&text, dir)
    }

    pub fn parse(text: &str, config_dir: PathBuf) -> Result<Self, ConfigError> {
        let raw: RawStack =
            toml::from_str(text).map_err(|e| ConfigError::Parse(toml_error(text, &e)))?;
        Self::from_raw(raw, config_dir)
    }

    pub fn from_raw(raw: RawStack, config_dir: PathBuf) -> Result<Self, ConfigError> {
        let s = raw.stack;
        let stack = validate::stack(&s)?;
        let budget = validate::budget(&raw.budget)?;
        let restart = validate::restart(&raw.restart)?;
        let control = validate::control(raw.control)?;
        let exec_dirs = validate::swap(raw.swap)?;
        let total_ms = budget.total.as_secs_f64() * 1000.0;
        let processes = validate::processes(
            raw.processes,
            s.finish_with.as_ref(),
            s.course_m.is_some(),
            total_ms,
        )?;
        Ok(StackConfig {
            name: s.name,
            instance: s.instance,
            machine: stack.machine,
            time_scale: stack.time_scale,
            course_m: stack.course_m,
            arm_on_start: s.arm_on_start,
            finish_with: s.finish_with,
            max_run: stack.max_run,
            end_after_stop: stack.end_after_stop,
            budget,
            restart,
            socket: control.socket,
            socket_mode: control.socket_mode,
            viewer_group: control.viewer_group,
            operator_group: control.operator_group,
            exec_dirs,
            processes,
            config_dir,
        })
    }

    /// The budget in wall-clock time: every duration divided by K.
    pub fn wall(&self) -> Budget {
        let k = self.time_scale;
        let d = |x: Duration| Duration::from_secs_f64(x.as_secs_f64() / k);
        let b = self.budget;
        Budget {
            total: d(b.total),
            bridge_return: d(b.bridge_return),
            heartbeat_deadline: b.heartbeat_deadline,
            rtk_fix_grace: d(b.rtk_fix_grace),
            sync_limit_m: b.sync_limit_m,
            sync_stop_margin_m: b.sync_stop_margin_m,
            swap_healthy: d(b.swap_healthy),
            health_window: b.health_window,
        }
    }

    /// Applies the command line's `--instance` / `--time-scale`, validated like the file.
    pub fn override_with(
        &mut self,
        instance: Option<&str>,
        time_scale: Option<f64>,
        course_m: Option<f64>,
    ) -> Result<(), ConfigError> {
        if let Some(c) = course_m {
            if self.course_m.is_none() {
                return Err(invalid(
                    "--course-m",
                    "this stack has no course (no stack.course_m / {course_m})",
                ));
            }
            self.course_m = Some(course("--course-m", c)?);
        }
        if let Some(i) = instance {
            check_segment("--instance", i)?;
            self.instance = i.to_string();
        }
        if let Some(k) = time_scale {
            if fieldctl_app::TimeScale::check(k).is_err() {
                return Err(range("--time-scale", k, TIME_SCALE_RANGE));
            }
            self.time_scale = k;
        }
        Ok(())
    }

    pub fn process(&self, name: &str) -> Option<&ProcessSpec> {
        self.processes.iter().find(|p| p.name == name)
    }
}

const PLACEHOLDERS: [&str; 6] = [
    "instance",
    "config_dir",
    "run_dir",
    "time_scale",
    "name",
    "course_m",
];

/// A course length: 0.5 m ..= 10 km.
fn course(field: &str, v: f64) -> Result<f64, ConfigError> {
    if v.is_finite() && (0.5..=10_000.0).contains(&v) {
        Ok(v)
    } else {
        Err(range(field, v, "0.5 ..= 10000 m"))
    }
}

fn check_placeholders(field: &str, s: &str) -> Result<(), ConfigError> {
    let mut rest = s;
    while let Some(start) = rest.find('{') {
        let Some(len) = rest[start..].find('}') else {
            return Err(invalid(field, format!("unclosed '{{' in {s:?}")));
        };
        let key = &rest[start + 1..start + len];
        if let Some(ep) = key.strip_prefix(ENDPOINT_PREFIX) {
            if ep.is_empty() || ep.contains(char::is_whitespace) {
                return Err(invalid(
                    field,
                    format!(
                        "{{{key}}} in {s:?}: name an endpoint of the ready file, e.g. {{endpoint:rtk1}}"
                    ),
                ));
            }
        } else if !PLACEHOLDERS.contains(&key) {
            return Err(invalid(
                field,
                format!("unknown placeholder {{{key}}} in {s:?}: allowed {PLACEHOLDERS:?}"),
            ));
        }
        rest = &rest[start + len + 1..];
    }
    Ok(())
}

/// `{endpoint:<what>}`: the address of endpoint `<what>` as the process's ready file
/// (its `wait_path`) lists it, read each time the process is started: the simulated
/// field's listeners take ports the OS chose (docs/simulator.md, "Endpoints").
pub const ENDPOINT_PREFIX: &str = "endpoint:";

/// Why `{endpoint:...}` could not be resolved.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{{endpoint:{what}}}: {reason}")]
pub struct EndpointError {
    pub what: String,
    pub reason: String,
}

/// Replaces every `{endpoint:<what>}` in `args` with the address `ready` (the text of a
/// ready file, one `<what> tcp <host:port>` or `<what> pty <path> <slave>` per line)
/// gives: the TCP address, or the pty's path. `ready_path` names the file in errors.
pub fn resolve_endpoints(
    args: &[String],
    ready: &str,
    ready_path: &Path,
) -> Result<Vec<String>, EndpointError> {
    let lookup = |what: &str| -> Result<String, EndpointError> {
        for l in ready.lines() {
            let mut f = l.split_whitespace();
            if f.next() != Some(what) {
                continue;
            }
            return match (f.next(), f.next()) {
                (Some("tcp" | "pty"), Some(addr)) => Ok(addr.to_string()),
                _ => Err(EndpointError {
                    what: what.into(),
                    reason: format!("malformed line {l:?} in {}", ready_path.display()),
                }),
            };
        }
        let known: Vec<&str> = ready
            .lines()
            .filter_map(|l| l.split_whitespace().next())
            .collect();
        Err(EndpointError {
            what: what.into(),
            reason: format!(
                "{} lists no endpoint {what:?} (it lists {known:?})",
                ready_path.display()
            ),
        })
    };
    args.iter()
        .map(|a| {
            let mut out = String::new();
            let mut rest = a.as_str();
            let open = format!("{{{ENDPOINT_PREFIX}");
            while let Some(start) = rest.find(&open) {
                let Some(len) = rest[start..].find('}') else {
                    break;
                };
                out.push_str(&rest[..start]);
                out.push_str(&lookup(&rest[start + open.len()..start + len])?);
                rest = &rest[start + len + 1..];
            }
            out.push_str(rest);
            Ok(out)
        })
        .collect()
}

/// True if an argument names an endpoint of a ready file.
pub fn uses_endpoint(arg: &str) -> bool {
    arg.contains(&format!("{{{ENDPOINT_PREFIX}"))
}

/// Values substituted into process arguments.
#[derive(Debug, Clone)]
pub struct Vars<'a> {
    pub instance: &'a str,
    pub config_dir: &'a Path,
    pub run_dir: &'a Path,
    pub time_scale: f64,
    pub name: &'a str,
    /// `{course_m}` (empty when the stack has none; validation refuses that use).
    pub course_m: Option<f64>,
}

/// Expands `{instance}`, `{config_dir}`, `{run_dir}`, `{time_scale}` and `{name}`.
pub fn expand(s: &str, v: &Vars<'_>) -> String {
    s.replace("{instance}", v.instance)
        .replace("{config_dir}", &v.config_dir.display().to_string())
        .replace("{run_dir}", &v.run_dir.display().to_string())
        .replace("{time_scale}", &v.time_scale.to_string())
        .replace(
            "{course_m}",
            &v.course_m.map_or(String::new(), |c| c.to_string()),
        )
        .replace("{name}", v.name)
}

#[cfg(test)]
mod tests;
