//! Normal equations of the calibration problem and the elimination of the pose blocks.
//!
//! Every reading touches one pose and one wire's parameters, so the Gauss–Newton matrix has
//! 6 × 6 pose blocks on its diagonal, a block-diagonal parameter part, and couplings of rank
//! one per reading. The pose blocks are eliminated by Schur complement: for a pose with
//! inverse block `M`, wires `i` and `k` couple their parameters through the scalar
//! `ω_i ω_k g_iᵀ M g_k` times the outer product of their parameter rows. That costs
//! `n² p²/2` per pose instead of the `6 P²` of a dense update.

use nalgebra::{DMatrix, DVector, Matrix6, Vector6};

use super::params::LOCAL;

use super::problem::{Linearisation, Problem};

/// The reduced (pose-eliminated) system `S δθ = −b` and what back-substitution needs.
pub struct Reduced {
    pub s: DMatrix<f64>,
    pub b: DVector<f64>,
    /// Inverse of each (damped) pose block.
    pub pose_inverse: Vec<Matrix6<f64>>,
    /// Gradient of each pose block.
    pub pose_gradient: Vec<Vector6<f64>>,
}

/// Marquardt damping: scale the diagonal by `1 + λ`, keeping a floor so that a direction with
/// no information still gets damped.
fn damp(d: f64, lambda: f64) -> f64 {
    d + lambda * d.max(1e-9)
}

/// One pose block `Σ ω g gᵀ (+ prior)` and its gradient `Σ ω g z (+ prior)`.
pub fn pose_block(
    problem: &Problem,
    lin: &Linearisation,
    j: usize,
    with_pose_prior: bool,
) -> (Matrix6<f64>, Vector6<f64>) {
    let n = problem.wires();
    let mut h = Matrix6::zeros();
    let mut g = Vector6::zeros();
    for row in &lin.rows[j * n..(j + 1) * n] {
        h += row.pose * row.pose.transpose() * row.weight;
        g += row.pose * (row.weight * row.z);
    }
    if with_pose_prior && let Some(pp) = &lin.pose_priors[j] {
        for d in 0..6 {
            h[(d, d)] += pp.weight[d] * pp.inv_sigma[d] * pp.inv_sigma[d];
            g[d] += pp.weight[d] * pp.inv_sigma[d] * pp.z[d];
        }
    }
    (h, g)
}

/// The parameter block `H_θθ` (with priors) and gradient `b_θ`, poses held fixed.
/// `include(j)` selects the samples that take part.
pub fn parameter_system(
    problem: &Problem,
    lin: &Linearisation,
    include: impl Fn(usize) -> bool,
) -> (DMatrix<f64>, DVector<f64>) {
    let p = problem.layout.count;
    let n = problem.wires();
    let mut h = DMatrix::zeros(p, p);
    let mut b = DVector::zeros(p);
    for j in (0..problem.samples.len()).filter(|&j| include(j)) {
        for (i, row) in lin.rows[j * n..(j + 1) * n].iter().enumerate() {
            let start = problem.layout.start[i];
            let pi = problem.layout.free[i].len();
            for v in 0..pi {
                let f = row.weight * row.params[v];
                b[start + v] += f * row.z;
                for u in 0..pi {
                    h[(start + u, start + v)] += f * row.params[u];
                }
            }
        }
    }
    add_parameter_priors(lin, &mut h, &mut b);
    (h, b)
}

fn add_parameter_priors(lin: &Linearisation, h: &mut DMatrix<f64>, b: &mut DVector<f64>) {
    for (k, prior) in lin.param_priors.iter().enumerate() {
        if let Some((z, inv)) = prior {
            h[(k, k)] += inv * inv;
            b[k] += inv * z;
        }
    }
}

/// Build the reduced system with the pose blocks eliminated. `lambda` damps both the pose
/// blocks and the parameter block (Levenberg–Marquardt); 0 gives the undamped system whose
/// inverse is the parameters' covariance.
///
/// The elimination subtracts, for each pair of wires `i ≤ k`, `Σ_j c_ik,j a_ij a_kjᵀ` from
/// their parameter block, with `c_ik,j = ω_i ω_k g_ijᵀ M_j g_kj`. Gathered over the poses that
/// is `A_iᵀ diag(c_ik) A_k`, where `A_i` holds wire `i`'s parameter rows of every pose: one
/// dense matrix product per wire, which runs at the speed of a tuned GEMM.
pub fn reduce(
    problem: &Problem,
    lin: &Linearisation,
    lambda: f64,
    with_pose_priors: bool,
) -> Reduced {
    let p = problem.layout.count;
    let n = problem.wires();
    let samples = problem.samples.len();
    let (mut h, mut b) = parameter_system(problem, lin, |_| true);
    for k in 0..p {
        h[(k, k)] = damp(h[(k, k)], lambda);
    }
    let width = |i: usize| problem.layout.free[i].len();
    let pair = |i: usize, k: usize| i * n + k;
    // c_ik,j for every pair i ≤ k and pose j, pose-contiguous.
    let mut coupling = vec![0.0; n * n * samples];
    let mut pose_inverse = Vec::with_capacity(samples);
    let mut pose_gradient = Vec::with_capacity(samples);
    let mut mg = vec![Vector6::zeros(); n];
    for j in 0..samples {
        let (mut hxx, gx) = pose_block(problem, lin, j, with_pose_priors);
        for d in 0..6 {
            hxx[(d, d)] = damp(hxx[(d, d)], lambda);
        }
        let m = invert6(&hxx);
        let rows = &lin.rows[j * n..(j + 1) * n];
        for (k, row) in rows.iter().enumerate() {
            mg[k] = m * row.pose * row.weight;
        }
        let t = m * gx;
        for (i, ri) in rows.iter().enumerate() {
            let pi = width(i);
            if pi == 0 {
                continue;
            }
            let gi = ri.pose * ri.weight;
            let si = problem.layout.start[i];
            let bi = gi.dot(&t);
            for u in 0..pi {
                b[si + u] -= bi * ri.params[u];
            }
            for k in i..n {
                if width(k) > 0 {
                    coupling[pair(i, k) * samples + j] = gi.dot(&mg[k]);
                }
            }
        }
        pose_inverse.push(m);
        pose_gradient.push(gx);
    }
    // One pair of wires at a time: a LOCAL × LOCAL accumulator stays in registers while
    // the poses stream past (the whole S would not stay in cache). Each wire's parameter rows
    // are gathered into one contiguous run first, so that a pair reads two short arrays.
    let mut by_wire = vec![[0.0; LOCAL]; n * samples];
    for j in 0..samples {
        for i in 0..n {
            by_wire[i * samples + j] = lin.rows[j * n + i].params;
        }
    }
    for i in 0..n {
        let pi = width(i);
        if pi == 0 {
            continue;
        }
        let si = problem.layout.start[i];
        for k in i..n {
            let pk = width(k);
            if pk == 0 {
                continue;
            }
            let c = &coupling[pair(i, k) * samples..(pair(i, k) + 1) * samples];
            let acc = pair_block(
                &by_wire[i * samples..(i + 1) * samples],
                &by_wire[k * samples..(k + 1) * samples],
                c,
            );
            let sk = problem.layout.start[k];
            for v in 0..pk {
                for u in 0..pi {
                    h[(si + u, sk + v)] -= acc[v][u];
                }
            }
        }
    }
    // Only blocks with row wire ≤ column wire were updated: mirror them.
    for c in 0..p {
        for r in (c + 1)..p {
            h[(r, c)] = h[(c, r)];
        }
    }
    Reduced {
        s: h,
        b,
        pose_inverse,
        pose_gradient,
    }
}

/// `Σ_j c_j a_ij a_kjᵀ` for wires `i` and `k` over all poses, column-major in the result.
/// This is the innermost loop of the whole calibration; on x86-64 it runs with fused
/// multiply-adds where the processor has them (checked at run time).
fn pair_block(a_i: &[[f64; LOCAL]], a_k: &[[f64; LOCAL]], c: &[f64]) -> [[f64; LOCAL]; LOCAL] {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            // SAFETY: the processor supports the features `pair_block_fma` is compiled for.
            return unsafe { pair_block_fma(a_i, a_k, c) };
        }
    }
    accumulate(a_i, a_k, c, |f, a, s| s + f * a)
}

/// The same loop compiled for AVX2 + FMA (the body is inlined here, so it gets the features).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn pair_block_fma(a_i: &[[f64; LOCAL]], a_k: &[[f64; LOCAL]], c: &[f64]) -> [[f64; LOCAL]; LOCAL] {
    accumulate(a_i, a_k, c, |f, a, s| f.mul_add(a, s))
}

/// `acc[v][u] = madd(c_j a_k[v], a_i[u], acc[v][u])` over the poses; `madd` is a plain
/// multiply-add or a fused one (without hardware FMA, `mul_add` would call a slow library
/// routine).
#[inline(always)]
fn accumulate(
    a_i: &[[f64; LOCAL]],
    a_k: &[[f64; LOCAL]],
    c: &[f64],
    madd: impl Fn(f64, f64, f64) -> f64,
) -> [[f64; LOCAL]; LOCAL] {
    let mut acc = [[0.0; LOCAL]; LOCAL];
    for ((&cj, ai), ak) in c.iter().zip(a_i).zip(a_k) {
        for (col, &akv) in acc.iter_mut().zip(ak) {
            let f = cj * akv;
            for (slot, &aiu) in col.iter_mut().zip(ai) {
                *slot = madd(f, aiu, *slot);
            }
        }
    }
    acc
}

/// Pose steps for a parameter step: `δx_j = −M_j (g_j + H_xθ,j δθ)`.
pub fn back_substitute(
    problem: &Problem,
    lin: &Linearisation,
    red: &Reduced,
    dtheta: &DVector<f64>,
) -> Vec<Vector6<f64>> {
    let n = problem.wires();
    (0..problem.samples.len())
        .map(|j| {
            let mut g = red.pose_gradient[j];
            for (i, row) in lin.rows[j * n..(j + 1) * n].iter().enumerate() {
                let si = problem.layout.start[i];
                let pi = problem.layout.free[i].len();
                let a_dot: f64 = (0..pi).map(|u| row.params[u] * dtheta[si + u]).sum();
                g += row.pose * (row.weight * a_dot);
            }
            -(red.pose_inverse[j] * g)
        })
        .collect()
}

fn invert6(h: &Matrix6<f64>) -> Matrix6<f64> {
    match h.cholesky() {
        Some(c) => c.inverse(),
        None => pseudo_inverse(&DMatrix::from_column_slice(6, 6, h.as_slice()))
            .fixed_view::<6, 6>(0, 0)
            .into_owned(),
    }
}

/// Relative eigenvalue below which a direction counts as carrying no information.
pub const RANK_TOLERANCE: f64 = 1e-12;

/// Minimum-norm solution of `H x = r` for a symmetric positive semi-definite `H`, and
/// whether `H` was singular (a direction the data does not determine is left unchanged).
pub fn solve_psd(h: &DMatrix<f64>, r: &DVector<f64>) -> (DVector<f64>, bool) {
    if let Some(c) = h.clone().cholesky() {
        let x = c.solve(r);
        if x.iter().all(|v| v.is_finite()) {
            return (x, false);
        }
    }
    (pseudo_inverse(h) * r, true)
}

/// Pseudo-inverse of a symmetric positive semi-definite matrix.
pub fn pseudo_inverse(h: &DMatrix<f64>) -> DMatrix<f64> {
    let eig = h.clone().symmetric_eigen();
    let max = eig.eigenvalues.iter().cloned().fold(0.0, f64::max);
    let mut inv = DMatrix::zeros(h.nrows(), h.ncols());
    for (k, &l) in eig.eigenvalues.iter().enumerate() {
        if l > RANK_TOLERANCE * max && l > 0.0 {
            let v = eig.eigenvectors.column(k);
            inv += v * v.transpose() / l;
        }
    }
    inv
}
