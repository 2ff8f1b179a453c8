//! A 2-D principal-component projection of the estimator's pooled features (faer's SVD), to see
//! how the materials spread in the feature space over an episode.

use faer::Mat;
use serde::Serialize;

/// The projection.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Projection {
    /// (first, second) component of each sample, in input order.
    pub points: Vec<[f64; 2]>,
    /// Fraction of the total variance along each of the two components.
    pub explained: [f64; 2],
}

/// Projects `samples` (equal lengths) onto their first two principal components. None with fewer
/// than two samples, mismatched lengths, non-finite values, or when the SVD fails.
pub fn project(samples: &[Vec<f64>]) -> Option<Projection> {
    let n = samples.len();
    let d = samples.first()?.len();
    if n < 2
        || d == 0
        || samples
            .iter()
            .any(|s| s.len() != d || s.iter().any(|x| !x.is_finite()))
    {
        return None;
    }
    let mean: Vec<f64> = (0..d)
        .map(|j| samples.iter().map(|s| s[j]).sum::<f64>() / n as f64)
        .collect();
    let x = Mat::<f64>::from_fn(n, d, |i, j| samples[i][j] - mean[j]);
    let svd = x.thin_svd().ok()?;
    let (u, s) = (svd.U(), svd.S().column_vector());
    let total: f64 = (0..s.nrows()).map(|i| s[i] * s[i]).sum();
    let comp = |c: usize| if c < s.nrows() { s[c] } else { 0.0 };
    let points = (0..n)
        .map(|i| {
            let p = |c: usize| {
                if c < u.ncols() {
                    u[(i, c)] * comp(c)
                } else {
                    0.0
                }
            };
            [p(0), p(1)]
        })
        .collect();
    let ratio = |c: usize| {
        if total > 0.0 {
            comp(c) * comp(c) / total
        } else {
            0.0
        }
    };
    Some(Projection {
        points,
        explained: [ratio(0), ratio(1)],
    })
}
