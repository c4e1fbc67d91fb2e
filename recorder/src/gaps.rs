//! Dropped samples from `seq` gaps, per publisher of one channel.
//!
//! Every message's `seq` counts +1 per sample of its publisher from 1. A jump of
//! `n > 1` means `n - 1` samples were overwritten in the subscriber's buffer before
//! the recorder read them (iceoryx2 safe overflow). Publishers are told apart by
//! their iceoryx2 id, so a hot swap (old and new bridge publishing at once, the new
//! one from seq 1) counts nothing; a seq that does not grow (a restarted publisher
//! under a reused id) restarts the count instead of being read as a gap.

/// Gap counter of one channel; `K` identifies a publisher.
#[derive(Debug, Clone)]
pub struct Gaps<K> {
    last: Vec<(K, u64)>,
    dropped: u64,
    received: u64,
}

impl<K: PartialEq + Copy> Default for Gaps<K> {
    fn default() -> Self {
        Self::new()
    }
}

/// Publishers remembered per channel; more are dropped oldest first (a hot swap
/// leaves one stale entry behind each time).
const MAX_PUBLISHERS: usize = 8;

impl<K: PartialEq + Copy> Gaps<K> {
    pub fn new() -> Self {
        Self {
            last: Vec::with_capacity(MAX_PUBLISHERS),
            dropped: 0,
            received: 0,
        }
    }

    /// A sample `seq` from `publisher` arrived; returns the samples lost before it.
    pub fn observe(&mut self, publisher: K, seq: u64) -> u64 {
        self.received += 1;
        let lost = match self.last.iter_mut().find(|(k, _)| *k == publisher) {
            Some((_, last)) => {
                let lost = if seq > *last { seq - *last - 1 } else { 0 };
                *last = seq;
                lost
            }
            None => {
                if self.last.len() == MAX_PUBLISHERS {
                    self.last.remove(0);
                }
                self.last.push((publisher, seq));
                0 // the first sample seen (history or live) starts the count
            }
        };
        self.dropped += lost;
        lost
    }

    /// Samples lost so far.
    pub fn dropped(&self) -> u64 {
        self.dropped
    }

    /// Samples received so far.
    pub fn received(&self) -> u64 {
        self.received
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_gap_counts_the_missing_samples() {
        let mut g = Gaps::new();
        assert_eq!(g.observe(1u32, 5), 0, "first sample: nothing known before");
        assert_eq!(g.observe(1, 6), 0);
        assert_eq!(g.observe(1, 10), 3);
        assert_eq!(g.observe(1, 11), 0);
        assert_eq!(g.dropped(), 3);
        assert_eq!(g.received(), 4);
    }

    #[test]
    fn a_second_publisher_and_a_restart_are_not_gaps() {
        let mut g = Gaps::new();
        g.observe(1u32, 100);
        g.observe(2, 1); // hot-swapped replacement, own seq from 1
        g.observe(1, 101);
        g.observe(2, 2);
        assert_eq!(g.dropped(), 0);
        g.observe(1, 1); // restart under the same id
        assert_eq!(g.observe(1, 3), 1);
        assert_eq!(g.dropped(), 1);
    }

    #[test]
    fn publishers_beyond_the_limit_forget_the_oldest() {
        let mut g = Gaps::new();
        for p in 0..(MAX_PUBLISHERS as u32 + 2) {
            g.observe(p, 1);
        }
        assert_eq!(g.last.len(), MAX_PUBLISHERS);
        assert_eq!(g.observe(0, 50), 0, "forgotten: starts again");
        assert_eq!(g.observe(9, 3), 1);
    }
}
