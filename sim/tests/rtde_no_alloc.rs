//! Zero allocations on the RTDE path of the tick: receiving and decoding the controller's output
//! package, the servo tick, encoding and sending the input package, over real TCP against the
//! simulator, for 2,000 cycles including splices. Only this thread's allocations are counted
//! (the simulator's threads allocate as they like).

use std::net::{IpAddr, Ipv4Addr};

use dlo_config::{Config, Profile};
use ringbuf::traits::Consumer;
use rt_core::chunk::{ACTION_DIM, Chunk};
use rt_core::rings::{RingSizes, Rings, ServoRequest};
use rt_core::robot::RobotBackend;
use rt_core::servo::{Servo, ServoParams};
use rt_core::telemetry::ServoState;
use sim::{SimController, SimOptions};
use ur_link::rtde_backend::{RtdeBackend, RtdeBackendConfig};

// The counting allocator the servo's own no-allocation test uses.
#[path = "../../rt_core/tests/support/counting_alloc.rs"]
mod counting_alloc;

#[test]
fn rtde_receive_tick_and_send_allocate_nothing() {
    let sim = SimController::start(SimOptions {
        port_offset: 1800,
        ..SimOptions::default()
    })
    .unwrap();
    let config = Config::builtin(Profile::Sim);
    let mut backend = RtdeBackend::connect(RtdeBackendConfig::new(
        IpAddr::V4(Ipv4Addr::LOCALHOST),
        sim.ports(),
    ))
    .unwrap();
    let rings = Rings::new(RingSizes::with_chunks(4));
    let mut servo = Servo::new(ServoParams::from_config(&config.servo), rings.servo);
    let (mut worker, mut logger, mut requests) = (rings.worker, rings.logger, rings.requests);
    requests.send(ServoRequest::Arm).unwrap();
    let home = rt_core::robot::virtual_ur5e::VirtualUr5e::home();
    let mut rows = [[0.5; ACTION_DIM]; 16];
    for (k, r) in rows.iter_mut().enumerate() {
        for i in 0..6 {
            r[i] = home[i] + 0.002 * (k + 1) as f64;
        }
    }
    let template = Chunk::from_actions(0, 0.0, 0.05, &rows).unwrap();
    let mut seq = 0;
    let mut last_t = 0.0;
    let ((), allocations) = counting_alloc::counting(|| {
        for cycle in 0..2000 {
            let fb = backend.receive().unwrap();
            if cycle % 50 == 5 {
                seq += 1;
                let mut c = template;
                c.seq = seq;
                c.t_obs = fb.t;
                let _ = worker.chunks.send(c);
            }
            let out = servo.tick(&fb);
            backend.send(&out).unwrap();
            while logger.telemetry.try_pop().is_some() {}
            while logger.events.try_pop().is_some() {}
            let _ = worker.latest_status();
            last_t = fb.t;
        }
    });
    assert!(last_t > 3.9, "2000 cycles of 2 ms of robot time");
    assert!(
        servo.counters().chunks_accepted >= 30,
        "{:?}",
        servo.counters()
    );
    assert_eq!(servo.state(), ServoState::Tracking);
    assert!(backend.round_trip.len() > 1900);
    assert_eq!(
        allocations, 0,
        "the RTDE path allocated {allocations} times"
    );
}
