//! The servo: state machine and the 500 Hz tick.
//!
//! Each tick takes the robot's feedback and returns the command for the next controller cycle.
//! In order: requests (arm, disarm), robot safety (any stop flushes the chunks and faults),
//! incoming chunks (validated again, the newest valid one is spliced), the state's motion
//! (tracking, braking or holding, always through the limiter), the deviation check, then
//! publication of status, telemetry and events. Nothing here allocates, locks or blocks.

use ringbuf::traits::Consumer;

use crate::chunk::{self, Chunk, ChunkError, ChunkRules, Condition, MAX_ACTIONS};
use crate::limiter::axis::AxisState;
use crate::limiter::{Limiter, Limits};
use crate::rings::{ServoRequest, ServoRings};
use crate::telemetry::{
    ArmRefusal, FaultCause, PREFIX_LEN, ServoEvent, ServoState, ServoStatus, TickTelemetry,
};
use crate::tracking::{RefPoint, TrackingGains, wished_jerk};
use crate::trajectory::{Reference, SpliceStart, Waypoint};
use crate::{JOINTS, Joints};

/// How fast the servo's speed scale may rise, 1/s (0 → 1 in half a second, as UR's ROS driver
/// ramps its scaling after a resume).
pub const SPEED_SCALE_RAMP: f64 = 2.0;

/// Safety and program state reported by the controller.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RobotSafety {
    /// Protective stop.
    pub protective_stop: bool,
    /// Emergency stop.
    pub emergency_stop: bool,
    /// Our servo program runs.
    pub program_running: bool,
    /// The connection is up.
    pub connected: bool,
}

impl RobotSafety {
    /// Everything fine.
    pub const OK: Self = Self {
        protective_stop: false,
        emergency_stop: false,
        program_running: true,
        connected: true,
    };

    /// The first reason the robot cannot be commanded, if any.
    pub fn problem(&self) -> Option<FaultCause> {
        if !self.connected {
            Some(FaultCause::ConnectionLost)
        } else if self.emergency_stop {
            Some(FaultCause::EmergencyStop)
        } else if self.protective_stop {
            Some(FaultCause::ProtectiveStop)
        } else if !self.program_running {
            Some(FaultCause::ProgramNotRunning)
        } else {
            None
        }
    }
}

/// What the robot reports each controller cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RobotFeedback {
    /// Robot time, s (RTDE `timestamp`).
    pub t: f64,
    /// Measured joint positions, rad.
    pub q: Joints,
    /// Measured joint velocities, rad/s.
    pub qd: Joints,
    /// Safety and program state.
    pub safety: RobotSafety,
    /// How fast the controller lets motion run, 0..1 (`speed_scaling × target_speed_fraction`:
    /// the speed slider and the controller's own slow-downs). The servo advances its reference
    /// by this much of each period, as UR's scaled trajectory controller does, so a lowered
    /// slider slows the motion instead of letting the tracking error build up. Anything outside
    /// 0..1 or non-finite is taken as the nearest safe value (NaN: 0, standing still).
    pub speed_scale: f64,
    /// Controller cycles since the previous feedback in which the robot dead-reckoned our last
    /// command (its servo program continues the last step when no new one arrives). The servo
    /// advances its commanded state the same way, so its next command continues from where the
    /// robot really is instead of jumping back.
    pub extrapolated_cycles: u32,
    /// What the tool's force/torque sensor reads, `[fx, fy, fz, tx, ty, tz]`: N and N·m in the
    /// base frame, the moment about the TCP, the payload compensated (RTDE `actual_TCP_force`).
    /// Recorded with a dataset's frames; the servo never moves by it.
    pub tcp_force: [f64; 6],
}

/// What to tell the robot this cycle.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OutputMode {
    /// Nothing: the servo is disarmed.
    Idle,
    /// Stream `q` as the next servo target.
    Servo,
    /// Stop the robot (controller-side stop) and stream nothing.
    Stop,
}

/// The command for the next controller cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ServoOutput {
    /// How to use this output.
    pub mode: OutputMode,
    /// Joint position target, rad.
    pub q: Joints,
    /// Commanded velocity, rad/s (for telemetry and extrapolation on the robot).
    pub v: Joints,
    /// Gripper target, fraction of stroke.
    pub gripper: f64,
    /// State after the tick.
    pub state: ServoState,
}

/// Servo settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ServoParams {
    /// Limits.
    pub limits: Limits,
    /// Chunk rules.
    pub rules: ChunkRules,
    /// Starvation timeout, s.
    pub starvation_timeout: f64,
    /// Largest |commanded − measured|, rad.
    pub max_tracking_deviation: f64,
    /// Gripper rate limit, 1/s.
    pub gripper_rate: f64,
    /// Tracker gains.
    pub gains: TrackingGains,
    /// Re-arming needs every measured joint speed below this, rad/s.
    pub rearm_max_speed: f64,
    /// The gripper command before any chunk, fraction of stroke (0 open, 1 closed): where the
    /// gripper is when the servo starts, so that arming never opens a gripper that holds
    /// something.
    pub initial_gripper: f64,
}

impl ServoParams {
    /// Settings from the validated configuration.
    pub fn from_config(servo: &dlo_config::ServoConfig) -> Self {
        Self {
            limits: Limits::from_config(servo),
            rules: ChunkRules::from_config(servo),
            starvation_timeout: servo.starvation_timeout_s,
            max_tracking_deviation: servo.max_tracking_deviation_rad,
            gripper_rate: servo.limits.gripper_rate,
            gains: TrackingGains::default(),
            rearm_max_speed: 0.02,
            initial_gripper: 0.0,
        }
    }

    /// Starting with the gripper command at `fraction` (its measured position; non-finite or
    /// out of 0..1 is taken as open, 0).
    pub fn starting_gripper(mut self, fraction: f64) -> Self {
        self.initial_gripper = if fraction.is_finite() {
            fraction.clamp(0.0, 1.0)
        } else {
            0.0
        };
        self
    }

    /// For a robot that dead-reckons our last target for up to `cycles` controller cycles when
    /// the host goes quiet: plans every joint against its box shrunk by the farthest that
    /// dead-reckoning can carry it (`cycles · period · v_max`), so a host stall while braking at
    /// a wall still ends inside the configured box. The TCP workspace box keeps no such reserve.
    pub fn reserve_dead_reckoning(mut self, cycles: u32) -> Self {
        let h = self.limits.period;
        for a in self.limits.axes.iter_mut() {
            let reserve = (cycles as f64 * h * a.v_max).min(0.25 * (a.q_max - a.q_min));
            a.q_min += reserve;
            a.q_max -= reserve;
        }
        self
    }
}

/// Counters kept by the servo (read through [`Servo::counters`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ServoCounters {
    /// Ticks run.
    pub ticks: u64,
    /// Chunks spliced in.
    pub chunks_accepted: u64,
    /// Chunks refused.
    pub chunks_rejected: u64,
    /// Valid chunks superseded by a newer one popped in the same tick.
    pub chunks_superseded: u64,
    /// Chunks discarded because the servo was not armed.
    pub chunks_discarded: u64,
    /// Times the queue ran dry while tracking.
    pub starvations: u64,
    /// Faults.
    pub faults: u64,
    /// Robot cycles without a tick.
    pub missed_cycles: u64,
    /// Ticks in which some limit shaped the command.
    pub limited_ticks: u64,
    /// Controller cycles the robot dead-reckoned while the host was behind.
    pub extrapolated_cycles: u64,
}

/// Details of the chunk being tracked.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Active {
    seq: u64,
    dt: f64,
    condition: Condition,
}

/// The servo. Build it once (this allocates), then call [`Servo::tick`] every cycle.
pub struct Servo {
    params: ServoParams,
    limiter: Limiter,
    reference: Reference,
    rings: ServoRings,
    state: ServoState,
    cmd: [AxisState; JOINTS],
    jerk: Joints,
    ref_q: Joints,
    gripper: f64,
    active: Option<Active>,
    last_seq: Option<u64>,
    /// When the queue ran dry (tracking ended without a successor), robot time.
    starving_since: Option<f64>,
    last_t: Option<f64>,
    /// Trajectory time, s: the clock chunks, the reference and the worker's status run on. It
    /// advances by `speed_scale` of the robot time each tick, so it equals robot time while
    /// nothing slows the robot.
    traj_t: f64,
    /// This tick's speed scale, 0..1.
    scale: f64,
    fault: Option<FaultCause>,
    active_limits: u8,
    counters: ServoCounters,
    waypoints: [Waypoint; MAX_ACTIONS],
}

impl Servo {
    /// A disarmed servo.
    pub fn new(params: ServoParams, rings: ServoRings) -> Self {
        Self {
            limiter: Limiter::new(params.limits),
            params,
            reference: Reference::new(),
            rings,
            state: ServoState::Disarmed,
            cmd: [AxisState::default(); JOINTS],
            jerk: [0.0; JOINTS],
            ref_q: [0.0; JOINTS],
            gripper: params.initial_gripper,
            active: None,
            last_seq: None,
            starving_since: None,
            last_t: None,
            traj_t: 0.0,
            scale: 1.0,
            fault: None,
            active_limits: 0,
            counters: ServoCounters::default(),
            waypoints: [Waypoint {
                t: 0.0,
                q: [0.0; JOINTS],
                gripper: 0.0,
            }; MAX_ACTIONS],
        }
    }

    /// Current state.
    pub fn state(&self) -> ServoState {
        self.state
    }

    /// The fault that stopped the servo, while faulted.
    pub fn fault(&self) -> Option<FaultCause> {
        self.fault
    }

    /// Counters.
    pub fn counters(&self) -> ServoCounters {
        self.counters
    }

    /// The limiter (its limits, and its feasibility test for tests and tools).
    pub fn limiter(&self) -> &Limiter {
        &self.limiter
    }

    /// Whether an arm request is waiting in the request ring (not consumed: the next tick
    /// handles it). The RT thread uses it to reconnect a lost link before re-arming.
    pub fn arm_requested(&self) -> bool {
        self.rings.requests.iter().any(|r| *r == ServoRequest::Arm)
    }

    /// Commanded state of every joint.
    pub fn commanded(&self) -> [AxisState; JOINTS] {
        self.cmd
    }

    /// Trajectory time after the last tick, s (see [`ServoStatus::t`]).
    pub fn trajectory_time(&self) -> f64 {
        self.traj_t
    }

    /// One servo tick.
    pub fn tick(&mut self, fb: &RobotFeedback) -> ServoOutput {
        self.counters.ticks += 1;
        let now = fb.t;
        let period = self.params.limits.period;
        // NaN reads as 0: an unknown speed scale holds the reference still.
        let reported = if fb.speed_scale.is_nan() {
            0.0
        } else {
            fb.speed_scale.clamp(0.0, 1.0)
        };
        // Slower at once (the controller already is), faster along a ramp: a slider pushed up
        // in one go would ask the tracker for the full speed from rest, and the jerk-limited
        // command would fall behind by a tenth of a radian before catching up.
        let ramped = self.scale + SPEED_SCALE_RAMP * period;
        self.scale = reported.min(ramped);
        match self.last_t {
            Some(last) => {
                let cycles = ((now - last) / period).round();
                if cycles > 1.5 && cycles.is_finite() {
                    let count = cycles as u64 - 1;
                    self.counters.missed_cycles += count;
                    self.rings
                        .publish_event(ServoEvent::MissedCycles { t: now, count });
                }
                let elapsed = now - last;
                if elapsed.is_finite() && elapsed > 0.0 {
                    self.traj_t += elapsed * self.scale;
                }
            }
            None if now.is_finite() => self.traj_t = now,
            None => {}
        }
        self.last_t = Some(now);
        let tau = self.traj_t;
        let streaming = matches!(
            self.state,
            ServoState::Holding | ServoState::Tracking | ServoState::Stopping
        );
        if fb.extrapolated_cycles > 0 && streaming {
            self.mirror_extrapolation(fb.extrapolated_cycles);
        }

        while let Some(request) = self.rings.requests.try_pop() {
            match request {
                ServoRequest::Arm => self.arm(fb),
                ServoRequest::Disarm => {
                    self.flush();
                    self.fault = None;
                    self.set_state(now, ServoState::Disarmed);
                }
                ServoRequest::Stop => {
                    if matches!(self.state, ServoState::Tracking | ServoState::Stopping) {
                        self.flush();
                        self.set_state(now, ServoState::Stopping);
                    }
                    // A requested hold is not starvation: no timeout runs while it lasts.
                    self.starving_since = None;
                }
            }
        }

        let armed = matches!(
            self.state,
            ServoState::Holding | ServoState::Tracking | ServoState::Stopping
        );
        if armed {
            if let Some(cause) = fb.safety.problem() {
                self.enter_fault(now, cause);
            } else if let Some(joint) = fb.q.iter().position(|q| !q.is_finite()) {
                self.enter_fault(now, FaultCause::BadMeasurement { joint });
            }
        }

        self.take_chunks(now, tau);

        self.active_limits = 0;
        let mode = match self.state {
            ServoState::Disarmed => {
                for i in 0..JOINTS {
                    if fb.q[i].is_finite() {
                        self.cmd[i] = AxisState::rest(fb.q[i]);
                    }
                }
                self.jerk = [0.0; JOINTS];
                OutputMode::Idle
            }
            ServoState::Faulted => OutputMode::Stop,
            ServoState::Holding | ServoState::Tracking | ServoState::Stopping => {
                self.advance(now, tau);
                self.check_deviation(now, fb)
            }
        };

        let out = self.output(mode, now);
        self.publish(now, tau, fb, out.mode == OutputMode::Servo);
        out
    }

    /// The robot continued our last step for `cycles` controller cycles (constant velocity);
    /// take the commanded state there too.
    fn mirror_extrapolation(&mut self, cycles: u32) {
        let h = self.params.limits.period;
        for s in self.cmd.iter_mut() {
            s.q += cycles as f64 * h * s.v;
            s.a = 0.0;
        }
        self.counters.extrapolated_cycles += cycles as u64;
    }

    /// Moves the commanded state one tick according to the state (`now` robot time, `tau`
    /// trajectory time).
    fn advance(&mut self, now: f64, tau: f64) {
        let s = self.scale;
        let t_next = tau + self.params.limits.period * s;
        if self.state == ServoState::Tracking {
            match self.reference.sample(t_next) {
                Some(r) if !r.exhausted => {
                    // The reference is timed in trajectory time; on the robot's clock its
                    // derivatives shrink by the scale's powers.
                    let wish: Joints = std::array::from_fn(|i| {
                        let p = RefPoint {
                            q: r.q[i],
                            v: r.v[i] * s,
                            a: r.a[i] * s * s,
                            j: r.j[i] * s * s * s,
                        };
                        wished_jerk(
                            &self.cmd[i],
                            &p,
                            &self.params.limits.axes[i],
                            &self.params.gains,
                        )
                    });
                    self.ref_q = r.q;
                    let step = self.limiter.limit(&self.cmd, &wish);
                    self.cmd = step.next;
                    self.jerk = step.jerk;
                    self.active_limits = step.active.0;
                    if step.active.0 != 0 {
                        self.counters.limited_ticks += 1;
                    }
                    self.rate_limit_gripper(r.gripper);
                    return;
                }
                _ => {
                    self.counters.starvations += 1;
                    self.starving_since = Some(now);
                    self.reference.clear();
                    self.rings.publish_event(ServoEvent::Starved { t: now });
                    self.set_state(now, ServoState::Stopping);
                }
            }
        }
        // Stopping and holding: brake (a no-op at rest).
        let step = self.limiter.brake(&self.cmd);
        self.cmd = step.next;
        self.jerk = step.jerk;
        self.ref_q = std::array::from_fn(|i| self.cmd[i].q);
        if self.state == ServoState::Stopping && self.cmd.iter().all(AxisState::is_rest) {
            self.set_state(now, ServoState::Holding);
        }
        if let Some(since) = self.starving_since {
            let waited_s = now - since;
            if waited_s > self.params.starvation_timeout {
                self.enter_fault(now, FaultCause::Starvation { waited_s });
            }
        }
    }

    fn rate_limit_gripper(&mut self, target: f64) {
        if target.is_finite() {
            let step = self.params.gripper_rate * self.params.limits.period;
            self.gripper += (target - self.gripper).clamp(-step, step);
        }
    }

    fn check_deviation(&mut self, now: f64, fb: &RobotFeedback) -> OutputMode {
        if self.state == ServoState::Faulted {
            return OutputMode::Stop;
        }
        let limit = self.params.max_tracking_deviation;
        for joint in 0..JOINTS {
            let deviation = (self.cmd[joint].q - fb.q[joint]).abs();
            if deviation > limit {
                self.enter_fault(
                    now,
                    FaultCause::TrackingDeviation {
                        joint,
                        deviation,
                        limit,
                    },
                );
                return OutputMode::Stop;
            }
        }
        OutputMode::Servo
    }

    fn output(&mut self, mode: OutputMode, now: f64) -> ServoOutput {
        let q: Joints = std::array::from_fn(|i| self.cmd[i].q);
        let v: Joints = std::array::from_fn(|i| self.cmd[i].v);
        let mut mode = mode;
        if mode == OutputMode::Servo {
            // Second line of defence: nothing non-finite ever reaches the wire.
            let bad = (0..JOINTS).find(|&i| !(q[i].is_finite() && v[i].is_finite()));
            if let Some(joint) = bad.or(if self.gripper.is_finite() {
                None
            } else {
                Some(JOINTS)
            }) {
                self.enter_fault(now, FaultCause::NonFiniteCommand { joint });
                mode = OutputMode::Stop;
            }
        }
        ServoOutput {
            mode,
            q,
            v,
            gripper: self.gripper,
            state: self.state,
        }
    }

    fn arm(&mut self, fb: &RobotFeedback) {
        let now = fb.t;
        let refuse = |s: &mut Self, reason| {
            s.rings
                .publish_event(ServoEvent::ArmRefused { t: now, reason })
        };
        if matches!(
            self.state,
            ServoState::Holding | ServoState::Tracking | ServoState::Stopping
        ) {
            // Reseeding a moving command from the measured pose would be a jump.
            return refuse(self, ArmRefusal::AlreadyArmed);
        }
        if let Some(cause) = fb.safety.problem() {
            return refuse(self, ArmRefusal::RobotNotReady(cause));
        }
        if let Err(e) = self.limiter.check_pose(&fb.q) {
            return refuse(self, ArmRefusal::Pose(e));
        }
        if let Some(joint) =
            (0..JOINTS).find(|&i| fb.qd[i].is_nan() || fb.qd[i].abs() > self.params.rearm_max_speed)
        {
            return refuse(
                self,
                ArmRefusal::StillMoving {
                    joint,
                    speed: fb.qd[joint],
                },
            );
        }
        self.flush();
        self.cmd = std::array::from_fn(|i| AxisState::rest(fb.q[i]));
        self.jerk = [0.0; JOINTS];
        self.fault = None;
        self.starving_since = None;
        // Arming is an explicit operator action that starts a new stream (a restarted worker
        // numbers from 1 again); the flush above already dropped everything queued before it.
        self.last_seq = None;
        self.set_state(now, ServoState::Holding);
    }

    /// Drops every queued chunk and the reference.
    fn flush(&mut self) {
        while self.rings.chunks.try_pop().is_some() {}
        self.reference.clear();
        self.active = None;
    }

    fn enter_fault(&mut self, now: f64, cause: FaultCause) {
        self.flush();
        self.counters.faults += 1;
        self.fault = Some(cause);
        self.starving_since = None;
        self.rings
            .publish_event(ServoEvent::Fault { t: now, cause });
        self.set_state(now, ServoState::Faulted);
    }

    fn set_state(&mut self, t: f64, to: ServoState) {
        if self.state != to {
            self.rings.publish_event(ServoEvent::StateChanged {
                t,
                from: self.state,
                to,
            });
            self.state = to;
        }
    }

    /// Pops every queued chunk; splices the newest one that passes the checks (`now` robot
    /// time for the events, `tau` trajectory time for the chunk's own times).
    fn take_chunks(&mut self, now: f64, tau: f64) {
        let mut pending: Option<Chunk> = None;
        while let Some(chunk) = self.rings.chunks.try_pop() {
            let armed = matches!(
                self.state,
                ServoState::Holding | ServoState::Tracking | ServoState::Stopping
            );
            if !armed {
                self.counters.chunks_discarded += 1;
                self.rings.publish_event(ServoEvent::ChunkDiscarded {
                    t: now,
                    seq: chunk.seq,
                    state: self.state,
                });
                continue;
            }
            let newest = pending.as_ref().map(|c| c.seq).or(self.last_seq);
            let verdict = match newest {
                Some(last) if chunk.seq <= last => Err(ChunkError::StaleSequence {
                    seq: chunk.seq,
                    last,
                }),
                _ => chunk::check_basic(&chunk, &self.params.rules, &self.params.limits, tau),
            };
            match verdict {
                Ok(()) => {
                    if pending.is_some() {
                        self.counters.chunks_superseded += 1;
                    }
                    pending = Some(chunk);
                }
                Err(error) => self.reject(now, chunk.seq, error),
            }
        }
        if let Some(chunk) = pending
            && let Err(error) = self.splice(now, tau, &chunk)
        {
            self.reject(now, chunk.seq, error);
        }
    }

    fn reject(&mut self, now: f64, seq: u64, error: ChunkError) {
        self.counters.chunks_rejected += 1;
        self.rings
            .publish_event(ServoEvent::ChunkRejected { t: now, seq, error });
    }

    fn splice(&mut self, now: f64, tau: f64, chunk: &Chunk) -> Result<(), ChunkError> {
        let period = self.params.limits.period;
        let t_next = tau + period * self.scale;
        let tracking = self.state == ServoState::Tracking && !self.reference.is_empty();
        let start = if tracking {
            let end = self.reference.end_time().unwrap_or(t_next);
            let t_s = (tau + self.params.rules.commit_horizon)
                .min(end)
                .max(t_next);
            let r = self.reference.sample(t_s).unwrap_or_default();
            SpliceStart {
                t: t_s,
                q: r.q,
                v: r.v,
                a: r.a,
                gripper: r.gripper,
            }
        } else {
            // From the commanded state, its derivatives taken into trajectory time (a floor on
            // the scale keeps a braking arm's speed from blowing up; the tracker and the
            // limiter absorb the difference).
            let s = self.scale.max(0.1);
            SpliceStart {
                t: t_next,
                q: std::array::from_fn(|i| self.cmd[i].q),
                v: std::array::from_fn(|i| self.cmd[i].v / s),
                a: std::array::from_fn(|i| self.cmd[i].a / (s * s)),
                gripper: self.gripper,
            }
        };
        // Waypoints too close after the splice point would demand a violent first segment.
        let min_lead = (2.0 * period).max(0.25 * chunk.dt);
        let mut n = 0;
        let mut dropped = 0;
        for i in 0..chunk.len {
            let t = chunk.due(i);
            if t <= start.t + min_lead {
                dropped += 1;
                continue;
            }
            let a = &chunk.actions[i];
            self.waypoints[n] = Waypoint {
                t,
                q: chunk.joints(i),
                gripper: a[JOINTS],
            };
            n += 1;
        }
        if n == 0 {
            return Err(ChunkError::AllActionsPast {
                last_due: chunk.due(chunk.len - 1),
                splice: start.t + min_lead,
            });
        }
        let first = &self.waypoints[0];
        let lead = first.t - start.t;
        let predicted: Joints = std::array::from_fn(|i| start.q[i] + start.v[i] * lead);
        chunk::check_start(&first.q, &predicted, self.params.rules.max_start_deviation)?;

        self.reference.splice(tau, &start, &self.waypoints[..n]);
        self.last_seq = Some(chunk.seq);
        self.active = Some(Active {
            seq: chunk.seq,
            dt: chunk.dt,
            condition: chunk.condition,
        });
        self.starving_since = None;
        self.counters.chunks_accepted += 1;
        self.rings.publish_event(ServoEvent::ChunkAccepted {
            t: now,
            seq: chunk.seq,
            splice_t: start.t,
            dropped_actions: dropped,
            age_s: tau - chunk.t_obs,
            latency: chunk.latency,
        });
        self.set_state(now, ServoState::Tracking);
        Ok(())
    }

    fn publish(&mut self, now: f64, tau: f64, fb: &RobotFeedback, streaming: bool) {
        let cmd_q: Joints = std::array::from_fn(|i| self.cmd[i].q);
        let cmd_v: Joints = std::array::from_fn(|i| self.cmd[i].v);
        let horizon = match (self.state, self.reference.end_time()) {
            (ServoState::Tracking, Some(end)) => (end - tau).max(0.0),
            _ => 0.0,
        };
        let (seq, condition) = self
            .active
            .map(|a| (a.seq, a.condition))
            .unwrap_or_default();
        self.rings.publish_telemetry(TickTelemetry {
            tick: self.counters.ticks,
            t: now,
            t_traj: tau,
            speed_scale: self.scale,
            state: self.state,
            measured_q: fb.q,
            tcp_force: fb.tcp_force,
            cmd_q,
            cmd_v,
            cmd_a: std::array::from_fn(|i| self.cmd[i].a),
            cmd_j: self.jerk,
            ref_q: self.ref_q,
            gripper: self.gripper,
            active_limits: self.active_limits,
            chunk_seq: seq,
            queue_horizon_s: horizon,
            condition,
            streaming,
        });
        let mut status = ServoStatus {
            t: tau,
            robot_t: now,
            speed_scale: self.scale,
            state: self.state,
            measured_q: fb.q,
            cmd_q,
            cmd_v,
            gripper: self.gripper,
            last_seq: self.last_seq.unwrap_or(0),
            commit_until: tau + self.params.rules.commit_horizon,
            queue_horizon_s: horizon,
            ..ServoStatus::default()
        };
        let dt = self.active.map(|a| a.dt).unwrap_or(0.0);
        if self.state == ServoState::Tracking && dt > 0.0 {
            status.prefix_t0 = tau + self.params.limits.period;
            status.prefix_dt = dt;
            for k in 0..PREFIX_LEN {
                let t = status.prefix_t0 + k as f64 * dt;
                match self.reference.sample(t) {
                    Some(r) if !r.exhausted => {
                        status.prefix[k][..JOINTS].copy_from_slice(&r.q);
                        status.prefix[k][JOINTS] = r.gripper;
                        status.prefix_len = k + 1;
                    }
                    _ => break,
                }
            }
        }
        self.rings.publish_status(status);
    }
}
