//! One bring-up path for every command that drives the servo (`run`, `faults`, `bench servo`,
//! and the commands that record or evaluate episodes). Two parts, owned separately so that a
//! supervisor can borrow the simulated controller while the servo side is torn down:
//!
//! - [`Robot`]: the controller. The simulated UR5e, started in this process on loopback on its
//!   own 500 Hz clock, or a real UR5e's address; checked ready on its dashboard before anything
//!   connects to RTDE.
//! - [`ServoStack`]: the rings, the servo (with dead reckoning reserved for its backend), the
//!   RT thread and the chunk source. It is torn down in one place: [`ServoStack::finish`] on
//!   the normal path, `Drop` on every early exit (the source stops first, an armed servo is asked
//!   to brake to a hold, then the RT thread stops).
//!
//! Start-up order a caller follows: `Robot::start`, `Robot::connect_rtde`, `ServoStack::start`
//! (disarmed), `first_status`, `start_source`, `arm`.

use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use dlo_config::{Config, RobotKind};
use ml_worker::worker::{WorkerOutcome, WorkerStats};
use rt_core::chunk::ChunkRules;
use rt_core::contract::Limits;
use rt_core::rings::{LoggerRings, RequestSender, RingSizes, Rings, ServoRequest, WorkerRings};
use rt_core::robot::RobotBackend;
use rt_core::rt_thread::{self, Clocking, RtSettings, RunOutcome};
use rt_core::scripted::{self, SourceStats};
use rt_core::servo::{Servo, ServoParams};
use rt_core::telemetry::ServoStatus;
use sim::{Ports, SimController, SimOptions, WorldSpec};
use ur_link::dashboard::DashboardClient;
use ur_link::rtde_backend::{RtdeBackend, RtdeBackendConfig};

use crate::supervisor::SourceProbe;

/// How long an armed servo is given to brake to a hold when a stack is dropped early
/// (the longest stop the UR5e limits allow from full speed is well under this).
const DROP_BRAKE_TIME: Duration = Duration::from_secs(3);

/// The controller the servo talks to.
pub struct Robot {
    sim: Option<SimController>,
    host: IpAddr,
    ports: Ports,
}

impl Robot {
    /// Starts the simulated UR5e (`robot.kind = "sim"`) or takes the real one's address
    /// (`robot.host`), then checks on the dashboard that it is ready to be driven. Every error
    /// names what to do; nothing has moved when one is returned.
    pub fn start(config: &Config) -> Result<Self, String> {
        Self::start_with_world(config, None)
    }

    /// [`start`](Self::start), the simulated UR5e holding the DLO of `world` on its board (a
    /// real robot has its own table: `world` is ignored there).
    pub fn start_with_world(config: &Config, world: Option<WorldSpec>) -> Result<Self, String> {
        let ports = Ports::with_offset(config.robot.port_offset);
        let robot = match config.robot.kind {
            RobotKind::Sim => {
                let sim = SimController::start(SimOptions {
                    port_offset: config.robot.port_offset,
                    clock_fifo_priority: crate::priorities::SIM_CLOCK_FIFO,
                    cpu: config.rt.cpu,
                    world,
                    ..SimOptions::default()
                })
                .map_err(|e| {
                    format!(
                        "cannot start the simulated UR5e: {e} (another simulator or controller on these ports? set robot.port_offset)"
                    )
                })?;
                Self {
                    ports: sim.ports(),
                    sim: Some(sim),
                    host: Ipv4Addr::LOCALHOST.into(),
                }
            }
            RobotKind::Ur5e => Self {
                sim: None,
                host: config.robot.host.parse().map_err(|_| {
                    format!(
                        "robot.host = {:?} is not an IP address: give the controller's address with --robot-ip",
                        config.robot.host
                    )
                })?,
                ports,
            },
        };
        robot.check_ready()?;
        Ok(robot)
    }

    /// The simulated controller, when this is one.
    pub fn sim(&self) -> Option<&SimController> {
        self.sim.as_ref()
    }

    /// Whether this is the simulated controller.
    pub fn is_simulated(&self) -> bool {
        self.sim.is_some()
    }

    /// The address of the robot's `port` service.
    pub fn addr(&self, port: u16) -> SocketAddr {
        SocketAddr::new(self.host, port)
    }

    /// Its ports.
    pub fn ports(&self) -> Ports {
        self.ports
    }

    /// RTDE set up (recipes, our servo program started) with the controller.
    pub fn connect_rtde(&self) -> Result<RtdeBackend, String> {
        RtdeBackend::connect(RtdeBackendConfig::new(self.host, self.ports)).map_err(|e| {
            format!(
                "RTDE set-up with {}:{} failed: {e}",
                self.host, self.ports.rtde
            )
        })
    }

    /// Reachable, in remote control, running, no safety stop.
    fn check_ready(&self) -> Result<(), String> {
        let mut d =
            DashboardClient::connect(self.addr(self.ports.dashboard), Duration::from_secs(2))
                .map_err(|e| format!("cannot reach the robot: {e}"))?;
        if !d.is_in_remote_control().map_err(|e| e.to_string())? {
            return Err(
                "the robot is not in remote control: switch it to Remote Control on the teach pendant"
                    .into(),
            );
        }
        let safety = d.safety_status().map_err(|e| e.to_string())?;
        if safety != "NORMAL" {
            return Err(format!(
                "the robot reports safety status {safety}: clear it on the pendant or with `unlock protective stop` after 5 s"
            ));
        }
        let mode = d.robot_mode().map_err(|e| e.to_string())?;
        if mode != "RUNNING" {
            return Err(format!(
                "the robot is in mode {mode}, not RUNNING: power it on and release the brakes"
            ));
        }
        Ok(())
    }
}

/// How the servo side is built: its parameters, ring sizes and thread settings.
#[derive(Debug, Clone)]
pub struct ServoSetup {
    /// The servo's parameters (dead reckoning is reserved for the backend on start).
    pub params: ServoParams,
    /// Ring capacities.
    pub rings: RingSizes,
    /// The RT thread's settings.
    pub rt: RtSettings,
}

impl ServoSetup {
    /// From the configuration, clocked by the robot's 500 Hz output package.
    pub fn from_config(config: &Config) -> Self {
        Self {
            params: ServoParams::from_config(&config.servo),
            rings: RingSizes::with_chunks(config.servo.chunk_ring_capacity),
            rt: RtSettings {
                clocking: Clocking::Robot,
                ..RtSettings::from_config(config)
            },
        }
    }
}

/// The thread that makes chunks.
pub enum ChunkSource {
    /// The scripted wave.
    Scripted {
        /// Its thread.
        thread: JoinHandle<()>,
        /// Its counters.
        stats: Arc<SourceStats>,
    },
    /// The ML worker.
    Worker {
        /// Its thread.
        thread: JoinHandle<WorkerOutcome>,
        /// Its counters.
        stats: Arc<WorkerStats>,
    },
    /// A caller's own source (the fault suite's faulty worker).
    Custom(JoinHandle<()>),
}

impl ChunkSource {
    /// The scripted wave within `config`'s limits.
    pub fn scripted(rings: WorkerRings, config: &Config, stop: Arc<AtomicBool>) -> Self {
        let stats = Arc::new(SourceStats::default());
        let thread = scripted::spawn(
            rings,
            ChunkRules::from_config(&config.servo),
            Limits::from_config(&config.servo),
            stop,
            stats.clone(),
        );
        ChunkSource::Scripted { thread, stats }
    }

    fn thread_finished(&self) -> bool {
        match self {
            ChunkSource::Scripted { thread, .. } | ChunkSource::Custom(thread) => {
                thread.is_finished()
            }
            ChunkSource::Worker { thread, .. } => thread.is_finished(),
        }
    }

    fn join(self) -> SourceEnd {
        match self {
            ChunkSource::Scripted { thread, stats } => {
                let _ = thread.join();
                SourceEnd::Scripted {
                    sent: stats.sent.load(Ordering::Relaxed),
                }
            }
            ChunkSource::Worker { thread, stats } => SourceEnd::Worker {
                outcome: thread.join().map_err(panic_text),
                stats,
            },
            ChunkSource::Custom(thread) => SourceEnd::Custom(thread.join().map_err(panic_text)),
        }
    }
}

impl SourceProbe for ChunkSource {
    fn sent(&self) -> u64 {
        match self {
            ChunkSource::Scripted { stats, .. } => stats.sent.load(Ordering::Relaxed),
            ChunkSource::Worker { stats, .. } => stats.chunks_sent.load(Ordering::Relaxed),
            ChunkSource::Custom(_) => 0,
        }
    }

    fn finished(&self) -> bool {
        self.thread_finished()
    }

    fn latency_ms(&self) -> Option<f64> {
        match self {
            ChunkSource::Worker { stats, .. } => {
                Some(stats.last_latency_us.load(Ordering::Relaxed) as f64 / 1e3)
            }
            _ => None,
        }
    }

    fn material(&self) -> Option<&'static str> {
        match self {
            ChunkSource::Worker { stats, .. } => Some(
                dlo_config::Material::NAMES
                    .get(stats.material.load(Ordering::Relaxed) as usize)
                    .copied()
                    .unwrap_or("(none yet)"),
            ),
            _ => None,
        }
    }
}

/// How a chunk source ended.
pub enum SourceEnd {
    /// The scripted wave, with the chunks it sent.
    Scripted {
        /// Chunks pushed.
        sent: u64,
    },
    /// The ML worker: its outcome (Err: it panicked, with the message) and counters.
    Worker {
        /// What the thread returned.
        outcome: Result<WorkerOutcome, String>,
        /// Its counters.
        stats: Arc<WorkerStats>,
    },
    /// A caller's own source: Err when it panicked, with the message.
    Custom(Result<(), String>),
}

impl SourceEnd {
    /// Chunks the source pushed (0 for a custom source, which counts its own).
    pub fn sent(&self) -> u64 {
        match self {
            SourceEnd::Scripted { sent } => *sent,
            SourceEnd::Worker { stats, .. } => stats.chunks_sent.load(Ordering::Relaxed),
            SourceEnd::Custom(_) => 0,
        }
    }
}

/// A panic payload as text.
fn panic_text(p: Box<dyn std::any::Any + Send>) -> String {
    p.downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| p.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "panic".into())
}

/// The servo side of a running loop: rings, RT thread and chunk source.
pub struct ServoStack<B: RobotBackend + Send + 'static> {
    requests: RequestSender,
    worker: Option<WorkerRings>,
    logger: Option<LoggerRings>,
    stop_servo: Arc<AtomicBool>,
    servo_thread: Option<JoinHandle<RunOutcome<B>>>,
    stop_source: Arc<AtomicBool>,
    source: Option<ChunkSource>,
    armed: bool,
}

impl<B: RobotBackend + Send + 'static> ServoStack<B> {
    /// Makes the rings and starts the RT thread, disarmed, over `backend`.
    pub fn start(backend: B, setup: ServoSetup) -> Result<Self, String> {
        let rings = Rings::new(setup.rings);
        let params = setup
            .params
            .reserve_dead_reckoning(backend.max_dead_reckoning());
        let servo = Servo::new(params, rings.servo);
        let stop_servo = Arc::new(AtomicBool::new(false));
        let servo_thread = rt_thread::spawn(servo, backend, setup.rt, stop_servo.clone())
            .map_err(|e| format!("cannot start the servo thread: {e}"))?;
        Ok(Self {
            requests: rings.requests,
            worker: Some(rings.worker),
            logger: Some(rings.logger),
            stop_servo,
            servo_thread: Some(servo_thread),
            stop_source: Arc::new(AtomicBool::new(false)),
            source: None,
            armed: false,
        })
    }

    /// The first status the servo publishes (the measured pose the worker is built around),
    /// waiting up to `within`. Call before [`start_source`](Self::start_source).
    pub fn first_status(&mut self, within: Duration) -> Result<ServoStatus, String> {
        let rings = self
            .worker
            .as_mut()
            .ok_or("the worker's rings are already handed to the source")?;
        let until = Instant::now() + within;
        loop {
            if let Some(s) = rings.latest_status() {
                return Ok(s);
            }
            if Instant::now() >= until {
                return Err(format!(
                    "the servo published no status within {:.0} s of starting",
                    within.as_secs_f64()
                ));
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    /// The logger's ends of the rings, once (None after the first call).
    pub fn take_logger(&mut self) -> Option<LoggerRings> {
        self.logger.take()
    }

    /// Starts the chunk source: `spawn` gets the worker's rings and the flag that stops it.
    pub fn start_source(
        &mut self,
        spawn: impl FnOnce(WorkerRings, Arc<AtomicBool>) -> std::io::Result<ChunkSource>,
    ) -> Result<(), String> {
        let rings = self
            .worker
            .take()
            .ok_or("the chunk source is already started")?;
        let source = spawn(rings, self.stop_source.clone())
            .map_err(|e| format!("cannot start the chunk source's thread: {e}"))?;
        self.source = Some(source);
        Ok(())
    }

    /// The running source, for progress lines.
    pub fn source(&self) -> Option<&ChunkSource> {
        self.source.as_ref()
    }

    /// Arms the servo: it starts streaming from the measured pose.
    pub fn arm(&mut self) {
        // The ring holds 16 requests and only this side sends: it cannot be full here.
        if self.requests.send(ServoRequest::Arm).is_ok() {
            self.armed = true;
        }
    }

    /// Asks the servo for a controlled stop: it brakes to a hold within its limits (neither
    /// starvation nor a fault). False when the request ring is full (it then brakes when its
    /// queue runs dry).
    pub fn request_stop(&mut self) -> bool {
        self.requests.send(ServoRequest::Stop).is_ok()
    }

    /// Stops the chunk source and joins it (None when none was started).
    pub fn stop_source(&mut self) -> Option<SourceEnd> {
        self.stop_source.store(true, Ordering::Relaxed);
        self.source.take().map(ChunkSource::join)
    }

    /// Stops the RT thread at once, without a last command: the host as it looks when it
    /// freezes (the robot side must stop by itself). [`finish`](Self::finish) then joins it.
    pub fn halt_servo_thread(&self) {
        self.stop_servo.store(true, Ordering::Relaxed);
    }

    /// Stops whatever still runs (source, then the RT thread) and hands back the servo's outcome.
    pub fn finish(mut self) -> RunOutcome<B> {
        let _ = self.stop_source();
        self.stop_servo.store(true, Ordering::Relaxed);
        let thread = self
            .servo_thread
            .take()
            .expect("joined only here or in drop");
        match thread.join() {
            Ok(outcome) => outcome,
            // The RT loop holds no lock and shares nothing that a panic leaves half-written:
            // re-raising on this thread is the honest report.
            Err(p) => std::panic::resume_unwind(p),
        }
    }
}

impl<B: RobotBackend + Send + 'static> Drop for ServoStack<B> {
    fn drop(&mut self) {
        let Some(thread) = self.servo_thread.take() else {
            return;
        };
        let _ = self.stop_source();
        if self.armed && !self.stop_servo.load(Ordering::Relaxed) && self.request_stop() {
            std::thread::sleep(DROP_BRAKE_TIME);
        }
        self.stop_servo.store(true, Ordering::Relaxed);
        let _ = thread.join();
    }
}
