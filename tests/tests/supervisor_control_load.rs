//! The control socket is served off the safety tick (issue 21, item 6): with 10 silent
//! and 10 slow (one byte a second) local clients connected, the supervisor keeps
//! re-publishing the safety state every 20 ms and keeps answering other requests. Real
//! supervisor, real iceoryx2, the small `ipc-test-bridge` standing in for the stack's
//! processes. The bound asserted here is generous (a loaded 2-core VM); the measured
//! figure is `fieldctl-tick-report`'s (docs/supervisor.md, "The control socket").

use std::time::{Duration, Instant};

use fieldctl_tests::{ControlLoad, RepublishWatch, Stack, arm, unique_instance};
use supervisor::control::{Reply, Request};

fn stack_toml(instance: &str) -> String {
    let b = env!("CARGO_BIN_EXE_ipc-test-bridge");
    format!(
        r#"
[stack]
name = "ctl-load"
instance = "{instance}"
machine = "irrigator"

[budget]
total_ms = 440
# debug binaries on a loaded CI machine
heartbeat_deadline_ms = 1000

[[process]]
name = "kernel"
kind = "kernel"
exec = "{b}"
args = ["--instance", "{{instance}}", "--role", "kernel", "--id", "main", "--data", "kernel", "--rate-hz", "50"]
heartbeat = "kernel/main"

[[process]]
name = "rtk0"
kind = "bridge"
transport = "tcp"
exec = "{b}"
args = ["--instance", "{{instance}}", "--role", "rtk-bridge", "--id", "tower0", "--data", "rtk/tower0"]
heartbeat = "rtk-bridge/tower0"
data = "rtk/tower0"
"#
    )
}

#[test]
fn silent_and_slow_control_clients_never_delay_the_safety_republish() {
    let instance = unique_instance("ctlload");
    let stack = Stack::start(&stack_toml(&instance));
    stack.wait_for("all processes running", Duration::from_secs(60), |s| {
        s.processes.iter().all(|p| p.state == "running")
    });
    arm(&stack, Duration::from_secs(30));
    let watch = RepublishWatch::start(&instance);
    let load = ControlLoad::start(&stack.socket, 10, 10);
    // the load connects within a few of its 20 ms rounds; count from then
    std::thread::sleep(Duration::from_millis(200));
    watch.reset();
    let t0 = Instant::now();
    let mut worst_status = Duration::ZERO;
    let mut answered = 0;
    // past the 10 s request deadline: every load client is cut and reconnects once
    while t0.elapsed() < Duration::from_secs(14) {
        let r0 = Instant::now();
        match stack.request(&Request::Status) {
            Ok(Reply::Status(s)) => {
                assert!(s.safety.is_armed(), "{:?}\n{}", s.safety, stack.output());
                answered += 1;
            }
            other => panic!("status under load: {other:?}\n{}", stack.output()),
        }
        worst_status = worst_status.max(r0.elapsed());
        std::thread::sleep(Duration::from_millis(250));
    }
    let iv = watch.intervals();
    let connects = load.stop();
    println!(
        "10 silent + 10 slow clients ({connects} connections): safety re-publish interval p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms over {} intervals ({} lost); status answered {answered} times, slowest {:.1} ms",
        iv.p50_ms,
        iv.p99_ms,
        iv.max_ms,
        iv.count,
        iv.lost,
        worst_status.as_secs_f64() * 1e3
    );
    // 20 first connections and 20 after the request deadline cut them
    assert!(connects >= 40, "{connects} connections\n{}", stack.output());
    // 14 s at one publication per 20 ms (forced ones add some)
    assert!(iv.count >= 500, "{iv:?}");
    // before issue 21 each silent client held the tick for 200 ms
    assert!(
        iv.max_ms < 60.0,
        "re-publish interval {iv:?}\n{}",
        stack.output()
    );
    assert!(
        worst_status < Duration::from_secs(1),
        "status took {worst_status:?} under load"
    );
    // the supervisor's own histogram of the interval is in the status
    let st = stack.status();
    let h = st.safety_republish.expect("safety_republish in the status");
    assert!(h.count as usize >= iv.count, "{h:?}");
    stack.shutdown();
}
