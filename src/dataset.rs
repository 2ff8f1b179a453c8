//! `dlo-servo dataset`: what a dataset holds, and whether a reader can rely on it.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Subcommand;
use dlo_datasets::{STATE_NAMES, lerobot};
use viz::dataset::{DatasetEpisode, DatasetFrame, DepthFrame, log_dataset_episode};
use viz::sink::SinkTarget;

/// `dlo-servo dataset` subcommands.
#[derive(Debug, Subcommand)]
pub enum DatasetCommand {
    /// Episodes, frames, per-cell counts and success of a LeRobot v3.0 dataset (or of a
    /// directory of RoboManipBaselines episodes, in a build with the `rmb` feature).
    Info {
        /// The dataset's directory.
        dir: PathBuf,
    },
    /// One episode into Rerun, as LeRobot's viewer shows it: each camera's frames, the state and
    /// the action element by element, the labels (a LeRobot dataset, or RMB episodes in an
    /// `rmb` build, the gripper shown 0–1).
    View {
        /// The dataset's directory.
        dir: PathBuf,
        /// The episode's index.
        #[arg(long, default_value_t = 0)]
        episode: usize,
        /// Write the recording to this `.rrd` file (default: `runs/dataset_episode_K.rrd`).
        #[arg(long, conflicts_with_all = ["connect", "spawn"])]
        out: Option<PathBuf>,
        /// Stream to a running viewer at this address (e.g. `rerun+http://127.0.0.1:9876/proxy`).
        #[arg(long, conflicts_with = "spawn")]
        connect: Option<String>,
        /// Start a viewer (`rerun` on the PATH) and stream to it.
        #[arg(long)]
        spawn: bool,
    },
    /// Checks every invariant LeRobot's reader relies on (schema, frame ranges, indices,
    /// timestamps, tasks, statistics, every image decoded), or RMB's loader on a directory of
    /// RoboManipBaselines episodes (attributes, keys, dtypes and shapes, the gripper's units,
    /// the images or every video's frames); exit 1 if one is broken.
    Check {
        /// The dataset's directory.
        dir: PathBuf,
    },
}

/// `dlo-servo dataset …`.
pub fn run(cmd: DatasetCommand) -> ExitCode {
    match cmd {
        DatasetCommand::Info { dir } => match summarise(&dir) {
            Ok((kind, s)) => {
                println!(
                    "{}: {kind}, {} episodes, {} frames at {} fps ({:.0} s), {} tasks, {:.1} MB",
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
                for (world, n) in &s.worlds {
                    println!("  {n} episodes: {world}");
                }
                if s.depth_episodes > 0 {
                    println!("  {} episodes with depth images", s.depth_episodes);
                }
                ExitCode::SUCCESS
            }
            Err(e) => {
                eprintln!("dataset info: {e}");
                ExitCode::from(1)
            }
        },
        DatasetCommand::View {
            dir,
            episode,
            out,
            connect,
            spawn,
        } => {
            let target = match (out, connect, spawn) {
                (_, _, true) => SinkTarget::Spawn,
                (_, Some(url), _) => SinkTarget::Connect(url),
                (Some(path), _, _) => SinkTarget::Record(path),
                _ => {
                    SinkTarget::Record(PathBuf::from(format!("runs/dataset_episode_{episode}.rrd")))
                }
            };
            match view(&dir, episode, &target) {
                Ok(frames) => {
                    let whereto = match &target {
                        SinkTarget::Record(p) => {
                            format!("{} (open with `rerun {}`)", p.display(), p.display())
                        }
                        SinkTarget::Connect(u) => u.clone(),
                        SinkTarget::Spawn => "a spawned viewer".into(),
                    };
                    println!(
                        "episode {episode} of {}: {frames} frames to {whereto}",
                        dir.display()
                    );
                    ExitCode::SUCCESS
                }
                Err(e) => {
                    eprintln!("dataset view: {e}");
                    ExitCode::from(1)
                }
            }
        }
        DatasetCommand::Check { dir } => match check(&dir) {
            Ok(r) => {
                for p in &r.problems {
                    println!("PROBLEM {p}");
                }
                let depth = if r.depth_images > 0 {
                    format!(" and {} depth images", r.depth_images)
                } else {
                    String::new()
                };
                println!(
                    "{}: {} episodes, {} frames, {} images{depth} checked: {}",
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

/// Whether `dir` holds RoboManipBaselines episodes rather than a LeRobot dataset; refused by
/// name in a build without the RMB reader.
fn is_rmb(dir: &std::path::Path) -> Result<bool, String> {
    let lerobot = dir.join(lerobot::INFO_PATH).exists();
    let rmb_like = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .any(|e| {
            let n = e.file_name().to_string_lossy().into_owned();
            n.ends_with(".hdf5") || n.ends_with(".rmb")
        });
    if lerobot || !rmb_like {
        return Ok(false);
    }
    if cfg!(feature = "rmb") {
        Ok(true)
    } else {
        Err(format!(
            "{}: RoboManipBaselines episodes; this build has no RMB reader: build with \
             `--features rmb`",
            dir.display()
        ))
    }
}

/// What the dataset at `dir` holds, and which kind it is.
fn summarise(dir: &std::path::Path) -> Result<(&'static str, lerobot::DatasetSummary), String> {
    if is_rmb(dir)? {
        #[cfg(feature = "rmb")]
        return dlo_datasets::rmb_check::summarise(dir)
            .map(|s| ("RoboManipBaselines episodes", s))
            .map_err(|e| e.to_string());
    }
    lerobot::summarise(dir)
        .map(|s| ("LeRobot v3.0", s))
        .map_err(|e| e.to_string())
}

/// Every invariant the dataset's readers rely on, checked.
fn check(dir: &std::path::Path) -> Result<lerobot::CheckReport, String> {
    if is_rmb(dir)? {
        #[cfg(feature = "rmb")]
        return dlo_datasets::rmb_check::check(dir).map_err(|e| e.to_string());
    }
    lerobot::check(dir).map_err(|e| e.to_string())
}

/// Episode `index` of the dataset at `dir`, of either kind.
fn read_episode(dir: &std::path::Path, index: usize) -> Result<lerobot::EpisodeData, String> {
    if is_rmb(dir)? {
        #[cfg(feature = "rmb")]
        return dlo_datasets::rmb_check::read_episode(dir, index).map_err(|e| e.to_string());
    }
    lerobot::read_episode(dir, index).map_err(|e| e.to_string())
}

/// Logs episode `index` of the dataset at `dir` to `target`; returns its frames.
fn view(dir: &std::path::Path, index: usize, target: &SinkTarget) -> Result<usize, String> {
    let ep = read_episode(dir, index)?;
    let r = &ep.row;
    let description = format!(
        "episode {} of {}: task {}, material {}, seed {}, source {}, success {}; {} frames",
        r.index,
        dir.display(),
        r.groove_task.as_deref().unwrap_or("?"),
        r.material.as_deref().unwrap_or("?"),
        r.seed.map_or_else(|| "?".into(), |s| s.to_string()),
        r.source.as_deref().unwrap_or("?"),
        r.success
            .map_or_else(|| "not judged".into(), |s| s.to_string()),
        r.length
    );
    let cameras: Vec<String> = ep
        .images
        .iter()
        .map(|(k, _)| k.trim_start_matches("observation.images.").to_string())
        .collect();
    let frames = (0..ep.timestamps.len())
        .map(|k| {
            Ok(DatasetFrame {
                t: ep.timestamps[k] as f64,
                state: ep.state[k].clone(),
                action: ep.action[k].clone(),
                wrench: ep.wrench.as_ref().map(|w| w[k].clone()),
                // Video frames are logged as PNG too: Rerun then shows both storages alike.
                png: ep
                    .images
                    .iter()
                    .map(|(_, f)| f.png(k))
                    .collect::<Result<_, _>>()
                    .map_err(|e| e.to_string())?,
                depth: ep
                    .depth
                    .iter()
                    .map(|(_, d)| DepthFrame {
                        width: d.width,
                        height: d.height,
                        metres: d.frames[k].clone(),
                    })
                    .collect(),
            })
        })
        .collect::<Result<Vec<_>, String>>()?;
    let episode = DatasetEpisode {
        description,
        names: STATE_NAMES.iter().map(|s| s.to_string()).collect(),
        wrench_names: dlo_datasets::WRENCH_NAMES.map(String::from).to_vec(),
        cameras,
        depth_cameras: ep.depth.iter().map(|(c, _)| c.clone()).collect(),
        frames,
    };
    let rec = viz::sink::open("dlo-servo-dataset", target).map_err(|e| e.to_string())?;
    let n = log_dataset_episode(&rec, &episode).map_err(|e| e.to_string())?;
    rec.flush_blocking().map_err(|e| e.to_string())?;
    Ok(n)
}
