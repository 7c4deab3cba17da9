//! Algorithm 3 (the paper's self-calibration): the kinematic loop closures between the
//! wires, poses from forward kinematics; external poses only fix a free world frame.

use super::StageRun;
use crate::calib::error::{CalibError, kin_error};
use crate::calib::gauge::{align_to_external, gauge, gauge_basis, gauge_rotations, project_out};
use nalgebra::{DVector, Vector6};

use crate::calib::normal::{back_substitute, reduce_reusing, solve_psd};
use crate::calib::params;
use crate::calib::pose_fit::{SIDE_BY_SIDE, fk_pose, place_poses};
use crate::calib::problem::{self, Estimate, Linearisation, Problem, Residuals};
use crate::calib::report::Gauge;
use crate::model::{Pose, Robot};

/// Self-calibration through the kinematic loop closures. The poses come from
/// forward kinematics with the current parameters, so the only information left in the
/// readings is what no pose can explain — the closure of the loops anchor → cable → platform
/// → cable → anchor between the wires (the paper's n(n−1)/2 pairwise closures per pose are
/// combinations of it). Parameters are fitted to it with the poses eliminated; external
/// measurements only fix the world frame afterwards.
pub(super) fn run(run: &mut StageRun, est: &mut Estimate) -> Result<(), CalibError> {
    let problem = run.problem;
    let mut failed: Vec<String> = Vec::new();
    let starts: Vec<(usize, Pose)> = est.poses.iter().copied().enumerate().collect();
    let placements = place_poses(problem, &est.robot, &starts);
    for (j, placement) in placements.into_iter().enumerate() {
        match placed_or_not(problem, &est.robot, j, &est.poses[j], placement) {
            Ok(p) => est.poses[j] = p,
            Err(reason) => failed.push(format!("{}: {reason}", problem.samples[j].id)),
        }
    }
    // The first iteration's linearisation prices the placed poses too; every later one is
    // the accepted trial's, taken as it was priced.
    let mut lin =
        problem::linearise_reusing(problem, est, None).map_err(|e| kin_error(problem, e))?;
    let mut cost = problem::cost_of_residuals(problem, est, &lin.residuals(problem.wires()), false);
    let free_gauge = matches!(gauge(problem), Ok(Gauge::ExternalPoses { .. }));
    // The trials' rows and each reduction reuse the buffers of the last ones.
    let (mut spare_lin, mut spare_red) = (None, None);
    for iteration in 1..=run.options.max_iterations {
        let red = reduce_reusing(problem, &lin, 0.0, false, spare_red.take());
        // Along the gauge directions the loop closures carry no information at all: keep the
        // steps out of them, and let the external poses fix the frame at the end.
        // The basis follows the current anchors: a stale one would cut off real directions.
        let basis = if free_gauge {
            gauge_basis(problem, &est.robot)
        } else {
            None
        };
        let (h, r) = project_out(&red.s, &(-&red.b), basis.as_ref());
        let (step, _) = solve_psd(&h, &r);
        // Each pose's first-order response to the step (the reduction's back-substitution):
        // a trial places its poses from there, which leaves each placement the step's
        // second-order part to find (one Gauss–Newton step fewer, it converges to the same
        // tolerance). Linear in the step's scale: `at_zero + scale · (full − at_zero)`.
        let at_zero = back_substitute(problem, &lin, &red, &DVector::zeros(step.len()));
        let full = back_substitute(problem, &lin, &red, &step);
        // Halve the step until the loop closures improve (the linearisation can overshoot
        // far from the truth).
        let mut scale = 1.0;
        let mut accepted = None;
        for _ in 0..20 {
            let mut trial = est.clone();
            params::apply(
                &mut trial.robot,
                &problem.layout,
                (&step * scale).as_slice(),
            );
            let predicted = |j: usize| at_zero[j] + (full[j] - at_zero[j]) * scale;
            if let Some((c, res, lin)) =
                placed_and_priced(problem, &mut trial, &predicted, cost, &mut spare_lin)
            {
                accepted = Some((trial, c, res, lin));
                break;
            }
            scale *= 0.5;
        }
        let step_norm = step.norm() * scale;
        spare_red = Some(red);
        let Some((next, new_cost, res, next_lin)) = accepted else {
            run.no_improvement();
            run.report
                .notes
                .push("no further improvement of the loop closures".into());
            break;
        };
        *est = next;
        // This iteration's linearisation lends its rows to the next one's trials.
        spare_lin = Some(std::mem::replace(&mut lin, next_lin));
        let done = run.converged(cost, new_cost, step_norm);
        cost = new_cost;
        if run.iterated(iteration, new_cost, step_norm, &res, done) {
            break;
        }
    }
    if !failed.is_empty() {
        failed.sort();
        failed.dedup();
        run.report.notes.push(format!(
            "forward kinematics failed for {}",
            failed.join(", ")
        ));
    }
    // The frame is the external poses' to fix only when it is free: with every anchor free.
    // Anchors held at nominal fix it themselves, and moving them would change them.
    let anchors_free = problem
        .layout
        .free
        .iter()
        .all(|f| (0..3).all(|l| f.contains(&l)));
    let rotations = gauge_rotations(problem, &est.robot);
    let alignment = if anchors_free {
        align_to_external(problem, est, &rotations)
    } else {
        None
    };
    if let Some(t) = alignment {
        problem::transform_world(est, &t);
        run.report.notes.push(match rotations.len() {
            3 => "world frame aligned to the external pose measurements".into(),
            1 => "world frame shifted and turned about the common pulley axis onto the external pose measurements (its tilt is fixed by the pulley axes)".into(),
            _ => "world frame shifted onto the external pose measurements (its orientation is fixed by the pulley axes)".into(),
        });
    }
    Ok(())
}

/// Sample `j`'s pose on `robot` from `start`: its Gauss–Newton `placement` ([`place_poses`])
/// or, where that did not settle, forward kinematics.
fn placed_or_not(
    problem: &Problem,
    robot: &Robot,
    j: usize,
    start: &Pose,
    placement: Option<Pose>,
) -> Result<Pose, String> {
    placement
        .or_else(|| fk_pose(problem, robot, j, Some(start)).ok())
        .ok_or_else(|| "forward kinematics cannot place this pose".to_owned())
}

/// Place every pose of `trial` (a pose that cannot be placed keeps its place) and price the
/// trial: its cost, reading residuals and linearisation if the cost is at most `cost`, else
/// `None`. Every term of the cost is non-negative, so once the readings of the poses placed
/// so far cost more than `cost` the trial is refused without placing the rest (the same
/// decision as pricing it whole: a sum in the same order only grows). The readings are
/// linearised as they are priced: an accepted trial is the next iteration's estimate, and
/// its linearisation there would evaluate the same readings again (`spare` lends its rows).
fn placed_and_priced(
    problem: &Problem,
    trial: &mut Estimate,
    predicted: &dyn Fn(usize) -> Vector6<f64>,
    cost: f64,
    spare: &mut Option<Linearisation>,
) -> Option<(f64, Residuals, Linearisation)> {
    let n = problem.wires();
    let mut rows = spare.take().map(|l| l.rows).unwrap_or_default();
    rows.clear();
    rows.resize(problem.samples.len() * n, problem::EMPTY_ROW);
    let mut res = Vec::with_capacity(problem.samples.len());
    let mut so_far = 0.0;
    let mut refused = false;
    // The poses are placed a few side by side (their Gauss–Newton steps interleave), then
    // priced one by one in order.
    let mut group = Vec::with_capacity(SIDE_BY_SIDE);
    'groups: for (g, outs) in rows.chunks_mut(n.max(1) * SIDE_BY_SIDE).enumerate() {
        let first = g * SIDE_BY_SIDE;
        group.clear();
        group.extend(
            (first..first + outs.len() / n.max(1))
                .map(|j| (j, trial.poses[j].perturbed(&predicted(j)))),
        );
        let placements = place_poses(problem, &trial.robot, &group);
        for ((&(j, start), placement), out) in
            group.iter().zip(placements).zip(outs.chunks_mut(n.max(1)))
        {
            if let Ok(p) = placed_or_not(problem, &trial.robot, j, &start, placement) {
                trial.poses[j] = p;
            }
            if problem::linearise_sample(problem, trial, j, out).is_err() {
                refused = true;
                break 'groups;
            }
            // The terms of `problem::cost_of_residuals`, in its order.
            for (i, row) in out.iter().enumerate() {
                so_far += problem.loss.cost(row.residual / problem.length_sigma[i]);
            }
            if so_far > cost {
                refused = true;
                break 'groups;
            }
            res.push(out.iter().map(|row| row.residual).collect());
        }
    }
    if !refused {
        // `problem::cost_of_residuals` without pose priors: the readings' terms are
        // `so_far`, summed in its order.
        let c = problem::plus_param_priors(problem, trial, so_far);
        if c <= cost {
            // The loop closures' objective has no pose priors (the external poses only fix
            // the frame afterwards): the iterations neither reduce nor price with them.
            let lin = problem::linearisation_from_rows(problem, trial, rows, false);
            return Some((c, res, lin));
        }
    }
    // The rows go back for the next trial.
    *spare = Some(Linearisation {
        rows,
        pose_priors: Vec::new(),
        param_priors: Vec::new(),
    });
    None
}
