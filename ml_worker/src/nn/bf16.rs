//! Opt-in bf16 weights for the U-Net's 1-D convolutions (`[worker] precision = "bf16"`): an
//! approximation, so never the default; its deviation from the f32 actions is measured by
//! `bench policy` and reported beside its speed.
//!
//! At batch 1 a U-Net step is a handful of matrix products `W (C_out × C_in·k) · X (C_in·k × L)`
//! with L ≤ 16: bound by streaming W from memory. Holding W as bf16 halves that traffic; the
//! products still accumulate in f32 against f32 activations (each weight widened with a shift,
//! which is exact). candle's own bf16 matmul widens whole matrices to f32 first, so it cannot
//! gain from this; the kernel here reads each weight once.

use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape};
use rayon::prelude::*;

/// Output rows computed together, so each activation row is loaded once per block.
const ROW_BLOCK: usize = 8;

/// A row-major matrix of bf16 values (round to nearest even from f32).
#[derive(Debug, Clone)]
pub struct Bf16Matrix {
    rows: usize,
    cols: usize,
    bits: std::sync::Arc<Vec<u16>>,
}

impl Bf16Matrix {
    /// `values` is `rows × cols`, row-major.
    pub fn from_f32(values: &[f32], rows: usize, cols: usize) -> Self {
        assert_eq!(values.len(), rows * cols, "bf16 matrix size");
        Self {
            rows,
            cols,
            bits: std::sync::Arc::new(
                values
                    .iter()
                    .map(|v| half::bf16::from_f32(*v).to_bits())
                    .collect(),
            ),
        }
    }

    /// Rows.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Columns.
    pub fn cols(&self) -> usize {
        self.cols
    }

    /// The stored value at (`r`, `c`), widened.
    pub fn get(&self, r: usize, c: usize) -> f32 {
        widen(self.bits[r * self.cols + c])
    }

    /// `self · x` for `x` of `cols × n` (row-major): `rows × n`, accumulated in f32.
    pub fn matmul(&self, x: &[f32], n: usize) -> Vec<f32> {
        assert_eq!(x.len(), self.cols * n, "bf16 matmul: input size");
        let mut out = vec![0f32; self.rows * n];
        // Columns of x as contiguous rows, so each weight row meets them lane by lane.
        let mut xt = vec![0f32; x.len()];
        for c in 0..self.cols {
            for j in 0..n {
                xt[j * self.cols + c] = x[c * n + j];
            }
        }
        match n {
            16 => self.rows_of::<16>(&xt, &mut out),
            8 => self.rows_of::<8>(&xt, &mut out),
            4 => self.rows_of::<4>(&xt, &mut out),
            2 => self.rows_of::<2>(&xt, &mut out),
            1 => self.rows_of::<1>(&xt, &mut out),
            _ => self.any_n(x, n, &mut out),
        }
        out
    }

    /// Rows in parallel blocks, each block on the widest SIMD the CPU has (checked at run time:
    /// the crate is built for baseline x86-64).
    fn rows_of<const N: usize>(&self, xt: &[f32], out: &mut [f32]) {
        #[cfg(target_arch = "x86_64")]
        let (avx512, avx2) = (
            std::arch::is_x86_feature_detected!("avx512f"),
            std::arch::is_x86_feature_detected!("avx2"),
        );
        out.par_chunks_mut(ROW_BLOCK * N)
            .enumerate()
            .for_each(|(b, dst)| {
                let r0 = b * ROW_BLOCK;
                #[cfg(target_arch = "x86_64")]
                {
                    if avx512 {
                        // SAFETY: the CPU has AVX-512F (checked above).
                        return unsafe { rows_avx512::<N>(&self.bits, self.cols, xt, r0, dst) };
                    }
                    if avx2 {
                        // SAFETY: the CPU has AVX2 (checked above).
                        return unsafe { rows_avx2::<N>(&self.bits, self.cols, xt, r0, dst) };
                    }
                }
                rows_body::<N>(&self.bits, self.cols, xt, r0, dst)
            });
    }

    /// Any width (not used by the paper's shapes, kept correct for other horizons).
    fn any_n(&self, x: &[f32], n: usize, out: &mut [f32]) {
        let cols = self.cols;
        out.par_chunks_mut(n).enumerate().for_each(|(r, dst)| {
            for c in 0..cols {
                let w = widen(self.bits[r * cols + c]);
                for (d, v) in dst.iter_mut().zip(&x[c * n..(c + 1) * n]) {
                    *d += w * v;
                }
            }
        });
    }
}

/// Weights widened and multiplied this many at a time (one AVX-512 register of f32).
const LANES: usize = 16;

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn rows_avx512<const N: usize>(
    bits: &[u16],
    cols: usize,
    xt: &[f32],
    r0: usize,
    dst: &mut [f32],
) {
    rows_body::<N>(bits, cols, xt, r0, dst)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn rows_avx2<const N: usize>(
    bits: &[u16],
    cols: usize,
    xt: &[f32],
    r0: usize,
    dst: &mut [f32],
) {
    rows_body::<N>(bits, cols, xt, r0, dst)
}

/// Output rows `r0 ..` (as many as `dst` holds, `N` values each): each weight row is widened
/// [`LANES`] at a time and multiplied against the `N` rows of `xt` (`N × cols`), with `N × LANES`
/// accumulators, then reduced. Inlined into each SIMD variant, which vectorises it.
#[inline(always)]
fn rows_body<const N: usize>(bits: &[u16], cols: usize, xt: &[f32], r0: usize, dst: &mut [f32]) {
    let chunks = cols / LANES;
    for (r, out) in dst.chunks_exact_mut(N).enumerate() {
        let w = &bits[(r0 + r) * cols..(r0 + r + 1) * cols];
        let mut acc = [[0f32; LANES]; N];
        for k in 0..chunks {
            let c0 = k * LANES;
            let wl: &[u16; LANES] = w[c0..c0 + LANES].try_into().expect("lanes");
            let wv: [f32; LANES] = std::array::from_fn(|i| widen(wl[i]));
            for (j, a) in acc.iter_mut().enumerate() {
                let xs: &[f32; LANES] = xt[j * cols + c0..j * cols + c0 + LANES]
                    .try_into()
                    .expect("lanes");
                for i in 0..LANES {
                    a[i] += wv[i] * xs[i];
                }
            }
        }
        for (j, o) in out.iter_mut().enumerate() {
            let mut sum: f32 = acc[j].iter().sum();
            for c in chunks * LANES..cols {
                sum += widen(w[c]) * xt[j * cols + c];
            }
            *o = sum;
        }
    }
}

#[inline]
fn widen(bits: u16) -> f32 {
    f32::from_bits((bits as u32) << 16)
}

/// `W · X` as a candle op on `X` (contiguous f32, `cols × n`), with `W` held in bf16.
#[derive(Debug, Clone)]
pub struct Bf16MatMul(pub Bf16Matrix);

impl CustomOp1 for Bf16MatMul {
    fn name(&self) -> &'static str {
        "bf16-matmul"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let CpuStorage::F32(data) = storage else {
            candle_core::bail!("bf16-matmul: f32 input needed");
        };
        let (start, end) = layout
            .contiguous_offsets()
            .ok_or_else(|| candle_core::Error::Msg("bf16-matmul: contiguous input".into()))?;
        let &[k, n] = layout.shape().dims() else {
            candle_core::bail!("bf16-matmul: (K, N) input needed");
        };
        if k != self.0.cols {
            candle_core::bail!(
                "bf16-matmul: input has {k} rows, weights {} columns",
                self.0.cols
            );
        }
        let out = self.0.matmul(&data[start..end], n);
        Ok((CpuStorage::F32(out), Shape::from((self.0.rows, n))))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matmul_matches_the_widened_f32_product_for_every_width() {
        let (rows, cols) = (13, 37);
        let w: Vec<f32> = (0..rows * cols)
            .map(|i| ((i * 7919) % 1000) as f32 / 500.0 - 1.0)
            .collect();
        let m = Bf16Matrix::from_f32(&w, rows, cols);
        for n in [1, 2, 4, 8, 16, 3, 20] {
            let x: Vec<f32> = (0..cols * n)
                .map(|i| ((i * 104_729) % 1000) as f32 / 250.0 - 2.0)
                .collect();
            let got = m.matmul(&x, n);
            for r in 0..rows {
                for j in 0..n {
                    let want: f64 = (0..cols)
                        .map(|c| m.get(r, c) as f64 * x[c * n + j] as f64)
                        .sum();
                    assert!(
                        (got[r * n + j] as f64 - want).abs() < 1e-4,
                        "n {n} ({r}, {j}): {} vs {want}",
                        got[r * n + j]
                    );
                }
            }
        }
        // Rounding to bf16 keeps 8 significant bits.
        for (i, v) in w.iter().enumerate() {
            let s = m.get(i / cols, i % cols);
            assert!((s - v).abs() <= v.abs() / 256.0 + 1e-12, "{v} → {s}");
        }
    }
}
