//! The joint estimator: one weighted, robust nonlinear least-squares problem over the free
//! parameters and all poses (DESIGN.md §4).

use super::StageRun;
use crate::calib::bounded::{StepBounds, bounded_step};
use crate::calib::covariance::{Information, linearised_at};
use crate::calib::error::{CalibError, kin_error};
use crate::calib::normal::{back_substitute, solve_psd_in};
use crate::calib::params;
use crate::calib::problem::{self, Estimate};
use nalgebra::DMatrix;

/// The joint estimator: Levenberg–Marquardt over all free parameters and all poses at once,
/// pose blocks eliminated by Schur complement, robust loss by reweighting, bounds by a QP.
///
/// The damping acts on the reduced system only: the pose blocks are always well
/// conditioned (six or more wires per pose), so each pose step is the exact minimiser for
/// its parameter step, and a rejected step costs a Cholesky factorisation rather than a new
/// elimination. The damping follows the gain ratio (Nielsen's rule).
pub(super) fn run(
    run: &mut StageRun,
    est: &mut Estimate,
    cache: &mut Option<Information>,
) -> Result<(), CalibError> {
    let problem = run.problem;
    let options = run.options;
    // The starting cost from the residuals of the linearisation the first iteration needs
    // anyway (the same arithmetic as `problem::cost`, so the same value to the bit): the
    // readings are not evaluated twice at the start.
    let mut cost = {
        let info = linearised_at(problem, est, cache).map_err(|e| kin_error(problem, e))?;
        let res = info.lin.residuals(problem.wires());
        problem::cost_of_residuals(problem, est, &res, true)
    };
    let mut lambda = options.damping.initial;
    let mut nu = 2.0;
    let mut qp_steps = 0;
    // The last iteration's decrease, if its step was the plain Gauss–Newton one (accepted at
    // the first try, inside the bounds): only such decreases say how fast the fit converges.
    let mut last_decrease: Option<f64> = None;
    // The damped system and its factor, kept from try to try and iteration to iteration: a
    // fresh pair at 32 wires is 800 kB faulted in page by page, a millisecond each time.
    let (mut damped, mut factor) = (DMatrix::zeros(0, 0), DMatrix::zeros(0, 0));
    for iteration in 1..=options.max_iterations {
        let info = linearised_at(problem, est, cache).map_err(|e| kin_error(problem, e))?;
        let (lin, red) = (&info.lin, &info.red);
        let dev = problem.deviation(&est.robot);
        let bounds = StepBounds::from_deviation(&problem.bounds, &dev);
        let mut accepted = None;
        // Whether the step accepted is the first one tried, not held by the bounds.
        let mut plain_step = true;
        let mut unmoved = false;
        let tolerance = options.tolerances.joint_chi2.max(1e-12 * cost);
        for _ in 0..options.damping.tries {
            if damped.shape() == red.s.shape() {
                damped.copy_from(&red.s);
            } else {
                damped = red.s.clone();
            }
            for k in 0..damped.nrows() {
                damped[(k, k)] += lambda * red.s[(k, k)].max(1e-9);
            }
            let (mut step, _) = solve_psd_in(&damped, &(-&red.b), &mut factor);
            if !bounds.is_empty() && !bounds.satisfied_by(&step) {
                match bounded_step(&damped, &red.b, &bounds) {
                    Some(s) => step = s,
                    None => bounds.clip(&mut step),
                }
                qp_steps += 1;
                plain_step = false;
            }
            // The Gauss–Newton model's decrease of the cost Σz² for this step.
            let predicted = -2.0 * red.b.dot(&step) - (&red.s * &step).dot(&step);
            // Converged where it is when even the model's best step, the undamped one, would
            // lower the cost by less than the tolerance (a damped step lowers it less than
            // that one, a bounded one no more): taking it would move the estimate by a tiny
            // fraction of its 1σ, and cost an evaluation of every reading and a step of every
            // pose. The information just taken is then the one at the estimate. With a
            // robust loss the model is the reweighted one, which lies above the robust cost
            // (the weights majorise it): the step would lower the cost by at least this
            // much, and near the optimum by about as much, as the old test of the decrease
            // taken (`decrease <= tolerance`) allowed. Never at the first iteration: every
            // stage, and every round of the noise's reweighting, takes one step.
            if iteration > 1 && plain_step && predicted <= tolerance {
                let (best, _) = solve_psd_in(&red.s, &(-&red.b), &mut factor);
                if -2.0 * red.b.dot(&best) - (&red.s * &best).dot(&best) <= tolerance {
                    unmoved = true;
                    break;
                }
            }
            let pose_steps = back_substitute(problem, lin, red, &step);
            let mut trial = est.clone();
            params::apply(&mut trial.robot, &problem.layout, step.as_slice());
            for (p, d) in trial.poses.iter_mut().zip(&pose_steps) {
                *p = p.perturbed(d);
            }
            match problem::evaluate(problem, &trial, true) {
                Ok((c, res)) if c < cost || (c == cost && predicted <= 0.0) => {
                    let rho = if predicted > 0.0 {
                        (cost - c) / predicted
                    } else {
                        1.0
                    };
                    lambda *= (1.0 / 3.0f64).max(1.0 - (2.0 * rho - 1.0).powi(3));
                    lambda = lambda.max(1e-15);
                    nu = 2.0;
                    accepted = Some((trial, c, step.norm(), res, predicted));
                    break;
                }
                _ => {
                    lambda *= nu;
                    nu *= 2.0;
                    plain_step = false;
                }
            }
        }
        if unmoved {
            run.converged_unmoved();
            break;
        }
        let Some((next, new_cost, step_norm, res, predicted)) = accepted else {
            run.no_improvement();
            break;
        };
        *est = next;
        let t = &options.tolerances;
        let decrease = cost - new_cost;
        // A robust loss's reweighting converges linearly: near the optimum each iteration
        // lowers the cost by about the same share `r` of the last one's decrease, and the
        // decreases still to come sum to `d r / (1 − r)`. When that is below the tolerance,
        // the estimate is as settled as the rule below asks; the decrease itself must be
        // small already (a step of a few tenths of a 1σ at most), and both it and the last
        // come from plain steps (a damped or bounded step shrinks for other reasons). One
        // decrease says nothing of the rate. Gauss–Newton's decreases shrink faster than
        // geometrically, so the rule holds for plain least squares too (on the problems
        // measured it never decides there). The Huber loss takes an iteration fewer.
        let settling = plain_step
            && last_decrease.is_some_and(|last| {
                let rate = decrease / last;
                decrease <= SETTLING * tolerance
                    && rate < 1.0
                    && decrease * rate / (1.0 - rate) <= tolerance
            });
        let done = step_norm < t.step || decrease <= tolerance || settling || run.exact(new_cost);
        last_decrease = plain_step.then_some(decrease);
        cost = new_cost;
        // A last step the data cannot tell from none (the model's decrease below the
        // tolerance, or below `SETTLING` tolerances once the reweighting settles) leaves the
        // information where it was taken standing for the estimate it reached: the 1σ and
        // the noise estimate then do not linearise and reduce the whole problem once more
        // (a quarter of the stage at 1000 poses) for a difference far below their own
        // uncertainty (`Information::stands_for`).
        if done
            && (predicted <= t.joint_chi2 || settling && predicted <= SETTLING * t.joint_chi2)
            && let Some(info) = cache.as_mut()
        {
            info.stands_for(problem, est, &res);
        }
        if run.iterated(iteration, new_cost, step_norm, &res, done) {
            break;
        }
    }
    if qp_steps > 0 {
        run.report
            .notes
            .push(format!("{qp_steps} steps held inside the bounds (QP)"));
    }
    Ok(())
}

/// How many tolerances an iteration's decrease may be for the estimate to count as in its
/// final approach: its step a few tenths of a 1σ at most (a decrease of `d` is a step of
/// about `√d` σ along the parameters it moves).
const SETTLING: f64 = 100.0;
