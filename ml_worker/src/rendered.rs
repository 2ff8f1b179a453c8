//! A camera source whose frames a function draws from the robot state: how a simulator's
//! renderer (the `sim` crate's scene) becomes the worker's cameras without this crate knowing
//! the simulator.

use rt_core::telemetry::ServoStatus;

use crate::image::RgbImage;
use crate::worker::{CameraError, CameraSource};

/// Cameras rendered by `draw(camera index, robot state)`.
pub struct RenderedCameras<F> {
    names: Vec<String>,
    draw: F,
    frames: u64,
}

impl<F: FnMut(usize, &ServoStatus) -> RgbImage + Send> RenderedCameras<F> {
    /// Cameras `names`, frame `i` of a capture drawn by `draw(i, status)`.
    pub fn new(names: Vec<String>, draw: F) -> Self {
        Self {
            names,
            draw,
            frames: 0,
        }
    }

    /// Captures so far.
    pub fn frames(&self) -> u64 {
        self.frames
    }
}

impl<F: FnMut(usize, &ServoStatus) -> RgbImage + Send> CameraSource for RenderedCameras<F> {
    fn cameras(&self) -> &[String] {
        &self.names
    }

    fn capture(&mut self, status: &ServoStatus) -> Result<Vec<RgbImage>, CameraError> {
        if let Some(j) = status.measured_q.iter().position(|v| !v.is_finite()) {
            return Err(CameraError {
                camera: self.names.first().cloned().unwrap_or_default(),
                what: format!("joint {j} of the robot state is not finite; nothing to render"),
            });
        }
        self.frames += 1;
        Ok((0..self.names.len())
            .map(|i| (self.draw)(i, status))
            .collect())
    }
}
