//! The kernel binary's global allocator: counts allocations of the loop thread and
//! serves them from a preallocated TLSF arena (bounded time, no syscalls, no locks,
//! no call into the system allocator on the loop thread); every other thread uses the
//! system allocator.
//!
//! Install it in a binary with
//! `#[global_allocator] static A: KernelAllocator = KernelAllocator::new();`.
//!
//! * The loop thread calls [`claim_arena`]: from then on its allocations come from a
//!   4 MiB static arena (in `.bss`; `mlockall` locks it with the rest of the process).
//!   Only the owner touches the TLSF, so it needs no lock. The arena has one owner at
//!   a time: [`release_arena`] gives it up, and so does the end of the owner thread
//!   (a thread-local guard), after which another thread may claim it and inherits the
//!   pool as it is (blocks still live stay valid and are freed as remote frees).
//! * A block of the arena freed by another thread (an object created in the loop and
//!   dropped elsewhere) is pushed onto a lock-free stack. The owner returns **at most
//!   [`DRAIN_PER_ALLOC`] of them to the TLSF per allocation** (it takes the whole stack
//!   with one `swap` into a private backlog and works it off in bounded steps), so an
//!   owner allocation costs one TLSF allocation plus at most `DRAIN_PER_ALLOC` TLSF
//!   frees however many remote frees are pending; the rest stay queued.
//! * A block of the system allocator that the owner frees (allocated by another
//!   thread, or an arena fallback) is not handed to `free` on the loop thread: it is
//!   pushed onto a deferred list (one CAS) and counted ([`deferred_frees`],
//!   [`thread_deferred_frees`]); a non-RT thread calls [`reclaim_deferred`]
//!   periodically (the kernel's reporter thread does, every 20 ms) to free them.
//! * [`thread_allocs`] counts the calling thread's allocations (alloc + realloc), so
//!   the loop measures allocations per cycle without seeing other threads.
//! * An owner allocation the arena cannot serve (arena full) falls back to the system
//!   allocator - the one system-allocator call the owner can make - and is counted in
//!   [`arena_fallbacks`] (whole process, every phase) and [`thread_fallbacks`] (the
//!   calling thread; the kernel loop sums it over its steady-state cycles only).
//!
//! Every block of the system allocator handed out through [`KernelAllocator`] is at
//! least [`SYS_MIN_BLOCK`] bytes and 8-aligned (the layout is rounded up the same way
//! on alloc, realloc and dealloc), so a deferred block always has room for its link.

use core::alloc::{GlobalAlloc, Layout};
use core::cell::{Cell, UnsafeCell};
use core::mem::MaybeUninit;
use core::ptr::{NonNull, null_mut};
use core::sync::atomic::{AtomicBool, AtomicPtr, AtomicU64, AtomicUsize, Ordering};
use std::alloc::System;

use rlsf::Tlsf;

/// Size of the loop thread's arena, bytes (512 KiB under Miri, which tracks every byte).
pub const ARENA_BYTES: usize = if cfg!(miri) { 512 << 10 } else { 4 << 20 };
/// Remote frees the owner returns to the TLSF per allocation, at most (the bound of
/// the drain: an owner allocation is one TLSF allocation plus at most this many TLSF
/// frees).
pub const DRAIN_PER_ALLOC: usize = 8;
/// Smallest block handed out from the arena (room for the remote-free link).
const MIN_BLOCK: usize = core::mem::size_of::<RemoteNode>();
/// Smallest block requested from the system allocator (room for the deferred link).
pub const SYS_MIN_BLOCK: usize = core::mem::size_of::<DeferredNode>();

type Pool = Tlsf<'static, u32, u16, 20, 16>;

#[repr(C, align(64))]
struct Arena(UnsafeCell<[MaybeUninit<u8>; ARENA_BYTES]>);
// SAFETY: only the owner thread hands the arena's memory to the TLSF (once, guarded
// by `OwnerState::inserted`); afterwards the arena is reached only through blocks the
// TLSF handed out.
unsafe impl Sync for Arena {}

/// What only the current owner touches.
struct OwnerState {
    pool: Pool,
    /// Remote frees taken off `REMOTE_FREE`, not yet returned to the pool.
    backlog: *mut RemoteNode,
    /// The arena was given to the pool (by the first owner).
    inserted: bool,
}

struct OwnerCell(UnsafeCell<OwnerState>);
// SAFETY: only the owner thread (the one that set `OWNER_TAKEN` and has `IS_OWNER`)
// accesses the state; ownership moves through `OWNER_TAKEN` (Release on give-up,
// Acquire on claim), so the next owner sees everything the previous one wrote.
unsafe impl Sync for OwnerCell {}

static ARENA: Arena = Arena(UnsafeCell::new([MaybeUninit::uninit(); ARENA_BYTES]));
static OWNER: OwnerCell = OwnerCell(UnsafeCell::new(OwnerState {
    pool: Pool::new(),
    backlog: null_mut(),
    inserted: false,
}));
static OWNER_TAKEN: AtomicBool = AtomicBool::new(false);
/// Blocks of the arena freed by foreign threads: an intrusive Treiber stack (push by
/// anyone, take-all by the owner via `swap`, so no ABA).
static REMOTE_FREE: AtomicPtr<RemoteNode> = AtomicPtr::new(null_mut());
/// System blocks the owner freed: pushed by the owner, taken all at once by
/// `reclaim_deferred` via `swap` (no ABA).
static DEFERRED: AtomicPtr<DeferredNode> = AtomicPtr::new(null_mut());
static FALLBACKS: AtomicU64 = AtomicU64::new(0);
static ARENA_ALLOCS: AtomicU64 = AtomicU64::new(0);
static REMOTE_PUSHED: AtomicU64 = AtomicU64::new(0);
static REMOTE_RETURNED: AtomicU64 = AtomicU64::new(0);
static DEFERRED_PUSHED: AtomicU64 = AtomicU64::new(0);
static DEFERRED_RECLAIMED: AtomicU64 = AtomicU64::new(0);
/// Bytes (rounded layout sizes) of arena blocks handed out and not yet returned to
/// the pool. Written by the owner only.
static ARENA_LIVE: AtomicUsize = AtomicUsize::new(0);

/// The link written into an arena block freed by a foreign thread.
#[repr(C)]
struct RemoteNode {
    next: *mut RemoteNode,
    /// `size << 6 | log2(align)` of the block's arena layout (arena sizes < 2^22).
    packed: usize,
}

/// The link written into a system block freed by the owner.
#[repr(C)]
struct DeferredNode {
    next: *mut DeferredNode,
    size: usize,
    align: usize,
}

/// Gives the arena up when the owner thread ends.
struct OwnerGuard {
    armed: Cell<bool>,
}

impl Drop for OwnerGuard {
    fn drop(&mut self) {
        if self.armed.replace(false) {
            give_up();
        }
    }
}

thread_local! {
    static IS_OWNER: Cell<bool> = const { Cell::new(false) };
    static ALLOCS: Cell<u64> = const { Cell::new(0) };
    static THREAD_FALLBACKS: Cell<u64> = const { Cell::new(0) };
    static THREAD_DEFERRED: Cell<u64> = const { Cell::new(0) };
    static GUARD: OwnerGuard = const { OwnerGuard { armed: Cell::new(false) } };
}

fn arena_range() -> (usize, usize) {
    let start = ARENA.0.get() as usize;
    (start, start + ARENA_BYTES)
}

fn in_arena(p: *mut u8) -> bool {
    let (a, b) = arena_range();
    (a..b).contains(&(p as usize))
}

fn bump(c: &'static std::thread::LocalKey<Cell<u64>>) {
    let _ = c.try_with(|c| c.set(c.get() + 1));
}

/// Make the calling thread the arena's owner. Returns true if it is the owner (now or
/// already), false if another thread owns it. The first claim gives the arena to the
/// TLSF; a later owner (after [`release_arena`] or the end of the previous owner's
/// thread) inherits the pool with its live blocks and queued frees.
///
/// Call it outside allocation-sensitive code: the first claim on a thread registers a
/// thread-local destructor, which may allocate.
pub fn claim_arena() -> bool {
    if is_owner() {
        return true;
    }
    if OWNER_TAKEN
        .compare_exchange(false, true, Ordering::AcqRel, Ordering::Acquire)
        .is_err()
    {
        return false;
    }
    // Arm the guard before becoming owner: touching it may allocate (destructor
    // registration), and that allocation must not come from a half-set-up arena.
    if GUARD.try_with(|g| g.armed.set(true)).is_err() {
        // The thread is ending: it cannot be released at its end, so do not own.
        OWNER_TAKEN.store(false, Ordering::Release);
        return false;
    }
    // SAFETY: we won `OWNER_TAKEN`, so we are the only thread that touches OWNER; the
    // arena is inserted once (`inserted`) and never referenced otherwise.
    unsafe {
        let st = &mut *OWNER.0.get();
        if !st.inserted {
            st.pool.insert_free_block(&mut *ARENA.0.get());
            st.inserted = true;
        }
    }
    let _ = IS_OWNER.try_with(|c| c.set(true));
    true
}

/// Give the arena up if the calling thread owns it (returns whether it did). Its
/// arena blocks stay valid; freed later they go back as remote frees.
pub fn release_arena() -> bool {
    if !is_owner() {
        return false;
    }
    let _ = GUARD.try_with(|g| g.armed.set(false));
    give_up();
    true
}

fn give_up() {
    let _ = IS_OWNER.try_with(|c| c.set(false));
    OWNER_TAKEN.store(false, Ordering::Release);
}

/// Allocations (alloc + realloc calls) made by the calling thread so far.
pub fn thread_allocs() -> u64 {
    ALLOCS.try_with(Cell::get).unwrap_or(0)
}

/// Owner allocations the arena could not serve (served by the system allocator
/// instead), whole process since start, every phase (warm-up and stop included).
pub fn arena_fallbacks() -> u64 {
    FALLBACKS.load(Ordering::Relaxed)
}

/// Arena fallbacks made by the calling thread so far.
pub fn thread_fallbacks() -> u64 {
    THREAD_FALLBACKS.try_with(Cell::get).unwrap_or(0)
}

/// Allocations served from the arena.
pub fn arena_allocs() -> u64 {
    ARENA_ALLOCS.load(Ordering::Relaxed)
}

/// System blocks an owner freed and deferred to [`reclaim_deferred`], since start.
pub fn deferred_frees() -> u64 {
    DEFERRED_PUSHED.load(Ordering::Relaxed)
}

/// Deferred system blocks freed by [`reclaim_deferred`], since start.
pub fn reclaimed_frees() -> u64 {
    DEFERRED_RECLAIMED.load(Ordering::Relaxed)
}

/// System blocks the calling thread freed while owner (deferred, not freed here).
pub fn thread_deferred_frees() -> u64 {
    THREAD_DEFERRED.try_with(Cell::get).unwrap_or(0)
}

/// Arena blocks freed by foreign threads and not yet returned to the pool.
pub fn remote_pending() -> u64 {
    // Returned first: every returned block was pushed before, so the later load of
    // `REMOTE_PUSHED` is at least as large.
    let returned = REMOTE_RETURNED.load(Ordering::Acquire);
    REMOTE_PUSHED
        .load(Ordering::Acquire)
        .saturating_sub(returned)
}

/// Arena blocks returned to the pool from the remote-free stack, since start.
pub fn remote_returned() -> u64 {
    REMOTE_RETURNED.load(Ordering::Relaxed)
}

/// Bytes of arena blocks handed out and not returned to the pool (sizes of the
/// rounded layouts; 0 when every block is back).
pub fn arena_live_bytes() -> usize {
    ARENA_LIVE.load(Ordering::Relaxed)
}

/// Free, on the calling (non-RT) thread, every system block an owner deferred.
/// Returns how many it freed; does nothing (returns 0) on the arena's owner, which
/// must not call the system allocator.
pub fn reclaim_deferred() -> usize {
    if is_owner() {
        return 0;
    }
    let mut p = DEFERRED.swap(null_mut(), Ordering::Acquire);
    let mut n = 0;
    while !p.is_null() {
        // SAFETY: every node was written by the owner's `dealloc` into a system block
        // that nobody references any more; the swap made the list ours.
        let DeferredNode { next, size, align } = unsafe { p.read() };
        // SAFETY: the block came from `System` with exactly this (rounded) layout,
        // recorded when it was deferred.
        unsafe { System.dealloc(p.cast(), Layout::from_size_align_unchecked(size, align)) };
        n += 1;
        p = next;
    }
    DEFERRED_RECLAIMED.fetch_add(n as u64, Ordering::Relaxed);
    n
}

/// Owner only: return up to `max` queued remote frees to the pool (all of them with
/// `usize::MAX`, unbounded: not for the loop). Returns how many it returned; 0 on a
/// thread that is not the owner. Allocations do this with [`DRAIN_PER_ALLOC`].
pub fn return_remote_frees(max: usize) -> usize {
    if !is_owner() {
        return 0;
    }
    // SAFETY: we are the owner, and no other reference to the state is live (this is
    // not called from inside the allocator).
    unsafe { drain_remote(&mut *OWNER.0.get(), max) }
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

/// The layout a system block is requested and freed with: at least a
/// `DeferredNode`, aligned for one.
fn sys_layout(layout: Layout) -> Layout {
    let size = layout.size().max(SYS_MIN_BLOCK);
    let align = layout.align().max(core::mem::align_of::<DeferredNode>());
    // Cannot fail for a layout the caller could allocate (see `arena_layout`).
    Layout::from_size_align(size, align).unwrap_or(layout)
}

/// Owner only: return up to `max` remote frees to the pool.
///
/// # Safety
/// Caller is the owner thread and `st` is the owner state.
unsafe fn drain_remote(st: &mut OwnerState, max: usize) -> usize {
    let mut n = 0;
    while n < max {
        if st.backlog.is_null() {
            if REMOTE_FREE.load(Ordering::Relaxed).is_null() {
                break;
            }
            st.backlog = REMOTE_FREE.swap(null_mut(), Ordering::Acquire);
            continue;
        }
        let p = st.backlog;
        // SAFETY: every node was written by `dealloc` into a live arena block that
        // nobody else references any more; the swap made it ours.
        let RemoteNode { next, packed } = unsafe { p.read() };
        st.backlog = next;
        let (size, align) = (packed >> 6, 1usize << (packed & 63));
        // SAFETY: the block came from this pool with this (arena) alignment.
        unsafe { st.pool.deallocate(NonNull::new_unchecked(p.cast()), align) };
        ARENA_LIVE.fetch_sub(size, Ordering::Relaxed);
        n += 1;
    }
    if n > 0 {
        REMOTE_RETURNED.fetch_add(n as u64, Ordering::Release);
    }
    n
}

impl KernelAllocator {
    /// `alloc` without counting (shared by `alloc` and `realloc`).
    ///
    /// # Safety
    /// The `GlobalAlloc::alloc` contract.
    unsafe fn alloc_uncounted(&self, layout: Layout) -> *mut u8 {
        if is_owner() {
            // SAFETY: we are the owner; this is the only live reference to the state
            // (the allocator does not re-enter itself).
            let st = unsafe { &mut *OWNER.0.get() };
            // SAFETY: owner thread, owner state.
            unsafe { drain_remote(st, DRAIN_PER_ALLOC) };
            let l = arena_layout(layout);
            if let Some(p) = st.pool.allocate(l) {
                ARENA_ALLOCS.fetch_add(1, Ordering::Relaxed);
                ARENA_LIVE.fetch_add(l.size(), Ordering::Relaxed);
                return p.as_ptr();
            }
            FALLBACKS.fetch_add(1, Ordering::Relaxed);
            bump(&THREAD_FALLBACKS);
        }
        // SAFETY: same contract as the caller's; the rounded layout is non-zero.
        unsafe { System.alloc(sys_layout(layout)) }
    }
}

// SAFETY: arena blocks come from a TLSF that only the owner thread touches; all other
// memory comes from `System` with `sys_layout`. `dealloc` routes by address, so every
// pointer goes back to the allocator it came from (arena blocks freed elsewhere via
// the remote stack, system blocks freed by the owner via the deferred list). Counters
// are const-initialised thread locals / atomics that never allocate.
unsafe impl GlobalAlloc for KernelAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        bump(&ALLOCS);
        // SAFETY: same contract.
        unsafe { self.alloc_uncounted(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        if !in_arena(ptr) {
            let sl = sys_layout(layout);
            if !is_owner() {
                // SAFETY: not an arena block, so it came from System with `sl`.
                unsafe { System.dealloc(ptr, sl) };
                return;
            }
            // The owner never calls `free`: defer the block to `reclaim_deferred`.
            let node = ptr.cast::<DeferredNode>();
            let mut head = DEFERRED.load(Ordering::Relaxed);
            loop {
                // SAFETY: the block is at least SYS_MIN_BLOCK bytes, aligned for a
                // DeferredNode (`sys_layout`), and ours to reuse.
                unsafe {
                    node.write(DeferredNode {
                        next: head,
                        size: sl.size(),
                        align: sl.align(),
                    })
                };
                match DEFERRED.compare_exchange_weak(
                    head,
                    node,
                    Ordering::Release,
                    Ordering::Relaxed,
                ) {
                    Ok(_) => break,
                    Err(h) => head = h,
                }
            }
            DEFERRED_PUSHED.fetch_add(1, Ordering::Relaxed);
            bump(&THREAD_DEFERRED);
            return;
        }
        let l = arena_layout(layout);
        if is_owner() {
            // SAFETY: owner thread; the block came from the pool with this alignment.
            unsafe {
                (*OWNER.0.get())
                    .pool
                    .deallocate(NonNull::new_unchecked(ptr), l.align())
            };
            ARENA_LIVE.fetch_sub(l.size(), Ordering::Relaxed);
            return;
        }
        let node = ptr.cast::<RemoteNode>();
        let packed = (l.size() << 6) | l.align().trailing_zeros() as usize;
        // Counted before the push so `remote_pending` never underflows.
        REMOTE_PUSHED.fetch_add(1, Ordering::Release);
        let mut head = REMOTE_FREE.load(Ordering::Relaxed);
        loop {
            // SAFETY: the block is at least MIN_BLOCK bytes, aligned for RemoteNode,
            // and ours to reuse (the caller gives it up).
            unsafe { node.write(RemoteNode { next: head, packed }) };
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

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        bump(&ALLOCS);
        if !in_arena(ptr) && !is_owner() {
            // A system block on a foreign thread: the system's own realloc, with the
            // layouts rounded as on alloc/dealloc.
            // SAFETY: `ptr` came from System with `sys_layout(layout)`; the new block's
            // layout is `sys_layout` of the new one (same align, size rounded up).
            return unsafe { System.realloc(ptr, sys_layout(layout), new_size.max(SYS_MIN_BLOCK)) };
        }
        // SAFETY: the caller guarantees `new_size`, rounded up to `layout.align()`,
        // does not overflow isize, so this is a valid layout.
        let new_layout = unsafe { Layout::from_size_align_unchecked(new_size, layout.align()) };
        // SAFETY: valid, non-zero layout.
        let new = unsafe { self.alloc_uncounted(new_layout) };
        if !new.is_null() {
            // SAFETY: both blocks are valid for the smaller size and do not overlap
            // (`ptr` is still allocated); then `ptr` is freed with its own layout.
            unsafe {
                core::ptr::copy_nonoverlapping(ptr, new, layout.size().min(new_size));
                self.dealloc(ptr, layout);
            }
        }
        new
    }
}

#[cfg(test)]
mod tests;
