//! A teleoperated episode in the simulated world: SpaceMouse reports (a recorded event stream,
//! through the same decoder a device goes through) become the TCP's motion, planned as action
//! chunks through the inverse kinematics and sent to the servo in lock-step with the simulated
//! UR5e, exactly as the expert's and a policy's chunks are.
//!
//! Every 100 ms the newest report's twist moves the TCP target (tool down, kept inside the
//! servo's workspace box with a 2 cm margin); the chunk holds the next 16 targets 32 ms apart at
//! that twist. `BTN_0` toggles the gripper (it starts closed on the DLO), `BTN_1` ends the
//! episode (the world then settles and judges). Rotations of the cap are not used: the tool
//! stays pointing down.
//!
//! A live device ([`LiveDevice`], read without blocking) keeps the episode to the wall clock; a
//! recording ([`RecordedStream`]) runs as fast as it can. The device lost (a read failing, the
//! device closing, or a recorded stream ending without `BTN_1`): the servo is asked for a
//! controlled stop at once, which brakes within its limits, and the episode
//! ends when the arm has been still for 0.2 s.

use dlo_config::{Config, Material, Task};
use rt_core::chunk::{ACTION_DIM, Chunk};
use rt_core::kinematics::Ur5eKinematics;
use rt_core::servo::ServoOutput;
use rt_core::telemetry::ServoState;
use rt_core::{JOINTS, Joints};
use sim::dlo::success::Verdict;
use sim::dlo::world::STEP;
use sim::expert_episode::{CHUNK_ACTIONS, STEPS_PER_ACTION, STEPS_PER_CHUNK};
use sim::lockstep::Lockstep;

use crate::spacemouse::{Decoder, SpaceMouseState, TeleopMapping};

/// The end-of-episode button's bit.
const END_BUTTON: u32 = 0b10;
/// The gripper button's bit.
const GRIPPER_BUTTON: u32 = 0b01;
/// Margin kept inside the servo's workspace box, m.
const WORKSPACE_MARGIN: f64 = 0.02;
/// Joint speed under which the arm counts as still, rad/s.
const STILL_SPEED: f64 = 1e-3;

/// Where an episode's SpaceMouse reports come from.
pub trait ReportSource {
    /// The newest report at or before `t` (s from the episode's start); Err once the device is
    /// gone (unplugged, or a recorded stream over).
    fn at(&mut self, t: f64) -> Result<SpaceMouseState, String>;

    /// Whether the episode must keep to the wall clock (a live device: the operator acts in
    /// real time), rather than run as fast as it can.
    fn paced(&self) -> bool;
}

/// A live SpaceMouse: its event device read without blocking, the newest report kept.
#[derive(Debug)]
pub struct LiveDevice {
    file: std::fs::File,
    decoder: Decoder,
    current: SpaceMouseState,
    path: std::path::PathBuf,
}

impl LiveDevice {
    /// Opens the event device at `path` (waiting for a writer when it is a pipe), then reads it
    /// without blocking.
    pub fn open(path: &std::path::Path) -> Result<Self, String> {
        use std::os::fd::AsRawFd;
        let file = std::fs::File::open(path).map_err(|e| {
            format!(
                "cannot open the SpaceMouse {}: {e} (read access: the `input` group, or a udev rule)",
                path.display()
            )
        })?;
        // SAFETY: fcntl on a descriptor this function owns; only the file status flags change.
        let ok = unsafe {
            let fd = file.as_raw_fd();
            let flags = libc::fcntl(fd, libc::F_GETFL);
            flags >= 0 && libc::fcntl(fd, libc::F_SETFL, flags | libc::O_NONBLOCK) == 0
        };
        if !ok {
            return Err(format!(
                "{}: cannot make it non-blocking: {}",
                path.display(),
                std::io::Error::last_os_error()
            ));
        }
        Ok(Self {
            file,
            decoder: Decoder::new(),
            current: SpaceMouseState::default(),
            path: path.to_path_buf(),
        })
    }
}

impl ReportSource for LiveDevice {
    fn at(&mut self, _t: f64) -> Result<SpaceMouseState, String> {
        use std::io::Read;
        let mut buf = [0u8; 64 * crate::spacemouse::EVENT_BYTES];
        loop {
            match self.file.read(&mut buf) {
                Ok(0) => return Err(format!("the SpaceMouse {} closed", self.path.display())),
                Ok(n) => {
                    if let Some(last) = self.decoder.feed(&buf[..n]).last() {
                        self.current = *last;
                    }
                }
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => return Ok(self.current),
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => {
                    return Err(format!(
                        "the SpaceMouse {} went away: {e}",
                        self.path.display()
                    ));
                }
            }
        }
    }

    fn paced(&self) -> bool {
        true
    }
}

/// A recorded SpaceMouse event stream, replayed on the episode's clock (its first report at the
/// episode's start).
#[derive(Debug, Clone)]
pub struct RecordedStream {
    reports: Vec<SpaceMouseState>,
    next: usize,
    current: SpaceMouseState,
}

impl RecordedStream {
    /// Decodes a recorded stream (what `dlo-servo spacemouse --record` wrote).
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, String> {
        let mut d = Decoder::new();
        let mut reports = d.feed(bytes);
        if reports.is_empty() {
            return Err("the recorded stream holds no complete SpaceMouse report".into());
        }
        let t0 = reports[0].t;
        for r in &mut reports {
            r.t -= t0;
        }
        Ok(Self {
            reports,
            next: 0,
            current: SpaceMouseState::default(),
        })
    }
}

impl ReportSource for RecordedStream {
    fn paced(&self) -> bool {
        false
    }

    /// The newest report at or before `t` (s from the start); Err once the stream is over (the
    /// device gone).
    fn at(&mut self, t: f64) -> Result<SpaceMouseState, String> {
        while self.next < self.reports.len() && self.reports[self.next].t <= t {
            self.current = self.reports[self.next];
            self.next += 1;
        }
        if self.next == self.reports.len() && t > self.current.t + 0.1 {
            return Err(format!(
                "the SpaceMouse stream ended at {:.2} s without the end button",
                self.current.t
            ));
        }
        Ok(self.current)
    }
}

/// How a teleoperated episode ended.
#[derive(Debug, Clone, PartialEq)]
pub enum TeleopEnd {
    /// The operator pressed the end button; the world judged the DLO (None: not released, or
    /// not settled within the time limit).
    Ended(Option<Verdict>),
    /// The device went away; the arm was stopped.
    DeviceLost {
        /// Why.
        why: String,
        /// When, s.
        at: f64,
        /// When the arm was still again, s.
        still_at: Option<f64>,
    },
    /// The time limit passed.
    TimeLimit,
}

/// What a teleoperated episode did.
#[derive(Debug, Clone, PartialEq)]
pub struct TeleopOutcome {
    /// How it ended.
    pub end: TeleopEnd,
    /// Simulated time, s.
    pub sim_time: f64,
    /// Why the servo faulted, if it did.
    pub fault: Option<String>,
    /// The largest joint speed after the device was lost, rad/s.
    pub max_speed_after_loss: f64,
    /// Chunks sent.
    pub chunks: u64,
}

impl TeleopOutcome {
    /// The success test passed.
    pub fn verdict(&self) -> Option<&Verdict> {
        match &self.end {
            TeleopEnd::Ended(v) => v.as_ref(),
            _ => None,
        }
    }
}

/// Turns SpaceMouse reports into the servo's action chunks, the same way on either clock: each
/// report's twist moves the TCP target (tool down, inside the workspace box less
/// [`WORKSPACE_MARGIN`]) and the chunk holds the next [`CHUNK_ACTIONS`] targets at that twist
/// through the inverse kinematics; a press of `BTN_0` toggles the gripper, of `BTN_1` ends the
/// episode.
pub struct TeleopPlanner {
    kin: Ur5eKinematics,
    lo: [f64; 3],
    hi: [f64; 3],
    target: [f64; 3],
    q_guess: Joints,
    closed: bool,
    buttons: u32,
    seq: u64,
}

/// What one report asked for.
#[derive(Debug)]
pub struct Planned {
    /// The chunk to send (None: the servo is not holding or tracking, or the TCP target is
    /// out of reach tool down).
    pub chunk: Option<Chunk>,
    /// The end button was pressed.
    pub end: bool,
}

impl TeleopPlanner {
    /// A planner starting with the TCP at `tcp` (m, tool down) and the joints at `q`, the
    /// gripper closed on the DLO.
    pub fn new(config: &Config, tcp: [f64; 3], q: Joints) -> Self {
        Self {
            kin: Ur5eKinematics::new(config.servo.workspace.tool_offset),
            lo: config.servo.workspace.min,
            hi: config.servo.workspace.max,
            target: tcp,
            q_guess: q,
            closed: true,
            buttons: 0,
            seq: 0,
        }
    }

    /// Chunks planned so far.
    pub fn chunks(&self) -> u64 {
        self.seq
    }

    /// Plans from `report` at the servo's newest `status` (None: none yet).
    pub fn plan(
        &mut self,
        report: &SpaceMouseState,
        status: Option<&rt_core::telemetry::ServoStatus>,
        mapping: &TeleopMapping,
    ) -> Result<Planned, String> {
        let pressed = report.buttons & !self.buttons;
        self.buttons = report.buttons;
        if pressed & GRIPPER_BUTTON != 0 {
            self.closed = !self.closed;
        }
        if pressed & END_BUTTON != 0 {
            return Ok(Planned {
                chunk: None,
                end: true,
            });
        }
        let Some(status) =
            status.filter(|s| matches!(s.state, ServoState::Holding | ServoState::Tracking))
        else {
            return Ok(Planned {
                chunk: None,
                end: false,
            });
        };
        let (lo, hi) = (self.lo, self.hi);
        let clamp = |p: [f64; 3]| -> [f64; 3] {
            std::array::from_fn(|i| p[i].clamp(lo[i] + WORKSPACE_MARGIN, hi[i] - WORKSPACE_MARGIN))
        };
        let (v, _) = mapping.twist(report);
        let dt = STEPS_PER_ACTION as f64 * STEP;
        let mut rows = [[0.0; ACTION_DIM]; CHUNK_ACTIONS];
        let mut guess = self.q_guess;
        for (i, row) in rows.iter_mut().enumerate() {
            let s = (i + 1) as f64 * dt;
            let p = clamp(std::array::from_fn(|a| self.target[a] + v[a] * s));
            let Some(q) = sim::ik::tool_down(&self.kin, guess, p) else {
                return Ok(Planned {
                    chunk: None,
                    end: false,
                });
            };
            row[..JOINTS].copy_from_slice(&q);
            row[JOINTS] = if self.closed { 1.0 } else { 0.0 };
            guess = q;
        }
        self.q_guess = std::array::from_fn(|i| rows[0][i]);
        self.target = clamp(std::array::from_fn(|a| {
            self.target[a] + v[a] * STEPS_PER_CHUNK as f64 * STEP
        }));
        self.seq += 1;
        let chunk = Chunk::from_actions(self.seq, status.t, dt, &rows)
            .map_err(|e| format!("the teleoperation chunk: {e}"))?;
        Ok(Planned {
            chunk: Some(chunk),
            end: false,
        })
    }
}

/// Starts teleoperation as the chunk source of `run`'s loop on the wall clock (`collect --clock
/// real`): every 100 ms the newest report from `stream` (its time counted from now) is planned
/// at the servo's newest status and the chunk pushed into `rings`. The TCP starts where `first`,
/// the pose the servo holds before it arms, puts it (the tool must point down). The device lost
/// ends the thread at once, and the supervisor, seeing its source end, stops the servo under
/// control; the end button ends it too when `hold_after_end` is false (a real robot: the
/// session ends), and otherwise keeps the arm where it is until `stop` (the simulated world
/// settles and judges the DLO meanwhile). How it ended is left in `ended`.
pub fn spawn_on_real_clock(
    config: &Config,
    mut stream: Box<dyn ReportSource + Send>,
    mapping: TeleopMapping,
    hold_after_end: bool,
    ended: std::sync::Arc<std::sync::Mutex<Option<TeleopEnd>>>,
) -> crate::run::StartSource {
    let config = config.clone();
    Box::new(move |mut rings, stop, first| {
        let kin = Ur5eKinematics::new(config.servo.workspace.tool_offset);
        let tcp = kin.tcp(&first.measured_q);
        let mut planner = TeleopPlanner::new(&config, [tcp.x, tcp.y, tcp.z], first.measured_q);
        std::thread::Builder::new()
            .name("teleop".into())
            .spawn(move || {
                let period = std::time::Duration::from_secs_f64(STEPS_PER_CHUNK as f64 * STEP);
                let began = std::time::Instant::now();
                let end = |e: TeleopEnd| {
                    *ended.lock().unwrap_or_else(|p| p.into_inner()) = Some(e);
                };
                // The device lost or a chunk that cannot be made: the thread ends, and the
                // supervisor stops the servo under control.
                let lost = |why: String, at: f64| {
                    tracing::warn!("{why}: stopping the arm");
                    end(TeleopEnd::DeviceLost {
                        why,
                        at,
                        still_at: None,
                    });
                };
                let (mut status, mut finished) = (None, false);
                for k in 1u32.. {
                    if stop.load(std::sync::atomic::Ordering::Relaxed) {
                        return;
                    }
                    std::thread::sleep(
                        (began + period * k).saturating_duration_since(std::time::Instant::now()),
                    );
                    if let Some(s) = rings.latest_status() {
                        status = Some(s);
                    }
                    let t = began.elapsed().as_secs_f64();
                    let report = if finished {
                        // After the end button the arm stays where it is, fed still chunks so
                        // that the servo never runs dry while the world settles.
                        SpaceMouseState {
                            buttons: planner.buttons,
                            ..SpaceMouseState::default()
                        }
                    } else {
                        match stream.at(t) {
                            Ok(r) => r,
                            Err(why) => return lost(why, t),
                        }
                    };
                    match planner.plan(&report, status.as_ref(), &mapping) {
                        Err(why) => return lost(why, t),
                        Ok(planned) => {
                            if planned.end {
                                end(TeleopEnd::Ended(None));
                                if !hold_after_end {
                                    return;
                                }
                                finished = true;
                            }
                            if let Some(chunk) = planned.chunk {
                                // A full ring means the servo has plenty queued.
                                let _ = rings.chunks.send(chunk);
                            }
                        }
                    }
                }
            })
    })
}

/// Runs one teleoperated episode of `task` with `material` from the start drawn from `seed`
/// (its parameters varied by up to `vary`, drawn from the seed), calling `observe` every
/// `every` periods as [`sim::expert_episode::run_episode_observed`] does.
#[allow(clippy::too_many_arguments)]
pub fn run_teleop_episode(
    config: &Config,
    task: Task,
    material: Material,
    seed: u64,
    vary: f64,
    stream: &mut dyn ReportSource,
    mapping: &TeleopMapping,
    time_limit: f64,
    every: u64,
    observe: &mut sim::expert_episode::Observer,
) -> Result<TeleopOutcome, String> {
    let params = sim::dlo::DloParams::of(material).varied(vary, seed);
    let (mut ls, start) = Lockstep::at_episode_start(config, task, material, params, seed)?;
    ls.arm();
    let mut planner = TeleopPlanner::new(config, start.tcp, start.q);
    let mut ended_at: Option<f64> = None;
    let mut lost: Option<(String, f64)> = None;
    let mut still_since: Option<f64> = None;
    let mut max_speed_after_loss = 0.0f64;
    let limit = (time_limit / STEP) as u64;
    let began = std::time::Instant::now();
    for k in 0..limit {
        let t = k as f64 * STEP;
        if stream.paced() && k % STEPS_PER_CHUNK as u64 == 0 {
            // A live operator acts in real time: the simulated clock never runs ahead of the
            // wall clock.
            let ahead = t - began.elapsed().as_secs_f64();
            if ahead > 0.0 {
                std::thread::sleep(std::time::Duration::from_secs_f64(ahead));
            }
        }
        if lost.is_none() && ended_at.is_none() && k % STEPS_PER_CHUNK as u64 == 0 {
            match stream.at(t) {
                Err(why) => {
                    // Stop at once: braking within the limits is the servo's job.
                    ls.stop();
                    lost = Some((why, t));
                }
                Ok(report) => {
                    let planned = planner.plan(&report, ls.latest_status().as_ref(), mapping)?;
                    if planned.end {
                        ended_at = Some(t);
                    }
                    if let Some(chunk) = planned.chunk {
                        ls.send_chunk(chunk);
                    }
                }
            }
        }
        let command: ServoOutput = ls.tick();
        if every > 0 && k % every == 0 {
            observe(&ls, &command)?;
        }
        if ls.servo().state() == ServoState::Faulted {
            let why = ls
                .servo()
                .fault()
                .map_or_else(|| "unknown".to_string(), |f| f.to_string());
            return Ok(TeleopOutcome {
                end: TeleopEnd::TimeLimit,
                sim_time: ls.controller.t,
                fault: Some(why),
                max_speed_after_loss,
                chunks: planner.chunks(),
            });
        }
        let speed = ls.controller.qd.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        if let Some((why, at)) = &lost {
            max_speed_after_loss = max_speed_after_loss.max(speed);
            if speed < STILL_SPEED {
                let since = *still_since.get_or_insert(t);
                if t - since >= 0.2 {
                    return Ok(TeleopOutcome {
                        end: TeleopEnd::DeviceLost {
                            why: why.clone(),
                            at: *at,
                            still_at: Some(since),
                        },
                        sim_time: ls.controller.t,
                        fault: None,
                        max_speed_after_loss,
                        chunks: planner.chunks(),
                    });
                }
            } else {
                still_since = None;
            }
        }
        if ended_at.is_some() {
            let world = ls.controller.world.as_ref().expect("placed");
            // Judged after release and settling; an episode ended with the DLO still held is
            // not judged.
            if world.verdict().is_some() || world.held() {
                return Ok(TeleopOutcome {
                    end: TeleopEnd::Ended(world.verdict().cloned()),
                    sim_time: ls.controller.t,
                    fault: None,
                    max_speed_after_loss,
                    chunks: planner.chunks(),
                });
            }
        }
    }
    let end = match lost {
        Some((why, at)) => TeleopEnd::DeviceLost {
            why,
            at,
            still_at: None,
        },
        None => TeleopEnd::TimeLimit,
    };
    Ok(TeleopOutcome {
        end,
        sim_time: ls.controller.t,
        fault: None,
        max_speed_after_loss,
        chunks: planner.chunks(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::spacemouse::codes::*;

    fn event(t: f64, kind: u16, code: u16, value: i32) -> [u8; 24] {
        crate::spacemouse::encode_event(t, kind, code, value)
    }

    /// Pushes the cap fully along the device's x (the base's −y) from 0.5 s to 1.5 s, then
    /// lets go; reports every 20 ms until `until`.
    fn push_stream(until: f64) -> Vec<u8> {
        let mut s = Vec::new();
        let mut t = 100.0;
        while t < 100.0 + until {
            let rel = t - 100.0;
            let x = if (0.5..1.5).contains(&rel) { 350 } else { 0 };
            s.extend(event(t, EV_REL, 0, x));
            s.extend(event(t, EV_SYN, SYN_REPORT, 0));
            t += 0.02;
        }
        s
    }

    fn config() -> Config {
        crate::load_config(None, None).expect("the built-in profile")
    }

    #[test]
    fn the_cap_moves_the_tcp_the_way_the_mapping_says_and_a_lost_device_stops_the_arm() {
        let mut stream = RecordedStream::from_bytes(&push_stream(2.5)).unwrap();
        let config = config();
        let kin = Ur5eKinematics::new(config.servo.workspace.tool_offset);
        let mut tcp: Vec<(f64, [f64; 3])> = Vec::new();
        let mut observe = |ls: &Lockstep, _: &ServoOutput| {
            let p = kin.tcp(&ls.controller.q);
            tcp.push((ls.controller.t, [p.x, p.y, p.z]));
            Ok(())
        };
        let out = run_teleop_episode(
            &config,
            Task::SH,
            Material::Cotton,
            2,
            0.0,
            &mut stream,
            &TeleopMapping::default(),
            10.0,
            10,
            &mut observe,
        )
        .unwrap();
        assert!(out.fault.is_none(), "{out:?}");
        // The cap pushed for 1 s at full deflection: the TCP moved about 0.1 m along −y, and
        // hardly along x or z.
        let first = tcp.first().unwrap().1;
        let at = |t: f64| tcp.iter().find(|(s, _)| *s >= t).unwrap().1;
        let moved = at(2.2);
        let dy = moved[1] - first[1];
        assert!((-0.11..-0.08).contains(&dy), "moved {dy} m along y");
        assert!((moved[0] - first[0]).abs() < 0.01 && (moved[2] - first[2]).abs() < 0.01);
        // The stream ended without the end button: the device counts as lost, the servo braked
        // the arm, and it came to rest.
        match &out.end {
            TeleopEnd::DeviceLost { at, still_at, .. } => {
                assert!(*at > 2.4 && *at < 2.8, "lost at {at}");
                assert!(still_at.is_some_and(|s| s - at < 1.0), "{still_at:?}");
            }
            other => panic!("{other:?}"),
        }
        let limits = config.servo.limits.velocity;
        assert!(out.max_speed_after_loss <= limits.iter().cloned().fold(f64::MAX, f64::min));
    }

    #[test]
    fn a_lost_device_mid_motion_brakes_the_arm_within_its_limits() {
        // The stream ends while the cap is pushed: the arm is moving when the device goes.
        let mut s = Vec::new();
        let mut t = 0.0;
        while t < 1.2 {
            s.extend(event(t, EV_REL, 1, 350));
            s.extend(event(t, EV_SYN, SYN_REPORT, 0));
            t += 0.02;
        }
        let mut stream = RecordedStream::from_bytes(&s).unwrap();
        let config = config();
        let mut speeds = Vec::new();
        let mut observe = |ls: &Lockstep, _: &ServoOutput| {
            speeds.push((ls.controller.t, ls.controller.qd));
            Ok(())
        };
        let out = run_teleop_episode(
            &config,
            Task::C,
            Material::ThinAcrylic,
            0,
            0.0,
            &mut stream,
            &TeleopMapping::default(),
            10.0,
            1,
            &mut observe,
        )
        .unwrap();
        assert!(out.fault.is_none(), "{out:?}");
        let TeleopEnd::DeviceLost { at, still_at, .. } = out.end else {
            panic!("{:?}", out.end)
        };
        let moving = speeds
            .iter()
            .filter(|(t, _)| *t < at)
            .map(|(_, qd)| qd.iter().fold(0.0f64, |m, v| m.max(v.abs())))
            .fold(0.0, f64::max);
        assert!(
            moving > 0.05,
            "the arm was moving when the device went ({moving} rad/s)"
        );
        let still = still_at.expect("the arm came to rest");
        assert!(still - at < 1.0, "still {:.2} s after the loss", still - at);
        // Braking never exceeded the acceleration limits (a finite difference of the simulated
        // joints' velocity, one period apart).
        let acc = config.servo.limits.acceleration;
        for w in speeds.windows(2).filter(|w| w[0].0 >= at) {
            for j in 0..JOINTS {
                let a = (w[1].1[j] - w[0].1[j]) / (w[1].0 - w[0].0);
                assert!(a.abs() <= acc[j] * 1.05, "joint {j} at {a} rad/s²");
            }
        }
    }
}
