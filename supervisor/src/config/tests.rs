use super::*;

#[test]
fn toml_errors_are_one_line_with_position() {
    let e = StackConfig::parse("[stack\nname = 1\n", PathBuf::new()).unwrap_err();
    let ConfigError::Parse(m) = &e else {
        panic!("{e:?}")
    };
    assert!(!m.contains('\n'), "{m}");
    assert!(m.starts_with("TOML error at line 1, column 7: "), "{m}");
    let e = StackConfig::parse("[stack]\nname = \"t\"\n", PathBuf::new()).unwrap_err();
    let m = e.to_string();
    assert!(
        !m.contains('\n') && m.contains("missing field `instance`"),
        "{m}"
    );
}

const GOOD: &str = r#"
[stack]
name = "t"
instance = "t1"
machine = "irrigator"
time_scale = 10

[budget]
total_ms = 440

[[process]]
name = "kernel"
kind = "kernel"
exec = "fieldctl-kernel"
args = ["--instance", "{instance}"]

[[process]]
name = "rtk0"
kind = "bridge"
transport = "tcp"
exec = "rtk-bridge"
heartbeat = "rtk-bridge/tower0"
data = "rtk/tower0"
"#;

fn parse(s: &str) -> Result<StackConfig, ConfigError> {
    StackConfig::parse(s, PathBuf::from("."))
}

#[test]
fn good_config_and_defaults() {
    let c = parse(GOOD).unwrap();
    assert_eq!(c.budget.total, Duration::from_millis(440));
    assert_eq!(c.budget.bridge_return, Duration::from_millis(220));
    assert_eq!(c.budget.heartbeat_deadline, Duration::from_millis(250));
    assert_eq!(c.wall().heartbeat_deadline, Duration::from_millis(250));
    assert_eq!(c.wall().bridge_return, Duration::from_millis(22));
    assert_eq!(c.processes[1].data, Some(DataTopic::Rtk("tower0".into())));
    assert_eq!(
        c.processes[1].heartbeat,
        Some(("rtk-bridge".into(), "tower0".into()))
    );
    assert!((c.budget.sync_limit_m - 0.30).abs() < 1e-12);
    assert_eq!(c.wall().total, Duration::from_millis(44));
    assert_eq!(c.processes[1].transport, Transport::Tcp);
    assert!(c.processes[0].restart);
    assert_eq!(c.socket_mode, 0o600);
}

#[test]
fn unknown_key_is_named() {
    let e = parse(&GOOD.replace("total_ms = 440", "total_ms = 440\nbudjet = 3")).unwrap_err();
    assert!(e.to_string().contains("budjet"), "{e}");
}

#[test]
fn out_of_range_values_name_the_field() {
    let cases = [
        ("total_ms = 440", "total_ms = 5", "budget.total_ms"),
        ("time_scale = 10", "time_scale = 0.5", "stack.time_scale"),
        (
            "total_ms = 440",
            "total_ms = 440\nsync_limit_m = -1",
            "budget.sync_limit_m",
        ),
        (
            "total_ms = 440",
            "total_ms = 440\nsync_limit_m = 0.30\nsync_stop_margin_m = 0.30",
            "budget.sync_stop_margin_m",
        ),
        (
            "total_ms = 440",
            "total_ms = 440\nbridge_return_ms = 440",
            "budget.bridge_return_ms",
        ),
        (
            "total_ms = 440",
            "total_ms = 440\nheartbeat_deadline_ms = 5",
            "budget.heartbeat_deadline_ms",
        ),
        (
            "machine = \"irrigator\"",
            "machine = \"tractor\"",
            "stack.machine",
        ),
        (
            "transport = \"tcp\"",
            "transport = \"usb\"",
            "process[1].transport",
        ),
        ("transport = \"tcp\"\n", "", "process[1].transport"),
        ("name = \"rtk0\"", "name = \"kernel\"", "process[1].name"),
        ("instance = \"t1\"", "instance = \"T1\"", "stack.instance"),
        (
            "\"rtk-bridge/tower0\"",
            "\"rtk-brigde/tower0\"",
            "process[1].heartbeat",
        ),
        ("\"rtk/tower0\"", "\"gps/tower0\"", "process[1].data"),
        ("\"rtk/tower0\"", "\"rtk/Tower0\"", "process[1].data"),
        ("\"{instance}\"", "\"{instanse}\"", "process[0].args"),
        (
            "transport = \"tcp\"\n",
            "transport = \"tcp\"\nport_lock = true\n",
            "process[1].port_lock",
        ),
        (
            "kind = \"kernel\"\n",
            "kind = \"kernel\"\nhandover = true\n",
            "process[0].handover",
        ),
    ];
    for (from, to, field) in cases {
        let text = GOOD.replacen(from, to, 1);
        assert_ne!(text, GOOD, "{from}");
        let e = parse(&text).unwrap_err().to_string();
        assert!(e.contains(field), "{field}: got {e}");
    }
    let e = parse(&format!("{GOOD}\n[control]\nmode = 0o644\n"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("control.mode") && e.contains("0o644"), "{e}");
    let e = parse(&GOOD.replace("time_scale = 10", "time_scale = 10\nfinish_with = \"simx\""))
        .unwrap_err();
    assert!(e.to_string().contains("stack.finish_with"), "{e}");
}

#[test]
fn fractional_ms_are_refused_naming_the_field() {
    for (from, to, field) in [
        ("total_ms = 440", "total_ms = 440.5", "budget.total_ms"),
        (
            "total_ms = 440",
            "total_ms = 440\nbridge_return_ms = 200.25",
            "budget.bridge_return_ms",
        ),
        (
            "total_ms = 440",
            "total_ms = 440\nheartbeat_deadline_ms = 250.5",
            "budget.heartbeat_deadline_ms",
        ),
        (
            "total_ms = 440",
            "total_ms = 440\nrtk_fix_grace_ms = 0.5",
            "budget.rtk_fix_grace_ms",
        ),
        (
            "total_ms = 440",
            "total_ms = 440\nswap_healthy_ms = 300.1",
            "budget.swap_healthy_ms",
        ),
        (
            "data = \"rtk/tower0\"",
            "data = \"rtk/tower0\"\nstale_ms = 1200.5",
            "process[1].stale_ms",
        ),
    ] {
        let e = parse(&GOOD.replacen(from, to, 1)).unwrap_err().to_string();
        assert!(
            e.contains(field) && e.contains("must be a whole number of ms"),
            "{field}: {e}"
        );
    }
    let e = parse(&format!("{GOOD}\n[restart]\ninitial_backoff_ms = 100.5\n"))
        .unwrap_err()
        .to_string();
    assert_eq!(
        e,
        "`restart.initial_backoff_ms`: 100.5 must be a whole number of ms"
    );
    // a whole number written as a float is a whole number
    let c = parse(&GOOD.replace("total_ms = 440", "total_ms = 440.0")).unwrap();
    assert_eq!(c.budget.total, Duration::from_millis(440));
}

#[test]
fn control_groups_and_exec_dirs() {
    let c = parse(&format!(
        "{GOOD}\n[control]\nviewer_group = \"0\"\noperator_group = \"root\"\n[swap]\nexec_dirs = [\"/usr/local/bin\"]\n"
    ))
    .unwrap();
    assert_eq!(c.viewer_group.as_deref(), Some("0"));
    assert_eq!(
        resolve_group(
            "control.operator_group",
            c.operator_group.as_deref().unwrap()
        ),
        Ok(Group {
            name: "root".into(),
            gid: 0
        })
    );
    // groups open the socket to the group by default
    assert_eq!(c.socket_mode, 0o660);
    assert_eq!(c.exec_dirs, Some(vec![PathBuf::from("/usr/local/bin")]));
    let e = resolve_group("control.operator_group", "no-such-group-fieldctl")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("control.operator_group") && e.contains("does not exist"),
        "{e}"
    );
    let e = parse(&format!(
        "{GOOD}\n[control]\nviewer_group = \"0\"\nmode = 0o600\n"
    ))
    .unwrap_err()
    .to_string();
    assert!(e.contains("control.mode"), "{e}");
    let e = parse(&format!("{GOOD}\n[swap]\nexec_dirs = [\"bin\"]\n"))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("swap.exec_dirs") && e.contains("absolute"),
        "{e}"
    );
    assert_eq!(parse(GOOD).unwrap().exec_dirs, None);
}

#[test]
fn shipped_stack_configs_are_valid() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs");
    let mut n = 0;
    for e in std::fs::read_dir(&dir).unwrap() {
        let p = e.unwrap().path();
        let name = p.file_name().unwrap().to_string_lossy().to_string();
        if name.starts_with("stack-") && name.ends_with(".toml") {
            let c = StackConfig::load(&p).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert!(c.time_scale >= 1.0);
            if name == "stack-sprayer.toml" {
                // the can-bridge is swapped with a handover (SIGUSR1)
                assert!(c.process("steer").is_some_and(|p| p.handover), "{name}");
                assert!(!c.process("rtk0").is_some_and(|p| p.handover), "{name}");
            }
            n += 1;
        }
    }
    assert!(n >= 1, "no stack-*.toml in {}", dir.display());
}

#[test]
fn expand_placeholders() {
    let v = Vars {
        instance: "i7",
        config_dir: Path::new("cfg"),
        run_dir: Path::new("run"),
        time_scale: 10.0,
        name: "rtk0",
        course_m: Some(4.5),
    };
    assert_eq!(
        expand("{run_dir}/{name}.pty@{instance}x{time_scale}", &v),
        "run/rtk0.pty@i7x10"
    );
    assert_eq!(expand("--end-x-m={course_m}", &v), "--end-x-m=4.5");
}

#[test]
fn course_is_validated_and_needed_where_used() {
    let with = GOOD.replacen("time_scale = 10", "time_scale = 10\ncourse_m = 6", 1);
    let mut c = parse(&with).unwrap();
    assert_eq!(c.course_m, Some(6.0));
    c.override_with(None, None, Some(40.0)).unwrap();
    assert_eq!(c.course_m, Some(40.0));
    assert!(c.override_with(None, None, Some(0.1)).is_err());
    let bad = GOOD.replacen("time_scale = 10", "time_scale = 10\ncourse_m = -1", 1);
    assert!(parse(&bad).is_err());
    let used = GOOD.replacen("\"{instance}\"", "\"{course_m}\"", 1);
    assert!(parse(&used).is_err(), "{{course_m}} without stack.course_m");
    let mut plain = parse(GOOD).unwrap();
    assert!(plain.override_with(None, None, Some(40.0)).is_err());
}

#[test]
fn endpoints_come_from_the_ready_file() {
    let ready = "rtk0 pty /run/x/rtk-tower0 /dev/pts/7\nrtk1 tcp 127.0.0.1:40123\nvfd pty vfd-bus0 /dev/pts/8\n";
    let path = Path::new("/run/x/field.ready");
    let args: Vec<String> = [
        "--addr",
        "{endpoint:rtk1}",
        "tcp://{endpoint:rtk1}/{endpoint:rtk0}",
    ]
    .map(String::from)
    .to_vec();
    assert_eq!(
        resolve_endpoints(&args, ready, path).unwrap(),
        [
            "--addr",
            "127.0.0.1:40123",
            "tcp://127.0.0.1:40123//run/x/rtk-tower0"
        ]
    );
    let e = resolve_endpoints(&["{endpoint:rtk9}".to_string()], ready, path).unwrap_err();
    assert_eq!(
        e.to_string(),
        "{endpoint:rtk9}: /run/x/field.ready lists no endpoint \"rtk9\" (it lists [\"rtk0\", \"rtk1\", \"vfd\"])"
    );
    let e = resolve_endpoints(&["{endpoint:rtk1}".to_string()], "rtk1 tcp\n", path).unwrap_err();
    assert!(e.to_string().contains("malformed line"), "{e}");
    // arguments without endpoints pass unchanged
    assert_eq!(
        resolve_endpoints(&["{x}".to_string()], "", path).unwrap(),
        ["{x}"]
    );
}

#[test]
fn endpoint_placeholders_need_a_wait_path() {
    let with = GOOD.replace(
        "data = \"rtk/tower0\"\n",
        "data = \"rtk/tower0\"\nwait_path = \"{run_dir}/field.ready\"\nargs = [\"--addr\", \"{endpoint:rtk1}\"]\n",
    );
    assert_ne!(with, GOOD);
    parse(&with).unwrap();
    let without = GOOD.replace(
        "data = \"rtk/tower0\"\n",
        "data = \"rtk/tower0\"\nargs = [\"--addr\", \"{endpoint:rtk1}\"]\n",
    );
    let e = parse(&without).unwrap_err().to_string();
    assert!(
        e.contains("process[1].args") && e.contains("set wait_path"),
        "{e}"
    );
    let bad = with.replace("{endpoint:rtk1}", "{endpoint:}");
    let e = parse(&bad).unwrap_err().to_string();
    assert!(e.contains("process[1].args"), "{e}");
}
