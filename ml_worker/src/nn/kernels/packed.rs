//! The U-Net's matrix products at batch 1, `Y (rows × n) = W (rows × cols) · X (cols × n)` with
//! n = the horizon at that level (16, 8, 4): bound by streaming W, so W is stored once, packed for
//! the kernel that reads it: blocks of [`BLOCK`] rows, column by column (`W[b·16 + i, c]` at
//! `(b·cols + c)·16 + i`). A block's 16 weights of one column fill one AVX-512 register and meet
//! each of the n values of that column of X as a broadcast: n accumulator registers per block,
//! every weight read once per product, X read from L1.
//!
//! The weights are f32 (exact: each output is the same sum as a plain product, accumulated over
//! the columns in order) or, opt-in (`[worker] precision = "bf16"`), rounded to bf16 — half the
//! traffic, an approximation whose deviation `bench policy` reports. bf16 weights are widened with
//! a shift (exact) and accumulated in f32 against f32 activations.

use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape};
use rayon::prelude::*;

use crate::nn::kernel_set::{KernelSet, lanes4, portable_madd4, store_lanes};

/// Rows per block: one AVX-512 register of f32.
pub const BLOCK: usize = 16;

/// The packed values.
#[derive(Debug, Clone)]
enum Values {
    F32(std::sync::Arc<Vec<f32>>),
    Bf16(std::sync::Arc<Vec<u16>>),
}

/// A matrix packed for [`PackedMatrix::matmul`].
#[derive(Debug, Clone)]
pub struct PackedMatrix {
    rows: usize,
    cols: usize,
    values: Values,
}

#[cfg(test)]
/// How the weights are held.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WeightPrecision {
    /// As given (exact).
    F32,
    /// Rounded to bf16, nearest even (an approximation).
    Bf16,
}

impl PackedMatrix {
    /// Packs `values` (`rows × cols`, row-major), in f32.
    pub fn from_f32(values: &[f32], rows: usize, cols: usize) -> Self {
        assert_eq!(values.len(), rows * cols, "packed matrix size");
        Self {
            rows,
            cols,
            values: Values::F32(std::sync::Arc::new(pack_blocks(values, rows, cols, BLOCK))),
        }
    }

    /// The same matrix with its weights rounded to bf16 (round to nearest even).
    pub fn to_bf16(&self) -> Self {
        let values = match &self.values {
            Values::F32(v) => Values::Bf16(std::sync::Arc::new(
                v.iter()
                    .map(|x| half::bf16::from_f32(*x).to_bits())
                    .collect(),
            )),
            Values::Bf16(v) => Values::Bf16(v.clone()),
        };
        Self {
            rows: self.rows,
            cols: self.cols,
            values,
        }
    }

    /// The packed weights as bytes (what a pass reads; see [`crate::nn::kernels::prefetch`]).
    pub fn bytes(&self) -> &[u8] {
        match &self.values {
            Values::F32(v) => as_bytes(v),
            Values::Bf16(v) => as_bytes(v),
        }
    }

    #[cfg(test)]
    /// How the weights are held.
    pub fn precision(&self) -> WeightPrecision {
        match self.values {
            Values::F32(_) => WeightPrecision::F32,
            Values::Bf16(_) => WeightPrecision::Bf16,
        }
    }

    #[cfg(test)]
    /// The stored value at (`r`, `c`) (widened from bf16 if so held).
    pub fn get(&self, r: usize, c: usize) -> f32 {
        let at = ((r / BLOCK) * self.cols + c) * BLOCK + r % BLOCK;
        match &self.values {
            Values::F32(v) => v[at],
            Values::Bf16(v) => widen(v[at]),
        }
    }

    /// `self · x` for `x` of `cols × n` (row-major): `rows × n`, row-major. Blocks of rows run
    /// in parallel on rayon's pool; columns of `x` go 16, 12, 8, 6, 4, 2 or 1 at a time.
    pub fn matmul(&self, x: &[f32], n: usize) -> Vec<f32> {
        self.matmul_on(Kernel::detect(), x, n)
    }

    fn matmul_on(&self, kernel: Kernel, x: &[f32], n: usize) -> Vec<f32> {
        assert_eq!(x.len(), self.cols * n, "packed matmul: input size");
        let mut out = vec![0f32; self.rows * n];
        if n == 0 || self.rows == 0 {
            return out;
        }
        let (rows, cols) = (self.rows, self.cols);
        if kernel == Kernel::Library {
            self.matmul_library(x, n, &mut out);
            return out;
        }
        let run_block = |b: usize, dst: &mut [f32]| {
            let valid = (rows - b * BLOCK).min(BLOCK);
            let span = b * cols * BLOCK..(b + 1) * cols * BLOCK;
            if kernel == Kernel::Portable {
                match &self.values {
                    Values::F32(v) => block_portable(&v[span], x, n, valid, dst),
                    Values::Bf16(v) => block_portable(&v[span], x, n, valid, dst),
                }
                return;
            }
            let mut j0 = 0;
            while j0 < n {
                j0 = match &self.values {
                    Values::F32(v) => kernel.run(&v[span.clone()], x, n, j0, valid, dst),
                    Values::Bf16(v) => kernel.run(&v[span.clone()], x, n, j0, valid, dst),
                };
            }
        };
        #[cfg(target_arch = "x86_64")]
        #[cfg(target_arch = "x86_64")]
        if matches!(kernel, Kernel::Avx512) && (n == 12 || n == 1) {
            macro_rules! grouped {
                ($NB:literal, $N:literal) => {{
                    let full = rows / BLOCK;
                    let each = |(g, dst): (usize, &mut [f32])| {
                        let b = $NB * g;
                        if b + $NB <= full {
                            let span = b * cols * BLOCK..(b + $NB) * cols * BLOCK;
                            match &self.values {
                                // SAFETY: the CPU has AVX-512F and FMA (the kernel detected).
                                Values::F32(v) => unsafe {
                                    blocks_avx512::<_, $NB, $N>(&v[span], x, dst)
                                },
                                // SAFETY: as above.
                                Values::Bf16(v) => unsafe {
                                    blocks_avx512::<_, $NB, $N>(&v[span], x, dst)
                                },
                            }
                        } else {
                            for (i, d) in dst.chunks_mut(BLOCK * n).enumerate() {
                                run_block(b + i, d);
                            }
                        }
                    };
                    if rows * cols * n < SEQUENTIAL_MACS {
                        out.chunks_mut($NB * BLOCK * n).enumerate().for_each(each);
                    } else {
                        out.par_chunks_mut($NB * BLOCK * n)
                            .enumerate()
                            .for_each(each);
                    }
                }};
            }
            if n == 12 {
                grouped!(2, 12);
            } else {
                grouped!(8, 1);
            }
            return out;
        }
        if rows * cols * n < SEQUENTIAL_MACS {
            // A product this small (the LSTM's recurrence: 0.26 M multiply-adds, its weights in
            // L2) takes less time than handing its blocks to the pool.
            out.chunks_mut(BLOCK * n)
                .enumerate()
                .for_each(|(b, dst)| run_block(b, dst));
        } else {
            out.par_chunks_mut(BLOCK * n)
                .enumerate()
                .for_each(|(b, dst)| run_block(b, dst));
        }
        out
    }
}

impl PackedMatrix {
    /// The product on the `gemm` crate's kernels (the library kernel set): each block is a
    /// column-major `16 × cols` matrix (column stride 16) as the packing stores it, multiplied
    /// by `x` in one call per block; blocks in parallel on rayon's pool. bf16 weights are
    /// widened block by block first.
    fn matmul_library(&self, x: &[f32], n: usize, out: &mut [f32]) {
        let (rows, cols) = (self.rows, self.cols);
        let each = |(b, dst): (usize, &mut [f32])| {
            let valid = (rows - b * BLOCK).min(BLOCK);
            let span = b * cols * BLOCK..(b + 1) * cols * BLOCK;
            let widened: Vec<f32>;
            let blk: &[f32] = match &self.values {
                Values::F32(v) => &v[span],
                Values::Bf16(v) => {
                    widened = v[span].iter().map(|w| widen(*w)).collect();
                    &widened
                }
            };
            // Block row i, column c at c·16 + i: row stride 1, column stride 16.
            crate::nn::kernel_set::library_product(dst, blk, (1, BLOCK), x, (valid, n, cols), 1);
        };
        if rows * cols * n < SEQUENTIAL_MACS {
            out.chunks_mut(BLOCK * n).enumerate().for_each(each);
        } else {
            out.par_chunks_mut(BLOCK * n).enumerate().for_each(each);
        }
    }
}

/// `values` (`rows × cols`, row-major) in blocks of `block` rows, column by column: `W[b·block
/// + i, c]` at `(b·cols + c)·block + i`, rows past `rows` zero, in a [`weight_buffer`].
pub(crate) fn pack_blocks(values: &[f32], rows: usize, cols: usize, block: usize) -> Vec<f32> {
    let mut packed = weight_buffer(rows.div_ceil(block) * cols * block);
    for r in 0..rows {
        let (b, i) = (r / block, r % block);
        for c in 0..cols {
            packed[(b * cols + c) * block + i] = values[r * cols + c];
        }
    }
    packed
}

/// A zeroed buffer for packed weights. Products stream their weights, hundreds of MB per
/// inference, so the buffer asks for transparent huge pages where the kernel offers them on
/// request (`madvise` mode, as here): a 4 KB page costs a TLB miss every 64 cache lines, and a
/// miss inside a virtual machine walks two page tables. Only the placement changes; a refusal
/// leaves ordinary pages.
pub(crate) fn weight_buffer(len: usize) -> Vec<f32> {
    let v = vec![0f32; len];
    #[cfg(target_os = "linux")]
    {
        const HUGE: usize = 2 << 20;
        let start = v.as_ptr() as usize;
        let (from, to) = (
            start.next_multiple_of(HUGE),
            (start + len * std::mem::size_of::<f32>()) & !(HUGE - 1),
        );
        if to > from {
            // SAFETY: [from, to) lies inside the buffer's allocation; MADV_HUGEPAGE changes how
            // its pages are backed, never their contents.
            unsafe { libc::madvise(from as *mut libc::c_void, to - from, libc::MADV_HUGEPAGE) };
        }
    }
    v
}

/// A slice of plain numbers as its bytes (`Pod`: no padding, every byte initialised).
pub(crate) fn as_bytes<T: bytemuck::Pod>(v: &[T]) -> &[u8] {
    bytemuck::cast_slice(v)
}

/// Products of fewer multiply-adds than this run on the calling thread.
const SEQUENTIAL_MACS: usize = 512 * 1024;

/// A weight as the kernel widens it.
trait Weight: Copy + Send + Sync {
    fn value(self) -> f32;

    /// The block's 16 weights of one column (`p` points at them), widened into a register.
    ///
    /// # Safety
    /// `p` must point at 16 readable values, and the CPU must have AVX-512F.
    #[cfg(target_arch = "x86_64")]
    unsafe fn load16(p: *const Self) -> std::arch::x86_64::__m512;
}

impl Weight for f32 {
    #[inline(always)]
    fn value(self) -> f32 {
        self
    }

    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn load16(p: *const Self) -> std::arch::x86_64::__m512 {
        // SAFETY: the caller guarantees 16 readable f32 and AVX-512F.
        unsafe { std::arch::x86_64::_mm512_loadu_ps(p) }
    }
}

impl Weight for u16 {
    #[inline(always)]
    fn value(self) -> f32 {
        widen(self)
    }

    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn load16(p: *const Self) -> std::arch::x86_64::__m512 {
        use std::arch::x86_64::*;
        // SAFETY: the caller guarantees 16 readable u16 (32 bytes) and AVX-512F. bf16 → f32 is
        // the 16 bits moved to the top of the word.
        unsafe {
            let h = _mm256_loadu_si256(p as *const __m256i);
            _mm512_castsi512_ps(_mm512_slli_epi32::<16>(_mm512_cvtepu16_epi32(h)))
        }
    }
}

#[inline(always)]
fn widen(bits: u16) -> f32 {
    f32::from_bits((bits as u32) << 16)
}

/// Which block kernels run: the packed products' share of a [`KernelSet`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kernel {
    Avx512,
    Avx2,
    Portable,
    /// The `gemm` crate, block by block on the packed layout.
    Library,
}

impl Kernel {
    /// The kernels of the set in force.
    fn detect() -> Self {
        match KernelSet::active() {
            KernelSet::Avx512 => Kernel::Avx512,
            KernelSet::Avx2 => Kernel::Avx2,
            KernelSet::Portable => Kernel::Portable,
            KernelSet::Library => Kernel::Library,
        }
    }

    /// Every kernel this CPU can run (tests run each).
    #[cfg(test)]
    fn available() -> Vec<Self> {
        let mut all = vec![Kernel::Portable, Kernel::Library];
        if KernelSet::Avx2.supported() {
            all.push(Kernel::Avx2);
        }
        if KernelSet::Avx512.supported() {
            all.push(Kernel::Avx512);
        }
        all
    }

    /// Computes columns `j0 ..` of one block (as many as the widest of 16, 12, 8, 6, 4, 2, 1 that fits
    /// in what is left) into `dst` (the block's `valid` rows × `n`); returns the next column.
    #[inline(always)]
    fn run<T: Weight>(
        self,
        blk: &[T],
        x: &[f32],
        n: usize,
        j0: usize,
        valid: usize,
        dst: &mut [f32],
    ) -> usize {
        macro_rules! width {
            ($N:literal) => {{
                let acc: [[f32; BLOCK]; $N] = match self {
                    #[cfg(target_arch = "x86_64")]
                    // SAFETY: the CPU has AVX-512F and FMA (the kernel set is refused
                    // otherwise).
                    Kernel::Avx512 => unsafe { block_avx512::<T, $N>(blk, x, n, j0) },
                    #[cfg(target_arch = "x86_64")]
                    // SAFETY: the CPU has AVX2 and FMA (as above).
                    Kernel::Avx2 => unsafe { block_avx2::<T, $N>(blk, x, n, j0) },
                    _ => block_body::<T, $N>(blk, x, n, j0),
                };
                for i in 0..valid {
                    for j in 0..$N {
                        dst[i * n + j0 + j] = acc[j][i];
                    }
                }
                j0 + $N
            }};
        }
        // Each width streams the block's weights once: 12 (ResNet18's last stage at the paper's
        // crop) has its own, where 8 + 4 would read the weights twice.
        match n - j0 {
            16.. => width!(16),
            12..=15 => width!(12),
            8..=11 => width!(8),
            6 | 7 => width!(6),
            4 | 5 => width!(4),
            2 | 3 => width!(2),
            _ => width!(1),
        }
    }
}

/// [`block_body`] in AVX-512 registers: one register of 16 weights per column, N accumulator
/// registers (written out: the portable loop is not kept in registers beyond N = 4).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
unsafe fn block_avx512<T: Weight, const N: usize>(
    blk: &[T],
    x: &[f32],
    n: usize,
    j0: usize,
) -> [[f32; BLOCK]; N] {
    use std::arch::x86_64::*;
    let cols = blk.len() / BLOCK;
    assert!(
        x.len() >= cols * n && j0 + N <= n,
        "packed block: input size"
    );
    let mut acc = [_mm512_setzero_ps(); N];
    let (w, xs) = (blk.as_ptr(), x.as_ptr());
    for c in 0..cols {
        // SAFETY: column c's 16 weights lie inside `blk`; x[c·n + j0 + j] inside `x` (asserted).
        unsafe {
            let wv = T::load16(w.add(c * BLOCK));
            let xr = xs.add(c * n + j0);
            for (j, a) in acc.iter_mut().enumerate() {
                *a = _mm512_fmadd_ps(wv, _mm512_set1_ps(*xr.add(j)), *a);
            }
        }
    }
    let mut out = [[0f32; BLOCK]; N];
    for (o, a) in out.iter_mut().zip(acc) {
        // SAFETY: `o` holds 16 f32.
        unsafe { _mm512_storeu_ps(o.as_mut_ptr(), a) };
    }
    out
}

/// Several full blocks against all N columns of `x` in one pass over the columns, the same
/// fused sums in the same order as [`block_avx512`] for each, into `dst` (the blocks' rows ×
/// N, row-major): NB weight streams in flight, and each broadcast value of X feeds all of them.
/// Used where one block alone leaves the core waiting: width 12 (ResNet18's last stage, whose
/// weights stream from memory) two blocks at a time, width 1 (the LSTM's products, one FMA
/// chain per block) eight.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
unsafe fn blocks_avx512<T: Weight, const NB: usize, const N: usize>(
    blocks: &[T],
    x: &[f32],
    dst: &mut [f32],
) {
    use std::arch::x86_64::*;
    let cols = blocks.len() / (NB * BLOCK);
    assert!(
        blocks.len() == NB * cols * BLOCK && x.len() >= cols * N && dst.len() >= NB * BLOCK * N,
        "packed blocks: sizes"
    );
    let mut acc = [[_mm512_setzero_ps(); N]; NB];
    let (w, xs) = (blocks.as_ptr(), x.as_ptr());
    for c in 0..cols {
        // SAFETY: column c's 16 weights of each block lie inside `blocks`, x[c·N + j] inside
        // `x` (asserted).
        unsafe {
            let mut wv = [_mm512_setzero_ps(); NB];
            for (b, v) in wv.iter_mut().enumerate() {
                *v = T::load16(w.add((b * cols + c) * BLOCK));
            }
            let xr = xs.add(c * N);
            for j in 0..N {
                let xv = _mm512_set1_ps(*xr.add(j));
                for b in 0..NB {
                    acc[b][j] = _mm512_fmadd_ps(wv[b], xv, acc[b][j]);
                }
            }
        }
    }
    let mut col = [0f32; BLOCK];
    for (b, acc_b) in acc.iter().enumerate() {
        let d = &mut dst[b * BLOCK * N..(b + 1) * BLOCK * N];
        for (j, a) in acc_b.iter().enumerate() {
            // SAFETY: `col` holds 16 f32.
            unsafe { _mm512_storeu_ps(col.as_mut_ptr(), *a) };
            for (i, v) in col.iter().enumerate() {
                d[i * N + j] = *v;
            }
        }
    }
}

/// [`block_body`] in AVX2 registers: the block as two halves of 8 rows, N accumulators each.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn block_avx2<T: Weight, const N: usize>(
    blk: &[T],
    x: &[f32],
    n: usize,
    j0: usize,
) -> [[f32; BLOCK]; N] {
    use std::arch::x86_64::*;
    let cols = blk.len() / BLOCK;
    assert!(
        x.len() >= cols * n && j0 + N <= n,
        "packed block: input size"
    );
    let mut out = [[0f32; BLOCK]; N];
    for half in 0..2 {
        let mut acc = [_mm256_setzero_ps(); N];
        for c in 0..cols {
            let wc = &blk[c * BLOCK + 8 * half..c * BLOCK + 8 * half + 8];
            let wv: [f32; 8] = std::array::from_fn(|i| wc[i].value());
            // SAFETY: `wv` holds 8 f32; x[c·n + j0 + j] lies inside `x` (asserted).
            unsafe {
                let wv = _mm256_loadu_ps(wv.as_ptr());
                let xr = x.as_ptr().add(c * n + j0);
                for (j, a) in acc.iter_mut().enumerate() {
                    *a = _mm256_fmadd_ps(wv, _mm256_set1_ps(*xr.add(j)), *a);
                }
            }
        }
        for (o, a) in out.iter_mut().zip(acc) {
            // SAFETY: `o[8·half ..]` holds 8 f32.
            unsafe { _mm256_storeu_ps(o.as_mut_ptr().add(8 * half), a) };
        }
    }
    out
}

/// Columns of W per pass of the portable kernel: 256 × 16 weights (16 KB as f32), which stay
/// in L1 while every pair of `x`'s columns reads them.
const PORTABLE_CHUNK: usize = 256;

/// One block (`valid` rows of `dst`, `valid × n`) in plain arithmetic: a chunk of W's columns
/// at a time, and in each chunk two columns of `x` at a time ([`block_sum`] with N ≤ 2),
/// continued from the stored partials after the first chunk. A block's 16 rows × 2 columns
/// are 8 four-lane accumulators, which fit the 16 registers of SSE2 or NEON with the weights
/// and a broadcast; a wider N is spilled to the stack at every step (the AVX kernels hold N
/// = 16 in registers, so they read each weight once per product instead). The outputs are
/// the same in-order sums over the columns.
fn block_portable<T: Weight>(blk: &[T], x: &[f32], n: usize, valid: usize, dst: &mut [f32]) {
    let cols = blk.len() / BLOCK;
    assert!(
        x.len() >= cols * n && dst.len() >= valid * n && valid <= BLOCK,
        "packed portable block"
    );
    for c0 in (0..cols).step_by(PORTABLE_CHUNK) {
        let c1 = (c0 + PORTABLE_CHUNK).min(cols);
        let chunk = &blk[c0 * BLOCK..c1 * BLOCK];
        // Rows c0 .. c1 of x (block_sum reads row c's columns j0 .. j0 + N).
        let xs = &x[c0 * n..c1 * n];
        let mut j0 = 0;
        while j0 < n {
            macro_rules! width {
                ($N:literal) => {{
                    // The previous chunks' sums (stored exactly), continued in column order.
                    let mut acc = [[0f32; BLOCK]; $N];
                    if c0 > 0 {
                        for (j, a) in acc.iter_mut().enumerate() {
                            for (i, ai) in a.iter_mut().enumerate().take(valid) {
                                *ai = dst[i * n + j0 + j];
                            }
                        }
                    }
                    let acc = block_sum::<T, $N>(acc, chunk, xs, n, j0);
                    for (j, a) in acc.iter().enumerate() {
                        for (i, ai) in a.iter().enumerate().take(valid) {
                            dst[i * n + j0 + j] = *ai;
                        }
                    }
                    j0 + $N
                }};
            }
            j0 = if n - j0 >= 2 { width!(2) } else { width!(1) };
        }
    }
}

/// One block of 16 rows against columns `j0 .. j0 + N` of `x` (`cols × n`): for each column
/// of W, its 16 weights times each of the N broadcast values, accumulated in column order with
/// [`portable_madd4`] (in plain arithmetic; the portable set runs it through
/// [`block_portable`], N ≤ 2 at a time).
#[inline(always)]
fn block_body<T: Weight, const N: usize>(
    blk: &[T],
    x: &[f32],
    n: usize,
    j0: usize,
) -> [[f32; BLOCK]; N] {
    block_sum([[0f32; BLOCK]; N], blk, x, n, j0)
}

/// [`block_body`] continued from the sums `acc`.
#[inline(always)]
fn block_sum<T: Weight, const N: usize>(
    acc: [[f32; BLOCK]; N],
    blk: &[T],
    x: &[f32],
    n: usize,
    j0: usize,
) -> [[f32; BLOCK]; N] {
    let steps = blk.len() / BLOCK;
    assert!(
        steps == 0 || (steps - 1) * n + j0 + N <= x.len(),
        "packed block: x too short"
    );
    // SAFETY: `steps` columns of BLOCK weights lie inside `blk`, and x's values read (column
    // c, j0 .. j0 + N, for c < steps) inside `x` (asserted).
    unsafe { block_steps(acc, blk.as_ptr(), x.as_ptr().add(j0), n, steps) }
}

/// The sums of [`block_sum`] over `steps` columns: column c's 16 weights at `w + 16c`, its N
/// values of x at `x + c·n`, in four-lane vectors ([`wide::f32x4`]: SSE2 on x86-64, NEON on
/// aarch64, plain arrays elsewhere). Left to itself, the compiler packed the N columns' values
/// into one register and shuffled the weights to meet them at every step.
///
/// # Safety
/// Every value read inside its allocation.
#[inline(always)]
unsafe fn block_steps<T: Weight, const N: usize>(
    acc: [[f32; BLOCK]; N],
    w: *const T,
    x: *const f32,
    n: usize,
    steps: usize,
) -> [[f32; BLOCK]; N] {
    use wide::f32x4;
    let mut vacc: [[f32x4; 4]; N] =
        std::array::from_fn(|j| std::array::from_fn(|v| lanes4(&acc[j], 4 * v)));
    for c in 0..steps {
        // SAFETY: as the caller guarantees.
        let wc = unsafe { &*(w.add(c * BLOCK) as *const [T; BLOCK]) };
        let wv: [f32x4; 4] = std::array::from_fn(|v| {
            f32x4::from(std::array::from_fn::<f32, 4, _>(|i| wc[4 * v + i].value()))
        });
        for (j, a) in vacc.iter_mut().enumerate() {
            // SAFETY: as the caller guarantees.
            let xj = f32x4::splat(unsafe { *x.add(c * n + j) });
            for v in 0..4 {
                a[v] = portable_madd4(wv[v], xj, a[v]);
            }
        }
    }
    let mut out = [[0f32; BLOCK]; N];
    for (row, lanes) in out.iter_mut().zip(&vacc) {
        store_lanes(lanes, row);
    }
    out
}

/// `W · X` as a candle op on `X` (contiguous f32, `cols × n`), with `W` packed.
#[derive(Debug, Clone)]
pub struct PackedMatMul(pub PackedMatrix);

impl CustomOp1 for PackedMatMul {
    fn name(&self) -> &'static str {
        "packed-matmul"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let CpuStorage::F32(data) = storage else {
            candle_core::bail!("packed-matmul: f32 input needed");
        };
        let (start, end) = layout
            .contiguous_offsets()
            .ok_or_else(|| candle_core::Error::Msg("packed-matmul: contiguous input".into()))?;
        let &[k, n] = layout.shape().dims() else {
            candle_core::bail!("packed-matmul: (K, N) input needed");
        };
        if k != self.0.cols {
            candle_core::bail!(
                "packed-matmul: input has {k} rows, weights {} columns",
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
    use crate::nn::test_values::values;

    #[test]
    fn matmul_matches_the_plain_product_for_every_width_and_ragged_rows() {
        // 37 rows: two full blocks and a ragged one.
        let (rows, cols) = (37, 53);
        let w = values(rows * cols, 3);
        let f32m = PackedMatrix::from_f32(&w, rows, cols);
        let bf16m = f32m.to_bf16();
        assert_eq!(f32m.precision(), WeightPrecision::F32);
        assert_eq!(bf16m.precision(), WeightPrecision::Bf16);
        for (kernel, n) in Kernel::available()
            .into_iter()
            .flat_map(|k| [1, 2, 3, 4, 5, 6, 7, 8, 11, 12, 15, 16, 20, 28, 33].map(|n| (k, n)))
        {
            let x = values(cols * n, 11 * n);
            for m in [&f32m, &bf16m] {
                let got = m.matmul_on(kernel, &x, n);
                for r in 0..rows {
                    for j in 0..n {
                        let want: f64 = (0..cols)
                            .map(|c| m.get(r, c) as f64 * x[c * n + j] as f64)
                            .sum();
                        assert!(
                            (got[r * n + j] as f64 - want).abs() < 1e-4,
                            "{kernel:?} {:?} n {n} ({r}, {j}): {} vs {want}",
                            m.precision(),
                            got[r * n + j]
                        );
                    }
                }
            }
        }
        // f32 keeps every weight; bf16 keeps 8 significant bits.
        for (i, v) in w.iter().enumerate() {
            assert_eq!(f32m.get(i / cols, i % cols), *v);
            let s = bf16m.get(i / cols, i % cols);
            assert!((s - v).abs() <= v.abs() / 256.0 + 1e-12, "{v} → {s}");
        }
    }

    #[test]
    fn f32_products_are_the_in_order_fused_sums() {
        // Each output is Σ_c w·x accumulated in column order (fused multiply-adds, or the
        // portable kernel's arithmetic): the same bits as that loop written out, whatever the
        // block or width.
        // 86 rows at width 12: two pairs of blocks, then a lone full block and a ragged one;
        // 150 rows at width 1: a group of eight blocks, then one full and one ragged.
        for (rows, cols, n) in [(20, 300, 12), (86, 300, 12), (40, 100, 7), (150, 40, 1)] {
            let w = values(rows * cols, 5);
            let x = values(cols * n, 9);
            let m = PackedMatrix::from_f32(&w, rows, cols);
            // The library sums in its own order: the tolerance test above covers it.
            for kernel in Kernel::available()
                .into_iter()
                .filter(|k| *k != Kernel::Library)
            {
                let fused = kernel != Kernel::Portable || crate::nn::kernel_set::PORTABLE_FUSED;
                let got = m.matmul_on(kernel, &x, n);
                for r in 0..rows {
                    for j in 0..n {
                        let mut s = 0f32;
                        for c in 0..cols {
                            let (a, b) = (w[r * cols + c], x[c * n + j]);
                            s = if fused { a.mul_add(b, s) } else { a * b + s };
                        }
                        assert_eq!(
                            got[r * n + j].to_bits(),
                            s.to_bits(),
                            "{kernel:?} ({r}, {j})"
                        );
                    }
                }
            }
        }
    }
}
