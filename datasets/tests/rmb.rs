//! RoboManipBaselines episodes written, read back by the HDF5 library and by h5py as RMB's
//! trainer reads them (`tools/rmb_dataset_check.py`); a discarded episode leaves nothing.
#![cfg(feature = "rmb")]

mod common;

use std::path::Path;
use std::process::Command;

use dlo_config::{Material, Task};
use dlo_datasets::rmb::{RmbFrame, RmbSpec, RmbWriter};
use dlo_datasets::{EpisodeMeta, FrameData};

const W: usize = 20;
const H: usize = 14;

fn pixels(ep: usize, k: usize, cam: usize) -> Vec<u8> {
    (0..W * H * 3)
        .map(|i| ((i * 3 + k * 17 + cam * 89 + ep * 41) % 256) as u8)
        .collect()
}

fn joints(ep: usize, k: usize, gripper: f64) -> [f64; 7] {
    let mut q: [f64; 7] =
        std::array::from_fn(|i| 0.5 - ep as f64 * 0.2 + 0.01 * k as f64 + 0.3 * i as f64);
    q[6] = gripper;
    q
}

fn spec() -> RmbSpec {
    RmbSpec {
        cameras: vec!["front".into(), "hand".into()],
        width: W,
        height: H,
        demo_name: "DloServoSimUR5eCable".into(),
        env: "DloServoSimUR5eCableEnv".into(),
    }
}

fn meta(task: Task, material: Material, seed: u64) -> EpisodeMeta {
    EpisodeMeta {
        task,
        material,
        seed,
        source: "test".into(),
        success: Some(true),
    }
}

fn push(ep: &mut dlo_datasets::rmb::RmbEpisode, e: usize, k: usize) {
    let imgs: Vec<Vec<u8>> = (0..2).map(|c| pixels(e, k, c)).collect();
    let views = common::views(&imgs, W, H);
    // The gripper closes over the episode: 0.2 → 1 of its stroke.
    let g = 0.2 + 0.1 * k as f64;
    ep.push(&RmbFrame {
        frame: FrameData {
            state: joints(e, k, g.min(1.0)),
            action: joints(e, k + 1, 1.0),
            images: &views,
        },
        time: 0.02 * k as f64,
        joint_velocity: [0.1; 6],
        measured_eef: [0.1, 0.2, 0.3, 1.0, 0.0, 0.0, 0.0],
        command_eef: [0.1, 0.2, 0.31, 1.0, 0.0, 0.0, 0.0],
    })
    .unwrap();
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

#[test]
fn rmb_episodes_read_back_as_rmbs_trainer_reads_them() {
    let dir = std::env::temp_dir().join(format!("dlo_rmb_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let mut w = RmbWriter::create(&dir, spec()).unwrap();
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
                    images: &[],
                },
                time: 1.0,
                joint_velocity: [0.0; 6],
                measured_eef: [0.0; 7],
                command_eef: [0.0; 7],
            })
            .unwrap_err();
        assert!(err.to_string().contains("(shoulder_lift) is NaN"), "{err}");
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
            "measured": m,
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
    assert!(names.iter().all(|n| n.ends_with(".hdf5")), "{names:?}");

    // The HDF5 library reads the gripper back in register units.
    let first = dir.join("DloServoSimUR5eCable_000_SV_silicone.hdf5");
    let f = hdf5::File::open(&first).unwrap();
    let q: ndarray::Array2<f64> = f.dataset("measured_joint_pos").unwrap().read_2d().unwrap();
    assert_eq!(q.shape(), &[9, 7]);
    assert!((q[[8, 6]] - 255.0).abs() < 1e-9);
    assert!((q[[0, 6]] - 0.2 * 255.0).abs() < 1e-9);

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
    std::fs::remove_dir_all(&dir).unwrap();
}
