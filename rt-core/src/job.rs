//! job (being written)
