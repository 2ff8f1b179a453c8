//! The epoch loop both trainers share: each epoch shuffles the training windows with its own
//! seeded generator (so a resumed run draws what an uninterrupted one would), takes batches
//! until the step budget is spent, steps AdamW on the cosine schedule after its warm-up, keeps
//! the EMA of the weights where asked, stops a diverged run before anything is saved, reports
//! every step, and hands each finished epoch to the trainer (validation, checkpoint, report).

use candle_core::{Tensor, Var};
use rand::rngs::StdRng;
use rand::seq::SliceRandom;

use crate::batch::Window;
use crate::error::{Result, TrainError};
use crate::optim::{AdamW, Ema, cosine_with_warmup};
use crate::progress::{Progress, StepReport};
use crate::run_state::epoch_rng;

/// How the epochs run.
#[derive(Debug, Clone, Copy)]
pub struct EpochPlan {
    /// Seed of the epochs' generators.
    pub seed: u64,
    /// Windows per batch.
    pub batch_size: usize,
    /// Epochs `first..end` run (fewer when the budget ends first).
    pub first: usize,
    /// See `first`.
    pub end: usize,
    /// The optimiser steps of the whole run; the cosine schedule ends with them.
    pub total_steps: usize,
    /// Peak learning rate.
    pub lr: f64,
    /// Linear warm-up steps.
    pub warmup_steps: usize,
    /// Whether the EMA is updated after every step.
    pub use_ema: bool,
    /// Batches in one epoch.
    pub steps_per_epoch: usize,
}

/// What a trainer's settings say of its epochs, before the windows are counted.
#[derive(Debug, Clone, Copy)]
pub struct EpochSettings {
    /// Seed of the epochs' generators.
    pub seed: u64,
    /// Windows per batch.
    pub batch_size: usize,
    /// Epochs the run is planned for (the cosine schedule spans them unless `max_steps` ends
    /// it first).
    pub epochs: usize,
    /// A step budget that ends the run (and its schedule) before the epochs do.
    pub max_steps: Option<usize>,
    /// Stop after this many epochs without shortening the schedule (a run done in slices).
    pub stop_after_epochs: Option<usize>,
    /// Peak learning rate.
    pub lr: f64,
    /// Linear warm-up steps.
    pub warmup_steps: usize,
    /// Whether the EMA is updated after every step.
    pub use_ema: bool,
}

impl EpochPlan {
    /// The plan for `n_windows` training windows, starting at epoch `first` (0, or where a
    /// resumed run left off): every epoch takes all windows in batches, and the run's steps are
    /// the epochs' or the budget's, whichever is fewer.
    pub fn new(s: &EpochSettings, n_windows: usize, first: usize) -> Self {
        let steps_per_epoch = n_windows.div_ceil(s.batch_size.max(1));
        let total_steps = s
            .max_steps
            .unwrap_or(usize::MAX)
            .min(steps_per_epoch * s.epochs);
        Self {
            seed: s.seed,
            batch_size: s.batch_size,
            first,
            end: s.stop_after_epochs.unwrap_or(s.epochs).min(s.epochs),
            total_steps,
            lr: s.lr,
            warmup_steps: s.warmup_steps,
            use_ema: s.use_ema,
            steps_per_epoch,
        }
    }
}

/// What a finished epoch hands back.
#[derive(Debug, Clone, Copy)]
pub struct EpochEnd {
    /// The epoch (from 0).
    pub epoch: usize,
    /// Its mean training loss.
    pub train_loss: f64,
    /// Whether it is the run's last (the epochs or the budget ended).
    pub last: bool,
}

/// The optimiser state a finished epoch sees (for checkpoints and resumption).
pub struct Trained<'a> {
    /// The optimiser (its step count).
    pub opt: &'a AdamW,
    /// The EMA of the weights.
    pub ema: &'a Ema,
}

/// Runs the epochs of `plan` over `windows`: `loss(batch, rng)` gives one batch's loss (the
/// generator draws its crops, noise and dropout), `end_of_epoch` validates and saves.
#[allow(clippy::too_many_arguments)]
pub fn run_epochs(
    plan: &EpochPlan,
    windows: &[Window],
    vars: &[(String, Var)],
    opt: &mut AdamW,
    ema: &mut Ema,
    progress: &mut dyn Progress,
    mut loss: impl FnMut(&[Window], &mut StdRng) -> Result<Tensor>,
    mut end_of_epoch: impl FnMut(EpochEnd, Trained, &mut dyn Progress) -> Result<()>,
) -> Result<()> {
    for epoch in plan.first..plan.end {
        if opt.steps() >= plan.total_steps {
            break;
        }
        let mut rng = epoch_rng(plan.seed, epoch);
        let mut order = windows.to_vec();
        order.shuffle(&mut rng);
        let (mut sum, mut n) = (0.0, 0usize);
        for chunk in order.chunks(plan.batch_size) {
            if opt.steps() >= plan.total_steps {
                break;
            }
            let t = std::time::Instant::now();
            let l = loss(chunk, &mut rng)?;
            let value = l.to_scalar::<f32>()?;
            if !value.is_finite() {
                return Err(TrainError::Diverged {
                    step: opt.steps(),
                    value,
                });
            }
            let grads = l.backward()?;
            let lr = plan.lr * cosine_with_warmup(opt.steps(), plan.warmup_steps, plan.total_steps);
            opt.step(&grads, lr)?;
            if plan.use_ema {
                ema.update(vars)?;
            }
            sum += value as f64;
            n += 1;
            progress.step(&StepReport {
                epoch,
                step: opt.steps(),
                total_steps: plan.total_steps,
                loss: value,
                lr,
                samples: chunk.len(),
                seconds: t.elapsed().as_secs_f64(),
            });
        }
        let end = EpochEnd {
            epoch,
            train_loss: sum / n.max(1) as f64,
            last: epoch + 1 == plan.end || opt.steps() >= plan.total_steps,
        };
        end_of_epoch(end, Trained { opt, ema }, progress)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn settings() -> EpochSettings {
        EpochSettings {
            seed: 1,
            batch_size: 32,
            epochs: 10,
            max_steps: None,
            stop_after_epochs: None,
            lr: 1e-4,
            warmup_steps: 5,
            use_ema: true,
        }
    }

    #[test]
    fn the_last_partial_batch_is_a_step_and_the_epochs_set_the_budget() {
        let plan = EpochPlan::new(&settings(), 65, 0);
        assert_eq!(plan.steps_per_epoch, 3);
        assert_eq!(plan.total_steps, 30);
        assert_eq!((plan.first, plan.end), (0, 10));
    }

    #[test]
    fn a_step_budget_ends_the_schedule_and_a_stop_only_the_epochs() {
        let budget = EpochPlan::new(
            &EpochSettings {
                max_steps: Some(7),
                ..settings()
            },
            64,
            0,
        );
        assert_eq!(budget.total_steps, 7);
        let sliced = EpochPlan::new(
            &EpochSettings {
                stop_after_epochs: Some(4),
                ..settings()
            },
            64,
            2,
        );
        assert_eq!(
            sliced.total_steps, 20,
            "the schedule still spans all 10 epochs"
        );
        assert_eq!((sliced.first, sliced.end), (2, 4));
        let beyond = EpochPlan::new(
            &EpochSettings {
                stop_after_epochs: Some(40),
                ..settings()
            },
            64,
            0,
        );
        assert_eq!(beyond.end, 10);
    }
}
