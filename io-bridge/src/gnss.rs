//! GNSS receiver codecs (being written)
