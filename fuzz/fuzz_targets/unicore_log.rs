//! One `#...` line through the Unicore/NovAtel log parser (CRC, header, fields).
#![no_main]

use fieldctl_codecs::gnss::unicore::{self, Log};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(Log::Attitude(a)) = unicore::parse_log(data) {
        let _ = a.fix_quality();
        let mut buf = [0u8; 512];
        if let Ok(n) = unicore::encode_attitude(&a, &mut buf) {
            assert!(unicore::parse_log(&buf[..n - 2]).is_ok());
        }
    }
});
