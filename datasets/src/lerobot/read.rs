//! Reading a LeRobot v3.0 dataset's metadata and frames back.

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};

use arrow_array::cast::AsArray;
use arrow_array::types::Int64Type;
use arrow_array::{Array, RecordBatch};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use serde_json::Value;

use super::INFO_PATH;
use crate::error::{DatasetError, Result};

/// `meta/info.json`, parsed.
pub fn read_info(root: &Path) -> Result<Value> {
    let path = root.join(INFO_PATH);
    let text = fs::read_to_string(&path).map_err(|e| DatasetError::io(&path, e))?;
    serde_json::from_str(&text).map_err(|e| DatasetError::invalid(&path, format!("not JSON: {e}")))
}

/// Every record batch of a parquet file.
pub fn read_parquet(path: &Path) -> Result<Vec<RecordBatch>> {
    let file = fs::File::open(path).map_err(|e| DatasetError::io(path, e))?;
    let reader = ParquetRecordBatchReaderBuilder::try_new(file)
        .and_then(|b| b.build())
        .map_err(|e| DatasetError::parquet(path, e))?;
    reader
        .collect::<std::result::Result<Vec<_>, _>>()
        .map_err(|e| DatasetError::parquet(path, e))
}

/// The key-value metadata of a parquet file's Arrow schema (pandas keeps its index there).
pub fn parquet_schema_metadata(path: &Path) -> Result<std::collections::HashMap<String, String>> {
    let file = fs::File::open(path).map_err(|e| DatasetError::io(path, e))?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file)
        .map_err(|e| DatasetError::parquet(path, e))?;
    Ok(builder.schema().metadata().clone())
}

/// The parquet files two levels under `dir` (`chunk-*/file-*.parquet`), sorted: the files
/// LeRobot's reader loads.
pub fn parquet_files(dir: &Path) -> Result<Vec<PathBuf>> {
    files_two_levels(dir, "parquet")
}

/// The files with extension `ext` two levels under `dir` (`chunk-*/file-*.EXT`), sorted; none
/// when `dir` does not exist.
pub fn files_two_levels(dir: &Path, ext: &str) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    let chunks = match fs::read_dir(dir) {
        Ok(c) => c,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(out),
        Err(e) => return Err(DatasetError::io(dir, e)),
    };
    for chunk in chunks {
        let chunk = chunk.map_err(|e| DatasetError::io(dir, e))?.path();
        if !chunk.is_dir() {
            continue;
        }
        for f in fs::read_dir(&chunk).map_err(|e| DatasetError::io(&chunk, e))? {
            let f = f.map_err(|e| DatasetError::io(&chunk, e))?.path();
            if f.extension().is_some_and(|x| x == ext) {
                out.push(f);
            }
        }
    }
    out.sort();
    Ok(out)
}

/// One row of `meta/episodes`.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeRow {
    /// `episode_index`.
    pub index: i64,
    /// `tasks`.
    pub tasks: Vec<String>,
    /// `length`, frames.
    pub length: i64,
    /// `dataset_from_index`.
    pub from: i64,
    /// `dataset_to_index` (exclusive).
    pub to: i64,
    /// `data/chunk_index`.
    pub data_chunk: i64,
    /// `data/file_index`.
    pub data_file: i64,
    /// `material` (this project's label; None in other datasets).
    pub material: Option<String>,
    /// `groove_task`.
    pub groove_task: Option<String>,
    /// `seed`.
    pub seed: Option<i64>,
    /// `source`.
    pub source: Option<String>,
    /// `success` (None: not judged, or not recorded).
    pub success: Option<bool>,
    /// `sim_vary`, `sim_self_contact`, `sim_plastic_set` (None: a real robot's episode, or a
    /// dataset written before they were recorded).
    pub sim: Option<crate::SimWorld>,
    /// Where each video feature's frames of the episode are (video storage; empty with PNG).
    pub videos: Vec<VideoRef>,
    /// The file the row came from.
    pub file: PathBuf,
}

/// Where one video feature's frames of an episode are: `videos/<key>/…` of its row.
#[derive(Debug, Clone, PartialEq)]
pub struct VideoRef {
    /// The feature (`observation.images.<camera>`).
    pub key: String,
    /// `videos/<key>/chunk_index`.
    pub chunk: i64,
    /// `videos/<key>/file_index`.
    pub file: i64,
    /// `videos/<key>/from_timestamp`: the episode's first frame's time in the file, s.
    pub from_timestamp: f64,
    /// `videos/<key>/to_timestamp`: the end of its last frame, s.
    pub to_timestamp: f64,
}

impl VideoRef {
    /// The video file under `root`.
    pub fn path(&self, root: &Path) -> PathBuf {
        super::video_file(root, &self.key, self.chunk as usize, self.file as usize)
    }
}

/// A nullable column's values; all None where the batch has no such column of type `T`
/// (a dataset written without it).
fn optional_primitive<T: arrow_array::ArrowPrimitiveType>(
    batch: &RecordBatch,
    name: &str,
) -> Vec<Option<T::Native>> {
    batch
        .column_by_name(name)
        .and_then(|c| c.as_primitive_opt::<T>())
        .map_or_else(|| vec![None; batch.num_rows()], |a| a.iter().collect())
}

/// Every row of `meta/episodes`, in file order.
pub fn read_episodes(root: &Path) -> Result<Vec<EpisodeRow>> {
    let mut rows = Vec::new();
    for file in parquet_files(&root.join("meta/episodes"))? {
        for batch in read_parquet(&file)? {
            let int = |name: &str| -> Result<Vec<i64>> {
                let col = batch
                    .column_by_name(name)
                    .ok_or_else(|| DatasetError::invalid(&file, format!("no column {name:?}")))?;
                let a = col.as_primitive_opt::<Int64Type>().ok_or_else(|| {
                    DatasetError::invalid(&file, format!("column {name:?} is not int64"))
                })?;
                Ok(a.values().to_vec())
            };
            let text = |name: &str| -> Vec<Option<String>> {
                match batch
                    .column_by_name(name)
                    .and_then(|c| c.as_string_opt::<i32>())
                {
                    Some(a) => (0..a.len())
                        .map(|i| a.is_valid(i).then(|| a.value(i).to_string()))
                        .collect(),
                    None => vec![None; batch.num_rows()],
                }
            };
            let index = int("episode_index")?;
            let length = int("length")?;
            let from = int("dataset_from_index")?;
            let to = int("dataset_to_index")?;
            let chunk = int("data/chunk_index")?;
            let data = int("data/file_index")?;
            let material = text("material");
            let groove = text("groove_task");
            let source = text("source");
            let seed = optional_primitive::<Int64Type>(&batch, "seed");
            let flag = |name: &str| -> Vec<Option<bool>> {
                batch
                    .column_by_name(name)
                    .and_then(|c| c.as_boolean_opt())
                    .map_or_else(|| vec![None; batch.num_rows()], |a| a.iter().collect())
            };
            let success = flag("success");
            let (self_contact, plastic_set) = (flag("sim_self_contact"), flag("sim_plastic_set"));
            let vary = optional_primitive::<arrow_array::types::Float64Type>(&batch, "sim_vary");
            // Every video feature the rows name, by its `videos/<key>/chunk_index` column.
            let float = |name: &str| -> Result<Vec<f64>> {
                let a = batch
                    .column_by_name(name)
                    .and_then(|c| c.as_primitive_opt::<arrow_array::types::Float64Type>())
                    .ok_or_else(|| {
                        DatasetError::invalid(&file, format!("no float64 column {name:?}"))
                    })?;
                Ok(a.values().to_vec())
            };
            let mut videos: Vec<Vec<VideoRef>> = vec![Vec::new(); batch.num_rows()];
            for field in batch.schema().fields() {
                let Some(key) = field
                    .name()
                    .strip_prefix("videos/")
                    .and_then(|k| k.strip_suffix("/chunk_index"))
                else {
                    continue;
                };
                let col = |what: &str| format!("videos/{key}/{what}");
                let (c, f) = (int(&col("chunk_index"))?, int(&col("file_index"))?);
                let (t0, t1) = (float(&col("from_timestamp"))?, float(&col("to_timestamp"))?);
                for (r, v) in videos.iter_mut().enumerate() {
                    v.push(VideoRef {
                        key: key.to_string(),
                        chunk: c[r],
                        file: f[r],
                        from_timestamp: t0[r],
                        to_timestamp: t1[r],
                    });
                }
            }
            let tasks: Vec<Vec<String>> = match batch
                .column_by_name("tasks")
                .and_then(|c| c.as_list_opt::<i32>())
            {
                Some(l) => (0..l.len())
                    .map(|i| {
                        let v = l.value(i);
                        v.as_string_opt::<i32>()
                            .map(|s| (0..s.len()).map(|k| s.value(k).to_string()).collect())
                            .unwrap_or_default()
                    })
                    .collect(),
                None => {
                    return Err(DatasetError::invalid(
                        &file,
                        "no column \"tasks\" (list of strings)",
                    ));
                }
            };
            for r in 0..batch.num_rows() {
                rows.push(EpisodeRow {
                    index: index[r],
                    tasks: tasks[r].clone(),
                    length: length[r],
                    from: from[r],
                    to: to[r],
                    data_chunk: chunk[r],
                    data_file: data[r],
                    material: material[r].clone(),
                    groove_task: groove[r].clone(),
                    seed: seed[r],
                    source: source[r].clone(),
                    success: success[r],
                    sim: match (vary[r], self_contact[r], plastic_set[r]) {
                        (Some(vary), Some(self_contact), Some(plastic_set)) => {
                            Some(crate::SimWorld {
                                vary,
                                physics: dlo_config::WorldConfig {
                                    self_contact,
                                    plastic_set,
                                },
                            })
                        }
                        _ => None,
                    },
                    videos: std::mem::take(&mut videos[r]),
                    file: file.clone(),
                });
            }
        }
    }
    Ok(rows)
}

/// What a dataset holds, for `dataset info`.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetSummary {
    /// Frames per second.
    pub fps: f64,
    /// Episodes.
    pub episodes: usize,
    /// Frames.
    pub frames: usize,
    /// Task strings.
    pub tasks: usize,
    /// Per (task, material): episodes, of them judged, of them successful.
    pub cells: BTreeMap<(String, String), CellCount>,
    /// Bytes of every file in the dataset.
    pub bytes: u64,
    /// Episodes by how their world was set ([`crate::SimWorld::describe`], or "a real robot,
    /// or not recorded").
    pub worlds: BTreeMap<String, usize>,
    /// Episodes with depth images (RMB's layouts; a LeRobot dataset has none).
    pub depth_episodes: usize,
}

/// What [`DatasetSummary::worlds`] counts an episode under.
pub fn world_of(sim: Option<&crate::SimWorld>) -> String {
    sim.map_or_else(|| NO_SIM_WORLD.to_string(), |w| w.describe())
}

/// [`world_of`] an episode without simulated-world settings.
pub const NO_SIM_WORLD: &str = "a real robot, or not recorded";

/// Episode counts of one cell.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CellCount {
    /// Episodes.
    pub episodes: usize,
    /// Episodes the success test judged.
    pub judged: usize,
    /// Episodes that succeeded.
    pub succeeded: usize,
    /// Frames.
    pub frames: usize,
}

/// Counts episodes, frames and successes per cell, from the metadata.
pub fn summarise(root: &Path) -> Result<DatasetSummary> {
    let info = read_info(root)?;
    let rows = read_episodes(root)?;
    let mut cells: BTreeMap<(String, String), CellCount> = BTreeMap::new();
    let mut worlds: BTreeMap<String, usize> = BTreeMap::new();
    for r in &rows {
        *worlds.entry(world_of(r.sim.as_ref())).or_default() += 1;
        let key = (
            r.groove_task.clone().unwrap_or_else(|| "?".into()),
            r.material.clone().unwrap_or_else(|| "?".into()),
        );
        let c = cells.entry(key).or_default();
        c.episodes += 1;
        c.frames += r.length.max(0) as usize;
        if let Some(s) = r.success {
            c.judged += 1;
            c.succeeded += s as usize;
        }
    }
    Ok(DatasetSummary {
        fps: info["fps"].as_f64().unwrap_or(0.0),
        episodes: rows.len(),
        frames: rows.iter().map(|r| r.length.max(0) as usize).sum(),
        tasks: info["total_tasks"].as_u64().unwrap_or(0) as usize,
        cells,
        bytes: size_on_disk(root),
        worlds,
        depth_episodes: 0,
    })
}

/// Bytes of the file at `path`, or of every file under the directory at `path`.
pub(crate) fn size_on_disk(path: &Path) -> u64 {
    match fs::read_dir(path) {
        Ok(entries) => entries.flatten().map(|e| size_on_disk(&e.path())).sum(),
        Err(_) => fs::metadata(path).map_or(0, |m| m.len()),
    }
}

/// One episode's frames as stored.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeData {
    /// Its metadata row.
    pub row: EpisodeRow,
    /// `timestamp` of each frame, s.
    pub timestamps: Vec<f32>,
    /// `observation.state` of each frame.
    pub state: Vec<Vec<f32>>,
    /// `action` of each frame.
    pub action: Vec<Vec<f32>>,
    /// `eef_wrench` of each frame (None: a dataset written before it was recorded).
    pub wrench: Option<Vec<Vec<f32>>>,
    /// Per camera (its feature's name, its frames), in `info.json`'s order.
    pub images: Vec<(String, CameraFrames)>,
    /// Per camera that recorded depth (its name, its depth maps): RMB's layouts; a LeRobot
    /// dataset has none.
    pub depth: Vec<(String, DepthFrames)>,
}

/// One camera's depth maps of an episode.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthFrames {
    /// Width, pixels.
    pub width: usize,
    /// Height, pixels.
    pub height: usize,
    /// The camera's vertical field of view, degrees, if the episode has it.
    pub fovy_degrees: Option<f64>,
    /// Each frame's `height · width` z-depths, m (0: no return).
    pub frames: Vec<Vec<f32>>,
}

/// One camera's frames of an episode, as the dataset keeps them.
#[derive(Debug, Clone, PartialEq)]
pub enum CameraFrames {
    /// The PNG file of each frame (image storage), as stored.
    Png(Vec<Vec<u8>>),
    /// Each frame decoded from the video (video storage): `height · width · 3` bytes of RGB.
    Rgb {
        /// Width, pixels.
        width: usize,
        /// Height, pixels.
        height: usize,
        /// The frames.
        frames: Vec<Vec<u8>>,
    },
}

impl CameraFrames {
    /// Frames held.
    pub fn len(&self) -> usize {
        match self {
            CameraFrames::Png(p) => p.len(),
            CameraFrames::Rgb { frames, .. } => frames.len(),
        }
    }

    /// No frame.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Frame `k` as a PNG file: as stored, or encoded from the decoded video frame.
    pub fn png(&self, k: usize) -> Result<Vec<u8>> {
        match self {
            CameraFrames::Png(p) => Ok(p[k].clone()),
            CameraFrames::Rgb {
                width,
                height,
                frames,
            } => super::write::encode_png(&frames[k], *width, *height)
                .map_err(|e| DatasetError::Frame { frame: k, what: e }),
        }
    }
}

/// Reads episode `index` (its metadata row, then its rows of its data file).
pub fn read_episode(root: &Path, index: usize) -> Result<EpisodeData> {
    let info = read_info(root)?;
    let rows = read_episodes(root)?;
    let row = rows
        .into_iter()
        .find(|r| r.index == index as i64)
        .ok_or_else(|| {
            DatasetError::invalid(
                root,
                format!("no episode {index} (`dataset info` lists the episodes)"),
            )
        })?;
    let features: Vec<(String, bool)> = info["features"]
        .as_object()
        .map(|f| {
            f.iter()
                .filter(|(_, v)| v["dtype"] == "image" || v["dtype"] == "video")
                .map(|(k, v)| (k.clone(), v["dtype"] == "video"))
                .collect()
        })
        .unwrap_or_default();
    let cameras: Vec<String> = features
        .iter()
        .filter(|(_, video)| !video)
        .map(|(k, _)| k.clone())
        .collect();
    let file = super::data_file(root, row.data_chunk as usize, row.data_file as usize);
    let mut out = EpisodeData {
        row,
        timestamps: Vec::new(),
        state: Vec::new(),
        action: Vec::new(),
        wrench: None,
        images: Vec::new(),
        depth: Vec::new(),
    };
    let mut pngs_of: Vec<Vec<Vec<u8>>> = vec![Vec::new(); cameras.len()];
    for batch in read_parquet(&file)? {
        let bad = |what: &str| DatasetError::invalid(&file, what.to_string());
        let episode = batch
            .column_by_name("episode_index")
            .and_then(|c| c.as_primitive_opt::<Int64Type>())
            .ok_or_else(|| bad("no int64 episode_index"))?;
        let ts = batch
            .column_by_name("timestamp")
            .and_then(|c| c.as_primitive_opt::<arrow_array::types::Float32Type>())
            .ok_or_else(|| bad("no float32 timestamp"))?;
        let vectors = |name: &str| -> Result<Vec<Vec<f32>>> {
            let l = batch
                .column_by_name(name)
                .and_then(|c| c.as_fixed_size_list_opt())
                .ok_or_else(|| bad(&format!("no fixed-size list {name}")))?;
            let v = l
                .values()
                .as_primitive_opt::<arrow_array::types::Float32Type>()
                .ok_or_else(|| bad(&format!("{name} is not float32")))?;
            let w = l.value_length() as usize;
            Ok(v.values().chunks(w).map(<[f32]>::to_vec).collect())
        };
        let state = vectors(super::schema::STATE_KEY)?;
        let action = vectors(super::schema::ACTION_KEY)?;
        let wrench = match batch.column_by_name(super::schema::WRENCH_KEY) {
            Some(_) => Some(vectors(super::schema::WRENCH_KEY)?),
            None => None,
        };
        let mut pngs = Vec::new();
        for cam in &cameras {
            let st = batch
                .column_by_name(cam)
                .and_then(|c| c.as_struct_opt())
                .and_then(|s| s.column_by_name("bytes"))
                .and_then(|b| b.as_binary_opt::<i32>().cloned())
                .ok_or_else(|| bad(&format!("no image struct {cam}")))?;
            pngs.push(st);
        }
        for r in 0..batch.num_rows() {
            if episode.value(r) != index as i64 {
                continue;
            }
            out.timestamps.push(ts.value(r));
            out.state.push(state[r].clone());
            out.action.push(action[r].clone());
            if let Some(w) = &wrench {
                out.wrench.get_or_insert_with(Vec::new).push(w[r].clone());
            }
            for (c, b) in pngs.iter().enumerate() {
                pngs_of[c].push(b.value(r).to_vec());
            }
        }
    }
    let mut pngs_of = pngs_of.into_iter();
    let fps = info["fps"].as_f64().unwrap_or(0.0);
    for (key, video) in features {
        let frames = if video {
            video_frames(root, &out.row, &key, &out.timestamps, fps)?
        } else {
            CameraFrames::Png(pngs_of.next().expect("one per image feature"))
        };
        out.images.push((key, frames));
    }
    Ok(out)
}

/// LeRobot's tolerance between a frame's timestamp and its video frame's, s.
pub const VIDEO_TOLERANCE_S: f64 = 1e-4;

/// The frames of feature `key` at the episode's `timestamps`, decoded from its video as
/// LeRobot's reader finds them: the frame presented at `from_timestamp + timestamp`, within
/// [`VIDEO_TOLERANCE_S`].
fn video_frames(
    root: &Path,
    row: &EpisodeRow,
    key: &str,
    timestamps: &[f32],
    fps: f64,
) -> Result<CameraFrames> {
    let v = row.videos.iter().find(|v| v.key == key).ok_or_else(|| {
        DatasetError::invalid(
            &row.file,
            format!(
                "episode {}: no videos/{key}/… columns for the video feature {key}",
                row.index
            ),
        )
    })?;
    let path = v.path(root);
    let (info, decoded) = crate::video::read_rgb(&path)?;
    let mut frames = Vec::with_capacity(timestamps.len());
    for (k, &ts) in timestamps.iter().enumerate() {
        let want = v.from_timestamp + ts as f64;
        let j = (want * fps).round() as usize;
        let at = info.timestamps.get(j).copied();
        match (at, decoded.get(j)) {
            (Some(t), Some(f)) if (t - want).abs() <= VIDEO_TOLERANCE_S => frames.push(f.clone()),
            _ => {
                return Err(DatasetError::invalid(
                    &path,
                    format!(
                        "episode {} frame {k}: no video frame at {want:.4} s (frame {j}{}; {} \
                         frames in the file)",
                        row.index,
                        at.map_or(String::new(), |t| format!(" is at {t:.4} s")),
                        decoded.len()
                    ),
                ));
            }
        }
    }
    Ok(CameraFrames::Rgb {
        width: info.width,
        height: info.height,
        frames,
    })
}
