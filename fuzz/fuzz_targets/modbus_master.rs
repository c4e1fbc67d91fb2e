//! Arbitrary reply bytes into the Modbus RTU master (serial and stream framing):
//! every transaction must end (reply, error or timeout) without a panic.
#![no_main]

use fieldctl_codecs::modbus::{Link, MAX_FRAME, Master, Request, RtuTiming, decode_response};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some((&sel, bytes)) = data.split_first() else {
        return;
    };
    let req = match sel % 3 {
        0 => Request::ReadHolding {
            slave: 1 + sel % 8,
            start: 0x2100,
            count: 1 + u16::from(sel % 7),
        },
        1 => Request::WriteSingle {
            slave: 1 + sel % 8,
            addr: 0x2000,
            value: 1,
        },
        _ => Request::write_multiple(1 + sel % 8, 0x2000, &[1, 3000]).unwrap(),
    };
    let link = if sel & 0x80 != 0 {
        Link::Serial(RtuTiming::for_baud(19_200).unwrap())
    } else {
        Link::Stream
    };
    let mut m = Master::new(link, 50_000);
    let mut out = [0u8; MAX_FRAME];
    m.start(&req, 0, &mut out).unwrap();
    let mut now = 1_000;
    for chunk in bytes.chunks(1 + usize::from(sel % 13)) {
        now += u64::from(chunk[0] % 4) * 1_000;
        let _ = m.feed(chunk, now);
    }
    let _ = m.poll(now + 1_000_000);
    assert!(m.is_idle());
    let _ = decode_response(&req, &bytes[..bytes.len().min(MAX_FRAME)]);
});
