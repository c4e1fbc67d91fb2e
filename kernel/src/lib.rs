//! The real-time kernel process `fieldctl-kernel` (std): a fixed-rate loop on
//! absolute CLOCK_MONOTONIC deadlines that drains sensor samples over iceoryx2, runs
//! the `rt_core::machine` controllers and publishes drive, steering and pump commands,
//! its status and a heartbeat. See `docs/kernel.md`.
//!
//! * [`config`]: TOML schema, validation (errors name field and range);
//! * [`timing`]: deadlines, overruns, missed periods, bounded latency histograms
//!   (reusable by benches);
//! * [`hist`]: the lock-free histogram handoff to the reporter thread;
//! * [`rt`]: SCHED_FIFO, mlockall, CPU pinning with warn/strict policies;
//! * [`alloc`]: the counting TLSF global allocator of the kernel binary;
//! * [`plant`]: samples -> machine controller -> command messages;
//! * [`run`]: the loop (around its deterministic [`run::core`]) and the reporter
//!   thread;
//! * [`replay`]: a recording replayed through the core, commands compared;
//!
//! Signals: the one process latch of `fieldctl_app::signals` ([`Control`]).
//!
//! Unsafe code of the stack lives here (FFI of [`rt`], the allocator, the histogram
//! handoff): the control core `rt-core` has none.

pub mod alloc;
pub mod config;
pub mod hist;
pub mod plant;
pub mod replay;
pub mod rt;
pub mod run;
pub mod timing;

pub use config::{ConfigError, KernelConfig, Overrides};
pub use run::{Control, ExitReport, KernelError, run};
