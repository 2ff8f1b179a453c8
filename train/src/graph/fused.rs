//! Two operations written out as loops with their backward passes, because composing them from
//! candle's element-wise operations costs a full-size tensor (allocation and pass) per step,
//! which on the ResNet's large maps made training an order of magnitude slower than PyTorch:
//!
//! - [`im2col`]: a 2-D convolution's input unfolded to columns `(C·k², B·Ho·Wo)` (its backward
//!   is the fold, `col2im`, which sums each column entry back into the pixel it came from);
//! - [`group_norm`]: GroupNorm with its affine parameters, forward and backward in one pass
//!   each over a group.
//!
//! Both are checked against the composed versions (values and gradients) in the tests below, and
//! the whole networks against PyTorch in `tests/gradient_parity.rs`.

use candle_core::{CpuStorage, CustomOp1, CustomOp3, Device, Layout, Shape, Tensor};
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

    fn cols(&self) -> usize {
        self.b * self.ho * self.wo
    }
}

struct Im2Col(Unfold);

impl CustomOp1 for Im2Col {
    fn name(&self) -> &'static str {
        "im2col"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = f32_slice(s, l, "im2col")?;
        let u = self.0;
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
                    for (ox, v) in d.iter_mut().enumerate() {
                        if let Some(xx) = u.source(ox, dj, u.w) {
                            *v = line[xx];
                        }
                    }
                }
            }
        });
        Ok((CpuStorage::F32(out), Shape::from((u.c * u.k * u.k, n))))
    }

    fn bwd(
        &self,
        _arg: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        let u = self.0;
        let g = grad.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        let (n, plane) = (u.cols(), u.h * u.w);
        // Channel-major `(C, B, H, W)`, so each channel's sums stay on one thread.
        let mut out = vec![0f32; u.c * u.b * plane];
        out.par_chunks_mut(u.b * plane)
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
                            for (ox, v) in src.iter().enumerate() {
                                if let Some(xx) = u.source(ox, dj, u.w) {
                                    line[xx] += v;
                                }
                            }
                        }
                    }
                }
            });
        let t = Tensor::from_vec(out, (u.c, u.b, u.h, u.w), &Device::Cpu)?;
        Ok(Some(t.transpose(0, 1)?.contiguous()?))
    }
}

/// The columns `(C·k², B·Ho·Wo)` of a `k × k` convolution of `x (B, C, H, W)` at `stride` and
/// `padding` (row `(c·k + di)·k + dj`, column `(b·Ho + oy)·Wo + ox`), zero outside the image.
pub fn im2col(x: &Tensor, k: usize, stride: usize, padding: usize) -> Result<Tensor> {
    let u = Unfold::new(x.dims(), k, stride, padding);
    Ok(x.contiguous()?.apply_op1(Im2Col(u))?)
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
    fn im2col_and_its_fold_match_the_composed_unfolding() {
        for (h, w, k, s, p) in [
            (7, 9, 3, 1, 1),
            (7, 9, 3, 2, 1),
            (11, 8, 7, 2, 3),
            (6, 5, 1, 2, 0),
        ] {
            let x = Var::from_tensor(&randn(&[2, 3, h, w], 5)).unwrap();
            let cols = im2col(x.as_tensor(), k, s, p).unwrap();
            // The composed reference: gather each tap with padding and strided views.
            let xp = x
                .as_tensor()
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
            let want = Tensor::from_vec(want, (3 * k * k, 2 * ho * wo), &Device::Cpu).unwrap();
            close(&cols, &want, 0.0);
            // The fold is the adjoint: <im2col(x), g> = <x, col2im(g)>.
            let g = randn(cols.dims(), 6);
            let lhs = (cols * &g).unwrap().sum_all().unwrap();
            let grads = lhs.backward().unwrap();
            let gx = grads.get(x.as_tensor()).unwrap();
            let rhs = (x.as_tensor() * gx).unwrap().sum_all().unwrap();
            let (l, r) = (
                lhs.to_scalar::<f32>().unwrap(),
                rhs.to_scalar::<f32>().unwrap(),
            );
            assert!((l - r).abs() < 1e-3 * (1.0 + l.abs()), "{l} vs {r}");
        }
    }
}
