#![cfg_attr(not(feature = "std"), no_std)]
//! placeholder, filled by its issue
