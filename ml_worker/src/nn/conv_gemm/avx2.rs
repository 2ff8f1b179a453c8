//! The tile kernels of [`super::ConvGemm`] in AVX2 + FMA: the same tile (ROWS output channels ×
//! up to TILE positions) and the same in-order fused sums as the AVX-512 kernels, so the same
//! bits.
//!
//! AVX2 has 16 registers of 8 lanes, so a tile's 8 × 48 accumulators (48 registers) do not fit
//! at once. The tile is computed as up to four sub-tiles of 4 rows × 24 positions: 12
//! accumulators, 3 registers of positions loaded per step and 1 broadcast weight, all 16
//! registers. Each step then loads 7 values for 12 multiply-adds, which keeps two FMA units
//! busy on a core that issues two or three loads per cycle. Sub-tiles whose rows are past the
//! block's valid rows, or whose positions are past the tile's, are skipped.

use std::arch::x86_64::*;

use super::tiles::TileOut;
use super::{Epilogue, ROWS, TILE};
use crate::nn::prefetch::Lines;

/// Rows of a sub-tile.
const SUB_ROWS: usize = 4;
/// Registers of positions of a sub-tile (8 lanes each).
const SUB_REGS: usize = 3;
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
/// weights `w + k·ROWS`), its store. The first sub-tile issues the prefetches.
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
    for r0 in (0..out.valid).step_by(SUB_ROWS) {
        for u0 in (0..regs).step_by(SUB_REGS) {
            let nv = (regs - u0).min(SUB_REGS);
            let mut acc = [[_mm256_setzero_ps(); SUB_REGS]; SUB_ROWS];
            if !out.first {
                // SAFETY: the lanes read are this tile's outputs (the caller's guarantee).
                unsafe { load_partials(&mut acc, r0, u0, nv, out) };
            }
            let b: [usize; SUB_REGS] = std::array::from_fn(|v| bases[(u0 + v).min(TILE_REGS - 1)]);
            // SAFETY: as the caller guarantees.
            unsafe {
                match nv {
                    3 => steps::<3>(&mut acc, w.add(r0), xs, b, offsets.clone(), prefetch),
                    2 => steps::<2>(&mut acc, w.add(r0), xs, b, offsets.clone(), prefetch),
                    _ => steps::<1>(&mut acc, w.add(r0), xs, b, offsets.clone(), prefetch),
                }
            };
            prefetch = Lines::NONE;
            // SAFETY: as the caller guarantees.
            unsafe { store(&acc, r0, u0, nv, out) };
        }
    }
}

/// A sub-tile's sum: at step k, NV registers of positions and, for each of the SUB_ROWS rows,
/// its weight (`w + k·ROWS + i`) broadcast, one fused multiply-add per accumulator, steps in
/// order. Line k of `prefetch` is requested at step k.
///
/// # Safety
/// AVX2 and FMA; every register and weight read inside its allocation.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn steps<const NV: usize>(
    acc: &mut [[__m256; SUB_REGS]; SUB_ROWS],
    w: *const f32,
    xs: *const f32,
    bases: [usize; SUB_REGS],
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

/// The stored partial sums of a sub-tile (rows `r0 ..`, registers `u0 .. u0 + nv`).
///
/// # Safety
/// AVX2; the lanes read are the tile's outputs.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn load_partials(
    acc: &mut [[__m256; SUB_REGS]; SUB_ROWS],
    r0: usize,
    u0: usize,
    nv: usize,
    out: &TileOut<'_>,
) {
    for (i, a) in acc.iter_mut().enumerate().take(out.valid - r0) {
        for (v, av) in a.iter_mut().enumerate().take(nv) {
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
unsafe fn store(
    acc: &[[__m256; SUB_REGS]; SUB_ROWS],
    r0: usize,
    u0: usize,
    nv: usize,
    out: &TileOut<'_>,
) {
    let ep = out.ep;
    let zero = _mm256_setzero_ps();
    for (ii, a) in acc.iter().enumerate().take(out.valid - r0) {
        let i = r0 + ii;
        let affine = ep
            .affine
            .map(|(s, t)| (_mm256_set1_ps(s[i]), _mm256_set1_ps(t[i])));
        for (v, av) in a.iter().enumerate().take(nv) {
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
