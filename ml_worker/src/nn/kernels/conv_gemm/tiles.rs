//! The tile kernels of [`super::ConvGemm`]: one tile of ROWS output channels × up to TILE
//! positions, its sum over a chunk of patch rows (from an L1 panel, or straight from a
//! [`PhaseSplit`] input), and its epilogue and store, in AVX-512 and in plain arithmetic with the
//! same multiply-adds in the same order (the AVX2 kernels are in `avx2.rs`); which one runs is
//! the kernel set's choice ([`Kernel`]).

use std::ops::Range;

use super::{Epilogue, ROWS, TILE};
use crate::nn::kernel_set::{KernelSet, lanes4, portable_madd4, store_lanes};
use crate::nn::kernels::prefetch::Lines;
use crate::nn::kernels::unfold::PhaseSplit;

/// The output as the tasks write it: each owns disjoint tiles.
#[derive(Clone, Copy)]
pub(super) struct SharedOut(pub(super) *mut f32);

// SAFETY: tasks write disjoint elements only (see `write`'s callers), and the output outlives
// the parallel loop that uses it.
unsafe impl Send for SharedOut {}
unsafe impl Sync for SharedOut {}

impl SharedOut {
    /// The output's first element (the vector kernels' masked stores write through it).
    #[cfg(target_arch = "x86_64")]
    pub(super) fn ptr(self) -> *mut f32 {
        self.0
    }

    /// # Safety
    /// `at` must be inside the output, and written by no other task.
    pub(super) unsafe fn read(self, at: usize) -> f32 {
        // SAFETY: as the caller guarantees.
        unsafe { *self.0.add(at) }
    }

    /// # Safety
    /// `at` must be inside the output, and written by no other task.
    pub(super) unsafe fn write(self, at: usize, v: f32) {
        // SAFETY: as the caller guarantees.
        unsafe { *self.0.add(at) = v };
    }
}

/// Where and how a tile is written: rows `r0 ..` (`valid` of them), positions `j0 .. j0 + n`
/// of the `rows × p` output.
pub(super) struct TileOut<'a> {
    pub(super) dst: SharedOut,
    pub(super) p: usize,
    pub(super) j0: usize,
    pub(super) n: usize,
    pub(super) valid: usize,
    /// The epilogue of the tile's block, its rows from 0.
    pub(super) ep: &'a Epilogue<'a>,
    pub(super) r0: usize,
    /// The chunk starts the sum (the accumulators start at zero, not at the stored partials).
    pub(super) first: bool,
    /// The chunk ends the sum (the epilogue runs and the final values are stored).
    pub(super) last: bool,
    /// Cache lines to prefetch for a later layer, one per step of the sum (the AVX-512
    /// kernels; see [`crate::nn::kernels::prefetch`]). Only x86-64's kernels prefetch.
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    pub(super) prefetch: Lines,
}

impl TileOut<'_> {
    /// Output index of block row `i`, tile position `q`.
    #[inline(always)]
    pub(super) fn at(&self, i: usize, q: usize) -> usize {
        (self.r0 + i) * self.p + self.j0 + q
    }
}

/// Which tile kernels run: the conv products' share of a [`KernelSet`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Kernel {
    Avx512,
    Avx2,
    Portable,
}

impl Kernel {
    /// The tiles of the kernel set in force (`library` never reaches them: its convolutions
    /// are candle's; a product called directly under it runs the portable tiles).
    pub(super) fn detect() -> Self {
        Self::of(KernelSet::active())
    }

    /// The tiles of `set`.
    pub(super) fn of(set: KernelSet) -> Self {
        match set {
            KernelSet::Avx512 => Kernel::Avx512,
            KernelSet::Avx2 => Kernel::Avx2,
            KernelSet::Portable | KernelSet::Library => Kernel::Portable,
        }
    }

    /// Every tile kernel this CPU runs (tests run each).
    #[cfg(test)]
    pub(super) fn available() -> Vec<Self> {
        let mut all = vec![Kernel::Portable];
        if KernelSet::Avx2.supported() {
            all.push(Kernel::Avx2);
        }
        if KernelSet::Avx512.supported() {
            all.push(Kernel::Avx512);
        }
        all
    }

    /// Whether the kernel's sums are fused multiply-adds (the portable kernel's are where the
    /// target has them natively; see [`crate::nn::kernel_set`]).
    #[cfg(test)]
    pub(super) fn fused(self) -> bool {
        match self {
            Kernel::Avx512 | Kernel::Avx2 => true,
            Kernel::Portable => crate::nn::kernel_set::PORTABLE_FUSED,
        }
    }

    /// The block's ROWS rows against the first `n` (≤ TILE) positions of `chunk` (patch rows
    /// `ks`, TILE each): the sum continued from the stored partials unless `out.first`, the
    /// epilogue applied when `out.last`.
    ///
    /// # Safety
    /// `out`'s tile must lie inside the output and be written by no other task.
    #[inline(always)]
    pub(super) unsafe fn tile(
        self,
        blk: &[f32],
        chunk: &[f32],
        ks: Range<usize>,
        out: &TileOut<'_>,
    ) {
        match self {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: the CPU has AVX-512F and FMA (the kernel set is refused otherwise); the
            // tile as the caller guarantees.
            Kernel::Avx512 => unsafe { tile_avx512(blk, chunk, ks, out) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: the CPU has AVX2 and FMA (as above); the tile as the caller guarantees.
            Kernel::Avx2 => unsafe { super::avx2::tile_avx2(blk, chunk, ks, out) },
            // SAFETY: as the caller guarantees.
            _ => unsafe { tile_portable(blk, chunk, ks, out) },
        }
    }

    /// The block against positions read straight from a [`PhaseSplit`] (see
    /// [`tile_direct_avx512`]), the whole sum in one go.
    ///
    /// # Safety
    /// As [`tile_direct_avx512`]'s, but for the CPU features.
    #[inline(always)]
    pub(super) unsafe fn tile_direct(
        self,
        blk: &[f32],
        split: &PhaseSplit,
        bases: [usize; 3],
        out: &TileOut<'_>,
    ) {
        let (data, offsets) = (&split.data[..], &split.offsets[..]);
        match self {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: the CPU has AVX-512F and FMA (the kernel set is refused otherwise); the
            // rest as the caller guarantees.
            Kernel::Avx512 => unsafe { tile_direct_avx512(blk, data, offsets, bases, out) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: the CPU has AVX2 and FMA (as above); the rest as the caller guarantees.
            Kernel::Avx2 => unsafe {
                super::avx2::tile_direct_avx2(blk, data, offsets, bases, out)
            },
            // SAFETY: as the caller guarantees.
            _ => unsafe { tile_direct_portable(blk, data, offsets, bases, out) },
        }
    }
}

/// The tile in 24 AVX-512 registers: ROWS rows × (up to) three registers of positions (only
/// those that hold positions are computed), the epilogue applied in registers and the rows
/// stored with masks.
///
/// # Safety
/// AVX-512F and FMA; `out`'s tile inside the output and this task's alone.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
unsafe fn tile_avx512(blk: &[f32], chunk: &[f32], ks: Range<usize>, out: &TileOut<'_>) {
    use std::arch::x86_64::*;
    let n = out.n;
    assert!(
        n <= TILE && ks.end * ROWS <= blk.len() && chunk.len() >= ks.len() * TILE,
        "conv gemm tile"
    );
    let registers = n.div_ceil(16);
    let mask = |v: usize| ((1u32 << (n - 16 * v).min(16)) - 1) as __mmask16;
    let mut acc = [[_mm512_setzero_ps(); 3]; ROWS];
    if !out.first {
        for (i, a) in acc.iter_mut().enumerate().take(out.valid) {
            for (v, av) in a.iter_mut().enumerate().take(registers) {
                // SAFETY: the lanes read are this tile's outputs (the caller's guarantee).
                *av =
                    unsafe { _mm512_maskz_loadu_ps(mask(v), out.dst.ptr().add(out.at(i, 16 * v))) };
            }
        }
    }
    // Chunk row `at` is TILE values from the panel's start; the block's weights for patch row
    // k start at k·ROWS.
    let rows = (0..ks.len()).map(|at| at * TILE);
    // SAFETY: the panel's rows hold TILE values each and the block's columns ks ROWS weights
    // each, inside their slices (asserted).
    unsafe {
        sum_steps(
            &mut acc,
            registers,
            blk.as_ptr().add(ks.start * ROWS),
            chunk.as_ptr(),
            [0, 16, 32],
            rows,
            out.prefetch,
        )
    };
    // SAFETY: AVX-512F (this function's); the tile as the caller guarantees.
    unsafe { store_avx512(&acc, out) };
}

/// A tile's sum, step by step, for both AVX-512 kernels: at step k the first `registers` of
/// its three registers of positions are loaded from `xs + bases[v] + offset_k` (the offsets in
/// order, one per step) and multiplied by the block's ROWS weights at `w + k·ROWS`; line k of
/// `prefetch` is requested first. One loop per register count, so the accumulators stay in
/// registers.
///
/// # Safety
/// AVX-512F and FMA; every register read (16 values) and every step's ROWS weights readable.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
#[inline]
unsafe fn sum_steps(
    acc: &mut [[std::arch::x86_64::__m512; 3]; ROWS],
    registers: usize,
    w: *const f32,
    xs: *const f32,
    bases: [usize; 3],
    offsets: impl Iterator<Item = usize>,
    prefetch: Lines,
) {
    use std::arch::x86_64::*;
    macro_rules! steps {
        ($NV:literal) => {
            for (k, off) in offsets.enumerate() {
                if k < prefetch.count {
                    prefetch.fetch(k);
                }
                // SAFETY: as the caller guarantees.
                unsafe {
                    let mut xv = [_mm512_setzero_ps(); $NV];
                    for (v, xv) in xv.iter_mut().enumerate() {
                        *xv = _mm512_loadu_ps(xs.add(bases[v] + off));
                    }
                    rows_times_positions(acc, w.add(k * ROWS), &xv);
                }
            }
        };
    }
    match registers {
        3 => steps!(3),
        2 => steps!(2),
        _ => steps!(1),
    }
}

/// One step of a tile's sum: each of the block's ROWS weights for this patch row (`wk`),
/// broadcast, times each register of positions, into its accumulators.
///
/// # Safety
/// AVX-512F and FMA; `wk` points at ROWS readable weights.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
#[inline]
unsafe fn rows_times_positions<const NV: usize>(
    acc: &mut [[std::arch::x86_64::__m512; 3]; ROWS],
    wk: *const f32,
    xv: &[std::arch::x86_64::__m512; NV],
) {
    use std::arch::x86_64::*;
    for (i, a) in acc.iter_mut().enumerate() {
        // SAFETY: `wk` points at ROWS weights (the caller's guarantee).
        let wi = _mm512_set1_ps(unsafe { *wk.add(i) });
        for v in 0..NV {
            a[v] = _mm512_fmadd_ps(wi, xv[v], a[v]);
        }
    }
}

/// Stores a tile's accumulators (the epilogue applied when `out.last`), masked to its
/// positions.
///
/// # Safety
/// AVX-512F and FMA; `out`'s tile inside the output and this task's alone.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
#[inline]
unsafe fn store_avx512(acc: &[[std::arch::x86_64::__m512; 3]; ROWS], out: &TileOut<'_>) {
    use std::arch::x86_64::*;
    let n = out.n;
    let registers = n.div_ceil(16);
    let mask = |v: usize| ((1u32 << (n - 16 * v).min(16)) - 1) as __mmask16;
    let ep = out.ep;
    let zero = _mm512_setzero_ps();
    for (i, a) in acc.iter().enumerate().take(out.valid) {
        let affine = ep
            .affine
            .map(|(s, t)| (_mm512_set1_ps(s[i]), _mm512_set1_ps(t[i])));
        for (v, av) in a.iter().enumerate().take(registers) {
            let m = mask(v);
            let mut y = *av;
            if out.last {
                if let Some((s, t)) = affine {
                    y = _mm512_fmadd_ps(y, s, t);
                }
                if let Some(res) = ep.residual {
                    let from = i * out.p + out.j0 + 16 * v;
                    assert!(
                        from + (n - 16 * v).min(16) <= res.len(),
                        "conv gemm residual"
                    );
                    // SAFETY: the lanes read lie inside `res` (asserted), the rest masked.
                    y = _mm512_add_ps(y, unsafe {
                        _mm512_maskz_loadu_ps(m, res.as_ptr().add(from))
                    });
                }
                if ep.relu {
                    y = _mm512_max_ps(y, zero);
                }
            }
            // SAFETY: the lanes written are this tile's outputs (the caller's guarantee), the
            // rest masked.
            unsafe { _mm512_mask_storeu_ps(out.dst.ptr().add(out.at(i, 16 * v)), m, y) };
        }
    }
}

/// [`Epilogue::apply_in_place`] in AVX-512 registers: each row of `p` sixteen positions at a
/// time, the last ones masked; the same operations as [`store_avx512`]'s.
///
/// # Safety
/// AVX-512F and FMA; `ep.residual`, when given, as long as `y`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
pub(super) unsafe fn epilogue_avx512(ep: &Epilogue<'_>, y: &mut [f32], p: usize) {
    use std::arch::x86_64::*;
    let zero = _mm512_setzero_ps();
    for (r, row) in y.chunks_mut(p.max(1)).enumerate() {
        let affine = ep
            .affine
            .map(|(s, t)| (_mm512_set1_ps(s[r]), _mm512_set1_ps(t[r])));
        for j0 in (0..row.len()).step_by(16) {
            let m = ((1u32 << (row.len() - j0).min(16)) - 1) as __mmask16;
            // SAFETY: the lanes read and written lie inside `row` (and, at the same index, in
            // the residual, as long as `y`), the rest masked.
            unsafe {
                let at = row.as_mut_ptr().add(j0);
                let mut v = _mm512_maskz_loadu_ps(m, at);
                if let Some((s, t)) = affine {
                    v = _mm512_fmadd_ps(v, s, t);
                }
                if let Some(res) = ep.residual {
                    v = _mm512_add_ps(v, _mm512_maskz_loadu_ps(m, res.as_ptr().add(r * p + j0)));
                }
                if ep.relu {
                    v = _mm512_max_ps(v, zero);
                }
                _mm512_mask_storeu_ps(at, m, v);
            }
        }
    }
}

/// [`tile_avx512`] reading its operand from a [`PhaseSplit`] input: register v of the tile
/// loads, for each patch row k, the 16 values at `bases[v] + offsets[k]`.
///
/// # Safety
/// AVX-512F and FMA; every value read (16 past each base plus each offset) within `data`;
/// `out`'s tile inside the output and this task's alone.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
unsafe fn tile_direct_avx512(
    blk: &[f32],
    data: &[f32],
    offsets: &[usize],
    bases: [usize; 3],
    out: &TileOut<'_>,
) {
    use std::arch::x86_64::*;
    let registers = out.n.div_ceil(16);
    assert!(
        out.n <= TILE && offsets.len() * ROWS <= blk.len(),
        "conv gemm direct tile"
    );
    let mut acc = [[_mm512_setzero_ps(); 3]; ROWS];
    // SAFETY: each register's 16 values lie inside `data` (the caller's guarantee), the
    // block's columns ROWS weights each inside `blk` (asserted).
    unsafe {
        sum_steps(
            &mut acc,
            registers,
            blk.as_ptr(),
            data.as_ptr(),
            bases,
            offsets.iter().copied(),
            out.prefetch,
        )
    };
    // SAFETY: AVX-512F (this function's); the tile as the caller guarantees.
    unsafe { store_avx512(&acc, out) };
}

/// Rows of a portable sub-tile.
const SUB_ROWS: usize = 2;
/// Positions of a portable sub-tile (one AVX-512 register's worth). Its 2 × 16 sums are eight
/// four-lane registers (SSE2 or NEON); with the 4 registers of positions and a broadcast
/// weight, 13 of the 16 registers those have, so nothing is spilled. Each step broadcasts 2
/// weights for 8 multiply-adds: the earlier 4 rows × 8 positions broadcast 4, and a broadcast
/// costs a shuffle on the same units as the arithmetic (one pass on one thread 28.2 → 25.8 ms,
/// the fastest of 20 runs each).
const SUB_POSITIONS: usize = 16;
// Sub-tiles cover a tile's positions and a block's rows exactly.
const _: () = assert!(
    TILE.is_multiple_of(SUB_POSITIONS) && SUB_POSITIONS == 16 && ROWS.is_multiple_of(SUB_ROWS)
);

/// A portable sub-tile's sums: rows `r0 .. r0 + SUB_ROWS` of the block, positions `q0 ..`,
/// for each of `steps` steps k the SUB_POSITIONS values at `x(k)` times the block's weights for
/// patch row k (at `w + k·ROWS + r0`). The sums run on a local copy of the accumulators
/// (written back at the end), so that the compiler keeps them in registers and vectorises the
/// lanes ([`wide::f32x4`]: SSE2 on x86-64, NEON on aarch64, arrays elsewhere); the reads are
/// unchecked, because a bounds check and an iterator's end test per step were a quarter of the
/// loop's instructions.
///
/// # Safety
/// For every k < `steps`, SUB_POSITIONS values readable at `x(k)` and SUB_ROWS weights at
/// `w + k·ROWS + r0`.
#[inline(always)]
unsafe fn portable_steps(
    acc_out: &mut [[f32; SUB_POSITIONS]; SUB_ROWS],
    w: *const f32,
    r0: usize,
    steps: usize,
    x: impl Fn(usize) -> *const f32,
) {
    use wide::f32x4;
    const LANES: usize = SUB_POSITIONS / 4;
    let mut acc: [[f32x4; LANES]; SUB_ROWS] =
        acc_out.map(|row| std::array::from_fn(|v| lanes4(&row, 4 * v)));
    for k in 0..steps {
        // SAFETY: as the caller guarantees.
        let (xk, wk) = unsafe {
            (
                *(x(k) as *const [f32; SUB_POSITIONS]),
                *(w.add(k * ROWS + r0) as *const [f32; SUB_ROWS]),
            )
        };
        let xv: [f32x4; LANES] = std::array::from_fn(|v| lanes4(&xk, 4 * v));
        for i in 0..SUB_ROWS {
            let wi = f32x4::splat(wk[i]);
            for v in 0..LANES {
                acc[i][v] = portable_madd4(wi, xv[v], acc[i][v]);
            }
        }
    }
    for (out, lanes) in acc_out.iter_mut().zip(&acc) {
        store_lanes(lanes, out);
    }
}

/// Stores a portable sub-tile (the epilogue applied when `last`), its valid rows and
/// positions only.
///
/// # Safety
/// The tile's outputs inside the output and this task's alone.
#[inline(always)]
unsafe fn portable_store(
    acc: &[[f32; SUB_POSITIONS]; SUB_ROWS],
    r0: usize,
    q0: usize,
    out: &TileOut<'_>,
) {
    let count = (out.n - q0).min(SUB_POSITIONS);
    for (ii, a) in acc.iter().enumerate().take(out.valid - r0) {
        for (l, av) in a.iter().enumerate().take(count) {
            let (i, q) = (r0 + ii, q0 + l);
            let y = if out.last {
                out.ep.apply_as(
                    crate::nn::kernel_set::PORTABLE_FUSED,
                    i,
                    out.j0 + q,
                    out.p,
                    *av,
                )
            } else {
                *av
            };
            // SAFETY: as the caller guarantees.
            unsafe { out.dst.write(out.at(i, q), y) };
        }
    }
}

/// [`tile_direct_avx512`] in plain arithmetic, sub-tile by sub-tile. Never inlined: compiled
/// alone, its sub-tile loop is vectorised (inlined into the product's task it was not).
///
/// # Safety
/// As [`tile_direct_avx512`]'s (every value read within `data`), but for the CPU features.
#[inline(never)]
unsafe fn tile_direct_portable(
    blk: &[f32],
    data: &[f32],
    offsets: &[usize],
    bases: [usize; 3],
    out: &TileOut<'_>,
) {
    assert!(
        out.n <= TILE && out.valid <= ROWS && offsets.len() * ROWS <= blk.len(),
        "conv gemm direct tile"
    );
    for q0 in (0..out.n).step_by(SUB_POSITIONS) {
        for r0 in (0..out.valid).step_by(SUB_ROWS) {
            // Positions q0 .. q0 + 16 are one register of the AVX-512 layout.
            let base = bases[q0 / 16];
            let mut acc = [[0f32; SUB_POSITIONS]; SUB_ROWS];
            let (xs, offs) = (data.as_ptr(), offsets.as_ptr());
            // SAFETY: 16 values from each base that holds positions, plus every offset, lie
            // inside `data` (the caller's guarantee), and these are those 16; k stays
            // below `offsets.len()`, whose steps' weights lie inside `blk` (asserted).
            unsafe {
                portable_steps(&mut acc, blk.as_ptr(), r0, offsets.len(), |k| {
                    xs.add(base + *offs.add(k))
                })
            };
            // SAFETY: as the caller guarantees.
            unsafe { portable_store(&acc, r0, q0, out) };
        }
    }
}

/// The tile in plain arithmetic, sub-tile by sub-tile: the same multiply-adds in the same
/// order.
///
/// # Safety
/// `out`'s tile inside the output and this task's alone.
#[inline(never)]
unsafe fn tile_portable(blk: &[f32], chunk: &[f32], ks: Range<usize>, out: &TileOut<'_>) {
    assert!(
        out.n <= TILE
            && out.valid <= ROWS
            && ks.end * ROWS <= blk.len()
            && chunk.len() >= ks.len() * TILE,
        "conv gemm tile"
    );
    for r0 in (0..out.valid).step_by(SUB_ROWS) {
        for q0 in (0..out.n).step_by(SUB_POSITIONS) {
            let mut acc = [[0f32; SUB_POSITIONS]; SUB_ROWS];
            if !out.first {
                let count = (out.n - q0).min(SUB_POSITIONS);
                for (ii, a) in acc.iter_mut().enumerate().take(out.valid - r0) {
                    for (l, av) in a.iter_mut().enumerate().take(count) {
                        // SAFETY: as the caller guarantees.
                        *av = unsafe { out.dst.read(out.at(r0 + ii, q0 + l)) };
                    }
                }
            }
            let xs = chunk.as_ptr();
            // SAFETY: panel row k holds TILE values, q0 + SUB_POSITIONS ≤ TILE of them, and
            // the block's columns ks lie inside `blk` (asserted).
            unsafe {
                portable_steps(
                    &mut acc,
                    blk.as_ptr().add(ks.start * ROWS),
                    r0,
                    ks.len(),
                    |k| xs.add(k * TILE + q0),
                )
            };
            // SAFETY: as the caller guarantees.
            unsafe { portable_store(&acc, r0, q0, out) };
        }
    }
}
