//! `dlo-servo`: safe real-time servoing of a UR5e with a learned policy.
//!
//! Commands: `run` (the servo loop against the simulated UR5e by default), `sim-robot` (the
//! simulated controller alone), `faults` (the fault-injection suite), `expert` (the scripted
//! expert laying the DLO in the simulated world, in lock-step), `collect` and `dataset`
//! (demonstrations as datasets), `train policy|estimator` (the networks from them), `inspect` (analyses of
//! recorded runs), `bench servo|policy` and `kernels` (which compute kernels this CPU runs).
//! Exit codes: 0 success, 1 the run ended on a fault, 2 refused before any motion (bad
//! configuration, unsupported robot), 3 the run ended without a fault but the policy never or
//! too rarely kept up with the servo.

mod bench;
mod bench_policy;
mod bench_train;
mod cameras;
mod cli_numbers;
mod collect;
mod command_log;
mod dataset;
mod eval;
mod expert;
mod faults;
mod frame_tap;
mod gripper_link;
mod inspect;
mod keep_up;
mod priorities;
mod recording;
mod rollout;
mod run;
mod signals;
mod sim_robot;
mod spacemouse;
mod stack;
mod supervisor;
mod teleop;
mod train;
mod worker_setup;
mod world_log;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// Command line.
#[derive(Debug, Parser)]
#[command(
    name = "dlo-servo",
    version,
    about = "Safe real-time servoing of a UR5e for deformable linear objects"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run the servo loop (default: the simulated UR5e with the built-in sim profile).
    Run(run::RunArgs),
    /// The simulated UR5e controller on loopback (RTDE, dashboard, script ports, gripper).
    SimRobot(sim_robot::SimRobotArgs),
    /// The fault-injection suite against the simulated UR5e.
    Faults(faults::FaultArgs),
    /// The scripted expert lays the DLO through the servo, in lock-step with the simulated UR5e
    /// and its DLO world (faster than real time); success per trial and per cell.
    Expert(expert::ExpertArgs),
    /// Demonstrations written as a dataset the trainers read (LeRobot v3.0): the expert through
    /// the servo in the simulated world, faster than real time.
    Collect(collect::CollectArgs),
    /// A 3Dconnexion SpaceMouse's reports and the TCP twist they map to (checks the device and
    /// the mapping before teleoperating; records or replays its event stream).
    Spacemouse(spacemouse::SpaceMouseArgs),
    /// What a dataset holds, and whether a reader can rely on it.
    #[command(subcommand)]
    Dataset(dataset::DatasetCommand),
    /// Train the diffusion policy or the material estimator from a dataset (candle autograd,
    /// this machine's CPU), to checkpoints `run` loads.
    #[command(subcommand)]
    Train(train::TrainCommand),
    /// The paper's evaluation in the simulated world through the servo and the worker:
    /// success per material, cell and policy, the estimator over the episode (`eval merge`
    /// joins shards).
    Eval(eval::EvalCli),
    /// Summary and analyses of recorded runs (`.rrd` files `run` wrote).
    Inspect(inspect::InspectArgs),
    /// The compute kernel sets and which of them this CPU runs (the default marked).
    Kernels,
    /// Benchmarks.
    Bench {
        #[command(subcommand)]
        what: BenchWhat,
    },
}

#[derive(Debug, Subcommand)]
enum BenchWhat {
    /// Period jitter of the RT servo thread with and without SCHED_FIFO, the other core loaded,
    /// next to cyclictest under the same load.
    Servo(bench::ServoBenchArgs),
    /// The paper-size policy and estimator, beside the PyTorch reference on the same weights.
    Policy(bench_policy::PolicyBenchArgs),
    /// One training step of the policy and the estimator, beside PyTorch on the same shapes.
    Train(bench_train::TrainBenchArgs),
}

/// Loads the configuration: a file, or the built-in sim profile.
pub fn load_config(
    path: Option<&PathBuf>,
    robot_ip: Option<&str>,
) -> Result<dlo_config::Config, String> {
    let (mut config, origin) = match path {
        Some(p) => dlo_config::Config::load_layered(p).map_err(|e| e.to_string())?,
        None => (
            dlo_config::Config::builtin(dlo_config::Profile::Sim),
            "built-in profile config/sim.toml".to_string(),
        ),
    };
    if let Some(ip) = robot_ip {
        config.robot.host = ip.to_string();
    }
    config.validate(&origin).map_err(|e| e.to_string())?;
    // The configuration crate checks values against the UR5e; the CPUs are this machine's.
    let cpus = config.rt.cpu.iter().map(|c| ("rt.cpu", *c));
    let worker = config.worker.cpus.iter().map(|c| ("worker.cpus", *c));
    for (key, cpu) in cpus.chain(worker) {
        cli_numbers::check_cpu(cpu).map_err(|e| format!("{origin}: {key}: {e}"))?;
    }
    tracing::info!("configuration: {origin}");
    Ok(config)
}

/// `dlo-servo kernels`: one line per kernel set, whether this CPU runs it, the default marked.
fn list_kernel_sets() -> ExitCode {
    use ml_worker::nn::kernel_set::{self, KernelSet};
    println!(
        "CPU {} ({})",
        kernel_set::cpu_model(),
        kernel_set::cpu_flags()
    );
    let default = KernelSet::detect();
    for set in KernelSet::ALL {
        println!(
            "  {:<9} {:<13} needs {}{}",
            set.name(),
            if set.supported() {
                "runs here"
            } else {
                "NOT RUNNABLE"
            },
            set.requirement(),
            if set == default { "  (default)" } else { "" }
        );
    }
    ExitCode::SUCCESS
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    match cli.command {
        Command::Run(args) => run::run(args),
        Command::SimRobot(args) => sim_robot::run(args),
        Command::Faults(args) => faults::run(args),
        Command::Expert(args) => expert::run(args),
        Command::Collect(args) => collect::run(args),
        Command::Dataset(cmd) => dataset::run(cmd),
        Command::Spacemouse(args) => spacemouse::run(args),
        Command::Train(cmd) => train::run(cmd),
        Command::Eval(cli) => eval::run(cli),
        Command::Inspect(args) => inspect::run(args),
        Command::Kernels => list_kernel_sets(),
        Command::Bench {
            what: BenchWhat::Servo(args),
        } => bench::servo(args),
        Command::Bench {
            what: BenchWhat::Policy(args),
        } => bench_policy::run(args),
        Command::Bench {
            what: BenchWhat::Train(args),
        } => bench_train::run(args),
    }
}
