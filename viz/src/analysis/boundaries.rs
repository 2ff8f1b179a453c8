//! The change of commanded end-effector velocity across each chunk boundary, grouped by how the
//! condition vector moved across it (the method's smoothness analysis).
//!
//! A boundary is where a spliced chunk takes over (`splice_t` of its acceptance). The TCP of the
//! commanded joints (UR5e forward kinematics) is sampled one action step Δ before, at and after
//! it; the velocities before and after are the displacements over those steps, in mm per step,
//! and the jump is the norm of their difference. The condition moved "not at all" when no
//! material probability changed by more than `still_below`, "within" when it moved but the most
//! probable material stayed, and "switched" when that changed.

use serde::Serialize;

use rt_core::kinematics::Ur5eKinematics;

use crate::logger::event_kind;
use crate::recorded::{RecordedChunk, RecordedRun, RecordedTicks};

/// How the condition vector moved across a boundary.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ConditionChange {
    /// No material probability moved by more than the threshold.
    Still,
    /// It moved, the most probable material stayed.
    Within,
    /// The most probable material changed.
    Switched,
}

/// One chunk boundary.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Boundary {
    /// When the new chunk took over, s.
    pub t: f64,
    /// The chunk tracked before.
    pub seq_before: u64,
    /// The chunk that took over.
    pub seq_after: u64,
    /// |v_after − v_before| of the commanded TCP, mm per action step.
    pub jump_mm_per_step: f64,
    /// Largest change of a material probability.
    pub condition_shift: f64,
    /// Its class.
    pub change: ConditionChange,
}

/// Mean and standard error of a group.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct GroupStats {
    /// Boundaries in the group.
    pub n: usize,
    /// Mean jump, mm per step (0 when empty).
    pub mean: f64,
    /// Standard error of the mean (0 with fewer than 2).
    pub standard_error: f64,
}

impl GroupStats {
    /// Of `values`.
    pub fn of(values: &[f64]) -> Self {
        let n = values.len();
        if n == 0 {
            return Self::default();
        }
        let mean = values.iter().sum::<f64>() / n as f64;
        let standard_error = if n < 2 {
            0.0
        } else {
            let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
            (var / n as f64).sqrt()
        };
        Self {
            n,
            mean,
            standard_error,
        }
    }
}

/// The boundary analysis over one or more runs.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BoundaryReport {
    /// The threshold below which a condition counts as still.
    pub still_below: f64,
    /// Condition did not move.
    pub still: GroupStats,
    /// Moved within the same most probable material.
    pub within: GroupStats,
    /// The most probable material changed.
    pub switched: GroupStats,
    /// Every boundary.
    pub boundaries: Vec<Boundary>,
}

/// Commanded joints at trajectory time `t` (the clock `splice_t` and the action spacing are
/// on), linearly interpolated between ticks (None outside).
fn commanded_at(ticks: &RecordedTicks, t: f64) -> Option<[f64; 6]> {
    let tt = &ticks.t_traj;
    let i = tt.partition_point(|x| *x < t);
    if i == 0 || i >= tt.len() {
        return (i < tt.len() && tt[i] == t).then(|| ticks.commanded[i]);
    }
    let (t0, t1) = (tt[i - 1], tt[i]);
    let w = if t1 > t0 { (t - t0) / (t1 - t0) } else { 1.0 };
    let (a, b) = (ticks.commanded[i - 1], ticks.commanded[i]);
    Some(std::array::from_fn(|j| a[j] + w * (b[j] - a[j])))
}

fn argmax(v: &[f64]) -> usize {
    v.iter()
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(b.1))
        .map_or(0, |(i, _)| i)
}

/// The boundaries of `run`: every accepted chunk that replaced another one whose condition is
/// recorded, with a full action step of ticks on either side.
pub fn boundaries(run: &RecordedRun, still_below: f64) -> Vec<Boundary> {
    let kin = Ur5eKinematics::new(run.info.tool_offset);
    let m = run.info.materials.len().max(1);
    let chunk = |seq: u64| -> Option<&RecordedChunk> { run.chunks.iter().find(|c| c.seq == seq) };
    let mut out = vec![];
    let mut previous: Option<u64> = None;
    for e in run.events.iter().filter(|e| e.kind == event_kind::ACCEPTED) {
        let (Some(seq), Some(t_b)) = (e.seq, e.splice_t) else {
            continue;
        };
        let before = previous.replace(seq);
        let Some(before) = before else { continue };
        let (Some(old), Some(new)) = (chunk(before), chunk(seq)) else {
            continue;
        };
        let dt = new.dt_s;
        if !(dt.is_finite() && dt > 0.0) || old.condition.len() < m || new.condition.len() < m {
            continue;
        }
        let (Some(q0), Some(q1), Some(q2)) = (
            commanded_at(&run.ticks, t_b - dt),
            commanded_at(&run.ticks, t_b),
            commanded_at(&run.ticks, t_b + dt),
        ) else {
            continue;
        };
        let (p0, p1, p2) = (kin.tcp(&q0), kin.tcp(&q1), kin.tcp(&q2));
        let jump = ((p2 - p1) - (p1 - p0)).norm() * 1e3;
        let (a, b) = (&old.condition[..m], &new.condition[..m]);
        let shift = a
            .iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f64::max);
        let change = if argmax(a) != argmax(b) {
            ConditionChange::Switched
        } else if shift <= still_below {
            ConditionChange::Still
        } else {
            ConditionChange::Within
        };
        out.push(Boundary {
            t: t_b,
            seq_before: before,
            seq_after: seq,
            jump_mm_per_step: jump,
            condition_shift: shift,
            change,
        });
    }
    out
}

/// Groups `boundaries` by their condition change.
pub fn report(boundaries: Vec<Boundary>, still_below: f64) -> BoundaryReport {
    let of = |c: ConditionChange| {
        GroupStats::of(
            &boundaries
                .iter()
                .filter(|b| b.change == c)
                .map(|b| b.jump_mm_per_step)
                .collect::<Vec<_>>(),
        )
    };
    BoundaryReport {
        still_below,
        still: of(ConditionChange::Still),
        within: of(ConditionChange::Within),
        switched: of(ConditionChange::Switched),
        boundaries,
    }
}
