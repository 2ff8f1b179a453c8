//! RoboManipBaselines episodes: one `.hdf5` file per episode in RMB's single-file layout
//! (`RmbData-SingleHDF5`), with the keys, shapes, dtypes and root attributes its trainer reads.
//!
//! Every key is a float64 array with time on its first axis, as RMB's own data manager writes
//! them; the gripper is in the Robotiq register units RMB's UR5e environments use (0 open …
//! 255 closed), never 0–1. The images are inside the file (`<camera>_rgb_image`, `(T, H, W, 3)`
//! uint8), chunked one frame per chunk and deflated (h5py reads that transparently); RMB's
//! diffusion-policy loader requires them at its `image_size`, 320×240 by default, because it
//! resizes only the videos of the `.rmb` layout.
//!
//! An episode is written to a `.hdf5.partial` file named by its seed while it is taken, and
//! renamed to its place in the collection (`NAME.hdf5`) when it is committed; one never committed (discarded, or the process killed) leaves no
//! `.hdf5` behind, and RMB's file listing ignores the partial file.

use std::fs;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use hdf5::types::VarLenUnicode;
use ndarray::{Array1, Array2, ArrayView3};

use crate::error::{DatasetError, Result};
use crate::frame::{EpisodeMeta, FrameData, STATE_DIM, STATE_NAMES};

/// The Robotiq position register's full scale: RMB stores the gripper as 0 (open) … 255.
pub const GRIPPER_FULL_SCALE: f64 = 255.0;
/// The RMB release whose layout this follows (its `__version__`).
pub const RMB_VERSION: &str = "3.0.0";
/// The layout's name, as RMB writes it into `format`.
pub const FORMAT: &str = "RmbData-SingleHDF5";

/// How a collection's episodes are named and what they hold.
#[derive(Debug, Clone, PartialEq, Eq)]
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

/// One episode being taken: its partial file is open, its images already in it.
#[derive(Debug)]
pub struct RmbEpisode {
    meta: EpisodeMeta,
    partial: PathBuf,
    file: Option<hdf5::File>,
    images: Vec<hdf5::Dataset>,
    width: usize,
    height: usize,
    time: Vec<f64>,
    measured: Vec<[f64; STATE_DIM]>,
    velocity: Vec<[f64; 6]>,
    command: Vec<[f64; STATE_DIM]>,
    measured_eef: Vec<[f64; 7]>,
    command_eef: Vec<[f64; 7]>,
}

/// What committing an RMB episode wrote.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CommittedRmb {
    /// Its index in this collection.
    pub index: usize,
    /// Its frames.
    pub frames: usize,
    /// The file.
    pub path: PathBuf,
    /// The file's size.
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
            "{}_{:03}_{}_{}.hdf5",
            self.spec.demo_name,
            self.episodes,
            meta.task.name(),
            meta.material.name(),
        ))
    }

    /// Starts an episode: its partial file is created with its image datasets.
    pub fn episode(&self, meta: EpisodeMeta) -> Result<RmbEpisode> {
        // Named by the episode's seed, not its place: several may be taken at once, and which
        // are committed (their place) is decided after.
        let partial = self.root.join(format!(
            "{}_{}_{}_seed{}.hdf5{}",
            self.spec.demo_name,
            meta.task.name(),
            meta.material.name(),
            meta.seed,
            crate::lerobot::write::PARTIAL_SUFFIX
        ));
        let file = hdf5::File::create(&partial).map_err(|e| h5(&partial, e))?;
        let (w, h) = (self.spec.width, self.spec.height);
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
        Ok(RmbEpisode {
            meta,
            partial,
            file: Some(file),
            images,
            width: w,
            height: h,
            time: Vec::new(),
            measured: Vec::new(),
            velocity: Vec::new(),
            command: Vec::new(),
            measured_eef: Vec::new(),
            command_eef: Vec::new(),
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
        let file = ep.file.take().expect("an open episode has its file");
        let p = ep.partial.clone();
        let result = (|| {
            write_arrays(&file, &ep, &p)?;
            write_attributes(&file, &ep.meta, &self.spec, &p)?;
            file.flush().map_err(|e| h5(&p, e))?;
            Ok::<_, DatasetError>(())
        })();
        drop(ep.images.drain(..));
        drop(file);
        if let Err(e) = result {
            let _ = fs::remove_file(&p);
            return Err(e);
        }
        let path = self.path_of(&ep.meta);
        fs::rename(&p, &path).map_err(|e| DatasetError::io(&path, e))?;
        let bytes = fs::metadata(&path).map(|m| m.len()).unwrap_or(0);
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
        if fr.images.len() != self.images.len() {
            return Err(bad(format!(
                "{} images for {} cameras",
                fr.images.len(),
                self.images.len()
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
        for (ds, img) in self.images.iter().zip(fr.images) {
            let view = ArrayView3::from_shape((self.height, self.width, 3), img.rgb)
                .expect("the size was checked");
            ds.resize((k + 1, self.height, self.width, 3))
                .and_then(|_| ds.write_slice(view, (k, .., .., ..)))
                .map_err(|e| h5(&self.partial, e))?;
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
        Ok(())
    }
}

impl Drop for RmbEpisode {
    /// An episode dropped without being committed leaves nothing behind.
    fn drop(&mut self) {
        if let Some(file) = self.file.take() {
            self.images.clear();
            drop(file);
            let _ = fs::remove_file(&self.partial);
        }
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
    text("format", FORMAT)?;
    // This project's labels.
    text("material", meta.material.name())?;
    text("groove_task", meta.task.name())?;
    text("source", &meta.source)?;
    int("seed", meta.seed as i64)?;
    int("success", meta.success.map_or(-1, i64::from))?;
    Ok(())
}
