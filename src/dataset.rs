//! `dlo-servo dataset`: what a dataset holds, and whether a reader can rely on it.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Subcommand;
use dlo_datasets::lerobot;

/// `dlo-servo dataset` subcommands.
#[derive(Debug, Subcommand)]
pub enum DatasetCommand {
    /// Episodes, frames, per-cell counts and success of a LeRobot v3.0 dataset.
    Info {
        /// The dataset's directory.
        dir: PathBuf,
    },
    /// Checks every invariant LeRobot's reader relies on (schema, frame ranges, indices,
    /// timestamps, tasks, statistics, every image decoded); exit 1 if one is broken.
    Check {
        /// The dataset's directory.
        dir: PathBuf,
    },
}

/// `dlo-servo dataset …`.
pub fn run(cmd: DatasetCommand) -> ExitCode {
    match cmd {
        DatasetCommand::Info { dir } => match lerobot::summarise(&dir) {
            Ok(s) => {
                println!(
                    "{}: LeRobot v3.0, {} episodes, {} frames at {} fps ({:.0} s), {} tasks, {:.1} MB",
                    dir.display(),
                    s.episodes,
                    s.frames,
                    s.fps,
                    s.frames as f64 / s.fps.max(1e-9),
                    s.tasks,
                    s.bytes as f64 / 1e6
                );
                println!(
                    "  {:<5} {:<14} {:>8} {:>8} {:>14}",
                    "task", "material", "episodes", "frames", "success"
                );
                for ((task, material), c) in &s.cells {
                    let success = if c.judged == 0 {
                        "not judged".to_string()
                    } else {
                        format!("{}/{}", c.succeeded, c.judged)
                    };
                    println!(
                        "  {task:<5} {material:<14} {:>8} {:>8} {success:>14}",
                        c.episodes, c.frames
                    );
                }
                ExitCode::SUCCESS
            }
            Err(e) => {
                eprintln!("dataset info: {e}");
                ExitCode::from(1)
            }
        },
        DatasetCommand::Check { dir } => match lerobot::check(&dir) {
            Ok(r) => {
                for p in &r.problems {
                    println!("PROBLEM {p}");
                }
                println!(
                    "{}: {} episodes, {} frames, {} images checked: {}",
                    dir.display(),
                    r.episodes,
                    r.frames,
                    r.images,
                    if r.ok() {
                        "every invariant holds".to_string()
                    } else {
                        format!("{} problems", r.problems.len())
                    }
                );
                if r.ok() {
                    ExitCode::SUCCESS
                } else {
                    ExitCode::from(1)
                }
            }
            Err(e) => {
                eprintln!("dataset check: {e}");
                ExitCode::from(1)
            }
        },
    }
}
