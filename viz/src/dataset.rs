//! A dataset's episode in a recording, as LeRobot's own viewer shows one: each camera's frames,
//! the state and the action element by element, and the episode's labels. The records are plain
//! data: the binary reads the dataset and hands them over, so this crate knows nothing of its
//! format.
//!
//! | entity path | archetype | what |
//! |---|---|---|
//! | `dataset/camera/<name>` | EncodedImage | the stored PNG of each frame |
//! | `dataset/depth/<name>` | DepthImage (float32, metres) | each frame's depth map, where recorded |
//! | `dataset/state/<element>` | Scalars | the measured state |
//! | `dataset/action/<element>` | Scalars | the commanded action |
//! | `dataset/wrench/<fx…tz>` | Scalars | the tool's force/torque sensor, where recorded |
//! | `dataset/info` | TextLog (static) | the episode's labels |
//!
//! Timelines: `episode_time` (the frames' timestamps, s) and `frame`.

use rerun::components::MediaType;
use rerun::datatypes::ChannelDatatype;
use rerun::{DepthImage, EncodedImage, RecordingStream, Scalars, TextLog};

use crate::sink::VizError;

/// One frame of a dataset's episode.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetFrame {
    /// Its timestamp, s.
    pub t: f64,
    /// The state, element by element.
    pub state: Vec<f32>,
    /// The action, element by element.
    pub action: Vec<f32>,
    /// The tool's force/torque sensor, `fx fy fz tx ty tz` (None: not recorded).
    pub wrench: Option<Vec<f32>>,
    /// Each camera's image as stored (PNG), in the episode's camera order.
    pub png: Vec<Vec<u8>>,
    /// Each depth camera's map, in [`DatasetEpisode::depth_cameras`]' order (empty: none).
    pub depth: Vec<DepthFrame>,
}

/// One camera's depth map of a frame.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthFrame {
    /// Width, pixels.
    pub width: usize,
    /// Height, pixels.
    pub height: usize,
    /// `height · width` z-depths, m (0: no return).
    pub metres: Vec<f32>,
}

/// A dataset's episode.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetEpisode {
    /// Its labels, in words.
    pub description: String,
    /// The names of the state's and the action's elements.
    pub names: Vec<String>,
    /// The names of the wrench's elements.
    pub wrench_names: Vec<String>,
    /// The cameras' names.
    pub cameras: Vec<String>,
    /// The names of the cameras whose depth was recorded.
    pub depth_cameras: Vec<String>,
    /// Its frames.
    pub frames: Vec<DatasetFrame>,
}

fn rerun_err(e: impl std::fmt::Display) -> VizError {
    VizError::Rerun(e.to_string())
}

/// Logs `episode` to `rec`; returns the frames logged.
pub fn log_dataset_episode(
    rec: &RecordingStream,
    episode: &DatasetEpisode,
) -> Result<usize, VizError> {
    rec.log_static("dataset/info", &TextLog::new(episode.description.clone()))
        .map_err(rerun_err)?;
    for (k, f) in episode.frames.iter().enumerate() {
        rec.set_time_sequence("frame", k as i64);
        rec.set_duration_secs("episode_time", f.t);
        for (cam, png) in episode.cameras.iter().zip(&f.png) {
            let img = EncodedImage::new(png.clone()).with_media_type(MediaType::png());
            rec.log(format!("dataset/camera/{cam}"), &img)
                .map_err(rerun_err)?;
        }
        for (cam, d) in episode.depth_cameras.iter().zip(&f.depth) {
            let bytes: Vec<u8> = d.metres.iter().flat_map(|v| v.to_le_bytes()).collect();
            let img = DepthImage::from_data_type_and_bytes(
                bytes,
                [d.width as u32, d.height as u32],
                ChannelDatatype::F32,
            )
            .with_meter(1.0);
            rec.log(format!("dataset/depth/{cam}"), &img)
                .map_err(rerun_err)?;
        }
        for (what, values) in [("state", &f.state), ("action", &f.action)] {
            for (name, v) in episode.names.iter().zip(values) {
                rec.log(format!("dataset/{what}/{name}"), &Scalars::new([*v as f64]))
                    .map_err(rerun_err)?;
            }
        }
        for (name, v) in episode.wrench_names.iter().zip(f.wrench.iter().flatten()) {
            rec.log(format!("dataset/wrench/{name}"), &Scalars::new([*v as f64]))
                .map_err(rerun_err)?;
        }
    }
    Ok(episode.frames.len())
}
