//! rtk-bridge: one RTK receiver (serial port, TCP client or allowlisted TCP server
//! for a 4G DTU) to `RtkSample`s on `fieldctl/<instance>/rtk/<receiver>`.
//!
//! Thin glue over `io_bridge::gnss`: decoding, epoch merging, link supervision and
//! the sample mapping live in `gnss::bridge`, the process loop (iceoryx2 ports,
//! publishing, heartbeats on `hb/rtk-bridge/<id>`, logs) in `gnss::run`. This file
//! reads the arguments and the config, sets up signals and logging, and calls
//! `run`.
#![forbid(unsafe_code)]

use anyhow::{Context as _, Result};
use clap::Parser;
use io_bridge::gnss::bridge::{Overrides, RawBridgeConfig};
use io_bridge::gnss::run;

#[derive(Parser, Debug)]
#[command(about = "RTK receiver bridge (NMEA / Unicore / UBX) to fieldctl RtkSample")]
struct Args {
    /// `--config` (TOML, see docs/configuration.md), `--instance`, `--time-scale`.
    #[command(flatten)]
    common: fieldctl_app::CommonArgs,
    /// The simulated field's clock file (`clock.source = "sim-field"`; overrides
    /// `clock.file`).
    #[arg(long)]
    sim_clock: Option<std::path::PathBuf>,
    /// `host:port` a `tcp-client` transport dials (overrides `transport.addr`; the
    /// supervisor passes a simulated field's listener as `--addr {endpoint:rtk1}`).
    #[arg(long)]
    addr: Option<String>,
}

fn main() -> std::process::ExitCode {
    fieldctl_ipc::exit::exit_code(try_main())
}

fn try_main() -> Result<()> {
    // First: from here on a SIGTERM is latched, whatever state the bridge is in.
    let latch = fieldctl_app::signals::install().context("installing signal handlers")?;
    fieldctl_app::init_logging();
    let args = Args::parse();
    let config = &args.common.config;
    let text =
        std::fs::read_to_string(config).with_context(|| format!("reading {}", config.display()))?;
    let cfg = RawBridgeConfig::from_toml(&text)
        .and_then(|raw| {
            raw.validate(&Overrides {
                instance: args.common.instance.clone(),
                time_scale: args.common.time_scale.map(f64::from),
                sim_clock: args.sim_clock.clone(),
                addr: args.addr.clone(),
            })
        })
        .with_context(|| format!("config {}", config.display()))?;

    run::run(&cfg, latch)?;
    Ok(())
}
