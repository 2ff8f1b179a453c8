//! Operations written out as loops with their backward passes, because composing them from
//! candle's element-wise operations costs a full-size tensor (allocation and pass) per step,
//! which on the ResNet's large maps made training an order of magnitude slower than PyTorch:
//!
//! - [`group_norm`]: GroupNorm with its affine parameters, forward and backward in one pass
//!   each over a group;
//! - [`add_relu`]: a residual block's `relu(a + b)`;
//! - [`mish`]: the U-Net's activation `x · tanh(softplus(x))` (nine element-wise tensors
//!   composed, each on one thread, and more in its backward);
//! - [`max_pool_3x3_s2`]: the ResNet stem's `MaxPool2d(3, 2, 1)` (composed from nine strided
//!   views, its backward built a zero-filled copy of the padded input per view).
//!
//! Each is checked against a composed or looped reference (values and gradients) in the tests
//! here and in `layers.rs`, and the whole networks against PyTorch in `tests/gradient_parity.rs`.

use candle_core::{CpuStorage, CustomOp1, CustomOp3, Device, Layout, Shape, Tensor};
use rayon::prelude::*;

use crate::error::Result;

/// The contiguous f32 data of a storage, or an error naming the operation.
pub(crate) fn f32_slice<'a>(
    s: &'a CpuStorage,
    l: &Layout,
    op: &str,
) -> candle_core::Result<&'a [f32]> {
    let data = s.as_slice::<f32>()?;
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => candle_core::bail!("{op}: the input must be contiguous"),
    }
}

/// `len` zeros, written in parallel: `vec![0; len]` of a large buffer that the allocator
/// reuses is a `memset` on the calling thread while the pool's other threads wait, a serial pass
/// over every activation-sized output (the stem's are 141 MB per estimator step).
pub(crate) fn zeros(len: usize) -> Vec<f32> {
    let mut v = Vec::with_capacity(len);
    v.par_extend(rayon::iter::repeat_n(0f32, len));
    v
}

/// Runs `f` on `t`'s f32 values without copying them (a contiguous copy is made first only
/// where `t` is a strided view).
pub(crate) fn with_values<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> candle_core::Result<R> {
    let t = t.contiguous()?;
    let (storage, layout) = t.storage_and_layout();
    let candle_core::Storage::Cpu(cpu) = &*storage else {
        candle_core::bail!("the fused training operations run on the CPU");
    };
    Ok(f(f32_slice(cpu, layout, "fused operation")?))
}

/// The gradient `grad` of a ReLU's output `res`, taken back through it: zero where the output
/// was clipped. In parallel: on one thread, it was a tenth of the residual blocks' backward.
fn through_relu(grad: &Tensor, res: &Tensor) -> candle_core::Result<Vec<f32>> {
    with_values(grad, |g| {
        with_values(res, |y| {
            let mut out = Vec::new();
            g.par_iter()
                .zip(y.par_iter())
                .with_min_len(ELEMENTWISE_CHUNK)
                .map(|(&g, &y)| if y > 0.0 { g } else { 0.0 })
                .collect_into_vec(&mut out);
            out
        })
    })?
}

/// Values summed in `f32` lanes before each partial sum is added in `f64`.
const SUM_BLOCK: usize = 512;
/// Independent `f32` accumulators: two AVX registers, so the compiler vectorises the sums.
const SUM_LANES: usize = 16;

/// `Σ term(aᵢ, bᵢ)` over two slices of one length: in [`SUM_LANES`] `f32` lanes within blocks of
/// [`SUM_BLOCK`], the blocks' sums added in `f64`. A plain `f64` accumulation converts and adds
/// one value at a time and was most of GroupNorm's time; the blocks keep the rounding error of
/// the normalised groups here (up to some 30 000 values) near `f64`'s.
fn lane_sum(a: &[f32], b: &[f32], term: impl Fn(f32, f32) -> f32) -> f64 {
    debug_assert_eq!(a.len(), b.len());
    let mut total = 0f64;
    for (a, b) in a.chunks(SUM_BLOCK).zip(b.chunks(SUM_BLOCK)) {
        let mut acc = [0f32; SUM_LANES];
        let (a_lanes, b_lanes) = (a.chunks_exact(SUM_LANES), b.chunks_exact(SUM_LANES));
        let (a_rest, b_rest) = (a_lanes.remainder(), b_lanes.remainder());
        for (a, b) in a_lanes.zip(b_lanes) {
            for k in 0..SUM_LANES {
                acc[k] += term(a[k], b[k]);
            }
        }
        total += acc.iter().map(|&v| v as f64).sum::<f64>();
        total += a_rest
            .iter()
            .zip(b_rest)
            .map(|(&a, &b)| term(a, b) as f64)
            .sum::<f64>();
    }
    total
}

/// The mean and 1/σ of one group's values (two passes: the squared deviations from the mean,
/// not the difference of two large sums).
fn mean_and_rstd(v: &[f32], eps: f64) -> (f32, f32) {
    let n = v.len() as f64;
    let mean = (lane_sum(v, v, |a, _| a) / n) as f32;
    let var = lane_sum(v, v, |a, _| (a - mean) * (a - mean)) / n;
    (mean, (1.0 / (var + eps).sqrt()) as f32)
}

struct GroupNormOp {
    groups: usize,
    eps: f64,
    /// A ReLU after the affine map (ResNet's `relu(bn(conv(x)))` in one pass).
    relu: bool,
}

/// One (sample, group)'s values in GroupNorm's backward, channel after channel.
struct GroupSlices<'a> {
    /// The input.
    x: &'a [f32],
    /// The output's gradient.
    grad: &'a [f32],
    /// The output, where a ReLU follows (its gradient is zero where the output was clipped).
    relu_out: Option<&'a [f32]>,
    /// The group's channels' scales.
    weight: &'a [f32],
}

impl GroupNormOp {
    /// Per (sample, group): mean and 1/σ of `x (B, C, S)`.
    fn stats(&self, x: &[f32], b: usize, c: usize, s: usize) -> Vec<(f32, f32)> {
        let n = c / self.groups * s;
        (0..b * self.groups)
            .into_par_iter()
            .map(|bg| mean_and_rstd(&x[bg * n..(bg + 1) * n], self.eps))
            .collect()
    }

    /// One (sample, group)'s backward, everything in one task while the group's values are in
    /// cache: its statistics, each channel's Σ dy and Σ dy·x̂ (returned, for the affine
    /// parameters' gradients), then `dx = rstd · (w·dy − mean(w·dy) − x̂ · mean(w·dy·x̂))` into
    /// every value of `dx`. `dy` is scratch of the group's size.
    fn group_backward(
        &self,
        g: GroupSlices<'_>,
        dy: &mut [f32],
        dx: &mut [std::mem::MaybeUninit<f32>],
    ) -> Vec<(f32, f32)> {
        let s = g.x.len() / g.weight.len();
        match g.relu_out {
            Some(y) => {
                for ((d, &gv), &y) in dy.iter_mut().zip(g.grad).zip(y) {
                    *d = if y > 0.0 { gv } else { 0.0 };
                }
            }
            None => dy.copy_from_slice(g.grad),
        }
        let (mean, rstd) = mean_and_rstd(g.x, self.eps);
        let sums: Vec<(f32, f32)> = (0..g.weight.len())
            .map(|j| {
                let (dyj, xj) = (&dy[j * s..(j + 1) * s], &g.x[j * s..(j + 1) * s]);
                let sg = lane_sum(dyj, dyj, |d, _| d);
                let sgx = lane_sum(dyj, xj, |d, x| d * (x - mean)) * rstd as f64;
                (sg as f32, sgx as f32)
            })
            .collect();
        let n = g.x.len() as f32;
        let (mut a, mut b) = (0f32, 0f32);
        for (&w, &(sg, sgx)) in g.weight.iter().zip(&sums) {
            a += w * sg;
            b += w * sgx;
        }
        let (a, b) = (a / n, b / n);
        for (j, &w) in g.weight.iter().enumerate() {
            let dst = &mut dx[j * s..(j + 1) * s];
            for ((d, &dyv), &x) in dst
                .iter_mut()
                .zip(&dy[j * s..(j + 1) * s])
                .zip(&g.x[j * s..(j + 1) * s])
            {
                d.write(rstd * (w * dyv - a - (x - mean) * rstd * b));
            }
        }
        sums
    }
}

impl CustomOp3 for GroupNormOp {
    fn name(&self) -> &'static str {
        "group-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, "group-norm")?;
        let (w, bias) = (
            f32_slice(s2, l2, "group-norm")?,
            f32_slice(s3, l3, "group-norm")?,
        );
        let dims = l1.shape().dims();
        let (b, c) = (dims[0], dims[1]);
        let s: usize = dims[2..].iter().product();
        let stats = self.stats(x, b, c, s);
        let cg = c / self.groups;
        let mut out = zeros(x.len());
        out.par_chunks_mut(s).enumerate().for_each(|(bc, dst)| {
            let (bi, ch) = (bc / c, bc % c);
            let (mean, rstd) = stats[bi * self.groups + ch / cg];
            let (scale, shift) = (rstd * w[ch], bias[ch] - mean * rstd * w[ch]);
            let floor = if self.relu { 0.0 } else { f32::NEG_INFINITY };
            for (d, &v) in dst.iter_mut().zip(&x[bc * s..(bc + 1) * s]) {
                *d = (v * scale + shift).max(floor);
            }
        });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _bias: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let dims = x.dims().to_vec();
        let (b, c) = (dims[0], dims[1]);
        let s: usize = dims[2..].iter().product();
        let wv = w.to_vec1::<f32>()?;
        let cg = c / self.groups;
        let per_group = cg * s;
        let (dx, sums) = with_values(x, |xv| {
            with_values(grad, |gv| {
                with_values(res, |res| {
                    // The ReLU's output, when there is one: the gradient is zero where it clipped.
                    let yv = self.relu.then_some(res);
                    let mut dx = Vec::with_capacity(xv.len());
                    let sums: Vec<Vec<(f32, f32)>> = dx.spare_capacity_mut()[..xv.len()]
                        .par_chunks_mut(per_group)
                        .enumerate()
                        .map_init(
                            || vec![0f32; per_group],
                            |dy, (bg, dst)| {
                                let at = bg * per_group..(bg + 1) * per_group;
                                let gi = bg % self.groups;
                                self.group_backward(
                                    GroupSlices {
                                        x: &xv[at.clone()],
                                        grad: &gv[at.clone()],
                                        relu_out: yv.map(|y| &y[at]),
                                        weight: &wv[gi * cg..(gi + 1) * cg],
                                    },
                                    dy,
                                    dst,
                                )
                            },
                        )
                        .collect();
                    // SAFETY: the (sample, group) chunks of `cg·s` values cover `0..len`, and
                    // `group_backward` writes every value of its chunk.
                    unsafe { dx.set_len(xv.len()) };
                    (dx, sums.concat())
                })
            })
        })???;
        let mut dw = vec![0f32; c];
        let mut db = vec![0f32; c];
        for bi in 0..b {
            for ch in 0..c {
                let (sg, sgx) = sums[bi * c + ch];
                db[ch] += sg;
                dw[ch] += sgx;
            }
        }
        Ok((
            Some(Tensor::from_vec(dx, dims.as_slice(), &Device::Cpu)?),
            Some(Tensor::from_vec(dw, c, &Device::Cpu)?),
            Some(Tensor::from_vec(db, c, &Device::Cpu)?),
        ))
    }
}

/// GroupNorm of `x (B, C, …)` in `groups` groups with per-channel `weight` and `bias`, and a
/// ReLU after it when `relu`.
pub fn group_norm(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    groups: usize,
    eps: f64,
    relu: bool,
) -> Result<Tensor> {
    Ok(x.contiguous()?
        .apply_op3(weight, bias, GroupNormOp { groups, eps, relu })?)
}

struct AddRelu;

impl candle_core::CustomOp2 for AddRelu {
    fn name(&self) -> &'static str {
        "add-relu"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (a, b) = (
            f32_slice(s1, l1, "add-relu")?,
            f32_slice(s2, l2, "add-relu")?,
        );
        if l1.shape() != l2.shape() {
            candle_core::bail!(
                "add-relu: shapes {:?} and {:?} differ",
                l1.shape(),
                l2.shape()
            );
        }
        let mut out = Vec::new();
        a.par_iter()
            .zip(b.par_iter())
            .with_min_len(ELEMENTWISE_CHUNK)
            .map(|(&a, &b)| (a + b).max(0.0))
            .collect_into_vec(&mut out);
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        _a: &Tensor,
        _b: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let g: Vec<f32> = through_relu(grad, res)?;
        let g = Tensor::from_vec(g, res.dims(), &Device::Cpu)?;
        Ok((Some(g.clone()), Some(g)))
    }
}

/// `relu(a + b)` of two tensors of one shape (a residual block's end) in one pass.
pub fn add_relu(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    Ok(a.contiguous()?.apply_op2(&b.contiguous()?, AddRelu)?)
}

/// Values per task of the element-wise operations.
const ELEMENTWISE_CHUNK: usize = 1 << 14;

/// Mish and its derivative at `x`: `mish(x) = x · t` with `t = tanh(softplus(x))`, and
/// `mish'(x) = t + x · (1 − t²) · σ(x)`, softplus' derivative being the logistic σ.
///
/// With `n = eˣ`, `tanh(ln(1 + n)) = n(n + 2) / (n(n + 2) + 2)`: one exponential instead of
/// an exponential, a logarithm and a tanh (those three were most of the operation's time).
/// Written with `e = e^−|x| ≤ 1` on either side (for `x ≥ 0`, numerator and denominator
/// multiplied by `e²`), so that nothing overflows for large |x|.
fn mish_and_slope(x: f32) -> (f32, f32) {
    let e = (-x.abs()).exp();
    let (t, sigmoid) = if x >= 0.0 {
        let num = 1.0 + 2.0 * e;
        (num / (num + 2.0 * e * e), 1.0 / (1.0 + e))
    } else {
        let num = e * (e + 2.0);
        (num / (num + 2.0), e / (1.0 + e))
    };
    (x * t, t + x * (1.0 - t * t) * sigmoid)
}

struct Mish;

impl CustomOp1 for Mish {
    fn name(&self) -> &'static str {
        "mish"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = f32_slice(s, l, "mish")?;
        let mut out = Vec::new();
        x.par_iter()
            .with_min_len(ELEMENTWISE_CHUNK)
            .map(|&x| mish_and_slope(x).0)
            .collect_into_vec(&mut out);
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }

    fn bwd(
        &self,
        arg: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        let dx: Vec<f32> = with_values(arg, |x| {
            with_values(grad, |g| {
                let mut dx = Vec::new();
                x.par_iter()
                    .zip(g.par_iter())
                    .with_min_len(ELEMENTWISE_CHUNK)
                    .map(|(&x, &g)| g * mish_and_slope(x).1)
                    .collect_into_vec(&mut dx);
                dx
            })
        })??;
        Ok(Some(Tensor::from_vec(dx, arg.dims(), &Device::Cpu)?))
    }
}

/// `mish(x) = x · tanh(softplus(x))` element by element, forward and backward in one pass
/// each, finite for large |x|.
pub fn mish(x: &Tensor) -> Result<Tensor> {
    Ok(x.contiguous()?.apply_op1(Mish)?)
}

/// `MaxPool2d(3, stride 2, padding 1)` over `(B, C, H, W)` planes, with PyTorch's semantics:
/// padding counts as −∞, and the backward sends each output's gradient to the first maximum of
/// its window in row-major order (a NaN counts as the maximum, so it propagates).
#[derive(Debug, Clone, Copy)]
struct MaxPool3x3S2 {
    h: usize,
    w: usize,
    ho: usize,
    wo: usize,
}

/// The larger of two values, a NaN winning (PyTorch's pooling propagates NaNs).
fn nan_max(a: f32, b: f32) -> f32 {
    if a > b || a.is_nan() { a } else { b }
}

impl MaxPool3x3S2 {
    /// The input rows of output row `i`'s windows (and likewise the columns of column `j`'s):
    /// `2i − 1 ..= 2i + 1`, clipped to the plane (the padding is −∞).
    fn window(i: usize, len: usize) -> std::ops::Range<usize> {
        (2 * i).saturating_sub(1)..(2 * i + 2).min(len)
    }

    /// One plane's outputs: per output row, the element-wise maximum of its two or three input
    /// rows (a vectorised pass), then the maximum of each window's columns in that. Taken one
    /// window of nine at a time, with the first maximum's index, forward and backward were
    /// each as long as the stem's GroupNorm.
    fn pool_plane(&self, src: &[f32], dst: &mut [f32], rows: &mut [f32]) {
        for (i, out) in dst.chunks_mut(self.wo).enumerate() {
            let mut input_rows = Self::window(i, self.h).map(|r| &src[r * self.w..][..self.w]);
            rows.copy_from_slice(input_rows.next().expect("a window has a row"));
            for row in input_rows {
                for (m, &v) in rows.iter_mut().zip(row) {
                    *m = nan_max(*m, v);
                }
            }
            for (j, o) in out.iter_mut().enumerate() {
                *o = Self::window(j, self.w)
                    .map(|q| rows[q])
                    .reduce(nan_max)
                    .expect("a window has a column");
            }
        }
    }

    /// The index within the plane of the first value of output `(i, j)`'s window, in row-major
    /// order, that equals its maximum `m` (or is a NaN, where the maximum is one): where
    /// PyTorch sends the output's gradient.
    fn first_maximum(&self, plane: &[f32], i: usize, j: usize, m: f32) -> usize {
        let cols = Self::window(j, self.w);
        for r in Self::window(i, self.h) {
            let row = &plane[r * self.w..][cols.clone()];
            let found = if m.is_nan() {
                row.iter().position(|v| v.is_nan())
            } else {
                row.iter().position(|&v| v == m)
            };
            if let Some(q) = found {
                return r * self.w + cols.start + q;
            }
        }
        unreachable!("the maximum is one of its window's values")
    }
}

impl CustomOp1 for MaxPool3x3S2 {
    fn name(&self) -> &'static str {
        "max-pool-3x3-s2"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = f32_slice(s, l, "max-pool")?;
        let (b, c, _, _) = l.shape().dims4()?;
        let (plane, out_plane) = (self.h * self.w, self.ho * self.wo);
        let mut out = zeros(b * c * out_plane);
        out.par_chunks_mut(out_plane)
            .zip(x.par_chunks(plane))
            .for_each_init(
                || vec![0f32; self.w],
                |rows, (dst, src)| self.pool_plane(src, dst, rows),
            );
        Ok((CpuStorage::F32(out), Shape::from((b, c, self.ho, self.wo))))
    }

    fn bwd(
        &self,
        arg: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        let (plane, out_plane) = (self.h * self.w, self.ho * self.wo);
        let mut dx = zeros(arg.elem_count());
        with_values(arg, |x| {
            with_values(res, |y| {
                with_values(grad, |g| {
                    dx.par_chunks_mut(plane)
                        .zip(x.par_chunks(plane))
                        .zip(y.par_chunks(out_plane).zip(g.par_chunks(out_plane)))
                        .for_each(|((dst, src), (y, g))| {
                            for (k, (&m, &gk)) in y.iter().zip(g).enumerate() {
                                dst[self.first_maximum(src, k / self.wo, k % self.wo, m)] += gk;
                            }
                        })
                })
            })
        })???;
        Ok(Some(Tensor::from_vec(dx, arg.dims(), &Device::Cpu)?))
    }
}

/// `nn.MaxPool2d(3, stride 2, padding 1)` of `x (B, C, H, W)` (ResNet's stem), with PyTorch's
/// forward and backward. candle's own max-pool has a backward only when kernel = stride.
pub fn max_pool_3x3_s2(x: &Tensor) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    let op = MaxPool3x3S2 {
        h,
        w,
        ho: (h - 1) / 2 + 1,
        wo: (w - 1) / 2 + 1,
    };
    Ok(x.contiguous()?.apply_op1(op)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::{close, grads_under, randn, values};
    use candle_core::{DType, Var};

    #[test]
    fn group_norm_matches_the_composed_version_with_gradients() {
        for (shape, groups, relu) in [
            (vec![2, 8, 5, 3], 4, false),
            (vec![2, 8, 5, 3], 2, true),
            (vec![3, 6, 7], 1, false),
            (vec![1, 4, 2, 2], 4, true),
            // Groups longer than a summation block, with a remainder of lanes and of blocks.
            (vec![2, 8, 37, 29], 2, true),
        ] {
            let c = shape[1];
            let x = Var::from_tensor(&randn(&shape, 1)).unwrap();
            let w = Var::from_tensor(&randn(&[c], 2).affine(0.3, 1.0).unwrap()).unwrap();
            let b = Var::from_tensor(&randn(&[c], 3)).unwrap();
            let up = randn(&shape, 4);
            let fused = group_norm(
                x.as_tensor(),
                w.as_tensor(),
                b.as_tensor(),
                groups,
                1e-5,
                relu,
            )
            .unwrap();
            let gn = candle_nn::GroupNorm::new(
                w.as_tensor().clone(),
                b.as_tensor().clone(),
                c,
                groups,
                1e-5,
            )
            .unwrap();
            let mut composed = candle_core::Module::forward(&gn, x.as_tensor()).unwrap();
            if relu {
                composed = composed.relu().unwrap();
            }
            close(&fused, &composed, 1e-5);
            let g1 = grads_under(&fused, &up);
            let g2 = grads_under(&composed, &up);
            for v in [&x, &w, &b] {
                close(
                    g1.get(v.as_tensor()).unwrap(),
                    g2.get(v.as_tensor()).unwrap(),
                    1e-4,
                );
            }
        }
    }

    #[test]
    fn mish_matches_the_composed_version_with_gradients_and_stays_finite() {
        let x = Var::from_tensor(&randn(&[3, 40, 17], 11).affine(4.0, 0.0).unwrap()).unwrap();
        let up = randn(&[3, 40, 17], 12);
        let fused = mish(x.as_tensor()).unwrap();
        // The composed definition, autograd through candle's own operations.
        let t = x.as_tensor();
        let softplus = (t.relu().unwrap()
            + (t.abs().unwrap().neg().unwrap().exp().unwrap() + 1.0)
                .unwrap()
                .log()
                .unwrap())
        .unwrap();
        let composed = (t * softplus.tanh().unwrap()).unwrap();
        close(&fused, &composed, 1e-5);
        let g1 = grads_under(&fused, &up);
        let g2 = grads_under(&composed, &up);
        close(
            g1.get(x.as_tensor()).unwrap(),
            g2.get(x.as_tensor()).unwrap(),
            1e-5,
        );
        // Far out on both sides: the identity and zero, with their slopes, and no overflow.
        let far = Var::from_tensor(
            &Tensor::new(&[-100f32, -5.0, 0.0, 5.0, 100.0], &Device::Cpu).unwrap(),
        )
        .unwrap();
        let y = mish(far.as_tensor()).unwrap();
        let v = y.to_vec1::<f32>().unwrap();
        assert!(
            (v[4] - 100.0).abs() < 1e-4 && v[0].abs() < 1e-4 && v[2] == 0.0,
            "{v:?}"
        );
        let g = y.sum_all().unwrap().backward().unwrap();
        let g = g.get(far.as_tensor()).unwrap().to_vec1::<f32>().unwrap();
        assert!(g.iter().all(|e| e.is_finite()), "{g:?}");
        assert!((g[4] - 1.0).abs() < 1e-4 && g[0].abs() < 1e-4, "{g:?}");
        // mish'(0) = tanh(ln 2) = 0.6.
        assert!((g[2] - 0.6).abs() < 1e-6, "{g:?}");
        // Against the definition in f64 over a grid, value and slope (by central difference).
        let reference = |x: f64| x * x.exp().ln_1p().tanh();
        for i in -300..=300 {
            let x = i as f64 * 0.1 + 0.013;
            let (m, d) = mish_and_slope(x as f32);
            let want_d = (reference(x + 1e-6) - reference(x - 1e-6)) / 2e-6;
            assert!(
                (m as f64 - reference(x)).abs() <= 1e-6 * (1.0 + x.abs()),
                "mish({x}) = {m}"
            );
            assert!(
                (d as f64 - want_d).abs() <= 1e-5,
                "mish'({x}) = {d}, want {want_d}"
            );
        }
    }

    #[test]
    fn add_relu_matches_the_composed_version_with_gradients() {
        let a = Var::from_tensor(&randn(&[3, 4, 5], 7)).unwrap();
        let b = Var::from_tensor(&randn(&[3, 4, 5], 8)).unwrap();
        let up = randn(&[3, 4, 5], 9);
        let fused = add_relu(a.as_tensor(), b.as_tensor()).unwrap();
        let composed = (a.as_tensor() + b.as_tensor()).unwrap().relu().unwrap();
        close(&fused, &composed, 0.0);
        let g1 = grads_under(&fused, &up);
        let g2 = grads_under(&composed, &up);
        for v in [&a, &b] {
            close(
                g1.get(v.as_tensor()).unwrap(),
                g2.get(v.as_tensor()).unwrap(),
                0.0,
            );
        }
    }

    #[test]
    fn max_pool_equals_the_padded_3x3_pool_for_odd_and_even_sizes() {
        // Negative inputs too: the padding is −∞, not zero.
        for (h, w) in [(7, 9), (8, 6), (5, 5), (2, 3), (1, 1)] {
            let x = randn(&[1, 2, h, w], (h * w) as u64);
            let got = max_pool_3x3_s2(&x).unwrap();
            // Reference: pad with −∞ and take every 3×3 window at stride 2.
            let v = values(&x);
            let (ho, wo) = ((h - 1) / 2 + 1, (w - 1) / 2 + 1);
            let mut want = vec![0f32; 2 * ho * wo];
            for c in 0..2 {
                for i in 0..ho {
                    for j in 0..wo {
                        let mut m = f32::NEG_INFINITY;
                        for di in 0..3 {
                            for dj in 0..3 {
                                let (r, q) = ((2 * i + di) as isize - 1, (2 * j + dj) as isize - 1);
                                if r >= 0 && q >= 0 && (r as usize) < h && (q as usize) < w {
                                    m = m.max(v[c * h * w + r as usize * w + q as usize]);
                                }
                            }
                        }
                        want[c * ho * wo + i * wo + j] = m;
                    }
                }
            }
            let want = Tensor::from_vec(want, (1, 2, ho, wo), &Device::Cpu).unwrap();
            close(&got, &want, 0.0);
        }
    }

    #[test]
    fn max_pool_sends_each_gradient_to_its_maximum_once() {
        // Distinct values: each output's gradient reaches exactly its window's maximum.
        let v: Vec<f32> = (0..35).map(|i| ((i * 17) % 35) as f32).collect();
        let x = Var::from_tensor(&Tensor::from_vec(v.clone(), (1, 1, 5, 7), &Device::Cpu).unwrap())
            .unwrap();
        let y = max_pool_3x3_s2(x.as_tensor()).unwrap();
        let g = y.sum_all().unwrap().backward().unwrap();
        let g = values(g.get(x.as_tensor()).unwrap());
        // The total equals the number of outputs (one unit each), on window maxima only.
        assert_eq!(g.iter().sum::<f32>(), (3 * 4) as f32);
        let y = values(&y);
        for (i, &gi) in g.iter().enumerate() {
            if gi > 0.0 {
                assert!(y.contains(&v[i]));
            }
        }
    }

    #[test]
    fn max_pool_sends_a_tied_windows_gradient_to_its_first_maximum() {
        // PyTorch's rule: the first maximum in row-major order takes the whole gradient.
        let x = Var::from_tensor(&Tensor::ones((1, 1, 3, 3), DType::F32, &Device::Cpu).unwrap())
            .unwrap();
        let y = max_pool_3x3_s2(x.as_tensor()).unwrap();
        assert_eq!(y.dims(), &[1, 1, 2, 2]);
        let g = y.sum_all().unwrap().backward().unwrap();
        let g = g.get(x.as_tensor()).unwrap().flatten_all().unwrap();
        // Windows (rows, cols): (0..2, 0..2), (0..2, 1..3), (1..3, 0..2), (1..3, 1..3).
        let want = [1f32, 1.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0];
        assert_eq!(g.to_vec1::<f32>().unwrap(), want);
    }

    /// The window's first maximum in row-major order, a NaN counting as the maximum: PyTorch's
    /// rule, one window at a time.
    fn first_argmax(plane: &[f32], (h, w): (usize, usize), i: usize, j: usize) -> usize {
        let mut best = None::<usize>;
        for r in (2 * i).saturating_sub(1)..(2 * i + 2).min(h) {
            for q in (2 * j).saturating_sub(1)..(2 * j + 2).min(w) {
                let v = plane[r * w + q];
                let better = match best {
                    None => true,
                    Some(b) => v > plane[b] || (v.is_nan() && !plane[b].is_nan()),
                };
                if better {
                    best = Some(r * w + q);
                }
            }
        }
        best.unwrap()
    }

    #[test]
    fn max_pool_routes_gradients_as_the_window_by_window_rule_does_with_ties_and_nans() {
        // Few distinct values, so that most windows tie; a NaN in one plane.
        let (b, c, h, w) = (2, 3, 9, 8);
        let mut v: Vec<f32> = (0..b * c * h * w)
            .map(|i| ((i * 7919) % 5) as f32 - 2.0)
            .collect();
        v[17] = f32::NAN;
        let x = Var::from_tensor(&Tensor::from_vec(v.clone(), (b, c, h, w), &Device::Cpu).unwrap())
            .unwrap();
        let y = max_pool_3x3_s2(x.as_tensor()).unwrap();
        let (ho, wo) = ((h - 1) / 2 + 1, (w - 1) / 2 + 1);
        let up = randn(&[b, c, ho, wo], 5);
        let g = grads_under(&y, &up);
        let got = values(g.get(x.as_tensor()).unwrap());
        let yv = values(&y);
        let upv = values(&up);
        let mut want = vec![0f32; v.len()];
        for p in 0..b * c {
            let plane = &v[p * h * w..(p + 1) * h * w];
            for i in 0..ho {
                for j in 0..wo {
                    let at = first_argmax(plane, (h, w), i, j);
                    let m = yv[p * ho * wo + i * wo + j];
                    assert!(m == plane[at] || (m.is_nan() && plane[at].is_nan()));
                    want[p * h * w + at] += upv[p * ho * wo + i * wo + j];
                }
            }
        }
        assert_eq!(got, want);
    }

    #[test]
    fn max_pool_propagates_a_nan() {
        let mut v = vec![0.5f32; 25];
        v[12] = f32::NAN;
        let x = Tensor::from_vec(v, (1, 1, 5, 5), &Device::Cpu).unwrap();
        let y = max_pool_3x3_s2(&x).unwrap().flatten_all().unwrap();
        let y = y.to_vec1::<f32>().unwrap();
        // Pixel (2, 2) lies in output (1, 1)'s window (rows and columns 1..=3) and no other.
        assert!(y[4].is_nan(), "{y:?}");
        assert_eq!(y.iter().filter(|v| v.is_nan()).count(), 1);
    }
}
