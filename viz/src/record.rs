//! What the worker side hands to the logger (the application converts the worker's reports into
//! these, so viz needs no model code).

/// One camera frame as the worker saw it.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// Camera name.
    pub camera: String,
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// RGB bytes, rows top to bottom.
    pub rgb: Vec<u8>,
}

/// One observation step of the worker.
#[derive(Debug, Clone, PartialEq)]
pub struct ObservationRecord {
    /// Robot time of the observation, s.
    pub t: f64,
    /// The frames.
    pub frames: Vec<Frame>,
    /// The estimator's material probabilities after this step (empty without an estimator;
    /// the estimate, not a forced label, so oracle runs can be scored against their label).
    pub material: Vec<f32>,
    /// The estimator's pooled feature (empty without an estimator).
    pub pooled: Vec<f32>,
}

/// One chunk the worker pushed.
#[derive(Debug, Clone, PartialEq)]
pub struct ChunkRecord {
    /// Sequence number.
    pub seq: u64,
    /// Robot time of its observation, s.
    pub t_obs: f64,
    /// Robot time it was pushed, s.
    pub t_push: f64,
    /// Time between its actions, s.
    pub dt_s: f64,
    /// Joint targets of its actions (6 joints each).
    pub joints: Vec<[f64; 6]>,
    /// How many leading actions were held to the committed prefix.
    pub inpainted: usize,
    /// The condition vector (material probabilities then task one-hot).
    pub condition: Vec<f32>,
    /// Observation → push, s.
    pub latency_s: f64,
    /// Queued horizon when the chunk was started, s.
    pub queue_horizon_s: f64,
}

/// A record from the worker.
#[derive(Debug, Clone, PartialEq)]
pub enum WorkerRecord {
    /// An observation step.
    Observation(ObservationRecord),
    /// A pushed chunk.
    Chunk(ChunkRecord),
}

/// What a recording says about its run, logged once (static) at `run/info`, so a recording can
/// be analysed on its own.
#[derive(Debug, Clone, PartialEq)]
pub struct RunInfo {
    /// Task label.
    pub task: String,
    /// The estimator's material names, in its output order.
    pub materials: Vec<String>,
    /// The material actually used (index), when the run knows it: ground truth for the analyses.
    pub ground_truth: Option<usize>,
    /// TCP offset from the flange, m.
    pub tool_offset: [f64; 3],
    /// Joint limits.
    pub limits: crate::logger::LimitLines,
    /// Servo tick period, s.
    pub period_s: f64,
    /// How far ahead of acceptance a chunk takes over, s.
    pub commit_horizon_s: f64,
}

impl RunInfo {
    /// The description of a run with `config`, its estimator's material names (dlo_config's),
    /// and the material actually used when known.
    pub fn from_config(
        config: &dlo_config::Config,
        ground_truth: Option<dlo_config::Material>,
    ) -> Self {
        Self {
            task: config.worker.task.name().to_string(),
            materials: dlo_config::Material::NAMES.map(str::to_string).to_vec(),
            ground_truth: ground_truth.map(dlo_config::Material::index),
            tool_offset: config.servo.workspace.tool_offset,
            limits: crate::logger::LimitLines::from_config(&config.servo.limits),
            period_s: config.servo.period_s,
            commit_horizon_s: config.servo.commit_horizon_s,
        }
    }
}
