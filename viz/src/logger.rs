//! The rollout logger: buffers the servo's per-tick telemetry into columns (one Rerun chunk per
//! entity per flush, not one message per tick) and logs events and worker records as they come.
//! Entity paths are listed in the crate documentation.

use std::collections::VecDeque;

use nalgebra::{Point3, Vector3};
use rerun::components::{Scalar, Text};
use rerun::{
    AnyValues, AsComponents, BarChart, Color, Image, LineStrips3D, Points3D, RecordingStream,
    Scalars, SeriesLines, TextLog, TimeColumn,
};
use rt_core::contract::JOINTS;
use rt_core::kinematics::Ur5eKinematics;
use rt_core::telemetry::{ServoEvent, TickTelemetry};

use crate::record::{ChunkRecord, ObservationRecord, RunInfo, WorkerRecord};
use crate::sink::VizError;

/// Ticks buffered before they are sent as columns (0.5 s at 500 Hz).
const FLUSH_TICKS: usize = 250;
/// The arm is drawn every this many ticks (25 Hz), the TCP every half of it (50 Hz).
const ARM_EVERY: u64 = 20;
/// Length of the drawn link-frame axes, m.
const LINK_AXIS_M: f32 = 0.06;
/// Chunks whose predicted paths stay drawn.
const PREDICTED_KEPT: usize = 4;
/// Tick-period histogram: bins of this width, µs, from 0.
const PERIOD_BIN_US: f64 = 50.0;
/// Tick-period histogram bins (0 to 5 ms; longer periods fall in the last).
const PERIOD_BINS: usize = 100;

/// What the logger wrote.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LoggerStats {
    /// Ticks logged.
    pub ticks: u64,
    /// Events logged.
    pub events: u64,
    /// Observations logged.
    pub observations: u64,
    /// Chunks logged.
    pub chunks: u64,
    /// Column flushes.
    pub flushes: u64,
}

/// Per-tick columns awaiting a flush.
#[derive(Debug, Default)]
struct TickColumns {
    tick: Vec<i64>,
    t: Vec<f64>,
    measured: Vec<f64>,
    commanded: Vec<f64>,
    reference: Vec<f64>,
    velocity: Vec<f64>,
    acceleration: Vec<f64>,
    jerk: Vec<f64>,
    active: Vec<f64>,
    gripper: Vec<f64>,
    horizon: Vec<f64>,
    chunk_seq: Vec<f64>,
    t_traj: Vec<f64>,
    speed_scale: Vec<f64>,
    tcp_force: Vec<f64>,
    period_us: Vec<f64>,
    period_t: Vec<f64>,
    period_tick: Vec<i64>,
}

impl TickColumns {
    fn clear(&mut self) {
        *self = Self {
            tick: Vec::with_capacity(FLUSH_TICKS),
            t: Vec::with_capacity(FLUSH_TICKS),
            ..Self::default()
        };
    }
}

/// Joint limits drawn as reference lines.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LimitLines {
    /// |velocity| limits, rad/s.
    pub velocity: [f64; JOINTS],
    /// |acceleration| limits, rad/s².
    pub acceleration: [f64; JOINTS],
    /// |jerk| limits, rad/s³.
    pub jerk: [f64; JOINTS],
}

impl LimitLines {
    /// From the servo configuration.
    pub fn from_config(l: &dlo_config::LimitsConfig) -> Self {
        Self {
            velocity: l.velocity,
            acceleration: l.acceleration,
            jerk: l.jerk,
        }
    }
}

/// Logs one rollout to a recording stream.
pub struct RolloutLogger {
    pub(crate) rec: RecordingStream,
    kin: Ur5eKinematics,
    limits: LimitLines,
    materials: Vec<String>,
    cols: TickColumns,
    last_t: Option<f64>,
    histogram: [u64; PERIOD_BINS],
    predicted: VecDeque<Vec<[f32; 3]>>,
    last_argmax: Option<usize>,
    drops: (u64, u64),
    /// Peak fill of the telemetry and event rings since the last flush, samples.
    fill: (usize, usize),
    stats: LoggerStats,
}

fn rerun_err(e: impl std::fmt::Display) -> VizError {
    VizError::Rerun(e.to_string())
}

impl RolloutLogger {
    /// A logger on `rec` for the run `info` describes (logged first, as `run/info`).
    pub fn new(rec: RecordingStream, info: &RunInfo) -> Result<Self, VizError> {
        let (tool_offset, limits, materials, task) =
            (info.tool_offset, info.limits, &info.materials, &info.task);
        rec.log_static("run/info", &info_values(info))
            .map_err(rerun_err)?;
        let joint_names: Vec<String> = (0..JOINTS).map(|i| format!("joint {i}")).collect();
        for e in [
            "servo/joints/measured",
            "servo/joints/commanded",
            "servo/joints/reference",
            "servo/joints/velocity",
            "servo/joints/acceleration",
            "servo/joints/jerk",
        ] {
            rec.log_static(e, &SeriesLines::new().with_names(joint_names.clone()))
                .map_err(rerun_err)?;
        }
        let limit_names: Vec<String> = (0..JOINTS)
            .flat_map(|i| [format!("+max {i}"), format!("−max {i}")])
            .collect();
        for e in [
            "servo/limits/velocity",
            "servo/limits/acceleration",
            "servo/limits/jerk",
        ] {
            rec.log_static(
                e,
                &SeriesLines::new()
                    .with_names(limit_names.clone())
                    .with_colors([Color::from_rgb(200, 60, 60); 2 * JOINTS]),
            )
            .map_err(rerun_err)?;
        }
        rec.log_static(
            "robot/tcp_force",
            &SeriesLines::new().with_names(["fx N", "fy N", "fz N", "tx N·m", "ty N·m", "tz N·m"]),
        )
        .map_err(rerun_err)?;
        rec.log_static(
            "worker/material/probabilities",
            &SeriesLines::new().with_names(materials.iter().map(|m| m.to_string())),
        )
        .map_err(rerun_err)?;
        rec.log_static("robot", &rerun::ViewCoordinates::RIGHT_HAND_Z_UP())
            .map_err(rerun_err)?;
        rec.log_static("worker/task", &TextLog::new(format!("task {task}")))
            .map_err(rerun_err)?;
        let mut cols = TickColumns::default();
        cols.clear();
        Ok(Self {
            rec,
            kin: Ur5eKinematics::new(tool_offset),
            limits,
            materials: materials.iter().map(|m| m.to_string()).collect(),
            cols,
            last_t: None,
            histogram: [0; PERIOD_BINS],
            predicted: VecDeque::new(),
            last_argmax: None,
            drops: (0, 0),
            fill: (0, 0),
            stats: LoggerStats::default(),
        })
    }

    /// What has been logged so far.
    pub fn stats(&self) -> LoggerStats {
        self.stats
    }

    /// Buffers one tick; sends the columns every [`FLUSH_TICKS`].
    pub fn tick(&mut self, s: &TickTelemetry) -> Result<(), VizError> {
        let c = &mut self.cols;
        c.tick.push(s.tick as i64);
        c.t.push(s.t);
        c.measured.extend_from_slice(&s.measured_q);
        c.commanded.extend_from_slice(&s.cmd_q);
        c.reference.extend_from_slice(&s.ref_q);
        c.velocity.extend_from_slice(&s.cmd_v);
        c.acceleration.extend_from_slice(&s.cmd_a);
        c.jerk.extend_from_slice(&s.cmd_j);
        c.active.push(s.active_limits as f64);
        c.gripper.push(s.gripper);
        c.horizon.push(s.queue_horizon_s);
        c.chunk_seq.push(s.chunk_seq as f64);
        c.t_traj.push(s.t_traj);
        c.speed_scale.push(s.speed_scale);
        c.tcp_force.extend_from_slice(&s.tcp_force);
        if let Some(last) = self.last_t {
            let us = (s.t - last) * 1e6;
            c.period_us.push(us);
            c.period_t.push(s.t);
            c.period_tick.push(s.tick as i64);
            let bin = ((us / PERIOD_BIN_US).max(0.0) as usize).min(PERIOD_BINS - 1);
            self.histogram[bin] += 1;
        }
        self.last_t = Some(s.t);
        if s.tick.is_multiple_of(ARM_EVERY / 2) {
            self.rec.set_duration_secs("robot_time", s.t);
            self.rec.set_time_sequence("tick", s.tick as i64);
            let tcp = self.kin.tcp(&s.cmd_q);
            self.rec
                .log(
                    "robot/tcp",
                    &Points3D::new([[tcp.x as f32, tcp.y as f32, tcp.z as f32]])
                        .with_radii([0.004])
                        .with_colors([Color::from_rgb(240, 180, 40)]),
                )
                .map_err(rerun_err)?;
            if s.tick.is_multiple_of(ARM_EVERY) {
                self.log_arm(&s.measured_q)?;
            }
        }
        self.stats.ticks += 1;
        if self.cols.tick.len() >= FLUSH_TICKS {
            self.flush()?;
        }
        Ok(())
    }

    fn log_arm(&self, q: &[f64; JOINTS]) -> Result<(), VizError> {
        let frames = self.kin.link_frames(q);
        let mut strip = vec![[0.0f32; 3]];
        for f in &frames {
            let p = f * Point3::origin();
            strip.push([p.x as f32, p.y as f32, p.z as f32]);
        }
        let tip = frames[JOINTS - 1] * Point3::from(self.kin.tool_offset);
        strip.push([tip.x as f32, tip.y as f32, tip.z as f32]);
        // Each link's frame as axes, so joint orientations can be read off the 3-D view.
        for (i, f) in frames.iter().enumerate() {
            let t = f.translation.vector;
            let q = f.rotation.coords;
            let pose = rerun::Transform3D::from_translation_rotation(
                [t.x as f32, t.y as f32, t.z as f32],
                rerun::Quaternion::from_xyzw([q.x as f32, q.y as f32, q.z as f32, q.w as f32]),
            );
            let axes = rerun::TransformAxes3D::new(LINK_AXIS_M);
            self.rec
                .log(
                    format!("robot/links/{i}"),
                    &[&pose as &dyn AsComponents, &axes as &dyn AsComponents],
                )
                .map_err(rerun_err)?;
        }
        self.rec
            .log(
                "robot/arm",
                &LineStrips3D::new([strip])
                    .with_radii([0.02])
                    .with_colors([Color::from_rgb(90, 130, 190)]),
            )
            .map_err(rerun_err)
    }

    /// Records the ring drop counters, logged with the next flush.
    pub fn set_drops(&mut self, telemetry: u64, events: u64) {
        self.drops = (telemetry, events);
    }

    /// Records how full the telemetry and event rings were when read; the peak since the last
    /// flush is logged with it.
    pub fn set_ring_fill(&mut self, telemetry: usize, events: usize) {
        self.fill = (self.fill.0.max(telemetry), self.fill.1.max(events));
    }

    /// Sends the buffered ticks as columns.
    pub fn flush(&mut self) -> Result<(), VizError> {
        let n = self.cols.tick.len();
        if n == 0 {
            return Ok(());
        }
        let cols = std::mem::take(&mut self.cols);
        self.cols.clear();
        let times = || {
            [
                TimeColumn::new_sequence("tick", cols.tick.iter().copied()),
                TimeColumn::new_duration_secs("robot_time", cols.t.iter().copied()),
            ]
        };
        let six = |path: &str, values: &[f64]| -> Result<(), VizError> {
            self.rec
                .send_columns(
                    path,
                    times(),
                    Scalars::new(values.iter().copied())
                        .columns(std::iter::repeat_n(JOINTS, n))
                        .map_err(rerun_err)?,
                )
                .map_err(rerun_err)
        };
        six("servo/joints/measured", &cols.measured)?;
        six("servo/joints/commanded", &cols.commanded)?;
        six("servo/joints/reference", &cols.reference)?;
        six("servo/joints/velocity", &cols.velocity)?;
        six("servo/joints/acceleration", &cols.acceleration)?;
        six("servo/joints/jerk", &cols.jerk)?;
        six("robot/tcp_force", &cols.tcp_force)?;
        let one = |path: &str, values: &[f64]| -> Result<(), VizError> {
            self.rec
                .send_columns(
                    path,
                    times(),
                    Scalars::new(values.iter().copied())
                        .columns_of_unit_batches()
                        .map_err(rerun_err)?,
                )
                .map_err(rerun_err)
        };
        one("servo/active_limits", &cols.active)?;
        one("servo/gripper", &cols.gripper)?;
        one("servo/queue_horizon_s", &cols.horizon)?;
        one("servo/chunk_seq", &cols.chunk_seq)?;
        one("servo/trajectory_time_s", &cols.t_traj)?;
        one("servo/speed_scale", &cols.speed_scale)?;
        if !cols.period_us.is_empty() {
            self.rec
                .send_columns(
                    "servo/period_us",
                    [
                        TimeColumn::new_sequence("tick", cols.period_tick.iter().copied()),
                        TimeColumn::new_duration_secs("robot_time", cols.period_t.iter().copied()),
                    ],
                    Scalars::new(cols.period_us.iter().copied())
                        .columns_of_unit_batches()
                        .map_err(rerun_err)?,
                )
                .map_err(rerun_err)?;
        }
        // Limits as reference lines, and the health summaries, at the block's last tick.
        let t_last = *cols.t.last().expect("n > 0");
        self.rec.set_duration_secs("robot_time", t_last);
        self.rec
            .set_time_sequence("tick", *cols.tick.last().expect("n > 0"));
        for (path, lim) in [
            ("servo/limits/velocity", self.limits.velocity),
            ("servo/limits/acceleration", self.limits.acceleration),
            ("servo/limits/jerk", self.limits.jerk),
        ] {
            let v: Vec<f64> = lim.iter().flat_map(|l| [*l, -*l]).collect();
            self.rec.log(path, &Scalars::new(v)).map_err(rerun_err)?;
        }
        self.rec
            .log(
                "servo/period_histogram",
                &BarChart::new(
                    self.histogram
                        .iter()
                        .map(|c| *c as f64)
                        .collect::<Vec<f64>>(),
                ),
            )
            .map_err(rerun_err)?;
        self.log_drops()?;
        self.rec
            .log(
                "servo/rings/telemetry_fill",
                &Scalars::single(self.fill.0 as f64),
            )
            .map_err(rerun_err)?;
        self.rec
            .log(
                "servo/rings/events_fill",
                &Scalars::single(self.fill.1 as f64),
            )
            .map_err(rerun_err)?;
        self.fill = (0, 0);
        self.stats.flushes += 1;
        Ok(())
    }

    fn log_drops(&self) -> Result<(), VizError> {
        self.rec
            .log(
                "servo/drops/telemetry",
                &Scalars::single(self.drops.0 as f64),
            )
            .map_err(rerun_err)?;
        self.rec
            .log("servo/drops/events", &Scalars::single(self.drops.1 as f64))
            .map_err(rerun_err)
    }

    /// Logs a servo event as a text entry with its severity.
    pub fn event(&mut self, e: &ServoEvent) -> Result<(), VizError> {
        let data = event_values(e);
        let (t, level, text) = match e {
            ServoEvent::StateChanged { t, from, to } => {
                (*t, "INFO", format!("servo {from:?} → {to:?}"))
            }
            ServoEvent::ChunkAccepted {
                t,
                seq,
                dropped_actions,
                age_s,
                ..
            } => (
                *t,
                "DEBUG",
                format!(
                    "chunk {seq} accepted, {age_s:.3} s old, {dropped_actions} actions already due"
                ),
            ),
            ServoEvent::ChunkRejected { t, seq, error } => {
                (*t, "WARN", format!("chunk {seq} rejected: {error}"))
            }
            ServoEvent::ChunkDiscarded { t, seq, state } => (
                *t,
                "DEBUG",
                format!("chunk {seq} discarded (servo {state:?})"),
            ),
            ServoEvent::Starved { t } => {
                (*t, "WARN", "chunk queue ran dry: braking to a hold".into())
            }
            ServoEvent::Fault { t, cause } => (*t, "ERROR", format!("fault: {cause}")),
            ServoEvent::MissedCycles { t, count } => {
                (*t, "WARN", format!("{count} controller cycle(s) missed"))
            }
            ServoEvent::ArmRefused { t, reason } => (*t, "ERROR", format!("arm refused: {reason}")),
        };
        self.rec.set_duration_secs("robot_time", t);
        let entry = TextLog::new(text).with_level(level);
        self.rec
            .log(
                "servo/events",
                &[&entry as &dyn AsComponents, &data as &dyn AsComponents],
            )
            .map_err(rerun_err)?;
        self.stats.events += 1;
        Ok(())
    }

    /// Logs a worker record.
    pub fn worker(&mut self, r: &WorkerRecord) -> Result<(), VizError> {
        match r {
            WorkerRecord::Observation(o) => self.observation(o),
            WorkerRecord::Chunk(c) => self.chunk(c),
        }
    }

    fn observation(&mut self, o: &ObservationRecord) -> Result<(), VizError> {
        self.rec.set_duration_secs("robot_time", o.t);
        for f in &o.frames {
            self.rec
                .log(
                    format!("worker/camera/{}", f.camera),
                    &Image::from_rgb24(f.rgb.clone(), [f.width, f.height]),
                )
                .map_err(rerun_err)?;
        }
        if !o.material.is_empty() {
            let p: Vec<f64> = o.material.iter().map(|v| *v as f64).collect();
            self.rec
                .log("worker/material/probabilities", &Scalars::new(p.clone()))
                .map_err(rerun_err)?;
            self.rec
                .log("worker/material/bar", &BarChart::new(p.clone()))
                .map_err(rerun_err)?;
            let best = p
                .iter()
                .enumerate()
                .max_by(|a, b| a.1.total_cmp(b.1))
                .map_or(0, |(i, _)| i);
            self.rec
                .log("worker/material/argmax", &Scalars::single(best as f64))
                .map_err(rerun_err)?;
            if self.last_argmax != Some(best) {
                self.last_argmax = Some(best);
                let name = self
                    .materials
                    .get(best)
                    .cloned()
                    .unwrap_or(best.to_string());
                self.rec
                    .log(
                        "worker/material/label",
                        &TextLog::new(format!("most probable: {name} ({:.2})", p[best])),
                    )
                    .map_err(rerun_err)?;
            }
        }
        if !o.pooled.is_empty() {
            self.rec
                .log(
                    "worker/estimator/pooled",
                    &BarChart::new(o.pooled.iter().map(|v| *v as f64).collect::<Vec<f64>>()),
                )
                .map_err(rerun_err)?;
        }
        self.stats.observations += 1;
        Ok(())
    }

    fn chunk(&mut self, c: &ChunkRecord) -> Result<(), VizError> {
        self.rec.set_duration_secs("robot_time", c.t_push);
        let path: Vec<[f32; 3]> = c
            .joints
            .iter()
            .map(|q| {
                let p: Vector3<f64> = self.kin.tcp(q);
                [p.x as f32, p.y as f32, p.z as f32]
            })
            .collect();
        if c.inpainted > 0 {
            let held: Vec<[f32; 3]> = path[..c.inpainted.min(path.len())].to_vec();
            self.rec
                .log(
                    "robot/chunks/committed",
                    &LineStrips3D::new([held])
                        .with_radii([0.006])
                        .with_colors([Color::from_rgb(250, 250, 250)]),
                )
                .map_err(rerun_err)?;
        }
        self.predicted.push_front(path);
        self.predicted.truncate(PREDICTED_KEPT);
        // Newest brightest: green fading to grey with age.
        let colors: Vec<Color> = (0..self.predicted.len())
            .map(|age| {
                let k = 1.0 - age as f32 / PREDICTED_KEPT as f32;
                Color::from_rgb(
                    (90.0 + 20.0 * k) as u8,
                    (90.0 + 160.0 * k) as u8,
                    (90.0 + 20.0 * k) as u8,
                )
            })
            .collect();
        self.rec
            .log(
                "robot/chunks/predicted",
                &LineStrips3D::new(self.predicted.iter().cloned())
                    .with_radii([0.003])
                    .with_colors(colors),
            )
            .map_err(rerun_err)?;
        let bars = BarChart::new(c.condition.iter().map(|v| *v as f64).collect::<Vec<f64>>());
        let data = AnyValues::default()
            .with_component::<Scalar>("seq", [c.seq as f64])
            .with_component::<Scalar>("t_obs", [c.t_obs])
            .with_component::<Scalar>("dt_s", [c.dt_s])
            .with_component::<Scalar>("latency_s", [c.latency_s])
            .with_component::<Scalar>("queue_horizon_s", [c.queue_horizon_s]);
        self.rec
            .log(
                "worker/condition",
                &[&bars as &dyn AsComponents, &data as &dyn AsComponents],
            )
            .map_err(rerun_err)?;
        self.rec
            .log("worker/latency_ms", &Scalars::single(c.latency_s * 1e3))
            .map_err(rerun_err)?;
        self.rec
            .log(
                "worker/queue_horizon_at_plan_s",
                &Scalars::single(c.queue_horizon_s),
            )
            .map_err(rerun_err)?;
        self.stats.chunks += 1;
        Ok(())
    }

    /// Flushes everything and waits until the sink has it; returns what was logged.
    pub fn finish(mut self) -> Result<LoggerStats, VizError> {
        self.flush()?;
        // The final counts, also when the last flush came before they were set.
        self.log_drops()?;
        self.rec.flush_blocking().map_err(rerun_err)?;
        Ok(self.stats)
    }
}

/// The run's description as named values (read back by [`crate::recorded`]).
fn info_values(info: &RunInfo) -> AnyValues {
    AnyValues::default()
        .with_component::<Text>("task", [info.task.as_str()])
        .with_component::<Text>("materials", info.materials.iter().map(|m| m.as_str()))
        .with_component::<Scalar>(
            "ground_truth",
            [info.ground_truth.map_or(-1.0, |m| m as f64)],
        )
        .with_component::<Scalar>("tool_offset", info.tool_offset)
        .with_component::<Scalar>("velocity_limit", info.limits.velocity)
        .with_component::<Scalar>("acceleration_limit", info.limits.acceleration)
        .with_component::<Scalar>("jerk_limit", info.limits.jerk)
        .with_component::<Scalar>("period_s", [info.period_s])
        .with_component::<Scalar>("commit_horizon_s", [info.commit_horizon_s])
}

/// The `kind` values written beside each servo event (and matched by [`crate::analysis`]).
pub mod event_kind {
    /// A state change.
    pub const STATE: &str = "state";
    /// A chunk spliced in.
    pub const ACCEPTED: &str = "accepted";
    /// A chunk refused.
    pub const REJECTED: &str = "rejected";
    /// A chunk discarded (servo not tracking).
    pub const DISCARDED: &str = "discarded";
    /// The chunk queue ran dry.
    pub const STARVED: &str = "starved";
    /// A fault.
    pub const FAULT: &str = "fault";
    /// Controller cycles missed.
    pub const MISSED_CYCLES: &str = "missed_cycles";
    /// An arm request refused.
    pub const ARM_REFUSED: &str = "arm_refused";
}

/// An event's kind and numbers as named values beside its text (what the analyses read).
fn event_values(e: &ServoEvent) -> AnyValues {
    let kind = |k: &str| AnyValues::default().with_component::<Text>("kind", [k]);
    match e {
        ServoEvent::StateChanged { .. } => kind(event_kind::STATE),
        ServoEvent::ChunkAccepted { seq, splice_t, .. } => kind(event_kind::ACCEPTED)
            .with_component::<Scalar>("seq", [*seq as f64])
            .with_component::<Scalar>("splice_t", [*splice_t]),
        ServoEvent::ChunkRejected { seq, .. } => {
            kind(event_kind::REJECTED).with_component::<Scalar>("seq", [*seq as f64])
        }
        ServoEvent::ChunkDiscarded { seq, .. } => {
            kind(event_kind::DISCARDED).with_component::<Scalar>("seq", [*seq as f64])
        }
        ServoEvent::Starved { .. } => kind(event_kind::STARVED),
        ServoEvent::Fault { .. } => kind(event_kind::FAULT),
        ServoEvent::MissedCycles { count, .. } => {
            kind(event_kind::MISSED_CYCLES).with_component::<Scalar>("count", [*count as f64])
        }
        ServoEvent::ArmRefused { .. } => kind(event_kind::ARM_REFUSED),
    }
}
