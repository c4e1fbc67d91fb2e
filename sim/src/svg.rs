//! SVG plots (hand-written SVG 1.1, no dependencies) of trajectories and errors, after
//! seed 000 Fig. 11 (errors along the 40 m run) and seed 001 Fig. 12 (route and driven
//! track of the sprayer).

use crate::report::TimeRow;
use std::fmt::Write as _;

// The line panels are shared with the kernel's replay plot (fieldctl_histio::lines).
use fieldctl_histio::lines::esc;
pub use fieldctl_histio::lines::{Series, document, panel};

/// Irrigator plot: main-tower lateral and heading error and every sub-tower's sync error
/// against the main tower's distance along the path (seed 000 Fig. 11), plus the tower
/// tracks.
pub fn irrigator_svg(title: &str, series: &[TimeRow]) -> String {
    let n = series.first().map_or(0, |r| r.x.len());
    let mut body = String::new();
    let _ = writeln!(
        body,
        r#"<text x="20" y="22" font-size="16">{} (simulated)</text>"#,
        esc(title)
    );
    let lat: Vec<(f64, f64)> = series.iter().map(|r| (r.x[0], r.e_l * 100.0)).collect();
    let head: Vec<(f64, f64)> = series
        .iter()
        .map(|r| (r.x[0], r.e_theta.to_degrees()))
        .collect();
    panel(
        &mut body,
        (0.0, 30.0, 900.0, 260.0),
        "main tower lateral error",
        "x0 along path / m",
        "e_l / cm",
        &[Series {
            label: "e_l".into(),
            points: &lat,
        }],
        false,
    );
    panel(
        &mut body,
        (0.0, 290.0, 900.0, 260.0),
        "main tower heading error",
        "x0 along path / m",
        "e_theta / deg",
        &[Series {
            label: "e_theta".into(),
            points: &head,
        }],
        false,
    );
    let sync: Vec<Vec<(f64, f64)>> = (1..n)
        .map(|i| {
            series
                .iter()
                .map(|r| (r.x[0], r.e_s[i - 1] * 100.0))
                .collect()
        })
        .collect();
    let ss: Vec<Series<'_>> = sync
        .iter()
        .enumerate()
        .map(|(i, p)| Series {
            label: format!("sub-tower {}", i + 1),
            points: p,
        })
        .collect();
    panel(
        &mut body,
        (0.0, 550.0, 900.0, 300.0),
        "sub-tower sync errors",
        "x0 along path / m",
        "e_s / cm",
        &ss,
        false,
    );
    // Tower tracks in the navigation frame.
    let tracks: Vec<Vec<(f64, f64)>> = (0..n)
        .map(|i| series.iter().map(|r| (r.x[i], r.y[i])).collect())
        .collect();
    let ts: Vec<Series<'_>> = tracks
        .iter()
        .enumerate()
        .map(|(i, p)| Series {
            label: if i == 0 {
                "main tower".into()
            } else {
                format!("sub-tower {i}")
            },
            points: p,
        })
        .collect();
    panel(
        &mut body,
        (0.0, 850.0, 900.0, 300.0),
        "tower tracks (navigation frame)",
        "x / m",
        "y / m",
        &ts,
        false,
    );
    document(900.0, 1160.0, &body)
}

/// Sprayer plot after seed 001 Fig. 10/12: planned route and the driven tracks of both
/// laws, and the tracking error over time.
pub fn sprayer_svg(title: &str, runs: &[&crate::sprayer::SprayerRun]) -> String {
    let mut body = String::new();
    let _ = writeln!(
        body,
        "<text x=\"450\" y=\"22\" text-anchor=\"middle\" font-size=\"16\">{} (simulated)</text>",
        esc(title)
    );
    let route: Vec<(f64, f64)> = runs
        .first()
        .map(|r| {
            let mut v: Vec<(f64, f64)> = r.route.iter().map(|s| s.0).collect();
            if let Some(last) = r.route.last() {
                v.push(last.1);
            }
            v
        })
        .unwrap_or_default();
    let tracks: Vec<Vec<(f64, f64)>> = runs
        .iter()
        .map(|r| r.series.iter().map(|p| (p.x, p.y)).collect())
        .collect();
    let mut ts = vec![Series {
        label: "planned route".into(),
        points: &route,
    }];
    for (r, p) in runs.iter().zip(&tracks) {
        ts.push(Series {
            label: format!("track, {}", crate::sprayer::law_name(r.law)),
            points: p,
        });
    }
    panel(
        &mut body,
        (0.0, 30.0, 900.0, 420.0),
        "route and driven track (route frame)",
        "x / m",
        "y / m",
        &ts,
        true,
    );
    let errs: Vec<Vec<(f64, f64)>> = runs
        .iter()
        .map(|r| {
            r.series
                .iter()
                .filter(|p| p.d.is_finite())
                .map(|p| (p.t, p.d * 100.0))
                .collect()
        })
        .collect();
    let es: Vec<Series<'_>> = runs
        .iter()
        .zip(&errs)
        .map(|(r, p)| Series {
            label: crate::sprayer::law_name(r.law).into(),
            points: p,
        })
        .collect();
    panel(
        &mut body,
        (0.0, 450.0, 900.0, 300.0),
        "tracking error d to the current segment (eq 15-16, signed)",
        "t / s",
        "d / cm",
        &es,
        false,
    );
    document(900.0, 760.0, &body)
}
