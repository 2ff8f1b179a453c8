//! A checked store of named tensors: every lookup states the shape it needs, so a wrong or
//! missing tensor is reported with its key and both shapes instead of failing deep in a matmul.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};

use crate::error::{ModelError, Result};

/// Named f32 tensors read from one checkpoint.
#[derive(Debug, Clone)]
pub struct TensorStore {
    name: String,
    tensors: HashMap<String, Tensor>,
}

impl TensorStore {
    /// A store over `tensors`, named `name` (the file) in errors. Half-precision tensors are
    /// widened to f32 (f64 and integer tensors are kept as they are, see [`TensorStore::get_raw`]).
    pub fn new(name: impl Into<String>, tensors: HashMap<String, Tensor>) -> Result<Self> {
        let mut converted = HashMap::with_capacity(tensors.len());
        for (k, t) in tensors {
            let t = if matches!(t.dtype(), DType::F16 | DType::BF16) {
                t.to_dtype(DType::F32)?
            } else {
                t
            };
            converted.insert(k, t.to_device(&Device::Cpu)?);
        }
        Ok(Self {
            name: name.into(),
            tensors: converted,
        })
    }

    /// The checkpoint's name, as used in errors.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Whether `key` is present.
    pub fn contains(&self, key: &str) -> bool {
        self.tensors.contains_key(key)
    }

    /// All keys, sorted.
    pub fn keys(&self) -> Vec<&str> {
        let mut k: Vec<&str> = self.tensors.keys().map(String::as_str).collect();
        k.sort_unstable();
        k
    }

    /// The shape of `key`, if present.
    pub fn shape_of(&self, key: &str) -> Option<Vec<usize>> {
        self.tensors.get(key).map(|t| t.dims().to_vec())
    }

    /// The tensor `key`, which must have `shape` and only finite values.
    pub fn get(&self, key: &str, shape: &[usize]) -> Result<Tensor> {
        let t = self
            .tensors
            .get(key)
            .ok_or_else(|| ModelError::MissingTensor {
                source_name: self.name.clone(),
                key: key.to_string(),
                expected: shape.to_vec(),
            })?;
        if t.dims() != shape {
            return Err(ModelError::ShapeMismatch {
                source_name: self.name.clone(),
                key: key.to_string(),
                got: t.dims().to_vec(),
                expected: shape.to_vec(),
            });
        }
        let t = if t.dtype() == DType::F64 {
            &t.to_dtype(DType::F32)?
        } else {
            t
        };
        if t.dtype() != DType::F32 {
            return Err(ModelError::Metadata {
                source_name: self.name.clone(),
                what: format!(
                    "tensor `{key}` has dtype {:?}; a floating-point tensor is needed",
                    t.dtype()
                ),
            });
        }
        let values = t.flatten_all()?.to_vec1::<f32>()?;
        let count = values.iter().filter(|v| !v.is_finite()).count();
        if count > 0 {
            return Err(ModelError::NonFiniteTensor {
                source_name: self.name.clone(),
                key: key.to_string(),
                count,
            });
        }
        Ok(t.clone())
    }

    /// The tensor `key` as stored, whatever its dtype (image fixtures, integer buffers).
    pub fn get_raw(&self, key: &str) -> Result<Tensor> {
        self.tensors
            .get(key)
            .cloned()
            .ok_or_else(|| ModelError::MissingTensor {
                source_name: self.name.clone(),
                key: key.to_string(),
                expected: vec![],
            })
    }

    /// The tensor `key` with any shape (for buffers whose size the network derives from them).
    pub fn get_any(&self, key: &str) -> Result<Tensor> {
        let shape = self
            .shape_of(key)
            .ok_or_else(|| ModelError::MissingTensor {
                source_name: self.name.clone(),
                key: key.to_string(),
                expected: vec![],
            })?;
        self.get(key, &shape)
    }

    /// A view of the keys under `prefix.`.
    pub fn pp(&self, prefix: impl AsRef<str>) -> Scope<'_> {
        Scope {
            store: self,
            prefix: prefix.as_ref().to_string(),
        }
    }

    /// Inserts (or replaces) a tensor.
    pub fn insert(&mut self, key: impl Into<String>, t: Tensor) {
        self.tensors.insert(key.into(), t);
    }

    /// Removes a tensor.
    pub fn remove(&mut self, key: &str) -> Option<Tensor> {
        self.tensors.remove(key)
    }
}

/// The keys of a [`TensorStore`] under one prefix.
#[derive(Debug, Clone)]
pub struct Scope<'a> {
    store: &'a TensorStore,
    prefix: String,
}

impl<'a> Scope<'a> {
    /// A narrower scope, `prefix.name`.
    pub fn pp(&self, name: impl AsRef<str>) -> Scope<'a> {
        Scope {
            store: self.store,
            prefix: self.key(name.as_ref()),
        }
    }

    /// The full key of `name` in this scope.
    pub fn key(&self, name: &str) -> String {
        if self.prefix.is_empty() {
            name.to_string()
        } else {
            format!("{}.{name}", self.prefix)
        }
    }

    /// The checkpoint's name, as used in errors.
    pub fn source_name(&self) -> &str {
        self.store.name()
    }

    /// A shape-mismatch error for `name` in this scope.
    pub fn mismatch(&self, name: &str, got: Vec<usize>, expected: Vec<usize>) -> ModelError {
        ModelError::ShapeMismatch {
            source_name: self.store.name().to_string(),
            key: self.key(name),
            got,
            expected,
        }
    }

    /// The tensor `name` with `shape`.
    pub fn get(&self, name: &str, shape: &[usize]) -> Result<Tensor> {
        self.store.get(&self.key(name), shape)
    }

    /// The tensor `name` with whatever shape it has.
    pub fn get_any(&self, name: &str) -> Result<Tensor> {
        self.store.get_any(&self.key(name))
    }

    /// Whether `name` is present.
    pub fn contains(&self, name: &str) -> bool {
        self.store.contains(&self.key(name))
    }

    /// The shape of `name`, if present.
    pub fn shape_of(&self, name: &str) -> Option<Vec<usize>> {
        self.store.shape_of(&self.key(name))
    }
}
