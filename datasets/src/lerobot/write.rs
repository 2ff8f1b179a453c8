//! Writing a LeRobot v3.0 dataset episode by episode.

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::builder::{ListBuilder, StringBuilder};
use arrow_array::{
    ArrayRef, BinaryArray, BooleanArray, FixedSizeListArray, Float32Array, Float64Array,
    Int64Array, RecordBatch, StringArray, StructArray,
};
use arrow_schema::{DataType, Field, Fields, Schema};
use dlo_config::{Material, Task};
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use serde_json::Value;

use super::schema::{
    ACTION_KEY, ImageStorage, LerobotSpec, MATERIAL_KEY, STATE_KEY, TASK_KEY, WRENCH_KEY,
};
use super::{
    INFO_PATH, STATS_PATH, TASKS_PATH, data_file, episodes_file, file_of, image_key, video_file,
};
use crate::error::{DatasetError, Result};
use crate::frame::{EpisodeMeta, FrameData, STATE_DIM, STATE_NAMES, WRENCH_DIM, WRENCH_NAMES};
use crate::stats::{ImageStats, VectorStats};
use crate::video::{Profile, VideoWriter};

/// The suffix of a file being written; renamed away when it is complete.
pub const PARTIAL_SUFFIX: &str = ".partial";

/// A LeRobot v3.0 dataset being written.
#[derive(Debug)]
pub struct LerobotWriter {
    root: PathBuf,
    spec: LerobotSpec,
    tasks: Vec<String>,
    episodes: usize,
    frames: usize,
    stats: DatasetStats,
}

/// Statistics of every feature over the committed episodes.
#[derive(Debug, Clone)]
struct DatasetStats {
    state: VectorStats,
    action: VectorStats,
    wrench: VectorStats,
    material: VectorStats,
    task: VectorStats,
    /// timestamp, frame_index, episode_index, index, task_index.
    defaults: [VectorStats; 5],
    images: Vec<ImageStats>,
}

impl DatasetStats {
    fn new(cameras: usize) -> Self {
        Self {
            state: VectorStats::new(STATE_DIM),
            action: VectorStats::new(STATE_DIM),
            wrench: VectorStats::new(WRENCH_DIM),
            material: VectorStats::new(Material::ALL.len()),
            task: VectorStats::new(Task::ALL.len()),
            defaults: std::array::from_fn(|_| VectorStats::new(1)),
            images: vec![ImageStats::default(); cameras],
        }
    }
}

/// An episode's camera frames as they are taken.
#[derive(Debug)]
enum Frames {
    /// PNG files, per camera, per frame (kept until the commit writes the data file).
    Png(Vec<Vec<Vec<u8>>>),
    /// One encoder per camera, writing its partial video as the frames arrive.
    Video(Vec<VideoWriter>),
}

/// One episode being taken, before it is committed to the dataset.
#[derive(Debug)]
pub struct LerobotEpisode {
    meta: EpisodeMeta,
    width: usize,
    height: usize,
    cameras: usize,
    state: Vec<f32>,
    action: Vec<f32>,
    wrench: Vec<f32>,
    frames: Frames,
    /// The partial videos being written (video storage), removed unless committed.
    partial_videos: Vec<PathBuf>,
    state_stats: VectorStats,
    action_stats: VectorStats,
    wrench_stats: VectorStats,
    image_stats: Vec<ImageStats>,
}

/// What committing an episode wrote.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CommittedEpisode {
    /// Its index in the dataset.
    pub index: usize,
    /// Its frames.
    pub frames: usize,
    /// Bytes of its data file.
    pub bytes: u64,
}

impl LerobotWriter {
    /// A new, empty dataset at `root` (created; refused if it exists and is not empty).
    pub fn create(root: &Path, spec: LerobotSpec) -> Result<Self> {
        if spec.fps == 0 {
            return Err(DatasetError::invalid(
                root,
                "fps 0: a dataset needs a frame rate of at least 1",
            ));
        }
        crate::error::create_empty_dir(root)?;
        fs::create_dir_all(root.join("meta")).map_err(|e| DatasetError::io(root, e))?;
        let w = Self {
            root: root.to_path_buf(),
            stats: DatasetStats::new(spec.cameras.len()),
            spec,
            tasks: Vec::new(),
            episodes: 0,
            frames: 0,
        };
        w.write_info()?;
        Ok(w)
    }

    /// The dataset's directory.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// How its frames are taken.
    pub fn spec(&self) -> &LerobotSpec {
        &self.spec
    }

    /// Episodes committed so far.
    pub fn episodes(&self) -> usize {
        self.episodes
    }

    /// Frames committed so far.
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// Starts an episode. With PNG storage nothing is written until [`LerobotWriter::commit`];
    /// with video storage each camera's encoder starts on a partial file under
    /// `videos/<key>/`, named by the episode's cell and seed (several may be taken at once),
    /// which the commit renames into place and a drop removes.
    pub fn episode(&self, meta: EpisodeMeta) -> Result<LerobotEpisode> {
        let cams = self.spec.cameras.len();
        let (frames, partial_videos) = match self.spec.images {
            ImageStorage::Png => (Frames::Png(vec![Vec::new(); cams]), Vec::new()),
            ImageStorage::Video => {
                let mut writers = Vec::with_capacity(cams);
                let mut paths = Vec::with_capacity(cams);
                for cam in &self.spec.cameras {
                    let dir = self.root.join("videos").join(image_key(cam));
                    fs::create_dir_all(&dir).map_err(|e| DatasetError::io(&dir, e))?;
                    let path = dir.join(format!(
                        "{}_{}_seed{}.mp4{PARTIAL_SUFFIX}",
                        meta.task.name(),
                        meta.material.name(),
                        meta.seed
                    ));
                    let w = VideoWriter::create(
                        &path,
                        self.spec.width,
                        self.spec.height,
                        self.spec.fps,
                        Profile::Lerobot,
                    );
                    match w {
                        Ok(w) => {
                            writers.push(w);
                            paths.push(path);
                        }
                        Err(e) => {
                            drop(writers);
                            for p in &paths {
                                let _ = fs::remove_file(p);
                            }
                            return Err(e);
                        }
                    }
                }
                (Frames::Video(writers), paths)
            }
        };
        Ok(LerobotEpisode {
            meta,
            width: self.spec.width,
            height: self.spec.height,
            cameras: cams,
            state: Vec::new(),
            action: Vec::new(),
            wrench: Vec::new(),
            frames,
            partial_videos,
            state_stats: VectorStats::new(STATE_DIM),
            action_stats: VectorStats::new(STATE_DIM),
            wrench_stats: VectorStats::new(WRENCH_DIM),
            image_stats: vec![ImageStats::default(); cams],
        })
    }

    /// Writes `episode` into the dataset: its data file and its metadata row, each written
    /// beside its place and renamed into it, then the task table, the statistics and
    /// `info.json`. On an error nothing of the episode is left but what an interrupted rename
    /// leaves (see [`crate::lerobot::check`]), and every earlier episode stays readable.
    pub fn commit(&mut self, mut episode: LerobotEpisode) -> Result<CommittedEpisode> {
        let n = episode.len();
        if n == 0 {
            return Err(DatasetError::Frame {
                frame: 0,
                what: "the episode has no frame; an empty episode is not written".into(),
            });
        }
        let task = episode.meta.task_string();
        // A new task joins the table only once the episode's files are in place.
        let (task_index, new_task) = match self.tasks.iter().position(|t| *t == task) {
            Some(i) => (i, false),
            None => (self.tasks.len(), true),
        };
        let index = self.episodes;
        let (chunk, file) = file_of(index);
        let from = self.frames;
        // The videos first (finished, then renamed into place), then the data file, then the
        // row that refers to both: a failure takes back what was placed before it.
        let videos = self.place_videos(&mut episode, chunk, file)?;
        let take_back = |also: Option<&Path>| {
            for v in &videos {
                let _ = fs::remove_file(v);
            }
            if let Some(p) = also {
                let _ = fs::remove_file(p);
            }
        };
        let mut bytes: u64 = videos
            .iter()
            .map(|v| fs::metadata(v).map_or(0, |m| m.len()))
            .sum();
        let data = match episode.data_batch(&self.spec, index, from, task_index) {
            Ok(d) => d,
            Err(e) => {
                take_back(None);
                return Err(e);
            }
        };
        let path = data_file(&self.root, chunk, file);
        match write_parquet(&path, &data) {
            Ok(b) => bytes += b,
            Err(e) => {
                take_back(None);
                return Err(e);
            }
        }
        let video_keys: Vec<String> = match self.spec.images {
            ImageStorage::Png => Vec::new(),
            ImageStorage::Video => self.spec.cameras.iter().map(|c| image_key(c)).collect(),
        };
        let row = episode_row(
            &episode.meta,
            &task,
            index,
            from,
            n,
            &video_keys,
            self.spec.fps,
        );
        if let Err(e) = write_parquet(&episodes_file(&self.root, chunk, file), &row) {
            // Without its metadata row the data file and the videos would be orphans: take
            // them back.
            take_back(Some(&path));
            return Err(e);
        }
        if new_task {
            self.tasks.push(task);
            write_parquet(&self.root.join(TASKS_PATH), &tasks_batch(&self.tasks))?;
        }
        self.episodes += 1;
        self.frames += n;
        self.add_stats(&episode, index, from, task_index);
        self.write_stats()?;
        self.write_info()?;
        Ok(CommittedEpisode {
            index,
            frames: n,
            bytes,
        })
    }

    /// Finishes the episode's encoders (video storage) and renames each partial video to its
    /// place; returns the placed files (none with PNG storage). On an error nothing of the
    /// episode's videos is left.
    fn place_videos(
        &self,
        episode: &mut LerobotEpisode,
        chunk: usize,
        file: usize,
    ) -> Result<Vec<PathBuf>> {
        if !matches!(episode.frames, Frames::Video(_)) {
            return Ok(Vec::new());
        }
        let Frames::Video(writers) = std::mem::replace(&mut episode.frames, Frames::Png(vec![]))
        else {
            unreachable!("matched above");
        };
        let partials = std::mem::take(&mut episode.partial_videos);
        let n = episode.len();
        let mut placed = Vec::new();
        let result = (|| {
            for ((w, cam), from) in writers.into_iter().zip(&self.spec.cameras).zip(&partials) {
                let frames = w.finish()?;
                if frames != n {
                    return Err(DatasetError::invalid(
                        from,
                        format!("{frames} video frames for an episode of {n}"),
                    ));
                }
                let to = video_file(&self.root, &image_key(cam), chunk, file);
                if let Some(dir) = to.parent() {
                    fs::create_dir_all(dir).map_err(|e| DatasetError::io(dir, e))?;
                }
                fs::rename(from, &to).map_err(|e| DatasetError::io(&to, e))?;
                placed.push(to);
            }
            Ok(())
        })();
        if let Err(e) = result {
            for p in partials.iter().chain(&placed) {
                let _ = fs::remove_file(p);
            }
            return Err(e);
        }
        Ok(placed)
    }

    fn add_stats(&mut self, e: &LerobotEpisode, index: usize, from: usize, task_index: usize) {
        let s = &mut self.stats;
        s.state.extend(&e.state_stats);
        s.action.extend(&e.action_stats);
        s.wrench.extend(&e.wrench_stats);
        let material = one_hot(e.meta.material.index(), Material::ALL.len());
        let task = one_hot(e.meta.task.index(), Task::ALL.len());
        for k in 0..e.len() {
            s.material.push(&material);
            s.task.push(&task);
            let values = [
                timestamp(k, self.spec.fps) as f64,
                k as f64,
                index as f64,
                (from + k) as f64,
                task_index as f64,
            ];
            for (st, v) in s.defaults.iter_mut().zip(values) {
                st.push(&[v]);
            }
        }
        for (all, one) in s.images.iter_mut().zip(&e.image_stats) {
            all.extend(one);
        }
    }

    fn write_info(&self) -> Result<()> {
        let info = self.spec.info(self.episodes, self.frames, self.tasks.len());
        write_json(&self.root.join(INFO_PATH), &info)
    }

    fn write_stats(&self) -> Result<()> {
        let s = &self.stats;
        let mut m = serde_json::Map::new();
        let mut put = |key: &str, v: Option<Value>| {
            if let Some(v) = v {
                m.insert(key.to_string(), v);
            }
        };
        put(STATE_KEY, s.state.to_json());
        put(ACTION_KEY, s.action.to_json());
        put(WRENCH_KEY, s.wrench.to_json());
        put(MATERIAL_KEY, s.material.to_json());
        put(TASK_KEY, s.task.to_json());
        for ((key, _), st) in super::schema::DEFAULT_COLUMNS.iter().zip(&s.defaults) {
            put(key, st.to_json());
        }
        for (cam, st) in self.spec.cameras.iter().zip(&s.images) {
            put(&image_key(cam), st.to_json());
        }
        write_json(&self.root.join(STATS_PATH), &Value::Object(m))
    }
}

impl LerobotEpisode {
    /// Frames taken so far.
    pub fn len(&self) -> usize {
        self.state.len() / STATE_DIM
    }

    /// No frame yet.
    pub fn is_empty(&self) -> bool {
        self.state.is_empty()
    }

    /// What the episode was.
    pub fn meta(&self) -> &EpisodeMeta {
        &self.meta
    }

    /// Sets whether the success test passed (known only at the end).
    pub fn set_success(&mut self, success: Option<bool>) {
        self.meta.success = success;
    }

    /// Adds a frame: its images encoded as PNG. A frame with a non-finite value, or with
    /// images of another count or size than the dataset's, is refused and nothing is added.
    pub fn push(&mut self, frame: &FrameData) -> Result<()> {
        let k = self.len();
        let bad = |what: String| DatasetError::Frame { frame: k, what };
        for (what, v, names) in [
            ("state", &frame.state[..], &STATE_NAMES[..]),
            ("action", &frame.action[..], &STATE_NAMES[..]),
            ("wrench", &frame.wrench[..], &WRENCH_NAMES[..]),
        ] {
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(bad(format!(
                    "{what} element {i} ({}) is {}: a frame with a non-finite value is never written",
                    names[i], v[i]
                )));
            }
        }
        if frame.images.len() != self.cameras {
            return Err(bad(format!(
                "{} images for a dataset of {} cameras",
                frame.images.len(),
                self.cameras
            )));
        }
        for (c, img) in frame.images.iter().enumerate() {
            if img.width != self.width
                || img.height != self.height
                || img.rgb.len() != self.width * self.height * 3
            {
                return Err(bad(format!(
                    "camera {c}: a {}×{} image ({} bytes) for a dataset of {}×{}",
                    img.width,
                    img.height,
                    img.rgb.len(),
                    self.width,
                    self.height
                )));
            }
        }
        match &mut self.frames {
            Frames::Png(png) => {
                // Every image encoded before any is kept: a failure adds nothing.
                let mut encoded = Vec::with_capacity(self.cameras);
                for img in frame.images {
                    encoded.push(encode_png(img.rgb, self.width, self.height).map_err(&bad)?);
                }
                for (c, p) in encoded.into_iter().enumerate() {
                    png[c].push(p);
                }
            }
            Frames::Video(writers) => {
                // A stream that fails leaves the episode unusable: the caller discards it.
                for (w, img) in writers.iter_mut().zip(frame.images) {
                    w.push(img.rgb)?;
                }
            }
        }
        for (c, img) in frame.images.iter().enumerate() {
            self.image_stats[c].push(img.rgb);
        }
        self.state.extend(frame.state.iter().map(|&x| x as f32));
        self.action.extend(frame.action.iter().map(|&x| x as f32));
        self.wrench.extend(frame.wrench.iter().map(|&x| x as f32));
        // The statistics are of the values as stored (float32).
        fn f32s<const N: usize>(v: &[f64; N]) -> [f64; N] {
            v.map(|x| x as f32 as f64)
        }
        self.state_stats.push(&f32s(&frame.state));
        self.action_stats.push(&f32s(&frame.action));
        self.wrench_stats.push(&f32s(&frame.wrench));
        Ok(())
    }

    /// The data file's rows.
    fn data_batch(
        &self,
        spec: &LerobotSpec,
        episode: usize,
        from: usize,
        task_index: usize,
    ) -> Result<RecordBatch> {
        let n = self.len();
        let mut fields = Vec::new();
        let mut columns: Vec<ArrayRef> = Vec::new();
        let mut add = |name: &str, col: ArrayRef| {
            fields.push(Field::new(name, col.data_type().clone(), true));
            columns.push(col);
        };
        add(STATE_KEY, vector_column(&self.state, STATE_DIM)?);
        add(ACTION_KEY, vector_column(&self.action, STATE_DIM)?);
        add(WRENCH_KEY, vector_column(&self.wrench, WRENCH_DIM)?);
        // Video features are not columns: their frames are in the videos.
        if let Frames::Png(png) = &self.frames {
            for (cam, png) in spec.cameras.iter().zip(png) {
                add(&image_key(cam), image_column(png)?);
            }
        }
        let repeat = |v: Vec<f64>| -> Vec<f32> {
            (0..n).flat_map(|_| v.iter().map(|&x| x as f32)).collect()
        };
        let material = one_hot(self.meta.material.index(), Material::ALL.len());
        let task = one_hot(self.meta.task.index(), Task::ALL.len());
        add(
            MATERIAL_KEY,
            vector_column(&repeat(material), Material::ALL.len())?,
        );
        add(TASK_KEY, vector_column(&repeat(task), Task::ALL.len())?);
        add(
            "timestamp",
            Arc::new(Float32Array::from_iter_values(
                (0..n).map(|k| timestamp(k, spec.fps)),
            )),
        );
        let ints = |f: &dyn Fn(usize) -> usize| -> ArrayRef {
            Arc::new(Int64Array::from_iter_values((0..n).map(|k| f(k) as i64)))
        };
        add("frame_index", ints(&|k| k));
        add("episode_index", ints(&|_| episode));
        add("index", ints(&|k| from + k));
        add("task_index", ints(&|_| task_index));
        RecordBatch::try_new(Arc::new(Schema::new(fields)), columns)
            .map_err(|e| DatasetError::parquet("data batch", e))
    }
}

impl Drop for LerobotEpisode {
    /// An episode dropped without being committed leaves no partial video behind (its
    /// encoders are stopped first).
    fn drop(&mut self) {
        if !self.partial_videos.is_empty() {
            self.frames = Frames::Png(Vec::new());
            for p in &self.partial_videos {
                let _ = fs::remove_file(p);
            }
        }
    }
}

/// A frame's timestamp, as LeRobot's writer computes it: `frame_index / fps` in float32.
pub fn timestamp(frame: usize, fps: u32) -> f32 {
    (frame as f64 / fps as f64) as f32
}

fn one_hot(i: usize, n: usize) -> Vec<f64> {
    (0..n).map(|k| if k == i { 1.0 } else { 0.0 }).collect()
}

fn vector_column(flat: &[f32], dim: usize) -> Result<ArrayRef> {
    let item = Arc::new(Field::new("item", DataType::Float32, true));
    let values = Arc::new(Float32Array::from(flat.to_vec()));
    FixedSizeListArray::try_new(item, dim as i32, values, None)
        .map(|a| Arc::new(a) as ArrayRef)
        .map_err(|e| DatasetError::parquet("vector column", e))
}

/// Hugging Face's `Image` storage: a struct of the file's bytes and its path (none here).
fn image_column(png: &[Vec<u8>]) -> Result<ArrayRef> {
    let bytes = Arc::new(BinaryArray::from_iter_values(png.iter())) as ArrayRef;
    let path = Arc::new(StringArray::from(vec![None::<&str>; png.len()])) as ArrayRef;
    let fields = Fields::from(vec![
        Field::new("bytes", DataType::Binary, true),
        Field::new("path", DataType::Utf8, true),
    ]);
    StructArray::try_new(fields, vec![bytes, path], None)
        .map(|a| Arc::new(a) as ArrayRef)
        .map_err(|e| DatasetError::parquet("image column", e))
}

/// `rgb` (`height · width · 3` bytes) as a PNG file, as the image storage keeps frames.
pub(crate) fn encode_png(
    rgb: &[u8],
    width: usize,
    height: usize,
) -> std::result::Result<Vec<u8>, String> {
    let mut out = Vec::new();
    let mut enc = png::Encoder::new(&mut out, width as u32, height as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    // Rendered frames are flat regions: the fast setting compresses them almost as well, at a
    // fraction of the time (collection writes tens of frames per simulated second).
    enc.set_compression(png::Compression::Fast);
    let mut w = enc.write_header().map_err(|e| format!("PNG: {e}"))?;
    w.write_image_data(rgb).map_err(|e| format!("PNG: {e}"))?;
    w.finish().map_err(|e| format!("PNG: {e}"))?;
    Ok(out)
}

/// The episode's row of `meta/episodes`: what LeRobot's reader needs (frame range, files,
/// tasks, and for each of `video_keys` its file and time range in it), then this project's
/// labels (material, task, seed, source, success, and the simulated world's settings, null on
/// a real robot).
fn episode_row(
    meta: &EpisodeMeta,
    task: &str,
    index: usize,
    from: usize,
    n: usize,
    video_keys: &[String],
    fps: u32,
) -> RecordBatch {
    let (chunk, file) = file_of(index);
    let mut tasks = ListBuilder::new(StringBuilder::new());
    tasks.values().append_value(task);
    tasks.append(true);
    let int = |v: usize| Arc::new(Int64Array::from(vec![v as i64])) as ArrayRef;
    let text = |v: &str| Arc::new(StringArray::from(vec![v])) as ArrayRef;
    let float = |v: f64| Arc::new(Float64Array::from(vec![v])) as ArrayRef;
    let mut columns: Vec<(String, ArrayRef)> = vec![
        ("episode_index", int(index)),
        ("tasks", Arc::new(tasks.finish())),
        ("length", int(n)),
        ("dataset_from_index", int(from)),
        ("dataset_to_index", int(from + n)),
        ("data/chunk_index", int(chunk)),
        ("data/file_index", int(file)),
        ("meta/episodes/chunk_index", int(chunk)),
        ("meta/episodes/file_index", int(file)),
        ("material", text(meta.material.name())),
        ("groove_task", text(meta.task.name())),
        ("seed", Arc::new(Int64Array::from(vec![meta.seed as i64]))),
        ("source", text(&meta.source)),
        ("success", Arc::new(BooleanArray::from(vec![meta.success]))),
        (
            "sim_vary",
            Arc::new(Float64Array::from(vec![meta.sim.map(|w| w.vary)])),
        ),
        (
            "sim_self_contact",
            Arc::new(BooleanArray::from(vec![
                meta.sim.map(|w| w.physics.self_contact),
            ])),
        ),
        (
            "sim_plastic_set",
            Arc::new(BooleanArray::from(vec![
                meta.sim.map(|w| w.physics.plastic_set),
            ])),
        ),
    ]
    .into_iter()
    .map(|(name, c)| (name.to_string(), c))
    .collect();
    // One episode per video file: its frames run from 0 to length / fps.
    for key in video_keys {
        columns.push((format!("videos/{key}/chunk_index"), int(chunk)));
        columns.push((format!("videos/{key}/file_index"), int(file)));
        columns.push((format!("videos/{key}/from_timestamp"), float(0.0)));
        columns.push((
            format!("videos/{key}/to_timestamp"),
            float(n as f64 / fps as f64),
        ));
    }
    let fields: Vec<Field> = columns
        .iter()
        .map(|(name, c)| Field::new(name, c.data_type().clone(), true))
        .collect();
    RecordBatch::try_new(
        Arc::new(Schema::new(fields)),
        columns.into_iter().map(|(_, c)| c).collect(),
    )
    .expect("the episode row's columns match its fields")
}

/// `meta/tasks.parquet` as pandas writes a frame indexed by the task string: LeRobot reads it
/// with `pandas.read_parquet` and looks tasks up by that index.
fn tasks_batch(tasks: &[String]) -> RecordBatch {
    let pandas = serde_json::json!({
        "index_columns": ["task"],
        "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode",
                            "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
             "numpy_type": "int64", "metadata": null},
            {"name": "task", "field_name": "task", "pandas_type": "unicode",
             "numpy_type": "object", "metadata": null},
        ],
        "creator": {"library": "dlo-servo", "version": env!("CARGO_PKG_VERSION")},
        "pandas_version": "2.2.3",
    });
    let schema = Schema::new(vec![
        Field::new("task_index", DataType::Int64, true),
        Field::new("task", DataType::Utf8, true),
    ])
    .with_metadata([("pandas".to_string(), pandas.to_string())].into());
    RecordBatch::try_new(
        Arc::new(schema),
        vec![
            Arc::new(Int64Array::from_iter_values(0..tasks.len() as i64)),
            Arc::new(StringArray::from_iter_values(tasks.iter())),
        ],
    )
    .expect("the task table's columns match its fields")
}

fn partial(path: &Path) -> PathBuf {
    let mut p = path.as_os_str().to_owned();
    p.push(PARTIAL_SUFFIX);
    PathBuf::from(p)
}

/// Writes `batch` to `path` through a partial file renamed into place; returns its size.
fn write_parquet(path: &Path, batch: &RecordBatch) -> Result<u64> {
    let tmp = partial(path);
    let result = (|| {
        if let Some(dir) = path.parent() {
            fs::create_dir_all(dir).map_err(|e| DatasetError::io(dir, e))?;
        }
        let file = fs::File::create(&tmp).map_err(|e| DatasetError::io(&tmp, e))?;
        let props = WriterProperties::builder()
            .set_compression(Compression::SNAPPY)
            .build();
        let mut w = ArrowWriter::try_new(file, batch.schema(), Some(props))
            .map_err(|e| DatasetError::parquet(&tmp, e))?;
        w.write(batch).map_err(|e| DatasetError::parquet(&tmp, e))?;
        let file = w.into_inner().map_err(|e| DatasetError::parquet(&tmp, e))?;
        file.sync_all().map_err(|e| DatasetError::io(&tmp, e))?;
        let bytes = file
            .metadata()
            .map_err(|e| DatasetError::io(&tmp, e))?
            .len();
        fs::rename(&tmp, path).map_err(|e| DatasetError::io(path, e))?;
        Ok(bytes)
    })();
    if result.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    result
}

/// Writes `value` to `path` (pretty, as LeRobot does) through a partial file renamed into place.
pub(crate) fn write_json(path: &Path, value: &Value) -> Result<()> {
    let tmp = partial(path);
    let result = (|| {
        let mut f = fs::File::create(&tmp).map_err(|e| DatasetError::io(&tmp, e))?;
        let text = serde_json::to_string_pretty(value).expect("JSON values serialise");
        f.write_all(text.as_bytes())
            .and_then(|_| f.sync_all())
            .map_err(|e| DatasetError::io(&tmp, e))?;
        fs::rename(&tmp, path).map_err(|e| DatasetError::io(path, e))
    })();
    if result.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    result
}
