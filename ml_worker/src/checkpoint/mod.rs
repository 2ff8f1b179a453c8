//! Checkpoint formats, read as trainers write them: RoboManipBaselines (`policy_*.ckpt` +
//! `model_meta_info.pkl`), LeRobot (`model.safetensors` + `config.json` + processor statistics)
//! and plain safetensors.

pub mod lerobot;
pub mod pickle;
pub mod rmb;

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Device, Tensor};

use crate::error::{ModelError, Result};
use crate::weights::TensorStore;

/// The error for a file that could not be opened or read.
fn file_error(path: &Path, e: std::io::Error) -> ModelError {
    ModelError::File {
        path: path.to_path_buf(),
        what: match e.kind() {
            std::io::ErrorKind::NotFound => {
                "not found; give the checkpoint directory the trainer wrote (or leave the checkpoint unset to run the random-initialised model)".to_string()
            }
            _ => e.to_string(),
        },
    }
}

/// Reads a whole file, naming it in the error.
pub fn read_file(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| file_error(path, e))
}

/// Fails with a clear error when `path` cannot be opened, before a format reader sees it.
fn check_readable(path: &Path) -> Result<()> {
    std::fs::File::open(path)
        .map(drop)
        .map_err(|e| file_error(path, e))
}

/// All tensors of a safetensors file (memory-mapped while the tensors are read).
pub fn load_safetensors(path: &Path) -> Result<TensorStore> {
    check_readable(path)?;
    let tensors: HashMap<String, Tensor> = candle_core::safetensors::load(path, &Device::Cpu)
        .map_err(|e| ModelError::File {
            path: path.to_path_buf(),
            what: format!("not a readable safetensors file ({e}); is it truncated?"),
        })?;
    TensorStore::new(path.display().to_string(), tensors)
}

/// All tensors of a PyTorch `torch.save` zip (`.ckpt`, `.pt`, `.pth`) holding a state dict.
/// Keys that alias the same storage (robomimic's `VisualCore` registers its modules twice) come
/// back once per key; empty placeholder parameters are kept and simply never looked up.
pub fn load_pth(path: &Path) -> Result<TensorStore> {
    check_readable(path)?;
    let tensors = candle_core::pickle::read_all(path).map_err(|e| ModelError::File {
        path: path.to_path_buf(),
        what: format!(
            "not a readable PyTorch checkpoint ({e}); it must be a torch.save() zip of a state_dict"
        ),
    })?;
    TensorStore::new(path.display().to_string(), tensors.into_iter().collect())
}
