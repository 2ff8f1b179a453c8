//! What the chunk-boundary analysis needs of an episode: the commanded joints of every servo
//! tick on the trajectory clock, each tracked chunk's condition (material probabilities), and
//! where each accepted chunk was spliced in. The lock-step harness builds it from its kept
//! telemetry; the supervisor keeps one while a real-clock trial runs; both give the same
//! [`Boundary`] list (`viz::analysis::boundaries`).

use std::collections::BTreeMap;

use rt_core::telemetry::{ServoEvent, ServoState, TickTelemetry};
use viz::analysis::boundaries::{self, Boundary};

/// The commanded track, the conditions and the splices of one episode.
#[derive(Debug, Clone, Default)]
pub struct CommandLog {
    t_traj: Vec<f64>,
    commanded: Vec<[f64; 6]>,
    conditions: BTreeMap<u64, Vec<f64>>,
    accepted: Vec<(u64, f64)>,
}

impl CommandLog {
    /// The log of telemetry and events kept in full (the lock-step harness's).
    pub fn of(telemetry: &[TickTelemetry], events: &[ServoEvent]) -> Self {
        let mut log = Self::default();
        for t in telemetry {
            log.tick(t);
        }
        for e in events {
            log.event(e);
        }
        log
    }

    /// Adds one servo tick.
    pub fn tick(&mut self, t: &TickTelemetry) {
        self.t_traj.push(t.t_traj);
        self.commanded.push(t.cmd_q);
        if t.state == ServoState::Tracking {
            self.conditions
                .entry(t.chunk_seq)
                .or_insert_with(|| t.condition.material.iter().map(|&p| p as f64).collect());
        }
    }

    /// Adds one servo event (only accepted chunks matter here).
    pub fn event(&mut self, e: &ServoEvent) {
        if let ServoEvent::ChunkAccepted { seq, splice_t, .. } = e {
            self.accepted.push((*seq, *splice_t));
        }
    }

    /// Every chunk boundary: the commanded TCP velocity's change across it and how the
    /// condition moved; `action_dt` is the policy's action spacing.
    pub fn boundaries(&self, action_dt: f64, tool_offset: [f64; 3]) -> Vec<Boundary> {
        boundaries::boundaries_of(
            boundaries::CommandTrack {
                t_traj: &self.t_traj,
                commanded: &self.commanded,
            },
            self.accepted.iter().copied(),
            |seq| {
                self.conditions
                    .get(&seq)
                    .map(|m| boundaries::ChunkCondition {
                        dt_s: action_dt,
                        material: m,
                    })
            },
            rt_core::contract::MATERIALS,
            tool_offset,
            viz::analysis::Settings::default().still_below,
        )
    }
}
