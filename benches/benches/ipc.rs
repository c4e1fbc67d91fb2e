//! `cargo bench --bench ipc`: the IPC latency report with default settings (all modes,
//! 20 000 round trips each, sides pinned to CPUs 0 and 1). Not a criterion bench:
//! criterion reports means, this reports hdrhistogram percentiles of every exchange.
//! For other settings run the `fieldctl-ipc-bench` binary.
use fieldctl_benches::ipc_bench::{self, IpcBenchArgs};

fn main() {
    if let Some(code) = ipc_bench::child_main_if_requested() {
        std::process::exit(code);
    }
    // `cargo bench` passes `--bench` and maybe a filter; a filter that does not match
    // "ipc" skips this bench, like criterion does.
    let filter = std::env::args().skip(1).find(|a| !a.starts_with('-'));
    if filter.is_some_and(|f| !"ipc".contains(f.as_str())) {
        return;
    }
    if let Err(e) = ipc_bench::run_and_report(&IpcBenchArgs::default()) {
        eprintln!("ipc bench failed: {e}");
        std::process::exit(1);
    }
}
