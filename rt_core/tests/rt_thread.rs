//! Timing logic of the RT thread (never its figures: those belong to benchmarks): the stop flag,
//! overrun detection with re-phasing instead of a catch-up burst, and connection loss.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use dlo_config::{Config, Profile};
use rt_core::rings::{RingSizes, Rings, ServoRequest};
use rt_core::robot::virtual_ur5e::VirtualUr5e;
use rt_core::robot::{BackendError, RobotBackend};
use rt_core::rt_thread::{self, Clocking, RtSettings};
use rt_core::servo::{RobotFeedback, Servo, ServoOutput, ServoParams};
use rt_core::telemetry::ServoState;

/// Wraps the virtual robot; stalls once for `stall` at cycle `at`.
struct Stalling {
    robot: VirtualUr5e,
    cycle: u64,
    at: u64,
    stall: Duration,
}

impl RobotBackend for Stalling {
    fn receive(&mut self) -> Result<RobotFeedback, BackendError> {
        self.cycle += 1;
        if self.cycle == self.at {
            std::thread::sleep(self.stall);
        }
        self.robot.receive()
    }
    fn send(&mut self, out: &ServoOutput) -> Result<(), BackendError> {
        self.robot.send(out)
    }
}

fn settings() -> RtSettings {
    // No FIFO or memory locking in tests: they must not depend on privileges.
    RtSettings {
        period_ns: 2_000_000,
        fifo_priority: 0,
        cpu: None,
        lock_memory: false,
        hold_dma_latency: false,
        clocking: Clocking::Deadline,
    }
}

fn servo() -> (Servo, rt_core::rings::RequestSender) {
    let config = Config::builtin(Profile::Sim);
    let rings = Rings::new(RingSizes::with_chunks(4));
    (
        Servo::new(ServoParams::from_config(&config.servo), rings.servo),
        rings.requests,
    )
}

#[test]
fn overrun_is_counted_and_rephased_without_a_catch_up_burst() {
    let (servo, _req) = servo();
    let robot = VirtualUr5e::new(VirtualUr5e::home(), 0.002, 0.0).follow_wall_clock();
    let backend = Stalling {
        robot,
        cycle: 0,
        at: 50,
        stall: Duration::from_millis(50),
    };
    let stop = Arc::new(AtomicBool::new(false));
    let started = Instant::now();
    let handle = rt_thread::spawn(servo, backend, settings(), stop.clone()).unwrap();
    std::thread::sleep(Duration::from_millis(400));
    stop.store(true, Ordering::Relaxed);
    let out = handle.join().unwrap();
    let elapsed = started.elapsed().as_secs_f64();
    let t = &out.timing;
    assert!(t.overruns >= 1, "{} overruns", t.overruns);
    assert!(
        t.missed_periods >= 24,
        "{} missed periods",
        t.missed_periods
    );
    // 25 deadlines were skipped, not made up: there are at least 20 fewer ticks than periods.
    let periods = elapsed / 0.002;
    assert!(
        (t.ticks as f64) < periods - 20.0,
        "{} ticks in {periods:.0} periods: a catch-up burst",
        t.ticks
    );
    // The robot's clock kept running through the stall, and the servo saw the gap.
    assert!(
        out.servo.counters().missed_cycles >= 24,
        "{:?}",
        out.servo.counters()
    );
    // Every tick's timing was recorded (the histograms never refuse a value).
    assert_eq!(
        (t.period.len(), t.work.len(), t.wake_latency.len()),
        (t.ticks - 1, t.ticks, t.ticks)
    );
    assert!(out.error.is_none());
}

#[test]
fn loss_of_the_robot_connection_faults_an_armed_servo_and_waits_for_a_rearm() {
    let (servo, mut req) = servo();
    req.send(ServoRequest::Arm).unwrap();
    /// Drops the link after 20 cycles; reconnects when asked, and works again.
    struct Dropping(VirtualUr5e, u32, u32);
    impl RobotBackend for Dropping {
        fn receive(&mut self) -> Result<RobotFeedback, BackendError> {
            self.1 += 1;
            if self.1 > 20 && self.2 == 0 {
                return Err(BackendError::Disconnected("test"));
            }
            self.0.receive()
        }
        fn send(&mut self, out: &ServoOutput) -> Result<(), BackendError> {
            self.0.send(out)
        }
        fn reconnect(&mut self) -> Result<(), BackendError> {
            self.2 += 1;
            Ok(())
        }
    }
    let backend = Dropping(VirtualUr5e::new(VirtualUr5e::home(), 0.002, 0.0), 0, 0);
    let stop = Arc::new(AtomicBool::new(false));
    let handle = rt_thread::spawn(servo, backend, settings(), stop.clone()).unwrap();
    std::thread::sleep(Duration::from_millis(200));
    // Faulted and waiting: no ticks while the link is down, no silent retry.
    assert!(!handle.is_finished());
    // An explicit re-arm reconnects, and the next tick re-arms from the measured pose.
    req.send(ServoRequest::Arm).unwrap();
    std::thread::sleep(Duration::from_millis(200));
    stop.store(true, Ordering::Relaxed);
    let out = handle.join().unwrap();
    assert_eq!(out.error, Some(BackendError::Disconnected("test")));
    assert_eq!(out.backend.2, 1, "reconnected once");
    assert_eq!(out.servo.counters().faults, 1);
    assert_eq!(out.servo.state(), ServoState::Holding);
    assert!(
        out.timing.ticks > 40,
        "ticking again after the re-arm: {}",
        out.timing.ticks
    );
}

#[test]
fn refused_privileges_are_reported_not_fatal() {
    // Pinning to a CPU that does not exist is always refused; the thread still runs.
    let (servo, _req) = servo();
    let mut s = settings();
    s.cpu = Some(100_000);
    let stop = Arc::new(AtomicBool::new(false));
    let robot = VirtualUr5e::new(VirtualUr5e::home(), 0.002, 0.0);
    let handle = rt_thread::spawn(servo, robot, s, stop.clone()).unwrap();
    std::thread::sleep(Duration::from_millis(50));
    stop.store(true, Ordering::Relaxed);
    let out = handle.join().unwrap();
    assert!(out.setup.pinning.is_some() && !out.setup.all_granted());
    assert!(out.timing.ticks > 5);
}

#[test]
fn robot_clocked_loop_ticks_on_its_deadline_watchdog_when_a_package_is_late() {
    let (servo, mut req) = servo();
    req.send(ServoRequest::Arm).unwrap();
    /// Every 10th package is late (the wait runs out); the late package then still arrives.
    struct Late(VirtualUr5e, u32);
    impl RobotBackend for Late {
        fn receive(&mut self) -> Result<RobotFeedback, BackendError> {
            self.0.receive()
        }
        fn receive_within(
            &mut self,
            wait: Duration,
        ) -> Result<Option<RobotFeedback>, BackendError> {
            self.1 += 1;
            if self.1.is_multiple_of(10) {
                std::thread::sleep(wait);
                return Ok(None);
            }
            std::thread::sleep(Duration::from_micros(500));
            self.0.receive().map(Some)
        }
        fn send(&mut self, out: &ServoOutput) -> Result<(), BackendError> {
            self.0.send(out)
        }
    }
    let mut s = settings();
    s.clocking = Clocking::Robot;
    let stop = Arc::new(AtomicBool::new(false));
    let handle = rt_thread::spawn(
        servo,
        Late(VirtualUr5e::new(VirtualUr5e::home(), 0.002, 0.0), 0),
        s,
        stop.clone(),
    )
    .unwrap();
    std::thread::sleep(Duration::from_millis(300));
    stop.store(true, Ordering::Relaxed);
    let out = handle.join().unwrap();
    let t = &out.timing;
    assert!(
        t.watchdog_ticks >= 10,
        "{} watchdog ticks",
        t.watchdog_ticks
    );
    // The late package of a cycle the watchdog already covered gives no second command, and no
    // robot cycle went without one.
    assert_eq!(
        out.servo.counters().missed_cycles,
        0,
        "{:?}",
        out.servo.counters()
    );
    assert_eq!(out.backend.0.safety_violations, 0);
    assert_eq!(out.servo.state(), ServoState::Holding);
}
