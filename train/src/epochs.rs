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
