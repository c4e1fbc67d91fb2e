//! The validators of [`StackConfig::from_raw`], one per section of the file, in the
//! order the file is checked (the first error is the one reported).

use std::collections::BTreeSet;
use std::path::PathBuf;
use std::time::Duration;

#[cfg(doc)]
use super::StackConfig;
use super::{
    Budget, ConfigError, DataTopic, Machine, ProcessKind, ProcessSpec, ROLES, RawBudget,
    RawControl, RawProcess, RawRestart, RawStackSection, RawSwap, RestartPolicy, TIME_SCALE_RANGE,
    Transport, check_ident, check_placeholders, check_segment, course, invalid, ms, range,
};

/// `[stack]` less what is copied as written.
pub(super) struct Stack {
    pub machine: Machine,
    pub time_scale: f64,
    pub course_m: Option<f64>,
    pub max_run: Option<Duration>,
    pub end_after_stop: Option<Duration>,
}

/// `[control]`.
pub(super) struct Control {
    pub socket: Option<PathBuf>,
    pub socket_mode: u32,
    pub viewer_group: Option<String>,
    pub operator_group: Option<String>,
}

/// `[stack]`.
pub(super) fn stack(s: &RawStackSection) -> Result<Stack, ConfigError> {
    check_ident("stack.name", &s.name)?;
    check_segment("stack.instance", &s.instance)?;
    let machine = match s.machine.as_str() {
        "irrigator" => Machine::Irrigator,
        "sprayer" => Machine::Sprayer,
        other => {
            return Err(invalid(
                "stack.machine",
                format!("{other:?}: allowed \"irrigator\" or \"sprayer\""),
            ));
        }
    };
    // the one range of every process (fieldctl_app::TimeScale): a K this stack
    // passes to its children is one they accept
    let time_scale = s.time_scale.unwrap_or(1.0);
    if fieldctl_app::TimeScale::check(time_scale).is_err() {
        return Err(range("stack.time_scale", time_scale, TIME_SCALE_RANGE));
    }
    let course_m = match s.course_m {
        None => None,
        Some(v) => Some(course("stack.course_m", v)?),
    };
    let max_run = match s.max_run_s {
        None => None,
        Some(v) if v.is_finite() && (1.0..=86_400.0).contains(&v) => {
            Some(Duration::from_secs_f64(v))
        }
        Some(v) => return Err(range("stack.max_run_s", v, "1 ..= 86400 s")),
    };
    let end_after_stop = match s.end_after_stop_s {
        None => None,
        Some(v) if v.is_finite() && (0.0..=86_400.0).contains(&v) => {
            Some(Duration::from_secs_f64(v))
        }
        Some(v) => return Err(range("stack.end_after_stop_s", v, "0 ..= 86400 s")),
    };
    Ok(Stack {
        machine,
        time_scale,
        course_m,
        max_run,
        end_after_stop,
    })
}

/// `[budget]`.
pub(super) fn budget(b: &RawBudget) -> Result<Budget, ConfigError> {
    let total = ms("budget.total_ms", b.total_ms, 440.0, 10.0, 10_000.0)?;
    let total_ms = total.as_secs_f64() * 1000.0;
    let bridge_return = ms(
        "budget.bridge_return_ms",
        b.bridge_return_ms,
        total_ms / 2.0,
        1.0,
        total_ms,
    )?;
    if bridge_return >= total {
        return Err(range(
            "budget.bridge_return_ms",
            total_ms,
            &format!("below budget.total_ms = {total_ms}"),
        ));
    }
    // wall-clock (not scaled by K): processes heartbeat at >= 10 Hz of real time
    let heartbeat_deadline = ms(
        "budget.heartbeat_deadline_ms",
        b.heartbeat_deadline_ms,
        250.0,
        20.0,
        10_000.0,
    )?;
    let rtk_fix_grace = ms(
        "budget.rtk_fix_grace_ms",
        b.rtk_fix_grace_ms,
        2000.0,
        0.0,
        60_000.0,
    )?;
    let sync_limit_m = b.sync_limit_m.unwrap_or(0.30);
    if !sync_limit_m.is_finite() || !(0.01..=2.0).contains(&sync_limit_m) {
        return Err(range("budget.sync_limit_m", sync_limit_m, "0.01 ..= 2.0 m"));
    }
    let sync_stop_margin_m = b.sync_stop_margin_m.unwrap_or(0.04);
    if !sync_stop_margin_m.is_finite() || !(0.0..sync_limit_m).contains(&sync_stop_margin_m) {
        return Err(range(
            "budget.sync_stop_margin_m",
            sync_stop_margin_m,
            &format!("0 ..< budget.sync_limit_m ({sync_limit_m}) m"),
        ));
    }
    let swap_healthy = ms(
        "budget.swap_healthy_ms",
        b.swap_healthy_ms,
        total_ms,
        1.0,
        total_ms,
    )?;
    // wall-clock like the heartbeat deadline: the bridges' delivery window is 5 s of
    // real time at any K, so a shorter window would re-arm inside their verdict
    let health_window = ms(
        "budget.health_window_ms",
        b.health_window_ms,
        5000.0,
        0.0,
        60_000.0,
    )?;
    Ok(Budget {
        health_window,
        total,
        bridge_return,
        heartbeat_deadline,
        rtk_fix_grace,
        sync_limit_m,
        sync_stop_margin_m,
        swap_healthy,
    })
}

/// `[restart]`.
pub(super) fn restart(r: &RawRestart) -> Result<RestartPolicy, ConfigError> {
    let initial_backoff = ms(
        "restart.initial_backoff_ms",
        r.initial_backoff_ms,
        1000.0,
        1.0,
        60_000.0,
    )?;
    let max_backoff = ms(
        "restart.max_backoff_ms",
        r.max_backoff_ms,
        5000.0,
        1.0,
        600_000.0,
    )?;
    if max_backoff < initial_backoff {
        return Err(range(
            "restart.max_backoff_ms",
            max_backoff.as_secs_f64() * 1000.0,
            "at least restart.initial_backoff_ms",
        ));
    }
    let max_restarts = r.max_restarts.unwrap_or(20);
    if max_restarts > 10_000 {
        return Err(range("restart.max_restarts", max_restarts, "0 ..= 10000"));
    }
    Ok(RestartPolicy {
        initial_backoff,
        max_backoff,
        max_restarts,
    })
}

/// `[control]`.
pub(super) fn control(c: RawControl) -> Result<Control, ConfigError> {
    for (field, g) in [
        ("control.viewer_group", &c.viewer_group),
        ("control.operator_group", &c.operator_group),
    ] {
        if let Some(g) = g
            && (g.is_empty() || g.contains([':', '/', '\n']) || g.len() > 32)
        {
            return Err(invalid(field, format!("{g:?}: not a group name or gid")));
        }
    }
    let grouped = c.viewer_group.is_some() || c.operator_group.is_some();
    let socket_mode = c.mode.unwrap_or(if grouped { 0o660 } else { 0o600 });
    if socket_mode != 0o600 && socket_mode != 0o660 {
        return Err(range(
            "control.mode",
            format!("0o{socket_mode:o}"),
            "0o600 or 0o660",
        ));
    }
    if grouped && socket_mode != 0o660 {
        return Err(invalid(
            "control.mode",
            "0o600 would lock the viewer/operator group out of the socket: use 0o660",
        ));
    }
    Ok(Control {
        socket: c.socket.map(PathBuf::from),
        socket_mode,
        viewer_group: c.viewer_group,
        operator_group: c.operator_group,
    })
}

/// `[swap]`: its `exec_dirs`.
pub(super) fn swap(sw: RawSwap) -> Result<Option<Vec<PathBuf>>, ConfigError> {
    let Some(dirs) = sw.exec_dirs else {
        return Ok(None);
    };
    let mut out = Vec::with_capacity(dirs.len());
    for d in dirs {
        let p = PathBuf::from(&d);
        if !p.is_absolute() {
            return Err(invalid(
                "swap.exec_dirs",
                format!("{d:?}: must be an absolute directory"),
            ));
        }
        out.push(p);
    }
    Ok(Some(out))
}

/// Every `[[process]]`, and `stack.finish_with` against their names. `course_set`:
/// `stack.course_m` is given; `total_ms`: the budget, the default staleness limit.
pub(super) fn processes(
    raw: Vec<RawProcess>,
    finish_with: Option<&String>,
    course_set: bool,
    total_ms: f64,
) -> Result<Vec<ProcessSpec>, ConfigError> {
    if raw.is_empty() {
        return Err(invalid("process", "at least one [[process]] is required"));
    }
    let mut names = BTreeSet::new();
    let mut processes = Vec::with_capacity(raw.len());
    for (i, p) in raw.into_iter().enumerate() {
        let field = format!("process[{i}].name");
        check_ident(&field, &p.name)?;
        if !names.insert(p.name.clone()) {
            return Err(invalid(field, format!("{:?} is used twice", p.name)));
        }
        processes.push(process(i, p, course_set, total_ms)?);
    }
    let kernels = processes
        .iter()
        .filter(|p| p.kind == ProcessKind::Kernel)
        .count();
    if kernels > 1 {
        return Err(invalid("process", "at most one process of kind \"kernel\""));
    }
    if let Some(f) = finish_with
        && !names.contains(f)
    {
        return Err(invalid(
            "stack.finish_with",
            format!("{f:?} is not a [[process]] name"),
        ));
    }
    Ok(processes)
}

/// One `[[process]]` (index `i`), its name already checked.
fn process(
    i: usize,
    p: RawProcess,
    course_set: bool,
    total_ms: f64,
) -> Result<ProcessSpec, ConfigError> {
    let f = |k: &str| format!("process[{i}].{k}");
    let kind = match p.kind.as_str() {
        "kernel" => ProcessKind::Kernel,
        "bridge" => ProcessKind::Bridge,
        "sim" => ProcessKind::Sim,
        "recorder" => ProcessKind::Recorder,
        other => {
            return Err(invalid(
                f("kind"),
                format!("{other:?}: allowed \"kernel\", \"bridge\", \"sim\" or \"recorder\""),
            ));
        }
    };
    if p.exec.trim().is_empty() {
        return Err(invalid(f("exec"), "must name a program"));
    }
    let transport = transport(kind, p.transport.as_deref(), &f("transport"))?;
    for a in &p.args {
        check_placeholders(&f("args"), a)?;
        if a.contains("{course_m}") && !course_set {
            return Err(invalid(
                f("args"),
                "{course_m} is used but stack.course_m is not set",
            ));
        }
    }
    if let Some(w) = &p.wait_path {
        check_placeholders(&f("wait_path"), w)?;
        if super::uses_endpoint(w) {
            return Err(invalid(
                f("wait_path"),
                "{endpoint:...} is resolved from the wait_path file; it cannot be in it",
            ));
        }
    }
    if p.wait_path.is_none() && p.args.iter().any(|a| super::uses_endpoint(a)) {
        return Err(invalid(
            f("args"),
            "{endpoint:...} is read from the process's ready file: set wait_path",
        ));
    }
    let heartbeat = match &p.heartbeat {
        None => None,
        Some(h) => Some(heartbeat(h, &f("heartbeat"))?),
    };
    let data = match &p.data {
        None => None,
        Some(d) => Some(data_topic(d, &f("data"))?),
    };
    // a sensor slower than the budget (seed 000: RTK at 2 Hz behind a 4G DTU)
    // needs a limit of its period plus link jitter; the budget itself still
    // applies to the sensor-to-actuator latency
    let stale = ms(&f("stale_ms"), p.stale_ms, total_ms, 10.0, 60_000.0)?;
    if p.stale_ms.is_some() && p.data.is_none() {
        return Err(invalid(
            f("stale_ms"),
            "only a process with `data` has a staleness limit",
        ));
    }
    if let Some(r) = &p.report_file {
        check_placeholders(&f("report_file"), r)?;
    }
    if let Some(e) = &p.end_file {
        if kind != ProcessKind::Sim {
            return Err(invalid(
                f("end_file"),
                "only the simulated field (kind = \"sim\") writes an end file",
            ));
        }
        check_placeholders(&f("end_file"), e)?;
    }
    let port_lock = p.port_lock.unwrap_or(false);
    if port_lock && transport != Transport::Serial {
        return Err(invalid(
            f("port_lock"),
            "only a bridge with transport = \"serial\" locks a port",
        ));
    }
    let handover = p.handover.unwrap_or(false);
    if handover && kind != ProcessKind::Bridge {
        return Err(invalid(
            f("handover"),
            "only a bridge (kind = \"bridge\") is hot-swapped",
        ));
    }
    Ok(ProcessSpec {
        name: p.name,
        kind,
        exec: p.exec,
        args: p.args,
        transport,
        wait_path: p.wait_path,
        restart: p.restart.unwrap_or(kind != ProcessKind::Sim),
        heartbeat,
        data,
        report_file: p.report_file,
        end_file: p.end_file,
        stale,
        port_lock,
        handover,
    })
}

/// A process's `transport`: a bridge needs one, nothing else has one.
fn transport(kind: ProcessKind, t: Option<&str>, field: &str) -> Result<Transport, ConfigError> {
    match (kind, t) {
        (ProcessKind::Bridge, Some("tcp")) => Ok(Transport::Tcp),
        (ProcessKind::Bridge, Some("serial")) => Ok(Transport::Serial),
        (ProcessKind::Bridge, None) => Err(invalid(
            field,
            "a bridge needs \"tcp\" or \"serial\" (decides the hot-swap order)",
        )),
        (ProcessKind::Bridge, Some(other)) => Err(invalid(
            field,
            format!("{other:?}: allowed \"tcp\" or \"serial\""),
        )),
        (_, None) | (_, Some("none")) => Ok(Transport::None),
        (_, Some(other)) => Err(invalid(
            field,
            format!("{other:?}: only a bridge has a transport"),
        )),
    }
}

/// A process's `heartbeat`: `<role>/<id>`.
fn heartbeat(h: &str, field: &str) -> Result<(String, String), ConfigError> {
    let Some((role, id)) = h.split_once('/') else {
        return Err(invalid(field, format!("{h:?}: expected \"<role>/<id>\"")));
    };
    if !ROLES.contains(&role) {
        return Err(invalid(field, format!("role {role:?}: allowed {ROLES:?}")));
    }
    check_segment(field, id)?;
    Ok((role.to_string(), id.to_string()))
}

/// A process's `data` topic: `<kind>/<id>`.
fn data_topic(d: &str, field: &str) -> Result<DataTopic, ConfigError> {
    let Some((kind, id)) = d.split_once('/') else {
        return Err(invalid(
            field,
            format!(
                "{d:?}: expected \"rtk/<receiver>\", \"imu/<id>\", \"drive/<bus>\" or \"steer/<bus>\""
            ),
        ));
    };
    check_segment(field, id)?;
    let id = id.to_string();
    Ok(match kind {
        "rtk" => DataTopic::Rtk(id),
        "imu" => DataTopic::Imu(id),
        "drive" => DataTopic::Drive(id),
        "steer" => DataTopic::Steer(id),
        other => {
            return Err(invalid(
                field,
                format!("topic kind {other:?}: allowed \"rtk\", \"imu\", \"drive\", \"steer\""),
            ));
        }
    })
}
