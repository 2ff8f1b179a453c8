//! `dlo-servo run`: the servo loop end to end. Today it drives the in-process simulated UR5e
//! with the scripted chunk source; the RTDE backend, the ML worker and the Rerun sink plug into
//! the same rings as they land.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use ringbuf::traits::Consumer;
use rt_core::chunk::ChunkRules;
use rt_core::limiter::Limits;
use rt_core::rings::{LoggerRings, RingSizes, Rings, ServoRequest};
use rt_core::robot::virtual_ur5e::VirtualUr5e;
use rt_core::rt_thread::{self, RtSettings};
use rt_core::servo::{Servo, ServoParams};
use rt_core::telemetry::{ServoEvent, ServoState};

use crate::signals;
use rt_core::scripted::{self, SourceStats};

/// Arguments of `run`.
#[derive(Debug, clap::Args)]
pub struct RunArgs {
    /// Configuration file (default: the built-in simulated UR5e profile).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Address of a real UR5e controller (overrides robot.host).
    #[arg(long)]
    robot_ip: Option<String>,
    /// Stop after this many seconds (default: run until Ctrl-C).
    #[arg(long)]
    duration: Option<f64>,
}

/// What the logger saw.
#[derive(Debug, Default)]
struct LogSummary {
    samples: u64,
    streamed: u64,
    peak_v: f64,
    peak_a: f64,
    peak_j: f64,
    faults: Vec<String>,
    rejected: u64,
    /// State in the newest telemetry sample.
    state: ServoState,
}

fn drain(logger: &mut LoggerRings, sum: &mut LogSummary) {
    while let Some(t) = logger.telemetry.try_pop() {
        sum.samples += 1;
        sum.state = t.state;
        if t.streaming {
            sum.streamed += 1;
            for i in 0..6 {
                sum.peak_v = sum.peak_v.max(t.cmd_v[i].abs());
                sum.peak_a = sum.peak_a.max(t.cmd_a[i].abs());
                sum.peak_j = sum.peak_j.max(t.cmd_j[i].abs());
            }
        }
    }
    while let Some(e) = logger.events.try_pop() {
        match e {
            ServoEvent::StateChanged { t, from, to } => {
                tracing::info!(t, "servo {from:?} → {to:?}")
            }
            ServoEvent::Fault { t, cause } => {
                tracing::error!(t, "servo fault: {cause}");
                sum.faults.push(cause.to_string());
            }
            ServoEvent::ChunkRejected { t, seq, error } => {
                sum.rejected += 1;
                tracing::warn!(t, "chunk {seq} rejected: {error}");
            }
            ServoEvent::ArmRefused { t, reason } => tracing::error!(t, "arm refused: {reason}"),
            ServoEvent::Starved { t } => {
                tracing::warn!(t, "chunk queue ran dry: braking to a hold")
            }
            ServoEvent::MissedCycles { t, count } => {
                tracing::warn!(t, "{count} controller cycle(s) missed")
            }
            ServoEvent::ChunkAccepted { .. } | ServoEvent::ChunkDiscarded { .. } => {}
        }
    }
}

/// Runs the servo; see the module doc.
pub fn run(args: RunArgs) -> ExitCode {
    let config = match crate::load_config(args.config.as_ref(), args.robot_ip.as_deref()) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::from(2);
        }
    };
    if config.robot.kind == dlo_config::RobotKind::Ur5e {
        eprintln!(
            "error: robot.kind = \"ur5e\": this build drives only the simulated UR5e; the RTDE backend for a real controller is not built yet. Nothing moved."
        );
        return ExitCode::from(2);
    }
    signals::install();
    tracing::warn!("policy: scripted wave (the ML worker is not wired into `run` yet)");

    let servo_cfg = &config.servo;
    let rings = Rings::new(RingSizes::with_chunks(servo_cfg.chunk_ring_capacity));
    let params = ServoParams::from_config(servo_cfg);
    let servo = Servo::new(params, rings.servo);
    let robot = VirtualUr5e::new(VirtualUr5e::home(), servo_cfg.period_s, 0.0).follow_wall_clock();
    let mut requests = rings.requests;
    requests
        .send(ServoRequest::Arm)
        .expect("empty request ring");

    let stop_servo = Arc::new(AtomicBool::new(false));
    let stop_source = Arc::new(AtomicBool::new(false));
    let stats = Arc::new(SourceStats::default());
    let servo_thread = match rt_thread::spawn(
        servo,
        robot,
        RtSettings::from_config(&config),
        stop_servo.clone(),
    ) {
        Ok(h) => h,
        Err(e) => {
            eprintln!("error: cannot start the servo thread: {e}");
            return ExitCode::from(2);
        }
    };
    let source = scripted::spawn(
        rings.worker,
        ChunkRules::from_config(servo_cfg),
        Limits::from_config(servo_cfg),
        stop_source.clone(),
        stats.clone(),
    );

    let mut logger = rings.logger;
    let mut sum = LogSummary::default();
    let started = Instant::now();
    let deadline = args.duration.map(Duration::from_secs_f64);
    let mut last_print = Instant::now();
    loop {
        std::thread::sleep(Duration::from_millis(20));
        drain(&mut logger, &mut sum);
        if !sum.faults.is_empty()
            || signals::stop_requested()
            || deadline.is_some_and(|d| started.elapsed() >= d)
        {
            break;
        }
        if last_print.elapsed() >= Duration::from_secs(1) {
            last_print = Instant::now();
            tracing::info!(
                "t = {:.0} s, chunks sent {}, peak |q̇| {:.3} rad/s",
                started.elapsed().as_secs_f64(),
                stats.sent.load(Ordering::Relaxed),
                sum.peak_v
            );
        }
    }
    // Controlled stop: no more chunks; the servo brakes to a hold within its limits.
    stop_source.store(true, Ordering::Relaxed);
    let _ = source.join();
    let brake_until = Instant::now() + Duration::from_secs(3);
    while Instant::now() < brake_until && sum.faults.is_empty() && sum.state != ServoState::Holding
    {
        std::thread::sleep(Duration::from_millis(20));
        drain(&mut logger, &mut sum);
    }
    stop_servo.store(true, Ordering::Relaxed);
    let outcome = servo_thread.join().expect("servo thread panicked");
    drain(&mut logger, &mut sum);
    print_summary(
        &outcome.servo,
        &outcome.timing,
        &outcome.setup,
        &sum,
        &stats,
    );
    if sum.faults.is_empty() && outcome.error.is_none() {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(1)
    }
}

fn print_summary(
    servo: &Servo,
    timing: &rt_thread::TimingStats,
    setup: &rt_thread::RtSetup,
    sum: &LogSummary,
    stats: &SourceStats,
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
        "  ticks            {} ({} streamed), overruns {}, missed periods {}",
        c.ticks, sum.streamed, timing.overruns, timing.missed_periods
    );
    println!(
        "  wake latency     p50 {:.0} µs, p99 {:.0} µs, p99.9 {:.0} µs, max {:.0} µs",
        us(&timing.wake_latency, 0.5),
        us(&timing.wake_latency, 0.99),
        us(&timing.wake_latency, 0.999),
        timing.wake_latency.max() as f64 / 1000.0
    );
    println!(
        "  tick work        p50 {:.1} µs, p99 {:.1} µs",
        us(&timing.work, 0.5),
        us(&timing.work, 0.99)
    );
    println!(
        "  chunks           sent {}, accepted {}, rejected {}, superseded {}, starvations {}",
        stats.sent.load(Ordering::Relaxed),
        c.chunks_accepted,
        c.chunks_rejected,
        c.chunks_superseded,
        c.starvations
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
