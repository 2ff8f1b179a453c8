//! `dlo-servo faults`: the fault-injection suite. Each scenario starts the simulated UR5e on
//! loopback, arms the servo over RTDE with the scripted policy, injects one fault at a seeded
//! random moment, and checks the reaction against what the scenario declares: no limit exceeded
//! at any tick, nothing non-finite sent, the declared safe state reached within the declared
//! time, and every fault logged with its cause.

mod collector;
mod faulty_worker;
mod judge;
mod scenario_run;
mod scenarios;

use std::path::PathBuf;
use std::process::ExitCode;

use scenario_run::{Sabotage, run_scenario};
use scenarios::{Scenario, expected_text, scenarios};

/// Arguments of `faults`.
#[derive(Debug, clap::Args)]
pub struct FaultArgs {
    /// Run one scenario (see --list).
    #[arg(long)]
    scenario: Option<String>,
    /// Run every scenario.
    #[arg(long)]
    all: bool,
    /// List the scenarios.
    #[arg(long)]
    list: bool,
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
    /// Write each scenario's telemetry and events as a Rerun recording, DIR/SCENARIO.rrd
    /// (`dlo-servo inspect` reads it).
    #[arg(long)]
    record: Option<PathBuf>,
    /// Seed of the injection moments.
    #[arg(long, default_value_t = 7, allow_negative_numbers = true)]
    seed: u64,
    /// Test-only hook: give the limiter ten times the jerk it may use (so it commands more than
    /// the configured limit) to show the suite catches it.
    #[arg(long, hide = true)]
    sabotage_limits: bool,
    /// Test-only hook: hide the controller's speed scale from the servo (it then runs at full
    /// speed whatever the slider says, as ur_rtde's servo does) to show the suite catches it.
    #[arg(long, hide = true)]
    sabotage_speed_scale: bool,
}

/// Runs the suite.
pub fn run(args: FaultArgs) -> ExitCode {
    let all = scenarios();
    if args.list {
        for s in &all {
            println!(
                "{:<24} {:<42} expected: {}",
                s.name,
                s.injected,
                expected_text(&s.expect)
            );
        }
        return ExitCode::SUCCESS;
    }
    let chosen: Vec<(usize, &Scenario)> = match (&args.scenario, args.all) {
        (Some(name), _) => match all.iter().position(|s| s.name == name) {
            Some(i) => vec![(i, &all[i])],
            None => {
                eprintln!("error: no scenario {name:?}; `dlo-servo faults --list` names them");
                return ExitCode::from(2);
            }
        },
        (None, true) => all.iter().enumerate().collect(),
        (None, false) => {
            eprintln!("error: give --scenario NAME or --all (or --list)");
            return ExitCode::from(2);
        }
    };
    let mut rows = Vec::new();
    for (i, sc) in chosen {
        if !args.json {
            eprintln!("running {} ...", sc.name);
        }
        let sabotage = Sabotage {
            limits: args.sabotage_limits,
            speed_scale: args.sabotage_speed_scale,
        };
        let o = run_scenario(i, sc, args.seed, args.record.as_ref(), sabotage);
        rows.push((sc, o));
    }
    let passed = |o: &judge::Outcome| o.passed();
    if args.json {
        let round = |x: f64, places: i32| {
            let k = 10f64.powi(places);
            (x * k).round() / k
        };
        let items: Vec<serde_json::Value> = rows
            .iter()
            .map(|(s, o)| {
                serde_json::json!({
                    "scenario": s.name,
                    "injected": s.injected,
                    "expected": expected_text(&s.expect),
                    "observed": o.observed,
                    "time_to_safe_s": o.time_to_safe_s.map(|t| round(t, 4)),
                    "peak_qd": round(o.peaks.v, 4),
                    "peak_qdd": round(o.peaks.a, 4),
                    "peak_jerk": round(o.peaks.j, 3),
                    "box_margin": o.box_margin.is_finite().then(|| round(o.box_margin, 4)),
                    "violations": o.violations,
                    "failures": o.failures,
                    "pass": passed(o),
                })
            })
            .collect();
        // One scenario per line: readable, and each line greps on its own.
        let lines: Vec<String> = items.iter().map(|v| v.to_string()).collect();
        println!("[{}]", lines.join(",\n"));
    } else {
        println!(
            "| {:<22} | {:<40} | {:<40} | {:>7} | {:>6} | {:>6} | {:>6} | {:>7} | result | observed",
            "scenario", "injected", "expected", "safe s", "|q̇|", "|q̈|", "jerk", "margin"
        );
        for (s, o) in &rows {
            println!(
                "| {:<22} | {:<40} | {:<40} | {:>7} | {:>6.3} | {:>6.3} | {:>6.1} | {:>7} | {} | {}",
                s.name,
                s.injected,
                expected_text(&s.expect),
                o.time_to_safe_s
                    .map(|t| format!("{t:.3}"))
                    .unwrap_or("–".into()),
                o.peaks.v,
                o.peaks.a,
                o.peaks.j,
                if o.box_margin.is_finite() {
                    format!("{:.3}", o.box_margin)
                } else {
                    "–".into()
                },
                if passed(o) { "pass  " } else { "FAIL  " },
                if passed(o) {
                    o.observed.clone()
                } else {
                    format!(
                        "{} — {}",
                        o.observed,
                        [o.failures.clone(), o.violations.clone()]
                            .concat()
                            .join("; ")
                    )
                }
            );
        }
        let n_pass = rows.iter().filter(|(_, o)| passed(o)).count();
        println!("{} passed, {} failed", n_pass, rows.len() - n_pass);
    }
    if rows.iter().all(|(_, o)| passed(o)) {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(1)
    }
}
