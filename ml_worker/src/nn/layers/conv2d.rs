//! 2-D convolutions at batch 1 as one matrix product with a kernel packed on first use:
//! [`ConvGemm`] (vectorised along positions) for feature maps of more than
//! [`NARROW_MAX_POSITIONS`] positions, reading the input directly where the output width allows
//! (see `conv_gemm`) and unfolding it slab by slab otherwise; [`PackedMatrix`] (vectorised along
//! output channels) on the whole im2col matrix for the small maps of ResNet18's last stage. Eval
//! BatchNorm, the residual and ReLU can run in the product's epilogue
//! ([`GemmConv2d::forward_fused`]).

use std::sync::OnceLock;

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};

use crate::nn::kernel_set::KernelSet;
use crate::nn::kernels::contiguous_f32;
use crate::nn::kernels::conv_gemm::{ConvGemm, Epilogue, Patches};
use crate::nn::kernels::packed::PackedMatrix;
use crate::nn::kernels::unfold::ConvGeometry;

/// Feature maps of at most this many positions use [`PackedMatrix`]: with one register of 16
/// output channels per weight load and the positions broadcast, it keeps every lane busy where
/// [`ConvGemm`] would fill a fraction of one register of positions (ResNet18's last stage has
/// 12 at the paper's crop).
pub const NARROW_MAX_POSITIONS: usize = 16;

/// A bias-free 2-D convolution: one packed matrix product at batch 1 (each packing built on
/// first use, so only the one the input size needs is held), candle's convolution for batch
/// > 1; under the `library` kernel set, the `gemm` crate's product on the unfolded patches.
#[derive(Debug, Clone)]
pub struct GemmConv2d {
    wide: OnceLock<ConvGemm>,
    narrow: OnceLock<PackedMatrix>,
    /// The kernel row-major, for the library kernel set's product (built on first use).
    rows: OnceLock<Vec<f32>>,
    fallback: candle_nn::Conv2d,
    c_in: usize,
    k: usize,
    stride: usize,
    padding: usize,
    c_out: usize,
}

/// Per-channel `y·scale + shift` (eval BatchNorm folded to α and β).
pub type ChannelAffine<'a> = (&'a [f32], &'a [f32]);

impl GemmConv2d {
    /// From a `(C_out, C_in, k, k)` kernel.
    pub fn new(weight: Tensor, stride: usize, padding: usize) -> Result<Self> {
        let (c_out, c_in, k, k2) = weight.dims4()?;
        if k != k2 {
            candle_core::bail!("conv2d: square kernels only, got {k}×{k2}");
        }
        let fallback = candle_nn::Conv2d::new(
            weight.contiguous()?,
            None,
            candle_nn::Conv2dConfig {
                padding,
                stride,
                ..Default::default()
            },
        );
        Ok(Self {
            wide: OnceLock::new(),
            narrow: OnceLock::new(),
            rows: OnceLock::new(),
            fallback,
            c_in,
            k,
            stride,
            padding,
            c_out,
        })
    }

    /// Patch length `C_in·k·k`.
    fn patch(&self) -> usize {
        self.c_in * self.k * self.k
    }

    /// The kernel as `C_out × C_in·k·k` row-major values.
    fn kernel_rows(&self) -> Vec<f32> {
        self.fallback
            .weight()
            .flatten_all()
            .and_then(|w| w.to_vec1::<f32>())
            .expect("conv2d: the kernel is a contiguous f32 tensor (checked when built)")
    }

    /// The packed kernels built so far, as bytes (what a pass at batch 1 reads; see
    /// [`crate::nn::kernels::prefetch`]). Empty before the first pass.
    pub fn packed_bytes(&self) -> impl Iterator<Item = &[u8]> {
        let wide = self.wide.get().map(ConvGemm::bytes);
        let narrow = self.narrow.get().map(PackedMatrix::bytes);
        wide.into_iter().chain(narrow)
    }

    /// `(B, C_in, H, W)` → `(B, C_out, Ho, Wo)`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_fused(x, None, None, false)
    }

    /// `relu?(conv(x)·scale + shift + residual)` per output channel, each part optional, in the
    /// product's epilogue at batch 1 (the same operations one after another otherwise).
    pub fn forward_fused(
        &self,
        x: &Tensor,
        affine: Option<ChannelAffine<'_>>,
        residual: Option<&Tensor>,
        relu: bool,
    ) -> Result<Tensor> {
        let (b, _, h, w) = x.dims4()?;
        if let Some((s, t)) = affine
            && (s.len() != self.c_out || t.len() != self.c_out)
        {
            candle_core::bail!(
                "conv2d: {} output channels, affine of {}",
                self.c_out,
                s.len()
            );
        }
        if b != 1 {
            let mut y = candle_nn::Module::forward(&self.fallback, x)?;
            if let Some((s, t)) = affine {
                let shape = (1, self.c_out, 1, 1);
                let s = Tensor::from_slice(s, shape, x.device())?;
                let t = Tensor::from_slice(t, shape, x.device())?;
                y = y.broadcast_mul(&s)?.broadcast_add(&t)?;
            }
            if let Some(r) = residual {
                y = (y + r)?;
            }
            return if relu { y.relu() } else { Ok(y) };
        }
        let geometry = ConvGeometry {
            channels: self.c_in,
            h,
            w,
            k: self.k,
            stride: self.stride,
            padding: self.padding,
        };
        let (ho, wo) = geometry.out_hw();
        let op = ConvProduct {
            conv: self,
            geometry,
            affine,
            relu,
        };
        let x = x.contiguous()?;
        let y = match residual {
            Some(r) => {
                let r = r.reshape((self.c_out, ho * wo))?.contiguous()?;
                x.apply_op2_no_bwd(&r, &op)?
            }
            None => x.apply_op1_no_bwd(&op)?,
        };
        y.reshape((1, self.c_out, ho, wo))
    }

    /// `epilogue(W · patches(x))` on the packing for the map's size (the library kernel set:
    /// the `gemm` crate on the unfolded patches).
    fn product(&self, x: &[f32], g: &ConvGeometry, ep: Epilogue<'_>) -> Vec<f32> {
        if KernelSet::active() == KernelSet::Library {
            return self.library_product(x, g, ep);
        }
        let n = g.positions();
        if n > NARROW_MAX_POSITIONS {
            let gemm = self
                .wide
                .get_or_init(|| ConvGemm::new(&self.kernel_rows(), self.c_out, self.patch()));
            let patches = if g.is_identity() {
                Patches::Matrix(x, n)
            } else {
                Patches::Image(x, *g)
            };
            return gemm.matmul(patches, ep);
        }
        let packed = self
            .narrow
            .get_or_init(|| PackedMatrix::from_f32(&self.kernel_rows(), self.c_out, self.patch()));
        let mut y = if g.is_identity() {
            packed.matmul(x, n)
        } else {
            packed.matmul(&g.unfold(x), n)
        };
        ep.apply_in_place(&mut y, n);
        y
    }
}

impl GemmConv2d {
    /// The product on the `gemm` crate's kernels: the whole patch matrix unfolded (`K × P`),
    /// one call for `W (C_out × K) · X`, on rayon's pool, then the epilogue (the portable
    /// arithmetic, see [`Epilogue::apply_in_place`]).
    fn library_product(&self, x: &[f32], g: &ConvGeometry, ep: Epilogue<'_>) -> Vec<f32> {
        let (n, k, m) = (g.positions(), self.patch(), self.c_out);
        let w = self.rows.get_or_init(|| self.kernel_rows());
        let unfolded;
        let patches: &[f32] = if g.is_identity() {
            x
        } else {
            unfolded = g.unfold(x);
            &unfolded
        };
        let mut y = vec![0f32; m * n];
        crate::nn::kernel_set::library_product(
            &mut y,
            w,
            (k, 1),
            patches,
            (m, n, k),
            rayon::current_num_threads(),
        );
        ep.apply_in_place(&mut y, n);
        y
    }
}

/// A [`GemmConv2d`] on a `(1, C, H, W)` input as a candle op (the residual, when there is
/// one, as the second operand): `(C_out, Ho·Wo)`.
struct ConvProduct<'a> {
    conv: &'a GemmConv2d,
    geometry: ConvGeometry,
    affine: Option<ChannelAffine<'a>>,
    relu: bool,
}

impl ConvProduct<'_> {
    fn run(
        &self,
        storage: &CpuStorage,
        layout: &Layout,
        residual: Option<&[f32]>,
    ) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(storage, layout, "conv2d")?;
        let g = &self.geometry;
        if x.len() != g.channels * g.h * g.w {
            candle_core::bail!("conv2d: {} input values for {g:?}", x.len());
        }
        let n = g.positions();
        if let Some(r) = residual
            && r.len() != self.conv.c_out * n
        {
            candle_core::bail!(
                "conv2d: residual of {} values for {}×{n}",
                r.len(),
                self.conv.c_out
            );
        }
        let ep = Epilogue {
            affine: self.affine,
            residual,
            relu: self.relu,
        };
        let y = self.conv.product(x, g, ep);
        Ok((CpuStorage::F32(y), Shape::from((self.conv.c_out, n))))
    }
}

impl CustomOp1 for ConvProduct<'_> {
    fn name(&self) -> &'static str {
        "conv2d-product"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        self.run(storage, layout, None)
    }
}

impl CustomOp2 for ConvProduct<'_> {
    fn name(&self) -> &'static str {
        "conv2d-product-residual"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let residual = contiguous_f32(s2, l2, "conv2d residual")?;
        self.run(s1, l1, Some(residual))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::test_values::{max_abs_diff, values as vals};

    #[test]
    fn convolutions_match_candles_for_every_stride_padding_size_and_epilogue() {
        let dev = candle_core::Device::Cpu;
        // (C_in, C_out, k, stride, padding, H, W): ResNet18's shapes in miniature, maps on both
        // sides of NARROW_MAX_POSITIONS, ragged channel counts and tiles, a 1×1 identity, and
        // output widths of 16s (the phase split) and others (the shifted split).
        for (ci, co, k, s, p, h, w) in [
            (3, 8, 7, 2, 3, 19, 24),
            (4, 8, 3, 1, 1, 9, 7),
            (4, 20, 3, 2, 1, 9, 8),
            (4, 16, 1, 2, 0, 6, 5),
            (2, 8, 3, 1, 0, 5, 5),
            (2, 12, 3, 3, 2, 4, 11),
            (5, 9, 1, 1, 0, 7, 9),
            (3, 16, 3, 1, 1, 3, 4),
            // Output widths of 16 and 32 read the phase-split input directly.
            (3, 24, 3, 1, 1, 5, 16),
            (3, 8, 7, 2, 3, 20, 32),
            (4, 20, 3, 2, 1, 9, 32),
            (4, 16, 1, 2, 0, 6, 32),
            (2, 9, 3, 1, 1, 3, 32),
            // More patch rows than one chunk holds, direct and through panels (1×1).
            (20, 9, 3, 1, 1, 3, 16),
            (20, 9, 3, 1, 1, 4, 6),
            (200, 9, 1, 1, 0, 4, 6),
            // Output rows of 8: two per register.
            (3, 17, 3, 1, 1, 6, 8),
            (4, 16, 3, 2, 1, 4, 16),
        ] {
            let wt = Tensor::from_vec(vals(co * ci * k * k, 1), (co, ci, k, k), &dev).unwrap();
            let x = Tensor::from_vec(vals(ci * h * w, 2), (1, ci, h, w), &dev).unwrap();
            let conv = GemmConv2d::new(wt.clone(), s, p).unwrap();
            let reference = x.conv2d(&wt, p, s, 1, 1).unwrap();
            let ours = conv.forward(&x).unwrap();
            assert_eq!(ours.dims(), reference.dims(), "k{k} s{s} p{p}");
            let d = max_abs_diff(&ours, &reference);
            assert!(d < 1e-4, "k{k} s{s} p{p} {h}×{w}: {d}");
            // The epilogue: per-channel affine, residual, ReLU, each against candle's ops.
            let scale = vals(co, 3);
            let shift = vals(co, 4);
            let residual = Tensor::randn(0f32, 1.0, reference.dims(), &dev).unwrap();
            let shape = (1, co, 1, 1);
            let st = Tensor::from_slice(&scale, shape, &dev).unwrap();
            let sh = Tensor::from_slice(&shift, shape, &dev).unwrap();
            let affine_ref = reference
                .broadcast_mul(&st)
                .unwrap()
                .broadcast_add(&sh)
                .unwrap();
            let want = (&affine_ref + &residual).unwrap().relu().unwrap();
            let got = conv
                .forward_fused(&x, Some((&scale, &shift)), Some(&residual), true)
                .unwrap();
            let d = max_abs_diff(&got, &want);
            assert!(d < 1e-4, "fused k{k} s{s} p{p} {h}×{w}: {d}");
            let got = conv
                .forward_fused(&x, Some((&scale, &shift)), None, false)
                .unwrap();
            let d = max_abs_diff(&got, &affine_ref);
            assert!(d < 1e-4, "affine k{k} s{s} p{p} {h}×{w}: {d}");
            // Batch 2 takes candle's convolution with the same epilogue.
            let x2 = Tensor::cat(&[&x, &x], 0).unwrap();
            let r2 = Tensor::cat(&[&residual, &residual], 0).unwrap();
            let got = conv
                .forward_fused(&x2, Some((&scale, &shift)), Some(&r2), true)
                .unwrap();
            let d = max_abs_diff(&got.get(1).unwrap(), &want.get(0).unwrap());
            assert!(d < 1e-4, "batch 2 k{k} s{s} p{p}: {d}");
        }
    }

    #[test]
    fn the_library_product_matches_candles_convolution() {
        // The library kernel set's path, called directly (forcing the set would change the
        // kernels of every test running beside this one).
        let dev = candle_core::Device::Cpu;
        for (ci, co, k, s, p, h, w) in [
            (3, 8, 7, 2, 3, 19, 24),
            (4, 20, 3, 2, 1, 9, 8),
            (5, 9, 1, 1, 0, 7, 9),
            (3, 16, 3, 1, 1, 3, 4),
        ] {
            let wt = Tensor::from_vec(vals(co * ci * k * k, 1), (co, ci, k, k), &dev).unwrap();
            let x = Tensor::from_vec(vals(ci * h * w, 2), (1, ci, h, w), &dev).unwrap();
            let conv = GemmConv2d::new(wt.clone(), s, p).unwrap();
            let reference = x.conv2d(&wt, p, s, 1, 1).unwrap();
            let g = ConvGeometry {
                channels: ci,
                h,
                w,
                k,
                stride: s,
                padding: p,
            };
            let xs = x.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let got = conv.library_product(&xs, &g, Epilogue::default());
            let want = reference.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let d = got
                .iter()
                .zip(&want)
                .map(|(a, b)| (a - b).abs())
                .fold(0f32, f32::max);
            assert_eq!(got.len(), want.len());
            assert!(d < 1e-4, "k{k} s{s} p{p} {h}×{w}: {d}");
        }
    }

    #[test]
    fn a_wrong_affine_size_is_refused() {
        let dev = candle_core::Device::Cpu;
        let wt = Tensor::zeros((4, 2, 3, 3), candle_core::DType::F32, &dev).unwrap();
        let conv = GemmConv2d::new(wt, 1, 1).unwrap();
        let x = Tensor::zeros((1, 2, 5, 5), candle_core::DType::F32, &dev).unwrap();
        let err = conv
            .forward_fused(&x, Some((&[1.0; 3], &[0.0; 3])), None, false)
            .unwrap_err();
        assert!(err.to_string().contains("4 output channels"), "{err}");
    }
}
