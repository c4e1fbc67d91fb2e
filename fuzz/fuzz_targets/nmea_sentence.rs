//! One NMEA line (without terminator) through the sentence parser; a sentence that
//! decodes must re-encode and decode to the same kind.
#![no_main]

use fieldctl_codecs::gnss::nmea::{self, NmeaStyle, Sentence};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(s) = nmea::parse_sentence(data) {
        let mut buf = [0u8; 512];
        let n = match s {
            Sentence::Gga(g) => nmea::encode_gga(&g, NmeaStyle::default(), &mut buf),
            Sentence::Hdt(h) => nmea::encode_hdt(&h, &mut buf),
            Sentence::Vtg(v) => nmea::encode_vtg(&v, &mut buf),
            Sentence::Gst(g) => nmea::encode_gst(&g, NmeaStyle::default(), &mut buf),
            Sentence::Hpr(h) => nmea::encode_hpr(&h, NmeaStyle::default(), &mut buf),
            Sentence::Rmc(r) => nmea::encode_rmc(&r, NmeaStyle::default(), &mut buf),
            Sentence::Other(_) => return,
        };
        if let Ok(n) = n {
            let again = nmea::parse_sentence(&buf[..n - 2]).expect("re-encoded sentence decodes");
            assert_eq!(core::mem::discriminant(&again), core::mem::discriminant(&s));
        }
    }
});
