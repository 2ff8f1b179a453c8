//! The configuration schema: one struct per TOML table, units in the key names' docs.

use serde::{Deserialize, Serialize};

use crate::ur5e::JOINTS;

/// A whole run's configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// Which robot to talk to.
    pub robot: RobotConfig,
    /// The servo loop: timing, chunk handling, limits.
    pub servo: ServoConfig,
    /// Real-time thread set-up.
    pub rt: RtConfig,
    /// The ML worker: checkpoint, task, when to plan, where it runs.
    #[serde(default)]
    pub worker: WorkerConfig,
    /// Real cameras by the name the policy knows them by (`front`, `hand`, …), used with a
    /// real UR5e; the simulated robot renders its own.
    #[serde(default)]
    pub cameras: std::collections::BTreeMap<String, CameraConfig>,
    /// The simulated DLO world's optional physics (a real robot ignores it).
    #[serde(default)]
    pub world: WorldConfig,
}

/// `[world]`: physics of the simulated DLO world that the tasks do not need and that are off
/// by default, so that every result measured without them stands. A real robot ignores it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WorldConfig {
    /// The DLO collides with itself, segment against segment (a limp DLO that coils or piles
    /// on the board then never passes through itself); about 40 % more time per world step.
    pub self_contact: bool,
    /// The DLO keeps bends held beyond its yield curvature (plastic set, the materials'
    /// `plastic` estimates: cotton keeps most of a bend, the acrylic cords a little of a long
    /// one, silicone none).
    pub plastic_set: bool,
}

/// One V4L2 camera (`[cameras.NAME]`). RealSense D4xx colour streams and other UVC cameras
/// deliver YUYV at these sizes; RGB3 and BGR3 are taken as they are.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraConfig {
    /// Device node, e.g. `/dev/video4` (`v4l2-ctl --list-devices` lists them; a
    /// `/dev/v4l/by-id/…` path survives re-plugging).
    pub device: String,
    /// Frame width, pixels.
    #[serde(default = "CameraConfig::default_width")]
    pub width: u32,
    /// Frame height, pixels.
    #[serde(default = "CameraConfig::default_height")]
    pub height: u32,
    /// Frames per second asked of the camera.
    #[serde(default = "CameraConfig::default_fps")]
    pub fps: u32,
    /// A frame older than this when an observation is taken is refused (the camera stalled or
    /// was unplugged), s.
    #[serde(default = "CameraConfig::default_max_age")]
    pub max_frame_age_s: f64,
}

impl CameraConfig {
    fn default_width() -> u32 {
        640
    }
    fn default_height() -> u32 {
        480
    }
    fn default_fps() -> u32 {
        30
    }
    fn default_max_age() -> f64 {
        0.2
    }

    /// A camera at `device` with the defaults (640×480 at 30 fps, frames at most 0.2 s old).
    pub fn at(device: &str) -> Self {
        Self {
            device: device.into(),
            width: Self::default_width(),
            height: Self::default_height(),
            fps: Self::default_fps(),
            max_frame_age_s: Self::default_max_age(),
        }
    }
}

/// Which task the policy performs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Task {
    /// Crank groove.
    C,
    /// Vertical S.
    SV,
    /// Horizontal S.
    SH,
}

impl Task {
    /// Every task, in one-hot order.
    pub const ALL: [Task; 3] = [Task::C, Task::SV, Task::SH];

    /// Index in the task one-hot (C, SV, SH).
    pub fn index(self) -> usize {
        self as usize
    }

    /// The label as written in configs and on the command line.
    pub const fn name(self) -> &'static str {
        match self {
            Task::C => "C",
            Task::SV => "SV",
            Task::SH => "SH",
        }
    }
}

impl std::fmt::Display for Task {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Task {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        Task::ALL
            .into_iter()
            .find(|t| t.name() == s)
            .ok_or_else(|| format!("task {s:?} is not one of C, SV, SH"))
    }
}

/// A material the estimator tells apart.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Material {
    /// Silicone tube.
    Silicone,
    /// Thick acrylic cord.
    ThickAcrylic,
    /// Thin acrylic cord.
    ThinAcrylic,
    /// Cotton rope.
    Cotton,
}

impl Material {
    /// Every material, in the estimator's output order.
    pub const ALL: [Material; 4] = [
        Material::Silicone,
        Material::ThickAcrylic,
        Material::ThinAcrylic,
        Material::Cotton,
    ];

    /// The names, in the estimator's output order (what configs and the command line accept).
    pub const NAMES: [&'static str; 4] = [
        Material::Silicone.name(),
        Material::ThickAcrylic.name(),
        Material::ThinAcrylic.name(),
        Material::Cotton.name(),
    ];

    /// Index in the estimator's output (silicone, thick acrylic, thin acrylic, cotton).
    pub fn index(self) -> usize {
        self as usize
    }

    /// The name as written in configs and on the command line (serde's spelling).
    pub const fn name(self) -> &'static str {
        match self {
            Material::Silicone => "silicone",
            Material::ThickAcrylic => "thick_acrylic",
            Material::ThinAcrylic => "thin_acrylic",
            Material::Cotton => "cotton",
        }
    }
}

impl std::fmt::Display for Material {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Material {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        Material::ALL
            .into_iter()
            .find(|m| m.name() == s)
            .ok_or_else(|| {
                format!(
                    "material {s:?} is not one of {}",
                    Material::NAMES.join(", ")
                )
            })
    }
}

/// One part of a checkpoint's low-dimensional state input, as the robot supplies it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StatePart {
    /// The six arm joints, rad.
    Joints,
    /// The gripper position, in the checkpoint's gripper units.
    Gripper,
    /// The four material probabilities (one-hot in training, the estimate at run time).
    Material,
    /// The three-value task one-hot (C, SV, SH).
    Task,
}

impl StatePart {
    /// Every part, in the order a detected layout uses them.
    pub const ALL: [StatePart; 4] = [
        StatePart::Joints,
        StatePart::Gripper,
        StatePart::Material,
        StatePart::Task,
    ];

    /// How many values the part has.
    pub const fn width(self) -> usize {
        match self {
            StatePart::Joints => 6,
            StatePart::Gripper => 1,
            StatePart::Material => 4,
            StatePart::Task => 3,
        }
    }

    /// The name as configured.
    pub const fn name(self) -> &'static str {
        match self {
            StatePart::Joints => "joints",
            StatePart::Gripper => "gripper",
            StatePart::Material => "material",
            StatePart::Task => "task",
        }
    }
}

/// The units a checkpoint gives the gripper in (its state input and its action output).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GripperUnits {
    /// Read from the checkpoint's statistics: a gripper column reaching above 1.5 is in
    /// register units, otherwise a fraction.
    #[default]
    Auto,
    /// Fraction of the stroke, 0 open to 1 closed (this runtime's own unit).
    Fraction,
    /// Robotiq register units, 0 open to 255 closed (RoboManipBaselines' UR5e environments).
    Register,
}

/// Size of the seeded random-initialised model used when no checkpoint is configured.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SyntheticSize {
    /// The paper's configuration (its real cost).
    Paper,
    /// Reduced widths (tests, slow machines).
    Tiny,
}

/// Arithmetic of the policy's U-Net convolutions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Precision {
    /// f32 weights, exactly as trained.
    #[default]
    F32,
    /// Opt-in approximation: convolution weights rounded to bf16 (f32 accumulation), half the
    /// weight traffic; its deviation from f32 is measured by `bench policy`.
    Bf16,
}

/// How the worker's chunks follow one another.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Default, Serialize, Deserialize,
)]
#[serde(rename_all = "snake_case")]
pub enum Execution {
    /// Real-time chunking: a new chunk is planned while the queued one runs, its committed
    /// prefix inpainted, so the robot never waits for an inference.
    #[default]
    Async,
    /// The paper's synchronous scheme: the first `worker.execute_actions` actions of a chunk
    /// run to their end, then the next chunk is inferred from fresh observations (no
    /// inpainting; on a real clock the arm holds while it infers).
    Paper,
}

impl Execution {
    /// The label as written in configs and on the command line.
    pub const fn name(self) -> &'static str {
        match self {
            Execution::Async => "async",
            Execution::Paper => "paper",
        }
    }
}

impl std::str::FromStr for Execution {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "async" => Ok(Execution::Async),
            "paper" => Ok(Execution::Paper),
            _ => Err(format!("execution {s:?} is not one of async, paper")),
        }
    }
}

/// `[worker]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WorkerConfig {
    /// Policy checkpoint: a RoboManipBaselines `policy_*.ckpt` (with `model_meta_info.pkl`
    /// beside it) or a LeRobot directory (`config.json` + `model.safetensors`). Empty: a seeded
    /// random-initialised model (motions meaningless, said loudly).
    pub checkpoint: String,
    /// Estimator directory (`estimator.safetensors` + `estimator_meta.json`). Empty: a seeded
    /// random-initialised estimator of the synthetic model's size.
    pub estimator: String,
    /// Size of the synthetic model when `checkpoint` is empty.
    pub synthetic_size: SyntheticSize,
    /// Task.
    pub task: Task,
    /// Oracle mode: condition on this material instead of the estimate.
    pub material: Option<Material>,
    /// Start a new chunk when the servo's queued horizon falls below this, s (raised
    /// automatically to cover the measured inference latency).
    pub replan_horizon_s: f64,
    /// Inpaint the committed prefix while denoising (real-time chunking).
    pub inpaint: bool,
    /// How chunks follow one another: `async` (ours: replan on the queued horizon, inpaint the
    /// committed prefix) or `paper` (the paper's synchronous scheme: execute the first
    /// `execute_actions` of each chunk, then infer again from fresh observations).
    pub execution: Execution,
    /// Actions executed per chunk in `paper` execution (the paper: 8 of 16).
    pub execute_actions: usize,
    /// Seed of the sampling noise and of the synthetic model.
    pub seed: u64,
    /// CPUs for the worker and candle's threads; must not include `rt.cpu`. Empty: every CPU
    /// but the servo's.
    pub cpus: Vec<usize>,
    /// candle threads; 0: one per worker CPU.
    pub threads: usize,
    /// U-Net convolution weights: `f32` (default) or the opt-in `bf16` approximation.
    pub precision: Precision,
    /// What the checkpoint's state input holds, in order (`["joints", "gripper", "material",
    /// "task"]`). Empty: detected from the checkpoint (its recorded state keys, else its width).
    pub state_layout: Vec<StatePart>,
    /// The checkpoint's gripper units; `auto` reads them from its statistics.
    pub gripper_units: GripperUnits,
}

impl Default for WorkerConfig {
    fn default() -> Self {
        Self {
            checkpoint: String::new(),
            estimator: String::new(),
            synthetic_size: SyntheticSize::Paper,
            task: Task::C,
            material: None,
            replan_horizon_s: 0.3,
            inpaint: true,
            execution: Execution::Async,
            execute_actions: 8,
            seed: 0,
            cpus: vec![],
            threads: 0,
            precision: Precision::F32,
            state_layout: vec![],
            gripper_units: GripperUnits::Auto,
        }
    }
}

/// Which robot backend to drive.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RobotKind {
    /// The simulated UR5e.
    Sim,
    /// A real UR5e controller.
    Ur5e,
}

/// `[robot]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotConfig {
    /// `sim` or `ur5e`.
    pub kind: RobotKind,
    /// Controller address.
    pub host: String,
    /// Added to every controller port (RTDE 30004, dashboard 29999, scripts 30001–30003,
    /// gripper 63352); 0 for a real controller, other values run simulators side by side.
    pub port_offset: u16,
}

/// `[servo]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServoConfig {
    /// Servo tick period, s: 0.002 (e-Series) or 0.008 (CB3).
    pub period_s: f64,
    /// How far ahead of now the servo's trajectory is fixed: a new chunk changes only what comes
    /// after it, s.
    pub commit_horizon_s: f64,
    /// How long the servo may hold for want of a chunk before it faults, s.
    pub starvation_timeout_s: f64,
    /// Largest allowed |commanded − measured| joint position before the servo faults, rad.
    pub max_tracking_deviation_rad: f64,
    /// Largest allowed distance between a chunk's first kept waypoint and where the servo's
    /// trajectory is at that time, rad (a chunk starting further away is rejected, never jumped to).
    pub max_chunk_start_deviation_rad: f64,
    /// Oldest observation a chunk may be computed from, s before now.
    pub max_chunk_age_s: f64,
    /// Largest clock offset tolerated for an observation timestamp in the future, s.
    pub max_clock_skew_s: f64,
    /// Chunks the worker → servo ring holds.
    pub chunk_ring_capacity: usize,
    /// Joint and gripper limits.
    pub limits: LimitsConfig,
    /// Cartesian box the tool centre point must stay in.
    pub workspace: WorkspaceConfig,
}

/// `[servo.limits]`, per joint, base to wrist 3.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LimitsConfig {
    /// Lower end of the position box, rad.
    pub position_min: [f64; JOINTS],
    /// Upper end of the position box, rad.
    pub position_max: [f64; JOINTS],
    /// Maximum |velocity|, rad/s.
    pub velocity: [f64; JOINTS],
    /// Maximum |acceleration|, rad/s².
    pub acceleration: [f64; JOINTS],
    /// Maximum |jerk|, rad/s³.
    pub jerk: [f64; JOINTS],
    /// Maximum rate of the gripper target, fraction of full stroke per second.
    pub gripper_rate: f64,
}

/// `[servo.workspace]`, in the robot base frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WorkspaceConfig {
    /// Lower corner of the TCP box, m.
    pub min: [f64; 3],
    /// Upper corner of the TCP box, m.
    pub max: [f64; 3],
    /// TCP offset in the flange frame, m.
    pub tool_offset: [f64; 3],
}

/// `[rt]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RtConfig {
    /// SCHED_FIFO priority of the servo thread (1–99), when the process may use it.
    pub fifo_priority: i32,
    /// CPU the servo thread is pinned to; none leaves it unpinned.
    pub cpu: Option<usize>,
    /// Lock all memory (`mlockall`) so the servo never takes a page fault.
    pub lock_memory: bool,
    /// Hold `/dev/cpu_dma_latency` at 0 while running (keeps CPUs out of deep idle states).
    pub hold_dma_latency: bool,
}
