//! Property tests of the field-bus codecs (run in CI with `cargo test`): Modbus RTU
//! master/slave, slcan, the CiA 402 frame map, the WT901C485 and VFD scalings.
//! Encode -> decode round trips; arbitrary bytes never panic; any split of a valid
//! reply gives the same result.

use fieldctl_codecs::can::{CanFrame, CanId};
use fieldctl_codecs::canopen::{Feedback, FrameMap, NodeCommand};
use fieldctl_codecs::drives::{DriveMap, DriveModel};
use fieldctl_codecs::modbus::{
    self, ExceptionCode, Link, MAX_FRAME, MAX_WRITE, Master, RegisterBank, Request, Response,
    RtuTiming, SlaveCodec, SlaveRequest,
};
use fieldctl_codecs::slcan::{self, Decoder, Event};
use fieldctl_codecs::wt901;
use proptest::prelude::*;

/// A bank where register `a` holds `a ^ 0x5A5A` and writes are recorded.
struct Bank {
    written: Vec<(u16, u16)>,
}

impl RegisterBank for Bank {
    fn read(&mut self, addr: u16) -> Result<u16, ExceptionCode> {
        if addr >= 0xFF00 {
            return Err(ExceptionCode::ILLEGAL_DATA_ADDRESS);
        }
        Ok(addr ^ 0x5A5A)
    }
    fn write(&mut self, addr: u16, value: u16) -> Result<(), ExceptionCode> {
        if addr >= 0xFF00 {
            return Err(ExceptionCode::ILLEGAL_DATA_ADDRESS);
        }
        self.written.push((addr, value));
        Ok(())
    }
}

fn request() -> impl Strategy<Value = Request> {
    let slave = 1u8..=247;
    prop_oneof![
        (slave.clone(), 0u16..0xFE00, 1u16..=125).prop_map(|(slave, start, count)| {
            Request::ReadHolding {
                slave,
                start,
                count,
            }
        }),
        (slave.clone(), any::<u16>(), any::<u16>())
            .prop_map(|(slave, addr, value)| Request::WriteSingle { slave, addr, value }),
        (
            slave,
            0u16..0xFE00,
            prop::collection::vec(any::<u16>(), 1..=MAX_WRITE)
        )
            .prop_map(|(slave, start, v)| Request::write_multiple(slave, start, &v).unwrap()),
    ]
}

/// The slave's view of `req` must match what the master encoded.
fn same(req: &Request, got: &SlaveRequest) -> bool {
    match (*req, *got) {
        (
            Request::ReadHolding {
                slave,
                start,
                count,
            },
            SlaveRequest::ReadHolding {
                slave: s,
                start: a,
                count: c,
            },
        ) => slave == s && start == a && count == c,
        (
            Request::WriteSingle { slave, addr, value },
            SlaveRequest::WriteSingle {
                slave: s,
                addr: a,
                value: v,
            },
        ) => slave == s && addr == a && value == v,
        (
            Request::WriteMultiple {
                slave,
                start,
                count,
                values,
            },
            SlaveRequest::WriteMultiple {
                slave: s,
                start: a,
                count: c,
                values: v,
            },
        ) => slave == s && start == a && count == c && values[..count as usize] == v[..c as usize],
        _ => false,
    }
}

/// The master's outcome and the registers the slave bank saw written.
type Outcome = (
    Option<Result<Response, modbus::ModbusError>>,
    Vec<(u16, u16)>,
);

fn transact(req: &Request, splits: &[usize], serial: bool) -> Outcome {
    let timing = RtuTiming::for_baud(115_200).unwrap();
    let link = if serial {
        Link::Serial(timing)
    } else {
        Link::Stream
    };
    let mut master = Master::new(link, 100_000);
    let mut out = [0u8; MAX_FRAME];
    let n = master.start(req, 1_000, &mut out).unwrap();
    let mut slave = SlaveCodec::new(serial.then_some(timing));
    let mut got = None;
    for (i, &b) in out[..n].iter().enumerate() {
        if let Some(r) = slave.push(b, 1_000 + i as u64 * timing.char_us) {
            got = Some(r);
        }
    }
    let got = got.expect("slave decodes the master's frame");
    assert!(same(req, &got), "{req:?} vs {got:?}");
    let mut bank = Bank {
        written: Vec::new(),
    };
    let mut reply = [0u8; MAX_FRAME];
    let m = modbus::serve(&got, &mut bank, &mut reply);
    // Feed the reply in the given chunks, all within one frame time (no silence).
    let mut result = None;
    let mut pos = 0;
    let t = 1_000 + n as u64 * timing.char_us + 200;
    for &s in splits.iter().chain(std::iter::once(&m)) {
        let end = (pos + s).min(m);
        if end > pos {
            if let Some(r) = master.feed(&reply[pos..end], t) {
                result = Some(r);
            }
            pos = end;
        }
        if pos == m {
            break;
        }
    }
    (result, bank.written)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    #[test]
    fn modbus_request_reply_round_trip(req in request(), splits in prop::collection::vec(1usize..20, 0..12), serial in any::<bool>()) {
        let (result, written) = transact(&req, &splits, serial);
        let r = result.expect("complete reply");
        match req {
            Request::ReadHolding { start, count, .. } => {
                match r {
                    Ok(resp) => {
                        let want: Vec<u16> = (start..start + count).map(|a| a ^ 0x5A5A).collect();
                        prop_assert_eq!(resp.registers(), &want[..]);
                    }
                    Err(modbus::ModbusError::Exception { code, .. }) => {
                        prop_assert_eq!(code, ExceptionCode::ILLEGAL_DATA_ADDRESS);
                        prop_assert!(u32::from(start) + u32::from(count) > 0xFF00);
                    }
                    Err(e) => prop_assert!(false, "{e}"),
                }
            }
            Request::WriteSingle { addr, value, .. } => {
                if addr >= 0xFF00 {
                    let is_exception = matches!(r, Err(modbus::ModbusError::Exception { .. }));
                    prop_assert!(is_exception, "{:?}", r);
                } else {
                    prop_assert_eq!(r, Ok(Response::WriteSingle { slave: req.slave(), addr, value }));
                    prop_assert_eq!(written, vec![(addr, value)]);
                }
            }
            Request::WriteMultiple { start, count, values, .. } => {
                if u32::from(start) + u32::from(count) <= 0xFF00 {
                    prop_assert_eq!(r, Ok(Response::WriteMultiple { slave: req.slave(), start, count }));
                    let want: Vec<(u16, u16)> = (0..count).map(|i| (start + i, values[i as usize])).collect();
                    prop_assert_eq!(written, want);
                }
            }
        }
    }

    #[test]
    fn slcan_frames_round_trip(id in 0u32..0x1FFF_FFFF, std_id in 0u16..0x800, extended in any::<bool>(), remote in any::<bool>(), data in prop::collection::vec(any::<u8>(), 0..=8)) {
        let id = if extended { CanId::Extended(id) } else { CanId::Standard(std_id) };
        let f = if remote {
            CanFrame::remote_frame(id, data.len() as u8).unwrap()
        } else {
            CanFrame::data_frame(id, &data).unwrap()
        };
        let mut line = [0u8; slcan::MAX_LINE];
        let n = slcan::encode_frame(&f, &mut line);
        let mut d = Decoder::new();
        let mut got = None;
        for &b in &line[..n] {
            if let Some(ev) = d.push(b) {
                got = Some(ev);
            }
        }
        prop_assert_eq!(got, Some(Ok(Event::Frame(f))));
    }

    #[test]
    fn slcan_decoder_survives_arbitrary_bytes(bytes in prop::collection::vec(any::<u8>(), 0..400)) {
        let mut d = Decoder::new();
        for &b in &bytes {
            let _ = d.push(b);
        }
        // After any garbage, a line terminator resynchronises.
        let _ = d.push(b'\r');
        let f = CanFrame::data_frame(CanId::Standard(0x123), &[1, 2]).unwrap();
        let mut line = [0u8; slcan::MAX_LINE];
        let n = slcan::encode_frame(&f, &mut line);
        let mut got = None;
        for &b in &line[..n] {
            if let Some(ev) = d.push(b) {
                got = Some(ev);
            }
        }
        prop_assert_eq!(got, Some(Ok(Event::Frame(f))));
    }

    #[test]
    fn canopen_map_round_trips(wheel in 0usize..4, angle in -3.0f32..3.0, speed in -5.0f32..5.0, cw in any::<u16>()) {
        let m = FrameMap::default();
        let f = m.position_command(wheel, cw, angle).unwrap();
        match m.decode_command(&f) {
            Some(NodeCommand::Position { wheel: w, controlword, angle_rad }) => {
                prop_assert_eq!(w, wheel);
                prop_assert_eq!(controlword, cw);
                prop_assert!((angle_rad - angle).abs() <= m.angle_lsb_rad);
            }
            other => prop_assert!(false, "{other:?}"),
        }
        let f = m.velocity_feedback(wheel, cw, speed).unwrap();
        match m.decode_feedback(&f) {
            Some(Feedback::Velocity { wheel: w, error_code, speed_mps }) => {
                prop_assert_eq!(w, wheel);
                prop_assert_eq!(error_code, cw);
                prop_assert!((speed_mps - speed).abs() <= m.speed_lsb_mps);
            }
            other => prop_assert!(false, "{other:?}"),
        }
    }

    #[test]
    fn canopen_decoders_survive_arbitrary_frames(id in 0u16..0x800, data in prop::collection::vec(any::<u8>(), 0..=8)) {
        let f = CanFrame::data_frame(CanId::Standard(id), &data).unwrap();
        let m = FrameMap::default();
        let _ = m.decode_command(&f);
        let _ = m.decode_feedback(&f);
    }

    #[test]
    fn wt901_and_vfd_scalings(regs in prop::collection::vec(any::<u16>(), 0..16), deg in -179.9f64..179.9, hz in 0.0f32..=50.0) {
        let _ = wt901::decode(&regs);
        let mut r = [0u16; 12];
        r[9] = wt901::encode_angle(deg);
        let a = wt901::decode(&r).unwrap();
        prop_assert!((a.roll_deg - deg).abs() < 0.006);
        for model in [DriveModel::Ski600, DriveModel::InvtGd, DriveModel::InovanceMd] {
            let map = DriveMap::builtin(model, 50.0);
            let raw = map.encode_setpoint(hz).unwrap();
            prop_assert!((map.decode_setpoint(raw) - hz).abs() <= 0.006, "{model:?} {hz} -> {raw}");
        }
    }
}

// Fewer cases: each one pushes up to 600 noise bytes through both codecs.
proptest! {
    #![proptest_config(ProptestConfig { cases: 64, ..ProptestConfig::default() })]

    #[test]
    fn modbus_master_and_slave_survive_arbitrary_bytes(bytes in prop::collection::vec(any::<u8>(), 0..600), serial in any::<bool>(), req in request()) {
        let timing = RtuTiming::for_baud(19_200).unwrap();
        let mut master = Master::new(if serial { Link::Serial(timing) } else { Link::Stream }, 50_000);
        let mut out = [0u8; MAX_FRAME];
        master.start(&req, 0, &mut out).unwrap();
        let mut now = 1_000;
        for chunk in bytes.chunks(7) {
            now += 300;
            let _ = master.feed(chunk, now);
        }
        // It always ends: a reply, an error, or the timeout.
        let _ = master.poll(now + 1_000_000);
        prop_assert!(master.is_idle());
        let mut slave = SlaveCodec::new(serial.then_some(timing));
        for (i, &b) in bytes.iter().enumerate() {
            let _ = slave.push(b, i as u64 * 100);
        }
        let _ = modbus::decode_response(&req, &bytes[..bytes.len().min(MAX_FRAME)]);
    }
}
