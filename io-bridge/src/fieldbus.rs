//! Field-bus codecs (being written)
