//! `dlo-servo collect`: demonstrations written as a dataset the trainers read.
//!
//! In the simulated world each episode runs in lock-step with the simulated UR5e, faster than
//! real time, through the same servo and limiter as a policy's chunks: a frame every `1/fps` s
//! holds the measured joints and gripper, the servo's command of that period and both cameras'
//! images (rendered at the sensors' 640×480 and brought to the dataset's size by the same
//! OpenCV-compatible bilinear resize the worker's pipeline uses; with `--depth` their depth maps
//! too, brought to that size by nearest sampling, which never blends a near edge with the far
//! surface behind it). An episode ends after release
//! and settling; it is committed to the dataset (written, then renamed into place) only when it
//! succeeded, or with `--keep-failed`, marked as failed.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use clap::{Args, ValueEnum};
use dlo_config::{Material, Task};
use dlo_datasets::{EpisodeMeta, STATE_DIM};
use ml_worker::estimator::MaterialEstimator;
use ml_worker::image::RgbImage;
use rt_core::JOINTS;
use rt_core::servo::OutputMode;
use sim::expert_episode::{EpisodeOutcome, EpisodeSpec, run_episode_observed};
use sim::lockstep::PERIOD;
use sim::scene::SceneRenderer;

use crate::eval::plan::Clock;
use crate::signals;
use crate::worker_setup::PolicySource;
use sink::{Episode, FrameState, Sink};

mod real_clock;
mod sink;

/// Arguments of `dlo-servo collect`.
#[derive(Debug, Args)]
pub struct CollectArgs {
    /// Task: C, SV or SH.
    #[arg(long, required_unless_present = "all", conflicts_with = "all")]
    task: Option<Task>,
    /// The DLO on the board.
    #[arg(long, required_unless_present = "all", conflicts_with = "all")]
    material: Option<Material>,
    /// Every cell: the three tasks × the four materials.
    #[arg(long)]
    all: bool,
    /// Episodes to keep per cell.
    #[arg(long, default_value_t = 40, value_parser = clap::value_parser!(u64).range(1..=100_000))]
    episodes: u64,
    /// The dataset's directory (created; refused if it exists and is not empty).
    #[arg(long)]
    out: PathBuf,
    /// The dataset format: LeRobot v3.0 with PNG images (`lerobot`) or H.264 videos
    /// (`lerobot-video`), or RoboManipBaselines' single-file `.hdf5` per episode (`rmb`) or its
    /// `.rmb` directories with H.264 videos (`rmb-compact`), both in a build with the `rmb`
    /// feature. The video formats need the `ffmpeg` program.
    #[arg(long, value_enum, default_value_t = Format::Lerobot)]
    format: Format,
    /// First seed of the starts' draw; a cell's attempts take the seeds after it in turn (the
    /// same seed gives every material and every policy the same start).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Who acts: `expert` (the scripted expert, privileged state), `spacemouse` (recorded
    /// streams, `--spacemouse-replay`), `policy:CHECKPOINT` (the worker with that checkpoint,
    /// as `--config`'s `[worker]` says; `policy:random`: its seeded random model) or
    /// `specialists:DIR` (each cell's own unconditioned policy, `DIR/TASK_MATERIAL` as `eval
    /// --specialist` reads it: the Specialist-rollout set of the method's Table I).
    #[arg(long, default_value = "expert")]
    source: String,
    /// With `--source spacemouse`: recorded SpaceMouse event streams (`dlo-servo spacemouse
    /// --record`), one per attempt, replayed through the same decoder a device goes through.
    #[arg(long, num_args = 1..)]
    spacemouse_replay: Vec<PathBuf>,
    /// With `--source spacemouse`: the device itself (`/dev/input/eventN`), one live episode in
    /// real time.
    #[arg(long, conflicts_with = "spacemouse_replay")]
    spacemouse_device: Option<PathBuf>,
    /// Record each camera's depth map too, as RMB records it (`<camera>_depth_image` with its
    /// `_fovy`): the simulated cameras' z-depth, ray-cast onto the scene. RMB's formats only
    /// (the LeRobot layout written here has RGB features only); a real UR5e's V4L2 cameras give
    /// none.
    #[arg(long)]
    depth: bool,
    /// Keep failed episodes too (marked `success = false`).
    #[arg(long)]
    keep_failed: bool,
    /// Attempts per cell before giving up on `--episodes` successes (default: 3 × episodes).
    #[arg(long)]
    max_attempts: Option<u64>,
    /// Frames per second (an integer dividing the controller's 500 Hz).
    #[arg(long, default_value_t = 50, value_parser = parse_fps)]
    fps: u32,
    /// Image size WIDTHxHEIGHT (RoboManipBaselines trains at 320x240).
    #[arg(long, default_value = "320x240", value_parser = parse_size)]
    image_size: (usize, usize),
    /// Simulated time after which an episode is given up, s.
    #[arg(long, default_value_t = 60.0, value_parser = crate::cli_numbers::run_seconds)]
    time_limit: f64,
    /// Vary each episode's DLO parameters by up to this share, drawn from its seed.
    #[arg(long, default_value_t = 0.0, value_parser = crate::expert::parse_spread)]
    vary: f64,
    /// Episodes taken at once in lock-step, one thread each (default: one per CPU); the
    /// dataset does not depend on it. The real clock takes one at a time.
    #[arg(long, default_value_t = default_jobs(), value_parser = clap::value_parser!(u16).range(1..=256))]
    jobs: u16,
    /// Configuration file (default: the built-in sim profile; a real UR5e's profile, such as
    /// config/ur5e.toml with robot.host set, collects on that robot with its cameras).
    #[arg(long)]
    config: Option<PathBuf>,
    /// The clock episodes run on: `lockstep` (the simulated world stepped with the servo, faster
    /// than real time) or `real` (`run`'s own loop: the robot over RTDE, the servo and the
    /// worker on the wall clock, the cameras captured as they stream, one episode at a time).
    /// Default: lockstep in the simulation, real on a real UR5e (the only clock it has).
    #[arg(long, value_enum)]
    clock: Option<crate::eval::plan::Clock>,
    /// On the real clock: the most a frame's images may come after its state, ms; an episode
    /// with a later one is discarded, saying how many (it would pair states with later
    /// pictures).
    #[arg(long, default_value_t = 100, value_parser = clap::value_parser!(u64).range(1..=10_000))]
    max_image_lag: u64,
}

fn default_jobs() -> u16 {
    std::thread::available_parallelism().map_or(1, |n| n.get().min(256) as u16)
}

/// What the clock and the robot cannot do, named with the way that can.
fn check_clock(args: &CollectArgs, simulated: bool, real_clock: bool) -> Result<(), String> {
    let robot = || {
        args.config
            .as_ref()
            .map_or("the configuration".into(), |p| p.display().to_string())
    };
    if !simulated && !real_clock {
        return Err(format!(
            "--clock lockstep: {} is a real UR5e, which runs on its own clock (--clock real)",
            robot()
        ));
    }
    if !real_clock {
        return Ok(());
    }
    match args.source.as_str() {
        "expert" => Err(format!(
            "--source expert on the real clock{}: the scripted expert plans from the simulated \
             world's own state between the controller's periods, so it runs in lock-step only; \
             on the real clock collect a policy's rollouts (--source policy:CHECKPOINT or \
             specialists:DIR)",
            if simulated {
                String::new()
            } else {
                format!(" ({} is a real UR5e)", robot())
            }
        )),
        _ => Ok(()),
    }
}

/// Dataset formats.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Format {
    /// LeRobot v3.0 (parquet, PNG images).
    Lerobot,
    /// LeRobot v3.0 with the cameras as H.264 videos (LeRobot's default storage; needs the
    /// `ffmpeg` program).
    LerobotVideo,
    /// RoboManipBaselines' single-file layout (one `.hdf5` per episode, the images inside).
    Rmb,
    /// RoboManipBaselines' default layout (one `.rmb` directory per episode: `main.rmb.hdf5`
    /// and an H.264 video per camera, written through the `ffmpeg` program).
    RmbCompact,
}

fn parse_fps(s: &str) -> Result<u32, String> {
    let v: u32 = s
        .parse()
        .map_err(|_| format!("`{s}` is not a whole number of frames per second"))?;
    let hz = (1.0 / PERIOD).round() as u32;
    if v == 0 || !hz.is_multiple_of(v) {
        return Err(format!(
            "{v} fps does not divide the controller's {hz} Hz (e.g. 10, 25, 50, 100)"
        ));
    }
    Ok(v)
}

fn parse_size(s: &str) -> Result<(usize, usize), String> {
    let bad = || format!("`{s}` is not WIDTHxHEIGHT (e.g. 320x240)");
    let (w, h) = s.split_once(['x', 'X']).ok_or_else(bad)?;
    let (w, h): (usize, usize) = (w.parse().map_err(|_| bad())?, h.parse().map_err(|_| bad())?);
    if !(8..=sim::scene::SENSOR_WIDTH).contains(&w) || !(8..=sim::scene::SENSOR_HEIGHT).contains(&h)
    {
        return Err(format!(
            "{w}x{h}: from 8x8 up to the sensors' {}x{}",
            sim::scene::SENSOR_WIDTH,
            sim::scene::SENSOR_HEIGHT
        ));
    }
    Ok((w, h))
}

/// `dlo-servo collect`.
pub fn run(args: CollectArgs) -> ExitCode {
    match collect(&args) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("collect: {e}");
            ExitCode::from(1)
        }
    }
}

fn collect(args: &CollectArgs) -> Result<ExitCode, String> {
    #[cfg(not(feature = "rmb"))]
    if matches!(args.format, Format::Rmb | Format::RmbCompact) {
        return Err(format!(
            "--format {}: this build has no RoboManipBaselines writer; build with \
             `--features rmb` (it links the system HDF5 library: Debian libhdf5-dev)",
            args.format
                .to_possible_value()
                .expect("no skipped variant")
                .get_name()
        ));
    }
    if args.depth && matches!(args.format, Format::Lerobot | Format::LerobotVideo) {
        return Err(
            "--depth: depth images go into RoboManipBaselines' formats only (the LeRobot \
             layout written here has RGB features only): choose --format rmb or rmb-compact"
                .into(),
        );
    }
    let mut config = crate::load_config(args.config.as_ref(), None)?;
    let simulated = config.robot.kind == dlo_config::RobotKind::Sim;
    if args.depth && !simulated {
        return Err(
            "--depth: a real UR5e's cameras here are V4L2 RGB streams, which give no depth; \
             collect without --depth"
                .into(),
        );
    }
    let real_clock = args.clock.unwrap_or(if simulated {
        Clock::Lockstep
    } else {
        Clock::Real
    }) == Clock::Real;
    if args.depth && real_clock {
        return Err(
            "--depth on the real clock: the frames come from the camera stream then, which \
             carries RGB only; the simulated cameras' depth is rendered in lock-step (leave \
             --clock at lockstep)"
                .into(),
        );
    }
    check_clock(args, simulated, real_clock)?;
    let cells: Vec<(Task, Material)> = if args.all {
        Task::ALL
            .iter()
            .flat_map(|&t| Material::ALL.iter().map(move |&m| (t, m)))
            .collect()
    } else {
        vec![(
            args.task.expect("clap requires it"),
            args.material.expect("clap requires it"),
        )]
    };
    let mut streams: Vec<Vec<u8>> = Vec::new();
    let mut policy = None;
    // `specialists:DIR`: each cell's own unconditioned policy, `DIR/TASK_MATERIAL`.
    let mut specialists = std::collections::BTreeMap::new();
    match args.source.as_str() {
        "expert" => {}
        "spacemouse" => {
            if args.spacemouse_replay.is_empty() == args.spacemouse_device.is_none() {
                return Err(
                    "--source spacemouse: give the device (--spacemouse-device PATH, \
                     one live episode in real time) or recorded streams to replay \
                     (--spacemouse-replay FILE…, recorded with `dlo-servo spacemouse --record`)"
                        .into(),
                );
            }
            if args.all {
                return Err(
                    "--source spacemouse: one cell at a time (--task and --material)".into(),
                );
            }
            // On the real clock each episode opens the device again, one at a time.
            if args.spacemouse_device.is_some()
                && !real_clock
                && (args.episodes != 1 || args.jobs != 1)
            {
                return Err(
                    "--spacemouse-device: one live episode at a time in lock-step \
                     (--episodes 1 --jobs 1), or any number on the real clock (--clock real)"
                        .into(),
                );
            }
            streams = args
                .spacemouse_replay
                .iter()
                .map(|p| std::fs::read(p).map_err(|e| format!("cannot read {}: {e}", p.display())))
                .collect::<Result<_, _>>()?;
        }
        other if other.starts_with("specialists:") => {
            let dir = Path::new(&other["specialists:".len()..]);
            for &(task, material) in &cells {
                let what = format!("--source {other}");
                let p = crate::eval::trial::load_specialist(&config, dir, task, material, &what)?;
                specialists.insert((task.index(), material.index()), (p, None));
            }
        }
        other => match other.strip_prefix("policy:") {
            Some(checkpoint) => {
                // `policy:random`: the configuration's seeded random model (meaningless motions,
                // for checking the machinery), as `run` uses without a checkpoint.
                config.worker.checkpoint = if checkpoint == "random" {
                    String::new()
                } else {
                    checkpoint.to_string()
                };
                let models = crate::worker_setup::load(&config)?;
                policy = Some((models.policy, models.estimator));
            }
            None => {
                return Err(format!(
                    "--source {other}: the sources are `expert`, `spacemouse`, \
                     `policy:CHECKPOINT` (or `policy:random`) and `specialists:DIR`"
                ));
            }
        },
    }
    let (width, height) = args.image_size;
    if matches!(args.format, Format::RmbCompact | Format::LerobotVideo) {
        dlo_datasets::video::check_encoder(width, height).map_err(|e| {
            format!(
                "--format {}: {e}",
                args.format
                    .to_possible_value()
                    .expect("no skipped variant")
                    .get_name()
            )
        })?;
    }
    let renderer = SceneRenderer::new(config.servo.workspace.tool_offset);
    // The dataset's cameras: the simulated scene's, or a real robot's `[cameras]` (in the
    // order their capture returns frames).
    let cameras = if simulated {
        renderer.cameras().to_vec()
    } else {
        config.cameras.keys().cloned().collect()
    };
    let depth_fovy = args.depth.then(|| {
        (0..renderer.cameras().len())
            .map(|i| renderer.fovy_degrees(i))
            .collect()
    });
    let mut writer = Sink::create(args, cameras, width, height, depth_fovy)?;
    let every = (1.0 / (PERIOD * args.fps as f64)).round() as u64;
    // A replayed stream is one attempt each; a live device, one episode.
    let max_attempts = if args.spacemouse_device.is_some() && !real_clock {
        1
    } else if streams.is_empty() {
        args.max_attempts.unwrap_or(3 * args.episodes)
    } else {
        streams.len() as u64
    };
    let began = Instant::now();
    let (mut sim_total, mut shortfall, mut stopped) = (0.0, false, false);
    if real_clock {
        // Ctrl-C ends an episode on a real robot (the operator's signal) and the collection in
        // the simulation, always as a controlled stop.
        signals::install();
    }
    for (task, material) in cells {
        let (mut kept, mut attempts) = (0u64, 0u64);
        while kept < args.episodes && attempts < max_attempts {
            // A batch of attempts in parallel, one per job; committed in seed order, so the
            // dataset is the same whatever the number of jobs.
            // With --keep-failed every attempt is kept, so none beyond the episodes asked for is
            // started; otherwise a batch may run past them (which succeed is not known before).
            // The real clock takes one episode at a time: it is the wall clock's.
            let jobs = if real_clock { 1 } else { args.jobs as u64 };
            let mut batch = jobs.min(max_attempts - attempts);
            if args.keep_failed {
                batch = batch.min(args.episodes - kept);
            }
            let meta_of = |seed| EpisodeMeta {
                task,
                material,
                seed,
                source: args.source.clone(),
                success: None,
                sim: simulated.then_some(dlo_datasets::SimWorld {
                    vary: args.vary,
                    physics: config.world,
                }),
            };
            // Who acts in the attempt of `seed`: one policy for all, the cell's Specialist, the
            // attempt's recorded stream, the live device, or the expert.
            let actor_of = |seed: u64| {
                let acting = policy
                    .as_ref()
                    .or_else(|| specialists.get(&(task.index(), material.index())));
                match (acting, streams.get((seed - args.seed) as usize)) {
                    (Some(p), _) => Actor::Policy(p),
                    (None, Some(s)) => Actor::Replay(s),
                    (None, None) => match &args.spacemouse_device {
                        Some(d) => Actor::Device(d),
                        None => Actor::Expert,
                    },
                }
            };
            let seeds: Vec<u64> = (attempts..attempts + batch)
                .map(|a| args.seed + a)
                .collect();
            attempts += batch;
            let t0 = Instant::now();
            let results: Vec<Result<real_clock::Ended, String>> = if real_clock {
                let mut results = vec![];
                for &seed in &seeds {
                    if !simulated
                        && !real_clock::ready_for_next(
                            &mut std::io::stdin().lock(),
                            &format!("{} {} seed {seed}", task.name(), material.name()),
                        )?
                    {
                        stopped = true;
                        break;
                    }
                    results.push(real_clock::take_episode(
                        &config,
                        &writer,
                        meta_of(seed),
                        args,
                        real_clock::RealActor::of(actor_of(seed))?,
                        &mut std::io::stdin().lock(),
                    ));
                    signals::clear();
                }
                results
            } else {
                std::thread::scope(|scope| {
                    let handles: Vec<_> = seeds
                        .iter()
                        .map(|&seed| {
                            let (meta, actor) = (meta_of(seed), actor_of(seed));
                            let (config, writer, renderer) = (&config, &writer, &renderer);
                            scope.spawn(move || {
                                take_episode(config, writer, renderer, meta, args, every, actor)
                            })
                        })
                        .collect();
                    handles
                        .into_iter()
                        .map(|h| {
                            h.join()
                                .unwrap_or_else(|_| Err("an episode panicked".into()))
                                .map(|(e, t)| real_clock::Ended::Done(Box::new(e), t))
                        })
                        .collect()
                })
            };
            let wall = t0.elapsed().as_secs_f64();
            for (seed, result) in seeds.into_iter().zip(results) {
                let (mut episode, outcome) = match result? {
                    real_clock::Ended::Done(e, t) => (*e, t),
                    real_clock::Ended::Dropped(why) => {
                        println!(
                            "{} {:<13} seed {seed:<4} discarded ({why})",
                            task.name(),
                            material.name()
                        );
                        // A signal in the simulation stops the collection; on a real robot it
                        // ended one episode.
                        stopped |= simulated && signals::stop_requested();
                        continue;
                    }
                };
                sim_total += outcome.sim_time;
                if kept >= args.episodes {
                    // The batch ran past the episodes asked for: the rest is not needed.
                    continue;
                }
                let (success, verdict) = (outcome.success, outcome.verdict);
                episode.set_success(success);
                if success == Some(false) && !args.keep_failed {
                    println!(
                        "{} {:<13} seed {seed:<4} discarded ({verdict}; {} frames)",
                        task.name(),
                        material.name(),
                        episode.len(),
                    );
                    continue;
                }
                let (index, frames, bytes) = writer.commit(episode)?;
                kept += 1;
                println!(
                    "{} {:<13} seed {seed:<4} episode {index:<4} {frames} frames, {:.1} MB, {verdict}",
                    task.name(),
                    material.name(),
                    bytes as f64 / 1e6,
                );
            }
            tracing::debug!("a batch of {batch} episodes in {wall:.1} s");
            if stopped {
                break;
            }
        }
        if stopped {
            shortfall = true;
            eprintln!("stopped: the episodes committed so far are in the dataset");
            break;
        }
        if kept < args.episodes {
            shortfall = true;
            eprintln!(
                "{} {}: {kept} of {} episodes kept after {attempts} attempts (the rest failed or \
                 were discarded; --keep-failed keeps failures, --max-attempts allows more)",
                task.name(),
                material.name(),
                args.episodes
            );
        }
    }
    let wall = began.elapsed().as_secs_f64();
    println!(
        "{}: {} episodes, {} frames ({} fps), {:.0} s simulated in {wall:.1} s ({:.1} frames/s written)",
        args.out.display(),
        writer.episodes(),
        writer.frames(),
        args.fps,
        sim_total,
        writer.frames() as f64 / wall.max(1e-9)
    );
    Ok(if shortfall {
        ExitCode::from(3)
    } else {
        ExitCode::SUCCESS
    })
}

/// What an episode came to, whoever acted.
struct Taken {
    /// Simulated time, or robot time from arming on the real clock, s.
    sim_time: f64,
    /// Whether the DLO was laid (None: not judged, an operator's answer on a real robot).
    success: Option<bool>,
    verdict: String,
}

/// Who acts in an episode.
#[derive(Clone, Copy)]
enum Actor<'a> {
    /// The scripted expert.
    Expert,
    /// A recorded SpaceMouse event stream, replayed.
    Replay(&'a Vec<u8>),
    /// A live SpaceMouse at this event device.
    Device(&'a PathBuf),
    /// A policy (and the estimator it is conditioned by, if any).
    Policy(&'a (PolicySource, Option<MaterialEstimator>)),
}

/// Runs one episode, taking a frame every `every` controller periods.
fn take_episode(
    config: &dlo_config::Config,
    writer: &Sink,
    renderer: &SceneRenderer,
    meta: EpisodeMeta,
    args: &CollectArgs,
    every: u64,
    actor: Actor,
) -> Result<(Episode, Taken), String> {
    let spec = EpisodeSpec {
        task: meta.task,
        material: meta.material,
        tuned_for: meta.material,
        seed: meta.seed,
        time_limit: args.time_limit,
        lead_time: sim::expert_episode::LEAD_TIME,
        record: false,
        vary: args.vary,
    };
    let mut episode = writer.episode(meta)?;
    let (width, height) = args.image_size;
    let kin = rt_core::kinematics::Ur5eKinematics::new(config.servo.workspace.tool_offset);
    let mut observe = |ls: &sim::lockstep::Lockstep, out: &rt_core::servo::ServoOutput| {
        let c = &ls.controller;
        let gripper = c.gripper.position / 255.0;
        let mut state = [0.0; STATE_DIM];
        state[..JOINTS].copy_from_slice(&c.q);
        state[JOINTS] = gripper;
        // The servo's command of this period; before it arms (and after a stop) the arm holds
        // where it is.
        let mut action = state;
        if out.mode == OutputMode::Servo {
            action[..JOINTS].copy_from_slice(&out.q);
            if out.gripper.is_finite() {
                action[JOINTS] = out.gripper;
            }
        }
        let mut depths = Vec::new();
        let images: Vec<RgbImage> = (0..renderer.cameras().len())
            .map(|i| {
                let f = if args.depth {
                    let (f, d) = renderer.render_with_depth(i, &c.q, gripper, c.world.as_ref());
                    depths.push(d.resize_nearest(width, height).metres);
                    f
                } else {
                    renderer.render(i, &c.q, gripper, c.world.as_ref())
                };
                RgbImage::new(f.width, f.height, f.rgb)
                    .map(|img| img.resize_linear(width, height))
                    .map_err(|e| e.to_string())
            })
            .collect::<Result<_, _>>()?;
        let frame = FrameState {
            state,
            action,
            qd: c.qd,
            wrench: c.tcp_force(),
        };
        episode.push_frame(&frame, &images, &depths, &kin, args.fps)
    };
    let taken = match actor {
        Actor::Policy((policy, estimator)) => {
            let out = crate::rollout::run_policy_episode(
                config,
                policy.clone(),
                estimator.clone(),
                spec.task,
                spec.material,
                spec.seed,
                spec.vary,
                args.time_limit,
                every,
                &mut observe,
            )?;
            Taken {
                sim_time: out.sim_time,
                success: Some(
                    out.verdict.as_ref().is_some_and(|v| v.success) && out.fault.is_none(),
                ),
                verdict: match (&out.verdict, &out.fault) {
                    (_, Some(f)) => format!("servo fault: {f}"),
                    (Some(v), None) => v.to_string(),
                    (None, None) => "not judged (never released and settled)".into(),
                },
            }
        }
        Actor::Expert => {
            let out: EpisodeOutcome = run_episode_observed(config, &spec, every, &mut observe)?;
            Taken {
                sim_time: out.sim_time,
                success: Some(out.success()),
                verdict: out
                    .verdict
                    .as_ref()
                    .map_or_else(|| "not judged".to_string(), |v| v.to_string()),
            }
        }
        Actor::Replay(_) | Actor::Device(_) => {
            let mut source: Box<dyn crate::teleop::ReportSource> = match actor {
                Actor::Replay(bytes) => Box::new(crate::teleop::RecordedStream::from_bytes(bytes)?),
                Actor::Device(path) => Box::new(crate::teleop::LiveDevice::open(path)?),
                _ => unreachable!("matched above"),
            };
            let out = crate::teleop::run_teleop_episode(
                config,
                spec.task,
                spec.material,
                spec.seed,
                spec.vary,
                source.as_mut(),
                &crate::spacemouse::TeleopMapping::default(),
                args.time_limit,
                every,
                &mut observe,
            )?;
            let verdict = out.verdict().cloned();
            Taken {
                sim_time: out.sim_time,
                success: Some(verdict.as_ref().is_some_and(|v| v.success) && out.fault.is_none()),
                verdict: match (&out.end, &verdict) {
                    (_, Some(v)) => v.to_string(),
                    (crate::teleop::TeleopEnd::DeviceLost { why, .. }, _) => {
                        format!("not judged: {why}; the arm was stopped")
                    }
                    (crate::teleop::TeleopEnd::TimeLimit, _) => "not judged: time limit".into(),
                    _ => "not judged (not released)".into(),
                },
            }
        }
    };
    Ok((episode, taken))
}
