//! The newest frame of each live camera, as the worker takes it: capture threads put frames in
//! one slot per camera as they arrive; an observation takes the newest of each and refuses one
//! that is too old (a stalled or unplugged camera), naming the camera.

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

#[derive(Debug, Default)]
struct SlotState {
    newest: Option<StampedFrame>,
    failed: Option<String>,
}

/// Where one camera's capture thread leaves its newest frame.
#[derive(Debug, Default)]
pub struct FrameSlot(Mutex<SlotState>);

impl FrameSlot {
    fn state(&self) -> MutexGuard<'_, SlotState> {
        self.0.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Replaces the newest frame.
    pub fn put(&self, frame: StampedFrame) {
        self.state().newest = Some(frame);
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
        let now = (self.clock)();
        let mut frames = Vec::with_capacity(self.slots.len());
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
            let Some(f) = &state.newest else {
                return Err(err("no frame has arrived yet".into()));
            };
            let age = now.saturating_sub(f.t_ns);
            if age > self.max_age_ns[i] {
                return Err(err(format!(
                    "the newest frame (#{}) is {:.3} s old, more than max_frame_age_s = {:.3}: the camera stalled or was unplugged",
                    f.sequence,
                    age as f64 * 1e-9,
                    self.max_age_ns[i] as f64 * 1e-9
                )));
            }
            frames.push((*f.image).clone());
        }
        Ok(frames)
    }

    fn share(&self) -> Option<Box<dyn CameraSource>> {
        Some(Box::new(self.clone()))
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
    fn the_newest_fresh_frame_of_each_camera_is_taken_and_a_stale_one_is_named() {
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
        hand.fail("VIDIOC_DQBUF: No such device".into());
        let e = cams.capture(&status).unwrap_err();
        assert_eq!(e.camera, "hand");
        assert!(
            e.what.contains("No such device") && e.what.contains("dmesg"),
            "{e}"
        );
    }
}
