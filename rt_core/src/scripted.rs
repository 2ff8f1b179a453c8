//! A scripted chunk source, for runs and tests without the ML worker (and for the fault suite):
//! every 100 ms
//! it reads the servo's latest status and sends a 16-action chunk (Δ = 50 ms) of one smooth wave,
//! validated like any worker's chunk. The wave is anchored where the arm holds when tracking
//! (re)starts, and then followed as one absolute trajectory, as a policy's targets would be.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;

use crate::chunk::{self, ACTION_DIM, Chunk, ChunkRules};
use crate::limiter::Limits;
use crate::rings::WorkerRings;
use crate::telemetry::{ServoState, ServoStatus};
use crate::{JOINTS, Joints};

/// Counters of the scripted source.
#[derive(Debug, Default)]
pub struct SourceStats {
    /// Chunks sent.
    pub sent: AtomicU64,
    /// Chunks refused by validation (never sent).
    pub invalid: AtomicU64,
    /// Chunks refused by a full ring.
    pub ring_full: AtomicU64,
}

/// The wave's offset from its anchor at time `t`, rad.
fn wave(t: f64) -> Joints {
    std::array::from_fn(|i| {
        let w = 0.9 + 0.25 * i as f64;
        0.25 * (w * t).sin()
    })
}

/// The scripted policy: one smooth wave, anchored where the arm holds when tracking (re)starts.
#[derive(Debug, Clone, Default)]
pub struct ScriptedPolicy {
    seq: u64,
    anchor: Option<Joints>,
}

impl ScriptedPolicy {
    /// Action spacing, s.
    pub const DT: f64 = 0.05;
    /// Interval between chunks, s.
    pub const EVERY: Duration = Duration::from_millis(100);

    /// A policy that has sent nothing yet.
    pub fn new() -> Self {
        Self::default()
    }

    /// Sequence number of the last chunk made.
    pub fn last_seq(&self) -> u64 {
        self.seq
    }

    /// The next chunk for `status` (16 actions at [`Self::DT`], observation = the status time),
    /// or `None` while the servo is not armed.
    pub fn next_chunk(&mut self, status: &ServoStatus) -> Option<Chunk> {
        if !matches!(
            status.state,
            ServoState::Holding | ServoState::Tracking | ServoState::Stopping
        ) {
            return None;
        }
        if status.state != ServoState::Tracking || self.anchor.is_none() {
            // (Re)start: the wave passes through the held pose now.
            let d = wave(status.t);
            self.anchor = Some(std::array::from_fn(|i| status.cmd_q[i] - d[i]));
        }
        let anchor = self.anchor?;
        self.seq += 1;
        let mut rows = [[0.0; ACTION_DIM]; 16];
        for (k, row) in rows.iter_mut().enumerate() {
            let t = status.t + (k as f64 + 1.0) * Self::DT;
            let d = wave(t);
            for i in 0..JOINTS {
                row[i] = anchor[i] + d[i];
            }
            row[JOINTS] = 0.5 + 0.4 * (0.5 * t).sin();
        }
        Some(
            Chunk::from_actions(self.seq, status.t, Self::DT, &rows)
                .expect("16 actions of 7 values"),
        )
    }
}

/// Runs the source until `stop` is set.
pub fn spawn(
    mut rings: WorkerRings,
    rules: ChunkRules,
    limits: Limits,
    stop: Arc<AtomicBool>,
    stats: Arc<SourceStats>,
) -> std::thread::JoinHandle<()> {
    std::thread::Builder::new()
        .name("dlo-servo-source".into())
        .spawn(move || {
            let mut policy = ScriptedPolicy::new();
            let mut latest: Option<ServoStatus> = None;
            while !stop.load(Ordering::Relaxed) {
                if let Some(s) = rings.latest_status() {
                    latest = Some(s);
                }
                if let Some(status) = latest
                    && let Some(c) = policy.next_chunk(&status)
                {
                    match chunk::validate(&c, &rules, &limits, status.t, &status.cmd_q) {
                        Ok(()) => match rings.chunks.send(c) {
                            Ok(()) => stats.sent.fetch_add(1, Ordering::Relaxed),
                            Err(_) => stats.ring_full.fetch_add(1, Ordering::Relaxed),
                        },
                        Err(e) => {
                            tracing::warn!("scripted source: chunk {} invalid: {e}", c.seq);
                            stats.invalid.fetch_add(1, Ordering::Relaxed)
                        }
                    };
                }
                std::thread::sleep(ScriptedPolicy::EVERY);
            }
        })
        .expect("spawn source thread")
}
