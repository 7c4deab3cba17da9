//! Forward kinematics: the platform pose from measured cable lengths, by Levenberg–Marquardt
//! on the length residuals (least squares when the robot has more than six wires).

use nalgebra::{Matrix6, Vector6};

use super::kinematics::{KinematicsError, inverse_kinematics};
use super::pose::Pose;
use super::robot::Robot;
use super::sensitivity::wire_reading;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ForwardError {
    #[error(
        "{wires} wires cannot fix the platform's six degrees of freedom: forward kinematics needs at least 6"
    )]
    UnderConstrained { wires: usize },
    #[error("expected {expected} cable lengths (one per wire), got {got}")]
    LengthCount { expected: usize, got: usize },
    #[error("expected {expected} tensions (one per wire), got {got}")]
    TensionCount { expected: usize, got: usize },
    #[error("cable length {index} is not a finite number")]
    NonFinite { index: usize },
    #[error("cannot start forward kinematics: {0}")]
    Start(KinematicsError),
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ForwardOptions {
    pub max_iterations: usize,
    /// Stop when the step is smaller than this (m, and rad for rotations).
    pub step_tolerance: f64,
}

impl Default for ForwardOptions {
    fn default() -> Self {
        ForwardOptions {
            max_iterations: 100,
            step_tolerance: 1e-12,
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct ForwardSolution {
    pub pose: Pose,
    /// Model length minus measured length, per wire, m.
    pub residuals: Vec<f64>,
    pub converged: bool,
    pub iterations: usize,
}

impl ForwardSolution {
    pub fn rms_residual(&self) -> f64 {
        let n = self.residuals.len().max(1) as f64;
        (self.residuals.iter().map(|r| r * r).sum::<f64>() / n).sqrt()
    }
}

/// Solve for the pose whose cable lengths best match `lengths` (offsets already removed).
///
/// Starts from `start` (a warm start, e.g. the last known pose), or from the robot's workspace
/// centre. Least squares on the residuals far from the truth can have spurious local minima
/// (a platform that is small against its frame is weakly constrained in rotation), so a cold
/// start whose residual is not at rounding level is retried from a few turned seeds around
/// the centre, and the lowest-cost solution is returned.
pub fn forward_kinematics(
    robot: &Robot,
    lengths: &[f64],
    start: Option<&Pose>,
    options: &ForwardOptions,
) -> Result<ForwardSolution, ForwardError> {
    solve(robot, lengths, None, start, options)
}

/// Forward kinematics from the cable the winches paid out (offsets removed: unstretched
/// lengths) under the measured winch `tensions`: straight wires stretch by their `ea`, wires
/// with `mass_per_length` hang as catenaries (DESIGN.md §7). Residuals are in the measured
/// quantity (geometric length for straight wires, paid-out cable for sagging ones).
pub fn forward_kinematics_under_tension(
    robot: &Robot,
    paid_out: &[f64],
    tensions: &[f64],
    start: Option<&Pose>,
    options: &ForwardOptions,
) -> Result<ForwardSolution, ForwardError> {
    if tensions.len() != robot.wire_count() {
        return Err(ForwardError::TensionCount {
            expected: robot.wire_count(),
            got: tensions.len(),
        });
    }
    let measured: Vec<f64> = robot
        .wires
        .iter()
        .zip(paid_out.iter().zip(tensions))
        .map(|(w, (l, t))| match w.stiffness {
            Some(ea) if w.mass_per_length == 0.0 => l * (1.0 + t / ea),
            _ => *l,
        })
        .collect();
    solve(robot, &measured, Some(tensions), start, options)
}

fn solve(
    robot: &Robot,
    lengths: &[f64],
    tensions: Option<&[f64]>,
    start: Option<&Pose>,
    options: &ForwardOptions,
) -> Result<ForwardSolution, ForwardError> {
    let n = robot.wire_count();
    if n < 6 {
        return Err(ForwardError::UnderConstrained { wires: n });
    }
    if lengths.len() != n {
        return Err(ForwardError::LengthCount {
            expected: n,
            got: lengths.len(),
        });
    }
    if let Some(index) = lengths.iter().position(|s| !s.is_finite()) {
        return Err(ForwardError::NonFinite { index: index + 1 });
    }

    let lm = |start: Pose| levenberg_marquardt(robot, lengths, tensions, start, options);
    if let Some(start) = start {
        return lm(*start);
    }
    let centre = robot.workspace_centre();
    let mut best = lm(centre)?;
    let exact =
        |sol: &ForwardSolution| sol.rms_residual() <= 1e-9 * (1.0 + sol.pose.position.norm());
    if exact(&best) {
        return Ok(best);
    }
    for axis in 0..3 {
        for sign in [-1.0, 1.0] {
            let mut turn = Vector6::zeros();
            turn[3 + axis] = sign * 0.3;
            let Ok(sol) = lm(centre.perturbed(&turn)) else {
                continue;
            };
            let better = (sol.converged && !best.converged)
                || (sol.converged == best.converged && sol.rms_residual() < best.rms_residual());
            if better {
                best = sol;
                if exact(&best) {
                    return Ok(best);
                }
            }
        }
    }
    Ok(best)
}

/// Levenberg–Marquardt on the cable-length residuals from one start pose.
fn levenberg_marquardt(
    robot: &Robot,
    lengths: &[f64],
    tensions: Option<&[f64]>,
    start: Pose,
    options: &ForwardOptions,
) -> Result<ForwardSolution, ForwardError> {
    let mut pose = start;
    let mut lin =
        Linearisation::at(robot, lengths, tensions, &pose).map_err(ForwardError::Start)?;

    let mut lambda = 1e-6;
    let mut converged = false;
    let mut iterations = 0;
    while iterations < options.max_iterations {
        iterations += 1;
        // Marquardt's scaling keeps the damping independent of the units of the rotations.
        let mut damped = lin.jtj;
        for i in 0..6 {
            damped[(i, i)] += lambda * lin.jtj[(i, i)].max(1e-12);
        }
        let Some(chol) = damped.cholesky() else {
            lambda *= 10.0;
            continue;
        };
        let step = -chol.solve(&lin.jtr);
        let candidate = pose.perturbed(&step);
        match Linearisation::at(robot, lengths, tensions, &candidate) {
            Ok(next) if next.cost <= lin.cost => {
                pose = candidate;
                lin = next;
                lambda = (lambda * 0.1).max(1e-12);
                let scale = 1.0 + pose.position.norm();
                if step.norm() <= options.step_tolerance * scale || lin.cost == 0.0 {
                    converged = true;
                    break;
                }
            }
            _ => {
                // A step that raises the cost or crosses a singular geometry. We are at a
                // minimum when the undamped Gauss–Newton step is below tolerance or predicts
                // no gain beyond rounding; otherwise damp harder and try again.
                let (gauss_newton, predicted) = match lin.jtj.cholesky() {
                    Some(c) => {
                        let g = c.solve(&lin.jtr);
                        (g.norm(), lin.jtr.dot(&g))
                    }
                    None => (f64::INFINITY, f64::INFINITY),
                };
                let scale = 1.0 + pose.position.norm();
                if gauss_newton <= options.step_tolerance * scale
                    || predicted <= 1e-14 * lin.cost + f64::MIN_POSITIVE
                {
                    converged = true;
                    break;
                }
                lambda *= 10.0;
                if lambda > 1e10 {
                    break;
                }
            }
        }
    }
    Ok(ForwardSolution {
        pose,
        residuals: lin.residuals,
        converged,
        iterations,
    })
}

/// The normal equations of the length residuals at one pose.
struct Linearisation {
    jtj: Matrix6<f64>,
    jtr: Vector6<f64>,
    cost: f64,
    residuals: Vec<f64>,
}

impl Linearisation {
    fn at(
        robot: &Robot,
        lengths: &[f64],
        tensions: Option<&[f64]>,
        pose: &Pose,
    ) -> Result<Self, KinematicsError> {
        let mut lin = Linearisation {
            jtj: Matrix6::zeros(),
            jtr: Vector6::zeros(),
            cost: 0.0,
            residuals: Vec::with_capacity(lengths.len()),
        };
        if let Some(t) = tensions {
            // Under measured tensions: the reading model (sagging where the profile says).
            for ((w, s), t) in robot.wires.iter().zip(lengths).zip(t) {
                let r = wire_reading(w, pose, Some(*t), &robot.platform.gravity)?;
                let row = r.sensitivity.pose;
                let res = r.length - s;
                lin.jtj += row * row.transpose();
                lin.jtr += row * res;
                lin.cost += res * res;
                lin.residuals.push(res);
            }
            return Ok(lin);
        }
        let ks = inverse_kinematics(robot, pose)?;
        for (k, s) in ks.iter().zip(lengths) {
            let row = k.jacobian_row();
            let res = k.state.length - s;
            lin.jtj += row * row.transpose();
            lin.jtr += row * res;
            lin.cost += res * res;
            lin.residuals.push(res);
        }
        Ok(lin)
    }
}
