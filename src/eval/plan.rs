//! What an evaluation runs: every trial of every (execution, policy, task, material) asked for,
//! in a fixed order, and the share of them one shard takes.
//!
//! A trial's start is drawn from `seed + trial`, whatever the policy, the task's board and the
//! material: the paper's "approximately matched" initial states are the same state here.

use dlo_config::{Execution, Material, Task};
use serde::{Deserialize, Serialize};

/// Who acts in a trial.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize, clap::ValueEnum,
)]
#[serde(rename_all = "kebab-case")]
pub enum PolicyKind {
    /// The scripted expert (privileged state): the demonstrations' source, an upper reference.
    Expert,
    /// One policy per cell, trained on that cell's demonstrations alone, no condition.
    Specialist,
    /// One policy conditioned on the task label only.
    TaskOnly,
    /// One policy conditioned on the task and the true material (one-hot).
    Oracle,
    /// The Oracle's weights conditioned on the estimator's probabilities, re-estimated every
    /// observation.
    Estimated,
}

impl PolicyKind {
    /// The label on the command line and in the tables.
    pub const fn name(self) -> &'static str {
        match self {
            PolicyKind::Expert => "expert",
            PolicyKind::Specialist => "specialist",
            PolicyKind::TaskOnly => "task-only",
            PolicyKind::Oracle => "oracle",
            PolicyKind::Estimated => "estimated",
        }
    }

    /// The paper's average success rate over its 12 cells (Table II), if it reports one.
    pub const fn paper_average(self) -> Option<f64> {
        match self {
            PolicyKind::Expert => None,
            PolicyKind::Specialist => Some(0.417),
            PolicyKind::TaskOnly => Some(0.458),
            PolicyKind::Oracle => Some(0.600),
            PolicyKind::Estimated => Some(0.608),
        }
    }
}

/// Which clock a trial runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Clock {
    /// The simulated controller waits for the worker: the policy's behaviour without its
    /// inference latency, as fast as the CPU runs it.
    Lockstep,
    /// The whole loop as `run` drives a robot: the simulated UR5e on its own 500 Hz clock over
    /// RTDE on loopback, the servo thread and the worker thread on the wall clock, so the
    /// policy's inference latency is part of the episode (a trial takes its simulated time).
    Real,
}

impl Clock {
    /// The label on the command line and in the manifest.
    pub const fn name(self) -> &'static str {
        match self {
            Clock::Lockstep => "lockstep",
            Clock::Real => "real",
        }
    }
}

/// One trial.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct TrialKey {
    /// How the policy's chunks follow one another.
    pub execution: Execution,
    /// Who acts.
    pub policy: PolicyKind,
    /// The board and start.
    pub task: Task,
    /// The DLO.
    pub material: Material,
    /// 0-based trial number within the cell.
    pub trial: u32,
}

impl TrialKey {
    /// The seed of the start's draw: the trial's number only, so every policy, scheme and cell
    /// starts from the same draw.
    pub fn seed(&self, base: u64) -> u64 {
        base + self.trial as u64
    }

    /// The seed of the policy's sampling noise: the start's seed offset by the cell, the same
    /// for every policy and execution scheme (matched), different between cells. With one seed
    /// for every cell, trial k of all twelve cells drew the same DDIM noise, so one unlucky draw
    /// failed a whole row of cells alike (measured: with seed 2000 every C and SH trial of one
    /// checkpoint released the DLO in its first chunk, with 2001–2003 none did).
    pub fn noise_seed(&self, base: u64) -> u64 {
        let cell = (self.task.index() * Material::ALL.len() + self.material.index()) as u64;
        self.seed(base)
            .wrapping_add((cell + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15))
    }

    /// A stable name, unique within an evaluation (the resume key).
    pub fn id(&self) -> String {
        format!(
            "{}/{}/{}/{}/{}",
            self.execution.name(),
            self.policy.name(),
            self.task.name(),
            self.material.name(),
            self.trial
        )
    }
}

/// The part of an evaluation one process runs: trial `k` of the plan belongs to shard
/// `k mod count` (round robin, so every shard gets every cell and policy).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Shard {
    /// 1-based.
    pub index: u32,
    /// Shards in all.
    pub count: u32,
}

impl Shard {
    /// The whole plan.
    pub const ALL: Shard = Shard { index: 1, count: 1 };

    /// Parses `i/n` (1 ≤ i ≤ n).
    pub fn parse(s: &str) -> Result<Shard, String> {
        let bad = || format!("--shard {s:?}: give i/n with 1 ≤ i ≤ n, e.g. 2/4");
        let (i, n) = s.split_once('/').ok_or_else(bad)?;
        let (index, count): (u32, u32) = (
            i.trim().parse().map_err(|_| bad())?,
            n.trim().parse().map_err(|_| bad())?,
        );
        if count == 0 || index == 0 || index > count {
            return Err(bad());
        }
        Ok(Shard { index, count })
    }

    /// Whether the plan's `k`-th trial is this shard's.
    pub fn takes(&self, k: usize) -> bool {
        k % self.count as usize == (self.index - 1) as usize
    }
}

impl std::fmt::Display for Shard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

/// Every trial, in order: execution, then trial number, then task, material and policy (so the
/// policies' matched trials run next to one another and an interrupted evaluation has every
/// policy's first trials).
pub fn plan(
    executions: &[Execution],
    policies: &[PolicyKind],
    tasks: &[Task],
    materials: &[Material],
    trials: u32,
) -> Vec<TrialKey> {
    let mut keys = Vec::new();
    for &execution in executions {
        for trial in 0..trials {
            for &task in tasks {
                for &material in materials {
                    for &policy in policies {
                        keys.push(TrialKey {
                            execution,
                            policy,
                            task,
                            material,
                            trial,
                        });
                    }
                }
            }
        }
    }
    keys
}

/// This shard's trials of `keys`.
pub fn shard_of(keys: &[TrialKey], shard: Shard) -> Vec<TrialKey> {
    keys.iter()
        .enumerate()
        .filter(|(k, _)| shard.takes(*k))
        .map(|(_, t)| *t)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    impl PolicyKind {
        /// The paper's four policies, in its table's order.
        const PAPER: [PolicyKind; 4] = [
            PolicyKind::Specialist,
            PolicyKind::TaskOnly,
            PolicyKind::Oracle,
            PolicyKind::Estimated,
        ];
    }

    #[test]
    fn the_plan_covers_every_combination_once_and_shards_partition_it() {
        let keys = plan(
            &[Execution::Paper, Execution::Async],
            &PolicyKind::PAPER,
            &Task::ALL,
            &Material::ALL,
            3,
        );
        assert_eq!(keys.len(), 2 * 4 * 3 * 4 * 3);
        let mut ids: Vec<String> = keys.iter().map(TrialKey::id).collect();
        ids.sort();
        ids.dedup();
        assert_eq!(ids.len(), keys.len(), "ids are unique");
        // Three shards: disjoint, together the plan, each with every policy.
        let mut all: Vec<String> = vec![];
        for i in 1..=3 {
            let part = shard_of(&keys, Shard { index: i, count: 3 });
            assert!(part.len() == keys.len() / 3);
            for p in PolicyKind::PAPER {
                assert!(part.iter().any(|k| k.policy == p));
            }
            all.extend(part.iter().map(TrialKey::id));
        }
        all.sort();
        assert_eq!(all, ids);
        // Matched starts: a trial's seed depends on its number only.
        let a = keys
            .iter()
            .find(|k| k.policy == PolicyKind::Oracle && k.trial == 2);
        let b = keys
            .iter()
            .find(|k| k.policy == PolicyKind::Specialist && k.trial == 2);
        assert_eq!(a.unwrap().seed(100), b.unwrap().seed(100));
        assert_eq!(a.unwrap().seed(100), 102);
    }

    #[test]
    fn sampling_noise_is_matched_across_policies_and_schemes_and_differs_between_cells() {
        let keys = plan(
            &[Execution::Paper, Execution::Async],
            &PolicyKind::PAPER,
            &Task::ALL,
            &Material::ALL,
            2,
        );
        let noise_of = |k: &TrialKey| k.noise_seed(2000);
        for k in &keys {
            for other in &keys {
                let same_cell =
                    (k.task, k.material, k.trial) == (other.task, other.material, other.trial);
                assert_eq!(
                    noise_of(k) == noise_of(other),
                    same_cell,
                    "{} against {}",
                    k.id(),
                    other.id()
                );
            }
        }
    }

    #[test]
    fn shards_are_parsed_with_their_bounds() {
        assert_eq!(Shard::parse("2/4"), Ok(Shard { index: 2, count: 4 }));
        for bad in ["0/4", "5/4", "1/0", "2", "a/b", ""] {
            let e = Shard::parse(bad).unwrap_err();
            assert!(e.contains("1 ≤ i ≤ n"), "{bad}: {e}");
        }
    }
}
