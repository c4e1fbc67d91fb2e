//! Modbus RTU (serial line, "Modbus over Serial Line V1.02"): CRC-16/MODBUS, request
//! and response frames for function codes 03 (read holding registers), 06 (write single
//! register) and 16 (write multiple registers), exception responses, a master state
//! machine with response timeout and inter-frame silence, and the slave-side codec
//! used by the device emulators.
//!
//! Frames are `addr, function, data.., crc_lo, crc_hi` (CRC low byte first). Register
//! values are big-endian on the wire. Time is monotonic microseconds passed in.
//!
//! The same master runs over an RS-485 serial port and over a TCP stream to a
//! transparent 4G DTU (RTU frames carried as bytes, not Modbus TCP). On a stream the
//! gaps between bytes mean nothing, so the master frames responses by their expected
//! length and CRC and resynchronises past noise; on a serial line it also ends a
//! frame early at a 3.5-character silence.
//!
//! Modules: [`frame`] (requests, responses, exceptions: bytes in, frames out),
//! [`master`] (the request/response state machine with timeouts and silences),
//! [`slave`] (the slave-side codec and register serving of the device emulators).
//! Everything is re-exported here, so `fieldbus::modbus::Master` etc. stay the paths.

pub mod frame;
pub mod master;
pub mod slave;

pub use frame::*;
pub use master::*;
pub use slave::*;

/// Largest RTU frame (address + PDU of 253 bytes + CRC).
pub const MAX_FRAME: usize = 256;
/// Most registers one FC03 request may read (spec: 125).
pub const MAX_READ: u16 = 125;
/// Most registers one FC16 request may write (spec: 123).
pub const MAX_WRITE: usize = 123;

pub const FC_READ_HOLDING: u8 = 0x03;
pub const FC_WRITE_SINGLE: u8 = 0x06;
pub const FC_WRITE_MULTIPLE: u8 = 0x10;

/// CRC-16/MODBUS: polynomial 0x8005 reflected (0xA001), init 0xFFFF, no final xor.
/// Transmitted low byte first.
pub fn crc16(data: &[u8]) -> u16 {
    data.iter().fold(0xFFFF, |crc, &b| crc16_update(crc, b))
}

/// One byte more of a running CRC-16/MODBUS (start from 0xFFFF).
pub fn crc16_update(crc: u16, b: u8) -> u16 {
    let mut crc = crc ^ u16::from(b);
    for _ in 0..8 {
        if crc & 1 != 0 {
            crc = (crc >> 1) ^ 0xA001;
        } else {
            crc >>= 1;
        }
    }
    crc
}

/// CRC carried in the last two bytes of `frame` (low byte first), if it has them.
pub(crate) fn crc_in_frame(frame: &[u8]) -> Option<u16> {
    let n = frame.len();
    if n < 2 {
        return None;
    }
    Some(u16::from_le_bytes([frame[n - 2], frame[n - 1]]))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(hex: &str) -> Vec<u8> {
        hex.split_whitespace()
            .map(|h| u8::from_str_radix(h, 16).unwrap())
            .collect()
    }

    #[test]
    fn crc_spec_vectors() {
        // Read 10 holding registers from 0 of slave 1: a widely published vector.
        let f = frame("01 03 00 00 00 0A C5 CD");
        assert_eq!(crc16(&f[..6]), 0xCDC5);
        // Modbus over Serial Line V1.02, 6.2.2 example: 02 07 -> CRC 0x1241 (41 12).
        assert_eq!(crc16(&[0x02, 0x07]), 0x1241);
        // Check value of CRC-16/MODBUS over "123456789".
        assert_eq!(crc16(b"123456789"), 0x4B37);
    }

    #[test]
    fn encode_read_matches_vector() {
        let mut out = [0; MAX_FRAME];
        let n = Request::ReadHolding {
            slave: 1,
            start: 0,
            count: 10,
        }
        .encode(&mut out)
        .unwrap();
        assert_eq!(&out[..n], &frame("01 03 00 00 00 0A C5 CD")[..]);
    }

    #[test]
    fn encode_write_single_and_multiple() {
        let mut out = [0; MAX_FRAME];
        let n = Request::WriteSingle {
            slave: 1,
            addr: 0x2000,
            value: 1,
        }
        .encode(&mut out)
        .unwrap();
        let f = &out[..n];
        assert_eq!(&f[..6], &[1, 6, 0x20, 0, 0, 1]);
        assert_eq!(crc16(&f[..6]).to_le_bytes(), [f[6], f[7]]);
        let n = Request::write_multiple(0x11, 0x0001, &[0x000A, 0x0102])
            .unwrap()
            .encode(&mut out)
            .unwrap();
        // Application protocol spec 6.12 example PDU: 10 00 01 00 02 04 00 0A 01 02.
        assert_eq!(
            &out[..n - 2],
            &frame("11 10 00 01 00 02 04 00 0A 01 02")[..]
        );
    }

    #[test]
    fn decode_read_response_spec_example() {
        // Spec 6.3: registers 108..110 = 0x022B, 0x0000, 0x0064.
        let req = Request::ReadHolding {
            slave: 0x11,
            start: 0x006B,
            count: 3,
        };
        let mut f = frame("11 03 06 02 2B 00 00 00 64");
        let crc = crc16(&f);
        f.extend_from_slice(&crc.to_le_bytes());
        let r = decode_response(&req, &f).unwrap();
        assert_eq!(r.registers(), &[0x022B, 0, 0x0064]);
    }

    #[test]
    fn bad_crc_reports_both() {
        let req = Request::ReadHolding {
            slave: 1,
            start: 0,
            count: 10,
        };
        let mut f = frame("01 03 14 00 00 00 00 00 00 00 00 00 00 00 00 00 00 00 00 00 00 00 00");
        let crc = crc16(&f);
        f.extend_from_slice(&(crc ^ 0x0100).to_le_bytes());
        assert_eq!(
            decode_response(&req, &f),
            Err(ModbusError::BadCrc {
                expected: crc,
                got: crc ^ 0x0100
            })
        );
    }

    #[test]
    fn exception_reported_with_code() {
        let req = Request::ReadHolding {
            slave: 0x0A,
            start: 0x2000,
            count: 1,
        };
        let mut out = [0; MAX_FRAME];
        let n = encode_exception(0x0A, 3, ExceptionCode::ILLEGAL_DATA_ADDRESS, &mut out);
        assert_eq!(&out[..3], &[0x0A, 0x83, 0x02]);
        assert_eq!(
            decode_response(&req, &out[..n]),
            Err(ModbusError::Exception {
                slave: 0x0A,
                function: 3,
                code: ExceptionCode(2)
            })
        );
    }

    #[test]
    fn timing_per_spec() {
        let t = RtuTiming::for_baud(9600).unwrap();
        // 11 bits at 9600 baud = 1145.8 us; 3.5 chars = 4010 us.
        assert_eq!(t.char_us, 1146);
        assert_eq!(t.t35_us, 4011);
        let t = RtuTiming::for_baud(115_200).unwrap();
        assert_eq!(t.t35_us, 1750);
        assert_eq!(t.t15_us, 750);
        assert!(RtuTiming::for_baud(0).is_err());
    }

    fn respond(req: &Request, regs: &[u16]) -> Vec<u8> {
        struct Bank<'a>(&'a [u16]);
        impl RegisterBank for Bank<'_> {
            fn read(&mut self, a: u16) -> Result<u16, ExceptionCode> {
                self.0
                    .get(a as usize)
                    .copied()
                    .ok_or(ExceptionCode::ILLEGAL_DATA_ADDRESS)
            }
            fn write(&mut self, _: u16, _: u16) -> Result<(), ExceptionCode> {
                Ok(())
            }
        }
        let mut out = [0; MAX_FRAME];
        let mut tx = [0; MAX_FRAME];
        let n = req.encode(&mut tx).unwrap();
        let mut codec = SlaveCodec::new(None);
        let mut got = None;
        for &b in &tx[..n] {
            got = codec.push(b, 0).or(got);
        }
        let m = serve(&got.unwrap(), &mut Bank(regs), &mut out);
        out[..m].to_vec()
    }

    #[test]
    fn master_resyncs_past_noise_and_counts_it() {
        let mut m = Master::new(Link::Stream, 100_000);
        let req = Request::ReadHolding {
            slave: 3,
            start: 1,
            count: 2,
        };
        let mut tx = [0; MAX_FRAME];
        m.start(&req, 0, &mut tx).unwrap();
        let mut wire = vec![0xFF, 0x03, 0x00, 0x03];
        wire.extend(respond(&req, &[10, 20, 30]));
        let r = m.feed(&wire, 10).unwrap().unwrap();
        assert_eq!(r.registers(), &[20, 30]);
        assert_eq!(m.stats.noise_bytes, 4);
    }

    #[test]
    fn master_times_out_and_reports_crc_at_silence() {
        let t = RtuTiming::for_baud(19_200).unwrap();
        let mut m = Master::new(Link::Serial(t), 50_000);
        let req = Request::ReadHolding {
            slave: 1,
            start: 0,
            count: 1,
        };
        let mut tx = [0; MAX_FRAME];
        let n = m.start(&req, 0, &mut tx).unwrap();
        assert!(m.poll(n as u64 * t.char_us + 49_000).is_none());
        assert_eq!(
            m.poll(n as u64 * t.char_us + 50_000),
            Some(Err(ModbusError::Timeout))
        );
        assert_eq!(m.stats.timeouts, 1);
        // Next request must wait t3.5 after the end of the previous activity.
        assert_eq!(
            m.start(&req, m.ready_at() - 1, &mut tx),
            Err(ModbusError::BusNotIdle)
        );
        let t0 = m.ready_at();
        m.start(&req, t0, &mut tx).unwrap();
        let mut resp = respond(&req, &[7]);
        let last = resp.len() - 1;
        resp[last] ^= 0x55;
        assert!(m.feed(&resp, t0 + 10_000).is_none());
        let r = m.poll(t0 + 10_000 + t.t35_us + 1).unwrap();
        assert!(matches!(r, Err(ModbusError::BadCrc { .. })), "{r:?}");
        assert_eq!(m.stats.crc_errors, 1);
    }

    fn read(slave: u8, start: u16) -> Request {
        Request::ReadHolding {
            slave,
            start,
            count: 1,
        }
    }

    #[test]
    fn a_late_reply_is_not_taken_for_the_next_request() {
        const T: u64 = 100_000;
        let mut m = Master::new(Link::Stream, T);
        let mut tx = [0; MAX_FRAME];
        let (status, fault) = (read(1, 0), read(1, 2));
        let regs = [7, 0, 0];
        m.start(&status, 0, &mut tx).unwrap();
        assert_eq!(m.poll(T), Some(Err(ModbusError::Timeout)));
        // Retry; the first request's reply comes late (120 ms) and answers it.
        m.start(&status, T, &mut tx).unwrap();
        let r = m.feed(&respond(&status, &regs), 120_000).unwrap().unwrap();
        assert_eq!(r.registers(), &[7]);
        // The retry's own reply is still coming: the bus is held for it ...
        assert_eq!(
            m.start(&fault, 121_000, &mut tx),
            Err(ModbusError::BusNotIdle)
        );
        // ... it comes, is dropped, and the next request gets its own reply: 0, not
        // the status word 7 (which would read as drive fault 7).
        assert!(m.feed(&respond(&status, &regs), 220_000).is_none());
        assert_eq!(m.stats.late_replies, 1);
        let t = m.ready_at();
        assert!((220_000..=225_000).contains(&t), "{t}");
        m.start(&fault, t, &mut tx).unwrap();
        let r = m.feed(&respond(&fault, &regs), t + 5_000).unwrap().unwrap();
        assert_eq!(r.registers(), &[0]);
    }

    #[test]
    fn a_lost_request_holds_the_bus_at_most_two_timeouts() {
        const T: u64 = 100_000;
        let mut m = Master::new(Link::Stream, T);
        let mut tx = [0; MAX_FRAME];
        let (a, b) = (read(1, 0), read(1, 1));
        m.start(&a, 0, &mut tx).unwrap();
        assert_eq!(m.poll(T), Some(Err(ModbusError::Timeout)));
        m.start(&a, T, &mut tx).unwrap();
        m.feed(&respond(&a, &[1, 2]), T + 5_000).unwrap().unwrap();
        assert_eq!(m.ready_at(), T + 5_000 + 2 * T);
        // No second reply: the hold ends, and then the bus is free again for good.
        m.start(&b, T + 5_000 + 2 * T, &mut tx).unwrap();
        m.feed(&respond(&b, &[1, 2]), 310_000).unwrap().unwrap();
        assert!(m.ready_at() <= 310_000, "{}", m.ready_at());
        assert_eq!(m.stats.late_replies, 0);
    }

    #[test]
    fn timeouts_of_a_dead_slave_do_not_hold_the_bus_for_the_others() {
        const T: u64 = 100_000;
        let mut m = Master::new(Link::Stream, T);
        let mut tx = [0; MAX_FRAME];
        let dead = read(1, 0);
        let mut now = 0;
        for _ in 0..3 {
            m.start(&dead, now, &mut tx).unwrap();
            now += T;
            assert_eq!(m.poll(now), Some(Err(ModbusError::Timeout)));
        }
        let other = read(2, 0);
        m.start(&other, now, &mut tx).unwrap();
        m.feed(&respond(&other, &[5]), now + 3_000)
            .unwrap()
            .unwrap();
        assert_eq!(m.ready_at(), now);
        // The same slave answering its next request long after: no hold either.
        now += 1_000_000;
        m.start(&dead, now, &mut tx).unwrap();
        m.feed(&respond(&dead, &[5]), now + 3_000).unwrap().unwrap();
        assert_eq!(m.ready_at(), now);
    }

    #[test]
    fn write_echo_mismatch_is_rejected() {
        let req = Request::WriteSingle {
            slave: 1,
            addr: 0x2001,
            value: 5000,
        };
        let other = Request::WriteSingle {
            slave: 1,
            addr: 0x2001,
            value: 4000,
        };
        let resp = respond(&other, &[]);
        assert_eq!(decode_response(&req, &resp), Err(ModbusError::EchoMismatch));
    }

    #[test]
    fn slave_answers_unknown_function_with_exception_01() {
        let mut f = vec![5u8, 0x2B, 0x0E, 0x01, 0x00];
        let crc = crc16(&f);
        f.extend_from_slice(&crc.to_le_bytes());
        let mut c = SlaveCodec::new(None);
        let mut got = None;
        for &b in &f {
            got = c.push(b, 0).or(got);
        }
        assert_eq!(
            got,
            Some(SlaveRequest::Unsupported {
                slave: 5,
                function: 0x2B
            })
        );
    }
}
