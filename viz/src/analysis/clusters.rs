//! k-means on the estimator's pooled features, per fifth of the episode: are the materials
//! separable in the feature space, and from how early on? Each fifth's samples (from every run
//! with a ground truth) are clustered with k = the number of materials; clusters are matched to
//! materials one to one so that most samples land with their own material, and that fraction is
//! reported.

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::Serialize;

use crate::recorded::RecordedRun;

/// The clustering of one fifth.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FifthClusters {
    /// 0 (first fifth of each episode) … 4.
    pub fifth: usize,
    /// Samples clustered.
    pub samples: usize,
    /// `assignment[cluster]` = material index.
    pub assignment: Vec<usize>,
    /// Fraction of samples whose cluster is assigned their own material.
    pub own_material_fraction: f64,
}

/// The clustering analysis.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ClusterReport {
    /// Clusters per fifth.
    pub k: usize,
    /// Distinct ground-truth materials among the runs (with one, the fraction only says how
    /// large the biggest cluster is: give one run per material).
    pub materials_present: usize,
    /// Per fifth, with enough samples.
    pub fifths: Vec<FifthClusters>,
}

/// Lloyd iterations per restart.
const ITERATIONS: usize = 100;
/// Restarts (different k-means++ seeds); the lowest within-cluster sum of squares wins.
const RESTARTS: usize = 8;

fn dist2(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum()
}

/// k-means (k-means++ seeding, Lloyd iterations, best of several restarts): a cluster label per
/// point. Deterministic for a given `seed`.
pub fn kmeans(points: &[Vec<f64>], k: usize, seed: u64) -> Vec<usize> {
    let n = points.len();
    if n == 0 || k == 0 {
        return vec![];
    }
    let k = k.min(n);
    let mut rng = StdRng::seed_from_u64(seed);
    let mut best: Option<(f64, Vec<usize>)> = None;
    for _ in 0..RESTARTS {
        // k-means++: each next centre with probability ∝ squared distance to the nearest.
        let mut centres = vec![points[rng.random_range(0..n)].clone()];
        while centres.len() < k {
            let d: Vec<f64> = points
                .iter()
                .map(|p| centres.iter().map(|c| dist2(p, c)).fold(f64::MAX, f64::min))
                .collect();
            let total: f64 = d.iter().sum();
            let next = if total > 0.0 {
                let mut r = rng.random::<f64>() * total;
                d.iter()
                    .position(|x| {
                        r -= x;
                        r <= 0.0
                    })
                    .unwrap_or(n - 1)
            } else {
                centres.len() % n
            };
            centres.push(points[next].clone());
        }
        let mut labels = vec![0; n];
        for _ in 0..ITERATIONS {
            let mut changed = false;
            for (p, l) in points.iter().zip(labels.iter_mut()) {
                let nearest = (0..k)
                    .min_by(|a, b| dist2(p, &centres[*a]).total_cmp(&dist2(p, &centres[*b])))
                    .unwrap_or(0);
                changed |= nearest != *l;
                *l = nearest;
            }
            for (c, centre) in centres.iter_mut().enumerate() {
                let members: Vec<&Vec<f64>> = points
                    .iter()
                    .zip(&labels)
                    .filter(|(_, l)| **l == c)
                    .map(|(p, _)| p)
                    .collect();
                if members.is_empty() {
                    continue;
                }
                for (j, x) in centre.iter_mut().enumerate() {
                    *x = members.iter().map(|p| p[j]).sum::<f64>() / members.len() as f64;
                }
            }
            if !changed {
                break;
            }
        }
        let inertia: f64 = points
            .iter()
            .zip(&labels)
            .map(|(p, l)| dist2(p, &centres[*l]))
            .sum();
        if best.as_ref().is_none_or(|b| inertia < b.0) {
            best = Some((inertia, labels));
        }
    }
    best.map(|b| b.1).unwrap_or_default()
}

/// The one-to-one assignment of clusters to materials that puts the most samples with their own
/// material (exhaustive over assignments; k and the material count are small), and that count.
pub fn best_assignment(
    labels: &[usize],
    truth: &[usize],
    k: usize,
    materials: usize,
) -> (Vec<usize>, usize) {
    let mut counts = vec![vec![0usize; materials]; k];
    for (l, t) in labels.iter().zip(truth) {
        if *l < k && *t < materials {
            counts[*l][*t] += 1;
        }
    }
    fn search(
        c: usize,
        counts: &[Vec<usize>],
        used: &mut Vec<bool>,
        current: &mut Vec<usize>,
        best: &mut (Vec<usize>, usize),
        score: usize,
    ) {
        if c == counts.len() {
            if score > best.1 || best.0.is_empty() {
                *best = (current.clone(), score);
            }
            return;
        }
        for m in 0..used.len() {
            if !used[m] {
                used[m] = true;
                current.push(m);
                search(c + 1, counts, used, current, best, score + counts[c][m]);
                current.pop();
                used[m] = false;
            }
        }
    }
    let mut best = (vec![], 0);
    if k <= materials {
        search(
            0,
            &counts,
            &mut vec![false; materials],
            &mut vec![],
            &mut best,
            0,
        );
    }
    best
}

/// Clusters the pooled features of every run with a ground truth, per fifth of each episode.
/// None when no run has both.
pub fn analyse(runs: &[RecordedRun], seed: u64) -> Option<ClusterReport> {
    let m = runs.first()?.info.materials.len();
    let mut fifths: Vec<(Vec<Vec<f64>>, Vec<usize>)> = vec![(vec![], vec![]); 5];
    let mut present = vec![false; m];
    for run in runs {
        let Some(truth) = run.info.ground_truth.filter(|g| *g < m) else {
            continue;
        };
        let obs: Vec<&Vec<f64>> = run
            .observations
            .iter()
            .map(|o| &o.pooled)
            .filter(|p| !p.is_empty())
            .collect();
        if !obs.is_empty() {
            present[truth] = true;
        }
        for (i, p) in obs.iter().enumerate() {
            let f = (i * 5 / obs.len()).min(4);
            fifths[f].0.push((*p).clone());
            fifths[f].1.push(truth);
        }
    }
    let reports: Vec<FifthClusters> = fifths
        .into_iter()
        .enumerate()
        .filter(|(_, (p, _))| p.len() >= m)
        .map(|(f, (points, truth))| {
            let labels = kmeans(&points, m, seed + f as u64);
            let (assignment, own) = best_assignment(&labels, &truth, m, m);
            FifthClusters {
                fifth: f,
                samples: points.len(),
                assignment,
                own_material_fraction: own as f64 / points.len() as f64,
            }
        })
        .collect();
    (!reports.is_empty()).then_some(ClusterReport {
        k: m,
        materials_present: present.iter().filter(|p| **p).count(),
        fifths: reports,
    })
}
