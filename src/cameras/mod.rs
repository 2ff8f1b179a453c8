//! Real cameras for a run on a UR5e: V4L2 capture threads (`v4l2`), the newest stamped frame of
//! each (`live`), and their pixel formats turned into RGB (`pixels`). The simulated robot's
//! cameras are rendered in `ml_worker::sim_camera` instead.

// Without the `v4l2` feature only their tests use the frame slots and the pixel conversions.
#[cfg_attr(not(feature = "v4l2"), allow(dead_code))]
pub mod live;
#[cfg_attr(not(feature = "v4l2"), allow(dead_code))]
pub mod pixels;
#[cfg(feature = "v4l2")]
pub mod v4l2;

/// Opens the cameras of `[cameras]` (a build without the `v4l2` feature refuses, saying how
/// to get it).
pub fn open(
    cameras: &std::collections::BTreeMap<String, dlo_config::CameraConfig>,
) -> Result<Box<dyn ml_worker::worker::CameraSource>, String> {
    #[cfg(feature = "v4l2")]
    {
        Ok(Box::new(v4l2::V4l2Cameras::open(cameras)?))
    }
    #[cfg(not(feature = "v4l2"))]
    {
        let _ = cameras;
        Err("this dlo-servo was built without camera capture: rebuild it with `cargo build --release --features v4l2` (needs libclang-dev for the V4L2 bindings), or drive the scripted wave with --scripted".into())
    }
}
