//! A LeRobot v3.0 dataset with video storage: written, read back within the codec's error at
//! LeRobot's timestamps, checked; what a discarded episode and an interrupted write leave.

mod common;

use std::path::{Path, PathBuf};

use dlo_config::{Material, Task};
use dlo_datasets::lerobot::{
    self, CameraFrames, ImageStorage, LerobotSpec, LerobotWriter, check, read::read_parquet,
};
use dlo_datasets::{EpisodeMeta, FrameData};

const W: usize = 32;
const H: usize = 24;
const FPS: u32 = 50;
/// The codec's error the video storage is held to: mean absolute difference per byte (0–255).
const TOLERANCE: f64 = 3.0;

fn spec() -> LerobotSpec {
    LerobotSpec {
        fps: FPS,
        cameras: vec!["front".into(), "hand".into()],
        width: W,
        height: H,
        robot_type: "ur5e".into(),
        images: ImageStorage::Video,
    }
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("dlo_lerobot_video_{name}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

/// Smooth ramps (a video codec keeps them), different per episode, frame and camera.
fn pixels(ep: usize, k: usize, cam: usize) -> Vec<u8> {
    (0..W * H * 3)
        .map(|i| {
            let (y, x, c) = (i / (W * 3), (i / 3) % W, i % 3);
            (20 + 2 * x + 2 * y + 10 * k + 15 * cam + 8 * ep + 15 * c) as u8
        })
        .collect()
}

fn state(ep: usize, k: usize) -> [f64; 7] {
    std::array::from_fn(|i| ep as f64 + 0.001 * k as f64 + 0.1 * i as f64)
}

fn meta(ep: usize, task: Task, material: Material) -> EpisodeMeta {
    EpisodeMeta {
        task,
        material,
        seed: ep as u64,
        source: "test".into(),
        success: Some(true),
        sim: None,
    }
}

fn episode(w: &LerobotWriter, ep: usize, frames: usize) -> lerobot::LerobotEpisode {
    let mut e = w.episode(meta(ep, Task::C, Material::Cotton)).unwrap();
    for k in 0..frames {
        let imgs: Vec<Vec<u8>> = (0..2).map(|c| pixels(ep, k, c)).collect();
        let views = common::views(&imgs, W, H);
        e.push(&FrameData {
            state: state(ep, k),
            action: state(ep, k + 1),
            wrench: [0.0; 6],
            images: &views,
        })
        .unwrap();
    }
    e
}

fn files_under(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
        if e.path().is_dir() {
            out.extend(files_under(&e.path()));
        } else {
            out.push(e.path());
        }
    }
    out.sort();
    out
}

fn written(dir: &Path) {
    let mut w = LerobotWriter::create(dir, spec()).unwrap();
    for (ep, n) in [(0, 7), (1, 5), (2, 3)] {
        let e = episode(&w, ep, n);
        w.commit(e).unwrap();
    }
}

#[test]
fn a_video_dataset_reads_back_within_the_codecs_error_at_lerobots_timestamps() {
    let dir = scratch("roundtrip");
    written(&dir);
    let report = check(&dir).unwrap();
    assert!(report.ok(), "{:#?}", report.problems);
    assert_eq!((report.episodes, report.frames, report.images), (3, 15, 30));

    let info = lerobot::read_info(&dir).unwrap();
    assert_eq!(info["video_path"], lerobot::VIDEO_PATH);
    let front = &info["features"]["observation.images.front"];
    assert_eq!(front["dtype"], "video");
    assert_eq!(front["info"]["video.codec"], "h264");
    // The frames are in the videos, not in the data files.
    let b = &read_parquet(&lerobot::data_file(&dir, 0, 1)).unwrap()[0];
    assert!(b.column_by_name("observation.images.front").is_none());
    for key in ["observation.images.front", "observation.images.hand"] {
        for f in 0..3 {
            assert!(lerobot::video_file(&dir, key, 0, f).is_file(), "{key} {f}");
        }
    }
    let rows = lerobot::read_episodes(&dir).unwrap();
    let v = &rows[1].videos;
    assert_eq!(v.len(), 2);
    assert_eq!((v[0].chunk, v[0].file, v[0].from_timestamp), (0, 1, 0.0));
    assert!((v[0].to_timestamp - 5.0 / FPS as f64).abs() < 1e-12);

    // Each frame within the codec's error of what was recorded, and nearer it than any other.
    let ep = lerobot::read_episode(&dir, 1).unwrap();
    assert_eq!(ep.images.len(), 2);
    for (cam, (key, frames)) in ep.images.iter().enumerate() {
        let CameraFrames::Rgb {
            width,
            height,
            frames,
        } = frames
        else {
            panic!("{key}: video storage decodes to RGB");
        };
        assert_eq!((*width, *height, frames.len()), (W, H, 5), "{key}");
        for (k, got) in frames.iter().enumerate() {
            let e = common::mean_error(got, &pixels(1, k, cam));
            assert!(e <= TOLERANCE, "{key} frame {k}: {e:.2}");
            for j in (0..5).filter(|&j| j != k) {
                assert!(
                    common::mean_error(got, &pixels(1, j, cam)) > e,
                    "{key} {k} ~ {j}"
                );
            }
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_discarded_episode_leaves_no_video_and_the_check_finds_what_an_interrupted_write_leaves() {
    let dir = scratch("interrupted");
    let mut w = LerobotWriter::create(&dir, spec()).unwrap();
    let e = episode(&w, 0, 4);
    w.commit(e).unwrap();
    let before = files_under(&dir);
    // Discarded mid-episode: its encoders stop and their partial files go.
    let e = episode(&w, 1, 3);
    drop(e);
    assert_eq!(files_under(&dir), before);
    assert!(check(&dir).unwrap().ok());

    // An orphan video (a kill after a rename), and an episode's video one frame short.
    let orphan = lerobot::video_file(&dir, "observation.images.hand", 0, 7);
    std::fs::copy(
        lerobot::video_file(&dir, "observation.images.hand", 0, 0),
        &orphan,
    )
    .unwrap();
    let short = lerobot::video_file(&dir, "observation.images.front", 0, 0);
    let mut v = dlo_datasets::video::VideoWriter::create(
        &short,
        W,
        H,
        FPS,
        dlo_datasets::video::Profile::Lerobot,
    )
    .unwrap();
    for k in 0..3 {
        v.push(&pixels(0, k, 0)).unwrap();
    }
    v.finish().unwrap();
    let report = check(&dir).unwrap();
    let all = report.problems.join("\n");
    assert!(
        all.contains("file-007.mp4: no episode refers to this video"),
        "{all}"
    );
    assert!(
        all.contains("3 frames between 0.0000 and 0.0800 s, the episode has 4"),
        "{all}"
    );
    // The reader names the missing frame rather than returning a short episode.
    let e = lerobot::read_episode(&dir, 0).unwrap_err().to_string();
    assert!(e.contains("frame 3: no video frame at 0.0600 s"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}
