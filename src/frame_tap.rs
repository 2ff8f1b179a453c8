//! A dataset's frames taken from a session of the whole loop on the wall clock (`collect
//! --clock real`, and every collection on a real UR5e).
//!
//! The supervisor hands every telemetry sample it drains to a [`FrameTap`], which takes one
//! every `1/fps` s of robot time from the servo's arming on: the measured joints, the measured
//! gripper (the gripper link's newest reading), the servo's command of that tick (what it sent
//! after its limits) and the joint velocities by differencing the measured positions of
//! consecutive ticks. The rows go, without ever blocking the supervisor, to the collector: a
//! capture thread takes each row's images and brings them to the dataset's size, and a writer
//! thread of lower priority encodes and writes the frame ([`FrameSink`]). Live cameras keep a
//! short history of stamped frames, and a row takes from each the frame captured nearest the
//! tick's time on the host's clock ([`FrameRow::host_ns`]), so that the drain period and the wait
//! for the capture thread do not move the pictures away from their state; frames made on demand
//! (the simulation's renders) are made from the row's state when the capture thread gets to it.
//! The collector measures how far each frame's images are from its state
//! ([`Collected::image_lag_ms`]), and `collect` drains at [`COLLECT_DRAIN`] to keep it small. A
//! frame whose images came too long after its state (`collect --max-image-lag`), or a row the
//! collector could not take in time (its queue full), makes the episode one that is never
//! committed: the dataset would pair states with later pictures, or have a hole.

use std::sync::mpsc::{Receiver, SyncSender, TrySendError};
use std::time::{Duration, Instant};

use dlo_datasets::STATE_DIM;
use ml_worker::image::RgbImage;
use ml_worker::worker::CameraSource;
use rt_core::telemetry::{ServoState, ServoStatus, TickTelemetry};
use rt_core::{JOINTS, Joints};

/// How often the supervisor drains the telemetry while a dataset is taken.
pub const COLLECT_DRAIN: Duration = crate::priorities::COLLECT_DRAIN;

/// How far a measured joint may move and the arm still count as still, rad.
const STILL_RAD: f64 = 1e-4;
/// How long the arm must stay so, s.
const STILL_FOR_S: f64 = 0.2;

/// The collector's writer's nice value: encoding yields the CPU to the worker, the servo and
/// the capture, so that a collection that cannot keep up loses its episode, never the robot's
/// chunks or the moment of a frame.
const COLLECTOR_NICE: libc::c_int = 10;

/// Rows the collector may fall behind by before one is lost (5 s at 50 fps).
const QUEUE: usize = 256;

/// One frame's robot side, at one servo tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameRow {
    /// Robot time of the tick, s.
    pub t: f64,
    /// Measured joints (rad) and gripper (0 open … 1 closed).
    pub state: [f64; STATE_DIM],
    /// The servo's command of the tick: joints (rad) and gripper; the measured state while it
    /// was not streaming (before arming, after a stop).
    pub action: [f64; STATE_DIM],
    /// Measured joint velocities, rad/s: the difference of the measured positions of this tick
    /// and the one before, over their robot times.
    pub qd: Joints,
    /// The tool's force/torque sensor at the tick (`actual_TCP_force`: N, N·m, base frame).
    pub wrench: [f64; 6],
    /// How much robot time the newest sample of the drain that took this row was past it, s.
    pub behind_s: f64,
    /// When the tick happened on this host's CLOCK_MONOTONIC, ns: the drain's time less
    /// `behind_s`, so later than the tick by the age of the drain's newest sample (under one
    /// drain period, 4 ms while collecting) plus the link's delivery. Live cameras' frames are
    /// paired with it by their own capture times.
    pub host_ns: u64,
}

/// Picks a dataset's rows from the servo's telemetry; see the module doc.
pub struct FrameTap {
    period: f64,
    next_t: Option<f64>,
    prev: Option<(f64, Joints)>,
    /// This drain's rows, each with the `Instant` it was taken.
    pending: Vec<(FrameRow, Instant)>,
    tx: SyncSender<(FrameRow, Instant)>,
    /// Where the measured joints last moved by more than [`STILL_RAD`], and when: the arm is
    /// still once [`STILL_FOR_S`] has passed since.
    moved: Option<(f64, Joints)>,
    newest_t: f64,
    /// Rows taken so far.
    pub rows: u64,
    /// Rows the collector had no room for (its queue full, or it had stopped on an error).
    pub lost: u64,
    /// Rows taken more than one tick after their due time (telemetry dropped on the way).
    pub late: u64,
}

impl FrameTap {
    /// A tap taking `fps` rows a second into `tx`.
    fn new(fps: u32, tx: SyncSender<(FrameRow, Instant)>) -> Self {
        Self {
            period: 1.0 / fps as f64,
            next_t: None,
            prev: None,
            pending: Vec::with_capacity(16),
            tx,
            moved: None,
            newest_t: f64::NEG_INFINITY,
            rows: 0,
            lost: 0,
            late: 0,
        }
    }

    /// Looks at one telemetry sample; `gripper` is the gripper link's newest measured position
    /// (None: no gripper link, the command stands in).
    pub fn sample(&mut self, t: &TickTelemetry, gripper: Option<f64>) {
        let qd = match self.prev {
            Some((t0, q0)) if t.t > t0 => {
                std::array::from_fn(|i| (t.measured_q[i] - q0[i]) / (t.t - t0))
            }
            _ => [0.0; JOINTS],
        };
        self.prev = Some((t.t, t.measured_q));
        self.newest_t = t.t;
        let far = |q0: &Joints| (0..JOINTS).any(|i| (t.measured_q[i] - q0[i]).abs() > STILL_RAD);
        if self.moved.as_ref().is_none_or(|(_, q0)| far(q0)) {
            self.moved = Some((t.t, t.measured_q));
        }
        // The dataset starts when the servo arms: before it, the worker is still warming up.
        if t.state == ServoState::Disarmed && self.next_t.is_none() {
            return;
        }
        let due = *self.next_t.get_or_insert(t.t);
        // Half a tick of slack: the robot's clock is stamped in floating point.
        if t.t + 1e-4 < due {
            return;
        }
        // Whole periods with no sample (telemetry dropped on the way) are rows lost: the
        // dataset's frames are evenly spaced, so one cannot be made up later.
        let skipped = ((t.t - due) / self.period).floor().max(0.0);
        self.lost += skipped as u64;
        if t.t - (due + skipped * self.period) > 0.0021 {
            self.late += 1;
        }
        let mut state = [0.0; STATE_DIM];
        state[..JOINTS].copy_from_slice(&t.measured_q);
        state[JOINTS] = gripper.unwrap_or(t.gripper);
        let mut action = state;
        if t.streaming {
            action[..JOINTS].copy_from_slice(&t.cmd_q);
            if t.gripper.is_finite() {
                action[JOINTS] = t.gripper;
            }
        }
        self.pending.push((
            FrameRow {
                t: t.t,
                state,
                action,
                qd,
                wrench: t.tcp_force,
                behind_s: 0.0,
                // The drain's time; `flush` moves it back to the tick's.
                host_ns: rt_core::rt_thread::now_ns(),
            },
            Instant::now(),
        ));
        self.rows += 1;
        // The next row is due one period after this one was due (not after it was taken), so the
        // rows keep to the dataset's clock.
        self.next_t = Some(due + self.period * (skipped + 1.0));
    }

    /// Whether the measured arm has moved less than [`STILL_RAD`] on every joint for the last
    /// [`STILL_FOR_S`]: an episode's frames go on after the servo holds until the arm, which
    /// lags its command, has come to rest too.
    pub fn arm_still(&self) -> bool {
        self.moved
            .is_some_and(|(t0, _)| self.newest_t - t0 >= STILL_FOR_S)
    }

    /// Hands this drain's rows to the collector; `newest_t` is the robot time of the drain's
    /// newest sample.
    pub fn flush(&mut self, newest_t: f64) {
        for (mut row, at) in self.pending.drain(..) {
            row.behind_s = (newest_t - row.t).max(0.0);
            row.host_ns = row.host_ns.saturating_sub((row.behind_s * 1e9) as u64);
            match self.tx.try_send((row, at)) {
                Ok(()) => {}
                Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) => self.lost += 1,
            }
        }
    }
}

/// Where the collector writes each frame (a dataset episode).
pub trait FrameSink: Send + 'static {
    /// Writes one frame: its robot side and one image per camera, at the dataset's size.
    fn push(&mut self, row: &FrameRow, images: &[RgbImage]) -> Result<(), String>;
}

/// What the collector did.
#[derive(Debug, Clone, Default)]
pub struct Collected {
    /// Frames written.
    pub frames: u64,
    /// Per frame, how far from its state's moment its images were taken, ms: for cameras that
    /// stamp their frames, the largest distance of a camera's frame (the one nearest the row's
    /// `host_ns`) from it; for images made on demand (the simulation's renders), the robot time
    /// the drain was past the row plus the wall time from the drain to the images made.
    pub image_lag_ms: Vec<f64>,
}

impl Collected {
    /// Frames whose images came more than `bound_ms` after their state.
    pub fn late_images(&self, bound_ms: f64) -> usize {
        self.image_lag_ms.iter().filter(|&&l| l > bound_ms).count()
    }

    /// The image lag's median and maximum, ms (None before a frame).
    pub fn lag_p50_max_ms(&self) -> Option<(f64, f64)> {
        if self.image_lag_ms.is_empty() {
            return None;
        }
        let mut v = self.image_lag_ms.clone();
        v.sort_by(f64::total_cmp);
        Some((v[v.len() / 2], v[v.len() - 1]))
    }
}

/// The collector of one episode (its capture and writer threads).
pub struct FrameCollector<S: FrameSink> {
    capture: std::thread::JoinHandle<Result<Collected, String>>,
    writer: std::thread::JoinHandle<(S, Result<u64, String>)>,
}

impl<S: FrameSink> FrameCollector<S> {
    /// Starts the collector writing into `sink` the frames of `camera` brought to
    /// `width`×`height`, and returns it with the tap taking `fps` rows a second for it.
    ///
    /// Two threads: the capture thread takes each row's images as soon as the row arrives
    /// (for live cameras a copy of the newest frame; in the simulation the render), and hands
    /// them to the writer thread, which encodes and writes at a lower priority
    /// ([`COLLECTOR_NICE`]), so that neither the encoding's cost nor the worker's delays the
    /// moment a frame's images are taken.
    pub fn start(
        sink: S,
        camera: Box<dyn CameraSource>,
        (width, height): (usize, usize),
        fps: u32,
    ) -> Result<(Self, FrameTap), String> {
        let (tx, rx) = std::sync::mpsc::sync_channel(QUEUE);
        let (to_writer, from_capture) = std::sync::mpsc::sync_channel(QUEUE);
        let writer = std::thread::Builder::new()
            .name("collector-writer".into())
            .spawn(move || {
                // SAFETY: setpriority on the calling thread (who = 0 names it on Linux); only
                // its nice value changes. Failing leaves it at the default, said once.
                if unsafe { libc::setpriority(libc::PRIO_PROCESS, 0, COLLECTOR_NICE) } != 0 {
                    tracing::warn!(
                        "collector: cannot lower the writer's priority: {}",
                        std::io::Error::last_os_error()
                    );
                }
                write(sink, from_capture)
            })
            .map_err(|e| format!("cannot start the collector's writer thread: {e}"))?;
        let capture = std::thread::Builder::new()
            .name("collector-capture".into())
            .spawn(move || capture(camera, (width, height), rx, to_writer))
            .map_err(|e| format!("cannot start the collector's capture thread: {e}"))?;
        Ok((Self { capture, writer }, FrameTap::new(fps, tx)))
    }

    /// Waits for the collector to write what it was handed (the tap, dropped before, ends its
    /// queue) and returns the sink with what it did, or the error that stopped it.
    pub fn finish(self) -> (Option<S>, Result<Collected, String>) {
        let captured = self
            .capture
            .join()
            .unwrap_or_else(|_| Err("the collector's capture thread panicked".into()));
        let Ok((sink, written)) = self.writer.join() else {
            return (None, Err("the collector's writer thread panicked".into()));
        };
        let done = match (captured, written) {
            (_, Err(e)) | (Err(e), _) => Err(e),
            (Ok(c), Ok(n)) if n != c.frames => {
                Err(format!("{} frames captured but {n} written", c.frames))
            }
            (Ok(c), Ok(_)) => Ok(c),
        };
        (Some(sink), done)
    }
}

/// The capture thread: each row's images (live cameras' frames taken nearest its moment,
/// renders of its state), handed to the writer.
fn capture(
    mut camera: Box<dyn CameraSource>,
    (width, height): (usize, usize),
    rx: Receiver<(FrameRow, Instant)>,
    to_writer: SyncSender<(FrameRow, Vec<RgbImage>)>,
) -> Result<Collected, String> {
    let mut done = Collected::default();
    while let Ok((row, handed)) = rx.recv() {
        // A simulated camera draws the arm at the row's measured pose; a real one gives its
        // newest frame.
        let status = ServoStatus {
            t: row.t,
            robot_t: row.t,
            measured_q: std::array::from_fn(|i| row.state[i]),
            gripper: row.state[JOINTS],
            ..ServoStatus::default()
        };
        let (frames, offsets) = camera
            .capture_near(&status, row.host_ns)
            .map_err(|e| format!("frame {}: {e}", done.frames))?;
        let lag = match offsets {
            Some(offsets) => offsets
                .iter()
                .map(|o| o.unsigned_abs() as f64 * 1e-9)
                .fold(0.0, f64::max),
            None => row.behind_s + handed.elapsed().as_secs_f64(),
        };
        let images = frames
            .into_iter()
            .map(|f| f.resize_linear(width, height))
            .collect::<Vec<_>>();
        done.image_lag_ms.push(lag * 1e3);
        if to_writer.send((row, images)).is_err() {
            // The writer stopped on an error; `finish` reports it.
            break;
        }
        done.frames += 1;
    }
    Ok(done)
}

/// The writer thread: every captured frame into the sink, in order; the frames written.
fn write<S: FrameSink>(
    mut sink: S,
    from_capture: Receiver<(FrameRow, Vec<RgbImage>)>,
) -> (S, Result<u64, String>) {
    let mut written = 0u64;
    while let Ok((row, images)) = from_capture.recv() {
        if let Err(e) = sink.push(&row, &images) {
            return (sink, Err(format!("frame {written}: {e}")));
        }
        written += 1;
    }
    (sink, Ok(written))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tick(t: f64, q: f64, state: ServoState, streaming: bool) -> TickTelemetry {
        TickTelemetry {
            t,
            state,
            measured_q: [q; JOINTS],
            tcp_force: [0.0, 0.0, -q, 0.0, 0.0, 0.0],
            cmd_q: [q + 0.5; JOINTS],
            gripper: 0.9,
            streaming,
            ..TickTelemetry::default()
        }
    }

    #[test]
    fn rows_start_at_arming_keep_the_dataset_clock_and_carry_the_measured_and_commanded_state() {
        let (tx, rx) = std::sync::mpsc::sync_channel(64);
        let mut tap = FrameTap::new(100, tx);
        // Disarmed for 10 ticks, then armed: 2 ms ticks, a row every 10 ms (5 ticks).
        for k in 0..40u32 {
            let t = 1.0 + k as f64 * 0.002;
            let state = if k < 10 {
                ServoState::Disarmed
            } else {
                ServoState::Holding
            };
            tap.sample(&tick(t, k as f64 * 0.001, state, k >= 20), Some(0.75));
        }
        tap.flush(1.078);
        let rows: Vec<FrameRow> = rx.try_iter().map(|(r, _)| r).collect();
        assert_eq!(rows.len(), 6, "ticks 10, 15, …, 35");
        // Their host times: when each was taken, less how far the drain's newest tick was
        // past it; so, taken within one drain, later rows are no earlier.
        let now = rt_core::rt_thread::now_ns();
        for w in rows.windows(2) {
            assert!(
                w[1].host_ns >= w[0].host_ns,
                "{} then {}",
                w[0].host_ns,
                w[1].host_ns
            );
        }
        assert!(
            rows.iter()
                .all(|r| r.host_ns <= now && r.host_ns + 100_000_000 > now)
        );
        let spread = rows[5].host_ns - rows[0].host_ns;
        assert!(
            (45_000_000..60_000_000).contains(&spread),
            "{spread} ns for 50 ms of ticks"
        );
        for (i, r) in rows.iter().enumerate() {
            let k = 10 + 5 * i;
            assert!(
                (r.t - (1.0 + k as f64 * 0.002)).abs() < 1e-12,
                "{i}: {}",
                r.t
            );
            assert_eq!(r.state[0], k as f64 * 0.001);
            assert_eq!(r.state[JOINTS], 0.75, "the measured gripper");
            assert_eq!(r.wrench[2], -r.state[0], "the tick's force/torque reading");
            if k >= 20 {
                assert_eq!(r.action[0], r.state[0] + 0.5, "the command while streaming");
                assert_eq!(r.action[JOINTS], 0.9);
            } else {
                assert_eq!(r.action, r.state, "the measured state before streaming");
            }
            assert!((r.qd[0] - 0.5).abs() < 1e-9, "1 mrad per 2 ms: {}", r.qd[0]);
            assert!((r.behind_s - (1.078 - r.t)).abs() < 1e-12);
        }
        assert_eq!((tap.rows, tap.lost, tap.late), (6, 0, 0));
        assert!(!tap.arm_still(), "moving 1 mrad a tick");
        // Then at rest (within 0.1 mrad) for 0.2 s.
        for k in 0..101u32 {
            let q = 0.039 + if k % 2 == 0 { 5e-5 } else { 0.0 };
            tap.sample(
                &tick(1.101 + k as f64 * 0.002, q, ServoState::Holding, true),
                None,
            );
            // Still from the last move at 1.078 s: 0.2 s later is between ticks 88 and 89.
            assert_eq!(tap.arm_still(), k >= 89, "tick {k}");
        }
    }

    #[test]
    fn dropped_telemetry_makes_late_rows_and_a_full_collector_loses_them_counted() {
        let (tx, rx) = std::sync::mpsc::sync_channel(2);
        let mut tap = FrameTap::new(50, tx);
        tap.sample(&tick(0.0, 0.0, ServoState::Holding, true), None);
        // Ticks 0.020 .. 0.034 lost on the way: the row due at 0.020 is taken at 0.036.
        tap.sample(&tick(0.036, 0.0, ServoState::Holding, true), None);
        // The next is due at 0.040 (the dataset's clock), not 0.056.
        tap.sample(&tick(0.040, 0.0, ServoState::Holding, true), None);
        tap.flush(0.040);
        assert_eq!((tap.rows, tap.late), (3, 1));
        assert_eq!(tap.lost, 1, "a queue of 2 takes 2 of 3");
        let rows: Vec<FrameRow> = rx.try_iter().map(|(r, _)| r).collect();
        assert_eq!(rows.len(), 2);
        assert_eq!(
            rows[0].state[JOINTS], 0.9,
            "without a gripper link the command stands in"
        );
        assert!(tap.pending.is_empty(), "nothing is kept once handed over");

        // A gap of more than a period: the rows it should have held are lost, counted.
        let (tx, _rx) = std::sync::mpsc::sync_channel(8);
        let mut tap = FrameTap::new(50, tx);
        tap.sample(&tick(0.0, 0.0, ServoState::Holding, true), None);
        tap.sample(&tick(0.066, 0.0, ServoState::Holding, true), None);
        tap.sample(&tick(0.078, 0.0, ServoState::Holding, true), None);
        tap.sample(&tick(0.080, 0.0, ServoState::Holding, true), None);
        assert_eq!(
            (tap.rows, tap.lost),
            (3, 2),
            "rows due at 0.02 and 0.04 are lost, 0.06 taken at 0.066, then 0.08"
        );
    }

    struct Frames(Vec<(FrameRow, Vec<(usize, usize)>)>);

    impl FrameSink for Frames {
        fn push(&mut self, row: &FrameRow, images: &[RgbImage]) -> Result<(), String> {
            if self.0.len() == 2 {
                return Err("disk full".into());
            }
            self.0
                .push((*row, images.iter().map(|i| (i.width, i.height)).collect()));
            Ok(())
        }
    }

    struct Flat;

    impl CameraSource for Flat {
        fn cameras(&self) -> &[String] {
            static NAMES: std::sync::OnceLock<Vec<String>> = std::sync::OnceLock::new();
            NAMES.get_or_init(|| vec!["front".into(), "hand".into()])
        }

        fn capture(
            &mut self,
            status: &ServoStatus,
        ) -> Result<Vec<RgbImage>, ml_worker::worker::CameraError> {
            let v = (status.measured_q[0] * 100.0) as u8;
            Ok(vec![
                RgbImage::new(64, 48, vec![v; 64 * 48 * 3]).unwrap();
                2
            ])
        }
    }

    /// Cameras that stamp their frames: each row gets the frames nearest its host time, 3 ms
    /// after it and 7 ms before it.
    struct Stamped(Vec<u64>);

    impl CameraSource for Stamped {
        fn cameras(&self) -> &[String] {
            Flat.cameras()
        }

        fn capture(
            &mut self,
            status: &ServoStatus,
        ) -> Result<Vec<RgbImage>, ml_worker::worker::CameraError> {
            Flat.capture(status)
        }

        fn capture_near(
            &mut self,
            status: &ServoStatus,
            t_ns: u64,
        ) -> Result<(Vec<RgbImage>, Option<Vec<i64>>), ml_worker::worker::CameraError> {
            self.0.push(t_ns);
            Ok((self.capture(status)?, Some(vec![3_000_000, -7_000_000])))
        }
    }

    #[test]
    fn stamped_frames_are_asked_for_at_the_rows_moment_and_their_lag_is_their_distance_from_it() {
        let (collector, mut tap) =
            FrameCollector::start(Frames(vec![]), Box::new(Stamped(vec![])), (32, 24), 500)
                .unwrap();
        tap.sample(&tick(0.0, 0.01, ServoState::Holding, true), None);
        tap.sample(&tick(0.002, 0.02, ServoState::Holding, true), None);
        tap.flush(0.002);
        drop(tap);
        let (sink, done) = collector.finish();
        let done = done.unwrap();
        // The largest distance of a camera's frame from the row: 7 ms, however late the
        // capture thread got to it.
        assert_eq!(done.image_lag_ms, vec![7.0, 7.0]);
        let rows: Vec<FrameRow> = sink.unwrap().0.into_iter().map(|(r, _)| r).collect();
        assert!(rows[0].host_ns > 0 && rows[1].host_ns > rows[0].host_ns);
    }

    #[test]
    fn the_collector_writes_each_row_with_images_at_the_dataset_size_and_stops_on_a_sink_error() {
        let (collector, mut tap) =
            FrameCollector::start(Frames(vec![]), Box::new(Flat), (32, 24), 500).unwrap();
        tap.sample(&tick(0.0, 0.01, ServoState::Holding, true), Some(1.0));
        tap.sample(&tick(0.002, 0.02, ServoState::Holding, true), Some(1.0));
        tap.flush(0.002);
        drop(tap);
        let (sink, done) = collector.finish();
        let sink = sink.unwrap();
        let done = done.unwrap();
        assert_eq!(done.frames, 2);
        assert_eq!(sink.0.len(), 2);
        assert_eq!(sink.0[1].0.state[0], 0.02);
        assert_eq!(sink.0[0].1, vec![(32, 24), (32, 24)]);
        assert!(done.lag_p50_max_ms().unwrap().1 >= 0.0);

        // A third frame meets a full disk: the collector stops and names the frame.
        let (collector, mut tap) =
            FrameCollector::start(Frames(vec![]), Box::new(Flat), (32, 24), 500).unwrap();
        for k in 0..3 {
            tap.sample(
                &tick(k as f64 * 0.002, 0.0, ServoState::Holding, true),
                None,
            );
        }
        tap.flush(0.004);
        drop(tap);
        let (_, done) = collector.finish();
        let e = done.unwrap_err();
        assert!(e.contains("frame 2") && e.contains("disk full"), "{e}");
    }
}
