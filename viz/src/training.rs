//! Training curves in Rerun, on a `step` timeline (optimiser steps):
//!
//! | entity | type | what |
//! |---|---|---|
//! | `train/loss` | Scalars | the batch's training loss, every step |
//! | `train/lr` | Scalars | the learning rate the step used |
//! | `train/epoch_loss` | Scalars | the epoch's mean training loss |
//! | `val/loss` | Scalars | the validation loss after each epoch |
//! | `val/accuracy` | Scalars | per-sample validation accuracy (the estimator) |
//! | `val/confusion` | TextLog | the validation confusion matrix (rows true, columns predicted) |
//! | `train/info` | TextLog | the run's settings and messages |

use rerun::{RecordingStream, Scalars, TextLog};

use crate::sink::VizError;

fn rerun_err(e: impl std::fmt::Display) -> VizError {
    VizError::Rerun(e.to_string())
}

/// One epoch's figures.
#[derive(Debug, Clone, PartialEq)]
pub struct EpochFigures<'a> {
    /// Mean training loss.
    pub train_loss: f64,
    /// Validation loss.
    pub val_loss: f64,
    /// Validation accuracy, where the network classifies.
    pub val_accuracy: Option<f64>,
    /// Class names and the confusion matrix, where the network classifies.
    pub confusion: Option<(&'a [&'a str], &'a [Vec<usize>])>,
}

/// The curves of one training run.
pub struct TrainingLog {
    rec: RecordingStream,
}

impl std::fmt::Debug for TrainingLog {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("TrainingLog")
    }
}

impl TrainingLog {
    /// Logs into `rec`.
    pub fn new(rec: RecordingStream) -> Self {
        Self { rec }
    }

    /// A line of text (settings, messages).
    pub fn message(&self, line: &str) -> Result<(), VizError> {
        self.rec
            .log("train/info", &TextLog::new(line.to_string()))
            .map_err(rerun_err)
    }

    /// One optimiser step.
    pub fn step(&self, step: usize, loss: f32, lr: f64) -> Result<(), VizError> {
        self.rec.set_time_sequence("step", step as i64);
        self.rec
            .log("train/loss", &Scalars::new([loss as f64]))
            .map_err(rerun_err)?;
        self.rec
            .log("train/lr", &Scalars::new([lr]))
            .map_err(rerun_err)
    }

    /// The end of an epoch, at optimiser step `step`.
    pub fn epoch(&self, step: usize, f: &EpochFigures) -> Result<(), VizError> {
        self.rec.set_time_sequence("step", step as i64);
        self.rec
            .log("train/epoch_loss", &Scalars::new([f.train_loss]))
            .map_err(rerun_err)?;
        self.rec
            .log("val/loss", &Scalars::new([f.val_loss]))
            .map_err(rerun_err)?;
        if let Some(a) = f.val_accuracy {
            self.rec
                .log("val/accuracy", &Scalars::new([a]))
                .map_err(rerun_err)?;
        }
        if let Some((names, m)) = f.confusion {
            self.rec
                .log("val/confusion", &TextLog::new(confusion_text(names, m)))
                .map_err(rerun_err)?;
        }
        Ok(())
    }

    /// Flushes what was logged.
    pub fn flush(&self) {
        let _ = self.rec.flush_blocking();
    }
}

/// A confusion matrix as aligned text, rows the true class.
pub fn confusion_text(names: &[&str], m: &[Vec<usize>]) -> String {
    let w = names.iter().map(|n| n.len()).max().unwrap_or(4).max(5);
    let mut s = format!("{:>w$} |", "true\\pred");
    for n in names {
        s += &format!(" {n:>w$}");
    }
    for (name, row) in names.iter().zip(m) {
        s += &format!("\n{name:>w$} |");
        for v in row {
            s += &format!(" {v:>w$}");
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn confusion_text_has_a_row_per_class() {
        let t = confusion_text(&["a", "bb"], &[vec![3, 1], vec![0, 4]]);
        let lines: Vec<&str> = t.lines().collect();
        assert_eq!(lines.len(), 3);
        assert!(lines[1].trim_start().starts_with("a |"));
        assert!(lines[2].ends_with("4"));
    }
}
