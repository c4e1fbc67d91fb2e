//! Tracking-accuracy metrics: streaming error statistics (seed 000 Table 3),
//! point-to-line tracking error (seed 001 eq 15-16) and the improvement ratio (eq 17).
//!
//! Units: whatever the samples are in (SI inside fieldctl: m for lateral and sync
//! errors, rad for heading errors); convert to cm / degrees only for reports.
//! Nothing here allocates; statistics are O(1) memory per series (Welford's update).

use crate::kinematics::MAX_SUB_TOWERS;

/// Errors of the metrics module.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum MetricsError {
    /// A sample or point is NaN or infinite.
    #[error("{field} is not finite")]
    NonFinite {
        /// Name of the value.
        field: &'static str,
    },
    /// The two points defining a line coincide.
    #[error("line points coincide; no line is defined")]
    DegenerateLine,
    /// The baseline of an improvement ratio is not positive.
    #[error("baseline {value} must be > 0")]
    NonPositiveBaseline {
        /// The rejected baseline.
        value: f64,
    },
    /// A slice has the wrong number of entries.
    #[error("{field} has {got} entries, expected {expected}")]
    WrongLength {
        /// Name of the slice.
        field: &'static str,
        /// Entries required.
        expected: usize,
        /// Entries given.
        got: usize,
    },
    /// More series than [`MAX_SUB_TOWERS`] were asked for.
    #[error("{n} sync series requested, at most {max}")]
    TooManySeries {
        /// Requested.
        n: usize,
        /// Capacity.
        max: usize,
    },
}

/// Streaming statistics of a signed error series: count, mean |e|, max |e|, mean e,
/// and population standard deviations (divisor n) of e and of |e|.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ErrorStats {
    n: u64,
    mean: f64,
    m2: f64,
    mean_abs: f64,
    m2_abs: f64,
    max_abs: f64,
}

/// A snapshot of [`ErrorStats`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ErrorSummary {
    /// Number of samples.
    pub count: u64,
    /// Mean of |e| (Table 3 "mean absolute value").
    pub mean_abs: f64,
    /// Largest |e| (Table 3 "maximum").
    pub max_abs: f64,
    /// Population standard deviation of the signed e (our reading of Table 3
    /// "standard deviation").
    pub std: f64,
    /// Mean of the signed e (bias).
    pub mean: f64,
    /// Population standard deviation of |e|.
    pub std_abs: f64,
}

impl ErrorStats {
    /// Empty statistics.
    pub const fn new() -> Self {
        Self {
            n: 0,
            mean: 0.0,
            m2: 0.0,
            mean_abs: 0.0,
            m2_abs: 0.0,
            max_abs: 0.0,
        }
    }

    /// Adds one sample; a non-finite sample is rejected and not counted.
    pub fn push(&mut self, e: f64) -> Result<(), MetricsError> {
        if !e.is_finite() {
            return Err(MetricsError::NonFinite { field: "sample" });
        }
        self.n += 1;
        let n = self.n as f64;
        let d = e - self.mean;
        self.mean += d / n;
        self.m2 += d * (e - self.mean);
        let a = libm::fabs(e);
        let da = a - self.mean_abs;
        self.mean_abs += da / n;
        self.m2_abs += da * (a - self.mean_abs);
        if a > self.max_abs {
            self.max_abs = a;
        }
        Ok(())
    }

    /// Forgets every sample.
    pub fn reset(&mut self) {
        *self = Self::new();
    }

    /// Number of samples.
    pub fn count(&self) -> u64 {
        self.n
    }

    /// Mean |e| (0 when empty).
    pub fn mean_abs(&self) -> f64 {
        self.mean_abs
    }

    /// Max |e| (0 when empty).
    pub fn max_abs(&self) -> f64 {
        self.max_abs
    }

    /// Mean e (0 when empty).
    pub fn mean(&self) -> f64 {
        self.mean
    }

    /// Population standard deviation of e (divisor n; 0 when empty).
    pub fn std(&self) -> f64 {
        if self.n == 0 {
            0.0
        } else {
            libm::sqrt(self.m2 / self.n as f64)
        }
    }

    /// Sample standard deviation of e (divisor n - 1), if at least two samples.
    pub fn std_sample(&self) -> Option<f64> {
        (self.n >= 2).then(|| libm::sqrt(self.m2 / (self.n - 1) as f64))
    }

    /// Population standard deviation of |e| (0 when empty).
    pub fn std_abs(&self) -> f64 {
        if self.n == 0 {
            0.0
        } else {
            libm::sqrt(self.m2_abs / self.n as f64)
        }
    }

    /// Root mean square of e: √(std² + mean²).
    pub fn rms(&self) -> f64 {
        libm::sqrt(self.std() * self.std() + self.mean * self.mean)
    }

    /// Snapshot, or `None` before the first sample.
    pub fn summary(&self) -> Option<ErrorSummary> {
        (self.n > 0).then(|| ErrorSummary {
            count: self.n,
            mean_abs: self.mean_abs,
            max_abs: self.max_abs,
            std: self.std(),
            mean: self.mean,
            std_abs: self.std_abs(),
        })
    }

    /// Combines the statistics of two disjoint series (Chan et al. parallel update).
    pub fn merge(&mut self, o: &ErrorStats) {
        if o.n == 0 {
            return;
        }
        if self.n == 0 {
            *self = *o;
            return;
        }
        let (na, nb) = (self.n as f64, o.n as f64);
        let n = na + nb;
        let d = o.mean - self.mean;
        let da = o.mean_abs - self.mean_abs;
        self.m2 += o.m2 + d * d * na * nb / n;
        self.m2_abs += o.m2_abs + da * da * na * nb / n;
        self.mean += d * nb / n;
        self.mean_abs += da * nb / n;
        self.max_abs = self.max_abs.max(o.max_abs);
        self.n += o.n;
    }
}

/// The statistics of seed 000 Table 3 for one run of the irrigator: main-tower lateral
/// error e_l (m), main-tower heading error e_θ (rad), and the sync error e_s,i (m) of
/// each sub-tower.
#[derive(Debug, Clone, PartialEq)]
pub struct IrrigatorStats {
    /// Main-tower lateral error, m.
    pub lateral: ErrorStats,
    /// Main-tower heading error, rad.
    pub heading: ErrorStats,
    sync: heapless::Vec<ErrorStats, MAX_SUB_TOWERS>,
}

impl IrrigatorStats {
    /// Empty statistics for `n_sub` sub-towers (0..=MAX_SUB_TOWERS).
    pub fn new(n_sub: usize) -> Result<Self, MetricsError> {
        if n_sub > MAX_SUB_TOWERS {
            return Err(MetricsError::TooManySeries {
                n: n_sub,
                max: MAX_SUB_TOWERS,
            });
        }
        let mut sync = heapless::Vec::new();
        for _ in 0..n_sub {
            let _ = sync.push(ErrorStats::new());
        }
        Ok(Self {
            lateral: ErrorStats::new(),
            heading: ErrorStats::new(),
            sync,
        })
    }

    /// Adds one control-cycle sample. All values are checked first; on error nothing
    /// is added.
    pub fn push(&mut self, e_l: f64, e_theta: f64, e_s: &[f64]) -> Result<(), MetricsError> {
        if e_s.len() != self.sync.len() {
            return Err(MetricsError::WrongLength {
                field: "e_s",
                expected: self.sync.len(),
                got: e_s.len(),
            });
        }
        if !e_l.is_finite() {
            return Err(MetricsError::NonFinite { field: "e_l" });
        }
        if !e_theta.is_finite() {
            return Err(MetricsError::NonFinite { field: "e_theta" });
        }
        if e_s.iter().any(|e| !e.is_finite()) {
            return Err(MetricsError::NonFinite { field: "e_s" });
        }
        self.lateral.push(e_l)?;
        self.heading.push(e_theta)?;
        for (s, &e) in self.sync.iter_mut().zip(e_s) {
            s.push(e)?;
        }
        Ok(())
    }

    /// Sync statistics of sub-tower 1..=N at index 0..N.
    pub fn sync(&self) -> &[ErrorStats] {
        &self.sync
    }

    /// Forgets every sample, keeping the number of sub-towers.
    pub fn reset(&mut self) {
        self.lateral.reset();
        self.heading.reset();
        for s in self.sync.iter_mut() {
            s.reset();
        }
    }
}

/// Straight line through two points as `A x + B y + C = 0` (seed 001 eq 16).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Line {
    /// A = y2 - y1.
    pub a: f64,
    /// B = x1 - x2.
    pub b: f64,
    /// C = x2 (y1 - y2) - y2 (x1 - x2).
    pub c: f64,
    norm: f64,
}

impl Line {
    /// The line from `p1` to `p2` (x, y); its direction p1 -> p2 defines "left".
    pub fn through(p1: (f64, f64), p2: (f64, f64)) -> Result<Self, MetricsError> {
        for v in [p1.0, p1.1, p2.0, p2.1] {
            if !v.is_finite() {
                return Err(MetricsError::NonFinite {
                    field: "line point",
                });
            }
        }
        let (x1, y1) = p1;
        let (x2, y2) = p2;
        let a = y2 - y1;
        let b = x1 - x2;
        let c = x2 * (y1 - y2) - y2 * (x1 - x2);
        let norm = libm::hypot(a, b);
        if norm == 0.0 {
            return Err(MetricsError::DegenerateLine);
        }
        Ok(Self { a, b, c, norm })
    }

    /// Tracking error d = |A x0 + B y0 + C| / √(A² + B²) (seed 001 eq 15).
    pub fn distance(&self, p: (f64, f64)) -> Result<f64, MetricsError> {
        Ok(libm::fabs(self.signed_offset(p)?))
    }

    /// Signed tracking error: the eq 15 distance, positive when `p` is left of the
    /// direction p1 -> p2 (the nav frame's +Y), i.e. -(A x0 + B y0 + C)/√(A² + B²).
    pub fn signed_offset(&self, p: (f64, f64)) -> Result<f64, MetricsError> {
        if !p.0.is_finite() || !p.1.is_finite() {
            return Err(MetricsError::NonFinite { field: "point" });
        }
        Ok(-(self.a * p.0 + self.b * p.1 + self.c) / self.norm)
    }
}

/// Improvement of `improved` over `baseline`, in percent (seed 001 eq 17):
/// M = (S_avg - M_avg) / S_avg · 100 %. Negative when `improved` is worse.
pub fn improvement_percent(baseline: f64, improved: f64) -> Result<f64, MetricsError> {
    if !baseline.is_finite() {
        return Err(MetricsError::NonFinite { field: "baseline" });
    }
    if !improved.is_finite() {
        return Err(MetricsError::NonFinite { field: "improved" });
    }
    if baseline <= 0.0 {
        return Err(MetricsError::NonPositiveBaseline { value: baseline });
    }
    Ok((baseline - improved) / baseline * 100.0)
}
