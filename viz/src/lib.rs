//! Rerun logging of dlo-servo rollouts: what the servo, the estimator and the policy did, live
//! or from a file.
//!
//! It never blocks a producer: it reads the servo's telemetry and event rings (which drop and
//! count when this side lags) and records the worker hands over, and writes them to a Rerun
//! recording stream (an `.rrd` file by default, or a viewer over gRPC).
//!
//! Timelines: `robot_time` (the controller's clock, s) on everything, `tick` (servo ticks) on the
//! servo's per-tick series.
//!
//! | entity path | archetype | what, when |
//! |---|---|---|
//! | `servo/joints/{measured,commanded,reference}` | Scalars ×6 | joint positions, rad, every tick |
//! | `servo/joints/{velocity,acceleration,jerk}` | Scalars ×6 | commanded derivatives, every tick |
//! | `servo/limits/{velocity,acceleration,jerk}` | Scalars ×12 | ± the configured limits, as reference lines (every flush) |
//! | `servo/active_limits` | Scalars | bits of [`rt_core::contract::ActiveLimits`] that shaped the tick |
//! | `servo/gripper` | Scalars | gripper command, every tick |
//! | `run/info` | AnyValues (static) | task, material names, ground truth (−1: none), tool offset, limits, period, commit horizon |
//! | `servo/queue_horizon_s` | Scalars | motion queued ahead of the servo, s |
//! | `servo/chunk_seq` | Scalars | sequence number of the chunk being tracked, every tick |
//! | `servo/period_us` | Scalars | interval between ticks on the robot clock, µs |
//! | `servo/period_histogram` | BarChart | histogram of the tick period (50 µs bins from 0 to 5 ms) at each flush |
//! | `servo/drops/{telemetry,events}` | Scalars | samples the rings dropped because this side lagged |
//! | `servo/rings/{telemetry,events}_fill` | Scalars | peak fill of those rings between flushes, samples |
//! | `servo/events` | TextLog + AnyValues | state changes, chunk verdicts, starvation, faults, with severity; `kind`, `seq`, `splice_t`, `count` beside the text |
//! | `robot/arm` | LineStrips3D | the arm's links from UR5e forward kinematics of the measured pose, 25 Hz |
//! | `robot/links/<i>` | Transform3D + TransformAxes3D | each link's frame (DH, measured pose) as axes, 25 Hz |
//! | `robot/tcp` | Points3D | TCP position (commanded), 50 Hz: the TCP path over a time range |
//! | `robot/tcp_force` | Scalars ×6 | the tool's force/torque sensor (`actual_TCP_force`: N, N·m, base frame; in the simulated world what the held DLO puts on the fingers), every tick |
//! | `robot/chunks/predicted` | LineStrips3D | the last 4 chunks' predicted TCP paths, newest brightest |
//! | `robot/chunks/committed` | LineStrips3D | the committed prefix a chunk was inpainted with |
//! | `worker/camera/<name>` | Image | each camera as the worker saw it, at the observation rate |
//! | `worker/material/probabilities` | Scalars ×4 | estimator output over time |
//! | `worker/material/bar` | BarChart | the latest probabilities |
//! | `worker/material/argmax` | Scalars | index of the most probable material |
//! | `worker/material/label` | TextLog | the most probable material, when it changes |
//! | `worker/estimator/pooled` | BarChart | the estimator's pooled feature vector |
//! | `worker/condition` | BarChart + AnyValues | the condition vector given to the policy (material, task); `seq`, `t_obs`, `dt_s`, `latency_s`, `queue_horizon_s` beside it |
//! | `worker/task` | TextLog | the task label (static) |
//! | `worker/latency_ms` | Scalars | observation → push latency of each chunk |
//! | `worker/queue_horizon_at_plan_s` | Scalars | queued horizon when each chunk was started |
//! | `world/board`, `world/groove` | Mesh3D (static) | the DLO world's board top and its groove's outline, base frame |
//! | `world/info` | TextLog (static) | task, material, seed of the world |
//! | `world/dlo` | LineStrips3D | the DLO's centreline with its radius, 10 Hz |
//! | `world/events` | TextLog + AnyValues | over-tension, release, the verdict; `kind`, and `success`/`inside_fraction` for the verdict |

pub mod analysis;
pub mod dataset;
pub mod logger;
pub mod record;
pub mod recorded;
pub mod sink;
pub mod training;
pub mod world;

pub use logger::{LoggerStats, RolloutLogger};
pub use record::{ChunkRecord, ObservationRecord, RunInfo, WorkerRecord};
pub use recorded::RecordedRun;
pub use sink::{SinkTarget, VizError};
pub use world::{DloSample, MeshRecord, WorldNote, WorldSetup};
