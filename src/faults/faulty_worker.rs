//! The fault suite's chunk source: the scripted policy, pushing straight into the chunk ring
//! (the servo's own checks must act), with the faults a scenario switches on while it runs.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Instant;

use rt_core::chunk::Chunk;
use rt_core::rings::WorkerRings;
use rt_core::scripted::ScriptedPolicy;

use super::scenarios::Poison;

/// The switches a scenario flips on the running worker.
#[derive(Debug, Default)]
pub(super) struct WorkerControl {
    /// Send nothing until then.
    pub(super) stall_until: Option<Instant>,
    /// Panic on the next cycle.
    pub(super) panic: bool,
    /// Send this bad chunk once.
    pub(super) poison: Option<Poison>,
    /// Send this many chunks at once, once.
    pub(super) burst: usize,
    /// Flip the material condition on every chunk from now on.
    pub(super) flip: bool,
}

/// Starts the faulty worker on `rings` until `stop`.
pub(super) fn spawn(
    mut rings: WorkerRings,
    stop: Arc<AtomicBool>,
    control: Arc<Mutex<WorkerControl>>,
) -> std::io::Result<JoinHandle<()>> {
    std::thread::Builder::new()
        .name("faulty-worker".into())
        .spawn(move || {
            let mut policy = ScriptedPolicy::new();
            let mut latest = None;
            let mut flip = false;
            while !stop.load(Ordering::Relaxed) {
                std::thread::sleep(ScriptedPolicy::EVERY);
                if let Some(s) = rings.latest_status() {
                    latest = Some(s);
                }
                let mut ctl = control.lock().unwrap();
                if ctl.panic {
                    panic!("injected panic in the worker thread");
                }
                if ctl.stall_until.is_some_and(|u| Instant::now() < u) {
                    continue;
                }
                let Some(status) = latest else { continue };
                let n = std::mem::take(&mut ctl.burst).max(1);
                for _ in 0..n {
                    let Some(mut c) = policy.next_chunk(&status) else {
                        continue;
                    };
                    if ctl.flip {
                        flip = !flip;
                        c.condition.material = if flip {
                            [1.0, 0.0, 0.0, 0.0]
                        } else {
                            [0.0, 0.0, 0.0, 1.0]
                        };
                    }
                    if let Some(p) = ctl.poison.take() {
                        c = poisoned(c, p, policy.last_seq() - 1);
                    }
                    // A faulty worker pushes straight into the ring: the servo's own checks act.
                    let _ = rings.chunks.send(c);
                }
            }
        })
}

/// `c` turned into the bad chunk `p` (`last_seq`: the last sequence number sent).
fn poisoned(mut c: Chunk, p: Poison, last_seq: u64) -> Chunk {
    match p {
        Poison::Nan => c.actions[5][2] = f64::NAN,
        Poison::PosInf => c.actions[9][0] = f64::INFINITY,
        Poison::OutsideBox => c.actions[8][2] = 3.5,
        Poison::FarFromPose => (0..c.len).for_each(|k| c.actions[k][0] += 1.0),
        Poison::AllPast => {
            // Recent enough to pass the age check, but every action already due.
            c.t_obs -= 0.45;
            c.dt = 0.02;
        }
        Poison::OutOfOrder => c.seq = last_seq.saturating_sub(3),
        Poison::Duplicate => c.seq = last_seq,
    }
    c
}
