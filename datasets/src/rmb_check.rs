//! A directory of RoboManipBaselines episodes read back: what it holds (`dataset info`), one
//! episode's frames (`dataset view`), and every invariant RMB's loader relies on (`dataset
//! check`), in both of RMB's layouts.
//!
//! The episodes are listed as RMB's `find_rmb_files` lists them (a sorted recursive walk for
//! `*.rmb` directories and `*.hdf5` files, `*.rmb.hdf5` excluded); each is opened with the HDF5
//! library h5py wraps, and each `.rmb` directory's videos are probed frame by frame.

use std::collections::{BTreeMap, BTreeSet};
use std::fs;
use std::path::{Path, PathBuf};

use hdf5::types::{FloatSize, IntSize, TypeDescriptor, VarLenUnicode};

use crate::error::{DatasetError, Result};
use crate::lerobot::check::CheckReport;
use crate::lerobot::read::size_on_disk;
use crate::lerobot::read::{CameraFrames, DatasetSummary, DepthFrames, EpisodeData, EpisodeRow};
use crate::lerobot::write::PARTIAL_SUFFIX;
use crate::rmb::{
    COMPACT_MAIN, FORMAT, FORMAT_COMPACT, GRIPPER_FULL_SCALE, compact_depth_video_name,
    compact_video_name, depth_key, fovy_attribute,
};

/// The TCP force/torque sensor's key (float64 `(T, 6)`): written with every episode since
/// 2026-12-25, checked where present (an older episode lacks it).
pub const WRENCH_KEY: (&str, usize) = ("measured_eef_wrench", crate::frame::WRENCH_DIM);

/// The per-frame keys RMB's loader reads, with their widths (float64, `(T, width)`).
pub const FRAME_KEYS: [(&str, usize); 11] = [
    ("measured_joint_pos", 7),
    ("measured_joint_vel", 7),
    ("measured_gripper_joint_pos", 1),
    ("measured_eef_pose", 7),
    ("command_joint_pos", 7),
    ("command_gripper_joint_pos", 1),
    ("command_eef_pose", 7),
    ("measured_joint_pos_rel", 7),
    ("command_joint_pos_rel", 7),
    ("measured_gripper_joint_pos_rel", 1),
    ("command_gripper_joint_pos_rel", 1),
];

/// The episodes under `root` in RMB's order: `*.rmb` directories and `*.hdf5` files (not
/// `*.rmb.hdf5`), sorted by path.
pub fn episodes(root: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    walk(root, &mut out);
    out.sort();
    out
}

fn walk(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in fs::read_dir(dir).into_iter().flatten().flatten() {
        let p = e.path();
        let name = p.to_string_lossy();
        if p.is_dir() {
            if name.ends_with(".rmb") {
                out.push(p);
            } else {
                walk(&p, out);
            }
        } else if name.ends_with(".hdf5") && !name.ends_with(".rmb.hdf5") {
            out.push(p);
        }
    }
}

/// Whether `root` holds RMB episodes (and no LeRobot `meta/info.json`).
pub fn is_rmb_dir(root: &Path) -> bool {
    !root.join(crate::lerobot::INFO_PATH).exists() && !episodes(root).is_empty()
}

/// One episode's main file and its labels.
struct Opened {
    file: hdf5::File,
    compact: bool,
}

fn open(path: &Path) -> Result<Opened> {
    let compact = path.is_dir();
    let main = if compact {
        path.join(COMPACT_MAIN)
    } else {
        path.to_path_buf()
    };
    let file =
        hdf5::File::open(&main).map_err(|e| DatasetError::invalid(&main, format!("HDF5: {e}")))?;
    Ok(Opened { file, compact })
}

fn text(f: &hdf5::File, name: &str) -> std::result::Result<String, String> {
    let a = f.attr(name).map_err(|_| format!("no attribute {name:?}"))?;
    a.read_scalar::<VarLenUnicode>()
        .map(|s| s.as_str().to_string())
        .map_err(|_| format!("attribute {name:?} is not a string"))
}

fn int(f: &hdf5::File, name: &str) -> Option<i64> {
    f.attr(name).ok()?.read_scalar::<i64>().ok()
}

/// The simulated world's settings (`sim_vary`, `sim_self_contact`, `sim_plastic_set`), when
/// the episode has all three.
fn sim_world(f: &hdf5::File) -> Option<crate::SimWorld> {
    let vary = f.attr("sim_vary").ok()?.read_scalar::<f64>().ok()?;
    let flag = |name: &str| match int(f, name) {
        Some(0) => Some(false),
        Some(1) => Some(true),
        _ => None,
    };
    Some(crate::SimWorld {
        vary,
        physics: dlo_config::WorldConfig {
            self_contact: flag("sim_self_contact")?,
            plastic_set: flag("sim_plastic_set")?,
        },
    })
}

fn texts(f: &hdf5::File, name: &str) -> std::result::Result<Vec<String>, String> {
    let a = f.attr(name).map_err(|_| format!("no attribute {name:?}"))?;
    a.read_1d::<VarLenUnicode>()
        .map(|v| v.iter().map(|s| s.as_str().to_string()).collect())
        .map_err(|_| format!("attribute {name:?} is not a list of strings"))
}

/// Frames per second of `time` (the median step), None under two frames.
fn fps_of(time: &[f64]) -> Option<f64> {
    let mut d: Vec<f64> = time.windows(2).map(|w| w[1] - w[0]).collect();
    if d.is_empty() {
        return None;
    }
    d.sort_by(f64::total_cmp);
    let m = d[d.len() / 2];
    // Rounded to a millionth: the steps are sums of float periods.
    (m > 0.0).then(|| (1e6 / m).round() / 1e6)
}

/// What the RMB episodes under `root` hold: episodes, frames, the rate, per-cell counts and
/// success (from this project's `groove_task`, `material` and `success` attributes).
pub fn summarise(root: &Path) -> Result<DatasetSummary> {
    let paths = episodes(root);
    if paths.is_empty() {
        return Err(DatasetError::invalid(
            root,
            "no RoboManipBaselines episode (*.hdf5 or *.rmb) here",
        ));
    }
    let mut s = DatasetSummary {
        fps: 0.0,
        episodes: 0,
        frames: 0,
        tasks: 0,
        cells: BTreeMap::new(),
        bytes: paths.iter().map(|p| size_on_disk(p)).sum(),
        worlds: BTreeMap::new(),
        depth_episodes: 0,
    };
    let mut tasks = BTreeSet::new();
    for p in &paths {
        let Opened { file, compact } = open(p)?;
        let cameras = texts(&file, "camera_names").unwrap_or_default();
        if cameras.iter().any(|c| has_depth(&file, p, c, compact)) {
            s.depth_episodes += 1;
        }
        let time: Vec<f64> = file
            .dataset("time")
            .and_then(|d| d.read_raw::<f64>())
            .map_err(|e| DatasetError::invalid(p, format!("time: {e}")))?;
        if s.fps == 0.0 {
            s.fps = fps_of(&time).unwrap_or(0.0);
        }
        let cell = (
            text(&file, "groove_task").unwrap_or_else(|_| "?".into()),
            text(&file, "material").unwrap_or_else(|_| "?".into()),
        );
        if let Ok(t) = text(&file, "task_desc") {
            tasks.insert(t);
        }
        let c = s.cells.entry(cell).or_default();
        c.episodes += 1;
        c.frames += time.len();
        match int(&file, "success") {
            Some(1) => {
                c.judged += 1;
                c.succeeded += 1;
            }
            Some(0) => c.judged += 1,
            _ => {}
        }
        *s.worlds
            .entry(crate::lerobot::read::world_of(sim_world(&file).as_ref()))
            .or_default() += 1;
        s.episodes += 1;
        s.frames += time.len();
    }
    s.tasks = tasks.len();
    Ok(s)
}

/// Episode `index` (in RMB's listing order) as the LeRobot reader returns one: times, the
/// measured joints and gripper as the state and the commanded ones as the action (the gripper
/// brought back from RMB's 0–255 to 0–1, as `observation.state` holds it), each camera's frames
/// decoded to RGB, and the labels from the attributes.
pub fn read_episode(root: &Path, index: usize) -> Result<EpisodeData> {
    let paths = episodes(root);
    let path = paths.get(index).ok_or_else(|| {
        DatasetError::invalid(
            root,
            format!(
                "no episode {index}: {} RMB episodes here (`dataset info` lists them)",
                paths.len()
            ),
        )
    })?;
    let Opened { file, compact } = open(path)?;
    let bad = |what: String| DatasetError::invalid(path, what);
    let floats = |key: &str, width: usize| -> Result<Vec<Vec<f32>>> {
        let v: Vec<f64> = file
            .dataset(key)
            .and_then(|d| d.read_raw::<f64>())
            .map_err(|e| bad(format!("{key}: {e}")))?;
        Ok(v.chunks(width)
            .map(|row| {
                let mut r: Vec<f32> = row.iter().map(|&x| x as f32).collect();
                if width == 7 {
                    r[6] /= GRIPPER_FULL_SCALE as f32;
                }
                r
            })
            .collect())
    };
    let time: Vec<f64> = file
        .dataset("time")
        .and_then(|d| d.read_raw::<f64>())
        .map_err(|e| bad(format!("time: {e}")))?;
    let state = floats("measured_joint_pos", 7)?;
    let action = floats("command_joint_pos", 7)?;
    let wrench = match file.dataset(WRENCH_KEY.0) {
        Ok(_) => Some(floats(WRENCH_KEY.0, WRENCH_KEY.1)?),
        Err(_) => None,
    };
    let cameras = texts(&file, "camera_names").map_err(bad)?;
    let mut images = Vec::new();
    let mut depth = Vec::new();
    for cam in &cameras {
        let frames = if compact {
            let (info, frames) = crate::video::read_rgb(&path.join(compact_video_name(cam)))?;
            CameraFrames::Rgb {
                width: info.width,
                height: info.height,
                frames,
            }
        } else {
            let d = file
                .dataset(&format!("{cam}_rgb_image"))
                .map_err(|e| bad(format!("{cam}_rgb_image: {e}")))?;
            let shape = d.shape();
            if shape.len() != 4 {
                return Err(bad(format!("{cam}_rgb_image has shape {shape:?}")));
            }
            let raw = d
                .read_raw::<u8>()
                .map_err(|e| bad(format!("{cam}_rgb_image: {e}")))?;
            let per = shape[1] * shape[2] * 3;
            CameraFrames::Rgb {
                width: shape[2],
                height: shape[1],
                frames: raw.chunks(per.max(1)).map(<[u8]>::to_vec).collect(),
            }
        };
        if frames.len() != time.len() {
            return Err(bad(format!(
                "{cam}: {} frames for {} times",
                frames.len(),
                time.len()
            )));
        }
        images.push((format!("observation.images.{cam}"), frames));
        if let Some(d) = read_depth(&file, path, cam, compact)? {
            if d.frames.len() != time.len() {
                return Err(bad(format!(
                    "{cam}: {} depth frames for {} times",
                    d.frames.len(),
                    time.len()
                )));
            }
            depth.push((cam.clone(), d));
        }
    }
    let n = time.len() as i64;
    let row = EpisodeRow {
        index: index as i64,
        tasks: text(&file, "task_desc").into_iter().collect(),
        length: n,
        from: 0,
        to: n,
        data_chunk: 0,
        data_file: 0,
        material: text(&file, "material").ok(),
        groove_task: text(&file, "groove_task").ok(),
        seed: int(&file, "seed"),
        source: text(&file, "source").ok(),
        success: match int(&file, "success") {
            Some(1) => Some(true),
            Some(0) => Some(false),
            _ => None,
        },
        sim: sim_world(&file),
        videos: Vec::new(),
        file: path.clone(),
    };
    Ok(EpisodeData {
        row,
        timestamps: time.iter().map(|&t| t as f32).collect(),
        state,
        action,
        wrench,
        images,
        depth,
    })
}

/// Whether the episode at `path` recorded `cam`'s depth: its depth video beside a `.rmb`
/// directory's main file, its depth key inside a single-file episode.
fn has_depth(file: &hdf5::File, path: &Path, cam: &str, compact: bool) -> bool {
    if compact {
        path.join(compact_depth_video_name(cam)).exists()
    } else {
        file.dataset(&depth_key(cam)).is_ok()
    }
}

/// `cam`'s depth maps in metres, if the episode recorded them: a single-file episode's float32
/// `<cam>_depth_image` as stored, a `.rmb` directory's depth video as RMB reads it (its
/// millimetres × 1e-3).
fn read_depth(
    file: &hdf5::File,
    path: &Path,
    cam: &str,
    compact: bool,
) -> Result<Option<DepthFrames>> {
    let bad = |what: String| DatasetError::invalid(path, what);
    let fovy_degrees = file
        .attr(&fovy_attribute(cam))
        .and_then(|a| a.read_scalar::<f64>())
        .ok();
    if compact {
        let video = path.join(compact_depth_video_name(cam));
        if !video.exists() {
            return Ok(None);
        }
        let (info, mm) = crate::video::read_depth_mm(&video)?;
        return Ok(Some(DepthFrames {
            width: info.width,
            height: info.height,
            fovy_degrees,
            frames: mm
                .iter()
                .map(|f| f.iter().map(|&d| (d as f64 * 1e-3) as f32).collect())
                .collect(),
        }));
    }
    let key = depth_key(cam);
    let Ok(d) = file.dataset(&key) else {
        return Ok(None);
    };
    let shape = d.shape();
    if shape.len() != 3 {
        return Err(bad(format!(
            "{key} has shape {shape:?}; RMB's is (T, H, W)"
        )));
    }
    let raw = d
        .read_raw::<f32>()
        .map_err(|e| bad(format!("{key}: {e}")))?;
    let per = (shape[1] * shape[2]).max(1);
    Ok(Some(DepthFrames {
        width: shape[2],
        height: shape[1],
        fovy_degrees,
        frames: raw.chunks(per).map(<[f32]>::to_vec).collect(),
    }))
}

/// Checks every RMB episode under `root`; every broken invariant is a line of the report.
pub fn check(root: &Path) -> Result<CheckReport> {
    let paths = episodes(root);
    let mut r = CheckReport::default();
    if paths.is_empty() {
        r.problems.push(format!(
            "{}: no RoboManipBaselines episode (*.hdf5 or *.rmb)",
            root.display()
        ));
    }
    for p in &paths {
        check_episode(p, &mut r);
        r.episodes += 1;
    }
    for p in leftovers(root) {
        r.problems.push(format!(
            "{}: left by an interrupted collection; remove it",
            p.display()
        ));
    }
    Ok(r)
}

fn leftovers(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for e in fs::read_dir(dir).into_iter().flatten().flatten() {
        let p = e.path();
        if p.to_string_lossy().ends_with(PARTIAL_SUFFIX) {
            out.push(p);
        } else if p.is_dir() && !p.to_string_lossy().ends_with(".rmb") {
            out.extend(leftovers(&p));
        }
    }
    out.sort();
    out
}

/// Checks `cam`'s depth images where the episode has them: a single-file episode's float32
/// `(T, H, W)` of finite, non-negative metres, a `.rmb` directory's lossless 4:4:4 H.264 video
/// of T frames; either with the camera's field of view beside it, as RMB writes it.
fn check_depth(
    file: &hdf5::File,
    path: &Path,
    cam: &str,
    compact: bool,
    t: usize,
    r: &mut CheckReport,
) {
    let at = |what: String| format!("{}: {what}", path.display());
    let key = depth_key(cam);
    let video = path.join(compact_depth_video_name(cam));
    if compact && file.dataset(&key).is_ok() {
        r.problems.push(at(format!(
            "{key} inside {COMPACT_MAIN}: the .rmb layout keeps depth in videos"
        )));
    }
    let present = has_depth(file, path, cam, compact);
    let fovy = fovy_attribute(cam);
    if !present {
        if file.attr(&fovy).is_ok() {
            r.problems.push(at(format!(
                "{fovy} without {cam}'s depth images (RMB writes the two together)"
            )));
        }
        return;
    }
    match file.attr(&fovy).and_then(|a| a.read_scalar::<f64>()) {
        Ok(f) if f > 0.0 && f < 180.0 => {}
        Ok(f) => r
            .problems
            .push(at(format!("{fovy} is {f}, not a field of view in degrees"))),
        Err(_) => r.problems.push(at(format!(
            "no float attribute {fovy:?}: RMB keeps each depth camera's vertical field of view"
        ))),
    }
    if compact {
        match crate::video::probe(&video) {
            Ok(info) if info.pix_fmt != "yuv444p" => r.problems.push(format!(
                "{}: {} frames; RMB's depth videos are lossless yuv444p (videoio's uint16save)",
                video.display(),
                info.pix_fmt
            )),
            Ok(info) if info.timestamps.len() == t => r.depth_images += t,
            Ok(info) => r.problems.push(format!(
                "{}: {} frames for an episode of {t}",
                video.display(),
                info.timestamps.len()
            )),
            Err(e) => r.problems.push(e.to_string()),
        }
        return;
    }
    let d = file.dataset(&key).expect("present");
    let s = d.shape();
    let is_f32 = matches!(
        d.dtype().and_then(|t| t.to_descriptor()),
        Ok(TypeDescriptor::Float(FloatSize::U4))
    );
    if !is_f32 || s.len() != 3 || s[0] != t {
        r.problems.push(at(format!(
            "{key} is {:?} {s:?}; RMB reads float32 ({t}, H, W) metres",
            d.dtype().and_then(|t| t.to_descriptor()).ok()
        )));
        return;
    }
    match d.read_raw::<f32>() {
        Ok(v) => match v.iter().position(|z| !(z.is_finite() && *z >= 0.0)) {
            Some(i) => r.problems.push(at(format!(
                "{key} frame {} holds {} (a depth is metres, 0 for no return)",
                i / (s[1] * s[2]).max(1),
                v[i]
            ))),
            None => r.depth_images += t,
        },
        Err(e) => r.problems.push(at(format!("{key}: {e}"))),
    }
}

fn check_episode(path: &Path, r: &mut CheckReport) {
    let at = |what: String| format!("{}: {what}", path.display());
    let Opened { file, compact } = match open(path) {
        Ok(o) => o,
        Err(e) => {
            r.problems.push(e.to_string());
            return;
        }
    };
    for name in [
        "demo_name",
        "task_desc",
        "version",
        "env",
        "format",
        "material",
        "groove_task",
    ] {
        if let Err(e) = text(&file, name) {
            r.problems.push(at(e));
        }
    }
    let want = if compact { FORMAT_COMPACT } else { FORMAT };
    if let Ok(f) = text(&file, "format")
        && f != want
    {
        r.problems.push(at(format!(
            "format {f:?} in a {} episode (RMB's loader expects {want:?})",
            if compact { ".rmb" } else { ".hdf5" }
        )));
    }
    if int(&file, "world_idx").is_none() {
        r.problems
            .push(at("no integer attribute \"world_idx\"".into()));
    }
    let sim_keys = ["sim_vary", "sim_self_contact", "sim_plastic_set"];
    match sim_world(&file) {
        Some(w) => r.problems.extend(w.problem().map(at)),
        None if sim_keys.iter().any(|k| file.attr(k).is_ok()) => r.problems.push(at(format!(
            "the simulated world's attributes {sim_keys:?} are there only in part, or not as \
             a float and two 0-or-1 integers"
        ))),
        _ => {}
    }
    let cameras = match texts(&file, "camera_names") {
        Ok(c) if !c.is_empty() => c,
        Ok(_) => {
            r.problems.push(at("camera_names is empty".into()));
            Vec::new()
        }
        Err(e) => {
            r.problems.push(at(e));
            Vec::new()
        }
    };
    let is_f64 = |d: &hdf5::Dataset| {
        matches!(
            d.dtype().and_then(|t| t.to_descriptor()),
            Ok(TypeDescriptor::Float(FloatSize::U8))
        )
    };
    let time = match file.dataset("time") {
        Ok(d) if is_f64(&d) && d.ndim() == 1 => d.read_raw::<f64>().unwrap_or_default(),
        _ => {
            r.problems
                .push(at("no float64 (T,) dataset \"time\"".into()));
            return;
        }
    };
    let t = time.len();
    if t == 0 || time.windows(2).any(|w| w[1] <= w[0]) {
        r.problems.push(at(format!(
            "time ({t} frames) must be non-empty and increasing"
        )));
    }
    let wrench = file.dataset(WRENCH_KEY.0).is_ok().then_some(WRENCH_KEY);
    for (key, width) in FRAME_KEYS.into_iter().chain(wrench) {
        let Ok(d) = file.dataset(key) else {
            r.problems.push(at(format!("no dataset {key:?}")));
            continue;
        };
        if !is_f64(&d) || d.shape() != [t, width] {
            r.problems.push(at(format!(
                "{key} is {:?} {:?}; RMB reads float64 ({t}, {width})",
                d.dtype().and_then(|t| t.to_descriptor()).ok(),
                d.shape()
            )));
            continue;
        }
        let v = d.read_raw::<f64>().unwrap_or_default();
        if let Some(i) = v.iter().position(|x| !x.is_finite()) {
            r.problems.push(at(format!(
                "{key} frame {} holds a non-finite value",
                i / width
            )));
        }
        if key == "measured_joint_pos" || key == "command_joint_pos" {
            let gripper: Vec<f64> = v.chunks(width).map(|row| row[6]).collect();
            if gripper
                .iter()
                .any(|&g| !(0.0..=GRIPPER_FULL_SCALE).contains(&g))
            {
                r.problems.push(at(format!(
                    "{key}: a gripper value outside 0–255 (RMB's Robotiq register units, never \
                     0–1)"
                )));
            }
            // A gripper that moved but never passed 1 was written as a 0–1 fraction.
            let max = gripper.iter().copied().fold(0.0, f64::max);
            if max > 0.0 && max <= 1.0 {
                r.problems.push(at(format!(
                    "{key}: the gripper never exceeds {max}: a 0–1 fraction where RMB expects \
                     the Robotiq register units, 0–255"
                )));
            }
        }
    }
    for cam in &cameras {
        let key = format!("{cam}_rgb_image");
        if compact {
            if file.dataset(&key).is_ok() {
                r.problems.push(at(format!(
                    "{key} inside {COMPACT_MAIN}: the .rmb layout keeps the images in videos"
                )));
            }
            let video = path.join(compact_video_name(cam));
            match crate::video::probe(&video) {
                Ok(info) if info.timestamps.len() == t => r.images += t,
                Ok(info) => r.problems.push(format!(
                    "{}: {} frames for an episode of {t}",
                    video.display(),
                    info.timestamps.len()
                )),
                Err(e) => r.problems.push(e.to_string()),
            }
        } else {
            let ok = file.dataset(&key).ok().filter(|d| {
                let s = d.shape();
                s.len() == 4
                    && s[0] == t
                    && s[3] == 3
                    && matches!(
                        d.dtype().and_then(|t| t.to_descriptor()),
                        Ok(TypeDescriptor::Unsigned(IntSize::U1))
                    )
            });
            match ok {
                // Read whole: a chunk that does not decompress fails here, not in training.
                Some(d) => match d.read_raw::<u8>() {
                    Ok(_) => r.images += t,
                    Err(e) => r.problems.push(at(format!("{key}: {e}"))),
                },
                None => r.problems.push(at(format!(
                    "{key}: RMB reads uint8 ({t}, H, W, 3) images here"
                ))),
            }
        }
        check_depth(&file, path, cam, compact, t, r);
    }
    r.frames += t;
}
