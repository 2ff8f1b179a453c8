//! Zero allocations in the servo tick: a counting global allocator watches 10,000 ticks that
//! include splices, limiter activity at both boxes, rejected chunks, a full chunk ring, an
//! overrun, starvation, a starvation fault, a protective stop and two re-arms.
//!
//! Only allocations made on this test's thread while counting is switched on are counted (the
//! test binary holds this one test, so nothing else runs beside it).

use dlo_config::{Config, Profile};
use ringbuf::traits::Consumer;
use rt_core::chunk::{ACTION_DIM, Chunk};
use rt_core::limiter::ActiveLimits;
use rt_core::rings::{RingSizes, Rings, ServoRequest};
use rt_core::robot::RobotBackend;
use rt_core::robot::virtual_ur5e::{InjectedFault, VirtualUr5e};
use rt_core::servo::{Servo, ServoParams};
use rt_core::telemetry::{ServoEvent, ServoState};
use rt_core::{JOINTS, Joints};

#[path = "support/counting_alloc.rs"]
mod counting_alloc;

/// A chunk of 16 actions at Δ = 50 ms, a wave from `pose` kept inside home ± 0.24 rad, built on
/// the stack.
fn chunk(seq: u64, now: f64, pose: &Joints, amp: f64) -> Chunk {
    let home = VirtualUr5e::home();
    let mut rows = [[0.0; ACTION_DIM]; 16];
    for (k, row) in rows.iter_mut().enumerate() {
        let t = (k + 1) as f64 * 0.05;
        for i in 0..JOINTS {
            let w = 1.5 + 0.3 * i as f64;
            let q = pose[i] + amp * ((w * (now + t)).sin() - (w * now).sin());
            // Clamped just inside the 0.25 rad box: the motion runs into its edge at speed, so
            // braking ahead has to act.
            row[i] = q.clamp(home[i] - 0.249, home[i] + 0.249);
        }
        row[JOINTS] = 0.5;
    }
    Chunk::from_actions(seq, now, 0.05, &rows).unwrap()
}

#[test]
fn ten_thousand_ticks_allocate_nothing() {
    let mut config = Config::builtin(Profile::Sim);
    let home = VirtualUr5e::home();
    // Tight boxes so that braking ahead and the workspace limiter act during the run.
    rt_core::limiter::boxes_around(&mut config.servo, &home, &[0.25; JOINTS], &[0.06; 3]);
    let rings = Rings::new(RingSizes::with_chunks(config.servo.chunk_ring_capacity));
    let mut servo = Servo::new(ServoParams::from_config(&config.servo), rings.servo);
    let mut worker = rings.worker;
    let mut logger = rings.logger;
    let mut requests = rings.requests;
    let mut robot = VirtualUr5e::new(home, config.servo.period_s, 50.0);

    let mut seq = 0u64;
    let mut seen_flags = 0u8;
    let mut lowest_scale: f64 = 1.0;
    let (mut faults, mut arms, mut rejections) = (0, 0, 0);
    // Set NOALLOC_DEBUG to see which chunks were refused.
    let debug = std::env::var("NOALLOC_DEBUG").is_ok();
    let ((), allocations) = counting_alloc::counting(|| {
        for tick in 0..10_000u32 {
            // Chunks are stamped on the servo's trajectory clock (robot time at full speed).
            let now = servo.trajectory_time() + config.servo.period_s;
            let pose = servo.commanded().map(|s| s.q);
            let feeding = !(2500..3600).contains(&tick);
            match tick {
                0 | 3600 => requests.send(ServoRequest::Arm).unwrap(),
                6000 => robot.inject(InjectedFault::ProtectiveStop),
                6100 => {
                    robot.recover();
                    requests.send(ServoRequest::Arm).unwrap();
                }
                // A requested stop mid-tracking (brakes to a hold; the next chunk resumes).
                5000 => requests.send(ServoRequest::Stop).unwrap(),
                7000 => robot.inject(InjectedFault::SkipCycles(4)),
                // The speed slider: slowed, paused, then back up along the servo's ramp.
                8000 => robot.inject(InjectedFault::SpeedScale(0.3)),
                8600 => robot.inject(InjectedFault::SpeedScale(0.0)),
                8800 => robot.inject(InjectedFault::SpeedScale(1.0)),
                7500 => {
                    // Burst: more chunks than the ring holds.
                    for _ in 0..6 {
                        seq += 1;
                        let _ = worker.chunks.send(chunk(seq, now, &pose, 0.2));
                    }
                }
                7600 => {
                    let mut bad = chunk(seq + 1, now, &pose, 0.2);
                    bad.actions[3][1] = f64::NAN;
                    let _ = worker.chunks.send(bad);
                    let _ = worker.chunks.send(chunk(seq, now, &pose, 0.2)); // duplicate sequence number
                }
                _ if feeding && tick % 50 == 1 => {
                    seq += 1;
                    let _ = worker.chunks.send(chunk(seq, now, &pose, 0.2));
                }
                _ => {}
            }
            let fb = robot.receive().unwrap();
            let out = servo.tick(&fb);
            robot.send(&out).unwrap();
            while let Some(t) = logger.telemetry.try_pop() {
                seen_flags |= t.active_limits;
                lowest_scale = lowest_scale.min(t.speed_scale);
            }
            while let Some(e) = logger.events.try_pop() {
                match e {
                    ServoEvent::Fault { .. } => faults += 1,
                    ServoEvent::StateChanged {
                        to: ServoState::Holding,
                        from: ServoState::Faulted | ServoState::Disarmed,
                        ..
                    } => arms += 1,
                    ServoEvent::ChunkRejected { error, .. } => {
                        rejections += 1;
                        if debug {
                            counting_alloc::not_counting(|| eprintln!("{tick} {error:?}"));
                        }
                    }
                    _ => {}
                }
            }
            let _ = worker.latest_status();
        }
    });

    // The run covered what it claims to.
    let c = servo.counters();
    assert!(c.chunks_accepted > 100, "{c:?}");
    assert!(c.chunks_superseded > 0 && rejections >= 2, "{c:?}");
    assert!(c.starvations >= 1 && c.missed_cycles >= 4, "{c:?}");
    assert_eq!(faults, 2, "starvation and protective stop: {c:?}");
    assert_eq!(arms, 3);
    assert_eq!(lowest_scale, 0.0, "the slowed and paused phases ran");
    assert!(
        servo.trajectory_time() < robot.time() - 0.5,
        "the trajectory clock fell behind robot time while slowed"
    );
    assert!(
        seen_flags & ActiveLimits::AHEAD != 0 && seen_flags & ActiveLimits::WORKSPACE != 0,
        "flags {seen_flags:b}"
    );
    assert_eq!(
        allocations, 0,
        "the servo loop allocated {allocations} times"
    );
}
