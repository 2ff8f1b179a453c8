//! The non-real-time side of a run (priority P2 in ARCHITECTURE.md): one tokio runtime on the main
//! thread whose timers schedule the run's periodic tasks, RTIC-style: drain the servo's telemetry
//! and event rings into the summary and the recording (every 20 ms), inject due faults into the
//! simulator, print the progress line (every second), and watch the stop conditions (Ctrl-C or
//! SIGTERM, `--duration`, a servo fault, the chunk source giving up). None of it can hold the
//! servo up: the rings drop and count when this side lags.

use std::time::{Duration, Instant};

use ml_worker::worker::WorkerReport;
use ringbuf::HeapCons;
use ringbuf::traits::{Consumer, Observer};
use rt_core::rings::LoggerRings;
use rt_core::telemetry::{ServoEvent, ServoState};
use sim::{SimController, SimFault};
use std::sync::atomic::Ordering;
use tokio::time::MissedTickBehavior;

use crate::command_log::CommandLog;
use crate::gripper_link::GripperLink;
use crate::recording::Recording;
use crate::rollout::EstimateSample;
use crate::signals;

/// How often the rings are drained.
const DRAIN_PERIOD: Duration = crate::priorities::SUPERVISOR_DRAIN;
/// How long a requested stop may take to brake to a hold.
const BRAKE_TIMEOUT: Duration = Duration::from_secs(3);

/// What the logger saw.
#[derive(Debug, Default)]
pub struct LogSummary {
    /// Telemetry samples.
    pub samples: u64,
    /// Samples with the servo streaming targets.
    pub streamed: u64,
    /// Peak commands while streaming.
    pub peaks: rt_core::audit::Peaks,
    /// Fault causes.
    pub faults: Vec<String>,
    /// Chunks the servo refused.
    pub rejected: u64,
    /// State in the newest telemetry sample.
    pub state: ServoState,
    /// Gripper command in the newest streamed sample.
    pub last_gripper: f64,
    /// Robot time of the first armed sample (any state but disarmed) and of the newest, s.
    pub armed_span: Option<(f64, f64)>,
    /// Samples from the first armed one on.
    pub armed_samples: u64,
    /// Samples in which the servo was following a chunk.
    pub tracking_samples: u64,
    /// The commanded track for the chunk-boundary analysis: kept when it is `Some` as the run
    /// starts (a real-clock evaluation trial's).
    pub command_log: Option<CommandLog>,
    /// Tick periods on the robot clock since the last progress line, µs.
    period: Option<hdrhistogram::Histogram<u64>>,
    last_t: Option<f64>,
}

/// What the progress line reads from the chunk source (the worker or the scripted wave).
pub trait SourceProbe {
    /// Chunks pushed so far.
    fn sent(&self) -> u64;
    /// Whether the source's thread has ended (it gave up).
    fn finished(&self) -> bool;
    /// Latency of the newest chunk, ms (None for the scripted wave).
    fn latency_ms(&self) -> Option<f64>;
    /// Most probable material (None for the scripted wave).
    fn material(&self) -> Option<&'static str>;
}

/// How the progress is shown.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Progress {
    /// A tracing line per second.
    Line,
    /// A JSON object per second on stdout.
    Json,
    /// Nothing.
    Quiet,
}

/// Why the run stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StopReason {
    /// The servo faulted.
    Fault,
    /// The chunk source ended on its own (the worker gave up).
    SourceEnded,
    /// Ctrl-C or SIGTERM.
    Signal,
    /// `--duration` elapsed.
    Duration,
    /// The simulated DLO world judged the laid DLO (a supervisor told to stop then).
    Judged,
}

/// The P2 side of one run.
pub struct Supervisor<'a> {
    /// Shared so that a loop on it can borrow the rest of the supervisor mutably.
    runtime: std::sync::Arc<tokio::runtime::Runtime>,
    logger: LoggerRings,
    /// What the logger saw.
    pub sum: LogSummary,
    /// The recording, if any.
    pub recording: Option<Recording>,
    sim: Option<&'a SimController>,
    gripper: Option<&'a GripperLink>,
    world: crate::world_log::WorldLog,
    /// The worker's reports, read on every drain.
    pub reports: ReportTap,
    /// Stop once the simulated world has judged the DLO.
    until_judged: bool,
    /// A dataset's frames, taken from every drained sample (`collect` on the wall clock).
    pub frames: Option<crate::frame_tap::FrameTap>,
    /// How often the rings are drained.
    drain_period: Duration,
}

impl<'a> Supervisor<'a> {
    /// A supervisor reading `logger`, recording to `recording`, injecting into `sim`.
    pub fn new(
        logger: LoggerRings,
        recording: Option<Recording>,
        sim: Option<&'a SimController>,
    ) -> std::io::Result<Self> {
        Ok(Self {
            runtime: std::sync::Arc::new(
                tokio::runtime::Builder::new_current_thread()
                    .enable_time()
                    .build()?,
            ),
            logger,
            sum: LogSummary::default(),
            recording,
            sim,
            gripper: None,
            world: crate::world_log::WorldLog::default(),
            reports: ReportTap::default(),
            until_judged: false,
            frames: None,
            drain_period: DRAIN_PERIOD,
        })
    }

    /// Reads the worker's reports from `ring` on every drain: into the recording, if any, and
    /// the estimator's outputs into [`ReportTap::estimates`] when `keep_estimates` is set.
    pub fn take_reports(&mut self, ring: HeapCons<WorkerReport>, keep_estimates: bool) {
        self.reports.ring = Some(ring);
        self.reports.keep_estimates = keep_estimates;
    }

    /// Ends [`Self::run_until_stop`] once the simulated world has judged the laid DLO (after
    /// the release and settling), as an evaluation's trial ends.
    pub fn stop_when_judged(&mut self) {
        self.until_judged = true;
    }

    /// Takes a dataset's frames with `tap` from every drained sample, draining every
    /// [`crate::frame_tap::COLLECT_DRAIN`] so that the frames' images follow their state
    /// closely.
    pub fn take_frames(&mut self, tap: crate::frame_tap::FrameTap) {
        self.frames = Some(tap);
        self.drain_period = crate::frame_tap::COLLECT_DRAIN;
    }

    /// Hands the servo's gripper command to `gripper` on every drain.
    pub fn drive_gripper(&mut self, gripper: &'a GripperLink) {
        self.gripper = Some(gripper);
    }

    /// Runs the periodic tasks until a stop condition: `deadline` after now, a signal, a servo
    /// fault, or the source ending. `injections` are (seconds after now, fault), in any order.
    pub fn run_until_stop(
        &mut self,
        source: &dyn SourceProbe,
        deadline: Option<Duration>,
        mut injections: Vec<(f64, SimFault)>,
        progress: Progress,
    ) -> StopReason {
        injections.sort_by(|a, b| b.0.total_cmp(&a.0));
        let started = Instant::now();
        let runtime = std::sync::Arc::clone(&self.runtime);
        runtime.block_on(async {
            let mut drain_every = tokio::time::interval(self.drain_period);
            drain_every.set_missed_tick_behavior(MissedTickBehavior::Delay);
            let mut progress_every = tokio::time::interval_at(
                tokio::time::Instant::now() + crate::priorities::PROGRESS,
                crate::priorities::PROGRESS,
            );
            progress_every.set_missed_tick_behavior(MissedTickBehavior::Skip);
            let mut world_every = tokio::time::interval(crate::world_log::DLO_PERIOD);
            world_every.set_missed_tick_behavior(MissedTickBehavior::Skip);
            let world_on = self.recording.is_some() && self.sim.is_some();
            let until = deadline.map(|d| tokio::time::Instant::from_std(started + d));
            let finish = async {
                match until {
                    Some(t) => tokio::time::sleep_until(t).await,
                    None => std::future::pending().await,
                }
            };
            tokio::pin!(finish);
            loop {
                let next_fault = injections.last().map(|(at, _)| {
                    tokio::time::Instant::from_std(started + Duration::from_secs_f64(*at))
                });
                let inject = async {
                    match next_fault {
                        Some(t) => tokio::time::sleep_until(t).await,
                        None => std::future::pending().await,
                    }
                };
                tokio::select! {
                    biased;
                    _ = drain_every.tick() => {
                        self.drain_pending();
                        if !self.sum.faults.is_empty() {
                            return StopReason::Fault;
                        }
                        if self.until_judged && judged(self.sim) {
                            return StopReason::Judged;
                        }
                        if source.finished() {
                            return StopReason::SourceEnded;
                        }
                        if signals::stop_requested() {
                            return StopReason::Signal;
                        }
                    }
                    _ = &mut finish => return StopReason::Duration,
                    _ = inject => {
                        if let Some((_, fault)) = injections.pop() {
                            tracing::warn!("injecting {fault:?} into the simulated UR5e");
                            if let Some(s) = self.sim {
                                s.inject(fault);
                            }
                        }
                    }
                    _ = world_every.tick(), if world_on => {
                        record_world(self.sim, self.recording.as_mut(), &mut self.world);
                    }
                    _ = progress_every.tick(), if progress != Progress::Quiet => {
                        print_progress(&mut self.sum, source, started, progress);
                    }
                }
            }
        })
    }

    /// After a requested stop: drains while the servo brakes, until it holds (and, while a
    /// dataset's frames are taken, until the measured arm has come to rest too), faults, or
    /// [`BRAKE_TIMEOUT`] passes.
    pub fn wait_for_hold(&mut self) {
        let runtime = std::sync::Arc::clone(&self.runtime);
        runtime.block_on(async {
            let mut drain_every = tokio::time::interval(self.drain_period);
            let give_up = tokio::time::sleep(BRAKE_TIMEOUT);
            tokio::pin!(give_up);
            let at_rest = |s: &Self| {
                s.sum.state == ServoState::Holding
                    && s.frames.as_ref().is_none_or(|f| f.arm_still())
            };
            while self.sum.faults.is_empty() && !at_rest(self) {
                tokio::select! {
                    _ = drain_every.tick() => {
                        self.drain_pending();
                    }
                    _ = &mut give_up => break,
                }
            }
        });
    }

    /// A last record of the DLO world (its verdict may have come after the last tick).
    pub fn record_world_rest(&mut self) {
        record_world(self.sim, self.recording.as_mut(), &mut self.world);
    }

    /// Hands the waiting telemetry and worker reports to the summary and the recording (also
    /// the last drain, once the servo thread has ended).
    pub fn drain_pending(&mut self) {
        drain(
            &mut self.logger,
            &mut self.sum,
            self.recording.as_mut(),
            self.gripper,
            self.frames.as_mut(),
        );
        self.reports.drain(self.recording.as_mut());
    }
}

/// The worker's report ring as the supervisor reads it.
#[derive(Default)]
pub struct ReportTap {
    ring: Option<HeapCons<WorkerReport>>,
    keep_estimates: bool,
    /// The estimator's output at every observation the worker reported, in order (kept when
    /// asked for).
    pub estimates: Vec<EstimateSample>,
}

impl ReportTap {
    /// Hands every waiting report to `rec` and keeps the estimator's outputs, if asked.
    fn drain(&mut self, mut rec: Option<&mut Recording>) {
        let Some(ring) = self.ring.as_mut() else {
            return;
        };
        while let Some(r) = ring.try_pop() {
            if self.keep_estimates
                && let WorkerReport::Observation {
                    t,
                    material: Some(p),
                    pooled,
                    ..
                } = &r
            {
                self.estimates.push(EstimateSample {
                    t: *t,
                    probabilities: *p,
                    pooled: pooled.clone(),
                });
            }
            if let Some(rec) = rec.as_deref_mut() {
                rec.worker_report(r);
            }
        }
    }
}

/// Whether the simulated world has judged its DLO.
fn judged(sim: Option<&SimController>) -> bool {
    sim.is_some_and(|s| s.with_state(|st| st.world.as_ref().is_some_and(|w| w.verdict().is_some())))
}

/// Records what is new in the simulator's DLO world (a copy taken under its lock, recorded
/// outside it).
fn record_world(
    sim: Option<&SimController>,
    rec: Option<&mut Recording>,
    log: &mut crate::world_log::WorldLog,
) {
    let (Some(sim), Some(rec)) = (sim, rec) else {
        return;
    };
    let copied = sim
        .handle()
        .with_state(|s| s.world.clone().map(|w| (s.t - w.time(), w)));
    if let Some((t0, world)) = copied {
        log.record(&world, t0, rec);
    }
}

fn print_progress(
    sum: &mut LogSummary,
    source: &dyn SourceProbe,
    started: Instant,
    progress: Progress,
) {
    // Tick-period p99 over the last second, then a new window.
    let p99_us = sum
        .period
        .take()
        .map_or(0.0, |h| h.value_at_quantile(0.99) as f64);
    let (latency_ms, material) = (source.latency_ms(), source.material());
    if progress == Progress::Json {
        println!(
            "{}",
            serde_json::json!({
                "elapsed_s": started.elapsed().as_secs_f64(),
                "state": format!("{:?}", sum.state),
                "period_p99_us": p99_us,
                "chunks_sent": source.sent(),
                "chunk_latency_ms": latency_ms,
                "material": material,
                "faults": sum.faults.len(),
            })
        );
    } else {
        let worker_part = match (latency_ms, material) {
            (Some(l), Some(m)) => format!(", last chunk {l:.0} ms, material {m}"),
            _ => String::new(),
        };
        tracing::info!(
            "t = {:.0} s, {:?}, tick p99 {p99_us:.0} µs, chunks sent {}{worker_part}",
            started.elapsed().as_secs_f64(),
            sum.state,
            source.sent(),
        );
    }
}

/// Moves everything waiting in the rings into the summary, the recording and a dataset's
/// frames.
pub(crate) fn drain(
    logger: &mut LoggerRings,
    sum: &mut LogSummary,
    mut rec: Option<&mut Recording>,
    gripper: Option<&GripperLink>,
    mut frames: Option<&mut crate::frame_tap::FrameTap>,
) {
    if let Some(r) = rec.as_deref_mut() {
        r.set_drops(
            logger.drops.telemetry.load(Ordering::Relaxed),
            logger.drops.events.load(Ordering::Relaxed),
        );
        r.set_ring_fill(
            logger.telemetry.occupied_len(),
            logger.events.occupied_len(),
        );
    }
    while let Some(t) = logger.telemetry.try_pop() {
        if let Some(r) = rec.as_deref_mut() {
            r.tick(&t);
        }
        if let Some(log) = sum.command_log.as_mut() {
            log.tick(&t);
        }
        if let Some(tap) = frames.as_deref_mut() {
            tap.sample(&t, gripper.and_then(GripperLink::position));
        }
        sum.samples += 1;
        sum.state = t.state;
        if let Some(last) = sum.last_t {
            let h = sum
                .period
                .get_or_insert_with(|| hdrhistogram::Histogram::new(3).expect("histogram"));
            let _ = h.record(((t.t - last).max(0.0) * 1e6) as u64);
        }
        sum.last_t = Some(t.t);
        if let Some(span) = sum.armed_span.as_mut() {
            span.1 = t.t;
        } else if t.state != ServoState::Disarmed {
            sum.armed_span = Some((t.t, t.t));
        }
        if sum.armed_span.is_some() {
            sum.armed_samples += 1;
        }
        sum.tracking_samples += (t.state == ServoState::Tracking) as u64;
        if t.streaming {
            if let Some(g) = gripper {
                g.set_command(t.gripper);
            }
            sum.last_gripper = t.gripper;
            sum.streamed += 1;
            sum.peaks.record(&t);
        }
    }
    if let (Some(tap), Some(newest)) = (frames, sum.last_t) {
        tap.flush(newest);
    }
    while let Some(e) = logger.events.try_pop() {
        if let Some(r) = rec.as_deref_mut() {
            r.event(&e);
        }
        if let Some(log) = sum.command_log.as_mut() {
            log.event(&e);
        }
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
