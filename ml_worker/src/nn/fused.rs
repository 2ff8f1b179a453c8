//! A fused GroupNorm (+ activation) kernel for contiguous f32 CPU tensors: two passes over the
//! data instead of candle's chain of about ten elementwise and reduction ops, each of which
//! allocates and walks the whole feature map. Exact up to summation order (statistics in f64).

use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// The activation applied after the affine normalisation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Activation {
    /// None.
    Identity,
    /// `max(x, 0)`.
    Relu,
    /// `x·tanh(softplus(x))`.
    Mish,
}

/// GroupNorm over `(B, C, …)` with per-channel weight and bias, then an activation.
#[derive(Debug, Clone)]
pub struct FusedGroupNorm {
    weight: Vec<f32>,
    bias: Vec<f32>,
    groups: usize,
    eps: f64,
    act: Activation,
}

impl FusedGroupNorm {
    /// From the layer's affine parameters (`(C,)` tensors).
    pub fn new(
        weight: &Tensor,
        bias: &Tensor,
        groups: usize,
        eps: f64,
        act: Activation,
    ) -> Result<Self> {
        Ok(Self {
            weight: weight.to_vec1::<f32>()?,
            bias: bias.to_vec1::<f32>()?,
            groups,
            eps,
            act,
        })
    }

    /// Applies the kernel.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        x.apply_op1_no_bwd(self)
    }
}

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

/// Mish, `x·tanh(softplus(x))`, through one exponential instead of three transcendental
/// functions (they were a sixth of a U-Net step): with `e = eˣ`, `tanh(ln(1 + e)) =
/// ((1 + e)² − 1)/((1 + e)² + 1) = n/(n + 2)` for `n = e·(e + 2)`. Above 20 it is `x` to f32
/// precision (and `e` would overflow past 88).
#[inline]
pub fn mish(x: f32) -> f32 {
    if x > 20.0 {
        return x;
    }
    let e = x.exp();
    let n = e * (e + 2.0);
    x * (n / (n + 2.0))
}

/// `dst = act(src · scale + shift)`, the last pass of both normalisations.
#[inline]
fn affine_then(act: Activation, src: &[f32], dst: &mut [f32], scale: f32, shift: f32) {
    match act {
        Activation::Identity => {
            for (d, s) in dst.iter_mut().zip(src) {
                *d = s * scale + shift;
            }
        }
        Activation::Relu => {
            for (d, s) in dst.iter_mut().zip(src) {
                *d = (s * scale + shift).max(0.0);
            }
        }
        Activation::Mish => {
            for (d, s) in dst.iter_mut().zip(src) {
                *d = mish(s * scale + shift);
            }
        }
    }
}

/// Runs `f` on each `(index, (input run, output run))` of `len` values: on rayon's pool when the
/// tensor is large enough to pay for the hand-off.
fn for_each_run<F>(x: &[f32], out: &mut [f32], len: usize, f: F)
where
    F: Fn((usize, (&[f32], &mut [f32]))) + Send + Sync,
{
    if x.len() >= PARALLEL_GROUP_NORM {
        x.par_chunks(len)
            .zip(out.par_chunks_mut(len))
            .enumerate()
            .for_each(f);
    } else {
        x.chunks(len)
            .zip(out.chunks_mut(len))
            .enumerate()
            .for_each(f);
    }
}

/// Tensors at least this large are normalised group by group on rayon's pool (below it the
/// hand-off costs more than it saves).
const PARALLEL_GROUP_NORM: usize = 16 * 1024;

impl CustomOp1 for FusedGroupNorm {
    fn name(&self) -> &'static str {
        "fused-group-norm"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(storage, layout, "fused group norm")?;
        let dims = layout.shape().dims();
        if dims.len() < 3 {
            candle_core::bail!("fused group norm: rank ≥ 3 needed, got {dims:?}");
        }
        let c = dims[1];
        if c != self.weight.len() || !c.is_multiple_of(self.groups) {
            candle_core::bail!(
                "fused group norm: {c} channels for {} weights in {} groups",
                self.weight.len(),
                self.groups
            );
        }
        let spatial: usize = dims[2..].iter().product();
        let cpg = c / self.groups;
        let group_len = cpg * spatial;
        let mut out = vec![0f32; x.len()];
        // Groups are contiguous: group (bi, g) is the `bi · groups + g`-th run of group_len.
        let norm = |(i, (xs, dst)): (usize, (&[f32], &mut [f32]))| {
            let g = i % self.groups;
            let mean = xs.iter().map(|v| *v as f64).sum::<f64>() / group_len as f64;
            let var = xs
                .iter()
                .map(|v| {
                    let d = *v as f64 - mean;
                    d * d
                })
                .sum::<f64>()
                / group_len as f64;
            let inv = (1.0 / (var + self.eps).sqrt()) as f32;
            let mean = mean as f32;
            for ci in 0..cpg {
                let ch = g * cpg + ci;
                let scale = self.weight[ch] * inv;
                let shift = self.bias[ch] - mean * scale;
                let src = &xs[ci * spatial..(ci + 1) * spatial];
                let dst = &mut dst[ci * spatial..(ci + 1) * spatial];
                affine_then(self.act, src, dst, scale, shift);
            }
        };
        for_each_run(x, &mut out, group_len, norm);
        Ok((CpuStorage::F32(out), layout.shape().clone()))
    }
}

/// BatchNorm in eval mode (+ activation) as one pass: per channel `y = x·α + β` with
/// `α = (1 / √(var + ε))·w` and `β = b − mean·α`, as PyTorch's CPU inference kernel computes it,
/// instead of candle's four broadcast ops and a ReLU, each allocating a whole feature map.
#[derive(Debug, Clone)]
pub struct FusedBatchNorm {
    alpha: Vec<f32>,
    beta: Vec<f32>,
    act: Activation,
}

impl FusedBatchNorm {
    /// From the layer's running statistics and affine parameters (`(C,)` tensors).
    pub fn new(
        mean: &Tensor,
        var: &Tensor,
        weight: &Tensor,
        bias: &Tensor,
        eps: f64,
        act: Activation,
    ) -> Result<Self> {
        let (m, v) = (mean.to_vec1::<f32>()?, var.to_vec1::<f32>()?);
        let (w, b) = (weight.to_vec1::<f32>()?, bias.to_vec1::<f32>()?);
        let alpha: Vec<f32> = w
            .iter()
            .zip(&v)
            .map(|(w, v)| (1.0 / (v + eps as f32).sqrt()) * w)
            .collect();
        let beta = b
            .iter()
            .zip(&m)
            .zip(&alpha)
            .map(|((b, m), a)| b - m * a)
            .collect();
        Ok(Self { alpha, beta, act })
    }

    /// Applies the kernel.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        x.apply_op1_no_bwd(self)
    }

    /// The folded per-channel `(α, β)`, for a convolution to apply in its epilogue.
    pub fn folded(&self) -> (&[f32], &[f32]) {
        (&self.alpha, &self.beta)
    }
}

impl CustomOp1 for FusedBatchNorm {
    fn name(&self) -> &'static str {
        "fused-batch-norm"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(storage, layout, "fused batch norm")?;
        let dims = layout.shape().dims();
        if dims.len() < 2 || dims[1] != self.alpha.len() {
            candle_core::bail!(
                "fused batch norm: (B, {}, …) input needed, got {dims:?}",
                self.alpha.len()
            );
        }
        let c = dims[1];
        let spatial: usize = dims[2..].iter().product::<usize>().max(1);
        let mut out = vec![0f32; x.len()];
        let apply = |(i, (src, dst)): (usize, (&[f32], &mut [f32]))| {
            affine_then(self.act, src, dst, self.alpha[i % c], self.beta[i % c]);
        };
        for_each_run(x, &mut out, spatial, apply);
        Ok((CpuStorage::F32(out), layout.shape().clone()))
    }
}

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

/// Unfolds `(1, C, L)` into the `(C·k, Lo)` patch matrix of a 1-D convolution.
#[derive(Debug, Clone, Copy)]
struct Im2Col1d {
    k: usize,
    stride: usize,
    padding: usize,
}

impl Im2Col1d {
    fn out_len(&self, l: usize) -> usize {
        (l + 2 * self.padding - self.k) / self.stride + 1
    }
}

impl CustomOp1 for Im2Col1d {
    fn name(&self) -> &'static str {
        "im2col-1d"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(storage, layout, "im2col-1d")?;
        let &[b, c, l] = layout.shape().dims() else {
            candle_core::bail!("im2col-1d: (1, C, L) input needed");
        };
        if b != 1 {
            candle_core::bail!("im2col-1d: batch 1 only, got {b}");
        }
        let lo = self.out_len(l);
        let mut out = vec![0f32; c * self.k * lo];
        for ci in 0..c {
            let src = &x[ci * l..(ci + 1) * l];
            for kk in 0..self.k {
                let dst = &mut out[(ci * self.k + kk) * lo..(ci * self.k + kk + 1) * lo];
                for (o, d) in dst.iter_mut().enumerate() {
                    let i = (o * self.stride + kk) as isize - self.padding as isize;
                    if i >= 0 && i < l as isize {
                        *d = src[i as usize];
                    }
                }
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((c * self.k, lo))))
    }
}

/// A 1-D convolution with bias as im2col + one product against the kernel packed once at load
/// ([`crate::nn::packed`]). At the U-Net's batch of 1 it is bound by reading its weights, so the
/// kernel is held only packed and each weight is streamed exactly once per sample.
#[derive(Debug, Clone)]
pub struct GemmConv1d {
    kernel: crate::nn::packed::PackedMatMul,
    bias: Tensor,
    unfold: Im2Col1d,
    dims: (usize, usize, usize),
}

impl GemmConv1d {
    /// From a `(C_out, C_in, k)` kernel and a `(C_out,)` bias.
    pub fn new(weight: Tensor, bias: Tensor, stride: usize, padding: usize) -> Result<Self> {
        let (c_out, c_in, k) = weight.dims3()?;
        let values = weight.flatten_all()?.to_vec1::<f32>()?;
        Ok(Self {
            kernel: crate::nn::packed::PackedMatMul(crate::nn::packed::PackedMatrix::from_f32(
                &values,
                c_out,
                c_in * k,
            )),
            bias: bias.reshape((c_out, 1))?,
            unfold: Im2Col1d { k, stride, padding },
            dims: (c_out, c_in, k),
        })
    }

    /// The kernel's shape, `(C_out, C_in, k)`.
    pub fn dims(&self) -> (usize, usize, usize) {
        self.dims
    }

    /// Parameters: kernel and bias.
    pub fn parameter_count(&self) -> usize {
        let (o, i, k) = self.dims;
        o * i * k + o
    }

    /// From now on multiplies with the kernel rounded to bf16: half the weight traffic, an
    /// approximation (see [`crate::nn::packed`]).
    pub fn use_bf16_weights(&mut self) -> Result<()> {
        self.kernel.0 = self.kernel.0.to_bf16();
        Ok(())
    }

    /// `(B, C_in, L)` → `(B, C_out, Lo)`, one sample at a time.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, c, l) = x.dims3()?;
        let lo = self.unfold.out_len(l);
        let mut outs = Vec::with_capacity(b);
        for s in 0..b {
            let xs = x.get(s)?;
            let cols = if self.unfold.k == 1 && self.unfold.stride == 1 && self.unfold.padding == 0
            {
                xs.reshape((c, l))?
            } else {
                xs.contiguous()?
                    .reshape((1, c, l))?
                    .apply_op1_no_bwd(&self.unfold)?
            };
            outs.push(
                cols.contiguous()?
                    .apply_op1_no_bwd(&self.kernel)?
                    .broadcast_add(&self.bias)?,
            );
        }
        Tensor::stack(&outs, 0)?.reshape((b, self.dims.0, lo))
    }
}

/// A 1-D transposed convolution with bias (the U-Net's `Upsample1d`) as one product against the
/// kernel packed once at load, then an overlap-add: `Y (C_out·k × L) = Wᵀ · X (C_in × L)`,
/// `out[o, l·stride + j − padding] += Y[o·k + j, l]`. candle's own transposed convolution took
/// 4.5 ms of each 23 ms U-Net step at the paper's size.
#[derive(Debug, Clone)]
pub struct GemmConvTranspose1d {
    kernel: crate::nn::packed::PackedMatMul,
    bias: Vec<f32>,
    c_in: usize,
    c_out: usize,
    k: usize,
    stride: usize,
    padding: usize,
}

impl GemmConvTranspose1d {
    /// From PyTorch's `(C_in, C_out, k)` kernel and a `(C_out,)` bias.
    pub fn new(weight: Tensor, bias: Tensor, stride: usize, padding: usize) -> Result<Self> {
        let (c_in, c_out, k) = weight.dims3()?;
        let w = weight.flatten_all()?.to_vec1::<f32>()?;
        // Row o·k + j of Wᵀ holds weight[·, o, j].
        let mut wt = vec![0f32; c_out * k * c_in];
        for ci in 0..c_in {
            for o in 0..c_out {
                for j in 0..k {
                    wt[(o * k + j) * c_in + ci] = w[(ci * c_out + o) * k + j];
                }
            }
        }
        Ok(Self {
            kernel: crate::nn::packed::PackedMatMul(crate::nn::packed::PackedMatrix::from_f32(
                &wt,
                c_out * k,
                c_in,
            )),
            bias: bias.to_vec1::<f32>()?,
            c_in,
            c_out,
            k,
            stride,
            padding,
        })
    }

    /// Parameters: kernel and bias.
    pub fn parameter_count(&self) -> usize {
        self.c_in * self.c_out * self.k + self.c_out
    }

    /// From now on multiplies with the kernel rounded to bf16 (see [`crate::nn::packed`]).
    pub fn use_bf16_weights(&mut self) {
        self.kernel.0 = self.kernel.0.to_bf16();
    }

    /// `(B, C_in, L)` → `(B, C_out, (L − 1)·stride − 2·padding + k)`, one sample at a time.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, c, l) = x.dims3()?;
        if c != self.c_in {
            candle_core::bail!(
                "transposed conv: {c} input channels for a {}-channel kernel",
                self.c_in
            );
        }
        let full = (l - 1) * self.stride + self.k;
        if full < 2 * self.padding + 1 {
            candle_core::bail!("transposed conv: input of length {l} is too short");
        }
        let lo = full - 2 * self.padding;
        let mut out = vec![0f32; b * self.c_out * lo];
        for s in 0..b {
            let xs = x.get(s)?.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
            let y = self.kernel.0.matmul(&xs, l);
            let dst = &mut out[s * self.c_out * lo..(s + 1) * self.c_out * lo];
            for o in 0..self.c_out {
                let row = &mut dst[o * lo..(o + 1) * lo];
                row.fill(self.bias[o]);
                for j in 0..self.k {
                    let src = &y[(o * self.k + j) * l..(o * self.k + j + 1) * l];
                    for (i, v) in src.iter().enumerate() {
                        let p = i * self.stride + j;
                        if p >= self.padding && p - self.padding < lo {
                            row[p - self.padding] += v;
                        }
                    }
                }
            }
        }
        Tensor::from_vec(out, (b, self.c_out, lo), x.device())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::test_values::{max_abs_diff, values as vals};

    #[test]
    fn one_exponential_mish_is_the_three_function_one_to_rounding() {
        let mut worst: f64 = 0.0;
        for i in -40_000..=40_000 {
            let x = i as f32 * 1e-3;
            let xd = x as f64;
            let want = xd * (xd.max(0.0) + (-xd.abs()).exp().ln_1p()).tanh();
            let got = mish(x) as f64;
            worst = worst.max((got - want).abs() / want.abs().max(1e-30).max(1e-6));
        }
        assert!(worst < 4e-7, "relative error {worst}");
        assert_eq!(mish(100.0), 100.0);
        assert_eq!(mish(f32::MAX), f32::MAX);
        assert!(mish(-100.0).abs() < 1e-30);
    }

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

    #[test]
    fn transposed_convolution_as_a_product_matches_candles() {
        let dev = candle_core::Device::Cpu;
        let (c_in, c_out, k, l) = (5, 3, 4, 6);
        let w = Tensor::from_vec(vals(c_in * c_out * k, 1), (c_in, c_out, k), &dev).unwrap();
        let b = Tensor::from_vec(vals(c_out, 2), c_out, &dev).unwrap();
        let x = Tensor::from_vec(vals(2 * c_in * l, 3), (2, c_in, l), &dev).unwrap();
        let ours = GemmConvTranspose1d::new(w.clone(), b.clone(), 2, 1)
            .unwrap()
            .forward(&x)
            .unwrap();
        let reference = x
            .conv_transpose1d(&w, 1, 0, 2, 1, 1)
            .unwrap()
            .broadcast_add(&b.reshape((1, c_out, 1)).unwrap())
            .unwrap();
        assert_eq!(ours.dims(), reference.dims());
        assert_eq!(ours.dims(), &[2, c_out, (l - 1) * 2 - 2 + k]);
        let d = max_abs_diff(&ours, &reference);
        assert!(d < 1e-5, "{d}");
    }
}
