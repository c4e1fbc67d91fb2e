//! Arbitrary bytes into the slcan line decoder and the CiA 402 frame map; a decoded
//! frame must re-encode to a line that decodes to the same frame.
#![no_main]

use fieldctl_codecs::canopen::FrameMap;
use fieldctl_codecs::slcan::{self, Decoder, Event};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let mut d = Decoder::new();
    let map = FrameMap::default();
    for &b in data {
        if let Some(Ok(Event::Frame(f))) = d.push(b) {
            let _ = map.decode_command(&f);
            let _ = map.decode_feedback(&f);
            let mut line = [0u8; slcan::MAX_LINE];
            let n = slcan::encode_frame(&f, &mut line);
            let mut d2 = Decoder::new();
            let again = line[..n].iter().filter_map(|&b| d2.push(b)).last();
            assert_eq!(again, Some(Ok(Event::Frame(f))));
        }
    }
});
