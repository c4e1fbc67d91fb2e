//! machine (being written)
