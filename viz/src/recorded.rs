//! A recorded run read back from its `.rrd` file with Rerun's own decoder: the series the
//! analyses need, as plain vectors. Only what [`crate::logger`] writes is understood; a file from
//! elsewhere, or one without `run/info`, is refused by name.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use re_chunk::{Chunk, ComponentIdentifier, RowId, TimelineName};
use rt_core::contract::JOINTS;

use crate::logger::LimitLines;
use crate::record::RunInfo;
use crate::sink::VizError;

/// The servo's per-tick series, in tick order.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RecordedTicks {
    /// Servo tick counter.
    pub tick: Vec<i64>,
    /// Robot time, s.
    pub t: Vec<f64>,
    /// Commanded joint positions, rad.
    pub commanded: Vec<[f64; JOINTS]>,
    /// Commanded joint velocities, rad/s.
    pub velocity: Vec<[f64; JOINTS]>,
    /// Commanded joint accelerations, rad/s².
    pub acceleration: Vec<[f64; JOINTS]>,
    /// Commanded joint jerks, rad/s³.
    pub jerk: Vec<[f64; JOINTS]>,
    /// Limit bits that shaped each tick.
    pub active_limits: Vec<u8>,
    /// Sequence number of the chunk being tracked (0 = none).
    pub chunk_seq: Vec<u64>,
    /// Trajectory time, s: the clock chunks and `splice_t` are on (robot time at full speed).
    pub t_traj: Vec<f64>,
    /// Speed scale the servo ran at, 0..1.
    pub speed_scale: Vec<f64>,
}

/// One servo event.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedEvent {
    /// Robot time, s.
    pub t: f64,
    /// `state`, `accepted`, `rejected`, `discarded`, `starved`, `fault`, `missed_cycles`,
    /// `arm_refused`.
    pub kind: String,
    /// Severity as logged.
    pub level: String,
    /// The text shown in the viewer.
    pub text: String,
    /// Chunk sequence number (chunk events).
    pub seq: Option<u64>,
    /// When the chunk took over (accepted chunks), s.
    pub splice_t: Option<f64>,
    /// Cycles missed (`missed_cycles`).
    pub count: Option<u64>,
}

/// One chunk the worker pushed.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedChunk {
    /// Sequence number.
    pub seq: u64,
    /// Robot time of its observation, s.
    pub t_obs: f64,
    /// Robot time it was pushed, s.
    pub t_push: f64,
    /// Time between actions, s.
    pub dt_s: f64,
    /// Condition vector (material probabilities, then task one-hot).
    pub condition: Vec<f64>,
    /// Observation → push, s.
    pub latency_s: f64,
    /// Queued horizon when it was started, s.
    pub queue_horizon_s: f64,
}

/// One estimator step.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedObservation {
    /// Robot time, s.
    pub t: f64,
    /// The estimator's material probabilities.
    pub material: Vec<f64>,
    /// Its pooled feature.
    pub pooled: Vec<f64>,
}

/// Everything the analyses read from one recording.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedRun {
    /// Where it was read from.
    pub path: PathBuf,
    /// The run's description.
    pub info: RunInfo,
    /// Per-tick series.
    pub ticks: RecordedTicks,
    /// Intervals between ticks, µs.
    pub periods_us: Vec<f64>,
    /// Servo events, in time order.
    pub events: Vec<RecordedEvent>,
    /// Worker chunks, in push order.
    pub chunks: Vec<RecordedChunk>,
    /// Estimator steps, in time order.
    pub observations: Vec<RecordedObservation>,
    /// Samples the telemetry and event rings dropped (their last logged counts).
    pub drops: [u64; 2],
    /// What the DLO world noticed (over-tension, release, the verdict), in time order; empty
    /// without a world.
    pub world_events: Vec<RecordedWorldEvent>,
}

/// One entry of `world/events`.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedWorldEvent {
    /// Robot time, s.
    pub t: f64,
    /// `over_tension`, `released` or `judged`.
    pub kind: String,
    /// In words.
    pub text: String,
    /// For the verdict: whether the DLO was laid into the groove.
    pub success: Option<bool>,
    /// For the verdict: the share of it inside the groove's outline.
    pub inside_fraction: Option<f64>,
}

/// One row of a numeric component: (robot time in ns, or the tick, on the component's timeline;
/// row id; values).
type Row = (i64, RowId, Vec<f64>);
/// One row of a text component: (robot time ns, row id, text; a list joined by U+001F).
type TextRow = (i64, RowId, String);
/// (entity path, component)
type Key = (String, String);

/// What is collected while decoding: numeric and text columns per (entity, component).
#[derive(Default)]
struct Collected {
    numbers: HashMap<Key, Vec<Row>>,
    texts: HashMap<Key, Vec<TextRow>>,
    /// Robot time of each tick, s (from the per-tick chunks' two timelines).
    tick_time: HashMap<i64, f64>,
}

const ROBOT_TIME: &str = "robot_time";
const TICK: &str = "tick";

/// Numeric components the reader wants, per entity, and the timeline that orders them.
const NUMERIC: &[(&str, &str, &str)] = &[
    ("servo/joints/commanded", "Scalars:scalars", TICK),
    ("servo/joints/velocity", "Scalars:scalars", TICK),
    ("servo/joints/acceleration", "Scalars:scalars", TICK),
    ("servo/joints/jerk", "Scalars:scalars", TICK),
    ("servo/active_limits", "Scalars:scalars", TICK),
    ("servo/chunk_seq", "Scalars:scalars", TICK),
    ("servo/trajectory_time_s", "Scalars:scalars", TICK),
    ("servo/speed_scale", "Scalars:scalars", TICK),
    ("servo/period_us", "Scalars:scalars", TICK),
    ("servo/drops/telemetry", "Scalars:scalars", TICK),
    ("servo/drops/events", "Scalars:scalars", TICK),
    ("servo/events", "seq", ROBOT_TIME),
    ("servo/events", "splice_t", ROBOT_TIME),
    ("servo/events", "count", ROBOT_TIME),
    ("worker/condition", "BarChart:values", ROBOT_TIME),
    ("worker/condition", "seq", ROBOT_TIME),
    ("worker/condition", "t_obs", ROBOT_TIME),
    ("worker/condition", "dt_s", ROBOT_TIME),
    ("worker/condition", "latency_s", ROBOT_TIME),
    ("worker/condition", "queue_horizon_s", ROBOT_TIME),
    (
        "worker/material/probabilities",
        "Scalars:scalars",
        ROBOT_TIME,
    ),
    ("worker/estimator/pooled", "BarChart:values", ROBOT_TIME),
    ("run/info", "ground_truth", ROBOT_TIME),
    ("run/info", "tool_offset", ROBOT_TIME),
    ("run/info", "velocity_limit", ROBOT_TIME),
    ("run/info", "acceleration_limit", ROBOT_TIME),
    ("run/info", "jerk_limit", ROBOT_TIME),
    ("run/info", "period_s", ROBOT_TIME),
    ("run/info", "commit_horizon_s", ROBOT_TIME),
    ("world/events", "success", ROBOT_TIME),
    ("world/events", "inside_fraction", ROBOT_TIME),
];

/// Text components the reader wants.
const TEXT: &[(&str, &str)] = &[
    ("servo/events", "TextLog:text"),
    ("servo/events", "TextLog:level"),
    ("servo/events", "kind"),
    ("run/info", "task"),
    ("run/info", "materials"),
    ("world/events", "TextLog:text"),
    ("world/events", "kind"),
];

fn bad(path: &Path, what: impl std::fmt::Display) -> VizError {
    VizError::Read {
        path: path.to_path_buf(),
        what: what.to_string(),
    }
}

impl RecordedRun {
    /// Reads the recording at `path`.
    pub fn read(path: &Path) -> Result<Self, VizError> {
        let file = std::fs::File::open(path).map_err(|e| bad(path, e))?;
        let decoder = re_log_encoding::Decoder::<re_log_types::LogMsg>::decode_eager(
            std::io::BufReader::new(file),
        )
        .map_err(|e| bad(path, format!("not a Rerun recording: {e}")))?;
        let mut c = Collected::default();
        for msg in decoder {
            let msg = msg.map_err(|e| bad(path, format!("damaged recording: {e}")))?;
            if let re_log_types::LogMsg::ArrowMsg(_, arrow) = msg {
                let chunk = Chunk::from_arrow_msg(&arrow)
                    .map_err(|e| bad(path, format!("damaged chunk: {e}")))?;
                collect(&chunk, &mut c);
            }
        }
        assemble(path, c)
    }
}

fn collect(chunk: &Chunk, c: &mut Collected) {
    let entity = chunk.entity_path().to_string();
    let entity = entity.trim_start_matches('/');
    if entity == "servo/joints/commanded"
        && let (Some(ticks), Some(times)) = (
            chunk.timelines().get(&TimelineName::from_static_str(TICK)),
            chunk
                .timelines()
                .get(&TimelineName::from_static_str(ROBOT_TIME)),
        )
    {
        for (k, t) in ticks.times().zip(times.times()) {
            c.tick_time.insert(k.as_i64(), t.as_i64() as f64 * 1e-9);
        }
    }
    for (e, component, timeline) in NUMERIC {
        if *e != entity {
            continue;
        }
        let id = ComponentIdentifier::from_static_str(component);
        let col = c
            .numbers
            .entry((entity.to_string(), component.to_string()))
            .or_default();
        let indices = chunk.iter_component_indices(TimelineName::from_static_str(timeline), id);
        if component.starts_with("BarChart") {
            let values = chunk.iter_component::<rerun::components::TensorData>(id);
            for ((time, row), tensors) in indices.zip(values) {
                let v = tensors.first().map(tensor_values).unwrap_or_default();
                col.push((time.as_i64(), row, v));
            }
        } else {
            for ((time, row), v) in indices.zip(chunk.iter_slices::<f64>(id)) {
                col.push((time.as_i64(), row, v.to_vec()));
            }
        }
    }
    for (e, component) in TEXT {
        if *e != entity {
            continue;
        }
        let id = ComponentIdentifier::from_static_str(component);
        let col = c
            .texts
            .entry((entity.to_string(), component.to_string()))
            .or_default();
        let rows = chunk.iter_component_indices(TimelineName::from_static_str(ROBOT_TIME), id);
        for ((time, row), v) in rows.zip(chunk.iter_slices::<String>(id)) {
            let text: Vec<String> = v.iter().map(|s| s.to_string()).collect();
            col.push((time.as_i64(), row, text.join("\u{1f}")));
        }
    }
}

fn tensor_values(t: &rerun::components::TensorData) -> Vec<f64> {
    use rerun::datatypes::TensorBuffer;
    match &t.0.buffer {
        TensorBuffer::F64(b) => b.to_vec(),
        TensorBuffer::F32(b) => b.iter().map(|v| *v as f64).collect(),
        _ => vec![],
    }
}

fn assemble(path: &Path, mut c: Collected) -> Result<RecordedRun, VizError> {
    let mut take = |entity: &str, component: &str| -> Vec<Row> {
        let mut rows = c
            .numbers
            .remove(&(entity.to_string(), component.to_string()))
            .unwrap_or_default();
        rows.sort_by_key(|r| (r.0, r.1));
        rows
    };
    // run/info
    let single = |rows: Vec<Row>, name: &str| -> Result<Vec<f64>, VizError> {
        rows.into_iter().last().map(|r| r.2).ok_or_else(|| {
            bad(
                path,
                format!(
                    "run/info has no {name}: not a recording dlo-servo wrote (or an older one)"
                ),
            )
        })
    };
    let six = |v: Vec<f64>, name: &str| -> Result<[f64; JOINTS], VizError> {
        v.try_into()
            .map_err(|_| bad(path, format!("run/info {name} is not 6 values")))
    };
    let ground_truth = single(take("run/info", "ground_truth"), "ground_truth")?;
    let tool_offset = single(take("run/info", "tool_offset"), "tool_offset")?;
    let limits = LimitLines {
        velocity: six(
            single(take("run/info", "velocity_limit"), "velocity_limit")?,
            "velocity_limit",
        )?,
        acceleration: six(
            single(take("run/info", "acceleration_limit"), "acceleration_limit")?,
            "acceleration_limit",
        )?,
        jerk: six(
            single(take("run/info", "jerk_limit"), "jerk_limit")?,
            "jerk_limit",
        )?,
    };
    let period_s = single(take("run/info", "period_s"), "period_s")?;
    let commit = single(take("run/info", "commit_horizon_s"), "commit_horizon_s")?;
    let mut text = |entity: &str, component: &str| -> Vec<TextRow> {
        c.texts
            .remove(&(entity.to_string(), component.to_string()))
            .unwrap_or_default()
    };
    let task = text("run/info", "task")
        .pop()
        .map(|r| r.2)
        .unwrap_or_default();
    let materials: Vec<String> = text("run/info", "materials")
        .pop()
        .map(|r| r.2.split('\u{1f}').map(str::to_string).collect())
        .unwrap_or_default();
    let info = RunInfo {
        task,
        materials,
        ground_truth: ground_truth
            .first()
            .filter(|g| **g >= 0.0)
            .map(|g| *g as usize),
        tool_offset: tool_offset
            .try_into()
            .map_err(|_| bad(path, "run/info tool_offset is not 3 values"))?,
        limits,
        period_s: period_s.first().copied().unwrap_or(0.002),
        commit_horizon_s: commit.first().copied().unwrap_or(0.0),
    };

    // Per-tick series, keyed by tick.
    let by_tick = |rows: Vec<Row>| -> BTreeMap<i64, Vec<f64>> {
        rows.into_iter().map(|(k, _, v)| (k, v)).collect()
    };
    let commanded = by_tick(take("servo/joints/commanded", "Scalars:scalars"));
    let velocity = by_tick(take("servo/joints/velocity", "Scalars:scalars"));
    let acceleration = by_tick(take("servo/joints/acceleration", "Scalars:scalars"));
    let jerk = by_tick(take("servo/joints/jerk", "Scalars:scalars"));
    let active = by_tick(take("servo/active_limits", "Scalars:scalars"));
    let seqs = by_tick(take("servo/chunk_seq", "Scalars:scalars"));
    let traj = by_tick(take("servo/trajectory_time_s", "Scalars:scalars"));
    let scale = by_tick(take("servo/speed_scale", "Scalars:scalars"));
    let mut ticks = RecordedTicks::default();
    let joints = |m: &BTreeMap<i64, Vec<f64>>, k: i64| -> [f64; JOINTS] {
        m.get(&k)
            .and_then(|v| v.as_slice().try_into().ok())
            .unwrap_or([f64::NAN; JOINTS])
    };
    let scalar = |m: &BTreeMap<i64, Vec<f64>>, k: i64| m.get(&k).and_then(|v| v.first().copied());
    let times = std::mem::take(&mut c.tick_time);
    for (&k, q) in &commanded {
        let Ok(q) = <[f64; JOINTS]>::try_from(q.as_slice()) else {
            return Err(bad(path, format!("tick {k}: commanded is not 6 values")));
        };
        ticks.tick.push(k);
        let t = times.get(&k).copied().unwrap_or(f64::NAN);
        ticks.t.push(t);
        // Recordings from before the speed scale was logged ran at full speed.
        ticks.t_traj.push(scalar(&traj, k).unwrap_or(t));
        ticks.speed_scale.push(scalar(&scale, k).unwrap_or(1.0));
        ticks.commanded.push(q);
        ticks.velocity.push(joints(&velocity, k));
        ticks.acceleration.push(joints(&acceleration, k));
        ticks.jerk.push(joints(&jerk, k));
        ticks
            .active_limits
            .push(scalar(&active, k).unwrap_or(0.0) as u8);
        ticks.chunk_seq.push(scalar(&seqs, k).unwrap_or(0.0) as u64);
    }
    let periods_us = take("servo/period_us", "Scalars:scalars")
        .into_iter()
        .filter_map(|r| r.2.first().copied())
        .collect();
    let last = |rows: Vec<Row>| {
        rows.last()
            .and_then(|r| r.2.first().copied())
            .unwrap_or(0.0) as u64
    };
    let drops = [
        last(take("servo/drops/telemetry", "Scalars:scalars")),
        last(take("servo/drops/events", "Scalars:scalars")),
    ];

    // Events, joined by row.
    let by_row = |rows: Vec<Row>| -> HashMap<RowId, f64> {
        rows.into_iter()
            .filter_map(|(_, r, v)| v.first().map(|x| (r, *x)))
            .collect()
    };
    let event_seq = by_row(take("servo/events", "seq"));
    let event_splice = by_row(take("servo/events", "splice_t"));
    let event_count = by_row(take("servo/events", "count"));
    let texts: HashMap<RowId, String> = text("servo/events", "TextLog:text")
        .into_iter()
        .map(|(_, r, v)| (r, v))
        .collect();
    let levels: HashMap<RowId, String> = text("servo/events", "TextLog:level")
        .into_iter()
        .map(|(_, r, v)| (r, v))
        .collect();
    let mut events: Vec<RecordedEvent> = text("servo/events", "kind")
        .into_iter()
        .map(|(ns, row, kind)| RecordedEvent {
            t: ns as f64 * 1e-9,
            kind,
            level: levels.get(&row).cloned().unwrap_or_default(),
            text: texts.get(&row).cloned().unwrap_or_default(),
            seq: event_seq.get(&row).map(|s| *s as u64),
            splice_t: event_splice.get(&row).copied(),
            count: event_count.get(&row).map(|s| *s as u64),
        })
        .collect();
    events.sort_by(|a, b| a.t.total_cmp(&b.t));

    // The world's notes, joined by row.
    let success = by_row(take("world/events", "success"));
    let inside = by_row(take("world/events", "inside_fraction"));
    let world_texts: HashMap<RowId, String> = text("world/events", "TextLog:text")
        .into_iter()
        .map(|(_, r, v)| (r, v))
        .collect();
    let mut world_events: Vec<RecordedWorldEvent> = text("world/events", "kind")
        .into_iter()
        .map(|(ns, row, kind)| RecordedWorldEvent {
            t: ns as f64 * 1e-9,
            kind,
            text: world_texts.get(&row).cloned().unwrap_or_default(),
            success: success.get(&row).map(|v| *v > 0.5),
            inside_fraction: inside.get(&row).copied(),
        })
        .collect();
    world_events.sort_by(|a, b| a.t.total_cmp(&b.t));

    // Chunks, joined by row.
    let condition = take("worker/condition", "BarChart:values");
    let seq = by_row(take("worker/condition", "seq"));
    let t_obs = by_row(take("worker/condition", "t_obs"));
    let dt = by_row(take("worker/condition", "dt_s"));
    let latency = by_row(take("worker/condition", "latency_s"));
    let horizon = by_row(take("worker/condition", "queue_horizon_s"));
    let chunks = condition
        .into_iter()
        .filter_map(|(ns, row, cond)| {
            Some(RecordedChunk {
                seq: *seq.get(&row)? as u64,
                t_obs: t_obs.get(&row).copied().unwrap_or(f64::NAN),
                t_push: ns as f64 * 1e-9,
                dt_s: dt.get(&row).copied().unwrap_or(f64::NAN),
                condition: cond,
                latency_s: latency.get(&row).copied().unwrap_or(f64::NAN),
                queue_horizon_s: horizon.get(&row).copied().unwrap_or(f64::NAN),
            })
        })
        .collect();

    // Observations: probabilities and pooled features share their robot time.
    let pooled: HashMap<i64, Vec<f64>> = take("worker/estimator/pooled", "BarChart:values")
        .into_iter()
        .map(|(ns, _, v)| (ns, v))
        .collect();
    let observations = take("worker/material/probabilities", "Scalars:scalars")
        .into_iter()
        .map(|(ns, _, material)| RecordedObservation {
            t: ns as f64 * 1e-9,
            pooled: pooled.get(&ns).cloned().unwrap_or_default(),
            material,
        })
        .collect();
    Ok(RecordedRun {
        path: path.to_path_buf(),
        info,
        ticks,
        periods_us,
        events,
        chunks,
        observations,
        drops,
        world_events,
    })
}
