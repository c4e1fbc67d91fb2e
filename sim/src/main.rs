//! `fieldsim`: run a scenario in simulated time and print the accuracy report, or run
//! the emulated field (`fieldsim field`) for the whole stack.

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use fieldctl_sim::record::Sinks;
use fieldctl_sim::scenario::{IrrigatorVariant, Machine, Scenario};
use fieldctl_sim::sprayer::SprayerLawKind;
use fieldctl_sim::{irrigator, report, sprayer, svg};
use std::io::Write;
use std::path::PathBuf;

#[derive(Parser)]
#[command(name = "fieldsim", version, about = "fieldctl field simulator")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Run a scenario in simulated time and print its report.
    Run {
        /// Scenario TOML file.
        scenario: PathBuf,
        /// Irrigator control law (overrides the scenario's `controller.variant`).
        #[arg(long, value_parser = ["paper", "improved"])]
        variant: Option<String>,
        /// Print the report as JSON instead of a table.
        #[arg(long)]
        json: bool,
        /// Write the time series as CSV.
        #[arg(long, value_name = "FILE")]
        csv: Option<PathBuf>,
        /// Write an SVG plot of trajectories and errors.
        #[arg(long, value_name = "FILE")]
        svg: Option<PathBuf>,
        /// No progress lines on stderr (a long run prints one every 5 s of wall time).
        #[arg(long)]
        quiet: bool,
    },
    /// Run the emulated field: the plant in scaled wall time behind device emulators on
    /// ptys / TCP, until the configured experiment ends; prints the accuracy report.
    Field {
        /// Field TOML file (see docs/simulator.md, "Field mode").
        #[arg(long)]
        config: PathBuf,
        /// Directory for endpoints, the ready file and reports (default: the config's).
        #[arg(long, value_name = "DIR")]
        run_dir: Option<PathBuf>,
        /// K in [1, 1000]: simulated time runs K times faster than wall time (overrides
        /// the file).
        #[arg(long, value_name = "K")]
        time_scale: Option<fieldctl_app::TimeScale>,
        /// Ready-file name `<run_dir>/<NAME>.ready` (overrides `field.name`).
        #[arg(long)]
        name: Option<String>,
        /// Irrigator: length of the course, m (overrides the scenario's distance).
        #[arg(long, value_name = "M")]
        distance_m: Option<f64>,
        /// iceoryx2 machine-instance prefix: publish the process heartbeat on
        /// `hb/sim/<name>` every 50 ms (the field talks to the stack only over its
        /// device wires).
        #[arg(long)]
        instance: Option<String>,
        /// Print the report as JSON instead of a table.
        #[arg(long)]
        json: bool,
        /// Write the time series as CSV.
        #[arg(long, value_name = "FILE")]
        csv: Option<PathBuf>,
        /// No progress lines on stderr.
        #[arg(long)]
        quiet: bool,
    },
    /// Run a matrix of irrigator variants of a base scenario over seeds; one line per
    /// cell: completion rate, true max |sync| range, stop causes (docs/simulator.md,
    /// "Sweeps").
    Sweep {
        /// Base irrigator scenario TOML (everything the matrix does not set).
        #[arg(long, default_value = "sim/scenarios/irrigator-1.5.toml")]
        base: PathBuf,
        /// Towers including the main tower (sub-towers = towers - 1), comma separated.
        #[arg(long, value_delimiter = ',', default_value = "2,7,13,16")]
        towers: Vec<usize>,
        /// Tower spacing, m.
        #[arg(long, value_delimiter = ',', default_value = "40,60")]
        spacing: Vec<f64>,
        /// Set speed, m/min.
        #[arg(long, value_delimiter = ',', default_value = "0.5,1.2,3.0")]
        speed: Vec<f64>,
        /// RTK fixed position noise per axis, cm.
        #[arg(long, value_delimiter = ',', default_value = "1.4,2.0")]
        noise_cm: Vec<f64>,
        /// Link delay range min-max, s (sensor and command links), comma separated ranges.
        #[arg(long, value_delimiter = ',', default_value = "0.05-0.4")]
        delay: Vec<String>,
        /// Control laws.
        #[arg(long, value_delimiter = ',', default_value = "paper,improved")]
        law: Vec<String>,
        /// Stuck drive (stalls at 20 s): none, main, middle, outer, comma separated.
        /// A stuck cell counts the seeds caught inside the 30 cm field limit ("c").
        #[arg(long, value_delimiter = ',', default_value = "none")]
        stuck: Vec<String>,
        /// Seeds per cell (seed, seed + 1, ...).
        #[arg(long, default_value_t = 10)]
        seeds: usize,
        /// First seed (default: the base scenario's).
        #[arg(long)]
        seed: Option<u64>,
        /// Run length, m.
        #[arg(long, default_value_t = 40.0)]
        distance_m: f64,
        /// Worker threads.
        #[arg(long, default_value_t = 1)]
        jobs: usize,
    },
}

/// Write the report to stdout; a closed pipe (`fieldsim ... | head`) is not an error.
fn emit(text: &str) -> Result<()> {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    match out.write_all(text.as_bytes()).and_then(|()| out.flush()) {
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Ok(()),
        r => r.context("writing the report to stdout"),
    }
}

fn main() -> std::process::ExitCode {
    fieldctl_ipc::exit::exit_code(try_main())
}

fn try_main() -> Result<()> {
    let cli = Cli::parse();
    match cli.cmd {
        Cmd::Sweep {
            base,
            towers,
            spacing,
            speed,
            noise_cm,
            delay,
            law,
            stuck,
            seeds,
            seed,
            distance_m,
            jobs,
        } => {
            return sweep_main(
                &base, &towers, &spacing, &speed, &noise_cm, &delay, &law, &stuck, seeds, seed,
                distance_m, jobs,
            );
        }
        Cmd::Field {
            config,
            run_dir,
            time_scale,
            name,
            distance_m,
            instance,
            json,
            csv,
            quiet,
        } => {
            return field_main(
                config, run_dir, time_scale, name, distance_m, instance, json, csv, quiet,
            );
        }
        Cmd::Run {
            scenario,
            variant,
            json,
            csv,
            svg: svg_path,
            quiet,
        } => {
            let sc = Scenario::load(&scenario)?;
            // The CSV is written as the run goes (bounded memory, docs/simulator.md).
            let mut csv_out = match &csv {
                Some(p) => Some(std::io::BufWriter::new(
                    std::fs::File::create(p)
                        .with_context(|| format!("creating {}", p.display()))?,
                )),
                None => None,
            };
            let progress_every = (!quiet).then(|| std::time::Duration::from_secs(5));
            let csv_ctx = || {
                format!(
                    "writing {}",
                    csv.as_ref()
                        .map_or(String::new(), |p| p.display().to_string())
                )
            };
            match &sc.machine {
                Machine::Irrigator(irr) => {
                    let v = match variant.as_deref() {
                        Some(s) => IrrigatorVariant::parse("--variant", s)?,
                        None => irr.variant,
                    };
                    if let Some(w) = csv_out.as_mut() {
                        w.write_all(
                            report::irrigator_csv_header(irr.sub_towers + 1, irr.sub_towers + 2)
                                .as_bytes(),
                        )
                        .with_context(csv_ctx)?;
                    }
                    let sinks = Sinks {
                        csv: csv_out.as_mut().map(|w| w as &mut dyn Write),
                        progress_every,
                        ..Sinks::default()
                    };
                    let run = irrigator::run_with(irr, sc.seed, v, sinks).with_context(csv_ctx)?;
                    if json {
                        emit(&format!(
                            "{}\n",
                            serde_json::to_string_pretty(&run.report.to_json())?
                        ))?;
                    } else {
                        emit(&run.report.to_text(&sc.name))?;
                    }
                    if let Some(p) = svg_path {
                        std::fs::write(&p, svg::irrigator_svg(&sc.name, &run.series))
                            .with_context(|| format!("writing {}", p.display()))?;
                    }
                }
                Machine::Sprayer(spr) => {
                    if variant.is_some() {
                        bail!(
                            "--variant applies to irrigator scenarios only (a sprayer run compares pid and neuron)"
                        );
                    }
                    if let Some(w) = csv_out.as_mut() {
                        w.write_all(report::SPRAYER_CSV_HEADER.as_bytes())
                            .with_context(csv_ctx)?;
                    }
                    let mut one = |law| {
                        let sinks = Sinks {
                            csv: csv_out.as_mut().map(|w| w as &mut dyn Write),
                            progress_every,
                            ..Sinks::default()
                        };
                        sprayer::run_with(spr, sc.seed, law, sinks).with_context(csv_ctx)
                    };
                    let pid = one(SprayerLawKind::Pid)?;
                    let neuron = one(SprayerLawKind::Neuron)?;
                    let rep = report::SprayerReport {
                        ground: spr.ground,
                        shape: spr.shape,
                        speed_mps: spr.speed_mps,
                        control_period_s: spr.control_period_s,
                        pid,
                        neuron,
                    };
                    if json {
                        emit(&format!(
                            "{}\n",
                            serde_json::to_string_pretty(&rep.to_json())?
                        ))?;
                    } else {
                        emit(&rep.to_text(&sc.name))?;
                    }
                    let runs = [&rep.pid, &rep.neuron];
                    if let Some(p) = svg_path {
                        std::fs::write(&p, svg::sprayer_svg(&sc.name, &runs))
                            .with_context(|| format!("writing {}", p.display()))?;
                    }
                }
            }
        }
    }
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn sweep_main(
    base: &std::path::Path,
    towers: &[usize],
    spacing: &[f64],
    speed: &[f64],
    noise_cm: &[f64],
    delay: &[String],
    law: &[String],
    stuck: &[String],
    seeds: usize,
    seed: Option<u64>,
    distance_m: f64,
    jobs: usize,
) -> Result<()> {
    use fieldctl_sim::sweep::{self, Cell, StuckTower};
    let stuck = stuck
        .iter()
        .map(|s| StuckTower::parse(s).map_err(|e| anyhow::anyhow!("--stuck {e}")))
        .collect::<Result<Vec<_>>>()?;
    let sc = Scenario::load(base)?;
    let Machine::Irrigator(irr) = &sc.machine else {
        bail!("--base {}: not an irrigator scenario", base.display());
    };
    if !(distance_m.is_finite() && (0.1..=10_000.0).contains(&distance_m)) {
        bail!("--distance-m {distance_m}: allowed 0.1 ..= 10000");
    }
    let mut delays = Vec::new();
    for d in delay {
        let (a, b) = d
            .split_once('-')
            .with_context(|| format!("--delay {d}: expected MIN-MAX, s"))?;
        let (a, b): (f64, f64) = (a.trim().parse()?, b.trim().parse()?);
        if !(a.is_finite() && b.is_finite() && 0.0 <= a && a <= b && b <= 5.0) {
            bail!("--delay {d}: need 0 <= MIN <= MAX <= 5 s");
        }
        delays.push((a, b));
    }
    let mut cells = Vec::new();
    for &t in towers {
        if !(2..=65).contains(&t) {
            bail!("--towers {t}: allowed 2 ..= 65 (main tower + 1..=64 sub-towers)");
        }
        for &l in spacing {
            for &v in speed {
                for &nz in noise_cm {
                    for &(d0, d1) in &delays {
                        for name in law {
                            for &w in &stuck {
                                cells.push(Cell {
                                    sub_towers: t - 1,
                                    spacing_m: l,
                                    speed_m_per_min: v,
                                    noise_m: nz / 100.0,
                                    delay_min_s: d0,
                                    delay_max_s: d1,
                                    law: IrrigatorVariant::parse("--law", name)?,
                                    stuck: w,
                                });
                            }
                        }
                    }
                }
            }
        }
    }
    let seed0 = seed.unwrap_or(sc.seed);
    emit(&format!(
        "sweep of {} ({} cells x {seeds} seeds from {seed0}, {distance_m} m)\n{}\n",
        base.display(),
        cells.len(),
        sweep::HEADER
    ))?;
    let next = std::sync::atomic::AtomicUsize::new(0);
    let results = std::sync::Mutex::new(vec![None; cells.len()]);
    let printed = std::sync::Mutex::new(0usize);
    std::thread::scope(|s| -> Result<()> {
        let mut handles = Vec::new();
        for _ in 0..jobs.clamp(1, 64) {
            handles.push(s.spawn(|| -> Result<()> {
                loop {
                    let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    let Some(cell) = cells.get(i) else {
                        return Ok(());
                    };
                    let r = sweep::run_cell(irr, cell, distance_m, seed0, seeds)?;
                    let mut res = results.lock().expect("sweep results");
                    res[i] = Some(r);
                    // Print in matrix order as cells complete.
                    let mut p = printed.lock().expect("sweep printer");
                    while *p < res.len() {
                        let Some(r) = &res[*p] else { break };
                        emit(&format!("{}\n", sweep::row(&cells[*p], r)))?;
                        *p += 1;
                    }
                }
            }));
        }
        for h in handles {
            h.join()
                .map_err(|_| anyhow::anyhow!("sweep worker panicked"))??;
        }
        Ok(())
    })?;
    Ok(())
}

fn field_main(
    config: PathBuf,
    run_dir: Option<PathBuf>,
    time_scale: Option<fieldctl_app::TimeScale>,
    name: Option<String>,
    distance_m: Option<f64>,
    instance: Option<String>,
    json: bool,
    csv: Option<PathBuf>,
    quiet: bool,
) -> Result<()> {
    use fieldctl_sim::field::{self, Ending, FieldConfig, RunOptions};
    // First: from here on SIGTERM/SIGINT are latched (the run ends with its report).
    fieldctl_app::signals::install().context("installing signal handlers")?;
    // `--time-scale` was range-checked when it was parsed (fieldctl_app::TimeScale)
    let time_scale = time_scale.map(f64::from);
    let mut cfg = FieldConfig::load(&config)?;
    if let Some(d) = distance_m {
        cfg.set_course(d)?;
    }
    let run_dir = run_dir.unwrap_or_else(|| {
        config
            .parent()
            .map(PathBuf::from)
            .unwrap_or_else(|| PathBuf::from("."))
    });
    // how the run ended, for the supervisor (docs/simulator.md, "Exit codes and the end file")
    let end_path = run_dir.join(format!(
        "{}.{}",
        name.clone().unwrap_or_else(|| cfg.name.clone()),
        field::END_FILE_EXT
    ));
    let mut opts = RunOptions {
        run_dir: Some(run_dir.clone()),
        time_scale,
        name: name.clone(),
        progress: !quiet,
        tick: None,
    };
    // Heartbeat on hb/sim/<name>. The node keeps our own SIGTERM handling (Disabled).
    let _node = match &instance {
        None => None,
        Some(inst) => {
            use fieldctl_ipc::{Names, Role, health, ports};
            use io_bridge::fieldbus::process::Heartbeater;
            let id = name
                .unwrap_or_else(|| cfg.name.clone())
                .to_ascii_lowercase();
            let names =
                Names::for_instance(inst).with_context(|| format!("--instance {inst:?}"))?;
            let node = ports::open_node(
                &names,
                Role::Sim,
                &id,
                iceoryx2::prelude::SignalHandlingMode::Disabled,
            )
            .context("iceoryx2 node")?;
            let mut hb = Heartbeater::new(&node, &names, Role::Sim, &id, 50)
                .map_err(|e| anyhow::anyhow!("heartbeat publisher: {e}"))?;
            hb.tick(health::OK, true);
            opts.tick = Some(Box::new(move || hb.tick(health::OK, false)));
            Some(node)
        }
    };
    let out = field::run(&cfg, &mut opts)?;
    // The heartbeat publisher goes before its node.
    drop(opts);
    let signal = fieldctl_app::signals::latch().terminated_by();
    field::write_atomic(&end_path, &out.end_text(&cfg, signal))?;
    let text = out.to_text();
    let js = serde_json::to_string_pretty(&out.to_json())?;
    if let Some(p) = &cfg.report_file {
        let p = field::resolve(&run_dir, p);
        field::write_atomic(&p, &text)?;
    }
    if let Some(p) = &cfg.report_json_file {
        let p = field::resolve(&run_dir, p);
        field::write_atomic(&p, &js)?;
    }
    if let Some(p) = csv {
        std::fs::write(&p, out.csv()).with_context(|| format!("writing {}", p.display()))?;
    }
    if json {
        println!("{js}");
    } else {
        print!("{text}");
    }
    match out.exit_code(signal) {
        0 => Ok(()),
        code => {
            if out.ending() == Ending::Interrupted {
                eprintln!(
                    "fieldsim: interrupted by signal {} before the end of its run (exit {code})",
                    signal.unwrap_or(libc::SIGTERM)
                );
            }
            std::process::exit(code)
        }
    }
}
