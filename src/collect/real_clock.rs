//! `collect` on the wall clock: each episode is one session of `run`'s own loop (the robot
//! reached over RTDE, the servo thread and the worker thread on the wall clock, the gripper
//! through its socket), with the supervisor taking the dataset's frames from the servo's
//! telemetry and a collector thread capturing the cameras for each (`crate::frame_tap`). This
//! is how a dataset is taken on a real UR5e, and, against the simulated UR5e on loopback, how
//! that path is exercised without one: the simulated world judges the episode there, and the
//! frames show the policy's inference latency as a real robot would.
//!
//! On a real robot an episode ends on the operator's signal (Ctrl-C) or the time limit; the
//! operator then says whether the DLO was laid (the episode's success label) or has it
//! discarded, and sets up the next start before pressing Enter.

use std::io::BufRead;

use dlo_config::Config;
use dlo_datasets::EpisodeMeta;
use ml_worker::estimator::MaterialEstimator;
use ml_worker::image::RgbImage;
use ml_worker::worker::CameraSource;

use super::sink::{Episode, FrameState, Sink};
use super::{CollectArgs, Taken};
use crate::frame_tap::{Collected, FrameCollector, FrameRow, FrameSink};
use crate::supervisor::StopReason;
use crate::worker_setup::{Models, PolicySource};

/// An episode being written by the collector thread.
struct EpisodeSink {
    episode: Episode,
    kin: rt_core::kinematics::Ur5eKinematics,
    fps: u32,
}

impl FrameSink for EpisodeSink {
    fn push(&mut self, row: &FrameRow, images: &[RgbImage]) -> Result<(), String> {
        let frame = FrameState {
            state: row.state,
            action: row.action,
            qd: row.qd,
            wrench: row.wrench,
        };
        self.episode
            .push_frame(&frame, images, &[], &self.kin, self.fps)
    }
}

/// How a real-clock episode ended, beyond what [`Taken`] says.
pub(super) enum Ended {
    /// Judged (simulated) or labelled by the operator: commit it as `Taken` says.
    Done(Box<Episode>, Taken),
    /// The operator had it discarded, or a signal interrupted a simulated episode: nothing is
    /// committed.
    Dropped(String),
}

/// Who acts in a real-clock episode.
pub(super) enum RealActor<'a> {
    /// A policy and the estimator it is conditioned by, through the ML worker.
    Policy(&'a (PolicySource, Option<MaterialEstimator>)),
    /// The operator with a SpaceMouse (a live device, or a recorded stream replayed on the
    /// wall clock), through [`crate::teleop::spawn_on_real_clock`].
    Teleop(Box<dyn crate::teleop::ReportSource + Send>),
}

impl<'a> RealActor<'a> {
    /// The real clock's way of running `actor`'s episodes (the expert is refused before).
    pub(super) fn of(actor: super::Actor<'a>) -> Result<Self, String> {
        Ok(match actor {
            super::Actor::Policy(p) => RealActor::Policy(p),
            super::Actor::Replay(bytes) => {
                RealActor::Teleop(Box::new(crate::teleop::RecordedStream::from_bytes(bytes)?))
            }
            super::Actor::Device(path) => {
                RealActor::Teleop(Box::new(crate::teleop::LiveDevice::open(path)?))
            }
            super::Actor::Expert => {
                return Err("the scripted expert runs in lock-step only (--clock lockstep)".into());
            }
        })
    }
}

/// Runs one episode of `actor` on the wall clock, taking a frame every `1/fps` s into an
/// episode of `writer`.
pub(super) fn take_episode(
    config: &Config,
    writer: &Sink,
    meta: EpisodeMeta,
    args: &CollectArgs,
    actor: RealActor,
    operator: &mut dyn BufRead,
) -> Result<Ended, String> {
    let simulated = config.robot.kind == dlo_config::RobotKind::Sim;
    let mut config = config.clone();
    config.worker.task = meta.task;
    // The cameras: on a real robot the worker's, opened for this episode, with a second reader
    // of their frames for the dataset; in the simulation the scene rendered from the world
    // (the worker renders its own).
    let (worker_cameras, dataset_cameras): (Option<Box<dyn CameraSource>>, _) = if simulated {
        (None, None)
    } else {
        let cams = crate::cameras::open(&config.cameras)?;
        let reader = cams
            .share()
            .ok_or("the cameras cannot be shared between the worker and the dataset")?;
        (Some(cams), Some(reader))
    };
    let sink = EpisodeSink {
        episode: writer.episode(meta.clone())?,
        kin: rt_core::kinematics::Ur5eKinematics::new(config.servo.workspace.tool_offset),
        fps: args.fps,
    };
    let (size, fps, tool) = (
        args.image_size,
        args.fps,
        config.servo.workspace.tool_offset,
    );
    let collector = std::sync::Arc::new(std::sync::Mutex::new(None));
    let started = collector.clone();
    let start: crate::run::StartFrames = Box::new(move |handle| {
        let camera = dataset_cameras.unwrap_or_else(|| crate::cameras::simulated(tool, handle));
        let (c, tap) = FrameCollector::start(sink, camera, size, fps)?;
        *started.lock().unwrap_or_else(|e| e.into_inner()) = Some(c);
        Ok(tap)
    });
    let teleop_end = std::sync::Arc::new(std::sync::Mutex::new(None));
    let (models, source) = match actor {
        RealActor::Policy((policy, estimator)) => (
            Some(Models {
                policy: policy.clone(),
                estimator: estimator.clone(),
                cameras: worker_cameras,
            }),
            None,
        ),
        RealActor::Teleop(stream) => (
            None,
            Some(crate::teleop::spawn_on_real_clock(
                &config,
                stream,
                crate::spacemouse::TeleopMapping::default(),
                simulated,
                teleop_end.clone(),
            )),
        ),
    };
    let session = crate::run::Session {
        models,
        source,
        world: simulated.then_some(sim::WorldSpec {
            task: meta.task,
            material: meta.material,
            seed: meta.seed,
            tool_offset: tool,
            vary: args.vary,
            physics: config.world,
        }),
        recording: None,
        duration: Some(std::time::Duration::from_secs_f64(args.time_limit)),
        until_judged: simulated,
        injections: vec![],
        progress: crate::supervisor::Progress::Quiet,
        keep_estimates: false,
        keep_command_log: false,
        frames: Some(start),
    };
    let ran = crate::run::run_session(&config, session, |ended, p2, _gripper, robot| {
        let tap = p2.frames.take();
        let verdict = crate::run::Ended::world_verdict(robot);
        let mut faults = ended.faults(&p2.sum);
        if let Some(w) = ended.worker_end() {
            faults.extend(w.failure());
        }
        if let crate::stack::SourceEnd::Custom(Err(panic)) = &ended.source {
            faults.push(format!("the teleoperation thread panicked: {panic}"));
        }
        RunEnd {
            why: ended.why,
            verdict,
            fault: (!faults.is_empty()).then(|| faults.join("; ")),
            robot_time: p2.sum.armed_span.map_or(0.0, |(a, b)| b - a),
            tap: tap.map(|t| (t.rows, t.lost, t.late)),
        }
    });
    // The collector is joined whatever happened, so its episode is never left half written.
    let collector = collector.lock().unwrap_or_else(|e| e.into_inner()).take();
    let (sink, collected) = match collector {
        Some(c) => c.finish(),
        None => (None, Err("the collector never started".into())),
    };
    let end = ran.map_err(|crate::run::Refused(e)| e)?;
    let collected: Collected = collected?;
    let sink = sink.ok_or("the collector lost the episode")?;
    let (rows, lost, late_rows) = end.tap.unwrap_or_default();
    if lost > 0 {
        return Ok(Ended::Dropped(format!(
            "{lost} of {} frames lost (the collector fell behind the robot: a lower --fps or \
             --image-size, or a faster disk)",
            rows + lost
        )));
    }
    if late_rows > 0 {
        tracing::warn!("{late_rows} frames taken more than a tick after their time");
    }
    let lag = collected
        .lag_p50_max_ms()
        .map_or("no frames".into(), |(p50, max)| {
            format!("images {p50:.1} ms after their state (p50), {max:.1} ms at most")
        });
    let late = collected.late_images(args.max_image_lag as f64);
    if late > 0 {
        return Ok(Ended::Dropped(format!(
            "{late} of {} frames' images came more than {} ms after their state ({lag}): the \
             collector fell behind the robot; a lower --fps or --image-size, a faster machine, \
             or a larger --max-image-lag",
            collected.frames, args.max_image_lag
        )));
    }
    tracing::info!("{} frames on the real clock; {lag}", collected.frames);
    let lost = match &*teleop_end.lock().unwrap_or_else(|e| e.into_inner()) {
        Some(crate::teleop::TeleopEnd::DeviceLost { why, .. }) => Some(why.clone()),
        _ => None,
    };
    let (success, verdict) = match (simulated, &end.fault, &end.verdict) {
        (_, Some(f), _) => (Some(false), format!("servo fault: {f}")),
        (true, None, _) if lost.is_some() => (
            Some(false),
            format!(
                "not judged: {}; the arm was stopped",
                lost.as_deref().unwrap_or_default()
            ),
        ),
        (true, None, Some(v)) => (Some(v.success), v.to_string()),
        (true, None, None) if end.why == StopReason::Signal => {
            return Ok(Ended::Dropped("interrupted by a signal".into()));
        }
        (true, None, None) => (
            Some(false),
            "not judged (never released and settled within the time limit)".into(),
        ),
        (false, None, _) => match ask_verdict(operator)? {
            Some(s) => (
                s,
                match s {
                    Some(true) => "laid, said the operator".into(),
                    Some(false) => "not laid, said the operator".into(),
                    None => "not judged".into(),
                },
            ),
            None => return Ok(Ended::Dropped("discarded by the operator".into())),
        },
    };
    let mut episode = sink.episode;
    episode.set_success(success);
    Ok(Ended::Done(
        Box::new(episode),
        Taken {
            sim_time: end.robot_time,
            success,
            verdict: format!("{verdict}; {lag}"),
        },
    ))
}

/// What the session's end told the episode.
struct RunEnd {
    why: StopReason,
    verdict: Option<sim::dlo::success::Verdict>,
    fault: Option<String>,
    robot_time: f64,
    /// The tap's rows, lost rows and late rows.
    tap: Option<(u64, u64, u64)>,
}

/// Asks the operator whether the DLO was laid: Some(Some(true)) laid, Some(Some(false)) not
/// laid, Some(None) not judged (an empty line or the end of the input), None discard.
fn ask_verdict(input: &mut dyn BufRead) -> Result<Option<Option<bool>>, String> {
    loop {
        eprint!("laid in the groove? [y]es, [n]o, [d]iscard, Enter: not judged > ");
        let mut line = String::new();
        let n = input
            .read_line(&mut line)
            .map_err(|e| format!("reading the operator's answer: {e}"))?;
        match line.trim().to_ascii_lowercase().as_str() {
            _ if n == 0 => return Ok(Some(None)),
            "" => return Ok(Some(None)),
            "y" | "yes" => return Ok(Some(Some(true))),
            "n" | "no" => return Ok(Some(Some(false))),
            "d" | "discard" => return Ok(None),
            other => eprintln!("`{other}`: answer y, n, d or Enter"),
        }
    }
}

/// Waits for the operator to set the next start on a real robot: true to go on, false (`q` or
/// the end of the input) to stop the collection.
pub(super) fn ready_for_next(input: &mut dyn BufRead, what: &str) -> Result<bool, String> {
    eprint!("{what}: set the DLO's start and the arm, then Enter to begin (q: stop) > ");
    let mut line = String::new();
    let n = input
        .read_line(&mut line)
        .map_err(|e| format!("reading the operator's answer: {e}"))?;
    Ok(n > 0 && !line.trim().eq_ignore_ascii_case("q"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_operators_verdict_is_read_as_the_label_asked_again_on_nonsense() {
        let cases: [(&[u8], Option<Option<bool>>); 6] = [
            (b"y\n", Some(Some(true))),
            (b"No\n", Some(Some(false))),
            (b"\n", Some(None)),
            (b"", Some(None)),
            (b"maybe\nd\n", None),
            (b" yes \n", Some(Some(true))),
        ];
        for (input, want) in cases {
            let mut r: &[u8] = input;
            assert_eq!(ask_verdict(&mut r).unwrap(), want, "{input:?}");
        }
        for (input, want) in [(&b"\n"[..], true), (b"q\n", false), (b"", false)] {
            let mut r: &[u8] = input;
            assert_eq!(ready_for_next(&mut r, "episode 1").unwrap(), want);
        }
    }
}
