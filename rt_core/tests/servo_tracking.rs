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

/// The speed slider (`docs/ur_link.md` §3: the trajectory clock scales with the slider): lowered to
/// 30 %, the motion runs at 30 % of its speed and the command still follows the policy's
/// trajectory in trajectory time; at 0 the arm comes to rest and waits without starving or
/// faulting; back at 100 % it goes on where it stopped, without falling behind.
#[test]
fn a_lowered_speed_slider_slows_the_motion_instead_of_building_tracking_error() {
    use rt_core::robot::virtual_ur5e::InjectedFault;
    let config = sim_config();
    let mut h = Harness::new(&config);
    h.arm();
    let t0 = h.servo.trajectory_time();
    let f = wave(t0);
    let mut src = wave_source(t0);
    let peak_speed = |h: &Harness, from: usize| {
        h.telemetry[from..]
            .iter()
            .flat_map(|t| t.cmd_v)
            .fold(0.0f64, |m, v| m.max(v.abs()))
    };
    let worst_error = |h: &Harness, from: usize| {
        h.telemetry[from..]
            .iter()
            .flat_map(|t| {
                let want = f(t.t_traj);
                (0..6).map(move |i| (t.cmd_q[i] - want[i]).abs())
            })
            .fold(0.0f64, f64::max)
    };
    let worst_lag = |h: &Harness, from: usize| {
        h.telemetry[from..]
            .iter()
            .flat_map(|t| (0..6).map(move |i| (t.cmd_q[i] - t.measured_q[i]).abs()))
            .fold(0.0f64, f64::max)
    };

    h.run_with_source(4.0, 0.1, &mut src);
    let full = h.telemetry.len() - 1000;
    let (full_speed, full_lag) = (peak_speed(&h, full), worst_lag(&h, full));
    assert!(full_speed > 0.2, "the wave moves ({full_speed} rad/s)");

    h.robot.inject(InjectedFault::SpeedScale(0.3));
    let slow_from = h.telemetry.len();
    let tau_before = h.servo.trajectory_time();
    h.run_with_source(6.0, 0.1, &mut src);
    let tau_advance = h.servo.trajectory_time() - tau_before;
    assert!(
        (tau_advance - 0.3 * 6.0).abs() < 0.01,
        "trajectory time advanced {tau_advance} s in 6 s at 30 %"
    );
    // Once the slow-down has settled (1 s), the speed is the slider's share of the full one.
    let settled = slow_from + 500;
    let slow_speed = peak_speed(&h, settled);
    assert!(
        slow_speed < 0.35 * full_speed && slow_speed > 0.15 * full_speed,
        "peak speed {slow_speed} at 30 % against {full_speed} at 100 %"
    );
    let err = worst_error(&h, settled);
    assert!(
        err < 0.01,
        "command off the trajectory by {err} rad at 30 %"
    );
    let lag = worst_lag(&h, slow_from);
    assert!(
        lag < 1.5 * full_lag + 1e-3,
        "the robot lagged {lag} rad behind the command at 30 % ({full_lag} at 100 %)"
    );

    h.robot.inject(InjectedFault::SpeedScale(0.0));
    let paused_from = h.telemetry.len();
    let tau_paused = h.servo.trajectory_time();
    let timeout = h.params.starvation_timeout;
    h.run_with_source(timeout + 2.0, 0.1, &mut src);
    assert_eq!(
        h.servo.trajectory_time(),
        tau_paused,
        "the clock stood still"
    );
    assert_eq!(h.servo.state(), ServoState::Tracking);
    let last = h.telemetry.last().unwrap();
    assert!(
        last.cmd_v.iter().all(|v| v.abs() < 1e-6),
        "at rest while paused: {:?}",
        last.cmd_v
    );
    let paused_err = h.telemetry[paused_from..]
        .iter()
        .flat_map(|t| (0..6).map(move |i| (t.cmd_q[i] - last.cmd_q[i]).abs()))
        .fold(0.0f64, f64::max);
    let v_pause = h.telemetry[paused_from - 1]
        .cmd_v
        .iter()
        .fold(0.0f64, |m, v| m.max(v.abs()));
    let stopped_in = h.telemetry[paused_from..]
        .iter()
        .position(|t| t.cmd_v.iter().all(|v| v.abs() < 1e-6))
        .unwrap() as f64
        * h.params.limits.period;
    // It stops about where the reference stood still: within 0.1 s of travel, within 1 s.
    assert!(
        paused_err < 0.1 * v_pause && stopped_in < 1.0,
        "coasted {paused_err} rad in {stopped_in} s from {v_pause} rad/s after the pause"
    );

    h.robot.inject(InjectedFault::SpeedScale(1.0));
    let resumed = h.telemetry.len();
    let accepted = h.servo.counters().chunks_accepted;
    h.run_with_source(3.0, 0.1, &mut src);
    assert!(h.servo.counters().chunks_accepted > accepted + 20);
    // The scale ramps up (SPEED_SCALE_RAMP): without the ramp the command fell 0.13 rad
    // behind the trajectory right after the resume.
    let err = worst_error(&h, resumed);
    assert!(
        err < 0.01,
        "command off the trajectory by {err} rad after resuming"
    );
    let c = h.servo.counters();
    assert_eq!(c.faults, 0, "{:?}", h.faults());
    assert_eq!(c.starvations, 0);
    assert_eq!(h.robot.safety_violations, 0);
}
