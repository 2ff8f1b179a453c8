//! Training of the method's two networks in candle autograd: the diffusion policy
//! ([`policy`]) and the material estimator ([`estimator`]), from LeRobot v3.0 datasets as
//! `dlo-servo collect` writes them, to checkpoints the runtime loads unchanged (the policy as a
//! LeRobot `pretrained_model/`, the estimator as `estimator.safetensors` + `estimator_meta.json`).
//!
//! The networks are rebuilt here as differentiable graphs ([`graph`]) under the parameter names
//! the runtime's loaders read; the runtime's fast inference kernels stay inference-only, and the
//! tests tie the two paths together (the trained weights give the same outputs through both).
//! Everything random (initialisation, noise, timesteps, crops, dropout, shuffling) comes from a
//! seeded generator, so a run on one thread is repeatable.
//!
//! This crate never touches the robot or the servo.

pub mod batch;
pub mod data;
pub mod epochs;
pub mod error;
pub mod estimator;
pub mod graph;
pub mod optim;
pub mod params;
pub mod policy;
pub mod policy_eval;
pub mod progress;
pub mod run_state;
#[cfg(test)]
mod test_util;

pub use error::{Result, TrainError};

/// Runs `f` on a worker thread of a new rayon pool of `RAYON_NUM_THREADS` threads (one per
/// physical core unless the user said otherwise), so that the thread running the step's serial
/// work is one of the pool's instead of a further thread beside it.
///
/// Called from an ordinary thread, every parallel operation parks the caller while the pool's
/// workers run it, and between operations those workers spin and yield while the caller runs
/// the serial part (candle's element-wise operations, the graph's bookkeeping): on a machine
/// with as many cores as workers, one thread more than cores, competing for them.
pub fn on_compute_threads<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    match rayon::ThreadPoolBuilder::new().build() {
        Ok(pool) => pool.install(f),
        Err(_) => f(),
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_closure_runs_on_a_pool_worker_with_the_pools_threads() {
        let (index, threads) = super::on_compute_threads(|| {
            (rayon::current_thread_index(), rayon::current_num_threads())
        });
        assert!(index.is_some(), "not on a worker thread");
        let expected = std::env::var("RAYON_NUM_THREADS")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
        assert_eq!(threads, expected);
    }
}
