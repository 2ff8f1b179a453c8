//! A policy's episode in the simulated world, in lock-step: the ML worker (the checkpoint's
//! policy, the estimator unless a material is forced) observes the scene rendered from the
//! world as it is, plans chunks and pushes them to the servo, which runs them on the simulated
//! UR5e one controller period at a time. The simulated clock stands still while the networks
//! run, so a rollout is the policy's behaviour without its inference latency (the real-time
//! runs, `dlo-servo run`, keep that); a chunk is due whenever the worker's own rule says so.
//!
//! The episode ends when the world has judged the DLO (after the policy opened the gripper and
//! the DLO settled), or at the time limit; a servo fault ends it too.

use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::{Arc, Mutex};

use dlo_config::{Config, Material, Task};
use ml_worker::estimator::MaterialEstimator;
use ml_worker::worker::CameraSource;
use rt_core::servo::ServoOutput;
use rt_core::telemetry::{ServoState, ServoStatus};
use sim::dlo::success::Verdict;
use sim::dlo::world::{STEP, World};
use sim::expert_episode::EpisodeRecord;
use sim::lockstep::Lockstep;
use viz::analysis::boundaries::Boundary;

use crate::command_log::CommandLog;
use crate::worker_setup::{self, PolicySource};

/// What a policy's episode came to.
#[derive(Debug, Clone)]
pub struct RolloutOutcome {
    /// The world's verdict (None: never released and settled within the limit).
    pub verdict: Option<Verdict>,
    /// Simulated time, s.
    pub sim_time: f64,
    /// Chunks the worker pushed.
    pub chunks: u64,
    /// Chunks the worker's checks refused (never pushed).
    pub chunks_refused: u64,
    /// Why the servo faulted, if it did.
    pub fault: Option<String>,
    /// The estimator's output at every observation, in order (empty without an estimator).
    pub estimates: Vec<EstimateSample>,
    /// The side estimators' outputs at every frame the worker captured, by name.
    pub side_estimates: Vec<(String, Vec<EstimateSample>)>,
    /// What a recording of the episode needs, when asked for.
    pub record: Option<Box<EpisodeRecord>>,
    /// Every chunk boundary: the commanded TCP velocity's change across it and how the
    /// condition moved (`viz::analysis::boundaries`).
    pub boundaries: Vec<Boundary>,
}

/// The chunk boundaries of the episode in `ls`, from its kept telemetry and events.
fn boundaries_in(ls: &Lockstep, action_dt: f64, tool_offset: [f64; 3]) -> Vec<Boundary> {
    CommandLog::of(ls.telemetry(), ls.events()).boundaries(action_dt, tool_offset)
}

/// An estimator that watches an episode beside the worker and conditions nothing: every frame
/// the worker captures is handed to it too, with the joints the worker observes, so several
/// estimators are scored on the very same rollout.
pub struct SideEstimator {
    /// Its name in the results.
    pub name: String,
    /// The estimator (its window starts empty).
    pub estimator: MaterialEstimator,
}

/// The side estimators while an episode runs: each with the indices of its cameras in the
/// source's frames, and what it said so far.
struct Watching {
    estimators: Vec<(SideEstimator, Vec<usize>, Vec<EstimateSample>)>,
}

/// The worker's camera source, handing every capture to the side estimators as well.
struct TeeCameras {
    inner: Box<dyn CameraSource>,
    watching: Arc<Mutex<Watching>>,
    fingers: Fingers,
}

impl CameraSource for TeeCameras {
    fn cameras(&self) -> &[String] {
        self.inner.cameras()
    }

    fn capture(
        &mut self,
        status: &ServoStatus,
    ) -> Result<Vec<ml_worker::image::RgbImage>, ml_worker::worker::CameraError> {
        let frames = self.inner.capture(status)?;
        let mut joints = status.measured_q.to_vec();
        joints.push(self.fingers.fraction());
        let mut w = self.watching.lock().unwrap_or_else(|e| e.into_inner());
        for (side, cams, samples) in &mut w.estimators {
            let fail = |e: ml_worker::error::ModelError| ml_worker::worker::CameraError {
                camera: format!("(side estimator {})", side.name),
                what: e.to_string(),
            };
            let images = cams
                .iter()
                .map(|&i| side.estimator.prepare(&frames[i]))
                .collect::<Result<Vec<_>, _>>()
                .map_err(fail)?;
            let e = side.estimator.update(&images, &joints).map_err(fail)?;
            let mut probabilities = [0.0f32; rt_core::contract::MATERIALS];
            for (p, v) in probabilities.iter_mut().zip(&e.probabilities) {
                *p = *v;
            }
            samples.push(EstimateSample {
                t: status.robot_t,
                probabilities,
                pooled: e.pooled,
            });
        }
        Ok(frames)
    }
}

/// The estimator's output on one observation of an episode.
#[derive(Debug, Clone, PartialEq)]
pub struct EstimateSample {
    /// Simulated time of the observation, s.
    pub t: f64,
    /// Material probabilities (silicone, thick acrylic, thin acrylic, cotton).
    pub probabilities: [f32; rt_core::contract::MATERIALS],
    /// The estimator's pooled feature.
    pub pooled: Vec<f32>,
}

/// The simulated fingers' position as a fraction of the stroke, copied in before each
/// observation: what `collect` records as the state's gripper and draws in the frames, and what
/// a gripper link measures on the real clock. The servo's command leads it while the fingers
/// move, so observing the command would show the policy a gripper its demonstrations never had.
#[derive(Clone)]
struct Fingers(Arc<AtomicU32>);

impl Fingers {
    fn of(ls: &Lockstep) -> Self {
        let f = Self(Arc::new(AtomicU32::new(0)));
        f.copy_from(ls);
        f
    }

    fn copy_from(&self, ls: &Lockstep) {
        let fraction = (ls.controller.gripper.position / 255.0) as f32;
        self.0.store(fraction.to_bits(), Ordering::Relaxed);
    }

    fn fraction(&self) -> f64 {
        f32::from_bits(self.0.load(Ordering::Relaxed)) as f64
    }
}

/// The renderer the worker observes through: the world and the fingers copied in before each
/// observation.
fn lockstep_cameras(
    tool_offset: [f64; 3],
    world: Arc<Mutex<Option<World>>>,
    fingers: Fingers,
) -> Box<dyn CameraSource> {
    let scene = sim::scene::SceneRenderer::new(tool_offset);
    let names = scene.cameras().to_vec();
    Box::new(ml_worker::rendered::RenderedCameras::new(
        names,
        move |i, status: &ServoStatus| {
            let w = world.lock().unwrap_or_else(|e| e.into_inner());
            let f = scene.render(i, &status.measured_q, fingers.fraction(), w.as_ref());
            ml_worker::image::RgbImage {
                width: f.width,
                height: f.height,
                data: f.rgb,
            }
        },
    ))
}

/// Keeps the worker's newest estimate if it is new.
fn note_estimate(
    estimates: &mut Vec<EstimateSample>,
    worker: &ml_worker::worker::Worker<Box<dyn CameraSource>>,
) {
    if let Some((t, probabilities)) = worker.last_estimate()
        && estimates.last().is_none_or(|e| e.t < t)
    {
        estimates.push(EstimateSample {
            t,
            probabilities,
            pooled: worker.pooled().to_vec(),
        });
    }
}

/// Runs `policy` (with `estimator`, as `config.worker` says) on `task` with `material` from the
/// start drawn from `seed` (its parameters varied by up to `vary`, drawn from the seed: 0, the
/// material's own), calling `observe` every `every` periods.
#[allow(clippy::too_many_arguments)]
pub fn run_policy_episode(
    config: &Config,
    policy: PolicySource,
    estimator: Option<MaterialEstimator>,
    task: Task,
    material: Material,
    seed: u64,
    vary: f64,
    time_limit: f64,
    every: u64,
    observe: &mut sim::expert_episode::Observer,
) -> Result<RolloutOutcome, String> {
    run_policy_episode_watched(
        config,
        policy,
        estimator,
        vec![],
        task,
        material,
        seed,
        vary,
        time_limit,
        every,
        false,
        observe,
    )
}

/// As [`run_policy_episode`], with `side` estimators watching the worker's frames, and what a
/// recording needs kept when `record` is set.
#[allow(clippy::too_many_arguments)]
pub fn run_policy_episode_watched(
    config: &Config,
    policy: PolicySource,
    estimator: Option<MaterialEstimator>,
    side: Vec<SideEstimator>,
    task: Task,
    material: Material,
    seed: u64,
    vary: f64,
    time_limit: f64,
    every: u64,
    record: bool,
    observe: &mut sim::expert_episode::Observer,
) -> Result<RolloutOutcome, String> {
    let tool = config.servo.workspace.tool_offset;
    let params = sim::dlo::DloParams::of(material).varied(vary, seed);
    let (mut ls, start) = Lockstep::at_episode_start(config, task, material, params, seed)?;
    // Kept for the boundary analysis at the end (and for a recording).
    ls.keep_telemetry(true);
    let mut dlo = Vec::new();
    let world = Arc::new(Mutex::new(ls.controller.world.clone()));
    let mut pose = [0.0; 7];
    pose[..6].copy_from_slice(&start.q);
    pose[6] = ls.controller.gripper.position / 255.0;
    let mut config = config.clone();
    config.worker.task = task;
    let fingers = Fingers::of(&ls);
    let mut camera = lockstep_cameras(tool, world.clone(), fingers.clone());
    let watching = Arc::new(Mutex::new(Watching { estimators: vec![] }));
    if !side.is_empty() {
        let have = camera.cameras().to_vec();
        let mut estimators = vec![];
        for mut s in side {
            s.estimator.reset();
            let who = format!("estimator {}", s.name);
            let cams = ml_worker::worker::map_cameras(&s.estimator.meta().cameras, &have, &who)
                .map_err(|e| e.to_string())?;
            estimators.push((s, cams, vec![]));
        }
        watching
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .estimators = estimators;
        camera = Box::new(TeeCameras {
            inner: camera,
            watching: watching.clone(),
            fingers: fingers.clone(),
        });
    }
    let side_estimates = move || -> Vec<(String, Vec<EstimateSample>)> {
        let mut w = watching.lock().unwrap_or_else(|e| e.into_inner());
        w.estimators
            .drain(..)
            .map(|(s, _, samples)| (s.name, samples))
            .collect()
    };
    let mut worker = worker_setup::build_with_camera(policy, estimator, pose, &config, camera)?;
    worker.observe_gripper_from(fingers.0.clone());
    let action_dt = worker.policy().spec().action_dt;
    ls.arm();
    let mut latest: Option<ServoStatus> = None;
    let mut chunks = 0u64;
    let (mut refused, mut retry_at) = (0u64, f64::NEG_INFINITY);
    let mut estimates: Vec<EstimateSample> = Vec::new();
    let limit = (time_limit / STEP) as u64;
    let refresh = |ls: &Lockstep| {
        *world.lock().unwrap_or_else(|e| e.into_inner()) = ls.controller.world.clone();
        fingers.copy_from(ls);
    };
    let finish = |ls: &Lockstep,
                  (chunks, refused): (u64, u64),
                  verdict: Option<Verdict>,
                  fault: Option<String>,
                  estimates: Vec<EstimateSample>,
                  dlo: Vec<(f64, Vec<sim::dlo::Vec3>)>| {
        RolloutOutcome {
            verdict,
            sim_time: ls.controller.t,
            chunks,
            chunks_refused: refused,
            fault,
            estimates,
            side_estimates: side_estimates(),
            record: record.then(|| Box::new(EpisodeRecord::of(ls, dlo))),
            boundaries: boundaries_in(ls, action_dt, tool),
        }
    };
    for k in 0..limit {
        if let Some(s) = ls.latest_status() {
            latest = Some(s);
        }
        if let Some(status) = latest {
            if status.t >= retry_at && worker.chunk_due(&status) {
                refresh(&ls);
                let planned = ml_worker::pool::on_pool(|| worker.plan(&status))
                    .map_err(|e| format!("the policy: {e}"))?;
                if worker.push(planned, &status, ls.worker_rings()) {
                    chunks += 1;
                } else {
                    // A refused chunk (the worker's checks) is tried again one observation
                    // later, as an inference's own time would space the tries on the real
                    // clock; in lock-step, where inference takes no simulated time, the
                    // worker would otherwise replan every period.
                    refused += 1;
                    retry_at = status.t + worker.policy().spec().action_dt;
                }
                ml_worker::pool::on_pool(|| worker.catch_up())
                    .map_err(|e| format!("the estimator: {e}"))?;
                note_estimate(&mut estimates, &worker);
            } else if worker.observation_due(&status) {
                refresh(&ls);
                ml_worker::pool::on_pool(|| worker.observe(&status))
                    .map_err(|e| format!("the worker: {e}"))?;
                note_estimate(&mut estimates, &worker);
            }
        }
        let command: ServoOutput = ls.tick();
        if every > 0 && k % every == 0 {
            observe(&ls, &command)?;
        }
        if record && k % sim::expert_episode::STEPS_PER_CHUNK as u64 == 0 {
            let world = ls.controller.world.as_ref().expect("placed");
            dlo.push((ls.controller.t, world.rod().nodes().to_vec()));
        }
        if ls.servo().state() == ServoState::Faulted {
            let why = ls
                .servo()
                .fault()
                .map_or_else(|| "unknown".to_string(), |f| f.to_string());
            return Ok(finish(
                &ls,
                (chunks, refused),
                None,
                Some(why),
                estimates,
                dlo,
            ));
        }
        if let Some(v) = ls.controller.world.as_ref().and_then(|w| w.verdict()) {
            let v = v.clone();
            return Ok(finish(
                &ls,
                (chunks, refused),
                Some(v),
                None,
                estimates,
                dlo,
            ));
        }
    }
    Ok(finish(&ls, (chunks, refused), None, None, estimates, dlo))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rt_core::chunk::Chunk;
    use rt_core::contract::ACTION_DIM;

    /// A policy's episode holds the DLO varied as asked (`collect --vary` with a policy
    /// source), and the material's own at 0.
    #[test]
    fn a_policy_episode_varies_the_dlo_as_asked() {
        let mut config = crate::load_config(None, None).expect("the built-in profile");
        config.worker.synthetic_size = dlo_config::SyntheticSize::Tiny;
        config.worker.material = Some(Material::Cotton);
        let models = crate::worker_setup::load(&config).expect("the tiny synthetic model");
        let own = sim::dlo::DloParams::of(Material::Cotton);
        for vary in [0.0, 0.2] {
            let mut held = Vec::new();
            run_policy_episode(
                &config,
                models.policy.clone(),
                None,
                Task::C,
                Material::Cotton,
                3,
                vary,
                0.05,
                10,
                &mut |ls, _| {
                    held.push(
                        *ls.controller
                            .world
                            .as_ref()
                            .expect("a world")
                            .rod()
                            .params(),
                    );
                    Ok(())
                },
            )
            .expect("the episode runs");
            assert!(!held.is_empty());
            let want = own.varied(vary, 3);
            assert!(held.iter().all(|p| *p == want), "vary {vary}: {held:?}");
            assert_eq!(want == own, vary == 0.0);
        }
    }

    /// Four chunks along one steady joint motion, their conditions one-hot silicone, silicone,
    /// silicone nudged by 0.1, cotton: three boundaries, classed still, within, switched, with
    /// next to no velocity change (the motion runs on through each splice).
    #[test]
    fn an_episodes_boundaries_come_from_its_telemetry_and_accepted_chunks() {
        let config = crate::load_config(None, None).expect("the built-in profile");
        let home = rt_core::robot::virtual_ur5e::VirtualUr5e::home();
        let mut ls = Lockstep::new(&config, home, None).unwrap();
        ls.keep_telemetry(true);
        ls.arm();
        let (dt, v) = (0.1, 0.05);
        let conditions = [
            [1.0, 0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0, 0.0],
            [0.9, 0.0, 0.0, 0.1],
            [0.0, 0.0, 0.0, 1.0],
        ];
        let mut sent = 0;
        let mut t0 = None;
        for k in 0..2000u64 {
            if k % 200 == 100
                && sent < conditions.len()
                && let Some(status) = ls.latest_status()
            {
                let start = *t0.get_or_insert(status.t);
                let rows: Vec<[f64; ACTION_DIM]> = (0..16)
                    .map(|i| {
                        let t = status.t + (i as f64 + 1.0) * dt;
                        let mut row = [0.0; ACTION_DIM];
                        row[..6].copy_from_slice(&home);
                        row[0] += v * (t - start);
                        row[6] = 1.0;
                        row
                    })
                    .collect();
                let mut chunk = Chunk::from_actions(sent as u64 + 1, status.t, dt, &rows).unwrap();
                chunk.condition.material = conditions[sent].map(|p| p as f32);
                assert!(ls.send_chunk(chunk));
                sent += 1;
            }
            ls.tick();
        }
        assert_eq!(
            ls.servo().counters().chunks_accepted,
            4,
            "{:?}",
            ls.events()
        );
        let b = boundaries_in(&ls, dt, config.servo.workspace.tool_offset);
        let changes: Vec<_> = b.iter().map(|b| b.change).collect();
        assert_eq!(
            changes,
            vec![
                viz::analysis::boundaries::ConditionChange::Still,
                viz::analysis::boundaries::ConditionChange::Within,
                viz::analysis::boundaries::ConditionChange::Switched
            ],
            "{b:?}"
        );
        assert_eq!(
            b.iter()
                .map(|b| (b.seq_before, b.seq_after))
                .collect::<Vec<_>>(),
            vec![(1, 2), (2, 3), (3, 4)]
        );
        // The TCP moves a few millimetres per action step; across the splices it keeps its
        // velocity to a small fraction of that.
        for x in &b {
            assert!(x.jump_mm_per_step < 0.3, "{x:?}");
        }
        assert!((b[1].condition_shift - 0.1).abs() < 1e-6, "{:?}", b[1]);

        // A real-clock trial's supervisor keeps the same log from the logger's rings as they
        // drain: the same telemetry and events through them give the same boundaries.
        let mut rings = rt_core::rings::Rings::new(rt_core::rings::RingSizes {
            chunks: 1,
            telemetry: ls.telemetry().len() + 1,
            events: ls.events().len() + 1,
        });
        for t in ls.telemetry() {
            rings.servo.publish_telemetry(*t);
        }
        for e in ls.events() {
            rings.servo.publish_event(*e);
        }
        let mut sum = crate::supervisor::LogSummary::default();
        sum.command_log = Some(CommandLog::default());
        crate::supervisor::drain(&mut rings.logger, &mut sum, None, None, None);
        let drained = sum.command_log.expect("kept");
        assert_eq!(
            drained.boundaries(dt, config.servo.workspace.tool_offset),
            b
        );
    }
}
