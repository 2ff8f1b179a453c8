//! What the servo hands on besides joint targets: the rate-limited gripper target, the status with
//! the committed prefix the worker conditions on, and the drop-and-count telemetry ring.

mod common;

use common::*;
use ringbuf::traits::Consumer;
use rt_core::chunk::ACTION_DIM;
use rt_core::telemetry::ServoState;

#[test]
fn gripper_target_is_rate_limited() {
    let config = sim_config();
    let mut h = Harness::new(&config);
    h.arm();
    let now = h.now();
    let home = rt_core::robot::virtual_ur5e::VirtualUr5e::home();
    // Gripper from 0 to fully closed at once.
    let mut rows = [[0.0; ACTION_DIM]; 16];
    for r in rows.iter_mut() {
        r[..6].copy_from_slice(&home);
        r[6] = 1.0;
    }
    h.worker
        .chunks
        .send(rt_core::chunk::Chunk::from_actions(1, now, 0.05, &rows).unwrap())
        .unwrap();
    h.run_for(0.7);
    let rate = config.servo.limits.gripper_rate * config.servo.period_s;
    let g: Vec<f64> = h.outputs.iter().map(|o| o.gripper).collect();
    assert!(
        g.windows(2).all(|w| (w[1] - w[0]).abs() <= rate + 1e-12),
        "gripper stepped faster than its rate"
    );
    assert!(
        (g.last().unwrap() - 1.0).abs() < 1e-9,
        "gripper reached its target: {}",
        g.last().unwrap()
    );
    // Full stroke at 2/s takes 0.5 s, not less.
    let first_full = g.iter().position(|&x| x >= 1.0 - 1e-9).unwrap();
    assert!(first_full as f64 * config.servo.period_s >= 0.5 - 0.01);
}

#[test]
fn arming_keeps_a_closed_gripper_closed_until_a_chunk_moves_it() {
    // A servo started with the gripper's measured position (closed on a DLO) commands that
    // position while it holds, instead of opening the fingers on arming.
    let config = sim_config();
    let robot = rt_core::robot::virtual_ur5e::VirtualUr5e::new(
        rt_core::robot::virtual_ur5e::VirtualUr5e::home(),
        config.servo.period_s,
        100.0,
    );
    let params = rt_core::servo::ServoParams::from_config(&config.servo).starting_gripper(1.0);
    let mut h = Harness::with_params(&config, robot, params);
    h.arm();
    h.run_for(0.5);
    assert_eq!(h.servo.state(), ServoState::Holding);
    assert!(h.outputs.iter().all(|o| o.gripper == 1.0), "held closed");
    // Out-of-range or unknown positions start open, as before.
    let p = rt_core::servo::ServoParams::from_config(&config.servo);
    assert_eq!(p.starting_gripper(f64::NAN).initial_gripper, 0.0);
    assert_eq!(p.starting_gripper(3.0).initial_gripper, 1.0);
    assert_eq!(p.initial_gripper, 0.0);
}

#[test]
fn status_carries_the_committed_prefix_on_the_chunk_grid() {
    let config = sim_config();
    let mut h = Harness::new(&config);
    h.arm();
    let mut src = wave_source(h.now());
    h.run_with_source(1.0, 0.1, &mut src);
    assert_eq!(h.servo.state(), ServoState::Tracking);
    let s = h
        .worker
        .latest_status()
        .expect("status published every tick");
    assert_eq!(s.state, ServoState::Tracking);
    assert!((s.commit_until - (s.t + config.servo.commit_horizon_s)).abs() < 1e-12);
    assert_eq!(s.prefix_dt, 0.05);
    assert!(s.prefix_len >= 10, "prefix of {} samples", s.prefix_len);
    assert!(s.last_seq > 0);
    // The prefix is the reference the servo follows: it agrees with the policy's own wave.
    let f = wave(h.telemetry[0].t - 0.002);
    for k in 0..4 {
        let t = s.prefix_t0 + k as f64 * s.prefix_dt;
        let want = f(t);
        for i in 0..6 {
            assert!(
                (s.prefix[k][i] - want[i]).abs() < 0.01,
                "prefix {k} joint {i}: {} vs {}",
                s.prefix[k][i],
                want[i]
            );
        }
    }
}

#[test]
fn a_lagging_logger_costs_the_servo_nothing_and_is_counted() {
    let config = sim_config();
    let mut h = Harness::new(&config);
    h.arm();
    // Nobody drains telemetry for 10 s (the harness normally does): the ring (4096) overflows.
    let mut src = wave_source(h.now());
    let n = 5000;
    for k in 0..n {
        if k % 50 == 0 {
            let pose = h.servo.commanded().map(|s| s.q);
            if let Some(c) = src(h.now(), &pose) {
                let _ = h.worker.chunks.send(c);
            }
        }
        let fb = rt_core::robot::RobotBackend::receive(&mut h.robot).unwrap();
        let out = h.servo.tick(&fb);
        rt_core::robot::RobotBackend::send(&mut h.robot, &out).unwrap();
    }
    let dropped = h
        .logger
        .drops
        .telemetry
        .load(std::sync::atomic::Ordering::Relaxed);
    let mut kept = 0;
    while h.logger.telemetry.try_pop().is_some() {
        kept += 1;
    }
    assert_eq!(
        kept + dropped,
        n as u64,
        "every tick either kept or counted as dropped"
    );
    assert!(dropped > 0);
    assert_eq!(h.servo.state(), ServoState::Tracking);
}

#[test]
fn dead_reckoning_reserve_shrinks_the_planning_box() {
    let config = sim_config();
    let p = rt_core::servo::ServoParams::from_config(&config.servo);
    let r = p.reserve_dead_reckoning(10);
    for (a, b) in p.limits.axes.iter().zip(&r.limits.axes) {
        let reserve = 10.0 * 0.002 * a.v_max;
        assert!(
            (b.q_min - (a.q_min + reserve)).abs() < 1e-12
                && (b.q_max - (a.q_max - reserve)).abs() < 1e-12
        );
    }
    // A pose inside the configured box but inside the reserve cannot be armed from.
    let mut q = rt_core::robot::virtual_ur5e::VirtualUr5e::home();
    q[2] = config.servo.limits.position_max[2] - 0.01;
    let limiter = rt_core::limiter::Limiter::new(r.limits);
    assert!(limiter.check_pose(&q).is_err());
    assert!(
        rt_core::limiter::Limiter::new(p.limits)
            .check_pose(&q)
            .is_ok()
    );
}
