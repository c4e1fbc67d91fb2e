//! The real-time kernel process (feature `kernel`, std only).
pub mod config;
pub mod timing;
