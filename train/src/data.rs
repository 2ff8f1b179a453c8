//! Episodes of a LeRobot v3.0 dataset in memory, as training reads them: the state, the action,
//! each camera's frames decoded and resized once to the network's input size (with the
//! runtime's own bilinear resize, so training and deployment see the same pixels), and the
//! episode's material and task.

use std::path::{Path, PathBuf};

use dlo_config::{Material, Task};
use dlo_datasets::lerobot::read::{
    CameraFrames, EpisodeData, read_episode, read_episodes, read_info,
};
use ml_worker::image::RgbImage;
use rayon::prelude::*;

use crate::error::{Result, TrainError};

/// One episode, ready for training.
#[derive(Debug, Clone)]
pub struct Episode {
    /// Its index in the dataset.
    pub index: usize,
    /// Its material.
    pub material: Material,
    /// Its task.
    pub task: Task,
    /// Whether the world judged it a success (None: not judged).
    pub success: Option<bool>,
    /// `observation.state` per frame (six joints, rad, and the gripper 0–1).
    pub state: Vec<[f32; 7]>,
    /// `action` per frame.
    pub action: Vec<[f32; 7]>,
    /// Per camera (in the dataset's order), each frame resized to the training input size.
    pub images: Vec<Vec<RgbImage>>,
}

impl Episode {
    /// Frames.
    pub fn len(&self) -> usize {
        self.state.len()
    }

    /// Whether it has no frames.
    pub fn is_empty(&self) -> bool {
        self.state.is_empty()
    }
}

/// Which episodes of a dataset to load.
#[derive(Debug, Clone, Default)]
pub struct Selection {
    /// Only this material.
    pub material: Option<Material>,
    /// Only this task.
    pub task: Option<Task>,
    /// Keep episodes marked failed (a policy learns from successes; the estimator's label is
    /// the material either way).
    pub include_failed: bool,
}

/// A dataset's episodes in memory.
#[derive(Debug, Clone)]
pub struct Dataset {
    /// Its directory.
    pub root: PathBuf,
    /// Recording rate, frames/s.
    pub fps: f64,
    /// Camera names (`observation.images.<name>`), in order.
    pub cameras: Vec<String>,
    /// The size frames were resized to, (width, height).
    pub image_size: (usize, usize),
    /// The episodes.
    pub episodes: Vec<Episode>,
    /// The dataset's `meta/info.json` and `meta/stats.json` identity (codebase version,
    /// episodes, frames) for the checkpoint's record.
    pub identity: serde_json::Value,
}

fn parse_material(root: &Path, index: i64, name: Option<&str>) -> Result<Material> {
    let name = name.ok_or_else(|| TrainError::Dataset {
        path: root.to_path_buf(),
        what: format!("episode {index} has no material column; collect it with `dlo-servo collect`, which records it"),
    })?;
    name.parse::<Material>().map_err(|e| TrainError::Dataset {
        path: root.to_path_buf(),
        what: format!("episode {index}: {e}"),
    })
}

fn parse_task(root: &Path, index: i64, name: Option<&str>) -> Result<Task> {
    let name = name.ok_or_else(|| TrainError::Dataset {
        path: root.to_path_buf(),
        what: format!("episode {index} has no groove_task column; collect it with `dlo-servo collect`, which records it"),
    })?;
    name.parse::<Task>().map_err(|e| TrainError::Dataset {
        path: root.to_path_buf(),
        what: format!("episode {index}: {e}"),
    })
}

fn decode_png(root: &Path, what: &str, bytes: &[u8]) -> Result<RgbImage> {
    let bad = |e: String| TrainError::Dataset {
        path: root.to_path_buf(),
        what: format!("{what}: not a readable PNG ({e}); run `dlo-servo dataset check`"),
    };
    let mut decoder = png::Decoder::new(std::io::Cursor::new(bytes));
    decoder.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
    let mut reader = decoder.read_info().map_err(|e| bad(e.to_string()))?;
    let mut buf = vec![0; reader.output_buffer_size().unwrap_or(0)];
    let info = reader
        .next_frame(&mut buf)
        .map_err(|e| bad(e.to_string()))?;
    buf.truncate(info.buffer_size());
    let rgb = match info.color_type {
        png::ColorType::Rgb => buf,
        png::ColorType::Rgba => buf
            .chunks_exact(4)
            .flat_map(|p| [p[0], p[1], p[2]])
            .collect(),
        png::ColorType::Grayscale => buf.iter().flat_map(|&g| [g, g, g]).collect(),
        other => return Err(bad(format!("colour type {other:?}"))),
    };
    RgbImage::new(info.width as usize, info.height as usize, rgb).map_err(|e| bad(e.to_string()))
}

fn to_row(root: &Path, what: &str, v: &[f32]) -> Result<[f32; 7]> {
    v.try_into().map_err(|_| TrainError::Dataset {
        path: root.to_path_buf(),
        what: format!(
            "{what} has {} values; training expects 7 (six joints and the gripper)",
            v.len()
        ),
    })
}

fn convert(root: &Path, data: EpisodeData, image_size: (usize, usize)) -> Result<Episode> {
    let r = &data.row;
    let material = parse_material(root, r.index, r.material.as_deref())?;
    let task = parse_task(root, r.index, r.groove_task.as_deref())?;
    let state = data
        .state
        .iter()
        .map(|v| to_row(root, "observation.state", v))
        .collect::<Result<Vec<_>>>()?;
    let action = data
        .action
        .iter()
        .map(|v| to_row(root, "action", v))
        .collect::<Result<Vec<_>>>()?;
    let mut images = Vec::with_capacity(data.images.len());
    for (camera, frames) in &data.images {
        let what = format!("episode {} {camera}", r.index);
        let to_size = |img: RgbImage| {
            if (img.width, img.height) == image_size {
                img
            } else {
                img.resize_linear(image_size.0, image_size.1)
            }
        };
        let decoded = match frames {
            CameraFrames::Png(pngs) => pngs
                .iter()
                .map(|png| Ok(to_size(decode_png(root, &what, png)?)))
                .collect::<Result<Vec<_>>>()?,
            // Video storage: the reader has decoded the frames already.
            CameraFrames::Rgb {
                width,
                height,
                frames,
            } => frames
                .iter()
                .map(|rgb| {
                    RgbImage::new(*width, *height, rgb.clone())
                        .map(to_size)
                        .map_err(|e| TrainError::Dataset {
                            path: root.to_path_buf(),
                            what: format!("{what}: {e}"),
                        })
                })
                .collect::<Result<Vec<_>>>()?,
        };
        images.push(decoded);
    }
    for v in state.iter().chain(&action) {
        if v.iter().any(|x| !x.is_finite()) {
            return Err(TrainError::Dataset {
                path: root.to_path_buf(),
                what: format!(
                    "episode {} holds a non-finite state or action; run `dlo-servo dataset check`",
                    r.index
                ),
            });
        }
    }
    Ok(Episode {
        index: r.index as usize,
        material,
        task,
        success: r.success,
        state,
        action,
        images,
    })
}

impl Dataset {
    /// Loads the episodes of `root` that `selection` admits, frames resized to `image_size`
    /// (width, height); episodes decode in parallel.
    pub fn load(root: &Path, selection: &Selection, image_size: (usize, usize)) -> Result<Self> {
        let info = read_info(root)?;
        let fps = info["fps"].as_f64().ok_or_else(|| TrainError::Dataset {
            path: root.to_path_buf(),
            what: "meta/info.json has no fps".into(),
        })?;
        let cameras: Vec<String> = info["features"]
            .as_object()
            .map(|f| {
                f.iter()
                    .filter(|(_, v)| v["dtype"] == "image" || v["dtype"] == "video")
                    .filter_map(|(k, _)| k.strip_prefix("observation.images.").map(String::from))
                    .collect()
            })
            .unwrap_or_default();
        if cameras.is_empty() {
            return Err(TrainError::Dataset {
                path: root.to_path_buf(),
                what: "no image feature (observation.images.*): the networks need camera frames"
                    .into(),
            });
        }
        let rows = read_episodes(root)?;
        let wanted: Vec<usize> = rows
            .iter()
            .filter(|r| {
                let m = r
                    .material
                    .as_deref()
                    .and_then(|m| m.parse::<Material>().ok());
                let t = r
                    .groove_task
                    .as_deref()
                    .and_then(|t| t.parse::<Task>().ok());
                selection.material.is_none_or(|want| m == Some(want))
                    && selection.task.is_none_or(|want| t == Some(want))
                    && (selection.include_failed || r.success != Some(false))
            })
            .map(|r| r.index as usize)
            .collect();
        if wanted.is_empty() {
            return Err(TrainError::Dataset {
                path: root.to_path_buf(),
                what: format!(
                    "no episode matches (material {:?}, task {:?}, failed episodes {}); `dlo-servo dataset info` lists what it holds",
                    selection.material.map(|m| m.name()),
                    selection.task.map(|t| t.name()),
                    if selection.include_failed {
                        "included"
                    } else {
                        "excluded"
                    }
                ),
            });
        }
        let mut episodes = wanted
            .par_iter()
            .map(|&i| convert(root, read_episode(root, i)?, image_size))
            .collect::<Result<Vec<_>>>()?;
        episodes.sort_by_key(|e| e.index);
        let identity = serde_json::json!({
            "root": root.display().to_string(),
            "codebase_version": info["codebase_version"],
            "total_episodes": info["total_episodes"],
            "total_frames": info["total_frames"],
            "episodes_used": episodes.iter().map(|e| e.index).collect::<Vec<_>>(),
        });
        Ok(Self {
            root: root.to_path_buf(),
            fps,
            cameras,
            image_size,
            episodes,
            identity,
        })
    }

    /// Frames over every episode.
    pub fn frames(&self) -> usize {
        self.episodes.iter().map(Episode::len).sum()
    }
}
