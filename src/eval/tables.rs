//! The evaluation's tables from its trial records: success rates per material and policy (the
//! paper's Table II) and per cell, each with a Wilson 95 % interval (10 trials are few); the
//! estimator's accuracy per fifth of the episode; k-means of its pooled features per fifth with
//! the best one-to-one assignment of clusters to materials; and the probability it gave the true
//! material in successful against failed trials of each cell.

use std::collections::BTreeMap;

use dlo_config::{Execution, Material, Task};
use rt_core::contract::MATERIALS;
use serde::Serialize;
use viz::analysis::boundaries::{ConditionChange, GroupStats};

use super::plan::PolicyKind;
use super::store::TrialRecord;

/// The name of `--estimator` in the estimator table.
pub const MAIN_ESTIMATOR: &str = "estimator";

/// z of a two-sided 95 % interval.
const Z95: f64 = 1.959_963_984_540_054;

/// A success rate with its interval.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Rate {
    /// Successful trials.
    pub successes: u32,
    /// Trials.
    pub trials: u32,
    /// successes / trials.
    pub rate: f64,
    /// Wilson 95 % interval, low end.
    pub low: f64,
    /// Wilson 95 % interval, high end.
    pub high: f64,
}

impl Rate {
    /// The rate of `successes` in `trials` (None without trials).
    pub fn of(successes: u32, trials: u32) -> Option<Rate> {
        (trials > 0).then(|| {
            let (low, high) = wilson(successes, trials, Z95);
            Rate {
                successes,
                trials,
                rate: successes as f64 / trials as f64,
                low,
                high,
            }
        })
    }

    fn cell(r: &Option<Rate>) -> String {
        match r {
            Some(r) => format!(
                "{:.1} % ({}/{}) [{:.0}–{:.0}]",
                100.0 * r.rate,
                r.successes,
                r.trials,
                100.0 * r.low,
                100.0 * r.high
            ),
            None => "—".into(),
        }
    }
}

/// The Wilson score interval of `k` successes in `n` trials at `z`.
pub fn wilson(k: u32, n: u32, z: f64) -> (f64, f64) {
    let (k, n) = (k as f64, n as f64);
    let p = k / n;
    let z2 = z * z;
    let denom = 1.0 + z2 / n;
    let centre = (p + z2 / (2.0 * n)) / denom;
    let half = z * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt() / denom;
    ((centre - half).max(0.0), (centre + half).min(1.0))
}

/// Success per material (Table II) or per cell: one rate per policy, in the columns' order.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RateRow {
    /// The task (per-cell rows), None in the per-material table.
    pub task: Option<Task>,
    /// The material, None in the average row.
    pub material: Option<Material>,
    /// Per policy.
    pub rates: Vec<Option<Rate>>,
}

/// The estimator over the episodes of one policy.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EstimatorRow {
    /// The policy whose rollouts it observed.
    pub policy: PolicyKind,
    /// Trials with an estimator trace.
    pub episodes: u32,
    /// Observations scored.
    pub observations: u32,
    /// Per-sample accuracy over every observation.
    pub accuracy: Option<f64>,
    /// Accuracy per fifth of the episode.
    pub fifths: Vec<Option<f64>>,
    /// Mean probability of the true material per fifth.
    pub p_true: Vec<Option<f64>>,
    /// Share of pooled samples whose k-means cluster (k = 4, best one-to-one assignment) is
    /// their own material's, per fifth (None: fewer samples than materials).
    pub clusters: Vec<Option<f64>>,
    /// Distinct true materials among the clustered samples (with one, the share says only how
    /// large the biggest cluster is).
    pub materials_present: usize,
}

/// The probability the estimator gave the true material, successful against failed trials.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SuccessSplitRow {
    /// The policy.
    pub policy: PolicyKind,
    /// The cell.
    pub task: Task,
    /// The cell's material.
    pub material: Material,
    /// Successful trials and their mean probability of the true material.
    pub succeeded: (u32, Option<f64>),
    /// Failed trials and theirs.
    pub failed: (u32, Option<f64>),
}

/// One estimator scored on the Oracle's rollouts (the method's Table I).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EstimatorTableRow {
    /// `estimator` (the one given with `--estimator`) or a `--table-estimator` name.
    pub name: String,
    /// Oracle trials it watched.
    pub episodes: u32,
    /// Observations scored.
    pub observations: u32,
    /// Per-sample accuracy.
    pub accuracy: Option<f64>,
    /// Accuracy per fifth of the episode.
    pub fifths: Vec<Option<f64>>,
    /// The method's figure for an estimator of that name, if it reports one.
    pub paper: Option<f64>,
}

/// The method's Table I figure for an estimator named after its training set or variant:
/// `expert` / `teleoperation` (demonstrations) 73.34 %, `task-only` (Task-only rollouts)
/// 66.18 %, `specialist` (Specialist rollouts) 79.28 %, `small` (the smallest architecture,
/// trained on Specialist rollouts) 96.26 %.
pub fn paper_table1(name: &str) -> Option<f64> {
    match name {
        "expert" | "teleoperation" => Some(0.7334),
        "task-only" => Some(0.6618),
        "specialist" => Some(0.7928),
        "small" | "smallest" => Some(0.9626),
        _ => None,
    }
}

/// Two policies, or one policy under two execution schemes, on the same starts: every trial of
/// one matched with the other's trial of the same cell and trial number (the same start state
/// and seeds), and how often only one of the two succeeded.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PairedRow {
    /// The first side (a policy, or `policy scheme`).
    pub a: String,
    /// The second side.
    pub b: String,
    /// Matched pairs.
    pub pairs: u32,
    /// Both succeeded.
    pub both: u32,
    /// Only `a` succeeded.
    pub only_a: u32,
    /// Only `b` succeeded.
    pub only_b: u32,
    /// The exact two-sided McNemar test of `only_a` against `only_b`: the probability of a split
    /// at least this uneven if either side were as likely to be the one that succeeds.
    pub p_value: f64,
}

/// The exact two-sided McNemar p-value of `b` against `c` discordant pairs: twice the binomial
/// (n = b + c, ½) tail at min(b, c), at most 1.
pub fn mcnemar_exact(b: u32, c: u32) -> f64 {
    let n = b + c;
    let k = b.min(c);
    // Σ_{i ≤ k} C(n, i) / 2ⁿ with each term's logarithm carried from the last, so that neither
    // 2⁻ⁿ nor the coefficients leave the range of a float for any n.
    let ln_scale = -(n as f64) * std::f64::consts::LN_2;
    let mut ln_coefficient = 0.0;
    let mut tail = ln_scale.exp();
    for i in 0..k {
        ln_coefficient += ((n - i) as f64 / (i + 1) as f64).ln();
        tail += (ln_coefficient + ln_scale).exp();
    }
    (2.0 * tail).min(1.0)
}

/// `a`'s and `b`'s records matched by cell and trial (None when no trial matches).
fn paired(a: &str, b: &str, ra: &[&TrialRecord], rb: &[&TrialRecord]) -> Option<PairedRow> {
    let start = |r: &TrialRecord| (r.key.task.index(), r.key.material.index(), r.key.trial);
    let other: BTreeMap<(usize, usize, u32), bool> =
        rb.iter().map(|r| (start(r), r.success)).collect();
    let mut row = PairedRow {
        a: a.into(),
        b: b.into(),
        pairs: 0,
        both: 0,
        only_a: 0,
        only_b: 0,
        p_value: 1.0,
    };
    for r in ra {
        let Some(&sb) = other.get(&start(r)) else {
            continue;
        };
        row.pairs += 1;
        match (r.success, sb) {
            (true, true) => row.both += 1,
            (true, false) => row.only_a += 1,
            (false, true) => row.only_b += 1,
            (false, false) => {}
        }
    }
    row.p_value = mcnemar_exact(row.only_a, row.only_b);
    (row.pairs > 0).then_some(row)
}

/// Every table of one execution scheme.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ExecutionTables {
    /// The scheme.
    pub execution: Execution,
    /// The columns.
    pub policies: Vec<PolicyKind>,
    /// Table II: per material, then the average over every cell (last row).
    pub by_material: Vec<RateRow>,
    /// Per cell.
    pub by_cell: Vec<RateRow>,
    /// The estimator, per policy that ran one.
    pub estimator: Vec<EstimatorRow>,
    /// Per cell and policy with an estimator.
    pub success_split: Vec<SuccessSplitRow>,
    /// Every estimator that watched the Oracle's rollouts (Table I).
    pub estimator_table: Vec<EstimatorTableRow>,
    /// How the loop kept pace, per policy with real-clock trials.
    pub pace: Vec<PaceRow>,
    /// The boundary velocity response, per policy whose trials recorded boundaries.
    pub boundaries: Vec<BoundaryRow>,
    /// Refused chunks and success, per policy that sent chunks.
    pub refusals: Vec<RefusalRow>,
    /// Every two policies on the same starts.
    pub paired: Vec<PairedRow>,
}

/// The change of commanded TCP velocity across a policy's chunk boundaries, by how the
/// condition moved there (mm per action step).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BoundaryRow {
    /// The policy.
    pub policy: PolicyKind,
    /// Trials with boundaries.
    pub trials: u32,
    /// The condition did not move.
    pub still: GroupStats,
    /// It moved; the most probable material stayed.
    pub within: GroupStats,
    /// The most probable material changed.
    pub switched: GroupStats,
}

/// The boundary row of `records` (None when none recorded a boundary).
fn boundary_row(policy: PolicyKind, records: Vec<&TrialRecord>) -> Option<BoundaryRow> {
    let with: Vec<&&TrialRecord> = records
        .iter()
        .filter(|r| !r.boundaries.is_empty())
        .collect();
    if with.is_empty() {
        return None;
    }
    let group = |c: ConditionChange| {
        GroupStats::of(
            &with
                .iter()
                .flat_map(|r| &r.boundaries)
                .filter(|b| b.change == c)
                .map(|b| b.jump_mm_per_step)
                .collect::<Vec<_>>(),
        )
    };
    Some(BoundaryRow {
        policy,
        trials: with.len() as u32,
        still: group(ConditionChange::Still),
        within: group(ConditionChange::Within),
        switched: group(ConditionChange::Switched),
    })
}

/// How one policy's real-clock trials kept pace.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PaceRow {
    /// The policy.
    pub policy: PolicyKind,
    /// Trials on the real clock.
    pub trials: u32,
    /// Times the servo's queue ran dry, per trial.
    pub starvations_per_trial: f64,
    /// Share of the followed ticks the servo spent braking or holding, mean over the trials.
    pub idle_share: f64,
    /// Median over the trials of each trial's median chunk latency, ms (None: no trial pushed
    /// a chunk).
    pub latency_p50_ms: Option<f64>,
    /// The largest chunk latency of any trial, ms.
    pub latency_max_ms: Option<f64>,
}

/// The pace row of `records` (None when none ran on the real clock).
fn pace_row(policy: PolicyKind, records: Vec<&TrialRecord>) -> Option<PaceRow> {
    let paces: Vec<&super::store::Pace> = records.iter().filter_map(|r| r.pace.as_ref()).collect();
    if paces.is_empty() {
        return None;
    }
    let n = paces.len() as f64;
    let mut p50: Vec<f64> = paces.iter().filter_map(|p| p.latency_p50_ms).collect();
    p50.sort_by(f64::total_cmp);
    Some(PaceRow {
        policy,
        trials: paces.len() as u32,
        starvations_per_trial: paces.iter().map(|p| p.starvations as f64).sum::<f64>() / n,
        idle_share: paces.iter().map(|p| p.idle_share).sum::<f64>() / n,
        latency_p50_ms: p50.get(p50.len() / 2).copied(),
        latency_max_ms: paces
            .iter()
            .filter_map(|p| p.latency_max_ms)
            .reduce(f64::max),
    })
}

/// A policy's refused chunks, and its success with and without one: a chunk the worker's
/// checks refuse (a jump from the trajectory, a limit) leaves the servo on what it had queued,
/// which under the synchronous scheme is about to run out (the servo brakes to a hold).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RefusalRow {
    /// The policy.
    pub policy: PolicyKind,
    /// Trials.
    pub trials: u32,
    /// Chunks sent, over every trial.
    pub chunks: u64,
    /// Chunks refused, over every trial.
    pub refused: u64,
    /// Success of the trials that had at least one chunk refused.
    pub with_refusal: Option<Rate>,
    /// Success of the trials that had none.
    pub without_refusal: Option<Rate>,
}

/// The refusal row of `records` (None when they sent no chunk: nothing to refuse).
fn refusal_row(policy: PolicyKind, records: Vec<&TrialRecord>) -> Option<RefusalRow> {
    let chunks: u64 = records.iter().map(|r| r.chunks).sum();
    let refused: u64 = records.iter().map(|r| r.chunks_refused).sum();
    if chunks + refused == 0 {
        return None;
    }
    Some(RefusalRow {
        policy,
        trials: records.len() as u32,
        chunks,
        refused,
        with_refusal: rate_of(records.iter().copied().filter(|r| r.chunks_refused > 0)),
        without_refusal: rate_of(records.iter().copied().filter(|r| r.chunks_refused == 0)),
    })
}

/// All of an evaluation's tables.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Tables {
    /// Trials the tables are computed from.
    pub trials: usize,
    /// Per execution scheme, in the order asked.
    pub executions: Vec<ExecutionTables>,
    /// Each policy under every two schemes, on the same starts.
    pub schemes_paired: Vec<PairedRow>,
}

fn rate_of<'a>(records: impl Iterator<Item = &'a TrialRecord>) -> Option<Rate> {
    let (mut k, mut n) = (0u32, 0u32);
    for r in records {
        n += 1;
        k += r.success as u32;
    }
    Rate::of(k, n)
}

/// Computes the tables over `records`, with the rows and columns asked for.
pub fn compute(
    records: &[TrialRecord],
    executions: &[Execution],
    policies: &[PolicyKind],
    tasks: &[Task],
    materials: &[Material],
    cluster_seed: u64,
) -> Tables {
    let executions_asked = executions;
    let executions = executions
        .iter()
        .map(|&execution| {
            let of = |p: PolicyKind| {
                records
                    .iter()
                    .filter(move |r| r.key.execution == execution && r.key.policy == p)
            };
            let mut by_material: Vec<RateRow> = materials
                .iter()
                .map(|&m| RateRow {
                    task: None,
                    material: Some(m),
                    rates: policies
                        .iter()
                        .map(|&p| rate_of(of(p).filter(|r| r.key.material == m)))
                        .collect(),
                })
                .collect();
            by_material.push(RateRow {
                task: None,
                material: None,
                rates: policies.iter().map(|&p| rate_of(of(p))).collect(),
            });
            let by_cell = tasks
                .iter()
                .flat_map(|&t| materials.iter().map(move |&m| (t, m)))
                .map(|(t, m)| RateRow {
                    task: Some(t),
                    material: Some(m),
                    rates: policies
                        .iter()
                        .map(|&p| rate_of(of(p).filter(|r| r.key.task == t && r.key.material == m)))
                        .collect(),
                })
                .collect();
            let estimator = policies
                .iter()
                .filter_map(|&p| estimator_row(p, of(p).collect(), cluster_seed))
                .collect();
            let success_split = policies
                .iter()
                .flat_map(|&p| {
                    tasks
                        .iter()
                        .flat_map(move |&t| materials.iter().map(move |&m| (p, t, m)))
                })
                .filter_map(|(p, t, m)| {
                    let cell: Vec<&TrialRecord> = of(p)
                        .filter(|r| r.key.task == t && r.key.material == m)
                        .filter(|r| r.estimator.is_some())
                        .collect();
                    if cell.is_empty() {
                        return None;
                    }
                    let split = |want: bool| {
                        let ps: Vec<f64> = cell
                            .iter()
                            .filter(|r| r.success == want)
                            .filter_map(|r| r.estimator.as_ref().and_then(|e| e.mean_p_true()))
                            .collect();
                        let n = cell.iter().filter(|r| r.success == want).count() as u32;
                        let mean =
                            (!ps.is_empty()).then(|| ps.iter().sum::<f64>() / ps.len() as f64);
                        (n, mean)
                    };
                    Some(SuccessSplitRow {
                        policy: p,
                        task: t,
                        material: m,
                        succeeded: split(true),
                        failed: split(false),
                    })
                })
                .collect();
            let oracle: Vec<&TrialRecord> = of(PolicyKind::Oracle).collect();
            let mut names: Vec<String> = vec![];
            if oracle.iter().any(|r| r.estimator.is_some()) {
                names.push(MAIN_ESTIMATOR.into());
            }
            for r in &oracle {
                for n in r.side_estimators.keys() {
                    if !names.contains(n) {
                        names.push(n.clone());
                    }
                }
            }
            let estimator_table = names
                .into_iter()
                .map(|name| {
                    let traces: Vec<&super::store::EstimatorTrace> = oracle
                        .iter()
                        .filter_map(|r| {
                            if name == MAIN_ESTIMATOR {
                                r.estimator.as_ref()
                            } else {
                                r.side_estimators.get(&name)
                            }
                        })
                        .collect();
                    let mut fifths = [(0u32, 0u32); 5];
                    for t in &traces {
                        for (f, s) in fifths.iter_mut().zip(&t.fifths) {
                            f.0 += s.n;
                            f.1 += s.correct;
                        }
                    }
                    let observations = fifths.iter().map(|f| f.0).sum::<u32>();
                    let correct = fifths.iter().map(|f| f.1).sum::<u32>();
                    EstimatorTableRow {
                        paper: paper_table1(&name),
                        name,
                        episodes: traces.len() as u32,
                        observations,
                        accuracy: (observations > 0).then(|| correct as f64 / observations as f64),
                        fifths: fifths
                            .iter()
                            .map(|f| (f.0 > 0).then(|| f.1 as f64 / f.0 as f64))
                            .collect(),
                    }
                })
                .collect();
            let pace = policies
                .iter()
                .filter_map(|&p| pace_row(p, of(p).collect()))
                .collect();
            let boundaries = policies
                .iter()
                .filter_map(|&p| boundary_row(p, of(p).collect()))
                .collect();
            let refusals = policies
                .iter()
                .filter_map(|&p| refusal_row(p, of(p).collect()))
                .collect();
            let mut paired_rows = vec![];
            for (i, &a) in policies.iter().enumerate() {
                for &b in &policies[i + 1..] {
                    let (ra, rb): (Vec<_>, Vec<_>) = (of(a).collect(), of(b).collect());
                    paired_rows.extend(paired(a.name(), b.name(), &ra, &rb));
                }
            }
            ExecutionTables {
                execution,
                policies: policies.to_vec(),
                by_material,
                by_cell,
                estimator,
                success_split,
                estimator_table,
                pace,
                boundaries,
                refusals,
                paired: paired_rows,
            }
        })
        .collect();
    let mut schemes_paired = vec![];
    for &p in policies {
        for (i, &ea) in executions_asked.iter().enumerate() {
            for &eb in &executions_asked[i + 1..] {
                let side = |e: Execution| -> Vec<&TrialRecord> {
                    records
                        .iter()
                        .filter(|r| r.key.execution == e && r.key.policy == p)
                        .collect()
                };
                schemes_paired.extend(paired(
                    &format!("{} {}", p.name(), ea.name()),
                    &format!("{} {}", p.name(), eb.name()),
                    &side(ea),
                    &side(eb),
                ));
            }
        }
    }
    Tables {
        trials: records.len(),
        executions,
        schemes_paired,
    }
}

fn estimator_row(
    policy: PolicyKind,
    records: Vec<&TrialRecord>,
    seed: u64,
) -> Option<EstimatorRow> {
    let traced: Vec<(&TrialRecord, &super::store::EstimatorTrace)> = records
        .iter()
        .filter_map(|r| r.estimator.as_ref().map(|e| (*r, e)))
        .collect();
    if traced.is_empty() {
        return None;
    }
    let mut fifths = [(0u32, 0u32, 0.0f64); 5];
    for (_, e) in &traced {
        for (f, s) in fifths.iter_mut().zip(&e.fifths) {
            f.0 += s.n;
            f.1 += s.correct;
            f.2 += s.p_true_sum;
        }
    }
    let observations: u32 = fifths.iter().map(|f| f.0).sum();
    let correct: u32 = fifths.iter().map(|f| f.1).sum();
    let ratio = |a: f64, n: u32| (n > 0).then(|| a / n as f64);
    let mut present = [false; MATERIALS];
    let clusters = (0..5u8)
        .map(|fifth| {
            let mut points: Vec<Vec<f64>> = vec![];
            let mut truth: Vec<usize> = vec![];
            for (r, e) in &traced {
                for s in e.pooled.iter().filter(|s| s.fifth == fifth) {
                    points.push(s.values.iter().map(|&v| v as f64).collect());
                    truth.push(r.key.material.index());
                    present[r.key.material.index()] = true;
                }
            }
            if points.len() < MATERIALS {
                return None;
            }
            let labels = viz::analysis::clusters::kmeans(&points, MATERIALS, seed);
            let (_, own) =
                viz::analysis::clusters::best_assignment(&labels, &truth, MATERIALS, MATERIALS);
            Some(own as f64 / points.len() as f64)
        })
        .collect();
    Some(EstimatorRow {
        policy,
        episodes: traced.len() as u32,
        observations,
        accuracy: ratio(correct as f64, observations),
        fifths: fifths.iter().map(|f| ratio(f.1 as f64, f.0)).collect(),
        p_true: fifths.iter().map(|f| ratio(f.2, f.0)).collect(),
        clusters,
        materials_present: present.iter().filter(|p| **p).count(),
    })
}

fn ms(v: Option<f64>) -> String {
    v.map_or_else(|| "—".into(), |v| format!("{v:.0} ms"))
}

fn pct(v: Option<f64>) -> String {
    v.map_or_else(|| "—".into(), |v| format!("{:.1} %", 100.0 * v))
}

/// The tables as markdown, with the paper's averages beside ours.
pub fn markdown(t: &Tables) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let _ = writeln!(s, "{} trials.\n", t.trials);
    for e in &t.executions {
        let heads: Vec<&str> = e.policies.iter().map(|p| p.name()).collect();
        let _ = writeln!(
            s,
            "## Execution `{}`\n\n### Success per material (Table II)\n",
            e.execution.name()
        );
        let _ = writeln!(s, "| material | {} |", heads.join(" | "));
        let _ = writeln!(s, "|---|{}", "---|".repeat(heads.len()));
        for row in &e.by_material {
            let name = row.material.map_or("**average**", |m| m.name());
            let cells: Vec<String> = row.rates.iter().map(Rate::cell).collect();
            let _ = writeln!(s, "| {name} | {} |", cells.join(" | "));
        }
        let paper: Vec<String> = e.policies.iter().map(|p| pct(p.paper_average())).collect();
        let _ = writeln!(s, "| *the paper's average* | {} |", paper.join(" | "));
        let _ = writeln!(
            s,
            "\nRates with their Wilson 95 % interval in brackets (percent); as a picture in \
             `table2_{}.png` (groups: the materials, then the average; bars: the policies in \
             column order; black ticks: the paper's averages).\n\n### Success per cell\n",
            e.execution.name()
        );
        let _ = writeln!(s, "| task | material | {} |", heads.join(" | "));
        let _ = writeln!(s, "|---|---|{}", "---|".repeat(heads.len()));
        for row in &e.by_cell {
            let cells: Vec<String> = row.rates.iter().map(Rate::cell).collect();
            let _ = writeln!(
                s,
                "| {} | {} | {} |",
                row.task.map_or("", |t| t.name()),
                row.material.map_or("", |m| m.name()),
                cells.join(" | ")
            );
        }
        if !e.boundaries.is_empty() {
            let _ = writeln!(
                s,
                "\n### Chunk boundaries: commanded TCP velocity change by condition change\n\n| policy | trials | condition still | moved, same material | most probable material changed |\n|---|---|---|---|---|"
            );
            let g = |g: &GroupStats| {
                if g.n == 0 {
                    "— (n = 0)".to_string()
                } else {
                    format!("{:.3} ± {:.3} (n = {})", g.mean, g.standard_error, g.n)
                }
            };
            for r in &e.boundaries {
                let _ = writeln!(
                    s,
                    "| {} | {} | {} | {} | {} |",
                    r.policy.name(),
                    r.trials,
                    g(&r.still),
                    g(&r.within),
                    g(&r.switched)
                );
            }
            let _ = writeln!(
                s,
                "\nmm per action step, mean ± standard error over every boundary of the policy's trials; a condition is still when no material probability moved by more than 0.01."
            );
        }
        if !e.refusals.is_empty() {
            let _ = writeln!(
                s,
                "\n### Refused chunks and success\n\n| policy | trials | chunks refused | success, a chunk refused | success, none refused |\n|---|---|---|---|---|"
            );
            for r in &e.refusals {
                let _ = writeln!(
                    s,
                    "| {} | {} | {} of {} ({:.1} %) | {} | {} |",
                    r.policy.name(),
                    r.trials,
                    r.refused,
                    r.chunks + r.refused,
                    100.0 * r.refused as f64 / (r.chunks + r.refused) as f64,
                    Rate::cell(&r.with_refusal),
                    Rate::cell(&r.without_refusal)
                );
            }
            let _ = writeln!(
                s,
                "\nA refused chunk failed the worker's checks (a start too far from the trajectory, a limit) and never reached the servo; the trials are split by whether any of theirs was."
            );
        }
        if !e.paired.is_empty() {
            let _ = writeln!(s, "\n### Policies on the same starts\n");
            paired_table(&mut s, &e.paired);
        }
        if !e.pace.is_empty() {
            let _ = writeln!(
                s,
                "\n### Pace on the real clock\n\n| policy | trials | queue ran dry, per trial | time braking or holding | chunk latency p50 | max |\n|---|---|---|---|---|---|"
            );
            for r in &e.pace {
                let _ = writeln!(
                    s,
                    "| {} | {} | {:.1} | {:.1} % | {} | {} |",
                    r.policy.name(),
                    r.trials,
                    r.starvations_per_trial,
                    100.0 * r.idle_share,
                    ms(r.latency_p50_ms),
                    ms(r.latency_max_ms)
                );
            }
        }
        if !e.estimator_table.is_empty() {
            let _ = writeln!(
                s,
                "\n### Estimators on the Oracle's rollouts (Table I)\n\n| estimator | episodes | observations | accuracy | by fifth | the paper |\n|---|---|---|---|---|---|"
            );
            for r in &e.estimator_table {
                let _ = writeln!(
                    s,
                    "| {} | {} | {} | {} | {} | {} |",
                    r.name,
                    r.episodes,
                    r.observations,
                    pct(r.accuracy),
                    r.fifths
                        .iter()
                        .map(|x| pct(*x))
                        .collect::<Vec<_>>()
                        .join(" · "),
                    r.paper
                        .map_or_else(|| "—".into(), |p| format!("{:.2} %", 100.0 * p))
                );
            }
        }
        if !e.estimator.is_empty() {
            let _ = writeln!(
                s,
                "\n### The estimator over the episode\n\n| policy | episodes | observations | accuracy | by fifth | p(true) by fifth | k-means own-material share by fifth |\n|---|---|---|---|---|---|---|"
            );
            for r in &e.estimator {
                let list =
                    |v: &[Option<f64>]| v.iter().map(|x| pct(*x)).collect::<Vec<_>>().join(" · ");
                let _ = writeln!(
                    s,
                    "| {} | {} | {} | {} | {} | {} | {}{} |",
                    r.policy.name(),
                    r.episodes,
                    r.observations,
                    pct(r.accuracy),
                    list(&r.fifths),
                    list(&r.p_true),
                    list(&r.clusters),
                    if r.materials_present < MATERIALS {
                        format!(
                            " ({} of {MATERIALS} materials present)",
                            r.materials_present
                        )
                    } else {
                        String::new()
                    }
                );
            }
            let _ = writeln!(
                s,
                "\n### p(true material), successful against failed trials\n\n| policy | task | material | succeeded: trials, mean p | failed: trials, mean p |\n|---|---|---|---|---|"
            );
            for r in &e.success_split {
                let _ = writeln!(
                    s,
                    "| {} | {} | {} | {}, {} | {}, {} |",
                    r.policy.name(),
                    r.task.name(),
                    r.material.name(),
                    r.succeeded.0,
                    pct(r.succeeded.1),
                    r.failed.0,
                    pct(r.failed.1)
                );
            }
        }
        s.push('\n');
    }
    if !t.schemes_paired.is_empty() {
        let _ = writeln!(s, "## Execution schemes on the same starts\n");
        paired_table(&mut s, &t.schemes_paired);
        s.push('\n');
    }
    s
}

/// Paired rows as a markdown table with what its columns mean.
fn paired_table(s: &mut String, rows: &[PairedRow]) {
    use std::fmt::Write;
    let _ = writeln!(
        s,
        "| A | B | pairs | both | only A | only B | neither | p (exact McNemar) |\n|---|---|---|---|---|---|---|---|"
    );
    for r in rows {
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {} | {} | {} | {:.3} |",
            r.a,
            r.b,
            r.pairs,
            r.both,
            r.only_a,
            r.only_b,
            r.pairs - r.both - r.only_a - r.only_b,
            r.p_value
        );
    }
    let _ = writeln!(
        s,
        "\nEach trial of A matched with B's trial of the same cell and number (the same start); p: the chance of a split between \"only A\" and \"only B\" at least this uneven were each side as likely to be the one that succeeds."
    );
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::plan::TrialKey;
    use crate::eval::store::{EstimatorTrace, FifthScore, PooledSample};

    #[test]
    fn wilson_matches_the_textbook_values() {
        // 5 of 10: [0.2366, 0.7634]; 0 of 10: [0, 0.2775]; 10 of 10: [0.7225, 1].
        let (lo, hi) = wilson(5, 10, Z95);
        assert!(
            (lo - 0.2366).abs() < 1e-4 && (hi - 0.7634).abs() < 1e-4,
            "{lo} {hi}"
        );
        let (lo, hi) = wilson(0, 10, Z95);
        assert!(lo == 0.0 && (hi - 0.2775).abs() < 1e-4, "{lo} {hi}");
        let (lo, hi) = wilson(10, 10, Z95);
        assert!(
            (lo - 0.7225).abs() < 1e-4 && (hi - 1.0).abs() < 1e-12,
            "{lo} {hi}"
        );
        assert_eq!(Rate::of(0, 0), None);
    }

    fn rec(
        policy: PolicyKind,
        task: Task,
        material: Material,
        trial: u32,
        success: bool,
    ) -> TrialRecord {
        TrialRecord {
            key: TrialKey {
                execution: Execution::Paper,
                policy,
                task,
                material,
                trial,
            },
            seed: trial as u64,
            success,
            strict: success,
            judged: true,
            outcome: String::new(),
            fault: None,
            sim_time: 1.0,
            wall_s: 1.0,
            chunks: 1,
            chunks_refused: 0,
            estimator: None,
            side_estimators: Default::default(),
            pace: None,
            boundaries: vec![],
        }
    }

    #[test]
    fn boundaries_are_grouped_by_condition_change_over_a_policys_trials() {
        use viz::analysis::boundaries::Boundary;
        let b = |jump: f64, change: ConditionChange| Boundary {
            t: 0.0,
            seq_before: 1,
            seq_after: 2,
            jump_mm_per_step: jump,
            condition_shift: 0.0,
            change,
        };
        let mut one = rec(PolicyKind::Estimated, Task::C, Material::Cotton, 0, true);
        one.boundaries = vec![
            b(1.0, ConditionChange::Still),
            b(3.0, ConditionChange::Still),
            b(10.0, ConditionChange::Switched),
        ];
        let mut two = rec(PolicyKind::Estimated, Task::SV, Material::Cotton, 0, false);
        two.boundaries = vec![
            b(2.0, ConditionChange::Still),
            b(4.0, ConditionChange::Within),
        ];
        let none = rec(PolicyKind::Oracle, Task::C, Material::Cotton, 0, true);
        let t = compute(
            &[one, two, none],
            &[Execution::Paper],
            &[PolicyKind::Oracle, PolicyKind::Estimated],
            &[Task::C, Task::SV],
            &[Material::Cotton],
            0,
        );
        let rows = &t.executions[0].boundaries;
        assert_eq!(rows.len(), 1, "no row for a policy without boundaries");
        let r = &rows[0];
        assert_eq!((r.policy, r.trials), (PolicyKind::Estimated, 2));
        // Still: 1, 3, 2 → mean 2, s.e. 1/√3.
        assert_eq!(r.still.n, 3);
        assert!((r.still.mean - 2.0).abs() < 1e-12);
        assert!((r.still.standard_error - (1.0f64 / 3.0).sqrt()).abs() < 1e-12);
        assert_eq!((r.within.n, r.within.mean), (1, 4.0));
        assert_eq!((r.switched.n, r.switched.mean), (1, 10.0));
        let md = markdown(&t);
        assert!(
            md.contains("| estimated | 2 | 2.000 ± 0.577 (n = 3) | 4.000 ± 0.000 (n = 1) | 10.000 ± 0.000 (n = 1) |"),
            "{md}"
        );
    }

    #[test]
    fn trials_are_split_by_whether_a_chunk_of_theirs_was_refused() {
        // Oracle: refusals in trials 0 (2 refused, failed) and 1 (1, succeeded); none in 2
        // and 3 (both succeeded). Task-only: no refusal at all. The expert sent no chunk.
        let mut records = vec![];
        for (trial, refused, success) in [(0, 2, false), (1, 1, true), (2, 0, true), (3, 0, true)] {
            let mut r = rec(
                PolicyKind::Oracle,
                Task::C,
                Material::Cotton,
                trial,
                success,
            );
            r.chunks = 10;
            r.chunks_refused = refused;
            records.push(r);
        }
        records.push(rec(
            PolicyKind::TaskOnly,
            Task::C,
            Material::Cotton,
            0,
            false,
        ));
        let mut silent = rec(PolicyKind::Expert, Task::C, Material::Cotton, 0, true);
        silent.chunks = 0;
        records.push(silent);
        let t = compute(
            &records,
            &[Execution::Paper],
            &[PolicyKind::Expert, PolicyKind::TaskOnly, PolicyKind::Oracle],
            &[Task::C],
            &[Material::Cotton],
            0,
        );
        let rows = &t.executions[0].refusals;
        assert_eq!(
            rows.len(),
            2,
            "no row for a policy that sent no chunk: {rows:?}"
        );
        let oracle = rows
            .iter()
            .find(|r| r.policy == PolicyKind::Oracle)
            .unwrap();
        assert_eq!((oracle.trials, oracle.chunks, oracle.refused), (4, 40, 3));
        assert_eq!(oracle.with_refusal, Rate::of(1, 2));
        assert_eq!(oracle.without_refusal, Rate::of(2, 2));
        let task_only = rows
            .iter()
            .find(|r| r.policy == PolicyKind::TaskOnly)
            .unwrap();
        assert_eq!(task_only.with_refusal, None);
        assert_eq!(task_only.without_refusal, Rate::of(0, 1));
        let md = markdown(&t);
        assert!(
            md.contains(
                "| oracle | 4 | 3 of 43 (7.0 %) | 50.0 % (1/2) [9–91] | 100.0 % (2/2) [34–100] |"
            ),
            "{md}"
        );
    }

    #[test]
    fn pace_is_summarised_per_policy_from_its_real_clock_trials_only() {
        let pace = |starvations, idle_share, p50, max| crate::eval::store::Pace {
            starvations,
            idle_share,
            latency_p50_ms: p50,
            latency_max_ms: max,
        };
        let mut records = vec![];
        for (i, p) in [
            Some(pace(0, 0.0, Some(100.0), Some(150.0))),
            Some(pace(3, 0.3, Some(300.0), Some(900.0))),
            Some(pace(1, 0.1, Some(200.0), Some(250.0))),
            Some(pace(0, 1.0, None, None)),
            None,
        ]
        .into_iter()
        .enumerate()
        {
            let mut r = rec(
                PolicyKind::Oracle,
                Task::C,
                Material::Cotton,
                i as u32,
                true,
            );
            r.pace = p;
            records.push(r);
        }
        records.push(rec(
            PolicyKind::TaskOnly,
            Task::C,
            Material::Cotton,
            0,
            true,
        ));
        let t = compute(
            &records,
            &[Execution::Paper],
            &[PolicyKind::TaskOnly, PolicyKind::Oracle],
            &[Task::C],
            &[Material::Cotton],
            0,
        );
        let rows = &t.executions[0].pace;
        assert_eq!(
            rows.len(),
            1,
            "no row for a policy without real-clock trials"
        );
        let r = &rows[0];
        // The trial that pushed no chunk counts in the pace, not in the latencies.
        assert_eq!((r.policy, r.trials), (PolicyKind::Oracle, 4));
        assert!((r.starvations_per_trial - 1.0).abs() < 1e-12);
        assert!((r.idle_share - 1.4 / 4.0).abs() < 1e-12);
        assert_eq!(
            (r.latency_p50_ms, r.latency_max_ms),
            (Some(200.0), Some(900.0))
        );
        let md = markdown(&t);
        assert!(md.contains("### Pace on the real clock"), "{md}");
        assert!(
            md.contains("| oracle | 4 | 1.0 | 35.0 % | 200 ms | 900 ms |"),
            "{md}"
        );
    }

    #[test]
    fn rates_are_counted_per_material_per_cell_and_on_average() {
        let mut records = vec![];
        // Oracle: cotton C 2/2, cotton SV 1/2, silicone C 0/2. Specialist: cotton C 1/2.
        for (t, m, wins) in [
            (Task::C, Material::Cotton, [true, true]),
            (Task::SV, Material::Cotton, [true, false]),
            (Task::C, Material::Silicone, [false, false]),
        ] {
            for (i, w) in wins.into_iter().enumerate() {
                records.push(rec(PolicyKind::Oracle, t, m, i as u32, w));
            }
        }
        records.push(rec(
            PolicyKind::Specialist,
            Task::C,
            Material::Cotton,
            0,
            true,
        ));
        records.push(rec(
            PolicyKind::Specialist,
            Task::C,
            Material::Cotton,
            1,
            false,
        ));
        let policies = [PolicyKind::Specialist, PolicyKind::Oracle];
        let t = compute(
            &records,
            &[Execution::Paper],
            &policies,
            &[Task::C, Task::SV],
            &[Material::Silicone, Material::Cotton],
            0,
        );
        let e = &t.executions[0];
        let rate = |row: &RateRow, p: usize| row.rates[p].map(|r| (r.successes, r.trials));
        // Per material over both tasks.
        assert_eq!(rate(&e.by_material[0], 1), Some((0, 2)), "silicone, oracle");
        assert_eq!(rate(&e.by_material[1], 1), Some((3, 4)), "cotton, oracle");
        assert_eq!(
            rate(&e.by_material[0], 0),
            None,
            "no specialist trial on silicone"
        );
        assert_eq!(rate(&e.by_material[2], 1), Some((3, 6)), "oracle average");
        assert_eq!(
            rate(&e.by_material[2], 0),
            Some((1, 2)),
            "specialist average"
        );
        // Per cell: C silicone, C cotton, SV silicone, SV cotton.
        assert_eq!(rate(&e.by_cell[1], 1), Some((2, 2)));
        assert_eq!(rate(&e.by_cell[3], 1), Some((1, 2)));
        assert_eq!(rate(&e.by_cell[2], 1), None);
        let md = markdown(&t);
        assert!(md.contains("| cotton | 50.0 % (1/2)"), "{md}");
        assert!(
            md.contains("| *the paper's average* | 41.7 % | 60.0 % |"),
            "{md}"
        );
    }

    #[test]
    fn mcnemar_matches_the_binomial_tail() {
        // 10 against 2: (C(12,0) + C(12,1) + C(12,2)) / 2^12 = 79 / 4096, doubled.
        assert!((mcnemar_exact(10, 2) - 2.0 * 79.0 / 4096.0).abs() < 1e-12);
        assert!((mcnemar_exact(2, 10) - mcnemar_exact(10, 2)).abs() < 1e-15);
        // 5 against 0: 2 / 32.
        assert!((mcnemar_exact(5, 0) - 0.0625).abs() < 1e-12);
        // An even split, or none, says nothing.
        assert_eq!(mcnemar_exact(3, 3), 1.0);
        assert_eq!(mcnemar_exact(0, 0), 1.0);
        // Far out: finite, tiny, and symmetric (no overflow of the binomial coefficients).
        let p = mcnemar_exact(400, 100);
        assert!(p > 0.0 && p < 1e-30, "{p}");
        // Past 2⁻¹⁰⁷⁴ (a float's smallest): an even split of 3000 is still p = 1, and 1400
        // against 1600 is far from 0 (normal approximation: z = 3.65, p ≈ 2.6e-4).
        assert_eq!(mcnemar_exact(1500, 1500), 1.0);
        let p = mcnemar_exact(1400, 1600);
        assert!(p > 1e-4 && p < 6e-4, "{p}");
    }

    #[test]
    fn policies_and_schemes_are_paired_on_the_same_starts() {
        let mut records = vec![];
        // Oracle against Task-only on C cotton, trials 0-4: both, only oracle (×2), only
        // task-only, neither. Trial 5 has no task-only partner and is left out.
        for (trial, o, t) in [
            (0, true, true),
            (1, true, false),
            (2, true, false),
            (3, false, true),
            (4, false, false),
        ] {
            records.push(rec(PolicyKind::Oracle, Task::C, Material::Cotton, trial, o));
            records.push(rec(
                PolicyKind::TaskOnly,
                Task::C,
                Material::Cotton,
                trial,
                t,
            ));
        }
        records.push(rec(PolicyKind::Oracle, Task::C, Material::Cotton, 5, true));
        // The same trial numbers in another cell are other starts: paired within their cell.
        records.push(rec(
            PolicyKind::Oracle,
            Task::SV,
            Material::Cotton,
            0,
            false,
        ));
        records.push(rec(
            PolicyKind::TaskOnly,
            Task::SV,
            Material::Cotton,
            0,
            true,
        ));
        // The Oracle under async: trial 0 and 1 of C cotton, both succeeding.
        for trial in [0, 1] {
            let mut r = rec(PolicyKind::Oracle, Task::C, Material::Cotton, trial, true);
            r.key.execution = Execution::Async;
            records.push(r);
        }
        let t = compute(
            &records,
            &[Execution::Paper, Execution::Async],
            &[PolicyKind::TaskOnly, PolicyKind::Oracle],
            &[Task::C, Task::SV],
            &[Material::Cotton],
            0,
        );
        let row = &t.executions[0].paired[0];
        assert_eq!((row.a.as_str(), row.b.as_str()), ("task-only", "oracle"));
        assert_eq!(
            (row.pairs, row.both, row.only_a, row.only_b),
            (6, 1, 2, 2),
            "{row:?}"
        );
        assert_eq!(row.p_value, 1.0);
        assert!(
            t.executions[1].paired.is_empty(),
            "no task-only trial under async"
        );
        let schemes = &t.schemes_paired;
        assert_eq!(schemes.len(), 1, "{schemes:?}");
        assert_eq!(schemes[0].a, "oracle paper");
        assert_eq!(
            (
                schemes[0].pairs,
                schemes[0].both,
                schemes[0].only_a,
                schemes[0].only_b
            ),
            (2, 2, 0, 0)
        );
        let md = markdown(&t);
        assert!(
            md.contains("| task-only | oracle | 6 | 1 | 2 | 2 | 1 | 1.000 |"),
            "{md}"
        );
        assert!(
            md.contains("## Execution schemes on the same starts"),
            "{md}"
        );
    }

    #[test]
    fn the_estimator_is_scored_per_fifth_and_split_by_success() {
        let trace = |correct: [u32; 5], p: f64, at: f32| EstimatorTrace {
            fifths: correct
                .iter()
                .map(|&c| FifthScore {
                    n: 4,
                    correct: c,
                    p_true_sum: 4.0 * p,
                })
                .collect(),
            pooled: (0..5u8)
                .flat_map(|f| {
                    (0..2).map(move |k| PooledSample {
                        fifth: f,
                        values: vec![at, k as f32 * 0.01],
                    })
                })
                .collect(),
        };
        let mut records = vec![];
        // Four materials far apart in feature space: k-means finds them in every fifth.
        for (i, m) in Material::ALL.into_iter().enumerate() {
            let mut r = rec(PolicyKind::Estimated, Task::C, m, 0, i % 2 == 0);
            r.estimator = Some(trace(
                [0, 1, 2, 3, 4],
                if i % 2 == 0 { 0.9 } else { 0.3 },
                10.0 * i as f32,
            ));
            records.push(r);
        }
        let t = compute(
            &records,
            &[Execution::Paper],
            &[PolicyKind::Estimated],
            &[Task::C],
            &Material::ALL,
            1,
        );
        let e = &t.executions[0];
        let row = &e.estimator[0];
        assert_eq!(row.observations, 80);
        assert_eq!(
            row.fifths,
            vec![Some(0.0), Some(0.25), Some(0.5), Some(0.75), Some(1.0)]
        );
        assert!((row.accuracy.unwrap() - 0.5).abs() < 1e-12);
        assert_eq!(row.clusters, vec![Some(1.0); 5]);
        assert_eq!(row.materials_present, 4);
        let split = &e.success_split[0];
        assert_eq!(split.material, Material::Silicone);
        assert_eq!(split.succeeded.0, 1);
        assert!((split.succeeded.1.unwrap() - 0.9).abs() < 1e-12);
        assert_eq!(split.failed, (0, None));
        let split = &e.success_split[1];
        assert_eq!(split.failed.0, 1);
        assert!((split.failed.1.unwrap() - 0.3).abs() < 1e-12);
        assert!(e.estimator_table.is_empty(), "no Oracle trial");
    }

    #[test]
    fn the_estimator_table_scores_every_estimator_on_the_oracles_rollouts_only() {
        let trace = |correct: u32| EstimatorTrace {
            fifths: (0..5)
                .map(|_| FifthScore {
                    n: 2,
                    correct,
                    p_true_sum: 0.0,
                })
                .collect(),
            pooled: vec![],
        };
        let mut records = vec![];
        for trial in 0..2 {
            let mut r = rec(PolicyKind::Oracle, Task::C, Material::Cotton, trial, true);
            r.estimator = Some(trace(1));
            r.side_estimators.insert("specialist".into(), trace(2));
            records.push(r);
        }
        // An Estimated trial's estimator is not in Table I.
        let mut r = rec(PolicyKind::Estimated, Task::C, Material::Cotton, 0, true);
        r.estimator = Some(trace(0));
        records.push(r);
        let t = compute(
            &records,
            &[Execution::Paper],
            &[PolicyKind::Oracle, PolicyKind::Estimated],
            &[Task::C],
            &[Material::Cotton],
            0,
        );
        let table = &t.executions[0].estimator_table;
        assert_eq!(table.len(), 2);
        assert_eq!(
            (
                table[0].name.as_str(),
                table[0].episodes,
                table[0].observations
            ),
            ("estimator", 2, 20)
        );
        assert_eq!(table[0].accuracy, Some(0.5));
        assert_eq!(table[0].paper, None);
        assert_eq!(table[1].name, "specialist");
        assert_eq!(table[1].accuracy, Some(1.0));
        assert_eq!(table[1].paper, Some(0.7928));
        let md = markdown(&t);
        assert!(md.contains("| specialist | 2 | 20 | 100.0 % |"), "{md}");
    }
}
