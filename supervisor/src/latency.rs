//! Latency histograms for the operator: a percentile table per histogram, HdrHistogram
//! percentile-distribution output (`.hgrm`), interval logs (`.hlog`, base64 V2-deflate,
//! tagged by histogram name), and an SVG percentile plot in the style of the HdrHistogram
//! plotter (x: percentile on a log scale of 1/(1-p), y: latency).
//!
//! Values are recorded in microseconds; tables and plots show milliseconds.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::time::Duration;

use hdrhistogram::Histogram;
use hdrhistogram::serialization::V2DeflateSerializer;
use hdrhistogram::serialization::interval_log::{
    IntervalLogIterator, IntervalLogWriterBuilder, LogEntry, Tag,
};

/// Microseconds per displayed unit (ms).
pub const US_PER_MS: f64 = 1000.0;

#[derive(Debug, thiserror::Error)]
pub enum LatencyError {
    #[error("histogram: {0}")]
    Histogram(String),
    #[error("interval log line {line}: {reason}")]
    Log { line: usize, reason: String },
}

/// A new histogram for latencies from 1 us to 60 s at 3 significant digits.
pub fn new_histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(1, 60_000_000, 3).expect("static bounds are valid")
}

/// Records a duration, saturating at the histogram's top (never loses a sample).
pub fn record(h: &mut Histogram<u64>, d: Duration) {
    let us = (d.as_micros() as u64).clamp(1, h.high());
    h.saturating_record(us);
}

/// Named histograms in a stable order.
pub type Set = BTreeMap<String, Histogram<u64>>;

/// Percentile table: one row per histogram.
pub fn table(set: &Set) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{:<28} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9} {:>10}",
        "histogram (ms)", "p50", "p90", "p99", "p99.9", "p99.99", "max", "count"
    );
    for (name, h) in set {
        if h.is_empty() {
            let _ = writeln!(
                s,
                "{name:<28} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9} {:>10}",
                "-", "-", "-", "-", "-", "-", 0
            );
            continue;
        }
        let q = |p: f64| h.value_at_quantile(p) as f64 / US_PER_MS;
        let _ = writeln!(
            s,
            "{name:<28} {:>9.3} {:>9.3} {:>9.3} {:>9.3} {:>9.3} {:>9.3} {:>10}",
            q(0.5),
            q(0.9),
            q(0.99),
            q(0.999),
            q(0.9999),
            h.max() as f64 / US_PER_MS,
            h.len()
        );
    }
    s
}

/// HdrHistogram percentile distribution (the `.hgrm` text of `outputPercentileDistribution`,
/// values in ms).
pub fn hgrm(h: &Histogram<u64>) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{:>12} {:>14} {:>10} {:>14}\n",
        "Value", "Percentile", "TotalCount", "1/(1-Percentile)"
    );
    let mut last = None;
    for v in h.iter_quantiles(5) {
        let p = v.quantile_iterated_to();
        let value = v.value_iterated_to() as f64 / US_PER_MS;
        let total = v.count_since_last_iteration();
        last = Some((value, p));
        let _ = total;
        let count = h.count_between(0, v.value_iterated_to());
        if p < 1.0 {
            let _ = writeln!(
                s,
                "{value:12.3} {p:2.12} {count:10} {:14.2}",
                1.0 / (1.0 - p)
            );
        } else {
            let _ = writeln!(s, "{value:12.3} {p:2.12} {count:10}");
        }
    }
    if last.is_none() {
        let _ = writeln!(s, "# (empty)");
    }
    let _ = writeln!(
        s,
        "#[Mean    = {:12.3}, StdDeviation   = {:12.3}]",
        h.mean() / US_PER_MS,
        h.stdev() / US_PER_MS
    );
    let _ = writeln!(
        s,
        "#[Max     = {:12.3}, Total count    = {:12}]",
        h.max() as f64 / US_PER_MS,
        h.len()
    );
    let _ = writeln!(
        s,
        "#[Buckets = {:12}, SubBuckets     = {:12}]",
        h.buckets(),
        h.distinct_values()
    );
    s
}

/// Writes every histogram as one tagged interval of an interval log.
pub fn hlog(set: &Set, start: Duration, interval: Duration) -> Result<String, LatencyError> {
    let mut buf = Vec::new();
    let mut ser = V2DeflateSerializer::new();
    {
        let mut w = IntervalLogWriterBuilder::new()
            .add_comment("fieldctl latency histograms, values in microseconds")
            .with_max_value_divisor(US_PER_MS)
            .begin_log_with(&mut buf, &mut ser)
            .map_err(|e| LatencyError::Histogram(e.to_string()))?;
        for (name, h) in set {
            let tag = Tag::new(name)
                .ok_or_else(|| LatencyError::Histogram(format!("bad tag {name:?}")))?;
            w.write_histogram(h, start, interval, Some(tag))
                .map_err(|e| LatencyError::Histogram(format!("{e}")))?;
        }
    }
    String::from_utf8(buf).map_err(|e| LatencyError::Histogram(e.to_string()))
}

/// Reads an interval log, adding up the intervals of each tag (untagged: "untagged").
pub fn read_hlog(text: &str) -> Result<Set, LatencyError> {
    let mut set = Set::new();
    let mut de = hdrhistogram::serialization::Deserializer::new();
    for (i, entry) in IntervalLogIterator::new(text.as_bytes()).enumerate() {
        let entry = entry.map_err(|e| LatencyError::Log {
            line: i + 1,
            reason: format!("{e:?}"),
        })?;
        if let LogEntry::Interval(ih) = entry {
            let bytes = base64_decode(ih.encoded_histogram()).ok_or_else(|| LatencyError::Log {
                line: i + 1,
                reason: "bad base64".into(),
            })?;
            let h: Histogram<u64> =
                de.deserialize(&mut bytes.as_slice())
                    .map_err(|e| LatencyError::Log {
                        line: i + 1,
                        reason: format!("{e:?}"),
                    })?;
            let name = ih
                .tag()
                .map(|t| t.as_str().to_string())
                .unwrap_or_else(|| "untagged".into());
            let acc = set.entry(name).or_insert_with(new_histogram);
            acc.add(&h)
                .map_err(|e| LatencyError::Histogram(format!("{e:?}")))?;
        }
    }
    Ok(set)
}

fn base64_decode(s: &str) -> Option<Vec<u8>> {
    let val = |c: u8| -> Option<u32> {
        Some(match c {
            b'A'..=b'Z' => (c - b'A') as u32,
            b'a'..=b'z' => (c - b'a') as u32 + 26,
            b'0'..=b'9' => (c - b'0') as u32 + 52,
            b'+' => 62,
            b'/' => 63,
            _ => return None,
        })
    };
    let bytes: Vec<u8> = s
        .bytes()
        .filter(|&c| c != b'=' && !c.is_ascii_whitespace())
        .collect();
    let mut out = Vec::with_capacity(bytes.len() * 3 / 4);
    for chunk in bytes.chunks(4) {
        let mut acc = 0u32;
        for (i, &c) in chunk.iter().enumerate() {
            acc |= val(c)? << (18 - 6 * i);
        }
        let n = chunk.len();
        if n < 2 {
            return None;
        }
        out.push((acc >> 16) as u8);
        if n > 2 {
            out.push((acc >> 8) as u8);
        }
        if n > 3 {
            out.push(acc as u8);
        }
    }
    Some(out)
}

const COLOURS: [&str; 8] = [
    "#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#17becf",
];

/// SVG percentile plot of every non-empty histogram; `budget_ms` draws a limit line.
pub fn svg(set: &Set, title: &str, budget_ms: Option<f64>) -> String {
    let (w, h) = (900.0, 520.0);
    let (ml, mr, mt, mb) = (70.0, 200.0, 40.0, 60.0);
    let pw = w - ml - mr;
    let ph = h - mt - mb;
    let max_nines = 6.0; // up to 99.9999 %
    let mut ymax: f64 = budget_ms.unwrap_or(0.0) * 1.1;
    for hist in set.values().filter(|h| !h.is_empty()) {
        ymax = ymax.max(hist.max() as f64 / US_PER_MS * 1.05);
    }
    if ymax <= 0.0 {
        ymax = 1.0;
    }
    let x_of = |p: f64| {
        let nines = (1.0 / (1.0 - p.min(1.0 - 1e-6)))
            .log10()
            .clamp(0.0, max_nines);
        ml + pw * nines / max_nines
    };
    let y_of = |v: f64| mt + ph - ph * (v / ymax).clamp(0.0, 1.0);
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
        xml(title)
    );
    for (i, label) in ["0%", "90%", "99%", "99.9%", "99.99%", "99.999%", "99.9999%"]
        .iter()
        .enumerate()
    {
        let x = ml + pw * i as f64 / max_nines;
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
    for i in 0..=5 {
        let v = ymax * i as f64 / 5.0;
        let y = y_of(v);
        let _ = writeln!(
            s,
            r##"<line x1="{ml}" y1="{y:.1}" x2="{}" y2="{y:.1}" stroke="#ddd"/>"##,
            ml + pw
        );
        let _ = writeln!(
            s,
            r#"<text x="{}" y="{:.1}" text-anchor="end">{v:.2}</text>"#,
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
        r#"<text x="18" y="{}" text-anchor="middle" transform="rotate(-90 18 {})">Latency (ms)</text>"#,
        mt + ph / 2.0,
        mt + ph / 2.0
    );
    let _ = writeln!(
        s,
        r##"<rect x="{ml}" y="{mt}" width="{pw}" height="{ph}" fill="none" stroke="#333"/>"##
    );
    if let Some(b) = budget_ms {
        let y = y_of(b);
        let _ = writeln!(
            s,
            r##"<line x1="{ml}" y1="{y:.1}" x2="{}" y2="{y:.1}" stroke="#c00" stroke-dasharray="6,4"/><text x="{}" y="{:.1}" fill="#c00">budget {b} ms</text>"##,
            ml + pw,
            ml + 4.0,
            y - 4.0
        );
    }
    for (k, (name, hist)) in set.iter().filter(|(_, h)| !h.is_empty()).enumerate() {
        let c = COLOURS[k % COLOURS.len()];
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
                y_of(v.value_iterated_to() as f64 / US_PER_MS)
            );
        }
        let _ = write!(
            pts,
            "{:.1},{:.1}",
            ml + pw,
            y_of(hist.max() as f64 / US_PER_MS)
        );
        let _ = writeln!(
            s,
            r#"<polyline fill="none" stroke="{c}" stroke-width="2" points="{pts}"/>"#
        );
        let ly = mt + 10.0 + 18.0 * k as f64;
        let _ = writeln!(
            s,
            r#"<line x1="{}" y1="{ly}" x2="{}" y2="{ly}" stroke="{c}" stroke-width="3"/><text x="{}" y="{}">{}</text>"#,
            ml + pw + 10.0,
            ml + pw + 30.0,
            ml + pw + 35.0,
            ly + 4.0,
            xml(name)
        );
    }
    s.push_str("</svg>\n");
    s
}

fn xml(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample_set() -> Set {
        let mut a = new_histogram();
        for i in 1..=1000u64 {
            a.record(i * 100).unwrap(); // 0.1 .. 100 ms
        }
        let mut b = new_histogram();
        b.record(5_000).unwrap();
        let mut set = Set::new();
        set.insert("sensor_to_actuator".into(), a);
        set.insert("swap_gap".into(), b);
        set
    }

    #[test]
    fn table_percentiles() {
        let t = table(&sample_set());
        let row = t
            .lines()
            .find(|l| l.starts_with("sensor_to_actuator"))
            .unwrap();
        let cols: Vec<&str> = row.split_whitespace().collect();
        // p50 of 0.1..100 ms uniform is ~50 ms, p99 ~99 ms, max 100 ms
        let p50: f64 = cols[1].parse().unwrap();
        let p99: f64 = cols[3].parse().unwrap();
        let max: f64 = cols[6].parse().unwrap();
        assert!((p50 - 50.0).abs() < 0.2, "{row}");
        assert!((p99 - 99.0).abs() < 0.2, "{row}");
        assert!((max - 100.0).abs() < 0.1, "{row}");
        assert_eq!(cols[7], "1000");
    }

    #[test]
    fn hlog_round_trip() {
        let set = sample_set();
        let text = hlog(&set, Duration::from_secs(1), Duration::from_secs(10)).unwrap();
        let back = read_hlog(&text).unwrap();
        assert_eq!(back.len(), 2);
        let a = &back["sensor_to_actuator"];
        assert_eq!(a.len(), 1000);
        assert_eq!(
            a.value_at_quantile(0.5),
            set["sensor_to_actuator"].value_at_quantile(0.5)
        );
        assert_eq!(back["swap_gap"].max(), set["swap_gap"].max());
        // two intervals of one tag add up
        let twice = format!(
            "{text}{}",
            text.lines()
                .filter(|l| !l.starts_with('#'))
                .collect::<Vec<_>>()
                .join("\n")
                + "\n"
        );
        assert_eq!(read_hlog(&twice).unwrap()["swap_gap"].len(), 2);
    }

    #[test]
    fn hgrm_shape() {
        let set = sample_set();
        let t = hgrm(&set["sensor_to_actuator"]);
        assert!(t.contains("Total count    =         1000"), "{t}");
        let last = t
            .lines()
            .rfind(|l| !l.starts_with('#') && !l.trim().is_empty())
            .unwrap();
        let cols: Vec<&str> = last.split_whitespace().collect();
        assert_eq!(cols[1], "1.000000000000");
        assert_eq!(cols[2], "1000");
    }

    #[test]
    fn svg_has_a_line_per_histogram_and_budget() {
        let s = svg(&sample_set(), "t", Some(440.0));
        assert_eq!(s.matches("<polyline").count(), 2);
        assert!(s.contains("budget 440 ms"));
        assert!(s.starts_with("<svg") && s.trim_end().ends_with("</svg>"));
    }

    #[test]
    fn base64_known_vectors() {
        assert_eq!(base64_decode("TWFu").unwrap(), b"Man");
        assert_eq!(base64_decode("TWE=").unwrap(), b"Ma");
        assert_eq!(base64_decode("TQ==").unwrap(), b"M");
        assert!(base64_decode("T$==").is_none());
    }
}
