//! The worker loop: observe, estimate the material, and denoise a new chunk whenever the servo's
//! queued horizon runs low, on its own thread, never making the servo wait.
//!
//! One cycle of the loop, driven by the newest [`ServoStatus`] from the state ring:
//! 1. **chunk due?** The servo is armed and either holds (no chunk) or its queued horizon is
//!    below `replan_horizon_s` (raised to cover the worker's own measured latency). Then: take a
//!    fresh observation, inpaint the actions the servo will execute while this inference runs
//!    (its committed prefix, sampled at the new chunk's due times), denoise, stamp the chunk with
//!    the observation's robot time, its condition and its latency, validate it against the
//!    newest status and push it. The estimator's step on that fresh observation runs after the
//!    push (the chunk is conditioned on the estimate of the step before), so it adds nothing to
//!    the chunk's latency. A chunk the servo has not yet acknowledged is not followed by another.
//! 2. **observation due?** Every action spacing Δ (the policy's observation rate): capture one
//!    frame per camera, encode it for the policy (features kept for the next inference, so an
//!    inference encodes nothing it has seen) and update the estimator (one encoder pass per
//!    camera), so the material is re-estimated at every step.
//! 3. otherwise sleep 1 ms.
//!
//! The loop is single-threaded on purpose: on the 2-core target one core belongs to the servo,
//! so observations that fall due while an inference runs are taken after it. The older of the
//! two observation steps is then older than Δ; the chunk's timing stays right because every
//! action is due relative to the newest observation's robot time.

use std::collections::VecDeque;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use candle_core::Tensor;
use dlo_config::StatePart;
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand_distr::{Distribution, StandardNormal};
use ringbuf::HeapProd;
use ringbuf::traits::Producer;
use rt_core::chunk::{self, Chunk, ChunkRules, Condition, WorkerLatency};
use rt_core::contract::{ACTION_DIM, JOINTS, Limits, MATERIALS, TASKS};
use rt_core::rings::WorkerRings;
use rt_core::telemetry::{ServoState, ServoStatus};

use crate::error::{ModelError, Result};
use crate::estimator::MaterialEstimator;
use crate::image::RgbImage;
use crate::policy::{CameraInput, DiffusionPolicy, Inpaint, ObsStep};

/// Where the worker's frames come from (simulated renderer, V4L2 capture, recorded files).
pub trait CameraSource: Send {
    /// Camera names, in the order [`CameraSource::capture`] returns frames.
    fn cameras(&self) -> &[String];

    /// The newest frame of every camera. `status` is the robot state at capture time (a
    /// simulated camera renders it; a real one ignores it).
    fn capture(&mut self, status: &ServoStatus) -> std::result::Result<Vec<RgbImage>, CameraError>;

    /// A second reader of the same frames, for another consumer than the worker (a dataset
    /// taken during the run), where the source can give one: live cameras, whose capture
    /// threads leave frames that any number of readers may take. None (the default) for a
    /// source that makes each frame on demand, as a renderer does.
    fn share(&self) -> Option<Box<dyn CameraSource>> {
        None
    }

    /// The frame of every camera taken nearest `t_ns` (CLOCK_MONOTONIC), with how far from it
    /// each was taken (frame time − `t_ns`, ns), where the source keeps a history of stamped
    /// frames (live cameras): a dataset then pairs a state with the pictures of its moment, not
    /// with those of whenever it got to them. The default, for a source that makes each frame
    /// on demand from `status` (a renderer), is [`CameraSource::capture`] and no offsets.
    fn capture_near(
        &mut self,
        status: &ServoStatus,
        t_ns: u64,
    ) -> std::result::Result<(Vec<RgbImage>, Option<Vec<i64>>), CameraError> {
        let _ = t_ns;
        Ok((self.capture(status)?, None))
    }
}

/// A source chosen at run time (the simulated scene or real cameras).
impl CameraSource for Box<dyn CameraSource> {
    fn cameras(&self) -> &[String] {
        (**self).cameras()
    }

    fn capture(&mut self, status: &ServoStatus) -> std::result::Result<Vec<RgbImage>, CameraError> {
        (**self).capture(status)
    }

    fn share(&self) -> Option<Box<dyn CameraSource>> {
        (**self).share()
    }

    fn capture_near(
        &mut self,
        status: &ServoStatus,
        t_ns: u64,
    ) -> std::result::Result<(Vec<RgbImage>, Option<Vec<i64>>), CameraError> {
        (**self).capture_near(status, t_ns)
    }
}

/// A camera failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("camera {camera}: {what}")]
pub struct CameraError {
    /// Camera name.
    pub camera: String,
    /// What went wrong and what to do.
    pub what: String,
}

/// How the worker runs.
#[derive(Debug, Clone, PartialEq)]
pub struct WorkerSettings {
    /// Task index (0 = crank groove C, 1 = vertical S, 2 = horizontal S).
    pub task: usize,
    /// Oracle mode: this material index (one-hot) instead of the estimator's probabilities.
    pub forced_material: Option<usize>,
    /// Start a new chunk when the queued horizon falls below this, s (raised to the measured
    /// latency plus the commit horizon when inference is slower).
    pub replan_horizon_s: f64,
    /// Inpaint the committed prefix while denoising (real-time chunking).
    pub inpaint: bool,
    /// The paper's synchronous execution: run this many actions of each chunk (from the first
    /// after the newest observation), then infer the next from fresh observations once the
    /// queue has run out, without inpainting. None: real-time chunking, as above.
    pub execute_actions: Option<usize>,
    /// Seed of the sampling noise.
    pub seed: u64,
    /// Chunk validation rules (the servo's).
    pub rules: ChunkRules,
    /// Limits (the servo's), for validation before pushing.
    pub limits: Limits,
    /// Plan with this inference latency, s, instead of the measured one: `Some(0.0)` in a
    /// lock-step harness, where inference takes no simulated time. The measured (wall-clock)
    /// latency decides when a chunk is due and how much of the committed prefix is inpainted;
    /// in lock-step it would make a trial depend on the machine's speed and load, so that the
    /// same seed gave different rollouts.
    pub fixed_latency_s: Option<f64>,
}

/// Counters, readable while the worker runs.
#[derive(Debug, Default)]
pub struct WorkerStats {
    /// Chunks pushed.
    pub chunks_sent: AtomicU64,
    /// Chunks that failed validation (never pushed).
    pub chunks_invalid: AtomicU64,
    /// Of those, chunks whose observation was older than `servo.max_chunk_age_s` when the
    /// inference finished: the worker did not keep up.
    pub chunks_stale: AtomicU64,
    /// Chunks refused by a full ring.
    pub ring_full: AtomicU64,
    /// Observations taken.
    pub observations: AtomicU64,
    /// Inferences run.
    pub inferences: AtomicU64,
    /// Failed observations or inferences.
    pub errors: AtomicU64,
    /// Last chunk's latency from observation to push, µs.
    pub last_latency_us: AtomicU64,
    /// Most probable material of the last estimate (index), or `u64::MAX` before the first.
    pub material: AtomicU64,
    /// Reports dropped because the logger lagged.
    pub reports_dropped: AtomicU64,
}

/// One observation step as kept in the history.
#[derive(Debug, Clone)]
struct Observation {
    t: f64,
    joints: Vec<f64>,
    material: [f32; MATERIALS],
    features: Vec<Tensor>,
}

/// A chunk ready to push, with what went into it.
#[derive(Debug, Clone)]
pub struct Planned {
    /// The chunk (not yet validated).
    pub chunk: Chunk,
    /// Horizon rows held by inpainting.
    pub inpainted: usize,
    /// The servo's queued horizon when planning started, s.
    pub queue_horizon_s: f64,
}

/// One observation's frames as captured and as the policy sees them, with the joints, at
/// robot time `t`.
struct Captured {
    frames: Vec<RgbImage>,
    views: Vec<Option<RgbImage>>,
    joints: Vec<f64>,
    t: f64,
}

/// What the worker reports to the logger.
#[derive(Debug, Clone)]
pub enum WorkerReport {
    /// An observation step, after its estimate.
    Observation {
        /// Robot time, s.
        t: f64,
        /// Frames by camera name.
        frames: Vec<(String, RgbImage)>,
        /// The estimator's material probabilities (None without an estimator). In oracle mode
        /// this is still the estimate, not the forced label, so it can be scored against it.
        material: Option<[f32; MATERIALS]>,
        /// The estimator's pooled feature.
        pooled: Vec<f32>,
    },
    /// A chunk pushed to the servo.
    Chunk {
        /// The chunk (boxed: it is a fixed-capacity 2 KB value).
        chunk: Box<Chunk>,
        /// Robot time of the push, s.
        t_push: f64,
        /// Leading actions held to the committed prefix.
        inpainted: usize,
        /// Queued horizon when it was started, s.
        queue_horizon_s: f64,
    },
}

/// The worker's state.
pub struct Worker<C: CameraSource> {
    policy: DiffusionPolicy,
    estimator: Option<MaterialEstimator>,
    camera: C,
    settings: WorkerSettings,
    /// For each policy camera, its index in the source's frames; the same for the estimator.
    policy_cams: Vec<usize>,
    estimator_cams: Vec<usize>,
    history: VecDeque<Observation>,
    rng: StdRng,
    seq: u64,
    /// Sequence number sent but not yet acknowledged by the servo, and when it was sent (robot time).
    awaiting: Option<(u64, f64)>,
    /// Running latency estimate (follows rises at once, falls slowly), s.
    latency_s: f64,
    material: [f32; MATERIALS],
    pooled: Vec<f32>,
    /// The estimator's newest probabilities and the robot time of their observation (also in
    /// oracle mode, where they do not condition the policy).
    estimated: Option<(f64, [f32; MATERIALS])>,
    estimate_s: f64,
    /// An observation whose estimator step was deferred by planning.
    deferred: Option<Captured>,
    /// Where reports for the logger go (dropped and counted when it lags).
    reports: Option<HeapProd<WorkerReport>>,
    /// The gripper's measured position (f32 bits, fraction of stroke; NaN: none yet).
    gripper: Option<Arc<AtomicU32>>,
    stats: Arc<WorkerStats>,
}

/// The index in `have` (a camera source's names) of each camera in `wanted` (what `who`, a
/// network, observes), or an error naming the first one the source lacks and the fix.
pub fn map_cameras(wanted: &[String], have: &[String], who: &str) -> Result<Vec<usize>> {
    wanted
        .iter()
        .map(|w| {
            have.iter().position(|h| h == w).ok_or_else(|| ModelError::Input {
                name: format!("camera {w}"),
                what: format!(
                    "the {who} needs it, the camera source has {:?}: configure a camera named {w}",
                    have
                ),
            })
        })
        .collect()
}

impl<C: CameraSource> Worker<C> {
    /// A worker over `policy` and (unless in oracle mode) `estimator`, reading `camera`.
    pub fn new(
        policy: DiffusionPolicy,
        estimator: Option<MaterialEstimator>,
        camera: C,
        settings: WorkerSettings,
    ) -> Result<Self> {
        let have: Vec<String> = camera.cameras().to_vec();
        let wanted: Vec<String> = policy
            .spec()
            .cameras()
            .iter()
            .map(|s| s.to_string())
            .collect();
        let policy_cams = map_cameras(&wanted, &have, "policy")?;
        let estimator_cams = match &estimator {
            Some(e) => map_cameras(&e.meta().cameras, &have, "estimator")?,
            None => vec![],
        };
        if settings.task >= TASKS {
            return Err(ModelError::Input {
                name: "task".into(),
                what: format!("index {} is not one of the {TASKS} tasks", settings.task),
            });
        }
        let material = match (settings.forced_material, &estimator) {
            (Some(m), _) if m < MATERIALS => {
                let mut v = [0.0; MATERIALS];
                v[m] = 1.0;
                v
            }
            (Some(m), _) => {
                return Err(ModelError::Input {
                    name: "material".into(),
                    what: format!("index {m} is not one of the {MATERIALS} materials"),
                });
            }
            (None, Some(_)) => [1.0 / MATERIALS as f32; MATERIALS],
            // A policy without a material input (Task-only, Specialist) needs no estimate; the
            // uniform vector only fills the chunk's record of the condition.
            (None, None) if !policy.spec().uses(StatePart::Material) => {
                [1.0 / MATERIALS as f32; MATERIALS]
            }
            (None, None) => {
                return Err(ModelError::Input {
                    name: "estimator".into(),
                    what: "no estimator and no forced material: load one or force a label".into(),
                });
            }
        };
        if policy.spec().action_dim != ACTION_DIM {
            return Err(ModelError::Input {
                name: "policy".into(),
                what: format!(
                    "it predicts {} values per action, the servo takes {ACTION_DIM} (6 joints + gripper)",
                    policy.spec().action_dim
                ),
            });
        }
        Ok(Self {
            latency_s: settings.fixed_latency_s.unwrap_or(0.0),
            rng: StdRng::seed_from_u64(settings.seed),
            policy,
            estimator,
            camera,
            settings,
            policy_cams,
            estimator_cams,
            history: VecDeque::new(),
            seq: 0,
            awaiting: None,
            material,
            pooled: vec![],
            estimated: None,
            estimate_s: 0.0,
            deferred: None,
            reports: None,
            gripper: None,
            stats: Arc::new(WorkerStats {
                material: AtomicU64::new(u64::MAX),
                ..WorkerStats::default()
            }),
        })
    }

    /// The shared counters.
    pub fn stats(&self) -> Arc<WorkerStats> {
        self.stats.clone()
    }

    /// The policy.
    pub fn policy(&self) -> &DiffusionPolicy {
        &self.policy
    }

    /// Current material probabilities (the estimator's, or the forced one-hot).
    pub fn material(&self) -> [f32; MATERIALS] {
        self.material
    }

    /// The estimator's last pooled feature (empty before the first estimate or in oracle mode).
    pub fn pooled(&self) -> &[f32] {
        &self.pooled
    }

    /// The estimator's newest probabilities with the robot time of the observation they came
    /// from (None before the first estimate or without an estimator). Unlike
    /// [`Worker::material`] this is the estimate also in oracle mode.
    pub fn last_estimate(&self) -> Option<(f64, [f32; MATERIALS])> {
        self.estimated
    }

    /// Running latency estimate from observation to a chunk ready to push, s.
    pub fn latency_s(&self) -> f64 {
        self.latency_s
    }

    /// Plans from now on with a fixed inference latency instead of the measured one (see
    /// [`WorkerSettings::fixed_latency_s`]).
    pub fn plan_with_fixed_latency(&mut self, latency_s: f64) {
        self.settings.fixed_latency_s = Some(latency_s);
        self.latency_s = latency_s;
    }

    /// The threshold on the queued horizon below which a new chunk is started, s: the
    /// configured one, raised to twice the running latency plus the commit horizon, so that an
    /// inference twice as slow as usual (this VM's p99 is ≈ 1.8 × its median) still lands before
    /// the queue runs dry (BENCHMARKS.md: in 40 s runs of the paper-size model, 1.5 × starved 18
    /// times, 2 × 4 times).
    pub fn replan_threshold(&self) -> f64 {
        self.settings
            .replan_horizon_s
            .max(2.0 * self.latency_s + self.settings.rules.commit_horizon)
    }

    /// Whether `status` calls for a new chunk.
    pub fn chunk_due(&mut self, status: &ServoStatus) -> bool {
        if !matches!(
            status.state,
            ServoState::Holding | ServoState::Tracking | ServoState::Stopping
        ) {
            self.awaiting = None;
            return false;
        }
        if let Some((seq, sent_at)) = self.awaiting {
            // Wait for the servo to take the last chunk, but not forever: a rejected chunk is
            // never acknowledged.
            if status.last_seq < seq && status.t - sent_at < 0.1 {
                return false;
            }
            self.awaiting = None;
        }
        if self.settings.execute_actions.is_some() {
            // Synchronous: the next chunk only once the queued actions are about to run out
            // (within one period), as the paper's loop infers after executing its 8.
            return status.state != ServoState::Tracking
                || status.queue_horizon_s < self.settings.rules.period * 1.5;
        }
        status.state != ServoState::Tracking || status.queue_horizon_s < self.replan_threshold()
    }

    /// Whether an observation is due at `status` (one per action spacing).
    pub fn observation_due(&self, status: &ServoStatus) -> bool {
        let dt = self.policy.spec().action_dt;
        self.history
            .back()
            .is_none_or(|o| status.t - o.t >= dt - self.settings.rules.period / 2.0)
    }

    /// Takes one observation: frames, policy features, material estimate.
    pub fn observe(&mut self, status: &ServoStatus) -> Result<()> {
        self.catch_up()?;
        self.observe_frames(status, true)
    }

    /// Runs the estimator on the observation [`Worker::plan`] took, if it has not yet: planning
    /// defers it so that the chunk goes out first.
    pub fn catch_up(&mut self) -> Result<()> {
        match self.deferred.take() {
            Some(c) => self.estimate(&c),
            None => Ok(()),
        }
    }

    fn observe_frames(&mut self, status: &ServoStatus, estimate_now: bool) -> Result<()> {
        let frames = self.camera.capture(status).map_err(|e| ModelError::Input {
            name: format!("camera {}", e.camera),
            what: e.what,
        })?;
        if frames.len() != self.camera.cameras().len() {
            return Err(ModelError::Input {
                name: "camera source".into(),
                what: format!(
                    "{} frames for {} cameras",
                    frames.len(),
                    self.camera.cameras().len()
                ),
            });
        }
        let mut joints: Vec<f64> = status.measured_q.to_vec();
        // The gripper as measured when a gripper link reports it, else the servo's command.
        let measured = self
            .gripper
            .as_ref()
            .map(|g| f32::from_bits(g.load(Ordering::Relaxed)) as f64)
            .filter(|g| g.is_finite());
        joints.push(measured.unwrap_or(status.gripper));
        let spec = self.policy.spec();
        // Each frame resized and cropped once, as the policy sees it: encoded from here and,
        // when recording, reported as it is (a camera the policy does not use, or one whose
        // view fails, is reported raw; a policy camera's failure is the error below).
        let views: Vec<Option<RgbImage>> = frames
            .iter()
            .map(|f| f.view(spec.image_size, spec.crop_hw).ok())
            .collect();
        // The cameras' encoder passes side by side on rayon's pool.
        let features = {
            use rayon::prelude::*;
            let policy = &self.policy;
            self.policy_cams
                .par_iter()
                .enumerate()
                .map(|(i, &src)| {
                    let img = match &views[src] {
                        Some(v) => v.normalised_tensor(&spec.image_norm[i])?,
                        None => frames[src].to_tensor(
                            spec.image_size,
                            spec.crop_hw,
                            &spec.image_norm[i],
                        )?,
                    };
                    policy.encode(i, &img)
                })
                .collect::<Result<Vec<Tensor>>>()?
        };
        self.history.push_back(Observation {
            t: status.t,
            joints: joints.clone(),
            material: self.material,
            features,
        });
        while self.history.len() > self.policy.spec().n_obs_steps {
            self.history.pop_front();
        }
        self.stats.observations.fetch_add(1, Ordering::Relaxed);
        // Reports go on the robot clock (the recording's timeline); the history keeps the
        // trajectory clock the chunks are timed on.
        let captured = Captured {
            frames,
            views,
            joints,
            t: status.robot_t,
        };
        if estimate_now {
            self.estimate(&captured)
        } else {
            self.deferred = Some(captured);
            Ok(())
        }
    }

    /// The joints (6 + gripper) of the newest observation, if any.
    pub fn newest_observed_joints(&self) -> Option<&[f64]> {
        self.history.back().map(|o| o.joints.as_slice())
    }

    /// Observes the gripper's measured position from `source` from now on (f32 bits of a
    /// fraction of stroke, written by the gripper link; NaN or absent: the servo's command).
    pub fn observe_gripper_from(&mut self, source: Arc<AtomicU32>) {
        self.gripper = Some(source);
    }

    /// Sends reports for the logger into `ring` from now on (never waiting: a full ring drops
    /// the report and counts it in [`WorkerStats::reports_dropped`]).
    pub fn report_to(&mut self, ring: HeapProd<WorkerReport>) {
        self.reports = Some(ring);
    }

    fn report(&mut self, r: WorkerReport) {
        if let Some(ring) = &mut self.reports
            && ring.try_push(r).is_err()
        {
            self.stats.reports_dropped.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// One estimator step on an observation (all cameras of the source); reports it.
    fn estimate(&mut self, captured: &Captured) -> Result<()> {
        let (frames, joints, t) = (&captured.frames, &captured.joints, captured.t);
        let mut estimated = None;
        if let Some(est) = &mut self.estimator {
            let t0 = Instant::now();
            let images: Vec<Tensor> = self
                .estimator_cams
                .iter()
                .map(|&src| est.prepare(&frames[src]))
                .collect::<Result<_>>()?;
            let e = est.update(&images, joints)?;
            self.estimate_s = t0.elapsed().as_secs_f64();
            estimated = <[f32; MATERIALS]>::try_from(e.probabilities.as_slice()).ok();
            self.estimated = estimated.map(|p| (t, p));
            if self.settings.forced_material.is_none() {
                for (m, p) in self.material.iter_mut().zip(&e.probabilities) {
                    *m = *p;
                }
            }
            self.pooled = e.pooled;
            let best = e
                .probabilities
                .iter()
                .enumerate()
                .max_by(|a, b| a.1.total_cmp(b.1))
                .map_or(0, |(i, _)| i);
            self.stats.material.store(best as u64, Ordering::Relaxed);
            // The newest observation conditions on the estimate its own frames gave.
            if self.settings.forced_material.is_none()
                && let Some(o) = self.history.back_mut()
            {
                o.material = self.material;
            }
        }
        if self.reports.is_some() {
            // As the policy sees them (the raw frame where the view failed).
            let frames = self
                .camera
                .cameras()
                .iter()
                .cloned()
                .zip(
                    frames
                        .iter()
                        .zip(&captured.views)
                        .map(|(f, v)| v.clone().unwrap_or_else(|| f.clone())),
                )
                .collect();
            self.report(WorkerReport::Observation {
                t,
                frames,
                material: estimated,
                pooled: self.pooled.clone(),
            });
        }
        Ok(())
    }

    /// Plans a chunk from a fresh observation at `status`.
    pub fn plan(&mut self, status: &ServoStatus) -> Result<Planned> {
        let started = Instant::now();
        // A chunk is timed from its newest observation: take one now unless the last is fresh.
        // Its estimator step waits until the chunk is out ([`Worker::catch_up`]); the chunk is
        // conditioned on the estimate of the step before.
        if self
            .history
            .back()
            .is_none_or(|o| status.t - o.t > self.settings.rules.period)
        {
            self.catch_up()?;
            self.observe_frames(status, false)?;
        }
        let spec = self.policy.spec().clone();
        let newest = self.history.back().expect("observed above").clone();
        let mut task = [0.0f32; TASKS];
        task[self.settings.task] = 1.0;
        // Oldest first; until there are enough steps the oldest stands in for the missing ones.
        let steps: Vec<ObsStep> = (0..spec.n_obs_steps)
            .map(|k| {
                let back = spec.n_obs_steps - 1 - k;
                let o = &self.history[self.history.len().saturating_sub(1 + back)];
                ObsStep {
                    joints: o.joints.clone(),
                    material: o.material.to_vec(),
                    task: task.to_vec(),
                    cameras: o
                        .features
                        .iter()
                        .cloned()
                        .map(CameraInput::Features)
                        .collect(),
                }
            })
            .collect();
        let first = spec.n_obs_steps - 1;
        let inpaint = if self.settings.inpaint && self.settings.execute_actions.is_none() {
            self.committed_rows(status, newest.t, spec.action_dt, spec.horizon - first)
        } else {
            vec![]
        };
        let held = Inpaint {
            start: first,
            actions: inpaint,
        };
        let noise = self.noise();
        let p = self.policy.predict(
            &steps,
            &noise,
            (!held.actions.is_empty()).then_some(&held),
            false,
        )?;
        let a = spec.action_dim;
        let rows = (spec.horizon - first)
            .min(chunk::MAX_ACTIONS)
            .min(self.settings.execute_actions.unwrap_or(usize::MAX));
        let mut flat = Vec::with_capacity(rows * a);
        for r in first..first + rows {
            flat.extend(spec.action_from_normalized(&p.sample[r * a..(r + 1) * a]));
        }
        self.seq += 1;
        let mut c =
            Chunk::from_flat(self.seq, newest.t, spec.action_dt, a, &flat).map_err(|e| {
                ModelError::Input {
                    name: "chunk".into(),
                    what: e.to_string(),
                }
            })?;
        let elapsed = started.elapsed().as_secs_f64();
        c.condition = Condition {
            material: newest.material,
            task,
        };
        c.latency = WorkerLatency {
            estimate_s: self.estimate_s,
            denoise_s: p.denoise_s,
            total_s: elapsed,
        };
        self.latency_s = match self.settings.fixed_latency_s {
            Some(fixed) => fixed,
            None => elapsed.max(0.8 * self.latency_s + 0.2 * elapsed),
        };
        self.stats.inferences.fetch_add(1, Ordering::Relaxed);
        Ok(Planned {
            chunk: c,
            inpainted: held.actions.len(),
            queue_horizon_s: status.queue_horizon_s,
        })
    }

    /// The actions the servo will execute from its current reference before a chunk computed
    /// now can take effect: sampled from its committed prefix at the new chunk's due times
    /// `t_obs + (i + 1)·dt`, as long as they fall before the commit point plus the expected
    /// latency and inside the prefix.
    fn committed_rows(
        &self,
        status: &ServoStatus,
        t_obs: f64,
        dt: f64,
        max: usize,
    ) -> Vec<Vec<f64>> {
        let mut rows = Vec::new();
        if status.state != ServoState::Tracking || status.prefix_len == 0 || status.prefix_dt <= 0.0
        {
            return rows;
        }
        let hold_until = status.commit_until + self.latency_s;
        let last = status.prefix_len - 1;
        for i in 0..max {
            let due = t_obs + (i as f64 + 1.0) * dt;
            if due > hold_until {
                break;
            }
            let k = (due - status.prefix_t0) / status.prefix_dt;
            if !(0.0..=last as f64).contains(&k) {
                break;
            }
            let (k0, frac) = (k.floor() as usize, k.fract());
            let k1 = (k0 + 1).min(last);
            let row: Vec<f64> = (0..=JOINTS)
                .map(|j| {
                    status.prefix[k0][j] + frac * (status.prefix[k1][j] - status.prefix[k0][j])
                })
                .collect();
            rows.push(row);
        }
        rows
    }

    fn noise(&mut self) -> Vec<f32> {
        (0..self.policy.noise_len())
            .map(|_| StandardNormal.sample(&mut self.rng))
            .collect()
    }

    /// Runs one observation and one inference at `status` without pushing anything, so that the
    /// first real chunk is planned with a measured latency (and the weights are paged in).
    pub fn warm_up(&mut self, status: &ServoStatus) -> Result<f64> {
        let p = self.plan(status)?;
        self.catch_up()?;
        self.history.clear();
        self.estimated = None;
        if let Some(e) = &mut self.estimator {
            e.reset();
        }
        Ok(p.chunk.latency.total_s)
    }

    /// Validates `planned` against the newest status and pushes it; returns whether it went out.
    pub fn push(
        &mut self,
        planned: Planned,
        status: &ServoStatus,
        rings: &mut WorkerRings,
    ) -> bool {
        let (c, inpainted, queue_horizon_s) =
            (planned.chunk, planned.inpainted, planned.queue_horizon_s);
        tracing::debug!(
            "chunk {}: first {:?} cmd {:?}",
            c.seq,
            c.actions[0],
            status.cmd_q
        );
        if let Err(e) = chunk::validate(
            &c,
            &self.settings.rules,
            &self.settings.limits,
            status.t,
            &status.cmd_q,
        ) {
            tracing::warn!("worker: chunk {} not sent: {e}", c.seq);
            self.stats.chunks_invalid.fetch_add(1, Ordering::Relaxed);
            if matches!(e, chunk::ChunkError::TooOld { .. }) {
                self.stats.chunks_stale.fetch_add(1, Ordering::Relaxed);
            }
            return false;
        }
        let mut c = c;
        // From the observation to the push, on the robot clock where it has moved on.
        c.latency.total_s = c.latency.total_s.max(status.t - c.t_obs);
        match rings.chunks.send(c) {
            Ok(()) => {
                self.awaiting = Some((c.seq, status.t));
                self.stats.chunks_sent.fetch_add(1, Ordering::Relaxed);
                self.stats
                    .last_latency_us
                    .store((c.latency.total_s * 1e6) as u64, Ordering::Relaxed);
                self.report(WorkerReport::Chunk {
                    chunk: Box::new(c),
                    t_push: status.robot_t,
                    inpainted,
                    queue_horizon_s,
                });
                true
            }
            Err(e) => {
                tracing::warn!("worker: {e}");
                self.stats.ring_full.fetch_add(1, Ordering::Relaxed);
                false
            }
        }
    }
}

/// Where the worker thread runs.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct WorkerThread {
    /// CPUs for the worker and candle's threads (empty: leave the affinity alone). Keep the
    /// servo's core out of it.
    pub cpus: Vec<usize>,
    /// candle (rayon) threads; 0 = one per CPU in `cpus` (or all CPUs). candle splits each
    /// GEMM into `RAYON_NUM_THREADS` parts: the binary sets that variable to
    /// [`compute_threads`](Self::compute_threads) at start-up, before any thread exists.
    pub threads: usize,
}

impl WorkerThread {
    /// The number of compute threads this placement runs: `threads`, else one per CPU in
    /// `cpus`, else one per CPU of the machine. The pool and `RAYON_NUM_THREADS` both use it.
    pub fn compute_threads(&self) -> usize {
        match self.threads {
            0 if !self.cpus.is_empty() => self.cpus.len(),
            0 => std::thread::available_parallelism().map_or(1, |n| n.get()),
            n => n,
        }
    }
}

/// How the worker thread ended.
#[derive(Debug)]
pub struct WorkerOutcome {
    /// Chunk latency from observation to push, µs.
    pub latency_us: hdrhistogram::Histogram<u64>,
    /// The error that stopped it, if any.
    pub error: Option<String>,
}

/// Consecutive failures after which the worker gives up (the servo then starves and stops).
const MAX_CONSECUTIVE_ERRORS: u32 = 3;

/// Runs `worker` on its own thread, pinned to `placement.cpus`, until `stop` is set or it fails
/// repeatedly. Build the compute pool first ([`init_compute_pool`]).
pub fn spawn<C: CameraSource + 'static>(
    mut worker: Worker<C>,
    mut rings: WorkerRings,
    placement: WorkerThread,
    stop: Arc<AtomicBool>,
) -> std::io::Result<std::thread::JoinHandle<WorkerOutcome>> {
    std::thread::Builder::new()
        .name("dlo-servo-worker".into())
        .spawn(move || {
            if !placement.cpus.is_empty()
                && let Err(e) = pin_to(&placement.cpus)
            {
                tracing::warn!("worker: {e}");
            }
            let mut latency = hdrhistogram::Histogram::<u64>::new(3).expect("histogram");
            let mut failures = 0;
            let mut latest: Option<ServoStatus> = None;
            let mut error = None;
            while !stop.load(Ordering::Relaxed) {
                if let Some(s) = rings.latest_status() {
                    latest = Some(s);
                }
                let Some(status) = latest else {
                    std::thread::sleep(Duration::from_millis(1));
                    continue;
                };
                // Each model call runs on the compute pool (see `crate::pool`).
                let result = if worker.chunk_due(&status) {
                    crate::pool::on_pool(|| worker.plan(&status))
                        .map(|planned| {
                            let now = rings.latest_status().unwrap_or(status);
                            latest = Some(now);
                            let total = planned.chunk.latency.total_s;
                            if worker.push(planned, &now, &mut rings) {
                                let _ = latency.record((total * 1e6) as u64);
                            }
                        })
                        .and_then(|()| crate::pool::on_pool(|| worker.catch_up()))
                } else if worker.observation_due(&status) {
                    crate::pool::on_pool(|| worker.observe(&status))
                } else {
                    std::thread::sleep(Duration::from_millis(1));
                    Ok(())
                };
                match result {
                    Ok(()) => failures = 0,
                    Err(e) => {
                        failures += 1;
                        worker.stats.errors.fetch_add(1, Ordering::Relaxed);
                        tracing::error!("worker: {e}");
                        if failures >= MAX_CONSECUTIVE_ERRORS {
                            error = Some(e.to_string());
                            break;
                        }
                    }
                }
            }
            WorkerOutcome {
                latency_us: latency,
                error,
            }
        })
}

/// Builds candle's (rayon's global) thread pool with `p.threads` threads pinned to `p.cpus`.
/// Call it once, before the first model is built or run: the pool cannot be rebuilt.
pub fn init_compute_pool(p: &WorkerThread) -> std::result::Result<(), String> {
    let threads = p.compute_threads();
    let cpus = p.cpus.clone();
    rayon::ThreadPoolBuilder::new()
        .thread_name(|i| format!("dlo-servo-candle-{i}"))
        .start_handler(move |_| {
            if !cpus.is_empty()
                && let Err(e) = pin_to(&cpus)
            {
                tracing::warn!("candle thread: {e}");
            }
        })
        .num_threads(threads)
        .build_global()
        .map_err(|e| format!("candle's thread pool existed before it could be pinned: {e}"))
}

/// Restricts the calling thread to `cpus`.
fn pin_to(cpus: &[usize]) -> std::result::Result<(), String> {
    rt_core::rt_thread::pin_current_thread(cpus)
        .map_err(|e| format!("cannot pin the worker to CPUs {cpus:?}: {e}"))
}
