//! The flight recorder in the shipped sprayer stack (`configs/stack-sprayer.toml`, K = 5,
//! the whole 4-row course, about 50 s): the recording is read back with the `mcap`
//! crate's own reader (`mcap::MessageStream`, not ours) and, when it is installed, with
//! the Python `mcap` package. Every expected channel has messages, log times are
//! monotonic per channel, every raw message decodes as its type (`Wire::from_bytes`)
//! with `sequence` = its `seq`, the final safe state is in it, the kernel's config is
//! attached and its overrides are metadata; `fieldctl status` and the report name the
//! recording.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use fieldctl_ipc::wire::Wire;
use fieldctl_tests::{Stack, configs_dir, unique_instance};

/// The topics a sprayer run must have recorded (raw and JSON each).
const EXPECTED: [&str; 11] = [
    "rtk/tower0",
    "imu/imu0",
    "steer/can0/cmd",
    "steer/can0/status",
    "pump/cmd",
    "safety",
    "kernel/status",
    "hb/kernel/main",
    "latency/kernel/main",
    "recorder/status",
    "kernel/trace",
];

fn stack_toml(instance: &str) -> String {
    let dir = std::fs::canonicalize(configs_dir()).unwrap();
    let shipped = std::fs::read_to_string(dir.join("stack-sprayer.toml")).unwrap();
    for key in [
        "kind = \"recorder\"",
        "\ntime_scale = 5\n",
        "[budget]\n",
        "\nmax_run_s = 900\n",
    ] {
        assert!(shipped.contains(key), "shipped stack changed: {key:?}");
    }
    shipped
        .replace(
            "instance = \"sprayer\"",
            &format!("instance = \"{instance}\""),
        )
        .replace("{config_dir}", &dir.display().to_string())
        .replace("\nmax_run_s = 900\n", "\nmax_run_s = 180\n")
        // six processes and the recorder on a loaded 2-core CI machine (as stack_sprayer.rs)
        .replace("[budget]\n", "[budget]\nheartbeat_deadline_ms = 1000\n")
}

/// Decodes `data` as the type named `type_name`; its `seq`.
fn decode(type_name: &str, data: &[u8]) -> Option<u64> {
    let mut seq = None;
    macro_rules! try_type {
        ($t:ty) => {
            if <$t as Wire>::type_name() == type_name {
                seq = Some(<$t>::from_bytes(data).map(|m| m.seq));
            }
        };
    }
    fieldctl_ipc::for_each_message!(try_type);
    seq.map(|r| r.unwrap_or_else(|e| panic!("{e}")))
}

#[derive(Default)]
struct Chan {
    n: u64,
    last_log: u64,
}

#[test]
fn the_recording_of_a_real_stack_reads_back_whole() {
    let instance = unique_instance("rec");
    let mut stack = Stack::start(&stack_toml(&instance));
    let st = stack.wait_for("the recorder's status", Duration::from_secs(60), |s| {
        s.recording
            .as_ref()
            .is_some_and(|r| r.file.is_some() && r.messages > 0)
    });
    let live = st.recording.unwrap();
    let t0 = Instant::now();
    let status = loop {
        if let Ok(Some(s)) = stack.child.try_wait() {
            break s;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(200),
            "no end\n{}",
            stack.output()
        );
        std::thread::sleep(Duration::from_millis(200));
    };
    let out = stack.output();
    println!("{out}");
    assert!(status.success(), "supervisor: {status}\n{out}");
    let dir = stack.run_dir.path().join("recording");
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    files.sort();
    assert!(!files.is_empty(), "no segment\n{out}");
    let name = files[0].file_name().unwrap().to_str().unwrap().to_owned();
    assert_eq!(
        live.file.as_deref(),
        Some(name.as_str()),
        "status named the file"
    );
    assert!(out.contains(&name), "the report names the file\n{out}");
    assert!(out.contains("--- recording"), "{out}");

    let mut chans: BTreeMap<String, Chan> = BTreeMap::new();
    let mut last_safety = None;
    let mut raw = 0u64;
    for f in &files {
        let buf = std::fs::read(f).unwrap();
        for m in mcap::MessageStream::new(&buf).unwrap() {
            let m = m.unwrap_or_else(|e| panic!("{}: {e}", f.display()));
            let c = chans.entry(m.channel.topic.clone()).or_default();
            assert!(
                m.log_time >= c.last_log,
                "{}: log time goes back",
                m.channel.topic
            );
            c.last_log = m.log_time;
            c.n += 1;
            if let Some(_rel) = m.channel.topic.strip_prefix("/raw/") {
                let ty = &m.channel.schema.as_ref().unwrap().name;
                let seq = decode(ty, &m.data).unwrap_or_else(|| panic!("unknown type {ty}"));
                assert_eq!(
                    u64::from(m.sequence),
                    seq & 0xffff_ffff,
                    "{}",
                    m.channel.topic
                );
                raw += 1;
            } else if m.channel.topic == "/safety" {
                last_safety = Some(serde_json::from_slice::<serde_json::Value>(&m.data).unwrap());
            }
        }
    }
    for rel in EXPECTED {
        for topic in [format!("/raw/{rel}"), format!("/{rel}")] {
            let n = chans.get(&topic).map_or(0, |c| c.n);
            assert!(
                n > 0,
                "{topic}: no messages; channels {:?}",
                chans.keys().collect::<Vec<_>>()
            );
        }
    }
    assert!(
        chans["/raw/kernel/status"].n > 1000,
        "the 100 Hz kernel status"
    );
    let safety = last_safety.expect("safety");
    assert_eq!(
        safety["mode_name"], "SafeStopped",
        "the final safe state is recorded"
    );

    // our reader agrees, and finds the metadata and the attachment
    let rec = fieldctl_recorder::reader::Recording::open(&dir).unwrap();
    let sum = rec.for_each_raw(Default::default(), |_| {}).unwrap();
    assert_eq!(sum.raw_messages, raw);
    let meta = rec.metadata(Default::default()).unwrap();
    let m = meta
        .iter()
        .find(|m| m.1 == "fieldctl")
        .expect("fieldctl metadata");
    assert_eq!(m.2["kernel.time_scale"], "5");
    assert_eq!(m.2["instance"], instance);
    let att = rec.attachments(Default::default()).unwrap();
    let kernel_toml = std::fs::read(configs_dir().join("kernel-sprayer-field.toml")).unwrap();
    assert_eq!(att, vec![("kernel.toml".to_string(), kernel_toml)]);
    assert!(
        meta.iter().any(|m| m.1 == "fieldctl.stats"),
        "closed with its stats"
    );

    python_reader_agrees(&files, raw);

    replay_is_identical_and_another_law_differs(&dir, stack.run_dir.path());
}

/// `fieldctl replay` of the live recording: the kernel's core, fed the samples each
/// cycle trace names, computes exactly the commands the live kernel sent; the other
/// sprayer law (PID instead of the single neuron) computes other ones.
fn replay_is_identical_and_another_law_differs(dir: &std::path::Path, scratch: &std::path::Path) {
    let replay = |extra: &[&std::ffi::OsStr]| {
        let out = std::process::Command::new(fieldctl_tests::workspace_bin("fieldctl"))
            .arg("replay")
            .arg(dir)
            .arg("--json")
            .args(extra)
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout).into_owned();
        let err = String::from_utf8_lossy(&out.stderr).into_owned();
        (out.status.code(), text, err)
    };
    let (code, out, err) = replay(&[]);
    assert_eq!(code, Some(0), "replay of the live recording\n{out}{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["identical"], true, "{out}");
    let compared = v["commands_compared"].as_u64().unwrap();
    assert!(compared > 1000, "{compared} commands compared\n{out}");

    let live = std::fs::read_to_string(configs_dir().join("kernel-sprayer-field.toml")).unwrap();
    assert!(live.contains("controller = \"neuron\""), "{live}");
    let other = scratch.join("kernel-pid.toml");
    std::fs::write(
        &other,
        live.replacen("controller = \"neuron\"", "controller = \"pid\"", 1),
    )
    .unwrap();
    let (code, out, err) = replay(&["--config".as_ref(), other.as_os_str()]);
    assert_eq!(code, Some(1), "replay with the PID law\n{out}{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["identical"], false, "{out}");
}

/// The Python `mcap` package (Foxglove's) reads the same raw message count. Skipped
/// when it is not installed, unless FIELDCTL_REQUIRE_PY_MCAP is set (CI installs it).
fn python_reader_agrees(files: &[std::path::PathBuf], raw: u64) {
    let probe = std::process::Command::new("python3")
        .args(["-c", "import mcap"])
        .status();
    if !probe.is_ok_and(|s| s.success()) {
        assert!(
            std::env::var_os("FIELDCTL_REQUIRE_PY_MCAP").is_none(),
            "python3 with the mcap package is required"
        );
        eprintln!("python3 mcap not installed: skipping the Python reader check");
        return;
    }
    let script = "import sys\nfrom mcap.reader import make_reader\nn=0\nfor p in sys.argv[1:]:\n    \
                  r=make_reader(open(p,'rb'))\n    for s,c,m in r.iter_messages():\n        \
                  n+=c.topic.startswith('/raw/')\nprint(n)\n";
    let out = std::process::Command::new("python3")
        .args(["-c", script])
        .args(files)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let n: u64 = String::from_utf8_lossy(&out.stdout).trim().parse().unwrap();
    assert_eq!(n, raw, "python mcap reads the same raw messages");
}
