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
