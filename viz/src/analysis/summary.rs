//! The summary table of one run: timing, chunks, starvation, faults, limit activity.

use serde::Serialize;

use crate::logger::event_kind;
use crate::recorded::RecordedRun;

/// Percentiles of a sample.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Percentiles {
    /// Median.
    pub p50: f64,
    /// 99th percentile.
    pub p99: f64,
    /// 99.9th percentile.
    pub p999: f64,
    /// Largest.
    pub max: f64,
}

impl Percentiles {
    /// Of `values` (nearest rank); zeros when empty.
    pub fn of(values: &[f64]) -> Self {
        let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
        if v.is_empty() {
            return Self::default();
        }
        v.sort_by(f64::total_cmp);
        let at = |q: f64| v[((q * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1];
        Self {
            p50: at(0.5),
            p99: at(0.99),
            p999: at(0.999),
            max: v[v.len() - 1],
        }
    }
}

/// Fraction of ticks each limit shaped.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct LimitActivity {
    /// Jerk limit.
    pub jerk: f64,
    /// Acceleration limit.
    pub acceleration: f64,
    /// Velocity limit.
    pub velocity: f64,
    /// Braking ahead (position box, velocity ceiling).
    pub ahead: f64,
    /// TCP workspace box.
    pub workspace: f64,
}

/// Largest |commanded value| / limit over every joint and tick (1.0 = at the limit).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct PeakRatios {
    /// Velocity.
    pub velocity: f64,
    /// Acceleration.
    pub acceleration: f64,
    /// Jerk.
    pub jerk: f64,
}

/// One run's summary.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RunSummary {
    /// Recording path.
    pub path: String,
    /// Task label.
    pub task: String,
    /// Ground-truth material, when the run has one.
    pub ground_truth: Option<String>,
    /// Robot time from the first to the last tick, s.
    pub duration_s: f64,
    /// Ticks recorded.
    pub ticks: usize,
    /// Tick intervals longer than 1.5 periods.
    pub overruns: usize,
    /// Tick interval, µs.
    pub period_us: Percentiles,
    /// |interval − period|, µs.
    pub jitter_us: Percentiles,
    /// Chunks the worker pushed.
    pub chunks_pushed: usize,
    /// Chunks the servo spliced in.
    pub chunks_accepted: usize,
    /// Chunks the servo refused.
    pub chunks_rejected: usize,
    /// Times the queue ran dry.
    pub starvations: usize,
    /// Controller cycles missed.
    pub missed_cycles: u64,
    /// Fault texts.
    pub faults: Vec<String>,
    /// Which limits shaped the command, as fractions of ticks.
    pub limit_activity: LimitActivity,
    /// How close the command came to each limit.
    pub peak_ratios: PeakRatios,
    /// Chunk latency (observation → push), ms.
    pub latency_ms: Percentiles,
    /// Samples the telemetry and event rings dropped.
    pub ring_drops: [u64; 2],
    /// Lowest speed scale (speed slider × controller scaling) the servo ran at, 0..1.
    pub speed_scale_min: f64,
    /// Robot time spent below full speed, s.
    pub slowed_s: f64,
    /// What the DLO world noticed, in order: `t kind: text` (empty without a world).
    pub world: Vec<String>,
    /// The DLO world's verdict: laid into the groove or not (None: no world, or never judged).
    pub laid: Option<bool>,
}

/// The summary of `run`.
pub fn summarize(run: &RecordedRun) -> RunSummary {
    let ticks = &run.ticks;
    let period_us = run.info.period_s * 1e6;
    let count = |kind: &str| run.events.iter().filter(|e| e.kind == kind).count();
    let fraction = |bit: u8| {
        if ticks.active_limits.is_empty() {
            0.0
        } else {
            ticks.active_limits.iter().filter(|a| *a & bit != 0).count() as f64
                / ticks.active_limits.len() as f64
        }
    };
    let peak = |series: &[[f64; 6]], limit: &[f64; 6]| {
        series
            .iter()
            .flat_map(|v| v.iter().zip(limit).map(|(x, l)| x.abs() / l))
            .filter(|r| r.is_finite())
            .fold(0.0, f64::max)
    };
    let limits = &run.info.limits;
    RunSummary {
        path: run.path.display().to_string(),
        task: run.info.task.clone(),
        ground_truth: run
            .info
            .ground_truth
            .map(|g| run.info.materials.get(g).cloned().unwrap_or(g.to_string())),
        duration_s: match (ticks.t.first(), ticks.t.last()) {
            (Some(a), Some(b)) => b - a,
            _ => 0.0,
        },
        ticks: ticks.tick.len(),
        overruns: run
            .periods_us
            .iter()
            .filter(|p| **p > 1.5 * period_us)
            .count(),
        period_us: Percentiles::of(&run.periods_us),
        jitter_us: Percentiles::of(
            &run.periods_us
                .iter()
                .map(|p| (p - period_us).abs())
                .collect::<Vec<_>>(),
        ),
        chunks_pushed: run.chunks.len(),
        chunks_accepted: count(event_kind::ACCEPTED),
        chunks_rejected: count(event_kind::REJECTED),
        starvations: count(event_kind::STARVED),
        missed_cycles: run
            .events
            .iter()
            .filter(|e| e.kind == event_kind::MISSED_CYCLES)
            .map(|e| e.count.unwrap_or(1))
            .sum(),
        faults: run
            .events
            .iter()
            .filter(|e| e.kind == event_kind::FAULT)
            .map(|e| e.text.clone())
            .collect(),
        limit_activity: LimitActivity {
            jerk: fraction(rt_core::contract::ActiveLimits::JERK),
            acceleration: fraction(rt_core::contract::ActiveLimits::ACCELERATION),
            velocity: fraction(rt_core::contract::ActiveLimits::VELOCITY),
            ahead: fraction(rt_core::contract::ActiveLimits::AHEAD),
            workspace: fraction(rt_core::contract::ActiveLimits::WORKSPACE),
        },
        peak_ratios: PeakRatios {
            velocity: peak(&ticks.velocity, &limits.velocity),
            acceleration: peak(&ticks.acceleration, &limits.acceleration),
            jerk: peak(&ticks.jerk, &limits.jerk),
        },
        latency_ms: Percentiles::of(
            &run.chunks
                .iter()
                .map(|c| c.latency_s * 1e3)
                .collect::<Vec<_>>(),
        ),
        ring_drops: run.drops,
        speed_scale_min: ticks.speed_scale.iter().copied().fold(1.0, f64::min),
        slowed_s: ticks.speed_scale.iter().filter(|s| **s < 1.0).count() as f64 * run.info.period_s,
        world: run
            .world_events
            .iter()
            .map(|e| format!("t = {:.2} s {}: {}", e.t, e.kind, e.text))
            .collect(),
        laid: run
            .world_events
            .iter()
            .rev()
            .find(|e| e.kind == "judged")
            .and_then(|e| e.success),
    }
}
