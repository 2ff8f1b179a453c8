//! Bad checkpoints give errors that name the file or key and what fits: truncated files, wrong
//! shapes, missing keys, NaN weights, missing or malformed metadata.

use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use ml_worker::ModelError;
use ml_worker::checkpoint::{load_safetensors, pickle, rmb};

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

/// A scratch copy of the RMB fixture directory.
fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("ml_worker_{name}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    for f in ["policy_last.ckpt", "model_meta_info.pkl"] {
        std::fs::copy(fixtures().join("rmb").join(f), d.join(f)).unwrap();
    }
    d
}

/// The fixture checkpoint's tensors with one edit, written as safetensors (the same checked
/// store serves both formats).
fn edited_store(
    name: &str,
    edit: impl FnOnce(&mut std::collections::HashMap<String, Tensor>),
) -> PathBuf {
    let mut map: std::collections::HashMap<String, Tensor> =
        candle_core::pickle::read_all(fixtures().join("rmb/policy_last.ckpt"))
            .unwrap()
            .into_iter()
            .collect();
    edit(&mut map);
    let p = std::env::temp_dir().join(format!(
        "ml_worker_edit_{name}_{}.safetensors",
        std::process::id()
    ));
    candle_core::safetensors::save(&map, &p).unwrap();
    p
}

fn load_edited(path: &Path) -> Result<ml_worker::policy::DiffusionPolicy, ModelError> {
    let meta = rmb::read_meta(&fixtures().join("rmb/model_meta_info.pkl")).unwrap();
    let spec = rmb::spec_from_meta(&meta, "model_meta_info.pkl").unwrap();
    let store = load_safetensors(path).unwrap();
    ml_worker::policy::DiffusionPolicy::new(spec, &store)
}

const KEY: &str = "model.mid_modules.0.blocks.0.block.0.weight";

#[test]
fn missing_directory_names_the_path_and_the_fix() {
    let e = rmb::load(Path::new("/nonexistent/run/policy_last.ckpt")).unwrap_err();
    let msg = e.to_string();
    assert!(
        msg.contains("/nonexistent/run/model_meta_info.pkl"),
        "{msg}"
    );
    assert!(msg.contains("not found"), "{msg}");
}

#[test]
fn truncated_checkpoint_and_metadata_are_reported_not_misread() {
    let d = scratch("trunc");
    let ck = std::fs::read(d.join("policy_last.ckpt")).unwrap();
    std::fs::write(d.join("policy_last.ckpt"), &ck[..ck.len() / 2]).unwrap();
    let msg = rmb::load(&d).unwrap_err().to_string();
    assert!(
        msg.contains("policy_last.ckpt") && msg.contains("not a readable PyTorch checkpoint"),
        "{msg}"
    );
    let d = scratch("trunc_meta");
    let pk = std::fs::read(d.join("model_meta_info.pkl")).unwrap();
    std::fs::write(d.join("model_meta_info.pkl"), &pk[..pk.len() - 40]).unwrap();
    let msg = rmb::load(&d).unwrap_err().to_string();
    assert!(
        msg.contains("model_meta_info.pkl") && msg.contains("truncated"),
        "{msg}"
    );
    let st = std::fs::read(fixtures().join("lerobot/model.safetensors")).unwrap();
    let p = std::env::temp_dir().join(format!(
        "ml_worker_trunc_{}.safetensors",
        std::process::id()
    ));
    std::fs::write(&p, &st[..st.len() - 100]).unwrap();
    let msg = load_safetensors(&p).unwrap_err().to_string();
    assert!(msg.contains("truncated"), "{msg}");
}

#[test]
fn a_wrong_shape_names_the_key_and_both_shapes() {
    let p = edited_store("shape", |m| {
        m.insert(
            KEY.into(),
            Tensor::zeros((64, 64, 3), candle_core::DType::F32, &Device::Cpu).unwrap(),
        );
    });
    match load_edited(&p).unwrap_err() {
        ModelError::ShapeMismatch {
            key, got, expected, ..
        } => {
            assert_eq!(key, KEY);
            assert_eq!(got, vec![64, 64, 3]);
            assert_eq!(expected, vec![64, 64, 5]);
        }
        other => panic!("{other}"),
    }
}

#[test]
fn a_missing_key_is_named() {
    let p = edited_store("missing", |m| {
        m.remove("obs_encoder.obs_nets.hand_rgb_image.nets.3.weight");
    });
    let e = load_edited(&p).unwrap_err();
    assert!(
        matches!(&e, ModelError::MissingTensor { key, .. } if key == "obs_encoder.obs_nets.hand_rgb_image.nets.3.weight"),
        "{e}"
    );
}

#[test]
fn nan_weights_are_refused_with_their_count() {
    let p = edited_store("nan", |m| {
        let t = m[KEY].clone();
        let mut v = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        v[3] = f32::NAN;
        v[10] = f32::INFINITY;
        m.insert(
            KEY.into(),
            Tensor::from_vec(v, t.dims(), &Device::Cpu).unwrap(),
        );
    });
    match load_edited(&p).unwrap_err() {
        ModelError::NonFiniteTensor { key, count, .. } => {
            assert_eq!(key, KEY);
            assert_eq!(count, 2);
        }
        other => panic!("{other}"),
    }
}

#[test]
fn metadata_that_does_not_match_the_weights_is_refused() {
    let meta = rmb::read_meta(&fixtures().join("rmb/model_meta_info.pkl")).unwrap();
    let mut spec = rmb::spec_from_meta(&meta, "meta").unwrap();
    spec.unet.down_dims = vec![16, 32, 128];
    let store = ml_worker::checkpoint::load_pth(&fixtures().join("rmb/policy_last.ckpt")).unwrap();
    let e = ml_worker::policy::DiffusionPolicy::new(spec, &store).unwrap_err();
    assert!(matches!(e, ModelError::ShapeMismatch { .. }), "{e}");
}

#[test]
fn the_metadata_pickle_decodes_numpy_arrays_scalars_and_nesting() {
    let meta = rmb::read_meta(&fixtures().join("rmb/model_meta_info.pkl")).unwrap();
    let state = meta.get("state").unwrap();
    let range = state.get("range").unwrap().as_f64_vec().unwrap();
    assert_eq!(range.len(), 7);
    assert!((range[5] - 1e-3).abs() < 1e-12, "the 1e-3 clip: {range:?}");
    assert_eq!(range[6], 255.0);
    assert_eq!(state.get("aug_std").unwrap().as_f64(), Some(0.0));
    let ex = meta.get("image").unwrap().get("rgb_example").unwrap();
    match ex.get("front").unwrap() {
        pickle::PyValue::Array(a) => {
            assert_eq!(a.shape, vec![4, 4, 3]);
            assert_eq!(a.dtype, "u1");
        }
        other => panic!("{other:?}"),
    }
    assert_eq!(
        meta.get("image")
            .unwrap()
            .get("camera_names")
            .unwrap()
            .as_str_vec()
            .unwrap(),
        vec!["front", "hand"]
    );
    // Objects the pickle memoized and referred back to (shared dicts and arrays) arrive whole.
    let action = meta.get("action").unwrap();
    assert_eq!(
        action
            .get("norm_config")
            .unwrap()
            .get("type")
            .unwrap()
            .as_str(),
        Some("limits")
    );
    assert_eq!(
        action.get("example").unwrap().as_f64_vec().unwrap(),
        state.get("example").unwrap().as_f64_vec().unwrap()
    );
    assert_eq!(
        action.get("example").unwrap().as_f64_vec().unwrap().len(),
        7
    );
    // Garbage is an error, never a panic.
    for junk in [
        &b""[..],
        b"\x80\x04\x95",
        b"\x80\x02}q\x00(X\x05\x00\x00\x00ab",
        b"\xff",
    ] {
        assert!(pickle::loads(junk).is_err());
    }
}
