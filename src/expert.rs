//! `dlo-servo expert`: the scripted expert through the servo, in lock-step with the simulated
//! UR5e and its DLO world, faster than real time. One line per trial, a summary per cell (success
//! rate with its 95 % Wilson interval), optionally the cross-material table (the expert tuned for
//! one material laying another) and JSON lines for scripts.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use clap::Args;
use dlo_config::{Material, Task};
use sim::expert_episode::{EpisodeOutcome, EpisodeRecord, EpisodeSpec, run_episode};

use crate::world_log;

/// Arguments of `dlo-servo expert`.
#[derive(Debug, Args)]
pub struct ExpertArgs {
    /// Task: C, SV or SH (default: all three).
    #[arg(long)]
    task: Option<Task>,
    /// The DLO on the board (default: all four).
    #[arg(long)]
    material: Option<Material>,
    /// Run the expert's settings for this material instead of the held one's.
    #[arg(long)]
    tuned_for: Option<Material>,
    /// Every material's settings on every material: the 4 × 4 table per task.
    #[arg(long, conflicts_with = "tuned_for")]
    cross: bool,
    /// Trials per cell (seeds `--seed`, `--seed + 1`, …).
    #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u64).range(1..=10_000))]
    trials: u64,
    /// First seed of the starts' draw.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Simulated time after which a trial is given up, s.
    #[arg(long, default_value_t = 60.0, value_parser = crate::cli_numbers::run_seconds)]
    time_limit: f64,
    /// How far ahead of the expert's clock its chunks run, s (the servo's lag made up for).
    #[arg(long, default_value_t = sim::expert_episode::LEAD_TIME)]
    lead_time: f64,
    /// Write each trial as a Rerun recording `DIR/TASK_MATERIAL_settings-TUNED_seed-S.rrd`: the
    /// servo's telemetry and events, the board, the DLO at 10 Hz, its release and verdict
    /// (`inspect` reads them).
    #[arg(long)]
    record: Option<PathBuf>,
    /// Vary each trial's DLO parameters (stiffness, weight, damping, friction) by up to this
    /// share, drawn from its seed (0.2: ±20 %; default 0: the nominal values).
    #[arg(long, default_value_t = 0.0, value_parser = parse_spread)]
    vary: f64,
    /// One JSON object per trial on stdout instead of text.
    #[arg(long)]
    json: bool,
    /// Configuration file (default: the built-in sim profile).
    #[arg(long)]
    config: Option<PathBuf>,
}

/// A spread for `--vary`: a number from 0 to 0.5.
pub(crate) fn parse_spread(s: &str) -> Result<f64, String> {
    let v: f64 = s
        .parse()
        .map_err(|_| format!("`{s}` is not a number (a share from 0 to 0.5, e.g. 0.2)"))?;
    if (0.0..=dlo_datasets::MAX_SIM_VARY).contains(&v) {
        Ok(v)
    } else {
        Err(format!(
            "{v} is outside 0 to {} (0.2 varies each parameter by up to ±20 %)",
            dlo_datasets::MAX_SIM_VARY
        ))
    }
}

/// The 95 % Wilson score interval of `k` successes in `n` trials.
pub fn wilson(k: u64, n: u64) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let (n, p, z) = (n as f64, k as f64 / n as f64, 1.96);
    let centre = (p + z * z / (2.0 * n)) / (1.0 + z * z / n);
    let half = z * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt() / (1.0 + z * z / n);
    ((centre - half).max(0.0), (centre + half).min(1.0))
}

fn describe(out: &EpisodeOutcome) -> String {
    let verdict = match &out.verdict {
        Some(v) => v.to_string(),
        None => "not judged (never settled after release)".into(),
    };
    let mut extra = Vec::new();
    if let Some(f) = &out.fault {
        extra.push(format!("servo fault: {f}"));
    }
    if !out.finished {
        extra.push(format!("expert stopped at {:?}", out.phase));
    }
    if out.over_tension {
        extra.push("over-tension".into());
    }
    if out.chunks_refused > 0 {
        extra.push(format!("{} chunks refused", out.chunks_refused));
    }
    if out.unreachable > 0 {
        extra.push(format!("{} poses out of reach", out.unreachable));
    }
    let tail = if extra.is_empty() {
        String::new()
    } else {
        format!(" [{}]", extra.join(", "))
    };
    format!(
        "{verdict}; {:.1} s simulated in {:.2} s{tail}",
        out.sim_time,
        out.wall_time.as_secs_f64()
    )
}

/// `dlo-servo expert`.
pub fn run(args: ExpertArgs) -> ExitCode {
    let config = match crate::load_config(args.config.as_ref(), None) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("{e}");
            return ExitCode::from(2);
        }
    };
    let tasks: Vec<Task> = args.task.map_or(Task::ALL.to_vec(), |t| vec![t]);
    let materials: Vec<Material> = args.material.map_or(Material::ALL.to_vec(), |m| vec![m]);
    let began = Instant::now();
    let (mut sim_total, mut trials_total) = (0.0, 0u64);
    for &task in &tasks {
        // Rows: the settings run; columns: the material held.
        let rows: Vec<Option<Material>> = if args.cross {
            Material::ALL.iter().copied().map(Some).collect()
        } else {
            vec![args.tuned_for]
        };
        let mut table = Vec::new();
        for tuned in &rows {
            let mut row = Vec::new();
            for &material in &materials {
                let tuned_for = tuned.unwrap_or(material);
                let mut ok = 0u64;
                for trial in 0..args.trials {
                    let spec = EpisodeSpec {
                        task,
                        material,
                        tuned_for,
                        seed: args.seed + trial,
                        time_limit: args.time_limit,
                        lead_time: args.lead_time,
                        record: args.record.is_some(),
                        vary: args.vary,
                    };
                    let out = match run_episode(&config, &spec) {
                        Ok(o) => o,
                        Err(e) => {
                            eprintln!("{} {}: {e}", task.name(), material.name());
                            return ExitCode::from(2);
                        }
                    };
                    if let (Some(dir), Some(r)) = (&args.record, &out.record)
                        && let Err(e) = write_recording(dir, &config, &spec, r)
                    {
                        eprintln!("{e}");
                        return ExitCode::from(1);
                    }
                    sim_total += out.sim_time;
                    trials_total += 1;
                    ok += u64::from(out.success());
                    if args.json {
                        print_json(&spec, &out);
                    } else {
                        println!(
                            "{} {:<13} settings {:<13} seed {:<4} {}",
                            task.name(),
                            material.name(),
                            tuned_for.name(),
                            spec.seed,
                            describe(&out)
                        );
                    }
                }
                row.push(ok);
                if !args.json {
                    let (lo, hi) = wilson(ok, args.trials);
                    println!(
                        "  => {} {} with {} settings: {ok}/{} laid ({:.0} %, 95 % interval {:.0}–{:.0} %)",
                        task.name(),
                        material.name(),
                        tuned_for.name(),
                        args.trials,
                        100.0 * ok as f64 / args.trials as f64,
                        100.0 * lo,
                        100.0 * hi
                    );
                }
            }
            table.push((*tuned, row));
        }
        if args.cross && !args.json {
            println!(
                "task {}: success of the settings for (rows) on the material held (columns), {} trials each",
                task.name(),
                args.trials
            );
            let header: String = materials
                .iter()
                .map(|m| format!(" {:>13}", m.name()))
                .collect();
            println!("  {:<13}{header}", "");
            for (tuned, row) in &table {
                let cells: String = row
                    .iter()
                    .map(|k| format!(" {:>12.0}%", 100.0 * *k as f64 / args.trials as f64))
                    .collect();
                println!("  {:<13}{cells}", tuned.map_or("", |m| m.name()));
            }
        }
    }
    if !args.json {
        let wall = began.elapsed().as_secs_f64();
        println!(
            "{trials_total} trials, {sim_total:.0} s simulated in {wall:.1} s ({:.0}× real time, servo and limiter in the loop)",
            sim_total / wall.max(1e-9)
        );
    }
    ExitCode::SUCCESS
}

/// Writes one trial's recording into `dir`.
fn write_recording(
    dir: &std::path::Path,
    config: &dlo_config::Config,
    spec: &EpisodeSpec,
    r: &EpisodeRecord,
) -> Result<(), String> {
    let path = dir.join(format!(
        "{}_{}_settings-{}_seed-{}.rrd",
        spec.task.name(),
        spec.material.name(),
        spec.tuned_for.name(),
        spec.seed
    ));
    let summary = world_log::write_episode(&path, config, spec.task, spec.material, r)?;
    tracing::info!("recording {summary}");
    Ok(())
}

fn print_json(spec: &EpisodeSpec, out: &EpisodeOutcome) {
    let v = out.verdict.as_ref();
    let line = serde_json::json!({
        "task": spec.task.name(),
        "material": spec.material.name(),
        "tuned_for": spec.tuned_for.name(),
        "seed": spec.seed,
        "success": out.success(),
        "strict": v.map(|v| v.strict),
        "inside_fraction": v.map(|v| v.inside_fraction),
        "max_deviation_m": v.map(|v| v.max_deviation),
        "down_fraction": v.map(|v| v.down_fraction),
        "first_outside_m": v.and_then(|v| v.first_outside),
        "finished": out.finished,
        "fault": out.fault,
        "over_tension": out.over_tension,
        "chunks_sent": out.chunks_sent,
        "chunks_refused": out.chunks_refused,
        "unreachable": out.unreachable,
        "max_tcp_lag_m": out.max_tcp_lag,
        "sim_time_s": out.sim_time,
        "wall_time_s": out.wall_time.as_secs_f64(),
    });
    println!("{line}");
}

#[cfg(test)]
mod tests {
    use super::wilson;

    #[test]
    fn the_wilson_interval_matches_known_values() {
        // 8 of 10: 0.490–0.943 (the textbook value); 0 of 5: 0–0.434; 5 of 5: 0.566–1.
        let (lo, hi) = wilson(8, 10);
        assert!(
            (lo - 0.4902).abs() < 1e-3 && (hi - 0.9433).abs() < 1e-3,
            "{lo} {hi}"
        );
        let (lo, hi) = wilson(0, 5);
        assert!(lo == 0.0 && (hi - 0.4345).abs() < 1e-3, "{hi}");
        let (lo, hi) = wilson(5, 5);
        assert!((lo - 0.5655).abs() < 1e-3 && hi == 1.0, "{lo}");
    }
}
