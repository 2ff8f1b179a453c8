//! The 2-D convolution of the ResNet encoders as one candle operation with its own backward:
//! the input unfolded to columns (im2col) and one matrix product per chunk of images.
//!
//! The unfolding goes through a zero-padded channels-last copy of the input, `(n, Hp, Wp, C)`:
//! there, the taps of one kernel row for one output pixel are `k·C` consecutive floats, so the
//! columns `(n·Ho·Wo, k·k·C)` (pixel-major, taps ordered kernel row, kernel column, channel) are
//! built from `k` block copies per pixel, and the fold that is their adjoint from `k` block
//! additions. Unfolding the channels-first input instead costs `C·k` copies of `k` floats per
//! pixel, which for the 3×3 layers took three times as long as the products themselves.
//!
//! Composed of candle's unfolding, product and transpose instead, every one of those
//! intermediates got a zero-filled gradient buffer that the backward added into (the columns
//! are k² times the input's size), and the product's backward computed the columns' gradient
//! even for the network's input image, which needs none; candle's own `conv2d` backward is a
//! slow direct transposed convolution that also mis-shapes the input gradient of some strided
//! convolutions.

use candle_core::{CpuStorage, Device, Layout, Shape, Tensor};
use rayon::prelude::*;

use super::fused::{f32_slice, with_values, zeros};
use crate::error::Result;
use ml_worker::nn::strided_product::new_product;

/// About how many floats of columns one chunk of images unfolds at a time (16 MiB). The
/// columns of a whole batch are k² times its input (the stem's: 53 MB for 64 frames), above the
/// 32 MiB up to which the trainer has the allocator keep freed memory (`mallopt` in the
/// command), so such a buffer was mapped anew by the kernel at every call and its page faults
/// took half of the stem's forward time. A chunk stays in the allocator's reused memory.
const COLUMN_CHUNK: usize = 1 << 22;

/// The shapes of a convolution of `(B, C, H, W)` by `(O, C, kh, kw)`, padded by `ph` rows and
/// `pw` columns on each side (a 1-D convolution is one row: `H = kh = 1`, `ph = 0`).
#[derive(Debug, Clone, Copy)]
struct Geometry {
    b: usize,
    c: usize,
    h: usize,
    w: usize,
    o: usize,
    kh: usize,
    kw: usize,
    stride: usize,
    ph: usize,
    pw: usize,
}

impl Geometry {
    fn hp(&self) -> usize {
        self.h + 2 * self.ph
    }

    fn wp(&self) -> usize {
        self.w + 2 * self.pw
    }

    fn ho(&self) -> usize {
        (self.hp() - self.kh) / self.stride + 1
    }

    fn wo(&self) -> usize {
        (self.wp() - self.kw) / self.stride + 1
    }

    /// Columns per output pixel: `kh·kw·C`.
    fn taps(&self) -> usize {
        self.kh * self.kw * self.c
    }

    /// Output pixels per image: `Ho·Wo`.
    fn out_plane(&self) -> usize {
        self.ho() * self.wo()
    }

    /// Input values per image: `C·H·W`.
    fn in_image(&self) -> usize {
        self.c * self.h * self.w
    }

    /// Padded channels-last values per image: `Hp·Wp·C`.
    fn padded_image(&self) -> usize {
        self.hp() * self.wp() * self.c
    }

    /// `n` images of `(C, H, W)` → `(n, Hp, Wp, C)` with zero borders.
    fn pad(&self, x: &[f32], n: usize) -> Vec<f32> {
        let (wp, ph, pw, c) = (self.wp(), self.ph, self.pw, self.c);
        let mut out = zeros(n * self.padded_image());
        out.par_chunks_mut(wp * c)
            .enumerate()
            .for_each(|(row, dst)| {
                let (b, yp) = (row / self.hp(), row % self.hp());
                if yp < ph || yp >= ph + self.h {
                    return;
                }
                let y = yp - ph;
                for ch in 0..c {
                    let src = &x[((b * c + ch) * self.h + y) * self.w..][..self.w];
                    for (xx, &v) in src.iter().enumerate() {
                        dst[(xx + pw) * c + ch] = v;
                    }
                }
            });
        out
    }

    /// The adjoint of [`Self::pad`]: `(n, Hp, Wp, C)` without its borders as `(n, C, H, W)`.
    #[cfg(test)]
    fn crop(&self, xp: &[f32], n: usize) -> Vec<f32> {
        let len = n * self.in_image();
        let mut out = Vec::with_capacity(len);
        self.crop_into(xp, &mut out.spare_capacity_mut()[..len]);
        // SAFETY: `crop_into` writes every value of its destination.
        unsafe { out.set_len(len) };
        out
    }

    /// [`Self::crop`] into `dst` (`n·C·H·W` values, every one written).
    fn crop_into(&self, xp: &[f32], dst: &mut [std::mem::MaybeUninit<f32>]) {
        let (hp, wp, c) = (self.hp(), self.wp(), self.c);
        dst.par_chunks_mut(self.w)
            .enumerate()
            .for_each(|(row, dst)| {
                let (bc, y) = (row / self.h, row % self.h);
                let (b, ch) = (bc / c, bc % c);
                let src = &xp[((b * hp + y + self.ph) * wp + self.pw) * c + ch..];
                for (xx, v) in dst.iter_mut().enumerate() {
                    v.write(src[xx * c]);
                }
            });
    }

    /// The columns `(n·Ho·Wo, kh·kw·C)` of `n` padded images `(n, Hp, Wp, C)`: row
    /// `(b·Ho + oy)·Wo + ox`, column `(di·kw + dj)·C + c`.
    fn columns(&self, xp: &[f32], n: usize) -> Vec<f32> {
        let (wo, wp, taps, run) = (self.wo(), self.wp(), self.taps(), self.kw * self.c);
        let len = n * self.out_plane() * taps;
        // Written in place of a zero-filled buffer: every element is written once below, and
        // zero-filling first (on the calling thread, before the parallel copy) was a fifth of
        // the policy's training step.
        let mut out = Vec::with_capacity(len);
        out.spare_capacity_mut()[..len]
            .par_chunks_mut(wo * taps)
            .enumerate()
            .for_each(|(line, dst)| {
                let (b, oy) = (line / self.ho(), line % self.ho());
                for (ox, row) in dst.chunks_mut(taps).enumerate() {
                    for (di, part) in row.chunks_mut(run).enumerate() {
                        let y = b * self.hp() + oy * self.stride + di;
                        part.write_copy_of_slice(
                            &xp[(y * wp + ox * self.stride) * self.c..][..run],
                        );
                    }
                }
            });
        // SAFETY: the `n·Ho` lines of `Wo·kh·kw·C` floats cover `0..len`, and each pixel's
        // row is its `kh` runs of `kw·C` floats, each written above.
        unsafe { out.set_len(len) };
        out
    }

    /// The fold, the unfolding's adjoint: each entry of the columns' gradient
    /// `(n·Ho·Wo, kh·kw·C)` summed into the padded pixel it came from, `(n, Hp, Wp, C)`.
    fn fold(&self, d: &[f32], n: usize) -> Vec<f32> {
        let (wo, wp, taps, run) = (self.wo(), self.wp(), self.taps(), self.kw * self.c);
        let mut out = zeros(n * self.padded_image());
        // One image per task: the windows of an image's pixels overlap, those of two images
        // do not.
        out.par_chunks_mut(self.padded_image())
            .enumerate()
            .for_each(|(b, dst)| {
                for oy in 0..self.ho() {
                    for ox in 0..wo {
                        let row = &d[((b * self.ho() + oy) * wo + ox) * taps..][..taps];
                        for (di, part) in row.chunks(run).enumerate() {
                            let at = ((oy * self.stride + di) * wp + ox * self.stride) * self.c;
                            for (a, v) in dst[at..at + run].iter_mut().zip(part) {
                                *a += v;
                            }
                        }
                    }
                }
            });
        out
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
    let mut out = zeros(v.len());
    transpose_each_into(v, &mut out, r, c);
    out
}

/// `dw (O × taps) [+]= gradᵀ · columns` for the columns `(rows × taps)` and the output's
/// gradient `(rows × O)`, the rows (the chunk's pixels) split into one part per thread, each
/// part's product on its thread into a partial of its own, the partials then summed.
///
/// The `gemm` crate parallelises over the destination's blocks only, and this destination is
/// small (taps × O: 576 × 64 for a 3×3 layer of 64 channels) against the tens of thousands of
/// pixels summed over, so the kernel's gradient took three times as long as the forward
/// product of the same size.
fn kernel_gradient(
    dw: &mut [f32],
    accumulate: bool,
    cols: &[f32],
    grad: &[f32],
    (taps, o, rows): (usize, usize, usize),
    threads: usize,
) {
    let parts = threads.clamp(1, rows.max(1));
    let partials: Vec<Vec<f32>> = (0..parts)
        .into_par_iter()
        .map(|i| {
            let (r0, r1) = (i * rows / parts, (i + 1) * rows / parts);
            new_product(
                &grad[r0 * o..],
                (1, o),
                &cols[r0 * taps..],
                (taps, 1),
                (o, taps, r1 - r0),
                1,
            )
        })
        .collect();
    for (j, partial) in partials.iter().enumerate() {
        if j == 0 && !accumulate {
            dw.copy_from_slice(partial);
        } else {
            for (d, &v) in dw.iter_mut().zip(partial) {
                *d += v;
            }
        }
    }
}

/// A 2-D convolution without bias (see the module's documentation).
#[derive(Debug)]
struct Conv2dOp {
    g: Geometry,
    /// [`COLUMN_CHUNK`], smaller in tests.
    column_chunk: usize,
    /// The forward's padded channels-last input, chunk by chunk, kept for the kernel's
    /// gradient: padding it again in the backward was half of the padding's time (7 % of the
    /// estimator's step), for the memory of one more copy of each convolution's input. Left
    /// empty where the kernel needs no gradient.
    padded: std::sync::OnceLock<Vec<Vec<f32>>>,
    /// Whether the kernel is tracked (will want a gradient), so the padded input is kept.
    keep_padded: bool,
}

impl Conv2dOp {
    /// The batch in chunks of whole images whose columns fit `column_chunk`.
    fn chunks(&self) -> impl Iterator<Item = std::ops::Range<usize>> {
        let per_image = self.g.taps() * self.g.out_plane();
        let b = self.g.b;
        let n = (self.column_chunk / per_image).clamp(1, b.max(1));
        (0..b).step_by(n).map(move |b0| b0..(b0 + n).min(b))
    }

    /// The kernel `(O, C, kh, kw)` with its taps in the columns' order, `(O, kh, kw, C)`.
    fn kernel_to_taps(&self, w: &[f32]) -> Vec<f32> {
        transpose_each(w, self.g.c, self.g.kh * self.g.kw)
    }

    /// The inverse of [`Self::kernel_to_taps`].
    fn kernel_from_taps(&self, w: &[f32]) -> Vec<f32> {
        transpose_each(w, self.g.kh * self.g.kw, self.g.c)
    }

    /// `(B, O, Ho, Wo)` from `x (B, C, H, W)` and `w (O, C, k, k)`; the padded input kept for
    /// the backward where the kernel is tracked.
    fn forward(&self, x: &[f32], w: &[f32]) -> Vec<f32> {
        let keep_padded = self.keep_padded;
        let g = self.g;
        let (o, p, taps) = (g.o, g.out_plane(), g.taps());
        let wt = self.kernel_to_taps(w);
        let mut out = zeros(g.b * o * p);
        let threads = rayon::current_num_threads();
        let mut kept = Vec::new();
        for r in self.chunks() {
            let n = r.len();
            let xp = g.pad(&x[r.start * g.in_image()..], n);
            let cols = g.columns(&xp, n);
            // `(n·Ho·Wo, O) = columns · kernelᵀ`, each image's `(Ho·Wo, O)` then transposed
            // into the output's `(O, Ho, Wo)`.
            let y = new_product(&cols, (taps, 1), &wt, (1, taps), (n * p, o, taps), threads);
            transpose_each_into(&y, &mut out[r.start * o * p..r.end * o * p], p, o);
            if keep_padded {
                kept.push(xp);
            }
        }
        if keep_padded {
            // Set once: candle runs an operation's forward once.
            let _ = self.padded.set(kept);
        }
        out
    }

    /// The kernel's gradient `(O, C, k, k)` (if `kernel`) and the input's `(B, C, H, W)` (if
    /// `input`) from `x`, `w` and the output's gradient `grad`.
    fn backward(
        &self,
        x: &[f32],
        w: &[f32],
        grad: &[f32],
        (kernel, input): (bool, bool),
    ) -> (Option<Vec<f32>>, Option<Vec<f32>>) {
        let g = self.g;
        let (o, p, taps) = (g.o, g.out_plane(), g.taps());
        let wt = self.kernel_to_taps(w);
        let mut dwt = kernel.then(|| vec![0f32; o * taps]);
        let mut dx = input.then(|| Vec::with_capacity(g.b * g.in_image()));
        let threads = rayon::current_num_threads();
        for (i, r) in self.chunks().enumerate() {
            let n = r.len();
            // `(n, O, Ho, Wo)` → `(n·Ho·Wo, O)`, the products' layout.
            let gt = transpose_each(&grad[r.start * o * p..r.end * o * p], o, p);
            if let Some(dwt) = dwt.as_mut() {
                // `kernelᵀ (k·k·C × O) += columnsᵀ · gradᵀ`, written straight into the
                // `(O, k·k·C)` layout; summed over the chunks.
                let cols = match self.padded.get() {
                    Some(kept) => g.columns(&kept[i], n),
                    None => g.columns(&g.pad(&x[r.start * g.in_image()..], n), n),
                };
                kernel_gradient(dwt, i > 0, &cols, &gt, (taps, o, n * p), threads);
            }
            if let Some(dx) = dx.as_mut() {
                // The columns' gradient `(n·Ho·Wo, k·k·C) = gradᵀ · kernel`, folded back.
                let dcols = new_product(&gt, (o, 1), &wt, (taps, 1), (n * p, taps, o), threads);
                let len = n * g.in_image();
                g.crop_into(&g.fold(&dcols, n), &mut dx.spare_capacity_mut()[..len]);
                // SAFETY: `crop_into` wrote the chunk's `n` images after those before it.
                unsafe { dx.set_len(dx.len() + len) };
            }
        }
        (dwt.map(|d| self.kernel_from_taps(&d)), dx)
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
        let g = self.g;
        Ok((
            CpuStorage::F32(self.forward(x, w)),
            Shape::from((g.b, g.o, g.ho(), g.wo())),
        ))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        // The input image of a network needs no gradient, and its fold is the costliest part.
        let wanted = (w.track_op(), x.track_op());
        let (dw, dx) = with_values(x, |xv| {
            with_values(w, |wv| {
                with_values(grad, |gv| self.backward(xv, wv, gv, wanted))
            })
        })???;
        let dw = dw.map(|d| Tensor::from_vec(d, w.dims(), &Device::Cpu));
        let dx = dx.map(|d| Tensor::from_vec(d, x.dims(), &Device::Cpu));
        Ok((dx.transpose()?, dw.transpose()?))
    }
}

/// The `k × k` convolution of `x (B, C, H, W)` with `w (O, C, k, k)` at `stride` and `padding`
/// (no bias, no dilation, no groups), `(B, O, Ho, Wo)`, as im2col and one matrix product per
/// chunk of images, with a backward of its own (see the module's documentation).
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
    let (b, c, h, wd) = x.dims4()?;
    let (o, wc, k, k2) = w.dims4()?;
    if wc != c || k2 != k || k == 0 || stride == 0 || h + 2 * padding < k || wd + 2 * padding < k {
        return Err(does_not_fit("conv2d", x, w, stride, padding));
    }
    let op = Conv2dOp {
        g: Geometry {
            b,
            c,
            h,
            w: wd,
            o,
            kh: k,
            kw: k,
            stride,
            ph: padding,
            pw: padding,
        },
        column_chunk,
        padded: Default::default(),
        keep_padded: w.track_op(),
    };
    Ok(x.contiguous()?.apply_op2(&w.contiguous()?, op)?)
}

/// The error of a kernel `w` that does not fit the input `x` at `stride` and `padding`.
fn does_not_fit(
    op: &str,
    x: &Tensor,
    w: &Tensor,
    stride: usize,
    padding: usize,
) -> crate::error::TrainError {
    candle_core::Error::Msg(format!(
        "{op}: kernel {:?} at stride {stride} does not fit input {:?} at padding {padding}",
        w.dims(),
        x.dims()
    ))
    .into()
}

/// The 1-D convolution of `x (B, C, L)` with `w (O, C, k)` at `stride` and `padding` (no bias),
/// `(B, O, Lo)`: the same operation as [`conv2d`] on one row. Composed of candle's operations
/// (pad, `k` shifted views stacked, the product, transposes) the U-Net's convolutions were more
/// than half of the policy's training step without cameras, most of it the backward's
/// zero-filled gradient of every view and copy, on one thread.
pub fn conv1d(x: &Tensor, w: &Tensor, stride: usize, padding: usize) -> Result<Tensor> {
    let (b, c, l) = x.dims3()?;
    let (o, wc, k) = w.dims3()?;
    if wc != c || k == 0 || stride == 0 || l + 2 * padding < k {
        return Err(does_not_fit("conv1d", x, w, stride, padding));
    }
    let op = Conv2dOp {
        g: Geometry {
            b,
            c,
            h: 1,
            w: l,
            o,
            kh: 1,
            kw: k,
            stride,
            ph: 0,
            pw: padding,
        },
        column_chunk: COLUMN_CHUNK,
        padded: Default::default(),
        keep_padded: w.track_op(),
    };
    let y = x
        .contiguous()?
        .reshape((b, c, 1, l))?
        .apply_op2(&w.contiguous()?.reshape((o, c, 1, k))?, op)?;
    let lo = y.dim(3)?;
    Ok(y.reshape((b, o, lo))?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::{close, grads_under, randn};
    use candle_core::Var;

    fn geometry(b: usize, c: usize, h: usize, w: usize, k: usize, s: usize, p: usize) -> Geometry {
        Geometry {
            b,
            c,
            h,
            w,
            o: 1,
            kh: k,
            kw: k,
            stride: s,
            ph: p,
            pw: p,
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
            let g = geometry(2, 3, h, w, k, s, p);
            let cols = g.columns(&g.pad(&xv, 2), 2);
            // The reference: gather each tap from the zero-padded channels-first input.
            let xp = x
                .pad_with_zeros(2, p, p)
                .unwrap()
                .pad_with_zeros(3, p, p)
                .unwrap();
            let xpv = xp.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let (hp, wp, ho, wo) = (h + 2 * p, w + 2 * p, g.ho(), g.wo());
            let taps = 3 * k * k;
            let mut want = vec![0f32; 2 * ho * wo * taps];
            for b in 0..2 {
                for oy in 0..ho {
                    for ox in 0..wo {
                        for di in 0..k {
                            for dj in 0..k {
                                for c in 0..3 {
                                    let v =
                                        xpv[((b * 3 + c) * hp + oy * s + di) * wp + ox * s + dj];
                                    let at = ((b * ho + oy) * wo + ox) * taps + (di * k + dj) * 3;
                                    want[at + c] = v;
                                }
                            }
                        }
                    }
                }
            }
            assert_eq!(cols, want, "{h}x{w} k{k} s{s} p{p}");
            // Cropping undoes the padding.
            assert_eq!(g.crop(&g.pad(&xv, 2), 2), xv);
            // The fold is the adjoint: <columns(x), d> = <x, crop(fold(d))>.
            let d = randn(&[cols.len()], 6).to_vec1::<f32>().unwrap();
            let folded = g.crop(&g.fold(&d, 2), 2);
            assert_eq!(folded.len(), xv.len());
            let lhs: f64 = cols.iter().zip(&d).map(|(a, b)| (a * b) as f64).sum();
            let rhs: f64 = xv.iter().zip(&folded).map(|(a, b)| (a * b) as f64).sum();
            assert!(
                (lhs - rhs).abs() < 1e-3 * (1.0 + lhs.abs()),
                "{lhs} vs {rhs}"
            );
        }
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
    fn the_convolution_in_chunks_equals_it_in_one_piece() {
        // 7 images of 3 × 9 × 8, 3 × 3 taps at stride 2: 27 × 20 = 540 floats of columns per
        // image, so chunks of 1 100 floats hold 2 images and the last chunk 1.
        let w = Var::from_tensor(&randn(&[5, 3, 3, 3], 11)).unwrap();
        let x = Var::from_tensor(&randn(&[7, 3, 9, 8], 12)).unwrap();
        let up = randn(&[7, 5, 5, 4], 13);
        let run = |chunk: usize| {
            let y = conv2d_in_chunks(x.as_tensor(), w.as_tensor(), 2, 1, chunk).unwrap();
            let g = grads_under(&y, &up);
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
    fn the_convolution_leaves_an_untracked_input_without_gradient() {
        // The network's input image needs no gradient; the kernel's is the same either way.
        let w = Var::from_tensor(&randn(&[4, 3, 3, 3], 2)).unwrap();
        let x = randn(&[2, 3, 6, 7], 3);
        let xv = Var::from_tensor(&x).unwrap();
        let up = randn(&[2, 4, 3, 4], 4);
        let loss = |x: &Tensor| grads_under(&conv2d(x, w.as_tensor(), 2, 1).unwrap(), &up);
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
    fn the_1d_convolution_matches_the_composed_one_with_gradients() {
        // The U-Net's shapes in small: kernel 5 padding 2, the downsampling 3 at stride 2 with
        // padding 1, a 1×1 residual, and a padding beyond the input (the deepest level).
        for (c, o, l, k, s, p) in [
            (3, 4, 8, 5, 1, 2),
            (4, 4, 8, 3, 2, 1),
            (5, 2, 7, 1, 1, 0),
            (2, 3, 2, 5, 1, 2),
            (3, 2, 9, 4, 1, 0),
        ] {
            let w = Var::from_tensor(&randn(&[o, c, k], 21)).unwrap();
            let x = Var::from_tensor(&randn(&[3, c, l], 22)).unwrap();
            let fused = conv1d(x.as_tensor(), w.as_tensor(), s, p).unwrap();
            let composed =
                crate::graph::layers::conv1d_unfolded(x.as_tensor(), w.as_tensor(), p, s).unwrap();
            assert_eq!(
                fused.dims(),
                composed.dims(),
                "c{c} o{o} l{l} k{k} s{s} p{p}"
            );
            close(&fused, &composed, 1e-5);
            let up = randn(fused.dims(), 23);
            let g1 = grads_under(&fused, &up);
            let g2 = grads_under(&composed, &up);
            for v in [&w, &x] {
                close(
                    g1.get(v.as_tensor()).unwrap(),
                    g2.get(v.as_tensor()).unwrap(),
                    1e-5,
                );
            }
        }
        let e = conv1d(&randn(&[1, 3, 2], 1), &randn(&[2, 3, 7], 2), 1, 1)
            .unwrap_err()
            .to_string();
        assert!(e.contains("conv1d") && e.contains("does not fit"), "{e}");
    }

    #[test]
    fn a_kernel_that_does_not_fit_is_refused_by_name() {
        let x = randn(&[1, 3, 4, 4], 1);
        for (w, s) in [(randn(&[2, 2, 3, 3], 2), 1), (randn(&[2, 3, 7, 7], 2), 1)] {
            let e = conv2d(&x, &w, s, 1).unwrap_err().to_string();
            assert!(e.contains("conv2d") && e.contains("does not fit"), "{e}");
        }
    }
}
