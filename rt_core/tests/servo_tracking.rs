//! The servo follows a stream of chunks smoothly, inside every limit, and splices without jumps.

mod common;

use common::*;
use rt_core::telemetry::ServoState;

#[test]
fn tracks_a_chunk_stream_within_limits() {
    let config = sim_config();
    let mut h = Harness::new(&config);
    h.arm();
    assert_eq!(h.servo.state(), ServoState::Holding);
    let t0 = h.now();
    let mut src = wave_source(t0);
    h.run_with_source(10.0, 0.1, &mut src);
    let c = h.servo.counters();
    assert_eq!(
        h.servo.state(),
        ServoState::Tracking,
        "{:?}",
        h.events.last()
    );
    assert!(c.chunks_accepted >= 95, "{c:?}");
    assert_eq!(c.starvations, 0);
    assert_eq!(c.faults, 0, "{:?}", h.faults());
    assert_eq!(h.robot.safety_violations, 0);
    // After the first second the command follows the policy's trajectory closely.
    let f = wave(t0);
    let mut worst: f64 = 0.0;
    for tel in h.telemetry.iter().filter(|t| t.t > t0 + 1.0) {
        let want = f(tel.t);
        for i in 0..6 {
            worst = worst.max((tel.cmd_q[i] - want[i]).abs());
        }
    }
    assert!(worst < 0.01, "worst tracking error {worst} rad");
}

/// A reference the joints cannot follow (waypoints jumping ±0.02 rad every 50 ms need ~80 rad/s²
/// against a 5 rad/s² limit, as a random-initialised policy produces) must not make the command
/// wander off: the limiter saturates, and the tracker must not integrate that into drift.
#[test]
fn an_infeasible_zigzag_reference_is_followed_without_drift() {
    let config = sim_config();
    let mut h = Harness::new(&config);
    h.arm();
    let home = h.servo.commanded().map(|s| s.q);
    let mut x: u64 = 0x2545_F491_4F6C_DD1D;
    let mut next = move || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        (x >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
    };
    let mut seq = 0;
    let mut src = move |now: f64, _pose: &rt_core::Joints| {
        seq += 1;
        let jitter: Vec<[f64; 6]> = (0..15)
            .map(|_| std::array::from_fn(|_| 0.02 * next()))
            .collect();
        Some(chunk_from(seq, now, 0.05, 15, |t| {
            let k = (((t - now) / 0.05).round() as usize).clamp(1, 15) - 1;
            std::array::from_fn(|i| home[i] + jitter[k][i])
        }))
    };
    h.run_with_source(10.0, 0.3, &mut src);
    assert_eq!(h.servo.counters().faults, 0, "{:?}", h.faults());
    let mut worst: f64 = 0.0;
    for tel in &h.telemetry {
        for i in 0..6 {
            worst = worst.max((tel.cmd_q[i] - home[i]).abs());
        }
    }
    // The waypoints stay within 0.02 rad of home; the command may smooth and lag, not wander.
    assert!(
        worst < 0.04,
        "command wandered {worst:.3} rad from the waypoints' box"
    );
}

/// A requested stop brakes to a hold within the limits without counting as starvation, holds
/// past the starvation timeout without faulting, and the next chunk is followed again.
#[test]
fn a_requested_stop_brakes_to_a_hold_that_is_neither_starvation_nor_fault() {
    let config = sim_config();
    let mut h = Harness::new(&config);
    h.arm();
    let t0 = h.now();
    let mut src = wave_source(t0);
    h.run_with_source(2.0, 0.1, &mut src);
    assert_eq!(h.servo.state(), ServoState::Tracking);
    h.requests.send(rt_core::rings::ServoRequest::Stop).unwrap();
    h.step();
    assert_eq!(h.servo.state(), ServoState::Stopping);
    h.run_for(3.0 * config.servo.starvation_timeout_s);
    assert_eq!(h.servo.state(), ServoState::Holding);
    let c = h.servo.counters();
    assert_eq!((c.starvations, c.faults), (0, 0), "{:?}", h.faults());
    assert!(h.servo.commanded().iter().all(|s| s.is_rest()));
    // Tracking resumes with the next chunk, from the held pose.
    let pose = h.servo.commanded().map(|s| s.q);
    let now = h.now();
    let c = chunk_from(1000, now, 0.05, 16, |_| pose);
    h.worker.chunks.send(c).unwrap();
    h.step();
    assert_eq!(h.servo.state(), ServoState::Tracking);
}
