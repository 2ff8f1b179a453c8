//! A counting global allocator for the zero-allocation tests: it counts the allocations made on
//! the calling thread while [`counting`] runs a closure (other threads, such as a simulator's,
//! allocate as they like). Include with `#[path = "support/counting_alloc.rs"] mod counting_alloc;`
//! in a test binary that holds nothing else that must not be counted.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicU64, Ordering};

struct Counting;

static ALLOCATIONS: AtomicU64 = AtomicU64::new(0);
thread_local! {
    static ACTIVE: Cell<bool> = const { Cell::new(false) };
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if ACTIVE.with(Cell::get) {
            ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if ACTIVE.with(Cell::get) {
            ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Runs `f`, counting this thread's allocations; returns its result and the count.
pub fn counting<R>(f: impl FnOnce() -> R) -> (R, u64) {
    let before = ALLOCATIONS.load(Ordering::Relaxed);
    ACTIVE.with(|c| c.set(true));
    let r = f();
    ACTIVE.with(|c| c.set(false));
    (r, ALLOCATIONS.load(Ordering::Relaxed) - before)
}

/// Runs `f` without counting (for diagnostics inside a counted region).
#[allow(dead_code)]
pub fn not_counting<R>(f: impl FnOnce() -> R) -> R {
    let was = ACTIVE.with(|c| c.replace(false));
    let r = f();
    ACTIVE.with(|c| c.set(was));
    r
}
