//! Tests of the kernel allocator. The unit-test binary does not install the allocator
//! globally; it is exercised through the `GlobalAlloc` trait directly. The arena and
//! its counters are process-wide, so the tests take `SERIAL` and each runs its owner
//! on a thread of its own (whose end releases the arena).

use super::*;
use std::sync::Mutex;
use std::sync::mpsc;

static SERIAL: Mutex<()> = Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

const A: KernelAllocator = KernelAllocator::new();

fn layout(size: usize, align: usize) -> Layout {
    Layout::from_size_align(size, align).unwrap()
}

/// Run `f` on a new thread that owns the arena; the thread's end releases it.
fn on_owner<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    std::thread::scope(|s| {
        s.spawn(|| {
            assert!(claim_arena(), "the arena is free between tests");
            f()
        })
        .join()
        .unwrap()
    })
}

/// Free `p` from a thread that is not the owner.
fn free_elsewhere(p: usize, l: Layout) {
    std::thread::scope(|s| {
        s.spawn(move || {
            // SAFETY: `p` was allocated by `A` with `l` and is given up here.
            unsafe { A.dealloc(p as *mut u8, l) }
        });
    });
}

fn fill(p: *mut u8, n: usize, tag: u8) {
    for j in 0..n {
        // SAFETY: `p` is valid for `n` bytes.
        unsafe { p.add(j).write(tag.wrapping_add((j as u8).wrapping_mul(31))) };
    }
}

fn intact(p: *const u8, n: usize, tag: u8) -> bool {
    // SAFETY: `p` is valid for `n` initialised bytes.
    (0..n).all(|j| unsafe { p.add(j).read() } == tag.wrapping_add((j as u8).wrapping_mul(31)))
}

/// Owner: return every queued remote free.
fn drain_all() {
    while return_remote_frees(usize::MAX) > 0 {}
}

/// Owner: the largest block the pool can hand out now (1 KiB steps), probed on the
/// TLSF directly so a failed probe does not fall back to the system allocator.
fn largest_free_block() -> usize {
    assert!(is_owner());
    let (mut lo, mut hi) = (0usize, ARENA_BYTES / 1024);
    while lo < hi {
        let mid = (lo + hi).div_ceil(2);
        let l = layout(mid * 1024, 8);
        // SAFETY: owner thread, no other reference to the state is live; the probe is
        // freed at once with its alignment.
        let fits = unsafe {
            let pool = &mut (*OWNER.0.get()).pool;
            match pool.allocate(l) {
                Some(p) => {
                    pool.deallocate(p, l.align());
                    true
                }
                None => false,
            }
        };
        if fits { lo = mid } else { hi = mid - 1 }
    }
    lo * 1024
}

#[test]
fn owner_allocates_from_arena_and_others_from_the_system() {
    let _g = serial();
    let l = layout(24, 8);
    let p = on_owner(|| {
        let before = thread_allocs();
        // SAFETY: valid layout.
        let p = unsafe { A.alloc(l) };
        assert!(in_arena(p));
        assert_eq!(thread_allocs(), before + 1);
        // churn: bounded arena reuse
        for _ in 0..10_000 {
            // SAFETY: valid layout; freed at once.
            unsafe {
                let q = A.alloc(l);
                assert!(in_arena(q));
                A.dealloc(q, l);
            }
        }
        p as usize
    });
    // SAFETY: valid layout; freed at once.
    unsafe {
        let q = A.alloc(l);
        assert!(
            !in_arena(q),
            "a non-owner allocation never comes from the arena"
        );
        A.dealloc(q, l);
    }
    // tidy up: `p` back through a later owner
    free_elsewhere(p, l);
    on_owner(drain_all);
}

#[test]
fn foreign_free_comes_back_to_the_pool() {
    let _g = serial();
    let l = layout(40, 8);
    on_owner(|| {
        drain_all();
        let base = arena_live_bytes();
        // SAFETY: valid layout.
        let p = unsafe { A.alloc(l) };
        assert!(in_arena(p));
        let live = arena_live_bytes();
        assert!(live > base);
        let pending = remote_pending();
        free_elsewhere(p as usize, l);
        assert_eq!(remote_pending(), pending + 1, "queued, not yet in the pool");
        assert_eq!(arena_live_bytes(), live, "the owner has not seen it yet");
        let returned = remote_returned();
        // The next owner allocation returns it; TLSF merges it back into the free
        // block it was split from and hands the same address out again.
        // SAFETY: valid layout.
        let q = unsafe { A.alloc(l) };
        assert_eq!(remote_returned(), returned + 1);
        assert_eq!(remote_pending(), pending);
        assert_eq!(q, p, "the foreign-freed block is reused");
        assert_eq!(arena_live_bytes(), live);
        // SAFETY: `q` came from `A` with `l`.
        unsafe { A.dealloc(q, l) };
        assert_eq!(arena_live_bytes(), base);
    });
}

#[test]
fn drain_is_bounded_per_allocation() {
    let _g = serial();
    const N: usize = 100;
    let l = layout(24, 8);
    on_owner(|| {
        drain_all();
        let base = arena_live_bytes();
        // SAFETY: valid layout.
        let blocks: Vec<usize> = (0..N).map(|_| unsafe { A.alloc(l) } as usize).collect();
        assert!(blocks.iter().all(|&p| in_arena(p as *mut u8)));
        std::thread::scope(|s| {
            s.spawn(|| {
                for &p in &blocks {
                    // SAFETY: allocated above with `l`, given up here.
                    unsafe { A.dealloc(p as *mut u8, l) };
                }
            });
        });
        let mut pending = remote_pending() as usize;
        assert_eq!(pending, N);
        let mut allocs = 0;
        while pending > 0 {
            let returned = remote_returned();
            // SAFETY: valid layout; freed at once (an owner free goes straight back).
            unsafe { A.dealloc(A.alloc(l), l) };
            allocs += 1;
            let now = remote_pending() as usize;
            let step = (remote_returned() - returned) as usize;
            assert!(step <= DRAIN_PER_ALLOC, "{step} returned by one allocation");
            assert_eq!(step, pending.min(DRAIN_PER_ALLOC));
            assert_eq!(now, pending - step);
            pending = now;
        }
        assert_eq!(allocs, N.div_ceil(DRAIN_PER_ALLOC));
        assert_eq!(arena_live_bytes(), base, "no block lost");
    });
}

#[test]
fn owner_never_frees_system_blocks_it_defers_them() {
    let _g = serial();
    let l = layout(100, 16);
    // SAFETY: valid layout (a non-owner: a system block).
    let p = unsafe { A.alloc(l) } as usize;
    assert!(!in_arena(p as *mut u8));
    fill(p as *mut u8, 100, 7);
    let deferred = deferred_frees();
    on_owner(|| {
        let mine = thread_deferred_frees();
        assert!(intact(p as *const u8, 100, 7));
        // SAFETY: `p` came from `A` with `l`.
        unsafe { A.dealloc(p as *mut u8, l) };
        assert_eq!(thread_deferred_frees(), mine + 1);
        assert_eq!(
            reclaim_deferred(),
            0,
            "the owner never calls the system allocator"
        );
    });
    assert_eq!(deferred_frees(), deferred + 1);
    let reclaimed = reclaimed_frees();
    assert!(reclaim_deferred() >= 1);
    assert!(reclaimed_frees() > reclaimed);
    assert_eq!(reclaim_deferred(), 0);
}

#[test]
fn foreign_realloc_of_a_system_block_keeps_contents() {
    let _g = serial();
    let l = layout(10, 1);
    // SAFETY: valid layouts; `p` is reallocated and the result freed with its layout.
    unsafe {
        let p = A.alloc(l);
        fill(p, 10, 3);
        let q = A.realloc(p, l, 5000);
        assert!(!q.is_null() && !in_arena(q));
        assert!(intact(q, 10, 3));
        A.dealloc(q, layout(5000, 1));
    }
}

#[test]
fn ownership_is_released_when_the_owner_thread_ends() {
    let _g = serial();
    let l = layout(64, 8);
    let p = on_owner(|| {
        drain_all();
        // SAFETY: valid layout.
        let p = unsafe { A.alloc(l) };
        assert!(in_arena(p));
        fill(p, 64, 9);
        (p as usize, arena_live_bytes())
    });
    // The owner thread has ended: another thread can claim and inherits the pool.
    let (p, live) = p;
    assert!(
        intact(p as *const u8, 64, 9),
        "live blocks survive the owner"
    );
    on_owner(|| {
        assert_eq!(arena_live_bytes(), live);
        assert!(
            !std::thread::scope(|s| s.spawn(claim_arena).join().unwrap()),
            "one owner"
        );
        free_elsewhere(p, l);
        drain_all();
        assert_eq!(arena_live_bytes(), live - arena_layout(l).size());
        assert!(release_arena());
        assert!(!release_arena());
        assert!(
            std::thread::scope(|s| s.spawn(claim_arena).join().unwrap()),
            "released"
        );
    });
}

/// xorshift64*, deterministic per seed.
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
    fn below(&mut self, n: u64) -> u64 {
        self.next() % n
    }
}

#[derive(Clone, Copy)]
struct Block {
    addr: usize,
    size: usize,
    align: usize,
    tag: u8,
}

/// Several threads free arena blocks (after checking their patterns) while the owner
/// allocates, frees and reallocates its own; at the end every block is back.
#[test]
fn stress_remote_frees_while_the_owner_allocates() {
    let _g = serial();
    const FREERS: usize = 4;
    let iters: u64 = if cfg!(miri) { 300 } else { 200_000 };
    let (bad, checked) = on_owner(|| {
        drain_all();
        let base = arena_live_bytes();
        let largest = largest_free_block();
        assert!(largest > ARENA_BYTES / 2, "{largest}");
        let mut rng = Rng(0x9e37_79b9_7f4a_7c15);
        let (res, local_bad) = std::thread::scope(|s| {
            let mut txs = Vec::new();
            let mut freers = Vec::new();
            for _ in 0..FREERS {
                let (tx, rx) = mpsc::sync_channel::<Block>(1024);
                txs.push(tx);
                freers.push(s.spawn(move || {
                    let (mut bad, mut bytes) = (0u64, 0u64);
                    for b in rx {
                        if !intact(b.addr as *const u8, b.size, b.tag) {
                            bad += 1;
                        }
                        bytes += b.size as u64;
                        // SAFETY: allocated by the owner with this layout, handed over.
                        unsafe { A.dealloc(b.addr as *mut u8, layout(b.size, b.align)) };
                    }
                    (bad, bytes)
                }));
            }
            let mut local: Vec<Block> = Vec::new();
            let mut bad = 0u64;
            for i in 0..iters {
                let size = if rng.below(16) == 0 {
                    1 + rng.below(8192)
                } else {
                    1 + rng.below(256)
                } as usize;
                let align = 1usize << rng.below(7);
                let tag = i as u8;
                // SAFETY: valid layout.
                let p = unsafe { A.alloc(layout(size, align)) };
                assert!(!p.is_null());
                assert_eq!(p as usize % align, 0);
                fill(p, size, tag);
                let b = Block {
                    addr: p as usize,
                    size,
                    align,
                    tag,
                };
                match rng.below(8) {
                    0..=4 => txs[rng.below(FREERS as u64) as usize].send(b).unwrap(),
                    _ => local.push(b),
                }
                if local.len() > 256 || (!local.is_empty() && rng.below(4) == 0) {
                    let k = rng.below(local.len() as u64) as usize;
                    let b = local.swap_remove(k);
                    if !intact(b.addr as *const u8, b.size, b.tag) {
                        bad += 1;
                    }
                    if rng.below(3) == 0 {
                        // realloc, then keep it
                        let new = 1 + rng.below(512) as usize;
                        // SAFETY: `b` is live with this layout.
                        let q =
                            unsafe { A.realloc(b.addr as *mut u8, layout(b.size, b.align), new) };
                        assert_eq!(q as usize % b.align, 0);
                        if !intact(q, b.size.min(new), b.tag) {
                            bad += 1;
                        }
                        fill(q, new, b.tag);
                        local.push(Block {
                            addr: q as usize,
                            size: new,
                            ..b
                        });
                    } else {
                        // SAFETY: `b` is live with this layout.
                        unsafe { A.dealloc(b.addr as *mut u8, layout(b.size, b.align)) };
                    }
                }
            }
            for b in local.drain(..) {
                if !intact(b.addr as *const u8, b.size, b.tag) {
                    bad += 1;
                }
                // SAFETY: live with this layout.
                unsafe { A.dealloc(b.addr as *mut u8, layout(b.size, b.align)) };
            }
            drop(txs);
            let res: Vec<(u64, u64)> = freers.into_iter().map(|h| h.join().unwrap()).collect();
            (res, bad)
        });
        drain_all();
        assert_eq!(remote_pending(), 0);
        assert_eq!(arena_live_bytes(), base, "every block came back");
        // Everything coalesced again: the pool's largest free block is what it was.
        assert_eq!(largest_free_block(), largest, "the arena is whole again");
        let bad = local_bad + res.iter().map(|r| r.0).sum::<u64>();
        let bytes = res.iter().map(|r| r.1).sum::<u64>();
        (bad, bytes)
    });
    // Fallback blocks the owner freed are deferred: reclaim them here.
    reclaim_deferred();
    assert_eq!(bad, 0, "pattern mismatches");
    assert!(checked > 0);
}

mod prop {
    use super::*;
    use proptest::prelude::*;

    #[derive(Debug, Clone)]
    enum Op {
        Alloc { size: usize, align_log2: u32 },
        Realloc { idx: usize, size: usize },
        Free { idx: usize },
        ForeignFree { idx: usize },
    }

    fn size() -> impl Strategy<Value = usize> {
        prop_oneof![
            8 => 1usize..=256,
            4 => 1usize..=4096,
            // big enough that a few fill the arena: fallbacks and deferred frees
            1 => (256usize << 10)..=(1536usize << 10),
        ]
    }

    fn op() -> impl Strategy<Value = Op> {
        prop_oneof![
            4 => (size(), 0u32..=7).prop_map(|(size, align_log2)| Op::Alloc { size, align_log2 }),
            2 => (any::<usize>(), size()).prop_map(|(idx, size)| Op::Realloc { idx, size }),
            2 => any::<usize>().prop_map(|idx| Op::Free { idx }),
            2 => any::<usize>().prop_map(|idx| Op::ForeignFree { idx }),
        ]
    }

    fn check_all(model: &[Block]) -> Result<(), TestCaseError> {
        for b in model {
            prop_assert!(
                intact(b.addr as *const u8, b.size, b.tag),
                "block {:#x} changed",
                b.addr
            );
        }
        Ok(())
    }

    proptest! {
        #![proptest_config(ProptestConfig {
            cases: if cfg!(miri) { 4 } else { 64 },
            failure_persistence: None,
            ..ProptestConfig::default()
        })]

        /// alloc / realloc / free / foreign free sequences against a model: every live
        /// block keeps its contents, is aligned and overlaps no other; at the end every
        /// arena byte is back.
        #[test]
        #[cfg_attr(miri, ignore)]
        fn matches_model(ops in proptest::collection::vec(op(), 1..60)) {
            let _g = serial();
            let r = on_owner(|| -> Result<(), TestCaseError> {
                drain_all();
                let base = arena_live_bytes();
                let mut model: Vec<Block> = Vec::new();
                for (i, op) in ops.iter().enumerate() {
                    let tag = i as u8;
                    match *op {
                        Op::Alloc { size, align_log2 } => {
                            let align = 1usize << align_log2;
                            // SAFETY: valid layout.
                            let p = unsafe { A.alloc(layout(size, align)) };
                            prop_assert!(!p.is_null());
                            prop_assert_eq!(p as usize % align, 0);
                            let (a, e) = (p as usize, p as usize + size);
                            prop_assert!(model.iter().all(|b| e <= b.addr || a >= b.addr + b.size), "overlap");
                            fill(p, size, tag);
                            model.push(Block { addr: a, size, align, tag });
                        }
                        Op::Realloc { idx, size } if !model.is_empty() => {
                            let b = model.swap_remove(idx % model.len());
                            // SAFETY: live with this layout.
                            let q = unsafe { A.realloc(b.addr as *mut u8, layout(b.size, b.align), size) };
                            prop_assert!(!q.is_null());
                            prop_assert_eq!(q as usize % b.align, 0);
                            prop_assert!(intact(q, b.size.min(size), b.tag), "realloc lost contents");
                            fill(q, size, tag);
                            model.push(Block { addr: q as usize, size, align: b.align, tag });
                        }
                        Op::Free { idx } if !model.is_empty() => {
                            let b = model.swap_remove(idx % model.len());
                            prop_assert!(intact(b.addr as *const u8, b.size, b.tag));
                            // SAFETY: live with this layout.
                            unsafe { A.dealloc(b.addr as *mut u8, layout(b.size, b.align)) };
                        }
                        Op::ForeignFree { idx } if !model.is_empty() => {
                            let b = model.swap_remove(idx % model.len());
                            prop_assert!(intact(b.addr as *const u8, b.size, b.tag));
                            free_elsewhere(b.addr, layout(b.size, b.align));
                        }
                        _ => {}
                    }
                    check_all(&model)?;
                }
                for b in model.drain(..) {
                    // SAFETY: live with this layout.
                    unsafe { A.dealloc(b.addr as *mut u8, layout(b.size, b.align)) };
                }
                drain_all();
                prop_assert_eq!(remote_pending(), 0);
                prop_assert_eq!(arena_live_bytes(), base);
                Ok(())
            });
            reclaim_deferred();
            r?;
        }
    }
}
