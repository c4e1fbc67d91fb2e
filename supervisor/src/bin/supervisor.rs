//! `supervisor run <stack.toml>`: brings up a machine's whole stack, enforces the budget
//! and prints progress and a final report. `supervisor check <stack.toml>` only validates.
#![forbid(unsafe_code)]

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context as _;
use clap::{Parser, Subcommand};
use supervisor::config::StackConfig;
use supervisor::latency;
use supervisor::outcome;
use supervisor::supervise::{RunOptions, Supervisor, final_report};

#[derive(Parser)]
#[command(
    name = "supervisor",
    about = "fieldctl supervisor: runs and guards a machine's stack"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Start every process of the stack and supervise it until the job ends or SIGINT/SIGTERM.
    Run {
        /// Stack file (TOML).
        stack: PathBuf,
        /// Same as the positional stack file (process contract).
        #[arg(long)]
        config: Option<PathBuf>,
        /// iceoryx2 machine-instance prefix (overrides the file).
        #[arg(long)]
        instance: Option<String>,
        /// Time scale K in [1, 1000] of a simulated field (overrides the file); passed
        /// to every process as `{time_scale}`.
        #[arg(long)]
        time_scale: Option<fieldctl_app::TimeScale>,
        /// Length of the simulated course, m (overrides `stack.course_m`; e.g. 40 for
        /// seed 000's whole experiment).
        #[arg(long)]
        course_m: Option<f64>,
        /// Directory for logs, ptys, ready files, reports and the control socket.
        #[arg(long)]
        run_dir: Option<PathBuf>,
        /// Control socket path (default: <run_dir>/control.sock).
        #[arg(long)]
        socket: Option<PathBuf>,
        /// Seconds between progress lines (0: only events).
        #[arg(long, default_value_t = 2.0)]
        progress_s: f64,
        /// No progress output.
        #[arg(long)]
        quiet: bool,
    },
    /// Validate a stack file and print the effective settings.
    Check { stack: PathBuf },
}

fn main() -> std::process::ExitCode {
    fieldctl_ipc::exit::exit_code(try_main())
}

fn try_main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.cmd {
        Cmd::Check { stack } => {
            let cfg = StackConfig::load(&stack)
                .with_context(|| format!("stack file {}", stack.display()))?;
            let w = cfg.wall();
            println!(
                "{}: instance {}, {:?}, K = {}, budget {:.0} ms machine / {:.1} ms wall, {} processes",
                cfg.name,
                cfg.instance,
                cfg.machine,
                cfg.time_scale,
                cfg.budget.total.as_secs_f64() * 1e3,
                w.total.as_secs_f64() * 1e3,
                cfg.processes.len()
            );
            // the checks `run` makes before it starts anything
            let execs = supervisor::exec_policy::check_stack(&cfg)
                .map_err(anyhow::Error::msg)
                .with_context(|| format!("stack file {}", stack.display()))?;
            for (p, e) in cfg.processes.iter().zip(&execs) {
                println!("  {:<10} exec {}", p.name, e.display());
            }
            let dirs = supervisor::exec_policy::exec_dirs(&cfg);
            println!(
                "swap --exec from: {}{}",
                dirs.iter()
                    .map(|d| d.display().to_string())
                    .collect::<Vec<_>>()
                    .join(", "),
                if cfg.exec_dirs.is_none() {
                    " (default: the execs' directories)"
                } else {
                    ""
                }
            );
            let access = supervisor::control::Access::of(&cfg)
                .with_context(|| format!("stack file {}", stack.display()))?;
            let g = |g: &Option<supervisor::control::AccessGroup>| {
                g.as_ref()
                    .map_or("-".to_string(), |g| format!("{} (gid {})", g.name, g.gid))
            };
            println!(
                "control socket: mode 0{:o}; root and uid {} always; viewer_group {}; operator_group {}",
                cfg.socket_mode,
                access.own_uid,
                g(&access.viewer),
                g(&access.operator)
            );
            Ok(())
        }
        Cmd::Run {
            stack,
            config,
            instance,
            time_scale,
            course_m,
            run_dir,
            socket,
            progress_s,
            quiet,
        } => {
            // First: from here on SIGTERM/SIGINT are latched (stop the machine, then
            // the stack, in order).
            fieldctl_app::signals::install().context("installing signal handlers")?;
            let path = config.unwrap_or(stack);
            let mut cfg = StackConfig::load(&path)
                .with_context(|| format!("stack file {}", path.display()))?;
            cfg.override_with(instance.as_deref(), time_scale.map(f64::from), course_m)
                .context("command line")?;
            let budget_ms = cfg.wall().total.as_secs_f64() * 1e3;
            let progress = (!quiet).then(|| {
                if progress_s > 0.0 {
                    Duration::from_secs_f64(progress_s)
                } else {
                    Duration::MAX
                }
            });
            let opts = RunOptions {
                run_dir,
                progress,
                socket,
            };
            let expect_finish = cfg.finish_with.is_some();
            let mut sup = Supervisor::new(cfg, &opts).context("starting the supervisor")?;
            if !quiet {
                println!(
                    "run dir {}  control socket {}",
                    sup.run_dir().display(),
                    sup.socket_path().display()
                );
            }
            let started = sup.start_all();
            let summary = match started {
                Ok(()) => sup.run()?,
                Err(e) => {
                    println!("start-up failed: {e:#}; stopping the stack");
                    let s = sup.abort()?;
                    print!("{}", final_report(&s, budget_ms));
                    anyhow::bail!("start-up failed: {e:#}");
                }
            };
            let report = final_report(&summary, budget_ms);
            print!("{report}");
            let dir = &summary.run_dir;
            std::fs::write(dir.join("report.txt"), &report)?;
            std::fs::write(
                dir.join("supervisor.hlog"),
                latency::hlog(&summary.histograms, Duration::ZERO, summary.uptime)?,
            )?;
            std::fs::write(
                dir.join("supervisor-latency.svg"),
                latency::svg(
                    &summary.histograms,
                    "fieldctl supervisor latency",
                    Some(budget_ms),
                ),
            )?;
            for (name, h) in &summary.histograms {
                std::fs::write(dir.join(format!("{name}.hgrm")), latency::hgrm(h))?;
            }
            println!("report, .hlog, .hgrm and SVG written to {}", dir.display());
            // Exit 0 only for a true completion (or a run that was not scripted to end
            // and was ended by the operator); the report's outcome line says why not.
            if let outcome::RunOutcome::NotCompleted(why) = &summary.outcome {
                anyhow::bail!("the run did not complete: {why}");
            }
            if expect_finish && !summary.outcome.completed() {
                anyhow::bail!("the run did not complete ({})", summary.outcome);
            }
            Ok(())
        }
    }
}
