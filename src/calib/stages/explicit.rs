//! Algorithm 1 (the paper's explicit calibration): poses held at their external
//! measurements, iterated linear regression of the parameters.

use super::{StageRun, linearised_params_cost};
use crate::calib::covariance::{Information, linearised_at, taken_at};
use crate::calib::error::{CalibError, kin_error};
use crate::calib::normal::{parameter_system, solve_psd};
use crate::calib::params;
use crate::calib::problem::{self, Estimate};
use crate::calib::report::Termination;

/// The poses are held at their external measurements and the parameters are fitted by
/// iterated linear regression on the reading residuals through the sensitivity model.
/// Samples without an external pose take no part.
pub(super) fn run(
    run: &mut StageRun,
    est: &mut Estimate,
    cache: &mut Option<Information>,
) -> Result<(), CalibError> {
    let problem = run.problem;
    let with_external: Vec<bool> = problem
        .samples
        .iter()
        .map(|s| s.external.is_some())
        .collect();
    if !with_external.iter().any(|&e| e) {
        run.report.samples_used = 0;
        run.report.termination = Termination::Skipped;
        run.report
            .notes
            .push("skipped: no sample has an external pose measurement to hold".into());
        return Ok(());
    }
    let mut moved = false;
    for (j, s) in problem.samples.iter().enumerate() {
        if let Some(e) = &s.external {
            moved |= est.poses[j] != e.pose;
            est.poses[j] = e.pose;
        }
    }
    run.report.samples_used = with_external.iter().filter(|&&e| e).count();
    if run.report.samples_used < problem.samples.len() {
        run.report.notes.push(format!(
            "{} samples without an external pose left out",
            problem.samples.len() - run.report.samples_used
        ));
    }
    // Each estimate is linearised once: the linearisation prices it and gives the next step.
    // Each linearisation is taken into the rows of the one before (no longer needed once
    // its step is solved).
    let linearise = |est: &Estimate, spare| {
        problem::linearise_reusing(problem, est, spare).map_err(|e| kin_error(problem, e))
    };
    // Every stage starts where the information cache stands (the solve fills it at the
    // start, each stage at its end): unless the poses moved to their measurements, its
    // linearisation is this estimate's.
    let mut lin = match cache {
        Some(_) if !moved => linearised_at(problem, est, cache)
            .map_err(|e| kin_error(problem, e))?
            .lin
            .clone(),
        _ => linearise(est, None)?,
    };
    let mut cost = linearised_params_cost(problem, est, &lin, &with_external).0;
    for iteration in 1..=run.options.max_iterations {
        let (h, b) = parameter_system(problem, &lin, |j| with_external[j]);
        let (step, singular) = solve_psd(&h, &(-b));
        if singular && iteration == 1 {
            run.report
                .notes
                .push("regression matrix singular: minimum-norm steps".into());
        }
        // Every step is taken (the regression has no line search): the estimate moves.
        params::apply(&mut est.robot, &problem.layout, step.as_slice());
        lin = linearise(est, Some(lin))?;
        let (new_cost, res) = linearised_params_cost(problem, est, &lin, &with_external);
        let step_norm = step.norm();
        let done = run.converged(cost, new_cost, step_norm);
        cost = new_cost;
        if run.iterated(iteration, new_cost, step_norm, &res, done) {
            break;
        }
    }
    // The last linearisation is the final estimate's (its trial was kept): it is the
    // information the stage ends with.
    taken_at(problem, est, lin, cache);
    Ok(())
}
