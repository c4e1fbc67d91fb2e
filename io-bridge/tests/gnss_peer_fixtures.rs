//! Frames written by an independent implementation (pyubx2 1.4.0; the files and how
//! they were made: `scripts/gen-peer-fixtures.py`) through our decoder and epoch
//! merger, sans-IO. u-blox matches the messages of one navigation epoch by iTOW, so a
//! NAV-PVT whose UTC fields stand still (or are absent) must still give one epoch per
//! iTOW, each with its RELPOSNED heading.

use io_bridge::gnss::epoch::{EpochMerger, MergeConfig, kinds};
use io_bridge::gnss::stream::Decoder;

const MS: u64 = 1_000_000;

/// (epochs, keys in UTC ms of day, late messages) of a fixture fed at 10 Hz.
fn merge(file: &str) -> (Vec<io_bridge::gnss::epoch::Epoch>, u64) {
    let bytes = std::fs::read(format!(
        "{}/tests/fixtures/{file}",
        env!("CARGO_MANIFEST_DIR")
    ))
    .unwrap();
    let mut d = Decoder::new();
    let mut m = EpochMerger::new(MergeConfig {
        expected: kinds::NAV_PVT | kinds::RELPOSNED,
        ..MergeConfig::default()
    });
    let mut out = Vec::new();
    // each message arrives 1 ms after the one before; epochs 100 ms apart
    for (k, msg) in d.feed(&bytes).enumerate() {
        let msg = msg.unwrap_or_else(|e| panic!("{file}: message {k}: {e:?}"));
        let rx = (k as u64 / 2) * 100 * MS + (k as u64 % 2) * MS;
        out.extend(m.push(&msg, rx).into_iter().flatten());
    }
    (out, m.stats().late_messages)
}

fn check(file: &str) {
    let (epochs, late) = merge(file);
    assert_eq!(late, 0, "{file}");
    assert_eq!(epochs.len(), 20, "{file}: one epoch per iTOW");
    let keys: Vec<u32> = epochs.iter().map(|e| e.utc_ms_of_day.unwrap()).collect();
    assert!(
        keys.windows(2).all(|w| w[1] - w[0] == 100),
        "{file}: {keys:?}"
    );
    // iTOW 129 618 000 ms = Tuesday 12:00:18 GPS = 12:00:00 UTC (18 leap seconds)
    assert_eq!(keys[0], 12 * 3_600_000, "{file}");
    for e in &epochs {
        assert!(e.complete, "{file}: {e:?}");
        let p = e.position.unwrap();
        assert!((p.lat_deg - 34.2611).abs() < 1e-7 && (p.lon_deg - 108.9422).abs() < 1e-7);
        assert!(
            (e.heading.unwrap().heading_deg - 90.0).abs() < 1e-5,
            "{file}: {e:?}"
        );
    }
}

#[test]
fn pyubx2_stream_with_frozen_utc_gives_one_epoch_per_itow() {
    check("pyubx2-pvt-frozen-utc.ubx");
}

#[test]
fn pyubx2_stream_without_utc_gives_one_epoch_per_itow() {
    check("pyubx2-pvt-no-utc.ubx");
}
