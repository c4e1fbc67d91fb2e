use super::*;
use crate::writer::{ChannelSpec, SegmentWriter, WriterConfig};
use fieldctl_ipc::msg::Heartbeat;
use fieldctl_ipc::wire::Wire;

fn recording(dir: &Path, n: u64) {
    let cfg = WriterConfig {
        dir: dir.to_owned(),
        instance: "m1".into(),
        segment_max_bytes: 1_000_000,
        segment_max_ns: 3_600_000_000_000,
        total_cap_bytes: 10_000_000,
        compress: true,
        chunk_bytes: 4_000,
        meta: BTreeMap::new(),
        attachments: vec![("kernel.toml".into(), b"x = 1\n".to_vec())],
    };
    let mut w = SegmentWriter::create(cfg, 1_000).unwrap();
    let ch = w.add_channel(ChannelSpec {
        rel: "hb/kernel/main".into(),
        service: "fieldctl/m1/hb/kernel/main".into(),
        type_name: Heartbeat::type_name().into(),
        size: size_of::<Heartbeat>(),
        json: crate::json::codec(Heartbeat::type_name()),
    });
    for i in 1..=n {
        let h = Heartbeat {
            seq: i,
            ..Default::default()
        };
        w.write(ch, i, 1_000 + i, 1_000 + i, h.as_bytes()).unwrap();
    }
    w.close().unwrap();
}

fn only_file(dir: &Path) -> PathBuf {
    crate::writer::list_segments(dir).unwrap().remove(0).0
}

#[test]
fn a_closed_recording_reads_back_raw_messages_metadata_and_attachments() {
    let d = tempfile::tempdir().unwrap();
    recording(d.path(), 500);
    let rec = Recording::open(d.path()).unwrap();
    let mut seqs = Vec::new();
    let sum = rec
        .for_each_raw(ReadMode::Strict, |m| {
            assert_eq!(m.rel, "hb/kernel/main");
            assert_eq!(m.service, "fieldctl/m1/hb/kernel/main");
            assert_eq!(m.type_name, "fieldctl.Heartbeat.v2");
            seqs.push(Heartbeat::from_bytes(m.data).unwrap().seq);
        })
        .unwrap();
    assert_eq!(seqs, (1..=500).collect::<Vec<u64>>());
    assert_eq!(sum.raw_messages, 500);
    assert!(sum.truncated.is_empty());
    let meta = rec.metadata(ReadMode::Strict).unwrap();
    assert!(
        meta.iter()
            .any(|m| m.1 == "fieldctl" && m.2["instance"] == "m1")
    );
    let att = rec.attachments(ReadMode::Strict).unwrap();
    assert_eq!(att, vec![("kernel.toml".to_string(), b"x = 1\n".to_vec())]);
    // one file opens the same
    assert_eq!(
        Recording::open(&only_file(d.path()))
            .unwrap()
            .segments
            .len(),
        1
    );
}

#[test]
fn a_truncated_file_is_refused_with_a_clear_error() {
    let d = tempfile::tempdir().unwrap();
    recording(d.path(), 2000);
    let p = only_file(d.path());
    let buf = std::fs::read(&p).unwrap();
    for cut in [buf.len() - 1, buf.len() / 2, 20, 9] {
        std::fs::write(&p, &buf[..cut]).unwrap();
        let rec = Recording::open(&p).unwrap();
        let e = rec.for_each_raw(ReadMode::Strict, |_| {}).unwrap_err();
        assert!(matches!(e, ReadError::Truncated { .. }), "cut {cut}: {e}");
        assert!(e.to_string().contains("truncated"), "{e}");
        // lenient: whatever precedes the cut, never a panic, never an error
        let mut n = 0;
        let sum = rec.for_each_raw(ReadMode::Lenient, |_| n += 1).unwrap();
        assert_eq!(sum.truncated.len(), 1);
        assert!(n <= 2000);
        if cut <= buf.len() / 2 {
            assert!(n < 2000, "cut {cut}: {n}");
        }
        assert!(rec.metadata(ReadMode::Lenient).is_ok());
    }
}

#[test]
fn garbage_and_wrong_magic_are_not_mcap() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("rec-m1-20261218T000000Z-0000.mcap");
    for bytes in [
        &b""[..],
        b"hello world, not a recording",
        b"\x89MCAX0\r\n and more bytes",
    ] {
        std::fs::write(&p, bytes).unwrap();
        let e = Recording::open(d.path())
            .unwrap()
            .for_each_raw(ReadMode::Lenient, |_| {})
            .unwrap_err();
        assert!(matches!(e, ReadError::NotMcap { .. }), "{e}");
        assert!(e.to_string().contains("not an MCAP file"), "{e}");
    }
    let empty = tempfile::tempdir().unwrap();
    let e = Recording::open(empty.path()).unwrap_err();
    assert!(matches!(e, ReadError::Empty { .. }), "{e}");
    let e = Recording::open(&d.path().join("missing")).unwrap_err();
    assert!(matches!(e, ReadError::Io { .. }), "{e}");
}

#[test]
fn corrupt_bytes_inside_a_file_are_an_error_not_a_panic() {
    let d = tempfile::tempdir().unwrap();
    recording(d.path(), 2000);
    let p = only_file(d.path());
    let good = std::fs::read(&p).unwrap();
    let mut errors = 0;
    // flip bytes all over the file (magic kept): every outcome is Ok or an Err
    for i in (8..good.len() - 8).step_by(good.len() / 97 + 1) {
        let mut b = good.clone();
        b[i] ^= 0xff;
        b[i + 1] ^= 0x5a;
        std::fs::write(&p, &b).unwrap();
        let rec = Recording::open(&p).unwrap();
        if rec.for_each_raw(ReadMode::Strict, |_| {}).is_err() {
            errors += 1;
        }
        let _ = rec.metadata(ReadMode::Strict);
    }
    assert!(errors > 0, "some damage is detected");
}
