//! The newest frame of each live camera, as the worker takes it: capture threads put frames in
//! one slot per camera as they arrive; an observation takes the newest of each and refuses one
//! that is too old (a stalled or unplugged camera), naming the camera. Each slot also keeps the
//! last [`HISTORY`] frames with their capture times, so that a dataset can pair a state with the
//! frames taken nearest its moment ([`CameraSource::capture_near`]).

use std::collections::VecDeque;
use std::sync::{Arc, Mutex, MutexGuard};

use ml_worker::image::RgbImage;
use ml_worker::worker::{CameraError, CameraSource};
use rt_core::telemetry::ServoStatus;

/// A frame and when it was captured.
#[derive(Debug, Clone)]
pub struct StampedFrame {
    /// The picture.
    pub image: Arc<RgbImage>,
    /// Capture time on CLOCK_MONOTONIC, ns (the driver's timestamp where it gives one).
    pub t_ns: u64,
    /// The driver's frame counter.
    pub sequence: u32,
}

/// Frames each slot keeps: 0.27 s at 30 fps, more than a collection's drain and capture
/// thread fall behind a state (tens of ms) and a few frames' worth of copies.
pub const HISTORY: usize = 8;

#[derive(Debug, Default)]
struct SlotState {
    /// The last [`HISTORY`] frames, oldest first (the newest last).
    frames: VecDeque<StampedFrame>,
    failed: Option<String>,
}

/// Where one camera's capture thread leaves its newest frame.
#[derive(Debug, Default)]
pub struct FrameSlot(Mutex<SlotState>);

impl FrameSlot {
    fn state(&self) -> MutexGuard<'_, SlotState> {
        self.0.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Adds the newest frame (the oldest of the history goes when it is full).
    pub fn put(&self, frame: StampedFrame) {
        let mut state = self.state();
        if state.frames.len() == HISTORY {
            state.frames.pop_front();
        }
        state.frames.push_back(frame);
    }

    /// The capture failed for good (the device went away): every later observation says so.
    pub fn fail(&self, why: String) {
        self.state().failed = Some(why);
    }
}

/// Live cameras by name, each with its slot and the oldest frame it may hand out. A clone reads
/// the same slots (a second consumer of the same frames).
#[derive(Clone)]
pub struct LiveCameras {
    names: Vec<String>,
    slots: Vec<Arc<FrameSlot>>,
    max_age_ns: Vec<u64>,
    clock: fn() -> u64,
}

impl LiveCameras {
    /// Cameras `(name, slot, max frame age in s)`, in the order `capture` returns them, on
    /// CLOCK_MONOTONIC.
    pub fn new(cameras: Vec<(String, Arc<FrameSlot>, f64)>) -> Self {
        Self::with_clock(cameras, rt_core::rt_thread::now_ns)
    }

    /// The same on another clock (tests).
    pub fn with_clock(cameras: Vec<(String, Arc<FrameSlot>, f64)>, clock: fn() -> u64) -> Self {
        let mut out = Self {
            names: vec![],
            slots: vec![],
            max_age_ns: vec![],
            clock,
        };
        for (name, slot, max_age_s) in cameras {
            out.names.push(name);
            out.slots.push(slot);
            out.max_age_ns.push((max_age_s * 1e9) as u64);
        }
        out
    }
}

impl CameraSource for LiveCameras {
    fn cameras(&self) -> &[String] {
        &self.names
    }

    fn capture(&mut self, _status: &ServoStatus) -> Result<Vec<RgbImage>, CameraError> {
        self.pick(None).map(|(frames, _)| frames)
    }

    fn share(&self) -> Option<Box<dyn CameraSource>> {
        Some(Box::new(self.clone()))
    }

    fn capture_near(
        &mut self,
        _status: &ServoStatus,
        t_ns: u64,
    ) -> Result<(Vec<RgbImage>, Option<Vec<i64>>), CameraError> {
        self.pick(Some(t_ns))
            .map(|(frames, offsets)| (frames, Some(offsets)))
    }
}

impl LiveCameras {
    /// Per camera, the newest frame (`near` None) or the one of its history taken nearest
    /// `near` (the earlier of two as near), with its capture time less `near` (ns); refused,
    /// naming the camera, when the camera failed, has sent nothing, or its newest frame is
    /// older than its bound (it stalled: a history is no excuse for a dead camera).
    fn pick(&self, near: Option<u64>) -> Result<(Vec<RgbImage>, Vec<i64>), CameraError> {
        let now = (self.clock)();
        let mut frames = Vec::with_capacity(self.slots.len());
        let mut offsets = Vec::with_capacity(self.slots.len());
        for (i, slot) in self.slots.iter().enumerate() {
            let err = |what: String| CameraError {
                camera: self.names[i].clone(),
                what,
            };
            let state = slot.state();
            if let Some(why) = &state.failed {
                return Err(err(format!(
                    "capture stopped: {why} (unplugged? `dmesg` tells)"
                )));
            }
            let Some(newest) = state.frames.back() else {
                return Err(err("no frame has arrived yet".into()));
            };
            let age = now.saturating_sub(newest.t_ns);
            if age > self.max_age_ns[i] {
                return Err(err(format!(
                    "the newest frame (#{}) is {:.3} s old, more than max_frame_age_s = {:.3}: the camera stalled or was unplugged",
                    newest.sequence,
                    age as f64 * 1e-9,
                    self.max_age_ns[i] as f64 * 1e-9
                )));
            }
            let f = match near {
                None => newest,
                Some(t) => state
                    .frames
                    .iter()
                    .min_by_key(|f| f.t_ns.abs_diff(t))
                    .unwrap_or(newest),
            };
            offsets.push(f.t_ns as i64 - near.unwrap_or(f.t_ns) as i64);
            frames.push((*f.image).clone());
        }
        Ok((frames, offsets))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicU64, Ordering};

    static NOW: AtomicU64 = AtomicU64::new(0);
    fn clock() -> u64 {
        NOW.load(Ordering::SeqCst)
    }

    fn frame(value: u8, t_ns: u64, sequence: u32) -> StampedFrame {
        StampedFrame {
            image: Arc::new(RgbImage::new(2, 1, vec![value; 6]).unwrap()),
            t_ns,
            sequence,
        }
    }

    #[test]
    fn the_newest_fresh_frame_of_each_camera_is_taken_or_the_nearest_in_time_and_a_stale_one_is_named()
     {
        let (front, hand) = (
            Arc::new(FrameSlot::default()),
            Arc::new(FrameSlot::default()),
        );
        let mut cams = LiveCameras::with_clock(
            vec![
                ("front".into(), front.clone(), 0.2),
                ("hand".into(), hand.clone(), 0.2),
            ],
            clock,
        );
        assert_eq!(cams.cameras(), ["front", "hand"]);
        let status = ServoStatus::default();
        NOW.store(1_000_000_000, Ordering::SeqCst);
        let e = cams.capture(&status).unwrap_err();
        assert_eq!(e.camera, "front");
        assert!(e.what.contains("no frame"), "{e}");

        front.put(frame(1, 900_000_000, 7));
        front.put(frame(2, 950_000_000, 8));
        hand.put(frame(3, 990_000_000, 4));
        let got = cams.capture(&status).unwrap();
        assert_eq!(
            (got[0].data[0], got[1].data[0]),
            (2, 3),
            "the newest of each, in order"
        );

        // 0.35 s later nothing new came from the front camera.
        NOW.store(1_300_000_000, Ordering::SeqCst);
        hand.put(frame(4, 1_290_000_000, 5));
        let e = cams.capture(&status).unwrap_err();
        assert_eq!(e.camera, "front");
        assert!(
            e.what.contains("#8") && e.what.contains("0.350 s old"),
            "{e}"
        );

        // A shared reader takes the same newest frames from the same slots.
        let mut other = cams.share().expect("live cameras share their slots");
        let got = other.capture(&status).unwrap_err();
        assert_eq!(
            got.camera, "front",
            "the same staleness seen by both readers"
        );

        front.put(frame(5, 1_295_000_000, 9));
        assert_eq!(other.capture(&status).unwrap()[0].data[0], 5);
        assert_eq!(cams.capture(&status).unwrap()[0].data[0], 5);
        // Paired by time: the frame of each camera's history taken nearest the moment asked
        // for, with its offset; the earlier of two as near.
        let (got, offsets) = cams.capture_near(&status, 1_292_000_000).unwrap();
        assert_eq!((got[0].data[0], got[1].data[0]), (5, 4));
        assert_eq!(offsets, Some(vec![3_000_000, -2_000_000]));
        let (got, offsets) = cams.capture_near(&status, 925_000_000).unwrap();
        assert_eq!((got[0].data[0], got[1].data[0]), (1, 3));
        assert_eq!(offsets, Some(vec![-25_000_000, 65_000_000]));
        // The history keeps the last HISTORY frames: the first one put is gone.
        for k in 0..HISTORY as u32 {
            front.put(frame(10 + k as u8, 1_296_000_000 + u64::from(k), 10 + k));
        }
        let (got, _) = cams.capture_near(&status, 0).unwrap();
        assert_eq!(got[0].data[0], 10, "the oldest kept");
        hand.fail("VIDIOC_DQBUF: No such device".into());
        let e = cams.capture(&status).unwrap_err();
        assert_eq!(e.camera, "hand");
        assert!(
            e.what.contains("No such device") && e.what.contains("dmesg"),
            "{e}"
        );
    }
}
