//! Percentile summaries of nanosecond histograms, the HdrHistogram `.hgrm` percentile
//! text, and a small SVG plot of percentile distributions.
//!
//! All values are nanoseconds in the histograms; tables print microseconds.

use std::fmt::Write as _;

use hdrhistogram::Histogram;

/// Highest value the bench histograms track: 60 s.
pub const HIGHEST_NS: u64 = 60_000_000_000;

/// A histogram of nanoseconds, 1 ns ..= [`HIGHEST_NS`], 3 significant digits.
/// Values above the range are clamped (a 60 s stall is reported as 60 s).
pub fn new_histogram() -> Histogram<u64> {
    // The bounds are constants that hdrhistogram accepts.
    Histogram::new_with_bounds(1, HIGHEST_NS, 3).expect("constant histogram bounds are valid")
}

/// Record `ns`, clamped into the histogram's range.
pub fn record(h: &mut Histogram<u64>, ns: u64) {
    let _ = h.record(ns.clamp(1, h.high()));
}

/// The figures every report prints.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Percentiles {
    pub count: u64,
    pub min_ns: u64,
    pub mean_ns: f64,
    pub p50_ns: u64,
    pub p99_ns: u64,
    pub p999_ns: u64,
    pub p9999_ns: u64,
    pub max_ns: u64,
}

impl Percentiles {
    /// Summary of `h` (all zero if it is empty).
    pub fn of(h: &Histogram<u64>) -> Self {
        if h.is_empty() {
            return Self {
                count: 0,
                min_ns: 0,
                mean_ns: 0.0,
                p50_ns: 0,
                p99_ns: 0,
                p999_ns: 0,
                p9999_ns: 0,
                max_ns: 0,
            };
        }
        Self {
            count: h.len(),
            min_ns: h.min(),
            mean_ns: h.mean(),
            p50_ns: h.value_at_quantile(0.5),
            p99_ns: h.value_at_quantile(0.99),
            p999_ns: h.value_at_quantile(0.999),
            p9999_ns: h.value_at_quantile(0.9999),
            max_ns: h.max(),
        }
    }
}

/// Nanoseconds as microseconds with 2 decimals.
pub fn us(ns: u64) -> String {
    format!("{:.2}", ns as f64 / 1000.0)
}

/// `a / b` as a ratio string, `n/a` when `b` is zero.
pub fn ratio(a: f64, b: f64) -> String {
    if b > 0.0 {
        format!("{:.2}", a / b)
    } else {
        "n/a".to_string()
    }
}

/// A fixed-width table of percentile rows (microseconds).
pub fn table(rows: &[(&str, Percentiles)]) -> String {
    let w = rows.iter().map(|(n, _)| n.len()).max().unwrap_or(4).max(4);
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{:<w$} {:>9} {:>9} {:>9} {:>9} {:>9} {:>10} {:>10}",
        "what", "count", "mean us", "p50 us", "p99 us", "p99.9 us", "p99.99 us", "max us"
    );
    for (name, p) in rows {
        let _ = writeln!(
            s,
            "{:<w$} {:>9} {:>9.2} {:>9} {:>9} {:>9} {:>10} {:>10}",
            name,
            p.count,
            p.mean_ns / 1000.0,
            us(p.p50_ns),
            us(p.p99_ns),
            us(p.p999_ns),
            us(p.p9999_ns),
            us(p.max_ns)
        );
    }
    s
}

/// HdrHistogram percentile distribution text (the `.hgrm` format read by the
/// HdrHistogram plotter), values in microseconds.
pub fn hgrm(title: &str, h: &Histogram<u64>) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "# {title} (values in us)");
    let _ = writeln!(
        s,
        "{:>12} {:>14} {:>10} {:>14}\n",
        "Value", "Percentile", "TotalCount", "1/(1-Percentile)"
    );
    if !h.is_empty() {
        for v in h.iter_quantiles(5) {
            let q = v.quantile_iterated_to();
            let inv = if q < 1.0 {
                format!("{:14.2}", 1.0 / (1.0 - q))
            } else {
                String::new()
            };
            let _ = writeln!(
                s,
                "{:12.3} {:14.12} {:10} {}",
                v.value_iterated_to() as f64 / 1000.0,
                q,
                v.count_since_last_iteration(),
                inv
            );
        }
    }
    let (mean, sd, max) = if h.is_empty() {
        (0.0, 0.0, 0.0)
    } else {
        (
            h.mean() / 1000.0,
            h.stdev() / 1000.0,
            h.max() as f64 / 1000.0,
        )
    };
    let _ = writeln!(
        s,
        "#[Mean    = {mean:12.3}, StdDeviation   = {sd:12.3}]\n#[Max     = {max:12.3}, Total count    = {:12}]",
        h.len()
    );
    s
}

/// SVG plot of percentile distributions: x = percentile on the usual
/// `1/(1-p)` log axis (50 % .. 99.999 %), y = latency in microseconds (log axis).
pub fn svg(title: &str, series: &[(&str, &Histogram<u64>)]) -> String {
    const W: f64 = 800.0;
    const H: f64 = 480.0;
    const L: f64 = 70.0;
    const R: f64 = 20.0;
    const T: f64 = 40.0;
    const B: f64 = 60.0;
    const COLOURS: [&str; 6] = [
        "#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b",
    ];
    // x: log10(1/(1-p)) from p = 0 (0) to p = 0.99999 (5).
    let x_of = |q: f64| {
        let inv = 1.0 / (1.0 - q.min(0.99999));
        L + inv.log10() / 5.0 * (W - L - R)
    };
    let mut lo = f64::INFINITY;
    let mut hi: f64 = 0.0;
    for (_, h) in series {
        if !h.is_empty() {
            lo = lo.min(h.min().max(1) as f64 / 1000.0);
            hi = hi.max(h.max().max(1) as f64 / 1000.0);
        }
    }
    if !lo.is_finite() {
        lo = 0.001;
        hi = 1.0;
    }
    let lo_dec = lo.log10().floor();
    let hi_dec = hi.log10().ceil().max(lo_dec + 1.0);
    let y_of = |v_us: f64| {
        let l = v_us.max(1e-3).log10();
        T + (H - T - B) * (1.0 - (l - lo_dec) / (hi_dec - lo_dec))
    };

    let mut s = String::new();
    let _ = writeln!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" font-family="sans-serif" font-size="12">"#
    );
    let _ = writeln!(s, r#"<rect width="100%" height="100%" fill="white"/>"#);
    let _ = writeln!(
        s,
        r#"<text x="{}" y="22" text-anchor="middle" font-size="15">{}</text>"#,
        W / 2.0,
        xml_escape(title)
    );
    for (i, label) in ["0%", "90%", "99%", "99.9%", "99.99%", "99.999%"]
        .iter()
        .enumerate()
    {
        let x = L + i as f64 / 5.0 * (W - L - R);
        let _ = writeln!(
            s,
            "<line x1=\"{x:.1}\" y1=\"{T}\" x2=\"{x:.1}\" y2=\"{}\" stroke=\"#ddd\"/><text x=\"{x:.1}\" y=\"{}\" text-anchor=\"middle\">{label}</text>",
            H - B,
            H - B + 16.0
        );
    }
    let mut d = lo_dec;
    while d <= hi_dec {
        let y = y_of(10f64.powf(d));
        let _ = writeln!(
            s,
            "<line x1=\"{L}\" y1=\"{y:.1}\" x2=\"{}\" y2=\"{y:.1}\" stroke=\"#ddd\"/><text x=\"{}\" y=\"{:.1}\" text-anchor=\"end\">{}</text>",
            W - R,
            L - 6.0,
            y + 4.0,
            fmt_us(10f64.powf(d))
        );
        d += 1.0;
    }
    let _ = writeln!(
        s,
        r#"<text x="{}" y="{}" text-anchor="middle">percentile</text>"#,
        W / 2.0,
        H - 20.0
    );
    let _ = writeln!(
        s,
        r#"<text x="16" y="{}" text-anchor="middle" transform="rotate(-90 16 {})">latency (us)</text>"#,
        H / 2.0,
        H / 2.0
    );
    for (i, (name, h)) in series.iter().enumerate() {
        let colour = COLOURS[i % COLOURS.len()];
        if !h.is_empty() {
            let mut pts = String::new();
            for v in h.iter_quantiles(5) {
                let q = v.quantile_iterated_to();
                if q > 0.99999 {
                    break;
                }
                let _ = write!(
                    pts,
                    "{:.1},{:.1} ",
                    x_of(q),
                    y_of(v.value_iterated_to() as f64 / 1000.0)
                );
            }
            let _ = writeln!(
                s,
                r#"<polyline fill="none" stroke="{colour}" stroke-width="2" points="{}"/>"#,
                pts.trim_end()
            );
        }
        let ly = T + 16.0 + 16.0 * i as f64;
        let _ = writeln!(
            s,
            r#"<rect x="{}" y="{}" width="12" height="4" fill="{colour}"/><text x="{}" y="{}">{}</text>"#,
            L + 10.0,
            ly - 4.0,
            L + 28.0,
            ly,
            xml_escape(name)
        );
    }
    let _ = writeln!(s, "</svg>");
    s
}

fn fmt_us(v: f64) -> String {
    if v >= 1.0 {
        format!("{v:.0}")
    } else {
        format!("{v}")
    }
}

fn xml_escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Histogram<u64> {
        let mut h = new_histogram();
        for v in 1..=10_000u64 {
            record(&mut h, v * 1000);
        }
        h
    }

    #[test]
    fn percentiles_follow_the_distribution() {
        let p = Percentiles::of(&sample());
        assert_eq!(p.count, 10_000);
        // 3 significant digits: values are within 0.1 %.
        let close = |got: u64, want: u64| got.abs_diff(want) <= want / 1000 + 1;
        assert!(close(p.p50_ns, 5_000_000), "{p:?}");
        assert!(close(p.p99_ns, 9_900_000), "{p:?}");
        assert!(close(p.p999_ns, 9_990_000), "{p:?}");
        assert!(close(p.max_ns, 10_000_000), "{p:?}");
        assert_eq!(Percentiles::of(&new_histogram()).count, 0);
    }

    #[test]
    fn out_of_range_values_are_clamped_not_lost() {
        let mut h = new_histogram();
        record(&mut h, 0);
        record(&mut h, u64::MAX);
        assert_eq!(h.len(), 2);
        assert!(h.max() >= HIGHEST_NS - HIGHEST_NS / 1000);
    }

    #[test]
    fn hgrm_and_svg_carry_the_data() {
        let h = sample();
        let t = hgrm("test", &h);
        assert!(t.contains("Total count    =        10000"), "{t}");
        // the 50 % line of 1..=10 000 us is ~5000 us
        let median = t
            .lines()
            .filter_map(|l| {
                let mut f = l.split_whitespace();
                let v: f64 = f.next()?.parse().ok()?;
                let q: f64 = f.next()?.parse().ok()?;
                (q == 0.5).then_some(v)
            })
            .next()
            .unwrap();
        assert!((median - 5000.0).abs() < 10.0, "{median}");
        let s = svg("a <b>", &[("one", &h), ("empty", &new_histogram())]);
        assert!(s.starts_with("<svg") && s.trim_end().ends_with("</svg>"));
        assert!(s.contains("a &lt;b&gt;"));
        assert_eq!(s.matches("<polyline").count(), 1);
        assert_eq!(ratio(3.0, 0.0), "n/a");
        assert_eq!(ratio(3.0, 2.0), "1.50");
    }
}
