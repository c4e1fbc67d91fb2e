//! Arbitrary payloads through the NAV-PVT and NAV-RELPOSNED decoders and their
//! accessors; a payload that decodes must encode back to itself.
#![no_main]

use fieldctl_codecs::gnss::ubx::{NavPvt, RelPosNed};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(p) = NavPvt::decode(data) {
        let _ = (p.lat_deg(), p.vel_ned_mps(), p.fix_quality());
        let again = NavPvt::decode(&p.encode_payload()).expect("round trip");
        assert_eq!(again, p);
    }
    if let Ok(r) = RelPosNed::decode(data) {
        let _ = (r.heading_deg(), r.ned_m(), r.length_m(), r.fix_quality());
        let (buf, n) = r.encode_payload();
        assert_eq!(RelPosNed::decode(&buf[..n]).expect("round trip"), r);
    }
});
