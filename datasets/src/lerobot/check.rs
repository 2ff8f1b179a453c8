//! Every invariant LeRobot's reader relies on, checked on a dataset on disk.

use std::collections::BTreeSet;
use std::fs;
use std::path::{Path, PathBuf};

use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Int64Type};
use arrow_array::{Array, RecordBatch};
use serde_json::Value;

use super::read::{
    EpisodeRow, files_two_levels, parquet_files, parquet_schema_metadata, read_episodes, read_info,
    read_parquet,
};
use super::write::{PARTIAL_SUFFIX, timestamp};
use super::{CODEBASE_VERSION, STATS_PATH, TASKS_PATH, data_file};
use crate::error::Result;

/// What [`check`] found.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CheckReport {
    /// Episodes checked.
    pub episodes: usize,
    /// Frames checked.
    pub frames: usize,
    /// Images decoded.
    pub images: usize,
    /// Depth images checked (RMB's layouts; a LeRobot dataset has none).
    pub depth_images: usize,
    /// Every broken invariant, each naming its file and the fix where there is one.
    pub problems: Vec<String>,
}

impl CheckReport {
    /// No invariant is broken.
    pub fn ok(&self) -> bool {
        self.problems.is_empty()
    }
}

/// One feature of `info.json`.
#[derive(Debug, Clone)]
struct Feature {
    key: String,
    dtype: String,
    shape: Vec<usize>,
}

/// Checks the dataset at `root`. Fails only when `meta/info.json` cannot be read; every other
/// broken invariant is a line of the report.
pub fn check(root: &Path) -> Result<CheckReport> {
    let info = read_info(root)?;
    let mut r = CheckReport::default();
    let features = check_info(&info, &mut r);
    let fps = info["fps"].as_u64().unwrap_or(0) as u32;
    let tasks = check_tasks(root, &info, &mut r);
    let episodes = match read_episodes(root) {
        Ok(e) => e,
        Err(e) => {
            r.problems.push(format!("meta/episodes: {e}"));
            Vec::new()
        }
    };
    check_episode_table(&info, &episodes, &tasks, &mut r);
    let mut referenced = BTreeSet::new();
    for ep in &episodes {
        let file = data_file(root, ep.data_chunk as usize, ep.data_file as usize);
        referenced.insert(file.clone());
        match read_parquet(&file) {
            Ok(batches) => check_frames(ep, &file, &batches, &features, fps, &tasks, &mut r),
            Err(e) => r.problems.push(format!("episode {}: {e}", ep.index)),
        }
        r.episodes += 1;
    }
    let videos: Vec<&Feature> = features.iter().filter(|f| f.dtype == "video").collect();
    if !videos.is_empty() {
        let mut placed = BTreeSet::new();
        for ep in &episodes {
            for f in &videos {
                if let Some(path) = check_video(root, ep, f, fps, &mut r) {
                    placed.insert(path);
                }
            }
        }
        for f in video_files(&root.join("videos")) {
            if !placed.contains(&f) {
                r.problems.push(format!(
                    "{}: no episode refers to this video: an interrupted write; remove it",
                    f.display()
                ));
            }
        }
    }
    for f in parquet_files(&root.join("data"))? {
        if !referenced.contains(&f) {
            r.problems.push(format!(
                "{}: no episode refers to this data file (LeRobot would load its rows anyway): \
                 an interrupted write; remove it",
                f.display()
            ));
        }
    }
    for f in partial_files(root) {
        r.problems.push(format!(
            "{}: left by an interrupted write; remove it",
            f.display()
        ));
    }
    check_stats(root, &info, &features, &mut r);
    Ok(r)
}

fn check_info(info: &Value, r: &mut CheckReport) -> Vec<Feature> {
    let p = &mut r.problems;
    if info["codebase_version"] != CODEBASE_VERSION {
        p.push(format!(
            "meta/info.json: codebase_version {} (LeRobot's loader needs {CODEBASE_VERSION:?})",
            info["codebase_version"]
        ));
    }
    if info["fps"].as_u64().is_none_or(|f| f == 0) {
        p.push(format!(
            "meta/info.json: fps {} is not a positive integer",
            info["fps"]
        ));
    }
    for key in ["total_episodes", "total_frames", "total_tasks"] {
        if info[key].as_u64().is_none() {
            p.push(format!("meta/info.json: {key} missing or not a count"));
        }
    }
    let mut out = Vec::new();
    let Some(features) = info["features"].as_object() else {
        p.push("meta/info.json: no features".into());
        return out;
    };
    for (key, f) in features {
        if key.contains('/') {
            p.push(format!(
                "meta/info.json: feature {key:?} has a '/' (LeRobot refuses it)"
            ));
        }
        let dtype = f["dtype"].as_str().unwrap_or("").to_string();
        let shape: Vec<usize> = f["shape"]
            .as_array()
            .map(|a| {
                a.iter()
                    .filter_map(|x| x.as_u64().map(|x| x as usize))
                    .collect()
            })
            .unwrap_or_default();
        if dtype.is_empty() || shape.is_empty() {
            p.push(format!(
                "meta/info.json: feature {key:?} lacks a dtype or a shape"
            ));
            continue;
        }
        if matches!(dtype.as_str(), "image" | "video") {
            let names_ok = f["names"]
                .as_array()
                .and_then(|n| n.last())
                .is_some_and(|n| n == "channels");
            if shape.len() != 3 || shape[2] != 3 || !names_ok {
                p.push(format!(
                    "meta/info.json: image feature {key:?} must be [height, width, 3] with names \
                     ending in \"channels\""
                ));
            }
        }
        out.push(Feature {
            key: key.clone(),
            dtype,
            shape,
        });
    }
    for key in [
        "timestamp",
        "frame_index",
        "episode_index",
        "index",
        "task_index",
    ] {
        if !features.contains_key(key) {
            p.push(format!(
                "meta/info.json: the default feature {key:?} is missing"
            ));
        }
    }
    out
}

fn check_tasks(root: &Path, info: &Value, r: &mut CheckReport) -> Vec<String> {
    let path = root.join(TASKS_PATH);
    let want = info["total_tasks"].as_u64().unwrap_or(0) as usize;
    if !path.exists() {
        if want > 0 {
            r.problems.push(format!(
                "{TASKS_PATH}: missing, with {want} tasks in info.json"
            ));
        }
        return Vec::new();
    }
    let batches = match read_parquet(&path) {
        Ok(b) => b,
        Err(e) => {
            r.problems.push(e.to_string());
            return Vec::new();
        }
    };
    let pandas_index = parquet_schema_metadata(&path)
        .ok()
        .and_then(|m| m.get("pandas").cloned())
        .and_then(|m| serde_json::from_str::<Value>(&m).ok())
        .is_some_and(|m| m["index_columns"][0] == "task");
    if !pandas_index {
        r.problems.push(format!(
            "{TASKS_PATH}: the task strings are not the table's pandas index (LeRobot looks \
             tasks up by it)"
        ));
    }
    let mut tasks = Vec::new();
    for b in &batches {
        let (Some(idx), Some(text)) = (
            b.column_by_name("task_index")
                .and_then(|c| c.as_primitive_opt::<Int64Type>()),
            b.column_by_name("task")
                .and_then(|c| c.as_string_opt::<i32>()),
        ) else {
            r.problems.push(format!(
                "{TASKS_PATH}: needs columns task_index (int64) and task (string)"
            ));
            return Vec::new();
        };
        for i in 0..idx.len() {
            if idx.value(i) != tasks.len() as i64 {
                r.problems.push(format!(
                    "{TASKS_PATH}: row {i} has task_index {} (task indices run 0, 1, …)",
                    idx.value(i)
                ));
            }
            tasks.push(text.value(i).to_string());
        }
    }
    if tasks.len() != want {
        r.problems.push(format!(
            "{TASKS_PATH}: {} tasks, info.json says {want}",
            tasks.len()
        ));
    }
    let unique: BTreeSet<&String> = tasks.iter().collect();
    if unique.len() != tasks.len() {
        r.problems
            .push(format!("{TASKS_PATH}: a task string appears twice"));
    }
    tasks
}

fn check_episode_table(info: &Value, eps: &[EpisodeRow], tasks: &[String], r: &mut CheckReport) {
    let p = &mut r.problems;
    let want = info["total_episodes"].as_u64().unwrap_or(0) as usize;
    if eps.len() != want {
        p.push(format!(
            "meta/episodes: {} episodes, info.json says {want} (an interrupted write leaves the \
             metadata one episode ahead: remove the newest episode's files)",
            eps.len()
        ));
    }
    let mut next = 0i64;
    for (i, e) in eps.iter().enumerate() {
        let at = format!("meta/episodes row {i} ({})", e.file.display());
        if e.index != i as i64 {
            p.push(format!(
                "{at}: episode_index {} (rows run 0, 1, … in order)",
                e.index
            ));
        }
        if e.from != next {
            p.push(format!(
                "{at}: dataset_from_index {} where the previous episode ended at {next}",
                e.from
            ));
        }
        if e.length <= 0 || e.to - e.from != e.length {
            p.push(format!(
                "{at}: length {} does not match dataset_to_index − dataset_from_index = {}",
                e.length,
                e.to - e.from
            ));
        }
        for t in &e.tasks {
            if !tasks.contains(t) {
                p.push(format!("{at}: task {t:?} is not in {TASKS_PATH}"));
            }
        }
        if let Some(problem) = e.sim.and_then(|w| w.problem()) {
            p.push(format!("{at}: {problem}"));
        }
        next = e.to;
    }
    let frames = info["total_frames"].as_u64().unwrap_or(0) as i64;
    if next != frames && eps.len() == want {
        p.push(format!(
            "meta/episodes: the episodes cover {next} frames, info.json says {frames}"
        ));
    }
}

#[allow(clippy::too_many_arguments)]
fn check_frames(
    ep: &EpisodeRow,
    file: &Path,
    batches: &[RecordBatch],
    features: &[Feature],
    fps: u32,
    tasks: &[String],
    r: &mut CheckReport,
) {
    let at = |what: String| format!("{} (episode {}): {what}", file.display(), ep.index);
    let mut k = 0i64;
    for b in batches {
        let int = |name: &str| {
            b.column_by_name(name)
                .and_then(|c| c.as_primitive_opt::<Int64Type>())
                .map(|a| a.values().to_vec())
        };
        let (Some(epi), Some(fi), Some(gi), Some(ti)) = (
            int("episode_index"),
            int("frame_index"),
            int("index"),
            int("task_index"),
        ) else {
            r.problems.push(at(
                "needs int64 columns episode_index, frame_index, index, task_index".into(),
            ));
            return;
        };
        let ts = b
            .column_by_name("timestamp")
            .and_then(|c| c.as_primitive_opt::<Float32Type>())
            .map(|a| a.values().to_vec());
        let Some(ts) = ts else {
            r.problems
                .push(at("needs a float32 timestamp column".into()));
            return;
        };
        for row in 0..b.num_rows() {
            if epi[row] != ep.index {
                continue;
            }
            let problems_before = r.problems.len();
            if fi[row] != k {
                r.problems.push(at(format!(
                    "row {row}: frame_index {} where {k} is due",
                    fi[row]
                )));
            }
            if gi[row] != ep.from + k {
                r.problems.push(at(format!(
                    "row {row}: index {} where {} is due",
                    gi[row],
                    ep.from + k
                )));
            }
            if ts[row] != timestamp(k as usize, fps) {
                r.problems.push(at(format!(
                    "row {row}: timestamp {} is not frame_index / fps = {}",
                    ts[row],
                    timestamp(k as usize, fps)
                )));
            }
            let task_ok = usize::try_from(ti[row])
                .ok()
                .and_then(|t| tasks.get(t))
                .is_some_and(|t| ep.tasks.contains(t));
            if !task_ok {
                r.problems.push(at(format!(
                    "row {row}: task_index {} is not one of the episode's tasks",
                    ti[row]
                )));
            }
            if r.problems.len() > problems_before + 20 {
                return;
            }
            k += 1;
        }
        for f in features {
            let Some(col) = b.column_by_name(&f.key) else {
                if !matches!(f.dtype.as_str(), "video") {
                    r.problems
                        .push(at(format!("no column for feature {:?}", f.key)));
                }
                continue;
            };
            match f.dtype.as_str() {
                "image" => check_images(col.as_ref(), f, &at, r),
                "float32" if f.shape != [1] => {
                    let Some(list) = col.as_fixed_size_list_opt() else {
                        r.problems
                            .push(at(format!("{:?} is not a fixed-size list", f.key)));
                        continue;
                    };
                    if list.value_length() as usize != f.shape[0] {
                        r.problems.push(at(format!(
                            "{:?} has {} elements per frame, info.json says {}",
                            f.key,
                            list.value_length(),
                            f.shape[0]
                        )));
                    }
                    if let Some(v) = list.values().as_primitive_opt::<Float32Type>()
                        && let Some(i) = v.values().iter().position(|x| !x.is_finite())
                    {
                        r.problems.push(at(format!(
                            "{:?} holds a non-finite value (row {})",
                            f.key,
                            i / list.value_length().max(1) as usize
                        )));
                    }
                }
                _ => {}
            }
        }
    }
    if k != ep.length {
        r.problems.push(at(format!(
            "{k} frames in the data file, the metadata says {}",
            ep.length
        )));
    }
    r.frames += k as usize;
}

fn check_images(col: &dyn Array, f: &Feature, at: &dyn Fn(String) -> String, r: &mut CheckReport) {
    let Some(st) = col.as_struct_opt() else {
        r.problems.push(at(format!(
            "{:?} is not an image struct {{bytes, path}}",
            f.key
        )));
        return;
    };
    let Some(bytes) = st
        .column_by_name("bytes")
        .and_then(|c| c.as_binary_opt::<i32>())
    else {
        r.problems
            .push(at(format!("{:?} has no binary \"bytes\" field", f.key)));
        return;
    };
    for i in 0..bytes.len() {
        match decode_png(bytes.value(i)) {
            Ok((w, h)) if [h, w, 3] == f.shape[..] => r.images += 1,
            Ok((w, h)) => {
                r.problems.push(at(format!(
                    "{:?} row {i}: a {w}×{h} image, info.json says {}×{}",
                    f.key, f.shape[1], f.shape[0]
                )));
                return;
            }
            Err(e) => {
                r.problems.push(at(format!("{:?} row {i}: {e}", f.key)));
                return;
            }
        }
    }
}

/// Decodes a PNG to check it: its width and height, if it is 8-bit RGB.
fn decode_png(bytes: &[u8]) -> std::result::Result<(usize, usize), String> {
    let dec = png::Decoder::new(std::io::Cursor::new(bytes));
    let mut reader = dec.read_info().map_err(|e| format!("not a PNG: {e}"))?;
    let mut buf = vec![0; reader.output_buffer_size().ok_or("PNG too large")?];
    let out = reader
        .next_frame(&mut buf)
        .map_err(|e| format!("corrupt PNG: {e}"))?;
    if out.color_type != png::ColorType::Rgb || out.bit_depth != png::BitDepth::Eight {
        return Err(format!(
            "{:?} {:?}, not 8-bit RGB",
            out.color_type, out.bit_depth
        ));
    }
    Ok((out.width as usize, out.height as usize))
}

fn check_stats(root: &Path, info: &Value, features: &[Feature], r: &mut CheckReport) {
    let path = root.join(STATS_PATH);
    if info["total_episodes"].as_u64().unwrap_or(0) == 0 {
        return;
    }
    let stats: Value = match fs::read_to_string(&path)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
    {
        Some(s) => s,
        None => {
            r.problems.push(format!(
                "{STATS_PATH}: missing or not JSON (normalisation needs it)"
            ));
            return;
        }
    };
    let frames = info["total_frames"].as_u64().unwrap_or(0);
    for f in features {
        if f.dtype == "string" {
            continue;
        }
        let s = &stats[&f.key];
        let width = if matches!(f.dtype.as_str(), "image" | "video") {
            3
        } else {
            f.shape[0]
        };
        for key in ["min", "max", "mean", "std"] {
            if s[key].as_array().map(Vec::len) != Some(width) {
                r.problems.push(format!(
                    "{STATS_PATH}: {:?} lacks {key} of {width} elements",
                    f.key
                ));
            }
        }
        let count = s["count"][0].as_u64();
        if count != Some(frames) {
            r.problems.push(format!(
                "{STATS_PATH}: {:?} count {count:?}, the dataset has {frames} frames",
                f.key
            ));
        }
    }
}

/// Checks episode `ep`'s video of feature `f`: its row names the file, the file holds a stream
/// of the feature's size, and exactly the episode's frames lie in its time range, each at
/// `from_timestamp + k / fps` within LeRobot's tolerance (every frame is decoded to list them).
/// Returns the file, when the row names one.
fn check_video(
    root: &Path,
    ep: &EpisodeRow,
    f: &Feature,
    fps: u32,
    r: &mut CheckReport,
) -> Option<PathBuf> {
    let Some(v) = ep.videos.iter().find(|v| v.key == f.key) else {
        r.problems.push(format!(
            "meta/episodes row {}: no videos/{}/… columns for the video feature",
            ep.index, f.key
        ));
        return None;
    };
    let path = v.path(root);
    let at = |what: String| format!("{} (episode {}): {what}", path.display(), ep.index);
    let info = match crate::video::probe(&path) {
        Ok(i) => i,
        Err(e) => {
            r.problems.push(format!("episode {}: {e}", ep.index));
            return Some(path);
        }
    };
    if [info.height, info.width, 3] != f.shape[..] {
        r.problems.push(at(format!(
            "a {}×{} stream for the feature's {:?}",
            info.width, info.height, f.shape
        )));
    }
    let tol = super::read::VIDEO_TOLERANCE_S;
    let inside: Vec<f64> = info
        .timestamps
        .iter()
        .copied()
        .filter(|&t| t >= v.from_timestamp - tol && t < v.to_timestamp - tol)
        .collect();
    if inside.len() as i64 != ep.length {
        r.problems.push(at(format!(
            "{} frames between {:.4} and {:.4} s, the episode has {}",
            inside.len(),
            v.from_timestamp,
            v.to_timestamp,
            ep.length
        )));
    }
    if let Some((k, t)) = inside
        .iter()
        .enumerate()
        .find(|&(k, &t)| (t - (v.from_timestamp + k as f64 / fps.max(1) as f64)).abs() > tol)
    {
        r.problems.push(at(format!(
            "frame {k} is at {t:.6} s, not at from_timestamp + {k} / fps (LeRobot's reader \
             allows {tol} s)"
        )));
    }
    r.images += inside.len();
    Some(path)
}

/// The video files under `dir` (`<key>/chunk-*/file-*.mp4`), sorted.
fn video_files(dir: &Path) -> Vec<PathBuf> {
    let mut out: Vec<PathBuf> = fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .flat_map(|key| files_two_levels(&key.path(), "mp4").unwrap_or_default())
        .filter(|p| p.is_file())
        .collect();
    out.sort();
    out
}

fn partial_files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    if let Ok(entries) = fs::read_dir(dir) {
        for e in entries.flatten() {
            let p = e.path();
            if p.is_dir() {
                out.extend(partial_files(&p));
            } else if p.to_string_lossy().ends_with(PARTIAL_SUFFIX) {
                out.push(p);
            }
        }
    }
    out
}
