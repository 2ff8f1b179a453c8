//! What the unit tests share: seeded Gaussian tensors, a tensor's values, and an element-wise
//! comparison.

use candle_core::{Device, Tensor};

/// A standard-normal tensor of `shape` from `seed`.
pub fn randn(shape: &[usize], seed: u64) -> Tensor {
    use rand::SeedableRng;
    use rand_distr::Distribution;
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n)
        .map(|_| rand_distr::StandardNormal.sample(&mut rng))
        .collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

/// Every value of `t`, in row-major order.
pub fn values(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

/// Asserts `a` and `b` agree element-wise within `tol · (1 + |b|)` (0: exactly).
pub fn close(a: &Tensor, b: &Tensor, tol: f32) {
    let (a, b) = (values(a), values(b));
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(&b) {
        assert!((x - y).abs() <= tol * (1.0 + y.abs()), "{x} vs {y}");
    }
}

/// The gradients of `Σ y · up` (an upstream gradient `up` sent back through `y`), as the tests
/// compare a fused operation's backward with its composed reference.
pub fn grads_under(y: &Tensor, up: &Tensor) -> candle_core::backprop::GradStore {
    (y * up).unwrap().sum_all().unwrap().backward().unwrap()
}
