//! Helpers the kernel tests share.

use candle_core::Tensor;

/// `len` values spread over [−1, 1) in a fixed order (a different order per `salt`), so that
/// products and sums are non-trivial and reproducible.
pub fn values(len: usize, salt: usize) -> Vec<f32> {
    (0..len)
        .map(|i| ((i * 7919 + salt) % 1000) as f32 / 500.0 - 1.0)
        .collect()
}

/// The largest absolute difference between two tensors of one shape.
pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .and_then(|d| d.abs())
        .and_then(|d| d.flatten_all())
        .and_then(|d| d.max(0))
        .and_then(|d| d.to_scalar::<f32>())
        .expect("difference of two tensors of one shape")
}
