//! Statics: the wrench the wires must hold at a pose, and a tension distribution that holds
//! it inside every wire's tension range, as close as possible to the middle of the ranges.
//!
//! Equilibrium. Wire `i` pulls the platform at its attachment along `−wᵢ` (towards the
//! pulley) with tension `tᵢ ≥ 0`. With the wire Jacobian `J` (rows `[wᵢᵀ, (bᵢ × wᵢ)ᵀ]`) the
//! structure matrix is `−Jᵀ`, and the platform is at rest when `Jᵀ t = w`, `w = [f; m]` the
//! external wrench on the platform (its weight included), moments about the platform origin.
//!
//! Distribution. Among all `t` with `Jᵀ t = w` and `t_min ≤ t ≤ t_max`, the one nearest the
//! mean `t_m = (t_min + t_max)/2` in the Euclidean norm. Without active limits that is the
//! closed-form method (Pott et al.): `t = t_m + J (JᵀJ)⁻¹ (w − Jᵀ t_m)`. When it leaves the
//! limits, [`TensionSolver`] solves the exact QP with clarabel, reusing one solver across
//! poses; if the QP has no solution the pose lies outside the wrench-feasible workspace.
//! [`improved_closed_form`] (fix the worst wire at its limit, redistribute, repeat) is a
//! fast feasible answer that is not always the nearest one.

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSettingsBuilder, DefaultSolver, IPSolver, NonnegativeConeT,
    SolverStatus, SupportedConeT,
};
use nalgebra::{DMatrix, Matrix6, Vector3, Vector6};

use super::kinematics::WireJacobian;
use super::pose::Pose;
use super::robot::{Robot, TensionRange};

/// The platform's weight as a wrench `[f; m]` at `pose`: `f = mass · gravity` acting at the
/// centre of mass, moment about the platform origin (world frame).
pub fn weight_wrench(robot: &Robot, pose: &Pose) -> Vector6<f64> {
    let p = &robot.platform;
    let force = p.gravity * p.mass;
    let moment = (pose.rotation * p.center_of_mass).cross(&force);
    Vector6::new(force.x, force.y, force.z, moment.x, moment.y, moment.z)
}

/// The wrench the wires must hold at `pose`: the weight plus an optional external wrench
/// `[f; m]` (world frame, moment about the platform origin).
pub fn platform_wrench(
    robot: &Robot,
    pose: &Pose,
    external: Option<&Vector6<f64>>,
) -> Vector6<f64> {
    weight_wrench(robot, pose) + external.copied().unwrap_or_else(Vector6::zeros)
}

/// How a tension distribution was found.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// The closed-form minimum-norm correction around the mean tension, inside the limits.
    ClosedForm,
    /// The improved closed form: some wires fixed at a limit.
    ImprovedClosedForm,
    /// The exact QP (clarabel).
    Qp,
}

/// Tensions that hold the platform, N, in wire order.
#[derive(Debug, Clone, PartialEq)]
pub struct Distribution {
    pub tensions: Vec<f64>,
    pub method: Method,
}

impl Distribution {
    /// The smallest distance of any tension to its nearer limit, N.
    pub fn margin(&self, limits: &[TensionRange]) -> f64 {
        margin(&self.tensions, limits)
    }
}

/// The smallest distance of any tension to its nearer limit, N (negative when outside).
pub fn margin(tensions: &[f64], limits: &[TensionRange]) -> f64 {
    tensions
        .iter()
        .zip(limits)
        .map(|(t, l)| (t - l.min).min(l.max - t))
        .fold(f64::INFINITY, f64::min)
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StaticsError {
    #[error(
        "the tension limits cannot hold the platform at this pose: it is outside the wrench-feasible workspace{detail}"
    )]
    Infeasible { detail: String },
    #[error("{wires} wires cannot hold a wrench in all six directions: at least 6 are needed")]
    TooFewWires { wires: usize },
    #[error("the wire Jacobian and the robot disagree: {rows} rows for {wires} wires")]
    Shape { rows: usize, wires: usize },
    #[error("the wrench is not finite")]
    NonFinite,
    #[error(
        "the wire Jacobian is singular at this pose: the wires cannot hold a wrench in every direction"
    )]
    Singular,
    #[error("the QP solver failed to set up: {0}")]
    Solver(String),
    #[error("{0}")]
    Sagging(super::kinematics::KinematicsError),
    #[error("the tensions with the cables' weight did not settle in {0} iterations")]
    NotSettled(usize),
}

/// Relative tolerance on the limits when accepting a distribution (of the range's scale).
const LIMIT_TOLERANCE: f64 = 1e-9;

fn mean(limits: &[TensionRange]) -> impl Iterator<Item = f64> + '_ {
    limits.iter().map(|l| 0.5 * (l.min + l.max))
}

fn within(t: f64, l: &TensionRange) -> bool {
    let tol = LIMIT_TOLERANCE * l.max.abs().max(1.0);
    t >= l.min - tol && t <= l.max + tol
}

/// The minimum-norm correction of `centre` (in place) towards `Jᵀ t = w`, moving only the
/// wires in `free` (the others stay at their value in `centre`):
/// `t = c + J_f (J_fᵀJ_f)⁻¹ (w − Jᵀ c)`. `None` when the free wires' `J` has rank below 6.
fn minimum_norm(
    j: &WireJacobian,
    wrench: &Vector6<f64>,
    centre: &mut [f64],
    free: &[bool],
) -> Option<()> {
    let mut jtj = Matrix6::zeros();
    let mut residual = *wrench;
    for (i, &c) in centre.iter().enumerate() {
        let row: Vector6<f64> = j.row(i).transpose();
        residual -= row * c;
        if free[i] {
            jtj += row * row.transpose();
        }
    }
    let lambda = jtj.cholesky()?.solve(&residual);
    if !lambda.iter().all(|v| v.is_finite()) {
        return None;
    }
    for (i, c) in centre.iter_mut().enumerate() {
        if free[i] {
            *c += j.row(i).transpose().dot(&lambda);
        }
    }
    Some(())
}

/// The closed-form distribution, and whether it lies inside the limits. When it does it is
/// the exact answer. `None` when `J` has rank below 6 (a singular pose).
pub fn closed_form(
    j: &WireJacobian,
    wrench: &Vector6<f64>,
    limits: &[TensionRange],
) -> Option<(Vec<f64>, bool)> {
    let mut t: Vec<f64> = mean(limits).collect();
    let free = vec![true; t.len()];
    minimum_norm(j, wrench, &mut t, &free)?;
    let inside = t.iter().zip(limits).all(|(t, l)| within(*t, l));
    Some((t, inside))
}

/// The improved closed form: while the distribution leaves the limits and more than six
/// wires are free, fix the wire furthest outside at the limit it crossed and redistribute
/// over the others. A feasible distribution, not always the one nearest the mean; `None`
/// when it runs out of redundancy.
pub fn improved_closed_form(
    j: &WireJacobian,
    wrench: &Vector6<f64>,
    limits: &[TensionRange],
) -> Option<Vec<f64>> {
    let n = limits.len();
    let mut fixed: Vec<Option<f64>> = vec![None; n];
    loop {
        let mut t: Vec<f64> = mean(limits)
            .zip(&fixed)
            .map(|(m, f)| f.unwrap_or(m))
            .collect();
        let free: Vec<bool> = fixed.iter().map(Option::is_none).collect();
        minimum_norm(j, wrench, &mut t, &free)?;
        let worst = t
            .iter()
            .zip(limits)
            .enumerate()
            .filter(|(i, _)| free[*i])
            .filter(|(_, (t, l))| !within(**t, l))
            .map(|(i, (t, l))| {
                let below = l.min - t;
                let above = t - l.max;
                (
                    i,
                    below.max(above),
                    if below > above { l.min } else { l.max },
                )
            })
            .max_by(|a, b| a.1.total_cmp(&b.1));
        match worst {
            None => return Some(t),
            Some((i, _, limit)) => {
                if free.iter().filter(|f| **f).count() <= 6 {
                    return None;
                }
                fixed[i] = Some(limit);
            }
        }
    }
}

/// The exact tension distribution as a QP, reusing one clarabel solver across poses:
/// minimise `½‖t − t_m‖²` subject to `Jᵀ t = w` and `t_min ≤ t ≤ t_max`.
///
/// The equality is eliminated first: every solution is `t = t_cf + N λ` with `t_cf` the
/// closed-form (minimum-norm) solution and `N` an orthonormal basis of the null space of
/// `Jᵀ` (`n − 6` columns). `t_cf − t_m` lies in the range of `J`, orthogonal to `N`, so the
/// objective is `½‖λ‖²` plus a constant: a QP in `n − 6` variables with `2n` bounds, whose
/// answer holds `Jᵀ t = w` to rounding by construction. Built once per robot; each pose
/// updates `A` (`±N`) and `b` (the slack of `t_cf` to the limits) in place, which clarabel
/// allows only with presolve off.
pub struct TensionSolver {
    limits: Vec<TensionRange>,
    /// `None` without redundancy (six wires): the closed form is the only solution.
    solver: Option<DefaultSolver<f64>>,
    a_values: Vec<f64>,
    b: Vec<f64>,
}

impl std::fmt::Debug for TensionSolver {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TensionSolver")
            .field("limits", &self.limits)
            .finish_non_exhaustive()
    }
}

impl TensionSolver {
    /// A solver for `robot`'s wires and tension limits.
    pub fn new(robot: &Robot) -> Result<TensionSolver, StaticsError> {
        let limits: Vec<TensionRange> = robot.wires.iter().map(|w| w.tension).collect();
        TensionSolver::with_limits(limits)
    }

    /// A solver for these tension limits (finite, `min ≤ max`, as a validated profile has).
    pub fn with_limits(limits: Vec<TensionRange>) -> Result<TensionSolver, StaticsError> {
        let n = limits.len();
        if n < 6 {
            return Err(StaticsError::TooFewWires { wires: n });
        }
        if limits
            .iter()
            .any(|l| !(l.min.is_finite() && l.max.is_finite() && l.min <= l.max))
        {
            return Err(StaticsError::Solver(
                "tension limits must be finite with min ≤ max".into(),
            ));
        }
        let r = n - 6;
        if r == 0 {
            return Ok(TensionSolver {
                limits,
                solver: None,
                a_values: Vec::new(),
                b: Vec::new(),
            });
        }
        // P = I (upper triangle: the diagonal), q = 0.
        let p = CscMatrix::new(r, r, (0..=r).collect(), (0..r).collect(), vec![1.0; r]);
        let q = vec![0.0; r];
        // A = [N; −N], dense (2n × r), every entry kept so that the pattern never changes.
        let m = 2 * n;
        let colptr: Vec<usize> = (0..=r).map(|c| c * m).collect();
        let rowval: Vec<usize> = (0..r).flat_map(|_| 0..m).collect();
        // A placeholder basis: each pose overwrites it.
        let mut a_values = vec![0.0; m * r];
        for c in 0..r {
            a_values[c * m + c] = 1.0;
            a_values[c * m + n + c] = -1.0;
        }
        let a = CscMatrix::new(m, r, colptr, rowval, a_values.clone());
        let b: Vec<f64> = limits
            .iter()
            .map(|l| l.max - l.min)
            .chain(limits.iter().map(|_| 0.0))
            .collect();
        let cones: [SupportedConeT<f64>; 1] = [NonnegativeConeT(m)];
        let settings: DefaultSettings<f64> = DefaultSettingsBuilder::default()
            .verbose(false)
            .presolve_enable(false)
            .input_sparse_dropzeros(false)
            .max_iter(100)
            // The active-set polish below restores full accuracy; the interior-point method
            // only has to find the active set.
            .tol_gap_abs(1e-6)
            .tol_gap_rel(1e-6)
            .tol_feas(1e-7)
            .iterative_refinement_enable(false)
            .build()
            .map_err(|e| StaticsError::Solver(e.to_string()))?;
        let solver = DefaultSolver::new(&p, &q, &a, &b, &cones, settings)
            .map_err(|e| StaticsError::Solver(format!("{e:?}")))?;
        Ok(TensionSolver {
            limits,
            solver: Some(solver),
            a_values,
            b,
        })
    }

    /// Interior-point iterations of the last QP solve.
    pub fn last_iterations(&self) -> u32 {
        self.solver.as_ref().map_or(0, |s| s.info.iterations)
    }

    pub fn limits(&self) -> &[TensionRange] {
        &self.limits
    }

    /// The tension distribution for Jacobian `j` and wrench `wrench`: the closed form when it
    /// stays inside the limits, else the QP. Infeasible when no tensions within the limits
    /// hold the wrench.
    pub fn solve(
        &mut self,
        j: &WireJacobian,
        wrench: &Vector6<f64>,
    ) -> Result<Distribution, StaticsError> {
        self.check(j, wrench)?;
        match closed_form(j, wrench, &self.limits) {
            Some((tensions, true)) => Ok(Distribution {
                tensions,
                method: Method::ClosedForm,
            }),
            Some((cf, false)) => self.reduced_qp(j, wrench, cf).map(|tensions| Distribution {
                tensions,
                method: Method::Qp,
            }),
            None => Err(StaticsError::Singular),
        }
    }

    fn check(&self, j: &WireJacobian, wrench: &Vector6<f64>) -> Result<(), StaticsError> {
        let n = self.limits.len();
        if j.nrows() != n {
            return Err(StaticsError::Shape {
                rows: j.nrows(),
                wires: n,
            });
        }
        if !wrench.iter().all(|v| v.is_finite()) || !j.iter().all(|v| v.is_finite()) {
            return Err(StaticsError::NonFinite);
        }
        Ok(())
    }

    /// The QP alone (no closed-form shortcut), then polished on its active set.
    pub fn qp(
        &mut self,
        j: &WireJacobian,
        wrench: &Vector6<f64>,
    ) -> Result<Vec<f64>, StaticsError> {
        self.check(j, wrench)?;
        let (cf, _) = closed_form(j, wrench, &self.limits).ok_or(StaticsError::Singular)?;
        self.reduced_qp(j, wrench, cf)
    }

    fn reduced_qp(
        &mut self,
        j: &WireJacobian,
        wrench: &Vector6<f64>,
        cf: Vec<f64>,
    ) -> Result<Vec<f64>, StaticsError> {
        let n = self.limits.len();
        let Some(solver) = self.solver.as_mut() else {
            // Six wires: the closed form is the only distribution.
            return if cf.iter().zip(&self.limits).all(|(t, l)| within(*t, l)) {
                Ok(cf)
            } else {
                Err(StaticsError::Infeasible {
                    detail: String::new(),
                })
            };
        };
        let r = n - 6;
        let basis = null_space(j, r).ok_or(StaticsError::Singular)?;
        let m = 2 * n;
        for c in 0..r {
            for i in 0..n {
                let v = basis[(i, c)];
                self.a_values[c * m + i] = v;
                self.a_values[c * m + n + i] = -v;
            }
        }
        for (i, (t, l)) in cf.iter().zip(&self.limits).enumerate() {
            self.b[i] = l.max - t;
            self.b[n + i] = t - l.min;
        }
        let update = solver
            .update_A(&self.a_values)
            .and_then(|_| solver.update_b(&self.b));
        if let Err(e) = update {
            return Err(StaticsError::Solver(e.to_string()));
        }
        solver.solve();
        let status = solver.solution.status;
        if !matches!(status, SolverStatus::Solved | SolverStatus::AlmostSolved) {
            return Err(StaticsError::Infeasible {
                detail: match status {
                    SolverStatus::PrimalInfeasible | SolverStatus::AlmostPrimalInfeasible => {
                        String::new()
                    }
                    other => format!(" (the QP stopped with status {other:?})"),
                },
            });
        }
        let lambda = &solver.solution.x;
        let mut t = cf;
        for (i, ti) in t.iter_mut().enumerate() {
            for (c, l) in lambda.iter().enumerate() {
                *ti += basis[(i, c)] * l;
            }
        }
        polish(j, wrench, &self.limits, &mut t);
        let inside = t.iter().zip(&self.limits).all(|(t, l)| within(*t, l));
        if !inside {
            let worst = -margin(&t, &self.limits);
            return Err(StaticsError::Infeasible {
                detail: format!(" (the nearest distribution misses a limit by {worst:.3e} N)"),
            });
        }
        for (t, l) in t.iter_mut().zip(&self.limits) {
            *t = t.clamp(l.min, l.max);
        }
        Ok(t)
    }
}

/// An orthonormal basis (`n × r`) of the null space of `Jᵀ`: the eigenvectors of the
/// projector `I − J (JᵀJ)⁻¹ Jᵀ` with eigenvalue 1.
fn null_space(j: &WireJacobian, r: usize) -> Option<DMatrix<f64>> {
    let n = j.nrows();
    let jtj: Matrix6<f64> = j.transpose() * j;
    let inv = jtj.cholesky()?.inverse();
    let mut projector = -(j * inv * j.transpose());
    for i in 0..n {
        projector[(i, i)] += 1.0;
    }
    let eig = projector.symmetric_eigen();
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|a, b| eig.eigenvalues[*b].total_cmp(&eig.eigenvalues[*a]));
    let mut basis = DMatrix::zeros(n, r);
    for (c, &k) in order.iter().take(r).enumerate() {
        basis.set_column(c, &eig.eigenvectors.column(k));
    }
    Some(basis)
}

/// `|Jᵀ t − w|`.
pub fn equilibrium_residual(j: &WireJacobian, tensions: &[f64], wrench: &Vector6<f64>) -> f64 {
    let mut r = -*wrench;
    for (i, t) in tensions.iter().enumerate() {
        r += j.row(i).transpose() * *t;
    }
    r.norm()
}

/// Snap an interior-point solution onto its active set: wires within a small distance of a
/// limit are held there and the rest take the minimum-norm correction, which satisfies the
/// equilibrium to rounding. Kept only if it stays inside the limits.
fn polish(j: &WireJacobian, wrench: &Vector6<f64>, limits: &[TensionRange], t: &mut [f64]) {
    let mut centre: Vec<f64> = Vec::with_capacity(t.len());
    let mut free = Vec::with_capacity(t.len());
    for (ti, l) in t.iter().zip(limits) {
        let tol = 1e-6 * (l.max - l.min).max(1.0);
        if *ti <= l.min + tol {
            centre.push(l.min);
            free.push(false);
        } else if *ti >= l.max - tol {
            centre.push(l.max);
            free.push(false);
        } else {
            centre.push(0.5 * (l.min + l.max));
            free.push(true);
        }
    }
    if minimum_norm(j, wrench, &mut centre, &free).is_some()
        && centre.iter().zip(limits).all(|(c, l)| within(*c, l))
    {
        t.copy_from_slice(&centre);
    }
}

/// A wrench `[f; m]` from its force and moment.
pub fn wrench(force: Vector3<f64>, moment: Vector3<f64>) -> Vector6<f64> {
    Vector6::new(force.x, force.y, force.z, moment.x, moment.y, moment.z)
}

/// Tensions that hold the platform with the cables' own weight (DESIGN.md §7).
#[derive(Debug, Clone, PartialEq)]
pub struct SaggingDistribution {
    /// At the winch (the departure point on the pulley): what the winch measures and what
    /// its limits bound, N.
    pub winch: Vec<f64>,
    /// At the platform, N: it differs from the winch's by the weight the span carries.
    pub platform: Vec<f64>,
    /// How the last distribution (of the platform-end tensions) was found.
    pub method: Method,
    /// Fixed-point iterations.
    pub iterations: usize,
}

const SAG_ITERATIONS: usize = 50;

/// The tension distribution at `pose` for `wrench` when some cables sag: the platform-end
/// forces of the catenaries hold the wrench and the winch tensions lie in their limits, as
/// near their middle as possible. A fixed point from the straight cables' distribution: at
/// the current winch tensions each span gives its pull on the platform (direction and size)
/// and how much the span itself carries (`Δ = T_winch − T_platform`); the distribution of
/// the platform-end tensions with those directions, in the limits shifted by `Δ`, gives the
/// next winch tensions. Wires without `mass_per_length` are straight (`Δ = 0`).
pub fn sagging_distribution(
    robot: &Robot,
    pose: &Pose,
    wrench: &Vector6<f64>,
    limits: &[TensionRange],
) -> Result<SaggingDistribution, StaticsError> {
    let ks = super::kinematics::inverse_kinematics(robot, pose).map_err(StaticsError::Sagging)?;
    let mut solver = TensionSolver::with_limits(limits.to_vec())?;
    let first = solver.solve(&super::kinematics::jacobian(&ks), wrench)?;
    let mut winch = first.tensions;
    let n = robot.wire_count();
    let scale = winch.iter().fold(1.0f64, |m, t| m.max(t.abs()));
    for iteration in 1..=SAG_ITERATIONS {
        let mut j = WireJacobian::zeros(n);
        let mut carried = vec![0.0; n];
        let mut platform = winch.clone();
        for (i, (w, k)) in robot.wires.iter().zip(&ks).enumerate() {
            let dir = if w.mass_per_length > 0.0 {
                let s =
                    super::sensitivity::sagging(w, pose, Some(winch[i]), &robot.platform.gravity)
                        .map_err(StaticsError::Sagging)?;
                platform[i] = s.platform_tension();
                carried[i] = winch[i] - platform[i];
                -s.platform_force / platform[i]
            } else {
                k.state.direction
            };
            let m = k.lever.cross(&dir);
            j.set_row(
                i,
                &Vector6::new(dir.x, dir.y, dir.z, m.x, m.y, m.z).transpose(),
            );
        }
        let shifted: Vec<TensionRange> = limits
            .iter()
            .zip(&carried)
            .map(|(l, c)| TensionRange {
                min: (l.min - c).max(0.0),
                max: (l.max - c).max(0.0),
            })
            .collect();
        // The closed form answers inside the limits; only a distribution at a limit needs
        // the QP (set up for the shifted limits).
        let d = match closed_form(&j, wrench, &shifted) {
            Some((tensions, true)) => Distribution {
                tensions,
                method: Method::ClosedForm,
            },
            _ => TensionSolver::with_limits(shifted)?.solve(&j, wrench)?,
        };
        let next: Vec<f64> = d
            .tensions
            .iter()
            .zip(&carried)
            .map(|(t, c)| t + c)
            .collect();
        let change = next
            .iter()
            .zip(&winch)
            .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
        winch = next;
        if change <= 1e-9 * scale {
            let platform = winch.iter().zip(&carried).map(|(t, c)| t - c).collect();
            return Ok(SaggingDistribution {
                winch,
                platform,
                method: d.method,
                iterations: iteration,
            });
        }
    }
    Err(StaticsError::NotSettled(SAG_ITERATIONS))
}
