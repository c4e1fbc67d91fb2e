//! Property tests of the GNSS codecs: encode→decode round trips, arbitrary bytes
//! never panic and never grow memory, any split of a valid stream yields the
//! same frames.

use fieldctl_emulators::gnss::{
    Dropout, EmulatorConfig, GnssTime, MAX_EPOCH_BYTES, RtkEmulator, Truth,
};
use io_bridge::gnss::nmea::{self, Gga, Hdt, Hpr, NmeaStyle, Sentence};
use io_bridge::gnss::stream::{Decoder, Message, UbxMessage};
use io_bridge::gnss::ubx::{self, NavPvt, RelPosNed};
use io_bridge::gnss::unicore::{self, AttitudeLog, HeadingLog, Log, PosType, SolStatus};
use io_bridge::gnss::{DecodeError, FixQuality, Talker, UtcTime};
use proptest::prelude::*;

fn quality() -> impl Strategy<Value = FixQuality> {
    (0u8..=8).prop_map(|c| FixQuality::from_code(c).unwrap())
}

fn opt<T: std::fmt::Debug + Clone>(
    s: impl Strategy<Value = T>,
) -> impl Strategy<Value = Option<T>> {
    prop::option::of(s)
}

fn talker() -> impl Strategy<Value = Talker> {
    prop_oneof![
        Just(Talker::Gp),
        Just(Talker::Gn),
        Just(Talker::Gl),
        Just(Talker::Ga),
        Just(Talker::Gb)
    ]
}

fn gga() -> impl Strategy<Value = Gga> {
    (
        talker(),
        opt(0u32..86_400_000),
        opt(-90.0f64..90.0),
        opt(-180.0f64..180.0),
        opt(quality()),
        opt(0u8..99),
        opt(0.0f64..50.0),
        opt(-400.0f64..9000.0),
        opt(-100.0f64..100.0),
        opt(0.0f64..999.0),
        opt(0u16..1024),
    )
        .prop_map(
            |(talker, t, lat, lon, q, ns, hdop, alt, sep, age, stn)| Gga {
                talker,
                time: t.and_then(|ms| UtcTime::from_seconds_of_day(f64::from(ms) / 1000.0)),
                lat_deg: lat,
                lon_deg: lon,
                quality: q,
                num_sats: ns,
                hdop,
                alt_msl_m: alt,
                geoid_sep_m: sep,
                diff_age_s: age,
                diff_station: stn,
            },
        )
}

fn close(a: Option<f64>, b: Option<f64>, tol: f64) -> bool {
    match (a, b) {
        (None, None) => true,
        (Some(x), Some(y)) => (x - y).abs() <= tol,
        _ => false,
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    #[test]
    fn gga_round_trip(g in gga(), dec in 4u8..10) {
        let mut buf = [0u8; 256];
        let n = nmea::encode_gga(&g, NmeaStyle { minute_decimals: dec, time_decimals: 3 }, &mut buf).unwrap();
        let Sentence::Gga(d) = nmea::parse_sentence(&buf[..n - 2]).unwrap() else { panic!() };
        // Minutes with `dec` decimals: 1e-dec minute = 1e-dec/60 degree.
        let tol = 10f64.powi(-i32::from(dec)) / 60.0 * 0.51 + 1e-12;
        prop_assert!(close(d.lat_deg, g.lat_deg, tol), "{:?} vs {:?}", d.lat_deg, g.lat_deg);
        prop_assert!(close(d.lon_deg, g.lon_deg, tol));
        prop_assert_eq!(d.quality, g.quality);
        prop_assert_eq!(d.num_sats, g.num_sats);
        prop_assert_eq!(d.diff_station, g.diff_station);
        prop_assert_eq!(d.talker, g.talker);
        prop_assert!(close(d.hdop, g.hdop, 0.005 + 1e-9));
        prop_assert!(close(d.alt_msl_m, g.alt_msl_m, 0.00005 + 1e-9));
        prop_assert_eq!(d.time.map(|t| t.millis_of_day()), g.time.map(|t| t.millis_of_day()));
    }

    #[test]
    fn hdt_hpr_round_trip(h in opt(0.0f64..360.0), p in opt(-90.0f64..90.0), q in opt(quality()), tra in any::<bool>()) {
        let mut buf = [0u8; 128];
        let n = nmea::encode_hdt(&Hdt { talker: Talker::Gn, heading_deg: h }, &mut buf).unwrap();
        let Sentence::Hdt(d) = nmea::parse_sentence(&buf[..n - 2]).unwrap() else { panic!() };
        prop_assert!(close(d.heading_deg, h, 0.00005 + 1e-9));
        let hpr = Hpr {
            talker: Talker::Gn,
            sentence: if tra { nmea::AttitudeSentence::Tra } else { nmea::AttitudeSentence::Hpr },
            time: UtcTime::from_seconds_of_day(1234.5),
            heading_deg: h,
            pitch_deg: p,
            roll_deg: Some(0.0),
            quality: q,
            num_sats: Some(12),
            diff_age_s: None,
            station: Some(7),
        };
        let n = nmea::encode_hpr(&hpr, NmeaStyle::default(), &mut buf).unwrap();
        let Sentence::Hpr(d) = nmea::parse_sentence(&buf[..n - 2]).unwrap() else { panic!() };
        prop_assert_eq!(d.sentence, hpr.sentence);
        prop_assert!(close(d.pitch_deg, p, 0.00005 + 1e-9));
        prop_assert_eq!(d.quality, q);
    }

    #[test]
    fn unicore_round_trip(h in 0.0f64..360.0, p in -90.0f64..90.0, tow in 0u32..604_800_000, uni in any::<bool>(), fixed in any::<bool>()) {
        let a = AttitudeLog {
            log: if uni { HeadingLog::UniHeading } else { HeadingLog::Heading },
            gps_week: Some(2300),
            gps_tow_ms: Some(tow),
            leap_seconds: uni.then_some(18),
            sol_status: SolStatus::Computed,
            pos_type: if fixed { PosType::Fixed } else { PosType::Float },
            baseline_m: 2.5,
            heading_deg: (h * 1e4).round() / 1e4,
            pitch_deg: (p * 1e4).round() / 1e4,
            heading_sd_deg: 0.1,
            pitch_sd_deg: 0.2,
            station_id: *b"12\0\0",
            svs_tracked: Some(20),
            svs_used: Some(18),
        };
        let mut buf = [0u8; 300];
        let n = unicore::encode_attitude(&a, &mut buf).unwrap();
        let Log::Attitude(d) = unicore::parse_log(&buf[..n - 2]).unwrap() else { panic!() };
        prop_assert_eq!(d, a);
    }

    #[test]
    fn ubx_round_trip(lat in -900_000_000i32..900_000_000, lon in -1_800_000_000i32..1_800_000_000,
                      itow in 0u32..604_800_000, vn in any::<i32>(), head in 0i32..36_000_000,
                      hp in -99i8..=99, flags in any::<u32>()) {
        let p = NavPvt { itow_ms: itow, lat_1e7_deg: lat, lon_1e7_deg: lon, vel_n_mm_s: vn, fix_type: 3, ..NavPvt::default() };
        let mut frame = [0u8; 100];
        let n = ubx::encode_frame(1, 7, &p.encode_payload(), &mut frame).unwrap();
        let ev: Vec<_> = Decoder::new().feed(&frame[..n]).collect();
        prop_assert_eq!(ev, vec![Ok(Message::Ubx(UbxMessage::NavPvt(p)))]);
        let r = RelPosNed { version: 1, itow_ms: itow, rel_pos_heading_1e5_deg: head, rel_pos_hp_length_0_1mm: hp, flags, ..RelPosNed::default() };
        let (payload, len) = r.encode_payload();
        let n = ubx::encode_frame(1, 0x3C, &payload[..len], &mut frame).unwrap();
        let ev: Vec<_> = Decoder::new().feed(&frame[..n]).collect();
        prop_assert_eq!(ev, vec![Ok(Message::Ubx(UbxMessage::RelPosNed(r)))]);
    }

    /// Arbitrary bytes: no panic, and the decoder's size is fixed (it owns no heap).
    #[test]
    fn arbitrary_bytes_never_panic(chunks in prop::collection::vec(prop::collection::vec(any::<u8>(), 0..300), 0..20)) {
        let mut d = Decoder::new();
        let before = std::mem::size_of_val(&d);
        let mut events = 0usize;
        let mut total = 0usize;
        for c in &chunks {
            total += c.len();
            for _ in d.feed(c) { events += 1; }
        }
        // At most one event per byte plus the replays' re-scan of their bytes.
        prop_assert!(events <= 2 * total + 1);
        prop_assert_eq!(std::mem::size_of_val(&d), before);
        let s = d.stats();
        prop_assert!(s.garbage_bytes as usize <= 2 * total);
    }

    /// Biased noise that looks like frames (sync bytes, `$`, `#`, `*`, digits).
    #[test]
    fn frame_like_noise_never_panics(bytes in prop::collection::vec(prop_oneof![
        Just(b'$'), Just(b'#'), Just(0xB5u8), Just(0x62u8), Just(b'*'), Just(b','), Just(b';'),
        Just(b'\r'), Just(b'\n'), Just(0x01u8), Just(0x07u8), Just(0x3Cu8), Just(0x5Cu8), Just(0x00u8),
        (b'0'..=b'9'), (b'A'..=b'Z'), any::<u8>()], 0..3000)) {
        let mut d = Decoder::new();
        for e in d.feed(&bytes) {
            if let Err(DecodeError::Garbage { bytes: n }) = e { prop_assert!(n > 0); }
        }
    }

    /// Any split of a valid stream (with noise between frames) yields the same events.
    #[test]
    fn any_split_same_frames(cuts in prop::collection::vec(0usize..4000, 0..30), outputs in 1u16..0x200, noise in prop::collection::vec(any::<u8>(), 0..16)) {
        let mut emu = RtkEmulator::new(EmulatorConfig { outputs, ..EmulatorConfig::default() });
        let truth = Truth { lat_deg: 52.1, lon_deg: 4.3, height_m: 30.0, heading_deg: 271.25, pitch_deg: -0.5, vel_n_mps: 0.02, vel_e_mps: -0.01, vel_d_mps: 0.0 };
        let t0 = GnssTime { gps_week: 2400, gps_tow_ms: 1000, leap_seconds: 18 };
        let mut stream = Vec::new();
        let mut buf = [0u8; MAX_EPOCH_BYTES];
        for i in 0..3 {
            let n = emu.epoch(&truth, t0.plus_ms(i * 100), &mut buf).unwrap();
            stream.extend_from_slice(&buf[..n]);
            stream.extend_from_slice(&noise);
        }
        emu.set_dropout(Dropout::Heading);
        let n = emu.epoch(&truth, t0.plus_ms(300), &mut buf).unwrap();
        stream.extend_from_slice(&buf[..n]);
        let whole: Vec<_> = Decoder::new().feed(&stream).collect();
        let mut cuts: Vec<usize> = cuts.into_iter().map(|c| c % (stream.len() + 1)).collect();
        cuts.sort_unstable();
        let mut d = Decoder::new();
        let mut split = Vec::new();
        let mut last = 0;
        for c in cuts.into_iter().chain(std::iter::once(stream.len())) {
            split.extend(d.feed(&stream[last..c]));
            last = c;
        }
        prop_assert_eq!(&whole, &split);
        // Without noise every frame must decode.
        if noise.is_empty() {
            prop_assert!(whole.iter().all(Result::is_ok), "{:?}", whole);
        }
    }
}
