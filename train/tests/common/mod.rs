//! What the training tests share: small LeRobot datasets written through the real writer, with
//! camera frames in which the material shows (its colour and how far a bar bends) and a
//! state that moves smoothly, so a network has something to learn in a few steps.

// Each test binary takes what it needs of this module.
#![allow(dead_code)]

use std::path::Path;

use dlo_config::{Material, Task};
use dlo_datasets::lerobot::{ImageStorage, LerobotSpec, LerobotWriter};
use dlo_datasets::{CameraImage, EpisodeMeta, FrameData};

/// Frame size of the test datasets.
pub const W: usize = 32;
/// Frame size of the test datasets.
pub const H: usize = 24;

/// One camera frame: a bar whose colour and bend depend on the material, its position on the
/// frame index.
fn frame(material: Material, camera: usize, k: usize, len: usize) -> Vec<u8> {
    let m = material.index();
    let colour = [
        [200u8, 60, 60],
        [60, 200, 60],
        [60, 60, 200],
        [200, 200, 60],
    ][m];
    let bend = [0.0, 0.3, 0.7, 1.2][m];
    let phase = k as f64 / len as f64;
    let mut img = vec![30u8; W * H * 3];
    for x in 0..W {
        let u = x as f64 / W as f64;
        let y0 = H as f64 * (0.3 + 0.4 * phase)
            + bend * 8.0 * (u - 0.5).powi(2) * 4.0
            + camera as f64 * 2.0;
        for y in 0..H {
            let d = (y as f64 - y0).abs();
            if d < 2.0 {
                let i = (y * W + x) * 3;
                img[i..i + 3].copy_from_slice(&colour);
            } else {
                // Faint texture so image statistics are not degenerate.
                let i = (y * W + x) * 3;
                img[i] = 30 + ((x * 7 + y * 3 + k) % 13) as u8;
            }
        }
    }
    img
}

/// Writes a dataset at `root` with one episode of `len` frames per `(material, task)`.
pub fn write_dataset(root: &Path, cells: &[(Material, Task)], len: usize, fps: u32) {
    write_dataset_stored(root, cells, len, fps, ImageStorage::Png);
}

/// [`write_dataset`] with the camera frames kept as `images` says.
pub fn write_dataset_stored(
    root: &Path,
    cells: &[(Material, Task)],
    len: usize,
    fps: u32,
    images: ImageStorage,
) {
    let mut writer = LerobotWriter::create(
        root,
        LerobotSpec {
            fps,
            cameras: vec!["hand".into(), "front".into()],
            width: W,
            height: H,
            robot_type: "ur5e".into(),
            images,
        },
    )
    .unwrap();
    for (n, &(material, task)) in cells.iter().enumerate() {
        let mut ep = writer
            .episode(EpisodeMeta {
                task,
                material,
                seed: n as u64,
                source: "test".into(),
                success: Some(true),
                sim: None,
            })
            .unwrap();
        for k in 0..len {
            let s = k as f64 / len as f64;
            let speed = 0.5 + 0.4 * material.index() as f64;
            let state = [
                0.3 + speed * s,
                -1.2 + 0.2 * s,
                1.1 - 0.3 * s * speed,
                // Wrist joint 1 differs by material: a cue a network picks up in a few steps.
                -1.3 + 0.3 * material.index() as f64,
                -1.55 + 0.1 * task.index() as f64,
                0.4 * s,
                if s < 0.8 { 1.0 } else { 0.0 },
            ];
            let next = (k + 1) as f64 / len as f64;
            let mut action = state;
            action[0] = 0.3 + speed * next;
            action[2] = 1.1 - 0.3 * next * speed;
            let imgs = [frame(material, 0, k, len), frame(material, 1, k, len)];
            let views: Vec<CameraImage> = imgs
                .iter()
                .map(|rgb| CameraImage {
                    width: W,
                    height: H,
                    rgb,
                    depth: None,
                })
                .collect();
            ep.push(&FrameData {
                state,
                action,
                wrench: [0.0; 6],
                images: &views,
            })
            .unwrap();
        }
        writer.commit(ep).unwrap();
    }
}
