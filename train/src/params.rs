//! The trainable parameters of a network, by the names its checkpoint uses.
//!
//! A graph asks for each parameter by its dotted name and shape while it is built; the value
//! comes from the tensors the store was opened with (a checkpoint, a fixture) or, when absent,
//! from a seeded initialiser keyed by the name, so the initial network is the same whatever
//! order it is built in. Buffers (constants saved with the weights, such as the spatial-softmax
//! position grid) are kept beside the parameters and never receive gradients.

use std::cell::RefCell;
use std::collections::{BTreeMap, HashMap};

use candle_core::{DType, Device, Tensor, Var};
use rand::{Rng, SeedableRng};

use crate::error::{Result, TrainError};

/// How a parameter absent from the initial tensors is initialised.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Init {
    /// Uniform in ±bound (PyTorch's default for linear, convolution and LSTM parameters:
    /// bound = 1/√fan_in).
    Uniform(f64),
    /// All ones (normalisation scales).
    Ones,
    /// All zeros (normalisation shifts).
    Zeros,
}

/// The parameters and buffers of one network.
#[derive(Debug)]
pub struct Params {
    vars: RefCell<BTreeMap<String, Var>>,
    buffers: RefCell<BTreeMap<String, Tensor>>,
    initial: HashMap<String, Tensor>,
    seed: u64,
}

impl Params {
    /// An empty store that initialises every parameter from `seed`.
    pub fn seeded(seed: u64) -> Self {
        Self::with_initial(HashMap::new(), seed)
    }

    /// A store whose parameters start from `initial` where it has them (shapes are checked),
    /// and from `seed` elsewhere.
    pub fn with_initial(initial: HashMap<String, Tensor>, seed: u64) -> Self {
        Self {
            vars: RefCell::new(BTreeMap::new()),
            buffers: RefCell::new(BTreeMap::new()),
            initial,
            seed,
        }
    }

    /// The scope of names under `prefix`.
    pub fn pp(&self, prefix: impl AsRef<str>) -> Scope<'_> {
        Scope {
            params: self,
            prefix: prefix.as_ref().to_string(),
        }
    }

    /// The parameter `key` of `shape`: created on first request, the same variable after.
    pub fn var(&self, key: &str, shape: &[usize], init: Init) -> Result<Tensor> {
        if let Some(v) = self.vars.borrow().get(key) {
            if v.dims() != shape {
                return Err(TrainError::Config(format!(
                    "parameter {key} asked for as {shape:?}, it is {:?}",
                    v.dims()
                )));
            }
            return Ok(v.as_tensor().clone());
        }
        let value = match self.initial.get(key) {
            Some(t) if t.dims() == shape => t.to_dtype(DType::F32)?,
            Some(t) => {
                return Err(TrainError::Config(format!(
                    "parameter {key} is {:?} in the initial weights, the network needs {shape:?} \
                     (a checkpoint of another size: train from scratch or give matching widths)",
                    t.dims()
                )));
            }
            None => self.initialise(key, shape, init)?,
        };
        let var = Var::from_tensor(&value)?;
        let t = var.as_tensor().clone();
        self.vars.borrow_mut().insert(key.to_string(), var);
        Ok(t)
    }

    /// A constant saved with the weights (never trained).
    pub fn buffer(&self, key: &str, value: Tensor) -> Tensor {
        self.buffers
            .borrow_mut()
            .insert(key.to_string(), value.clone());
        value
    }

    fn initialise(&self, key: &str, shape: &[usize], init: Init) -> Result<Tensor> {
        let n: usize = shape.iter().product();
        let values: Vec<f32> = match init {
            Init::Ones => vec![1.0; n],
            Init::Zeros => vec![0.0; n],
            Init::Uniform(bound) => {
                let bound = bound as f32;
                let mut rng = rand::rngs::StdRng::seed_from_u64(key_seed(key, self.seed));
                (0..n).map(|_| rng.random_range(-bound..bound)).collect()
            }
        };
        Ok(Tensor::from_vec(values, shape, &Device::Cpu)?)
    }

    /// Every parameter, by name (sorted).
    pub fn vars(&self) -> Vec<(String, Var)> {
        self.vars
            .borrow()
            .iter()
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect()
    }

    /// Number of trainable values.
    pub fn count(&self) -> usize {
        self.vars.borrow().values().map(|v| v.elem_count()).sum()
    }

    /// The current values of every parameter and buffer (copies, safe to save while training
    /// goes on).
    pub fn snapshot(&self) -> Result<BTreeMap<String, Tensor>> {
        let mut out = BTreeMap::new();
        for (k, v) in self.vars.borrow().iter() {
            out.insert(k.clone(), v.as_tensor().copy()?);
        }
        for (k, b) in self.buffers.borrow().iter() {
            out.insert(k.clone(), b.clone());
        }
        Ok(out)
    }

    /// Overwrites parameters with `values` (resuming, or loading the EMA weights); a name the
    /// store does not hold, or a shape that differs, is an error.
    pub fn assign(&self, values: &HashMap<String, Tensor>) -> Result<()> {
        let vars = self.vars.borrow();
        for (k, t) in values {
            if self.buffers.borrow().contains_key(k) {
                continue;
            }
            let v = vars.get(k).ok_or_else(|| {
                TrainError::Config(format!("the saved state has {k}, the network does not"))
            })?;
            if v.dims() != t.dims() {
                return Err(TrainError::Config(format!(
                    "{k} is {:?} in the saved state, {:?} in the network",
                    t.dims(),
                    v.dims()
                )));
            }
            v.set(&t.to_dtype(DType::F32)?)?;
        }
        Ok(())
    }
}

/// One independent stream per parameter: FNV-1a of its name, mixed with the seed.
fn key_seed(key: &str, seed: u64) -> u64 {
    let h = key.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ b as u64).wrapping_mul(0x100_0000_01b3)
    });
    h ^ seed.rotate_left(17)
}

/// The names under a prefix (`a.b` then `c` gives `a.b.c`).
#[derive(Debug, Clone)]
pub struct Scope<'a> {
    params: &'a Params,
    prefix: String,
}

impl<'a> Scope<'a> {
    /// The scope one level down.
    pub fn pp(&self, name: impl AsRef<str>) -> Scope<'a> {
        Scope {
            params: self.params,
            prefix: self.key(name.as_ref()),
        }
    }

    /// The full name of `name` in this scope.
    pub fn key(&self, name: &str) -> String {
        if self.prefix.is_empty() {
            name.to_string()
        } else {
            format!("{}.{name}", self.prefix)
        }
    }

    /// A parameter ([`Params::var`]).
    pub fn var(&self, name: &str, shape: &[usize], init: Init) -> Result<Tensor> {
        self.params.var(&self.key(name), shape, init)
    }

    /// A buffer ([`Params::buffer`]).
    pub fn buffer(&self, name: &str, value: Tensor) -> Tensor {
        self.params.buffer(&self.key(name), value)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn initialisation_depends_on_the_name_and_seed_not_the_order() {
        let a = Params::seeded(7);
        let x = a.var("x.weight", &[3, 4], Init::Uniform(0.5)).unwrap();
        let y = a.var("y.weight", &[3, 4], Init::Uniform(0.5)).unwrap();
        let b = Params::seeded(7);
        let y2 = b.var("y.weight", &[3, 4], Init::Uniform(0.5)).unwrap();
        let x2 = b.var("x.weight", &[3, 4], Init::Uniform(0.5)).unwrap();
        let v = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(v(&x), v(&x2));
        assert_eq!(v(&y), v(&y2));
        assert_ne!(v(&x), v(&y));
        assert!(v(&x).iter().all(|e| e.abs() < 0.5));
        let c = Params::seeded(8);
        let x3 = c.var("x.weight", &[3, 4], Init::Uniform(0.5)).unwrap();
        assert_ne!(v(&x), v(&x3));
    }

    #[test]
    fn initial_tensors_win_and_wrong_shapes_are_named() {
        let init = HashMap::from([(
            "w".to_string(),
            Tensor::ones((2, 2), DType::F32, &Device::Cpu).unwrap(),
        )]);
        let p = Params::with_initial(init, 0);
        let w = p.var("w", &[2, 2], Init::Zeros).unwrap();
        assert_eq!(w.sum_all().unwrap().to_scalar::<f32>().unwrap(), 4.0);
        let e = Params::with_initial(
            HashMap::from([(
                "w".to_string(),
                Tensor::ones((3,), DType::F32, &Device::Cpu).unwrap(),
            )]),
            0,
        )
        .var("w", &[2, 2], Init::Zeros)
        .unwrap_err()
        .to_string();
        assert!(e.contains("w is [3]"), "{e}");
    }
}
