//! `dlo-servo train policy|estimator`: the method's two networks trained from datasets
//! `collect` wrote (LeRobot v3.0), on this machine, to checkpoints `run` loads. A progress bar
//! shows loss and throughput; the curves go to a Rerun recording (`OUT/train.rrd` unless told
//! otherwise); `--resume` continues an interrupted run from its last checkpoint.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Args, Subcommand};
use dlo_config::{Material, Task};
use dlo_train::estimator::{self, EstimatorRun, EstimatorTrainConfig};
use dlo_train::policy::{self, Conditioning, PolicyRun, PolicyTrainConfig};
use dlo_train::policy_eval;
use dlo_train::progress::{EpochReport, Progress, StepReport};
use indicatif::{ProgressBar, ProgressStyle};
use viz::SinkTarget;
use viz::training::{EpochFigures, TrainingLog};

/// What to train.
#[derive(Debug, Subcommand)]
pub enum TrainCommand {
    /// The material–task conditioned diffusion policy (LeRobot `pretrained_model/` out).
    Policy(PolicyArgs),
    /// The online material estimator (`estimator.safetensors` + `estimator_meta.json` out).
    Estimator(EstimatorArgs),
    /// A trained estimator's per-sample accuracy and confusion matrix on a dataset's episodes.
    EvalEstimator(EvalEstimatorArgs),
    /// A policy checkpoint's open-loop action error on a dataset's episodes (per cell, beside
    /// the error of holding the observed state), through the runtime's inference.
    EvalPolicy(EvalPolicyArgs),
}

/// `train eval-policy`.
#[derive(Debug, Args)]
pub struct EvalPolicyArgs {
    /// The checkpoint: a `pretrained_model/` directory or `OUT/checkpoints/NNNN` (`…/last`).
    #[arg(long)]
    checkpoint: PathBuf,
    /// The dataset whose demonstrations the actions are compared with (held-out episodes).
    #[arg(long)]
    data: PathBuf,
    /// The policy is run at every this many frames of each episode.
    #[arg(long, default_value_t = 8, value_parser = clap::value_parser!(u32).range(1..=10_000))]
    stride: u32,
    /// Seed of the DDIM noise.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Print the report as JSON instead of a table.
    #[arg(long)]
    json: bool,
}

/// `train eval-estimator`.
#[derive(Debug, Args)]
pub struct EvalEstimatorArgs {
    /// The checkpoint directory (`OUT/checkpoints/NNNN` or `OUT/checkpoints/last`).
    #[arg(long)]
    checkpoint: PathBuf,
    /// The dataset whose episodes are classified (held-out episodes, or a policy's rollouts).
    #[arg(long)]
    data: PathBuf,
    /// A window ends at every this many frames (default: as trained).
    #[arg(long)]
    window_stride: Option<usize>,
}

/// What both trainers take.
#[derive(Debug, Args)]
pub struct CommonArgs {
    /// The training dataset (a LeRobot v3.0 directory, as `collect` writes).
    #[arg(long)]
    data: PathBuf,
    /// A validation dataset of held-out episodes (default: 4 % of the training episodes, at
    /// least one, are held out).
    #[arg(long)]
    val: Option<PathBuf>,
    /// Output directory: `checkpoints/NNNN/`, `checkpoints/last`, `train.rrd`.
    #[arg(long)]
    out: PathBuf,
    /// A preset: `sim` (this machine), `paper` (an accelerator), `tiny` (seconds; tests);
    /// the estimator also has `small` (the paper's smallest variant at full input size).
    #[arg(long, default_value = "sim")]
    size: String,
    /// A TOML file of settings laid over the preset (any field of the training config; see
    /// docs/training.md).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Epochs (overrides the preset and the file).
    #[arg(long)]
    epochs: Option<usize>,
    /// Stop after this many optimiser steps (a short run).
    #[arg(long)]
    max_steps: Option<usize>,
    /// Batch size.
    #[arg(long)]
    batch_size: Option<usize>,
    /// Base learning rate.
    #[arg(long)]
    lr: Option<f64>,
    /// Seed of every random draw (initialisation, noise, crops, dropout, shuffling).
    #[arg(long)]
    seed: Option<u64>,
    /// Continue from the last checkpoint in OUT.
    #[arg(long)]
    resume: bool,
    /// Where the curves go: an `.rrd` file (default `OUT/train.rrd`), `spawn` (a viewer), or
    /// `none`.
    #[arg(long)]
    rerun: Option<String>,
}

/// `train policy`.
#[derive(Debug, Args)]
pub struct PolicyArgs {
    #[command(flatten)]
    common: CommonArgs,
    /// What the policy is conditioned on: `none` (Specialist), `task` (Task-only) or
    /// `task+material` (Oracle; the Estimated policy runs these weights).
    #[arg(long, default_value = "task+material")]
    conditioning: String,
    /// Only episodes of this material (with `--conditioning none`: a Specialist).
    #[arg(long)]
    only_material: Option<Material>,
    /// Only episodes of this task.
    #[arg(long)]
    only_task: Option<Task>,
    /// Train on episodes marked failed too.
    #[arg(long)]
    include_failed: bool,
}

/// `train estimator`.
#[derive(Debug, Args)]
pub struct EstimatorArgs {
    #[command(flatten)]
    common: CommonArgs,
    /// How the LSTM's outputs are pooled: `attention` (the paper's), or the ablations `last`
    /// and `mean`.
    #[arg(long)]
    pooling: Option<String>,
    /// Dropout before the classifier's output (0.15 in the paper; 0.25 its ablation).
    #[arg(long)]
    dropout: Option<f64>,
}

/// Keeps freed tensor buffers in the process instead of returning them to the kernel: a
/// training step allocates and frees hundreds of large tensors, and glibc's defaults give every
/// buffer above 128 KiB its own mapping, so each step page-faulted its memory in afresh (17 %
/// of a sim-size policy step on the 2-core EPYC).
pub fn keep_freed_memory() {
    // SAFETY: mallopt only sets allocator parameters; it is called before the training threads
    // allocate, and the values are within glibc's documented ranges.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
        libc::mallopt(libc::M_TOP_PAD, 256 << 20);
    }
}

/// Fixes candle's thread counts for the process. Two settings, each left alone where the user
/// has set it:
///
/// - `RAYON_NUM_THREADS` at the count candle would choose itself (the physical cores): without
///   it, candle 0.11 counts the physical cores again (reading `/proc/cpuinfo`) at every matrix
///   product, hundreds of times per training step: 5–10 % of a `sim` policy step on the 2-core
///   EPYC.
/// - `CANDLE_NUM_THREADS=1`: candle's element-wise operations then run on the calling thread
///   instead of candle's own pool of spinning workers. That pool and rayon's (the matrix
///   products and the fused operations) are two sets of busy-waiting threads on the same cores;
///   on the 2-core EPYC the step was 4–8 % faster on an idle machine with the pool off, and
///   twice as fast with any other process running (policy step 2.09 → 0.97 s), where the
///   caller waits spinning for a pool worker the scheduler has not run.
///
/// Call it before any thread starts.
pub fn pin_thread_count() {
    for (name, value) in [
        ("RAYON_NUM_THREADS", candle_core::utils::get_num_threads()),
        ("CANDLE_NUM_THREADS", 1),
    ] {
        if std::env::var_os(name).is_none() {
            // SAFETY: setting the environment races only with other threads reading it, and
            // the callers run this before starting any thread.
            unsafe { std::env::set_var(name, value.to_string()) };
        }
    }
}

/// Runs a `train` command.
pub fn run(cmd: TrainCommand) -> ExitCode {
    pin_thread_count();
    keep_freed_memory();
    let result = dlo_train::on_compute_threads(|| match cmd {
        TrainCommand::Policy(a) => train_policy(a),
        TrainCommand::Estimator(a) => train_estimator(a),
        TrainCommand::EvalEstimator(a) => eval_estimator(a),
        TrainCommand::EvalPolicy(a) => eval_policy(a),
    });
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(2)
        }
    }
}

/// A preset with a settings file laid over it.
struct Overlaid<T> {
    /// The settings.
    config: T,
    /// Whether the file set a step budget (`max_steps`) of its own, which `--epochs` then
    /// leaves alone.
    file_sets_max_steps: bool,
}

/// Lays the TOML file's fields over `preset` (unknown fields are refused by name).
fn overlay<T: serde::Serialize + serde::de::DeserializeOwned>(
    preset: T,
    file: Option<&Path>,
) -> Result<Overlaid<T>, String> {
    let Some(path) = file else {
        return Ok(Overlaid {
            config: preset,
            file_sets_max_steps: false,
        });
    };
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let over: toml::Table = text
        .parse()
        .map_err(|e| format!("{}: not valid TOML: {e}", path.display()))?;
    let mut base = toml::Table::try_from(&preset).map_err(|e| e.to_string())?;
    let file_sets_max_steps = over.contains_key("max_steps");
    // Epochs set by hand replace a preset's step budget (the `sim` policy's), unless the file
    // sets a budget of its own.
    if over.contains_key("epochs") && !file_sets_max_steps {
        base.remove("max_steps");
    }
    for (k, v) in over {
        base.insert(k, v);
    }
    let config = base
        .try_into()
        .map_err(|e| format!("{}: {e}", path.display()))?;
    Ok(Overlaid {
        config,
        file_sets_max_steps,
    })
}

/// The progress bar and the Rerun curves.
struct Reporter {
    bar: ProgressBar,
    log: Option<TrainingLog>,
    step: usize,
    samples: usize,
    seconds: f64,
    classes: Vec<&'static str>,
}

impl Reporter {
    fn new(common: &CommonArgs) -> Result<Self, String> {
        let target = match common.rerun.as_deref() {
            Some("none") => None,
            Some("spawn") => Some(SinkTarget::Spawn),
            Some(path) => Some(SinkTarget::Record(PathBuf::from(path))),
            None => Some(SinkTarget::Record(common.out.join("train.rrd"))),
        };
        let log = match target {
            Some(t) => Some(TrainingLog::new(
                viz::sink::open("dlo-servo-train", &t).map_err(|e| e.to_string())?,
            )),
            None => None,
        };
        let bar = ProgressBar::new(0);
        bar.set_style(
            ProgressStyle::with_template(
                "{elapsed_precise} [{bar:30}] {pos}/{len} steps, eta {eta} | {msg}",
            )
            .expect("a valid template")
            .progress_chars("=> "),
        );
        Ok(Self {
            bar,
            log,
            step: 0,
            samples: 0,
            seconds: 0.0,
            classes: Material::NAMES.to_vec(),
        })
    }

    /// A line above the bar, or on stderr when there is no terminal to draw the bar on.
    fn line(&self, text: &str) {
        if self.bar.is_hidden() {
            eprintln!("{text}");
        } else {
            self.bar.println(text);
        }
    }

    fn finish(&self) {
        self.bar.finish_and_clear();
        if let Some(l) = &self.log {
            l.flush();
        }
    }
}

impl Progress for Reporter {
    fn step(&mut self, r: &StepReport) {
        self.bar.set_length(r.total_steps as u64);
        self.bar.set_position(r.step as u64);
        self.step = r.step;
        self.samples += r.samples;
        self.seconds += r.seconds;
        self.bar.set_message(format!(
            "epoch {} loss {:.4} lr {:.2e} {:.1} samples/s",
            r.epoch + 1,
            r.loss,
            r.lr,
            self.samples as f64 / self.seconds.max(1e-9)
        ));
        if let Some(l) = &self.log {
            let _ = l.step(r.step, r.loss, r.lr);
        }
        // Without a terminal the bar is not drawn: a line every tenth of the run instead.
        let tenth = (r.total_steps / 10).max(1);
        if self.bar.is_hidden() && (r.step.is_multiple_of(tenth) || r.step == r.total_steps) {
            eprintln!(
                "step {}/{}: {} ({:.0} s so far)",
                r.step,
                r.total_steps,
                self.bar.message(),
                self.seconds
            );
        }
    }

    fn epoch(&mut self, r: &EpochReport) {
        let mut line = format!(
            "epoch {}: train loss {:.4}, validation loss {:.4}",
            r.epoch + 1,
            r.train_loss,
            r.val_loss
        );
        if let Some(a) = r.val_accuracy {
            line += &format!(", validation accuracy {:.1} %", 100.0 * a);
        }
        if let Some(c) = &r.checkpoint {
            line += &format!("; checkpoint {}", c.display());
        }
        self.line(&line);
        if let (Some(m), true) = (&r.confusion, r.val_accuracy.is_some()) {
            self.line(&viz::training::confusion_text(&self.classes, m));
        }
        if let Some(l) = &self.log {
            let _ = l.epoch(
                self.step,
                &EpochFigures {
                    train_loss: r.train_loss,
                    val_loss: r.val_loss,
                    val_accuracy: r.val_accuracy,
                    confusion: r.confusion.as_deref().map(|m| (&self.classes[..], m)),
                },
            );
        }
    }

    fn message(&mut self, line: &str) {
        self.line(line);
        if let Some(l) = &self.log {
            let _ = l.message(line);
        }
    }
}

fn train_policy(a: PolicyArgs) -> Result<(), String> {
    let c = &a.common;
    let Overlaid {
        config: mut cfg,
        file_sets_max_steps,
    } = overlay(
        PolicyTrainConfig::preset(&c.size).map_err(|e| e.to_string())?,
        c.config.as_deref(),
    )?;
    cfg.conditioning = a.conditioning.parse::<Conditioning>()?;
    if a.only_material.is_some() {
        cfg.only_material = a.only_material;
    }
    if a.only_task.is_some() {
        cfg.only_task = a.only_task;
    }
    cfg.include_failed |= a.include_failed;
    apply_common(
        c,
        file_sets_max_steps,
        &mut cfg.epochs,
        &mut cfg.max_steps,
        &mut cfg.batch_size,
        &mut cfg.lr,
        &mut cfg.seed,
    );
    if cfg.conditioning == Conditioning::None
        && cfg.only_material.is_none()
        && cfg.only_task.is_none()
    {
        eprintln!(
            "note: --conditioning none over every cell trains one unconditioned policy; the paper's Specialist is one per cell (--only-material M --only-task T)"
        );
    }
    let mut rep = Reporter::new(c)?;
    rep.message(&format!(
        "train policy: size {}, conditioning {:?}, {} epochs, batch {}, lr {}, seed {}",
        cfg.size, cfg.conditioning, cfg.epochs, cfg.batch_size, cfg.lr, cfg.seed
    ));
    let run = PolicyRun {
        data: c.data.clone(),
        val: c.val.clone(),
        out: c.out.clone(),
        resume: c.resume,
        stop_after_epochs: None,
        config: cfg,
    };
    let s = policy::train(&run, &mut rep).map_err(|e| e.to_string());
    rep.finish();
    let s = s?;
    println!(
        "trained {} parameters for {} steps ({:.3} s/step); loss {:.4} → {:.4}, validation {:.4}",
        s.parameters, s.steps, s.seconds_per_step, s.first_loss, s.last_loss, s.val_loss
    );
    println!(
        "checkpoint: {}\nrun it: dlo-servo run --checkpoint {}",
        s.pretrained_model.display(),
        s.pretrained_model.display()
    );
    Ok(())
}

/// Lays the command line over the settings; `--epochs` replaces the preset's step budget, not
/// one the settings file set (`file_sets_max_steps`).
fn apply_common(
    c: &CommonArgs,
    file_sets_max_steps: bool,
    epochs: &mut usize,
    max_steps: &mut Option<usize>,
    batch: &mut usize,
    lr: &mut f64,
    seed: &mut u64,
) {
    if let Some(v) = c.epochs {
        *epochs = v;
        // As in a settings file: `--epochs` alone replaces the preset's step budget.
        if !file_sets_max_steps {
            *max_steps = None;
        }
    }
    if c.max_steps.is_some() {
        *max_steps = c.max_steps;
    }
    if let Some(v) = c.batch_size {
        *batch = v;
    }
    if let Some(v) = c.lr {
        *lr = v;
    }
    if let Some(v) = c.seed {
        *seed = v;
    }
}

fn eval_estimator(a: EvalEstimatorArgs) -> Result<(), String> {
    let e = estimator::evaluate_checkpoint(&a.checkpoint, &a.data, a.window_stride)
        .map_err(|e| e.to_string())?;
    let n: usize = e.confusion.iter().flatten().sum();
    println!(
        "{}: per-sample accuracy {:.1} % over {n} windows of {}, loss {:.4}",
        a.checkpoint.display(),
        100.0 * e.accuracy,
        a.data.display(),
        e.loss
    );
    println!(
        "{}",
        viz::training::confusion_text(&Material::NAMES, &e.confusion)
    );
    Ok(())
}

fn eval_policy(a: EvalPolicyArgs) -> Result<(), String> {
    let e = policy_eval::evaluate_checkpoint(&a.checkpoint, &a.data, a.stride as usize, a.seed)
        .map_err(|e| e.to_string())?;
    if a.json {
        println!("{}", policy_eval_json(&e));
        return Ok(());
    }
    println!(
        "{}: open-loop action error on {} ({} windows, {} actions; joints rad, gripper fraction)",
        e.checkpoint.display(),
        a.data.display(),
        e.total.windows,
        e.total.rows
    );
    let header = [
        "base", "shoulder", "elbow", "wrist 1", "wrist 2", "wrist 3", "gripper",
    ];
    println!(
        "{:<24} {:>7} {}",
        "cell",
        "",
        header.map(|h| format!("{h:>8}")).join(" ")
    );
    let row = |name: &str, what: &str, v: [f64; policy_eval::ACTION_COLUMNS]| {
        println!(
            "{name:<24} {what:>7} {}",
            v.map(|x| format!("{x:>8.3}")).join(" ")
        );
    };
    for (m, t, c) in &e.cells {
        let name = format!("{} {}", m.name(), t.name());
        row(&name, "policy", c.policy_rms());
        row("", "hold", c.hold_rms());
    }
    row("all", "policy", e.total.policy_rms());
    row("", "hold", e.total.hold_rms());
    row("", "max", e.total.policy_max());
    Ok(())
}

/// The evaluation as JSON: per cell and in all, the RMS errors of the policy and of holding.
fn policy_eval_json(e: &policy_eval::PolicyEvaluation) -> serde_json::Value {
    let one = |c: &policy_eval::ActionError| {
        serde_json::json!({
            "windows": c.windows,
            "actions": c.rows,
            "policy_rms": c.policy_rms(),
            "hold_rms": c.hold_rms(),
            "policy_max": c.policy_max(),
        })
    };
    serde_json::json!({
        "checkpoint": e.checkpoint.display().to_string(),
        "columns": ["base", "shoulder", "elbow", "wrist_1", "wrist_2", "wrist_3", "gripper"],
        "cells": e.cells.iter().map(|(m, t, c)| {
            let mut v = one(c);
            v["material"] = m.name().into();
            v["task"] = t.name().into();
            v
        }).collect::<Vec<_>>(),
        "all": one(&e.total),
    })
}

fn train_estimator(a: EstimatorArgs) -> Result<(), String> {
    let c = &a.common;
    let Overlaid {
        config: mut cfg,
        file_sets_max_steps,
    } = overlay(
        EstimatorTrainConfig::preset(&c.size).map_err(|e| e.to_string())?,
        c.config.as_deref(),
    )?;
    if let Some(p) = a.pooling {
        cfg.pooling = p;
    }
    if let Some(d) = a.dropout {
        cfg.dropout = d;
    }
    apply_common(
        c,
        file_sets_max_steps,
        &mut cfg.epochs,
        &mut cfg.max_steps,
        &mut cfg.batch_size,
        &mut cfg.lr,
        &mut cfg.seed,
    );
    let mut rep = Reporter::new(c)?;
    rep.message(&format!(
        "train estimator: size {}, pooling {}, dropout {}, window {}, {} epochs, batch {}, lr {}, seed {}",
        cfg.size, cfg.pooling, cfg.dropout, cfg.window, cfg.epochs, cfg.batch_size, cfg.lr, cfg.seed
    ));
    let run = EstimatorRun {
        data: c.data.clone(),
        val: c.val.clone(),
        out: c.out.clone(),
        resume: c.resume,
        stop_after_epochs: None,
        config: cfg,
    };
    let s = estimator::train(&run, &mut rep).map_err(|e| e.to_string());
    rep.finish();
    let s = s?;
    println!(
        "trained {} parameters for {} steps ({:.3} s/step); validation accuracy {:.1} %, loss {:.4}",
        s.parameters,
        s.steps,
        s.seconds_per_step,
        100.0 * s.validation.accuracy,
        s.validation.loss
    );
    println!(
        "{}",
        viz::training::confusion_text(&Material::NAMES, &s.validation.confusion)
    );
    println!("checkpoint: {}", s.checkpoint.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn file(text: &str) -> PathBuf {
        let p = std::env::temp_dir().join(format!(
            "dlo-train-overlay-{}-{}.toml",
            std::process::id(),
            text.len()
        ));
        std::fs::write(&p, text).unwrap();
        p
    }

    #[test]
    fn a_settings_file_overrides_the_preset_and_unknown_keys_are_named() {
        let p = file("epochs = 3\ndown_dims = [16, 32, 64]\nonly_material = \"cotton\"\n");
        let cfg = overlay(PolicyTrainConfig::sim(), Some(&p)).unwrap().config;
        assert_eq!(cfg.epochs, 3);
        assert_eq!(
            cfg.max_steps, None,
            "epochs by hand replace the step budget"
        );
        assert_eq!(cfg.down_dims, vec![16, 32, 64]);
        assert_eq!(cfg.only_material, Some(Material::Cotton));
        assert_eq!(cfg.batch_size, PolicyTrainConfig::sim().batch_size);
        let kept = overlay(PolicyTrainConfig::sim(), Some(&file("batch_size = 8\n"))).unwrap();
        assert_eq!(kept.config.max_steps, PolicyTrainConfig::sim().max_steps);
        assert!(!kept.file_sets_max_steps);
        let both = overlay(
            PolicyTrainConfig::sim(),
            Some(&file("epochs = 3\nmax_steps = 10\n")),
        )
        .unwrap();
        assert_eq!(both.config.max_steps, Some(10));
        assert!(both.file_sets_max_steps);
        let bad = file("epoch = 3\n");
        let e = overlay(PolicyTrainConfig::sim(), Some(&bad))
            .err()
            .expect("refused");
        assert!(e.contains("epoch"), "{e}");
        let cfg = overlay(EstimatorTrainConfig::sim(), None).unwrap().config;
        assert_eq!(cfg, EstimatorTrainConfig::sim());
    }

    #[test]
    fn epochs_on_the_command_line_replace_the_presets_budget_not_the_files() {
        #[derive(clap::Parser)]
        struct Cli {
            #[command(flatten)]
            common: CommonArgs,
        }
        let cli = |extra: &[&str]| {
            let mut args = vec!["x", "--data", "d", "--out", "o"];
            args.extend_from_slice(extra);
            <Cli as clap::Parser>::parse_from(args).common
        };
        let apply = |c: &CommonArgs, from_file: bool| {
            let (mut epochs, mut max_steps) = (30, Some(3600));
            let (mut batch, mut lr, mut seed) = (32, 1e-4, 42);
            apply_common(
                c,
                from_file,
                &mut epochs,
                &mut max_steps,
                &mut batch,
                &mut lr,
                &mut seed,
            );
            (epochs, max_steps)
        };
        assert_eq!(apply(&cli(&["--epochs", "4"]), false), (4, None));
        assert_eq!(apply(&cli(&["--epochs", "4"]), true), (4, Some(3600)));
        assert_eq!(
            apply(&cli(&["--epochs", "4", "--max-steps", "9"]), false),
            (4, Some(9))
        );
        assert_eq!(apply(&cli(&[]), false), (30, Some(3600)));
    }
}
