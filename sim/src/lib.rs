//! fieldctl field simulator.
//!
//! Seeded plant models of the two machines of fieldctl — the lateral-move irrigator of
//! seed 000 and the four-wheel-steering boom sprayer of seed 001 — closed around the very
//! control code the kernel runs (`rt-core`), driven by scenario files
//! ([`scenario::Scenario`]) and summarised in reports shaped like the papers' tables
//! ([`report`]). SI units inside (m, s, rad); the navigation frame has X along the path
//! and Y to the left of travel. Same scenario and seed give bit-identical output.

pub mod field;
pub mod irrigator;
pub mod law;
pub mod models;
pub mod record;
pub mod report;
pub mod scenario;
pub mod sprayer;
pub mod svg;
pub mod sweep;
