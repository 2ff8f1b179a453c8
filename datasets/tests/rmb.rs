//! RoboManipBaselines episodes written in both of RMB's layouts, read back by the HDF5 library
//! (and our video reader) and by h5py and PyAV as RMB's trainer reads them
//! (`tools/rmb_dataset_check.py`); a discarded episode leaves nothing.
#![cfg(feature = "rmb")]

mod common;

use std::path::Path;
use std::process::Command;

use dlo_config::{Material, Task};
use dlo_datasets::rmb::{RmbFrame, RmbLayout, RmbSpec, RmbWriter};
use dlo_datasets::{EpisodeMeta, FrameData};

const W: usize = 20;
const H: usize = 14;

/// Smooth ramps (a video codec keeps them), different per episode, frame and camera.
fn pixels(ep: usize, k: usize, cam: usize) -> Vec<u8> {
    (0..W * H * 3)
        .map(|i| {
            let (y, x, c) = (i / (W * 3), (i / 3) % W, i % 3);
            (20 + 3 * x + 3 * y + 8 * k + 15 * cam + 8 * ep + 15 * c) as u8
        })
        .collect()
}

/// A depth map per episode, frame and camera, m: a ramp from 0.3 m past 0.256 m's and
/// 0.512 m's byte carries of the millimetres, with pixels of no return (0).
fn depth(ep: usize, k: usize, cam: usize) -> Vec<f32> {
    (0..W * H)
        .map(|i| {
            if i % 13 == 5 {
                0.0
            } else {
                0.3 + 0.0017 * i as f32 + 0.011 * k as f32 + 0.1 * cam as f32 + 0.2 * ep as f32
            }
        })
        .collect()
}

/// What a depth reads back as: itself inside HDF5 (float32), its whole millimetres from a
/// `.rmb` video (RMB's `astype(uint16)` of 1e3 × it, then × 1e-3).
fn depth_back(v: f32, layout: RmbLayout) -> f32 {
    match layout {
        RmbLayout::SingleHdf5 => v,
        RmbLayout::Compact => (dlo_datasets::video::depth_to_mm(v) as f64 * 1e-3) as f32,
    }
}

/// The cameras' vertical fields of view recorded with their depth, degrees.
const FOVY: [f64; 2] = [46.4, 57.2];

/// The codec's error the video layout is held to: mean absolute difference per byte (0–255).
const VIDEO_TOLERANCE: f64 = 3.0;

fn joints(ep: usize, k: usize, gripper: f64) -> [f64; 7] {
    let mut q: [f64; 7] =
        std::array::from_fn(|i| 0.5 - ep as f64 * 0.2 + 0.01 * k as f64 + 0.3 * i as f64);
    q[6] = gripper;
    q
}

fn spec(layout: RmbLayout) -> RmbSpec {
    RmbSpec {
        cameras: vec!["front".into(), "hand".into()],
        width: W,
        height: H,
        demo_name: "DloServoSimUR5eCable".into(),
        env: "DloServoSimUR5eCableEnv".into(),
        layout,
        fps: 10,
        depth_fovy: Some(FOVY.to_vec()),
    }
}

fn meta(task: Task, material: Material, seed: u64) -> EpisodeMeta {
    EpisodeMeta {
        task,
        material,
        seed,
        source: "test".into(),
        success: Some(true),
        // The first episode as the simulated world takes one, the others as a real robot.
        sim: (seed == 0).then_some(SIM_WORLD),
    }
}

const SIM_WORLD: dlo_datasets::SimWorld = dlo_datasets::SimWorld {
    vary: 0.1,
    physics: dlo_config::WorldConfig {
        self_contact: true,
        plastic_set: false,
    },
};

/// A distinct sensor reading per episode and frame.
fn wrench(e: usize, k: usize) -> [f64; 6] {
    std::array::from_fn(|i| 0.01 * (e * 100 + k * 10 + i) as f64 - 0.3)
}

fn push(ep: &mut dlo_datasets::rmb::RmbEpisode, e: usize, k: usize) {
    let imgs: Vec<Vec<u8>> = (0..2).map(|c| pixels(e, k, c)).collect();
    let depths: Vec<Vec<f32>> = (0..2).map(|c| depth(e, k, c)).collect();
    let views = common::views_with_depth(&imgs, &depths, W, H);
    // The gripper closes over the episode: 0.2 → 1 of its stroke.
    let g = 0.2 + 0.1 * k as f64;
    ep.push(&RmbFrame {
        frame: FrameData {
            state: joints(e, k, g.min(1.0)),
            action: joints(e, k + 1, 1.0),
            wrench: wrench(e, k),
            images: &views,
        },
        time: 0.02 * k as f64,
        joint_velocity: [0.1; 6],
        measured_eef: [0.1, 0.2, 0.3, 1.0, 0.0, 0.0, 0.0],
        command_eef: [0.1, 0.2, 0.31, 1.0, 0.0, 0.0, 0.0],
    })
    .unwrap();
}

/// Breaks a copy of the collection at `dir` in the ways a reader would trip over, and checks
/// that the check names each.
fn assert_broken_episodes_are_named(dir: &Path, layout: RmbLayout) {
    let broken = dir.with_extension("broken");
    let _ = std::fs::remove_dir_all(&broken);
    copy_dir(dir, &broken);
    let second = broken.join(format!(
        "DloServoSimUR5eCable_001_C_cotton.{}",
        layout.extension()
    ));
    match layout {
        // The gripper in 0–1 instead of RMB's register units.
        RmbLayout::SingleHdf5 => {
            let f = hdf5::File::open_rw(&second).unwrap();
            let d = f.dataset("measured_joint_pos").unwrap();
            let mut v: Vec<f64> = d.read_raw().unwrap();
            for row in v.chunks_mut(7) {
                row[6] *= 1.0 / 255.0;
            }
            d.write_raw(&v).unwrap();
            // And a depth camera's field of view lost.
            f.delete_attr("front_depth_image_fovy").unwrap();
        }
        // A camera's video lost, and another's depth video.
        RmbLayout::Compact => {
            std::fs::remove_file(second.join("hand_rgb_image.rmb.mp4")).unwrap();
            std::fs::remove_file(second.join("front_depth_image.rmb.mp4")).unwrap();
        }
    }
    // The first episode's simulated world: a variation beyond collect's range (single file),
    // one of its three attributes lost (compact).
    let first = broken.join(format!(
        "DloServoSimUR5eCable_000_SV_silicone.{}",
        layout.extension()
    ));
    let main = match layout {
        RmbLayout::SingleHdf5 => first,
        RmbLayout::Compact => first.join(dlo_datasets::rmb::COMPACT_MAIN),
    };
    {
        let f = hdf5::File::open_rw(&main).unwrap();
        match layout {
            RmbLayout::SingleHdf5 => f.attr("sim_vary").unwrap().write_scalar(&0.7f64).unwrap(),
            RmbLayout::Compact => f.delete_attr("sim_plastic_set").unwrap(),
        }
    }
    std::fs::create_dir(broken.join("x_C_cotton_seed9.rmb.partial")).unwrap();
    let all = dlo_datasets::rmb_check::check(&broken)
        .unwrap()
        .problems
        .join("\n");
    match layout {
        RmbLayout::SingleHdf5 => {
            assert!(all.contains("a 0–1 fraction"), "{all}");
            assert!(
                all.contains("no float attribute \"front_depth_image_fovy\""),
                "{all}"
            );
            assert!(
                all.contains("sim_vary 0.7 is not a share from 0 to 0.5"),
                "{all}"
            );
        }
        RmbLayout::Compact => {
            assert!(all.contains("hand_rgb_image.rmb.mp4"), "{all}");
            assert!(
                all.contains("front_depth_image_fovy without front's depth images"),
                "{all}"
            );
            assert!(all.contains("there only in part"), "{all}");
        }
    }
    assert!(
        all.contains("seed9.rmb.partial: left by an interrupted"),
        "{all}"
    );
    std::fs::remove_dir_all(&broken).unwrap();
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap().flatten() {
        let target = to.join(e.file_name());
        if e.path().is_dir() {
            copy_dir(&e.path(), &target);
        } else {
            std::fs::copy(e.path(), target).unwrap();
        }
    }
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

/// Both layouts in one test, one after the other: the HDF5 library opens its files without
/// close-on-exec, so a process another test spawned meanwhile (Python) could inherit an open
/// episode and hold its lock.
#[test]
fn episodes_of_both_layouts_read_back_as_rmbs_trainer_reads_them() {
    episodes_read_back_as_rmbs_trainer_reads_them(RmbLayout::SingleHdf5);
    episodes_read_back_as_rmbs_trainer_reads_them(RmbLayout::Compact);
}

fn episodes_read_back_as_rmbs_trainer_reads_them(layout: RmbLayout) {
    let dir = std::env::temp_dir().join(format!("dlo_rmb_{}_{layout:?}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let mut w = RmbWriter::create(&dir, spec(layout)).unwrap();
    let tolerance = match layout {
        RmbLayout::SingleHdf5 => 0.0,
        RmbLayout::Compact => VIDEO_TOLERANCE,
    };
    let mut expected = Vec::new();
    for (e, (task, material, n)) in [
        (Task::SV, Material::Silicone, 9),
        (Task::C, Material::Cotton, 5),
    ]
    .into_iter()
    .enumerate()
    {
        let mut ep = w.episode(meta(task, material, e as u64)).unwrap();
        for k in 0..n {
            push(&mut ep, e, k);
        }
        // A frame with a NaN is refused and adds nothing.
        let mut bad = joints(e, 0, 0.0);
        bad[1] = f64::NAN;
        let err = ep
            .push(&RmbFrame {
                frame: FrameData {
                    state: bad,
                    action: bad,
                    wrench: [0.0; 6],
                    images: &[],
                },
                time: 1.0,
                joint_velocity: [0.0; 6],
                measured_eef: [0.0; 7],
                command_eef: [0.0; 7],
            })
            .unwrap_err();
        assert!(err.to_string().contains("(shoulder_lift) is NaN"), "{err}");
        // So is a frame whose depth is not a distance, or that has none.
        let imgs: Vec<Vec<u8>> = (0..2).map(|c| pixels(e, 0, c)).collect();
        let mut depths: Vec<Vec<f32>> = (0..2).map(|c| depth(e, 0, c)).collect();
        depths[1][7] = f32::NAN;
        for (views, said) in [
            (
                common::views_with_depth(&imgs, &depths, W, H),
                "camera 1: depth at pixel 7 is NaN",
            ),
            (common::views(&imgs, W, H), "camera 0: no depth image"),
        ] {
            let err = ep
                .push(&RmbFrame {
                    frame: FrameData {
                        state: joints(e, 0, 0.0),
                        action: joints(e, 0, 0.0),
                        wrench: [0.0; 6],
                        images: &views,
                    },
                    time: 1.0,
                    joint_velocity: [0.0; 6],
                    measured_eef: [0.0; 7],
                    command_eef: [0.0; 7],
                })
                .unwrap_err();
            assert!(err.to_string().contains(said), "{err}");
        }
        assert_eq!(ep.len(), n);
        let c = w.commit(ep).unwrap();
        assert_eq!(c.frames, n);
        let mut m = joints(e, 3, 0.5);
        m[6] = 0.5 * 255.0;
        expected.push(serde_json::json!({
            "file": c.path.file_name().unwrap().to_str().unwrap(),
            "key": "hand_rgb_image",
            "frame": 3,
            "rgb_hex": hex(&pixels(e, 3, 1)),
            "tolerance": tolerance,
            "measured": m,
            "depth": depth(e, 3, 1).iter().map(|&v| depth_back(v, layout)).collect::<Vec<_>>(),
        }));
    }
    // A discarded episode leaves no file behind.
    let mut ep = w.episode(meta(Task::SH, Material::ThinAcrylic, 7)).unwrap();
    push(&mut ep, 2, 0);
    drop(ep);
    let names: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names.len(), 2, "{names:?}");
    let ext = format!(".{}", layout.extension());
    assert!(names.iter().all(|n| n.ends_with(&ext)), "{names:?}");

    // The HDF5 library reads the gripper back in register units.
    let first = dir.join(format!("DloServoSimUR5eCable_000_SV_silicone{ext}"));
    let main = match layout {
        RmbLayout::SingleHdf5 => first.clone(),
        RmbLayout::Compact => first.join(dlo_datasets::rmb::COMPACT_MAIN),
    };
    let f = hdf5::File::open(&main).unwrap();
    let q: ndarray::Array2<f64> = f.dataset("measured_joint_pos").unwrap().read_2d().unwrap();
    assert_eq!(q.shape(), &[9, 7]);
    assert!((q[[8, 6]] - 255.0).abs() < 1e-9);
    assert!((q[[0, 6]] - 0.2 * 255.0).abs() < 1e-9);
    if layout == RmbLayout::Compact {
        // Each camera's video: one frame per frame of the episode, each within the codec's
        // error of what was recorded and nearer it than any other frame.
        for cam in 0..2 {
            let name = dlo_datasets::rmb::compact_video_name(["front", "hand"][cam]);
            let (info, frames) = dlo_datasets::video::read_rgb(&first.join(name)).unwrap();
            assert_eq!((info.width, info.height, frames.len()), (W, H, 9));
            for (k, got) in frames.iter().enumerate() {
                let e = common::mean_error(got, &pixels(0, k, cam));
                assert!(e <= VIDEO_TOLERANCE, "camera {cam} frame {k}: {e:.2}");
                for j in (0..9).filter(|&j| j != k) {
                    assert!(
                        common::mean_error(got, &pixels(0, j, cam)) > e,
                        "{cam} {k} ~ {j}"
                    );
                }
            }
        }
    }

    // Our own check and summary read both layouts; then what each breaks is named.
    let report = dlo_datasets::rmb_check::check(&dir).unwrap();
    assert!(report.ok(), "{layout:?}: {:#?}", report.problems);
    assert_eq!((report.episodes, report.frames, report.images), (2, 14, 28));
    assert_eq!(report.depth_images, 28);
    let summary = dlo_datasets::rmb_check::summarise(&dir).unwrap();
    assert_eq!(
        (summary.episodes, summary.frames, summary.fps),
        (2, 14, 50.0)
    );
    assert_eq!(summary.depth_episodes, 2);
    let sv = &summary.cells[&("SV".to_string(), "silicone".to_string())];
    assert_eq!(
        (sv.episodes, sv.frames, sv.judged, sv.succeeded),
        (1, 9, 1, 1)
    );
    // Episode 0 (SV, silicone, 9 frames) read back: the state with the gripper in 0–1 again,
    // the labels, each camera's frames (bit for bit inside HDF5, within the codec's error in a
    // video).
    assert_eq!(
        summary.worlds,
        [
            (SIM_WORLD.describe(), 1),
            (dlo_datasets::lerobot::read::NO_SIM_WORLD.to_string(), 1)
        ]
        .into_iter()
        .collect()
    );
    let ep = dlo_datasets::rmb_check::read_episode(&dir, 0).unwrap();
    assert_eq!(ep.row.sim, Some(SIM_WORLD));
    assert_eq!(
        dlo_datasets::rmb_check::read_episode(&dir, 1)
            .unwrap()
            .row
            .sim,
        None
    );
    assert_eq!(ep.row.material.as_deref(), Some("silicone"));
    assert_eq!((ep.row.length, ep.row.success), (9, Some(true)));
    assert_eq!(ep.state.len(), 9);
    // Each camera's depth: bit for bit inside HDF5, to the millimetre RMB keeps in a video.
    assert_eq!(ep.depth.len(), 2);
    for (cam, (name, d)) in ep.depth.iter().enumerate() {
        assert_eq!(name, ["front", "hand"][cam]);
        assert_eq!((d.width, d.height, d.frames.len()), (W, H, 9));
        assert_eq!(d.fovy_degrees, Some(FOVY[cam]));
        for (k, f) in d.frames.iter().enumerate() {
            let want: Vec<f32> = depth(0, k, cam)
                .iter()
                .map(|&v| depth_back(v, layout))
                .collect();
            assert_eq!(f, &want, "{layout:?} camera {cam} depth frame {k}");
        }
    }
    let w = ep.wrench.as_ref().expect("measured_eef_wrench");
    for (k, row) in w.iter().enumerate() {
        let want: Vec<f32> = wrench(0, k).iter().map(|&x| x as f32).collect();
        assert_eq!(row, &want, "measured_eef_wrench frame {k}");
    }
    for (k, s) in ep.state.iter().enumerate() {
        let want = joints(0, k, (0.2 + 0.1 * k as f64).min(1.0));
        for (got, want) in s.iter().zip(want) {
            assert!((*got as f64 - want).abs() < 1e-6, "frame {k}: {s:?}");
        }
    }
    for (cam, (_, frames)) in ep.images.iter().enumerate() {
        let dlo_datasets::lerobot::CameraFrames::Rgb { frames, .. } = frames else {
            panic!("RMB frames are decoded to RGB");
        };
        for (k, f) in frames.iter().enumerate() {
            assert!(
                common::mean_error(f, &pixels(0, k, cam)) <= tolerance,
                "{cam} {k}"
            );
        }
    }
    let e = dlo_datasets::rmb_check::read_episode(&dir, 5).unwrap_err();
    assert!(
        e.to_string().contains("no episode 5: 2 RMB episodes"),
        "{e}"
    );
    assert_broken_episodes_are_named(&dir, layout);

    let Some(python) = common::venv() else { return };
    let ex = dir.join("expected.json.txt");
    std::fs::write(&ex, serde_json::json!({ "frames": expected }).to_string()).unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tools/rmb_dataset_check.py");
    let out = Command::new(&python)
        .arg(&script)
        .arg(&dir)
        .arg(&ex)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "h5py's reading failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let seen: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    let eps = seen["episodes"].as_array().unwrap();
    assert_eq!(eps.len(), 2);
    assert_eq!(eps[0]["frames"], 9);
    assert_eq!(eps[0]["material"], "silicone");
    assert_eq!(eps[0]["cameras"], serde_json::json!(["front", "hand"]));
    assert_eq!(eps[0]["image_hw"]["front"], serde_json::json!([H, W]));
    assert_eq!(eps[0]["gripper_max"], 255.0);
    assert_eq!(
        eps[0]["depth_cameras"],
        serde_json::json!(["front", "hand"])
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
