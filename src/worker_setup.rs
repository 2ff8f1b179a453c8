//! The ML worker of a run: its models loaded from `[worker]` and, on a real UR5e, its cameras
//! opened from `[cameras]` before anything moves; then the worker built around the pose the servo
//! holds when it arms.

use std::path::Path;

use dlo_config::{Config, StatePart, SyntheticSize, WorkerConfig};
use ml_worker::estimator::MaterialEstimator;
use ml_worker::inputs::InputOptions;
use ml_worker::policy::DiffusionPolicy;
use ml_worker::synth::SyntheticModel;
use ml_worker::worker::{CameraSource, Worker, WorkerSettings, WorkerThread};
use rt_core::chunk::ChunkRules;
use rt_core::contract::Limits;

/// Where the policy comes from.
#[derive(Clone)]
pub enum PolicySource {
    /// A trained checkpoint, loaded.
    Checkpoint(Box<DiffusionPolicy>),
    /// The seeded random-initialised model, built once the start pose is known.
    Synthetic(SyntheticModel),
}

impl PolicySource {
    /// Time between the policy's actions, s.
    pub fn action_dt(&self) -> f64 {
        match self {
            Self::Checkpoint(p) => p.spec().action_dt,
            Self::Synthetic(s) => s.action_dt,
        }
    }
}

/// The worker's models, checked before the robot is touched.
pub struct Models {
    /// The policy.
    pub policy: PolicySource,
    /// The estimator (None in oracle mode without one).
    pub estimator: Option<MaterialEstimator>,
    /// The real cameras, streaming (None: the simulated scene is rendered).
    pub cameras: Option<Box<dyn CameraSource>>,
}

/// Loads (or prepares) the models of `[worker]`; every failure names the file and the fix.
pub fn load(config: &Config) -> Result<Models, String> {
    let real = config.robot.kind != dlo_config::RobotKind::Sim;
    if real && config.cameras.is_empty() {
        return Err(
            "[cameras] is empty: a real UR5e run observes the scene through the policy's cameras (add [cameras.front] device = \"/dev/videoN\" and so on, as config/ur5e.toml does), or drive the scripted wave with --scripted"
                .into(),
        );
    }
    let cfg: &WorkerConfig = &config.worker;
    let synthetic = match cfg.synthetic_size {
        SyntheticSize::Paper => SyntheticModel::paper(cfg.seed),
        SyntheticSize::Tiny => SyntheticModel::tiny(cfg.seed),
    };
    let policy = if cfg.checkpoint.trim().is_empty() {
        PolicySource::Synthetic(synthetic.clone())
    } else {
        let path = Path::new(&cfg.checkpoint);
        let options = InputOptions::from_config(cfg);
        let loaded = if path.join("config.json").exists() {
            ml_worker::checkpoint::lerobot::load_with(path, &options)
        } else {
            ml_worker::checkpoint::rmb::load_with(path, &options)
        };
        let policy =
            loaded.map_err(|e| format!("worker.checkpoint = {:?}: {e}", cfg.checkpoint))?;
        for line in policy.spec().describe_inputs() {
            tracing::info!("policy {line}");
        }
        for line in policy.spec().input_warnings() {
            tracing::warn!("policy {line}");
        }
        PolicySource::Checkpoint(Box::new(policy))
    };
    // What the checkpoint conditions on decides what the run must supply.
    let (needs_material, needs_task) = match &policy {
        PolicySource::Checkpoint(p) => (
            p.spec().uses(StatePart::Material),
            p.spec().uses(StatePart::Task),
        ),
        PolicySource::Synthetic(_) => (true, true),
    };
    if !needs_material && cfg.material.is_some() {
        tracing::warn!(
            "worker.material / --material is ignored: the checkpoint has no material input (a Task-only or Specialist policy)"
        );
    }
    if !needs_task {
        tracing::info!(
            "the checkpoint has no task input (a Specialist policy): worker.task = {} is only recorded",
            cfg.task
        );
    }
    let estimator = if !cfg.estimator.trim().is_empty() {
        let e = MaterialEstimator::load(Path::new(&cfg.estimator))
            .map_err(|e| format!("worker.estimator = {:?}: {e}", cfg.estimator))?;
        tracing::info!(
            "estimator: cameras {:?}, {} features per camera, {:?} pooling over {} observations, gripper in {}",
            e.meta().cameras,
            e.net().camera_width(),
            e.net().pooling(),
            e.meta().window,
            e.meta().gripper_scale().describe()
        );
        Some(e)
    } else if matches!(policy, PolicySource::Synthetic(_)) {
        Some(
            synthetic
                .estimator()
                .map_err(|e| format!("synthetic estimator: {e}"))?,
        )
    } else if cfg.material.is_some() || !needs_material {
        None
    } else {
        return Err(
            "worker.estimator is empty: a trained policy needs the material estimator's directory (estimator.safetensors + estimator_meta.json), or force the material with --material (oracle mode)"
                .into(),
        );
    };
    let cameras = if real {
        let wanted: Vec<String> = match &policy {
            PolicySource::Checkpoint(p) => {
                p.spec().cameras().iter().map(|c| c.to_string()).collect()
            }
            PolicySource::Synthetic(m) => m.cameras.clone(),
        };
        let missing: Vec<&String> = wanted
            .iter()
            .filter(|c| !config.cameras.contains_key(*c))
            .collect();
        if !missing.is_empty() {
            return Err(format!(
                "the policy observes cameras {wanted:?}; [cameras] has no {missing:?} (add [cameras.NAME] device = \"/dev/videoN\")"
            ));
        }
        Some(crate::cameras::open(&config.cameras)?)
    } else {
        None
    };
    Ok(Models {
        policy,
        estimator,
        cameras,
    })
}

/// Where the worker and candle run: `[worker]`'s CPUs, or every CPU but the servo's.
pub fn placement(config: &Config) -> WorkerThread {
    let cpus = if config.worker.cpus.is_empty() {
        let n = std::thread::available_parallelism().map_or(1, |n| n.get());
        (0..n).filter(|c| Some(*c) != config.rt.cpu).collect()
    } else {
        config.worker.cpus.clone()
    };
    WorkerThread {
        cpus,
        threads: config.worker.threads,
    }
}

/// Sizes and pins candle's thread pool for `placement`. Call it first thing, before any other
/// thread exists (the simulator, the servo and the pool all start after it).
pub fn prepare_compute(placement: &WorkerThread) {
    // candle splits each GEMM into RAYON_NUM_THREADS parts: the same number as the pool has.
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        // SAFETY: setting the environment races only with other threads reading it, and the
        // callers run this before starting any thread.
        unsafe { std::env::set_var("RAYON_NUM_THREADS", placement.compute_threads().to_string()) };
    }
    if let Err(e) = ml_worker::worker::init_compute_pool(placement) {
        tracing::warn!("{e}");
    }
}

/// The worker, its synthetic policy (if any) confined around `pose` (6 joints + gripper),
/// observing the real cameras or the simulated scene (with `sim`'s DLO world, if any).
pub fn build(
    models: Models,
    pose: [f64; 7],
    config: &Config,
    sim: Option<sim::SimHandle>,
) -> Result<Worker<Box<dyn CameraSource>>, String> {
    let mut policy = match models.policy {
        PolicySource::Checkpoint(p) => *p,
        PolicySource::Synthetic(m) => {
            tracing::warn!("{}", SyntheticModel::WARNING);
            m.policy(&pose)
                .map_err(|e| format!("synthetic policy: {e}"))?
        }
    };
    let w = &config.worker;
    if w.precision == dlo_config::Precision::Bf16 {
        tracing::warn!(
            "worker.precision = \"bf16\": U-Net convolution weights rounded to bf16 (an approximation; see BENCHMARKS.md for its deviation)"
        );
        policy
            .use_bf16_weights()
            .map_err(|e| format!("bf16 weights: {e}"))?;
    }
    let settings = WorkerSettings {
        task: w.task.index(),
        forced_material: w.material.map(|m| m.index()),
        replan_horizon_s: w.replan_horizon_s,
        inpaint: w.inpaint,
        execute_actions: (w.execution == dlo_config::Execution::Paper).then_some(w.execute_actions),
        seed: w.seed,
        rules: ChunkRules::from_config(&config.servo),
        limits: Limits::from_config(&config.servo),
        fixed_latency_s: None,
    };
    let camera: Box<dyn CameraSource> = match models.cameras {
        Some(c) => c,
        None => crate::cameras::simulated(config.servo.workspace.tool_offset, sim),
    };
    Worker::new(policy, models.estimator, camera, settings).map_err(|e| format!("worker: {e}"))
}

/// As [`build`], observing through `camera` (a lock-step harness's renderer), and planning
/// with no inference latency, as the harness runs no simulated time while the networks do.
pub fn build_with_camera(
    policy: PolicySource,
    estimator: Option<MaterialEstimator>,
    pose: [f64; 7],
    config: &Config,
    camera: Box<dyn CameraSource>,
) -> Result<Worker<Box<dyn CameraSource>>, String> {
    let mut worker = build(
        Models {
            policy,
            estimator,
            cameras: Some(camera),
        },
        pose,
        config,
        None,
    )?;
    worker.plan_with_fixed_latency(0.0);
    Ok(worker)
}
