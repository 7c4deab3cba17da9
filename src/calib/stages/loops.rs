//! Algorithm 3 (the paper's self-calibration): the kinematic loop closures between the
//! wires, poses from forward kinematics; external poses only fix a free world frame.

use super::StageRun;
use crate::calib::error::{CalibError, kin_error};
use crate::calib::gauge::{align_to_external, gauge, gauge_basis, gauge_rotations, project_out};
use crate::calib::normal::{reduce_reusing, solve_psd};
use crate::calib::params;
use crate::calib::pose_fit::{fk_pose, place_pose};
use crate::calib::problem::{self, Estimate, Problem, Residuals};
use crate::calib::report::Gauge;

/// Self-calibration through the kinematic loop closures. The poses come from
/// forward kinematics with the current parameters, so the only information left in the
/// readings is what no pose can explain — the closure of the loops anchor → cable → platform
/// → cable → anchor between the wires (the paper's n(n−1)/2 pairwise closures per pose are
/// combinations of it). Parameters are fitted to it with the poses eliminated; external
/// measurements only fix the world frame afterwards.
pub(super) fn run(run: &mut StageRun, est: &mut Estimate) -> Result<(), CalibError> {
    let problem = run.problem;
    let mut failed: Vec<String> = Vec::new();
    for j in 0..problem.samples.len() {
        match placed(problem, est, j) {
            Ok(p) => est.poses[j] = p,
            Err(reason) => failed.push(format!("{}: {reason}", problem.samples[j].id)),
        }
    }
    let linearise = |est: &Estimate, spare| {
        problem::linearise_reusing(problem, est, spare).map_err(|e| kin_error(problem, e))
    };
    // The first iteration's linearisation prices the placed poses too.
    let mut at_start = Some(linearise(est, None)?);
    let start_res = at_start
        .as_ref()
        .expect("just computed")
        .residuals(problem.wires());
    let mut cost = problem::cost_of_residuals(problem, est, &start_res, false);
    let free_gauge = matches!(gauge(problem), Ok(Gauge::ExternalPoses { .. }));
    // Each iteration's linearisation and reduction reuse the last one's buffers.
    let (mut spare_lin, mut spare_red) = (None, None);
    for iteration in 1..=run.options.max_iterations {
        let lin = match at_start.take() {
            Some(lin) => lin,
            None => linearise(est, spare_lin.take())?,
        };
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
            if let Some((c, res)) = placed_and_priced(problem, &mut trial, cost) {
                accepted = Some((trial, c, res));
                break;
            }
            scale *= 0.5;
        }
        let step_norm = step.norm() * scale;
        (spare_lin, spare_red) = (Some(lin), Some(red));
        let Some((next, new_cost, res)) = accepted else {
            run.no_improvement();
            run.report
                .notes
                .push("no further improvement of the loop closures".into());
            break;
        };
        *est = next;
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

/// Sample `j`'s pose on `est`'s robot, placed from its current pose.
fn placed(problem: &Problem, est: &Estimate, j: usize) -> Result<crate::model::Pose, String> {
    place_pose(problem, &est.robot, j, &est.poses[j])
        .or_else(|| fk_pose(problem, &est.robot, j, Some(&est.poses[j])).ok())
        .ok_or_else(|| "forward kinematics cannot place this pose".to_owned())
}

/// Place every pose of `trial` (a pose that cannot be placed keeps its place) and price the
/// trial: its cost and reading residuals if the cost is at most `cost`, else `None`. Every
/// term of the cost is non-negative, so once the readings of the poses placed so far cost
/// more than `cost` the trial is refused without placing the rest (the same decision as
/// pricing it whole: a sum in the same order only grows).
fn placed_and_priced(
    problem: &Problem,
    trial: &mut Estimate,
    cost: f64,
) -> Option<(f64, Residuals)> {
    let mut res = Vec::with_capacity(problem.samples.len());
    let mut so_far = 0.0;
    for j in 0..problem.samples.len() {
        if let Ok(p) = placed(problem, trial, j) {
            trial.poses[j] = p;
        }
        let r = problem::sample_residuals(problem, trial, j).ok()?;
        // The terms of `problem::cost_of_residuals`, in its order.
        for (i, v) in r.iter().enumerate() {
            so_far += problem.loss.cost(v / problem.length_sigma[i]);
        }
        if so_far > cost {
            return None;
        }
        res.push(r);
    }
    let c = problem::cost_of_residuals(problem, trial, &res, false);
    (c <= cost).then_some((c, res))
}
