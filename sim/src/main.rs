//! `fieldsim`: run a scenario in simulated time and print the accuracy report.

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use fieldctl_sim::scenario::{IrrigatorVariant, Machine, Scenario};
use fieldctl_sim::sprayer::SprayerLawKind;
use fieldctl_sim::{irrigator, report, sprayer, svg};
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

fn main() -> Result<()> {
    let cli = Cli::parse();
    match cli.cmd {
        Cmd::Run {
            scenario,
            variant,
            json,
            csv,
            svg: svg_path,
        } => {
            let sc = Scenario::load(&scenario)?;
            match &sc.machine {
                Machine::Irrigator(irr) => {
                    let v = match variant.as_deref() {
                        Some(s) => IrrigatorVariant::parse("--variant", s)?,
                        None => irr.variant,
                    };
                    let run = irrigator::run(irr, sc.seed, v)?;
                    if json {
                        emit(&format!(
                            "{}\n",
                            serde_json::to_string_pretty(&run.report.to_json())?
                        ))?;
                    } else {
                        emit(&run.report.to_text(&sc.name))?;
                    }
                    if let Some(p) = csv {
                        std::fs::write(&p, report::irrigator_csv(&run.series))
                            .with_context(|| format!("writing {}", p.display()))?;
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
                    let pid = sprayer::run(spr, sc.seed, SprayerLawKind::Pid)?;
                    let neuron = sprayer::run(spr, sc.seed, SprayerLawKind::Neuron)?;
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
                    if let Some(p) = csv {
                        std::fs::write(&p, report::sprayer_csv(&runs))
                            .with_context(|| format!("writing {}", p.display()))?;
                    }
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
