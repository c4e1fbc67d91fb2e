//! The streaming GNSS decoder over arbitrary bytes, fed in chunks whose sizes
//! come from the input itself; the whole-stream and chunked results must agree.
#![no_main]

use io_bridge::gnss::stream::Decoder;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some((&step, bytes)) = data.split_first() else {
        return;
    };
    let whole: Vec<_> = Decoder::new().feed(bytes).collect();
    let step = usize::from(step).max(1);
    let mut d = Decoder::new();
    let mut chunked = Vec::with_capacity(whole.len());
    for c in bytes.chunks(step) {
        chunked.extend(d.feed(c));
    }
    assert_eq!(whole, chunked);
    let _ = d.reset();
});
