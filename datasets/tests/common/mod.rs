//! What the dataset tests share: camera views of test images, and the Python environment the
//! readers' checks run in (pinned pyarrow, pandas, numpy, Pillow, h5py and PyAV in
//! `target/pyenv-datasets`, installed on first use, no network afterwards).

// Each test binary takes what it needs of this module.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::Command;

use dlo_datasets::CameraImage;

/// `w`×`h` views of each of `imgs` (RGB bytes).
pub fn views(imgs: &[Vec<u8>], w: usize, h: usize) -> Vec<CameraImage<'_>> {
    imgs.iter()
        .map(|rgb| CameraImage {
            width: w,
            height: h,
            rgb,
            depth: None,
        })
        .collect()
}

/// As [`views`], each with its depth map from `depths` (m).
pub fn views_with_depth<'a>(
    imgs: &'a [Vec<u8>],
    depths: &'a [Vec<f32>],
    w: usize,
    h: usize,
) -> Vec<CameraImage<'a>> {
    imgs.iter()
        .zip(depths)
        .map(|(rgb, d)| CameraImage {
            width: w,
            height: h,
            rgb,
            depth: Some(d),
        })
        .collect()
}

/// Mean absolute difference per byte of two images (0–255): a video codec's error.
pub fn mean_error(a: &[u8], b: &[u8]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(&x, &y)| (x as f64 - y as f64).abs())
        .sum::<f64>()
        / a.len() as f64
}

/// What the checks import.
const PACKAGES: [&str; 6] = [
    "pyarrow==26.0.1",
    "pandas==3.1.2",
    "numpy==2.4.6",
    "pillow==13.0.0",
    "h5py==3.16.0",
    // libav (FFmpeg's libraries, in the wheel) to decode the videos as LeRobot's pyav backend does.
    "av==16.0.1",
];

/// The Python with [`PACKAGES`], installed on first use; None (the test skipped, saying so)
/// where `python3` is absent.
pub fn venv() -> Option<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    let env = root.join("target/pyenv-datasets");
    let python = env.join("bin/python");
    if Command::new("python3").arg("--version").output().is_err() {
        eprintln!("SKIPPED: python3 is not installed, so the dataset cannot be read in Python");
        return None;
    }
    let ready = python.exists()
        && Command::new(&python)
            .args(["-c", "import pyarrow, pandas, numpy, PIL, h5py, av"])
            .status()
            .is_ok_and(|s| s.success());
    if !ready {
        let ok = Command::new("python3")
            .args(["-m", "venv"])
            .arg(&env)
            .status()
            .unwrap()
            .success();
        assert!(
            ok,
            "python3 -m venv failed (Debian: apt-get install python3-venv)"
        );
        let ok = Command::new(&python)
            .args(["-m", "pip", "install", "-q"])
            .args(PACKAGES)
            .status()
            .unwrap()
            .success();
        assert!(ok, "pip install {PACKAGES:?} failed");
    }
    Some(python)
}
