//! The compute kernels under the layers (private to the crate): products on weights packed in
//! 16-row blocks, the ResNet convolutions' tiles, patch unfolding, fused normalisations, the stem's
//! max-pool and the prefetch of weights a pass reads later. Each has an AVX-512, an AVX2 and a
//! portable form where it matters, chosen by [`crate::nn::kernel_set`]; every form sums in the
//! same order, so they agree bit for bit.

use candle_core::{CpuStorage, Layout, Result};

pub(crate) mod conv_gemm;
pub(crate) mod max_pool;
pub(crate) mod norm;
pub(crate) mod packed;
pub(crate) mod prefetch;
pub(crate) mod unfold;

/// The values of a contiguous f32 CPU tensor (the kernels here take no other).
pub(crate) fn contiguous_f32<'a>(
    storage: &'a CpuStorage,
    layout: &Layout,
    op: &str,
) -> Result<&'a [f32]> {
    let CpuStorage::F32(data) = storage else {
        candle_core::bail!("{op}: f32 input needed");
    };
    let (start, end) = layout
        .contiguous_offsets()
        .ok_or_else(|| candle_core::Error::Msg(format!("{op}: contiguous input needed")))?;
    Ok(&data[start..end])
}
