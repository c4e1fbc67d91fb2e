//! fieldctl control core.
//!
//! Everything here is SI inside (m, s, rad) and `no_std` unless the `std` feature is
//! on. Controllers are `step(&mut self, input) -> output` over validated `Copy`
//! parameters; no `step` allocates. See `docs/control.md` for frames, signs and the
//! equations of the two source papers.
#![cfg_attr(not(feature = "std"), no_std)]
// Unsafe code lives in the kernel process only (crate `fieldctl-kernel`: FFI, the
// allocator, the histogram handoff); the control core has none.
#![forbid(unsafe_code)]

pub mod control;
pub mod drive;
pub mod geodesy;
pub mod job;
pub mod kinematics;
pub mod machine;
pub mod metrics;
pub mod route;
