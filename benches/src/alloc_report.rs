//! The kernel allocator's owner-allocation time with remote frees pending
//! (`fieldctl-alloc-report`).
//!
//! For each backlog size N: the owner thread (which has claimed the arena) allocates N
//! small blocks, another thread frees them all (each becomes a remote free queued for
//! the owner), then the owner's next allocation is timed. After it the owner makes
//! enough further allocations to work the backlog off, and their mean time is
//! reported too. Repeated for a number of rounds; the allocator is driven through
//! `GlobalAlloc` directly (not installed globally), from `claim_arena` and
//! `KernelAllocator` only, so the same report builds against any version of
//! `fieldctl_kernel::alloc` and before/after figures come from one command.

use std::alloc::{GlobalAlloc, Layout};
use std::fmt::Write as _;
use std::time::Instant;

use fieldctl_kernel::alloc::{KernelAllocator, claim_arena};

/// Settings of one report.
#[derive(Debug, Clone, clap::Args)]
pub struct AllocReportArgs {
    /// Backlog sizes (remote frees pending before the timed allocation).
    #[arg(long, value_delimiter = ',', default_value = "0,1000,50000")]
    pub pending: Vec<usize>,
    /// Rounds per backlog size.
    #[arg(long, default_value_t = 200)]
    pub rounds: usize,
    /// Size of every block, bytes.
    #[arg(long, default_value_t = 24)]
    pub block: usize,
}

/// Figures of one backlog size, ns.
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    pub pending: usize,
    pub rounds: usize,
    /// Time of the first owner allocation after the frees: median, p99, max.
    pub first_p50: u64,
    pub first_p99: u64,
    pub first_max: u64,
    /// Mean time of the allocations that work the backlog off (after the first).
    pub rest_mean: f64,
    /// Allocations made after the first to work it off.
    pub rest_allocs: usize,
}

const A: KernelAllocator = KernelAllocator::new();

fn pct(sorted: &[u64], q: f64) -> u64 {
    if sorted.is_empty() {
        return 0;
    }
    let i = ((sorted.len() as f64 - 1.0) * q).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

fn row(pending: usize, rounds: usize, l: Layout) -> Row {
    let mut firsts = Vec::with_capacity(rounds);
    let (mut rest_ns, mut rest_n) = (0u128, 0usize);
    // Enough owner allocations to return any backlog at 8 per allocation; with a
    // drain-everything allocator the first one returns it all.
    let work_off = pending.div_ceil(8) + 1;
    for _ in 0..rounds {
        // SAFETY: valid layout; every block is freed below with the same layout.
        let blocks: Vec<usize> = (0..pending)
            .map(|_| unsafe { A.alloc(l) } as usize)
            .collect();
        std::thread::scope(|s| {
            s.spawn(|| {
                for &p in &blocks {
                    // SAFETY: allocated above with `l`, given up here.
                    unsafe { A.dealloc(p as *mut u8, l) };
                }
            });
        });
        drop(blocks);
        let t0 = Instant::now();
        // SAFETY: valid layout.
        let p = unsafe { A.alloc(l) };
        let dt = t0.elapsed();
        firsts.push(dt.as_nanos() as u64);
        // SAFETY: `p` came from `A` with `l`.
        unsafe { A.dealloc(p, l) };
        let t0 = Instant::now();
        for _ in 0..work_off {
            // SAFETY: valid layout; freed at once.
            unsafe { A.dealloc(A.alloc(l), l) };
        }
        rest_ns += t0.elapsed().as_nanos();
        rest_n += work_off;
    }
    firsts.sort_unstable();
    Row {
        pending,
        rounds,
        first_p50: pct(&firsts, 0.5),
        first_p99: pct(&firsts, 0.99),
        first_max: firsts.last().copied().unwrap_or(0),
        rest_mean: rest_ns as f64 / rest_n.max(1) as f64,
        rest_allocs: work_off,
    }
}

/// Run the report on the calling thread, which claims the arena.
pub fn run(args: &AllocReportArgs) -> anyhow::Result<(Vec<Row>, String)> {
    anyhow::ensure!(
        claim_arena(),
        "the allocation arena is owned by another thread"
    );
    let l = Layout::from_size_align(args.block.max(1), 8)?;
    // warm-up: touch the pool once
    let _ = row(1000, 3, l);
    let mut rows = Vec::new();
    for &n in &args.pending {
        rows.push(row(n, args.rounds, l));
    }
    let t0 = Instant::now();
    let _ = Instant::now();
    let timer_ns = t0.elapsed().as_nanos();
    let mut out = String::new();
    let _ = writeln!(
        out,
        "# fieldctl-alloc-report: owner allocation with N remote frees pending, {} B blocks, ns (timer overhead ~{timer_ns} ns included)",
        args.block
    );
    let _ = writeln!(
        out,
        "| pending N | rounds | first alloc p50 | p99 | max | then mean per alloc | allocs to work off |"
    );
    let _ = writeln!(out, "|---:|---:|---:|---:|---:|---:|---:|");
    for r in &rows {
        let _ = writeln!(
            out,
            "| {} | {} | {} | {} | {} | {:.0} | {} |",
            r.pending, r.rounds, r.first_p50, r.first_p99, r.first_max, r.rest_mean, r.rest_allocs
        );
    }
    Ok((rows, out))
}
