//! What a training run reports as it goes: the binary draws a progress bar and logs curves to
//! Rerun from these; tests collect them.

/// One optimiser step.
#[derive(Debug, Clone, PartialEq)]
pub struct StepReport {
    /// Epoch (0-based).
    pub epoch: usize,
    /// Optimiser steps taken so far (1 after the first).
    pub step: usize,
    /// Steps the run will take.
    pub total_steps: usize,
    /// Training loss of the batch.
    pub loss: f32,
    /// The learning rate the step used.
    pub lr: f64,
    /// Samples in the batch.
    pub samples: usize,
    /// Seconds the step took.
    pub seconds: f64,
}

/// The end of an epoch.
#[derive(Debug, Clone, PartialEq)]
pub struct EpochReport {
    /// Epoch (0-based).
    pub epoch: usize,
    /// Mean training loss over the epoch.
    pub train_loss: f64,
    /// Validation loss.
    pub val_loss: f64,
    /// Per-sample validation accuracy (the estimator).
    pub val_accuracy: Option<f64>,
    /// Validation confusion matrix, rows true material, columns predicted (the estimator).
    pub confusion: Option<Vec<Vec<usize>>>,
    /// The checkpoint written at the end of this epoch, if any.
    pub checkpoint: Option<std::path::PathBuf>,
}

/// A sink for training reports.
pub trait Progress {
    /// After every optimiser step.
    fn step(&mut self, report: &StepReport);
    /// After every epoch.
    fn epoch(&mut self, report: &EpochReport);
    /// A line for the operator.
    fn message(&mut self, line: &str);
}

/// Reports kept in memory (tests), or dropped.
#[derive(Debug, Clone, Default)]
pub struct Collected {
    /// Every step.
    pub steps: Vec<StepReport>,
    /// Every epoch.
    pub epochs: Vec<EpochReport>,
    /// Every message.
    pub messages: Vec<String>,
}

impl Progress for Collected {
    fn step(&mut self, report: &StepReport) {
        self.steps.push(report.clone());
    }
    fn epoch(&mut self, report: &EpochReport) {
        self.epochs.push(report.clone());
    }
    fn message(&mut self, line: &str) {
        self.messages.push(line.to_string());
    }
}
