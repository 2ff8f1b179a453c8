//! Matrix products over strided views of plain slices, on the `gemm` crate's kernels (the ones
//! candle's own `matmul` calls): the library kernel set's products here, and the trainer's fused
//! operations, which need what `matmul` does not offer (transposed views without a copy,
//! accumulation into the destination).

/// A strided matrix view's strides: `(row stride, column stride)`.
pub type Strides = (usize, usize);

/// `dst (m × n) = [dst +] lhs (m × k) · rhs (k × n)`, each operand a view with its own strides
/// starting at its slice's first element; on rayon's pool with `threads` > 1. Panics if a view
/// reaches outside its slice.
#[allow(clippy::too_many_arguments)]
pub fn product(
    dst: &mut [f32],
    ds: Strides,
    accumulate: bool,
    lhs: &[f32],
    ls: Strides,
    rhs: &[f32],
    rs: Strides,
    (m, n, k): (usize, usize, usize),
    threads: usize,
) {
    if m == 0 || n == 0 {
        return;
    }
    assert!(
        reach(ds, m, n) < dst.len(),
        "product: dst view out of range"
    );
    if k == 0 {
        if !accumulate {
            for i in 0..m {
                for j in 0..n {
                    dst[i * ds.0 + j * ds.1] = 0.0;
                }
            }
        }
        return;
    }
    // SAFETY: `dst` is a unique borrow of initialised floats and the view lies inside it.
    unsafe {
        product_raw(
            dst.as_mut_ptr(),
            ds,
            accumulate,
            lhs,
            ls,
            rhs,
            rs,
            (m, n, k),
            threads,
        )
    }
}

/// `lhs (m × k) · rhs (k × n)` as a new row-major `m × n` vector, written by the product
/// without being zero-filled first (for large outputs the fill is a pass over memory of its
/// own).
pub fn new_product(
    lhs: &[f32],
    ls: Strides,
    rhs: &[f32],
    rs: Strides,
    (m, n, k): (usize, usize, usize),
    threads: usize,
) -> Vec<f32> {
    if m == 0 || n == 0 || k == 0 {
        return vec![0.0; m * n];
    }
    let mut out: Vec<f32> = Vec::with_capacity(m * n);
    // SAFETY: the view `(n, 1)` over `m · n` floats is the whole capacity; a product that does
    // not accumulate writes every element of its destination view and reads none, so every
    // element is initialised when the length is set.
    unsafe {
        product_raw(
            out.as_mut_ptr(),
            (n, 1),
            false,
            lhs,
            ls,
            rhs,
            rs,
            (m, n, k),
            threads,
        );
        out.set_len(m * n);
    }
    out
}

/// The farthest element of an `rows × cols` view with strides `(r, c)`.
fn reach((r, c): Strides, rows: usize, cols: usize) -> usize {
    (rows - 1) * r + (cols - 1) * c
}

/// The product into the view at `dst`, `m, n, k ≥ 1`.
///
/// # Safety
/// The destination view (`m × n`, strides `ds`) must lie inside one allocation that nothing
/// else accesses during the call, and its elements must be initialised when `accumulate`.
#[allow(clippy::too_many_arguments)]
unsafe fn product_raw(
    dst: *mut f32,
    ds: Strides,
    accumulate: bool,
    lhs: &[f32],
    ls: Strides,
    rhs: &[f32],
    rs: Strides,
    (m, n, k): (usize, usize, usize),
    threads: usize,
) {
    assert!(
        reach(ls, m, k) < lhs.len(),
        "product: lhs view out of range"
    );
    assert!(
        reach(rs, k, n) < rhs.len(),
        "product: rhs view out of range"
    );
    // SAFETY: every operand element the product reads lies inside its slice (asserted above
    // for the farthest element of each view, all strides being non-negative); the destination
    // is the caller's to guarantee, and as a unique allocation it aliases neither operand.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst,
            ds.1 as isize,
            ds.0 as isize,
            accumulate,
            lhs.as_ptr(),
            ls.1 as isize,
            ls.0 as isize,
            rhs.as_ptr(),
            rs.1 as isize,
            rs.0 as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            if threads > 1 {
                gemm::Parallelism::Rayon(threads)
            } else {
                gemm::Parallelism::None
            },
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The product by the definition, for views given by strides.
    #[allow(clippy::too_many_arguments)]
    fn naive(
        dst: &mut [f32],
        ds: Strides,
        accumulate: bool,
        lhs: &[f32],
        ls: Strides,
        rhs: &[f32],
        rs: Strides,
        (m, n, k): (usize, usize, usize),
    ) {
        for i in 0..m {
            for j in 0..n {
                let s: f32 = (0..k)
                    .map(|c| lhs[i * ls.0 + c * ls.1] * rhs[c * rs.0 + j * rs.1])
                    .sum();
                let d = &mut dst[i * ds.0 + j * ds.1];
                *d = if accumulate { *d + s } else { s };
            }
        }
    }

    #[test]
    fn transposed_and_offset_views_with_and_without_accumulation() {
        let data: Vec<f32> = (0..400).map(|i| ((i * 37) % 23) as f32 - 11.0).collect();
        let (m, n, k) = (5, 7, 6);
        for (ls, rs, ds) in [
            ((k, 1), (n, 1), (n, 1)),
            ((1, m), (1, k), (1, m)),
            ((2 * k, 2), (n + 3, 1), (3 * n, 2)),
        ] {
            for accumulate in [false, true] {
                let mut got = data[..200].to_vec();
                let mut want = got.clone();
                let (lhs, rhs) = (&data[3..], &data[150..]);
                product(&mut got, ds, accumulate, lhs, ls, rhs, rs, (m, n, k), 1);
                naive(&mut want, ds, accumulate, lhs, ls, rhs, rs, (m, n, k));
                for (a, b) in got.iter().zip(&want) {
                    assert!((a - b).abs() <= 1e-4 * (1.0 + b.abs()), "{a} vs {b}");
                }
            }
        }
    }

    #[test]
    fn a_new_product_is_the_product_into_zeros() {
        let data: Vec<f32> = (0..400).map(|i| ((i * 37) % 23) as f32 - 11.0).collect();
        for (m, n, k) in [(5, 7, 6), (1, 1, 1), (3, 4, 0), (0, 4, 2)] {
            for (ls, rs) in [((k, 1), (n, 1)), ((1, m), (1, k))] {
                let got = new_product(&data[3..], ls, &data[150..], rs, (m, n, k), 2);
                let mut want = vec![0f32; m * n];
                naive(
                    &mut want,
                    (n, 1),
                    false,
                    &data[3..],
                    ls,
                    &data[150..],
                    rs,
                    (m, n, k),
                );
                assert_eq!(got.len(), m * n);
                for (a, b) in got.iter().zip(&want) {
                    assert!((a - b).abs() <= 1e-4 * (1.0 + b.abs()), "{a} vs {b}");
                }
            }
        }
    }

    #[test]
    #[should_panic(expected = "out of range")]
    fn a_view_past_its_slice_is_refused() {
        let mut dst = vec![0f32; 4];
        product(
            &mut dst,
            (2, 1),
            false,
            &[1.0; 3],
            (2, 1),
            &[1.0; 4],
            (2, 1),
            (2, 2, 2),
            1,
        );
    }
}
