//! A policy's episode in the simulated world, in lock-step: the ML worker (the checkpoint's
//! policy, the estimator unless a material is forced) observes the scene rendered from the
//! world as it is, plans chunks and pushes them to the servo, which runs them on the simulated
//! UR5e one controller period at a time. The simulated clock stands still while the networks
//! run, so a rollout is the policy's behaviour without its inference latency (the real-time
//! runs, `dlo-servo run`, keep that); a chunk is due whenever the worker's own rule says so.
//!
//! The episode ends when the world has judged the DLO (after the policy opened the gripper and
//! the DLO settled), or at the time limit; a servo fault ends it too.

use std::sync::{Arc, Mutex};

use dlo_config::{Config, Material, Task};
use ml_worker::estimator::MaterialEstimator;
use ml_worker::worker::CameraSource;
use rt_core::servo::ServoOutput;
use rt_core::telemetry::{ServoState, ServoStatus};
use sim::dlo::success::Verdict;
use sim::dlo::world::{STEP, World};
use sim::lockstep::Lockstep;

use crate::worker_setup::{self, PolicySource};

/// What a policy's episode came to.
#[derive(Debug, Clone, PartialEq)]
pub struct RolloutOutcome {
    /// The world's verdict (None: never released and settled within the limit).
    pub verdict: Option<Verdict>,
    /// Simulated time, s.
    pub sim_time: f64,
    /// Chunks the worker pushed.
    pub chunks: u64,
    /// Why the servo faulted, if it did.
    pub fault: Option<String>,
}

/// The renderer the worker observes through: the world copied in before each observation.
fn lockstep_cameras(
    tool_offset: [f64; 3],
    world: Arc<Mutex<Option<World>>>,
) -> Box<dyn CameraSource> {
    let scene = sim::scene::SceneRenderer::new(tool_offset);
    let names = scene.cameras().to_vec();
    Box::new(ml_worker::rendered::RenderedCameras::new(
        names,
        move |i, status: &ServoStatus| {
            let w = world.lock().unwrap_or_else(|e| e.into_inner());
            let f = scene.render(i, &status.measured_q, status.gripper, w.as_ref());
            ml_worker::image::RgbImage {
                width: f.width,
                height: f.height,
                data: f.rgb,
            }
        },
    ))
}

/// Runs `policy` (with `estimator`, as `config.worker` says) on `task` with `material` from the
/// start drawn from `seed`, calling `observe` every `every` periods.
#[allow(clippy::too_many_arguments)]
pub fn run_policy_episode(
    config: &Config,
    policy: PolicySource,
    estimator: Option<MaterialEstimator>,
    task: Task,
    material: Material,
    seed: u64,
    time_limit: f64,
    every: u64,
    observe: &mut sim::expert_episode::Observer,
) -> Result<RolloutOutcome, String> {
    let tool = config.servo.workspace.tool_offset;
    let params = sim::dlo::DloParams::of(material);
    let (mut ls, start) = Lockstep::at_episode_start(config, task, material, params, seed)?;
    let world = Arc::new(Mutex::new(ls.controller.world.clone()));
    let mut pose = [0.0; 7];
    pose[..6].copy_from_slice(&start.q);
    pose[6] = ls.controller.gripper.position / 255.0;
    let mut config = config.clone();
    config.worker.task = task;
    let camera = lockstep_cameras(tool, world.clone());
    let mut worker = worker_setup::build_with_camera(policy, estimator, pose, &config, camera)?;
    ls.arm();
    let mut latest: Option<ServoStatus> = None;
    let mut chunks = 0u64;
    let limit = (time_limit / STEP) as u64;
    let refresh = |ls: &Lockstep| {
        *world.lock().unwrap_or_else(|e| e.into_inner()) = ls.controller.world.clone();
    };
    for k in 0..limit {
        if let Some(s) = ls.latest_status() {
            latest = Some(s);
        }
        if let Some(status) = latest {
            if worker.chunk_due(&status) {
                refresh(&ls);
                let planned = ml_worker::pool::on_pool(|| worker.plan(&status))
                    .map_err(|e| format!("the policy: {e}"))?;
                if worker.push(planned, &status, ls.worker_rings()) {
                    chunks += 1;
                }
                ml_worker::pool::on_pool(|| worker.catch_up())
                    .map_err(|e| format!("the estimator: {e}"))?;
            } else if worker.observation_due(&status) {
                refresh(&ls);
                ml_worker::pool::on_pool(|| worker.observe(&status))
                    .map_err(|e| format!("the worker: {e}"))?;
            }
        }
        let command: ServoOutput = ls.tick();
        if every > 0 && k % every == 0 {
            observe(&ls, &command)?;
        }
        if ls.servo().state() == ServoState::Faulted {
            let why = ls
                .servo()
                .fault()
                .map_or_else(|| "unknown".to_string(), |f| f.to_string());
            return Ok(RolloutOutcome {
                verdict: None,
                sim_time: ls.controller.t,
                chunks,
                fault: Some(why),
            });
        }
        if let Some(v) = ls.controller.world.as_ref().and_then(|w| w.verdict()) {
            return Ok(RolloutOutcome {
                verdict: Some(v.clone()),
                sim_time: ls.controller.t,
                chunks,
                fault: None,
            });
        }
    }
    Ok(RolloutOutcome {
        verdict: None,
        sim_time: ls.controller.t,
        chunks,
        fault: None,
    })
}
