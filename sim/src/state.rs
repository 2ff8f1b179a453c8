//! The simulated controller's state and its 500 Hz step: joint dynamics (`servoj` with lookahead
//! and gain, `stopj`, `movej`, `speedj`), the UR5e safety model, and the two programs it runs
//! natively: our servo program and ur_rtde's `rtde_control` script (its register handshake).

use std::f64::consts::PI;

use dlo_config::{Material, Task};
use rt_core::kinematics::Ur5eKinematics;

use crate::dlo::world::{World, WorldEvent};
use rt_core::{JOINTS, Joints};
use ur_link::urscript::{self, ServoProgramParams};

pub use ur_link::status::{robot_mode, runtime_state, safety_mode, safety_status};

/// UR5e joint speed limit plus the safety system's tolerance (1.15°/s), rad/s.
pub const SPEED_LIMIT: f64 = PI + 1.15 * PI / 180.0;
/// Joint position range, rad.
pub const POSITION_LIMIT: f64 = 2.0 * PI;
/// A protective stop can be unlocked this long after it happened, s.
pub const UNLOCK_DELAY: f64 = 5.0;

/// What a joint motion generator does this step.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Motion {
    /// Holding still.
    Still,
    /// `servoj` towards a target.
    Servo {
        target: Joints,
        lookahead: f64,
        gain: f64,
    },
    /// `speedj` at a velocity.
    Speed { qd: Joints, acceleration: f64 },
    /// `movej` to a target with a speed and acceleration.
    Move {
        target: Joints,
        speed: f64,
        acceleration: f64,
    },
    /// `stopj`: decelerating.
    Stop { acceleration: f64 },
}

/// Our servo program's runtime state.
#[derive(Debug, Clone, Copy, PartialEq)]
struct DloServo {
    params: ServoProgramParams,
    last_seq: i32,
    target: Joints,
    /// The host's commanded velocity with the last target (dead-reckoning uses it).
    vel: Joints,
    missed: u32,
    started: bool,
}

/// ur_rtde's control script's runtime state.
#[derive(Debug, Clone, Copy, PartialEq)]
struct UrRtde {
    offset_int: usize,
    offset_double: usize,
    /// A non-real-time command is executing.
    busy: Option<i32>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Program {
    None,
    DloServo(DloServo),
    UrRtde(UrRtde),
}

/// What a script upload did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ScriptVerdict {
    /// Our servo program is running.
    DloServoStarted,
    /// ur_rtde's control script is running.
    UrRtdeStarted,
    /// The text is not a program this simulator runs; the message is what a controller would say.
    Rejected(String),
}

/// RTDE-visible registers.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Registers {
    /// `*_int_register_0..47`.
    pub int: [i32; 48],
    /// `*_double_register_0..47`.
    pub double: [f64; 48],
    /// `*_bit_register_64..127` (bit k = register 64 + k).
    pub bits: u64,
}

impl Default for Registers {
    fn default() -> Self {
        Self {
            int: [0; 48],
            double: [0.0; 48],
            bits: 0,
        }
    }
}

/// The simulated Robotiq gripper.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gripper {
    /// Activated.
    pub active: bool,
    /// Go-to flag.
    pub go: bool,
    /// Requested position 0–255.
    pub target: u8,
    /// Position 0–255 (continuous).
    pub position: f64,
    /// Speed 0–255.
    pub speed: u8,
    /// Force 0–255.
    pub force: u8,
}

/// What one control step publishes: everything an RTDE output can carry.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Snapshot {
    /// Control step.
    pub step: u64,
    /// `timestamp`, s.
    pub t: f64,
    /// `actual_q`.
    pub q: Joints,
    /// `actual_qd`.
    pub qd: Joints,
    /// Joint accelerations.
    pub qdd: Joints,
    /// `target_q`.
    pub target_q: Joints,
    /// Flange pose.
    pub tcp: [f64; 6],
    /// `actual_TCP_force`: what the held DLO puts on the tool, [`SimState::tcp_force`].
    pub tcp_force: [f64; 6],
    /// `robot_mode`.
    pub robot_mode: i32,
    /// `safety_mode`.
    pub safety_mode: i32,
    /// `runtime_state`.
    pub runtime_state: u32,
    /// `robot_status_bits`.
    pub robot_status_bits: u32,
    /// `safety_status_bits`.
    pub safety_status_bits: u32,
    /// `speed_scaling` (the trajectory limiter's scaling, without the slider).
    pub speed_scaling: f64,
    /// `target_speed_fraction` (the speed slider).
    pub target_speed_fraction: f64,
    /// Input registers.
    pub inputs: Registers,
    /// Output registers.
    pub outputs: Registers,
}

/// Everything the controller knows, stepped at 500 Hz.
#[derive(Debug, Clone)]
pub struct SimState {
    /// Control steps since start.
    pub step: u64,
    /// Seconds since start (`timestamp`).
    pub t: f64,
    /// Step period, s.
    pub period: f64,
    /// Actual joint positions.
    pub q: Joints,
    /// Actual joint velocities.
    pub qd: Joints,
    /// Actual joint accelerations.
    pub qdd: Joints,
    /// Target positions of the motion generator.
    pub target_q: Joints,
    /// `robot_mode`.
    pub robot_mode: i32,
    /// `safety_mode`.
    pub safety_mode: i32,
    /// When the current protective stop happened.
    pub protective_since: Option<f64>,
    /// `runtime_state`.
    pub runtime_state: u32,
    /// Input registers (written by RTDE clients).
    pub inputs: Registers,
    /// Output registers (written by the program).
    pub outputs: Registers,
    /// The speed slider, 0..1: scales every motion (servoj tracks that much slower).
    pub speed_slider: f64,
    /// Robotiq gripper.
    pub gripper: Gripper,
    /// RTDE watchdog of the running program: (input int register, minimum Hz).
    pub watchdog: Option<(usize, f64)>,
    /// Time each input int register was last written by a client.
    pub input_int_written: [f64; 48],
    /// Messages of the program and the safety system, newest last (bounded).
    pub log: Vec<String>,
    /// Name of the running or last program.
    pub program_name: &'static str,
    motion: Motion,
    program: Program,
    kin: Ur5eKinematics,
    /// The DLO world on the table, when one is placed ([`SimState::place_world`]).
    pub world: Option<World>,
    /// The TCP the world's gripper holds the DLO at (fingertip centre in the flange frame).
    world_tool: Ur5eKinematics,
}

/// `speed_scaling`: the simulated controller's trajectory limiter never slows a motion (the
/// speed slider is reported apart, as `target_speed_fraction`).
pub const SPEED_SCALING: f64 = 1.0;

/// The Robotiq position (0–255) at or above which the fingers hold the DLO.
pub const FINGERS_HOLD: f64 = 0.8 * 255.0;

impl SimState {
    /// A powered, running, idle UR5e at `q`.
    pub fn new(q: Joints, period: f64) -> Self {
        Self {
            step: 0,
            t: 0.0,
            period,
            q,
            qd: [0.0; JOINTS],
            qdd: [0.0; JOINTS],
            target_q: q,
            robot_mode: robot_mode::RUNNING,
            safety_mode: safety_mode::NORMAL,
            protective_since: None,
            runtime_state: runtime_state::STOPPED,
            inputs: Registers::default(),
            outputs: Registers::default(),
            speed_slider: 1.0,
            gripper: Gripper {
                active: false,
                go: false,
                target: 0,
                position: 0.0,
                speed: 255,
                force: 100,
            },
            watchdog: None,
            input_int_written: [0.0; 48],
            log: Vec::new(),
            program_name: "<unnamed>",
            motion: Motion::Still,
            program: Program::None,
            kin: Ur5eKinematics::new([0.0; 3]),
            world: None,
            world_tool: Ur5eKinematics::new([0.0; 3]),
        }
    }

    /// The TCP (fingertip centre `tool_offset` from the flange) and the tool's z axis at the
    /// current joints, base frame.
    fn tool(&self) -> ([f64; 3], [f64; 3]) {
        let flange = self.world_tool.link_frames(&self.q)[JOINTS - 1];
        let tcp = flange * nalgebra::Point3::from(self.world_tool.tool_offset);
        let z = flange.rotation * nalgebra::Vector3::z();
        ([tcp.x, tcp.y, tcp.z], [z.x, z.y, z.z])
    }

    /// Puts the DLO world of `task` with `material` (drawn from `seed`) on the table around the
    /// gripper's TCP (fingertip centre `tool_offset` from the flange), the gripper activated and
    /// closed on the DLO's end.
    pub fn place_world(
        &mut self,
        task: Task,
        material: Material,
        seed: u64,
        tool_offset: [f64; 3],
    ) {
        let params = crate::dlo::DloParams::of(material);
        let physics = dlo_config::WorldConfig::default();
        self.place_world_with(task, material, params, seed, tool_offset, &physics);
    }

    /// As [`SimState::place_world`] with the DLO's parameters given (`material`'s varied, say)
    /// and the world's optional physics (a configuration's `[world]`).
    pub fn place_world_with(
        &mut self,
        task: Task,
        material: Material,
        params: crate::dlo::DloParams,
        seed: u64,
        tool_offset: [f64; 3],
        physics: &dlo_config::WorldConfig,
    ) {
        self.world_tool = Ur5eKinematics::new(tool_offset);
        let (tcp, z) = self.tool();
        let mut world = World::with_params(task, material, params, seed, tcp, z);
        world.set_physics(physics);
        self.world = Some(world);
        self.gripper.active = true;
        self.gripper.go = true;
        self.gripper.target = 255;
        self.gripper.position = 255.0;
        self.note(format!(
            "DLO world: {} on the {} board, seed {seed}",
            material.name(),
            task.name()
        ));
    }

    fn note(&mut self, msg: String) {
        if self.log.len() >= 256 {
            self.log.remove(0);
        }
        self.log.push(msg);
    }

    /// What this step publishes.
    pub fn snapshot(&self) -> Snapshot {
        Snapshot {
            step: self.step,
            t: self.t,
            q: self.q,
            qd: self.qd,
            qdd: self.qdd,
            target_q: self.target_q,
            tcp: self.tcp_pose(),
            tcp_force: self.tcp_force(),
            robot_mode: self.robot_mode,
            safety_mode: self.safety_mode,
            runtime_state: self.runtime_state,
            robot_status_bits: self.robot_status_bits(),
            safety_status_bits: self.safety_status_bits(),
            // The controller's trajectory limiter never slows anything here; the slider is
            // reported apart, as a real controller does (drivers use their product).
            speed_scaling: SPEED_SCALING,
            target_speed_fraction: self.speed_slider,
            inputs: self.inputs,
            outputs: self.outputs,
        }
    }

    /// TCP pose `[x, y, z, rx, ry, rz]` (flange; rotation vector).
    pub fn tcp_pose(&self) -> [f64; 6] {
        let frames = self.kin.link_frames(&self.q);
        let f = frames[JOINTS - 1];
        let r = f.rotation.scaled_axis();
        [
            f.translation.x,
            f.translation.y,
            f.translation.z,
            r.x,
            r.y,
            r.z,
        ]
    }

    /// `actual_TCP_force` `[fx, fy, fz, tx, ty, tz]`, N and N·m, base frame: what the DLO held
    /// between the fingers puts on the tool (the tool's own weight is the payload the
    /// controller compensates), the moment about the point `actual_TCP_pose` reports (the
    /// flange: no TCP offset is set here). Zero without a world or once the DLO is released,
    /// as the UR5e's tool force/torque sensor reads with nothing in the gripper.
    pub fn tcp_force(&self) -> [f64; 6] {
        let Some(w) = self.world.as_ref().and_then(|w| w.grip_wrench()) else {
            return [0.0; 6];
        };
        // The world's moment is about the fingertips; about the flange it gains r × F, r the
        // tool offset turned into the base frame (one forward kinematics).
        let flange = self.world_tool.link_frames(&self.q)[JOINTS - 1];
        let r = flange.rotation * nalgebra::Vector3::from(self.world_tool.tool_offset);
        let f = nalgebra::Vector3::new(w[0], w[1], w[2]);
        let m = nalgebra::Vector3::new(w[3], w[4], w[5]) + r.cross(&f);
        [f.x, f.y, f.z, m.x, m.y, m.z]
    }

    /// `robot_status_bits`: bit 0 power on, bit 1 program running.
    pub fn robot_status_bits(&self) -> u32 {
        use ur_link::status::robot_status;
        let mut bits = 0;
        if self.robot_mode != robot_mode::POWER_OFF {
            bits |= robot_status::POWER_ON;
        }
        if self.runtime_state == runtime_state::PLAYING {
            bits |= robot_status::PROGRAM_RUNNING;
        }
        bits
    }

    /// `safety_status_bits`: bit 0 normal, 2 protective stop, 6 robot e-stop, 7 e-stopped,
    /// 10 stopped due to safety.
    pub fn safety_status_bits(&self) -> u32 {
        match self.safety_mode {
            safety_mode::NORMAL => safety_status::NORMAL,
            safety_mode::PROTECTIVE_STOP => {
                safety_status::PROTECTIVE_STOPPED | safety_status::STOPPED_DUE_TO_SAFETY
            }
            safety_mode::ROBOT_EMERGENCY_STOP => {
                safety_status::ROBOT_EMERGENCY_STOPPED
                    | safety_status::EMERGENCY_STOPPED
                    | safety_status::STOPPED_DUE_TO_SAFETY
            }
            _ => safety_status::STOPPED_DUE_TO_SAFETY,
        }
    }

    /// The program is running.
    pub fn program_running(&self) -> bool {
        self.runtime_state == runtime_state::PLAYING
    }

    /// Moves the speed slider (pendant, or RTDE `speed_slider_fraction`); a non-finite value is
    /// ignored, others are clamped to 0..1.
    pub fn set_speed_slider(&mut self, fraction: f64) {
        if fraction.is_finite() {
            let f = fraction.clamp(0.0, 1.0);
            if f != self.speed_slider {
                self.speed_slider = f;
                self.note(format!("speed slider at {:.0} %", f * 100.0));
            }
        }
    }

    /// Stops the running program (dashboard `stop`, watchdog, script `halt`).
    pub fn stop_program(&mut self, why: &str) {
        if self.runtime_state == runtime_state::PLAYING {
            self.note(format!("program {} stopped: {why}", self.program_name));
        }
        self.runtime_state = runtime_state::STOPPED;
        if let Program::DloServo(_) = self.program {
            self.outputs.int[urscript::OUT_STATE] = urscript::STATE_STOPPED;
        }
        self.program = Program::None;
        self.watchdog = None;
        if !matches!(self.motion, Motion::Still) {
            self.motion = Motion::Stop { acceleration: 4.0 };
        }
    }

    /// Raises a protective stop (the safety system's reaction to a violation, or injected).
    pub fn protective_stop(&mut self, why: &str) {
        if self.safety_mode == safety_mode::NORMAL {
            self.note(format!("protective stop: {why}"));
            self.safety_mode = safety_mode::PROTECTIVE_STOP;
            self.protective_since = Some(self.t);
            self.stop_program("protective stop");
            // Stop category 2 within the UR5e's 50 ms stopping time: modelled as an immediate halt.
            self.qd = [0.0; JOINTS];
            self.motion = Motion::Still;
            self.target_q = self.q;
        }
    }

    /// Emergency stop pressed (`true`) or released (`false`).
    pub fn emergency_stop(&mut self, pressed: bool) {
        if pressed {
            self.note("emergency stop".into());
            self.safety_mode = safety_mode::ROBOT_EMERGENCY_STOP;
            self.stop_program("emergency stop");
            self.qd = [0.0; JOINTS];
            self.motion = Motion::Still;
            self.robot_mode = robot_mode::POWER_OFF;
        } else if self.safety_mode == safety_mode::ROBOT_EMERGENCY_STOP {
            self.safety_mode = safety_mode::NORMAL;
        }
    }

    /// Accepts a script sent to a script port.
    pub fn upload_script(&mut self, text: &str) -> ScriptVerdict {
        let first = text
            .lines()
            .find(|l| !l.trim().is_empty())
            .unwrap_or("")
            .trim();
        if self.safety_mode != safety_mode::NORMAL || self.robot_mode != robot_mode::RUNNING {
            return ScriptVerdict::Rejected(format!(
                "Robot not ready: robot mode {}, safety mode {}; the program was not started",
                self.robot_mode, self.safety_mode
            ));
        }
        if let Some(params) = ServoProgramParams::parse(text) {
            self.stop_program("replaced by a new program");
            self.program = Program::DloServo(DloServo {
                params,
                last_seq: self.inputs.int[urscript::IN_SEQ],
                target: self.q,
                vel: [0.0; JOINTS],
                missed: 0,
                started: false,
            });
            self.outputs.int[urscript::OUT_STATE] = urscript::STATE_RUNNING;
            self.watchdog = Some((urscript::IN_SEQ, params.watchdog_hz));
            self.input_int_written[urscript::IN_SEQ] = self.t;
            self.runtime_state = runtime_state::PLAYING;
            self.program_name = "dlo_servo";
            self.motion = Motion::Still;
            self.note("dlo-servo servo program started".into());
            ScriptVerdict::DloServoStarted
        } else if first == "def rtde_control():" {
            let offset = |key: &str| {
                text.lines()
                    .find_map(|l| {
                        l.trim()
                            .strip_prefix(key)?
                            .trim()
                            .strip_prefix('=')?
                            .trim()
                            .parse::<usize>()
                            .ok()
                    })
                    .filter(|&o| o == 24)
                    .unwrap_or(0)
            };
            self.stop_program("replaced by a new program");
            let prog = UrRtde {
                offset_int: offset("reg_offset_int"),
                offset_double: offset("reg_offset_float"),
                busy: None,
            };
            // What the script's start-up writes: reset_async_progress() and signal_ready().
            self.outputs.int[2 + prog.offset_int] = 65536;
            self.outputs.int[prog.offset_int] = 1;
            self.program = Program::UrRtde(prog);
            self.runtime_state = runtime_state::PLAYING;
            self.program_name = "rtde_control";
            self.motion = Motion::Still;
            self.note("RTDE Control Script Loaded (simulated)".into());
            ScriptVerdict::UrRtdeStarted
        } else if first.starts_with("def ") || first.starts_with("sec ") {
            ScriptVerdict::Rejected(format!(
                "Compile error: this simulated controller runs only the dlo-servo servo program and ur_rtde's rtde_control script, not `{first}`"
            ))
        } else {
            ScriptVerdict::Rejected(
                "syntax_error_on_line:1: script must start with `def name():`".into(),
            )
        }
    }

    /// Dashboard `unlock protective stop`.
    pub fn unlock_protective_stop(&mut self) -> Result<(), String> {
        match self.protective_since {
            Some(since) if self.safety_mode == safety_mode::PROTECTIVE_STOP => {
                if self.t - since < UNLOCK_DELAY {
                    Err("Cannot unlock protective stop until 5s after occurrence. Always inspect cause of protective stop before unlocking".into())
                } else {
                    self.safety_mode = safety_mode::NORMAL;
                    self.protective_since = None;
                    Ok(())
                }
            }
            _ => Ok(()),
        }
    }

    /// One 500 Hz control step.
    pub fn advance(&mut self) {
        self.step += 1;
        self.t = self.step as f64 * self.period;
        self.check_watchdog();
        self.run_program();
        self.move_joints();
        self.move_gripper();
        self.step_world();
    }

    /// One step of the DLO world from the arm and the fingers as they are now; what it notices
    /// goes to the controller log.
    fn step_world(&mut self) {
        if self.world.is_none() {
            return;
        }
        let (tcp, z) = self.tool();
        let closed = self.gripper.position >= FINGERS_HOLD;
        let Some(world) = self.world.as_mut() else {
            return;
        };
        let before = world.events().len();
        world.step(tcp, z, closed);
        let fresh: Vec<String> = world.events()[before..]
            .iter()
            .map(describe_world_event)
            .collect();
        for line in fresh {
            self.note(line);
        }
    }

    fn check_watchdog(&mut self) {
        if let Some((reg, hz)) = self.watchdog
            && self.program_running()
            && self.t - self.input_int_written[reg] > 1.0 / hz
        {
            self.stop_program("RTDE watchdog: input_int_register not updated");
        }
    }

    fn run_program(&mut self) {
        match self.program {
            Program::None => {}
            Program::DloServo(mut p) => {
                if p.started && self.inputs.int[urscript::IN_MODE] == urscript::MODE_STOP {
                    let a = p.params.stop_acceleration;
                    self.stop_program("stop requested by the host");
                    self.motion = Motion::Stop { acceleration: a };
                    return;
                }
                let seq = self.inputs.int[urscript::IN_SEQ];
                if seq != p.last_seq {
                    p.last_seq = seq;
                    p.target = std::array::from_fn(|i| self.inputs.double[urscript::IN_Q + i]);
                    p.vel = std::array::from_fn(|i| self.inputs.double[urscript::IN_QD + i]);
                    p.missed = 0;
                    p.started = true;
                    self.outputs.int[urscript::OUT_ECHO] = seq;
                } else if p.started {
                    p.missed += 1;
                    if p.missed > p.params.max_missed {
                        let a = p.params.stop_acceleration;
                        let why = format!(
                            "no new target from the host for {} steps (last sequence number {}, t = {:.3} s)",
                            p.missed, p.last_seq, self.t
                        );
                        self.stop_program(&why);
                        self.motion = Motion::Stop { acceleration: a };
                        return;
                    }
                    let h = self.period;
                    p.target = std::array::from_fn(|i| p.target[i] + p.vel[i] * h);
                }
                if p.started {
                    self.servo_to(p.target, p.params.lookahead, p.params.gain);
                }
                if self.program_running() {
                    self.program = Program::DloServo(p);
                }
            }
            Program::UrRtde(p) => self.run_ur_rtde(p),
        }
    }

    /// Starts or updates `servoj` (a non-finite target is refused with a protective stop; the
    /// speed check happens in the joint model).
    fn servo_to(&mut self, target: Joints, lookahead: f64, gain: f64) {
        if let Some(i) = (0..JOINTS).find(|&i| !target[i].is_finite()) {
            self.protective_stop(&format!("joint {i} servoj target is not a number"));
            return;
        }
        self.motion = Motion::Servo {
            target,
            lookahead: lookahead.clamp(0.03, 0.2),
            gain: gain.clamp(100.0, 2000.0),
        };
    }

    fn run_ur_rtde(&mut self, mut p: UrRtde) {
        let (oi, od) = (p.offset_int, p.offset_double);
        let cmd = self.inputs.int[oi];
        let dbl = |k: usize| self.inputs.double[od + k];
        let q6: Joints = std::array::from_fn(|i| self.inputs.double[od + i]);
        const READY: i32 = 1;
        const DONE: i32 = 2;
        match cmd {
            0 => {
                p.busy = None;
                self.outputs.int[oi] = READY;
            }
            11 => {
                // servoJ: q, speed, acceleration, time, lookahead, gain.
                self.servo_to(q6, dbl(9), dbl(10));
                self.outputs.int[oi] = READY;
            }
            9 => {
                self.motion = Motion::Speed {
                    qd: q6,
                    acceleration: dbl(6).max(0.1),
                };
                self.outputs.int[oi] = READY;
            }
            255 => {
                self.stop_program("stopScript");
                return;
            }
            99 => self.outputs.int[oi] = READY,
            1 | 15 | 16 => {
                if p.busy.is_none() {
                    p.busy = Some(cmd);
                    self.outputs.int[oi] = 0;
                    self.motion = match cmd {
                        1 => Motion::Move {
                            target: q6,
                            speed: dbl(6).clamp(0.01, PI),
                            acceleration: dbl(7).clamp(0.01, 40.0),
                        },
                        _ => Motion::Stop {
                            acceleration: dbl(0).clamp(0.1, 40.0),
                        },
                    };
                } else if matches!(self.motion, Motion::Still) {
                    self.outputs.int[oi] = DONE;
                }
            }
            other => {
                if p.busy != Some(other) {
                    p.busy = Some(other);
                    self.note(format!(
                        "ur_rtde command {other} is not simulated; reported done"
                    ));
                }
                self.outputs.int[oi] = DONE;
            }
        }
        if self.program_running() {
            self.program = Program::UrRtde(p);
        }
    }

    fn move_joints(&mut self) {
        let h = self.period;
        let old_qd = self.qd;
        let scale = self.speed_slider.clamp(0.0, 1.0);
        match self.motion {
            Motion::Still => self.qd = [0.0; JOINTS],
            Motion::Servo {
                target,
                lookahead,
                gain,
            } => {
                // servoj: first-order lag of about the lookahead time, faster with more gain.
                let tau = (lookahead * 300.0 / gain.max(1.0))
                    .clamp(h, 0.2)
                    .max(lookahead * 0.5);
                let alpha = 1.0 - (-h / tau).exp();
                for i in 0..JOINTS {
                    self.qd[i] = (target[i] - self.q[i]) * alpha * scale / h;
                }
                self.target_q = target;
                // The safety system watches the actual joint speed: a target the joint controller
                // cannot reach within the speed limit (a jump) trips it, as on a real UR5e.
                if let Some(i) = (0..JOINTS).find(|&i| self.qd[i].abs() > SPEED_LIMIT) {
                    let v = self.qd[i];
                    self.qd = [0.0; JOINTS];
                    self.protective_stop(&format!(
                        "joint {i} speed limit: servoj would need {v:.2} rad/s"
                    ));
                    return;
                }
            }
            Motion::Speed { qd, acceleration } => {
                for i in 0..JOINTS {
                    let dv =
                        (qd[i] * scale - self.qd[i]).clamp(-acceleration * h, acceleration * h);
                    self.qd[i] = (self.qd[i] + dv).clamp(-PI, PI);
                }
            }
            Motion::Move {
                target,
                speed,
                acceleration,
            } => {
                let mut done = true;
                for i in 0..JOINTS {
                    let e = target[i] - self.q[i];
                    let brake = (2.0 * acceleration * e.abs()).sqrt();
                    let v_des = e.signum() * (speed * scale).min(brake).min(e.abs() / h);
                    let dv = (v_des - self.qd[i]).clamp(-acceleration * h, acceleration * h);
                    self.qd[i] += dv;
                    if e.abs() > 1e-6 || self.qd[i].abs() > 1e-6 {
                        done = false;
                    }
                }
                self.target_q = target;
                if done {
                    self.qd = [0.0; JOINTS];
                    self.motion = Motion::Still;
                }
            }
            Motion::Stop { acceleration } => {
                let mut still = true;
                for i in 0..JOINTS {
                    let v = self.qd[i];
                    let dv = acceleration * h;
                    self.qd[i] = if v.abs() <= dv {
                        0.0
                    } else {
                        v - dv * v.signum()
                    };
                    still &= self.qd[i] == 0.0;
                }
                if still {
                    self.motion = Motion::Still;
                }
            }
        }
        for i in 0..JOINTS {
            self.q[i] += self.qd[i] * h;
            self.qdd[i] = (self.qd[i] - old_qd[i]) / h;
        }
        if let Some(i) = (0..JOINTS).find(|&i| self.q[i].abs() > POSITION_LIMIT) {
            self.protective_stop(&format!("joint {i} position limit"));
        }
        if matches!(self.motion, Motion::Still | Motion::Stop { .. }) {
            self.target_q = self.q;
        }
    }

    fn move_gripper(&mut self) {
        let g = &mut self.gripper;
        if g.active && g.go {
            // Full stroke (255) in 0.7 s at full speed, like a 2F-85.
            let rate = 255.0 / 0.7 * (0.2 + 0.8 * g.speed as f64 / 255.0) * self.period;
            let e = g.target as f64 - g.position;
            g.position += e.clamp(-rate, rate);
        }
    }

    /// Handles one Robotiq socket command line (`SET VAR v [VAR v …]` or `GET VAR`); returns the
    /// reply line.
    pub fn gripper_command(&mut self, line: &str) -> String {
        let words: Vec<&str> = line.split_whitespace().collect();
        let g = &mut self.gripper;
        match words.as_slice() {
            ["SET", pairs @ ..] if !pairs.is_empty() && pairs.len() % 2 == 0 => {
                for pair in pairs.chunks(2) {
                    let Ok(v) = pair[1].parse::<u32>() else {
                        return "?".into();
                    };
                    let v8 = v.min(255) as u8;
                    match pair[0] {
                        "ACT" => {
                            g.active = v != 0;
                            if !g.active {
                                g.go = false;
                            }
                        }
                        "GTO" => g.go = v != 0,
                        "POS" => g.target = v8,
                        "SPE" => g.speed = v8,
                        "FOR" => g.force = v8,
                        _ => return "?".into(),
                    }
                }
                "ack".into()
            }
            ["GET", var] => {
                let var = *var;
                let value = match var {
                    "ACT" => g.active as u32,
                    "GTO" => g.go as u32,
                    "STA" => {
                        if g.active {
                            3
                        } else {
                            0
                        }
                    }
                    "POS" => g.position.round() as u32,
                    "PRE" => g.target as u32,
                    "SPE" => g.speed as u32,
                    "FOR" => g.force as u32,
                    "OBJ" => {
                        if (g.position - g.target as f64).abs() < 0.5 {
                            3
                        } else {
                            0
                        }
                    }
                    "FLT" => 0,
                    _ => return "?".into(),
                };
                format!("{var} {value}")
            }
            _ => "?".into(),
        }
    }

    /// Handles one dashboard command; returns the reply line (`None`: close the connection).
    pub fn dashboard_command(&mut self, line: &str) -> Option<String> {
        let cmd = line.trim();
        let mode_name = |m: i32| match m {
            robot_mode::POWER_OFF => "POWER_OFF",
            robot_mode::IDLE => "IDLE",
            robot_mode::RUNNING => "RUNNING",
            _ => "UNKNOWN",
        };
        let safety_name = |m: i32| match m {
            safety_mode::NORMAL => "NORMAL",
            safety_mode::PROTECTIVE_STOP => "PROTECTIVE_STOP",
            safety_mode::ROBOT_EMERGENCY_STOP => "ROBOT_EMERGENCY_STOP",
            _ => "UNDEFINED",
        };
        Some(match cmd {
            "quit" => return None,
            "power on" => {
                if self.safety_mode == safety_mode::ROBOT_EMERGENCY_STOP {
                    "Powering on failed: emergency stop is active".into()
                } else {
                    if self.robot_mode == robot_mode::POWER_OFF {
                        self.robot_mode = robot_mode::IDLE;
                    }
                    "Powering on".into()
                }
            }
            "power off" => {
                self.stop_program("power off");
                self.robot_mode = robot_mode::POWER_OFF;
                "Powering off".into()
            }
            "brake release" => {
                if self.robot_mode == robot_mode::IDLE {
                    self.robot_mode = robot_mode::RUNNING;
                }
                "Brake releasing".into()
            }
            "play" => {
                if self.program_running() {
                    "Starting program".into()
                } else {
                    "Failed to execute: play".into()
                }
            }
            "stop" => {
                self.stop_program("dashboard stop");
                "Stopped".into()
            }
            "pause" => "Pausing program".into(),
            "unlock protective stop" => match self.unlock_protective_stop() {
                Ok(()) => "Protective stop releasing".into(),
                Err(e) => e,
            },
            "close safety popup" => "closing safety popup".into(),
            "close popup" => "closing popup".into(),
            "robotmode" => format!("Robotmode: {}", mode_name(self.robot_mode)),
            "safetymode" => format!("Safetymode: {}", safety_name(self.safety_mode)),
            "safetystatus" => format!("Safetystatus: {}", safety_name(self.safety_mode)),
            "programState" => {
                let state = if self.program_running() {
                    "PLAYING"
                } else {
                    "STOPPED"
                };
                format!("{state} {}", self.program_name)
            }
            "running" => format!("Program running: {}", self.program_running()),
            "PolyscopeVersion" => "URSoftware 5.15.0.1 (Jan 01 2025)".into(),
            "version" => "5.15.0.1".into(),
            "get serial number" => "20235500001".into(),
            "get robot model" => "UR5".into(),
            "is in remote control" => "true".into(),
            "isProgramSaved" => format!("true {}", self.program_name),
            "get loaded program" => format!("Loaded program: {}", self.program_name),
            _ if cmd.starts_with("load ") => format!("Loading program: {}", &cmd[5..]),
            _ => format!("could not understand: '{cmd}'"),
        })
    }
}

/// A world event as a controller log line.
fn describe_world_event(e: &WorldEvent) -> String {
    match e {
        WorldEvent::OverTension { t, strain, tension } => format!(
            "DLO over-tension at t = {t:.3} s: stretched {:.1} %, {tension:.1} N",
            strain * 100.0
        ),
        WorldEvent::Released { t } => format!("DLO released at t = {t:.3} s"),
        WorldEvent::Judged { t, verdict } => format!("DLO judged at t = {t:.3} s: {verdict}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const HOME: Joints = [0.0, -1.57, 1.57, -1.57, -1.57, 0.0];

    /// Writes the six targets: home, with joint 0 at `q0`.
    fn targets(s: &mut SimState, q0: f64) {
        for i in 0..JOINTS {
            s.inputs.double[urscript::IN_Q + i] = HOME[i];
        }
        s.inputs.double[urscript::IN_Q] = q0;
    }

    fn running_servo() -> SimState {
        let mut s = SimState::new(HOME, 0.002);
        let v = s.upload_script(&ServoProgramParams::default().render());
        assert_eq!(v, ScriptVerdict::DloServoStarted);
        s
    }

    #[test]
    fn actual_tcp_force_reads_what_the_held_dlo_puts_on_the_tool_and_zero_without_one() {
        use crate::outputs::OutField;
        use ur_link::rtde::types::Value;
        let mut s = SimState::new(HOME, 0.002);
        s.advance();
        let (force, _) = OutField::resolve("actual_TCP_force").expect("a standard output");
        assert_eq!(force, OutField::TcpForce);
        assert_eq!(force.value(&s.snapshot()), Value::Vector6d([0.0; 6]));
        let tool = [0.0, 0.0, 0.15];
        s.place_world(Task::C, Material::Cotton, 0, tool);
        for _ in 0..50 {
            s.advance();
        }
        let w = s
            .world
            .as_ref()
            .and_then(|w| w.grip_wrench())
            .expect("held");
        let snap = s.snapshot();
        assert_eq!(snap.tcp_force[..3], w[..3], "the force as the world has it");
        assert!(w[2] < 0.0, "cotton hangs from the gripper: {w:?}");
        // About the flange the moment gains (fingertips − flange) × F: 15 cm along the tool
        // axis, so for a force across the tool the moment grows by about 0.15·|F|.
        let (tcp, _) = s.tool();
        let flange = s.tcp_pose();
        let r = [tcp[0] - flange[0], tcp[1] - flange[1], tcp[2] - flange[2]];
        let expected_tx = w[3] + r[1] * w[2] - r[2] * w[1];
        assert!((snap.tcp_force[3] - expected_tx).abs() < 1e-12);
        let (scalar, _) = OutField::resolve("tcp_force_scalar").expect("a standard output");
        let Value::Double(magnitude) = scalar.value(&snap) else {
            panic!("tcp_force_scalar is a double")
        };
        let norm = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt();
        assert!((magnitude - norm).abs() < 1e-15 && magnitude > 0.0);
        // Open the fingers: the DLO falls free and the tool carries nothing.
        s.gripper.target = 0;
        for _ in 0..500 {
            s.advance();
        }
        assert!(!s.world.as_ref().expect("placed").held());
        assert_eq!(s.snapshot().tcp_force, [0.0; 6]);
    }

    #[test]
    fn servo_program_follows_targets_and_echoes_the_counter() {
        let mut s = running_servo();
        for k in 1..=500 {
            s.inputs.int[urscript::IN_SEQ] = k;
            s.input_int_written[urscript::IN_SEQ] = s.t;
            targets(&mut s, 0.1 * (k as f64 / 500.0));
            s.advance();
        }
        assert!(s.program_running());
        assert_eq!(s.outputs.int[urscript::OUT_ECHO], 500);
        assert!((s.q[0] - 0.1).abs() < 0.01, "{}", s.q[0]);
    }

    #[test]
    fn servo_program_stops_by_itself_when_the_host_goes_quiet() {
        let mut s = running_servo();
        for k in 1..=100 {
            s.inputs.int[urscript::IN_SEQ] = k;
            s.input_int_written[urscript::IN_SEQ] = s.t;
            targets(&mut s, 0.002 * k as f64);
            s.advance();
        }
        // Host silent (but its RTDE packages keep arriving): dead-reckon max_missed steps, then stop.
        let mut stopped_after = None;
        for n in 1..=300 {
            s.input_int_written[urscript::IN_SEQ] = s.t;
            s.advance();
            if !s.program_running() && stopped_after.is_none() {
                stopped_after = Some(n);
            }
        }
        assert_eq!(stopped_after, Some(11));
        // stopj(4) from about 1 rad/s takes 0.25 s.
        assert!(
            s.qd.iter().all(|v| *v == 0.0),
            "stopj brought the arm to rest: {:?}",
            s.qd
        );
        assert_eq!(s.outputs.int[urscript::OUT_STATE], 0);
    }

    #[test]
    fn watchdog_stops_the_program_when_no_packages_arrive() {
        let mut s = running_servo();
        for _ in 0..30 {
            s.advance();
        }
        assert!(!s.program_running());
        assert!(s.log.iter().any(|l| l.contains("watchdog")));
    }

    #[test]
    fn speed_violation_is_a_protective_stop_unlockable_after_5s() {
        let mut s = running_servo();
        s.inputs.int[urscript::IN_SEQ] = 1;
        targets(&mut s, 0.5); // 0.5 rad in one 2 ms step
        s.input_int_written[urscript::IN_SEQ] = s.t;
        s.advance();
        assert_eq!(s.safety_mode, safety_mode::PROTECTIVE_STOP);
        assert!(!s.program_running());
        assert!(
            s.dashboard_command("unlock protective stop")
                .unwrap()
                .starts_with("Cannot unlock")
        );
        for _ in 0..2500 {
            s.advance();
        }
        assert_eq!(
            s.dashboard_command("unlock protective stop").unwrap(),
            "Protective stop releasing"
        );
        assert_eq!(s.safety_mode, safety_mode::NORMAL);
    }

    #[test]
    fn other_scripts_get_a_controller_error() {
        let mut s = SimState::new([0.0; 6], 0.002);
        match s.upload_script("def my_prog():\n  movej([0,0,0,0,0,0])\nend\n") {
            ScriptVerdict::Rejected(msg) => assert!(msg.contains("Compile error"), "{msg}"),
            other => panic!("{other:?}"),
        }
        assert!(!s.program_running());
    }

    #[test]
    fn gripper_socket_commands() {
        let mut s = SimState::new([0.0; 6], 0.002);
        assert_eq!(s.gripper_command("SET ACT 1"), "ack");
        assert_eq!(s.gripper_command("GET STA"), "STA 3");
        assert_eq!(s.gripper_command("SET POS 200"), "ack");
        assert_eq!(s.gripper_command("SET GTO 1"), "ack");
        for _ in 0..500 {
            s.advance();
        }
        assert_eq!(s.gripper_command("GET POS"), "POS 200");
        assert_eq!(s.gripper_command("GET OBJ"), "OBJ 3");
        assert_eq!(s.gripper_command("FOO"), "?");
    }
}
