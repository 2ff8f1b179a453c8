//! A virtual UR5e: the joints follow `servoj` targets with the controller's lag, on a virtual
//! clock that advances one controller period per cycle, with faults that tests can inject.
//!
//! The joint model is `servoj`'s observable behaviour (`docs/ur_link.md` §3): the arm tracks the streamed
//! target with a first-order lag of about the lookahead time, and never faster than π rad/s. Like
//! the real controller it enforces its safety limits: a target step that needs more than the
//! UR5e's joint speed (plus its 1.15°/s tolerance) raises a protective stop.

use std::f64::consts::PI;

use super::{BackendError, RobotBackend};
use crate::servo::{OutputMode, RobotFeedback, RobotSafety, ServoOutput};
use crate::{JOINTS, Joints};

/// `servoj` lag (a lookahead of 0.03 s, URCL's default), s.
const LAG: f64 = 0.03;

/// UR5e joint speed limit with the safety system's tolerance (1.15°/s), rad/s.
const SPEED_LIMIT: f64 = PI + 1.15 * PI / 180.0;

/// Faults a test can inject.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum InjectedFault {
    /// The controller raises a protective stop.
    ProtectiveStop,
    /// The emergency stop button is pressed.
    EmergencyStop,
    /// The program is stopped (dashboard `stop`).
    ProgramStopped,
    /// The connection drops.
    Disconnect,
    /// The arm is blocked: it stops following targets.
    Blocked,
    /// The next `n` controller cycles pass without a servo tick (host overrun).
    SkipCycles(u32),
    /// The next measurement reports NaN on a joint.
    NanMeasurement(usize),
    /// The speed slider moves to this fraction: the joints follow that much slower, and the
    /// feedback reports it.
    SpeedScale(f64),
}

/// The virtual robot.
#[derive(Debug, Clone)]
pub struct VirtualUr5e {
    period: f64,
    t: f64,
    q: Joints,
    qd: Joints,
    target: Option<Joints>,
    safety: RobotSafety,
    blocked: bool,
    skip: u32,
    nan_joint: Option<usize>,
    speed_scale: f64,
    /// Monotonic time (ns) the virtual clock started at, when it follows the wall clock.
    wall_start: Option<u64>,
    t0: f64,
    /// Protective stops raised by the robot's own safety check (not injected).
    pub safety_violations: u64,
    /// Cycles in which a motion target was received.
    pub targets_received: u64,
}

impl VirtualUr5e {
    /// A robot at `q`, at rest, program running, clock at `t0`.
    pub fn new(q: Joints, period: f64, t0: f64) -> Self {
        Self {
            period,
            t: t0,
            q,
            qd: [0.0; JOINTS],
            target: None,
            safety: RobotSafety::OK,
            blocked: false,
            skip: 0,
            nan_joint: None,
            speed_scale: 1.0,
            wall_start: None,
            t0,
            safety_violations: 0,
            targets_received: 0,
        }
    }

    /// The UR5e's usual home pose (arm up, tool down).
    pub fn home() -> Joints {
        [0.0, -PI / 2.0, PI / 2.0, -PI / 2.0, -PI / 2.0, 0.0]
    }

    /// Makes the virtual clock follow the host's monotonic clock from now on: each `receive`
    /// advances the joints by as many controller periods as have really passed (at least one), so
    /// a host that overruns sees the robot's timestamps jump, as with a real controller.
    pub fn follow_wall_clock(mut self) -> Self {
        self.wall_start = Some(crate::rt_thread::now_ns());
        self.t0 = self.t;
        self
    }

    /// Injects a fault, effective from the next cycle.
    pub fn inject(&mut self, fault: InjectedFault) {
        match fault {
            InjectedFault::ProtectiveStop => self.safety.protective_stop = true,
            InjectedFault::EmergencyStop => self.safety.emergency_stop = true,
            InjectedFault::ProgramStopped => self.safety.program_running = false,
            InjectedFault::Disconnect => self.safety.connected = false,
            InjectedFault::Blocked => self.blocked = true,
            InjectedFault::SkipCycles(n) => self.skip += n,
            InjectedFault::NanMeasurement(j) => self.nan_joint = Some(j.min(JOINTS - 1)),
            InjectedFault::SpeedScale(s) => self.speed_scale = s,
        }
    }

    /// Clears every injected fault and stop (unlock protective stop, release e-stop, play).
    pub fn recover(&mut self) {
        self.safety = RobotSafety::OK;
        self.blocked = false;
        self.target = None;
    }

    /// Robot time, s.
    pub fn time(&self) -> f64 {
        self.t
    }

    /// Measured joint positions.
    pub fn q(&self) -> Joints {
        self.q
    }

    /// Safety state.
    pub fn safety(&self) -> RobotSafety {
        self.safety
    }

    /// Advances the joints by one controller period.
    fn step(&mut self) {
        self.t += self.period;
        let moving = self.safety.problem().is_none() && !self.blocked;
        // The joints move at the slider's share (a nonsense value stops them; the feedback
        // still reports it as given, for the servo to cope with).
        let scale = if self.speed_scale.is_nan() {
            0.0
        } else {
            self.speed_scale.clamp(0.0, 1.0)
        };
        let alpha = (1.0 - (-self.period / LAG).exp()) * scale;
        for i in 0..JOINTS {
            let old = self.q[i];
            if let (true, Some(target)) = (moving, self.target) {
                let step = ((target[i] - old) * alpha).clamp(-PI * self.period, PI * self.period);
                self.q[i] = old + step;
            }
            self.qd[i] = (self.q[i] - old) / self.period;
        }
    }
}

impl RobotBackend for VirtualUr5e {
    fn receive(&mut self) -> Result<RobotFeedback, BackendError> {
        for _ in 0..self.skip {
            self.step();
        }
        self.skip = 0;
        self.step();
        if let Some(start) = self.wall_start {
            let real = self.t0 + (crate::rt_thread::now_ns() - start) as f64 * 1e-9;
            while self.t + 0.5 * self.period < real {
                self.step();
            }
        }
        let mut q = self.q;
        if let Some(j) = self.nan_joint.take() {
            q[j] = f64::NAN;
        }
        // The virtual robot holds the last target (no dead-reckoning).
        Ok(RobotFeedback {
            extrapolated_cycles: 0,
            t: self.t,
            q,
            qd: self.qd,
            safety: self.safety,
            speed_scale: self.speed_scale,
            // Nothing in the virtual arm's gripper.
            tcp_force: [0.0; 6],
        })
    }

    fn send(&mut self, out: &ServoOutput) -> Result<(), BackendError> {
        if !self.safety.connected {
            return Err(BackendError::Disconnected("virtual robot disconnected"));
        }
        match out.mode {
            OutputMode::Servo if self.safety.problem().is_none() => {
                if let Some(prev) = self.target {
                    let too_fast = (0..JOINTS).any(|i| {
                        let speed = (out.q[i] - prev[i]).abs() / self.period;
                        speed.is_nan() || speed > SPEED_LIMIT
                    });
                    if too_fast {
                        self.safety_violations += 1;
                        self.safety.protective_stop = true;
                        return Ok(());
                    }
                }
                self.target = Some(out.q);
                self.targets_received += 1;
            }
            OutputMode::Servo => {}
            OutputMode::Stop | OutputMode::Idle => self.target = None,
        }
        Ok(())
    }
}
