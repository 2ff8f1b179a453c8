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
        let mut out = vec![0f32; x.len()];
        out.par_chunks_mut(ELEMENTWISE_CHUNK)
            .zip(x.par_chunks(ELEMENTWISE_CHUNK))
            .for_each(|(o, x)| {
                for (o, &x) in o.iter_mut().zip(x) {
                    *o = mish_and_slope(x).0;
                }
            });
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
                let mut dx = vec![0f32; x.len()];
                dx.par_chunks_mut(ELEMENTWISE_CHUNK)
                    .zip(
                        x.par_chunks(ELEMENTWISE_CHUNK)
                            .zip(g.par_chunks(ELEMENTWISE_CHUNK)),
                    )
                    .for_each(|(d, (x, g))| {
                        for ((d, &x), &g) in d.iter_mut().zip(x).zip(g) {
                            *d = g * mish_and_slope(x).1;
                        }
                    });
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
    use crate::test_util::{close, grads_under, randn};
    use candle_core::{DType, Var};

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
