//! geodesy (being written)
