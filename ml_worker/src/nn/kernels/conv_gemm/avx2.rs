//! The tile kernels of [`super::ConvGemm`] in AVX2 + FMA: the same tile (ROWS output channels ×
//! up to TILE positions) and the same in-order fused sums as the AVX-512 kernels, so the same
//! bits.
//!
//! AVX2 has 16 registers of 8 lanes, so a tile's 8 × 48 accumulators (48 registers) do not fit
//! at once. The tile is computed as sub-tiles of 4 rows × 16 positions: 8 accumulators, 2
//! registers of positions loaded per step and 1 broadcast weight, 11 registers. Each step loads
//! 6 values for 8 multiply-adds, which keeps two FMA units busy on a core that issues two or
//! three loads per cycle. (4 rows × 24 positions would load less per multiply-add, but needs 17
//! registers: one accumulator spilled to the stack cost a third of the speed.) Sub-tiles whose
//! rows are past the block's valid rows, or whose positions are past the tile's, are skipped.

use std::arch::x86_64::*;

use super::tiles::TileOut;
use super::{Epilogue, ROWS, TILE};
use crate::nn::kernels::prefetch::Lines;

/// Registers of positions of a whole tile.
const TILE_REGS: usize = TILE / 8;

/// A lane mask for the first `n` (≤ 8) lanes, as AVX2's masked loads and stores take it.
#[inline]
#[target_feature(enable = "avx2,fma")]
fn lanes(n: usize) -> __m256i {
    _mm256_cmpgt_epi32(
        _mm256_set1_epi32(n.min(8) as i32),
        _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7),
    )
}

/// The block's sums against `ks.len()` patch rows of a panel (TILE values each), continued
/// from the stored partials unless `out.first`, the epilogue applied when `out.last`.
///
/// # Safety
/// AVX2 and FMA; `out`'s tile inside the output and this task's alone.
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn tile_avx2(
    blk: &[f32],
    chunk: &[f32],
    ks: std::ops::Range<usize>,
    out: &TileOut<'_>,
) {
    assert!(
        out.n <= TILE && ks.end * ROWS <= blk.len() && chunk.len() >= ks.len() * TILE,
        "conv gemm tile"
    );
    let bases: [usize; TILE_REGS] = std::array::from_fn(|u| 8 * u);
    // SAFETY: each panel row holds TILE values, every register inside it; the block's columns
    // ks hold ROWS weights each (asserted); the tile as the caller guarantees.
    unsafe {
        sub_tiles(
            blk.as_ptr().add(ks.start * ROWS),
            chunk.as_ptr(),
            bases,
            (0..ks.len()).map(|at| at * TILE),
            out,
        )
    };
}

/// The block's whole sum against positions read from a phase-split input (see
/// [`super::ConvGemm`]): register v of the AVX-512 tile (16 values at `bases[v] + offset`) is two
/// registers here, at `bases[v]` and `bases[v] + 8`.
///
/// # Safety
/// AVX2 and FMA; the 16 values past each base that holds positions, plus each offset, within
/// `data`; `out`'s tile inside the output and this task's alone.
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn tile_direct_avx2(
    blk: &[f32],
    data: &[f32],
    offsets: &[usize],
    bases: [usize; 3],
    out: &TileOut<'_>,
) {
    assert!(
        out.n <= TILE && offsets.len() * ROWS <= blk.len(),
        "conv gemm direct tile"
    );
    let ybases: [usize; TILE_REGS] = std::array::from_fn(|u| bases[u / 2] + 8 * (u % 2));
    // SAFETY: a register is computed only where its positions exist (8u < n, so 16·(u/2) < n:
    // its AVX-512 register holds positions, whose 16 values are readable by the caller's
    // guarantee); the block's columns are inside `blk` (asserted).
    unsafe {
        sub_tiles(
            blk.as_ptr(),
            data.as_ptr(),
            ybases,
            offsets.iter().copied(),
            out,
        )
    };
}

/// Every sub-tile of the tile with rows and positions: its accumulators (zero, or the stored
/// partials), its sum over the steps (`xs + bases[u] + offset_k` for register u at step k,
/// weights `w + k·ROWS`), its store. Two registers of positions (16, one AVX-512 register's
/// worth) go in sub-tiles of 4 rows, a lone last register in one of all 8 rows: 8 independent
/// accumulators either way, as many as two FMA units of latency 4 keep in flight, and at most
/// 11 registers live, so none is spilled. The first sub-tile issues the prefetches.
///
/// # Safety
/// AVX2 and FMA; every value read inside its allocation; the tile this task's alone.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn sub_tiles(
    w: *const f32,
    xs: *const f32,
    bases: [usize; TILE_REGS],
    offsets: impl Iterator<Item = usize> + Clone,
    out: &TileOut<'_>,
) {
    let regs = out.n.div_ceil(8);
    let mut prefetch = out.prefetch;
    for u0 in (0..regs).step_by(2) {
        if regs - u0 >= 2 {
            for r0 in (0..out.valid).step_by(4) {
                // SAFETY: as the caller guarantees.
                unsafe { sub_tile::<4, 2>(w, xs, bases, offsets.clone(), prefetch, r0, u0, out) };
                prefetch = Lines::NONE;
            }
        } else {
            // SAFETY: as the caller guarantees.
            unsafe { sub_tile::<8, 1>(w, xs, bases, offsets.clone(), prefetch, 0, u0, out) };
            prefetch = Lines::NONE;
        }
    }
}

/// One sub-tile of R rows (from `r0`) × NV registers of positions (from register `u0`).
///
/// # Safety
/// As [`sub_tiles`]'.
#[target_feature(enable = "avx2,fma")]
#[inline]
#[allow(clippy::too_many_arguments)]
unsafe fn sub_tile<const R: usize, const NV: usize>(
    w: *const f32,
    xs: *const f32,
    bases: [usize; TILE_REGS],
    offsets: impl Iterator<Item = usize>,
    prefetch: Lines,
    r0: usize,
    u0: usize,
    out: &TileOut<'_>,
) {
    let mut acc = [[_mm256_setzero_ps(); NV]; R];
    if !out.first {
        // SAFETY: the lanes read are this tile's outputs (the caller's guarantee).
        unsafe { load_partials(&mut acc, r0, u0, out) };
    }
    let b: [usize; NV] = std::array::from_fn(|v| bases[u0 + v]);
    // SAFETY: as the caller guarantees.
    unsafe { steps(&mut acc, w.add(r0), xs, b, offsets, prefetch) };
    // SAFETY: as the caller guarantees.
    unsafe { store(&acc, r0, u0, out) };
}

/// A sub-tile's sum: at step k, NV registers of positions and, for each of the R rows, its
/// weight (`w + k·ROWS + i`) broadcast, one fused multiply-add per accumulator, steps in
/// order. Line k of `prefetch` is requested at step k.
///
/// # Safety
/// AVX2 and FMA; every register and weight read inside its allocation.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn steps<const R: usize, const NV: usize>(
    acc: &mut [[__m256; NV]; R],
    w: *const f32,
    xs: *const f32,
    bases: [usize; NV],
    offsets: impl Iterator<Item = usize>,
    prefetch: Lines,
) {
    for (k, off) in offsets.enumerate() {
        if k < prefetch.count {
            prefetch.fetch(k);
        }
        // SAFETY: as the caller guarantees.
        unsafe {
            let mut xv = [_mm256_setzero_ps(); NV];
            for (v, x) in xv.iter_mut().enumerate() {
                *x = _mm256_loadu_ps(xs.add(bases[v] + off));
            }
            let wk = w.add(k * ROWS);
            for (i, a) in acc.iter_mut().enumerate() {
                let wi = _mm256_broadcast_ss(&*wk.add(i));
                for v in 0..NV {
                    a[v] = _mm256_fmadd_ps(wi, xv[v], a[v]);
                }
            }
        }
    }
}

/// The stored partial sums of a sub-tile (rows `r0 ..`, registers `u0 ..`).
///
/// # Safety
/// AVX2; the lanes read are the tile's outputs.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn load_partials<const R: usize, const NV: usize>(
    acc: &mut [[__m256; NV]; R],
    r0: usize,
    u0: usize,
    out: &TileOut<'_>,
) {
    for (i, a) in acc.iter_mut().enumerate().take(out.valid - r0) {
        for (v, av) in a.iter_mut().enumerate() {
            let q = 8 * (u0 + v);
            // SAFETY: the first n − q lanes are this tile's outputs, the rest masked.
            *av = unsafe {
                _mm256_maskload_ps(out.dst.ptr().add(out.at(r0 + i, q)), lanes(out.n - q))
            };
        }
    }
}

/// Stores a sub-tile (the epilogue applied when `out.last`), masked to its positions and the
/// block's valid rows.
///
/// # Safety
/// AVX2 and FMA; the lanes written are the tile's outputs.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn store<const R: usize, const NV: usize>(
    acc: &[[__m256; NV]; R],
    r0: usize,
    u0: usize,
    out: &TileOut<'_>,
) {
    let ep = out.ep;
    let zero = _mm256_setzero_ps();
    for (ii, a) in acc.iter().enumerate().take(out.valid - r0) {
        let i = r0 + ii;
        let affine = ep
            .affine
            .map(|(s, t)| (_mm256_set1_ps(s[i]), _mm256_set1_ps(t[i])));
        for (v, av) in a.iter().enumerate() {
            let q = 8 * (u0 + v);
            let count = (out.n - q).min(8);
            let m = lanes(count);
            let mut y = *av;
            if out.last {
                if let Some((s, t)) = affine {
                    y = _mm256_fmadd_ps(y, s, t);
                }
                if let Some(res) = ep.residual {
                    let from = i * out.p + out.j0 + q;
                    assert!(from + count <= res.len(), "conv gemm residual");
                    // SAFETY: the lanes read lie inside `res` (asserted), the rest masked.
                    y = _mm256_add_ps(y, unsafe { _mm256_maskload_ps(res.as_ptr().add(from), m) });
                }
                if ep.relu {
                    y = _mm256_max_ps(y, zero);
                }
            }
            let at = out.at(i, q);
            // SAFETY: the lanes written are this tile's outputs (the caller's guarantee), the
            // rest masked.
            unsafe {
                if count == 8 {
                    _mm256_storeu_ps(out.dst.ptr().add(at), y);
                } else {
                    _mm256_maskstore_ps(out.dst.ptr().add(at), m, y);
                }
            }
        }
    }
}

/// [`Epilogue::apply_in_place`] in AVX2 registers: each row of `p` eight positions at a time,
/// the last ones masked; the same operations as [`store`]'s.
///
/// # Safety
/// AVX2 and FMA; `ep.residual`, when given, as long as `y`.
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn epilogue_avx2(ep: &Epilogue<'_>, y: &mut [f32], p: usize) {
    let zero = _mm256_setzero_ps();
    for (r, row) in y.chunks_mut(p.max(1)).enumerate() {
        let affine = ep
            .affine
            .map(|(s, t)| (_mm256_set1_ps(s[r]), _mm256_set1_ps(t[r])));
        for j0 in (0..row.len()).step_by(8) {
            let m = lanes(row.len() - j0);
            // SAFETY: the lanes read and written lie inside `row` (and, at the same index, in
            // the residual, as long as `y`), the rest masked.
            unsafe {
                let at = row.as_mut_ptr().add(j0);
                let mut v = _mm256_maskload_ps(at, m);
                if let Some((s, t)) = affine {
                    v = _mm256_fmadd_ps(v, s, t);
                }
                if let Some(res) = ep.residual {
                    v = _mm256_add_ps(v, _mm256_maskload_ps(res.as_ptr().add(r * p + j0), m));
                }
                if ep.relu {
                    v = _mm256_max_ps(v, zero);
                }
                _mm256_maskstore_ps(at, m, v);
            }
        }
    }
}
