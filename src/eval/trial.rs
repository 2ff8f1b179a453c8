//! One trial of an evaluation: the policy's weights chosen by its kind (and, for the
//! Specialist, by the cell), its conditioning checked against that kind, then one episode in
//! lock-step from the trial's start, judged by the world; the estimator's output over the
//! episode kept per fifth.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use dlo_config::{Config, Execution, Material, StatePart, Task};
use ml_worker::estimator::MaterialEstimator;
use sim::expert_episode::{EpisodeSpec, LEAD_TIME};

use super::plan::{Clock, PolicyKind, TrialKey};
use super::store::{EstimatorTrace, FifthScore, Pace, PooledSample, TrialRecord};
use crate::rollout::EstimateSample;
use crate::worker_setup::PolicySource;

/// Pooled features kept per fifth of an episode for the clustering.
const POOLED_PER_FIFTH: usize = 4;

/// Where the weights come from, as given on the command line.
#[derive(Debug, Clone, Default)]
pub struct Weights {
    /// Directory of the Specialists, one per cell (`TASK_MATERIAL`).
    pub specialist: Option<PathBuf>,
    /// The Task-only checkpoint.
    pub task_only: Option<PathBuf>,
    /// The Oracle checkpoint.
    pub oracle: Option<PathBuf>,
    /// The estimator.
    pub estimator: Option<PathBuf>,
    /// Estimators scored beside the Oracle, by name.
    pub table: Vec<(String, PathBuf)>,
}

/// Every policy an evaluation needs, loaded and checked before the first trial.
pub struct Runner {
    config: Config,
    specialists: BTreeMap<(usize, usize), PolicySource>,
    task_only: Option<PolicySource>,
    oracle: Option<PolicySource>,
    estimator: Option<MaterialEstimator>,
    table: Vec<(String, MaterialEstimator)>,
    time_limit: f64,
    seed: u64,
    /// Where each trial's recording goes, if anywhere.
    record: Option<PathBuf>,
    /// The clock the trials run on.
    clock: Clock,
}

/// A policy checkpoint: the directory itself (a LeRobot `pretrained_model/` or an RMB
/// checkpoint), or a `train policy` output directory's last checkpoint.
fn policy_dir(p: &Path) -> PathBuf {
    let trained = p.join("checkpoints/last/pretrained_model");
    if !p.join("config.json").exists() && trained.join("config.json").exists() {
        trained
    } else {
        p.to_path_buf()
    }
}

/// An estimator directory, or a `train estimator` output directory's last checkpoint.
fn estimator_dir(p: &Path) -> PathBuf {
    let trained = p.join("checkpoints/last");
    if !p.join("estimator_meta.json").exists() && trained.join("estimator_meta.json").exists() {
        trained
    } else {
        p.to_path_buf()
    }
}

/// Loads the checkpoint at `path` for `kind`, refusing one conditioned otherwise.
pub(crate) fn load_policy(
    config: &Config,
    path: &Path,
    kind: PolicyKind,
    what: &str,
) -> Result<PolicySource, String> {
    let mut c = config.clone();
    c.worker.checkpoint = policy_dir(path).display().to_string();
    c.worker.estimator = String::new();
    // Loading alone: the material is forced so that no estimator is asked for.
    c.worker.material = Some(Material::Cotton);
    let models = crate::worker_setup::load(&c)?;
    let PolicySource::Checkpoint(p) = &models.policy else {
        return Err(format!("{what}: {} is not a checkpoint", path.display()));
    };
    let (material, task) = (
        p.spec().uses(StatePart::Material),
        p.spec().uses(StatePart::Task),
    );
    let (want_material, want_task, fix) = match kind {
        PolicyKind::Specialist => (
            false,
            false,
            "--conditioning none --only-task T --only-material M",
        ),
        PolicyKind::TaskOnly => (false, true, "--conditioning task"),
        _ => (true, true, "--conditioning task+material"),
    };
    if (material, task) != (want_material, want_task) {
        let has = match (material, task) {
            (true, true) => "task and material",
            (true, false) => "material only",
            (false, true) => "task only",
            (false, false) => "nothing",
        };
        return Err(format!(
            "{what} = {}: the checkpoint is conditioned on {has}; a {} policy is trained with `train policy {fix}`",
            path.display(),
            kind.name()
        ));
    }
    Ok(models.policy)
}

/// Loads the Specialist of the cell `task` × `material` from `dir/TASK_MATERIAL` (a checkpoint or
/// a `train policy` output), the layout `eval --specialist` and `collect --source specialists:`
/// read; a missing cell is refused naming the `train policy` command that makes it. `what` names
/// the option that gave `dir`, as the user wrote it.
pub(crate) fn load_specialist(
    config: &Config,
    dir: &Path,
    task: Task,
    material: Material,
    what: &str,
) -> Result<PolicySource, String> {
    let (t, m) = (task.name(), material.name());
    let cell = dir.join(format!("{t}_{m}"));
    if !cell.exists() {
        return Err(format!(
            "{what}: no {} for the cell {t} {m} (train it with `train policy --conditioning none --only-task {t} --only-material {m} --out {}`)",
            cell.display(),
            cell.display()
        ));
    }
    load_policy(config, &cell, PolicyKind::Specialist, what)
}

impl Runner {
    /// Loads what `policies` need over the cells of `tasks` × `materials`; every missing or
    /// mismatched checkpoint is named with the option that gives it.
    #[allow(clippy::too_many_arguments)]
    pub fn load(
        config: &mut Config,
        policies: &[PolicyKind],
        weights: &Weights,
        tasks: &[Task],
        materials: &[Material],
        time_limit: f64,
        seed: u64,
        record: Option<PathBuf>,
        clock: Clock,
    ) -> Result<Runner, String> {
        let need = |p: PolicyKind| policies.contains(&p);
        let required = |v: &Option<PathBuf>, flag: &str, who: &str| -> Result<PathBuf, String> {
            v.clone()
                .ok_or_else(|| format!("--policies {who} needs {flag}"))
        };
        let mut specialists = BTreeMap::new();
        if need(PolicyKind::Specialist) {
            let dir = required(
                &weights.specialist,
                "--specialist DIR (one checkpoint per cell, TASK_MATERIAL)",
                "specialist",
            )?;
            for &t in tasks {
                for &m in materials {
                    let what = format!("--specialist {}", dir.display());
                    let p = load_specialist(config, &dir, t, m, &what)?;
                    specialists.insert((t.index(), m.index()), p);
                }
            }
        }
        let task_only = if need(PolicyKind::TaskOnly) {
            let p = required(&weights.task_only, "--task-only CHECKPOINT", "task-only")?;
            Some(load_policy(
                config,
                &p,
                PolicyKind::TaskOnly,
                "--task-only",
            )?)
        } else {
            None
        };
        let oracle = if need(PolicyKind::Oracle) || need(PolicyKind::Estimated) {
            let p = required(
                &weights.oracle,
                "--oracle CHECKPOINT (the Estimated policy runs the Oracle's weights)",
                "oracle/estimated",
            )?;
            Some(load_policy(config, &p, PolicyKind::Oracle, "--oracle")?)
        } else {
            None
        };
        let estimator = match &weights.estimator {
            Some(p) => Some(
                MaterialEstimator::load(&estimator_dir(p))
                    .map_err(|e| format!("--estimator {}: {e}", p.display()))?,
            ),
            None if need(PolicyKind::Estimated) => {
                return Err(
                    "--policies estimated needs --estimator DIR (a `train estimator` output)"
                        .into(),
                );
            }
            None => None,
        };
        if !weights.table.is_empty() && !need(PolicyKind::Oracle) {
            return Err("--table-estimator scores estimators on the Oracle's rollouts: add oracle to --policies".into());
        }
        let mut table = vec![];
        for (name, p) in &weights.table {
            if table.iter().any(|(n, _)| n == name) {
                return Err(format!("--table-estimator {name}: the name is given twice"));
            }
            let e = MaterialEstimator::load(&estimator_dir(p))
                .map_err(|e| format!("--table-estimator {name}={}: {e}", p.display()))?;
            table.push((name.clone(), e));
        }
        Ok(Runner {
            config: config.clone(),
            table,
            specialists,
            task_only,
            oracle,
            estimator,
            time_limit,
            seed,
            record,
            clock,
        })
    }

    /// Where trial `key`'s recording goes, when recordings were asked for.
    fn record_path(&self, key: &TrialKey) -> Option<PathBuf> {
        self.record.as_ref().map(|dir| {
            dir.join(format!(
                "{}_{}_{}_{}_trial-{}.rrd",
                key.execution.name(),
                key.policy.name(),
                key.task.name(),
                key.material.name(),
                key.trial
            ))
        })
    }

    /// Writes trial `key`'s recording, when recordings were asked for.
    fn write_record(
        &self,
        key: &TrialKey,
        r: Option<&sim::expert_episode::EpisodeRecord>,
    ) -> Result<(), String> {
        let (Some(path), Some(r)) = (self.record_path(key), r) else {
            return Ok(());
        };
        let summary =
            crate::world_log::write_episode(&path, &self.config, key.task, key.material, r)?;
        tracing::info!("recording {summary}");
        Ok(())
    }

    /// Runs one trial.
    pub fn run(&self, key: &TrialKey) -> Result<TrialRecord, String> {
        let seed = key.seed(self.seed);
        let began = Instant::now();
        // Every trial is scored the same way: a success or a strict success only without a
        // servo fault, judged when the world gave a verdict.
        let record = |verdict: Option<&sim::dlo::success::Verdict>,
                      fault: Option<String>,
                      sim_time: f64,
                      (chunks, chunks_refused): (u64, u64),
                      estimator: Option<EstimatorTrace>| TrialRecord {
            key: *key,
            seed,
            success: verdict.is_some_and(|v| v.success) && fault.is_none(),
            strict: verdict.is_some_and(|v| v.strict) && fault.is_none(),
            judged: verdict.is_some(),
            outcome: outcome_text(verdict, fault.as_deref()),
            fault,
            sim_time,
            wall_s: began.elapsed().as_secs_f64(),
            chunks,
            chunks_refused,
            estimator,
            side_estimators: BTreeMap::new(),
            pace: None,
            boundaries: vec![],
        };
        if key.policy == PolicyKind::Expert {
            let spec = EpisodeSpec {
                task: key.task,
                material: key.material,
                tuned_for: key.material,
                seed,
                time_limit: self.time_limit,
                lead_time: LEAD_TIME,
                record: self.record.is_some(),
                vary: 0.0,
            };
            let out = sim::expert_episode::run_episode(&self.config, &spec)?;
            self.write_record(key, out.record.as_deref())?;
            return Ok(record(
                out.verdict.as_ref(),
                out.fault.clone(),
                out.sim_time,
                (out.chunks_sent, out.chunks_refused),
                None,
            ));
        }
        let (policy, estimator, forced) = match key.policy {
            PolicyKind::Specialist => (
                self.specialists
                    .get(&(key.task.index(), key.material.index()))
                    .ok_or_else(|| {
                        format!(
                            "no specialist for {} {}",
                            key.task.name(),
                            key.material.name()
                        )
                    })?,
                None,
                None,
            ),
            PolicyKind::TaskOnly => (
                self.task_only.as_ref().ok_or("no task-only policy")?,
                None,
                None,
            ),
            // The Oracle is told the material; the estimator, if given, runs beside it unheard
            // (its accuracy on the Oracle's rollouts is the paper's held-out test).
            PolicyKind::Oracle => (
                self.oracle.as_ref().ok_or("no oracle policy")?,
                self.estimator.clone(),
                Some(key.material),
            ),
            PolicyKind::Estimated => (
                self.oracle.as_ref().ok_or("no oracle policy")?,
                Some(self.estimator.clone().ok_or("no estimator")?),
                None,
            ),
            PolicyKind::Expert => unreachable!("run above"),
        };
        let mut config = self.config.clone();
        config.worker.material = forced;
        config.worker.seed = key.noise_seed(self.seed);
        config.worker.execution = key.execution;
        if key.execution == Execution::Paper {
            config.worker.inpaint = false;
        }
        config.worker.task = key.task;
        if self.clock == Clock::Real {
            let out = self.real_clock_episode(key, &config, policy, estimator, seed)?;
            let mut r = record(
                out.verdict.as_ref(),
                out.fault.clone(),
                out.robot_time,
                (out.chunks, out.chunks_refused),
                (!out.estimates.is_empty()).then(|| trace_of(&out.estimates, key.material)),
            );
            if out.pace.starvations > 0 {
                r.outcome.push_str(&format!(
                    "; the servo's queue ran dry {} times",
                    out.pace.starvations
                ));
            }
            r.pace = Some(out.pace);
            r.boundaries = out.boundaries;
            return Ok(r);
        }
        let side = if key.policy == PolicyKind::Oracle {
            self.table
                .iter()
                .map(|(name, e)| crate::rollout::SideEstimator {
                    name: name.clone(),
                    estimator: e.clone(),
                })
                .collect()
        } else {
            vec![]
        };
        let out = crate::rollout::run_policy_episode_watched(
            &config,
            policy.clone(),
            estimator,
            side,
            key.task,
            key.material,
            seed,
            0.0,
            self.time_limit,
            0,
            self.record.is_some(),
            &mut |_, _| Ok(()),
        )?;
        self.write_record(key, out.record.as_deref())?;
        let trace = (!out.estimates.is_empty()).then(|| trace_of(&out.estimates, key.material));
        let side: BTreeMap<String, EstimatorTrace> = out
            .side_estimates
            .iter()
            .map(|(name, samples)| (name.clone(), trace_of(samples, key.material)))
            .collect();
        let mut r = record(
            out.verdict.as_ref(),
            out.fault.clone(),
            out.sim_time,
            (out.chunks, out.chunks_refused),
            trace,
        );
        if out.chunks_refused > 0 {
            r.outcome.push_str(&format!(
                "; {} of {} chunks refused by the worker's checks",
                out.chunks_refused,
                out.chunks + out.chunks_refused
            ));
        }
        r.side_estimators = side;
        r.boundaries = out.boundaries;
        Ok(r)
    }
}

/// What a real-clock trial came to.
struct RealOutcome {
    verdict: Option<sim::dlo::success::Verdict>,
    /// Robot time from arming to the stop (the telemetry's clock), s.
    robot_time: f64,
    chunks: u64,
    chunks_refused: u64,
    fault: Option<String>,
    estimates: Vec<EstimateSample>,
    pace: Pace,
    boundaries: Vec<viz::analysis::boundaries::Boundary>,
}

impl Runner {
    /// One episode of the whole loop on the real clock (`run`'s bring-up: the simulated UR5e
    /// holding the trial's DLO, RTDE on loopback, the servo and the worker on their threads),
    /// until the world judges the DLO, the time limit, or a fault.
    fn real_clock_episode(
        &self,
        key: &TrialKey,
        config: &Config,
        policy: &PolicySource,
        estimator: Option<MaterialEstimator>,
        seed: u64,
    ) -> Result<RealOutcome, String> {
        let recording = match self.record_path(key) {
            Some(path) => crate::recording::Recording::open(
                &crate::recording::RecordArgs {
                    record: Some(path),
                    connect: None,
                    spawn: false,
                    no_record: false,
                },
                config,
                Some(key.material),
            )?,
            None => None,
        };
        let keep_estimates = estimator.is_some();
        let action_dt = policy.action_dt();
        let session = crate::run::Session {
            source: None,
            models: Some(crate::worker_setup::Models {
                policy: policy.clone(),
                estimator,
                cameras: None,
            }),
            world: Some(sim::WorldSpec {
                task: key.task,
                material: key.material,
                seed,
                tool_offset: config.servo.workspace.tool_offset,
                vary: 0.0,
                physics: config.world,
            }),
            recording,
            duration: Some(std::time::Duration::from_secs_f64(self.time_limit)),
            until_judged: true,
            injections: vec![],
            progress: crate::supervisor::Progress::Quiet,
            keep_estimates,
            keep_command_log: true,
            frames: None,
        };
        crate::run::run_session(config, session, |ended, p2, _gripper, robot| {
            if ended.why == crate::supervisor::StopReason::Signal {
                // An interrupted trial is not a result: it is left for the resume to run.
                return Err("interrupted by a signal".to_string());
            }
            let counters = ended.outcome.servo.counters();
            let verdict = crate::run::Ended::world_verdict(robot);
            let mut faults = ended.faults(&p2.sum);
            // Refused here counts every chunk the worker did not send, too old ones included.
            let (mut refused, mut latency) = (0, None);
            match ended.worker_end() {
                Some(w) => {
                    refused = w.counts.refused + w.counts.stale;
                    latency = w.latency_p50_max_ms();
                    faults.extend(w.failure());
                }
                None => faults.push("the chunk source was not the worker".into()),
            }
            let armed = p2.sum.armed_samples.max(1);
            if let Some(r) = p2.recording.take() {
                tracing::info!("recording {}", r.finish());
            }
            Ok(RealOutcome {
                verdict,
                robot_time: p2.sum.armed_span.map_or(0.0, |(a, b)| b - a),
                chunks: counters.chunks_accepted,
                chunks_refused: refused,
                fault: (!faults.is_empty()).then(|| faults.join("; ")),
                estimates: std::mem::take(&mut p2.reports.estimates),
                boundaries: p2
                    .sum
                    .command_log
                    .take()
                    .map(|log| log.boundaries(action_dt, config.servo.workspace.tool_offset))
                    .unwrap_or_default(),
                pace: Pace {
                    starvations: counters.starvations,
                    idle_share: 1.0 - p2.sum.tracking_samples as f64 / armed as f64,
                    latency_p50_ms: latency.map(|l| l.0),
                    latency_max_ms: latency.map(|l| l.1),
                },
            })
        })
        .map_err(|crate::run::Refused(e)| e)?
    }
}

fn outcome_text(v: Option<&sim::dlo::success::Verdict>, fault: Option<&str>) -> String {
    match (v, fault) {
        (_, Some(f)) => format!("servo fault: {f}"),
        (Some(v), None) => v.to_string(),
        (None, None) => {
            "failure: not judged (never released and settled within the time limit)".into()
        }
    }
}

/// The estimator's samples of one episode scored against its `material`, per fifth (by
/// observation order, as `inspect` divides a run), with a few pooled features per fifth.
pub fn trace_of(samples: &[EstimateSample], material: Material) -> EstimatorTrace {
    let truth = material.index();
    let n = samples.len();
    let mut fifths = vec![FifthScore::default(); 5];
    let mut members: Vec<Vec<usize>> = vec![vec![]; 5];
    for (i, s) in samples.iter().enumerate() {
        let f = (i * 5 / n.max(1)).min(4);
        let best = s
            .probabilities
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.total_cmp(b.1))
            .map_or(0, |(k, _)| k);
        fifths[f].n += 1;
        fifths[f].correct += (best == truth) as u32;
        fifths[f].p_true_sum += s.probabilities[truth] as f64;
        members[f].push(i);
    }
    let mut pooled = vec![];
    for (f, m) in members.iter().enumerate() {
        let take = m.len().min(POOLED_PER_FIFTH);
        for j in 0..take {
            let i = m[j * m.len() / take];
            if !samples[i].pooled.is_empty() {
                pooled.push(PooledSample {
                    fifth: f as u8,
                    values: samples[i].pooled.clone(),
                });
            }
        }
    }
    EstimatorTrace { fifths, pooled }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_episodes_estimates_are_scored_per_fifth_against_its_material() {
        // Ten observations of cotton (index 3): wrong for the first four, right after.
        let samples: Vec<EstimateSample> = (0..10)
            .map(|i| EstimateSample {
                t: i as f64,
                probabilities: if i < 4 {
                    [0.7, 0.1, 0.1, 0.1]
                } else {
                    [0.1, 0.1, 0.2, 0.6]
                },
                pooled: vec![i as f32],
            })
            .collect();
        let t = trace_of(&samples, Material::Cotton);
        assert_eq!(t.fifths.iter().map(|f| f.n).collect::<Vec<_>>(), vec![2; 5]);
        assert_eq!(
            t.fifths.iter().map(|f| f.correct).collect::<Vec<_>>(),
            vec![0, 0, 2, 2, 2]
        );
        assert!((t.fifths[0].p_true_sum - 0.2).abs() < 1e-6);
        assert!((t.mean_p_true().unwrap() - (4.0 * 0.1 + 6.0 * 0.6) / 10.0).abs() < 1e-6);
        // Two observations per fifth: both kept, tagged with their fifth.
        assert_eq!(t.pooled.len(), 10);
        assert_eq!(t.pooled[9].fifth, 4);
        assert_eq!(t.pooled[9].values, vec![9.0]);
        assert_eq!(trace_of(&[], Material::Cotton).observations(), 0);
    }
}
