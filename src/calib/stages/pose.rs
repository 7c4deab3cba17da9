//! Algorithm 2 (the paper's pose-error calibration): per-pose corrections through the wire
//! Jacobian with the external measurement as a prior, alternating with parameter re-fits.

use nalgebra::Vector6;

use super::{StageRun, linearised_params_cost, params_cost_of};
use crate::calib::covariance::{Information, taken_at};
use crate::calib::error::{CalibError, kin_error};
use crate::calib::normal::{parameter_system, solve_psd};
use crate::calib::parallel;
use crate::calib::params;
use crate::calib::pose_fit::{pose_step, pose_step_from_rows, pose_step_with_residuals};
use crate::calib::problem::{self, Estimate, Problem, READING_WORK, Residuals};

/// The external-pose part of the cost.
fn pose_prior_cost(problem: &Problem, est: &Estimate) -> f64 {
    est.poses
        .iter()
        .enumerate()
        .filter_map(|(j, p)| problem::pose_prior(problem, j, p))
        .map(|pp| pp.cost(&problem.loss))
        .sum()
}

/// Gauss–Newton steps per pose and alternation of Algorithm 2.
const POSE_STEPS: usize = 3;

/// The first Gauss–Newton step of every pose at `est` (`None` where its normal matrix is
/// singular) and the reading residuals (m) there. The residuals price `est`; the steps,
/// if `est` is kept, start the next round of pose corrections, so the readings are
/// evaluated once for both (the same arithmetic as [`pose_step`] and `problem::residuals`).
fn first_steps(problem: &Problem, est: &Estimate) -> Result<FirstSteps, CalibError> {
    let n = problem.wires();
    let per_sample = |j: usize| {
        let mut res = vec![0.0; n];
        pose_step_with_residuals(problem, &est.robot, j, &est.poses[j], true, |i, r| {
            res[i] = r
        })
        .map(|step| (step, res))
        .map_err(|e| kin_error(problem, (j, e)))
    };
    // The first failing sample's error, as a sequential loop would give it.
    let per_sample: Vec<_> = parallel::map(problem.samples.len(), n * READING_WORK, per_sample)
        .into_iter()
        .collect::<Result<_, _>>()?;
    let (steps, res) = per_sample.into_iter().unzip();
    Ok(FirstSteps { steps, res })
}

/// [`first_steps`]' steps at `est` from its linearisation `lin` (no residuals: the
/// linearisation has priced `est` already).
fn steps_from(problem: &Problem, est: &Estimate, lin: &problem::Linearisation) -> FirstSteps {
    let n = problem.wires().max(1);
    let steps = lin
        .rows
        .chunks(n)
        .enumerate()
        .map(|(j, rows)| pose_step_from_rows(problem, j, &est.poses[j], rows))
        .collect();
    FirstSteps {
        steps,
        res: Vec::new(),
    }
}

struct FirstSteps {
    steps: Vec<Option<Vector6<f64>>>,
    res: Residuals,
}

/// Refine one pose by Gauss–Newton on its readings and its external measurement (the prior),
/// parameters held: the paper's per-pose correction through the wire Jacobian. `first` is
/// the first step when it is already known (see [`first_steps`]).
fn refine_pose(
    problem: &Problem,
    est: &mut Estimate,
    j: usize,
    first: Option<Option<Vector6<f64>>>,
) -> Result<(), CalibError> {
    let mut first = first;
    for _ in 0..POSE_STEPS {
        let step = match first.take() {
            Some(step) => step,
            None => pose_step(problem, &est.robot, j, &est.poses[j], true)
                .map_err(|e| kin_error(problem, (j, e)))?,
        };
        let Some(step) = step else {
            return Ok(());
        };
        est.poses[j] = est.poses[j].perturbed(&step);
        if step.norm() < 1e-12 {
            break;
        }
    }
    Ok(())
}

/// Each pose is corrected through the wire Jacobian with its measurement as a prior (six
/// unknowns per pose), alternating with parameter re-fits, to convergence.
pub(super) fn run(
    run: &mut StageRun,
    est: &mut Estimate,
    cache: &mut Option<Information>,
) -> Result<(), CalibError> {
    let problem = run.problem;
    let all = vec![true; problem.samples.len()];
    let mut first = Some(first_steps(problem, est)?);
    let mut cost = problem::cost_of_residuals(
        problem,
        est,
        &first.as_ref().expect("just computed").res,
        true,
    );
    // Each iteration's linearisation is taken into the rows of the last one.
    let mut spare = None;
    // Whether `spare` is the linearisation of `est` as it stands (its re-fit was refused).
    let mut spare_is_est = false;
    for iteration in 1..=run.options.max_iterations {
        let steps = first.take().map(|f| f.steps);
        for j in 0..problem.samples.len() {
            refine_pose(problem, est, j, steps.as_ref().map(|s| s[j]))?;
        }
        let lin = problem::linearise_reusing(problem, est, spare.take())
            .map_err(|e| kin_error(problem, e))?;
        let (h, b) = parameter_system(problem, &lin, |_| true);
        let (step, _) = solve_psd(&h, &(-b));
        let mut trial = est.clone();
        params::apply(&mut trial.robot, &problem.layout, step.as_slice());
        // Keep the re-fit only if it helps with the poses as they are (it always should for
        // a Gauss–Newton step on a convex sub-problem; this guards the nonlinearity).
        // The poses have not moved since the linearisation: its residuals price them. The
        // re-fit is priced by the residuals its first pose steps come with.
        let current = linearised_params_cost(problem, est, &lin, &all);
        let mut at_trial = first_steps(problem, &trial)?;
        let refit = params_cost_of(problem, &trial, &all, std::mem::take(&mut at_trial.res));
        spare_is_est = refit.0 > current.0;
        let (readings_cost, res) = if !spare_is_est {
            *est = trial;
            first = Some(at_trial);
            refit
        } else {
            // The next round of pose corrections starts where this linearisation was
            // taken: its rows give the first steps.
            first = Some(steps_from(problem, est, &lin));
            current
        };
        spare = Some(lin);
        let new_cost = readings_cost + pose_prior_cost(problem, est);
        let step_norm = step.norm();
        let stalled = cost - new_cost <= run.options.tolerances.pose_stall * cost;
        let done = run.converged(cost, new_cost, step_norm) || stalled;
        cost = new_cost;
        if run.iterated(iteration, new_cost, step_norm, &res, done) {
            break;
        }
    }
    // A stage that ends on a refused re-fit ends where its last linearisation was taken:
    // that is the information it ends with.
    if spare_is_est && let Some(lin) = spare {
        taken_at(problem, est, lin, cache);
    }
    Ok(())
}
