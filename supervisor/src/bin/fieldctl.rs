//! `fieldctl`: the operator CLI. Talks to a running supervisor over its Unix control
//! socket (no network surface): `status`, `arm [--reset-faults]`, `reset-faults`, `stop`,
//! `swap`, `latency`, `shutdown`;
//! and `check-host` and `replay` (local, no supervisor needed).
#![forbid(unsafe_code)]

use std::io::Write as _;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context as _, bail};
use clap::{Parser, Subcommand};
use supervisor::control::{self, Reply, Request};
use supervisor::latency;
use supervisor::status_view;

#[derive(Parser)]
#[command(
    name = "fieldctl",
    about = "fieldctl operator CLI (talks to the supervisor's control socket)"
)]
struct Cli {
    /// Control socket (default: <run dir of the instance>/control.sock).
    #[arg(long, global = true)]
    socket: Option<PathBuf>,
    /// Run directory of the supervisor (its socket is <run_dir>/control.sock).
    #[arg(long, global = true)]
    run_dir: Option<PathBuf>,
    /// Machine instance, to find the default run directory.
    #[arg(long, global = true, default_value = "default")]
    instance: String,
    /// Reply timeout, seconds.
    #[arg(long, global = true, default_value_t = 5.0)]
    timeout_s: f64,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Processes, towers with sample ages and errors, safety state, overruns.
    Status {
        /// Refresh every this many seconds until Ctrl-C.
        #[arg(long)]
        watch: Option<f64>,
        /// Print the raw JSON status.
        #[arg(long)]
        json: bool,
    },
    /// Re-arm after a safe stop (refused while a stop cause persists).
    Arm {
        /// First reset the drives' comm-loss faults (as `reset-faults`), then arm once
        /// every drive reports no fault.
        #[arg(long)]
        reset_faults: bool,
    },
    /// Reset the drives' comm-loss faults (left by a failed drive bridge); only while
    /// safe-stopped. Any other fault needs a person at the drive.
    ResetFaults,
    /// Safe stop (latched).
    Stop,
    /// Hot-swap a bridge process (same binary, or --exec a new one).
    Swap {
        bridge: String,
        #[arg(long)]
        exec: Option<String>,
    },
    /// Percentile table per histogram; export .hlog/.hgrm and an SVG percentile plot.
    Latency {
        /// Read histograms from this .hlog (or a .hgrm) file instead of the supervisor.
        #[arg(long)]
        from: Option<PathBuf>,
        /// Write the histograms as an interval log.
        #[arg(long)]
        hlog: Option<PathBuf>,
        /// Write one <name>.hgrm percentile distribution per histogram into this directory.
        #[arg(long)]
        hgrm_dir: Option<PathBuf>,
        /// Write an SVG percentile plot.
        #[arg(long)]
        svg: Option<PathBuf>,
    },
    /// Stop the machine and end the run.
    Shutdown,
    /// Check this host for real-time operation (PREEMPT_RT, rtprio/memlock limits,
    /// governor, isolated CPUs, iceoryx2 root, RemoveIPC) and the clock discipline against
    /// the latency budget; needs no supervisor.
    CheckHost(supervisor::host_check::CheckHostArgs),
    /// Replay a recording through the kernel's control core and compare its commands
    /// with the recorded ones (exit 0: identical, 1: differences, 2: error); needs no
    /// supervisor. See docs/replay.md.
    Replay {
        /// A recording directory (rotated segments) or one .mcap file.
        recording: PathBuf,
        /// Another kernel config (default: the recording's kernel.toml and overrides).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Write an SVG plot of the main signal, recorded vs replayed.
        #[arg(long)]
        plot: Option<PathBuf>,
        /// Print the report as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Run one stack process by hand (a bridge on the bench, the kernel beside
    /// cyclictest) with a fresh run key on an inherited descriptor, as the supervisor
    /// hands it: `fieldctl with-key -- rtk-bridge --config rtk.toml`. The command
    /// replaces this process (exec). Each `with-key` makes a fresh key, so the
    /// process is authenticated to no other process: for a process on its own (the
    /// kernel beside cyclictest, a bridge's start-up on the bench), never a way into a
    /// running stack. Unless
    /// FIELDCTL_SAFETY_KEY is set, it also gets a safety key nobody holds, so a kernel
    /// or drive bridge run this way starts and stays SafeStopped.
    WithKey {
        /// The program and its arguments.
        #[arg(required = true, trailing_var_arg = true, allow_hyphen_values = true)]
        command: Vec<String>,
    },
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    if let Cmd::Replay {
        recording,
        config,
        plot,
        json,
    } = &cli.cmd
    {
        return match replay(recording, config.clone(), plot.as_deref(), *json) {
            Ok(true) => std::process::ExitCode::SUCCESS,
            Ok(false) => std::process::ExitCode::from(1),
            Err(e) => {
                eprintln!("{}", fieldctl_ipc::exit::error_line(&e));
                std::process::ExitCode::from(2)
            }
        };
    }
    if let Cmd::WithKey { command } = &cli.cmd {
        return fieldctl_ipc::exit::exit_code(with_key(command));
    }
    fieldctl_ipc::exit::exit_code(try_main(cli))
}

/// `fieldctl with-key -- CMD...`: exec CMD with a fresh run key on descriptor 3.
fn with_key(command: &[String]) -> anyhow::Result<()> {
    use std::os::unix::process::CommandExt as _;
    let (prog, args) = command.split_first().context("no command given")?;
    let key = fieldctl_ipc::mac::RunKey::generate()?;
    let mut c = std::process::Command::new(prog);
    c.args(args);
    key.hand_to(&mut c)?;
    // A safety key nobody holds (its private half ends with this process): the
    // kernel and the drive bridges start, and stay SafeStopped, as no state can be
    // signed for them. A key already in the environment is kept.
    if std::env::var_os(fieldctl_ipc::auth::PUBLIC_KEY_ENV).is_none() {
        let signer = fieldctl_ipc::auth::SafetySigner::generate("with-key")?;
        c.env(fieldctl_ipc::auth::PUBLIC_KEY_ENV, signer.public_hex());
    }
    let e = c.exec();
    Err(anyhow::anyhow!("cannot run {prog}: {e}"))
}

/// `fieldctl replay`: the kernel library's replay, printed. Whether identical.
fn replay(
    recording: &std::path::Path,
    config: Option<PathBuf>,
    plot: Option<&std::path::Path>,
    json: bool,
) -> anyhow::Result<bool> {
    use fieldctl_kernel::replay::{ReplayOptions, text_report};
    let opts = ReplayOptions {
        config,
        plot: plot.is_some(),
    };
    let rep = fieldctl_kernel::replay::replay(recording, &opts)?;
    if let (Some(p), Some(svg)) = (plot, &rep.plot) {
        std::fs::write(p, svg).with_context(|| format!("writing {}", p.display()))?;
    }
    // written, not println!: a closed pipe (`| head`) is an error, not a panic
    let mut out = std::io::stdout().lock();
    if json {
        writeln!(out, "{}", serde_json::to_string_pretty(&rep)?)?;
    } else {
        write!(out, "{}", text_report(&rep))?;
        if let Some(p) = plot.filter(|_| rep.plot.is_some()) {
            writeln!(out, "plot: {}", p.display())?;
        }
    }
    Ok(rep.identical)
}

fn try_main(cli: Cli) -> anyhow::Result<()> {
    let socket = cli
        .socket
        .clone()
        .or_else(|| cli.run_dir.as_ref().map(|d| d.join(control::SOCKET_NAME)))
        .unwrap_or_else(|| control::default_socket(&cli.instance));
    let timeout = Duration::from_secs_f64(cli.timeout_s.max(0.1));
    let ask = |req: &Request, t: Duration| {
        control::request(&socket, req, t)
            .with_context(|| format!("supervisor at {}", socket.display()))
    };
    match cli.cmd {
        Cmd::Status { watch, json } => loop {
            match ask(&Request::Status, timeout)? {
                Reply::Status(st) if json => println!("{}", serde_json::to_string_pretty(&st)?),
                Reply::Status(st) => {
                    if watch.is_some() {
                        print!("\x1b[2J\x1b[H");
                    }
                    print!("{}", status_view::render(&st));
                }
                other => bail!("unexpected reply {other:?}"),
            }
            match watch {
                Some(s) => std::thread::sleep(Duration::from_secs_f64(s.max(0.1))),
                None => return Ok(()),
            }
        },
        Cmd::Arm {
            reset_faults: false,
        } => simple(ask(&Request::Arm, timeout)?),
        // the reply waits for the drives' input to be healthy for its health window
        // too (`budget.health_window_ms`, at most 60 s)
        Cmd::Arm { reset_faults: true } => simple(ask(
            &Request::ResetFaults { arm: true },
            timeout.max(control::RESET_WAIT + Duration::from_secs(66)),
        )?),
        Cmd::ResetFaults => simple(ask(
            &Request::ResetFaults { arm: false },
            timeout.max(control::RESET_WAIT + Duration::from_secs(5)),
        )?),
        Cmd::Stop => simple(ask(&Request::Stop, timeout)?),
        Cmd::Shutdown => simple(ask(&Request::Shutdown, timeout)?),
        Cmd::CheckHost(args) => std::process::exit(supervisor::host_check::cli(&args)?),
        Cmd::Replay { .. } => bail!("replay runs without a supervisor (handled in main)"),
        Cmd::WithKey { .. } => bail!("with-key runs without a supervisor (handled in main)"),
        Cmd::Swap { bridge, exec } => {
            // the supervisor runs elsewhere: a relative path means this shell's directory
            let exec = exec.map(|e| {
                if e.contains('/') && !e.starts_with('/') {
                    std::path::absolute(&e).map_or(e, |p| p.display().to_string())
                } else {
                    e
                }
            });
            // a swap waits for the replacement; give it more than the reply timeout
            match ask(
                &Request::Swap { bridge, exec },
                timeout.max(Duration::from_secs(30)),
            )? {
                Reply::Swap(r) => {
                    println!(
                        "swap {} ({}): {}; data gap {} ms; healthy after {} ms",
                        r.bridge,
                        r.mode,
                        if r.ok { "ok" } else { "FAILED" },
                        r.gap_ms.map_or("-".into(), |g| format!("{g:.1}")),
                        r.healthy_after_ms.map_or("-".into(), |g| format!("{g:.1}")),
                    );
                    if let (Some(e), Some(h)) = (&r.exec, &r.sha256) {
                        println!("exec {e} sha256 {h}");
                    }
                    if !r.ok {
                        bail!("swap failed: {}", r.message);
                    }
                    Ok(())
                }
                Reply::Error { message } => bail!("{message}"),
                other => bail!("unexpected reply {other:?}"),
            }
        }
        Cmd::Latency {
            from,
            hlog,
            hgrm_dir,
            svg,
        } => {
            let (set, budget_ms, kernel) = match &from {
                Some(f) => {
                    let text = std::fs::read_to_string(f)
                        .with_context(|| format!("reading {}", f.display()))?;
                    if f.extension().is_some_and(|e| e == "hgrm") {
                        print!(
                            "{}",
                            status_view::hgrm_table(&f.display().to_string(), &text)?
                        );
                        return Ok(());
                    }
                    (latency::read_hlog(&text)?, None, None)
                }
                None => {
                    let (hlog_text, budget) = match ask(&Request::Latency, timeout)? {
                        Reply::Latency { hlog, budget_ms } => (hlog, budget_ms),
                        Reply::Error { message } => bail!("{message}"),
                        other => bail!("unexpected reply {other:?}"),
                    };
                    let kernel = match ask(&Request::Status, timeout)? {
                        Reply::Status(st) => st.kernel_latency,
                        _ => None,
                    };
                    (latency::read_hlog(&hlog_text)?, Some(budget), kernel)
                }
            };
            print!("{}", latency::table(&set));
            if let Some(k) = kernel {
                print!("{}", status_view::kernel_latency(&k));
            }
            if let Some(p) = hlog {
                std::fs::write(
                    &p,
                    latency::hlog(&set, Duration::ZERO, Duration::from_secs(1))?,
                )?;
                println!("wrote {}", p.display());
            }
            if let Some(d) = hgrm_dir {
                std::fs::create_dir_all(&d)?;
                for (name, h) in &set {
                    let p = d.join(format!("{name}.hgrm"));
                    std::fs::write(&p, latency::hgrm(h))?;
                    println!("wrote {}", p.display());
                }
            }
            if let Some(p) = svg {
                std::fs::write(&p, latency::svg(&set, "fieldctl latency", budget_ms))?;
                println!("wrote {}", p.display());
            }
            Ok(())
        }
    }
}

fn simple(r: Reply) -> anyhow::Result<()> {
    match r {
        Reply::Ok { message } => {
            println!("{message}");
            Ok(())
        }
        Reply::Error { message } => bail!("{message}"),
        other => bail!("unexpected reply {other:?}"),
    }
}
