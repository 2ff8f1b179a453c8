//! A write that fails mid-collection (a per-file size limit standing in for a full disk: the
//! same failed `write`) gives an error naming the file, leaves no partial file, and every
//! episode committed before it stays readable. Its own test binary: the limit is per process.

mod common;

use dlo_config::{Material, Task};
use dlo_datasets::lerobot::{ImageStorage, LerobotSpec, LerobotWriter, check};
use dlo_datasets::{EpisodeMeta, FrameData};

const W: usize = 64;
const H: usize = 48;

fn episode(w: &LerobotWriter, frames: usize) -> dlo_datasets::lerobot::LerobotEpisode {
    let mut e = w
        .episode(EpisodeMeta {
            task: Task::C,
            material: Material::Cotton,
            seed: 0,
            source: "test".into(),
            success: Some(true),
            sim: None,
        })
        .unwrap();
    // Noise-like pixels, so that PNG cannot shrink them: each frame is about 2 × 9 kB.
    let mut x: u32 = 12345;
    for _ in 0..frames {
        let imgs: Vec<Vec<u8>> = (0..2)
            .map(|_| {
                (0..W * H * 3)
                    .map(|_| {
                        x = x.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                        (x >> 24) as u8
                    })
                    .collect()
            })
            .collect();
        let views = common::views(&imgs, W, H);
        e.push(&FrameData {
            state: [0.1; 7],
            action: [0.2; 7],
            wrench: [0.0; 6],
            images: &views,
        })
        .unwrap();
    }
    e
}

#[test]
fn a_failed_write_names_the_file_and_keeps_the_committed_episodes() {
    let dir = std::env::temp_dir().join(format!("dlo_datasets_full_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let spec = LerobotSpec {
        fps: 50,
        cameras: vec!["front".into(), "hand".into()],
        width: W,
        height: H,
        robot_type: "ur5e".into(),
        images: ImageStorage::Png,
    };
    let mut w = LerobotWriter::create(&dir, spec).unwrap();
    w.commit(episode(&w, 5)).unwrap();
    // From here on no file may grow past 300 kB; a write past it fails (EFBIG) instead of the
    // process being signalled.
    unsafe {
        libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
        let limit = libc::rlimit {
            rlim_cur: 300_000,
            rlim_max: libc::RLIM_INFINITY,
        };
        assert_eq!(libc::setrlimit(libc::RLIMIT_FSIZE, &limit), 0);
    }
    let err = w.commit(episode(&w, 40)).unwrap_err();
    let text = err.to_string();
    assert!(text.contains("file-001.parquet"), "{text}");
    // The limit lifted, the dataset holds exactly the first episode, whole.
    unsafe {
        let limit = libc::rlimit {
            rlim_cur: libc::RLIM_INFINITY,
            rlim_max: libc::RLIM_INFINITY,
        };
        assert_eq!(libc::setrlimit(libc::RLIMIT_FSIZE, &limit), 0);
    }
    let report = check(&dir).unwrap();
    assert!(report.ok(), "{:#?}", report.problems);
    assert_eq!((report.episodes, report.frames), (1, 5));
    // And the writer goes on: the next episode is committed as episode 1.
    let c = w.commit(episode(&w, 3)).unwrap();
    assert_eq!(c.index, 1);
    assert!(check(&dir).unwrap().ok());
    std::fs::remove_dir_all(&dir).unwrap();
}
