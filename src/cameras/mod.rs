//! Real cameras for a run on a UR5e: V4L2 capture threads (`v4l2`), the newest stamped frame of
//! each (`live`), and their pixel formats turned into RGB (`pixels`); and the simulated
//! robot's cameras, rendered from the robot state by `sim::scene` ([`simulated`]).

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

/// The simulated scene's cameras (`front`, `hand`) as the worker's camera source, for the TCP
/// `tool_offset` from the flange (m), drawing the DLO world of `sim` when it has one.
pub fn simulated(
    tool_offset: [f64; 3],
    sim: Option<sim::SimHandle>,
) -> Box<dyn ml_worker::worker::CameraSource> {
    let scene = sim::scene::SceneRenderer::new(tool_offset);
    let names = scene.cameras().to_vec();
    let mut world = None;
    let mut fingers = None;
    Box::new(ml_worker::rendered::RenderedCameras::new(
        names,
        move |i, status: &rt_core::telemetry::ServoStatus| {
            // One copy of the world and of the fingers' position per capture (the first
            // camera's), taken under the lock: the fingers drawn where they are, not where the
            // servo commands them (the frames `collect` records show them so).
            if i == 0 {
                (world, fingers) = sim.as_ref().map_or((None, None), |h| {
                    h.with_state(|s| (s.world.clone(), Some(s.gripper.position / 255.0)))
                });
            }
            let gripper = fingers.unwrap_or(status.gripper);
            let f = scene.render(i, &status.measured_q, gripper, world.as_ref());
            ml_worker::image::RgbImage {
                width: f.width,
                height: f.height,
                data: f.rgb,
            }
        },
    ))
}
