//! What a dataset holds (`info.json`'s `features`) and the counts beside it.

use dlo_config::{Material, Task};
use serde_json::{Value, json};

use super::{CHUNKS_SIZE, CODEBASE_VERSION, DATA_PATH, VIDEO_PATH, image_key};
use crate::frame::{STATE_NAMES, WRENCH_NAMES};

/// The measured state's column.
pub const STATE_KEY: &str = "observation.state";
/// The commanded action's column.
pub const ACTION_KEY: &str = "action";
/// The tool's force/torque sensor's column ([`WRENCH_NAMES`]: N, N·m, base frame). Named after
/// RoboManipBaselines' `measured_eef_wrench` (LeRobot has no convention for it), and not under
/// `observation.`: LeRobot's policies take every `observation.*` vector as a state input, and
/// none of the method's networks reads a force.
pub const WRENCH_KEY: &str = "eef_wrench";
/// The material's column: a one-hot over [`Material::ALL`] (the oracle's conditioning and the
/// estimator's label). Not under `observation.`, so that no policy takes it as an input unasked.
pub const MATERIAL_KEY: &str = "material";
/// The task's column: a one-hot over [`Task::ALL`].
pub const TASK_KEY: &str = "groove_task";
/// The columns LeRobot adds to every dataset, with their types.
pub const DEFAULT_COLUMNS: [(&str, &str); 5] = [
    ("timestamp", "float32"),
    ("frame_index", "int64"),
    ("episode_index", "int64"),
    ("index", "int64"),
    ("task_index", "int64"),
];

/// Where a dataset's camera frames are kept.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ImageStorage {
    /// PNG inside the data files (`dtype: "image"`): bit for bit.
    #[default]
    Png,
    /// One H.264 file per camera and episode under `videos/` (`dtype: "video"`, LeRobot's
    /// default storage): a fraction of the size, within the codec's error.
    Video,
}

/// How a dataset's frames are taken.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LerobotSpec {
    /// Frames per second (an integer, as LeRobot requires); timestamps are `frame_index / fps`.
    pub fps: u32,
    /// Camera names, in the order of a frame's images.
    pub cameras: Vec<String>,
    /// Image width, pixels.
    pub width: usize,
    /// Image height, pixels.
    pub height: usize,
    /// `robot_type`.
    pub robot_type: String,
    /// Where the camera frames are kept.
    pub images: ImageStorage,
}

impl LerobotSpec {
    /// The `features` block of `info.json`.
    pub fn features(&self) -> Value {
        let mut f = serde_json::Map::new();
        let vector =
            |names: Vec<&str>| json!({"dtype": "float32", "shape": [names.len()], "names": names});
        f.insert(STATE_KEY.into(), vector(STATE_NAMES.to_vec()));
        f.insert(ACTION_KEY.into(), vector(STATE_NAMES.to_vec()));
        f.insert(WRENCH_KEY.into(), vector(WRENCH_NAMES.to_vec()));
        for cam in &self.cameras {
            let mut image = json!({
                "dtype": "image",
                "shape": [self.height, self.width, 3],
                "names": ["height", "width", "channels"],
            });
            if self.images == ImageStorage::Video {
                // The stream's parameters, as LeRobot's writer records them (informational for
                // its RGB reader).
                image["dtype"] = json!("video");
                image["info"] = json!({
                    "video.height": self.height,
                    "video.width": self.width,
                    "video.codec": "h264",
                    "video.pix_fmt": "yuv420p",
                    "video.is_depth_map": false,
                    "video.fps": self.fps,
                    "video.channels": 3,
                    "has_audio": false,
                });
            }
            f.insert(image_key(cam), image);
        }
        f.insert(MATERIAL_KEY.into(), vector(Material::NAMES.to_vec()));
        f.insert(
            TASK_KEY.into(),
            vector(Task::ALL.iter().map(|t| t.name()).collect()),
        );
        for (key, dtype) in DEFAULT_COLUMNS {
            f.insert(
                key.into(),
                json!({"dtype": dtype, "shape": [1], "names": null}),
            );
        }
        Value::Object(f)
    }

    /// `info.json` for `episodes` episodes of `frames` frames in all, with `tasks` tasks.
    pub fn info(&self, episodes: usize, frames: usize, tasks: usize) -> Value {
        json!({
            "codebase_version": CODEBASE_VERSION,
            "robot_type": self.robot_type,
            "fps": self.fps,
            "total_episodes": episodes,
            "total_frames": frames,
            "total_tasks": tasks,
            "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200,
            "splits": {"train": format!("0:{episodes}")},
            "data_path": DATA_PATH,
            "video_path": match self.images {
                ImageStorage::Png => Value::Null,
                ImageStorage::Video => json!(VIDEO_PATH),
            },
            "features": self.features(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_features_are_lerobots_schema() {
        let spec = LerobotSpec {
            fps: 50,
            cameras: vec!["front".into(), "hand".into()],
            width: 320,
            height: 240,
            robot_type: "ur5e".into(),
            images: ImageStorage::Png,
        };
        let info = spec.info(3, 120, 2);
        assert_eq!(info["video_path"], Value::Null);
        assert_eq!(info["codebase_version"], "v3.0");
        assert_eq!(info["splits"]["train"], "0:3");
        let f = &info["features"];
        assert_eq!(f["observation.images.hand"]["shape"], json!([240, 320, 3]));
        assert_eq!(f["observation.images.hand"]["names"][2], "channels");
        assert_eq!(f["observation.state"]["names"][6], "gripper");
        assert_eq!(f["material"]["shape"], json!([4]));
        assert_eq!(f["index"]["dtype"], "int64");
        let video = LerobotSpec {
            images: ImageStorage::Video,
            ..spec.clone()
        }
        .info(3, 120, 2);
        assert_eq!(video["video_path"], VIDEO_PATH);
        let hand = &video["features"]["observation.images.hand"];
        assert_eq!(hand["dtype"], "video");
        assert_eq!(hand["shape"], json!([240, 320, 3]));
        assert_eq!(hand["info"]["video.fps"], 50);
        // LeRobot refuses a feature name with a slash.
        for (k, v) in f.as_object().unwrap() {
            assert!(!k.contains('/'), "{k}");
            if let Some(names) = v["names"].as_array() {
                assert!(names.iter().all(|n| !n.as_str().unwrap().contains('/')));
            }
        }
    }
}
