//! One fault scenario, end to end: the simulated UR5e and the servo brought up over RTDE
//! through [`crate::stack`], the faulty worker and the logger started, the fault injected at a
//! seeded random moment, the reaction watched on the servo and on the controller, then judged.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use rt_core::robot::{BackendError, RobotBackend};
use rt_core::servo::{RobotFeedback, ServoOutput, ServoParams};
use rt_core::telemetry::{ServoEvent, TickTelemetry};
use sim::SimController;
use ur_link::rtde_backend::RtdeBackend;

use super::collector::Collector;
use super::faulty_worker::{self, WorkerControl};
use super::judge::{Outcome, Seen, judge};
use super::scenarios::{Action, Expect, Scenario};
use crate::stack::{ChunkSource, Robot, ServoSetup, ServoStack, SourceEnd};

/// The test-only sabotages (hidden flags), which the suite must catch.
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct Sabotage {
    /// The limiter believes it has ten times the jerk it may use.
    pub(super) limits: bool,
    /// The servo never sees the controller's speed scale.
    pub(super) speed_scale: bool,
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

/// Deterministic uniform numbers from the seed (SplitMix64).
fn uniform(seed: u64, k: u64) -> f64 {
    let mut z = seed.wrapping_add(0x9E37_79B9_7F4A_7C15u64.wrapping_mul(k + 1));
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    (z ^ (z >> 31)) as f64 / u64::MAX as f64
}

/// Runs scenario number `idx` (its ports are offset by it, so scenarios never share a port).
pub(super) fn run_scenario(
    idx: usize,
    sc: &Scenario,
    seed: u64,
    record: Option<&PathBuf>,
    sabotage: Sabotage,
) -> Outcome {
    if let Some(out) = refusal(sc) {
        return out;
    }
    let mut out = Outcome::default();
    let mut config = dlo_config::Config::builtin(dlo_config::Profile::Sim);
    config.robot.port_offset = 2000 + 10 * idx as u16;
    let true_params = ServoParams::from_config(&config.servo);
    let mut params = true_params;
    if sabotage.limits {
        // Test-only: a limiter that thinks it has 10× the jerk it may use (the suite must see it).
        for a in params.limits.axes.iter_mut() {
            a.j_max *= 10.0;
        }
    }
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
    let control = Arc::new(Mutex::new(WorkerControl::default()));
    let started = stack.start_source(|rings, stop| {
        faulty_worker::spawn(rings, stop, control.clone()).map(ChunkSource::Custom)
    });
    if let Err(e) = started {
        out.failures.push(e);
        return out;
    }
    let collector = Collector::start(
        stack
            .take_logger()
            .expect("the logger's rings are taken once"),
    );
    if !collector.wait_for_tracking(Duration::from_secs(3)) {
        out.failures.push("never started tracking".into());
    }
    std::thread::sleep(Duration::from_secs_f64(0.5 + uniform(seed, idx as u64)));
    let t_inject = collector.latest().map(|s| s.1).unwrap_or(0.0);
    let injected_at = Instant::now();
    let hog = inject(sc.action, &control, sim, &stack, &collector, config.rt.cpu);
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
    let seen = Seen {
        collected: collector.finish(),
        t_inject,
        robot_stopped_after,
        worker_panic,
        host_frozen: sc.action == Action::FreezeHost,
        final_state: run.servo.state(),
        watchdog_ticks: run.timing.watchdog_ticks,
        controller_log: sim.with_state(|s| s.log.clone()),
    };
    judge(sc, &true_params, &seen, &mut out);
    if let Some(dir) = record
        && let Err(e) = write_recording(
            dir,
            sc.name,
            &config,
            &seen.collected.telemetry,
            &seen.collected.events,
        )
    {
        out.failures.push(format!("recording not written: {e}"));
    }
    out
}

/// The configuration scenarios: refused before anything starts (None for the others).
fn refusal(sc: &Scenario) -> Option<Outcome> {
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
        }
        _ => return None,
    }
    Some(out)
}

/// Injects `action`; returns the CPU hog's thread when it started one.
fn inject(
    action: Action,
    control: &Mutex<WorkerControl>,
    sim: &SimController,
    stack: &ServoStack<SpeedScaleHook>,
    collector: &Collector,
    servo_cpu: Option<usize>,
) -> Option<JoinHandle<()>> {
    match action {
        Action::WorkerStall(d) => control.lock().unwrap().stall_until = Some(Instant::now() + d),
        Action::WorkerPanic => control.lock().unwrap().panic = true,
        Action::Poison(p) => control.lock().unwrap().poison = Some(p),
        Action::Burst(n) => control.lock().unwrap().burst = n,
        Action::FlipCondition => control.lock().unwrap().flip = true,
        Action::Sim(f) => sim.inject(f),
        // Everything on the host stops at once: the servo sends nothing more, not even a stop.
        Action::FreezeHost => stack.halt_servo_thread(),
        Action::CpuHog(d) => {
            return Some(std::thread::spawn(move || {
                if let Some(cpu) = servo_cpu {
                    let _ = rt_core::rt_thread::pin_current_thread(&[cpu]);
                }
                let until = Instant::now() + d;
                let mut x = 1u64;
                while Instant::now() < until {
                    x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
                }
            }));
        }
        Action::LoggerStall(d) => collector.stall_for(d),
        Action::ConfigVelocity | Action::ConfigUnknownKey | Action::ConfigMissingCheckpoint => {
            unreachable!("configuration scenarios are refusals, run before anything starts")
        }
    }
    None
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
