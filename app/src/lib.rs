//! `fieldctl-app`: the process skeleton every fieldctl binary shares.
//!
//! * [`signals`]: the one SIGTERM/SIGINT/SIGUSR1 handler, latching in atomics of ours
//!   (never a flag another library may reset), installed so iceoryx2 cannot displace it.
//! * [`CommonArgs`]: `--config`, `--instance`, `--time-scale`, flattened into each
//!   binary's own `clap` struct.
//! * [`TimeScale`]: the time scale K with its one range, [`TimeScale::MIN`]..=[`TimeScale::MAX`].
//! * [`init_logging`]: `tracing` to stderr, filter from `RUST_LOG`.
//!
//! It depends on no other fieldctl crate, so every process crate (the kernel, the
//! bridges, the supervisor, the simulated field) can use it; see docs/architecture.md.

#![forbid(unsafe_op_in_unsafe_fn)]

pub mod clock_discipline;
pub mod signals;

use std::path::PathBuf;

/// The command line every stack process accepts. Use it with `#[command(flatten)]`.
#[derive(Debug, Clone, clap::Args)]
pub struct CommonArgs {
    /// Config file (TOML, this process's schema).
    #[arg(long)]
    pub config: PathBuf,
    /// iceoryx2 machine-instance prefix; overrides the config file.
    #[arg(long)]
    pub instance: Option<String>,
    /// Time scale K in [1, 1000] (the field runs K times faster than real time);
    /// overrides the config file. Default 1.
    #[arg(long)]
    pub time_scale: Option<TimeScale>,
}

/// The time scale K: the simulated field runs K times faster than real time. One range
/// for every process, [`TimeScale::MIN`]..=[`TimeScale::MAX`]; the supervisor passes
/// its K to every child, so the range it accepts is the one the children accept.
#[derive(Debug, Clone, Copy, PartialEq, PartialOrd)]
pub struct TimeScale(f64);

/// A time scale outside [`TimeScale::MIN`]..=[`TimeScale::MAX`] or not a number.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("time scale {value} is outside [{min}, {max}]", min = TimeScale::MIN, max = TimeScale::MAX)]
pub struct TimeScaleError {
    pub value: String,
}

impl TimeScale {
    pub const MIN: f64 = 1.0;
    pub const MAX: f64 = 1000.0;
    /// Real time.
    pub const REAL_TIME: TimeScale = TimeScale(1.0);

    pub fn new(k: f64) -> Result<Self, TimeScaleError> {
        if k.is_finite() && (Self::MIN..=Self::MAX).contains(&k) {
            Ok(Self(k))
        } else {
            Err(TimeScaleError {
                value: k.to_string(),
            })
        }
    }

    /// Check a plain number against the one range (config files keep `f64`).
    pub fn check(k: f64) -> Result<f64, TimeScaleError> {
        Self::new(k).map(Self::get)
    }

    pub fn get(self) -> f64 {
        self.0
    }
}

impl Default for TimeScale {
    fn default() -> Self {
        Self::REAL_TIME
    }
}

impl std::fmt::Display for TimeScale {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        self.0.fmt(f)
    }
}

impl std::str::FromStr for TimeScale {
    type Err = TimeScaleError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let k: f64 = s.trim().parse().map_err(|_| TimeScaleError {
            value: s.to_owned(),
        })?;
        Self::new(k)
    }
}

impl From<TimeScale> for f64 {
    fn from(k: TimeScale) -> f64 {
        k.0
    }
}

/// `tracing` to stderr, filter from `RUST_LOG` (default `info`), ANSI colours only when
/// stderr is a terminal (the supervisor writes its children's stderr to log files).
/// Calling it twice is harmless.
pub fn init_logging() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(ansi)
        .try_init();
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn time_scale_has_one_range() {
        assert_eq!("1".parse::<TimeScale>().unwrap().get(), 1.0);
        assert_eq!("1000".parse::<TimeScale>().unwrap().get(), 1000.0);
        assert_eq!(" 20.5 ".parse::<TimeScale>().unwrap().get(), 20.5);
        for bad in ["0.99", "1000.1", "NaN", "inf", "-3", "x", ""] {
            assert!(bad.parse::<TimeScale>().is_err(), "{bad}");
        }
        assert_eq!(TimeScale::default(), TimeScale::REAL_TIME);
        assert!(TimeScale::check(0.5).is_err());
    }
}
