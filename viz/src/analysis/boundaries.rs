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
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize)]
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
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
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

/// The commanded joints over an episode, by trajectory time (the clock `splice_t` and the
/// action spacing are on): what the boundary analysis samples.
#[derive(Debug, Clone, Copy)]
pub struct CommandTrack<'a> {
    /// Trajectory time of each tick, s, increasing.
    pub t_traj: &'a [f64],
    /// Commanded joints of each tick, rad.
    pub commanded: &'a [[f64; 6]],
}

impl CommandTrack<'_> {
    /// Commanded joints at trajectory time `t`, linearly interpolated between ticks (None
    /// outside).
    fn at(&self, t: f64) -> Option<[f64; 6]> {
        let tt = self.t_traj;
        let i = tt.partition_point(|x| *x < t);
        if i == 0 || i >= tt.len() {
            return (i < tt.len() && tt[i] == t).then(|| self.commanded[i]);
        }
        let (t0, t1) = (tt[i - 1], tt[i]);
        let w = if t1 > t0 { (t - t0) / (t1 - t0) } else { 1.0 };
        let (a, b) = (self.commanded[i - 1], self.commanded[i]);
        Some(std::array::from_fn(|j| a[j] + w * (b[j] - a[j])))
    }
}

/// What the analysis needs of one chunk: its action spacing and its condition's material part.
#[derive(Debug, Clone, Copy)]
pub struct ChunkCondition<'a> {
    /// Action spacing, s.
    pub dt_s: f64,
    /// Material probabilities of its condition.
    pub material: &'a [f64],
}

fn argmax(v: &[f64]) -> usize {
    v.iter()
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(b.1))
        .map_or(0, |(i, _)| i)
}

/// The boundaries of one episode: `accepted` is every accepted chunk as (sequence number,
/// splice time) in order; each that replaced another one whose condition `chunk` knows, with a
/// full action step of `track` on either side, is one boundary. `materials` is the width of
/// the conditions' material part; a TCP `tool_offset` from the flange.
pub fn boundaries_of<'a>(
    track: CommandTrack<'_>,
    accepted: impl IntoIterator<Item = (u64, f64)>,
    chunk: impl Fn(u64) -> Option<ChunkCondition<'a>>,
    materials: usize,
    tool_offset: [f64; 3],
    still_below: f64,
) -> Vec<Boundary> {
    let kin = Ur5eKinematics::new(tool_offset);
    let m = materials.max(1);
    let mut out = vec![];
    let mut previous: Option<u64> = None;
    for (seq, t_b) in accepted {
        let Some(before) = previous.replace(seq) else {
            continue;
        };
        let (Some(old), Some(new)) = (chunk(before), chunk(seq)) else {
            continue;
        };
        let dt = new.dt_s;
        if !(dt.is_finite() && dt > 0.0) || old.material.len() < m || new.material.len() < m {
            continue;
        }
        let (Some(q0), Some(q1), Some(q2)) =
            (track.at(t_b - dt), track.at(t_b), track.at(t_b + dt))
        else {
            continue;
        };
        let (p0, p1, p2) = (kin.tcp(&q0), kin.tcp(&q1), kin.tcp(&q2));
        let jump = ((p2 - p1) - (p1 - p0)).norm() * 1e3;
        let (a, b) = (&old.material[..m], &new.material[..m]);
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

/// The boundaries of a recorded `run`: every accepted chunk that replaced another one whose
/// condition is recorded, with a full action step of ticks on either side.
pub fn boundaries(run: &RecordedRun, still_below: f64) -> Vec<Boundary> {
    let chunk = |seq: u64| -> Option<ChunkCondition<'_>> {
        run.chunks
            .iter()
            .find(|c: &&RecordedChunk| c.seq == seq)
            .map(|c| ChunkCondition {
                dt_s: c.dt_s,
                material: &c.condition,
            })
    };
    let accepted = run
        .events
        .iter()
        .filter(|e| e.kind == event_kind::ACCEPTED)
        .filter_map(|e| Some((e.seq?, e.splice_t?)));
    boundaries_of(
        track_of(&run.ticks),
        accepted,
        chunk,
        run.info.materials.len(),
        run.info.tool_offset,
        still_below,
    )
}

fn track_of(ticks: &RecordedTicks) -> CommandTrack<'_> {
    CommandTrack {
        t_traj: &ticks.t_traj,
        commanded: &ticks.commanded,
    }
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
