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
use crate::model::statics::{StaticsError, TensionSolver, platform_wrench, sagging_distribution};
use crate::model::workspace::{
    Checker, WorkspaceError, default_clearance, nothing_feasible_message, way_step,
};
use crate::model::{
    KinematicsError, Pose, Robot, TensionRange, inverse_kinematics, jacobian, wire_reading,
};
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
    #[error("pose {index}: {reason}")]
    AtPose { index: usize, reason: String },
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
    Ok(PoseInformation::at(robot, length_sigma, pose_sigma, pose, tensions)?.factor(layout))
}

/// What a held pose tells about every parameter, whichever are free: per wire the whitened
/// sensitivities of its reading to its own ten parameters, and `B = V Λ^½` from the reduced
/// projector `W = I − G M Gᵀ = V Λ Vᵀ` (readings × rank), which depends only on the pose
/// sensitivities and the pose measurement. A layout's factor is `U = D B` with `D` holding
/// each wire's free sensitivities in its rows: the free parameters choose rows, nothing
/// else, so one drawing of the candidates serves every choice of free parameters.
#[derive(Debug, Clone)]
struct PoseInformation {
    local: Vec<[f64; params::LOCAL]>,
    root: DMatrix<f64>,
}

impl PoseInformation {
    fn at(
        robot: &Robot,
        length_sigma: &[f64],
        pose_sigma: Option<(f64, f64)>,
        pose: &Pose,
        tensions: Option<&[f64]>,
    ) -> Result<PoseInformation, KinematicsError> {
        let n = robot.wire_count();
        let mut g = DMatrix::<f64>::zeros(n, 6);
        let mut local: Vec<[f64; params::LOCAL]> = Vec::with_capacity(n);
        for (i, wire) in robot.wires.iter().enumerate() {
            // The same measurement model as the calibration: sagging cables at the tensions
            // the pose will be held at.
            let t = tensions.and_then(|t| t.get(i).copied());
            let s = wire_reading(wire, pose, t, &robot.platform.gravity)?.sensitivity;
            let inv = 1.0 / length_sigma[i];
            for d in 0..6 {
                g[(i, d)] = s.pose[d] * inv;
            }
            let raw = [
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
            local.push(raw.map(|l| l * inv));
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
        let mut root = DMatrix::<f64>::zeros(n, keep.len());
        for (col, &c) in keep.iter().enumerate() {
            let scale = eig.eigenvalues[c].sqrt();
            for i in 0..n {
                root[(i, col)] = eig.eigenvectors[(i, c)] * scale;
            }
        }
        Ok(PoseInformation { local, root })
    }

    /// `U` for the free parameters `layout` (free parameters × rank).
    fn factor(&self, layout: &Layout) -> DMatrix<f64> {
        let mut u = DMatrix::<f64>::zeros(layout.count, self.root.ncols());
        for col in 0..self.root.ncols() {
            for (i, sens) in self.local.iter().enumerate() {
                let v = self.root[(i, col)];
                let start = layout.start[i];
                for (slot, &l) in layout.free[i].iter().enumerate() {
                    u[(start + slot, col)] += sens[l] * v;
                }
            }
        }
        u
    }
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
    let pool = CandidatePool::draw(profile, options, &mut |_, _| {})?;
    Ok((pool.candidates(layout), pool.drawn))
}

/// The drawn candidates with what each tells about every parameter: everything of a plan
/// that does not depend on which parameters are free or how many poses are chosen (beyond
/// how many candidates to draw). Drawing is most of a plan's time (the way checks), so the
/// wizard keeps a pool and replans from it when the operator ticks what changed.
#[derive(Debug, Clone)]
pub struct CandidatePool {
    key: PoolKey,
    /// Where the jog path starts (`options.start`, or the workspace centre).
    start: Pose,
    /// How many poses were drawn to find the candidates.
    pub drawn: usize,
    drawn_candidates: Vec<Drawn>,
}

/// What a drawing depends on: a pool serves the requests that agree on all of it.
#[derive(Debug, Clone, PartialEq)]
struct PoolKey {
    robot: Robot,
    length_sigma: Vec<f64>,
    pose_sigma: Option<(f64, f64)>,
    max_angle: f64,
    margin: f64,
    clearance: Option<f64>,
    seed: u64,
    target: usize,
    /// Whether the ways were checked from the start (else from the workspace centre, or not
    /// at all: see [`CandidatePool::draw`]).
    from_start: bool,
}

#[derive(Debug, Clone)]
struct Drawn {
    pose: Pose,
    tensions: Vec<f64>,
    information: PoseInformation,
}

impl CandidatePool {
    /// Draw the candidates of `options` (its `poses` only sets the least number to draw),
    /// telling `progress(found, wanted)` as feasible candidates are found.
    pub fn draw(
        profile: &Profile,
        options: &PlanOptions,
        progress: &mut dyn FnMut(usize, usize),
    ) -> Result<CandidatePool, PlanError> {
        let robot = &profile.robot;
        let clearance = options
            .clearance
            .unwrap_or_else(|| default_clearance(robot));
        let mut checker =
            Checker::new(robot, options.margin, clearance).map_err(PlanError::Workspace)?;
        let length_sigma = length_sigmas(profile);
        let (lo, hi) = robot.anchor_bounds();
        let mut rng = Rng::new(options.seed);
        let requested = options.start.unwrap_or_else(|| robot.workspace_centre());
        // The ways are checked from the start, or, where the platform starts outside the
        // workspace (resting on the ground before pretension), from the workspace centre; the
        // wizard goes round by either.
        let from_start = checker.check(robot, &requested).is_ok();
        let way_from = [requested, robot.workspace_centre()]
            .into_iter()
            .find(|p| checker.check(robot, p).is_ok());
        let way_step = way_step(robot, WAY_STEP_SHARE, WAY_STEP_RAD);
        let target = options.candidates.max(options.poses);
        // One checker per thread (each owns a tension solver); the poses are drawn in order
        // from the one generator, checked a batch at a time on every core, and taken in
        // draw order: the same candidates whatever the number of cores.
        let threads = crate::calib::parallel::cores().clamp(1, MAX_DRAW_THREADS);
        let mut checkers = vec![checker];
        for _ in 1..threads {
            checkers.push(
                Checker::new(robot, options.margin, clearance).map_err(PlanError::Workspace)?,
            );
        }
        let examine = |checker: &mut Checker, pose: &Pose| -> Option<Drawn> {
            let d = checker.check(robot, pose).ok()?;
            if let Some(from) = &way_from
                && checker
                    .check_way(robot, from, pose, way_step, WAY_CHECKS_MAX)
                    .is_err()
            {
                return None;
            }
            let information = PoseInformation::at(
                robot,
                &length_sigma,
                options.pose_sigma,
                pose,
                Some(&d.tensions),
            )
            .ok()?;
            Some(Drawn {
                pose: *pose,
                tensions: d.tensions,
                information,
            })
        };
        let mut out = Vec::with_capacity(target);
        let budget = 50 * target.max(1);
        let mut drawn = 0;
        while out.len() < target && drawn < budget {
            progress(out.len(), target);
            let batch: Vec<Option<Pose>> = (0..DRAW_BATCH.min(budget - drawn))
                .map(|_| draw_pose(&mut rng, &lo, &hi, options.max_angle))
                .collect();
            let mut found: Vec<Option<Drawn>> = vec![None; batch.len()];
            if threads == 1 {
                for (f, pose) in found.iter_mut().zip(&batch) {
                    *f = pose.as_ref().and_then(|p| examine(&mut checkers[0], p));
                }
            } else {
                let parts: Vec<Vec<(usize, Drawn)>> = std::thread::scope(|scope| {
                    let handles: Vec<_> = checkers
                        .iter_mut()
                        .enumerate()
                        .map(|(t, checker)| {
                            let (batch, examine) = (&batch, &examine);
                            scope.spawn(move || {
                                (t..batch.len())
                                    .step_by(threads)
                                    .filter_map(|i| {
                                        let pose = batch[i].as_ref()?;
                                        examine(checker, pose).map(|d| (i, d))
                                    })
                                    .collect()
                            })
                        })
                        .collect();
                    handles
                        .into_iter()
                        .map(|h| h.join().unwrap_or_else(|e| std::panic::resume_unwind(e)))
                        .collect()
                });
                for (i, d) in parts.into_iter().flatten() {
                    found[i] = Some(d);
                }
            }
            for f in found {
                drawn += 1;
                if let Some(d) = f {
                    out.push(d);
                    if out.len() == target {
                        break;
                    }
                }
            }
        }
        Ok(CandidatePool {
            key: PoolKey::of(profile, options, from_start),
            start: requested,
            drawn,
            drawn_candidates: out,
        })
    }

    /// Whether this pool is what [`CandidatePool::draw`] would draw for `options` (whatever
    /// their free parameters).
    pub fn serves(&self, profile: &Profile, options: &PlanOptions) -> bool {
        let requested = options
            .start
            .unwrap_or_else(|| profile.robot.workspace_centre());
        requested == self.start && self.key == PoolKey::of(profile, options, self.key.from_start)
    }

    /// Where the jog path starts.
    pub fn start(&self) -> Pose {
        self.start
    }

    pub fn len(&self) -> usize {
        self.drawn_candidates.len()
    }

    pub fn is_empty(&self) -> bool {
        self.drawn_candidates.is_empty()
    }

    /// The candidates with their factors for the free parameters `layout`.
    pub fn candidates(&self, layout: &Layout) -> Vec<Candidate> {
        self.drawn_candidates
            .iter()
            .map(|c| Candidate {
                pose: c.pose,
                tensions: c.tensions.clone(),
                factor: c.information.factor(layout),
            })
            .collect()
    }
}

impl PoolKey {
    fn of(profile: &Profile, options: &PlanOptions, from_start: bool) -> PoolKey {
        PoolKey {
            robot: profile.robot.clone(),
            length_sigma: length_sigmas(profile),
            pose_sigma: options.pose_sigma,
            max_angle: options.max_angle,
            margin: options.margin,
            clearance: options.clearance,
            seed: options.seed,
            target: options.candidates.max(options.poses),
            from_start,
        }
    }
}

/// A pose drawn for a candidate: a position uniform in the box `lo`–`hi`, a rotation of up
/// to `max_angle` about a random axis (`None`, the draw spent, for a degenerate axis).
fn draw_pose(rng: &mut Rng, lo: &Vector3<f64>, hi: &Vector3<f64>, max_angle: f64) -> Option<Pose> {
    let p = Vector3::new(
        rng.uniform(lo.x, hi.x),
        rng.uniform(lo.y, hi.y),
        rng.uniform(lo.z, hi.z),
    );
    let axis = Vector3::new(rng.normal(), rng.normal(), rng.normal()).try_normalize(1e-9)?;
    Some(Pose::new(p, axis * rng.uniform(0.0, max_angle)))
}

/// Poses drawn, then checked on the cores, at a time; and the most threads that check them.
const DRAW_BATCH: usize = 64;
const MAX_DRAW_THREADS: usize = 8;

/// Whether a plan may start at `planned` for a platform at `at`: within a quarter of the
/// planner's way-check step of it. The ways to the candidates are only checked every step,
/// so this is within what the check resolves; it lets the wizard keep replanning from one
/// start (and reuse its candidates) while the pose sensor's noise moves the sensed pose.
pub fn same_start(robot: &Robot, planned: &Pose, at: &Pose) -> bool {
    let (step, rad) = way_step(robot, WAY_STEP_SHARE, WAY_STEP_RAD);
    let d = planned.difference(at);
    d.fixed_rows::<3>(0).norm() <= 0.25 * step && d.fixed_rows::<3>(3).norm() <= 0.25 * rad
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

/// Candidates are worked on in blocks of this many, on as many threads as there are cores:
/// each block's arithmetic is the same whichever thread does it, so the selection does not
/// depend on the machine.
const BLOCK: usize = 128;

/// What is done to one block: `(block, its Q entries, its gains)`.
type BlockWork<'w> = dyn Fn(usize, &mut [f64], &mut [f64]) + Sync + 'w;
/// What is done to one candidate: `(U_j, its rank, Q_j, a zeroed buffer)`.
type CandidateWork<'w> = dyn Fn(&[f64], usize, &mut [f64], &mut Vec<f64>) + Sync + 'w;

/// All candidates' factors side by side, by blocks of candidates, for the products with
/// every candidate.
struct Factors<'a> {
    of: &'a [DMatrix<f64>],
    blocks: Vec<DMatrix<f64>>,
    /// Per candidate: its first column in its block, and where its `Q_j` starts in the flat
    /// storage (`rank²` entries, column-major).
    col: Vec<usize>,
    qstart: Vec<usize>,
}

impl<'a> Factors<'a> {
    fn new(of: &'a [DMatrix<f64>], p: usize) -> Factors<'a> {
        let mut blocks = Vec::with_capacity(of.len().div_ceil(BLOCK));
        let mut col = Vec::with_capacity(of.len());
        let mut qstart = Vec::with_capacity(of.len() + 1);
        let mut q = 0;
        for chunk in of.chunks(BLOCK) {
            let cols: usize = chunk.iter().map(|u| u.ncols()).sum();
            let mut block = DMatrix::zeros(p, cols);
            let mut at = 0;
            for u in chunk {
                block.columns_mut(at, u.ncols()).copy_from(u);
                col.push(at);
                qstart.push(q);
                at += u.ncols();
                q += u.ncols() * u.ncols();
            }
            blocks.push(block);
        }
        qstart.push(q);
        Factors {
            of,
            blocks,
            col,
            qstart,
        }
    }

    fn rank(&self, j: usize) -> usize {
        self.of[j].ncols()
    }

    /// Run `work(block, its Q entries, its gains)` for every block, on the machine's cores.
    fn for_blocks(&self, q: &mut [f64], gain: &mut [f64], work: &BlockWork<'_>) {
        let mut items = Vec::with_capacity(self.blocks.len());
        let (mut q, mut gain) = (q, gain);
        for b in 0..self.blocks.len() {
            let first = b * BLOCK;
            let end = ((b + 1) * BLOCK).min(self.of.len());
            let (qb, q_rest) = q.split_at_mut(self.qstart[end] - self.qstart[first]);
            let (gb, g_rest) = gain.split_at_mut(end - first);
            items.push((b, qb, gb));
            q = q_rest;
            gain = g_rest;
        }
        let threads = crate::calib::parallel::cores().min(items.len());
        if threads <= 1 {
            for (b, qb, gb) in items {
                work(b, qb, gb);
            }
            return;
        }
        let per = items.len().div_ceil(threads);
        std::thread::scope(|scope| {
            for chunk in items.chunks_mut(per) {
                scope.spawn(move || {
                    for (b, qb, gb) in chunk.iter_mut() {
                        work(*b, qb, gb);
                    }
                });
            }
        });
    }

    /// For every candidate `j`, on the machine's cores: `work(U_j, rank, Q_j, a zeroed
    /// buffer)` changes `Q_j`, then its gain is taken.
    fn for_candidates(&self, q: &mut [f64], gain: &mut [f64], work: &CandidateWork<'_>) {
        self.for_blocks(q, gain, &|b, qb, gb| {
            let block = self.blocks[b].as_slice();
            let p = self.blocks[b].nrows();
            let first = b * BLOCK;
            let q0 = self.qstart[first];
            let (mut buffer, mut scratch) = (Vec::new(), Vec::new());
            for (jj, g) in gb.iter_mut().enumerate() {
                let j = first + jj;
                let (r, col) = (self.rank(j), self.col[j]);
                let qj = &mut qb[self.qstart[j] - q0..self.qstart[j + 1] - q0];
                buffer.clear();
                work(&block[col * p..(col + r) * p], r, qj, &mut buffer);
                *g = log_det_plus_identity(qj, r, &mut scratch);
            }
        });
    }
}

/// `log det(I + Q)` of a symmetric `r × r` matrix (column-major), by Cholesky in `scratch`;
/// −∞ where `I + Q` is not positive definite. The pivots are multiplied and their product's
/// logarithm taken (one `ln` rather than one a pivot: this is the selection's inner loop),
/// renormalised before it could overflow (with `Q` positive semidefinite each pivot is ≥ 1).
fn log_det_plus_identity(q: &[f64], r: usize, scratch: &mut Vec<f64>) -> f64 {
    scratch.clear();
    scratch.extend_from_slice(q);
    for i in 0..r {
        scratch[i * r + i] += 1.0;
    }
    let l = scratch.as_mut_slice();
    let (mut log_det, mut product) = (0.0, 1.0);
    for j in 0..r {
        let mut d = l[j * r + j];
        for k in 0..j {
            d -= l[k * r + j] * l[k * r + j];
        }
        // Not positive (or NaN): I + Q is not positive definite.
        if d.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater) {
            return f64::NEG_INFINITY;
        }
        product *= d;
        if !(1e-150..=1e150).contains(&product) {
            log_det += product.ln();
            product = 1.0;
        }
        let root = d.sqrt();
        l[j * r + j] = root;
        for i in j + 1..r {
            let mut v = l[j * r + i];
            for k in 0..j {
                v -= l[k * r + i] * l[k * r + j];
            }
            l[j * r + i] = v / root;
        }
    }
    log_det + product.ln()
}

/// The selection state: `C = F⁻¹`, every candidate's `Q_j = U_jᵀ C U_j` and its gain
/// `log det(I + Q_j)`.
struct Selection<'a> {
    factors: &'a Factors<'a>,
    c: DMatrix<f64>,
    q: Vec<f64>,
    gain: Vec<f64>,
}

impl<'a> Selection<'a> {
    fn new(factors: &'a Factors<'a>, information: &DMatrix<f64>) -> Selection<'a> {
        let n = factors.of.len();
        let mut s = Selection {
            factors,
            c: pseudo_inverse_psd(information),
            q: vec![0.0; factors.qstart[n]],
            gain: vec![0.0; n],
        };
        s.resync_q();
        s
    }

    /// `Q_j` and the gains from `C` afresh.
    fn resync_q(&mut self) {
        let p = self.c.nrows();
        let c = self.c.as_slice();
        self.factors
            .for_candidates(&mut self.q, &mut self.gain, &|u, r, qj, z| {
                // Z = C U_j, column by column; Q_j = U_jᵀ Z.
                z.resize(p * r, 0.0);
                for (za, ua) in z.chunks_exact_mut(p).zip(u.chunks_exact(p)) {
                    axpy_columns(za, c, ua);
                }
                for a in 0..r {
                    for a2 in 0..=a {
                        let v = dot(&u[a * p..(a + 1) * p], &z[a2 * p..(a2 + 1) * p]);
                        qj[a2 * r + a] = v;
                        qj[a * r + a2] = v;
                    }
                }
            });
    }

    /// Add (`sign = 1`) or remove (`sign = −1`) candidate `k`'s information: with
    /// `S = I + sign Q_k = L Lᵀ` and `V = C U_k L⁻ᵀ`, `C ← C − sign V Vᵀ` and
    /// `Q_j ← Q_j − sign (U_jᵀ V)(U_jᵀ V)ᵀ` for every candidate.
    fn update(&mut self, k: usize, sign: f64) -> bool {
        let f = self.factors;
        let p = self.c.nrows();
        let r = f.rank(k);
        let v = &self.c * &f.of[k]; // p × r
        let qk = &self.q[f.qstart[k]..f.qstart[k + 1]];
        let mut s = DMatrix::from_column_slice(r, r, qk) * sign;
        for i in 0..r {
            s[(i, i)] += 1.0;
        }
        let Some(chol) = s.cholesky() else {
            return false;
        };
        let Some(vt) = chol.l().solve_lower_triangular(&v.transpose()) else {
            return false;
        };
        self.c -= vt.transpose() * &vt * sign;
        let vt = vt.as_slice(); // r × p, column-major: column m is Vᵀ's m-th column
        f.for_candidates(&mut self.q, &mut self.gain, &|u, rj, qj, y| {
            // Y = (U_jᵀ V)ᵀ, one column per column of U_j.
            y.resize(r * rj, 0.0);
            for (ya, ua) in y.chunks_exact_mut(r).zip(u.chunks_exact(p)) {
                axpy_columns(ya, vt, ua);
            }
            for a in 0..rj {
                for a2 in 0..=a {
                    let d = sign * dot(&y[a * r..(a + 1) * r], &y[a2 * r..(a2 + 1) * r]);
                    qj[a2 * rj + a] -= d;
                    if a2 != a {
                        qj[a * rj + a2] -= d;
                    }
                }
            }
        });
        true
    }
}

/// `out += M x` for `M` column-major with `out.len()` rows: a sum of `M`'s columns, which
/// vectorises (the columns are contiguous). For the few rows of the selection's products
/// (a rank: at most the wires) the sums stay in registers; the arithmetic is the same.
fn axpy_columns(out: &mut [f64], m: &[f64], x: &[f64]) {
    macro_rules! fixed {
        ($($n:literal)*) => {
            match out.len() {
                $($n => return axpy_fixed::<$n>(out, m, x),)*
                _ => {}
            }
        };
    }
    fixed!(1 2 3 4 5 6 7 8 9 10 11 12 13 14 15 16);
    let rows = out.len();
    for (column, &xk) in m.chunks_exact(rows).zip(x) {
        for (o, &mk) in out.iter_mut().zip(column) {
            *o += mk * xk;
        }
    }
}

fn axpy_fixed<const N: usize>(out: &mut [f64], m: &[f64], x: &[f64]) {
    let mut acc = [0.0; N];
    acc.copy_from_slice(out);
    for (column, &xk) in m.chunks_exact(N).zip(x) {
        for (a, &mk) in acc.iter_mut().zip(column) {
            *a += mk * xk;
        }
    }
    out.copy_from_slice(&acc);
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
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
    let n = factors.len();
    if count == 0 || n == 0 {
        return Vec::new();
    }
    let stacked = Factors::new(factors, p);
    // Ridge: a tiny fraction of the mean information per parameter and candidate, so that
    // the first picks see a well-posed (if vague) prior.
    let total: f64 = factors.iter().map(|u| u.norm_squared()).sum();
    let mean = total / (n as f64 * p.max(1) as f64);
    let ridge = 1e-8 * mean.max(f64::MIN_POSITIVE);
    let mut information = prior.clone();
    for k in 0..p {
        information[(k, k)] += ridge;
    }
    let mut sel = Selection::new(&stacked, &information);
    let mut chosen: Vec<usize> = Vec::with_capacity(count);
    let mut taken = vec![false; n];
    // The largest gain among the candidates not taken (the last of equals).
    let best_free = |sel: &Selection, taken: &[bool]| {
        (0..n)
            .filter(|&j| !taken[j])
            .map(|j| (j, sel.gain[j]))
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
            let u = &factors[j];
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
            let keep = sel.gain[k];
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
    check_request(profile, layout, options)?;
    let pool = CandidatePool::draw(profile, options, progress)?;
    plan_from_pool(profile, layout, options, &pool)
}

/// The bad requests, before anything is drawn.
pub fn check_request(
    profile: &Profile,
    layout: &Layout,
    options: &PlanOptions,
) -> Result<(), PlanError> {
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
    Ok(())
}

/// [`plan`] from candidates drawn before: `pool` must [serve](CandidatePool::serves) the
/// request (the wizard checks; a pool drawn for other options plans from its own
/// candidates and start).
pub fn plan_from_pool(
    profile: &Profile,
    layout: &Layout,
    options: &PlanOptions,
    pool: &CandidatePool,
) -> Result<Plan, PlanError> {
    check_request(profile, layout, options)?;
    let robot = &profile.robot;
    let drawn = pool.drawn;
    if pool.is_empty() {
        return Err(PlanError::NothingFeasible(nothing_feasible_message(
            robot,
            options.margin,
            drawn,
        )));
    }
    let candidates = &pool.drawn_candidates;
    if candidates.len() < options.poses {
        return Err(PlanError::TooFewCandidates {
            asked: options.poses,
            feasible: candidates.len(),
            drawn,
            margin: options.margin,
        });
    }
    let prior = prior_information(profile, layout);
    let factors: Vec<DMatrix<f64>> = candidates
        .iter()
        .map(|c| c.information.factor(layout))
        .collect();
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
    let start = pool.start;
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

/// The tensions `pose` would be held at within the wires' limits: the statics with the
/// cables' weight where they sag (the winch tensions, what the samples carry), the plain
/// tension distribution otherwise — what the planner's candidates are checked with, less
/// its margin.
pub fn held_tensions(robot: &Robot, pose: &Pose) -> Result<Vec<f64>, StaticsError> {
    let limits: Vec<TensionRange> = robot.wires.iter().map(|w| w.tension).collect();
    let wrench = platform_wrench(robot, pose, None);
    if robot.wires.iter().any(|w| w.mass_per_length > 0.0) {
        return sagging_distribution(robot, pose, &wrench, &limits).map(|d| d.winch);
    }
    let ks = inverse_kinematics(robot, pose).map_err(StaticsError::Sagging)?;
    TensionSolver::with_limits(limits)?
        .solve(&jacobian(&ks), &wrench)
        .map(|d| d.tensions)
}

/// `U` for each of `poses`, held at the tensions the statics give ([`held_tensions`]): the
/// measurement model of the calibration, sag and stretch included, as the planner's own
/// candidates. For tests and benchmarks that predict the uncertainty of given poses.
pub fn factors_at(
    profile: &Profile,
    layout: &Layout,
    pose_sigma: Option<(f64, f64)>,
    poses: &[Pose],
) -> Result<Vec<DMatrix<f64>>, PlanError> {
    let robot = &profile.robot;
    let ls = length_sigmas(profile);
    poses
        .iter()
        .enumerate()
        .map(|(k, p)| {
            let at = |reason: String| PlanError::AtPose { index: k, reason };
            let t = held_tensions(robot, p).map_err(|e| at(e.to_string()))?;
            information_factor(robot, layout, &ls, pose_sigma, p, Some(&t))
                .map_err(|e| at(e.to_string()))
        })
        .collect()
}
