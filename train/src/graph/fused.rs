//! Operations written out as loops with their backward passes, because composing them from
//! candle's element-wise operations costs a full-size tensor (allocation and pass) per step,
//! which on the ResNet's large maps made training an order of magnitude slower than PyTorch:
//!
//! - [`conv2d`]: a 2-D convolution as its input unfolded to columns `(C·k², B·Ho·Wo)` (im2col)
//!   and one matrix product, whose backward folds the columns' gradient back into the pixels
//!   they came from (col2im) and skips it for an input that needs none;
//! - [`group_norm`]: GroupNorm with its affine parameters, forward and backward in one pass
//!   each over a group;
//! - [`add_relu`]: a residual block's `relu(a + b)`;
//! - [`max_pool_3x3_s2`]: the ResNet stem's `MaxPool2d(3, 2, 1)` (composed from nine strided
//!   views, its backward built a zero-filled copy of the padded input per view).
//!
//! Each is checked against a composed or looped reference (values and gradients) in the tests
//! here and in `layers.rs`, and the whole networks against PyTorch in `tests/gradient_parity.rs`.

use candle_core::{CpuStorage, CustomOp1, CustomOp3, DType, Device, Layout, Shape, Tensor};
use rayon::prelude::*;

use crate::error::Result;

/// The contiguous f32 data of a storage, or an error naming the operation.
fn f32_slice<'a>(s: &'a CpuStorage, l: &Layout, op: &str) -> candle_core::Result<&'a [f32]> {
    let data = s.as_slice::<f32>()?;
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => candle_core::bail!("{op}: the input must be contiguous"),
    }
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
/// was clipped.
fn through_relu(grad: &Tensor, res: &Tensor) -> candle_core::Result<Vec<f32>> {
    with_values(grad, |g| {
        with_values(res, |y| {
            g.iter()
                .zip(y)
                .map(|(&g, &y)| if y > 0.0 { g } else { 0.0 })
                .collect()
        })
    })?
}

/// Geometry of a convolution's unfolding.
#[derive(Debug, Clone, Copy)]
struct Unfold {
    b: usize,
    c: usize,
    h: usize,
    w: usize,
    k: usize,
    stride: usize,
    padding: usize,
    ho: usize,
    wo: usize,
}

impl Unfold {
    fn new(dims: &[usize], k: usize, stride: usize, padding: usize) -> Self {
        let (b, c, h, w) = (dims[0], dims[1], dims[2], dims[3]);
        Self {
            b,
            c,
            h,
            w,
            k,
            stride,
            padding,
            ho: (h + 2 * padding - k) / stride + 1,
            wo: (w + 2 * padding - k) / stride + 1,
        }
    }

    /// For output position `o` along an axis of input length `n` and tap `d`: the input index.
    fn source(&self, o: usize, d: usize, n: usize) -> Option<usize> {
        let i = (o * self.stride + d) as isize - self.padding as isize;
        (i >= 0 && (i as usize) < n).then_some(i as usize)
    }

    /// The output positions `lo..hi` (of `outs` along an axis of input length `n`) whose tap
    /// `d` falls inside the input, so the inner loops need no per-element test.
    fn inside_outputs(&self, d: usize, n: usize, outs: usize) -> std::ops::Range<usize> {
        let (s, p) = (self.stride, self.padding);
        let lo = p.saturating_sub(d).div_ceil(s);
        // o·s + d − p ≤ n − 1  ⇔  o ≤ (n − 1 + p − d) / s.
        let hi = if n + p > d {
            ((n - 1 + p - d) / s + 1).min(outs)
        } else {
            0
        };
        lo..hi.max(lo)
    }

    /// The taps `lo..hi` of output position `o` (along an axis of input length `n`) that fall
    /// inside the input: one contiguous run of the input row.
    fn inside_taps(&self, o: usize, n: usize) -> std::ops::Range<usize> {
        let start = o * self.stride;
        let lo = self.padding.saturating_sub(start).min(self.k);
        let hi = (n + self.padding).saturating_sub(start).min(self.k);
        lo..hi.max(lo)
    }

    fn cols(&self) -> usize {
        self.b * self.ho * self.wo
    }
}

impl Unfold {
    /// The columns `(C·k², B·Ho·Wo)` of `x (B, C, H, W)` (row `(c·k + di)·k + dj`, column
    /// `(b·Ho + oy)·Wo + ox`), zero outside the image.
    fn columns(&self, x: &[f32]) -> Vec<f32> {
        let u = self;
        let (n, plane) = (u.cols(), u.h * u.w);
        let mut out = vec![0f32; u.c * u.k * u.k * n];
        out.par_chunks_mut(n).enumerate().for_each(|(row, dst)| {
            let (c, tap) = (row / (u.k * u.k), row % (u.k * u.k));
            let (di, dj) = (tap / u.k, tap % u.k);
            for b in 0..u.b {
                let src = &x[(b * u.c + c) * plane..(b * u.c + c + 1) * plane];
                for oy in 0..u.ho {
                    let d = &mut dst[(b * u.ho + oy) * u.wo..(b * u.ho + oy + 1) * u.wo];
                    let Some(y) = u.source(oy, di, u.h) else {
                        continue;
                    };
                    let line = &src[y * u.w..(y + 1) * u.w];
                    let inside = u.inside_outputs(dj, u.w, u.wo);
                    if inside.is_empty() {
                        continue;
                    }
                    // First input column of the run: ox·s + dj − p at ox = inside.start.
                    let first = inside.start * u.stride + dj - u.padding;
                    if u.stride == 1 {
                        d[inside.clone()].copy_from_slice(&line[first..first + inside.len()]);
                        continue;
                    }
                    for (v, &a) in d[inside]
                        .iter_mut()
                        .zip(line[first..].iter().step_by(u.stride))
                    {
                        *v = a;
                    }
                }
            }
        });
        out
    }

    /// The same columns pixel-major, `(B·Ho·Wo, C·k²)`: row `(b·Ho + oy)·Wo + ox`, column
    /// `(c·k + di)·k + dj`. The forward product reads them as its left operand, which the
    /// matrix-product kernels pack far faster in this layout (measured: the stem's forward
    /// product 12.5 → 6.4 ms).
    fn pixel_columns(&self, x: &[f32]) -> Vec<f32> {
        let u = self;
        let (taps, plane) = (u.c * u.k * u.k, u.h * u.w);
        // Per output column: the taps inside the image and where their run starts in the row.
        let runs: Vec<(std::ops::Range<usize>, usize)> = (0..u.wo)
            .map(|ox| {
                let t = u.inside_taps(ox, u.w);
                let first = if t.is_empty() {
                    0
                } else {
                    ox * u.stride + t.start - u.padding
                };
                (t, first)
            })
            .collect();
        let mut out = vec![0f32; u.cols() * taps];
        out.par_chunks_mut(u.wo * taps)
            .enumerate()
            .for_each(|(line, dst)| {
                let (b, oy) = (line / u.ho, line % u.ho);
                for c in 0..u.c {
                    let src = &x[(b * u.c + c) * plane..(b * u.c + c + 1) * plane];
                    for di in 0..u.k {
                        let Some(y) = u.source(oy, di, u.h) else {
                            continue;
                        };
                        let src = &src[y * u.w..(y + 1) * u.w];
                        let at = (c * u.k + di) * u.k;
                        for (ox, (t, first)) in runs.iter().enumerate() {
                            if t.is_empty() {
                                continue;
                            }
                            let to = ox * taps + at;
                            copy_run(
                                &mut dst[to + t.start..to + t.end],
                                &src[*first..first + t.len()],
                            );
                        }
                    }
                }
            });
        out
    }

    /// The fold, the unfolding's adjoint: each column entry of `g (C·k², B·Ho·Wo)` summed back
    /// into the pixel it came from, `(B, C, H, W)`.
    fn fold(&self, g: &[f32]) -> Vec<f32> {
        let u = self;
        let (n, plane) = (u.cols(), u.h * u.w);
        // Channel-major `(C, B, H, W)` first, so each channel's sums stay on one thread.
        let mut by_channel = vec![0f32; u.c * u.b * plane];
        by_channel
            .par_chunks_mut(u.b * plane)
            .enumerate()
            .for_each(|(c, dst)| {
                for tap in 0..u.k * u.k {
                    let (di, dj) = (tap / u.k, tap % u.k);
                    let row = &g[(c * u.k * u.k + tap) * n..(c * u.k * u.k + tap + 1) * n];
                    for b in 0..u.b {
                        for oy in 0..u.ho {
                            let Some(y) = u.source(oy, di, u.h) else {
                                continue;
                            };
                            let src = &row[(b * u.ho + oy) * u.wo..(b * u.ho + oy + 1) * u.wo];
                            let line = &mut dst[b * plane + y * u.w..b * plane + (y + 1) * u.w];
                            let inside = u.inside_outputs(dj, u.w, u.wo);
                            if inside.is_empty() {
                                continue;
                            }
                            let first = inside.start * u.stride + dj - u.padding;
                            for (a, v) in
                                line[first..].iter_mut().step_by(u.stride).zip(&src[inside])
                            {
                                *a += v;
                            }
                        }
                    }
                }
            });
        swap_leading_axes(&by_channel, u.c, u.b, plane)
    }
}

/// `dst` ← `src` for the short runs of one kernel row: the common kernel widths as fixed-size
/// moves, which the compiler inlines, where `copy_from_slice` of an unknown length is a call to
/// `memcpy` per run (the 3 × 3 unfolding spent two thirds of its time in those calls).
fn copy_run(dst: &mut [f32], src: &[f32]) {
    fn fixed<const N: usize>(dst: &mut [f32], src: &[f32]) {
        let (d, s): (&mut [f32; N], &[f32; N]) = (dst.try_into().unwrap(), src.try_into().unwrap());
        *d = *s;
    }
    match dst.len() {
        1 => dst[0] = src[0],
        2 => fixed::<2>(dst, src),
        3 => fixed::<3>(dst, src),
        5 => fixed::<5>(dst, src),
        7 => fixed::<7>(dst, src),
        _ => dst.copy_from_slice(src),
    }
}

/// `(N, R, C)` → `(N, C, R)`: each contiguous `R × C` matrix of `src` transposed into `dst`.
fn transpose_each_into(src: &[f32], dst: &mut [f32], r: usize, c: usize) {
    debug_assert_eq!(src.len(), dst.len());
    dst.par_chunks_mut(r * c)
        .zip(src.par_chunks(r * c))
        .for_each(|(dst, src)| {
            // Tiles keep both the reads and the writes within a few cache lines.
            const T: usize = 16;
            for r0 in (0..r).step_by(T) {
                for c0 in (0..c).step_by(T) {
                    for ci in c0..(c0 + T).min(c) {
                        for ri in r0..(r0 + T).min(r) {
                            dst[ci * r + ri] = src[ri * c + ci];
                        }
                    }
                }
            }
        });
}

/// `(N, R, C)` → `(N, C, R)`, into a new array.
fn transpose_each(v: &[f32], r: usize, c: usize) -> Vec<f32> {
    let mut out = vec![0f32; v.len()];
    transpose_each_into(v, &mut out, r, c);
    out
}

/// `(A, B, S)` → `(B, A, S)`: the two leading axes of a contiguous array swapped.
fn swap_leading_axes(v: &[f32], a: usize, b: usize, s: usize) -> Vec<f32> {
    let mut out = vec![0f32; v.len()];
    out.par_chunks_mut(s).enumerate().for_each(|(row, dst)| {
        let (j, i) = (row / a, row % a);
        dst.copy_from_slice(&v[(i * b + j) * s..(i * b + j + 1) * s]);
    });
    out
}

/// A 2-D convolution without bias as one operation: the input unfolded to columns and one
/// matrix product with the kernel `(O, C·k²)`, the backward computing the kernel's gradient
/// from the columns (unfolded again) and the input's, where the input needs one, as the fold of
/// `kernelᵀ · grad`. Composed of candle's unfolding, product and transpose instead, every one of
/// those intermediates gets a zero-filled gradient buffer that the backward adds into (the
/// columns are k² times the input's size), and the product's backward computes the columns'
/// gradient even for the network's input image, which needs none.
#[derive(Debug, Clone, Copy)]
struct Conv2dOp {
    u: Unfold,
    out_channels: usize,
    /// [`COLUMN_CHUNK`], smaller in tests.
    column_chunk: usize,
}

/// About how many floats of columns one chunk of images unfolds at a time (16 MiB). The
/// columns of a whole batch are k² times its input (the stem's: 53 MB for 64 frames), above the
/// 32 MiB up to which the trainer has the allocator keep freed memory (`mallopt` in the
/// command), so such a buffer was mapped anew by the kernel at every call and its page faults
/// took half of the stem's forward time. A chunk stays in the allocator's reused memory.
const COLUMN_CHUNK: usize = 1 << 22;

impl Conv2dOp {
    /// Rows of the columns: `C·k²`.
    fn taps(&self) -> usize {
        self.u.c * self.u.k * self.u.k
    }

    /// Output pixels per plane: `Ho·Wo`.
    fn out_plane(&self) -> usize {
        self.u.ho * self.u.wo
    }

    /// Input values per image: `C·H·W`.
    fn in_image(&self) -> usize {
        self.u.c * self.u.h * self.u.w
    }

    /// The batch in chunks of whole images whose columns fit `column_chunk`.
    fn chunks(&self) -> impl Iterator<Item = std::ops::Range<usize>> {
        let per_image = self.taps() * self.out_plane();
        let n = (self.column_chunk / per_image).clamp(1, self.u.b.max(1));
        let b = self.u.b;
        (0..b).step_by(n).map(move |b0| b0..(b0 + n).min(b))
    }

    /// The unfolding of `images` of the batch.
    fn part(&self, images: usize) -> Unfold {
        Unfold {
            b: images,
            ..self.u
        }
    }

    /// The kernel's gradient `(O, C, k, k)`: `kernelᵀ = Σ columns · gradᵀ` over the chunks, both
    /// operands in the layouts the product kernels pack fastest (the stem's kernel gradient
    /// took 22 ms as `grad · columnsᵀ`, 7 ms so).
    fn kernel_grad(&self, x: &[f32], grad: &[f32], dims: &[usize]) -> candle_core::Result<Tensor> {
        let (o, p, taps) = (self.out_channels, self.out_plane(), self.taps());
        let mut sum: Option<Tensor> = None;
        for r in self.chunks() {
            let part = self.part(r.len());
            let cols = part.columns(&x[r.start * self.in_image()..r.end * self.in_image()]);
            let cols = Tensor::from_vec(cols, (taps, part.cols()), &Device::Cpu)?;
            let gt = transpose_each(&grad[r.start * o * p..r.end * o * p], o, p);
            let gt = Tensor::from_vec(gt, (part.cols(), o), &Device::Cpu)?;
            let term = cols.matmul(&gt)?;
            sum = Some(match sum {
                Some(s) => (s + term)?,
                None => term,
            });
        }
        let sum = sum.unwrap_or(Tensor::zeros((taps, o), DType::F32, &Device::Cpu)?);
        sum.t()?.contiguous()?.reshape(dims)
    }

    /// The input's gradient `(B, C, H, W)`: per chunk, the fold of `kernelᵀ · grad`.
    fn input_grad(&self, w: &Tensor, grad: &[f32]) -> candle_core::Result<Vec<f32>> {
        let (o, p) = (self.out_channels, self.out_plane());
        let wt = w.detach().reshape((o, self.taps()))?.t()?.contiguous()?;
        let mut dx = vec![0f32; self.u.b * self.in_image()];
        for r in self.chunks() {
            let part = self.part(r.len());
            // `(n, O, Ho, Wo)` → `(O, n·Ho·Wo)`, the product's layout.
            let g = swap_leading_axes(&grad[r.start * o * p..r.end * o * p], r.len(), o, p);
            let g = Tensor::from_vec(g, (o, part.cols()), &Device::Cpu)?;
            let folded = with_values(&wt.matmul(&g)?, |d| part.fold(d))?;
            dx[r.start * self.in_image()..r.end * self.in_image()].copy_from_slice(&folded);
        }
        Ok(dx)
    }
}

impl candle_core::CustomOp2 for Conv2dOp {
    fn name(&self) -> &'static str {
        "conv2d-unfolded"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, "conv2d")?;
        let w = f32_slice(s2, l2, "conv2d")?;
        let (u, o, p) = (self.u, self.out_channels, self.out_plane());
        let wt = Tensor::from_slice(w, (o, self.taps()), &Device::Cpu)?.t()?;
        let mut out = vec![0f32; u.b * o * p];
        for r in self.chunks() {
            let part = self.part(r.len());
            // Pixel-major columns times `kernelᵀ`: `(n·Ho·Wo, O)`, each image's `(Ho·Wo, O)`
            // then transposed into the output's `(O, Ho, Wo)`.
            let xs = &x[r.start * self.in_image()..r.end * self.in_image()];
            let cols = part.pixel_columns(xs);
            let cols = Tensor::from_vec(cols, (part.cols(), self.taps()), &Device::Cpu)?;
            let y = cols.matmul(&wt)?;
            with_values(&y, |y| {
                transpose_each_into(y, &mut out[r.start * o * p..r.end * o * p], p, o)
            })?;
        }
        Ok((CpuStorage::F32(out), Shape::from((u.b, o, u.ho, u.wo))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let dw = if w.track_op() {
            let k = with_values(x, |x| {
                with_values(&grad, |g| self.kernel_grad(x, g, w.dims()))
            })???;
            Some(k)
        } else {
            None
        };
        let dx = if x.track_op() {
            let dx = with_values(&grad, |g| self.input_grad(w, g))??;
            Some(Tensor::from_vec(dx, x.dims(), &Device::Cpu)?)
        } else {
            None
        };
        Ok((dx, dw))
    }
}

/// The `k × k` convolution of `x (B, C, H, W)` with `w (O, C, k, k)` at `stride` and `padding`
/// (no bias, no dilation, no groups), `(B, O, Ho, Wo)`, as im2col and one matrix product with a
/// backward of its own ([`Conv2dOp`]).
pub fn conv2d(x: &Tensor, w: &Tensor, stride: usize, padding: usize) -> Result<Tensor> {
    conv2d_in_chunks(x, w, stride, padding, COLUMN_CHUNK)
}

/// [`conv2d`] with columns of at most `column_chunk` floats per chunk of images.
fn conv2d_in_chunks(
    x: &Tensor,
    w: &Tensor,
    stride: usize,
    padding: usize,
    column_chunk: usize,
) -> Result<Tensor> {
    let (_, c, h, wd) = x.dims4()?;
    let (o, wc, k, k2) = w.dims4()?;
    if wc != c || k2 != k || h + 2 * padding < k || wd + 2 * padding < k {
        return Err(candle_core::Error::Msg(format!(
            "conv2d: kernel {:?} does not fit input {:?} at padding {padding}",
            w.dims(),
            x.dims()
        ))
        .into());
    }
    let op = Conv2dOp {
        u: Unfold::new(x.dims(), k, stride, padding),
        out_channels: o,
        column_chunk,
    };
    Ok(x.contiguous()?.apply_op2(&w.contiguous()?, op)?)
}

struct GroupNormOp {
    groups: usize,
    eps: f64,
    /// A ReLU after the affine map (ResNet's `relu(bn(conv(x)))` in one pass).
    relu: bool,
}

impl GroupNormOp {
    /// Per (sample, group): mean and 1/σ of `x (B, C, S)`.
    fn stats(&self, x: &[f32], b: usize, c: usize, s: usize) -> Vec<(f32, f32)> {
        let n = c / self.groups * s;
        (0..b * self.groups)
            .into_par_iter()
            .map(|bg| {
                let v = &x[bg * n..(bg + 1) * n];
                let mean = v.iter().map(|&a| a as f64).sum::<f64>() / n as f64;
                let var = v.iter().map(|&a| (a as f64 - mean).powi(2)).sum::<f64>() / n as f64;
                (mean as f32, (1.0 / (var + self.eps).sqrt()) as f32)
            })
            .collect()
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
        let mut out = vec![0f32; x.len()];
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
        // Through the ReLU first: the gradient where the output was clipped is zero.
        let g: Vec<f32> = if self.relu {
            through_relu(grad, res)?
        } else {
            with_values(grad, |g| g.to_vec())?
        };
        let cg = c / self.groups;
        let n = (cg * s) as f32;
        let (dx, sums) = with_values(x, |xv| {
            let stats = self.stats(xv, b, c, s);
            // Per (sample, channel): Σ dy and Σ dy·x̂.
            let sums: Vec<(f32, f32)> = (0..b * c)
                .into_par_iter()
                .map(|bc| {
                    let (mean, rstd) = stats[(bc / c) * self.groups + (bc % c) / cg];
                    let (mut sg, mut sgx) = (0f64, 0f64);
                    for (&gv, &xv) in g[bc * s..(bc + 1) * s]
                        .iter()
                        .zip(&xv[bc * s..(bc + 1) * s])
                    {
                        sg += gv as f64;
                        sgx += (gv * (xv - mean) * rstd) as f64;
                    }
                    (sg as f32, sgx as f32)
                })
                .collect();
            // dx = rstd · (w·dy − mean_g(w·dy) − x̂ · mean_g(w·dy·x̂)).
            let mut dx = vec![0f32; xv.len()];
            dx.par_chunks_mut(cg * s).enumerate().for_each(|(bg, dst)| {
                let (bi, gi) = (bg / self.groups, bg % self.groups);
                let (mean, rstd) = stats[bg];
                let (mut a, mut bsum) = (0f32, 0f32);
                for j in 0..cg {
                    let ch = gi * cg + j;
                    let (sg, sgx) = sums[bi * c + ch];
                    a += wv[ch] * sg;
                    bsum += wv[ch] * sgx;
                }
                let (a, bsum) = (a / n, bsum / n);
                for j in 0..cg {
                    let ch = gi * cg + j;
                    let base = (bi * c + ch) * s;
                    for t in 0..s {
                        let xh = (xv[base + t] - mean) * rstd;
                        dst[j * s + t] = rstd * (wv[ch] * g[base + t] - a - xh * bsum);
                    }
                }
            });
            (dx, sums)
        })?;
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
        let mut out = vec![0f32; a.len()];
        out.par_chunks_mut(1 << 14)
            .zip(a.par_chunks(1 << 14).zip(b.par_chunks(1 << 14)))
            .for_each(|(o, (a, b))| {
                for ((o, &a), &b) in o.iter_mut().zip(a).zip(b) {
                    *o = (a + b).max(0.0);
                }
            });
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

impl MaxPool3x3S2 {
    /// The index within the plane of the first maximum of output `(i, j)`'s window.
    fn argmax(&self, plane: &[f32], i: usize, j: usize) -> usize {
        let rows = (2 * i).saturating_sub(1)..(2 * i + 2).min(self.h);
        let cols = (2 * j).saturating_sub(1)..(2 * j + 2).min(self.w);
        let mut best = rows.start * self.w + cols.start;
        for r in rows {
            for q in cols.clone() {
                let (v, m) = (plane[r * self.w + q], plane[best]);
                if v > m || (v.is_nan() && !m.is_nan()) {
                    best = r * self.w + q;
                }
            }
        }
        best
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
        let mut out = vec![0f32; b * c * out_plane];
        out.par_chunks_mut(out_plane)
            .zip(x.par_chunks(plane))
            .for_each(|(dst, src)| {
                for (k, v) in dst.iter_mut().enumerate() {
                    *v = src[self.argmax(src, k / self.wo, k % self.wo)];
                }
            });
        Ok((CpuStorage::F32(out), Shape::from((b, c, self.ho, self.wo))))
    }

    fn bwd(
        &self,
        arg: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        let (plane, out_plane) = (self.h * self.w, self.ho * self.wo);
        let mut dx = vec![0f32; arg.elem_count()];
        with_values(arg, |x| {
            with_values(grad, |g| {
                dx.par_chunks_mut(plane)
                    .zip(x.par_chunks(plane).zip(g.par_chunks(out_plane)))
                    .for_each(|(dst, (src, g))| {
                        for (k, &gk) in g.iter().enumerate() {
                            dst[self.argmax(src, k / self.wo, k % self.wo)] += gk;
                        }
                    })
            })
        })??;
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
    use crate::test_util::{close, randn};
    use candle_core::Var;

    #[test]
    fn group_norm_matches_the_composed_version_with_gradients() {
        for (shape, groups, relu) in [
            (vec![2, 8, 5, 3], 4, false),
            (vec![2, 8, 5, 3], 2, true),
            (vec![3, 6, 7], 1, false),
            (vec![1, 4, 2, 2], 4, true),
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
            let g1 = (fused * &up)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let g2 = (composed * &up)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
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
    fn add_relu_matches_the_composed_version_with_gradients() {
        let a = Var::from_tensor(&randn(&[3, 4, 5], 7)).unwrap();
        let b = Var::from_tensor(&randn(&[3, 4, 5], 8)).unwrap();
        let up = randn(&[3, 4, 5], 9);
        let fused = add_relu(a.as_tensor(), b.as_tensor()).unwrap();
        let composed = (a.as_tensor() + b.as_tensor()).unwrap().relu().unwrap();
        close(&fused, &composed, 0.0);
        let g1 = (fused * &up)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let g2 = (composed * &up)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        for v in [&a, &b] {
            close(
                g1.get(v.as_tensor()).unwrap(),
                g2.get(v.as_tensor()).unwrap(),
                0.0,
            );
        }
    }

    #[test]
    fn the_columns_and_their_fold_match_the_padded_unfolding() {
        for (h, w, k, s, p) in [
            (7, 9, 3, 1, 1),
            (7, 9, 3, 2, 1),
            (11, 8, 7, 2, 3),
            (6, 5, 1, 2, 0),
            (3, 4, 7, 2, 3),
            (5, 5, 3, 3, 2),
            (2, 9, 3, 1, 2),
            (4, 4, 5, 1, 4),
        ] {
            let x = randn(&[2, 3, h, w], 5);
            let xv = x.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let u = Unfold::new(x.dims(), k, s, p);
            let cols = u.columns(&xv);
            // The reference: gather each tap from the zero-padded input.
            let xp = x
                .pad_with_zeros(2, p, p)
                .unwrap()
                .pad_with_zeros(3, p, p)
                .unwrap();
            let (ho, wo) = ((h + 2 * p - k) / s + 1, (w + 2 * p - k) / s + 1);
            let xpv = xp.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let (hp, wp) = (h + 2 * p, w + 2 * p);
            let mut want = vec![0f32; 3 * k * k * 2 * ho * wo];
            for c in 0..3 {
                for di in 0..k {
                    for dj in 0..k {
                        let row = (c * k + di) * k + dj;
                        for b in 0..2 {
                            for oy in 0..ho {
                                for ox in 0..wo {
                                    let v =
                                        xpv[((b * 3 + c) * hp + oy * s + di) * wp + ox * s + dj];
                                    want[row * 2 * ho * wo + (b * ho + oy) * wo + ox] = v;
                                }
                            }
                        }
                    }
                }
            }
            assert_eq!(cols, want);
            // Pixel-major: the same entries transposed.
            let n = 2 * ho * wo;
            let by_pixel = u.pixel_columns(&xv);
            for (row, line) in want.chunks(n).enumerate() {
                for (col, &v) in line.iter().enumerate() {
                    assert_eq!(by_pixel[col * 3 * k * k + row], v, "tap {row}, pixel {col}");
                }
            }
            // The fold is the adjoint: <columns(x), g> = <x, fold(g)>.
            let g = randn(&[cols.len()], 6).to_vec1::<f32>().unwrap();
            let folded = u.fold(&g);
            assert_eq!(folded.len(), xv.len());
            let lhs: f64 = cols.iter().zip(&g).map(|(a, b)| (a * b) as f64).sum();
            let rhs: f64 = xv.iter().zip(&folded).map(|(a, b)| (a * b) as f64).sum();
            assert!(
                (lhs - rhs).abs() < 1e-3 * (1.0 + lhs.abs()),
                "{lhs} vs {rhs}"
            );
        }
    }

    #[test]
    fn the_convolution_in_chunks_equals_it_in_one_piece() {
        // 7 images of 3 × 9 × 8, 3 × 3 taps at stride 2: 27 × 20 = 540 floats of columns per
        // image, so chunks of 1 100 floats hold 2 images and the last chunk 1.
        let w = Var::from_tensor(&randn(&[5, 3, 3, 3], 11)).unwrap();
        let x = Var::from_tensor(&randn(&[7, 3, 9, 8], 12)).unwrap();
        let up = randn(&[7, 5, 5, 4], 13);
        let run = |chunk: usize| {
            let y = conv2d_in_chunks(x.as_tensor(), w.as_tensor(), 2, 1, chunk).unwrap();
            let g = (&y * &up).unwrap().sum_all().unwrap().backward().unwrap();
            (y, g)
        };
        let ((y1, g1), (y2, g2)) = (run(1 << 22), run(1100));
        close(&y1, &y2, 1e-6);
        for v in [&w, &x] {
            close(
                g1.get(v.as_tensor()).unwrap(),
                g2.get(v.as_tensor()).unwrap(),
                1e-5,
            );
        }
        // One image per chunk, however small the budget.
        let (y3, _) = run(1);
        close(&y1, &y3, 1e-6);
    }

    #[test]
    fn each_matrix_is_transposed_across_tile_edges() {
        // 3 matrices of 19 × 35: neither side a multiple of the tile.
        let x = randn(&[3, 19, 35], 8);
        let got = transpose_each(&x.flatten_all().unwrap().to_vec1::<f32>().unwrap(), 19, 35);
        let want = x.transpose(1, 2).unwrap().flatten_all().unwrap();
        assert_eq!(got, want.to_vec1::<f32>().unwrap());
    }

    #[test]
    fn the_convolution_leaves_an_untracked_input_without_gradient() {
        // The network's input image needs no gradient; the kernel's is the same either way.
        let w = Var::from_tensor(&randn(&[4, 3, 3, 3], 2)).unwrap();
        let x = randn(&[2, 3, 6, 7], 3);
        let xv = Var::from_tensor(&x).unwrap();
        let up = randn(&[2, 4, 3, 4], 4);
        let loss = |x: &Tensor| {
            (conv2d(x, w.as_tensor(), 2, 1).unwrap() * &up)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap()
        };
        let (plain, tracked) = (loss(&x), loss(xv.as_tensor()));
        assert!(plain.get(&x).is_none());
        assert!(tracked.get(xv.as_tensor()).is_some());
        close(
            plain.get(w.as_tensor()).unwrap(),
            tracked.get(w.as_tensor()).unwrap(),
            0.0,
        );
    }

    #[test]
    fn max_pool_equals_the_padded_3x3_pool_for_odd_and_even_sizes() {
        // Negative inputs too: the padding is −∞, not zero.
        for (h, w) in [(7, 9), (8, 6), (5, 5), (2, 3), (1, 1)] {
            let x = randn(&[1, 2, h, w], (h * w) as u64);
            let got = max_pool_3x3_s2(&x).unwrap();
            // Reference: pad with −∞ and take every 3×3 window at stride 2.
            let v = x.flatten_all().unwrap().to_vec1::<f32>().unwrap();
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
        let g = g
            .get(x.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        // The total equals the number of outputs (one unit each), on window maxima only.
        assert_eq!(g.iter().sum::<f32>(), (3 * 4) as f32);
        let y = y.flatten_all().unwrap().to_vec1::<f32>().unwrap();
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
