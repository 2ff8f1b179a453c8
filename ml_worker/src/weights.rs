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
    /// When set, a missing tensor asked for with a shape is made up (see
    /// [`TensorStore::synthetic`]) from this seed and its key.
    synth_seed: Option<u64>,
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
            synth_seed: None,
        })
    }

    /// A store that makes up every tensor it is asked for and does not hold, the way PyTorch
    /// initialises a fresh module: weights of two or more dimensions uniform in ±1/√fan_in
    /// (`kaiming_uniform(a=√5)`, fan_in = `shape[1]·Πshape[2..]` as torch computes it), 1-D
    /// `…weight` and `running_var` ones, other 1-D tensors (biases, `running_mean`) zeros. Each
    /// tensor depends only on `seed` and its key, so a model is the same whatever order its
    /// loader asks in. Tensors whose shape a loader reads instead of states (widths, buffers) must
    /// be [`TensorStore::insert`]ed first. The result is a seeded random model: its outputs are
    /// meaningless, its cost is the real one.
    pub fn synthetic(name: impl Into<String>, seed: u64) -> Self {
        Self {
            name: name.into(),
            tensors: HashMap::new(),
            synth_seed: Some(seed),
        }
    }

    /// A tensor of `shape` initialised as [`TensorStore::synthetic`] describes.
    pub fn init_like_torch(key: &str, shape: &[usize], seed: u64) -> Result<Tensor> {
        use rand::{Rng, SeedableRng};
        let n: usize = shape.iter().product();
        let values: Vec<f32> = if shape.len() >= 2 {
            let fan_in = (shape[1] * shape[2..].iter().product::<usize>()).max(1);
            let bound = 1.0 / (fan_in as f32).sqrt();
            // FNV-1a of the key, mixed with the seed: one independent stream per tensor.
            let h = key.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
                (h ^ b as u64).wrapping_mul(0x100_0000_01b3)
            });
            let mut rng = rand::rngs::StdRng::seed_from_u64(h ^ seed.rotate_left(17));
            (0..n).map(|_| rng.random_range(-bound..bound)).collect()
        } else if key.ends_with("weight") || key.ends_with("running_var") {
            vec![1.0; n]
        } else {
            vec![0.0; n]
        };
        Ok(Tensor::from_vec(values, shape, &Device::Cpu)?)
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
        if let (None, Some(seed)) = (self.tensors.get(key), self.synth_seed) {
            return Self::init_like_torch(key, shape, seed);
        }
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
