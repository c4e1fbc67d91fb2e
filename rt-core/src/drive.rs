//! drive (being written)
