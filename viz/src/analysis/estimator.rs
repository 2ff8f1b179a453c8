//! The estimator scored against a run's ground-truth material: accuracy per time window and a
//! confusion matrix over every observation.

use serde::Serialize;

use crate::recorded::RecordedRun;

/// Accuracy over one window of one run.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct WindowAccuracy {
    /// Recording path.
    pub run: String,
    /// Window start, s after the run's first observation.
    pub start_s: f64,
    /// Observations in it.
    pub n: usize,
    /// Fraction whose most probable material is the ground truth.
    pub accuracy: f64,
}

/// The estimator's scores.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EstimatorReport {
    /// Material names (rows and columns of the confusion matrix).
    pub materials: Vec<String>,
    /// Window length, s.
    pub window_s: f64,
    /// Per window.
    pub windows: Vec<WindowAccuracy>,
    /// Over every observation.
    pub accuracy: f64,
    /// Observations scored.
    pub observations: usize,
    /// `confusion[truth][predicted]` counts.
    pub confusion: Vec<Vec<u64>>,
}

/// Scores the estimator over the `runs` that have a ground truth and estimates; None when none has.
pub fn score(runs: &[RecordedRun], window_s: f64) -> Option<EstimatorReport> {
    let materials = runs.first()?.info.materials.clone();
    let m = materials.len();
    let mut confusion = vec![vec![0u64; m]; m];
    let mut windows = vec![];
    let (mut right, mut total) = (0usize, 0usize);
    for run in runs {
        let Some(truth) = run.info.ground_truth.filter(|g| *g < m) else {
            continue;
        };
        let scored: Vec<(f64, bool)> = run
            .observations
            .iter()
            .filter(|o| o.material.len() == m)
            .map(|o| {
                let p = o
                    .material
                    .iter()
                    .enumerate()
                    .max_by(|a, b| a.1.total_cmp(b.1))
                    .map_or(0, |(i, _)| i);
                confusion[truth][p] += 1;
                (o.t, p == truth)
            })
            .collect();
        let Some(t0) = scored.first().map(|s| s.0) else {
            continue;
        };
        let mut k = 0;
        while k < scored.len() {
            let w = ((scored[k].0 - t0) / window_s).floor();
            let start = k;
            while k < scored.len() && ((scored[k].0 - t0) / window_s).floor() == w {
                k += 1;
            }
            let hits = scored[start..k].iter().filter(|s| s.1).count();
            windows.push(WindowAccuracy {
                run: run.path.display().to_string(),
                start_s: w * window_s,
                n: k - start,
                accuracy: hits as f64 / (k - start) as f64,
            });
            right += hits;
            total += k - start;
        }
    }
    (total > 0).then(|| EstimatorReport {
        materials,
        window_s,
        windows,
        accuracy: right as f64 / total as f64,
        observations: total,
        confusion,
    })
}
