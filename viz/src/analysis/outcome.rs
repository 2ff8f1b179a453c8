//! The estimator split by how each episode ended: runs whose DLO the world judged laid, runs
//! it judged failed, and runs it never judged. Each recording is one episode (what `run` and
//! `eval --record` write), so the fifths here are fifths of an episode. Whether failures go
//! with material confusion is the method's explanation of its one failing cell; this is the
//! number behind it.

use serde::Serialize;

use crate::recorded::RecordedRun;

/// How an episode ended, from its world's verdict.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum EpisodeOutcome {
    /// The world judged the DLO laid into the groove.
    Success,
    /// The world judged it, not laid.
    Failure,
    /// No verdict in the recording (never released and settled, or no world).
    NotJudged,
}

impl EpisodeOutcome {
    /// The outcome of `run`: its last verdict, if any.
    pub fn of(run: &RecordedRun) -> Self {
        match run.world_events.iter().rev().find_map(|e| e.success) {
            Some(true) => EpisodeOutcome::Success,
            Some(false) => EpisodeOutcome::Failure,
            None => EpisodeOutcome::NotJudged,
        }
    }

    /// In words.
    pub const fn name(self) -> &'static str {
        match self {
            EpisodeOutcome::Success => "success",
            EpisodeOutcome::Failure => "failure",
            EpisodeOutcome::NotJudged => "not judged",
        }
    }
}

/// The estimator over the episodes of one outcome.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct OutcomeGroup {
    /// How those episodes ended.
    pub outcome: EpisodeOutcome,
    /// Episodes (runs with a ground truth and estimates).
    pub episodes: usize,
    /// Observations scored.
    pub observations: usize,
    /// Share of observations whose most probable material is the true one.
    pub accuracy: f64,
    /// The same per fifth of each episode (None: no observation fell there).
    pub accuracy_by_fifth: Vec<Option<f64>>,
    /// Mean probability of the true material per fifth.
    pub p_true_by_fifth: Vec<Option<f64>>,
}

/// Per-fifth sums of one group.
#[derive(Default, Clone, Copy)]
struct Fifth {
    n: usize,
    right: usize,
    p_true: f64,
}

/// The estimator per episode outcome, over the runs with a ground truth and estimates, in
/// the order success, failure, not judged (outcomes without such runs are left out).
pub fn by_outcome(runs: &[RecordedRun]) -> Vec<OutcomeGroup> {
    let mut groups: Vec<(EpisodeOutcome, usize, [Fifth; 5])> = vec![];
    for run in runs {
        let m = run.info.materials.len();
        let Some(truth) = run.info.ground_truth.filter(|g| *g < m) else {
            continue;
        };
        let obs: Vec<&Vec<f64>> = run
            .observations
            .iter()
            .map(|o| &o.material)
            .filter(|p| p.len() == m)
            .collect();
        if obs.is_empty() {
            continue;
        }
        let outcome = EpisodeOutcome::of(run);
        let at = match groups.iter().position(|g| g.0 == outcome) {
            Some(i) => i,
            None => {
                groups.push((outcome, 0, [Fifth::default(); 5]));
                groups.len() - 1
            }
        };
        let g = &mut groups[at];
        g.1 += 1;
        for (i, p) in obs.iter().enumerate() {
            let best = p
                .iter()
                .enumerate()
                .max_by(|a, b| a.1.total_cmp(b.1))
                .map_or(0, |(k, _)| k);
            let f = &mut g.2[(i * 5 / obs.len()).min(4)];
            f.n += 1;
            f.right += (best == truth) as usize;
            f.p_true += p[truth];
        }
    }
    groups.sort_by_key(|g| g.0);
    groups
        .into_iter()
        .map(|(outcome, episodes, fifths)| {
            let n: usize = fifths.iter().map(|f| f.n).sum();
            let right: usize = fifths.iter().map(|f| f.right).sum();
            let share = |f: &Fifth, v: f64| (f.n > 0).then(|| v / f.n as f64);
            OutcomeGroup {
                outcome,
                episodes,
                observations: n,
                accuracy: right as f64 / n as f64,
                accuracy_by_fifth: fifths.iter().map(|f| share(f, f.right as f64)).collect(),
                p_true_by_fifth: fifths.iter().map(|f| share(f, f.p_true)).collect(),
            }
        })
        .collect()
}
