//! Fetching memory a pass will soon read into the cache while compute-bound work runs.
//!
//! ResNet18's last stage reads 33.6 MB of weights for 100 M multiply-adds: it waits on memory
//! (one core streams about 14 GB/s from DRAM on this machine, and two cameras' trunks reach it
//! at the same moment), while the stages before it wait on the FMA units and leave the memory
//! bus idle. A [`Prefetch`] lists the regions a pass reads later; while it is [`during`] a
//! closure, the convolution kernels issue a software prefetch for a few of its cache lines at
//! every step of their sums, so the regions are in the last-level cache when their turn comes.
//! Prefetching changes which level of memory a value comes from, never a value.

use std::cell::Cell;
use std::sync::atomic::{AtomicUsize, Ordering};

/// Bytes per cache line.
pub const LINE: usize = 64;

/// Regions to bring into the cache, handed out a few lines at a time.
#[derive(Debug)]
pub struct Prefetch {
    /// Each region's start and its length in lines.
    regions: Vec<(usize, usize)>,
    /// Lines of all regions, in order, handed out so far.
    cursor: AtomicUsize,
    total: usize,
}

impl Prefetch {
    /// The regions, fetched in the order given.
    pub fn new<'a>(regions: impl IntoIterator<Item = &'a [u8]>) -> Self {
        let regions: Vec<(usize, usize)> = regions
            .into_iter()
            .filter(|r| !r.is_empty())
            .map(|r| (r.as_ptr() as usize, r.len().div_ceil(LINE)))
            .collect();
        let total = regions.iter().map(|r| r.1).sum();
        Self {
            regions,
            cursor: AtomicUsize::new(0),
            total,
        }
    }

    #[cfg(test)]
    /// Cache lines not yet handed out.
    pub fn remaining(&self) -> usize {
        self.total
            .saturating_sub(self.cursor.load(Ordering::Relaxed))
    }

    /// Hands out up to `lines` consecutive lines of one region: its address and how many (none
    /// once everything is handed out). Any thread may claim; each line goes out once.
    pub fn claim(&self, lines: usize) -> Option<Lines> {
        let mut at = self.cursor.load(Ordering::Relaxed);
        loop {
            if lines == 0 || at >= self.total {
                return None;
            }
            let (mut start, mut within) = (0, at);
            let mut count = 0;
            for &(region, len) in &self.regions {
                if within < len {
                    // A claim ends at its region's end (regions are not adjacent).
                    (start, count) = (region + within * LINE, lines.min(len - within));
                    break;
                }
                within -= len;
            }
            match self.cursor.compare_exchange_weak(
                at,
                at + count,
                Ordering::Relaxed,
                Ordering::Relaxed,
            ) {
                Ok(_) => return Some(Lines { start, count }),
                Err(now) => at = now,
            }
        }
    }
}

/// `plan`'s next `lines` lines, or none without a plan (or once it is used up).
pub fn claim(plan: Option<&Prefetch>, lines: usize) -> Lines {
    plan.and_then(|p| p.claim(lines)).unwrap_or(Lines::NONE)
}

/// Consecutive cache lines to prefetch.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Lines {
    /// Address of the first.
    pub start: usize,
    /// How many.
    pub count: usize,
}

impl Lines {
    /// Nothing to fetch.
    pub const NONE: Lines = Lines { start: 0, count: 0 };

    /// Requests line `i` (< `count`) into the cache. A prefetch never faults and never changes
    /// memory, so any address is sound; the regions are live for the pass (see [`during`]).
    #[inline(always)]
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    pub fn fetch(self, i: usize) {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: a prefetch is a hint: it reads no value into the program and cannot fault.
        unsafe {
            use std::arch::x86_64::{_MM_HINT_T2, _mm_prefetch};
            _mm_prefetch::<_MM_HINT_T2>((self.start + i * LINE) as *const i8);
        }
        #[cfg(not(target_arch = "x86_64"))]
        let _ = i;
    }
}

thread_local! {
    /// The plan of the pass running on this thread, if any.
    static CURRENT: Cell<*const Prefetch> = const { Cell::new(std::ptr::null()) };
}

/// Runs `f` with `plan` as this thread's prefetch plan (the kernels `f` calls on this thread
/// claim from it), restoring the previous plan afterwards.
pub fn during<R>(plan: &Prefetch, f: impl FnOnce() -> R) -> R {
    struct Restore(*const Prefetch);
    impl Drop for Restore {
        fn drop(&mut self) {
            CURRENT.with(|c| c.set(self.0));
        }
    }
    let _restore = Restore(CURRENT.with(|c| c.replace(plan)));
    f()
}

/// Calls `f` with this thread's current plan (inside [`during`]), or with none.
pub fn with_current<R>(f: impl FnOnce(Option<&Prefetch>) -> R) -> R {
    let p = CURRENT.with(|c| c.get());
    // SAFETY: a non-null pointer was set by `during`, whose `plan` borrow outlives the closure
    // it runs; this call is nested inside that closure on the same thread (the pointer is
    // reset when it returns, even by unwinding).
    f(unsafe { p.as_ref() })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_line_is_handed_out_once_in_order_and_claims_stop_at_region_ends() {
        let a = [0u8; 10 * LINE];
        let b = [0u8; 3 * LINE + 1];
        let plan = Prefetch::new([&a[..], &[][..], &b[..]]);
        assert_eq!(plan.remaining(), 14);
        let first = plan.claim(4).unwrap();
        assert_eq!(
            first,
            Lines {
                start: a.as_ptr() as usize,
                count: 4
            }
        );
        let second = plan.claim(8).unwrap();
        // The rest of `a` only: a claim does not run into the next region.
        assert_eq!(
            second,
            Lines {
                start: a.as_ptr() as usize + 4 * LINE,
                count: 6
            }
        );
        let third = plan.claim(8).unwrap();
        assert_eq!(
            third,
            Lines {
                start: b.as_ptr() as usize,
                count: 4
            }
        );
        assert_eq!(plan.claim(1), None);
        assert_eq!(plan.remaining(), 0);
    }

    #[test]
    fn the_plan_is_current_only_during_its_closure_and_nests() {
        let outer = Prefetch::new([&[0u8; 64][..]]);
        let inner = Prefetch::new([&[0u8; 128][..]]);
        with_current(|p| assert!(p.is_none()));
        during(&outer, || {
            with_current(|p| assert_eq!(p.unwrap().remaining(), 1));
            during(&inner, || {
                with_current(|p| assert_eq!(p.unwrap().remaining(), 2))
            });
            with_current(|p| assert_eq!(p.unwrap().remaining(), 1));
        });
        with_current(|p| assert!(p.is_none()));
    }
}
