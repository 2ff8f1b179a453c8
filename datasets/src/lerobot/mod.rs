//! LeRobot v3.0 datasets: the layout `LeRobotDataset(repo_id, root=DIR)` loads offline.
//!
//! ```text
//! meta/info.json                                  schema, counts, fps, path templates
//! meta/stats.json                                 min/max/mean/std/count/q01…q99 per feature
//! meta/tasks.parquet                              task strings (pandas index) → task_index
//! meta/episodes/chunk-000/file-000.parquet        one row per episode: frame range, files, labels
//! data/chunk-000/file-000.parquet                 one row per frame
//! videos/observation.images.front/chunk-000/file-000.mp4   (video storage) one per camera
//! ```
//!
//! This writer puts one episode in each data file and each episode-metadata file (file index =
//! episode index modulo 1000, chunk index = episode index / 1000): an episode is then one
//! rename away from complete, and LeRobot's reader follows the metadata, not a packing. Images
//! are PNG inside the data files (`dtype: "image"`, Hugging Face's `{bytes, path}` struct), so
//! they come back bit for bit, or ([`ImageStorage::Video`]) H.264 files, one per camera and
//! episode, each episode's frames from time 0 at exactly `k / fps` (see [`crate::video`]).

pub mod check;
pub mod read;
pub mod schema;
pub mod write;

use std::path::{Path, PathBuf};

pub use check::{CheckReport, check};
pub use read::{
    CameraFrames, DatasetSummary, EpisodeData, EpisodeRow, VideoRef, read_episode, read_episodes,
    read_info, summarise,
};
pub use schema::{ImageStorage, LerobotSpec};
pub use write::{CommittedEpisode, LerobotEpisode, LerobotWriter};

/// The version string LeRobot requires (an older major version is refused by its loader).
pub const CODEBASE_VERSION: &str = "v3.0";
/// Files per chunk directory (LeRobot's default).
pub const CHUNKS_SIZE: usize = 1000;
/// `meta/info.json`.
pub const INFO_PATH: &str = "meta/info.json";
/// `meta/stats.json`.
pub const STATS_PATH: &str = "meta/stats.json";
/// `meta/tasks.parquet`.
pub const TASKS_PATH: &str = "meta/tasks.parquet";
/// The data files' path template, as `info.json` states it.
pub const DATA_PATH: &str = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
/// The episode-metadata files' path template.
pub const EPISODES_PATH: &str =
    "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";

/// The video files' path template (video storage).
pub const VIDEO_PATH: &str = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4";

/// The video of feature `key` at chunk `chunk`, file `file` under `root`.
pub fn video_file(root: &Path, key: &str, chunk: usize, file: usize) -> PathBuf {
    root.join(format!("videos/{key}/chunk-{chunk:03}/file-{file:03}.mp4"))
}

/// Chunk and file index of episode `episode` (one episode per file).
pub fn file_of(episode: usize) -> (usize, usize) {
    (episode / CHUNKS_SIZE, episode % CHUNKS_SIZE)
}

/// The data file at chunk `chunk`, file `file` under `root`.
pub fn data_file(root: &Path, chunk: usize, file: usize) -> PathBuf {
    root.join(format!("data/chunk-{chunk:03}/file-{file:03}.parquet"))
}

/// The episode-metadata file at chunk `chunk`, file `file` under `root`.
pub fn episodes_file(root: &Path, chunk: usize, file: usize) -> PathBuf {
    root.join(format!(
        "meta/episodes/chunk-{chunk:03}/file-{file:03}.parquet"
    ))
}

/// The column of camera `name`'s images.
pub fn image_key(name: &str) -> String {
    format!("observation.images.{name}")
}
