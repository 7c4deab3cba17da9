//! A parameter step that respects bounds (radius > 0, anchors inside their survey box):
//! the damped Gauss–Newton model minimised over the box, a small QP solved with clarabel.

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettingsBuilder, DefaultSolver, IPSolver, NonnegativeConeT, SolverStatus,
};
use nalgebra::{DMatrix, DVector};

/// Bounds on the step: `lower[k] ≤ δ_k ≤ upper[k]` where given.
pub struct StepBounds {
    pub lower: Vec<Option<f64>>,
    pub upper: Vec<Option<f64>>,
}

impl StepBounds {
    /// Bounds on the step from bounds on the deviation and the current deviation.
    pub fn from_deviation(bounds: &[(Option<f64>, Option<f64>)], deviation: &[f64]) -> Self {
        StepBounds {
            lower: bounds
                .iter()
                .zip(deviation)
                .map(|((lo, _), d)| lo.map(|l| l - d))
                .collect(),
            upper: bounds
                .iter()
                .zip(deviation)
                .map(|((_, hi), d)| hi.map(|h| h - d))
                .collect(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.lower.iter().chain(&self.upper).all(Option::is_none)
    }

    pub fn satisfied_by(&self, step: &DVector<f64>) -> bool {
        step.iter().enumerate().all(|(k, &v)| {
            self.lower[k].is_none_or(|l| v >= l - 1e-12)
                && self.upper[k].is_none_or(|u| v <= u + 1e-12)
        })
    }

    /// Clip a step into the bounds.
    pub fn clip(&self, step: &mut DVector<f64>) {
        for (k, v) in step.iter_mut().enumerate() {
            if let Some(l) = self.lower[k] {
                *v = v.max(l);
            }
            if let Some(u) = self.upper[k] {
                *v = v.min(u);
            }
        }
    }
}

/// Minimise `½ δᵀ H δ + bᵀ δ` over the box. Returns `None` when the QP solver does not reach
/// a solution (the caller then clips the unconstrained step).
pub fn bounded_step(
    h: &DMatrix<f64>,
    b: &DVector<f64>,
    bounds: &StepBounds,
) -> Option<DVector<f64>> {
    let n = h.nrows();
    // P: the symmetric part of H, upper triangle.
    let symmetric: Vec<Vec<f64>> = (0..n)
        .map(|r| (0..n).map(|c| 0.5 * (h[(r, c)] + h[(c, r)])).collect())
        .collect();
    let p = CscMatrix::from(&symmetric).to_triu();
    // A δ + s = c, s ≥ 0: one row per finite bound (δ_k ≤ u as +δ_k, δ_k ≥ l as −δ_k).
    let mut rows: Vec<(usize, f64, f64)> = Vec::new(); // (variable, sign, rhs)
    for k in 0..n {
        if let Some(u) = bounds.upper[k] {
            rows.push((k, 1.0, u));
        }
        if let Some(l) = bounds.lower[k] {
            rows.push((k, -1.0, -l));
        }
    }
    let m = rows.len();
    let a = CscMatrix::new_from_triplets(
        m,
        n,
        (0..m).collect(),
        rows.iter().map(|r| r.0).collect(),
        rows.iter().map(|r| r.1).collect(),
    );
    let rhs: Vec<f64> = rows.iter().map(|r| r.2).collect();
    let q: Vec<f64> = b.iter().copied().collect();
    let settings = DefaultSettingsBuilder::default()
        .verbose(false)
        .max_iter(200)
        .build()
        .ok()?;
    let cones = [NonnegativeConeT(m)];
    let mut solver = DefaultSolver::new(&p, &q, &a, &rhs, &cones, settings).ok()?;
    solver.solve();
    match solver.solution.status {
        SolverStatus::Solved | SolverStatus::AlmostSolved => {
            let mut x = DVector::from_vec(solver.solution.x.clone());
            // Interior-point solutions sit a hair inside or outside the box: snap to it.
            bounds.clip(&mut x);
            Some(x)
        }
        _ => None,
    }
}
