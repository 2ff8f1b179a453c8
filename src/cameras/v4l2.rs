//! V4L2 capture through the `v4l` crate: each configured camera gets a thread that opens the
//! device, sets its size, pixel format and frame rate, streams through four mmap buffers, converts
//! each frame to RGB and leaves it, stamped with the driver's monotonic timestamp, in the
//! camera's slot. Opening waits until every camera has streamed a first frame, so a camera that
//! is missing, busy, not a capture device or silent is refused before the robot moves.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use dlo_config::CameraConfig;
use ml_worker::image::RgbImage;
use ml_worker::worker::{CameraError, CameraSource};
use rt_core::telemetry::ServoStatus;
use v4l::buffer::{Flags, Type};
use v4l::capability::Flags as CapFlags;
use v4l::io::traits::CaptureStream;
use v4l::prelude::{Device, MmapStream};
use v4l::video::Capture;
use v4l::video::capture::Parameters;
use v4l::{Format, FourCC};

use super::live::{FrameSlot, LiveCameras, StampedFrame};
use super::pixels::PixelFormat;

/// How long a camera may take to open and stream its first frame.
const FIRST_FRAME_WITHIN: Duration = Duration::from_secs(3);

/// The cameras of `[cameras]`, streaming.
pub struct V4l2Cameras {
    live: LiveCameras,
    stop: Arc<AtomicBool>,
    threads: Vec<std::thread::JoinHandle<()>>,
}

impl V4l2Cameras {
    /// Opens every camera and waits for a first frame from each; every failure names the camera,
    /// the device and what to do.
    pub fn open(cameras: &BTreeMap<String, CameraConfig>) -> Result<Self, String> {
        let stop = Arc::new(AtomicBool::new(false));
        let mut threads = Vec::new();
        let mut live = Vec::new();
        let mut started = Vec::new();
        for (name, cfg) in cameras {
            let slot = Arc::new(FrameSlot::default());
            let (tx, rx) = mpsc::channel();
            let (name_t, cfg_t, slot_t, stop_t) =
                (name.clone(), cfg.clone(), slot.clone(), stop.clone());
            let thread = std::thread::Builder::new()
                .name(format!("camera-{name}"))
                .spawn(move || stream(&name_t, &cfg_t, &slot_t, &stop_t, tx))
                .map_err(|e| format!("camera {name}: cannot start its thread: {e}"))?;
            threads.push(thread);
            started.push((name.clone(), rx));
            live.push((name.clone(), slot, cfg.max_frame_age_s));
        }
        let cams = Self {
            live: LiveCameras::new(live),
            stop,
            threads,
        };
        let deadline = Instant::now() + FIRST_FRAME_WITHIN;
        for (name, rx) in started {
            let wait = deadline.saturating_duration_since(Instant::now());
            match rx.recv_timeout(wait) {
                Ok(Ok(description)) => tracing::info!("camera {name}: {description}"),
                Ok(Err(e)) => return Err(e),
                Err(_) => {
                    return Err(format!(
                        "camera {name} ({}): no frame within {} s of opening it (is it streaming to another program?)",
                        cameras[&name].device,
                        FIRST_FRAME_WITHIN.as_secs()
                    ));
                }
            }
        }
        Ok(cams)
    }
}

impl Drop for V4l2Cameras {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        // A thread blocked on a camera that stopped delivering would keep us here forever;
        // those that see the flag within a frame period are joined.
        let until = Instant::now() + Duration::from_millis(500);
        for t in self.threads.drain(..) {
            while !t.is_finished() && Instant::now() < until {
                std::thread::sleep(Duration::from_millis(5));
            }
            if t.is_finished() {
                let _ = t.join();
            }
        }
    }
}

impl CameraSource for V4l2Cameras {
    fn cameras(&self) -> &[String] {
        self.live.cameras()
    }

    fn capture(&mut self, status: &ServoStatus) -> Result<Vec<RgbImage>, CameraError> {
        self.live.capture(status)
    }

    fn share(&self) -> Option<Box<dyn CameraSource>> {
        self.live.share()
    }
}

/// Opens `cfg.device` as a capture device and sets its format and rate; returns the device, the
/// format it settled on and a line describing it.
pub fn open_device(
    name: &str,
    cfg: &CameraConfig,
) -> Result<(Device, Format, PixelFormat, String), String> {
    let path = &cfg.device;
    let what = |e: String| format!("camera {name} ({path}): {e}");
    let dev = Device::with_path(path).map_err(|e| {
        what(format!(
            "cannot open it: {e} (plugged in? `v4l2-ctl --list-devices` lists the cameras; set cameras.{name}.device)"
        ))
    })?;
    let caps = dev
        .query_caps()
        .map_err(|e| what(format!("not a V4L2 device: {e}")))?;
    if !caps.capabilities.contains(CapFlags::VIDEO_CAPTURE)
        || !caps.capabilities.contains(CapFlags::STREAMING)
    {
        return Err(what(format!(
            "{} ({}) is not a streaming video capture device (a RealSense exposes several nodes: take the colour one)",
            caps.card, caps.driver
        )));
    }
    let offered: Vec<[u8; 4]> = dev
        .enum_formats()
        .map_err(|e| what(format!("cannot list its formats: {e}")))?
        .into_iter()
        .map(|d| d.fourcc.repr)
        .collect();
    let Some(pixel) = PixelFormat::PREFERRED
        .into_iter()
        .find(|p| offered.contains(&p.fourcc()))
    else {
        let names: Vec<String> = offered
            .iter()
            .map(|f| String::from_utf8_lossy(f).into_owned())
            .collect();
        return Err(what(format!(
            "offers {names:?}, none of YUYV, RGB3, BGR3 (compressed-only cameras are not supported)"
        )));
    };
    let mut fmt = dev
        .format()
        .map_err(|e| what(format!("cannot read its format: {e}")))?;
    fmt.width = cfg.width;
    fmt.height = cfg.height;
    fmt.fourcc = FourCC::new(&pixel.fourcc());
    let fmt = dev.set_format(&fmt).map_err(|e| {
        what(format!(
            "cannot set the format: {e} (is another program using it?)"
        ))
    })?;
    if (fmt.width, fmt.height, fmt.fourcc.repr) != (cfg.width, cfg.height, pixel.fourcc()) {
        return Err(what(format!(
            "asked for {}×{} {}, the driver gave {}×{} {}: set cameras.{name}.width/height to a size it offers (`v4l2-ctl -d {path} --list-formats-ext`)",
            cfg.width,
            cfg.height,
            String::from_utf8_lossy(&pixel.fourcc()),
            fmt.width,
            fmt.height,
            String::from_utf8_lossy(&fmt.fourcc.repr)
        )));
    }
    let params = dev
        .set_params(&Parameters::with_fps(cfg.fps))
        .map_err(|e| what(format!("cannot set {} fps: {e}", cfg.fps)))?;
    let fps = params.interval.denominator as f64 / params.interval.numerator.max(1) as f64;
    let description = format!(
        "{} on {path}: {}×{} {} at {fps:.0} fps",
        caps.card,
        fmt.width,
        fmt.height,
        String::from_utf8_lossy(&fmt.fourcc.repr)
    );
    Ok((dev, fmt, pixel, description))
}

/// The capture thread of one camera: reports the start (or why not) on `started`, then keeps
/// the newest frame in `slot` until `stop`.
fn stream(
    name: &str,
    cfg: &CameraConfig,
    slot: &FrameSlot,
    stop: &AtomicBool,
    started: mpsc::Sender<Result<String, String>>,
) {
    let (dev, fmt, pixel, description) = match open_device(name, cfg) {
        Ok(x) => x,
        Err(e) => {
            let _ = started.send(Err(e));
            return;
        }
    };
    let what = |e: std::io::Error| format!("camera {name} ({}): {e}", cfg.device);
    let mut stream = match MmapStream::with_buffers(&dev, Type::VideoCapture, 4) {
        Ok(s) => s,
        Err(e) => {
            let _ = started.send(Err(what(e)));
            return;
        }
    };
    let mut started = Some((started, description));
    while !stop.load(Ordering::Relaxed) {
        let (buf, meta) = match stream.next() {
            Ok(x) => x,
            Err(e) => {
                let why = what(e);
                match started.take() {
                    Some((tx, _)) => {
                        let _ = tx.send(Err(why));
                    }
                    None => slot.fail(why),
                }
                return;
            }
        };
        let t_ns = if meta.flags.contains(Flags::TIMESTAMP_MONOTONIC) {
            meta.timestamp.sec as u64 * 1_000_000_000 + meta.timestamp.usec as u64 * 1_000
        } else {
            rt_core::rt_thread::now_ns()
        };
        let used = (meta.bytesused as usize).min(buf.len());
        match pixel.to_rgb(
            &buf[..used],
            fmt.width as usize,
            fmt.height as usize,
            fmt.stride as usize,
        ) {
            Ok(image) => slot.put(StampedFrame {
                image: Arc::new(image),
                t_ns,
                sequence: meta.sequence,
            }),
            // A torn frame is skipped; the age check catches a camera that only sends those.
            Err(e) => tracing::warn!("camera {name}: frame {} skipped: {e}", meta.sequence),
        }
        if let Some((tx, description)) = started.take() {
            let _ = tx.send(Ok(description));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_missing_device_is_refused_naming_the_camera_the_path_and_the_fix() {
        let mut cams = BTreeMap::new();
        cams.insert(
            "front".to_string(),
            CameraConfig::at("/dev/dlo-servo-no-such-camera"),
        );
        let e = V4l2Cameras::open(&cams).err().expect("refused");
        assert!(e.contains("camera front"), "{e}");
        assert!(e.contains("/dev/dlo-servo-no-such-camera"), "{e}");
        assert!(
            e.contains("cameras.front.device") && e.contains("v4l2-ctl"),
            "{e}"
        );
    }

    #[test]
    fn a_file_that_is_not_a_video_device_is_refused_as_such() {
        let e = open_device("hand", &CameraConfig::at("/dev/null"))
            .err()
            .expect("refused");
        assert!(e.contains("camera hand (/dev/null)"), "{e}");
        assert!(e.contains("not a V4L2 device"), "{e}");
    }
}
