//! Algorithm 2 (the paper's pose-error calibration): per-pose corrections through the wire
//! Jacobian with the external measurement as a prior, alternating with parameter re-fits.

use nalgebra::Vector6;

use super::{StageRun, linearised_cost};
use crate::calib::covariance::{Information, linearisation_at, taken_at};
use crate::calib::error::{CalibError, kin_error};
use crate::calib::normal::{parameter_system, solve_psd};
use crate::calib::params;
use crate::calib::pose_fit::{SIDE_BY_SIDE, pose_step_from_rows, pose_steps};
use crate::calib::problem::{self, Estimate, Problem};

/// The external-pose part of the cost at the estimate `lin` was taken at, from its pose
/// priors (the priors at the estimate's poses, in sample order: the same sum).
fn pose_prior_cost(problem: &Problem, lin: &problem::Linearisation) -> f64 {
    lin.pose_priors
        .iter()
        .flatten()
        .map(|pp| pp.cost(&problem.loss))
        .sum()
}

/// Gauss–Newton steps per pose and alternation of Algorithm 2.
const POSE_STEPS: usize = 3;

/// The first Gauss–Newton step of every pose (`None` where its normal matrix is singular)
/// at the estimate `lin` was taken at, from its rows and pose priors: [`pose_step`] with the
/// prior, to the bit, without evaluating the readings again.
fn steps_from(problem: &Problem, lin: &problem::Linearisation) -> Vec<Option<Vector6<f64>>> {
    let n = problem.wires().max(1);
    lin.rows
        .chunks(n)
        .zip(&lin.pose_priors)
        .map(|(rows, prior)| pose_step_from_rows(rows, prior.as_ref()))
        .collect()
}

/// Refine every pose by Gauss–Newton on its readings and its external measurement (the
/// prior), parameters held: the paper's per-pose correction through the wire Jacobian, up to
/// [`POSE_STEPS`] steps a pose. `first` holds each pose's first step when it is already known
/// (see [`steps_from`]). The poses go [`SIDE_BY_SIDE`] at a time with their steps
/// interleaved; each pose takes the steps it would take alone, to the bit, and a pose whose
/// readings cannot be evaluated fails the stage (the first such pose in sample order; the
/// other poses of its group have been refined by then, which nobody sees: the stage's
/// estimate is dropped with its error).
fn refine_poses(
    problem: &Problem,
    est: &mut Estimate,
    first: Option<Vec<Option<Vector6<f64>>>>,
) -> Result<(), CalibError> {
    let samples = problem.samples.len();
    for group in (0..samples).step_by(SIDE_BY_SIDE) {
        // The poses still stepping, and the first failure of each.
        let mut active: Vec<usize> = (group..(group + SIDE_BY_SIDE).min(samples)).collect();
        let mut failed: Vec<Option<crate::model::KinematicsError>> = vec![None; active.len()];
        let (mut at, mut computed) = (Vec::new(), Vec::new());
        for s in 0..POSE_STEPS {
            if active.is_empty() {
                break;
            }
            let known = s == 0 && first.is_some();
            if !known {
                at.clear();
                at.extend(active.iter().map(|&j| (j, est.poses[j])));
                pose_steps(problem, &est.robot, &at, true, &mut computed);
            }
            let mut still = Vec::with_capacity(active.len());
            for (k, &j) in active.iter().enumerate() {
                let step = if known {
                    first.as_ref().and_then(|f| f[j])
                } else {
                    match &computed[k] {
                        Ok(step) => *step,
                        Err(e) => {
                            failed[j - group] = Some(e.clone());
                            continue;
                        }
                    }
                };
                let Some(step) = step else { continue };
                est.poses[j] = est.poses[j].perturbed(&step);
                // Settled; a NaN step goes on, as it did alone.
                if step.norm() < 1e-12 {
                    continue;
                }
                still.push(j);
            }
            active = still;
        }
        if let Some((k, e)) = failed
            .into_iter()
            .enumerate()
            .find_map(|(k, e)| e.map(|e| (k, e)))
        {
            return Err(kin_error(problem, (group + k, e)));
        }
    }
    Ok(())
}

/// Each pose is corrected through the wire Jacobian with its measurement as a prior (six
/// unknowns per pose), alternating with parameter re-fits, to convergence.
///
/// Every estimate is linearised once: its linearisation prices it, gives the first steps
/// of the next round of pose corrections if it is kept (a re-fit is linearised as it is
/// priced), and, for the final estimate, is the information the stage ends with. The
/// estimate the stage starts from is the information cache's (the stage before ended
/// there).
pub(super) fn run(
    run: &mut StageRun,
    est: &mut Estimate,
    cache: &mut Option<Information>,
) -> Result<(), CalibError> {
    let problem = run.problem;
    let all = vec![true; problem.samples.len()];
    let linearise = |est: &Estimate, spare| {
        problem::linearise_reusing(problem, est, spare).map_err(|e| kin_error(problem, e))
    };
    // `at_est`: the linearisation of `est` as it stands.
    let mut at_est = linearisation_at(problem, est, cache).map_err(|e| kin_error(problem, e))?;
    let mut cost =
        problem::cost_of_residuals(problem, est, &at_est.residuals(problem.wires()), true);
    let mut first = Some(steps_from(problem, &at_est));
    // The rows of a linearisation no longer needed, for the next one.
    let mut spare = None;
    for iteration in 1..=run.options.max_iterations {
        refine_poses(problem, est, first.take())?;
        let lin = linearise(est, spare.take())?;
        let (h, b) = parameter_system(problem, &lin, |_| true);
        let (step, _) = solve_psd(&h, &(-b));
        let mut trial = est.clone();
        params::apply(&mut trial.robot, &problem.layout, step.as_slice());
        // Keep the re-fit only if it helps with the poses as they are (it always should for
        // a Gauss–Newton step on a convex sub-problem; this guards the nonlinearity).
        // The poses have not moved since the linearisation: its residuals price them. The
        // re-fit is priced by its own linearisation.
        let current = linearised_cost(problem, est, &lin, &all);
        let at_trial = linearise(&trial, Some(std::mem::replace(&mut at_est, lin)))?;
        let refit = linearised_cost(problem, &trial, &at_trial, &all);
        let readings_cost = if refit <= current {
            *est = trial;
            spare = Some(std::mem::replace(&mut at_est, at_trial));
            refit
        } else {
            // The next round of pose corrections starts where this iteration's
            // linearisation was taken (`at_est` now).
            spare = Some(at_trial);
            current
        };
        let res = at_est.residuals(problem.wires());
        first = Some(steps_from(problem, &at_est));
        let new_cost = readings_cost + pose_prior_cost(problem, &at_est);
        let step_norm = step.norm();
        let stalled = cost - new_cost <= run.options.tolerances.pose_stall * cost;
        let done = run.converged(cost, new_cost, step_norm) || stalled;
        cost = new_cost;
        if run.iterated(iteration, new_cost, step_norm, &res, done) {
            break;
        }
    }
    taken_at(problem, est, at_est, cache);
    Ok(())
}
