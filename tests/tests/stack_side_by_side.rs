//! Issue 21, item 7, with the shipped irrigator stack and its real processes: two stacks
//! run side by side on one host (each its own `--instance` and run dir; the field's DTU
//! listeners take ports the OS chose and the supervisor hands them to the bridges), and
//! a field that exits during start-up ends the run at once, naming the field.

use std::collections::BTreeSet;
use std::path::Path;
use std::time::{Duration, Instant};

use fieldctl_tests::{Stack, configs_dir, irrigator_stack_files, unique_instance};
use supervisor::control::{Reply, Request};
use supervisor::safety::{Cause, SafetyState};

/// The shipped configs as they are, only the scenario path made absolute (the run dir
/// is elsewhere) and, for debug binaries on a loaded machine, a 1 s hung-process
/// deadline.
fn shipped_files() -> (String, Vec<(String, String)>) {
    let dir = configs_dir();
    let read =
        |n: &str| std::fs::read_to_string(dir.join(n)).unwrap_or_else(|e| panic!("{n}: {e}"));
    let scenario = std::fs::canonicalize(dir.join("../sim/scenarios/irrigator-1.5.toml")).unwrap();
    let field = read("field-irrigator.toml").replace(
        "scenario = \"../sim/scenarios/irrigator-1.5.toml\"",
        &format!("scenario = \"{}\"", scenario.display()),
    );
    let mut files = vec![("field-irrigator.toml".to_string(), field)];
    for n in [
        "kernel-irrigator-field.toml",
        "vfd-irrigator.toml",
        "recorder.toml",
        "rtk-irrigator-tower0.toml",
        "rtk-irrigator-tower1.toml",
        "rtk-irrigator-tower2.toml",
        "rtk-irrigator-tower3.toml",
        "rtk-irrigator-tower4.toml",
    ] {
        files.push((n.to_string(), read(n)));
    }
    let stack = read("stack-irrigator.toml")
        .replace("[budget]\n", "[budget]\nheartbeat_deadline_ms = 1000\n");
    (stack, files)
}

/// The TCP endpoints a ready file lists: (what, address).
fn tcp_ports(ready: &Path) -> BTreeSet<(String, String)> {
    std::fs::read_to_string(ready)
        .unwrap_or_default()
        .lines()
        .filter_map(|l| {
            let f: Vec<&str> = l.split_whitespace().collect();
            (f.get(1) == Some(&"tcp")).then(|| (f[0].to_string(), f[2].to_string()))
        })
        .collect()
}

#[test]
fn two_irrigator_stacks_run_side_by_side_and_both_complete() {
    let (stack, files) = shipped_files();
    let stacks: Vec<(String, Stack)> = ["sidea", "sideb"]
        .into_iter()
        .map(|tag| {
            let instance = unique_instance(tag);
            let s = Stack::start_args(
                &stack,
                &files,
                // K = 1, not 5: at K = 5 (88 ms wall budget) and even K = 2 (220 ms)
                // two debug stacks on the loaded 2-core host exceeded the budget (a
                // correct latency stop; docs/supervisor.md, "Known problems")
                &[
                    "--instance",
                    &instance,
                    "--time-scale",
                    "1",
                    "--course-m",
                    "0.5",
                ],
            );
            (instance, s)
        })
        .collect();
    // both fields up at once: four DTU listeners each, on different ports
    let t0 = Instant::now();
    let ports: Vec<BTreeSet<(String, String)>> = loop {
        let p: Vec<_> = stacks
            .iter()
            .map(|(_, s)| tcp_ports(&s.run_dir.path().join("field.ready")))
            .collect();
        if p.iter().all(|p| p.len() == 4) {
            break p;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "both fields ready: {p:?}\n{}\n{}",
            stacks[0].1.output(),
            stacks[1].1.output()
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    let addrs = |p: &BTreeSet<(String, String)>| -> BTreeSet<String> {
        p.iter().map(|(_, a)| a.clone()).collect()
    };
    assert!(addrs(&ports[0]).is_disjoint(&addrs(&ports[1])), "{ports:?}");
    assert!(
        ports[0].iter().all(|(_, a)| !a.ends_with(":0")),
        "{ports:?}"
    );
    // each run covers its course: the kernel reports the job done (the field, which
    // counts the true position, may end the run itself first, exit 0)
    for ((instance, mut s), ports) in stacks.into_iter().zip(ports) {
        let t0 = Instant::now();
        loop {
            if let Some(st) = s.child.try_wait().unwrap() {
                let out = s.output();
                assert!(st.success(), "{instance}: {st:?}\n{out}");
                assert!(out.contains("field finished (exit 0)"), "{instance}\n{out}");
                break;
            }
            if let Ok(Reply::Status(st)) = s.request(&Request::Status)
                && matches!(
                    st.safety,
                    SafetyState::SafeStopped {
                        cause: Cause::JobDone,
                        ..
                    }
                )
            {
                assert!(s.output().contains("kernel: job done"), "{}", s.output());
                break;
            }
            assert!(
                t0.elapsed() < Duration::from_secs(300),
                "{instance} did not finish\n{}",
                s.output()
            );
            std::thread::sleep(Duration::from_millis(200));
        }
        // every bridge dialled its own field's port (`tcp client connected peer=...`)
        for (what, addr) in &ports {
            let log = std::fs::read_to_string(s.run_dir.path().join(format!("{what}.log")))
                .unwrap_or_default();
            assert!(
                log.contains(addr.as_str()),
                "{instance} {what} did not connect to {addr}\n{log}"
            );
        }
        println!("{instance}: job done, field endpoints {ports:?}");
        s.shutdown();
    }
}

#[test]
fn a_field_that_fails_at_start_up_ends_the_run_at_once_naming_it() {
    let instance = unique_instance("badscen");
    let (stack, files) = irrigator_stack_files(&instance, 1.0, false, |f| {
        let i = f.find("scenario = \"").expect("scenario key");
        let j = i + f[i..].find('\n').unwrap();
        format!(
            "{}scenario = \"../no/such/scenario.toml\"{}",
            &f[..i],
            &f[j..]
        )
    });
    // the binaries are built (if needed) before the clock starts
    fieldctl_tests::workspace_bin("supervisor");
    let t0 = Instant::now();
    let mut s = Stack::start_with(&stack, &files);
    let st = loop {
        if let Some(st) = s.child.try_wait().unwrap() {
            break st;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "still running after 30 s\n{}",
            s.output()
        );
        std::thread::sleep(Duration::from_millis(10));
    };
    let took = t0.elapsed();
    let out = s.output();
    println!(
        "start-up failure reported after {:.2} s:\n{out}",
        took.as_secs_f64()
    );
    assert!(!st.success(), "{st:?}\n{out}");
    assert!(
        out.contains("start-up failed: field exited during start-up (exit "),
        "{out}"
    );
    // the field's own words, from the tail of its log
    assert!(out.contains("no/such/scenario.toml"), "{out}");
    assert!(!out.contains("waited"), "{out}");
    assert!(took < Duration::from_secs(3), "took {took:?}\n{out}");
}
