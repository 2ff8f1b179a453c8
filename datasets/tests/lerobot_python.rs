//! A dataset this crate wrote, read in Python by pyarrow, pandas and Pillow alone (PyAV for
//! video storage), as LeRobot's reader does (`tools/lerobot_dataset_check.py`): schema types,
//! frame ranges, indices, timestamps, the pandas-indexed task table, the statistics against
//! numpy, and known frames bit for bit (within the codec's error, at LeRobot's timestamps, for
//! video).
//!
//! The test installs pinned Python packages into `target/pyenv-datasets` on first use (see
//! `common`). It is skipped, saying so, only where `python3` is absent.

mod common;

use std::path::Path;
use std::process::Command;

use common::venv;

use dlo_config::{Material, Task};
use dlo_datasets::lerobot::{ImageStorage, LerobotSpec, LerobotWriter};
use dlo_datasets::{EpisodeMeta, FrameData};

const W: usize = 24;
const H: usize = 18;

/// Noise-like pixels for PNG (every byte matters), smooth ramps for video (a codec keeps them).
fn pixels(ep: usize, k: usize, cam: usize, images: ImageStorage) -> Vec<u8> {
    (0..W * H * 3)
        .map(|i| match images {
            ImageStorage::Png => ((i * 5 + k * 11 + cam * 97 + ep * 31) % 256) as u8,
            ImageStorage::Video => {
                let (y, x, c) = (i / (W * 3), (i / 3) % W, i % 3);
                (20 + 2 * x + 2 * y + 9 * k + 15 * cam + 8 * ep + 15 * c) as u8
            }
        })
        .collect()
}

/// The codec's error video storage is held to: mean absolute difference per byte (0–255).
const VIDEO_TOLERANCE: f64 = 3.0;

fn state(ep: usize, k: usize) -> [f64; 7] {
    std::array::from_fn(|i| -1.5 + ep as f64 * 0.3 + 0.0137 * k as f64 + 0.21 * i as f64)
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

#[test]
fn python_reads_the_dataset_as_lerobot_does() {
    let Some(python) = venv() else { return };
    for images in [ImageStorage::Png, ImageStorage::Video] {
        python_reads(&python, images);
    }
}

fn python_reads(python: &Path, images: ImageStorage) {
    let dir = std::env::temp_dir().join(format!(
        "dlo_datasets_python_{images:?}_{}",
        std::process::id()
    ));
    let _ = std::fs::remove_dir_all(&dir);
    let spec = LerobotSpec {
        fps: 50,
        cameras: vec!["front".into(), "hand".into()],
        width: W,
        height: H,
        robot_type: "ur5e".into(),
        images,
    };
    let mut w = LerobotWriter::create(&dir, spec).unwrap();
    let cells = [
        (Task::C, Material::Cotton, 9),
        (Task::SH, Material::ThickAcrylic, 6),
        (Task::C, Material::Cotton, 4),
    ];
    let mut expected = Vec::new();
    let mut from = 0;
    for (ep, &(task, material, frames)) in cells.iter().enumerate() {
        let mut e = w
            .episode(EpisodeMeta {
                task,
                material,
                seed: ep as u64,
                source: "test".into(),
                success: Some(true),
                sim: None,
            })
            .unwrap();
        for k in 0..frames {
            let imgs: Vec<Vec<u8>> = (0..2).map(|c| pixels(ep, k, c, images)).collect();
            let views = common::views(&imgs, W, H);
            e.push(&FrameData {
                state: state(ep, k),
                action: state(ep, k + 1),
                wrench: [0.0; 6],
                images: &views,
            })
            .unwrap();
        }
        w.commit(e).unwrap();
        let k = frames - 2;
        expected.push(serde_json::json!({
            "index": from + k,
            "key": "observation.images.hand",
            "rgb_hex": hex(&pixels(ep, k, 1, images)),
            "tolerance": if images == ImageStorage::Video { VIDEO_TOLERANCE } else { 0.0 },
            "state": state(ep, k).map(|x| x as f32),
        }));
        from += frames;
    }
    let expected_path = dir.join("expected.json");
    std::fs::write(
        &expected_path,
        serde_json::json!({ "frames": expected }).to_string(),
    )
    .unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tools/lerobot_dataset_check.py");
    let out = Command::new(python)
        .arg(&script)
        .arg(&dir)
        .arg(&expected_path)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "the Python reader failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let seen: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    assert_eq!(seen["episodes"], 3);
    assert_eq!(seen["frames"], 19);
    assert_eq!(
        seen["images_decoded"],
        19 * 2,
        "{images:?}: every frame of both cameras"
    );
    assert_eq!(seen["tasks"], 2);
    assert_eq!(
        seen["materials"],
        serde_json::json!(["cotton", "thick_acrylic"])
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
