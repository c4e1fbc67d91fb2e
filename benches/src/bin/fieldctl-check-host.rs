//! `fieldctl-check-host`: the host check as a standalone binary (same as
//! `fieldctl check-host`).
use clap::Parser;
use supervisor::host_check::CheckHostArgs;

#[derive(Parser)]
#[command(about = "Check this host for real-time operation of fieldctl")]
struct Cli {
    #[command(flatten)]
    args: CheckHostArgs,
}

fn main() {
    let cli = Cli::parse();
    std::process::exit(supervisor::host_check::cli(&cli.args));
}
