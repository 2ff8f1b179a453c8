//! One episode of the scripted expert through the servo: the DLO world placed on the simulated
//! UR5e, the expert's plan turned into action chunks (inverse kinematics of each planned TCP
//! pose, the gripper closed or open), the chunks checked, spliced and limited by the servo as a
//! policy's are, all in lock-step ([`crate::lockstep`]) faster than real time.

use std::time::{Duration, Instant};

use dlo_config::{Config, Material, Task};
use rt_core::chunk::{ACTION_DIM, Chunk};
use rt_core::kinematics::Ur5eKinematics;
use rt_core::servo::ServoOutput;
use rt_core::telemetry::{ServoEvent, ServoState};
use rt_core::{JOINTS, Joints};

use crate::dlo::success::Verdict;
use crate::dlo::world::STEP;
use crate::dlo::{Expert, ExpertSettings, WorldEvent};
use crate::lockstep::Lockstep;

/// Actions per chunk.
pub const CHUNK_ACTIONS: usize = 16;
/// Controller steps between two actions of a chunk (Δ = 32 ms).
pub const STEPS_PER_ACTION: usize = 16;
/// Controller steps between two chunks (every 100 ms).
pub const STEPS_PER_CHUNK: usize = 50;
/// The default lead of the expert's chunks over its clock, s.
pub const LEAD_TIME: f64 = 0.1;

/// What episode to run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeSpec {
    /// The task.
    pub task: Task,
    /// The DLO on the board.
    pub material: Material,
    /// The material the expert's settings are for (the held one, or another for the
    /// cross-material table).
    pub tuned_for: Material,
    /// The seed of the start's draw.
    pub seed: u64,
    /// Simulated time after which the episode is given up, s.
    pub time_limit: f64,
    /// How far ahead of the expert's own clock its chunks run, s: the servo's lag behind a
    /// chunk (the commit horizon, the splice, `servoj`'s lookahead) made up for, so that the arm
    /// is where the expert means it to be when it is.
    pub lead_time: f64,
    /// Keep what a recording needs ([`EpisodeOutcome::record`]).
    pub record: bool,
    /// Vary the DLO's parameters by up to this share, drawn from the seed
    /// ([`crate::dlo::DloParams::varied`]; 0: the material's nominal values).
    pub vary: f64,
}

/// What a recording of an episode needs: every tick's telemetry, the servo's events, the DLO's
/// shape at 10 Hz and the world at the end (its board and what it noticed).
#[derive(Debug, Clone)]
pub struct EpisodeRecord {
    /// The servo's telemetry, every tick.
    pub telemetry: Vec<rt_core::telemetry::TickTelemetry>,
    /// The servo's events.
    pub events: Vec<ServoEvent>,
    /// (robot time, the DLO's nodes) every 50 periods.
    pub dlo: Vec<(f64, Vec<crate::dlo::Vec3>)>,
    /// The world at the end.
    pub world: crate::dlo::World,
    /// Robot time at which the world's clock started, s.
    pub world_t0: f64,
}

impl EpisodeRecord {
    /// The record of the episode `ls` has run, with the DLO's shapes sampled on the way.
    pub fn of(ls: &Lockstep, dlo: Vec<(f64, Vec<crate::dlo::Vec3>)>) -> Self {
        let world = ls.controller.world.as_ref().expect("a placed world");
        EpisodeRecord {
            telemetry: ls.telemetry().to_vec(),
            events: ls.events().to_vec(),
            dlo,
            world_t0: ls.controller.t - world.time(),
            world: world.clone(),
        }
    }
}

/// How an episode ended.
#[derive(Debug, Clone)]
pub struct EpisodeOutcome {
    /// The verdict on the laid DLO (None: it never settled after release within the limit).
    pub verdict: Option<Verdict>,
    /// The expert finished its script (released and lifted clear).
    pub finished: bool,
    /// Simulated time, s.
    pub sim_time: f64,
    /// Wall time of the episode (without the world's start), s.
    pub wall_time: Duration,
    /// Chunks sent to the servo.
    pub chunks_sent: u64,
    /// Chunks the servo refused.
    pub chunks_refused: u64,
    /// Why the servo faulted, if it did.
    pub fault: Option<String>,
    /// The DLO was pulled longer than it is at some point.
    pub over_tension: bool,
    /// Planned poses the inverse kinematics could not reach.
    pub unreachable: u64,
    /// Where the expert was when the episode ended.
    pub phase: crate::dlo::ExpertPhase,
    /// Largest distance between the TCP the expert commanded and where the arm had it, while
    /// laying, m (the servo's lag and splicing).
    pub max_tcp_lag: f64,
    /// What a recording needs, when the spec asked for it.
    pub record: Option<Box<EpisodeRecord>>,
}

impl EpisodeOutcome {
    /// Laid into the groove (the success test after release).
    pub fn success(&self) -> bool {
        self.verdict.as_ref().is_some_and(|v| v.success) && self.fault.is_none()
    }
}

/// Runs one episode with the servo of `config`.
pub fn run_episode(config: &Config, spec: &EpisodeSpec) -> Result<EpisodeOutcome, String> {
    run_episode_observed(config, spec, 0, &mut |_, _| Ok(()))
}

/// What an observer of an episode is handed every `every` controller periods: the lock-step
/// harness after the period (the controller's measured state and world) and the servo's
/// command of that period. An error from it ends the episode with that error.
pub type Observer<'a> = dyn FnMut(&Lockstep, &ServoOutput) -> Result<(), String> + 'a;

/// As [`run_episode`], calling `observe` after the first period and every `every` periods
/// after it (`every` 0: never). A dataset writer takes its frames so.
pub fn run_episode_observed(
    config: &Config,
    spec: &EpisodeSpec,
    every: u64,
    observe: &mut Observer,
) -> Result<EpisodeOutcome, String> {
    let tool = config.servo.workspace.tool_offset;
    let params = crate::dlo::DloParams::of(spec.material).varied(spec.vary, spec.seed);
    let (mut ls, start) =
        Lockstep::at_episode_start(config, spec.task, spec.material, params, spec.seed)?;
    ls.keep_telemetry(spec.record);
    let mut dlo = Vec::new();
    let kin = Ur5eKinematics::new(tool);
    let world = ls.controller.world.as_ref().expect("placed");
    let mut expert = Expert::new(
        ExpertSettings::for_material(spec.tuned_for),
        world,
        start.tcp,
    );
    ls.arm();
    let began = Instant::now();
    let mut q_guess: Joints = start.q;
    let (mut seq, mut sent, mut unreachable) = (0u64, 0u64, 0u64);
    let limit = (spec.time_limit / STEP) as u64;
    let lead_steps = (spec.lead_time.max(0.0) / STEP).round() as usize;
    let mut fault = None;
    let mut max_tcp_lag: f64 = 0.0;
    for k in 0..limit {
        // It looks ahead on a copy of the world when its interval has passed, before it plans
        // (the chunk then carries what it chose).
        expert.look_ahead(ls.controller.world.as_ref().expect("placed"));
        if k % STEPS_PER_CHUNK as u64 == 0
            && let Some(status) = ls.latest_status()
            && matches!(status.state, ServoState::Holding | ServoState::Tracking)
        {
            let world = ls.controller.world.as_ref().expect("placed");
            let plan = expert.plan(world, lead_steps, CHUNK_ACTIONS, STEPS_PER_ACTION);
            let mut rows = [[0.0; ACTION_DIM]; CHUNK_ACTIONS];
            let mut ok = true;
            for (row, c) in rows.iter_mut().zip(&plan) {
                // From the last pose; failing that (a poor guess), from the episode's start.
                let q = crate::ik::tool_along(&kin, q_guess, c.tcp, c.tool_z)
                    .or_else(|| crate::ik::tool_along(&kin, start.q, c.tcp, c.tool_z));
                match q {
                    Some(q) => {
                        row[..JOINTS].copy_from_slice(&q);
                        row[JOINTS] = if c.closed { 1.0 } else { 0.0 };
                        q_guess = q;
                    }
                    None => {
                        unreachable += 1;
                        ok = false;
                        break;
                    }
                }
            }
            // The guess for the next chunk starts from this chunk's first pose.
            q_guess = std::array::from_fn(|i| rows[0][i]);
            if ok {
                seq += 1;
                let dt = STEPS_PER_ACTION as f64 * STEP;
                let chunk = Chunk::from_actions(seq, status.t, dt, &rows)
                    .map_err(|e| format!("the expert's chunk: {e}"))?;
                if ls.send_chunk(chunk) {
                    sent += 1;
                }
            }
        }
        {
            // The expert advances with the world it sees, one step per controller period.
            let world = ls.controller.world.as_ref().expect("placed");
            expert.step(world);
        }
        let command = ls.tick();
        if every > 0 && k % every == 0 {
            observe(&ls, &command)?;
        }
        if spec.record && k % STEPS_PER_CHUNK as u64 == 0 {
            let world = ls.controller.world.as_ref().expect("placed");
            dlo.push((ls.controller.t, world.rod().nodes().to_vec()));
        }
        if matches!(expert.phase(), crate::dlo::ExpertPhase::Lay(_)) {
            let world = ls.controller.world.as_ref().expect("placed");
            let held = *world.rod().nodes().last().expect("nodes");
            let want = world.board().to_base(expert.commanded());
            let d = (0..3)
                .map(|i| (held[i] - want[i]).powi(2))
                .sum::<f64>()
                .sqrt();
            max_tcp_lag = max_tcp_lag.max(d);
        }
        if ls.servo().state() == ServoState::Faulted {
            fault = Some(
                ls.servo()
                    .fault()
                    .map_or_else(|| "unknown".to_string(), |f| f.to_string()),
            );
            break;
        }
        let world = ls.controller.world.as_ref().expect("placed");
        if expert.done() && world.verdict().is_some() {
            break;
        }
    }
    let world = ls.controller.world.as_ref().expect("placed");
    let refused = ls
        .events()
        .iter()
        .filter(|e| matches!(e, ServoEvent::ChunkRejected { .. }))
        .count() as u64;
    Ok(EpisodeOutcome {
        verdict: world.verdict().cloned(),
        finished: expert.done(),
        sim_time: ls.controller.t,
        wall_time: began.elapsed(),
        chunks_sent: sent,
        chunks_refused: refused,
        fault,
        over_tension: world
            .events()
            .iter()
            .any(|e| matches!(e, WorldEvent::OverTension { .. })),
        unreachable,
        phase: expert.phase(),
        max_tcp_lag,
        record: spec.record.then(|| Box::new(EpisodeRecord::of(&ls, dlo))),
    })
}
