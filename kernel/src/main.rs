//! `fieldctl-kernel`: the real-time control kernel of one machine. Thin glue over
//! the `fieldctl_kernel` library; see docs/kernel.md.
#![forbid(unsafe_code)]

use std::path::PathBuf;

use anyhow::Context;
use clap::Parser;
use fieldctl_kernel::alloc::KernelAllocator;
use fieldctl_kernel::{KernelConfig, Overrides, run};

#[global_allocator]
static ALLOC: KernelAllocator = KernelAllocator::new();

/// Fixed-rate control kernel over iceoryx2.
#[derive(Debug, Parser)]
#[command(name = "fieldctl-kernel", version)]
struct Args {
    /// `--config` (kernel TOML), `--instance`, `--time-scale`.
    #[command(flatten)]
    common: fieldctl_app::CommonArgs,
    /// Directory that relative histogram paths resolve against (default: the working
    /// directory).
    #[arg(long)]
    hist_dir: Option<PathBuf>,
    /// Irrigator: end the run at this x along A->B, m (overrides `irrigator.end_x_m`).
    #[arg(long)]
    end_x_m: Option<f64>,
}

fn main() -> std::process::ExitCode {
    fieldctl_ipc::exit::exit_code(try_main())
}

fn try_main() -> anyhow::Result<()> {
    // First: from here on SIGTERM/SIGINT (stop) and SIGUSR1 (dump) are latched.
    let latch = fieldctl_app::signals::install().context("installing signal handlers")?;
    fieldctl_app::init_logging();
    let args = Args::parse();
    let ov = Overrides {
        instance: args.common.instance,
        time_scale: args.common.time_scale.map(f64::from),
        hist_dir: args.hist_dir,
        end_x_m: args.end_x_m,
    };
    let cfg = KernelConfig::load(&args.common.config, &ov)
        .with_context(|| format!("invalid kernel config {}", args.common.config.display()))?;
    tracing::info!(
        instance = cfg.instance.as_str(),
        period_ns = cfg.period_ns,
        time_scale = cfg.time_scale,
        "kernel starting"
    );
    let rep = run(&cfg, latch)?;
    for n in &rep.rt_notes {
        tracing::info!("rt: {n}");
    }
    tracing::info!(
        cycles = rep.cycles,
        overruns = rep.overruns,
        missed_periods = rep.missed_periods,
        loop_allocs = rep.loop_allocs,
        counted_cycles = rep.counted_cycles,
        allocs_per_cycle = rep.allocs_per_cycle(),
        arena_fallbacks = rep.arena_fallbacks,
        arena_fallbacks_all = rep.arena_fallbacks_all,
        deferred_frees = rep.deferred_frees,
        receive_errors = rep.receive_errors,
        send_errors = rep.send_errors,
        forged_safety = rep.forged_safety,
        rss_kib = rep.rss_kib,
        peak_rss_kib = rep.peak_rss_kib,
        "kernel stopped"
    );
    Ok(())
}
