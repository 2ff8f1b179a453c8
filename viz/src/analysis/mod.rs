//! The method's analyses of recorded runs (`dlo-servo inspect`): a summary per run, the chunk
//! boundary smoothness grouped by condition change, the estimator's accuracy against the ground
//! truth, the same split by how each episode ended (laid, failed, not judged), k-means
//! separability of its pooled features per fifth of the episode, and a PCA projection of those
//! features (logged to a Rerun recording of its own).

pub mod boundaries;
pub mod clusters;
pub mod estimator;
pub mod outcome;
pub mod pca;
pub mod plots;
pub mod summary;

use std::fmt::Write as _;

use serde::Serialize;

use crate::recorded::RecordedRun;
use crate::sink::VizError;

/// Analysis settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Settings {
    /// A condition whose material probabilities moved by at most this counts as still.
    pub still_below: f64,
    /// Window of the estimator accuracy, s.
    pub window_s: f64,
    /// Seed of the k-means restarts.
    pub seed: u64,
}

impl Default for Settings {
    fn default() -> Self {
        Self {
            still_below: 0.01,
            window_s: 2.0,
            seed: 0,
        }
    }
}

/// The PCA as reported (the points go to Rerun, not into the report).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PcaSummary {
    /// Samples projected.
    pub samples: usize,
    /// Variance fraction along the two components.
    pub explained: [f64; 2],
}

/// Everything `inspect` reports.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Report {
    /// One summary per run.
    pub runs: Vec<summary::RunSummary>,
    /// Boundary smoothness over all runs.
    pub boundaries: boundaries::BoundaryReport,
    /// Estimator scores (runs with a ground truth).
    pub estimator: Option<estimator::EstimatorReport>,
    /// The estimator per episode outcome (runs with a ground truth), success first.
    pub by_outcome: Vec<outcome::OutcomeGroup>,
    /// k-means per fifth (runs with a ground truth).
    pub clusters: Option<clusters::ClusterReport>,
    /// PCA of the pooled features (every run).
    pub pca: Option<PcaSummary>,
    /// The projected points behind `pca`, for the Rerun view and the picture (not in the JSON).
    #[serde(skip)]
    pub projection: Option<PcaView>,
}

/// Where a pooled-feature sample came from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SampleOrigin {
    /// Index of its run.
    pub run: usize,
    /// Material label: the ground truth when known, else the estimator's most probable.
    pub material: usize,
    /// Fraction of its episode (0 = first observation, 1 = last).
    pub when: f64,
}

/// The PCA of every run's pooled features, with each point's origin (same order).
#[derive(Debug, Clone, PartialEq)]
pub struct PcaView {
    /// Origin of each point.
    pub origins: Vec<SampleOrigin>,
    /// The projection.
    pub projection: pca::Projection,
    /// Material names (of the first run).
    pub materials: Vec<String>,
}

/// Projects every run's pooled features onto their first two principal components. None when
/// there is nothing to project.
pub fn pca_view(runs: &[RecordedRun]) -> Option<PcaView> {
    let mut features = vec![];
    let mut origins = vec![];
    for (r, run) in runs.iter().enumerate() {
        let obs: Vec<_> = run
            .observations
            .iter()
            .filter(|o| !o.pooled.is_empty())
            .collect();
        let (t0, t1) = match (obs.first(), obs.last()) {
            (Some(a), Some(b)) => (a.t, b.t),
            _ => continue,
        };
        for o in obs {
            let material = run.info.ground_truth.unwrap_or_else(|| {
                o.material
                    .iter()
                    .enumerate()
                    .max_by(|a, b| a.1.total_cmp(b.1))
                    .map_or(0, |(i, _)| i)
            });
            let when = if t1 > t0 { (o.t - t0) / (t1 - t0) } else { 0.0 };
            features.push(o.pooled.clone());
            origins.push(SampleOrigin {
                run: r,
                material,
                when,
            });
        }
    }
    Some(PcaView {
        projection: pca::project(&features)?,
        origins,
        materials: runs.first()?.info.materials.clone(),
    })
}

/// Runs every analysis over `runs`.
pub fn analyse(runs: &[RecordedRun], s: &Settings) -> Report {
    let bounds = runs
        .iter()
        .flat_map(|r| boundaries::boundaries(r, s.still_below))
        .collect();
    let projection = pca_view(runs);
    Report {
        runs: runs.iter().map(summary::summarize).collect(),
        boundaries: boundaries::report(bounds, s.still_below),
        estimator: estimator::score(runs, s.window_s),
        by_outcome: outcome::by_outcome(runs),
        clusters: clusters::analyse(runs, s.seed),
        pca: projection.as_ref().map(|v| PcaSummary {
            samples: v.projection.points.len(),
            explained: v.projection.explained,
        }),
        projection,
    }
}

/// Distinct colours per material (silicone, thick acrylic, thin acrylic, cotton, then more).
const MATERIAL_COLOURS: [(u8, u8, u8); 6] = [
    (230, 90, 60),
    (60, 140, 230),
    (90, 200, 120),
    (230, 200, 60),
    (180, 90, 200),
    (120, 120, 120),
];

/// Logs the PCA projection to `rec`: `pca/by_material` coloured by material, `pca/by_time` from
/// dark (episode start) to bright (end), one point per sample.
pub fn log_pca(rec: &rerun::RecordingStream, v: &PcaView) -> Result<(), VizError> {
    let (p, samples, materials) = (&v.projection, &v.origins, &v.materials);
    let positions: Vec<[f32; 2]> = p
        .points
        .iter()
        .map(|q| [q[0] as f32, q[1] as f32])
        .collect();
    let by_material: Vec<rerun::Color> = samples
        .iter()
        .map(|s| {
            let (r, g, b) = MATERIAL_COLOURS[s.material.min(MATERIAL_COLOURS.len() - 1)];
            rerun::Color::from_rgb(r, g, b)
        })
        .collect();
    let by_time: Vec<rerun::Color> = samples
        .iter()
        .map(|s| {
            let k = s.when.clamp(0.0, 1.0);
            rerun::Color::from_rgb((40.0 + 215.0 * k) as u8, (40.0 + 160.0 * k) as u8, 60)
        })
        .collect();
    let labels: Vec<String> = samples
        .iter()
        .map(|s| {
            format!(
                "{} · run {} · {:.0}%",
                materials
                    .get(s.material)
                    .cloned()
                    .unwrap_or(s.material.to_string()),
                s.run,
                100.0 * s.when
            )
        })
        .collect();
    let err = |e: rerun::RecordingStreamError| VizError::Rerun(e.to_string());
    rec.log_static(
        "pca/by_material",
        &rerun::Points2D::new(positions.clone())
            .with_colors(by_material)
            .with_labels(labels.clone())
            .with_radii([0.02]),
    )
    .map_err(err)?;
    rec.log_static(
        "pca/by_time",
        &rerun::Points2D::new(positions)
            .with_colors(by_time)
            .with_labels(labels)
            .with_radii([0.02]),
    )
    .map_err(err)
}

/// Writes the PCA projection as a PNG ([`plots::pca_png`]).
pub fn write_pca_png(path: &std::path::Path, v: &PcaView) -> Result<(), VizError> {
    let labels: Vec<usize> = v.origins.iter().map(|s| s.material).collect();
    plots::pca_png(path, &v.projection.points, &labels, v.materials.len())
}

fn pct(p: &summary::Percentiles) -> String {
    format!(
        "p50 {:.0} · p99 {:.0} · p99.9 {:.0} · max {:.0}",
        p.p50, p.p99, p.p999, p.max
    )
}

/// The report as a readable table.
pub fn render(r: &Report) -> String {
    let mut o = String::new();
    for s in &r.runs {
        let _ = writeln!(o, "run {}", s.path);
        let _ = writeln!(
            o,
            "  task {} · ground truth {} · {:.1} s · {} ticks · {} overruns (> 1.5 periods)",
            s.task,
            s.ground_truth.as_deref().unwrap_or("none"),
            s.duration_s,
            s.ticks,
            s.overruns
        );
        let _ = writeln!(o, "  tick period µs   {} (robot clock)", pct(&s.period_us));
        let _ = writeln!(o, "  tick jitter µs   {}", pct(&s.jitter_us));
        let _ = writeln!(
            o,
            "  chunks           {} pushed · {} spliced · {} rejected · {} starvations · {} missed cycles",
            s.chunks_pushed, s.chunks_accepted, s.chunks_rejected, s.starvations, s.missed_cycles
        );
        let _ = writeln!(o, "  chunk latency ms {}", pct(&s.latency_ms));
        let a = &s.limit_activity;
        let _ = writeln!(
            o,
            "  limits active    jerk {:.1}% · accel {:.1}% · vel {:.1}% · ahead {:.1}% · workspace {:.1}% of ticks",
            100.0 * a.jerk,
            100.0 * a.acceleration,
            100.0 * a.velocity,
            100.0 * a.ahead,
            100.0 * a.workspace
        );
        let p = &s.peak_ratios;
        let _ = writeln!(
            o,
            "  peak / limit     vel {:.2} · accel {:.2} · jerk {:.2}",
            p.velocity, p.acceleration, p.jerk
        );
        let _ = writeln!(
            o,
            "  ring drops       telemetry {} · events {}",
            s.ring_drops[0], s.ring_drops[1]
        );
        if s.slowed_s > 0.0 {
            let _ = writeln!(
                o,
                "  speed slider     {:.1} s below 100 %, down to {:.0} % (the reference clock slowed with it)",
                s.slowed_s,
                s.speed_scale_min * 100.0
            );
        }
        for w in &s.world {
            let _ = writeln!(o, "  DLO world        {w}");
        }
        for f in &s.faults {
            let _ = writeln!(o, "  FAULT            {f}");
        }
    }
    let b = &r.boundaries;
    let _ = writeln!(
        o,
        "\nvelocity change across chunk boundaries, mm per action step (mean ± s.e., n)"
    );
    for (name, g) in [
        (format!("condition still (≤ {})", b.still_below), &b.still),
        ("moved, same material".to_string(), &b.within),
        ("most probable material changed".to_string(), &b.switched),
    ] {
        let _ = writeln!(
            o,
            "  {name:<32} {:>8.3} ± {:<7.3} n = {}",
            g.mean, g.standard_error, g.n
        );
    }
    match &r.estimator {
        Some(e) => {
            let _ = writeln!(
                o,
                "\nestimator accuracy {:.1}% over {} observations ({} windows of {} s)",
                100.0 * e.accuracy,
                e.observations,
                e.windows.len(),
                e.window_s
            );
            let _ = writeln!(o, "  confusion (rows: truth, columns: estimated)");
            let _ = write!(o, "  {:>14}", "");
            for m in &e.materials {
                let _ = write!(o, " {m:>14}");
            }
            let _ = writeln!(o);
            for (m, row) in e.materials.iter().zip(&e.confusion) {
                let _ = write!(o, "  {m:>14}");
                for c in row {
                    let _ = write!(o, " {c:>14}");
                }
                let _ = writeln!(o);
            }
        }
        None => {
            let _ = writeln!(
                o,
                "\nestimator accuracy: no run has a ground-truth material (run with --material or --ground-truth)"
            );
        }
    }
    if !r.by_outcome.is_empty() {
        let _ = writeln!(
            o,
            "\nestimator by episode outcome (accuracy · mean p(true material), per fifth of the episode)"
        );
        let share = |v: &Option<f64>| v.map_or("—".to_string(), |v| format!("{:.0}%", 100.0 * v));
        for g in &r.by_outcome {
            let fifths: Vec<String> = g
                .accuracy_by_fifth
                .iter()
                .zip(&g.p_true_by_fifth)
                .map(|(a, p)| format!("{} · {}", share(a), share(p)))
                .collect();
            let _ = writeln!(
                o,
                "  {:<10} {} episodes, {} observations, {:.1}%; fifths {}",
                g.outcome.name(),
                g.episodes,
                g.observations,
                100.0 * g.accuracy,
                fifths.join(" | ")
            );
        }
    }
    if let Some(c) = &r.clusters {
        let _ = writeln!(
            o,
            "\nk-means (k = {}) on pooled features, per fifth of the episode",
            c.k
        );
        for f in &c.fifths {
            let _ = writeln!(
                o,
                "  fifth {}: {:>5.1}% with their own material ({} samples, clusters → materials {:?})",
                f.fifth + 1,
                100.0 * f.own_material_fraction,
                f.samples,
                f.assignment
            );
        }
        if c.materials_present < 2 {
            let _ = writeln!(
                o,
                "  (one material among the runs: these fractions only measure the largest cluster; give one run per material)"
            );
        }
    }
    if let Some(p) = &r.pca {
        let _ = writeln!(
            o,
            "\nPCA of pooled features: {} samples, {:.1}% + {:.1}% of the variance",
            p.samples,
            100.0 * p.explained[0],
            100.0 * p.explained[1]
        );
    }
    o
}
