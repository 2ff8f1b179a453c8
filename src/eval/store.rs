//! An evaluation's directory: `manifest.json` (what was asked, so a resumed or merged evaluation
//! can be checked against it) and `trials.jsonl` (one line per finished trial, appended and
//! synced as each ends, so a killed evaluation loses at most the trials in flight).

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use clap::ValueEnum;
use serde::{Deserialize, Serialize};

use super::plan::{PolicyKind, Shard, TrialKey};

/// What an evaluation was asked to run; a resume must ask the same.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// Format version of the directory.
    pub version: u32,
    /// `--execution`, `--policies`, `--tasks`, `--materials` as names.
    pub executions: Vec<String>,
    /// Policies.
    pub policies: Vec<String>,
    /// Tasks.
    pub tasks: Vec<String>,
    /// Materials.
    pub materials: Vec<String>,
    /// Trials per cell.
    pub trials: u32,
    /// Base seed.
    pub seed: u64,
    /// Simulated seconds after which a trial is given up.
    pub time_limit: f64,
    /// Where each policy's weights come from (policy name → path), as given.
    pub checkpoints: BTreeMap<String, String>,
    /// The shard this directory holds (None: all of it, or a merge).
    pub shard: Option<Shard>,
    /// The clock the trials ran on (`lockstep` or `real`; directories written before the real
    /// clock existed are lock-step).
    #[serde(default = "lockstep")]
    pub clock: String,
}

fn lockstep() -> String {
    "lockstep".into()
}

/// How the loop kept pace in a real-clock trial.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Pace {
    /// Times the servo's chunk queue ran dry and it braked to a hold.
    pub starvations: u64,
    /// Share of the armed ticks in which the servo followed no chunk (holding or braking).
    pub idle_share: f64,
    /// The median latency (observation to push) of the chunks the worker pushed, ms (None:
    /// it pushed none).
    pub latency_p50_ms: Option<f64>,
    /// Their largest latency, ms.
    pub latency_max_ms: Option<f64>,
}

/// The current [`Manifest::version`].
pub const VERSION: u32 = 1;

/// One fifth of an episode, as the estimator saw it.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct FifthScore {
    /// Observations in this fifth.
    pub n: u32,
    /// Of those, whose most probable material is the true one.
    pub correct: u32,
    /// Sum over them of the probability given to the true material.
    pub p_true_sum: f64,
}

/// A pooled feature of the estimator kept for the clustering analysis.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PooledSample {
    /// The fifth of the episode it is from (0–4).
    pub fifth: u8,
    /// The feature.
    pub values: Vec<f32>,
}

/// What the estimator made of one trial.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EstimatorTrace {
    /// Per fifth of the episode (five entries).
    pub fifths: Vec<FifthScore>,
    /// A few pooled features per fifth, evenly spaced.
    pub pooled: Vec<PooledSample>,
}

impl EstimatorTrace {
    /// Observations over the whole episode.
    pub fn observations(&self) -> u32 {
        self.fifths.iter().map(|f| f.n).sum()
    }

    /// Mean probability of the true material over the episode (None: no observation).
    pub fn mean_p_true(&self) -> Option<f64> {
        let n = self.observations();
        (n > 0).then(|| self.fifths.iter().map(|f| f.p_true_sum).sum::<f64>() / n as f64)
    }
}

/// One finished trial.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrialRecord {
    /// Which trial.
    #[serde(flatten)]
    pub key: TrialKey,
    /// The start's seed.
    pub seed: u64,
    /// The world's success test (inside the groove's outline seen from above), and no fault.
    pub success: bool,
    /// The strict variant (whole cross-section inside).
    pub strict: bool,
    /// Whether the world judged the DLO at all (released and settled within the limit).
    pub judged: bool,
    /// The verdict or why there was none, in words.
    pub outcome: String,
    /// A servo fault that ended the trial.
    pub fault: Option<String>,
    /// Simulated time, s.
    pub sim_time: f64,
    /// Wall time, s.
    pub wall_s: f64,
    /// Chunks sent to the servo.
    pub chunks: u64,
    /// Chunks refused: the worker's checks for a policy (limits, jumps from the trajectory),
    /// the servo for the expert.
    #[serde(default)]
    pub chunks_refused: u64,
    /// The estimator's view of the episode (policies that ran one).
    pub estimator: Option<EstimatorTrace>,
    /// The estimators scored beside the Oracle (the estimator table), by name.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub side_estimators: BTreeMap<String, EstimatorTrace>,
    /// How the loop kept pace (real-clock trials).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pace: Option<Pace>,
    /// Every chunk boundary of the episode: the commanded TCP velocity's change across it and
    /// how the condition moved (lock-step policy trials).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub boundaries: Vec<viz::analysis::boundaries::Boundary>,
}

/// Opens an evaluation's directory: creates it with `manifest`, or checks that the one there
/// asked the same (naming the first setting that differs), and returns the trials done so far.
pub fn open(dir: &Path, manifest: &Manifest) -> Result<Vec<TrialRecord>, String> {
    std::fs::create_dir_all(dir).map_err(|e| format!("cannot create {}: {e}", dir.display()))?;
    let path = dir.join("manifest.json");
    if path.exists() {
        let there = read_manifest(dir)?;
        if let Some(what) = difference(&there, manifest) {
            return Err(format!(
                "{} holds an evaluation with other settings ({what}): resume it with the same \
                 settings, or give another --out",
                dir.display()
            ));
        }
    } else {
        let text = serde_json::to_string_pretty(manifest).map_err(|e| e.to_string())?;
        write_replacing(&path, text.as_bytes())?;
    }
    read_trials(dir)
}

/// The manifest in `dir`.
pub fn read_manifest(dir: &Path) -> Result<Manifest, String> {
    let path = dir.join("manifest.json");
    let text = std::fs::read_to_string(&path).map_err(|e| {
        format!(
            "cannot read {}: {e} (not an evaluation's directory?)",
            path.display()
        )
    })?;
    let m: Manifest =
        serde_json::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))?;
    if m.version != VERSION {
        return Err(format!(
            "{}: version {} (this build reads {VERSION})",
            path.display(),
            m.version
        ));
    }
    Ok(m)
}

/// The first setting two manifests disagree on, ignoring the shard.
pub fn difference(a: &Manifest, b: &Manifest) -> Option<String> {
    let pairs: [(&str, String, String); 9] = [
        ("clock", a.clock.clone(), b.clock.clone()),
        ("execution", a.executions.join(","), b.executions.join(",")),
        ("policies", a.policies.join(","), b.policies.join(",")),
        ("tasks", a.tasks.join(","), b.tasks.join(",")),
        ("materials", a.materials.join(","), b.materials.join(",")),
        ("trials", a.trials.to_string(), b.trials.to_string()),
        ("seed", a.seed.to_string(), b.seed.to_string()),
        (
            "time limit",
            a.time_limit.to_string(),
            b.time_limit.to_string(),
        ),
        (
            "checkpoints",
            format!("{:?}", a.checkpoints),
            format!("{:?}", b.checkpoints),
        ),
    ];
    pairs
        .into_iter()
        .find(|(_, x, y)| x != y)
        .map(|(what, x, y)| format!("{what} {x} there, {y} asked"))
}

/// Two evaluations' manifests as one: shards of one evaluation, or evaluations of other policies
/// on the same starts (the same clock, executions, cells, trials, seed and time limit), so
/// policies evaluated at different times join into one table. A weight both name must be the
/// same path, else the same policy would stand for two networks.
pub fn joined(a: &Manifest, b: &Manifest) -> Result<Manifest, String> {
    // Every setting but the policies and their weights (checked below) must agree.
    let mut b_settings = b.clone();
    b_settings.policies = a.policies.clone();
    b_settings.checkpoints = a.checkpoints.clone();
    if let Some(what) = difference(a, &b_settings) {
        return Err(what);
    }
    let mut out = a.clone();
    out.shard = None;
    for (name, path) in &b.checkpoints {
        match a.checkpoints.get(name) {
            Some(there) if there != path => {
                return Err(format!("{name} {there} there, {path} asked"));
            }
            Some(_) => {}
            None => {
                out.checkpoints.insert(name.clone(), path.clone());
            }
        }
    }
    let mut kinds: Vec<PolicyKind> = a
        .policies
        .iter()
        .chain(&b.policies)
        .map(|p| {
            PolicyKind::from_str(p, false)
                .map_err(|_| format!("policy {p:?} is not one this build knows"))
        })
        .collect::<Result<_, _>>()?;
    kinds.sort();
    kinds.dedup();
    out.policies = kinds.iter().map(|k| k.name().to_string()).collect();
    Ok(out)
}

/// The trials recorded in `dir`. A last line cut short (the process killed while writing it)
/// is dropped and the file repaired; a damaged line before it is an error naming the line.
pub fn read_trials(dir: &Path) -> Result<Vec<TrialRecord>, String> {
    let path = trials_path(dir);
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(vec![]),
        Err(e) => return Err(format!("cannot read {}: {e}", path.display())),
    };
    let mut records = Vec::new();
    let mut good_len = 0usize;
    let lines: Vec<&str> = text.split_inclusive('\n').collect();
    for (i, line) in lines.iter().enumerate() {
        let complete = line.ends_with('\n');
        match serde_json::from_str::<TrialRecord>(line.trim_end()) {
            Ok(r) if complete => {
                records.push(r);
                good_len += line.len();
            }
            _ if i + 1 == lines.len() => {
                tracing::warn!(
                    "{}: its last line was cut short (an interrupted write); that trial runs again",
                    path.display()
                );
                write_replacing(&path, &text.as_bytes()[..good_len])?;
            }
            Err(e) => {
                return Err(format!(
                    "{} line {}: {e} (a damaged record: remove the line to run that trial again)",
                    path.display(),
                    i + 1
                ));
            }
            Ok(_) => unreachable!("an incomplete line is the last"),
        }
    }
    Ok(records)
}

/// Appends `record` to `dir`'s trials and syncs it.
pub fn append(dir: &Path, record: &TrialRecord) -> Result<(), String> {
    let path = trials_path(dir);
    let mut line = serde_json::to_string(record).map_err(|e| e.to_string())?;
    line.push('\n');
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&path)
        .map_err(|e| format!("cannot open {}: {e}", path.display()))?;
    f.write_all(line.as_bytes())
        .and_then(|()| f.sync_data())
        .map_err(|e| format!("cannot write {}: {e}", path.display()))
}

/// Writes `bytes` to `path` through a temporary file renamed over it.
pub fn write_replacing(path: &Path, bytes: &[u8]) -> Result<(), String> {
    let tmp: PathBuf = path.with_extension("partial");
    std::fs::write(&tmp, bytes)
        .and_then(|()| std::fs::rename(&tmp, path))
        .map_err(|e| format!("cannot write {}: {e}", path.display()))
}

fn trials_path(dir: &Path) -> PathBuf {
    dir.join("trials.jsonl")
}

#[cfg(test)]
mod tests {
    use super::*;
    use dlo_config::{Execution, Material, Task};

    fn manifest() -> Manifest {
        Manifest {
            version: VERSION,
            executions: vec!["paper".into()],
            policies: vec!["expert".into()],
            tasks: vec!["C".into()],
            materials: vec!["cotton".into()],
            trials: 2,
            seed: 0,
            time_limit: 30.0,
            checkpoints: BTreeMap::new(),
            shard: None,
            clock: "lockstep".into(),
        }
    }

    fn record(trial: u32) -> TrialRecord {
        TrialRecord {
            key: TrialKey {
                execution: Execution::Paper,
                policy: PolicyKind::Expert,
                task: Task::C,
                material: Material::Cotton,
                trial,
            },
            seed: trial as u64,
            success: trial.is_multiple_of(2),
            strict: false,
            judged: true,
            outcome: "success".into(),
            fault: None,
            sim_time: 20.0,
            wall_s: 0.5,
            chunks: 3,
            chunks_refused: 0,
            estimator: Some(EstimatorTrace {
                fifths: vec![
                    FifthScore {
                        n: 2,
                        correct: 1,
                        p_true_sum: 0.75
                    };
                    5
                ],
                pooled: vec![PooledSample {
                    fifth: 0,
                    values: vec![0.5, -1.0],
                }],
            }),
            side_estimators: BTreeMap::new(),
            pace: (trial == 1).then_some(Pace {
                starvations: 2,
                idle_share: 0.25,
                latency_p50_ms: Some(120.0),
                latency_max_ms: None,
            }),
            boundaries: vec![viz::analysis::boundaries::Boundary {
                t: 1.5,
                seq_before: 1,
                seq_after: 2,
                jump_mm_per_step: 0.25,
                condition_shift: 0.0,
                change: viz::analysis::boundaries::ConditionChange::Still,
            }],
        }
    }

    #[test]
    fn trials_survive_a_cut_last_line_and_a_resume_with_other_settings_is_refused() {
        let dir = std::env::temp_dir().join(format!("dlo-eval-store-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        assert!(open(&dir, &manifest()).unwrap().is_empty());
        append(&dir, &record(0)).unwrap();
        append(&dir, &record(1)).unwrap();
        // A write cut short: half of a third line.
        let line = serde_json::to_string(&record(2)).unwrap();
        let mut f = std::fs::OpenOptions::new()
            .append(true)
            .open(dir.join("trials.jsonl"))
            .unwrap();
        f.write_all(&line.as_bytes()[..line.len() / 2]).unwrap();
        drop(f);
        let back = open(&dir, &manifest()).unwrap();
        assert_eq!(back, vec![record(0), record(1)], "the cut line is dropped");
        append(&dir, &record(2)).unwrap();
        assert_eq!(read_trials(&dir).unwrap().len(), 3, "the file was repaired");
        let mut other = manifest();
        other.trials = 5;
        let e = open(&dir, &other).unwrap_err();
        assert!(e.contains("trials 2 there, 5 asked"), "{e}");
        let mut other = manifest();
        other.clock = "real".into();
        let e = open(&dir, &other).unwrap_err();
        assert!(e.contains("clock lockstep there, real asked"), "{e}");
        // A manifest written before the clock was recorded is a lock-step one.
        let old = serde_json::to_string(&manifest())
            .unwrap()
            .replace(",\"clock\":\"lockstep\"", "");
        assert!(!old.contains("clock"), "{old}");
        let parsed: Manifest = serde_json::from_str(&old).unwrap();
        assert_eq!(parsed, manifest());
        // A damaged line in the middle is named, not skipped.
        let text = std::fs::read_to_string(dir.join("trials.jsonl")).unwrap();
        std::fs::write(dir.join("trials.jsonl"), text.replacen("{", "{oops", 2)).unwrap();
        let e = read_trials(&dir).unwrap_err();
        assert!(e.contains("line 1") || e.contains("line 2"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn evaluations_of_other_policies_on_the_same_starts_join_and_others_do_not() {
        let mut oracle = manifest();
        oracle.policies = vec!["oracle".into(), "estimated".into()];
        oracle
            .checkpoints
            .insert("oracle".into(), "w/oracle".into());
        oracle
            .checkpoints
            .insert("estimator".into(), "w/est".into());
        let mut task_only = manifest();
        task_only.policies = vec!["task-only".into()];
        task_only
            .checkpoints
            .insert("task-only".into(), "w/task".into());
        task_only.shard = Some(Shard { index: 1, count: 2 });
        let j = joined(&task_only, &oracle).unwrap();
        assert_eq!(j.policies, ["task-only", "oracle", "estimated"]);
        assert_eq!(j.checkpoints.len(), 3);
        assert_eq!(j.shard, None);
        // The same policy with other weights would be two networks under one name.
        let mut other = oracle.clone();
        other
            .checkpoints
            .insert("oracle".into(), "w/oracle-2".into());
        let e = joined(&oracle, &other).unwrap_err();
        assert!(e.contains("oracle w/oracle there, w/oracle-2 asked"), "{e}");
        // Other starts are not the same trials.
        let mut seed = task_only.clone();
        seed.seed = 7;
        let e = joined(&oracle, &seed).unwrap_err();
        assert!(e.contains("seed 0 there, 7 asked"), "{e}");
        let mut policy = task_only.clone();
        policy.policies = vec!["nobody".into()];
        assert!(joined(&oracle, &policy).unwrap_err().contains("\"nobody\""));
    }

    #[test]
    fn a_trace_sums_its_fifths() {
        let t = record(0).estimator.unwrap();
        assert_eq!(t.observations(), 10);
        assert_eq!(t.fifths.iter().map(|f| f.correct).sum::<u32>(), 5);
        assert!((t.mean_p_true().unwrap() - 0.375).abs() < 1e-12);
    }
}
