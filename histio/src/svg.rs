//! SVG percentile plots in the style of the HdrHistogram plotter: x = percentile on a
//! log scale of 1/(1-p) (0 % .. 99.9999 %), y = latency, one line per histogram.

use std::fmt::Write as _;

use hdrhistogram::Histogram;

/// The y axis.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum YScale {
    /// 0 ..= the largest max (or budget), 5 ticks.
    Linear,
    /// Whole decades around the smallest min and the largest max.
    Log,
}

/// How to draw a plot.
#[derive(Debug, Clone, Copy)]
pub struct Plot<'a> {
    pub title: &'a str,
    /// Recorded value per displayed unit (e.g. 1000: ns recorded, us shown).
    pub divisor: f64,
    /// Displayed unit, for the axis label (`us`, `ms`).
    pub unit: &'a str,
    pub y: YScale,
    /// A dashed limit line at this value (displayed unit).
    pub budget: Option<f64>,
}

const COLOURS: [&str; 8] = [
    "#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#17becf",
];
const MAX_NINES: f64 = 6.0; // up to 99.9999 %

/// The plot of `series`: a line per non-empty histogram, a legend entry per series.
pub fn percentile_svg(plot: &Plot<'_>, series: &[(&str, &Histogram<u64>)]) -> String {
    let (w, h) = (900.0, 520.0);
    let (ml, mr, mt, mb) = (70.0, 200.0, 40.0, 60.0);
    let pw = w - ml - mr;
    let ph = h - mt - mb;
    let d = plot.divisor;
    let nonempty = || series.iter().filter(|(_, h)| !h.is_empty());
    let x_of = |p: f64| {
        let nines = (1.0 / (1.0 - p.min(1.0 - 1e-6)))
            .log10()
            .clamp(0.0, MAX_NINES);
        ml + pw * nines / MAX_NINES
    };
    // y range: linear from 0, or log in whole decades
    let mut hi: f64 = plot.budget.unwrap_or(0.0);
    let mut lo = f64::INFINITY;
    for (_, hist) in nonempty() {
        hi = hi.max(hist.max().max(1) as f64 / d);
        lo = lo.min(hist.min().max(1) as f64 / d);
    }
    let (y0, y1) = match plot.y {
        YScale::Linear => (0.0, if hi > 0.0 { hi * 1.05 } else { 1.0 }),
        YScale::Log => {
            let lo = if lo.is_finite() {
                lo.min(plot.budget.unwrap_or(lo))
            } else {
                0.001
            };
            let hi = if hi > 0.0 { hi } else { 1.0 };
            let a = lo.max(1e-3).log10().floor();
            (a, hi.log10().ceil().max(a + 1.0))
        }
    };
    let y_of = |v: f64| {
        let f = match plot.y {
            YScale::Linear => v / y1,
            YScale::Log => (v.max(1e-3).log10() - y0) / (y1 - y0),
        };
        mt + ph - ph * f.clamp(0.0, 1.0)
    };
    let mut s = String::new();
    let _ = writeln!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}" font-family="sans-serif" font-size="12">"#
    );
    let _ = writeln!(s, r#"<rect width="{w}" height="{h}" fill="white"/>"#);
    let _ = writeln!(
        s,
        r#"<text x="{}" y="22" font-size="15" text-anchor="middle">{}</text>"#,
        ml + pw / 2.0,
        xml(plot.title)
    );
    for (i, label) in ["0%", "90%", "99%", "99.9%", "99.99%", "99.999%", "99.9999%"]
        .iter()
        .enumerate()
    {
        let x = ml + pw * i as f64 / MAX_NINES;
        let _ = writeln!(
            s,
            r##"<line x1="{x:.1}" y1="{mt}" x2="{x:.1}" y2="{}" stroke="#ddd"/>"##,
            mt + ph
        );
        let _ = writeln!(
            s,
            r#"<text x="{x:.1}" y="{}" text-anchor="middle">{label}</text>"#,
            mt + ph + 18.0
        );
    }
    let ticks: Vec<f64> = match plot.y {
        YScale::Linear => (0..=5).map(|i| y1 * f64::from(i) / 5.0).collect(),
        YScale::Log => (y0 as i32..=y1 as i32).map(|e| 10f64.powi(e)).collect(),
    };
    for v in ticks {
        let y = y_of(v);
        let label = match plot.y {
            YScale::Linear => format!("{v:.2}"),
            YScale::Log if v >= 1.0 => format!("{v:.0}"),
            YScale::Log => format!("{v}"),
        };
        let _ = writeln!(
            s,
            r##"<line x1="{ml}" y1="{y:.1}" x2="{}" y2="{y:.1}" stroke="#ddd"/>"##,
            ml + pw
        );
        let _ = writeln!(
            s,
            r#"<text x="{}" y="{:.1}" text-anchor="end">{label}</text>"#,
            ml - 6.0,
            y + 4.0
        );
    }
    let _ = writeln!(
        s,
        r#"<text x="{}" y="{}" text-anchor="middle">Percentile</text>"#,
        ml + pw / 2.0,
        h - 15.0
    );
    let _ = writeln!(
        s,
        r#"<text x="18" y="{}" text-anchor="middle" transform="rotate(-90 18 {})">Latency ({})</text>"#,
        mt + ph / 2.0,
        mt + ph / 2.0,
        xml(plot.unit)
    );
    let _ = writeln!(
        s,
        r##"<rect x="{ml}" y="{mt}" width="{pw}" height="{ph}" fill="none" stroke="#333"/>"##
    );
    if let Some(b) = plot.budget {
        let y = y_of(b);
        let _ = writeln!(
            s,
            r##"<line x1="{ml}" y1="{y:.1}" x2="{}" y2="{y:.1}" stroke="#c00" stroke-dasharray="6,4"/><text x="{}" y="{:.1}" fill="#c00">budget {b} {}</text>"##,
            ml + pw,
            ml + 4.0,
            y - 4.0,
            xml(plot.unit)
        );
    }
    draw_series(&mut s, series, d, (ml, pw, mt), &x_of, &y_of);
    s.push_str("</svg>\n");
    s
}

/// One percentile line per series and its legend entry; `frame` is (left margin,
/// plot width, top margin) in px.
fn draw_series(
    s: &mut String,
    series: &[(&str, &Histogram<u64>)],
    d: f64,
    (ml, pw, mt): (f64, f64, f64),
    x_of: &dyn Fn(f64) -> f64,
    y_of: &dyn Fn(f64) -> f64,
) {
    for (k, (name, hist)) in series.iter().enumerate() {
        let c = COLOURS[k % COLOURS.len()];
        if !hist.is_empty() {
            let mut pts = String::new();
            for v in hist.iter_quantiles(5) {
                let p = v.quantile_iterated_to();
                if p >= 1.0 - 1e-6 {
                    break;
                }
                let _ = write!(
                    pts,
                    "{:.1},{:.1} ",
                    x_of(p),
                    y_of(v.value_iterated_to() as f64 / d)
                );
            }
            let _ = write!(pts, "{:.1},{:.1}", ml + pw, y_of(hist.max() as f64 / d));
            let _ = writeln!(
                s,
                r#"<polyline fill="none" stroke="{c}" stroke-width="2" points="{pts}"/>"#
            );
        }
        let ly = mt + 10.0 + 18.0 * k as f64;
        let _ = writeln!(
            s,
            r#"<line x1="{}" y1="{ly}" x2="{}" y2="{ly}" stroke="{c}" stroke-width="3"/><text x="{}" y="{}">{}{}</text>"#,
            ml + pw + 10.0,
            ml + pw + 30.0,
            ml + pw + 35.0,
            ly + 4.0,
            xml(name),
            if hist.is_empty() { " (empty)" } else { "" }
        );
    }
}

fn xml(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn h(n: u64) -> Histogram<u64> {
        let mut h = Histogram::new_with_bounds(1, 60_000_000, 3).unwrap();
        for i in 1..=n {
            h.record(i * 100).unwrap();
        }
        h
    }

    #[test]
    fn a_line_per_nonempty_series_budget_and_escaped_title() {
        let (a, b, e) = (h(100), h(1000), h(0));
        for y in [YScale::Linear, YScale::Log] {
            let plot = Plot {
                title: "a <b>",
                divisor: 1000.0,
                unit: "ms",
                y,
                budget: Some(440.0),
            };
            let s = percentile_svg(&plot, &[("one", &a), ("two", &b), ("empty", &e)]);
            assert!(s.starts_with("<svg") && s.trim_end().ends_with("</svg>"));
            assert_eq!(s.matches("<polyline").count(), 2);
            assert!(s.contains("a &lt;b&gt;"));
            assert!(s.contains("budget 440 ms"));
            assert!(s.contains("empty (empty)"));
            assert!(!s.contains("NaN") && !s.contains("inf"), "{s}");
        }
    }
}
