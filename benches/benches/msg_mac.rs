//! `cargo bench --bench msg_mac`: sealing and verifying one sample with the run key
//! (`fieldctl_ipc::mac`, HMAC-SHA-256-128) for the kernel's biggest and its most
//! frequent messages. The kernel verifies every sample it takes in its loop and
//! seals every command it sends, so these figures are part of its cycle.
use criterion::{Criterion, criterion_group, criterion_main};
use fieldctl_ipc::mac::RunKey;
use fieldctl_ipc::wire::Wire;
use fieldctl_ipc::{DriveCommand, Heartbeat, RtkSample};

fn one<T: Wire + Default>(c: &mut Criterion, name: &str) {
    let key = RunKey::from_bytes([7; 32]);
    let service = format!("fieldctl/bench/{name}");
    let sealer = key.sealer(&service);
    let value = T::default();
    let mut now = 1_000_000_000u64;
    c.bench_function(&format!("mac_seal_{name}_{}B", size_of::<T>()), |b| {
        b.iter(|| {
            now += 1_000;
            sealer.seal(std::hint::black_box(value.as_bytes()), now)
        })
    });
    let mut v = key.verifier(&service);
    c.bench_function(&format!("mac_verify_{name}_{}B", size_of::<T>()), |b| {
        b.iter_batched(
            || {
                now += 1_000;
                (sealer.seal(value.as_bytes(), now), now)
            },
            |(a, t)| {
                v.check(std::hint::black_box(&a), value.as_bytes(), t)
                    .expect("verifies")
            },
            criterion::BatchSize::SmallInput,
        )
    });
}

fn bench(c: &mut Criterion) {
    one::<DriveCommand>(c, "drive_cmd");
    one::<RtkSample>(c, "rtk");
    one::<Heartbeat>(c, "heartbeat");
}

criterion_group!(benches, bench);
criterion_main!(benches);
