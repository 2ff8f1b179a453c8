//! A LeRobot v3.0 dataset written, read back and checked; bad frames and interrupted writes.

mod common;

use std::path::{Path, PathBuf};

use arrow_array::cast::AsArray;
use arrow_array::types::Float32Type;
use dlo_config::{Material, Task};
use dlo_datasets::lerobot::{
    self, ImageStorage, LerobotSpec, LerobotWriter, check, read::read_parquet,
};
use dlo_datasets::{CameraImage, DatasetError, EpisodeMeta, FrameData};

const W: usize = 16;
const H: usize = 12;

fn spec() -> LerobotSpec {
    LerobotSpec {
        fps: 50,
        cameras: vec!["front".into(), "hand".into()],
        width: W,
        height: H,
        robot_type: "ur5e".into(),
        images: ImageStorage::Png,
    }
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("dlo_datasets_{name}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

/// A frame whose every value tells which episode, frame and camera it is.
fn pixels(ep: usize, k: usize, cam: usize) -> Vec<u8> {
    (0..W * H * 3)
        .map(|i| ((i * 7 + k * 13 + cam * 101 + ep * 37) % 256) as u8)
        .collect()
}

/// A distinct sensor reading per episode and frame.
fn wrench(ep: usize, k: usize) -> [f64; 6] {
    std::array::from_fn(|i| 0.01 * (ep * 100 + k * 10 + i) as f64 - 0.3)
}

fn state(ep: usize, k: usize) -> [f64; 7] {
    std::array::from_fn(|i| ep as f64 + 0.001 * k as f64 + 0.1 * i as f64)
}

const SIM_WORLD: dlo_datasets::SimWorld = dlo_datasets::SimWorld {
    vary: 0.1,
    physics: dlo_config::WorldConfig {
        self_contact: false,
        plastic_set: true,
    },
};

fn write_episode(w: &mut LerobotWriter, ep: usize, frames: usize, task: Task, material: Material) {
    // Odd episodes as the simulated world takes them, even ones as a real robot.
    let sim = (ep % 2 == 1).then_some(SIM_WORLD);
    write_episode_in(w, ep, frames, task, material, sim);
}

/// [`write_episode`] with the simulated world's settings given.
fn write_episode_in(
    w: &mut LerobotWriter,
    ep: usize,
    frames: usize,
    task: Task,
    material: Material,
    sim: Option<dlo_datasets::SimWorld>,
) {
    let mut e = w
        .episode(EpisodeMeta {
            task,
            material,
            seed: ep as u64,
            source: "test".into(),
            success: None,
            sim,
        })
        .unwrap();
    for k in 0..frames {
        let imgs: Vec<Vec<u8>> = (0..2).map(|c| pixels(ep, k, c)).collect();
        let views = common::views(&imgs, W, H);
        let s = state(ep, k);
        let mut a = s;
        a[6] = 1.0;
        e.push(&FrameData {
            state: s,
            action: a,
            wrench: wrench(ep, k),
            images: &views,
        })
        .unwrap();
    }
    e.set_success(Some(ep.is_multiple_of(2)));
    let c = w.commit(e).unwrap();
    assert_eq!(c.index, ep);
    assert_eq!(c.frames, frames);
}

fn decode(png_bytes: &[u8]) -> Vec<u8> {
    let mut r = png::Decoder::new(std::io::Cursor::new(png_bytes))
        .read_info()
        .unwrap();
    let mut buf = vec![0; r.output_buffer_size().unwrap()];
    let info = r.next_frame(&mut buf).unwrap();
    buf.truncate(info.buffer_size());
    buf
}

fn written(dir: &Path) {
    let mut w = LerobotWriter::create(dir, spec()).unwrap();
    write_episode(&mut w, 0, 7, Task::C, Material::Cotton);
    write_episode(&mut w, 1, 5, Task::SV, Material::Silicone);
    write_episode(&mut w, 2, 3, Task::C, Material::Cotton);
}

#[test]
fn a_written_dataset_reads_back_bit_for_bit_and_passes_the_check() {
    let dir = scratch("roundtrip");
    written(&dir);
    let report = check(&dir).unwrap();
    assert!(report.ok(), "{:#?}", report.problems);
    assert_eq!((report.episodes, report.frames, report.images), (3, 15, 30));

    let info = lerobot::read_info(&dir).unwrap();
    assert_eq!(info["total_episodes"], 3);
    assert_eq!(info["total_frames"], 15);
    assert_eq!(info["total_tasks"], 2);

    // Episode 1's frames: the images bit for bit, the state as float32, the labels one-hot.
    let rows = lerobot::read_episodes(&dir).unwrap();
    assert_eq!(rows[1].from, 7);
    assert_eq!(rows[1].to, 12);
    assert_eq!(rows[1].material.as_deref(), Some("silicone"));
    assert_eq!(rows[1].groove_task.as_deref(), Some("SV"));
    assert_eq!(rows[1].success, Some(false));
    assert_eq!(rows[1].sim, Some(SIM_WORLD));
    assert_eq!((rows[0].sim, rows[2].sim), (None, None));
    let batches = read_parquet(&lerobot::data_file(&dir, 0, 1)).unwrap();
    let b = &batches[0];
    assert_eq!(b.num_rows(), 5);
    for (cam, key) in ["observation.images.front", "observation.images.hand"]
        .iter()
        .enumerate()
    {
        let st = b.column_by_name(key).unwrap().as_struct();
        let bytes = st.column_by_name("bytes").unwrap().as_binary::<i32>();
        for k in 0..5 {
            assert_eq!(decode(bytes.value(k)), pixels(1, k, cam), "{key} frame {k}");
        }
    }
    let s = b
        .column_by_name("observation.state")
        .unwrap()
        .as_fixed_size_list();
    let v = s.values().as_primitive::<Float32Type>();
    for k in 0..5 {
        for i in 0..7 {
            assert_eq!(v.value(k * 7 + i), state(1, k)[i] as f32);
        }
    }
    let back = lerobot::read::read_episode(&dir, 1).unwrap();
    let w = back.wrench.expect("recorded");
    assert_eq!(w.len(), 5);
    for (k, row) in w.iter().enumerate() {
        let want: Vec<f32> = wrench(1, k).iter().map(|&x| x as f32).collect();
        assert_eq!(row, &want, "the wrench of frame {k} as float32");
    }
    let m = b.column_by_name("material").unwrap().as_fixed_size_list();
    let mv = m.values().as_primitive::<Float32Type>();
    assert_eq!(&mv.values()[..4], &[1.0, 0.0, 0.0, 0.0]);
    let t = b
        .column_by_name("groove_task")
        .unwrap()
        .as_fixed_size_list();
    assert_eq!(
        &t.values().as_primitive::<Float32Type>().values()[..3],
        &[0.0, 1.0, 0.0]
    );

    let summary = lerobot::summarise(&dir).unwrap();
    assert_eq!(summary.episodes, 3);
    assert_eq!(
        summary.worlds,
        [
            (
                "simulated, parameters varied by up to 10 %, self-contact off, plastic set on"
                    .to_string(),
                1
            ),
            (lerobot::read::NO_SIM_WORLD.to_string(), 2)
        ]
        .into_iter()
        .collect()
    );
    let cotton = summary.cells[&("C".to_string(), "cotton".to_string())];
    assert_eq!(
        (
            cotton.episodes,
            cotton.judged,
            cotton.succeeded,
            cotton.frames
        ),
        (2, 2, 2, 10)
    );

    // The statistics cover every frame.
    let stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("meta/stats.json")).unwrap())
            .unwrap();
    assert_eq!(stats["observation.state"]["count"][0], 15);
    assert_eq!(stats["eef_wrench"]["count"][0], 15);
    assert_eq!(stats["eef_wrench"]["min"][0], wrench(0, 0)[0] as f32 as f64);
    assert_eq!(stats["index"]["max"][0], 14.0);
    assert_eq!(stats["action"]["min"][6], 1.0);
    assert_eq!(
        stats["observation.images.front"]["mean"]
            .as_array()
            .unwrap()
            .len(),
        3
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bad_frames_and_an_existing_directory_are_refused_with_the_reason() {
    let dir = scratch("bad");
    let mut w = LerobotWriter::create(&dir, spec()).unwrap();
    let rgb = vec![0u8; W * H * 3];
    let small = vec![0u8; 4 * 4 * 3];
    let good = [CameraImage {
        width: W,
        height: H,
        rgb: &rgb,
        depth: None,
    }; 2];
    let meta = EpisodeMeta {
        task: Task::SH,
        material: Material::ThinAcrylic,
        seed: 0,
        source: "test".into(),
        success: None,
        sim: None,
    };
    let mut e = w.episode(meta.clone()).unwrap();
    let mut s = [0.0; 7];
    s[2] = f64::NAN;
    let err = e
        .push(&FrameData {
            state: s,
            action: [0.0; 7],
            wrench: [0.0; 6],
            images: &good,
        })
        .unwrap_err();
    assert!(
        err.to_string().contains("state element 2 (elbow) is NaN"),
        "{err}"
    );
    let mut torn = [0.0; 6];
    torn[4] = f64::INFINITY;
    let err = e
        .push(&FrameData {
            state: [0.0; 7],
            action: [0.0; 7],
            wrench: torn,
            images: &good,
        })
        .unwrap_err();
    assert!(
        err.to_string().contains("wrench element 4 (ty) is inf"),
        "{err}"
    );
    let err = e
        .push(&FrameData {
            state: [0.0; 7],
            action: [0.0; 7],
            wrench: [0.0; 6],
            images: &good[..1],
        })
        .unwrap_err();
    assert!(
        err.to_string()
            .contains("1 images for a dataset of 2 cameras"),
        "{err}"
    );
    let wrong = [
        good[0],
        CameraImage {
            width: 4,
            height: 4,
            rgb: &small,
            depth: None,
        },
    ];
    let err = e
        .push(&FrameData {
            state: [0.0; 7],
            action: [0.0; 7],
            wrench: [0.0; 6],
            images: &wrong,
        })
        .unwrap_err();
    assert!(err.to_string().contains("camera 1: a 4×4 image"), "{err}");
    assert!(e.is_empty(), "a refused frame adds nothing");
    let err = w.commit(e).unwrap_err();
    assert!(err.to_string().contains("no frame"), "{err}");
    assert_eq!(w.episodes(), 0);

    // The directory now holds a dataset: a second writer refuses it.
    let err = LerobotWriter::create(&dir, spec()).unwrap_err();
    assert!(matches!(err, DatasetError::Exists { .. }), "{err}");
    assert!(err.to_string().contains("choose another --out"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn what_an_interrupted_write_leaves_is_found_by_the_check() {
    let dir = scratch("interrupted");
    written(&dir);
    // A kill between the data file's rename and its metadata row leaves an orphan data file
    // and, mid-write, a partial one.
    std::fs::copy(
        lerobot::data_file(&dir, 0, 2),
        lerobot::data_file(&dir, 0, 3),
    )
    .unwrap();
    std::fs::write(dir.join("data/chunk-000/file-004.parquet.partial"), b"half").unwrap();
    let report = check(&dir).unwrap();
    assert!(!report.ok());
    assert!(
        report
            .problems
            .iter()
            .any(|p| p.contains("file-003.parquet: no episode refers")),
        "{:#?}",
        report.problems
    );
    assert!(
        report
            .problems
            .iter()
            .any(|p| p.contains("interrupted write; remove it"))
    );
    // Removing them, as the report says, makes the dataset whole again.
    std::fs::remove_file(lerobot::data_file(&dir, 0, 3)).unwrap();
    std::fs::remove_file(dir.join("data/chunk-000/file-004.parquet.partial")).unwrap();
    assert!(check(&dir).unwrap().ok());

    // A metadata row that disagrees with its data file is reported.
    let info_path = dir.join("meta/info.json");
    let mut info = lerobot::read_info(&dir).unwrap();
    info["total_frames"] = 99.into();
    std::fs::write(&info_path, info.to_string()).unwrap();
    let report = check(&dir).unwrap();
    assert!(
        report
            .problems
            .iter()
            .any(|p| p.contains("cover 15 frames, info.json says 99")),
        "{:#?}",
        report.problems
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_simulated_variation_beyond_what_collect_takes_is_found_by_the_check() {
    let dir = scratch("bad_vary");
    let mut w = LerobotWriter::create(&dir, spec()).unwrap();
    let beyond = dlo_datasets::SimWorld {
        vary: 0.7,
        ..SIM_WORLD
    };
    write_episode_in(&mut w, 0, 2, Task::C, Material::Cotton, Some(beyond));
    drop(w);
    let report = check(&dir).unwrap();
    assert!(
        report
            .problems
            .iter()
            .any(|p| p.contains("sim_vary 0.7 is not a share from 0 to 0.5")),
        "{:#?}",
        report.problems
    );
    assert_eq!(report.problems.len(), 1, "{:#?}", report.problems);
    std::fs::remove_dir_all(&dir).unwrap();
}
