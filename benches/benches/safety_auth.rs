//! `cargo bench --bench safety_auth`: signing and verifying one `SafetyState`
//! (`fieldctl_ipc::auth`, Ed25519). The kernel verifies every safety sample inside its
//! loop (50 per second), so the verify figure is part of its step time on those cycles.
use criterion::{Criterion, criterion_group, criterion_main};
use fieldctl_ipc::auth::SafetySigner;
use fieldctl_ipc::{SafetyMode, SafetyState};

fn bench(c: &mut Criterion) {
    let signer = SafetySigner::from_seed("bench", [5; 32]);
    let mut s = SafetyState {
        seq: 1,
        epoch: 3,
        issued_mono_ns: 123_456_789,
        mode: SafetyMode::Armed.code(),
        ..Default::default()
    };
    c.bench_function("safety_sign", |b| {
        b.iter(|| {
            s.seq += 1;
            signer.sign(std::hint::black_box(&mut s));
        })
    });
    // a fresh verifier per round: verify refuses a replayed seq
    let mut v = signer.verifier("bench");
    let mut seq = s.seq;
    let mut next = s;
    c.bench_function("safety_verify", |b| {
        b.iter_batched(
            || {
                seq += 1;
                next.seq = seq;
                signer.sign(&mut next);
                next
            },
            |st| v.verify(std::hint::black_box(&st)).expect("verifies"),
            criterion::BatchSize::SmallInput,
        )
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
