//! The matrix product of a 2-D convolution over a large feature map, `Y (rows × P) = W (rows ×
//! K) · X (K × P)` with X the im2col patch matrix (P = output positions, contiguous) and Y the
//! output map in NCHW order. The kernel vectorises along positions: a tile is [`ROWS`] output
//! channels × up to [`TILE`] positions (three AVX-512 registers each, 24 accumulators), every
//! step of K loads three registers of X and broadcasts [`ROWS`] weights, so each loaded value
//! feeds eight fused multiply-adds and the loop runs at the FMA units' rate rather than at the
//! loads'. W is packed once at load time in blocks of [`ROWS`] rows, column by column, so a
//! block's weights for one K step are 32 contiguous bytes.
//!
//! X is never written whole. For kernels wider than 1×1 the kernel reads it straight from a
//! [`PhaseSplit`](crate::nn::kernels::unfold::PhaseSplit) copy of the input (the phase split where the output width is a multiple of
//! 16, the shifted split otherwise); a 1×1 kernel's tasks unfold their slab of positions, a
//! chunk of K at a time, into a small panel that stays in L1.
//!
//! An optional epilogue applies, per output channel, eval BatchNorm's `y·α + β`, then adds a
//! residual map, then ReLU, while the tile is still in registers: a ResNet block's
//! normalisation, skip connection and activation then cost no pass of their own.
//!
//! Each output is the in-order fused-multiply-add sum over K, the same bits whichever kernel
//! computes it: AVX-512 (`tiles.rs`), AVX2 (`avx2.rs`, the tile in sub-tiles that fit its 16
//! registers), or portable where the target has FMA natively; on baseline x86-64 the portable
//! kernel multiplies and adds in two roundings (see [`crate::nn::kernel_set`]).

use std::cell::RefCell;
use std::ops::Range;

use rayon::prelude::*;

use crate::nn::kernels::prefetch::{self, Prefetch};
use crate::nn::kernels::unfold::ConvGeometry;

#[cfg(target_arch = "x86_64")]
mod avx2;
mod tiles;

use tiles::{Kernel, SharedOut, TileOut};

/// Output channels per tile (and per packed block).
pub const ROWS: usize = 8;

/// Positions per tile: three AVX-512 registers of f32.
pub const TILE: usize = 48;

/// What happens to a tile after the product, per output channel `r`:
/// `y = acc·scale[r] + shift[r]`, then `+ residual`, then `max(y, 0)` when `relu`.
#[derive(Debug, Clone, Copy, Default)]
pub struct Epilogue<'a> {
    /// Per-channel scale and shift (eval BatchNorm's α and β), or none.
    pub affine: Option<(&'a [f32], &'a [f32])>,
    /// A map the same size as the output, added after the affine step.
    pub residual: Option<&'a [f32]>,
    /// Clamp at zero last.
    pub relu: bool,
}

impl<'a> Epilogue<'a> {
    /// The epilogue of output rows `r0 .. r0 + count` of a `· × p` output, re-indexed from 0.
    pub fn rows(&self, r0: usize, count: usize, p: usize) -> Epilogue<'a> {
        Epilogue {
            affine: self
                .affine
                .map(|(s, t)| (&s[r0..r0 + count], &t[r0..r0 + count])),
            residual: self.residual.map(|res| &res[r0 * p..(r0 + count) * p]),
            relu: self.relu,
        }
    }

    /// Finishes output row `r`'s sum `y` at position `j` of `p`: the affine step one fused
    /// multiply-add (as the vector kernels compute it) or, when `fused` is false, a multiply
    /// and an add (the portable kernels' arithmetic on a target without FMA).
    #[inline(always)]
    pub(crate) fn apply_as(&self, fused: bool, r: usize, j: usize, p: usize, mut y: f32) -> f32 {
        if let Some((s, t)) = self.affine {
            y = if fused {
                y.mul_add(s[r], t[r])
            } else {
                y * s[r] + t[r]
            };
        }
        if let Some(res) = self.residual {
            y += res[r * p + j];
        }
        if self.relu { y.max(0.0) } else { y }
    }

    /// Finishes every sum of a `· × p` output (row-major) in place, as [`Self::apply`] does
    /// one (as the portable kernels do under that set): in AVX-512 or AVX2 registers when the
    /// kernel set in force has them.
    pub fn apply_in_place(&self, y: &mut [f32], p: usize) {
        self.apply_in_place_on(Kernel::detect(), y, p)
    }

    fn apply_in_place_on(&self, kernel: Kernel, y: &mut [f32], p: usize) {
        if self.affine.is_none() && self.residual.is_none() && !self.relu {
            return;
        }
        if let Some(res) = self.residual {
            assert_eq!(res.len(), y.len(), "epilogue residual size");
        }
        match kernel {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: the CPU has AVX-512F and FMA (the kernel set is refused otherwise).
            Kernel::Avx512 => unsafe { tiles::epilogue_avx512(self, y, p) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: the CPU has AVX2 and FMA (as above).
            Kernel::Avx2 => unsafe { avx2::epilogue_avx2(self, y, p) },
            _ => {
                let fused = crate::nn::kernel_set::PORTABLE_FUSED;
                for (r, row) in y.chunks_mut(p.max(1)).enumerate() {
                    for (j, v) in row.iter_mut().enumerate() {
                        *v = self.apply_as(fused, r, j, p, *v);
                    }
                }
            }
        }
    }
}

/// The right-hand side of a product, `cols × p`.
#[derive(Debug, Clone, Copy)]
pub enum Patches<'a> {
    /// A row-major matrix and its number of columns `p`.
    Matrix(&'a [f32], usize),
    /// The patch matrix of an image (`C × H × W`), unfolded slab by slab as the product reads
    /// it: no whole patch matrix is ever written.
    Image(&'a [f32], ConvGeometry),
}

impl Patches<'_> {
    /// Columns (output positions).
    pub fn positions(&self) -> usize {
        match self {
            Self::Matrix(_, p) => *p,
            Self::Image(_, g) => g.positions(),
        }
    }

    /// Checks the source holds `cols` patch rows.
    fn check(&self, cols: usize) {
        match self {
            Self::Matrix(x, p) => assert_eq!(x.len(), cols * p, "conv gemm: input size"),
            Self::Image(_, g) => assert_eq!(g.patch_len(), cols, "conv gemm: patch length"),
        }
    }

    /// Patch rows `rows`, columns `j0 .. j0 + n`, into `panel` (a row of TILE each), zero past
    /// `n`.
    fn fill_rows(&self, panel: &mut [f32], rows: Range<usize>, j0: usize, n: usize) {
        let count = rows.len();
        match self {
            Self::Matrix(x, p) => {
                for (row, k) in panel.chunks_exact_mut(TILE).zip(rows) {
                    row[..n].copy_from_slice(&x[k * p + j0..k * p + j0 + n]);
                }
            }
            Self::Image(x, g) => g.unfold_rows_into(x, rows, j0, n, panel, TILE),
        }
        if n < TILE {
            // The padding's products are never stored, but must be finite to stay cheap.
            for row in panel.chunks_exact_mut(TILE).take(count) {
                row[n..].fill(0.0);
            }
        }
    }
}

/// The most patch rows a panel chunk holds: 128 × TILE f32 is 24 KB, which stays in L1 with a
/// block's 4 KB of weights for the chunk while every block of the task reads it.
const CHUNK_ROWS: usize = 160;

/// How a product's row blocks are grouped into tasks beside its `slabs`: `(groups, blocks per
/// group)`. A small map has few slabs, so its blocks are split too, to give every thread of
/// the pool (twice over) a task even when one pass runs alone.
fn block_groups(slabs: usize, blocks: usize) -> (usize, usize) {
    let groups = (2 * rayon::current_num_threads())
        .div_ceil(slabs)
        .clamp(1, blocks.max(1));
    (groups, blocks.div_ceil(groups))
}

/// `0 .. cols` in chunks of at most [`CHUNK_ROWS`], as even as possible.
fn chunks(cols: usize) -> impl Iterator<Item = Range<usize>> {
    let count = cols.div_ceil(CHUNK_ROWS).max(1);
    let size = cols.div_ceil(count).max(1);
    (0..cols)
        .step_by(size)
        .map(move |k0| k0..(k0 + size).min(cols))
}

thread_local! {
    /// Each thread's panel chunk, kept between products.
    static PANEL: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// A `rows × cols` matrix packed for [`ConvGemm::matmul`].
#[derive(Debug, Clone)]
pub struct ConvGemm {
    rows: usize,
    cols: usize,
    /// `W[b·ROWS + i, k]` at `(b·cols + k)·ROWS + i`; rows past `rows` are zero.
    packed: std::sync::Arc<Vec<f32>>,
}

impl ConvGemm {
    /// Packs `values` (`rows × cols`, row-major).
    pub fn new(values: &[f32], rows: usize, cols: usize) -> Self {
        assert_eq!(values.len(), rows * cols, "conv gemm: weight size");
        Self {
            rows,
            cols,
            packed: std::sync::Arc::new(crate::nn::kernels::packed::pack_blocks(
                values, rows, cols, ROWS,
            )),
        }
    }

    #[cfg(test)]
    /// Rows (output channels).
    pub fn rows(&self) -> usize {
        self.rows
    }

    #[cfg(test)]
    /// Columns (the patch length K).
    pub fn cols(&self) -> usize {
        self.cols
    }

    /// The packed weights as bytes (what a product reads; see [`crate::nn::kernels::prefetch`]).
    pub fn bytes(&self) -> &[u8] {
        crate::nn::kernels::packed::as_bytes(&self.packed)
    }

    /// `epilogue(W · x)`: `rows × p`, row-major. Tiles run in parallel on rayon's pool.
    pub fn matmul(&self, x: Patches<'_>, epilogue: Epilogue<'_>) -> Vec<f32> {
        self.matmul_on(Kernel::detect(), x, epilogue)
    }

    fn matmul_on(&self, kernel: Kernel, x: Patches<'_>, ep: Epilogue<'_>) -> Vec<f32> {
        // The kernels prefetch for a later layer when the pass on this thread has a plan.
        prefetch::with_current(|plan| self.matmul_planned(kernel, x, ep, plan))
    }

    fn matmul_planned(
        &self,
        kernel: Kernel,
        x: Patches<'_>,
        ep: Epilogue<'_>,
        plan: Option<&Prefetch>,
    ) -> Vec<f32> {
        x.check(self.cols);
        let p = x.positions();
        if let Some((s, t)) = ep.affine {
            assert!(
                s.len() == self.rows && t.len() == self.rows,
                "epilogue size"
            );
        }
        if let Some(res) = ep.residual {
            assert_eq!(res.len(), self.rows * p, "epilogue residual size");
        }
        if let Patches::Image(image, g) = x
            && g.k > 1
            && p > 0
            && self.rows > 0
        {
            return self.matmul_direct(kernel, image, &g, ep, plan);
        }
        let mut out = vec![0f32; self.rows * p];
        if p == 0 || self.rows == 0 {
            return out;
        }
        let (rows, cols) = (self.rows, self.cols);
        let blocks = rows.div_ceil(ROWS);
        let slabs = p.div_ceil(TILE);
        let dst = SharedOut(out.as_mut_ptr());
        let claim = |lines| prefetch::claim(plan, lines);
        // Blocks `range` against one slab's panel chunk (patch rows `ks`), written to `out`.
        let run = |chunk: &[f32], j0: usize, ks: Range<usize>, range: Range<usize>| {
            let n = (p - j0).min(TILE);
            for b in range {
                let r0 = b * ROWS;
                let valid = (rows - r0).min(ROWS);
                let blk = &self.packed[b * cols * ROWS..(b + 1) * cols * ROWS];
                let block_ep = ep.rows(r0, valid, p);
                let out = TileOut {
                    dst,
                    p,
                    j0,
                    n,
                    valid,
                    ep: &block_ep,
                    r0,
                    first: ks.start == 0,
                    last: ks.end == cols,
                    prefetch: claim(ks.len()),
                };
                // SAFETY: the tile's outputs (rows r0 .. r0 + valid, positions j0 .. j0 + n)
                // lie inside the rows × p output and belong to this task alone.
                unsafe { kernel.tile(blk, chunk, ks.clone(), &out) };
            }
        };
        let threads = rayon::current_num_threads();
        if slabs >= 2 * threads {
            // Many slabs: a task is one slab, unfolded chunk by chunk into its thread's panel
            // (in L1 while every block's weights for the chunk stream past it).
            (0..slabs).into_par_iter().for_each(|slab| {
                let j0 = slab * TILE;
                let n = (p - j0).min(TILE);
                PANEL.with_borrow_mut(|panel| {
                    panel.resize(CHUNK_ROWS * TILE, 0.0);
                    for ks in chunks(cols) {
                        let chunk = &mut panel[..ks.len() * TILE];
                        x.fill_rows(chunk, ks.clone(), j0, n);
                        run(chunk, j0, ks, 0..blocks);
                    }
                });
            });
        } else {
            // Few slabs (a small map): each slab is unfolded once, in parallel, and shared by
            // tasks that split its blocks (per-task panels would unfold it once per task).
            let mut panels = vec![0f32; slabs * cols * TILE];
            for (slab, panel) in panels.chunks_mut(cols * TILE).enumerate() {
                let j0 = slab * TILE;
                let n = (p - j0).min(TILE);
                // Every chunk but the last has the first one's length.
                let parts: Vec<Range<usize>> = chunks(cols).collect();
                panel
                    .par_chunks_mut(parts[0].len() * TILE)
                    .zip(parts)
                    .for_each(|(piece, ks)| x.fill_rows(piece, ks, j0, n));
            }
            let (groups, per_group) = block_groups(slabs, blocks);
            (0..slabs * groups).into_par_iter().for_each(|task| {
                let (slab, group) = (task / groups, task % groups);
                let panel = &panels[slab * cols * TILE..(slab + 1) * cols * TILE];
                let range = group * per_group..((group + 1) * per_group).min(blocks);
                for ks in chunks(cols) {
                    let chunk = &panel[ks.start * TILE..ks.end * TILE];
                    run(chunk, slab * TILE, ks, range.clone());
                }
            });
        }
        out
    }

    /// The product for a kernel wider than 1×1 (whose patch matrix is larger than its input):
    /// every register of a tile is 16 consecutive values of a
    /// [`PhaseSplit`](crate::nn::kernels::unfold::PhaseSplit) of the input, read
    /// with no unfolding at all. A task is one slab against a group of blocks.
    fn matmul_direct(
        &self,
        kernel: Kernel,
        x: &[f32],
        g: &ConvGeometry,
        ep: Epilogue<'_>,
        plan: Option<&Prefetch>,
    ) -> Vec<f32> {
        let p = g.positions();
        let (rows, blocks) = (self.rows, self.rows.div_ceil(ROWS));
        // Output widths of 16s read the phase split (about the input's size); any other width
        // the shifted split (k / s times it), whose positions run on across output rows.
        let split = if g.out_hw().1.is_multiple_of(16) {
            g.phase_split(x)
        } else {
            g.shifted_split(x)
        };
        let reach = split.offsets.iter().max().copied().unwrap_or(0) + 16;
        let mut out = vec![0f32; rows * p];
        let dst = SharedOut(out.as_mut_ptr());
        let claim = |lines| prefetch::claim(plan, lines);
        let slabs = p.div_ceil(TILE);
        let (groups, per_group) = block_groups(slabs, blocks);
        (0..slabs * groups).into_par_iter().for_each(|task| {
            let (slab, group) = (task / groups, task % groups);
            let j0 = slab * TILE;
            let n = (p - j0).min(TILE);
            // Where each register reads (registers past the slab's positions are not loaded;
            // their bases are unused).
            let bases = [0, 1, 2].map(|v| split.base((j0 + 16 * v).min(p - 1)));
            assert!(
                bases[..n.div_ceil(16)]
                    .iter()
                    .all(|b| b + reach <= split.data.len()),
                "conv gemm direct: reads inside the input"
            );
            for b in group * per_group..((group + 1) * per_group).min(blocks) {
                let r0 = b * ROWS;
                let valid = (rows - r0).min(ROWS);
                let blk = &self.packed[b * self.cols * ROWS..(b + 1) * self.cols * ROWS];
                let block_ep = ep.rows(r0, valid, p);
                let tile = TileOut {
                    dst,
                    p,
                    j0,
                    n,
                    valid,
                    ep: &block_ep,
                    r0,
                    first: true,
                    last: true,
                    prefetch: claim(self.cols),
                };
                // SAFETY: the reads lie inside the split input (asserted above: 16 positions
                // from each base are consecutive there); the tile's outputs lie inside the
                // output and belong to this task alone.
                unsafe { kernel.tile_direct(blk, &split, bases, &tile) };
            }
        });
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::test_values::values;

    /// The in-order sum for output (r, j), fused or as a multiply and an add per step.
    fn reference(
        fused: bool,
        w: &[f32],
        x: &[f32],
        cols: usize,
        p: usize,
        r: usize,
        j: usize,
    ) -> f32 {
        let mut s = 0f32;
        for k in 0..cols {
            let (a, b) = (w[r * cols + k], x[k * p + j]);
            s = if fused { a.mul_add(b, s) } else { a * b + s };
        }
        s
    }

    #[test]
    fn products_are_the_in_order_fused_sums_for_every_tail_and_ragged_rows() {
        // 21 rows: two full blocks and a ragged one; positions cover full tiles, each masked
        // register count and widths below one register.
        let (rows, cols) = (21, 37);
        let w = values(rows * cols, 3);
        let m = ConvGemm::new(&w, rows, cols);
        assert_eq!((m.rows(), m.cols()), (rows, cols));
        for kernel in Kernel::available() {
            for p in [1, 5, 16, 17, 31, 32, 33, 47, 48, 49, 96, 100] {
                let x = values(cols * p, 11 * p);
                let got = m.matmul_on(kernel, Patches::Matrix(&x, p), Epilogue::default());
                for r in 0..rows {
                    for j in 0..p {
                        let want = reference(kernel.fused(), &w, &x, cols, p, r, j);
                        assert_eq!(
                            got[r * p + j].to_bits(),
                            want.to_bits(),
                            "{kernel:?} p {p} ({r}, {j}): {} vs {want}",
                            got[r * p + j]
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn images_read_directly_or_through_panels_give_the_in_order_sums_on_every_kernel() {
        // Output widths of 16 and 32 (read from the phase split), 8, 6, 12 and 5 (from the
        // shifted split, registers running across output rows and past the last position),
        // strides 1 and 2, 1×1 kernels (unfolded into panels, with few slabs and many), patches
        // longer than one panel chunk.
        for (channels, h, w, k, stride, padding) in [
            (3, 5, 16, 3, 1, 1),
            (2, 9, 32, 7, 2, 3),
            (20, 6, 8, 3, 1, 1),
            (4, 4, 16, 3, 2, 1),
            (20, 4, 6, 3, 1, 1),
            (3, 7, 12, 3, 1, 1),
            (4, 13, 10, 3, 2, 1),
            (5, 6, 9, 1, 2, 0),
            (3, 12, 40, 1, 1, 0),
        ] {
            let g = ConvGeometry {
                channels,
                h,
                w,
                k,
                stride,
                padding,
            };
            let (rows, cols, p) = (11, g.patch_len(), g.positions());
            let wt = values(rows * cols, 4);
            let x = values(channels * h * w, 6);
            let unfolded = g.unfold(&x);
            let m = ConvGemm::new(&wt, rows, cols);
            for kernel in Kernel::available() {
                let got = m.matmul_on(kernel, Patches::Image(&x, g), Epilogue::default());
                for r in 0..rows {
                    for j in 0..p {
                        let want = reference(kernel.fused(), &wt, &unfolded, cols, p, r, j);
                        assert_eq!(
                            got[r * p + j].to_bits(),
                            want.to_bits(),
                            "{kernel:?} {g:?} ({r}, {j})"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn the_epilogue_in_place_gives_each_values_epilogue_bit_for_bit() {
        let rows = 5;
        for p in [1, 12, 16, 17, 33] {
            let y = values(rows * p, p);
            let scale: Vec<f32> = (0..rows).map(|r| 0.5 + r as f32 * 0.3).collect();
            let shift: Vec<f32> = (0..rows).map(|r| r as f32 * 0.2 - 0.5).collect();
            let residual = values(rows * p, 2 * p);
            for (affine, res, relu) in [
                (true, false, false),
                (true, true, true),
                (false, true, false),
                (false, false, true),
                (false, false, false),
            ] {
                let ep = Epilogue {
                    affine: affine.then_some((&scale[..], &shift[..])),
                    residual: res.then_some(&residual[..]),
                    relu,
                };
                for kernel in Kernel::available() {
                    let mut got = y.clone();
                    ep.apply_in_place_on(kernel, &mut got, p);
                    for (at, (g, v)) in got.iter().zip(&y).enumerate() {
                        let want = ep.apply_as(kernel.fused(), at / p, at % p, p, *v);
                        assert_eq!(
                            g.to_bits(),
                            want.to_bits(),
                            "{kernel:?} p {p} at {at}: {g} vs {want}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn a_prefetch_plan_is_claimed_by_every_path_and_changes_no_value() {
        // Direct (output width 16), panels with many slabs, panels with few slabs.
        let later = vec![0u8; 1 << 20];
        for (channels, h, w, k, stride, padding) in [
            (3, 5, 16, 3, 1, 1),
            (4, 9, 30, 3, 1, 1),
            (20, 4, 6, 3, 1, 1),
        ] {
            let g = ConvGeometry {
                channels,
                h,
                w,
                k,
                stride,
                padding,
            };
            let (rows, cols) = (11, g.patch_len());
            let m = ConvGemm::new(&values(rows * cols, 4), rows, cols);
            let x = values(channels * h * w, 6);
            for kernel in Kernel::available() {
                let plain = m.matmul_on(kernel, Patches::Image(&x, g), Epilogue::default());
                let plan = Prefetch::new([&later[..]]);
                let before = plan.remaining();
                let planned = prefetch::during(&plan, || {
                    m.matmul_on(kernel, Patches::Image(&x, g), Epilogue::default())
                });
                assert!(
                    plan.remaining() < before,
                    "{kernel:?} {g:?}: nothing claimed"
                );
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&planned), bits(&plain), "{kernel:?} {g:?}");
            }
        }
    }

    #[test]
    fn the_epilogue_is_affine_then_residual_then_relu() {
        let (rows, cols, p) = (13, 20, 53);
        let w = values(rows * cols, 1);
        let x = values(cols * p, 2);
        let scale: Vec<f32> = (0..rows).map(|r| 0.5 + r as f32 * 0.1).collect();
        let shift: Vec<f32> = (0..rows).map(|r| r as f32 * 0.3 - 2.0).collect();
        let residual = values(rows * p, 7);
        let m = ConvGemm::new(&w, rows, cols);
        for kernel in Kernel::available() {
            for (affine, res, relu) in [
                (true, false, false),
                (true, false, true),
                (false, true, true),
                (true, true, true),
                (true, true, false),
            ] {
                let ep = Epilogue {
                    affine: affine.then_some((&scale[..], &shift[..])),
                    residual: res.then_some(&residual[..]),
                    relu,
                };
                let got = m.matmul_on(kernel, Patches::Matrix(&x, p), ep);
                let mut negatives = 0;
                for r in 0..rows {
                    for j in 0..p {
                        let mut y = reference(kernel.fused(), &w, &x, cols, p, r, j);
                        if affine {
                            y = if kernel.fused() {
                                y.mul_add(scale[r], shift[r])
                            } else {
                                y * scale[r] + shift[r]
                            };
                        }
                        if res {
                            y += residual[r * p + j];
                        }
                        if y < 0.0 {
                            negatives += 1;
                        }
                        if relu {
                            y = y.max(0.0);
                        }
                        assert_eq!(
                            got[r * p + j].to_bits(),
                            y.to_bits(),
                            "{kernel:?} ({r}, {j})"
                        );
                    }
                }
                // The data reach both sides of zero, so ReLU is exercised.
                assert!(negatives > 0 && negatives < rows * p);
            }
        }
    }
}
