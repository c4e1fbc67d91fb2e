//! Decode throughput of the wire codecs the bridges run, on frames produced by the
//! crate's own encoders/emulators (so checksums and layouts are the real ones):
//! NMEA GGA, Unicore/NovAtel `#HEADINGA`, UBX NAV-PVT (frame through the streaming
//! decoder, and payload alone), the GNSS streaming decoder over a full mixed epoch,
//! a Modbus RTU FC03 reply of a VFD status poll (CRC-16 checked) and a Modbus
//! exception reply, and an slcan frame line through the byte-wise slcan decoder.
//!
//! Every input is decoded once in setup and checked, so a bench cannot silently
//! measure an error path. Throughput is reported in bytes of wire data.
use std::hint::black_box;
use std::time::Duration;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use fieldctl_codecs::can::{CanFrame, CanId};
use fieldctl_codecs::gnss::ubx::NavPvt;
use fieldctl_codecs::gnss::unicore::{self, HeadingLog};
use fieldctl_codecs::gnss::{Talker, nmea};
use fieldctl_codecs::modbus::{self, ModbusError, Request};
use fieldctl_codecs::slcan;
use fieldctl_emulators::gnss::{EmulatorConfig, GnssTime, RtkEmulator, Truth};
use io_bridge::gnss::epoch::kinds;
use io_bridge::gnss::stream::{Decoder, Message, UbxMessage};

const TRUTH: Truth = Truth {
    lat_deg: 34.261_234_567,
    lon_deg: 108.071_234_567,
    height_m: 412.345,
    heading_deg: 93.25,
    pitch_deg: -0.8,
    vel_n_mps: 0.01,
    vel_e_mps: 0.42,
    vel_d_mps: 0.0,
};

const TIME: GnssTime = GnssTime {
    gps_week: 2350,
    gps_tow_ms: 302_400_200,
    leap_seconds: 18,
};

/// One epoch of the emulated receiver with the given outputs.
fn epoch(outputs: u16, heading_log: HeadingLog) -> Vec<u8> {
    let mut emu = RtkEmulator::new(EmulatorConfig {
        outputs,
        talker: Talker::Gn,
        heading_log,
        ..EmulatorConfig::default()
    });
    let mut buf = [0u8; 4096];
    let n = emu.epoch(&TRUTH, TIME, &mut buf).expect("emulator epoch");
    buf[..n].to_vec()
}

/// An ASCII frame without its CR LF terminator (what the line parsers take).
fn line(frame: &[u8]) -> Vec<u8> {
    let end = frame
        .iter()
        .position(|&b| b == b'\r' || b == b'\n')
        .unwrap_or(frame.len());
    frame[..end].to_vec()
}

fn short(c: &mut Criterion) -> criterion::BenchmarkGroup<'_, criterion::measurement::WallTime> {
    let mut g = c.benchmark_group("codec");
    g.warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_secs(1))
        .sample_size(30);
    g
}

fn gnss(c: &mut Criterion) {
    let gga = line(&epoch(kinds::GGA, HeadingLog::UniHeading));
    assert!(matches!(
        nmea::parse_sentence(&gga),
        Ok(nmea::Sentence::Gga(_))
    ));
    let headinga = line(&epoch(kinds::HEADING_LOG, HeadingLog::Heading));
    assert!(headinga.starts_with(b"#HEADINGA,"), "{headinga:?}");
    assert!(unicore::parse_log(&headinga).is_ok());
    let pvt_frame = epoch(kinds::NAV_PVT, HeadingLog::UniHeading);
    let pvt_payload = pvt_frame[6..pvt_frame.len() - 2].to_vec();
    assert!(NavPvt::decode(&pvt_payload).is_ok());
    let mixed = epoch(
        kinds::GGA
            | kinds::RMC
            | kinds::HDT
            | kinds::GST
            | kinds::HEADING_LOG
            | kinds::NAV_PVT
            | kinds::RELPOSNED,
        HeadingLog::Heading,
    );
    let mut d = Decoder::new();
    let frames = d.feed(&mixed).filter(|m| m.is_ok()).count();
    assert_eq!(frames, 7, "mixed epoch decodes to 7 frames");

    let mut g = short(c);
    g.throughput(Throughput::Bytes(gga.len() as u64));
    g.bench_function("nmea_gga", |b| {
        b.iter(|| nmea::parse_sentence(black_box(&gga)))
    });
    g.throughput(Throughput::Bytes(headinga.len() as u64));
    g.bench_function("unicore_headinga", |b| {
        b.iter(|| unicore::parse_log(black_box(&headinga)))
    });
    g.throughput(Throughput::Bytes(pvt_payload.len() as u64));
    g.bench_function("ubx_nav_pvt_payload", |b| {
        b.iter(|| NavPvt::decode(black_box(&pvt_payload)))
    });
    g.throughput(Throughput::Bytes(pvt_frame.len() as u64));
    let mut dec = Decoder::new();
    g.bench_function("ubx_nav_pvt_frame_stream", |b| {
        b.iter(|| {
            let mut got = None;
            for m in dec.feed(black_box(&pvt_frame)) {
                if let Ok(Message::Ubx(UbxMessage::NavPvt(p))) = m {
                    got = Some(p);
                }
            }
            got
        })
    });
    g.throughput(Throughput::Bytes(mixed.len() as u64));
    let mut dec = Decoder::new();
    g.bench_function("stream_mixed_epoch", |b| {
        b.iter(|| dec.feed(black_box(&mixed)).count())
    });
    g.finish();
}

/// An RTU reply frame: `body` followed by its CRC-16 (low byte first).
fn rtu(body: &[u8]) -> Vec<u8> {
    let mut f = body.to_vec();
    f.extend_from_slice(&modbus::crc16(body).to_le_bytes());
    f
}

fn fieldbus(c: &mut Criterion) {
    // A VFD status poll: FC03, 4 registers (status word, output frequency 0.01 Hz,
    // current 0.1 A, fault code) from slave 3.
    let req = Request::ReadHolding {
        slave: 3,
        start: 0x3000,
        count: 4,
    };
    let reply = rtu(&[3, 0x03, 8, 0x00, 0x03, 0x0F, 0xA0, 0x00, 0x2A, 0x00, 0x00]);
    assert_eq!(
        modbus::decode_response(&req, &reply).map(|r| r.registers().to_vec()),
        Ok(vec![0x0003, 0x0FA0, 0x002A, 0x0000])
    );
    // Exception reply: illegal data address.
    let exception = rtu(&[3, 0x83, 0x02]);
    assert!(matches!(
        modbus::decode_response(&req, &exception),
        Err(ModbusError::Exception { .. })
    ));
    // slcan: a CiA 402 TPDO1 (0x183) with statusword + position actual value.
    let frame = CanFrame::data_frame(
        CanId::standard(0x183).expect("11-bit id"),
        &[0x37, 0x06, 0x10, 0x27, 0x00, 0x00, 0x00, 0x00],
    )
    .expect("8 data bytes");
    let mut line = [0u8; slcan::MAX_LINE];
    let n = slcan::encode_frame(&frame, &mut line);
    let line = line[..n].to_vec();
    let decode_line = |dec: &mut slcan::Decoder, bytes: &[u8]| {
        let mut got = None;
        for &b in bytes {
            if let Some(ev) = dec.push(b) {
                got = Some(ev);
            }
        }
        got
    };
    assert_eq!(
        decode_line(&mut slcan::Decoder::new(), &line),
        Some(Ok(slcan::Event::Frame(frame)))
    );

    let mut g = short(c);
    g.throughput(Throughput::Bytes(reply.len() as u64));
    g.bench_function("modbus_rtu_fc03_reply", |b| {
        b.iter(|| modbus::decode_response(black_box(&req), black_box(&reply)))
    });
    g.throughput(Throughput::Bytes(exception.len() as u64));
    g.bench_function("modbus_rtu_exception_reply", |b| {
        b.iter(|| modbus::decode_response(black_box(&req), black_box(&exception)))
    });
    g.throughput(Throughput::Bytes(line.len() as u64));
    let mut dec = slcan::Decoder::new();
    g.bench_function("slcan_frame", |b| {
        b.iter(|| decode_line(&mut dec, black_box(&line)))
    });
    g.finish();
}

criterion_group!(benches, gnss, fieldbus);
criterion_main!(benches);
