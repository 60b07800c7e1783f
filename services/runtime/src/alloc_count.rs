//! A counting global allocator for the loop processes: it forwards to the system allocator and
//! counts calls per thread, so that a loop thread can measure and report how many allocations it
//! makes per cycle, and can record where the next one comes from ([`trace_next_allocation`]) (the project's own code makes none, `tests/no_alloc.rs` proves it; some
//! iceoryx2 calls do). A thread-local counter: no atomic, no lock, other threads (the stats
//! thread) do not disturb the figure.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

thread_local! {
    static ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
    /// [`trace_next_allocation`] armed this thread.
    static TRACE_NEXT: Cell<bool> = const { Cell::new(false) };
    /// A backtrace is being captured (its own allocations pass through).
    static TRACING: Cell<bool> = const { Cell::new(false) };
}

/// The backtrace of the allocation [`trace_next_allocation`] asked for.
static TRACED: std::sync::Mutex<Option<String>> = std::sync::Mutex::new(None);

#[inline]
fn count() {
    // `try_with`: during thread teardown the counter may already be gone.
    let _ = ALLOCATIONS.try_with(|n| n.set(n.get() + 1));
    if TRACE_NEXT.try_with(Cell::get).unwrap_or(false) {
        trace();
    }
}

/// Records the backtrace of the allocation being made (diagnosis only: it allocates and locks).
#[cold]
fn trace() {
    if TRACING.try_with(Cell::get).unwrap_or(true) {
        return;
    }
    let _ = TRACE_NEXT.try_with(|t| t.set(false));
    let _ = TRACING.try_with(|t| t.set(true));
    let backtrace = std::backtrace::Backtrace::force_capture().to_string();
    if let Ok(mut traced) = TRACED.lock() {
        *traced = Some(backtrace);
    }
    let _ = TRACING.try_with(|t| t.set(false));
}

/// Diagnosis: the next allocation on the calling thread records its backtrace, for
/// [`take_traced_allocation`]. Finds where a loop allocates (the tests do; never armed in a run).
pub fn trace_next_allocation() {
    let _ = TRACE_NEXT.try_with(|t| t.set(true));
}

/// The backtrace recorded since [`trace_next_allocation`], if an allocation came.
pub fn take_traced_allocation() -> Option<String> {
    TRACED.lock().ok().and_then(|mut traced| traced.take())
}

/// Install with `#[global_allocator] static A: CountingAllocator = CountingAllocator;`.
pub struct CountingAllocator;

// SAFETY: every call is forwarded unchanged to the system allocator.
unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count();
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        count();
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count();
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

/// Allocations made by the calling thread so far (0 forever if the allocator is not installed).
#[inline]
pub fn allocations() -> u64 {
    ALLOCATIONS.try_with(Cell::get).unwrap_or(0)
}
