//! CLOCK_MONOTONIC time in nanoseconds, the time base of every `*_mono_ns` field.
//!
//! All processes of one machine share this clock, so a stamp taken in a bridge can be
//! compared with a stamp taken in the kernel. It does not jump with NTP steps and does
//! not count time while the host is suspended.

/// Nanoseconds since an arbitrary, boot-fixed origin (CLOCK_MONOTONIC).
#[inline]
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; CLOCK_MONOTONIC always exists on Linux.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    debug_assert_eq!(rc, 0);
    (ts.tv_sec as u64) * 1_000_000_000 + ts.tv_nsec as u64
}

/// Age of `stamp_ns` at `now_ns`, 0 if the stamp lies in the future.
#[inline]
pub fn age_ns(now_ns: u64, stamp_ns: u64) -> u64 {
    now_ns.saturating_sub(stamp_ns)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn monotonic_advances_with_sleep() {
        let a = monotonic_ns();
        std::thread::sleep(std::time::Duration::from_millis(5));
        let b = monotonic_ns();
        assert!(b - a >= 5_000_000, "{a} -> {b}");
        assert!(b - a < 5_000_000_000);
    }

    #[test]
    fn age_saturates() {
        assert_eq!(age_ns(10, 3), 7);
        assert_eq!(age_ns(3, 10), 0);
    }
}
