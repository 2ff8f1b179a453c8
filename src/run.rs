//! `dlo-servo run`: the whole loop over RTDE: against the simulated UR5e controller (started
//! in-process on loopback) by default, or a real UR5e with `robot.kind = "ur5e"`. Start-up order:
//! configuration validated, models loaded and checked, robot reachable and ready, RTDE set up
//! and the servo program running, the servo thread started (disarmed), the worker built around
//! the measured pose and warmed up (one inference, so its latency is known) and started, then
//! the servo armed; the bring-up itself is [`crate::stack`]'s. Chunks come from the ML worker
//! (`--scripted`: the scripted wave, for servo checks without cameras). The supervisor drains
//! the telemetry into the summary and the Rerun recording.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use ml_worker::worker::WorkerReport;
use ringbuf::HeapCons;
use ringbuf::traits::Split;
use rt_core::rt_thread::{self, RunOutcome};
use rt_core::servo::Servo;
use rt_core::telemetry::ServoStatus;
use ur_link::rtde_backend::RtdeBackend;

use crate::gripper_link::GripperLink;
use crate::keep_up::{self, KeepUp, KeepUpCounts};
use crate::recording::{RecordArgs, Recording};
use crate::stack::{ChunkSource, Robot, ServoSetup, ServoStack, SourceEnd};
use crate::supervisor::{LogSummary, Progress, StopReason, Supervisor};
use crate::{signals, worker_setup};
use ml_worker::nn::kernel_set::KernelSet;
use ml_worker::worker;
use sim::WorldSpec;

/// Arguments of `run`.
#[derive(Debug, clap::Args)]
pub struct RunArgs {
    /// Configuration file (default: the built-in simulated UR5e profile).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Compute kernel set for the worker (avx512, avx2, portable, library; default: the
    /// widest this CPU runs; `dlo-servo kernels` lists them).
    #[arg(long, value_parser = crate::bench_policy::parse_kernel_set)]
    kernels: Option<KernelSet>,
    /// Address of a real UR5e controller (overrides robot.host).
    #[arg(long)]
    robot_ip: Option<String>,
    /// Stop after this many seconds (default: run until Ctrl-C).
    #[arg(long, allow_negative_numbers = true, value_parser = crate::cli_numbers::run_seconds)]
    duration: Option<f64>,
    /// Task (overrides worker.task).
    #[arg(long)]
    task: Option<dlo_config::Task>,
    /// Oracle mode: condition on this material (silicone, thick_acrylic, thin_acrylic, cotton)
    /// instead of the estimate (overrides worker.material).
    #[arg(long)]
    material: Option<dlo_config::Material>,
    /// The material actually on the robot, recorded as ground truth for `inspect` without
    /// forcing it (default: the --material of an oracle run).
    #[arg(long)]
    ground_truth: Option<dlo_config::Material>,
    /// Policy checkpoint (overrides worker.checkpoint).
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// Drive the scripted wave instead of the ML worker (servo checks without cameras).
    #[arg(long)]
    scripted: bool,
    /// Where the Rerun recording goes.
    #[command(flatten)]
    recording: RecordArgs,
    /// No progress line while running (the summary is still printed).
    #[arg(long)]
    quiet: bool,
    /// A JSON status object per second on stdout instead of the progress line.
    #[arg(long, conflicts_with = "quiet")]
    json_status: bool,
    /// Inject a fault into the in-process simulated UR5e, NAME[=VALUE]@SECONDS after arming
    /// (the names of `sim-robot --inject`), to see the whole loop react.
    #[arg(long = "inject", value_parser = crate::sim_robot::parse_fault)]
    inject: Vec<(f64, sim::SimFault)>,
}

/// Applies the command line's overrides of `[worker]`.
fn apply_overrides(config: &mut dlo_config::Config, args: &RunArgs) {
    if let Some(t) = args.task {
        config.worker.task = t;
    }
    if let Some(m) = args.material {
        config.worker.material = Some(m);
    }
    if let Some(c) = &args.checkpoint {
        config.worker.checkpoint = c.display().to_string();
    }
}

/// Runs the servo; see the module doc.
pub fn run(args: RunArgs) -> ExitCode {
    match run_checked(args) {
        Ok(code) => code,
        Err(Refused(e)) => {
            eprintln!("error: {e}. Nothing moved.");
            ExitCode::from(2)
        }
    }
}

/// A start-up refusal: the run ends before the servo arms (exit 2).
pub struct Refused(pub String);

impl From<String> for Refused {
    fn from(e: String) -> Self {
        Refused(e)
    }
}

/// The run, with every refusal before arming returned as [`Refused`].
fn run_checked(args: RunArgs) -> Result<ExitCode, Refused> {
    if let Some(set) = args.kernels {
        set.force().map_err(|e| format!("--kernels: {e}"))?;
    }
    let mut config = crate::load_config(args.config.as_ref(), args.robot_ip.as_deref())?;
    apply_overrides(&mut config, &args);
    for task in crate::priorities::TASKS {
        tracing::debug!("task {}", task.describe());
    }
    // The models are loaded and checked before anything connects to the robot.
    let models = if args.scripted {
        None
    } else {
        worker_setup::prepare_compute(&worker_setup::placement(&config));
        Some(worker_setup::load(&config)?)
    };
    // The recording is opened before anything moves, so a bad path is refused up front.
    let recording = Recording::open(
        &args.recording,
        &config,
        args.ground_truth.or(config.worker.material),
    )?;
    signals::install();
    // The DLO on the simulated table: the material actually there (the ground truth, or the
    // oracle's material), on the task's board.
    let world = args
        .ground_truth
        .or(config.worker.material)
        .filter(|_| config.robot.kind == dlo_config::RobotKind::Sim)
        .map(|material| WorldSpec {
            task: config.worker.task,
            material,
            seed: config.worker.seed,
            tool_offset: config.servo.workspace.tool_offset,
            vary: 0.0,
            physics: config.world,
        });
    let session = Session {
        models,
        source: None,
        world,
        recording,
        duration: args.duration.map(Duration::from_secs_f64),
        until_judged: false,
        injections: args.inject.clone(),
        progress: if args.quiet {
            Progress::Quiet
        } else if args.json_status {
            Progress::Json
        } else {
            Progress::Line
        },
        keep_estimates: false,
        keep_command_log: false,
        frames: None,
    };
    run_session(&config, session, report)
}

/// One session of the whole loop: what drives the servo, on which table, until when.
pub struct Session {
    /// The worker's models (None: the scripted wave, or `source`).
    pub models: Option<worker_setup::Models>,
    /// A chunk source of the caller's when there are no models (teleoperation): started on the
    /// worker's rings with the flag that stops it and the pose the servo holds before it arms.
    pub source: Option<StartSource>,
    /// The DLO world the simulated UR5e holds (ignored for a real robot).
    pub world: Option<WorldSpec>,
    /// Where the run is recorded, if anywhere.
    pub recording: Option<Recording>,
    /// Stop after this long (None: until a signal, a fault or the source ending).
    pub duration: Option<Duration>,
    /// Stop once the simulated world has judged the laid DLO.
    pub until_judged: bool,
    /// Faults injected into the simulated UR5e, (seconds after arming, fault).
    pub injections: Vec<(f64, sim::SimFault)>,
    /// How progress is shown.
    pub progress: Progress,
    /// Keep the estimator's output at every observation (`Supervisor::reports`).
    pub keep_estimates: bool,
    /// Keep the commanded track for the chunk-boundary analysis (`LogSummary::command_log`).
    pub keep_command_log: bool,
    /// Take a dataset's frames (`collect` on the wall clock): called once the robot is up, with
    /// the simulated controller's handle when there is one (its cameras are rendered from it),
    /// it returns the tap the supervisor feeds (`Supervisor::frames`).
    pub frames: Option<StartFrames>,
}

/// Starts a caller's chunk source for a session; see [`Session::source`].
pub type StartSource = Box<
    dyn FnOnce(
        rt_core::rings::WorkerRings,
        std::sync::Arc<std::sync::atomic::AtomicBool>,
        &ServoStatus,
    ) -> std::io::Result<std::thread::JoinHandle<()>>,
>;

/// Starts a dataset's collector for a session; see [`Session::frames`].
pub type StartFrames =
    Box<dyn FnOnce(Option<sim::SimHandle>) -> Result<crate::frame_tap::FrameTap, String>>;

/// Brings the loop up in the order the module doc gives (every refusal before arming is a
/// [`Refused`]), runs it until the session's stop condition, stops it under control, and hands
/// how it ended to `finish`, whose value is returned.
pub fn run_session<R>(
    config: &dlo_config::Config,
    session: Session,
    finish: impl FnOnce(&Ended, &mut Supervisor, Option<&GripperLink>, &Robot) -> R,
) -> Result<R, Refused> {
    if let Some(w) = &session.world {
        tracing::info!(
            "simulated world: {} on the {} board (seed {}); the arm starts holding its end",
            w.material.name(),
            w.task.name(),
            w.seed
        );
    }
    let robot = Robot::start_with_world(config, session.world)?;
    let backend = robot.connect_rtde()?;
    // The gripper: the simulated controller always serves one; a real one without the Robotiq
    // URCap's socket runs on, said loudly (the worker then observes the commanded gripper).
    let gripper = match GripperLink::start(robot.addr(robot.ports().gripper)) {
        Ok(g) => Some(g),
        Err(e) if robot.is_simulated() => return Err(Refused(e.to_string())),
        Err(e) => {
            tracing::warn!(
                "{e}: running without the gripper; the worker observes the commanded gripper position"
            );
            None
        }
    };
    // The servo starts from where the gripper is: arming must not open fingers that hold the
    // DLO.
    let mut setup = ServoSetup::from_config(config);
    if let Some(p) = gripper
        .as_ref()
        .and_then(|g| g.first_position(Duration::from_millis(500)))
    {
        setup.params = setup.params.starting_gripper(p);
    }
    let mut stack = ServoStack::start(backend, setup)?;
    // The worker is built around the pose the servo holds before it arms.
    let first_status = stack.first_status(Duration::from_secs(3))?;
    let want_reports = session.recording.is_some() || session.keep_estimates;
    let (first_inference_ms, reports) = match (session.models, session.source) {
        (None, Some(start)) => {
            stack.start_source(|rings, stop| {
                Ok(ChunkSource::Custom(start(rings, stop, &first_status)?))
            })?;
            (f64::NAN, None)
        }
        (None, None) => {
            tracing::warn!("policy: scripted wave (--scripted)");
            stack.start_source(|rings, stop| Ok(ChunkSource::scripted(rings, config, stop)))?;
            (f64::NAN, None)
        }
        (Some(models), _) => start_worker(
            &mut stack,
            &first_status,
            models,
            config,
            gripper.as_ref(),
            want_reports,
            robot.sim().map(sim::SimController::handle),
        )?,
    };
    let logger = stack
        .take_logger()
        .expect("the logger's rings are taken once");
    let mut p2 = Supervisor::new(logger, session.recording, robot.sim())
        .map_err(|e| format!("cannot start the tokio runtime: {e}"))?;
    if let Some(rx) = reports {
        p2.take_reports(rx, session.keep_estimates);
    }
    if session.until_judged {
        p2.stop_when_judged();
    }
    if session.keep_command_log {
        p2.sum.command_log = Some(crate::command_log::CommandLog::default());
    }
    if let Some(g) = &gripper {
        p2.drive_gripper(g);
    }
    if let Some(start) = session.frames {
        p2.take_frames(start(robot.sim().map(sim::SimController::handle))?);
    }
    let mut injections = session.injections;
    if !injections.is_empty() && !robot.is_simulated() {
        tracing::warn!("--inject acts on the simulated UR5e only; ignored for a real robot");
        injections.clear();
    }
    stack.arm();
    let why = p2.run_until_stop(
        stack.source().expect("started above"),
        session.duration,
        injections,
        session.progress,
    );
    tracing::info!("stopping: {why:?}");
    // Controlled stop: no more chunks, then the servo brakes to a hold within its limits.
    let source = stack.stop_source().expect("started above");
    // A requested stop: braking to a hold is neither starvation nor a fault.
    if !stack.request_stop() {
        tracing::warn!("request ring full: the servo brakes when its queue runs dry instead");
    }
    p2.wait_for_hold();
    let outcome = stack.finish();
    p2.drain_pending();
    p2.record_world_rest();
    let ended = Ended {
        outcome,
        source,
        first_inference_ms,
        max_chunk_age_ms: config.servo.max_chunk_age_s * 1e3,
        why,
    };
    Ok(finish(&ended, &mut p2, gripper.as_ref(), &robot))
}

/// Builds the worker around `first_status`, the pose the servo holds before it arms, warms it
/// up (one inference, so its latency is known) and starts it. Returns that latency, ms, and
/// the ring of its reports when `reports` asks for them.
fn start_worker(
    stack: &mut ServoStack<RtdeBackend>,
    first_status: &ServoStatus,
    models: worker_setup::Models,
    config: &dlo_config::Config,
    gripper: Option<&GripperLink>,
    reports: bool,
    sim: Option<sim::SimHandle>,
) -> Result<(f64, Option<HeapCons<WorkerReport>>), String> {
    tracing::info!("{}", KernelSet::active().describe());
    let mut pose = [0.0; 7];
    pose[..6].copy_from_slice(&first_status.measured_q);
    pose[6] = first_status.gripper;
    tracing::info!(
        "measured pose {:?} rad, gripper {:.2}",
        first_status.measured_q,
        first_status.gripper
    );
    let started = Instant::now();
    let placement = worker_setup::placement(config);
    let mut w = worker_setup::build(models, pose, config, sim)?;
    let latency = w
        .warm_up(first_status)
        .map_err(|e| format!("worker warm-up: {e}"))?;
    tracing::info!(
        "worker ready in {:.1} s: first inference {:.0} ms, replanning below {:.0} ms of queued horizon, on CPUs {:?}",
        started.elapsed().as_secs_f64(),
        latency * 1e3,
        w.replan_threshold() * 1e3,
        placement.cpus
    );
    if let Some(g) = gripper {
        w.observe_gripper_from(g.measured());
    }
    let rx = reports.then(|| {
        let (tx, rx) = ringbuf::HeapRb::<WorkerReport>::new(64).split();
        w.report_to(tx);
        rx
    });
    let stats = w.stats();
    stack.start_source(|rings, stop| {
        let thread = worker::spawn(w, rings, placement, stop)?;
        Ok(ChunkSource::Worker { thread, stats })
    })?;
    Ok((latency * 1e3, rx))
}

/// What a finished session hands to its report.
pub struct Ended {
    /// The servo's and the RT thread's outcome.
    pub outcome: RunOutcome<RtdeBackend>,
    /// How the chunk source ended.
    pub source: SourceEnd,
    /// The worker's warm-up inference, ms (NaN for the scripted wave).
    pub first_inference_ms: f64,
    /// `servo.max_chunk_age_s`, ms.
    pub max_chunk_age_ms: f64,
    /// Why the loop stopped.
    pub why: StopReason,
}

/// What the ML worker left at the end of a session: read once here for `run`'s summary and
/// `eval`'s real-clock trials, so that both count the same things.
pub struct WorkerEnd<'a> {
    /// What its thread returned (Err: it panicked, with the message).
    pub outcome: Result<&'a worker::WorkerOutcome, &'a str>,
    /// Its counters.
    pub stats: &'a worker::WorkerStats,
    /// The worker's and the servo's counts, for the keep-up verdict.
    pub counts: KeepUpCounts,
}

impl WorkerEnd<'_> {
    /// Why the worker stopped early (a panic or the error that ended it), if it did.
    pub fn failure(&self) -> Option<String> {
        match self.outcome {
            Err(panic) => Some(format!("worker panicked: {panic}")),
            Ok(o) => o.error.as_ref().map(|e| format!("worker: {e}")),
        }
    }

    /// Chunk latency from observation to push, p50 and max, ms (None before any chunk).
    pub fn latency_p50_max_ms(&self) -> Option<(f64, f64)> {
        let h = &self.outcome.ok()?.latency_us;
        let ms = |v: u64| v as f64 / 1e3;
        (!h.is_empty()).then(|| (ms(h.value_at_quantile(0.5)), ms(h.max())))
    }
}

impl Ended {
    /// The servo's faults (as the supervisor logged them in `sum`) and the robot link's error,
    /// each as a line: what a session that judges its episode counts as a fault.
    pub fn faults(&self, sum: &LogSummary) -> Vec<String> {
        let mut faults = sum.faults.clone();
        faults.extend(
            self.outcome
                .error
                .iter()
                .map(|e| format!("robot link: {e}")),
        );
        faults
    }

    /// The simulated world's verdict on its DLO, once judged (None: not judged, or a real
    /// robot).
    pub fn world_verdict(robot: &Robot) -> Option<sim::dlo::success::Verdict> {
        robot
            .sim()
            .and_then(|s| s.with_state(|st| st.world.as_ref().and_then(|w| w.verdict().cloned())))
    }

    /// The worker's end, when the chunk source was the ML worker.
    pub fn worker_end(&self) -> Option<WorkerEnd<'_>> {
        let SourceEnd::Worker { outcome, stats } = &self.source else {
            return None;
        };
        let servo = self.outcome.servo.counters();
        let stale = stats.chunks_stale.load(Ordering::Relaxed);
        Some(WorkerEnd {
            outcome: outcome.as_ref().map_err(String::as_str),
            stats,
            counts: KeepUpCounts {
                inferences: stats.inferences.load(Ordering::Relaxed),
                accepted: servo.chunks_accepted,
                stale,
                refused: stats
                    .chunks_invalid
                    .load(Ordering::Relaxed)
                    .saturating_sub(stale),
                starvations: servo.starvations,
                first_inference_ms: self.first_inference_ms,
                max_chunk_age_ms: self.max_chunk_age_ms,
            },
        })
    }
}

/// Prints the run's summary and returns its exit code (a fault, a failed worker or a worker
/// that could not keep up is not a clean run).
fn report(
    ended: &Ended,
    p2: &mut Supervisor,
    gripper: Option<&GripperLink>,
    robot: &Robot,
) -> ExitCode {
    let outcome = &ended.outcome;
    let sum = &p2.sum;
    print_summary(
        &outcome.servo,
        &outcome.timing,
        &outcome.setup,
        sum,
        ended.source.sent(),
    );
    let mut worker_failed = false;
    let mut pace = KeepUp::Kept;
    if let Some(w) = ended.worker_end() {
        match w.outcome {
            Err(panic) => println!("  worker stopped   its thread panicked: {panic}"),
            Ok(o) => {
                let ms = |q: f64| o.latency_us.value_at_quantile(q) as f64 / 1e3;
                println!(
                    "  worker           {} observations, {} inferences, {} invalid chunks, {} errors; chunk latency p50 {:.0} ms, p99 {:.0} ms, max {:.0} ms",
                    w.stats.observations.load(Ordering::Relaxed),
                    w.counts.inferences,
                    w.counts.refused + w.counts.stale,
                    w.stats.errors.load(Ordering::Relaxed),
                    ms(0.5),
                    ms(0.99),
                    o.latency_us.max() as f64 / 1e3
                );
                if let Some(e) = &o.error {
                    println!("  worker stopped   {e}");
                }
                println!("  compute          {}", KernelSet::active().describe());
                println!("  policy           {}", w.counts.report());
                pace = w.counts.verdict();
            }
        }
        worker_failed = w.failure().is_some();
    }
    if let Some(r) = p2.recording.take() {
        println!("  recording        {}", r.finish());
    }
    match gripper {
        Some(g) => {
            let at = g
                .position()
                .map_or("not read".to_string(), |p| format!("{p:.3}"));
            println!(
                "  gripper          {} position commands, at {at} of its stroke (last command {:.3})",
                g.stats().commands.load(Ordering::Relaxed),
                sum.last_gripper
            );
            if let Some(e) = g.stats().error.get() {
                println!("  gripper stopped  {e}");
            }
        }
        None => println!("  gripper          none (not reachable at start)"),
    }
    let rt = &outcome.backend.round_trip;
    println!(
        "  round trip       command → echo p50 {:.2} ms, p99 {:.2} ms ({} samples)",
        rt.value_at_quantile(0.5) as f64 / 1e6,
        rt.value_at_quantile(0.99) as f64 / 1e6,
        rt.len()
    );
    if let Some(e) = &outcome.error {
        println!("  robot link       {e}");
    }
    if let Some(sim) = robot.sim() {
        if let Some(line) = sim.with_state(|s| s.world.as_ref().map(world_summary)) {
            println!("  DLO world        {line}");
        }
        for line in sim.with_state(|s| s.log.clone()) {
            println!("  controller log   {line}");
        }
    }
    let faulted = !(sum.faults.is_empty() && outcome.error.is_none() && !worker_failed);
    ExitCode::from(keep_up::exit_code(faulted, pace))
}

/// The DLO world's outcome in one line.
fn world_summary(w: &sim::dlo::World) -> String {
    let what = format!("{} on the {} board", w.material().name(), w.task().name());
    match (w.held(), w.verdict()) {
        (true, _) => format!("{what}: still held at the end (not judged)"),
        (false, None) => format!("{what}: released, still settling at the end (not judged)"),
        (false, Some(v)) => format!("{what}: {v}"),
    }
}

fn print_summary(
    servo: &Servo,
    timing: &rt_thread::TimingStats,
    setup: &rt_thread::RtSetup,
    sum: &LogSummary,
    sent: u64,
) {
    let c = servo.counters();
    let us = |h: &hdrhistogram::Histogram<u64>, q: f64| h.value_at_quantile(q) as f64 / 1000.0;
    println!("dlo-servo run summary");
    println!(
        "  servo state      {:?}{}",
        servo.state(),
        servo.fault().map(|f| format!(" ({f})")).unwrap_or_default()
    );
    println!(
        "  ticks            {} ({} streamed), overruns {}, missed periods {}, robot cycles missed {}, watchdog ticks {}",
        c.ticks,
        sum.streamed,
        timing.overruns,
        timing.missed_periods,
        c.missed_cycles,
        timing.watchdog_ticks
    );
    println!(
        "  package period   p50 {:.0} µs, p99 {:.0} µs, p99.9 {:.0} µs, max {:.0} µs (the robot clocks the servo)",
        us(&timing.period, 0.5),
        us(&timing.period, 0.99),
        us(&timing.period, 0.999),
        timing.period.max() as f64 / 1000.0
    );
    println!(
        "  tick work        p50 {:.1} µs, p99 {:.1} µs",
        us(&timing.work, 0.5),
        us(&timing.work, 0.99)
    );
    println!(
        "  chunks           sent {}, accepted {}, rejected {}, superseded {}, starvations {}",
        sent, c.chunks_accepted, c.chunks_rejected, c.chunks_superseded, c.starvations
    );
    println!(
        "  peak command     |q̇| {:.3} rad/s, |q̈| {:.3} rad/s², |jerk| {:.1} rad/s³",
        sum.peaks.v, sum.peaks.a, sum.peaks.j
    );
    println!("  limited ticks    {}", c.limited_ticks);
    println!(
        "  faults           {}",
        if sum.faults.is_empty() {
            "none".to_string()
        } else {
            sum.faults.join("; ")
        }
    );
    if !setup.all_granted() {
        println!(
            "  real-time        degraded: {}",
            [
                &setup.fifo,
                &setup.pinning,
                &setup.memory_lock,
                &setup.dma_latency
            ]
            .into_iter()
            .flatten()
            .cloned()
            .collect::<Vec<_>>()
            .join("; ")
        );
    } else {
        println!("  real-time        SCHED_FIFO, pinned, memory locked, DMA latency 0");
    }
}
