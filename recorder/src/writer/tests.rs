use super::*;
use fieldctl_ipc::msg::RtkSample;
use fieldctl_ipc::wire::Wire;

const T0: u64 = 1_797_586_205_000_000_000;

fn cfg(dir: &Path, seg: u64, cap: u64, seg_s: u64) -> WriterConfig {
    let mut meta = BTreeMap::new();
    meta.insert("kernel.time_scale".into(), "5".into());
    WriterConfig {
        dir: dir.to_owned(),
        instance: "m1".into(),
        segment_max_bytes: seg,
        segment_max_ns: seg_s * 1_000_000_000,
        total_cap_bytes: cap,
        compress: false,
        chunk_bytes: 16_000,
        meta,
        attachments: vec![("kernel.toml".into(), b"period_ms = 10\n".to_vec())],
    }
}

fn rtk_channel(w: &mut SegmentWriter) -> ChannelId {
    w.add_channel(ChannelSpec {
        rel: "rtk/tower0".into(),
        service: "fieldctl/m1/rtk/tower0".into(),
        type_name: RtkSample::type_name().into(),
        size: 88,
        json: crate::json::codec(RtkSample::type_name()),
    })
}

fn write_n(w: &mut SegmentWriter, ch: ChannelId, from: u64, n: u64, step_ns: u64) {
    for i in from..from + n {
        let s = RtkSample {
            seq: i,
            lat_deg: i as f64,
            ..Default::default()
        };
        w.write(ch, i, T0 + i * step_ns, T0 + i * step_ns, s.as_bytes())
            .unwrap();
    }
}

/// (raw seqs, json count) of one file, read with the mcap crate's own reader.
fn read(p: &Path) -> (Vec<u32>, usize) {
    let buf = std::fs::read(p).unwrap();
    let mut raw = Vec::new();
    let mut json = 0;
    for m in mcap::MessageStream::new(&buf).unwrap() {
        let m = m.unwrap();
        if m.channel.topic == "/raw/rtk/tower0" {
            assert_eq!(m.channel.message_encoding, "fieldctl-raw");
            assert_eq!(m.channel.metadata["service"], "fieldctl/m1/rtk/tower0");
            let s = RtkSample::from_bytes(&m.data).unwrap();
            assert_eq!(s.seq, u64::from(m.sequence));
            raw.push(m.sequence);
        } else if m.channel.topic == "/rtk/tower0" {
            let v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
            assert_eq!(v["seq"], u64::from(m.sequence));
            assert_eq!(m.channel.schema.as_ref().unwrap().encoding, "jsonschema");
            json += 1;
        }
    }
    (raw, json)
}

#[test]
fn segments_rotate_by_size_and_each_is_a_complete_file() {
    let d = tempfile::tempdir().unwrap();
    let mut w = SegmentWriter::create(cfg(d.path(), 60_000, 10_000_000, 3600), T0).unwrap();
    let ch = rtk_channel(&mut w);
    write_n(&mut w, ch, 1, 2000, 1_000_000);
    w.close().unwrap();
    let files = list_segments(d.path()).unwrap();
    assert!(files.len() >= 3, "{files:?}");
    assert_eq!(files.len(), w.files().len());
    let mut all = Vec::new();
    for (p, size) in &files {
        // at most one chunk beyond the limit (it is checked between messages)
        assert!(
            *size < 60_000 + 2 * 16_000 + 8_000,
            "{} is {size} bytes",
            p.display()
        );
        let (raw, json) = read(p);
        assert_eq!(raw.len(), json, "every raw message has its JSON twin");
        let buf = std::fs::read(p).unwrap();
        let summary = mcap::Summary::read(&buf).unwrap().expect("summary written");
        assert_eq!(summary.attachment_indexes.len(), 1);
        let meta: Vec<_> = summary
            .metadata_indexes
            .iter()
            .map(|i| mcap::read::metadata(&buf, i).unwrap())
            .collect();
        let m = meta.iter().find(|m| m.name == "fieldctl").unwrap();
        assert_eq!(m.metadata["instance"], "m1");
        assert_eq!(m.metadata["kernel.time_scale"], "5");
        assert!(meta.iter().any(|m| m.name == "fieldctl.stats"));
        all.extend(raw);
    }
    assert_eq!(
        all,
        (1..=2000).collect::<Vec<u32>>(),
        "nothing lost or repeated across rotations"
    );
    assert_eq!(w.messages(), 2000);
}

#[test]
fn segments_rotate_by_time() {
    let d = tempfile::tempdir().unwrap();
    let mut w = SegmentWriter::create(cfg(d.path(), 10_000_000, 100_000_000, 10), T0).unwrap();
    let ch = rtk_channel(&mut w);
    // 35 s of data at 10 Hz: segments of 10 s
    write_n(&mut w, ch, 1, 350, 100_000_000);
    w.close().unwrap();
    let files = list_segments(d.path()).unwrap();
    assert_eq!(files.len(), 4, "{files:?}");
    assert_eq!(read(&files[1].0).0.len(), 100);
}

#[test]
fn the_cap_deletes_the_oldest_segments_and_keeps_the_newest_data() {
    let d = tempfile::tempdir().unwrap();
    let cap = 200_000;
    let mut w = SegmentWriter::create(cfg(d.path(), 50_000, cap, 3600), T0).unwrap();
    let ch = rtk_channel(&mut w);
    write_n(&mut w, ch, 1, 5000, 1_000_000);
    w.close().unwrap();
    let files = list_segments(d.path()).unwrap();
    let total: u64 = files.iter().map(|f| f.1).sum();
    assert!(total <= cap + 50_000, "total {total} over the cap");
    assert!(w.segments_deleted() > 0);
    assert_eq!(
        files.len() as u32 + w.segments_deleted(),
        w.segment_index() + 1
    );
    let last = read(&files.last().unwrap().0).0;
    assert_eq!(*last.last().unwrap(), 5000, "the newest sample is kept");
    let first = read(&files[0].0).0;
    assert!(first[0] > 1, "the oldest are gone");
    assert!(
        w.bytes_written() > total,
        "bytes written count the deleted segments too"
    );
}

#[test]
fn a_killed_writer_leaves_a_file_readable_up_to_the_last_flush() {
    let d = tempfile::tempdir().unwrap();
    let mut w = SegmentWriter::create(cfg(d.path(), 10_000_000, 100_000_000, 3600), T0).unwrap();
    let ch = rtk_channel(&mut w);
    write_n(&mut w, ch, 1, 300, 1_000_000);
    w.flush().unwrap();
    write_n(&mut w, ch, 301, 5, 1_000_000); // in the open chunk: lost by the kill
    std::mem::forget(w); // no close, no drop: as SIGKILL
    let files = list_segments(d.path()).unwrap();
    let rec = crate::reader::Recording::open(d.path()).unwrap();
    let e = rec
        .for_each_raw(crate::reader::ReadMode::Strict, |_| {})
        .unwrap_err();
    assert!(
        matches!(e, crate::reader::ReadError::Truncated { messages: 600, .. }),
        "{e}"
    );
    let mut seqs = Vec::new();
    let sum = rec
        .for_each_raw(crate::reader::ReadMode::Lenient, |m| seqs.push(m.sequence))
        .unwrap();
    assert_eq!(seqs, (1..=300).collect::<Vec<u32>>());
    assert_eq!(sum.truncated.len(), 1);
    assert_eq!(files.len(), 1);
}

#[test]
fn stats_are_written_as_a_channel_and_counted_per_channel() {
    let d = tempfile::tempdir().unwrap();
    let mut w = SegmentWriter::create(cfg(d.path(), 10_000_000, 100_000_000, 3600), T0).unwrap();
    let ch = rtk_channel(&mut w);
    write_n(&mut w, ch, 1, 10, 1_000_000);
    w.add_dropped(ch, 3);
    w.write_stats(T0 + 20_000_000).unwrap();
    assert_eq!(
        w.counts(ch),
        ChannelCounts {
            messages: 10,
            dropped: 3
        }
    );
    w.close().unwrap();
    let p = &list_segments(d.path()).unwrap()[0].0;
    let buf = std::fs::read(p).unwrap();
    let stats: Vec<serde_json::Value> = mcap::MessageStream::new(&buf)
        .unwrap()
        .map(Result::unwrap)
        .filter(|m| m.channel.topic == "/recorder/stats")
        .map(|m| serde_json::from_slice(&m.data).unwrap())
        .collect();
    assert_eq!(stats.len(), 1);
    assert_eq!(stats[0]["channels"]["rtk/tower0"]["dropped"], 3);
    let summary = mcap::Summary::read(&buf).unwrap().unwrap();
    let m = summary
        .metadata_indexes
        .iter()
        .map(|i| mcap::read::metadata(&buf, i).unwrap())
        .find(|m| m.name == "fieldctl.stats")
        .unwrap();
    assert_eq!(m.metadata["rtk/tower0.dropped"], "3");
    assert_eq!(m.metadata["rtk/tower0.messages"], "10");
}
