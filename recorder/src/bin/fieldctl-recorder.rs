//! `fieldctl-recorder`: records every iceoryx2 service of an instance into rotated
//! MCAP segments (docs/recording.md). Config keys: docs/configuration.md.
#![forbid(unsafe_code)]

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{Context, bail};
use clap::Parser;
use fieldctl_recorder::config::RawConfig;
use fieldctl_recorder::run::{self, Plan};

#[derive(Parser)]
#[command(name = "fieldctl-recorder", about = "fieldctl flight recorder (MCAP)")]
struct Cli {
    #[command(flatten)]
    common: fieldctl_app::CommonArgs,
    /// Directory of the segments (overrides `dir` of the config file).
    #[arg(long)]
    out: Option<PathBuf>,
    /// `NAME=PATH`: the file's bytes as an attachment of every segment (repeatable).
    #[arg(long = "attach", value_name = "NAME=PATH")]
    attach: Vec<String>,
    /// `KEY=VALUE` in every segment's `fieldctl` metadata (repeatable).
    #[arg(long = "meta", value_name = "KEY=VALUE")]
    meta: Vec<String>,
}

fn split(what: &str, s: &str) -> anyhow::Result<(String, String)> {
    match s.split_once('=') {
        Some((k, v)) if !k.is_empty() => Ok((k.to_owned(), v.to_owned())),
        _ => bail!("--{what} {s:?}: expected NAME=VALUE"),
    }
}

fn main() -> std::process::ExitCode {
    fieldctl_ipc::exit::exit_code(try_main())
}

fn try_main() -> anyhow::Result<()> {
    fieldctl_app::signals::install().context("installing signal handlers")?;
    fieldctl_app::init_logging();
    let cli = Cli::parse();
    let path = &cli.common.config;
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read config {}", path.display()))?;
    let cfg = RawConfig::parse(&text)
        .and_then(RawConfig::validate)
        .with_context(|| format!("config {}", path.display()))?;
    let instance = cli
        .common
        .instance
        .clone()
        .or_else(|| cfg.instance.clone())
        .with_context(|| {
            format!(
                "config {}: instance: required: set `instance` in the file or pass --instance",
                path.display()
            )
        })?;
    let dir = cli
        .out
        .clone()
        .or_else(|| cfg.dir.as_ref().map(PathBuf::from))
        .with_context(|| {
            format!(
                "config {}: dir: required: set `dir` in the file or pass --out",
                path.display()
            )
        })?;
    let mut meta = BTreeMap::new();
    for m in &cli.meta {
        let (k, v) = split("meta", m)?;
        meta.insert(k, v);
    }
    let mut attachments = Vec::new();
    for a in &cli.attach {
        let (n, p) = split("attach", a)?;
        let bytes = std::fs::read(&p).with_context(|| format!("--attach {n}: cannot read {p}"))?;
        attachments.push((n, bytes));
    }
    let out = run::run(
        &cfg,
        Plan {
            instance,
            dir,
            meta,
            attachments,
        },
    )
    .context("fieldctl-recorder")?;
    println!(
        "recording {}: {} messages, {} dropped, {} write errors, {:.1} MB in {}",
        out.dir.display(),
        out.messages,
        out.dropped,
        out.write_errors,
        out.bytes as f64 / 1e6,
        out.files.join(", ")
    );
    Ok(())
}
