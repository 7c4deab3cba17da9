//! Calibration pose planning: choose N poses from the wrench-feasible workspace that
//! minimise the predicted uncertainty of the free parameters, and order them into a short
//! jog path. Kept in one file: drawing, selection, ordering and the prediction all work on
//! the same candidate factors and their limits.
//!
//! Objective. The Cramér–Rao bound with the poses as nuisance parameters (as
//! [`super::cramer_rao`]): pose `j` contributes the reduced information
//! `F_j = Aᵀ (I − G M Gᵀ) A` with `A` the whitened parameter sensitivities of its readings,
//! `G` their whitened pose sensitivities and `M = (GᵀG + P₀)⁻¹`, `P₀` the external pose
//! measurement's information (from `pose_sigma`; zero without one). Each candidate's `F_j` is
//! computed once, as a factor `U_j` (`F_j = U_j U_jᵀ`, at most one column per wire).
//!
//! Selection. D-optimal: maximise `log det(F₀ + Σ F_j)`, `F₀` the survey priors plus a small
//! ridge. Greedy, each step adding the candidate with the largest `log det(I + U_jᵀ C U_j)`
//! (`C = F⁻¹`), then exchange passes that swap a chosen pose for a better candidate. All
//! candidates' `U_jᵀ C U_j` are kept and updated by low-rank corrections after each change,
//! one matrix product over all candidates at a time.
//!
//! Order. Nearest neighbour from the start pose, then 2-opt, on the distance
//! `|Δp| + L |Δθ|` with `L` the platform's largest attachment radius.
//!
//! The plan file (reading and writing it) is [`crate::profile::plan_file`]'s.

use nalgebra::{DMatrix, Vector3};

use super::covariance::sigma_from_information;
use super::params::{self, Class, Layout};
use crate::model::workspace::{
    Checker, WorkspaceError, default_clearance, nothing_feasible_message, way_step,
};
use crate::model::{KinematicsError, Pose, Robot, wire_reading};
use crate::profile::Profile;
use crate::profile::plan_file::{ClassSigmaFile, FORMAT, NoiseFile, PlanFile, PoseFile};
use crate::rng::Rng;

/// The most poses a plan may hold: more than any session would capture, and the jog-path
/// ordering grows with the square of the count.
pub const MAX_POSES: usize = 1000;
/// The most candidate poses a plan draws: every candidate's information is kept in memory.
pub const MAX_CANDIDATES: usize = 100_000;
/// The memory the candidates' information factors may take, bytes.
pub const MAX_FACTOR_BYTES: usize = 1 << 30;

#[derive(Debug, Clone, PartialEq)]
pub struct PlanOptions {
    /// Poses to plan.
    pub poses: usize,
    /// Feasible candidate poses to choose from.
    pub candidates: usize,
    /// Largest rotation of a candidate, rad.
    pub max_angle: f64,
    /// Tension margin, N.
    pub margin: f64,
    /// Pulley clearance, m ([`default_clearance`] if `None`).
    pub clearance: Option<f64>,
    /// 1σ of an external pose measurement (m, rad) at every held pose, if there is one.
    pub pose_sigma: Option<(f64, f64)>,
    /// Where the jog path starts (the workspace centre if `None`).
    pub start: Option<Pose>,
    pub seed: u64,
    pub exchange_passes: usize,
}

impl Default for PlanOptions {
    fn default() -> Self {
        PlanOptions {
            poses: 20,
            candidates: 2000,
            max_angle: 0.3,
            margin: 0.0,
            clearance: None,
            pose_sigma: None,
            start: None,
            seed: 1,
            exchange_passes: 2,
        }
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlanError {
    #[error("{0}")]
    Workspace(WorkspaceError),
    #[error("{0}")]
    NothingFeasible(String),
    #[error(
        "asked for {asked} poses, but only {feasible} of {drawn} candidate poses drawn in the frame are feasible (wrench-feasible with a margin of {margin} N, clear of the pulleys): ask for fewer poses, lower --margin or --max-angle"
    )]
    TooFewCandidates {
        asked: usize,
        feasible: usize,
        drawn: usize,
        margin: f64,
    },
    #[error("{0}")]
    BadRequest(String),
    #[error("{}", unobservable(names, hint))]
    Unobservable { names: Vec<String>, hint: String },
}

/// What cannot be determined, in one sentence: a few names, or how many and the first.
fn unobservable(names: &[String], hint: &str) -> String {
    let what = match names {
        [] => "every parameter".to_owned(),
        [one] => one.clone(),
        _ if names.len() <= 4 => names.join(", "),
        _ => format!("{} of the free parameters ({}, …)", names.len(), names[0]),
    };
    format!("the planned poses cannot determine {what}: {hint}")
}

/// A feasible pose to choose from, with its tensions and information factor.
#[derive(Debug, Clone)]
pub struct Candidate {
    pub pose: Pose,
    pub tensions: Vec<f64>,
    /// `U` with the pose's reduced information `F = U Uᵀ` (free parameters × rank).
    pub factor: DMatrix<f64>,
}

/// One planned pose.
#[derive(Debug, Clone, PartialEq)]
pub struct PlannedPose {
    pub id: String,
    pub pose: Pose,
    /// Predicted tensions, N, in wire order.
    pub tensions: Vec<f64>,
}

/// Predicted 1σ of one parameter class over its free parameters.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ClassSigma {
    pub class: Class,
    pub unit: &'static str,
    pub rms: f64,
    pub max: f64,
}

/// A calibration plan: poses in jog order and the uncertainty they predict.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    pub robot: String,
    pub profile_label: String,
    pub free: String,
    pub candidates: usize,
    pub margin: f64,
    pub length_sigma: Vec<f64>,
    pub pose_sigma: Option<(f64, f64)>,
    pub start: Pose,
    pub path_length: f64,
    pub poses: Vec<PlannedPose>,
    /// Predicted 1σ per free parameter, in layout order (`None`: not determined).
    pub sigma: Vec<Option<f64>>,
    pub classes: Vec<ClassSigma>,
}

/// The unit of a class's parameters.
pub fn class_unit(class: Class) -> &'static str {
    match class {
        Class::Axes => "rad",
        _ => "m",
    }
}

/// The reduced information factor `U` (`F = U Uᵀ`) of one held pose.
pub fn information_factor(
    robot: &Robot,
    layout: &Layout,
    length_sigma: &[f64],
    pose_sigma: Option<(f64, f64)>,
    pose: &Pose,
    tensions: Option<&[f64]>,
) -> Result<DMatrix<f64>, KinematicsError> {
    let n = robot.wire_count();
    let p = layout.count;
    let mut g = DMatrix::<f64>::zeros(n, 6);
    // Per wire: its free parameters' whitened sensitivities.
    let mut a: Vec<[f64; params::LOCAL]> = Vec::with_capacity(n);
    for (i, wire) in robot.wires.iter().enumerate() {
        // The same measurement model as the calibration: sagging cables at the tensions the
        // pose will be held at.
        let t = tensions.and_then(|t| t.get(i).copied());
        let s = wire_reading(wire, pose, t, &robot.platform.gravity)?.sensitivity;
        let inv = 1.0 / length_sigma[i];
        for d in 0..6 {
            g[(i, d)] = s.pose[d] * inv;
        }
        let local = [
            s.anchor.x,
            s.anchor.y,
            s.anchor.z,
            s.attachment.x,
            s.attachment.y,
            s.attachment.z,
            s.tilt.x,
            s.tilt.y,
            s.radius,
            s.offset,
        ];
        let mut packed = [0.0; params::LOCAL];
        for (slot, &l) in layout.free[i].iter().enumerate() {
            packed[slot] = local[l] * inv;
        }
        a.push(packed);
    }
    let mut gtg = g.transpose() * &g;
    if let Some((sp, so)) = pose_sigma {
        for d in 0..3 {
            gtg[(d, d)] += 1.0 / (sp * sp);
            gtg[(d + 3, d + 3)] += 1.0 / (so * so);
        }
    }
    // W = I − G M Gᵀ, symmetric positive semidefinite; W = V Λ Vᵀ.
    let m = pseudo_inverse_psd(&gtg);
    let mut w = -(&g * m * g.transpose());
    for i in 0..n {
        w[(i, i)] += 1.0;
    }
    let w = (&w + w.transpose()) * 0.5;
    let eig = w.symmetric_eigen();
    let top = eig.eigenvalues.iter().cloned().fold(0.0, f64::max);
    let keep: Vec<usize> = (0..n)
        .filter(|&c| eig.eigenvalues[c] > 1e-12 * top.max(1e-300))
        .collect();
    let mut u = DMatrix::<f64>::zeros(p, keep.len());
    for (col, &c) in keep.iter().enumerate() {
        let root = eig.eigenvalues[c].sqrt();
        for (i, packed) in a.iter().enumerate() {
            let v = eig.eigenvectors[(i, c)] * root;
            let start = layout.start[i];
            for slot in 0..layout.free[i].len() {
                u[(start + slot, col)] += packed[slot] * v;
            }
        }
    }
    Ok(u)
}

fn pseudo_inverse_psd(m: &DMatrix<f64>) -> DMatrix<f64> {
    if let Some(c) = m.clone().cholesky() {
        return c.inverse();
    }
    let eig = m.clone().symmetric_eigen();
    let top = eig.eigenvalues.iter().cloned().fold(0.0, f64::max);
    let mut inv = DMatrix::zeros(m.nrows(), m.ncols());
    for (k, &l) in eig.eigenvalues.iter().enumerate() {
        if l > 1e-12 * top {
            let v = eig.eigenvectors.column(k);
            inv += v * v.transpose() / l;
        }
    }
    inv
}

/// Draw feasible candidate poses: positions uniform in the anchors' bounding box, rotations
/// up to `max_angle` about random axes, kept when the workspace checker accepts them and the
/// straight way from the start pose to them stays in the workspace (the workspace need not
/// be connected, let alone convex: a pose the platform cannot be jogged to is no use, and
/// from one reachable this way every other is, by the start). Returns the candidates and
/// how many poses were drawn.
pub fn draw_candidates(
    profile: &Profile,
    layout: &Layout,
    options: &PlanOptions,
) -> Result<(Vec<Candidate>, usize), PlanError> {
    draw_candidates_with_progress(profile, layout, options, &mut |_, _| {})
}

/// [`draw_candidates`], telling `progress(found, wanted)` as feasible candidates are found.
fn draw_candidates_with_progress(
    profile: &Profile,
    layout: &Layout,
    options: &PlanOptions,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<(Vec<Candidate>, usize), PlanError> {
    let robot = &profile.robot;
    let clearance = options
        .clearance
        .unwrap_or_else(|| default_clearance(robot));
    let mut checker =
        Checker::new(robot, options.margin, clearance).map_err(PlanError::Workspace)?;
    let length_sigma = length_sigmas(profile);
    let (lo, hi) = robot.anchor_bounds();
    let mut rng = Rng::new(options.seed);
    // The ways are checked from the start, or, where the platform starts outside the
    // workspace (resting on the ground before pretension), from the workspace centre; the
    // wizard goes round by either.
    let start = [
        options.start.unwrap_or_else(|| robot.workspace_centre()),
        robot.workspace_centre(),
    ]
    .into_iter()
    .find(|p| checker.check(robot, p).is_ok());
    let check_ways = start.is_some();
    let start = start.unwrap_or_else(|| robot.workspace_centre());
    let way_step = way_step(robot, WAY_STEP_SHARE, WAY_STEP_RAD);
    let target = options.candidates.max(options.poses);
    let mut out = Vec::with_capacity(target);
    let budget = 50 * target.max(1);
    let mut drawn = 0;
    while out.len() < target && drawn < budget {
        if drawn % 64 == 0 {
            progress(out.len(), target);
        }
        drawn += 1;
        let p = Vector3::new(
            rng.uniform(lo.x, hi.x),
            rng.uniform(lo.y, hi.y),
            rng.uniform(lo.z, hi.z),
        );
        let axis = Vector3::new(rng.normal(), rng.normal(), rng.normal());
        let Some(axis) = axis.try_normalize(1e-9) else {
            continue;
        };
        let pose = Pose::new(p, axis * rng.uniform(0.0, options.max_angle));
        let Ok(d) = checker.check(robot, &pose) else {
            continue;
        };
        if check_ways
            && checker
                .check_way(robot, &start, &pose, way_step, WAY_CHECKS_MAX)
                .is_err()
        {
            continue;
        }
        let Ok(factor) = information_factor(
            robot,
            layout,
            &length_sigma,
            options.pose_sigma,
            &pose,
            Some(&d.tensions),
        ) else {
            continue;
        };
        out.push(Candidate {
            pose,
            tensions: d.tensions,
            factor,
        });
    }
    Ok((out, drawn))
}

/// Spacing of the points checked on the way from the start to a candidate: this share of
/// the robot's widest extent, and this angle (rad); at most this many points. Finer than
/// the wizard's check of each jog: a narrow infeasible gap between two points checked is
/// what the planner's tension margin has to cover.
const WAY_STEP_SHARE: f64 = 0.005;
const WAY_STEP_RAD: f64 = 0.025;
const WAY_CHECKS_MAX: usize = 400;

fn length_sigmas(profile: &Profile) -> Vec<f64> {
    (0..profile.robot.wire_count())
        .map(|i| profile.wire_uncertainty(i).length_sigma())
        .collect()
}

/// The prior information: survey priors on the free parameters (diagonal).
pub fn prior_information(profile: &Profile, layout: &Layout) -> DMatrix<f64> {
    let pri = params::priors(profile, layout);
    let mut f = DMatrix::zeros(layout.count, layout.count);
    for (k, s) in pri.iter().enumerate() {
        if let Some(s) = s {
            f[(k, k)] = 1.0 / (s * s);
        }
    }
    f
}

/// All candidates' factors side by side, and where each one's columns start.
struct Factors {
    all: DMatrix<f64>,
    start: Vec<usize>,
    rank: Vec<usize>,
}

impl Factors {
    fn new(candidates: &[DMatrix<f64>], p: usize) -> Factors {
        let rank: Vec<usize> = candidates.iter().map(|u| u.ncols()).collect();
        let mut start = Vec::with_capacity(rank.len());
        let mut total = 0;
        for r in &rank {
            start.push(total);
            total += r;
        }
        let mut all = DMatrix::zeros(p, total);
        for (u, &s) in candidates.iter().zip(&start) {
            all.columns_mut(s, u.ncols()).copy_from(u);
        }
        Factors { all, start, rank }
    }

    fn of(&self, j: usize) -> nalgebra::DMatrixView<'_, f64> {
        self.all.columns(self.start[j], self.rank[j])
    }
}

/// The selection state: `C = F⁻¹` and every candidate's `Q_j = U_jᵀ C U_j`.
struct Selection<'a> {
    factors: &'a Factors,
    c: DMatrix<f64>,
    q: Vec<DMatrix<f64>>,
}

fn log_det_plus_identity(q: &DMatrix<f64>) -> f64 {
    let mut m = q.clone();
    for i in 0..m.nrows() {
        m[(i, i)] += 1.0;
    }
    match m.cholesky() {
        Some(c) => 2.0 * c.l().diagonal().iter().map(|v| v.ln()).sum::<f64>(),
        None => f64::NEG_INFINITY,
    }
}

impl<'a> Selection<'a> {
    fn new(factors: &'a Factors, information: &DMatrix<f64>) -> Selection<'a> {
        let c = pseudo_inverse_psd(information);
        let mut s = Selection {
            factors,
            c,
            q: Vec::new(),
        };
        s.resync_q();
        s
    }

    fn resync_q(&mut self) {
        let cu = &self.c * &self.factors.all;
        self.q = (0..self.factors.rank.len())
            .map(|j| {
                let (s, r) = (self.factors.start[j], self.factors.rank[j]);
                self.factors.of(j).transpose() * cu.columns(s, r)
            })
            .collect();
    }

    fn gain(&self, j: usize) -> f64 {
        log_det_plus_identity(&self.q[j])
    }

    /// Add (`sign = 1`) or remove (`sign = −1`) candidate `k`'s information.
    fn update(&mut self, k: usize, sign: f64) -> bool {
        let uk = self.factors.of(k).into_owned();
        let v = &self.c * &uk; // p × r
        let mut s = self.q[k].clone() * sign;
        for i in 0..s.nrows() {
            s[(i, i)] += 1.0;
        }
        let Some(chol) = s.cholesky() else {
            return false;
        };
        let s_inv = chol.inverse();
        // C ← C − sign · V S⁻¹ Vᵀ;  Q_j ← Q_j − sign · X_j S⁻¹ X_jᵀ with X = Uᵀ V.
        let vs = &v * &s_inv;
        self.c -= &vs * v.transpose() * sign;
        let x = self.factors.all.transpose() * &v; // R × r
        let xs = &x * &s_inv;
        for j in 0..self.q.len() {
            let (st, r) = (self.factors.start[j], self.factors.rank[j]);
            let xj = x.rows(st, r);
            let xsj = xs.rows(st, r);
            self.q[j] -= xsj * xj.transpose() * sign;
        }
        true
    }
}

/// D-optimal selection of `count` candidates: greedy, then exchange passes. `prior` is the
/// information before any pose (it is regularised here with a small ridge).
pub fn select_d_optimal(
    factors: &[DMatrix<f64>],
    prior: &DMatrix<f64>,
    count: usize,
    exchange_passes: usize,
) -> Vec<usize> {
    let p = prior.nrows();
    let factors = Factors::new(factors, p);
    let n = factors.rank.len();
    if count == 0 || n == 0 {
        return Vec::new();
    }
    // Ridge: a tiny fraction of the mean information per parameter and candidate, so that
    // the first picks see a well-posed (if vague) prior.
    let mean = factors.all.norm_squared() / (n as f64 * p.max(1) as f64);
    let ridge = 1e-8 * mean.max(f64::MIN_POSITIVE);
    let mut information = prior.clone();
    for k in 0..p {
        information[(k, k)] += ridge;
    }
    let mut sel = Selection::new(&factors, &information);
    let mut chosen: Vec<usize> = Vec::with_capacity(count);
    let mut taken = vec![false; n];
    let best_free = |sel: &Selection, taken: &[bool]| {
        (0..n)
            .filter(|&j| !taken[j])
            .map(|j| (j, sel.gain(j)))
            .max_by(|a, b| a.1.total_cmp(&b.1))
    };
    while chosen.len() < count.min(n) {
        let Some((j, _)) = best_free(&sel, &taken) else {
            break;
        };
        sel.update(j, 1.0);
        taken[j] = true;
        chosen.push(j);
    }
    for _ in 0..exchange_passes {
        // Start each pass from exact values: the low-rank updates drift with rounding.
        let mut f = information.clone();
        for &j in &chosen {
            let u = factors.of(j);
            f += u * u.transpose();
        }
        sel.c = pseudo_inverse_psd(&f);
        sel.resync_q();
        let mut improved = false;
        for slot in chosen.iter_mut() {
            let k = *slot;
            if !sel.update(k, -1.0) {
                continue;
            }
            taken[k] = false;
            let keep = sel.gain(k);
            let (best, gain) = best_free(&sel, &taken).unwrap_or((k, keep));
            let pick = if gain > keep + 1e-9 { best } else { k };
            improved |= pick != k;
            sel.update(pick, 1.0);
            taken[pick] = true;
            *slot = pick;
        }
        if !improved {
            break;
        }
    }
    chosen
}

/// The distance used for ordering: `|Δp| + L |Δθ|`.
pub fn jog_distance(a: &Pose, b: &Pose, lever: f64) -> f64 {
    let d = a.difference(b);
    Vector3::new(d[0], d[1], d[2]).norm() + lever * Vector3::new(d[3], d[4], d[5]).norm()
}

/// Order `poses` into a short open path from `start`: nearest neighbour, then 2-opt.
/// Returns the visiting order (indices into `poses`) and the path length.
pub fn order_path(start: &Pose, poses: &[Pose], lever: f64) -> (Vec<usize>, f64) {
    let n = poses.len();
    let mut order = Vec::with_capacity(n);
    let mut used = vec![false; n];
    let mut at = *start;
    for _ in 0..n {
        let next = (0..n).filter(|&i| !used[i]).min_by(|&a, &b| {
            jog_distance(&at, &poses[a], lever).total_cmp(&jog_distance(&at, &poses[b], lever))
        });
        let Some(next) = next else { break };
        used[next] = true;
        order.push(next);
        at = poses[next];
    }
    // 2-opt on the open path start → order[0] → … → order[n−1].
    let point =
        |order: &[usize], i: usize| -> Pose { if i == 0 { *start } else { poses[order[i - 1]] } };
    let d = |a: &Pose, b: &Pose| jog_distance(a, b, lever);
    let mut improved = true;
    let mut rounds = 0;
    while improved && rounds < 50 {
        improved = false;
        rounds += 1;
        // Path positions 1..=n hold order[0..n]; reverse positions i..=k.
        for i in 1..n {
            for k in i + 1..=n {
                let before = point(&order, i - 1);
                let first = point(&order, i);
                let last = point(&order, k);
                let mut delta = d(&before, &last) - d(&before, &first);
                if k < n {
                    let after = point(&order, k + 1);
                    delta += d(&first, &after) - d(&last, &after);
                }
                if delta < -1e-12 {
                    order[i - 1..k].reverse();
                    improved = true;
                }
            }
        }
    }
    let mut length = 0.0;
    let mut at = *start;
    for &i in &order {
        length += d(&at, &poses[i]);
        at = poses[i];
    }
    (order, length)
}

/// The predicted 1σ per free parameter for a set of held poses (their factors).
pub fn predicted_sigma(prior: &DMatrix<f64>, factors: &[&DMatrix<f64>]) -> Vec<Option<f64>> {
    let mut f = prior.clone();
    for u in factors {
        f += *u * u.transpose();
    }
    sigma_from_information(&f)
}

/// RMS and max of the predicted σ per class (classes with an undetermined parameter are
/// left out; see [`PlanError::Unobservable`]).
pub fn class_sigma(layout: &Layout, sigma: &[Option<f64>]) -> Vec<ClassSigma> {
    let entries = layout.entries();
    Class::ALL
        .iter()
        .filter_map(|&class| {
            let values: Vec<f64> = entries
                .iter()
                .zip(sigma)
                .filter(|((_, l), _)| class.locals().contains(l))
                .filter_map(|(_, s)| *s)
                .collect();
            if values.is_empty() {
                return None;
            }
            let rms = (values.iter().map(|v| v * v).sum::<f64>() / values.len() as f64).sqrt();
            let max = values.iter().cloned().fold(0.0, f64::max);
            Some(ClassSigma {
                class,
                unit: class_unit(class),
                rms,
                max,
            })
        })
        .collect()
}

/// The platform's largest attachment radius (the lever of a rotation in the jog distance).
pub fn platform_lever(robot: &Robot) -> f64 {
    robot
        .wires
        .iter()
        .map(|w| w.attachment.norm())
        .fold(0.0, f64::max)
}

/// Plan `options.poses` calibration poses for `profile` with free parameters `layout`.
pub fn plan(profile: &Profile, layout: &Layout, options: &PlanOptions) -> Result<Plan, PlanError> {
    plan_with_progress(profile, layout, options, &mut |_, _| {})
}

/// [`plan`], telling `progress(found, wanted)` while candidate poses are drawn (the long
/// part of planning).
pub fn plan_with_progress(
    profile: &Profile,
    layout: &Layout,
    options: &PlanOptions,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<Plan, PlanError> {
    if options.poses == 0 {
        return Err(PlanError::BadRequest(
            "--poses: plan at least one pose".into(),
        ));
    }
    if options.poses > MAX_POSES {
        return Err(PlanError::BadRequest(format!(
            "--poses: at most {MAX_POSES} poses can be planned (asked for {})",
            options.poses
        )));
    }
    if options.candidates > MAX_CANDIDATES {
        return Err(PlanError::BadRequest(format!(
            "--candidates: at most {MAX_CANDIDATES} candidate poses can be drawn (asked for {})",
            options.candidates
        )));
    }
    // Each candidate keeps a free-parameters × readings information factor (twice, while
    // the selection runs): bound the whole, so that a large robot with everything free
    // cannot ask for tens of gigabytes.
    let per_candidate = 2 * 8 * layout.count * (profile.robot.wire_count() + 6);
    if options.candidates.saturating_mul(per_candidate) > MAX_FACTOR_BYTES {
        return Err(PlanError::BadRequest(format!(
            "--candidates: {} candidates for {} free parameters of {} wires would need {:.1} GiB \
             of information factors (at most {} GiB): draw at most {}, or free fewer parameters",
            options.candidates,
            layout.count,
            profile.robot.wire_count(),
            (options.candidates as f64 * per_candidate as f64) / f64::from(1u32 << 30),
            MAX_FACTOR_BYTES >> 30,
            MAX_FACTOR_BYTES / per_candidate.max(1)
        )));
    }
    if !(options.max_angle.is_finite() && options.max_angle >= 0.0) {
        return Err(PlanError::BadRequest(format!(
            "--max-angle: must be a non-negative angle in rad (got {})",
            options.max_angle
        )));
    }
    if let Some((sp, so)) = options.pose_sigma
        && !(sp > 0.0 && so > 0.0 && sp.is_finite() && so.is_finite())
    {
        return Err(PlanError::BadRequest(
            "--pose-sigma: give two positive numbers \"position_m,orientation_rad\"".into(),
        ));
    }
    let robot = &profile.robot;
    let (candidates, drawn) = draw_candidates_with_progress(profile, layout, options, progress)?;
    if candidates.is_empty() {
        return Err(PlanError::NothingFeasible(nothing_feasible_message(
            robot,
            options.margin,
            drawn,
        )));
    }
    if candidates.len() < options.poses {
        return Err(PlanError::TooFewCandidates {
            asked: options.poses,
            feasible: candidates.len(),
            drawn,
            margin: options.margin,
        });
    }
    let prior = prior_information(profile, layout);
    let factors: Vec<DMatrix<f64>> = candidates.iter().map(|c| c.factor.clone()).collect();
    let chosen = select_d_optimal(&factors, &prior, options.poses, options.exchange_passes);
    let chosen_factors: Vec<&DMatrix<f64>> = chosen.iter().map(|&j| &factors[j]).collect();
    let sigma = predicted_sigma(&prior, &chosen_factors);
    let undetermined: Vec<String> = sigma
        .iter()
        .enumerate()
        .filter(|(_, s)| s.is_none())
        .map(|(k, _)| layout.name(robot, k))
        .collect();
    if !undetermined.is_empty() {
        let hint = if options.pose_sigma.is_none() {
            "cable lengths alone cannot fix the world frame, however many poses are held; give --pose-sigma (an external pose measured at each held pose) or anchor_sigma survey priors in the profile"
        } else {
            "plan more poses or free fewer parameters"
        };
        return Err(PlanError::Unobservable {
            names: undetermined,
            hint: hint.into(),
        });
    }
    let start = options.start.unwrap_or_else(|| robot.workspace_centre());
    let poses: Vec<Pose> = chosen.iter().map(|&j| candidates[j].pose).collect();
    let (order, path_length) = order_path(&start, &poses, platform_lever(robot));
    let planned = order
        .iter()
        .enumerate()
        .map(|(k, &i)| PlannedPose {
            // The wizard's and the journals' style: p1, p2, … (files with p01 still read).
            id: format!("p{}", k + 1),
            pose: poses[i],
            tensions: candidates[chosen[i]].tensions.clone(),
        })
        .collect();
    Ok(Plan {
        robot: profile.robot_name.clone(),
        profile_label: profile.label.clone(),
        free: layout.spec.clone(),
        candidates: candidates.len(),
        margin: options.margin,
        length_sigma: length_sigmas(profile),
        pose_sigma: options.pose_sigma,
        start,
        path_length,
        poses: planned,
        classes: class_sigma(layout, &sigma),
        sigma,
    })
}

impl Plan {
    /// The plan as its file (`format: wirecal-plan/1`), for [`PlanFile::to_yaml`] and
    /// [`PlanFile::save`].
    pub fn to_file(&self) -> PlanFile {
        PlanFile {
            format: FORMAT.into(),
            robot: self.robot.clone(),
            profile_label: self.profile_label.clone(),
            free: self.free.clone(),
            objective: "d-optimal".into(),
            candidates: self.candidates,
            tension_margin: self.margin,
            noise: NoiseFile {
                length_sigma: self.length_sigma.clone(),
                pose_sigma: self.pose_sigma.map(|(p, o)| [p, o]),
            },
            start: self.start.to_array(),
            path_length: self.path_length,
            poses: self
                .poses
                .iter()
                .map(|p| PoseFile {
                    id: p.id.clone(),
                    pose: p.pose.to_array(),
                    tensions: p.tensions.clone(),
                })
                .collect(),
            predicted_sigma: self
                .classes
                .iter()
                .map(|c| ClassSigmaFile {
                    class: c.class.name().into(),
                    unit: c.unit.into(),
                    rms: c.rms,
                    max: c.max,
                })
                .collect(),
        }
    }
}

/// Convenience for tests and benchmarks: `U` for each of `poses` (errors at singular poses;
/// without tensions, also for a profile whose cables sag).
pub fn factors_at(
    profile: &Profile,
    layout: &Layout,
    pose_sigma: Option<(f64, f64)>,
    poses: &[Pose],
) -> Result<Vec<DMatrix<f64>>, KinematicsError> {
    let ls = length_sigmas(profile);
    poses
        .iter()
        .map(|p| information_factor(&profile.robot, layout, &ls, pose_sigma, p, None))
        .collect()
}
