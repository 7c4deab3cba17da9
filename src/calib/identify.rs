//! Identifiability: which combinations of free parameters the poses and priors determine.
//!
//! The whitened parameter Jacobian (poses eliminated) is scaled to unit column norm, so that
//! metres and radians compare; its singular values and condition number say how well the
//! parameters are determined, and the singular vectors of the smallest ones name the weak
//! combinations in domain terms.

use nalgebra::DMatrix;
use serde::Serialize;

use super::problem::{Estimate, Problem, mean_cable_direction};

/// Relative singular value below which a combination is called weak.
pub const WEAK: f64 = 1e-3;
/// Relative singular value below which a combination is not determined at all.
pub const UNOBSERVABLE: f64 = 1e-6;

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Identifiability {
    /// Scaled singular values, largest first: all of them, or for large problems (see
    /// `spectrum_complete`) the largest and the smallest few.
    pub singular_values: Vec<f64>,
    pub spectrum_complete: bool,
    pub condition_number: f64,
    pub weak: Vec<WeakCombination>,
}

impl Identifiability {
    pub fn unobservable(&self) -> impl Iterator<Item = &WeakCombination> {
        self.weak.iter().filter(|w| w.unobservable)
    }
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct WeakCombination {
    /// Singular value relative to the largest.
    pub relative: f64,
    pub unobservable: bool,
    /// The parameters that take part, with their share of the combination.
    pub parameters: Vec<(String, f64)>,
    pub message: String,
}

/// Analyse the undamped reduced information matrix `s` (poses eliminated, priors included).
pub fn analyse(problem: &Problem, est: &Estimate, s: &DMatrix<f64>) -> Identifiability {
    analyse_with(problem, est, s, None)
}

/// [`analyse`] with `S⁻¹` at hand (the parameters' covariance, `S` positive definite): for a
/// large problem the smallest singular values then come from products with it rather than
/// from a Cholesky factorisation and triangular solves.
pub(crate) fn analyse_with(
    problem: &Problem,
    est: &Estimate,
    s: &DMatrix<f64>,
    inverse: Option<&DMatrix<f64>>,
) -> Identifiability {
    let p = s.nrows();
    let scale: Vec<f64> = (0..p)
        .map(|k| {
            let d = s[(k, k)];
            if d > 0.0 { 1.0 / d.sqrt() } else { 0.0 }
        })
        .collect();
    let scaled = DMatrix::from_fn(p, p, |r, c| s[(r, c)] * scale[r] * scale[c]);
    // (D S D)⁻¹ = D⁻¹ S⁻¹ D⁻¹, with every diagonal entry of S positive.
    let scaled_inverse = inverse
        .filter(|inv| inv.nrows() == p && scale.iter().all(|&k| k > 0.0))
        .map(|inv| DMatrix::from_fn(p, p, |r, c| inv[(r, c)] / (scale[r] * scale[c])));
    let (values, spectrum_complete) = spectrum(&scaled, scaled_inverse.as_ref());
    let max = values.first().copied().unwrap_or(0.0);
    let min = values.last().copied().unwrap_or(0.0);
    let condition_number = if min > 0.0 { max / min } else { f64::INFINITY };
    if max > 0.0 && min / max >= WEAK {
        return Identifiability {
            singular_values: values,
            spectrum_complete,
            condition_number,
            weak: Vec::new(),
        };
    }
    let (order, eigenvalues, eigenvectors) = weakest_directions(&scaled, &values, WEAK * WEAK);
    let sv: Vec<f64> = order
        .iter()
        .map(|&k| eigenvalues[k].max(0.0).sqrt())
        .collect();
    let names: Vec<String> = (0..p).map(|k| problem.layout.name(&est.robot, k)).collect();
    let entries = problem.layout.entries();
    let mut weak = Vec::new();
    for (rank, &k) in order.iter().enumerate() {
        let relative = if max > 0.0 { sv[rank] / max } else { 0.0 };
        // A parameter with no information at all (zero column) is unobservable too.
        if relative >= WEAK {
            continue;
        }
        let v = eigenvectors.column(k);
        let biggest = v.iter().fold(0.0f64, |m, x| m.max(x.abs()));
        let mut parts: Vec<(usize, f64)> = (0..p)
            .filter(|&i| v[i].abs() >= 0.2 * biggest)
            .map(|i| (i, v[i]))
            .collect();
        parts.sort_by(|a, b| b.1.abs().total_cmp(&a.1.abs()));
        let groups = describe(
            problem,
            est,
            &entries,
            &parts,
            &v.iter().copied().collect::<Vec<_>>(),
        );
        let unobservable = relative < UNOBSERVABLE;
        let list = join_groups(&groups);
        let message = if groups.len() == 1 {
            if unobservable {
                format!("{list} cannot be determined with these poses and priors")
            } else {
                format!(
                    "{list} is barely determined by these poses (relative singular value {relative:.1e})"
                )
            }
        } else if unobservable {
            format!("{list} cannot be separated with these poses and priors")
        } else {
            format!(
                "{list} can hardly be separated with these poses (relative singular value {relative:.1e})"
            )
        };
        weak.push(WeakCombination {
            relative,
            unobservable,
            parameters: parts.iter().map(|&(i, w)| (names[i].clone(), w)).collect(),
            message,
        });
    }
    Identifiability {
        singular_values: values,
        spectrum_complete,
        condition_number,
        weak,
    }
}

/// Up to this many parameters the whole spectrum is computed.
const FULL_SPECTRUM: usize = 96;
/// How many of the smallest singular values a large problem reports.
const SMALLEST: usize = 8;

/// Singular values of the scaled whitened Jacobian, largest first, and whether they are all
/// of them. Beyond [`FULL_SPECTRUM`] parameters only the largest (Lanczos) and the
/// [`SMALLEST`] smallest (block inverse iteration on the Cholesky factor) are computed: that
/// is what the condition number and the weak directions need, at a fraction of the cost of
/// a full eigendecomposition.
fn spectrum(scaled: &DMatrix<f64>, scaled_inverse: Option<&DMatrix<f64>>) -> (Vec<f64>, bool) {
    let p = scaled.nrows();
    let full = |m: &DMatrix<f64>| {
        let mut v: Vec<f64> = m
            .clone()
            .symmetric_eigenvalues()
            .iter()
            .map(|l| l.max(0.0).sqrt())
            .collect();
        v.sort_by(|a, b| b.total_cmp(a));
        (v, true)
    };
    if p <= FULL_SPECTRUM {
        return full(scaled);
    }
    // Inverse iteration multiplies by the inverse: the one given, or solves with the
    // Cholesky factor (which also proves the matrix positive definite).
    let chol = match scaled_inverse {
        Some(_) => None,
        None => match super::dense::cholesky(scaled) {
            Some(l) => Some(l),
            None => return full(scaled),
        },
    };
    let inverse_step = |q: &mut DMatrix<f64>| {
        if let Some(inv) = scaled_inverse {
            *q = inv * &*q;
        } else if let Some(l) = &chol {
            super::dense::solve_columns(l, q);
        }
    };
    let largest = largest_eigenvalue(scaled);
    // Smallest: block inverse iteration, then Rayleigh–Ritz.
    let block = (2 * SMALLEST).min(p);
    let mut diag: Vec<usize> = (0..p).collect();
    diag.sort_by(|&a, &b| scaled[(a, a)].total_cmp(&scaled[(b, b)]));
    let mut q = DMatrix::<f64>::from_fn(p, block, |r, c| {
        if r == diag[c] {
            1.0
        } else {
            1e-3 * ((r * 7 + c * 13) % 17) as f64
        }
    });
    for _ in 0..12 {
        inverse_step(&mut q);
        q = q.qr().q();
    }
    let ritz = (q.transpose() * scaled * &q).symmetric_eigenvalues();
    let mut small: Vec<f64> = ritz.iter().map(|l| l.max(0.0).sqrt()).collect();
    small.sort_by(|a, b| b.total_cmp(a));
    let mut values = vec![largest.sqrt()];
    values.extend(small.into_iter().skip(block - SMALLEST.min(block)));
    (values, false)
}

/// The largest eigenvalue of the symmetric positive semi-definite `m`, by Lanczos with full
/// reorthogonalisation: the largest Ritz value of the Krylov space of a fixed start vector,
/// until its residual is below 1e-10 of it (its error is then about the square of that).
/// Power iteration, which this replaces, had not settled after its 100 products on the
/// information of 32 wires × 1000 poses (the top of the spectrum is clustered: it was 0.8 %
/// low there); Lanczos settles in about 56.
fn largest_eigenvalue(m: &DMatrix<f64>) -> f64 {
    let p = m.nrows();
    if p == 0 {
        return 0.0;
    }
    let steps = p.min(160);
    // Not a multiple of any vector a symmetric geometry singles out.
    let mut v = nalgebra::DVector::from_fn(p, |r, _| 1.0 + 1e-3 * ((r * 7) % 17) as f64);
    v /= v.norm();
    let mut basis: Vec<nalgebra::DVector<f64>> = Vec::with_capacity(steps);
    let (mut alpha, mut beta): (Vec<f64>, Vec<f64>) = (Vec::new(), Vec::new());
    let mut w = nalgebra::DVector::zeros(p);
    let mut theta = 0.0;
    for k in 0..steps {
        m.mul_to(&v, &mut w);
        alpha.push(v.dot(&w));
        basis.push(v);
        // Gram–Schmidt against the whole basis, twice ("twice is enough"): the Ritz values
        // then do not repeat as they would with the three-term recurrence alone.
        for _ in 0..2 {
            for b in &basis {
                let c = b.dot(&w);
                w.axpy(-c, b, 1.0);
            }
        }
        let norm = w.norm();
        let scale = alpha.iter().fold(0.0f64, |a, x| a.max(x.abs()));
        let exhausted = norm <= f64::EPSILON * scale;
        if k % 2 == 1 || exhausted || k + 1 == steps {
            let (top, last) = tridiagonal_top(&alpha, &beta);
            theta = top;
            // ‖m y − θ y‖ for the Ritz vector y: the next off-diagonal times the vector's
            // last component.
            if exhausted || norm * last <= 1e-10 * theta.abs() {
                return theta.max(0.0);
            }
        }
        beta.push(norm);
        v = &w / norm;
    }
    theta.max(0.0)
}

/// The largest eigenvalue of the symmetric tridiagonal matrix with diagonal `alpha` and
/// off-diagonal `beta`, and the magnitude of the last component of its unit eigenvector:
/// bisection on Sturm counts, then inverse iteration just above it (where `θ I − T` is
/// positive definite, so the tridiagonal elimination needs no pivoting). O(n) each.
fn tridiagonal_top(alpha: &[f64], beta: &[f64]) -> (f64, f64) {
    let n = alpha.len();
    let off = |i: usize| if i < beta.len() { beta[i].abs() } else { 0.0 };
    // Gershgorin bounds.
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for (i, &a) in alpha.iter().enumerate() {
        let r = off(i) + if i > 0 { off(i - 1) } else { 0.0 };
        lo = lo.min(a - r);
        hi = hi.max(a + r);
    }
    // Eigenvalues below `x` (the negative pivots of T − x I).
    let below = |x: f64| {
        let mut count = 0;
        let mut d = 1.0;
        for i in 0..n {
            let b2 = if i > 0 {
                beta[i - 1] * beta[i - 1]
            } else {
                0.0
            };
            d = alpha[i] - x - if i > 0 { b2 / d } else { 0.0 };
            if d == 0.0 {
                d = -f64::MIN_POSITIVE;
            }
            count += usize::from(d < 0.0);
        }
        count
    };
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if mid <= lo || mid >= hi {
            break;
        }
        if below(mid) == n {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    let theta = hi;
    // (σ I − T) x = b twice, σ a little above θ, from b = 1: the eigenvector's direction.
    let sigma = theta + 1e-10 * theta.abs().max(f64::MIN_POSITIVE);
    let mut x = vec![1.0; n];
    let (mut diag, mut rhs) = (vec![0.0; n], vec![0.0; n]);
    for _ in 0..2 {
        for i in 0..n {
            let a = sigma - alpha[i];
            if i == 0 {
                diag[0] = a;
                rhs[0] = x[0];
            } else {
                let l = -beta[i - 1] / diag[i - 1];
                diag[i] = a + l * beta[i - 1];
                rhs[i] = x[i] - l * rhs[i - 1];
            }
        }
        x[n - 1] = rhs[n - 1] / diag[n - 1];
        for i in (0..n - 1).rev() {
            x[i] = (rhs[i] + beta[i] * x[i + 1]) / diag[i];
        }
        let norm = x.iter().map(|v| v * v).sum::<f64>().sqrt();
        x.iter_mut().for_each(|v| *v /= norm);
    }
    (theta, x[n - 1].abs())
}

/// The eigenpairs of the scaled information below `threshold` (relative to the largest
/// eigenvalue), smallest last in `order`. When every direction is determined they come from
/// block inverse iteration, which costs a Cholesky factorisation instead of a full
/// eigendecomposition; a (nearly) singular matrix gets the full one.
fn weakest_directions(
    scaled: &DMatrix<f64>,
    values: &[f64],
    threshold: f64,
) -> (Vec<usize>, Vec<f64>, DMatrix<f64>) {
    let p = scaled.nrows();
    let max = values.first().map(|v| v * v).unwrap_or(0.0);
    let weak = values
        .iter()
        .filter(|v| *v * *v < threshold * max)
        .count()
        .max(1);
    // Near a true null space the inverse iteration would amplify rounding; there (the error
    // path, where cost does not matter) the full decomposition gives clean vectors.
    let smallest = values.last().map(|v| v * v).unwrap_or(0.0);
    let chol = if smallest > UNOBSERVABLE * UNOBSERVABLE * max {
        super::dense::cholesky(scaled)
    } else {
        None
    };
    if let Some(chol) = chol {
        // Start from the coordinate axes of the least informed parameters.
        let mut diag: Vec<usize> = (0..p).collect();
        diag.sort_by(|&a, &b| scaled[(a, a)].total_cmp(&scaled[(b, b)]));
        let block = (2 * weak).min(p);
        let mut x = DMatrix::<f64>::from_fn(p, block, |r, c| {
            if r == diag[c] {
                1.0
            } else {
                1e-3 * ((r * 7 + c * 13) % 17) as f64
            }
        });
        for _ in 0..12 {
            super::dense::solve_columns(&chol, &mut x);
            x = x.qr().q();
        }
        let t = x.transpose() * scaled * &x;
        let small = t.symmetric_eigen();
        let vectors = &x * &small.eigenvectors;
        let mut order: Vec<usize> = (0..block).collect();
        order.sort_by(|&a, &b| small.eigenvalues[b].total_cmp(&small.eigenvalues[a]));
        // Only the `weak` smallest are trusted; the rest of the block only sped convergence.
        let keep = order.split_off(block - weak.min(block));
        return (keep, small.eigenvalues.iter().copied().collect(), vectors);
    }
    let eig = scaled.clone().symmetric_eigen();
    let mut order: Vec<usize> = (0..p).collect();
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    (
        order,
        eig.eigenvalues.iter().copied().collect(),
        eig.eigenvectors,
    )
}

/// A cheap proof that every combination is determined, from the 1σ of the parameters:
/// with `Ŝ` the information scaled to unit diagonal, `λ_min(Ŝ) ≥ 1 / trace(Ŝ⁻¹)` and
/// `λ_max(Ŝ) ≤ trace(Ŝ) = P`. `false` means "cannot tell", not "unobservable".
pub fn surely_observable(s: &DMatrix<f64>, sigma: &[Option<f64>]) -> bool {
    let p = s.nrows();
    let mut trace_inverse = 0.0;
    for (k, sk) in sigma.iter().enumerate() {
        match sk {
            Some(v) => trace_inverse += v * v * s[(k, k)],
            None => return false,
        }
    }
    trace_inverse.is_finite() && (p as f64) * trace_inverse < 1.0 / (UNOBSERVABLE * UNOBSERVABLE)
}

/// Name the parameter groups of a combination: "w3 offset", "w3 anchor along its cable".
fn describe(
    problem: &Problem,
    est: &Estimate,
    entries: &[(usize, usize)],
    parts: &[(usize, f64)],
    vector: &[f64],
) -> Vec<String> {
    let mut groups: Vec<String> = Vec::new();
    let mut seen: Vec<(usize, usize)> = Vec::new();
    for &(i, _) in parts {
        let (wire, local) = entries[i];
        let class = match local {
            0..3 => 0,
            3..6 => 1,
            6 | 7 => 2,
            8 => 3,
            _ => 4,
        };
        if seen.contains(&(wire, class)) {
            continue;
        }
        seen.push((wire, class));
        let name = &problem.nominal.wires[wire].name;
        let text = match class {
            0 => {
                // The anchor part of the combination, compared with the cable's direction.
                let mut d = nalgebra::Vector3::zeros();
                for (k, &(w, l)) in entries.iter().enumerate() {
                    if w == wire && l < 3 {
                        d[l] = vector[k];
                    }
                }
                let u = mean_cable_direction(est, wire);
                let along = d.try_normalize(0.0).map(|d| d.dot(&u).abs()).unwrap_or(0.0);
                if along > 0.9 {
                    format!("{name} anchor along its cable")
                } else {
                    format!("{name} anchor")
                }
            }
            1 => format!("{name} attachment"),
            2 => format!("{name} axis tilt"),
            3 => format!("{name} radius"),
            _ => format!("{name} offset"),
        };
        groups.push(text);
    }
    groups
}

fn join_groups(groups: &[String]) -> String {
    const SHOWN: usize = 4;
    let shown: Vec<&str> = groups.iter().take(SHOWN).map(String::as_str).collect();
    let rest = groups.len().saturating_sub(SHOWN);
    match (shown.len(), rest) {
        (0, _) => "a combination".into(),
        (1, _) => shown[0].to_owned(),
        (_, 0) => format!(
            "{} and {}",
            shown[..shown.len() - 1].join(", "),
            shown[shown.len() - 1]
        ),
        _ => format!("{} and {rest} more", shown.join(", ")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `Q diag(λ) Qᵀ` with a random orthogonal `Q`.
    fn with_spectrum(lambda: &[f64], rng: &mut crate::rng::Rng) -> DMatrix<f64> {
        let p = lambda.len();
        let q = DMatrix::from_fn(p, p, |_, _| rng.normal()).qr().q();
        &q * DMatrix::from_diagonal(&nalgebra::DVector::from_column_slice(lambda)) * q.transpose()
    }

    #[test]
    fn the_tridiagonal_top_is_the_dense_decompositions() {
        let mut rng = crate::rng::Rng::new(29);
        for n in [1, 2, 3, 10, 57] {
            let alpha: Vec<f64> = (0..n).map(|_| rng.uniform(0.0, 5.0)).collect();
            let beta: Vec<f64> = (1..n).map(|_| rng.uniform(0.01, 1.0)).collect();
            let t = DMatrix::from_fn(n, n, |r, c| match r.abs_diff(c) {
                0 => alpha[r],
                1 => beta[r.min(c)],
                _ => 0.0,
            });
            let eig = t.symmetric_eigen();
            let top = eig.eigenvalues.imax();
            let (theta, last) = tridiagonal_top(&alpha, &beta);
            assert!(
                (theta - eig.eigenvalues[top]).abs() <= 1e-13 * theta.abs(),
                "n {n}"
            );
            let exact = eig.eigenvectors[(n - 1, top)].abs();
            assert!(
                (last - exact).abs() <= 1e-8,
                "n {n}: {last} against {exact}"
            );
        }
    }

    #[test]
    fn lanczos_finds_the_largest_eigenvalue_of_clustered_repeated_and_singular_spectra() {
        let mut rng = crate::rng::Rng::new(23);
        let spectra: Vec<Vec<f64>> = vec![
            // Clustered at the top, as the information of many wires is.
            (0..224)
                .map(|k| 6.6 - 0.01 * k as f64 - 3.0 * (k >= 20) as u8 as f64)
                .map(|v: f64| v.max(1e-6))
                .collect(),
            // The top one three times over.
            (0..150)
                .map(|k| if k < 3 { 5.0 } else { 4.0 * (k as f64 / 150.0) })
                .collect(),
            // Singular, and spread over decades.
            (0..97)
                .map(|k| {
                    if k % 5 == 0 {
                        0.0
                    } else {
                        10f64.powf(-(k as f64) / 10.0)
                    }
                })
                .collect(),
            vec![2.5],
            vec![1.0, 1.0],
        ];
        for (n, lambda) in spectra.iter().enumerate() {
            let m = with_spectrum(lambda, &mut rng);
            let exact = m.clone().symmetric_eigenvalues().max();
            let ours = largest_eigenvalue(&m);
            assert!(
                (ours - exact).abs() <= 1e-12 * exact,
                "spectrum {n}: {ours} against {exact}"
            );
        }
        assert_eq!(largest_eigenvalue(&DMatrix::zeros(0, 0)), 0.0);
    }
    use crate::rng::Rng;

    /// A large scaled information matrix (unit diagonal) with a spread of eigenvalues: every
    /// tenth column of the Jacobian nearly repeats the one before (a poorly spread set of
    /// poses), the rest are independent.
    fn scaled_information(p: usize) -> DMatrix<f64> {
        let mut rng = Rng::new(7);
        let mut a = DMatrix::from_fn(3 * p, p, |_, _| rng.normal());
        for k in (9..p).step_by(10) {
            let near = a.column(k - 1) + a.column(k) * (0.001 * k as f64 / p as f64);
            a.set_column(k, &near);
        }
        let s = a.transpose() * a;
        let d: Vec<f64> = (0..p).map(|k| 1.0 / s[(k, k)].sqrt()).collect();
        DMatrix::from_fn(p, p, |r, c| s[(r, c)] * d[r] * d[c])
    }

    #[test]
    fn the_spectrum_from_the_inverse_is_the_one_from_the_factor() {
        let p = FULL_SPECTRUM + 24;
        let s = scaled_information(p);
        let inverse = s.clone().try_inverse().expect("positive definite");
        let (from_factor, complete) = spectrum(&s, None);
        let (from_inverse, _) = spectrum(&s, Some(&inverse));
        assert!(!complete);
        let mut exact: Vec<f64> = s
            .clone()
            .symmetric_eigenvalues()
            .iter()
            .map(|l| l.max(0.0).sqrt())
            .collect();
        exact.sort_by(|a, b| b.total_cmp(a));
        assert_eq!(from_factor.len(), from_inverse.len());
        // The largest comes from the same Lanczos iteration both ways (to about 1e-12
        // here); the smallest few, both ways, against the full decomposition, to well below
        // the digits the report prints.
        assert_eq!(from_factor[0], from_inverse[0]);
        assert!((from_factor[0] - exact[0]).abs() <= 1e-11 * exact[0]);
        let smallest = &exact[p - SMALLEST..];
        assert!(smallest[SMALLEST - 1] < 1e-3 * exact[0], "{smallest:?}");
        for ((a, b), e) in from_factor[1..]
            .iter()
            .zip(&from_inverse[1..])
            .zip(smallest)
        {
            assert!((a - e).abs() <= 1e-6 * e, "{a} against {e}");
            assert!((b - e).abs() <= 1e-6 * e, "{b} against {e}");
        }
    }
}
