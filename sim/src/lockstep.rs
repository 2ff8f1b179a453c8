//! The lock-step harness: the servo, its limiter and the simulated controller (arm, gripper, our
//! servo program, the DLO world) stepped in one thread, one controller period per
//! [`Lockstep::tick`], as fast as the CPU goes.
//!
//! It is the RT loop without the sockets and the clock: the servo's tick gets the controller's
//! feedback, its command is written into the controller's input registers exactly as the RTDE
//! backend writes them (sequence number, mode, joint targets and velocities), and the controller
//! then advances one period, running our servo program's `servoj` and its own safety checks. The
//! gripper command goes straight to the simulated Robotiq, as the gripper link would send it
//! (fraction of stroke × 255). Data collection and evaluation run episodes this way, many times
//! faster than real time, with the same safety layer in the loop as on the robot.

use dlo_config::Config;
use ringbuf::traits::Consumer;
use rt_core::chunk::Chunk;
use rt_core::rings::{LoggerRings, RequestSender, Rings, ServoRequest, WorkerRings};
use rt_core::servo::{OutputMode, RobotFeedback, RobotSafety, Servo, ServoOutput, ServoParams};
use rt_core::telemetry::{ServoEvent, ServoStatus, TickTelemetry};
use rt_core::{JOINTS, Joints};
use ur_link::urscript::{self, ServoProgramParams};

use crate::state::{SimState, safety_mode, safety_status};

/// The controller's period, s.
pub const PERIOD: f64 = 0.002;

/// The servo and the simulated controller in one thread.
pub struct Lockstep {
    /// The simulated controller (arm, gripper, program, DLO world).
    pub controller: SimState,
    servo: Servo,
    worker: WorkerRings,
    logger: LoggerRings,
    requests: RequestSender,
    seq: i32,
    events: Vec<ServoEvent>,
    telemetry: Vec<TickTelemetry>,
    keep_telemetry: bool,
}

impl std::fmt::Debug for Lockstep {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Lockstep")
            .field("t", &self.controller.t)
            .field("state", &self.servo.state())
            .finish_non_exhaustive()
    }
}

impl Lockstep {
    /// The servo of `config` on a simulated UR5e standing at `q`, our servo program running on
    /// it; the DLO world of `world` (task, material, its parameters, seed) placed around its
    /// TCP, the gripper closed on the DLO, with the optional physics of `config.world`.
    pub fn new(
        config: &Config,
        q: Joints,
        world: Option<(
            dlo_config::Task,
            dlo_config::Material,
            crate::dlo::DloParams,
            u64,
        )>,
    ) -> Result<Self, String> {
        let mut controller = SimState::new(q, PERIOD);
        if let Some((task, material, params, seed)) = world {
            let tool = config.servo.workspace.tool_offset;
            controller.place_world_with(task, material, params, seed, tool, &config.world);
        }
        let gripper = controller.gripper.position / 255.0;
        let program = ServoProgramParams::default();
        match controller.upload_script(&program.render()) {
            crate::state::ScriptVerdict::DloServoStarted => {}
            other => return Err(format!("the servo program did not start: {other:?}")),
        }
        let rings = Rings::new(rt_core::rings::RingSizes::with_chunks(
            config.servo.chunk_ring_capacity,
        ));
        // The servo starts from where the gripper is (a DLO world closes it on the DLO).
        let params = ServoParams::from_config(&config.servo)
            .reserve_dead_reckoning(program.max_missed)
            .starting_gripper(gripper);
        let servo = Servo::new(params, rings.servo);
        Ok(Self {
            controller,
            servo,
            worker: rings.worker,
            logger: rings.logger,
            requests: rings.requests,
            seq: 0,
            events: Vec::new(),
            telemetry: Vec::new(),
            keep_telemetry: false,
        })
    }

    /// The servo of `config` on a simulated UR5e put at the start of `task` with `material`
    /// drawn from `seed` (the arm tool down at the drawn start, reached from the virtual
    /// UR5e's home), the DLO of `params` placed and held; the start beside it.
    pub fn at_episode_start(
        config: &Config,
        task: dlo_config::Task,
        material: dlo_config::Material,
        params: crate::dlo::DloParams,
        seed: u64,
    ) -> Result<(Self, crate::dlo::world::EpisodeStart), String> {
        let tool = config.servo.workspace.tool_offset;
        let home = rt_core::robot::virtual_ur5e::VirtualUr5e::home();
        let start = crate::dlo::world::EpisodeStart::find(task, material, seed, tool, home)
            .ok_or_else(|| {
                format!(
                    "the start of {} with {} (seed {seed}) is out of the arm's reach",
                    task.name(),
                    material.name()
                )
            })?;
        let ls = Self::new(config, start.q, Some((task, material, params, seed)))?;
        Ok((ls, start))
    }

    /// Keeps every tick's telemetry (for recordings and datasets); off by default.
    pub fn keep_telemetry(&mut self, keep: bool) {
        self.keep_telemetry = keep;
    }

    /// Asks the servo to arm (it does on its next tick, from the measured pose).
    pub fn arm(&mut self) {
        let _ = self.requests.send(ServoRequest::Arm);
    }

    /// Asks the servo for a controlled stop.
    pub fn stop(&mut self) {
        let _ = self.requests.send(ServoRequest::Stop);
    }

    /// Queues a chunk for the servo (checked by it on its next tick, as any worker's); false
    /// when the chunk ring is full (the chunk is dropped).
    pub fn send_chunk(&mut self, chunk: Chunk) -> bool {
        self.worker.chunks.send(chunk).is_ok()
    }

    /// The worker's side of the rings (a policy worker in lock-step pushes its chunks there).
    pub fn worker_rings(&mut self) -> &mut WorkerRings {
        &mut self.worker
    }

    /// The servo's newest status, if it published one since the last call.
    pub fn latest_status(&mut self) -> Option<ServoStatus> {
        self.worker.latest_status()
    }

    /// The servo itself (state, counters, limiter).
    pub fn servo(&self) -> &Servo {
        &self.servo
    }

    /// The servo's events so far.
    pub fn events(&self) -> &[ServoEvent] {
        &self.events
    }

    /// The kept telemetry (see [`Lockstep::keep_telemetry`]).
    pub fn telemetry(&self) -> &[TickTelemetry] {
        &self.telemetry
    }

    /// What the controller reports this period, as the RTDE backend reads it.
    fn feedback(&self) -> RobotFeedback {
        let c = &self.controller;
        // What the RTDE backend reads of the snapshot, without building all of it (its FK).
        RobotFeedback {
            t: c.t,
            q: c.q,
            qd: c.qd,
            safety: RobotSafety {
                protective_stop: c.safety_mode == safety_mode::PROTECTIVE_STOP
                    || c.safety_status_bits() & safety_status::PROTECTIVE_STOPPED != 0,
                emergency_stop: safety_mode::is_emergency_stop(c.safety_mode as i64),
                program_running: c.program_running()
                    && c.outputs.int[urscript::OUT_STATE] == urscript::STATE_RUNNING,
                connected: true,
            },
            speed_scale: crate::state::SPEED_SCALING * c.speed_slider,
            extrapolated_cycles: 0,
            tcp_force: c.tcp_force(),
        }
    }

    /// Writes the servo's command into the controller's input registers and the gripper.
    fn write(&mut self, out: &ServoOutput) {
        let c = &mut self.controller;
        match out.mode {
            OutputMode::Servo => {
                self.seq = self.seq.wrapping_add(1);
                c.inputs.int[urscript::IN_SEQ] = self.seq;
                c.input_int_written[urscript::IN_SEQ] = c.t;
                c.inputs.int[urscript::IN_MODE] = urscript::MODE_SERVO;
                for i in 0..JOINTS {
                    c.inputs.double[urscript::IN_Q + i] = out.q[i];
                    c.inputs.double[urscript::IN_QD + i] = out.v[i];
                }
                if out.gripper.is_finite() {
                    c.gripper.go = true;
                    c.gripper.target = (out.gripper.clamp(0.0, 1.0) * 255.0).round() as u8;
                }
            }
            OutputMode::Idle => c.inputs.int[urscript::IN_MODE] = urscript::MODE_SERVO,
            OutputMode::Stop => c.inputs.int[urscript::IN_MODE] = urscript::MODE_STOP,
        }
    }

    /// One controller period: the servo's tick on this period's feedback, its command to the
    /// controller, the controller's step (arm, gripper, world). Returns the command.
    pub fn tick(&mut self) -> ServoOutput {
        let fb = self.feedback();
        let out = self.servo.tick(&fb);
        self.write(&out);
        self.controller.advance();
        while let Some(e) = self.logger.events.try_pop() {
            self.events.push(e);
        }
        while let Some(t) = self.logger.telemetry.try_pop() {
            if self.keep_telemetry {
                self.telemetry.push(t);
            }
        }
        out
    }
}
