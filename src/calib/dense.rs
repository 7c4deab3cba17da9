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
    let n = s.nrows();
    let mut l = s.clone();
    let a = l.as_mut_slice();
    // Right-looking: column j is finished, then taken out of the columns to its right.
    for j in 0..n {
        let d = a[j * n + j];
        // Not positive, or not a number: no factor.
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
            // A[k.., k] −= L[k, j] · L[k.., j]
            let f = col[k];
            axpy(&mut rest[(k - j - 1) * n + k..(k - j) * n], -f, &col[k..n]);
        }
    }
    // The strict upper triangle still holds `s`: clear it so `l` is the factor.
    for c in 1..n {
        for v in &mut a[c * n..c * n + c] {
            *v = 0.0;
        }
    }
    Some(l)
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
