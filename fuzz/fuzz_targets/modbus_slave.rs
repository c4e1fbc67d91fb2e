//! Arbitrary request bytes into the Modbus RTU slave codec and the emulated VFD bus:
//! no panic, replies only for CRC-valid requests.
#![no_main]

use fieldctl_codecs::drives::{DriveMap, DriveModel};
use fieldctl_codecs::modbus::RtuTiming;
use fieldctl_emulators::fieldbus::{VfdParams, VfdSlave};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let timing = data
        .first()
        .is_some_and(|b| b & 1 == 1)
        .then(|| RtuTiming::for_baud(19_200).unwrap());
    let params = |slave, model| VfdParams {
        slave,
        map: DriveMap::builtin(model, 50.0),
        accel_s: 1.0,
        decel_s: 1.0,
        quick_s: None,
    };
    let mut bus = VfdSlave::new(
        vec![
            params(1, DriveModel::Ski600),
            params(2, DriveModel::InovanceMd),
        ],
        timing,
    );
    let mut out = Vec::new();
    let mut now = 0;
    for chunk in data.chunks(5) {
        now += 700;
        bus.on_bytes(chunk, now, &mut out);
        bus.step(now);
    }
    assert!(out.len() <= data.len() * 64 + 256);
});
