//! `dlo-servo eval`: the paper's protocol in the simulated world, through the servo, its
//! limiter and the ML worker that drive a real UR5e, stepped in lock-step with the simulated
//! controller. Every policy meets the same starts (`seed + trial`); each trial runs from the
//! grasped start to release and settling and is judged by the world's success test. The tables
//! (`tables`) are written as markdown and JSON into the evaluation's directory, which also
//! holds every finished trial (`store`), so an interrupted evaluation resumes where it stopped
//! and shards run on several machines, or policies evaluated at different times on the same
//! starts, join with `eval merge`.

pub mod plan;
pub mod store;
pub mod tables;
pub(crate) mod trial;

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use dlo_config::{Execution, Material, Task};
use indicatif::{ProgressBar, ProgressStyle};

use plan::{Clock, PolicyKind, Shard, TrialKey};
use store::{Manifest, TrialRecord};

/// `dlo-servo eval [OPTIONS]` or `dlo-servo eval merge`.
#[derive(Debug, clap::Args)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
pub struct EvalCli {
    #[command(subcommand)]
    command: Option<EvalCommand>,
    #[command(flatten)]
    args: EvalArgs,
}

#[derive(Debug, clap::Subcommand)]
enum EvalCommand {
    /// Joins the directories of an evaluation's shards, or of evaluations of other policies on
    /// the same starts (same clock, executions, cells, trials, seed and time limit), into one
    /// and writes its tables.
    Merge(MergeArgs),
}

/// One evaluation (or one shard of it).
#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    /// Policies, comma-separated: expert, specialist, task-only, oracle, estimated.
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        default_value = "specialist,task-only,oracle,estimated"
    )]
    policies: Vec<PolicyKind>,
    /// Tasks, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "C,SV,SH", value_parser = parse_task)]
    tasks: Vec<Task>,
    /// Materials, comma-separated, or `all`.
    #[arg(long, default_value = "all", value_parser = parse_materials)]
    materials: MaterialList,
    /// Trials per cell and policy (the paper: 10).
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u32).range(1..=10_000))]
    trials: u32,
    /// Base seed: trial k of every cell and policy starts from the draw of seed + k.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Execution schemes, comma-separated: `paper` (the paper's synchronous loop, 8 of 16
    /// actions, then infer again) and `async` (real-time chunking with the committed prefix
    /// inpainted).
    #[arg(long, value_delimiter = ',', default_value = "paper,async", value_parser = parse_execution)]
    execution: Vec<Execution>,
    /// The clock: `lockstep` (the simulated controller waits for the worker: the policy's
    /// behaviour without its inference latency) or `real` (the loop as `run` drives a robot,
    /// the simulated UR5e over RTDE on its own clock: inference latency included, one trial at
    /// a time, each taking its simulated time).
    #[arg(long, value_enum, default_value = "lockstep")]
    clock: Clock,
    /// The Specialist checkpoints: a directory with one per cell, named `TASK_MATERIAL`
    /// (`C_silicone`, `SV_thin_acrylic`…), each a checkpoint or a `train policy` output.
    #[arg(long)]
    specialist: Option<PathBuf>,
    /// The Task-only checkpoint (or its `train policy` output directory).
    #[arg(long)]
    task_only: Option<PathBuf>,
    /// The Oracle checkpoint (task + material conditioned); the Estimated policy uses it too.
    #[arg(long)]
    oracle: Option<PathBuf>,
    /// The material estimator (its directory, or its `train estimator` output): conditions the
    /// Estimated policy and is scored on the Oracle's rollouts too.
    #[arg(long)]
    estimator: Option<PathBuf>,
    /// More estimators scored on the Oracle's rollouts beside `--estimator` (the method's
    /// Table I), `NAME=DIR`, comma-separated or repeated. Named after their training set
    /// (`expert`, `task-only`, `specialist`) or variant (`small`), the paper's figure is shown
    /// beside theirs.
    #[arg(long, value_delimiter = ',', value_parser = parse_named)]
    table_estimator: Vec<(String, PathBuf)>,
    /// Simulated seconds after which a trial is given up (judged a failure).
    #[arg(long, default_value_t = 60.0, value_parser = crate::cli_numbers::run_seconds)]
    time_limit: f64,
    /// This process's share of the trials, `i/n`; join the shards with `eval merge`.
    #[arg(long, value_parser = Shard::parse)]
    shard: Option<Shard>,
    /// Trials run at once, one thread each.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u16).range(1..=256))]
    jobs: u16,
    /// The evaluation's directory (created; an existing one with the same settings is resumed).
    #[arg(long, default_value = "eval")]
    out: PathBuf,
    /// Print the tables as JSON instead of markdown.
    #[arg(long)]
    json: bool,
    /// Write each trial as a Rerun recording `DIR/EXECUTION_POLICY_TASK_MATERIAL_trial-K.rrd`
    /// (the servo's telemetry and events, the board, the DLO at 10 Hz, its release and
    /// verdict), which `inspect` reads.
    #[arg(long)]
    record: Option<PathBuf>,
    /// Configuration file (default: the built-in sim profile).
    #[arg(long)]
    config: Option<PathBuf>,
}

/// `eval merge`.
#[derive(Debug, clap::Args)]
struct MergeArgs {
    /// The directories to join.
    #[arg(required = true)]
    shards: Vec<PathBuf>,
    /// The merged evaluation's directory (created; must not hold another evaluation).
    #[arg(long)]
    out: PathBuf,
    /// Print the tables as JSON instead of markdown.
    #[arg(long)]
    json: bool,
}

/// Materials on the command line.
#[derive(Debug, Clone)]
struct MaterialList(Vec<Material>);

fn parse_named(s: &str) -> Result<(String, PathBuf), String> {
    match s.split_once('=') {
        Some((name, dir)) if !name.trim().is_empty() && !dir.trim().is_empty() => {
            if name.trim() == tables::MAIN_ESTIMATOR {
                return Err(format!(
                    "{name:?} names the --estimator: choose another name"
                ));
            }
            Ok((name.trim().to_string(), PathBuf::from(dir.trim())))
        }
        _ => Err(format!(
            "{s:?}: give NAME=DIR, e.g. specialist=w/estimator-specialist"
        )),
    }
}

fn parse_task(s: &str) -> Result<Task, String> {
    s.trim().parse()
}

fn parse_execution(s: &str) -> Result<Execution, String> {
    s.trim().parse()
}

fn parse_materials(s: &str) -> Result<MaterialList, String> {
    if s.trim() == "all" {
        return Ok(MaterialList(Material::ALL.to_vec()));
    }
    s.split(',')
        .map(|m| m.trim().parse())
        .collect::<Result<Vec<Material>, String>>()
        .map(MaterialList)
}

/// Runs `eval`.
pub fn run(cli: EvalCli) -> ExitCode {
    let result = match cli.command {
        Some(EvalCommand::Merge(m)) => merge(&m),
        None => evaluate(&cli.args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("eval: {e}");
            ExitCode::from(1)
        }
    }
}

fn dedup<T: PartialEq + Copy>(v: &[T]) -> Vec<T> {
    let mut out: Vec<T> = vec![];
    for x in v {
        if !out.contains(x) {
            out.push(*x);
        }
    }
    out
}

fn manifest_of(args: &EvalArgs, policies: &[PolicyKind], shard: Option<Shard>) -> Manifest {
    let mut checkpoints = BTreeMap::new();
    for (name, p) in [
        ("specialist", &args.specialist),
        ("task-only", &args.task_only),
        ("oracle", &args.oracle),
        ("estimator", &args.estimator),
    ] {
        if let Some(p) = p {
            checkpoints.insert(name.to_string(), p.display().to_string());
        }
    }
    for (name, p) in &args.table_estimator {
        checkpoints.insert(format!("table-estimator {name}"), p.display().to_string());
    }
    Manifest {
        version: store::VERSION,
        executions: dedup(&args.execution)
            .iter()
            .map(|e| e.name().into())
            .collect(),
        policies: policies.iter().map(|p| p.name().into()).collect(),
        tasks: dedup(&args.tasks).iter().map(|t| t.name().into()).collect(),
        materials: dedup(&args.materials.0)
            .iter()
            .map(|m| m.name().into())
            .collect(),
        trials: args.trials,
        seed: args.seed,
        time_limit: args.time_limit,
        checkpoints,
        shard,
        clock: args.clock.name().into(),
    }
}

/// What the real clock cannot do, named with the way that can.
fn check_real_clock(args: &EvalArgs) -> Result<(), String> {
    if args.clock != Clock::Real {
        return Ok(());
    }
    if args.policies.contains(&PolicyKind::Expert) {
        return Err("--clock real runs the learned policies through the worker; the expert reads the simulator's state between periods and runs in lock-step only (evaluate it with --clock lockstep)".into());
    }
    if !args.table_estimator.is_empty() {
        return Err("--table-estimator scores estimators on the frames of lock-step rollouts; give it with --clock lockstep".into());
    }
    if args.jobs > 1 {
        return Err(format!(
            "--jobs {} with --clock real: trials on the real clock run one at a time (two would share the CPUs the worker's latency is measured on, and the simulated UR5e's ports); split them across machines with --shard i/n",
            args.jobs
        ));
    }
    Ok(())
}

fn evaluate(args: &EvalArgs) -> Result<(), String> {
    check_real_clock(args)?;
    let mut config = crate::load_config(args.config.as_ref(), None)?;
    if config.robot.kind != dlo_config::RobotKind::Sim {
        return Err("eval runs the simulated world: give a configuration with robot.kind = \"sim\" (or none, for the built-in sim profile)".into());
    }
    let policies = dedup(&args.policies);
    let executions = dedup(&args.execution);
    let tasks = dedup(&args.tasks);
    let materials = dedup(&args.materials.0);
    let runner = trial::Runner::load(
        &mut config,
        &policies,
        &trial::Weights {
            specialist: args.specialist.clone(),
            task_only: args.task_only.clone(),
            oracle: args.oracle.clone(),
            estimator: args.estimator.clone(),
            table: args.table_estimator.clone(),
        },
        &tasks,
        &materials,
        args.time_limit,
        args.seed,
        args.record.clone(),
        args.clock,
    )?;
    let shard = args.shard.unwrap_or(Shard::ALL);
    let manifest = manifest_of(args, &policies, args.shard);
    let done = store::open(&args.out, &manifest)?;
    let done_ids: BTreeSet<String> = done.iter().map(|r| r.key.id()).collect();
    let keys = plan::shard_of(
        &plan::plan(&executions, &policies, &tasks, &materials, args.trials),
        shard,
    );
    let todo: Vec<TrialKey> = keys
        .iter()
        .filter(|k| !done_ids.contains(&k.id()))
        .copied()
        .collect();
    println!(
        "eval: {} trials (shard {shard}), {} done before, {} to run, into {}",
        keys.len(),
        keys.len() - todo.len(),
        todo.len(),
        args.out.display()
    );
    let bar = ProgressBar::new(todo.len() as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{bar:30} {pos}/{len} trials, {msg} [{elapsed} elapsed, {eta} left]",
        )
        .map_err(|e| e.to_string())?,
    );
    let mut tally: BTreeMap<(Execution, PolicyKind), (u32, u32)> = BTreeMap::new();
    for r in &done {
        let t = tally.entry((r.key.execution, r.key.policy)).or_default();
        t.0 += r.success as u32;
        t.1 += 1;
    }
    let began = Instant::now();
    for batch in todo.chunks(args.jobs as usize) {
        let results: Vec<Result<TrialRecord, String>> = std::thread::scope(|scope| {
            let handles: Vec<_> = batch
                .iter()
                .map(|key| {
                    let runner = &runner;
                    scope.spawn(move || runner.run(key))
                })
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().unwrap_or_else(|_| Err("a trial panicked".into())))
                .collect()
        });
        for result in results {
            let record = result?;
            store::append(&args.out, &record)?;
            let t = tally
                .entry((record.key.execution, record.key.policy))
                .or_default();
            t.0 += record.success as u32;
            t.1 += 1;
            bar.println(format!(
                "{:<5} {:<10} {:<2} {:<13} trial {:<3} {} ({:.0} s simulated in {:.1} s)",
                record.key.execution.name(),
                record.key.policy.name(),
                record.key.task.name(),
                record.key.material.name(),
                record.key.trial,
                record.outcome,
                record.sim_time,
                record.wall_s
            ));
            bar.inc(1);
            bar.set_message(
                tally
                    .iter()
                    .map(|((e, p), (k, n))| format!("{} {} {k}/{n}", e.name(), p.name()))
                    .collect::<Vec<_>>()
                    .join(", "),
            );
        }
    }
    bar.finish_and_clear();
    if !todo.is_empty() {
        println!(
            "eval: {} trials in {:.1} s ({:.2} s each)",
            todo.len(),
            began.elapsed().as_secs_f64(),
            began.elapsed().as_secs_f64() / todo.len() as f64
        );
    }
    let records = store::read_trials(&args.out)?;
    report(&args.out, &records, &manifest, args.json)
}

/// Writes `results.md` and `results.json` into `dir` and prints one of them.
fn report(dir: &Path, records: &[TrialRecord], m: &Manifest, json: bool) -> Result<(), String> {
    let parse = |names: &[String], what: &str| -> Result<Vec<String>, String> {
        if names.is_empty() {
            Err(format!("{}: the manifest lists no {what}", dir.display()))
        } else {
            Ok(names.to_vec())
        }
    };
    let executions: Vec<Execution> = parse(&m.executions, "execution")?
        .iter()
        .map(|s| s.parse())
        .collect::<Result<_, _>>()?;
    let policies: Vec<PolicyKind> = parse(&m.policies, "policy")?
        .iter()
        .map(|s| {
            <PolicyKind as clap::ValueEnum>::from_str(s, false)
                .map_err(|e| format!("policy {s:?}: {e}"))
        })
        .collect::<Result<_, _>>()?;
    let tasks: Vec<Task> = m
        .tasks
        .iter()
        .map(|s| s.parse())
        .collect::<Result<_, _>>()?;
    let materials: Vec<Material> = m
        .materials
        .iter()
        .map(|s| s.parse())
        .collect::<Result<_, _>>()?;
    let t = tables::compute(records, &executions, &policies, &tasks, &materials, m.seed);
    let md = format!(
        "# Evaluation\n\n{} trials of {} asked ({} per cell and policy, seed {}, time limit {} s, {} clock{}).\n\n{}",
        records.len(),
        executions.len() * policies.len() * tasks.len() * materials.len() * m.trials as usize
            / m.shard.map_or(1, |s| s.count as usize),
        m.trials,
        m.seed,
        m.time_limit,
        m.clock,
        m.shard.map_or(String::new(), |s| format!(", shard {s}")),
        tables::markdown(&t)
    );
    let js = serde_json::to_string_pretty(&t).map_err(|e| e.to_string())?;
    for e in &t.executions {
        let bar = |r: &Option<tables::Rate>| {
            r.map(|r| viz::analysis::plots::RateBar {
                rate: r.rate,
                low: r.low,
                high: r.high,
            })
        };
        let groups: Vec<Vec<Option<viz::analysis::plots::RateBar>>> = e
            .by_material
            .iter()
            .map(|row| row.rates.iter().map(bar).collect())
            .collect();
        let references: Vec<Option<f64>> = e.policies.iter().map(|p| p.paper_average()).collect();
        let png = dir.join(format!("table2_{}.png", e.execution.name()));
        viz::analysis::plots::rates_png(&png, &groups, &references).map_err(|e| e.to_string())?;
    }
    store::write_replacing(&dir.join("results.md"), md.as_bytes())?;
    store::write_replacing(&dir.join("results.json"), js.as_bytes())?;
    if json {
        println!("{js}");
    } else {
        println!("{md}");
    }
    eprintln!(
        "eval: tables in {} and {}",
        dir.join("results.md").display(),
        dir.join("results.json").display()
    );
    Ok(())
}

fn merge(args: &MergeArgs) -> Result<(), String> {
    let mut merged = store::read_manifest(&args.shards[0])?;
    merged.shard = None;
    let mut by_id: BTreeMap<String, TrialRecord> = BTreeMap::new();
    for dir in &args.shards {
        let m = store::read_manifest(dir)?;
        merged = store::joined(&merged, &m).map_err(|what| {
            format!(
                "{} does not join {}: neither a shard of one evaluation nor other policies on \
                 the same starts ({what})",
                dir.display(),
                args.shards[0].display()
            )
        })?;
        for r in store::read_trials(dir)? {
            by_id.entry(r.key.id()).or_insert(r);
        }
    }
    let out_manifest = args.out.join("manifest.json");
    if out_manifest.exists() {
        return Err(format!(
            "{} already holds an evaluation: give an empty --out",
            args.out.display()
        ));
    }
    store::open(&args.out, &merged)?;
    let records: Vec<TrialRecord> = by_id.into_values().collect();
    for r in &records {
        store::append(&args.out, r)?;
    }
    let expected = merged.executions.len()
        * merged.policies.len()
        * merged.tasks.len()
        * merged.materials.len()
        * merged.trials as usize;
    if records.len() < expected {
        eprintln!(
            "eval merge: {} of {expected} trials present: the missing ones belong to shards not \
             given or not finished (resume those with the same command)",
            records.len()
        );
    }
    report(&args.out, &records, &merged, args.json)
}
