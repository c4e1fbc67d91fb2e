//! The kernel binary's global allocator: counts allocations of the loop thread and
//! serves them from a preallocated TLSF arena (O(1), bounded time, no syscalls, no
//! locks); every other thread uses the system allocator.
//!
//! Install it in a binary with
//! `#[global_allocator] static A: KernelAllocator = KernelAllocator::new();`.
//!
//! * The loop thread calls [`claim_arena`] once: from then on its allocations come
//!   from a 4 MiB static arena (in `.bss`; `mlockall` locks it with the rest of the
//!   process). Only that thread touches the TLSF, so it needs no lock.
//! * A block of the arena freed by another thread (an object created in the loop and
//!   dropped elsewhere) is pushed onto a lock-free stack and returned to the TLSF by
//!   the owner on its next allocation.
//! * [`thread_allocs`] counts the calling thread's allocations (alloc + realloc), so
//!   the loop measures allocations per cycle without seeing other threads.
//! * An arena that is full falls back to the system allocator and is counted in
//!   [`arena_fallbacks`].

use core::alloc::{GlobalAlloc, Layout};
use core::cell::{Cell, UnsafeCell};
use core::mem::MaybeUninit;
use core::ptr::{NonNull, null_mut};
use core::sync::atomic::{AtomicBool, AtomicPtr, AtomicU64, Ordering};
use std::alloc::System;

use rlsf::Tlsf;

/// Size of the loop thread's arena, bytes.
pub const ARENA_BYTES: usize = 4 << 20;
/// Smallest block handed out from the arena (room for the remote-free link).
const MIN_BLOCK: usize = 16;

type Pool = Tlsf<'static, u32, u16, 20, 16>;

#[repr(C, align(64))]
struct Arena(UnsafeCell<[MaybeUninit<u8>; ARENA_BYTES]>);
// SAFETY: only the owner thread hands the arena's memory to the TLSF (once).
unsafe impl Sync for Arena {}

struct PoolCell(UnsafeCell<Pool>);
// SAFETY: only the owner thread (the one that won `OWNER_TAKEN`) accesses the pool.
unsafe impl Sync for PoolCell {}

static ARENA: Arena = Arena(UnsafeCell::new([MaybeUninit::uninit(); ARENA_BYTES]));
static POOL: PoolCell = PoolCell(UnsafeCell::new(Pool::new()));
static OWNER_TAKEN: AtomicBool = AtomicBool::new(false);
/// Blocks of the arena freed by foreign threads: an intrusive Treiber stack (push by
/// anyone, pop-all by the owner via `swap`, so no ABA).
static REMOTE_FREE: AtomicPtr<RemoteNode> = AtomicPtr::new(null_mut());
static FALLBACKS: AtomicU64 = AtomicU64::new(0);
static ARENA_ALLOCS: AtomicU64 = AtomicU64::new(0);

#[repr(C)]
struct RemoteNode {
    next: *mut RemoteNode,
    align: usize,
}

thread_local! {
    static IS_OWNER: Cell<bool> = const { Cell::new(false) };
    static ALLOCS: Cell<u64> = const { Cell::new(0) };
}

fn arena_range() -> (usize, usize) {
    let start = ARENA.0.get() as usize;
    (start, start + ARENA_BYTES)
}

fn in_arena(p: *mut u8) -> bool {
    let (a, b) = arena_range();
    (a..b).contains(&(p as usize))
}

/// Make the calling thread the arena's owner. Returns false if another thread already
/// owns it (the arena has exactly one owner for the life of the process).
pub fn claim_arena() -> bool {
    if OWNER_TAKEN
        .compare_exchange(false, true, Ordering::AcqRel, Ordering::Acquire)
        .is_err()
    {
        return IS_OWNER.try_with(Cell::get).unwrap_or(false);
    }
    // SAFETY: we just became the only thread that touches POOL and ARENA.
    unsafe {
        let pool = &mut *POOL.0.get();
        let mem = &mut *ARENA.0.get();
        pool.insert_free_block(mem);
    }
    let _ = IS_OWNER.try_with(|c| c.set(true));
    true
}

/// Allocations (alloc + realloc calls) made by the calling thread so far.
pub fn thread_allocs() -> u64 {
    ALLOCS.try_with(Cell::get).unwrap_or(0)
}

/// Allocations the arena could not serve (served by the system allocator instead).
pub fn arena_fallbacks() -> u64 {
    FALLBACKS.load(Ordering::Relaxed)
}

/// Allocations served from the arena.
pub fn arena_allocs() -> u64 {
    ARENA_ALLOCS.load(Ordering::Relaxed)
}

/// Counting, arena-backed global allocator (see the module docs).
pub struct KernelAllocator;

impl KernelAllocator {
    /// The allocator.
    pub const fn new() -> Self {
        Self
    }
}

impl Default for KernelAllocator {
    fn default() -> Self {
        Self::new()
    }
}

fn is_owner() -> bool {
    IS_OWNER.try_with(Cell::get).unwrap_or(false)
}

fn arena_layout(layout: Layout) -> Layout {
    let size = layout.size().max(MIN_BLOCK);
    let align = layout.align().max(core::mem::align_of::<RemoteNode>());
    // Cannot fail: size and align only grew from a valid layout, align stays a power
    // of two and size <= isize::MAX for any layout that fits the arena.
    Layout::from_size_align(size, align).unwrap_or(layout)
}

/// Owner only: give blocks freed by other threads back to the TLSF.
///
/// # Safety
/// Caller is the owner thread.
unsafe fn drain_remote(pool: &mut Pool) {
    let mut p = REMOTE_FREE.swap(null_mut(), Ordering::Acquire);
    while !p.is_null() {
        // SAFETY: every node was written by `dealloc` into a live arena block that
        // nobody else references any more.
        let (next, align) = unsafe { ((*p).next, (*p).align) };
        // SAFETY: the block came from this pool with this alignment.
        unsafe { pool.deallocate(NonNull::new_unchecked(p.cast()), align) };
        p = next;
    }
}

// SAFETY: arena blocks come from a TLSF that only the owner thread touches; all other
// memory comes from `System`. `dealloc` routes by address, so every pointer goes back
// to the allocator it came from. Counters are const-initialised thread locals / atomics
// that never allocate.
unsafe impl GlobalAlloc for KernelAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
        if is_owner() {
            // SAFETY: we are the owner.
            let pool = unsafe { &mut *POOL.0.get() };
            // SAFETY: owner thread.
            unsafe { drain_remote(pool) };
            if let Some(p) = pool.allocate(arena_layout(layout)) {
                ARENA_ALLOCS.fetch_add(1, Ordering::Relaxed);
                return p.as_ptr();
            }
            FALLBACKS.fetch_add(1, Ordering::Relaxed);
        }
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        if !in_arena(ptr) {
            // SAFETY: not an arena block, so it came from System.
            unsafe { System.dealloc(ptr, layout) };
            return;
        }
        let align = arena_layout(layout).align();
        if is_owner() {
            // SAFETY: owner thread; the block came from the pool with this alignment.
            unsafe { (*POOL.0.get()).deallocate(NonNull::new_unchecked(ptr), align) };
            return;
        }
        let node = ptr.cast::<RemoteNode>();
        let mut head = REMOTE_FREE.load(Ordering::Relaxed);
        loop {
            // SAFETY: the block is at least MIN_BLOCK bytes, aligned for RemoteNode,
            // and ours to reuse (the caller gives it up).
            unsafe { node.write(RemoteNode { next: head, align }) };
            match REMOTE_FREE.compare_exchange_weak(
                head,
                node,
                Ordering::Release,
                Ordering::Relaxed,
            ) {
                Ok(_) => return,
                Err(h) => head = h,
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    // The unit-test binary does not install the allocator globally; exercise it
    // through the trait directly.
    #[test]
    fn owner_allocates_from_arena_and_foreign_frees_come_back() {
        let a = KernelAllocator::new();
        let (p, addr) = std::thread::spawn(move || {
            assert!(claim_arena());
            let before = thread_allocs();
            let l = Layout::from_size_align(24, 8).unwrap();
            // SAFETY: valid layout.
            let p = unsafe { KernelAllocator::new().alloc(l) };
            assert!(in_arena(p));
            assert_eq!(thread_allocs(), before + 1);
            // churn: bounded arena reuse
            for _ in 0..10_000 {
                // SAFETY: valid layout; freed at once.
                unsafe {
                    let q = KernelAllocator::new().alloc(l);
                    assert!(in_arena(q));
                    KernelAllocator::new().dealloc(q, l);
                }
            }
            (p as usize, p as usize)
        })
        .join()
        .unwrap();
        // A foreign thread frees an arena block: pushed to the remote stack.
        let l = Layout::from_size_align(24, 8).unwrap();
        // SAFETY: `p` came from `a`'s arena with layout `l`.
        unsafe { a.dealloc(p as *mut u8, l) };
        assert!(!REMOTE_FREE.load(Ordering::Acquire).is_null());
        assert_eq!(addr, p);
        // A non-owner allocation never comes from the arena.
        // SAFETY: valid layout; freed at once.
        unsafe {
            let q = a.alloc(l);
            assert!(!in_arena(q));
            a.dealloc(q, l);
        }
        assert!(!claim_arena(), "the arena has one owner for the process");
    }
}
