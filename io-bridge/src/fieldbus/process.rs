//! Process glue shared by the field-bus bridges (`vfd-bridge`, `can-bridge`,
//! `imu-bridge`): the common command line (`--config`, `--instance`,
//! `--time-scale`), config loading, and the heartbeat publisher.

use std::path::{Path, PathBuf};

use fieldctl_ipc::{Heartbeat, Names, Role, ports, time::monotonic_ns};

use super::vfd_config::{ConfigError, validate_time_scale};

/// The command line every stack process accepts.
#[derive(Debug, Clone, clap::Args)]
pub struct CommonArgs {
    /// Config file (TOML, this process's schema).
    #[arg(long)]
    pub config: PathBuf,
    /// iceoryx2 machine-instance prefix; overrides the config file.
    #[arg(long)]
    pub instance: Option<String>,
    /// Time scale K >= 1 (the field runs K times faster than real time); overrides
    /// the config file. Default 1.
    #[arg(long)]
    pub time_scale: Option<f64>,
}

/// Errors of the bridge processes (the binaries wrap them with `anyhow`).
#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    #[error("cannot read config {path}: {source}")]
    ReadConfig {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("config {path}: {source}")]
    Config {
        path: String,
        #[source]
        source: ConfigError,
    },
    #[error(transparent)]
    Ipc(#[from] fieldctl_ipc::IpcError),
    #[error(transparent)]
    Name(#[from] fieldctl_ipc::NameError),
    #[error(transparent)]
    Transport(#[from] crate::transport::TransportError),
    #[error(transparent)]
    Modbus(#[from] super::modbus::ModbusError),
    #[error(transparent)]
    PortLock(#[from] super::port_lock::PortLockError),
    #[error(transparent)]
    Auth(#[from] fieldctl_ipc::auth::AuthError),
    #[error("{0}")]
    Other(String),
}

/// Read a config file as text.
pub fn read_config(path: &Path) -> Result<String, BridgeError> {
    std::fs::read_to_string(path).map_err(|source| BridgeError::ReadConfig {
        path: path.display().to_string(),
        source,
    })
}

/// Attach the file name to a config error.
pub fn config_error(path: &Path, source: ConfigError) -> BridgeError {
    BridgeError::Config {
        path: path.display().to_string(),
        source,
    }
}

/// Resolve instance and time scale: command line over file; the instance is
/// required from one of them, K defaults to 1.
pub fn resolve(
    args: &CommonArgs,
    file_instance: Option<&str>,
    file_time_scale: Option<f64>,
) -> Result<(String, f64), BridgeError> {
    let err = |e| config_error(&args.config, e);
    let instance = args
        .instance
        .as_deref()
        .or(file_instance)
        .ok_or_else(|| {
            err(ConfigError::new(
                "instance",
                "required: set `instance` in the file or pass --instance",
            ))
        })?
        .to_owned();
    Names::for_instance(&instance)?;
    let k = match args.time_scale {
        Some(k) => validate_time_scale("--time-scale", k).map_err(err)?,
        None => file_time_scale.unwrap_or(1.0),
    };
    Ok((instance, k))
}

/// `tracing` to stderr, filter from `RUST_LOG` (default `info`), ANSI colours only
/// when stderr is a terminal.
pub fn init_tracing() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    // Colours only on a terminal: the supervisor writes our stderr to a log file.
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(ansi)
        .try_init();
}

/// Publishes `Heartbeat` on `hb/<role>/<id>` at a fixed wall period.
pub struct Heartbeater {
    publisher: ports::Publisher<Heartbeat>,
    role: Role,
    period_ns: u64,
    next_ns: u64,
    seq: u64,
}

impl Heartbeater {
    pub fn new(
        node: &ports::Node,
        names: &Names,
        role: Role,
        id: &str,
        period_ms: u64,
    ) -> Result<Self, BridgeError> {
        let publisher = ports::publisher(node, &names.heartbeat(role, id)?)?;
        Ok(Self {
            publisher,
            role,
            period_ns: period_ms * 1_000_000,
            next_ns: 0,
            seq: 0,
        })
    }

    /// Publish if the period has passed (or `force`).
    pub fn tick(&mut self, health: u32, force: bool) {
        let now = monotonic_ns();
        if !force && now < self.next_ns {
            return;
        }
        self.next_ns = now + self.period_ns;
        self.seq += 1;
        let hb = Heartbeat {
            seq: self.seq,
            mono_ns: now,
            health,
            pid: std::process::id(),
            instance_id: std::process::id(),
            role: self.role as u8,
            ..Default::default()
        };
        if let Err(e) = ports::send(&self.publisher, hb) {
            tracing::warn!(error = ?e, "heartbeat not sent");
        }
    }
}

/// The signal a supervisor sends instead of SIGTERM when it hands a bridge's device
/// over to a hot-swap replacement (`handover = true` in the stack config): the bridge
/// exits without the shutdown actions of a real stop (a can-bridge leaves the wheels
/// on their last commanded set and publishes no final status), so the consumers see
/// a gap, not a halted machine. The nodes' own command watchdog and every consumer's
/// staleness limit still stop the machine if no replacement takes over.
pub const HANDOVER_SIGNAL: libc::c_int = libc::SIGUSR1;

static HANDOVER: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

extern "C" fn on_handover(_: libc::c_int) {
    // async-signal-safe: one atomic store
    HANDOVER.store(true, std::sync::atomic::Ordering::SeqCst);
}

/// Install the [`HANDOVER_SIGNAL`] handler; [`handover_requested`] then says whether
/// it arrived.
pub fn install_handover() -> Result<(), BridgeError> {
    // SAFETY: the handler only stores to an atomic; sigaction with an empty mask.
    let rc = unsafe {
        let mut sa: libc::sigaction = std::mem::zeroed();
        sa.sa_sigaction = on_handover as extern "C" fn(libc::c_int) as usize;
        sa.sa_flags = libc::SA_RESTART;
        libc::sigemptyset(&mut sa.sa_mask);
        libc::sigaction(HANDOVER_SIGNAL, &sa, std::ptr::null_mut())
    };
    if rc != 0 {
        return Err(BridgeError::Other(format!(
            "cannot install the handover signal handler: {}",
            std::io::Error::last_os_error()
        )));
    }
    Ok(())
}

/// The supervisor asked for a hot-swap handover ([`HANDOVER_SIGNAL`]).
pub fn handover_requested() -> bool {
    HANDOVER.load(std::sync::atomic::Ordering::SeqCst)
}
