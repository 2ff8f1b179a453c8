//! RoboManipBaselines episodes in either of RMB's two layouts, with the keys, shapes, dtypes and
//! root attributes its trainer reads:
//!
//! - [`RmbLayout::SingleHdf5`] (`RmbData-SingleHDF5`): one `.hdf5` file per episode, the images
//!   inside it (`<camera>_rgb_image`, `(T, H, W, 3)` uint8, chunked one frame per chunk and
//!   deflated; h5py reads that transparently). RMB's diffusion-policy loader requires them at
//!   its `image_size`, 320×240 by default, because it resizes only the videos of the other
//!   layout.
//! - [`RmbLayout::Compact`] (`RmbData-Compact`, RMB's default): one `.rmb` directory per
//!   episode, `main.rmb.hdf5` with everything but the images, and one H.264 video per camera
//!   (`<camera>_rgb_image.rmb.mp4`, written as RMB's `videoio` writes it, see [`crate::video`]).
//!   RMB reads the videos by frame index and resizes them to its `image_size`, so any even size
//!   serves.
//!
//! Every key is a float64 array with time on its first axis, as RMB's own data manager writes
//! them; the gripper is in the Robotiq register units RMB's UR5e environments use (0 open …
//! 255 closed), never 0–1.
//!
//! An episode is written to a `.partial` file or directory named by its seed while it is taken,
//! and renamed to its place in the collection (`NAME.hdf5`, `NAME.rmb`) when it is committed;
//! one never committed (discarded, or the process killed) leaves no `.hdf5` or `.rmb` behind,
//! and RMB's file listing ignores the partial one.

use std::fs;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use hdf5::types::VarLenUnicode;
use ndarray::{Array1, Array2, ArrayView3};

use crate::error::{DatasetError, Result};
use crate::frame::{EpisodeMeta, FrameData, STATE_DIM, STATE_NAMES, WRENCH_DIM, WRENCH_NAMES};
use crate::lerobot::read::size_on_disk;
use crate::video::{Profile, VideoWriter};

/// The Robotiq position register's full scale: RMB stores the gripper as 0 (open) … 255.
pub const GRIPPER_FULL_SCALE: f64 = 255.0;
/// The RMB release whose layout this follows (its `__version__`).
pub const RMB_VERSION: &str = "3.0.0";
/// The single-file layout's name, as RMB writes it into `format`.
pub const FORMAT: &str = "RmbData-SingleHDF5";
/// The directory layout's name, as RMB writes it into `format`.
pub const FORMAT_COMPACT: &str = "RmbData-Compact";
/// The HDF5 file inside a `.rmb` directory.
pub const COMPACT_MAIN: &str = "main.rmb.hdf5";

/// Which of RMB's two episode layouts a collection is written in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RmbLayout {
    /// One `.hdf5` file per episode, the images inside.
    SingleHdf5,
    /// One `.rmb` directory per episode: `main.rmb.hdf5` and an H.264 video per camera.
    Compact,
}

impl RmbLayout {
    /// The layout's name, as RMB writes it into the `format` attribute.
    pub fn format_name(self) -> &'static str {
        match self {
            RmbLayout::SingleHdf5 => FORMAT,
            RmbLayout::Compact => FORMAT_COMPACT,
        }
    }

    /// The extension of an episode in this layout (RMB tells the layouts apart by it).
    pub fn extension(self) -> &'static str {
        match self {
            RmbLayout::SingleHdf5 => "hdf5",
            RmbLayout::Compact => "rmb",
        }
    }
}

/// The video of `camera` inside a `.rmb` directory, named as RMB's data manager names it.
pub fn compact_video_name(camera: &str) -> String {
    format!("{}_rgb_image.rmb.mp4", camera.to_lowercase())
}

/// The depth video of `camera` inside a `.rmb` directory, named as RMB's data manager names it.
pub fn compact_depth_video_name(camera: &str) -> String {
    format!("{}_depth_image.rmb.mp4", camera.to_lowercase())
}

/// The key of `camera`'s depth images (float32 `(T, H, W)`, m) in a single-file episode.
pub fn depth_key(camera: &str) -> String {
    format!("{}_depth_image", camera.to_lowercase())
}

/// The root attribute with `camera`'s vertical field of view (float64, degrees), which RMB
/// writes beside every depth stream (a point cloud is made from the depth and it).
pub fn fovy_attribute(camera: &str) -> String {
    format!("{}_depth_image_fovy", camera.to_lowercase())
}

/// How a collection's episodes are named and what they hold.
#[derive(Debug, Clone, PartialEq)]
pub struct RmbSpec {
    /// Camera names, in the order of a frame's images.
    pub cameras: Vec<String>,
    /// Image width, pixels.
    pub width: usize,
    /// Image height, pixels.
    pub height: usize,
    /// `demo_name` (RMB: the environment's name without `Env`).
    pub demo_name: String,
    /// `env`.
    pub env: String,
    /// The episodes' layout.
    pub layout: RmbLayout,
    /// Frames per second (the videos' rate in the compact layout).
    pub fps: u32,
    /// Whether every camera's depth is recorded too, and if so each camera's vertical field
    /// of view, degrees, in camera order (RMB records depth with every camera; nothing here
    /// trains on it, so a collection asks for it).
    pub depth_fovy: Option<Vec<f64>>,
}

/// What one frame adds for RMB beyond the common [`FrameData`].
#[derive(Debug, Clone, Copy)]
pub struct RmbFrame<'a> {
    /// The common frame (joints and gripper, commanded joints and gripper, images).
    pub frame: FrameData<'a>,
    /// Time since the episode's start, s.
    pub time: f64,
    /// Measured joint velocities, rad/s.
    pub joint_velocity: [f64; 6],
    /// Measured TCP pose: x, y, z (m), qw, qx, qy, qz.
    pub measured_eef: [f64; 7],
    /// Commanded TCP pose (forward kinematics of the commanded joints), same layout.
    pub command_eef: [f64; 7],
}

/// A directory of RMB episodes being written.
#[derive(Debug)]
pub struct RmbWriter {
    root: PathBuf,
    spec: RmbSpec,
    episodes: usize,
    frames: usize,
}

/// Where an episode's images go as they arrive.
#[derive(Debug)]
enum Images {
    /// Datasets of the episode's HDF5 file (single-file layout).
    Inside(Vec<hdf5::Dataset>),
    /// One encoder per camera (compact layout).
    Videos(Vec<VideoWriter>),
}

impl Images {
    fn cameras(&self) -> usize {
        match self {
            Images::Inside(d) => d.len(),
            Images::Videos(v) => v.len(),
        }
    }
}

/// One episode being taken: its partial file (or directory) is open, its images already in it.
#[derive(Debug)]
pub struct RmbEpisode {
    meta: EpisodeMeta,
    /// The partial file (single-file layout) or directory (compact).
    partial: PathBuf,
    /// Until the commit (or the drop): whether the partial file or directory is this
    /// episode's to remove.
    uncommitted: bool,
    /// The single-file layout's open file (the compact layout writes its main file at the
    /// commit).
    file: Option<hdf5::File>,
    images: Images,
    /// Where the depth images go (none: depth is not recorded).
    depths: Images,
    width: usize,
    height: usize,
    time: Vec<f64>,
    measured: Vec<[f64; STATE_DIM]>,
    velocity: Vec<[f64; 6]>,
    command: Vec<[f64; STATE_DIM]>,
    measured_eef: Vec<[f64; 7]>,
    command_eef: Vec<[f64; 7]>,
    wrench: Vec<[f64; WRENCH_DIM]>,
}

/// What committing an RMB episode wrote.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CommittedRmb {
    /// Its index in this collection.
    pub index: usize,
    /// Its frames.
    pub frames: usize,
    /// The file (single-file layout) or directory (compact).
    pub path: PathBuf,
    /// Its size on disk, every file of a directory counted.
    pub bytes: u64,
}

fn h5(path: &Path, e: hdf5::Error) -> DatasetError {
    DatasetError::invalid(path, format!("HDF5: {e}"))
}

impl RmbWriter {
    /// A new collection at `root` (created; refused if it exists and is not empty).
    pub fn create(root: &Path, spec: RmbSpec) -> Result<Self> {
        crate::error::create_empty_dir(root)?;
        Ok(Self {
            root: root.to_path_buf(),
            spec,
            episodes: 0,
            frames: 0,
        })
    }

    /// Episodes committed so far.
    pub fn episodes(&self) -> usize {
        self.episodes
    }

    /// Frames committed so far.
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// The file the next committed episode of `meta` gets: the collection's order first, so
    /// that a sorted listing (RMB's) follows it.
    fn path_of(&self, meta: &EpisodeMeta) -> PathBuf {
        self.root.join(format!(
            "{}_{:03}_{}_{}.{}",
            self.spec.demo_name,
            self.episodes,
            meta.task.name(),
            meta.material.name(),
            self.spec.layout.extension(),
        ))
    }

    /// Starts an episode: its partial file is created with its image datasets (single-file
    /// layout), or its partial directory with its main file and one video encoder per camera
    /// (compact).
    pub fn episode(&self, meta: EpisodeMeta) -> Result<RmbEpisode> {
        // Named by the episode's seed, not its place: several may be taken at once, and which
        // are committed (their place) is decided after.
        let layout = self.spec.layout;
        let partial = self.root.join(format!(
            "{}_{}_{}_seed{}.{}{}",
            self.spec.demo_name,
            meta.task.name(),
            meta.material.name(),
            meta.seed,
            layout.extension(),
            crate::lerobot::write::PARTIAL_SUFFIX
        ));
        let (w, h) = (self.spec.width, self.spec.height);
        let (file, images, depths) = match layout {
            RmbLayout::SingleHdf5 => {
                let file = hdf5::File::create(&partial).map_err(|e| h5(&partial, e))?;
                let mut images = Vec::new();
                for cam in &self.spec.cameras {
                    let mut b = file.new_dataset::<u8>().chunk((1, h, w, 3));
                    if hdf5::filters::deflate_available() {
                        b = b.deflate(1);
                    }
                    let b = b.shape((0.., h, w, 3));
                    images.push(
                        b.create(format!("{}_rgb_image", cam.to_lowercase()).as_str())
                            .map_err(|e| h5(&partial, e))?,
                    );
                }
                let mut depths = Vec::new();
                if self.spec.depth_fovy.is_some() {
                    for cam in &self.spec.cameras {
                        // Byte-shuffled before deflating: a float's exponent bytes vary
                        // little over a depth map, and grouped they compress (h5py reads both
                        // filters transparently).
                        let mut b = file.new_dataset::<f32>().chunk((1, h, w));
                        if hdf5::filters::deflate_available() {
                            b = b.shuffle().deflate(1);
                        }
                        depths.push(
                            b.shape((0.., h, w))
                                .create(depth_key(cam).as_str())
                                .map_err(|e| h5(&partial, e))?,
                        );
                    }
                }
                (Some(file), Images::Inside(images), Images::Inside(depths))
            }
            RmbLayout::Compact => {
                // A leftover of a killed run with this seed is the same episode's, never
                // committed: it is replaced.
                let _ = fs::remove_dir_all(&partial);
                fs::create_dir(&partial).map_err(|e| DatasetError::io(&partial, e))?;
                // The main file is written whole at the commit: nothing of it is open while the
                // episode is taken (a process spawned meanwhile could inherit it, see
                // `video`).
                let started = (|| {
                    let videos = self
                        .spec
                        .cameras
                        .iter()
                        .map(|cam| {
                            let path = partial.join(compact_video_name(cam));
                            VideoWriter::create(&path, w, h, self.spec.fps, Profile::Rmb)
                        })
                        .collect::<Result<Vec<_>>>()?;
                    let depths = match self.spec.depth_fovy {
                        Some(_) => self
                            .spec
                            .cameras
                            .iter()
                            .map(|cam| {
                                let path = partial.join(compact_depth_video_name(cam));
                                VideoWriter::create(&path, w, h, self.spec.fps, Profile::RmbDepth)
                            })
                            .collect::<Result<Vec<_>>>()?,
                        None => Vec::new(),
                    };
                    Ok::<_, DatasetError>((None, Images::Videos(videos), Images::Videos(depths)))
                })();
                if started.is_err() {
                    let _ = fs::remove_dir_all(&partial);
                }
                started?
            }
        };
        Ok(RmbEpisode {
            meta,
            partial,
            uncommitted: true,
            file,
            images,
            depths,
            width: w,
            height: h,
            time: Vec::new(),
            measured: Vec::new(),
            velocity: Vec::new(),
            command: Vec::new(),
            measured_eef: Vec::new(),
            command_eef: Vec::new(),
            wrench: Vec::new(),
        })
    }

    /// Writes the episode's arrays and attributes, closes its file and renames it into place.
    pub fn commit(&mut self, mut ep: RmbEpisode) -> Result<CommittedRmb> {
        let n = ep.len();
        if n == 0 {
            return Err(DatasetError::Frame {
                frame: 0,
                what: "the episode has no frame; an empty episode is not written".into(),
            });
        }
        // From here the commit removes the partial episode if it fails.
        ep.uncommitted = false;
        let p = ep.partial.clone();
        let images = std::mem::replace(&mut ep.images, Images::Inside(Vec::new()));
        let depths = std::mem::replace(&mut ep.depths, Images::Inside(Vec::new()));
        let file = ep.file.take();
        let result = (|| {
            for streams in [images, depths] {
                let Images::Videos(videos) = streams else {
                    continue;
                };
                for v in videos {
                    let path = v.path().to_path_buf();
                    let frames = v.finish()?;
                    if frames != n {
                        return Err(DatasetError::invalid(
                            path,
                            format!("{frames} video frames for an episode of {n}"),
                        ));
                    }
                }
            }
            let (main, file) = match file {
                Some(f) => (p.clone(), f),
                None => {
                    let main = p.join(COMPACT_MAIN);
                    let f = hdf5::File::create(&main).map_err(|e| h5(&main, e))?;
                    (main, f)
                }
            };
            write_arrays(&file, &ep, &main)?;
            write_attributes(&file, &ep.meta, &self.spec, &main)?;
            file.flush().map_err(|e| h5(&main, e))?;
            Ok::<_, DatasetError>(())
        })();
        if let Err(e) = result {
            remove_partial(&p);
            return Err(e);
        }
        let path = self.path_of(&ep.meta);
        fs::rename(&p, &path).map_err(|e| DatasetError::io(&path, e))?;
        let bytes = size_on_disk(&path);
        let index = self.episodes;
        self.episodes += 1;
        self.frames += n;
        Ok(CommittedRmb {
            index,
            frames: n,
            path,
            bytes,
        })
    }
}

impl RmbEpisode {
    /// Frames taken so far.
    pub fn len(&self) -> usize {
        self.time.len()
    }

    /// No frame yet.
    pub fn is_empty(&self) -> bool {
        self.time.is_empty()
    }

    /// Sets whether the success test passed.
    pub fn set_success(&mut self, success: Option<bool>) {
        self.meta.success = success;
    }

    /// Adds a frame (its images written to the file at once). A frame with a non-finite value
    /// or images of another count or size is refused, and nothing is added.
    pub fn push(&mut self, f: &RmbFrame) -> Result<()> {
        let k = self.len();
        let bad = |what: String| DatasetError::Frame { frame: k, what };
        let fr = &f.frame;
        let named = |what: &str, v: &[f64], names: Option<&[&str]>| {
            v.iter().position(|x| !x.is_finite()).map(|i| {
                let name = names.map_or(String::new(), |n| format!(" ({})", n[i]));
                bad(format!(
                    "{what} element {i}{name} is {}: a frame with a non-finite value is never written",
                    v[i]
                ))
            })
        };
        if let Some(e) = [
            named("state", &fr.state, Some(&STATE_NAMES)),
            named("action", &fr.action, Some(&STATE_NAMES)),
            named("wrench", &fr.wrench, Some(&WRENCH_NAMES)),
            named("joint velocity", &f.joint_velocity, None),
            named("measured TCP pose", &f.measured_eef, None),
            named("commanded TCP pose", &f.command_eef, None),
            named("time", &[f.time], None),
        ]
        .into_iter()
        .flatten()
        .next()
        {
            return Err(e);
        }
        if fr.images.len() != self.images.cameras() {
            return Err(bad(format!(
                "{} images for {} cameras",
                fr.images.len(),
                self.images.cameras()
            )));
        }
        for (c, img) in fr.images.iter().enumerate() {
            if img.width != self.width
                || img.height != self.height
                || img.rgb.len() != self.width * self.height * 3
            {
                return Err(bad(format!(
                    "camera {c}: a {}×{} image for a dataset of {}×{}",
                    img.width, img.height, self.width, self.height
                )));
            }
        }
        let depth_wanted = self.depths.cameras() > 0;
        if depth_wanted {
            for (c, img) in fr.images.iter().enumerate() {
                let Some(d) = img.depth else {
                    return Err(bad(format!(
                        "camera {c}: no depth image, and this collection records depth"
                    )));
                };
                if d.len() != self.width * self.height {
                    return Err(bad(format!(
                        "camera {c}: {} depths for a {}×{} image",
                        d.len(),
                        self.width,
                        self.height
                    )));
                }
                // A camera reports "no return" as 0; a non-finite or negative depth is a
                // fault upstream, refused rather than stored as 0.
                if let Some(i) = d.iter().position(|z| !(z.is_finite() && *z >= 0.0)) {
                    return Err(bad(format!(
                        "camera {c}: depth at pixel {i} is {}: a depth is a distance in metres, \
                         0 for no return",
                        d[i]
                    )));
                }
            }
        }
        match &mut self.images {
            Images::Inside(datasets) => {
                for (ds, img) in datasets.iter().zip(fr.images) {
                    let view = ArrayView3::from_shape((self.height, self.width, 3), img.rgb)
                        .expect("the size was checked");
                    ds.resize((k + 1, self.height, self.width, 3))
                        .and_then(|_| ds.write_slice(view, (k, .., .., ..)))
                        .map_err(|e| h5(&self.partial, e))?;
                }
            }
            Images::Videos(videos) => {
                // A camera's stream that fails leaves the episode unusable: the caller
                // discards it (its partial directory goes with it).
                for (v, img) in videos.iter_mut().zip(fr.images) {
                    v.push(img.rgb)?;
                }
            }
        }
        match &mut self.depths {
            Images::Inside(datasets) => {
                for (ds, img) in datasets.iter().zip(fr.images) {
                    let d = img.depth.expect("checked above");
                    let view = ndarray::ArrayView2::from_shape((self.height, self.width), d)
                        .expect("the size was checked");
                    ds.resize((k + 1, self.height, self.width))
                        .and_then(|_| ds.write_slice(view, (k, .., ..)))
                        .map_err(|e| h5(&self.partial, e))?;
                }
            }
            Images::Videos(videos) => {
                for (v, img) in videos.iter_mut().zip(fr.images) {
                    v.push_depth(img.depth.expect("checked above"))?;
                }
            }
        }
        let registers = |mut v: [f64; STATE_DIM]| {
            v[STATE_DIM - 1] *= GRIPPER_FULL_SCALE;
            v
        };
        self.time.push(f.time);
        self.measured.push(registers(fr.state));
        self.command.push(registers(fr.action));
        self.velocity.push(f.joint_velocity);
        self.measured_eef.push(f.measured_eef);
        self.command_eef.push(f.command_eef);
        self.wrench.push(fr.wrench);
        Ok(())
    }
}

impl Drop for RmbEpisode {
    /// An episode dropped without being committed leaves nothing behind.
    fn drop(&mut self) {
        if self.uncommitted {
            // The encoders are stopped and the file closed before they are removed.
            self.images = Images::Inside(Vec::new());
            self.depths = Images::Inside(Vec::new());
            drop(self.file.take());
            remove_partial(&self.partial);
        }
    }
}

/// Removes an uncommitted episode: its partial file, or its partial directory.
fn remove_partial(p: &Path) {
    if p.is_dir() {
        let _ = fs::remove_dir_all(p);
    } else {
        let _ = fs::remove_file(p);
    }
}

fn table<const D: usize>(rows: &[[f64; D]]) -> Array2<f64> {
    Array2::from_shape_fn((rows.len(), D), |(t, i)| rows[t][i])
}

/// Each row minus the one before (zero for the first), as RMB's `*_rel` keys.
fn relative<const D: usize>(rows: &[[f64; D]]) -> Array2<f64> {
    Array2::from_shape_fn((rows.len(), D), |(t, i)| {
        if t == 0 {
            0.0
        } else {
            rows[t][i] - rows[t - 1][i]
        }
    })
}

fn write_arrays(file: &hdf5::File, ep: &RmbEpisode, p: &Path) -> Result<()> {
    let put = |name: &str, a: ndarray::ArrayViewD<f64>| {
        file.new_dataset_builder()
            .with_data(a)
            .create(name)
            .map(|_| ())
            .map_err(|e| h5(p, e))
    };
    let g = STATE_DIM - 1;
    let gripper =
        |rows: &[[f64; STATE_DIM]]| -> Vec<[f64; 1]> { rows.iter().map(|r| [r[g]]).collect() };
    let with_velocity_gripper: Vec<[f64; STATE_DIM]> = ep
        .velocity
        .iter()
        .map(|v| {
            let mut r = [0.0; STATE_DIM];
            r[..6].copy_from_slice(v);
            r
        })
        .collect();
    put("time", Array1::from(ep.time.clone()).into_dyn().view())?;
    put("measured_joint_pos", table(&ep.measured).into_dyn().view())?;
    // RMB's UR5e environments report the gripper's velocity as 0.
    put(
        "measured_joint_vel",
        table(&with_velocity_gripper).into_dyn().view(),
    )?;
    put(
        "measured_gripper_joint_pos",
        table(&gripper(&ep.measured)).into_dyn().view(),
    )?;
    put(
        "measured_eef_pose",
        table(&ep.measured_eef).into_dyn().view(),
    )?;
    // RMB's UR5e environments record the TCP force/torque sensor (`getActualTCPForce`).
    put("measured_eef_wrench", table(&ep.wrench).into_dyn().view())?;
    put("command_joint_pos", table(&ep.command).into_dyn().view())?;
    put(
        "command_gripper_joint_pos",
        table(&gripper(&ep.command)).into_dyn().view(),
    )?;
    put("command_eef_pose", table(&ep.command_eef).into_dyn().view())?;
    put(
        "measured_joint_pos_rel",
        relative(&ep.measured).into_dyn().view(),
    )?;
    put(
        "command_joint_pos_rel",
        relative(&ep.command).into_dyn().view(),
    )?;
    put(
        "measured_gripper_joint_pos_rel",
        relative(&gripper(&ep.measured)).into_dyn().view(),
    )?;
    put(
        "command_gripper_joint_pos_rel",
        relative(&gripper(&ep.command)).into_dyn().view(),
    )?;
    Ok(())
}

fn write_attributes(file: &hdf5::File, meta: &EpisodeMeta, spec: &RmbSpec, p: &Path) -> Result<()> {
    let text = |name: &str, value: &str| -> Result<()> {
        let v = VarLenUnicode::from_str(value)
            .map_err(|e| DatasetError::invalid(p, format!("{name}: {e}")))?;
        file.new_attr::<VarLenUnicode>()
            .shape(())
            .create(name)
            .and_then(|a| a.write_scalar(&v))
            .map_err(|e| h5(p, e))
    };
    let texts = |name: &str, values: &[String]| -> Result<()> {
        let v: Vec<VarLenUnicode> = values
            .iter()
            .map(|s| {
                VarLenUnicode::from_str(s)
                    .map_err(|e| DatasetError::invalid(p, format!("{name}: {e}")))
            })
            .collect::<Result<_>>()?;
        file.new_attr::<VarLenUnicode>()
            .shape(v.len())
            .create(name)
            .and_then(|a| a.write(&Array1::from(v)))
            .map_err(|e| h5(p, e))
    };
    let int = |name: &str, v: i64| -> Result<()> {
        file.new_attr::<i64>()
            .shape(())
            .create(name)
            .and_then(|a| a.write_scalar(&v))
            .map_err(|e| h5(p, e))
    };
    text("demo_name", &spec.demo_name)?;
    text("task_desc", &meta.task_string())?;
    text("version", RMB_VERSION)?;
    text("env", &spec.env)?;
    // RMB's world index names the environment's variation; here the seed of the start's draw.
    int("world_idx", meta.seed as i64)?;
    let cams: Vec<String> = spec.cameras.iter().map(|c| c.to_lowercase()).collect();
    texts("camera_names", &cams)?;
    texts("rgb_tactile_names", &[])?;
    texts("pointcloud_camera_names", &[])?;
    text("format", spec.layout.format_name())?;
    if let Some(fovy) = &spec.depth_fovy {
        for (cam, f) in spec.cameras.iter().zip(fovy) {
            file.new_attr::<f64>()
                .shape(())
                .create(fovy_attribute(cam).as_str())
                .and_then(|a| a.write_scalar(f))
                .map_err(|e| h5(p, e))?;
        }
    }
    // This project's labels.
    text("material", meta.material.name())?;
    text("groove_task", meta.task.name())?;
    text("source", &meta.source)?;
    int("seed", meta.seed as i64)?;
    int("success", meta.success.map_or(-1, i64::from))?;
    if let Some(w) = meta.sim {
        file.new_attr::<f64>()
            .shape(())
            .create("sim_vary")
            .and_then(|a| a.write_scalar(&w.vary))
            .map_err(|e| h5(p, e))?;
        int("sim_self_contact", i64::from(w.physics.self_contact))?;
        int("sim_plastic_set", i64::from(w.physics.plastic_set))?;
    }
    Ok(())
}
