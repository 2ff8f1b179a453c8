//! Fault tests on the virtual clock: each injects one fault and asserts the servo's reaction.
//! Every streamed command in every test is checked against the limits by the harness.

mod common;

use common::*;
use rt_core::chunk::{self, ChunkError};
use rt_core::robot::virtual_ur5e::{InjectedFault, VirtualUr5e};
use rt_core::servo::OutputMode;
use rt_core::telemetry::{ArmRefusal, FaultCause, ServoEvent, ServoState};

fn tracking_harness() -> (
    Harness,
    impl FnMut(f64, &rt_core::Joints) -> Option<rt_core::chunk::Chunk>,
) {
    let config = sim_config();
    let mut h = Harness::new(&config);
    h.arm();
    let mut src = wave_source(h.now());
    h.run_with_source(2.0, 0.1, &mut src);
    assert_eq!(h.servo.state(), ServoState::Tracking);
    (h, src)
}

fn max_speed_after(h: &Harness, t: f64) -> f64 {
    h.telemetry
        .iter()
        .filter(|s| s.t >= t)
        .flat_map(|s| s.cmd_v)
        .fold(0.0, |m, v| m.max(v.abs()))
}

#[test]
fn worker_stall_of_2s_brakes_to_a_hold_then_faults_on_starvation() {
    let (mut h, _src) = tracking_harness();
    let stall_start = h.now();
    h.run_for(2.0);
    let starved = h.events.iter().find_map(|e| {
        if let ServoEvent::Starved { t } = e {
            Some(*t)
        } else {
            None
        }
    });
    let starved = starved.expect("starvation not reported");
    // The queue held 0.8 s of actions; it ran dry after that, never before.
    assert!(
        starved > stall_start + 0.5 && starved < stall_start + 0.9,
        "starved at {}",
        starved - stall_start
    );
    // Braked to a standstill within limits, then held...
    let held = h
        .telemetry
        .iter()
        .find(|t| t.t > starved && t.state == ServoState::Holding)
        .expect("never held");
    assert!(held.cmd_v.iter().all(|v| *v == 0.0));
    // ...and faulted once the starvation timeout (1 s) passed.
    assert_eq!(h.servo.state(), ServoState::Faulted);
    match h.faults().as_slice() {
        [FaultCause::Starvation { waited_s }] => {
            assert!((*waited_s - 1.0).abs() < 0.01, "{waited_s}")
        }
        other => panic!("{other:?}"),
    }
    assert_eq!(h.outputs.last().unwrap().mode, OutputMode::Stop);
    assert_eq!(h.robot.safety_violations, 0);
}

#[test]
fn short_stall_recovers_without_fault() {
    let (mut h, _src) = tracking_harness();
    h.run_for(1.0);
    assert!(matches!(
        h.servo.state(),
        ServoState::Holding | ServoState::Stopping
    ));
    let mut src = relative_wave_source(h.now() - 2.0, 1000);
    h.run_with_source(2.0, 0.1, &mut src);
    assert_eq!(
        h.servo.state(),
        ServoState::Tracking,
        "{:?} {:?}",
        h.faults(),
        &h.rejections()[..3.min(h.rejections().len())]
    );
    assert_eq!(h.servo.counters().faults, 0);
}

#[test]
fn chunk_with_all_actions_in_the_past_is_rejected_and_tracking_continues() {
    let (mut h, _src) = tracking_harness();
    let now = h.now();
    // Observed 0.9 s ago: the last action was due 0.1 s ago.
    let late = chunk_from(1000, now - 0.9, 0.05, 16, wave(now - 3.0));
    let mut rules = h.params.rules;
    rules.max_age = 5.0;
    assert!(matches!(
        chunk::check_basic(&late, &rules, &h.params.limits, now),
        Err(ChunkError::AllActionsPast { .. })
    ));
    h.worker.chunks.send(late).unwrap();
    h.step();
    assert!(matches!(
        h.rejections().as_slice(),
        [ChunkError::TooOld { .. } | ChunkError::AllActionsPast { .. }]
    ));
    assert_eq!(h.servo.state(), ServoState::Tracking);
}

#[test]
fn nan_and_infinite_chunks_are_rejected_by_the_validator_and_again_by_the_tick() {
    let (mut h, _src) = tracking_harness();
    let now = h.now();
    let pose = h.servo.commanded().map(|s| s.q);
    for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
        let mut c = chunk_from(5000, now, 0.05, 16, wave(now - 2.0));
        c.actions[7][2] = bad;
        let err = chunk::validate(&c, &h.params.rules, &h.params.limits, now, &pose).unwrap_err();
        assert!(
            matches!(
                err,
                ChunkError::NonFinite {
                    action: 7,
                    element: 2,
                    ..
                }
            ),
            "{err:?}"
        );
        // Pushed past the validator, the tick refuses it too.
        h.worker.chunks.send(c).unwrap();
        h.step();
    }
    let r = h.rejections();
    assert_eq!(r.len(), 3, "{r:?}");
    assert!(r.iter().all(|e| matches!(e, ChunkError::NonFinite { .. })));
    assert_eq!(h.servo.state(), ServoState::Tracking);
}

#[test]
fn chunk_far_from_the_current_pose_is_rejected_never_jumped_to() {
    let config = sim_config();
    let mut h = Harness::new(&config);
    h.arm();
    let now = h.now();
    let home = VirtualUr5e::home();
    let far = chunk_from(1, now, 0.05, 16, |_| {
        let mut q = home;
        q[0] += 1.0;
        q
    });
    let pose = h.servo.commanded().map(|s| s.q);
    assert!(matches!(
        chunk::validate(&far, &h.params.rules, &h.params.limits, now, &pose),
        Err(ChunkError::FarFromPose { joint: 0, .. })
    ));
    h.worker.chunks.send(far).unwrap();
    h.run_for(0.5);
    assert!(matches!(
        h.rejections().as_slice(),
        [ChunkError::FarFromPose { joint: 0, .. }]
    ));
    assert_eq!(h.servo.state(), ServoState::Holding);
    assert!(max_speed_after(&h, now) == 0.0, "the arm moved");
}

#[test]
fn full_chunk_ring_refuses_the_new_chunk_and_the_servo_takes_the_newest_queued() {
    let config = sim_config();
    let mut h = Harness::new(&config);
    h.arm();
    let now = h.now();
    let cap = config.servo.chunk_ring_capacity as u64;
    for seq in 1..=cap {
        h.worker
            .chunks
            .send(chunk_from(seq, now, 0.05, 16, wave(now)))
            .unwrap();
    }
    let refused = h
        .worker
        .chunks
        .send(chunk_from(cap + 1, now, 0.05, 16, wave(now)))
        .unwrap_err();
    assert_eq!(refused.chunk.seq, cap + 1);
    assert_eq!(refused.capacity, cap as usize);
    assert_eq!(
        h.logger
            .drops
            .chunks_refused
            .load(std::sync::atomic::Ordering::Relaxed),
        1
    );
    h.step();
    let c = h.servo.counters();
    assert_eq!((c.chunks_accepted, c.chunks_superseded), (1, cap - 1));
    assert!(
        h.events
            .iter()
            .any(|e| matches!(e, ServoEvent::ChunkAccepted { seq, .. } if *seq == cap))
    );
    assert_eq!(h.worker.chunks.queued(), 0);
    // Older and duplicate sequence numbers are refused afterwards.
    h.worker
        .chunks
        .send(chunk_from(2, now, 0.05, 16, wave(now)))
        .unwrap();
    h.worker
        .chunks
        .send(chunk_from(cap, now, 0.05, 16, wave(now)))
        .unwrap();
    h.step();
    assert!(matches!(
        h.rejections().as_slice(),
        [
            ChunkError::StaleSequence { .. },
            ChunkError::StaleSequence { .. }
        ]
    ));
}

#[test]
fn tick_overrun_is_counted_and_the_command_advances_one_step_without_a_burst() {
    let (mut h, mut src) = tracking_harness();
    let before = *h.telemetry.last().unwrap();
    h.robot.inject(InjectedFault::SkipCycles(5));
    h.step();
    let after = *h.telemetry.last().unwrap();
    assert!(
        h.events
            .iter()
            .any(|e| matches!(e, ServoEvent::MissedCycles { count: 5, .. }))
    );
    assert_eq!(h.servo.counters().missed_cycles, 5);
    let period = h.params.limits.period;
    for i in 0..6 {
        // One tick of motion, not six: Δq = h·v of the new state.
        assert!(((after.cmd_q[i] - before.cmd_q[i]) - period * after.cmd_v[i]).abs() < 1e-12);
    }
    h.run_with_source(1.0, 0.1, &mut src);
    assert_eq!(h.servo.state(), ServoState::Tracking);
    assert_eq!(h.robot.safety_violations, 0);
}

#[test]
fn robot_safety_events_flush_the_chunks_and_fault() {
    for (fault, cause) in [
        (InjectedFault::ProtectiveStop, FaultCause::ProtectiveStop),
        (InjectedFault::EmergencyStop, FaultCause::EmergencyStop),
        (InjectedFault::ProgramStopped, FaultCause::ProgramNotRunning),
        (InjectedFault::Disconnect, FaultCause::ConnectionLost),
    ] {
        let (mut h, _src) = tracking_harness();
        let now = h.now();
        h.worker
            .chunks
            .send(chunk_from(9000, now, 0.05, 16, wave(now - 2.0)))
            .unwrap();
        h.robot.inject(fault);
        h.step();
        assert_eq!(h.servo.state(), ServoState::Faulted, "{fault:?}");
        assert_eq!(h.faults(), vec![cause]);
        assert_eq!(h.outputs.last().unwrap().mode, OutputMode::Stop);
        assert_eq!(h.worker.chunks.queued(), 0, "chunks not flushed");
        assert!(
            !h.events
                .iter()
                .any(|e| matches!(e, ServoEvent::ChunkAccepted { seq: 9000, .. }))
        );
        h.run_for(0.2);
        assert!(
            h.outputs
                .iter()
                .rev()
                .take(100)
                .all(|o| o.mode == OutputMode::Stop)
        );
    }
}

#[test]
fn blocked_arm_faults_on_tracking_deviation() {
    let (mut h, mut src) = tracking_harness();
    h.robot.inject(InjectedFault::Blocked);
    h.run_with_source(3.0, 0.1, &mut src);
    assert!(
        matches!(h.faults().as_slice(), [FaultCause::TrackingDeviation { limit, .. }] if *limit == 0.25)
    );
}

#[test]
fn nan_measurement_faults() {
    let (mut h, _src) = tracking_harness();
    h.robot.inject(InjectedFault::NanMeasurement(3));
    h.step();
    assert_eq!(h.faults(), vec![FaultCause::BadMeasurement { joint: 3 }]);
}

#[test]
fn rearm_after_a_fault_is_refused_until_the_robot_recovers_then_reseeds_from_measured() {
    let (mut h, _src) = tracking_harness();
    h.robot.inject(InjectedFault::ProtectiveStop);
    h.step();
    assert_eq!(h.servo.state(), ServoState::Faulted);
    h.arm();
    assert_eq!(h.servo.state(), ServoState::Faulted);
    assert!(h.events.iter().any(|e| matches!(
        e,
        ServoEvent::ArmRefused {
            reason: ArmRefusal::RobotNotReady(FaultCause::ProtectiveStop),
            ..
        }
    )));
    h.robot.recover();
    h.run_for(0.1);
    h.arm();
    assert_eq!(h.servo.state(), ServoState::Holding);
    assert_eq!(h.servo.fault(), None);
    let measured = h.robot.q();
    let cmd = h.servo.commanded();
    for i in 0..6 {
        assert!((cmd[i].q - measured[i]).abs() < 1e-12 && cmd[i].v == 0.0 && cmd[i].a == 0.0);
    }
    let mut src = wave_source(h.now());
    // The new stream starts where the arm is: a fresh source near home is accepted.
    h.run_with_source(2.0, 0.1, &mut src);
    assert_eq!(
        h.servo.state(),
        ServoState::Tracking,
        "{:?}",
        h.rejections()
    );
    assert_eq!(h.robot.safety_violations, 0);
}

#[test]
fn arming_outside_the_position_box_is_refused() {
    let config = sim_config();
    let mut q = VirtualUr5e::home();
    q[2] = 3.2; // elbow box is ±3.1415 in the sim profile
    let robot = VirtualUr5e::new(q, 0.002, 0.0);
    let mut h = Harness::with_robot(&config, robot);
    h.arm();
    assert_eq!(h.servo.state(), ServoState::Disarmed);
    assert!(h.events.iter().any(|e| matches!(
        e,
        ServoEvent::ArmRefused {
            reason: ArmRefusal::Pose(_),
            ..
        }
    )));
}
