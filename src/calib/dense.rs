//! The reduced system's dense linear algebra: its Cholesky factor, the factor's inverse and
//! the covariance `S⁻¹ = L⁻ᵀ L⁻¹`.
//!
//! These run on one thread between the parallel eliminations, a few times per joint stage, on
//! matrices of a few hundred rows (seven to ten parameters per wire). nalgebra's routines
//! take column after column without exploiting that the right-hand side of `L X = I` is
//! triangular, and form `L⁻ᵀ L⁻¹` as a full product: 1.8 n³ multiply-adds where 2 n³/3
//! suffice. Here every inner loop is an update of a contiguous column (column-major
//! storage), which vectorises, with fused multiply-adds where the processor has them.

use nalgebra::{DMatrix, DVector};

/// The lower Cholesky factor `L` of the symmetric matrix `s` (`S = L Lᵀ`; only the lower
/// triangle of `s` is read), or `None` where `s` is not positive definite.
pub fn cholesky(s: &DMatrix<f64>) -> Option<DMatrix<f64>> {
    let mut l = s.clone();
    factor_in_place(&mut l).then_some(l)
}

/// [`cholesky`] into `l`, which holds `s` on entry and its factor on a `true` return (on
/// `false`, garbage): a caller that factors again and again keeps one buffer instead of
/// faulting a fresh one in each time.
///
/// Left-looking, [`PANEL`] columns at a time: the finished columns are taken out of a
/// panel sixteen rows at a time, the panel's entries held in registers while the finished
/// columns stream past (the right-looking order read and wrote the whole trailing matrix
/// for every column). Every entry still receives its updates one multiply-add at a time,
/// from the columns in the order they were finished, so the factor is the same to the bit.
pub fn factor_in_place(l: &mut DMatrix<f64>) -> bool {
    // Fused multiply-adds where `axpy` uses them, so that every factor is the same.
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            if std::is_x86_feature_detected!("avx512f") {
                // SAFETY: the processor supports the features `factor_avx512` is compiled for.
                return unsafe { factor_avx512(l) };
            }
            // SAFETY: the processor supports the features `factor_fma` is compiled for.
            return unsafe { factor_fma(l) };
        }
    }
    factor_with(l, |f, x, y| y + f * x)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
fn factor_avx512(l: &mut DMatrix<f64>) -> bool {
    factor_with(l, |f, x, y| f.mul_add(x, y))
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn factor_fma(l: &mut DMatrix<f64>) -> bool {
    factor_with(l, |f, x, y| f.mul_add(x, y))
}

/// Columns factored together by [`factor_in_place`].
const PANEL: usize = 8;

#[inline(always)]
fn factor_with(l: &mut DMatrix<f64>, madd: impl Fn(f64, f64, f64) -> f64 + Copy) -> bool {
    let n = l.nrows();
    let a = l.as_mut_slice();
    for start in (0..n).step_by(PANEL) {
        let end = (start + PANEL).min(n);
        let (done, panel) = a.split_at_mut(start * n);
        // Below the panel's own rows, sixteen rows at a time: the panel's entries in
        // registers, every finished column taken out in order.
        let mut first = end;
        while first < n {
            let rows = n - first;
            if rows >= 16 {
                take_out_rows::<16>(panel, done, n, start, end, first, madd);
                first += 16;
            } else if rows >= 8 {
                take_out_rows::<8>(panel, done, n, start, end, first, madd);
                first += 8;
            } else {
                take_out_rows::<1>(panel, done, n, start, end, first, madd);
                first += 1;
            }
        }
        // The panel's own rows (its lower triangle), finished column by finished column.
        for col in done.chunks_exact(n) {
            for t in start..end {
                let f = -col[t];
                let offset = (t - start) * n;
                for (y, &x) in panel[offset + t..offset + end].iter_mut().zip(&col[t..end]) {
                    *y = madd(f, x, *y);
                }
            }
        }
        // Within the panel: finish a column, then take it out of the panel's later ones.
        for t in start..end {
            let column = &mut panel[(t - start) * n..(t - start + 1) * n];
            let d = column[t];
            // Not positive, or not a number: no factor.
            if !d.is_finite() || d <= 0.0 {
                return false;
            }
            let d = d.sqrt();
            let inv = 1.0 / d;
            column[t] = d;
            for v in &mut column[t + 1..] {
                *v *= inv;
            }
            let (finished, later) = panel.split_at_mut((t - start + 1) * n);
            let col = &finished[(t - start) * n..];
            for u in t + 1..end {
                let f = -col[u];
                let offset = (u - t - 1) * n;
                for (y, &x) in later[offset + u..offset + n].iter_mut().zip(&col[u..]) {
                    *y = madd(f, x, *y);
                }
            }
        }
    }
    // The strict upper triangle still holds `s`: clear it so `l` is the factor.
    for c in 1..n {
        for v in &mut a[c * n..c * n + c] {
            *v = 0.0;
        }
    }
    true
}

/// Rows `first..first + R` of the panel's columns `start..end` less every finished
/// column's part, `A[r, t] −= L[t, j] L[r, j]` for `j` in order.
#[inline(always)]
fn take_out_rows<const R: usize>(
    panel: &mut [f64],
    done: &[f64],
    n: usize,
    start: usize,
    end: usize,
    first: usize,
    madd: impl Fn(f64, f64, f64) -> f64,
) {
    let width = end - start;
    let mut acc = [[0.0; R]; PANEL];
    for (t, acc) in acc.iter_mut().enumerate().take(width) {
        acc.copy_from_slice(&panel[t * n + first..t * n + first + R]);
    }
    for col in done.chunks_exact(n) {
        let x: &[f64; R] = col[first..first + R].try_into().expect("R rows");
        for (t, acc) in acc.iter_mut().enumerate().take(width) {
            let f = -col[start + t];
            for (y, &x) in acc.iter_mut().zip(x) {
                *y = madd(f, x, *y);
            }
        }
    }
    for (t, acc) in acc.iter().enumerate().take(width) {
        panel[t * n + first..t * n + first + R].copy_from_slice(acc);
    }
}

/// `x` solving `L Lᵀ x = r` for the factor `l` of [`cholesky`].
pub fn solve(l: &DMatrix<f64>, r: &DVector<f64>) -> DVector<f64> {
    let mut x = r.clone();
    solve_in_place(l, x.as_mut_slice());
    x
}

/// Every column of `x` replaced by the solution of `L Lᵀ y = x_c`.
pub fn solve_columns(l: &DMatrix<f64>, x: &mut DMatrix<f64>) {
    let n = l.nrows();
    for col in x.as_mut_slice().chunks_exact_mut(n.max(1)) {
        solve_in_place(l, col);
    }
}

fn solve_in_place(l: &DMatrix<f64>, x: &mut [f64]) {
    let n = l.nrows();
    let a = l.as_slice();
    // L y = r, by columns.
    for j in 0..n {
        let y = x[j] / a[j * n + j];
        x[j] = y;
        axpy(&mut x[j + 1..], -y, &a[j * n + j + 1..(j + 1) * n]);
    }
    // Lᵀ x = y, by dot products down the columns.
    for j in (0..n).rev() {
        let d = dot(&a[j * n + j + 1..(j + 1) * n], &x[j + 1..]);
        x[j] = (x[j] - d) / a[j * n + j];
    }
}

/// `L⁻¹` of a lower-triangular `l` with a non-zero diagonal (lower-triangular itself).
pub fn lower_inverse(l: &DMatrix<f64>) -> DMatrix<f64> {
    let n = l.nrows();
    let a = l.as_slice();
    let mut inv = DMatrix::zeros(n, n);
    let x = inv.as_mut_slice();
    // Column c of L⁻¹ solves L x = e_c, and is zero above row c.
    for c in 0..n {
        let col = &mut x[c * n..(c + 1) * n];
        col[c] = 1.0;
        for j in c..n {
            let y = col[j] / a[j * n + j];
            col[j] = y;
            axpy(&mut col[j + 1..], -y, &a[j * n + j + 1..(j + 1) * n]);
        }
    }
    inv
}

/// `S⁻¹ = L⁻ᵀ L⁻¹` from `L⁻¹` (lower-triangular), symmetric.
pub fn inverse_from_inverse_factor(l_inv: &DMatrix<f64>) -> DMatrix<f64> {
    let n = l_inv.nrows();
    let a = l_inv.as_slice();
    let mut out = DMatrix::zeros(n, n);
    // (S⁻¹)_rc = Σ_{k ≥ max(r, c)} L⁻¹_kr L⁻¹_kc: a dot product of the columns' tails.
    for c in 0..n {
        for r in c..n {
            let v = dot(&a[r * n + r..(r + 1) * n], &a[c * n + r..(c + 1) * n]);
            out[(r, c)] = v;
            out[(c, r)] = v;
        }
    }
    out
}

/// `y += f · x` over the shorter of the two.
fn axpy(y: &mut [f64], f: f64, x: &[f64]) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            // SAFETY: the processor supports the features `axpy_fma` is compiled for.
            return unsafe { axpy_fma(y, f, x) };
        }
    }
    for (y, x) in y.iter_mut().zip(x) {
        *y += f * x;
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn axpy_fma(y: &mut [f64], f: f64, x: &[f64]) {
    for (y, x) in y.iter_mut().zip(x) {
        *y = f.mul_add(*x, *y);
    }
}

/// `Σ a_i b_i` in four interleaved partial sums (so it vectorises; the order is fixed, so
/// the result is the same on every run).
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let len = a.len().min(b.len());
    let (a, b) = (&a[..len], &b[..len]);
    let mut acc = [0.0; 4];
    let mut chunks_a = a.chunks_exact(4);
    let mut chunks_b = b.chunks_exact(4);
    for (ca, cb) in (&mut chunks_a).zip(&mut chunks_b) {
        for l in 0..4 {
            acc[l] += ca[l] * cb[l];
        }
    }
    let tail: f64 = chunks_a
        .remainder()
        .iter()
        .zip(chunks_b.remainder())
        .map(|(x, y)| x * y)
        .sum();
    (acc[0] + acc[1]) + (acc[2] + acc[3]) + tail
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    /// A random symmetric positive definite matrix of order `n`, badly scaled (as reduced
    /// systems are: anchors, offsets and radii in one matrix).
    fn spd(n: usize, seed: u64) -> DMatrix<f64> {
        let mut rng = Rng::new(seed);
        let a = DMatrix::from_fn(n, n + 3, |_, _| rng.normal());
        let scale = DVector::from_fn(n, |k, _| 10f64.powi((k % 5) as i32 - 2));
        let m = &a * a.transpose();
        DMatrix::from_fn(n, n, |r, c| m[(r, c)] * scale[r] * scale[c])
    }

    /// The right-looking factorisation the panels replaced: each column finished, then
    /// taken out of every column to its right, one `axpy` each.
    fn right_looking(s: &DMatrix<f64>) -> Option<DMatrix<f64>> {
        let n = s.nrows();
        let mut l = s.clone();
        let a = l.as_mut_slice();
        for j in 0..n {
            let d = a[j * n + j];
            if !d.is_finite() || d <= 0.0 {
                return None;
            }
            let d = d.sqrt();
            let inv = 1.0 / d;
            a[j * n + j] = d;
            for v in &mut a[j * n + j + 1..(j + 1) * n] {
                *v *= inv;
            }
            let (done, rest) = a.split_at_mut((j + 1) * n);
            let col = &done[j * n..];
            for k in j + 1..n {
                let f = col[k];
                axpy(&mut rest[(k - j - 1) * n + k..(k - j) * n], -f, &col[k..n]);
            }
        }
        for c in 1..n {
            for v in &mut a[c * n..c * n + c] {
                *v = 0.0;
            }
        }
        Some(l)
    }

    #[test]
    fn the_panel_factor_is_the_right_looking_one_to_the_bit() {
        // Every shape of panel and of the rows below it: whole and partial panels, blocks
        // of sixteen, eight and single rows.
        for n in (1..=41).chain([63, 64, 65, 224, 230]) {
            let s = spd(n, 100 + n as u64);
            let panel = cholesky(&s).expect("positive definite");
            let reference = right_looking(&s).expect("positive definite");
            let same = panel
                .iter()
                .zip(reference.iter())
                .all(|(a, b)| a.to_bits() == b.to_bits());
            assert!(same, "n = {n}: the factors differ");
        }
        // Not positive definite: refused, as before.
        let mut s = spd(20, 7);
        s[(13, 13)] = -1.0;
        assert!(cholesky(&s).is_none() && right_looking(&s).is_none());
    }

    #[test]
    fn the_factor_inverse_and_covariance_match_nalgebra() {
        for (n, seed) in [(1, 1), (2, 2), (7, 3), (33, 4), (224, 5)] {
            let s = spd(n, seed);
            let l = cholesky(&s).expect("positive definite");
            let reference = s.clone().cholesky().unwrap().l();
            let rel = |a: &DMatrix<f64>, b: &DMatrix<f64>| (a - b).amax() / b.amax();
            assert!(rel(&l, &reference) < 1e-12, "factor, n = {n}");
            let l_inv = lower_inverse(&l);
            assert!(
                (&l * &l_inv - DMatrix::<f64>::identity(n, n)).amax() < 1e-9,
                "L L⁻¹ = I, n = {n}"
            );
            for c in 1..n {
                for r in 0..c {
                    assert_eq!(l_inv[(r, c)], 0.0, "L⁻¹ lower-triangular, n = {n}");
                }
            }
            let cov = inverse_from_inverse_factor(&l_inv);
            let reference = s.clone().try_inverse().unwrap();
            assert!(rel(&cov, &reference) < 1e-8, "S⁻¹, n = {n}");
            assert_eq!(cov, cov.transpose(), "S⁻¹ symmetric, n = {n}");
            let r = DVector::from_fn(n, |k, _| (k as f64 + 1.0).sin());
            let x = solve(&l, &r);
            let reference = s.clone().cholesky().unwrap().solve(&r);
            assert!(
                (&x - &reference).amax() < 1e-8 * reference.amax(),
                "solve, n = {n}"
            );
            let mut many = DMatrix::from_fn(n, 3, |k, c| (k as f64 + c as f64).cos());
            let reference = s.clone().cholesky().unwrap().solve(&many);
            solve_columns(&l, &mut many);
            assert!(
                (&many - &reference).amax() < 1e-8 * reference.amax(),
                "columns, n = {n}"
            );
        }
    }

    #[test]
    fn a_matrix_that_is_not_positive_definite_has_no_factor() {
        let mut s = spd(6, 7);
        s[(3, 3)] = -1.0;
        assert!(cholesky(&s).is_none());
        let mut s = spd(6, 8);
        s[(2, 2)] = f64::NAN;
        assert!(cholesky(&s).is_none());
        // Singular: a repeated row and column.
        let a = DMatrix::from_fn(5, 5, |r, c| ((r % 2) * (c % 2)) as f64);
        assert!(cholesky(&a).is_none());
    }
}
