//! The servo's robot backend over RTDE: our servo program on the controller, targets and a
//! sequence counter in input registers 24–47, the controller's 500 Hz output package as the
//! servo's clock, and the program's echo of the counter for the round-trip time.

use std::io::Write;
use std::net::{IpAddr, SocketAddr, TcpStream};
use std::time::Duration;

use hdrhistogram::Histogram;

use crate::Ports;
use crate::rtde::client::RtdeClient;
use crate::rtde::codec::RtdeError;
use crate::rtde::types::Value;
use crate::status;
use crate::urscript::{self, ServoProgramParams};
use rt_core::JOINTS;
use rt_core::robot::{BackendError, RobotBackend};
use rt_core::rt_thread::now_ns;
use rt_core::servo::{OutputMode, RobotFeedback, RobotSafety, ServoOutput};

/// The output fields the servo reads every cycle, in recipe order: the recipe ([`OUTPUTS`]) and
/// the positions the backend reads the values at come from this one list.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(usize)]
enum Out {
    /// Controller time, s.
    Timestamp,
    /// Measured joint positions.
    ActualQ,
    /// Measured joint velocities.
    ActualQd,
    /// [`status::safety_mode`].
    SafetyMode,
    /// [`status::runtime_state`].
    RuntimeState,
    /// [`status::safety_status`] bits.
    SafetyStatusBits,
    /// The trajectory limiter's speed scaling.
    SpeedScaling,
    /// Our servo program's echo of the last applied sequence number.
    Echo,
    /// Our servo program's state (1 running).
    ProgramState,
    /// The speed slider.
    SpeedFraction,
    /// The tool's force/torque sensor.
    TcpForce,
}

/// The output recipe the servo reads every cycle, indexed by [`Out`].
pub const OUTPUTS: [&str; 11] = [
    "timestamp",
    "actual_q",
    "actual_qd",
    "safety_mode",
    "runtime_state",
    "safety_status_bits",
    "speed_scaling",
    "output_int_register_24",
    "output_int_register_25",
    "target_speed_fraction",
    "actual_TCP_force",
];

/// The input recipe the servo writes every cycle: counter, mode, targets, velocities.
pub const INPUTS: [&str; 14] = [
    "input_int_register_24",
    "input_int_register_25",
    "input_double_register_24",
    "input_double_register_25",
    "input_double_register_26",
    "input_double_register_27",
    "input_double_register_28",
    "input_double_register_29",
    "input_double_register_30",
    "input_double_register_31",
    "input_double_register_32",
    "input_double_register_33",
    "input_double_register_34",
    "input_double_register_35",
];

/// How to reach the controller.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RtdeBackendConfig {
    /// Controller address.
    pub host: IpAddr,
    /// Its ports.
    pub ports: Ports,
    /// Servo program parameters.
    pub program: ServoProgramParams,
    /// Output frequency, Hz (500 on e-Series, 125 on CB3).
    pub frequency: f64,
    /// Longest wait for a package before the link counts as lost.
    pub read_timeout: Duration,
}

impl RtdeBackendConfig {
    /// Defaults for a controller at `host`: 500 Hz, 500 ms read timeout. The timeout only
    /// detects a dead link: if the host goes quiet the robot side already stops itself within
    /// 20–40 ms (the program's missed-target bound and its RTDE watchdog). Shorter timeouts
    /// mistake a hypervisor stall (up to ~100 ms on the development VM) for a lost link.
    pub fn new(host: IpAddr, ports: Ports) -> Self {
        Self {
            host,
            ports,
            program: ServoProgramParams::default(),
            frequency: 500.0,
            read_timeout: Duration::from_millis(500),
        }
    }
}

/// Uploads our servo program on the secondary interface.
pub fn upload_program(host: IpAddr, port: u16, params: &ServoProgramParams) -> std::io::Result<()> {
    let mut s = TcpStream::connect_timeout(&SocketAddr::new(host, port), Duration::from_secs(2))?;
    s.write_all(params.render().as_bytes())?;
    s.flush()
}

/// Positions of the output fields in a received package.
const T: usize = Out::Timestamp as usize;
const Q: usize = Out::ActualQ as usize;
const QD: usize = Out::ActualQd as usize;
const SAFETY_MODE: usize = Out::SafetyMode as usize;
const RUNTIME: usize = Out::RuntimeState as usize;
const SAFETY_BITS: usize = Out::SafetyStatusBits as usize;
const SPEED_SCALING: usize = Out::SpeedScaling as usize;
const ECHO: usize = Out::Echo as usize;
const PROGRAM: usize = Out::ProgramState as usize;
const SPEED_FRACTION: usize = Out::SpeedFraction as usize;
const TCP_FORCE: usize = Out::TcpForce as usize;

/// The controller's program is playing and ours says it runs.
fn servo_program_running(v: &[Value]) -> bool {
    v[RUNTIME].as_i64() == Some(status::runtime_state::PLAYING as i64)
        && v[PROGRAM].as_i64() == Some(urscript::STATE_RUNNING as i64)
}

/// The RTDE backend.
pub struct RtdeBackend {
    client: RtdeClient,
    config: RtdeBackendConfig,
    in_id: u8,
    inputs: [Value; 14],
    seq: i32,
    sent_at: Box<[u64; 1024]>,
    last_echo: i32,
    /// Command-to-echo round trip, ns.
    pub round_trip: Histogram<u64>,
    /// Packages received.
    pub packages: u64,
    silent_since: Option<u64>,
}

impl RtdeBackend {
    /// Connects, sets up the recipes, starts the stream and uploads the servo program.
    pub fn connect(config: RtdeBackendConfig) -> Result<Self, RtdeError> {
        let addr = SocketAddr::new(config.host, config.ports.rtde);
        let mut client = RtdeClient::connect(addr, Duration::from_secs(2), config.read_timeout)?;
        client.negotiate()?;
        let version = client.controller_version()?;
        let frequency = if version.major <= 3 {
            config.frequency.min(125.0)
        } else {
            config.frequency
        };
        client.setup_outputs(&OUTPUTS, frequency)?;
        let in_id = client.setup_inputs(&INPUTS)?;
        let mut backend = Self {
            client,
            config,
            in_id,
            inputs: {
                let mut v = [Value::Double(0.0); 14];
                v[0] = Value::Int32(0);
                v[1] = Value::Int32(urscript::MODE_SERVO);
                v
            },
            seq: 0,
            sent_at: Box::new([0; 1024]),
            last_echo: 0,
            round_trip: Histogram::new_with_bounds(1_000, 10_000_000_000, 3).expect("bounds"),
            packages: 0,
            silent_since: None,
        };
        backend.client.start()?;
        // Stream the (unchanging) counter before the program starts, so its watchdog is fed.
        let values = backend.client.receive()?.to_vec();
        backend.seq = values[ECHO].as_i64().unwrap_or(0) as i32;
        backend.inputs[0] = Value::Int32(backend.seq);
        backend.client.send(backend.in_id, &backend.inputs)?;
        backend.start_program()?;
        Ok(backend)
    }

    /// Output packages skipped because the host fell behind and a newer one was waiting.
    pub fn skipped_packages(&self) -> u64 {
        self.client.skipped_packages
    }

    /// (Re-)uploads the servo program and waits up to 2 s for it to report running.
    pub fn start_program(&mut self) -> Result<(), RtdeError> {
        self.inputs[1] = Value::Int32(urscript::MODE_SERVO);
        upload_program(
            self.config.host,
            self.config.ports.secondary,
            &self.config.program,
        )
        .map_err(|e| RtdeError::Io(format!("cannot upload the servo program: {e}")))?;
        for _ in 0..1000 {
            let v = self.client.receive()?;
            let running = servo_program_running(v);
            self.client.send(self.in_id, &self.inputs)?;
            if running {
                return Ok(());
            }
        }
        Err(RtdeError::Io("the servo program did not start within 2 s (is the robot in remote control and out of any stop?)".into()))
    }
}

impl RobotBackend for RtdeBackend {
    fn max_dead_reckoning(&self) -> u32 {
        self.config.program.max_missed
    }

    fn receive(&mut self) -> Result<RobotFeedback, BackendError> {
        loop {
            if let Some(fb) = self.receive_within(self.config.read_timeout)? {
                return Ok(fb);
            }
        }
    }

    fn receive_within(&mut self, wait: Duration) -> Result<Option<RobotFeedback>, BackendError> {
        self.client
            .set_read_timeout(wait)
            .map_err(|_| BackendError::Disconnected("cannot set the RTDE read timeout"))?;
        let v = match self.client.receive() {
            Ok(v) => v,
            Err(RtdeError::Timeout) => {
                let now = now_ns();
                let since = *self.silent_since.get_or_insert(now);
                let waited_ns = now - since;
                if waited_ns as f64 * 1e-9 >= self.config.read_timeout.as_secs_f64() {
                    return Err(BackendError::Timeout {
                        waited_ms: waited_ns as f64 * 1e-6,
                    });
                }
                return Ok(None);
            }
            Err(RtdeError::Closed) => {
                return Err(BackendError::Disconnected(
                    "the controller closed the RTDE connection",
                ));
            }
            Err(_) => return Err(BackendError::Disconnected("RTDE stream corrupt")),
        };
        self.silent_since = None;
        self.packages += 1;
        let q = v[Q].as_vec6().unwrap_or([f64::NAN; JOINTS]);
        let qd = v[QD].as_vec6().unwrap_or([f64::NAN; JOINTS]);
        let safety_mode = v[SAFETY_MODE].as_i64().unwrap_or(0);
        let bits = v[SAFETY_BITS].as_i64().unwrap_or(0);
        let safety = RobotSafety {
            protective_stop: safety_mode == status::safety_mode::PROTECTIVE_STOP as i64
                || bits & status::safety_status::PROTECTIVE_STOPPED as i64 != 0,
            emergency_stop: status::safety_mode::is_emergency_stop(safety_mode)
                || bits
                    & (status::safety_status::ROBOT_EMERGENCY_STOPPED
                        | status::safety_status::EMERGENCY_STOPPED) as i64
                    != 0,
            program_running: servo_program_running(v),
            connected: true,
        };
        let echo = v[ECHO].as_i64().unwrap_or(0) as i32;
        let t = v[T].as_f64().unwrap_or(f64::NAN);
        // As UR's ROS driver does: the trajectory limiter's scaling times the slider. A missing
        // or non-finite value reads as 0 (the servo then holds its reference still).
        let speed_scale =
            v[SPEED_SCALING].as_f64().unwrap_or(0.0) * v[SPEED_FRACTION].as_f64().unwrap_or(0.0);
        if echo != self.last_echo {
            self.last_echo = echo;
            let sent = self.sent_at[echo as usize & 1023];
            if sent != 0 {
                let _ = self
                    .round_trip
                    .record((now_ns() - sent).clamp(1_000, 10_000_000_000));
            }
        }
        // The servo thread fills in the dead-reckoned cycles from the timestamps.
        Ok(Some(RobotFeedback {
            t,
            q,
            qd,
            safety,
            speed_scale,
            extrapolated_cycles: 0,
            // Missing reads as NaN: a dataset then shows it was not measured, never a zero.
            tcp_force: v[TCP_FORCE].as_vec6().unwrap_or([f64::NAN; 6]),
        }))
    }

    fn reconnect(&mut self) -> Result<(), BackendError> {
        let fresh = RtdeBackend::connect(self.config).map_err(|e| {
            tracing::warn!("RTDE reconnect failed: {e}");
            BackendError::Disconnected("reconnect failed")
        })?;
        let round_trip = std::mem::replace(&mut self.round_trip, fresh.round_trip.clone());
        *self = RtdeBackend {
            round_trip,
            packages: self.packages,
            ..fresh
        };
        Ok(())
    }

    fn send(&mut self, out: &ServoOutput) -> Result<(), BackendError> {
        match out.mode {
            OutputMode::Servo => {
                self.seq = self.seq.wrapping_add(1);
                self.inputs[0] = Value::Int32(self.seq);
                self.inputs[1] = Value::Int32(urscript::MODE_SERVO);
                for i in 0..JOINTS {
                    self.inputs[2 + i] = Value::Double(out.q[i]);
                    self.inputs[2 + JOINTS + i] = Value::Double(out.v[i]);
                }
                self.sent_at[self.seq as usize & 1023] = now_ns();
            }
            OutputMode::Idle => self.inputs[1] = Value::Int32(urscript::MODE_SERVO),
            OutputMode::Stop => self.inputs[1] = Value::Int32(urscript::MODE_STOP),
        }
        self.client
            .send(self.in_id, &self.inputs)
            .map_err(|_| BackendError::Disconnected("cannot write to the RTDE connection"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_output_recipe_and_its_positions_are_one_list() {
        assert_eq!(OUTPUTS.len(), Out::TcpForce as usize + 1);
        assert_eq!(
            OUTPUTS[ECHO],
            format!("output_int_register_{}", urscript::OUT_ECHO)
        );
        assert_eq!(
            OUTPUTS[PROGRAM],
            format!("output_int_register_{}", urscript::OUT_STATE)
        );
        for (i, name) in [
            (T, "timestamp"),
            (Q, "actual_q"),
            (QD, "actual_qd"),
            (SAFETY_MODE, "safety_mode"),
            (RUNTIME, "runtime_state"),
            (SAFETY_BITS, "safety_status_bits"),
            (SPEED_SCALING, "speed_scaling"),
            (SPEED_FRACTION, "target_speed_fraction"),
            (TCP_FORCE, "actual_TCP_force"),
        ] {
            assert_eq!(OUTPUTS[i], name);
        }
    }
}
