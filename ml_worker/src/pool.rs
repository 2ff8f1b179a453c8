//! Where a model call runs: on a thread of rayon's global pool (candle's too), which the worker
//! pins beside itself ([`crate::worker::init_compute_pool`]).

/// Runs `f` on a thread of the pool (at once when the caller is one), so every product inside
/// it hands its tasks to the pool's queues directly. Called from any other thread, each
/// parallel product instead injects its tasks and sleeps until a pool thread wakes to take
/// them: tens of µs per product in this VM, and a U-Net step makes dozens. The caller blocks
/// until `f` returns.
pub fn on_pool<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    if rayon::current_thread_index().is_some() {
        f()
    } else {
        rayon::scope(|_| f())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_call_runs_on_a_pool_thread_from_outside_and_in_place_from_inside() {
        assert_eq!(rayon::current_thread_index(), None);
        let outer = on_pool(|| {
            let inner = on_pool(|| std::thread::current().id());
            assert_eq!(inner, std::thread::current().id(), "nested calls stay put");
            rayon::current_thread_index()
        });
        assert!(outer.is_some(), "ran on a pool thread");
    }
}
