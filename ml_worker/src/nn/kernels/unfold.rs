//! im2col: the patch matrix of a k×k convolution, `(C·k·k) × (Ho·Wo)`, whose row
//! `(ci·k + ky)·k + kx` holds input channel ci shifted by (ky, kx) at every output position, so
//! that the convolution is one matrix product with the `C_out × C·k·k` kernel. Any range of
//! positions can be unfolded into rows of any stride: the whole matrix (stride Ho·Wo) or a slab
//! of a few dozen positions into a small panel that stays in L1 while the product reads it.

/// The shape of a 2-D convolution's input and window (batch 1, square kernel, zero padding).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvGeometry {
    /// Input channels.
    pub channels: usize,
    /// Input height.
    pub h: usize,
    /// Input width.
    pub w: usize,
    /// Kernel size.
    pub k: usize,
    /// Stride.
    pub stride: usize,
    /// Zero padding on every side.
    pub padding: usize,
}

impl ConvGeometry {
    /// Output height and width.
    pub fn out_hw(&self) -> (usize, usize) {
        let side = |n: usize| (n + 2 * self.padding - self.k) / self.stride + 1;
        (side(self.h), side(self.w))
    }

    /// Output positions (the patch matrix's columns).
    pub fn positions(&self) -> usize {
        let (ho, wo) = self.out_hw();
        ho * wo
    }

    /// Patch length (the patch matrix's rows).
    pub fn patch_len(&self) -> usize {
        self.channels * self.k * self.k
    }

    /// Whether the patch matrix is the input itself (1×1, stride 1, no padding).
    pub fn is_identity(&self) -> bool {
        self.k == 1 && self.stride == 1 && self.padding == 0
    }

    #[cfg(test)]
    /// Writes columns `j0 .. j0 + n` of the patch matrix of `x` (`C × H × W`, row-major) into
    /// `dst`: patch row r at `dst[r·row_stride .. r·row_stride + n]` (the rest of each row is
    /// left as it is). Runs of positions that read one input row are copied as runs.
    pub fn unfold_into(&self, x: &[f32], j0: usize, n: usize, dst: &mut [f32], row_stride: usize) {
        self.unfold_rows_into(x, 0..self.patch_len(), j0, n, dst, row_stride);
    }

    /// [`Self::unfold_into`] for the patch rows in `rows` only, row r at `dst[(r −
    /// rows.start)·row_stride ..]`.
    pub fn unfold_rows_into(
        &self,
        x: &[f32],
        rows: std::ops::Range<usize>,
        j0: usize,
        n: usize,
        dst: &mut [f32],
        row_stride: usize,
    ) {
        let (k, s, p, h, w) = (self.k, self.stride, self.padding, self.h, self.w);
        let (_, wo) = self.out_hw();
        assert_eq!(x.len(), self.channels * h * w, "unfold: input size");
        assert!(j0 + n <= self.positions(), "unfold: positions");
        assert!(rows.end <= self.patch_len(), "unfold: rows");
        assert!(
            n == 0 || rows.is_empty() || dst.len() >= (rows.len() - 1) * row_stride + n,
            "unfold: output size"
        );
        for (at, r) in rows.enumerate() {
            let (ci, ky, kx) = (r / (k * k), (r / k) % k, r % k);
            let plane = &x[ci * h * w..(ci + 1) * h * w];
            let row = &mut dst[at * row_stride..at * row_stride + n];
            // Output columns whose input column ox·s + kx − p lies inside the input row: ox in
            // [lo, hi).
            let lo = p.saturating_sub(kx).div_ceil(s).min(wo);
            let hi = if w + p > kx {
                (w + p - kx).div_ceil(s).min(wo)
            } else {
                0
            }
            .max(lo);
            let mut q = 0;
            while q < n {
                // One output row's part of the slab: ox in [ox0, ox0 + seg).
                let (oy, ox0) = ((j0 + q) / wo, (j0 + q) % wo);
                let seg = (wo - ox0).min(n - q);
                let out = &mut row[q..q + seg];
                let iy = (oy * s + ky) as isize - p as isize;
                if iy < 0 || iy >= h as isize {
                    out.fill(0.0);
                } else {
                    let src = &plane[iy as usize * w..(iy as usize + 1) * w];
                    let a = lo.clamp(ox0, ox0 + seg);
                    let b = hi.clamp(a, ox0 + seg);
                    out[..a - ox0].fill(0.0);
                    out[b - ox0..].fill(0.0);
                    if b > a {
                        let first = a * s + kx - p;
                        let inside = &mut out[a - ox0..b - ox0];
                        if s == 1 {
                            inside.copy_from_slice(&src[first..first + (b - a)]);
                        } else {
                            for (d, v) in inside.iter_mut().zip(src[first..].iter().step_by(s)) {
                                *d = *v;
                            }
                        }
                    }
                }
                q += seg;
            }
        }
    }

    /// The whole patch matrix, `patch_len × positions`, row-major.
    pub fn unfold(&self, x: &[f32]) -> Vec<f32> {
        // Each row is consecutive in the shifted split: one copy per row, however short the
        // output rows are (ResNet18's last stage has 4).
        let cols = self.positions();
        let split = self.shifted_split(x);
        let mut out = Vec::with_capacity(self.patch_len() * cols);
        for off in &split.offsets {
            out.extend_from_slice(&split.data[*off..*off + cols]);
        }
        out
    }
}

/// The input laid out so that every row of the patch matrix is, over any 16 positions of one
/// output row, 16 consecutive values: zero padding added, and each padded row split into its
/// `stride` column phases (columns `φ, φ + s, φ + 2s, …`). Patch element (ci, ky, kx) at output
/// (oy, ox) is then `data[offsets[(ci·k + ky)·k + kx] + base(oy, ox)]` with base linear in ox,
/// so a product can read its operand straight from this copy (about the input's size) instead of
/// an unfolded one (k² times it).
#[derive(Debug, Clone)]
pub struct PhaseSplit {
    /// The rearranged, padded input.
    pub data: Vec<f32>,
    /// Per patch row, where its (0, 0) output reads.
    pub offsets: Vec<usize>,
    /// `base(oy, ox) = oy·row_step + ox`.
    pub row_step: usize,
    /// Output width.
    pub wo: usize,
}

impl PhaseSplit {
    /// Where output position `j` (row-major over Ho × Wo) reads, relative to a row's offset.
    pub fn base(&self, j: usize) -> usize {
        (j / self.wo) * self.row_step + j % self.wo
    }
}

impl ConvGeometry {
    /// `x` (`C × H × W`, row-major) as a [`PhaseSplit`].
    pub fn phase_split(&self, x: &[f32]) -> PhaseSplit {
        let ConvGeometry {
            channels: c,
            h,
            w,
            k,
            stride: s,
            padding: p,
        } = *self;
        assert_eq!(x.len(), c * h * w, "phase split: input size");
        let (hp, wp) = (h + 2 * p, w + 2 * p);
        let wq = wp.div_ceil(s);
        let mut data = vec![0f32; c * hp * s * wq];
        for ci in 0..c {
            for iy in 0..h {
                let src = &x[(ci * h + iy) * w..(ci * h + iy + 1) * w];
                let row = (ci * hp + iy + p) * s;
                if s == 1 {
                    let at = row * wq + p;
                    data[at..at + w].copy_from_slice(src);
                    continue;
                }
                // Input column ix is padded column ix + p: phase (ix + p) % s, index (ix + p) / s.
                for phase in 0..s {
                    let first = (phase + s - p % s) % s;
                    let dst = &mut data[(row + phase) * wq..(row + phase + 1) * wq];
                    let at = (first + p) / s;
                    for (d, v) in dst[at..]
                        .iter_mut()
                        .zip(src[first.min(w)..].iter().step_by(s))
                    {
                        *d = *v;
                    }
                }
            }
        }
        let mut offsets = Vec::with_capacity(self.patch_len());
        for ci in 0..c {
            for ky in 0..k {
                for kx in 0..k {
                    offsets.push(((ci * hp + ky) * s + kx % s) * wq + kx / s);
                }
            }
        }
        PhaseSplit {
            data,
            offsets,
            row_step: s * s * wq,
            wo: self.out_hw().1,
        }
    }

    /// `x` as a [`PhaseSplit`] whose patch rows are consecutive across output rows too
    /// (`base(j) = j`): one copy of the padded input per kernel column `kx` and row phase,
    /// holding for each padded row `iy` the Wo values `padded[iy][ox·s + kx]`. Patch row
    /// (ci, ky, kx) over positions `j …` is then `data[offsets[·] + j …]`, so 16 positions
    /// are one plain load whatever the output width (rows of 8 take no masked halves). About
    /// k / s times the input; 16 values of slack at the end let the last register read whole.
    pub fn shifted_split(&self, x: &[f32]) -> PhaseSplit {
        let ConvGeometry {
            channels: c,
            h,
            w,
            k,
            stride: s,
            padding: p,
        } = *self;
        assert_eq!(x.len(), c * h * w, "shifted split: input size");
        let (_, wo) = self.out_hw();
        // Padded rows per phase: row iy + p of the padded input is phase (iy + p) % s, index
        // (iy + p) / s.
        let rows = (h + 2 * p).div_ceil(s);
        let plane = rows * wo;
        let mut data = vec![0f32; c * k * s * plane + 16];
        for ci in 0..c {
            for kx in 0..k {
                // Output column ox reads input column ox·s + kx − p: those inside the image.
                let lo = p.saturating_sub(kx).div_ceil(s);
                let hi = (w + p).saturating_sub(kx).div_ceil(s).min(wo);
                if lo >= hi {
                    continue;
                }
                for iy in 0..h {
                    let (phase, index) = ((iy + p) % s, (iy + p) / s);
                    let src = &x[(ci * h + iy) * w..(ci * h + iy + 1) * w];
                    let at = ((ci * k + kx) * s + phase) * plane + index * wo;
                    let dst = &mut data[at + lo..at + hi];
                    let first = lo * s + kx - p;
                    if s == 1 {
                        dst.copy_from_slice(&src[first..first + (hi - lo)]);
                    } else {
                        for (d, v) in dst.iter_mut().zip(src[first..].iter().step_by(s)) {
                            *d = *v;
                        }
                    }
                }
            }
        }
        let mut offsets = Vec::with_capacity(self.patch_len());
        for ci in 0..c {
            for ky in 0..k {
                for kx in 0..k {
                    offsets.push(((ci * k + kx) * s + ky % s) * plane + (ky / s) * wo);
                }
            }
        }
        PhaseSplit {
            data,
            offsets,
            row_step: wo,
            wo,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The patch matrix element by element from its definition.
    fn patch(g: &ConvGeometry, x: &[f32], r: usize, j: usize) -> f32 {
        let (_, wo) = g.out_hw();
        let (ci, ky, kx) = (r / (g.k * g.k), (r / g.k) % g.k, r % g.k);
        let (oy, ox) = (j / wo, j % wo);
        let iy = (oy * g.stride + ky) as isize - g.padding as isize;
        let ix = (ox * g.stride + kx) as isize - g.padding as isize;
        if iy < 0 || ix < 0 || iy >= g.h as isize || ix >= g.w as isize {
            0.0
        } else {
            x[(ci * g.h + iy as usize) * g.w + ix as usize]
        }
    }

    #[test]
    fn every_slab_and_the_phase_split_of_every_geometry_match_the_definition() {
        for (channels, h, w, k, stride, padding) in [
            (3, 19, 24, 7, 2, 3),
            (4, 9, 7, 3, 1, 1),
            (4, 9, 8, 3, 2, 1),
            (4, 6, 5, 1, 2, 0),
            (2, 5, 5, 3, 1, 0),
            (2, 4, 11, 3, 3, 2),
            (1, 3, 4, 3, 1, 1),
        ] {
            let g = ConvGeometry {
                channels,
                h,
                w,
                k,
                stride,
                padding,
            };
            let x: Vec<f32> = (0..channels * h * w).map(|i| i as f32 + 1.0).collect();
            let (rows, cols) = (g.patch_len(), g.positions());
            let whole = g.unfold(&x);
            for r in 0..rows {
                for j in 0..cols {
                    assert_eq!(whole[r * cols + j], patch(&g, &x, r, j), "{g:?} ({r}, {j})");
                }
            }
            // The phase split and the shifted split read the same values, the shifted one at
            // consecutive places across output rows too.
            for split in [g.phase_split(&x), g.shifted_split(&x)] {
                for r in 0..rows {
                    for j in 0..cols {
                        let v = split.data[split.offsets[r] + split.base(j)];
                        assert_eq!(v, patch(&g, &x, r, j), "{g:?} split ({r}, {j})");
                    }
                }
            }
            let shifted = g.shifted_split(&x);
            assert!((0..cols).all(|j| shifted.base(j) == j), "{g:?}");
            let reach = shifted.offsets.iter().max().unwrap() + cols.next_multiple_of(16);
            assert!(
                reach <= shifted.data.len(),
                "{g:?}: whole registers read inside"
            );
            // Slabs of 5 positions into rows of stride 8: the same values, padding untouched.
            for j0 in (0..cols).step_by(5) {
                let n = (cols - j0).min(5);
                let mut panel = vec![f32::NAN; rows * 8];
                g.unfold_into(&x, j0, n, &mut panel, 8);
                for r in 0..rows {
                    for q in 0..8 {
                        let v = panel[r * 8 + q];
                        if q < n {
                            assert_eq!(v, patch(&g, &x, r, j0 + q), "{g:?} slab {j0} ({r}, {q})");
                        } else {
                            assert!(v.is_nan(), "{g:?}: wrote past the slab");
                        }
                    }
                }
            }
        }
    }
}
