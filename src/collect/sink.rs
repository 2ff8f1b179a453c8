//! Where a collection's episodes go: the dataset's writer in the chosen format, and one
//! frame written into an episode whichever clock took it.

use dlo_datasets::lerobot::{ImageStorage, LerobotEpisode, LerobotSpec, LerobotWriter};
use dlo_datasets::{CameraImage, EpisodeMeta, FrameData, STATE_DIM};
use ml_worker::image::RgbImage;
use rt_core::Joints;

use super::{CollectArgs, Format};

/// Where a collection's episodes go.
pub(super) enum Sink {
    Lerobot(Box<LerobotWriter>),
    #[cfg(feature = "rmb")]
    Rmb(dlo_datasets::rmb::RmbWriter),
}

/// One episode being taken, in the sink's format.
pub(super) enum Episode {
    Lerobot(LerobotEpisode),
    #[cfg(feature = "rmb")]
    Rmb(dlo_datasets::rmb::RmbEpisode),
}

impl Sink {
    pub(super) fn create(
        args: &CollectArgs,
        cameras: Vec<String>,
        width: usize,
        height: usize,
        depth_fovy: Option<Vec<f64>>,
    ) -> Result<Self, String> {
        match args.format {
            Format::Lerobot | Format::LerobotVideo => {
                debug_assert!(
                    depth_fovy.is_none(),
                    "--depth with LeRobot is refused before"
                );
                let spec = LerobotSpec {
                    fps: args.fps,
                    cameras,
                    width,
                    height,
                    robot_type: "ur5e".into(),
                    images: if args.format == Format::Lerobot {
                        ImageStorage::Png
                    } else {
                        ImageStorage::Video
                    },
                };
                LerobotWriter::create(&args.out, spec)
                    .map(|w| Sink::Lerobot(Box::new(w)))
                    .map_err(|e| e.to_string())
            }
            #[cfg(feature = "rmb")]
            Format::Rmb | Format::RmbCompact => {
                let spec = dlo_datasets::rmb::RmbSpec {
                    cameras,
                    width,
                    height,
                    demo_name: "DloServoSimUR5eCable".into(),
                    env: "DloServoSimUR5eCableEnv".into(),
                    layout: if args.format == Format::Rmb {
                        dlo_datasets::rmb::RmbLayout::SingleHdf5
                    } else {
                        dlo_datasets::rmb::RmbLayout::Compact
                    },
                    fps: args.fps,
                    depth_fovy,
                };
                dlo_datasets::rmb::RmbWriter::create(&args.out, spec)
                    .map(Sink::Rmb)
                    .map_err(|e| e.to_string())
            }
            #[cfg(not(feature = "rmb"))]
            Format::Rmb | Format::RmbCompact => unreachable!("refused before"),
        }
    }

    pub(super) fn episode(&self, meta: EpisodeMeta) -> Result<Episode, String> {
        match self {
            Sink::Lerobot(w) => w
                .episode(meta)
                .map(Episode::Lerobot)
                .map_err(|e| e.to_string()),
            #[cfg(feature = "rmb")]
            Sink::Rmb(w) => w.episode(meta).map(Episode::Rmb).map_err(|e| e.to_string()),
        }
    }

    /// Commits `e`: its index, frames and bytes.
    pub(super) fn commit(&mut self, e: Episode) -> Result<(usize, usize, u64), String> {
        match (self, e) {
            (Sink::Lerobot(w), Episode::Lerobot(e)) => w
                .commit(e)
                .map(|c| (c.index, c.frames, c.bytes))
                .map_err(|e| e.to_string()),
            #[cfg(feature = "rmb")]
            (Sink::Rmb(w), Episode::Rmb(e)) => w
                .commit(e)
                .map(|c| (c.index, c.frames, c.bytes))
                .map_err(|e| e.to_string()),
            #[cfg(feature = "rmb")]
            _ => unreachable!("an episode goes to the sink that began it"),
        }
    }

    pub(super) fn episodes(&self) -> usize {
        match self {
            Sink::Lerobot(w) => w.episodes(),
            #[cfg(feature = "rmb")]
            Sink::Rmb(w) => w.episodes(),
        }
    }

    pub(super) fn frames(&self) -> usize {
        match self {
            Sink::Lerobot(w) => w.frames(),
            #[cfg(feature = "rmb")]
            Sink::Rmb(w) => w.frames(),
        }
    }
}

impl Episode {
    pub(super) fn len(&self) -> usize {
        match self {
            Episode::Lerobot(e) => e.len(),
            #[cfg(feature = "rmb")]
            Episode::Rmb(e) => e.len(),
        }
    }

    pub(super) fn set_success(&mut self, s: Option<bool>) {
        match self {
            Episode::Lerobot(e) => e.set_success(s),
            #[cfg(feature = "rmb")]
            Episode::Rmb(e) => e.set_success(s),
        }
    }
}

/// The TCP pose of `q` as RMB stores it: x, y, z, qw, qx, qy, qz.
#[cfg(feature = "rmb")]
fn tcp_pose(kin: &rt_core::kinematics::Ur5eKinematics, q: &[f64; rt_core::JOINTS]) -> [f64; 7] {
    let flange = kin.link_frames(q)[rt_core::JOINTS - 1];
    let p = kin.tcp(q);
    let r = flange.rotation;
    [p.x, p.y, p.z, r.w, r.i, r.j, r.k]
}

/// One frame's robot side, as either clock takes it.
pub(super) struct FrameState {
    /// Measured joints and gripper (0 open … 1 closed).
    pub state: [f64; STATE_DIM],
    /// The servo's command: joints and gripper.
    pub action: [f64; STATE_DIM],
    /// Measured joint velocities, rad/s (RMB keeps them).
    pub qd: Joints,
    /// The tool's force/torque sensor (`actual_TCP_force`): N, N·m, base frame.
    pub wrench: [f64; 6],
}

impl Episode {
    /// Appends one frame: `images` one per camera at the dataset's size, `depths` their depth
    /// maps (m) where the collection records depth (else empty), `kin` the UR5e's kinematics
    /// with the configured tool (RMB's TCP poses), `fps` the dataset's rate.
    pub(super) fn push_frame(
        &mut self,
        f: &FrameState,
        images: &[RgbImage],
        depths: &[Vec<f32>],
        kin: &rt_core::kinematics::Ur5eKinematics,
        fps: u32,
    ) -> Result<(), String> {
        let views: Vec<CameraImage> = images
            .iter()
            .enumerate()
            .map(|(i, img)| CameraImage {
                width: img.width,
                height: img.height,
                rgb: &img.data,
                depth: depths.get(i).map(Vec::as_slice),
            })
            .collect();
        let frame = FrameData {
            state: f.state,
            action: f.action,
            wrench: f.wrench,
            images: &views,
        };
        match self {
            Episode::Lerobot(e) => {
                // LeRobot's frame keeps neither the velocities nor the TCP poses.
                let _ = (kin, fps, f.qd);
                e.push(&frame).map_err(|e| e.to_string())
            }
            #[cfg(feature = "rmb")]
            Episode::Rmb(e) => {
                let measured: [f64; rt_core::JOINTS] = std::array::from_fn(|i| f.state[i]);
                let commanded: [f64; rt_core::JOINTS] = std::array::from_fn(|i| f.action[i]);
                e.push(&dlo_datasets::rmb::RmbFrame {
                    frame,
                    time: e.len() as f64 / fps as f64,
                    joint_velocity: f.qd,
                    measured_eef: tcp_pose(kin, &measured),
                    command_eef: tcp_pose(kin, &commanded),
                })
                .map_err(|e| e.to_string())
            }
        }
    }
}
