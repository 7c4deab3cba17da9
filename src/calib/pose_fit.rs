//! Placing a pose from its readings with the parameters held: forward kinematics from the
//! nominal, Gauss–Newton steps from a nearby pose, and the readings-only pose the outlier
//! test compares a tracker with.

use nalgebra::{Matrix6, Vector6};

use super::problem::{self, Problem};
use crate::model::{ForwardOptions, KinematicsError, Pose, Robot, forward_kinematics};

/// The pose sample `j`'s readings alone put the platform in (Gauss–Newton from `start`,
/// parameters held), its information matrix and the largest whitened reading residual
/// left there; `None` where that fails.
pub(crate) fn readings_pose(
    problem: &Problem,
    robot: &Robot,
    j: usize,
    start: &Pose,
) -> Option<(Pose, Matrix6<f64>, f64)> {
    let sample = &problem.samples[j];
    let readings = &sample.readings;
    // Normal matrix, gradient and largest whitened residual of the readings at `pose`.
    let normal = |pose: &Pose| -> Option<(Matrix6<f64>, Vector6<f64>, f64)> {
        let mut h = Matrix6::<f64>::zeros();
        let mut g = Vector6::zeros();
        let mut worst = 0.0f64;
        for (i, w) in robot.wires.iter().enumerate() {
            let (length, pose_row) =
                problem::model_pose_reading(sample, i, w, pose, &robot.platform.gravity).ok()?;
            let inv = 1.0 / problem.length_sigma[i];
            let z = (length + w.offset - readings[i]) * inv;
            let row = pose_row * inv;
            // `h += row rowᵀ` on and below the diagonal, mirrored below: the same products
            // and sums as the full outer product, entry by entry.
            for v in 0..6 {
                for u in v..6 {
                    h[(u, v)] += row[u] * row[v];
                }
            }
            g += row * z;
            worst = worst.max(z.abs());
        }
        for v in 0..6 {
            for u in (v + 1)..6 {
                h[(v, u)] = h[(u, v)];
            }
        }
        Some((h, g, worst))
    };
    // Near the fit Gauss–Newton contracts each step to about its square over the cable
    // length, or to the readings' σ over that length times it (small residuals), so after a
    // step below a thousandth of the smallest reading σ the next would be some ten thousand
    // times smaller still: the pose is final, and the normal matrix and the worst residual
    // of the pose evaluated last stand for its own (to about 1e-7 relative, and a thousandth
    // of a σ). That is two evaluations for a tracker pose a few tenths of a millimetre off
    // instead of four; the distances judged move by about 1e-5 σ.
    let settled = 1e-3
        * problem
            .length_sigma
            .iter()
            .copied()
            .fold(f64::INFINITY, f64::min);
    let mut pose = *start;
    let (mut h, mut g, mut worst) = normal(&pose)?;
    for _ in 0..20 {
        let step = newton_step(&h, &g)?;
        pose = pose.perturbed(&step);
        if step.norm() < settled {
            break;
        }
        (h, g, worst) = normal(&pose)?;
    }
    Some((pose, h, worst))
}

/// Forward kinematics of sample `j` on `robot`: the pose its readings put the platform in.
pub(crate) fn fk_pose(
    problem: &Problem,
    robot: &Robot,
    j: usize,
    start: Option<&Pose>,
) -> Result<Pose, String> {
    let lengths: Vec<f64> = problem.samples[j]
        .readings
        .iter()
        .zip(&robot.wires)
        .map(|(m, w)| m - w.offset)
        .collect();
    // A geometry that is off by survey-sized errors leaves residuals of centimetres; readings
    // that leave more than this share of the cable length match no pose at all.
    let mean = lengths.iter().sum::<f64>() / lengths.len().max(1) as f64;
    let sigma = problem.length_sigma.iter().cloned().fold(0.0, f64::max);
    let plausible = (IMPLAUSIBLE_SHARE * mean).max(20.0 * sigma);
    match forward_kinematics(robot, &lengths, start, &ForwardOptions::default()) {
        // Sagging cables: the straight model's pose is centimetres off; Gauss–Newton on the
        // sag model from there.
        Ok(sol) if sol.converged && sol.rms_residual() <= plausible && sags(robot) => {
            place_pose(problem, robot, j, &sol.pose).ok_or_else(|| {
                "forward kinematics with cable sag does not settle from the straight model's pose"
                    .to_owned()
            })
        }
        Ok(sol) if sol.converged && sol.rms_residual() <= plausible => Ok(sol.pose),
        Ok(sol) if sol.converged => Err(format!(
            "forward kinematics cannot place this pose: the readings match no pose (RMS residual {:.3} m)",
            sol.rms_residual()
        )),
        Ok(sol) => Err(format!(
            "forward kinematics cannot place this pose (no convergence, RMS residual {:.3e} m)",
            sol.rms_residual()
        )),
        Err(e) => Err(format!("forward kinematics cannot place this pose: {e}")),
    }
}

fn sags(robot: &Robot) -> bool {
    robot.wires.iter().any(|w| w.mass_per_length > 0.0)
}

/// Readings whose best pose leaves an RMS residual above this share of the mean cable length
/// belong to no pose of the robot.
const IMPLAUSIBLE_SHARE: f64 = 0.05;

/// One Gauss–Newton step on one pose, parameters held: the readings (robustly weighted)
/// and, with `with_prior`, the sample's external pose as a prior. `Ok(None)` when the
/// normal matrix is singular.
pub(crate) fn pose_step(
    problem: &Problem,
    robot: &Robot,
    j: usize,
    pose: &Pose,
    with_prior: bool,
) -> Result<Option<Vector6<f64>>, KinematicsError> {
    pose_step_with_residuals(problem, robot, j, pose, with_prior, |_, _| {})
}

/// [`pose_step`], handing each reading's residual `model − reading` (m) to `residual` as it
/// is evaluated: the same value as [`problem::residuals`] gives, so a caller that needs both
/// evaluates the readings once.
pub(crate) fn pose_step_with_residuals(
    problem: &Problem,
    robot: &Robot,
    j: usize,
    pose: &Pose,
    with_prior: bool,
    residual: impl FnMut(usize, f64),
) -> Result<Option<Vector6<f64>>, KinematicsError> {
    let normal = pose_normal(problem, robot, j, pose, residual)?;
    Ok(normal.step(problem, j, pose, with_prior))
}

/// The normal equations of sample `j`'s readings at `pose` (without the prior), each
/// reading's residual handed to `residual` as it is evaluated.
fn pose_normal(
    problem: &Problem,
    robot: &Robot,
    j: usize,
    pose: &Pose,
    mut residual: impl FnMut(usize, f64),
) -> Result<PoseNormal, KinematicsError> {
    let sample = &problem.samples[j];
    let readings = &sample.readings;
    let mut normal = PoseNormal::default();
    for (i, w) in robot.wires.iter().enumerate() {
        let (length, pose_row) =
            problem::model_pose_reading(sample, i, w, pose, &robot.platform.gravity)?;
        let inv = 1.0 / problem.length_sigma[i];
        // The same expression as `problem::residuals`, so the two agree to the bit.
        let r = length + w.offset - readings[i];
        residual(i, r);
        let z = r * inv;
        // The same products as `problem::linearise`'s rows.
        normal.add(&(pose_row * inv), z, problem.loss.weight(z));
    }
    Ok(normal)
}

/// Poses solved side by side: the Gauss–Newton steps of this many poses are interleaved.
/// One pose's step is a chain of dependent square roots and divisions that leaves the
/// core mostly waiting; independent poses fill the wait.
pub(crate) const SIDE_BY_SIDE: usize = 4;

/// The next Gauss–Newton steps of up to [`SIDE_BY_SIDE`] poses at once: `pose_step` of
/// each `(j, pose)`, to the bit (`Err` where the readings cannot be evaluated), with the
/// samples' external poses as priors when `with_prior`.
pub(crate) fn pose_steps(
    problem: &Problem,
    robot: &Robot,
    poses: &[(usize, Pose)],
    with_prior: bool,
    steps: &mut Vec<Result<Option<Vector6<f64>>, KinematicsError>>,
) {
    assert!(
        poses.len() <= SIDE_BY_SIDE,
        "at most {SIDE_BY_SIDE} poses at once"
    );
    steps.clear();
    let mut h = [Matrix6::identity(); SIDE_BY_SIDE];
    let mut g = [Vector6::zeros(); SIDE_BY_SIDE];
    for (lane, (j, pose)) in poses.iter().enumerate() {
        match pose_normal(problem, robot, *j, pose, |_, _| {}) {
            Ok(normal) => {
                let prior = if with_prior {
                    problem::pose_prior(problem, *j, pose)
                } else {
                    None
                };
                (h[lane], g[lane]) = normal.with_prior(prior.as_ref());
                steps.push(Ok(None));
            }
            Err(e) => steps.push(Err(e)),
        }
    }
    for (out, step) in steps.iter_mut().zip(newton_steps(&h, &g)) {
        if let Ok(s) = out {
            *s = step;
        }
    }
}

/// [`pose_step`] (with the prior) from sample `j`'s rows of a linearisation taken at its
/// pose (`rows`, one per wire, and `prior`, its pose prior there): the same step to the bit,
/// without evaluating the readings or the prior again.
pub(crate) fn pose_step_from_rows(
    rows: &[problem::ReadingRow],
    prior: Option<&problem::PosePrior>,
) -> Option<Vector6<f64>> {
    let mut normal = PoseNormal::default();
    for row in rows {
        normal.add(&row.pose, row.z, row.weight);
    }
    normal.step_with(prior)
}

/// The normal equations of one pose's Gauss–Newton step, summed reading by reading.
#[derive(Default)]
struct PoseNormal {
    h: Matrix6<f64>,
    g: Vector6<f64>,
}

impl PoseNormal {
    /// Add one reading: its whitened pose row, whitened residual and robust weight.
    #[inline(always)]
    fn add(&mut self, row: &Vector6<f64>, z: f64, weight: f64) {
        let h = &mut self.h;
        // `h += row rowᵀ weight`, the lower triangle (all `newton_step` reads). A full
        // weight (every reading of the plain loss, most of a robust one) multiplies by 1,
        // which changes nothing: skip it.
        if weight == 1.0 {
            for c in 0..6 {
                for r in c..6 {
                    h[(r, c)] += row[r] * row[c];
                }
            }
        } else {
            for c in 0..6 {
                for r in c..6 {
                    h[(r, c)] += row[r] * row[c] * weight;
                }
            }
        }
        self.g += row * (weight * z);
    }

    /// The step, with sample `j`'s external pose as a prior at `pose` when `with_prior`.
    fn step(
        self,
        problem: &Problem,
        j: usize,
        pose: &Pose,
        with_prior: bool,
    ) -> Option<Vector6<f64>> {
        let prior = if with_prior {
            problem::pose_prior(problem, j, pose)
        } else {
            None
        };
        self.step_with(prior.as_ref())
    }

    /// The step with the pose prior `prior`, if any.
    fn step_with(self, prior: Option<&problem::PosePrior>) -> Option<Vector6<f64>> {
        let (h, g) = self.with_prior(prior);
        newton_step(&h, &g)
    }

    /// The normal matrix and gradient with the pose prior `prior`, if any.
    fn with_prior(mut self, prior: Option<&problem::PosePrior>) -> (Matrix6<f64>, Vector6<f64>) {
        if let Some(pp) = prior {
            for d in 0..6 {
                self.h[(d, d)] += pp.weight[d] * pp.inv_sigma[d] * pp.inv_sigma[d];
                self.g[d] += pp.weight[d] * pp.inv_sigma[d] * pp.z[d];
            }
        }
        (self.h, self.g)
    }
}

/// The Gauss–Newton step `−H⁻¹ g` of a pose's 6 × 6 normal equations by Cholesky, `None`
/// where `H` is not positive definite. Placing poses solves thousands of these per
/// calibration: nalgebra's `h.cholesky()?.solve(g)` unrolled on the stack (its operations in
/// its order), except that each division by a pivot is a product with its reciprocal. The
/// divider is the bottleneck of pose placement: this takes 6 divisions instead of 27, and
/// agrees with nalgebra to a few units in the last place. Only the lower triangle of `h` is
/// read. It is [`newton_steps`] with one lane, so the two agree to the bit by construction.
pub(crate) fn newton_step(h: &Matrix6<f64>, g: &Vector6<f64>) -> Option<Vector6<f64>> {
    let [step] = solve_lanes(&[*h], &[*g]);
    step
}

/// [`newton_step`] of [`SIDE_BY_SIDE`] systems at once, interleaved: the innermost loops run
/// over the systems, whose chains of square roots and divisions are independent.
fn newton_steps(
    h: &[Matrix6<f64>; SIDE_BY_SIDE],
    g: &[Vector6<f64>; SIDE_BY_SIDE],
) -> [Option<Vector6<f64>>; SIDE_BY_SIDE] {
    solve_lanes(h, g)
}

/// `H⁻¹` of a pose's 6 × 6 block by Cholesky, `None` where `H` is not positive definite:
/// nalgebra's `h.cholesky()?.inverse()` (`L Y = I`, then `Lᵀ X = Y`, column by column)
/// unrolled on the stack, the six columns side by side, each division by a pivot a product
/// with its reciprocal (6 divisions instead of 87; see [`newton_step`]). Every elimination
/// inverts each pose's block, and nalgebra's generic views took a twentieth of the paper
/// scenario. Only the lower triangle of `h` is read.
pub(crate) fn cholesky_inverse(h: &Matrix6<f64>) -> Option<Matrix6<f64>> {
    let (l, inv, [definite]) = factor_lanes(&[*h]);
    if !definite {
        return None;
    }
    // `x[i][c]`: row `i` of column `c`, so one row of all six columns is one loop.
    let mut x = [[0.0f64; 6]; 6];
    for (i, row) in x.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    for i in 0..6 {
        let d = inv[i][0];
        let coeff = x[i].map(|v| v * d);
        x[i] = coeff;
        for (k, row) in x.iter_mut().enumerate().skip(i + 1) {
            let f = l[k][i][0];
            for (v, c) in row.iter_mut().zip(&coeff) {
                *v -= c * f;
            }
        }
    }
    for i in (0..6).rev() {
        let mut dot = [0.0f64; 6];
        for (k, row) in x.iter().enumerate().skip(i + 1) {
            let f = l[k][i][0];
            for (acc, v) in dot.iter_mut().zip(row) {
                *acc += f * v;
            }
        }
        let d = inv[i][0];
        for (v, acc) in x[i].iter_mut().zip(&dot) {
            *v = (*v - acc) * d;
        }
    }
    Some(Matrix6::from_fn(|r, c| x[r][c]))
}

/// Six entries of `N` systems side by side, `[entry][lane]`.
type Column<const N: usize> = [[f64; N]; 6];

/// The lower Cholesky factors of `N` matrices side by side, `l[r][c][lane]` (their lower
/// triangles read), the reciprocals of their diagonals, and whether each is positive
/// definite: nalgebra's `Cholesky::new`, lane by lane the same operations in the same order
/// but for each column's division by its pivot, a product with the reciprocal. A lane that
/// is not positive definite goes on with NaN; its caller drops it.
#[inline(always)]
fn factor_lanes<const N: usize>(h: &[Matrix6<f64>; N]) -> ([Column<N>; 6], Column<N>, [bool; N]) {
    let mut l = [[[0.0f64; N]; 6]; 6];
    for (lane, h) in h.iter().enumerate() {
        for c in 0..6 {
            for r in c..6 {
                l[r][c][lane] = h[(r, c)];
            }
        }
    }
    let mut inv = [[0.0f64; N]; 6];
    let mut definite = [true; N];
    for j in 0..6 {
        for k in 0..j {
            let factor = l[j][k];
            for row in &mut l[j..] {
                let column = row[k];
                for lane in 0..N {
                    row[j][lane] -= factor[lane] * column[lane];
                }
            }
        }
        for lane in 0..N {
            let diag = l[j][j][lane];
            // Zero, negative or NaN: not positive definite (nalgebra's test: zero, or no
            // square root).
            definite[lane] &= diag.partial_cmp(&0.0) == Some(std::cmp::Ordering::Greater);
            let denom = diag.sqrt();
            l[j][j][lane] = denom;
            inv[j][lane] = 1.0 / denom;
        }
        let pivot = inv[j];
        for row in &mut l[j + 1..] {
            for lane in 0..N {
                row[j][lane] *= pivot[lane];
            }
        }
    }
    (l, inv, definite)
}

/// `−H⁻¹ g` of `N` systems side by side (see [`factor_lanes`]): `L y = g`, then `Lᵀ x = y`,
/// lane by lane.
#[inline(always)]
fn solve_lanes<const N: usize>(
    h: &[Matrix6<f64>; N],
    g: &[Vector6<f64>; N],
) -> [Option<Vector6<f64>>; N] {
    let (l, inv, definite) = factor_lanes(h);
    let mut x = [[0.0f64; N]; 6];
    for (lane, g) in g.iter().enumerate() {
        for i in 0..6 {
            x[i][lane] = g[i];
        }
    }
    for i in 0..6 {
        for lane in 0..N {
            x[i][lane] *= inv[i][lane];
        }
        for k in i + 1..6 {
            for lane in 0..N {
                x[k][lane] -= x[i][lane] * l[k][i][lane];
            }
        }
    }
    for i in (0..6).rev() {
        let mut dot = [0.0f64; N];
        for k in i + 1..6 {
            for lane in 0..N {
                dot[lane] += l[k][i][lane] * x[k][lane];
            }
        }
        for lane in 0..N {
            x[i][lane] = (x[i][lane] - dot[lane]) * inv[i][lane];
        }
    }
    std::array::from_fn(|lane| definite[lane].then(|| -Vector6::from_fn(|i, _| x[i][lane])))
}

/// [`place_pose`] for several samples, [`SIDE_BY_SIDE`] at a time with their steps
/// interleaved (see [`pose_steps`]): `(j, start)` in, each placement to the bit as
/// [`place_pose`] gives it.
pub(crate) fn place_poses(
    problem: &Problem,
    robot: &Robot,
    starts: &[(usize, Pose)],
) -> Vec<Option<Pose>> {
    let mut placed = vec![None; starts.len()];
    // The poses still stepping, as (index in `starts`, sample, pose).
    let (mut active, mut still) = (Vec::new(), Vec::new());
    let (mut at, mut steps) = (Vec::new(), Vec::new());
    for (g, group) in starts.chunks(SIDE_BY_SIDE).enumerate() {
        active.clear();
        active.extend(
            group
                .iter()
                .enumerate()
                .map(|(k, &(j, pose))| (g * SIDE_BY_SIDE + k, j, pose)),
        );
        for _ in 0..8 {
            if active.is_empty() {
                break;
            }
            at.clear();
            at.extend(active.iter().map(|&(_, j, p)| (j, p)));
            pose_steps(problem, robot, &at, false, &mut steps);
            still.clear();
            for (&(k, j, pose), step) in active.iter().zip(&steps) {
                // A reading that cannot be evaluated or a singular system: not placed.
                let Ok(Some(step)) = step else { continue };
                let pose = pose.perturbed(step);
                if step.norm() < 1e-9 * (1.0 + pose.position.norm()) {
                    placed[k] = Some(pose);
                } else {
                    still.push((k, j, pose));
                }
            }
            std::mem::swap(&mut active, &mut still);
        }
    }
    placed
}

/// Forward kinematics from a nearby pose by plain Gauss–Newton on the readings: after a small
/// parameter step the last pose is within the quadratic basin, so this needs two or three
/// steps and no safeguards. `None` when it does not settle (the caller falls back to the
/// damped solver).
pub(crate) fn place_pose(problem: &Problem, robot: &Robot, j: usize, start: &Pose) -> Option<Pose> {
    let mut pose = *start;
    for _ in 0..8 {
        let step = pose_step(problem, robot, j, &pose, false).ok()??;
        pose = pose.perturbed(&step);
        // Quadratic convergence: the error after a step this small is far below rounding.
        if step.norm() < 1e-9 * (1.0 + pose.position.norm()) {
            return Some(pose);
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    /// A random `J Jᵀ`-like normal matrix of `rows` wires (singular below six), its scale
    /// spread over decades like a pose's position and orientation columns.
    fn normal_matrix(rng: &mut Rng, rows: usize) -> Matrix6<f64> {
        let scale = Vector6::from_fn(|_, _| 10f64.powf(rng.uniform(-3.0, 3.0)));
        let mut h = Matrix6::zeros();
        for _ in 0..rows {
            let row = Vector6::from_fn(|k, _| rng.normal() * scale[k]);
            h += row * row.transpose();
        }
        h
    }

    /// `h` in full from its lower triangle (all the factorisations read).
    fn symmetric(h: &Matrix6<f64>) -> Matrix6<f64> {
        Matrix6::from_fn(|r, c| if r >= c { h[(r, c)] } else { h[(c, r)] })
    }

    #[test]
    fn newton_step_solves_as_well_as_nalgebras_cholesky_and_refuses_alike() {
        let mut rng = Rng::new(16);
        let (mut solved, mut refused) = (0, 0);
        let mut worst = [0.0f64; 2];
        for k in 0..2000 {
            let rows = 4 + k % 8;
            let mut h = normal_matrix(&mut rng, rows);
            if k % 50 == 0 {
                // Indefinite: a negative pivot somewhere down the factorisation.
                h[(5, 5)] = -h[(5, 5)];
            }
            let g = Vector6::from_fn(|_, _| rng.normal());
            let ours = newton_step(&h, &g);
            let theirs = h.cholesky().map(|c| -c.solve(&g));
            match (ours, theirs) {
                (Some(a), Some(b)) => {
                    // The backward error ‖H x + g‖ / (‖H‖ ‖x‖ + ‖g‖): ours beside theirs.
                    let full = symmetric(&h);
                    let backward = |x: &Vector6<f64>| {
                        (full * x + g).norm() / (full.norm() * x.norm() + g.norm())
                    };
                    worst[0] = worst[0].max(backward(&a));
                    worst[1] = worst[1].max(backward(&b));
                    solved += 1;
                }
                (None, None) => refused += 1,
                // Fewer than six rows: singular, its last pivots are rounding, and their
                // sign is any rounding's (a pose seen by fewer than six wires).
                _ if rows < 6 => {}
                (a, b) => panic!("matrix {k}: ours {a:?}, nalgebra's {b:?}"),
            }
        }
        assert!(
            worst[0] <= 1e-15 && worst[0] <= 4.0 * worst[1],
            "backward errors {worst:?}"
        );
        // Both outcomes were exercised: positive definite and not.
        assert!(
            solved > 1000 && refused > 100,
            "{solved} solved, {refused} refused"
        );
    }

    #[test]
    fn the_interleaved_steps_are_each_one_alone_to_the_bit() {
        let mut rng = Rng::new(18);
        for k in 0..500 {
            let mut h: [Matrix6<f64>; SIDE_BY_SIDE] =
                std::array::from_fn(|lane| normal_matrix(&mut rng, 4 + (k + lane) % 8));
            if k % 7 == 0 {
                h[k % SIDE_BY_SIDE][(4, 4)] = -1.0;
            }
            let g: [Vector6<f64>; SIDE_BY_SIDE] =
                std::array::from_fn(|_| Vector6::from_fn(|_, _| rng.normal()));
            let together = newton_steps(&h, &g);
            for lane in 0..SIDE_BY_SIDE {
                let alone = newton_step(&h[lane], &g[lane]);
                assert_eq!(
                    together[lane].map(|v| v.map(f64::to_bits)),
                    alone.map(|v| v.map(f64::to_bits)),
                    "set {k}, lane {lane}"
                );
            }
        }
    }

    #[test]
    fn poses_placed_and_stepped_side_by_side_are_each_alone_to_the_bit() {
        // The readings' own robot (noise 1 mm): Gauss–Newton settles in a few steps.
        let (problem, est) = crate::calib::normal::tests::lab_problem();
        let mut rng = Rng::new(19);
        // Starts a few millimetres and milliradians off, some far off (a metre: more steps
        // than the others in their group, or none that settle).
        let starts: Vec<(usize, Pose)> = est
            .poses
            .iter()
            .enumerate()
            .map(|(j, p)| {
                let size = if j % 37 == 0 { 1.0 } else { 3e-3 };
                (
                    j,
                    p.perturbed(&Vector6::from_fn(|_, _| rng.normal() * size)),
                )
            })
            .collect();
        let together = place_poses(&problem, &problem.nominal, &starts);
        let bits = |p: &Option<Pose>| {
            p.map(|p| {
                let r = p.rotation.matrix().map(f64::to_bits);
                (p.position.map(f64::to_bits), r)
            })
        };
        let mut placed = 0;
        for (&(j, start), together) in starts.iter().zip(&together) {
            let alone = place_pose(&problem, &problem.nominal, j, &start);
            assert_eq!(bits(together), bits(&alone), "sample {j}");
            placed += usize::from(alone.is_some());
        }
        assert!(placed > 250, "{placed} placed");
        // Every group size, and a pose whose readings cannot be evaluated (the platform on a
        // wire's anchor) among others.
        let mut odd = starts.clone();
        let wire = &problem.nominal.wires[0];
        odd[5].1.position = wire.anchor - odd[5].1.rotation * wire.attachment;
        let step_bits = |s: &Result<Option<Vector6<f64>>, KinematicsError>| {
            s.as_ref()
                .map(|s| s.map(|v| v.map(f64::to_bits)))
                .map_err(|e| e.to_string())
        };
        for with_prior in [false, true] {
            for size in 1..=SIDE_BY_SIDE {
                let mut steps = Vec::new();
                let mut failed = 0;
                for group in odd.chunks(size) {
                    pose_steps(&problem, &problem.nominal, group, with_prior, &mut steps);
                    for ((j, pose), step) in group.iter().zip(&steps) {
                        let alone = pose_step(&problem, &problem.nominal, *j, pose, with_prior);
                        assert_eq!(step_bits(step), step_bits(&alone), "sample {j}");
                        failed += usize::from(alone.is_err());
                    }
                }
                assert_eq!(failed, 1, "the pose on the anchor fails");
            }
        }
    }

    #[test]
    fn cholesky_inverse_inverts_as_well_as_nalgebras_and_refuses_alike() {
        let mut rng = Rng::new(17);
        let (mut inverted, mut refused) = (0, 0);
        // ‖H X − I‖ summed over the matrices, ours and nalgebra's (it grows with the
        // condition number, up to 1e12 here, for any inverse).
        let mut residual = [0.0f64; 2];
        for k in 0..2000 {
            let rows = 4 + k % 8;
            let mut h = normal_matrix(&mut rng, rows);
            if k % 50 == 0 {
                h[(5, 5)] = -h[(5, 5)];
            }
            let ours = cholesky_inverse(&h);
            let theirs = h.cholesky().map(|c| c.inverse());
            match (ours, theirs) {
                (Some(a), Some(b)) if rows >= 6 => {
                    let full = symmetric(&h);
                    residual[0] += (full * a - Matrix6::identity()).norm();
                    residual[1] += (full * b - Matrix6::identity()).norm();
                    inverted += 1;
                }
                (None, None) => refused += 1,
                // Singular (see the test above): either outcome.
                _ if rows < 6 => {}
                (a, b) => panic!("matrix {k}: ours {a:?}, nalgebra's {b:?}"),
            }
        }
        assert!(residual[0] <= 2.0 * residual[1], "residuals {residual:?}");
        assert!(
            inverted > 1000 && refused > 100,
            "{inverted} inverted, {refused} refused"
        );
    }
}
