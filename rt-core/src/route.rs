//! route (being written)
