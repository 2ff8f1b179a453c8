//! Training reads a dataset with video storage as it reads one with PNG images: the same
//! episodes, states and actions exactly, and each camera frame within the codec's error.

mod common;

use dlo_config::{Material, Task};
use dlo_datasets::lerobot::ImageStorage;
use dlo_train::data::{Dataset, Selection};

/// The codec's error on the test frames: mean absolute difference per byte, 0–255. Their
/// 4-pixel coloured bars on a 32×24 frame are the worst case for H.264's 4:2:0 chroma (one
/// colour sample per 2×2 pixels); the measured worst frame is about 7.
const TOLERANCE: f64 = 10.0;

#[test]
fn a_video_dataset_loads_as_its_png_twin_within_the_codecs_error() {
    let root = std::env::temp_dir().join(format!("dlo_train_video_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let cells = [(Material::Cotton, Task::C), (Material::Silicone, Task::SV)];
    let (png, video) = (root.join("png"), root.join("video"));
    common::write_dataset_stored(&png, &cells, 12, 10, ImageStorage::Png);
    common::write_dataset_stored(&video, &cells, 12, 10, ImageStorage::Video);
    let size = (common::W, common::H);
    let a = Dataset::load(&png, &Selection::default(), size).unwrap();
    let b = Dataset::load(&video, &Selection::default(), size).unwrap();
    assert_eq!(a.cameras, b.cameras);
    assert_eq!(a.episodes.len(), b.episodes.len());
    let mut worst: f64 = 0.0;
    for (x, y) in a.episodes.iter().zip(&b.episodes) {
        assert_eq!((x.material, x.task, x.len()), (y.material, y.task, y.len()));
        assert_eq!((&x.state, &x.action), (&y.state, &y.action));
        for (cx, cy) in x.images.iter().zip(&y.images) {
            assert_eq!(cx.len(), cy.len());
            for (k, (ix, iy)) in cx.iter().zip(cy).enumerate() {
                assert_eq!((ix.width, ix.height), (iy.width, iy.height));
                let err = ix
                    .data
                    .iter()
                    .zip(&iy.data)
                    .map(|(&p, &q)| (p as f64 - q as f64).abs())
                    .sum::<f64>()
                    / ix.data.len() as f64;
                assert!(err <= TOLERANCE, "episode {} frame {k}: {err:.2}", x.index);
                worst = worst.max(err);
            }
        }
    }
    eprintln!("worst frame: mean absolute error {worst:.2} of 255");
    let _ = std::fs::remove_dir_all(&root);
}
