//! `dlo-servo run`: the whole loop over RTDE: against the simulated UR5e controller (started
//! in-process on loopback) by default, or a real UR5e with `robot.kind = "ur5e"`. Start-up order:
//! configuration validated, models loaded and checked, robot reachable and ready, RTDE set up
//! and the servo program running, the servo thread started (disarmed), the worker built around
//! the measured pose and warmed up (one inference, so its latency is known), then the servo
//! armed and the worker started. Chunks come from the ML worker (`--scripted`: the scripted
//! wave, for servo checks without cameras). The Rerun sink plugs into the same rings when it
//! lands.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use ringbuf::traits::Split;
use rt_core::chunk::ChunkRules;
use rt_core::contract::Limits;
use rt_core::rings::{RingSizes, Rings, ServoRequest};
use rt_core::robot::RobotBackend;
use rt_core::rt_thread::{self, Clocking, RtSettings};
use rt_core::servo::{Servo, ServoParams};
use sim::{Ports, SimController, SimOptions};
use ur_link::dashboard::DashboardClient;
use ur_link::rtde_backend::{RtdeBackend, RtdeBackendConfig};

use crate::gripper_link::GripperLink;
use crate::keep_up::{self, KeepUp, KeepUpCounts};
use crate::recording::{RecordArgs, Recording};
use crate::supervisor::{LogSummary, Progress, SourceProbe, Supervisor};
use crate::{signals, worker_setup};
use ml_worker::nn::kernel_set::KernelSet;
use ml_worker::worker::{self, WorkerOutcome};
use rt_core::scripted::{self, SourceStats};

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

/// The thread that makes chunks.
enum Source {
    /// The scripted wave.
    Scripted(std::thread::JoinHandle<()>),
    /// The ML worker.
    Worker(
        std::thread::JoinHandle<WorkerOutcome>,
        Arc<ml_worker::worker::WorkerStats>,
    ),
}

impl Source {
    /// Chunks pushed so far.
    fn sent(&self, scripted: &SourceStats) -> u64 {
        match self {
            Source::Scripted(_) => scripted.sent.load(Ordering::Relaxed),
            Source::Worker(_, s) => s.chunks_sent.load(Ordering::Relaxed),
        }
    }

    /// Whether the thread has ended (the worker gave up).
    fn finished(&self) -> bool {
        match self {
            Source::Scripted(h) => h.is_finished(),
            Source::Worker(h, _) => h.is_finished(),
        }
    }
}

/// The chunk source as the supervisor's progress line sees it.
struct Probe<'a> {
    source: &'a Source,
    scripted: &'a SourceStats,
}

impl SourceProbe for Probe<'_> {
    fn sent(&self) -> u64 {
        self.source.sent(self.scripted)
    }

    fn finished(&self) -> bool {
        self.source.finished()
    }

    fn latency_ms(&self) -> Option<f64> {
        match self.source {
            Source::Worker(_, w) => Some(w.last_latency_us.load(Ordering::Relaxed) as f64 / 1e3),
            Source::Scripted(_) => None,
        }
    }

    fn material(&self) -> Option<&'static str> {
        match self.source {
            Source::Worker(_, w) => Some(material_name(w.material.load(Ordering::Relaxed))),
            Source::Scripted(_) => None,
        }
    }
}

/// Runs the servo; see the module doc.
pub fn run(args: RunArgs) -> ExitCode {
    if let Some(set) = args.kernels
        && let Err(e) = set.force()
    {
        eprintln!("error: --kernels: {e}. Nothing moved.");
        return ExitCode::from(2);
    }
    let config = match crate::load_config(args.config.as_ref(), args.robot_ip.as_deref()) {
        Ok(mut c) => {
            apply_overrides(&mut c, &args);
            c
        }
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::from(2);
        }
    };
    for task in crate::priorities::TASKS {
        tracing::debug!("task {}", task.describe());
    }
    // The models are loaded and checked before anything connects to the robot.
    let placement = worker_setup::placement(&config);
    let models = if args.scripted {
        None
    } else {
        // candle splits each GEMM into RAYON_NUM_THREADS parts: match the pool.
        let threads = match placement.threads {
            0 => placement.cpus.len().max(1),
            n => n,
        };
        if std::env::var_os("RAYON_NUM_THREADS").is_none() {
            // SAFETY: no other thread exists yet (the simulator and the servo start below).
            unsafe { std::env::set_var("RAYON_NUM_THREADS", threads.to_string()) };
        }
        if let Err(e) = worker::init_compute_pool(&placement) {
            tracing::warn!("{e}");
        }
        match worker_setup::load(&config) {
            Ok(m) => Some(m),
            Err(e) => {
                eprintln!("error: {e}. Nothing moved.");
                return ExitCode::from(2);
            }
        }
    };
    // The recording is opened before anything moves, so a bad path is refused up front.
    let mut recording = match Recording::open(
        &args.recording,
        &config,
        args.ground_truth.or(config.worker.material),
    ) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("error: {e}. Nothing moved.");
            return ExitCode::from(2);
        }
    };
    signals::install();
    let ports = Ports::with_offset(config.robot.port_offset);
    // The simulated controller runs in this process, on loopback, on its own 500 Hz clock.
    let sim = match config.robot.kind {
        dlo_config::RobotKind::Sim => match SimController::start(SimOptions {
            port_offset: config.robot.port_offset,
            // Below the servo (80), above everything else: a controller keeps its own time.
            clock_fifo_priority: crate::priorities::SIM_CLOCK_FIFO,
            cpu: config.rt.cpu,
            ..SimOptions::default()
        }) {
            Ok(s) => Some(s),
            Err(e) => {
                eprintln!(
                    "error: cannot start the simulated UR5e: {e} (another simulator or controller on these ports? set robot.port_offset). Nothing moved."
                );
                return ExitCode::from(2);
            }
        },
        dlo_config::RobotKind::Ur5e => None,
    };
    let host: std::net::IpAddr = match sim.as_ref() {
        Some(_) => std::net::Ipv4Addr::LOCALHOST.into(),
        None => match config.robot.host.parse() {
            Ok(ip) => ip,
            Err(_) => {
                eprintln!(
                    "error: robot.host = {:?} is not an IP address: give the controller's address with --robot-ip. Nothing moved.",
                    config.robot.host
                );
                return ExitCode::from(2);
            }
        },
    };
    if let Err(e) = check_robot_ready(host, ports) {
        eprintln!("error: {e}. Nothing moved.");
        return ExitCode::from(2);
    }
    let backend = match RtdeBackend::connect(RtdeBackendConfig::new(host, ports)) {
        Ok(b) => b,
        Err(e) => {
            eprintln!(
                "error: RTDE set-up with {host}:{} failed: {e}. Nothing moved.",
                ports.rtde
            );
            return ExitCode::from(2);
        }
    };
    // The gripper: the simulated controller always serves one; a real one without the Robotiq
    // URCap's socket runs on, said loudly (the worker then observes the commanded gripper).
    let gripper = match GripperLink::start(std::net::SocketAddr::new(host, ports.gripper)) {
        Ok(g) => Some(g),
        Err(e) if sim.is_some() => {
            eprintln!("error: {e}. Nothing moved.");
            return ExitCode::from(2);
        }
        Err(e) => {
            tracing::warn!(
                "{e}: running without the gripper; the worker observes the commanded gripper position"
            );
            None
        }
    };

    let servo_cfg = &config.servo;
    let rings = Rings::new(RingSizes::with_chunks(servo_cfg.chunk_ring_capacity));
    let params =
        ServoParams::from_config(servo_cfg).reserve_dead_reckoning(backend.max_dead_reckoning());
    let servo = Servo::new(params, rings.servo);
    let mut requests = rings.requests;
    let mut worker_rings = rings.worker;

    let stop_servo = Arc::new(AtomicBool::new(false));
    let stop_source = Arc::new(AtomicBool::new(false));
    let stats = Arc::new(SourceStats::default());
    // The controller's 500 Hz output package clocks the servo.
    let settings = RtSettings {
        clocking: Clocking::Robot,
        ..RtSettings::from_config(&config)
    };
    let servo_thread = match rt_thread::spawn(servo, backend, settings, stop_servo.clone()) {
        Ok(h) => h,
        Err(e) => {
            eprintln!("error: cannot start the servo thread: {e}");
            return ExitCode::from(2);
        }
    };
    // The worker is built around the pose the servo reports before it arms.
    let mut first_status = None;
    let wait_until = Instant::now() + Duration::from_secs(3);
    while first_status.is_none() && Instant::now() < wait_until {
        first_status = worker_rings.latest_status();
        std::thread::sleep(Duration::from_millis(5));
    }
    let Some(first_status) = first_status else {
        stop_servo.store(true, Ordering::Relaxed);
        let _ = servo_thread.join();
        eprintln!("error: the servo published no status within 3 s of starting. Nothing moved.");
        return ExitCode::from(2);
    };
    let mut first_inference_ms = f64::NAN;
    let source = match models {
        None => {
            tracing::warn!("policy: scripted wave (--scripted)");
            Source::Scripted(scripted::spawn(
                worker_rings,
                ChunkRules::from_config(servo_cfg),
                Limits::from_config(servo_cfg),
                stop_source.clone(),
                stats.clone(),
            ))
        }
        Some(models) => {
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
            let built = worker_setup::build(models, pose, &config).and_then(|mut w| {
                let latency = w
                    .warm_up(&first_status)
                    .map_err(|e| format!("worker warm-up: {e}"))?;
                Ok((w, latency))
            });
            let (w, latency) = match built {
                Ok(x) => {
                    first_inference_ms = x.1 * 1e3;
                    x
                }
                Err(e) => {
                    stop_servo.store(true, Ordering::Relaxed);
                    let _ = servo_thread.join();
                    eprintln!("error: {e}. Nothing moved.");
                    return ExitCode::from(2);
                }
            };
            tracing::info!(
                "worker ready in {:.1} s: first inference {:.0} ms, replanning below {:.0} ms of queued horizon, on CPUs {:?}",
                started.elapsed().as_secs_f64(),
                latency * 1e3,
                w.replan_threshold() * 1e3,
                placement.cpus
            );
            let wstats = w.stats();
            let mut w = w;
            if let Some(g) = &gripper {
                w.observe_gripper_from(g.measured());
            }
            if let Some(r) = recording.as_mut() {
                let (tx, rx) = ringbuf::HeapRb::<ml_worker::worker::WorkerReport>::new(64).split();
                w.report_to(tx);
                r.take_reports(rx);
            }
            match worker::spawn(w, worker_rings, placement.clone(), stop_source.clone()) {
                Ok(h) => Source::Worker(h, wstats),
                Err(e) => {
                    stop_servo.store(true, Ordering::Relaxed);
                    let _ = servo_thread.join();
                    eprintln!("error: cannot start the worker thread: {e}. Nothing moved.");
                    return ExitCode::from(2);
                }
            }
        }
    };
    requests
        .send(ServoRequest::Arm)
        .expect("empty request ring");

    let mut injections = args.inject.clone();
    if !injections.is_empty() && sim.is_none() {
        tracing::warn!("--inject acts on the simulated UR5e only; ignored for a real robot");
        injections.clear();
    }
    let mut p2 = match Supervisor::new(rings.logger, recording.take(), sim.as_ref()) {
        Ok(p) => p,
        Err(e) => {
            // The servo is armed: stop it the controlled way before giving up.
            tracing::error!("cannot start the tokio runtime: {e}");
            let _ = requests.send(ServoRequest::Stop);
            std::thread::sleep(Duration::from_secs(3));
            stop_source.store(true, Ordering::Relaxed);
            stop_servo.store(true, Ordering::Relaxed);
            let _ = servo_thread.join();
            return ExitCode::from(1);
        }
    };
    if let Some(g) = &gripper {
        p2.drive_gripper(g);
    }
    let progress = if args.quiet {
        Progress::Quiet
    } else if args.json_status {
        Progress::Json
    } else {
        Progress::Line
    };
    let why = p2.run_until_stop(
        &Probe {
            source: &source,
            scripted: &stats,
        },
        args.duration.map(Duration::from_secs_f64),
        injections,
        progress,
    );
    tracing::info!("stopping: {why:?}");
    // Controlled stop: no more chunks, then the servo brakes to a hold within its limits.
    stop_source.store(true, Ordering::Relaxed);
    let worker_outcome = match source {
        Source::Scripted(h) => {
            let _ = h.join();
            None
        }
        Source::Worker(h, w) => Some((h.join().expect("worker thread panicked"), w)),
    };
    let sent = match &worker_outcome {
        Some((_, w)) => w.chunks_sent.load(Ordering::Relaxed),
        None => stats.sent.load(Ordering::Relaxed),
    };
    // A requested stop: braking to a hold is neither starvation nor a fault.
    if requests.send(ServoRequest::Stop).is_err() {
        tracing::warn!("request ring full: the servo brakes when its queue runs dry instead");
    }
    p2.wait_for_hold();
    stop_servo.store(true, Ordering::Relaxed);
    let outcome = servo_thread.join().expect("servo thread panicked");
    p2.drain_rest();
    let sum = &p2.sum;
    print_summary(&outcome.servo, &outcome.timing, &outcome.setup, sum, sent);
    let mut worker_failed = false;
    let mut pace = KeepUp::Kept;
    if let Some((w, ws)) = &worker_outcome {
        let ms = |q: f64| w.latency_us.value_at_quantile(q) as f64 / 1e3;
        println!(
            "  worker           {} observations, {} inferences, {} invalid chunks, {} errors; chunk latency p50 {:.0} ms, p99 {:.0} ms, max {:.0} ms",
            ws.observations.load(Ordering::Relaxed),
            ws.inferences.load(Ordering::Relaxed),
            ws.chunks_invalid.load(Ordering::Relaxed),
            ws.errors.load(Ordering::Relaxed),
            ms(0.5),
            ms(0.99),
            w.latency_us.max() as f64 / 1e3
        );
        if let Some(e) = &w.error {
            println!("  worker stopped   {e}");
            worker_failed = true;
        }
        println!("  compute          {}", KernelSet::active().describe());
        let counts = KeepUpCounts {
            inferences: ws.inferences.load(Ordering::Relaxed),
            accepted: outcome.servo.counters().chunks_accepted,
            stale: ws.chunks_stale.load(Ordering::Relaxed),
            refused: ws
                .chunks_invalid
                .load(Ordering::Relaxed)
                .saturating_sub(ws.chunks_stale.load(Ordering::Relaxed)),
            starvations: outcome.servo.counters().starvations,
            first_inference_ms,
            max_chunk_age_ms: config.servo.max_chunk_age_s * 1e3,
        };
        println!("  policy           {}", counts.report());
        pace = counts.verdict();
    }
    if let Some(r) = p2.recording.take() {
        println!("  recording        {}", r.finish());
    }
    match &gripper {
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
    if let Some(sim) = sim.as_ref() {
        for line in sim.with_state(|s| s.log.clone()) {
            println!("  controller log   {line}");
        }
    }
    let faulted = !(sum.faults.is_empty() && outcome.error.is_none() && !worker_failed);
    ExitCode::from(keep_up::exit_code(faulted, pace))
}

/// A material index as its name.
fn material_name(i: u64) -> &'static str {
    dlo_config::Material::NAMES
        .get(i as usize)
        .copied()
        .unwrap_or("(none yet)")
}

/// Start-up checks on the dashboard: reachable, in remote control, running, no safety stop.
fn check_robot_ready(host: std::net::IpAddr, ports: Ports) -> Result<(), String> {
    let addr = std::net::SocketAddr::new(host, ports.dashboard);
    let mut d = DashboardClient::connect(addr, Duration::from_secs(2))
        .map_err(|e| format!("cannot reach the robot: {e}"))?;
    if !d.is_in_remote_control().map_err(|e| e.to_string())? {
        return Err(
            "the robot is not in remote control: switch it to Remote Control on the teach pendant"
                .into(),
        );
    }
    let safety = d.safety_status().map_err(|e| e.to_string())?;
    if safety != "NORMAL" {
        return Err(format!(
            "the robot reports safety status {safety}: clear it on the pendant or with `unlock protective stop` after 5 s"
        ));
    }
    let mode = d.robot_mode().map_err(|e| e.to_string())?;
    if mode != "RUNNING" {
        return Err(format!(
            "the robot is in mode {mode}, not RUNNING: power it on and release the brakes"
        ));
    }
    Ok(())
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
        sum.peak_v, sum.peak_a, sum.peak_j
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
