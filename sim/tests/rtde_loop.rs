//! The servo loop over real TCP against the simulated UR5e controller: RTDE at 500 Hz, our servo
//! program uploaded on the secondary port and run by the simulator, and the faults of the link
//! and the robot.

use std::net::{IpAddr, Ipv4Addr};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use dlo_config::{Config, Profile};
use ringbuf::traits::Consumer;
use rt_core::chunk::ChunkRules;
use rt_core::limiter::Limits;
use rt_core::rings::{RingSizes, Rings, ServoRequest};
use rt_core::robot::BackendError;
use rt_core::rt_thread::{self, Clocking, RtSettings};
use rt_core::scripted::{self, SourceStats};
use rt_core::servo::{Servo, ServoParams};
use rt_core::telemetry::{FaultCause, ServoEvent, ServoState, TickTelemetry};
use sim::state::runtime_state;
use sim::{Ports, SimController, SimFault, SimOptions};
use ur_link::rtde_backend::{RtdeBackend, RtdeBackendConfig};

fn sim_config() -> Config {
    Config::builtin(Profile::Sim)
}

/// Every streamed command finite and inside every limit, consecutive cycles continuous.
fn check_telemetry(params: &ServoParams, samples: &[TickTelemetry]) {
    if let Err(e) = rt_core::audit::Audit::of(&params.limits, samples).verdict() {
        panic!("{e}");
    }
}

const LOCAL: IpAddr = IpAddr::V4(Ipv4Addr::LOCALHOST);

/// The tests of this file each run a 500 Hz simulator and a 500 Hz servo; on a 2-core machine
/// they run one at a time so that each gets the CPU a real set-up would.
static SERIAL: Mutex<()> = Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|p| p.into_inner())
}

fn sim(offset: u16) -> SimController {
    SimController::start(SimOptions {
        port_offset: offset,
        clock_fifo_priority: 70,
        cpu: Some(1),
        ..SimOptions::default()
    })
    .expect("simulator ports free")
}

/// A servo thread on the RTDE backend, the scripted source and a logger, all running.
struct Loop {
    params: ServoParams,
    stop: Arc<AtomicBool>,
    stop_src: Arc<AtomicBool>,
    stop_log: Arc<AtomicBool>,
    servo: Option<std::thread::JoinHandle<rt_thread::RunOutcome<RtdeBackend>>>,
    src: Option<std::thread::JoinHandle<()>>,
    logger: Option<std::thread::JoinHandle<()>>,
    telemetry: Arc<Mutex<Vec<TickTelemetry>>>,
    events: Arc<Mutex<Vec<ServoEvent>>>,
    requests: rt_core::rings::RequestSender,
}

impl Loop {
    fn start(ports: Ports) -> Self {
        let config = sim_config();
        let params = ServoParams::from_config(&config.servo);
        let backend =
            RtdeBackend::connect(RtdeBackendConfig::new(LOCAL, ports)).expect("RTDE connect");
        let rings = Rings::new(RingSizes::with_chunks(4));
        let servo = Servo::new(params, rings.servo);
        let mut requests = rings.requests;
        requests.send(ServoRequest::Arm).unwrap();
        // Servo and simulator share CPU 1, as `run` does, at real-time priorities when permitted
        // (refusals are warned about, not fatal: the test needs no privileges).
        let settings = RtSettings {
            period_ns: 2_000_000,
            fifo_priority: 80,
            cpu: Some(1),
            lock_memory: false,
            hold_dma_latency: false,
            clocking: Clocking::Robot,
        };
        let stop = Arc::new(AtomicBool::new(false));
        let stop_src = Arc::new(AtomicBool::new(false));
        let servo = rt_thread::spawn(servo, backend, settings, stop.clone()).unwrap();
        let src = scripted::spawn(
            rings.worker,
            ChunkRules::from_config(&config.servo),
            Limits::from_config(&config.servo),
            stop_src.clone(),
            Arc::new(SourceStats::default()),
        );
        let telemetry = Arc::new(Mutex::new(Vec::new()));
        let events = Arc::new(Mutex::new(Vec::new()));
        let stop_log = Arc::new(AtomicBool::new(false));
        let logger = {
            let (telemetry, events, stop) = (telemetry.clone(), events.clone(), stop_log.clone());
            let mut l = rings.logger;
            std::thread::spawn(move || {
                while !stop.load(Ordering::Relaxed) {
                    while let Some(t) = l.telemetry.try_pop() {
                        telemetry.lock().unwrap().push(t);
                    }
                    while let Some(e) = l.events.try_pop() {
                        events.lock().unwrap().push(e);
                    }
                    std::thread::sleep(Duration::from_millis(5));
                }
                while let Some(t) = l.telemetry.try_pop() {
                    telemetry.lock().unwrap().push(t);
                }
                while let Some(e) = l.events.try_pop() {
                    events.lock().unwrap().push(e);
                }
            })
        };
        Self {
            params,
            stop,
            stop_src,
            stop_log,
            servo: Some(servo),
            src: Some(src),
            logger: Some(logger),
            telemetry,
            events,
            requests,
        }
    }

    fn state(&self) -> Option<ServoState> {
        self.telemetry.lock().unwrap().last().map(|t| t.state)
    }

    fn wait_for(&self, what: impl Fn(&Self) -> bool, timeout: Duration) -> bool {
        let until = Instant::now() + timeout;
        while Instant::now() < until {
            if what(self) {
                return true;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        false
    }

    fn finish(
        mut self,
    ) -> (
        rt_thread::RunOutcome<RtdeBackend>,
        Vec<TickTelemetry>,
        Vec<ServoEvent>,
    ) {
        self.stop_src.store(true, Ordering::Relaxed);
        self.src.take().unwrap().join().unwrap();
        self.stop.store(true, Ordering::Relaxed);
        let outcome = self.servo.take().unwrap().join().unwrap();
        self.stop_log.store(true, Ordering::Relaxed);
        self.logger.take().unwrap().join().unwrap();
        let t = std::mem::take(&mut *self.telemetry.lock().unwrap());
        let e = std::mem::take(&mut *self.events.lock().unwrap());
        (outcome, t, e)
    }
}

#[test]
fn servo_over_tcp_at_500_hz_for_10_s_misses_nothing_and_keeps_its_limits() {
    let _serial = serial();
    let sim = sim(1100);
    let l = Loop::start(sim.ports());
    // 10 s of robot time: 5000 packages. Waiting on the count, not on the wall clock, keeps a
    // slow start-up (or a stall of the CI machine) from turning into a missing-ticks failure.
    assert!(
        l.wait_for(
            |l| l.telemetry.lock().unwrap().len() >= 5000,
            Duration::from_secs(30)
        ),
        "fewer than 5000 ticks in 30 s of wall time"
    );
    let params = l.params;
    let (out, telemetry, events) = l.finish();
    let c = out.servo.counters();
    assert!(out.error.is_none(), "{:?}", out.error);
    assert_eq!(c.faults, 0, "{events:?}");
    // The controller sent every cycle: any gap the servo saw is a package the host itself skipped
    // after falling behind (a stall of this VM), and those are few.
    let skipped = out.backend.skipped_packages();
    assert!(
        c.missed_cycles <= skipped,
        "the controller's stream had gaps: {} missed, {skipped} skipped",
        c.missed_cycles
    );
    assert!(skipped <= 25, "host skipped {skipped} packages");
    assert!(c.ticks >= 5000, "{} ticks", c.ticks);
    assert!(c.chunks_accepted >= 90, "{c:?}");
    check_telemetry(&params, &telemetry);
    assert_eq!(telemetry.len() as u64, c.ticks, "telemetry kept up");
    // One tick per 2 ms package of robot time: the span the ticks cover is accounted for by the
    // ticks plus the cycles the servo saw as missed, to the cycle.
    let span = telemetry.last().unwrap().t - telemetry[0].t;
    let cycles = (span / 0.002).round() as u64 + 1;
    assert_eq!(
        cycles,
        c.ticks + c.missed_cycles,
        "robot time {span:.3} s is not covered by {} ticks + {} missed",
        c.ticks,
        c.missed_cycles
    );
    // Every command was echoed back: the round trip is measured (all but the few sent before
    // the program started echoing).
    let rt = &out.backend.round_trip;
    assert!(
        rt.len() + 100 >= c.ticks,
        "{} round trips for {} ticks",
        rt.len(),
        c.ticks
    );
    eprintln!(
        "round trip over loopback: p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms",
        rt.value_at_quantile(0.5) as f64 / 1e6,
        rt.value_at_quantile(0.99) as f64 / 1e6,
        rt.max() as f64 / 1e6
    );
    // The simulated arm followed.
    sim.with_state(|s| {
        assert_eq!(s.runtime_state, runtime_state::PLAYING);
        assert_eq!(s.safety_mode, 1);
    });
}

#[test]
fn connection_dropped_mid_motion_faults_the_host_the_robot_stops_by_itself_and_rearm_reconnects() {
    let _serial = serial();
    let sim = sim(1200);
    let l = Loop::start(sim.ports());
    assert!(l.wait_for(
        |l| l.state() == Some(ServoState::Tracking),
        Duration::from_secs(3)
    ));
    std::thread::sleep(Duration::from_millis(500));
    sim.inject(SimFault::DropConnections);
    // The host sees the link go and faults; it does not retry on its own.
    assert!(
        l.wait_for(
            |l| l.state() == Some(ServoState::Faulted),
            Duration::from_secs(2)
        ),
        "{:?}",
        l.state()
    );
    {
        let ev = l.events.lock().unwrap();
        assert!(
            ev.iter().any(|e| matches!(
                e,
                ServoEvent::Fault {
                    cause: FaultCause::ConnectionLost,
                    ..
                }
            )),
            "{ev:?}"
        );
    }
    // The robot side stops on its own: watchdog or missed targets → stopj → at rest.
    let stopped = (0..100).any(|_| {
        std::thread::sleep(Duration::from_millis(10));
        sim.with_state(|s| {
            s.runtime_state == runtime_state::STOPPED && s.qd.iter().all(|v| *v == 0.0)
        })
    });
    assert!(stopped, "the simulated arm kept moving");
    // An explicit re-arm reconnects, re-uploads the program and arms from the measured pose.
    let mut l = l;
    l.requests.send(ServoRequest::Arm).unwrap();
    assert!(
        l.wait_for(
            |l| matches!(l.state(), Some(ServoState::Holding | ServoState::Tracking)),
            Duration::from_secs(3)
        ),
        "{:?}",
        l.state()
    );
    let (out, telemetry, _) = l.finish();
    assert!(
        matches!(
            out.error,
            Some(BackendError::Disconnected(_) | BackendError::Timeout { .. })
        ),
        "{:?}",
        out.error
    );
    check_telemetry(&l_params(), &telemetry);
    assert!(sim.with_state(|s| s.program_running()));
}

#[test]
fn protective_stop_mid_motion_faults_then_recovers_after_5_s_via_the_dashboard() {
    use std::io::{BufRead, BufReader, Write};
    let _serial = serial();
    let sim = sim(1300);
    let ports = sim.ports();
    let l = Loop::start(ports);
    assert!(l.wait_for(
        |l| l.state() == Some(ServoState::Tracking),
        Duration::from_secs(3)
    ));
    sim.inject(SimFault::ProtectiveStop);
    assert!(l.wait_for(
        |l| l.state() == Some(ServoState::Faulted),
        Duration::from_secs(1)
    ));
    {
        let ev = l.events.lock().unwrap();
        assert!(
            ev.iter().any(|e| matches!(
                e,
                ServoEvent::Fault {
                    cause: FaultCause::ProtectiveStop,
                    ..
                }
            )),
            "{ev:?}"
        );
    }
    // The dashboard refuses to unlock before 5 s, then unlocks.
    let mut dash = std::net::TcpStream::connect((LOCAL, ports.dashboard)).unwrap();
    let mut lines = BufReader::new(dash.try_clone().unwrap()).lines();
    assert!(
        lines
            .next()
            .unwrap()
            .unwrap()
            .starts_with("Connected: Universal Robots Dashboard Server")
    );
    dash.write_all(b"unlock protective stop\n").unwrap();
    assert!(
        lines
            .next()
            .unwrap()
            .unwrap()
            .starts_with("Cannot unlock protective stop until 5s")
    );
    // 5 s on the controller's clock, which lags the wall clock when this machine is loaded:
    // retry (each refusal must still be the 5 s rule) until it releases.
    std::thread::sleep(Duration::from_millis(5100));
    let asked = Instant::now();
    loop {
        dash.write_all(b"unlock protective stop\n").unwrap();
        let reply = lines.next().unwrap().unwrap();
        if reply == "Protective stop releasing" {
            break;
        }
        assert!(
            reply.starts_with("Cannot unlock protective stop until 5s")
                && asked.elapsed() < Duration::from_secs(5),
            "{reply}"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    dash.write_all(b"safetystatus\n").unwrap();
    assert_eq!(lines.next().unwrap().unwrap(), "Safetystatus: NORMAL");
    // Re-upload the program and re-arm: the servo holds again, reseeded from the measured pose.
    ur_link::rtde_backend::upload_program(LOCAL, ports.secondary, &Default::default()).unwrap();
    assert!(l.wait_for(
        |_| sim.with_state(|s| s.program_running()),
        Duration::from_secs(1)
    ));
    let mut l = l;
    l.requests.send(ServoRequest::Arm).unwrap();
    assert!(
        l.wait_for(
            |l| matches!(l.state(), Some(ServoState::Holding | ServoState::Tracking)),
            Duration::from_secs(2)
        ),
        "{:?}",
        l.state()
    );
    let (out, telemetry, _) = l.finish();
    assert!(out.error.is_none());
    check_telemetry(&l_params(), &telemetry);
}

fn l_params() -> ServoParams {
    ServoParams::from_config(&sim_config().servo)
}

#[test]
fn frozen_host_robot_stops_within_the_extrapolation_bound() {
    let _serial = serial();
    let sim = sim(1400);
    let l = Loop::start(sim.ports());
    assert!(l.wait_for(
        |l| l.state() == Some(ServoState::Tracking),
        Duration::from_secs(3)
    ));
    std::thread::sleep(Duration::from_millis(300));
    // Freeze the host: the servo thread stops (no more packages of any kind).
    let q_before = sim.with_state(|s| (s.q, s.qd));
    let (_, _, _) = l.finish();
    let frozen_at = Instant::now();
    let mut stopped_after = None;
    for _ in 0..200 {
        std::thread::sleep(Duration::from_millis(5));
        if sim.with_state(|s| s.runtime_state == runtime_state::STOPPED) {
            stopped_after = Some(frozen_at.elapsed());
            break;
        }
    }
    let after = stopped_after.expect("the program never stopped");
    // Watchdog at 25 Hz (40 ms) or 10 missed steps (20 ms) plus scheduling slack.
    assert!(
        after < Duration::from_millis(200),
        "stopped after {after:?}"
    );
    // Motion after the freeze is bounded: at most the dead-reckoning plus the stopj ramp.
    std::thread::sleep(Duration::from_millis(500));
    let (q_after, qd_after) = sim.with_state(|s| (s.q, s.qd));
    assert!(qd_after.iter().all(|v| *v == 0.0));
    let v_max = q_before.1.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    let bound = v_max * 0.2 + v_max * v_max / (2.0 * 4.0) + 0.01;
    for i in 0..6 {
        assert!(
            (q_after[i] - q_before.0[i]).abs() <= bound,
            "joint {i} moved {} after the freeze (bound {bound})",
            (q_after[i] - q_before.0[i]).abs()
        );
    }
}
