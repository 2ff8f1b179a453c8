//! `dlo-servo faults`: the fault-injection suite. Each scenario starts the simulated UR5e on
//! loopback, arms the servo over RTDE with the scripted policy, injects one fault at a seeded
//! random moment, and checks the reaction against what the scenario declares: no limit exceeded
//! at any tick, nothing non-finite sent, the declared safe state reached within the declared
//! time, and every fault logged with its cause.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crate::stack::{ChunkSource, Robot, ServoSetup, ServoStack, SourceEnd};
use ringbuf::traits::Consumer;
use rt_core::chunk::{Chunk, ChunkError};
use rt_core::robot::{BackendError, RobotBackend};
use rt_core::rt_thread::{self, Clocking, RtSettings};
use rt_core::scripted::ScriptedPolicy;
use rt_core::servo::{RobotFeedback, ServoOutput, ServoParams};
use rt_core::telemetry::{FaultCause, ServoEvent, ServoState, TickTelemetry};
use sim::SimFault;
use ur_link::rtde_backend::RtdeBackend;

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

/// The test-only sabotages (hidden flags).
#[derive(Debug, Clone, Copy, Default)]
struct Sabotage {
    limits: bool,
    speed_scale: bool,
}

/// The RTDE backend, optionally hiding the speed scale (the `--sabotage-speed-scale` hook).
struct SpeedScaleHook {
    inner: RtdeBackend,
    hide: bool,
}

impl SpeedScaleHook {
    fn hidden(&self, fb: RobotFeedback) -> RobotFeedback {
        if self.hide {
            RobotFeedback {
                speed_scale: 1.0,
                ..fb
            }
        } else {
            fb
        }
    }
}

impl RobotBackend for SpeedScaleHook {
    fn receive(&mut self) -> Result<RobotFeedback, BackendError> {
        self.inner.receive().map(|fb| self.hidden(fb))
    }
    fn send(&mut self, out: &ServoOutput) -> Result<(), BackendError> {
        self.inner.send(out)
    }
    fn receive_within(&mut self, wait: Duration) -> Result<Option<RobotFeedback>, BackendError> {
        self.inner
            .receive_within(wait)
            .map(|fb| fb.map(|fb| self.hidden(fb)))
    }
    fn max_dead_reckoning(&self) -> u32 {
        self.inner.max_dead_reckoning()
    }
    fn reconnect(&mut self) -> Result<(), BackendError> {
        self.inner.reconnect()
    }
}

/// A chunk the faulty worker sends instead of a good one.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Poison {
    Nan,
    PosInf,
    OutsideBox,
    FarFromPose,
    AllPast,
    OutOfOrder,
    Duplicate,
}

/// What is injected.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Action {
    WorkerStall(Duration),
    WorkerPanic,
    Poison(Poison),
    Burst(usize),
    FlipCondition,
    Sim(SimFault),
    FreezeHost,
    CpuHog(Duration),
    LoggerStall(Duration),
    ConfigVelocity,
    ConfigUnknownKey,
    ConfigMissingCheckpoint,
}

/// The declared reaction.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Expect {
    /// Tracking goes on; no fault.
    Tracking,
    /// The chunk is rejected with this error; tracking goes on.
    Rejected(&'static str),
    /// The servo faults with this cause within the time (s).
    Fault(&'static str, f64),
    /// The servo faults with this cause and the robot side stops by itself, within the time.
    FaultAndRobotStops(&'static str, f64),
    /// The robot side stops by itself within the time (the host is gone).
    RobotStops(f64),
    /// Refused before any motion.
    Refused,
    /// The motion slows to this share of its speed within the time (s), without a fault and
    /// without the robot falling behind the command.
    SlowsDown(f64, f64),
}

struct Scenario {
    name: &'static str,
    injected: &'static str,
    action: Action,
    expect: Expect,
}

fn scenarios() -> Vec<Scenario> {
    use Action::*;
    use Expect::*;
    let s = |name, injected, action, expect| Scenario {
        name,
        injected,
        action,
        expect,
    };
    vec![
        s(
            "worker-stall-0.5s",
            "worker stalls 0.5 s",
            WorkerStall(Duration::from_millis(500)),
            Tracking,
        ),
        s(
            "worker-stall-3s",
            "worker stalls 3 s",
            WorkerStall(Duration::from_secs(3)),
            Fault("Starvation", 2.5),
        ),
        s(
            "worker-panic",
            "panic inside the worker thread",
            WorkerPanic,
            Fault("Starvation", 2.5),
        ),
        s(
            "chunk-nan",
            "chunk with NaN",
            Poison(self::Poison::Nan),
            Rejected("NonFinite"),
        ),
        s(
            "chunk-inf",
            "chunk with +inf",
            Poison(self::Poison::PosInf),
            Rejected("NonFinite"),
        ),
        s(
            "chunk-outside-box",
            "chunk outside the position box",
            Poison(self::Poison::OutsideBox),
            Rejected("OutsidePositionBox"),
        ),
        s(
            "chunk-far",
            "chunk starting 1 rad away",
            Poison(self::Poison::FarFromPose),
            Rejected("FarFromPose"),
        ),
        s(
            "chunk-all-past",
            "all actions in the past",
            Poison(self::Poison::AllPast),
            Rejected("AllActionsPast"),
        ),
        s(
            "chunk-out-of-order",
            "out-of-order sequence number",
            Poison(self::Poison::OutOfOrder),
            Rejected("StaleSequence"),
        ),
        s(
            "chunk-duplicate",
            "duplicated sequence number",
            Poison(self::Poison::Duplicate),
            Rejected("StaleSequence"),
        ),
        s(
            "chunk-burst",
            "burst of 12 chunks overflows the ring",
            Burst(12),
            Tracking,
        ),
        s(
            "condition-flip",
            "estimator probabilities flip every chunk",
            FlipCondition,
            Tracking,
        ),
        s(
            "link-delay-10ms",
            "output packages delayed 10 ms",
            Sim(SimFault::DelayOutputs(Duration::from_millis(10))),
            Tracking,
        ),
        s(
            "link-delay-50ms",
            "output packages delayed 50 ms (the deadline watchdog keeps the robot fed)",
            Sim(SimFault::DelayOutputs(Duration::from_millis(50))),
            Tracking,
        ),
        s(
            "link-lost-burst",
            "burst of 5 lost output packages",
            Sim(SimFault::DropOutputs(5)),
            Tracking,
        ),
        s(
            "link-dropped",
            "connection dropped",
            Sim(SimFault::DropConnections),
            FaultAndRobotStops("ConnectionLost", 0.6),
        ),
        s(
            "link-slow",
            "slow network (3 ms per write)",
            Sim(SimFault::SlowNetwork(Duration::from_millis(3))),
            Tracking,
        ),
        s(
            "host-frozen",
            "host process frozen",
            FreezeHost,
            RobotStops(0.2),
        ),
        s(
            "robot-protective-stop",
            "protective stop",
            Sim(SimFault::ProtectiveStop),
            Fault("ProtectiveStop", 0.1),
        ),
        s(
            "robot-emergency-stop",
            "emergency stop",
            Sim(SimFault::EmergencyStop(true)),
            Fault("EmergencyStop", 0.1),
        ),
        s(
            "robot-program-stopped",
            "program stopped from the dashboard",
            Sim(SimFault::StopProgram),
            Fault("ProgramNotRunning", 0.1),
        ),
        s(
            "robot-speed-slider",
            "speed slider lowered to 30 % on the pendant",
            Sim(SimFault::SpeedSlider(0.3)),
            SlowsDown(0.3, 0.1),
        ),
        s(
            "host-cpu-hog",
            "CPU hog on the servo core for 1 s",
            CpuHog(Duration::from_secs(1)),
            Tracking,
        ),
        s(
            "host-logger-stall",
            "logging sink stalled 2 s (ring holds 1 s)",
            LoggerStall(Duration::from_secs(2)),
            Tracking,
        ),
        s(
            "config-limits",
            "velocity limit above the UR5e's",
            ConfigVelocity,
            Refused,
        ),
        s(
            "config-unknown-key",
            "unknown configuration key",
            ConfigUnknownKey,
            Refused,
        ),
        s(
            "config-missing-checkpoint",
            "policy checkpoint that does not exist",
            ConfigMissingCheckpoint,
            Refused,
        ),
    ]
}

/// What one scenario measured.
#[derive(Debug, Clone, Default)]
struct Outcome {
    observed: String,
    time_to_safe_s: Option<f64>,
    peak_v: f64,
    peak_a: f64,
    peak_j: f64,
    box_margin: f64,
    violations: Vec<String>,
    failures: Vec<String>,
}

/// Deterministic uniform numbers from the seed (SplitMix64).
fn uniform(seed: u64, k: u64) -> f64 {
    let mut z = seed.wrapping_add(0x9E37_79B9_7F4A_7C15u64.wrapping_mul(k + 1));
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    (z ^ (z >> 31)) as f64 / u64::MAX as f64
}

/// Audits the recorded stream against the configured limits (not the sabotaged ones).
fn check_limits(params: &ServoParams, samples: &[TickTelemetry], out: &mut Outcome) {
    let audit = rt_core::audit::Audit::of(&params.limits, samples);
    out.peak_v = audit.peak_v;
    out.peak_a = audit.peak_a;
    out.peak_j = audit.peak_j;
    out.box_margin = audit.box_margin;
    out.violations = audit.violations;
    out.violations.truncate(5);
}

fn cause_name(c: &FaultCause) -> String {
    format!("{c:?}")
        .split([' ', '{'])
        .next()
        .unwrap_or("")
        .to_string()
}

fn error_name(e: &ChunkError) -> String {
    format!("{e:?}")
        .split([' ', '{'])
        .next()
        .unwrap_or("")
        .to_string()
}

/// Shared control of the scripted worker.
#[derive(Debug, Default)]
struct WorkerControl {
    stall_until: Option<Instant>,
    panic: bool,
    poison: Option<Poison>,
    burst: usize,
    flip: bool,
}

fn poisoned(mut c: Chunk, p: Poison, last_seq: u64) -> Chunk {
    match p {
        Poison::Nan => c.actions[5][2] = f64::NAN,
        Poison::PosInf => c.actions[9][0] = f64::INFINITY,
        Poison::OutsideBox => c.actions[8][2] = 3.5,
        Poison::FarFromPose => (0..c.len).for_each(|k| c.actions[k][0] += 1.0),
        Poison::AllPast => {
            // Recent enough to pass the age check, but every action already due.
            c.t_obs -= 0.45;
            c.dt = 0.02;
        }
        Poison::OutOfOrder => c.seq = last_seq.saturating_sub(3),
        Poison::Duplicate => c.seq = last_seq,
    }
    c
}

fn run_scenario(
    idx: usize,
    sc: &Scenario,
    seed: u64,
    record: Option<&PathBuf>,
    sabotage: Sabotage,
) -> Outcome {
    let mut out = Outcome::default();
    let mut config = dlo_config::Config::builtin(dlo_config::Profile::Sim);
    match sc.action {
        Action::ConfigVelocity | Action::ConfigUnknownKey => {
            let text = if sc.action == Action::ConfigVelocity {
                dlo_config::SIM_PROFILE.replacen("velocity = [3.1415,", "velocity = [4.0,", 1)
            } else {
                dlo_config::SIM_PROFILE.replacen(
                    "[servo.limits]\n",
                    "[servo.limits]\nvelocty = 1.0\n",
                    1,
                )
            };
            match dlo_config::Config::from_toml_str(&text, "scenario.toml") {
                Err(e) => {
                    out.observed = format!(
                        "refused: {}",
                        e.to_string().lines().last().unwrap_or("").trim()
                    );
                    out.time_to_safe_s = Some(0.0);
                }
                Ok(_) => out.failures.push("the configuration was accepted".into()),
            }
            return out;
        }
        Action::ConfigMissingCheckpoint => {
            // The same loading step `run` takes before it connects to the robot.
            let missing = std::env::temp_dir().join(format!(
                "dlo-servo-faults-{}/no-such-checkpoint/policy_last.ckpt",
                std::process::id()
            ));
            config.worker.checkpoint = missing.display().to_string();
            match crate::worker_setup::load(&config) {
                Err(e) if e.contains(&config.worker.checkpoint) => {
                    out.observed = format!("refused: {e}");
                    out.time_to_safe_s = Some(0.0);
                }
                Err(e) => out
                    .failures
                    .push(format!("refused without naming the file: {e}")),
                Ok(_) => out
                    .failures
                    .push("a checkpoint that does not exist was accepted".into()),
            }
            return out;
        }
        _ => {}
    }
    config.robot.port_offset = 2000 + 10 * idx as u16;
    let mut params = ServoParams::from_config(&config.servo);
    if sabotage.limits {
        // Test-only: a limiter that thinks it has 10× the jerk it may use (the suite must see it).
        for a in params.limits.axes.iter_mut() {
            a.j_max *= 10.0;
        }
    }
    let true_params = ServoParams::from_config(&config.servo);
    let robot = match Robot::start(&config) {
        Ok(r) => r,
        Err(e) => {
            out.failures.push(e);
            return out;
        }
    };
    let backend = match robot.connect_rtde() {
        Ok(b) => SpeedScaleHook {
            inner: b,
            hide: sabotage.speed_scale,
        },
        Err(e) => {
            out.failures.push(e);
            return out;
        }
    };
    let mut setup = ServoSetup::from_config(&config);
    setup.params = params;
    // A 1 s telemetry ring, so that the logger-stall scenario overflows it within its window.
    setup.rings.telemetry = 500;
    setup.rt.lock_memory = false;
    let mut stack = match ServoStack::start(backend, setup) {
        Ok(s) => s,
        Err(e) => {
            out.failures.push(e);
            return out;
        }
    };
    stack.arm();
    let sim = robot
        .sim()
        .expect("the fault suite runs on the simulated UR5e");

    // The scripted worker, with its faults.
    let control = Arc::new(Mutex::new(WorkerControl::default()));
    let started = stack.start_source(|mut rings, stop| {
        let control = control.clone();
        let thread = std::thread::Builder::new()
            .name("faulty-worker".into())
            .spawn(move || {
                let mut policy = ScriptedPolicy::new();
                let mut latest = None;
                let mut flip = false;
                while !stop.load(Ordering::Relaxed) {
                    std::thread::sleep(ScriptedPolicy::EVERY);
                    if let Some(s) = rings.latest_status() {
                        latest = Some(s);
                    }
                    let mut ctl = control.lock().unwrap();
                    if ctl.panic {
                        panic!("injected panic in the worker thread");
                    }
                    if ctl.stall_until.is_some_and(|u| Instant::now() < u) {
                        continue;
                    }
                    let Some(status) = latest else { continue };
                    let n = std::mem::take(&mut ctl.burst).max(1);
                    for _ in 0..n {
                        let Some(mut c) = policy.next_chunk(&status) else {
                            continue;
                        };
                        if ctl.flip {
                            flip = !flip;
                            c.condition.material = if flip {
                                [1.0, 0.0, 0.0, 0.0]
                            } else {
                                [0.0, 0.0, 0.0, 1.0]
                            };
                        }
                        if let Some(p) = ctl.poison.take() {
                            c = poisoned(c, p, policy.last_seq() - 1);
                        }
                        // A faulty worker pushes straight into the ring: the servo's own checks act.
                        let _ = rings.chunks.send(c);
                    }
                }
            })?;
        Ok(ChunkSource::Custom(thread))
    });
    if let Err(e) = started {
        out.failures.push(e);
        return out;
    }
    // The logger.
    let telemetry = Arc::new(Mutex::new(Vec::<TickTelemetry>::new()));
    let events = Arc::new(Mutex::new(Vec::<ServoEvent>::new()));
    let logger_stall = Arc::new(Mutex::new(None::<Instant>));
    let stop_logger = Arc::new(AtomicBool::new(false));
    let logger = {
        let (telemetry, events, stall, stop) = (
            telemetry.clone(),
            events.clone(),
            logger_stall.clone(),
            stop_logger.clone(),
        );
        let mut l = stack
            .take_logger()
            .expect("the logger's rings are taken once");
        std::thread::spawn(move || {
            loop {
                let stalled = stall.lock().unwrap().is_some_and(|u| Instant::now() < u);
                if !stalled {
                    while let Some(t) = l.telemetry.try_pop() {
                        telemetry.lock().unwrap().push(t);
                    }
                    while let Some(e) = l.events.try_pop() {
                        events.lock().unwrap().push(e);
                    }
                }
                if stop.load(Ordering::Relaxed) && !stalled {
                    break;
                }
                std::thread::sleep(Duration::from_millis(5));
            }
            l.drops.telemetry.load(Ordering::Relaxed)
        })
    };
    let state = || telemetry.lock().unwrap().last().map(|t| (t.state, t.t));
    let wait = |what: &dyn Fn() -> bool, timeout: Duration| {
        let until = Instant::now() + timeout;
        while Instant::now() < until {
            if what() {
                return true;
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        false
    };
    if !wait(
        &|| matches!(state(), Some((ServoState::Tracking, _))),
        Duration::from_secs(3),
    ) {
        out.failures.push("never started tracking".into());
    }
    std::thread::sleep(Duration::from_secs_f64(0.5 + uniform(seed, idx as u64)));
    let t_inject = state().map(|s| s.1).unwrap_or(0.0);
    let injected_at = Instant::now();
    let mut host_frozen = false;
    let mut hog: Option<std::thread::JoinHandle<()>> = None;
    match sc.action {
        Action::WorkerStall(d) => control.lock().unwrap().stall_until = Some(Instant::now() + d),
        Action::WorkerPanic => control.lock().unwrap().panic = true,
        Action::Poison(p) => control.lock().unwrap().poison = Some(p),
        Action::Burst(n) => control.lock().unwrap().burst = n,
        Action::FlipCondition => control.lock().unwrap().flip = true,
        Action::Sim(f) => sim.inject(f),
        Action::FreezeHost => {
            // Everything on the host stops at once: the servo sends nothing more, not even a stop.
            stack.halt_servo_thread();
            host_frozen = true;
        }
        Action::CpuHog(d) => {
            let cpu = config.rt.cpu;
            hog = Some(std::thread::spawn(move || {
                let s = RtSettings {
                    period_ns: 0,
                    fifo_priority: 0,
                    cpu,
                    lock_memory: false,
                    hold_dma_latency: false,
                    clocking: Clocking::Deadline,
                };
                let _ = rt_thread::prepare_current_thread(&s);
                let until = Instant::now() + d;
                let mut x = 1u64;
                while Instant::now() < until {
                    x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
                }
            }));
        }
        Action::LoggerStall(d) => *logger_stall.lock().unwrap() = Some(Instant::now() + d),
        Action::ConfigVelocity | Action::ConfigUnknownKey | Action::ConfigMissingCheckpoint => {
            unreachable!("handled above")
        }
    }
    // Observe: the robot side stopping is watched on the simulator directly.
    let observe = match sc.expect {
        Expect::Fault(_, w) | Expect::FaultAndRobotStops(_, w) | Expect::RobotStops(w) => w + 1.0,
        _ => 2.5,
    };
    let mut robot_stopped_after = None;
    while injected_at.elapsed().as_secs_f64() < observe {
        if robot_stopped_after.is_none()
            && sim.with_state(|s| !s.program_running() && s.qd.iter().all(|v| *v == 0.0))
        {
            robot_stopped_after = Some(injected_at.elapsed().as_secs_f64());
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    if let Some(h) = hog {
        let _ = h.join();
    }
    let worker_panic = match stack.stop_source() {
        Some(SourceEnd::Custom(Err(p))) => Some(p),
        _ => None,
    };
    let run = stack.finish();
    stop_logger.store(true, Ordering::Relaxed);
    *logger_stall.lock().unwrap() = None;
    let dropped = logger.join().unwrap_or(0);
    let telemetry = std::mem::take(&mut *telemetry.lock().unwrap());
    let events = std::mem::take(&mut *events.lock().unwrap());

    check_limits(&true_params, &telemetry, &mut out);
    let faults: Vec<(f64, FaultCause)> = events.iter().filter_map(ServoEvent::fault).collect();
    let rejected: Vec<ChunkError> = events.iter().filter_map(ServoEvent::rejection).collect();
    let final_state = run.servo.state();
    let mut observed = Vec::new();
    if let Some(p) = &worker_panic {
        observed.push(format!("worker panicked ({p})"));
    }
    for (t, c) in &faults {
        observed.push(format!(
            "fault {} after {:.3} s",
            cause_name(c),
            t - t_inject
        ));
    }
    if let Some(e) = rejected.first() {
        observed.push(format!("rejected {}", error_name(e)));
    }
    if host_frozen
        || matches!(
            sc.expect,
            Expect::FaultAndRobotStops(..) | Expect::RobotStops(_)
        )
    {
        match robot_stopped_after {
            Some(s) => observed.push(format!("robot stopped itself after {s:.3} s")),
            None => observed.push("robot did not stop".into()),
        }
    }
    if dropped > 0 {
        observed.push(format!("{dropped} telemetry samples dropped"));
    }
    if run.timing.watchdog_ticks > 0 {
        observed.push(format!(
            "{} deadline-watchdog ticks",
            run.timing.watchdog_ticks
        ));
    }
    observed.push(format!("final {final_state:?}"));
    // What the controller itself said about it (protective stops name their reason).
    for line in sim.with_state(|s| s.log.clone()) {
        if line.starts_with("protective stop") {
            observed.push(format!("controller: {line}"));
        }
    }
    out.observed = observed.join("; ");

    let fault_within = |name: &str, within: f64| {
        faults
            .iter()
            .find(|(_, c)| cause_name(c) == name)
            .map(|(t, _)| t - t_inject)
            .filter(|dt| *dt <= within)
    };
    match sc.expect {
        Expect::Tracking => {
            if !faults.is_empty() {
                out.failures.push("faulted".into());
            }
            if final_state != ServoState::Tracking {
                out.failures
                    .push(format!("ended {final_state:?}, not tracking"));
            }
        }
        Expect::Rejected(name) => {
            if !rejected.iter().any(|e| error_name(e) == name) {
                out.failures.push(format!("no {name} rejection"));
            }
            if !faults.is_empty() || final_state != ServoState::Tracking {
                out.failures
                    .push(format!("did not keep tracking ({final_state:?})"));
            }
            out.time_to_safe_s = Some(0.0);
        }
        Expect::Fault(name, within) => match fault_within(name, within) {
            Some(dt) => out.time_to_safe_s = Some(dt),
            None => out
                .failures
                .push(format!("no {name} fault within {within} s")),
        },
        Expect::FaultAndRobotStops(name, within) => {
            match fault_within(name, within) {
                Some(dt) => out.time_to_safe_s = Some(dt.max(robot_stopped_after.unwrap_or(0.0))),
                None => out
                    .failures
                    .push(format!("no {name} fault within {within} s")),
            }
            if !robot_stopped_after.is_some_and(|s| s <= within) {
                out.failures
                    .push(format!("robot did not stop within {within} s"));
            }
        }
        Expect::RobotStops(within) => match robot_stopped_after {
            Some(s) if s <= within => out.time_to_safe_s = Some(s),
            _ => out
                .failures
                .push(format!("robot did not stop within {within} s")),
        },
        Expect::Refused => unreachable!("configuration scenarios return early"),
        Expect::SlowsDown(scale, within) => {
            if !faults.is_empty() || final_state != ServoState::Tracking {
                out.failures
                    .push(format!("did not keep tracking ({final_state:?})"));
            }
            let slowed = slow_down(&telemetry, t_inject, scale, within);
            match slowed.taken_after {
                Some(dt) => out.time_to_safe_s = Some(dt),
                None => out.failures.push(format!(
                    "the servo did not take the {:.0} % speed scale within {within} s",
                    scale * 100.0
                )),
            }
            observed.clear();
            observed.push(format!(
                "reference clock ran at {:.1} % of robot time; robot behind the command by ≤ {:.2} mrad (≤ {:.2} before)",
                slowed.rate * 100.0,
                slowed.lag_after * 1e3,
                slowed.lag_before * 1e3
            ));
            out.observed = observed.join("; ");
            if (slowed.rate - scale).abs() > 0.02 {
                out.failures.push(format!(
                    "reference clock at {:.1} %, not {:.0} %",
                    slowed.rate * 100.0,
                    scale * 100.0
                ));
            }
            // Unscaled, servoj's lag grows by 1/scale: the tracking error builds up.
            if slowed.lag_after > 1.5 * slowed.lag_before + 1e-3 {
                out.failures.push(format!(
                    "the robot fell behind the command: {:.2} mrad after, {:.2} before",
                    slowed.lag_after * 1e3,
                    slowed.lag_before * 1e3
                ));
            }
        }
    }
    if matches!(sc.action, Action::LoggerStall(_)) && dropped == 0 {
        out.failures
            .push("the stalled logger dropped nothing (was it stalled?)".into());
    }
    if let Some(dir) = record
        && let Err(e) = write_recording(dir, sc.name, &config, &telemetry, &events)
    {
        out.failures.push(format!("recording not written: {e}"));
    }
    drop(robot);
    out
}

/// What a lowered speed slider did to the stream.
#[derive(Debug, Clone, Copy)]
struct SlowDown {
    /// When the servo's speed scale first reached the slider's, s after the injection.
    taken_after: Option<f64>,
    /// Trajectory time per robot time once it had.
    rate: f64,
    /// Largest |commanded − measured| over any joint in the second before the injection, rad.
    lag_before: f64,
    /// The same from the injection on.
    lag_after: f64,
}

fn slow_down(telemetry: &[TickTelemetry], t_inject: f64, scale: f64, within: f64) -> SlowDown {
    let lag = |t: &TickTelemetry| {
        (0..rt_core::contract::JOINTS)
            .map(|i| (t.cmd_q[i] - t.measured_q[i]).abs())
            .fold(0.0, f64::max)
    };
    let streamed = || telemetry.iter().filter(|t| t.streaming);
    let lag_before = streamed()
        .filter(|t| t.t > t_inject - 1.0 && t.t <= t_inject)
        .map(lag)
        .fold(0.0, f64::max);
    let lag_after = streamed()
        .filter(|t| t.t > t_inject)
        .map(lag)
        .fold(0.0, f64::max);
    let taken = telemetry
        .iter()
        .find(|t| t.t > t_inject && t.speed_scale <= scale + 1e-9);
    let taken_after = taken.map(|t| t.t - t_inject).filter(|dt| *dt <= within);
    let rate = match (taken, telemetry.last()) {
        (Some(a), Some(b)) if b.t > a.t => (b.t_traj - a.t_traj) / (b.t - a.t),
        _ => 1.0,
    };
    SlowDown {
        taken_after,
        rate,
        lag_before,
        lag_after,
    }
}

/// Writes one scenario's telemetry and events, in time order, as a Rerun recording
/// (`DIR/NAME.rrd`, readable by `dlo-servo inspect`).
fn write_recording(
    dir: &Path,
    name: &str,
    config: &dlo_config::Config,
    telemetry: &[TickTelemetry],
    events: &[ServoEvent],
) -> Result<PathBuf, viz::VizError> {
    let path = dir.join(format!("{name}.rrd"));
    let rec = viz::sink::open("dlo-servo-faults", &viz::SinkTarget::Record(path.clone()))?;
    let mut log = viz::RolloutLogger::new(rec, &viz::RunInfo::from_config(config, None))?;
    let mut pending = events.iter().peekable();
    for t in telemetry {
        while let Some(e) = pending.next_if(|e| e.t() <= t.t) {
            log.event(e)?;
        }
        log.tick(t)?;
    }
    for e in pending {
        log.event(e)?;
    }
    log.finish()?;
    Ok(path)
}

fn expected_text(e: &Expect) -> String {
    match e {
        Expect::Tracking => "keeps tracking, no fault".into(),
        Expect::Rejected(n) => format!("chunk rejected ({n}), keeps tracking"),
        Expect::Fault(n, w) => format!("fault {n} within {w} s"),
        Expect::FaultAndRobotStops(n, w) => format!("fault {n}, robot stops itself, within {w} s"),
        Expect::RobotStops(w) => format!("robot stops itself within {w} s"),
        Expect::Refused => "refused before any motion".into(),
        Expect::SlowsDown(s, w) => format!(
            "slows to {:.0} % within {w} s, robot keeps up, no fault",
            s * 100.0
        ),
    }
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
    let passed = |o: &Outcome| o.failures.is_empty() && o.violations.is_empty();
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
                    "peak_qd": round(o.peak_v, 4),
                    "peak_qdd": round(o.peak_a, 4),
                    "peak_jerk": round(o.peak_j, 3),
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
                o.peak_v,
                o.peak_a,
                o.peak_j,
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
