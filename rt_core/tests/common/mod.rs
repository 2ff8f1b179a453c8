//! Shared test harness: a servo wired to a virtual UR5e through real rings, stepped on the virtual
//! clock, with every streamed command checked against the limits.
#![allow(dead_code)]

use dlo_config::{Config, Profile};
use ringbuf::traits::Consumer;
use rt_core::chunk::{ACTION_DIM, Chunk};
use rt_core::rings::{LoggerRings, RequestSender, RingSizes, Rings, ServoRequest, WorkerRings};
use rt_core::robot::RobotBackend;
use rt_core::robot::virtual_ur5e::VirtualUr5e;
use rt_core::servo::{OutputMode, Servo, ServoOutput, ServoParams};
use rt_core::telemetry::{ServoEvent, TickTelemetry};
use rt_core::{JOINTS, Joints};

/// Tolerance of the limit checks.
pub const TOL: f64 = 1e-9;

pub fn sim_config() -> Config {
    Config::builtin(Profile::Sim)
}

/// Servo + virtual robot + the other ends of the rings.
pub struct Harness {
    pub servo: Servo,
    pub robot: VirtualUr5e,
    pub worker: WorkerRings,
    pub logger: LoggerRings,
    pub requests: RequestSender,
    pub params: ServoParams,
    pub telemetry: Vec<TickTelemetry>,
    pub events: Vec<ServoEvent>,
    pub outputs: Vec<ServoOutput>,
    /// Check every streamed command against the limits (on by default).
    pub check_limits: bool,
    prev: Option<(ServoOutput, TickTelemetry)>,
}

impl Harness {
    pub fn new(config: &Config) -> Self {
        Self::with_robot(
            config,
            VirtualUr5e::new(VirtualUr5e::home(), config.servo.period_s, 100.0),
        )
    }

    pub fn with_robot(config: &Config, robot: VirtualUr5e) -> Self {
        Self::with_params(config, robot, ServoParams::from_config(&config.servo))
    }

    pub fn with_params(config: &Config, robot: VirtualUr5e, params: ServoParams) -> Self {
        let rings = Rings::new(RingSizes::with_chunks(config.servo.chunk_ring_capacity));
        Self {
            servo: Servo::new(params, rings.servo),
            robot,
            worker: rings.worker,
            logger: rings.logger,
            requests: rings.requests,
            params,
            telemetry: Vec::new(),
            events: Vec::new(),
            outputs: Vec::new(),
            check_limits: true,
            prev: None,
        }
    }

    pub fn now(&self) -> f64 {
        self.robot.time()
    }

    pub fn arm(&mut self) {
        self.requests.send(ServoRequest::Arm).unwrap();
        self.step();
    }

    /// One controller cycle.
    pub fn step(&mut self) -> ServoOutput {
        let fb = self.robot.receive().unwrap();
        let out = self.servo.tick(&fb);
        let _ = self.robot.send(&out);
        while let Some(e) = self.logger.events.try_pop() {
            self.events.push(e);
        }
        let mut last = None;
        while let Some(t) = self.logger.telemetry.try_pop() {
            last = Some(t);
            self.telemetry.push(t);
        }
        if let Some(tel) = last {
            if self.check_limits {
                self.check(&out, &tel);
            }
            self.prev = Some((out, tel));
        }
        self.outputs.push(out);
        out
    }

    pub fn run_for(&mut self, seconds: f64) {
        let n = (seconds / self.params.limits.period).round() as usize;
        for _ in 0..n {
            self.step();
        }
    }

    /// Runs `seconds`, sending a chunk from `source` every `every` seconds. The source is given
    /// the servo's trajectory time (what a worker stamps its chunks with: robot time unless the
    /// speed slider is lowered) and the commanded pose.
    pub fn run_with_source(
        &mut self,
        seconds: f64,
        every: f64,
        source: &mut dyn FnMut(f64, &Joints) -> Option<Chunk>,
    ) {
        let n = (seconds / self.params.limits.period).round() as usize;
        let every_ticks = (every / self.params.limits.period).round().max(1.0) as usize;
        for k in 0..n {
            if k % every_ticks == 0 {
                let pose = self.servo.commanded().map(|s| s.q);
                if let Some(c) = source(self.servo.trajectory_time(), &pose) {
                    let _ = self.worker.chunks.send(c);
                }
            }
            self.step();
        }
    }

    /// Every streamed command is finite and inside every limit; consecutive ones are consistent.
    fn check(&self, out: &ServoOutput, tel: &TickTelemetry) {
        if out.mode != OutputMode::Servo {
            return;
        }
        let lim = &self.params.limits;
        let h = lim.period;
        for i in 0..JOINTS {
            let l = &lim.axes[i];
            let (q, v, a, j) = (tel.cmd_q[i], tel.cmd_v[i], tel.cmd_a[i], tel.cmd_j[i]);
            assert!(
                q.is_finite() && v.is_finite() && a.is_finite() && j.is_finite(),
                "non-finite command at {}",
                tel.t
            );
            assert!(
                q >= l.q_min - TOL && q <= l.q_max + TOL,
                "joint {i} position {q} outside box at t={}",
                tel.t
            );
            assert!(
                v.abs() <= l.v_max + TOL,
                "joint {i} velocity {v} over limit at t={}",
                tel.t
            );
            assert!(
                a.abs() <= l.a_max + TOL,
                "joint {i} acceleration {a} over limit at t={}",
                tel.t
            );
            assert!(
                j.abs() <= l.j_max * (1.0 + TOL) + TOL,
                "joint {i} jerk {j} over limit at t={}",
                tel.t
            );
            assert_eq!(out.q[i], q);
            if let Some((pout, ptel)) = &self.prev
                && pout.mode == OutputMode::Servo
            {
                {
                    let fd_v = (q - ptel.cmd_q[i]) / h;
                    let fd_a = (v - ptel.cmd_v[i]) / h;
                    let fd_j = (a - ptel.cmd_a[i]) / h;
                    assert!(
                        (fd_v - v).abs() < 1e-9,
                        "joint {i}: Δq/h = {fd_v} but v = {v} at t={}\nprev {ptel:?}\nnow {tel:?}",
                        tel.t
                    );
                    assert!(
                        (fd_a - a).abs() < 1e-7,
                        "joint {i}: Δv/h = {fd_a} but a = {a} at t={}",
                        tel.t
                    );
                    assert!(
                        fd_j.abs() <= l.j_max * (1.0 + 1e-6),
                        "joint {i}: Δa/h = {fd_j} over jerk limit at t={}",
                        tel.t
                    );
                }
            }
        }
        assert!(out.gripper.is_finite() && (0.0..=1.0).contains(&out.gripper));
        let p = lim.kinematics.tcp(&out.q);
        assert!(
            lim.workspace.margin(&p) >= -TOL,
            "TCP {p} outside the workspace at t={}",
            tel.t
        );
    }

    pub fn faults(&self) -> Vec<rt_core::telemetry::FaultCause> {
        self.events
            .iter()
            .filter_map(|e| e.fault().map(|(_, c)| c))
            .collect()
    }

    pub fn rejections(&self) -> Vec<rt_core::chunk::ChunkError> {
        self.events
            .iter()
            .filter_map(ServoEvent::rejection)
            .collect()
    }
}

/// A chunk of `n` actions spaced `dt` from an observation at `t_obs`, with joint targets `f(t)`.
pub fn chunk_from(seq: u64, t_obs: f64, dt: f64, n: usize, f: impl Fn(f64) -> Joints) -> Chunk {
    let rows: Vec<[f64; ACTION_DIM]> = (0..n)
        .map(|i| {
            let t = t_obs + (i as f64 + 1.0) * dt;
            let q = f(t);
            let mut row = [0.0; ACTION_DIM];
            row[..JOINTS].copy_from_slice(&q);
            row[JOINTS] = 0.5 + 0.4 * (t * 0.7).sin();
            row
        })
        .collect();
    Chunk::from_actions(seq, t_obs, dt, &rows).unwrap()
}

/// A smooth scripted motion around home: every joint a sine of its own frequency.
pub fn wave(t0: f64) -> impl Fn(f64) -> Joints {
    let home = VirtualUr5e::home();
    move |t| {
        let s = t - t0;
        std::array::from_fn(|i| {
            home[i] + 0.3 * (1.0 - (-(s.max(0.0)) * 2.0).exp()) * (s * (1.3 + 0.4 * i as f64)).sin()
        })
    }
}

/// A scripted policy: a chunk of 16 actions at Δ = 50 ms from "now", following [`wave`].
pub fn wave_source(t0: f64) -> impl FnMut(f64, &Joints) -> Option<Chunk> {
    let f = wave(t0);
    let mut seq = 0;
    move |now, _pose| {
        seq += 1;
        Some(chunk_from(seq, now, 0.05, 16, &f))
    }
}

/// Like [`wave_source`], but each chunk is shifted to start at the servo's commanded pose, as a
/// policy conditioned on the current observation would.
pub fn relative_wave_source(t0: f64, first_seq: u64) -> impl FnMut(f64, &Joints) -> Option<Chunk> {
    let f = wave(t0);
    let mut seq = first_seq - 1;
    move |now, pose| {
        seq += 1;
        let here = f(now);
        let pose = *pose;
        Some(chunk_from(seq, now, 0.05, 16, |t| {
            let q = f(t);
            std::array::from_fn(|i| q[i] + pose[i] - here[i])
        }))
    }
}

/// Checks a recorded telemetry stream with [`rt_core::audit::Audit`]: every streamed command
/// finite and inside every limit, consecutive cycles continuous.
pub fn check_telemetry(params: &ServoParams, samples: &[TickTelemetry]) {
    if let Err(e) = rt_core::audit::Audit::of(&params.limits, samples).verdict() {
        panic!("{e}");
    }
}
