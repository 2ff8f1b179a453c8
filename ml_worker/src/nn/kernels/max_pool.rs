//! ResNet's stem max-pool (3×3, stride 2, padding 1) as one custom op, with AVX-512 and AVX2
//! kernels beside the portable loop.

use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape};
use rayon::prelude::*;

use super::contiguous_f32;

/// `nn.MaxPool2d(3, stride 2, padding 1)` (ResNet's stem) in one pass: each output is the
/// largest input inside its window, the padding never chosen (PyTorch pads with −∞), in
/// parallel over channels. candle's pooling behind two zero-padding copies took 0.7–1 ms of a
/// 16 ms encoder pass.
#[derive(Debug, Clone, Copy)]
pub struct MaxPool3x3s2;

impl MaxPool3x3s2 {
    /// Output size of an `n`-long side.
    fn out_len(n: usize) -> usize {
        (n + 2 - 3) / 2 + 1
    }
}

impl CustomOp1 for MaxPool3x3s2 {
    fn name(&self) -> &'static str {
        "max-pool-3x3-s2"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(storage, layout, "max pool")?;
        let &[b, c, h, w] = layout.shape().dims() else {
            candle_core::bail!("max pool: (B, C, H, W) input needed");
        };
        if h < 2 || w < 2 {
            candle_core::bail!("max pool: {h}×{w} is too small for a 3×3 window");
        }
        let (ho, wo) = (Self::out_len(h), Self::out_len(w));
        let mut out = vec![0f32; b * c * ho * wo];
        let set = crate::nn::kernel_set::KernelSet::active();
        // A few planes per task: one 64×48 plane is too little work to hand to a thread.
        let per_task = (4096 / (h * w)).max(1);
        x.par_chunks(per_task * h * w)
            .zip(out.par_chunks_mut(per_task * ho * wo))
            .for_each(|(planes, dsts)| {
                for (plane, dst) in planes
                    .chunks_exact(h * w)
                    .zip(dsts.chunks_exact_mut(ho * wo))
                {
                    max_pool_plane_on(set, plane, h, w, dst);
                }
            });
        Ok((CpuStorage::F32(out), Shape::from((b, c, ho, wo))))
    }
}

/// One plane of [`MaxPool3x3s2`] on the kernels of `set`.
fn max_pool_plane_on(
    set: crate::nn::kernel_set::KernelSet,
    plane: &[f32],
    h: usize,
    w: usize,
    dst: &mut [f32],
) {
    #[cfg(target_arch = "x86_64")]
    use crate::nn::kernel_set::KernelSet;
    match set {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the CPU has AVX-512F (the kernel set is refused otherwise).
        KernelSet::Avx512 => unsafe { max_pool_plane_avx512(plane, h, w, dst) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the CPU has AVX2 (as above).
        KernelSet::Avx2 => unsafe { max_pool_plane_avx2(plane, h, w, dst) },
        _ => max_pool_plane(plane, h, w, dst),
    }
}

/// One `h × w` plane of [`MaxPool3x3s2`]: per output row, the largest of its (up to) three
/// input rows column by column, then the largest of each window's (up to) three columns.
fn max_pool_plane(plane: &[f32], h: usize, w: usize, dst: &mut [f32]) {
    let (ho, wo) = (MaxPool3x3s2::out_len(h), MaxPool3x3s2::out_len(w));
    let mut rows_max = vec![0f32; w];
    for oy in 0..ho {
        let (y0, y1) = ((2 * oy).saturating_sub(1), (2 * oy + 2).min(h));
        rows_max.copy_from_slice(&plane[y0 * w..(y0 + 1) * w]);
        for row in plane[(y0 + 1) * w..y1 * w].chunks_exact(w) {
            for (m, v) in rows_max.iter_mut().zip(row) {
                *m = m.max(*v);
            }
        }
        for (ox, d) in dst[oy * wo..(oy + 1) * wo].iter_mut().enumerate() {
            let (x0, x1) = ((2 * ox).saturating_sub(1), (2 * ox + 2).min(w));
            *d = rows_max[x0..x1]
                .iter()
                .fold(f32::NEG_INFINITY, |m, v| m.max(*v));
        }
    }
}

/// [`max_pool_plane`] sixteen columns at a time: the rows' maxima go into a buffer with −∞ on
/// both sides, the window maxima are three shifted loads of it, and the even columns (the
/// windows' centres) are compressed into the output. The running maximum starts at −∞ and is
/// the second operand of every `max`, so a NaN input is passed over as `f32::max` does.
///
/// # Safety
/// AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn max_pool_plane_avx512(plane: &[f32], h: usize, w: usize, dst: &mut [f32]) {
    use std::arch::x86_64::*;
    let (ho, wo) = (MaxPool3x3s2::out_len(h), MaxPool3x3s2::out_len(w));
    assert!(
        plane.len() == h * w && dst.len() == ho * wo,
        "max pool plane sizes"
    );
    // buf[1 + x] is column x's maximum over the window's rows; the rest is −∞, with room for
    // whole registers past the end.
    let mut buf = vec![f32::NEG_INFINITY; w + 2 + 32];
    let mask = |n: usize| ((1u32 << n.min(16)) - 1) as __mmask16;
    let ninf = _mm512_set1_ps(f32::NEG_INFINITY);
    for oy in 0..ho {
        let (y0, y1) = ((2 * oy).saturating_sub(1), (2 * oy + 2).min(h));
        for x0 in (0..w).step_by(16) {
            let m = mask(w - x0);
            let mut acc = ninf;
            for y in y0..y1 {
                // SAFETY: lanes x0 .. x0 + 16 of row y, those past the row masked.
                let v = unsafe { _mm512_maskz_loadu_ps(m, plane.as_ptr().add(y * w + x0)) };
                acc = _mm512_max_ps(v, acc);
            }
            // SAFETY: buf holds w + 2 + 32 values; lanes past the row masked.
            unsafe { _mm512_mask_storeu_ps(buf.as_mut_ptr().add(1 + x0), m, acc) };
        }
        let row = &mut dst[oy * wo..(oy + 1) * wo];
        for ox0 in (0..wo).step_by(8) {
            let x = 2 * ox0;
            // SAFETY: x + 2 + 16 ≤ 2·wo + 16 ≤ w + 2 + 32 values of buf.
            let (l, c, r) = unsafe {
                (
                    _mm512_loadu_ps(buf.as_ptr().add(x)),
                    _mm512_loadu_ps(buf.as_ptr().add(x + 1)),
                    _mm512_loadu_ps(buf.as_ptr().add(x + 2)),
                )
            };
            let window = _mm512_max_ps(r, _mm512_max_ps(c, _mm512_max_ps(l, ninf)));
            let centres = _mm512_maskz_compress_ps(0x5555, window);
            let n = (wo - ox0).min(8);
            // SAFETY: the first n lanes go to outputs ox0 .. ox0 + n of this row.
            unsafe { _mm512_mask_storeu_ps(row.as_mut_ptr().add(ox0), mask(n), centres) };
        }
    }
}

/// [`max_pool_plane_avx512`] in AVX2 registers, eight columns at a time: the same buffer of
/// the rows' maxima with −∞ on both sides, the window maxima as three shifted loads, and the
/// windows' centres (the even columns) of two registers gathered into one by a shuffle and a
/// lane permutation. The running maximum is the second operand of every `max`, as there.
///
/// # Safety
/// AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn max_pool_plane_avx2(plane: &[f32], h: usize, w: usize, dst: &mut [f32]) {
    use std::arch::x86_64::*;
    let (ho, wo) = (MaxPool3x3s2::out_len(h), MaxPool3x3s2::out_len(w));
    assert!(
        plane.len() == h * w && dst.len() == ho * wo,
        "max pool plane sizes"
    );
    let mut buf = vec![f32::NEG_INFINITY; w + 2 + 32];
    let lanes = |n: usize| {
        _mm256_cmpgt_epi32(
            _mm256_set1_epi32(n.min(8) as i32),
            _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7),
        )
    };
    let ninf = _mm256_set1_ps(f32::NEG_INFINITY);
    for oy in 0..ho {
        let (y0, y1) = ((2 * oy).saturating_sub(1), (2 * oy + 2).min(h));
        for x0 in (0..w).step_by(8) {
            let m = lanes(w - x0);
            let mut acc = ninf;
            for y in y0..y1 {
                // SAFETY: lanes x0 .. x0 + 8 of row y, those past the row masked.
                let v = unsafe { _mm256_maskload_ps(plane.as_ptr().add(y * w + x0), m) };
                acc = _mm256_max_ps(v, acc);
            }
            // Masked-off lanes of the load read 0, not −∞: only the row's lanes are stored.
            // SAFETY: buf holds w + 2 + 32 values; lanes past the row masked.
            unsafe { _mm256_maskstore_ps(buf.as_mut_ptr().add(1 + x0), m, acc) };
        }
        let row = &mut dst[oy * wo..(oy + 1) * wo];
        let window = |x: usize| {
            // SAFETY: x + 2 + 8 ≤ 2·wo + 16 ≤ w + 2 + 32 values of buf (x ≤ 2·ox0 + 8).
            unsafe {
                let l = _mm256_loadu_ps(buf.as_ptr().add(x));
                let c = _mm256_loadu_ps(buf.as_ptr().add(x + 1));
                let r = _mm256_loadu_ps(buf.as_ptr().add(x + 2));
                _mm256_max_ps(r, _mm256_max_ps(c, _mm256_max_ps(l, ninf)))
            }
        };
        for ox0 in (0..wo).step_by(8) {
            let x = 2 * ox0;
            let (lo, hi) = (window(x), window(x + 8));
            // Even lanes of lo and hi, per 128-bit half: lo0 lo2 hi0 hi2 | lo4 lo6 hi4 hi6;
            // then the 64-bit pairs in order 0 2 1 3.
            let even = _mm256_shuffle_ps::<0b10_00_10_00>(lo, hi);
            let centres = _mm256_castpd_ps(_mm256_permute4x64_pd::<0b11_01_10_00>(
                _mm256_castps_pd(even),
            ));
            let n = (wo - ox0).min(8);
            // SAFETY: the first n lanes go to outputs ox0 .. ox0 + n of this row.
            unsafe { _mm256_maskstore_ps(row.as_mut_ptr().add(ox0), lanes(n), centres) };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::test_values::max_abs_diff;
    use candle_core::Tensor;

    #[test]
    fn the_stem_max_pool_matches_candles_with_minus_infinity_padding() {
        let dev = candle_core::Device::Cpu;
        for (h, w) in [(48, 64), (7, 5), (2, 3), (9, 33), (6, 17), (5, 16), (4, 2)] {
            let v: Vec<f32> = (0..2 * 3 * h * w)
                .map(|i| ((i * 7919) % 1000) as f32 / 500.0 - 1.0)
                .collect();
            let x = Tensor::from_vec(v, (2, 3, h, w), &dev).unwrap();
            let ours = x.apply_op1_no_bwd(&MaxPool3x3s2).unwrap();
            // −∞ padding: negative inputs must never lose to the padding.
            let padded = x
                .pad_with_same(2, 1, 1)
                .unwrap()
                .pad_with_same(3, 1, 1)
                .unwrap();
            let reference = padded.max_pool2d_with_stride(3, 2).unwrap();
            assert_eq!(ours.dims(), reference.dims(), "{h}×{w}");
            let d = max_abs_diff(&ours, &reference);
            assert_eq!(d, 0.0, "{h}×{w}");
            // Every kernel set this CPU runs (the default takes one of them) agrees.
            let (ho, wo) = (MaxPool3x3s2::out_len(h), MaxPool3x3s2::out_len(w));
            let input = x.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let want = reference.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            for set in crate::nn::kernel_set::KernelSet::supported_sets() {
                let mut got = vec![0f32; 6 * ho * wo];
                for (plane, dst) in input.chunks(h * w).zip(got.chunks_mut(ho * wo)) {
                    max_pool_plane_on(set, plane, h, w, dst);
                }
                assert_eq!(got, want, "{set:?} {h}×{w}");
            }
        }
    }
}
