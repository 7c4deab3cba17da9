//! The calibration problem: the measurement model (readings, external poses, parameter
//! priors), its whitened residuals and their derivatives at an estimate.

use nalgebra::{Vector3, Vector6};

use super::params::{self, LOCAL, Layout};
use super::samples::Sample;
use crate::model::pose::rotation_vector;
use crate::model::{KinematicsError, Pose, Robot, wire_kinematics, wire_sensitivity};
use crate::profile::Profile;

/// A robust loss on whitened reading residuals `z`, so that a badly captured reading cannot
/// drag the estimate: its influence is bounded (Huber) or falls off (Cauchy).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
#[serde(rename_all = "lowercase", tag = "kind", content = "scale")]
pub enum Loss {
    None,
    /// Quadratic within `k` σ, linear beyond.
    Huber(f64),
    /// `c² ln(1 + z²/c²)`.
    Cauchy(f64),
}

impl Loss {
    pub const HUBER_SCALE: f64 = 2.0;
    pub const CAUCHY_SCALE: f64 = 2.0;

    pub fn parse(text: &str) -> Result<Loss, String> {
        match text {
            "none" => Ok(Loss::None),
            "huber" => Ok(Loss::Huber(Self::HUBER_SCALE)),
            "cauchy" => Ok(Loss::Cauchy(Self::CAUCHY_SCALE)),
            _ => Err(format!(
                "unknown loss `{text}` (expected none, huber or cauchy)"
            )),
        }
    }

    pub fn name(&self) -> &'static str {
        match self {
            Loss::None => "none",
            Loss::Huber(_) => "huber",
            Loss::Cauchy(_) => "cauchy",
        }
    }

    /// `ρ(z²)`, on the scale of `z²`.
    pub fn cost(&self, z: f64) -> f64 {
        let z2 = z * z;
        match *self {
            Loss::None => z2,
            Loss::Huber(k) => {
                if z.abs() <= k {
                    z2
                } else {
                    2.0 * k * z.abs() - k * k
                }
            }
            Loss::Cauchy(c) => c * c * (z2 / (c * c)).ln_1p(),
        }
    }

    /// The iteratively reweighted least-squares weight `ρ'(z²)`.
    pub fn weight(&self, z: f64) -> f64 {
        match *self {
            Loss::None => 1.0,
            Loss::Huber(k) => {
                if z.abs() <= k {
                    1.0
                } else {
                    k / z.abs()
                }
            }
            Loss::Cauchy(c) => 1.0 / (1.0 + z * z / (c * c)),
        }
    }
}

/// Everything fixed about a calibration run: the model, the data and the noise levels.
#[derive(Debug, Clone)]
pub struct Problem {
    pub nominal: Robot,
    pub layout: Layout,
    pub samples: Vec<Sample>,
    /// 1σ of each wire's readings, m.
    pub length_sigma: Vec<f64>,
    /// Default 1σ of external poses (m, rad) where a sample does not give its own.
    pub pose_sigma: (f64, f64),
    /// Prior 1σ of each free parameter (survey), if any.
    pub priors: Vec<Option<f64>>,
    pub bounds: Vec<(Option<f64>, Option<f64>)>,
    pub loss: Loss,
}

impl Problem {
    pub fn new(
        profile: &Profile,
        layout: Layout,
        samples: Vec<Sample>,
        pose_sigma: (f64, f64),
        loss: Loss,
    ) -> Problem {
        let length_sigma = (0..profile.robot.wire_count())
            .map(|i| profile.wire_uncertainty(i).length_sigma())
            .collect();
        Problem {
            nominal: profile.robot.clone(),
            priors: params::priors(profile, &layout),
            bounds: params::bounds(profile, &layout),
            layout,
            samples,
            length_sigma,
            pose_sigma,
            loss,
        }
    }

    pub fn wires(&self) -> usize {
        self.nominal.wire_count()
    }

    /// 1σ (position, orientation) of sample `j`'s external pose, if it has one.
    pub fn external_sigma(&self, j: usize) -> Option<(Pose, f64, f64)> {
        self.samples[j].external.as_ref().map(|e| {
            (
                e.pose,
                e.sigma_position.unwrap_or(self.pose_sigma.0),
                e.sigma_orientation.unwrap_or(self.pose_sigma.1),
            )
        })
    }

    /// Deviation of every free parameter of `robot` from nominal, in vector order.
    pub fn deviation(&self, robot: &Robot) -> Vec<f64> {
        let mut out = Vec::with_capacity(self.layout.count);
        for (w, free) in self.layout.free.iter().enumerate() {
            let d = params::deviation(&self.nominal.wires[w], &robot.wires[w]);
            out.extend(free.iter().map(|&l| d[l]));
        }
        out
    }
}

/// A calibration estimate: the robot's parameters and one pose per sample.
#[derive(Debug, Clone, PartialEq)]
pub struct Estimate {
    pub robot: Robot,
    pub poses: Vec<Pose>,
}

/// One reading's whitened residual and derivatives at an estimate.
#[derive(Debug, Clone, Copy)]
pub struct ReadingRow {
    /// `(model − reading) / σ`.
    pub z: f64,
    /// Derivative of `z` with respect to the pose increment.
    pub pose: Vector6<f64>,
    /// Derivative of `z` with respect to the wire's free parameters, packed in layout order.
    pub params: [f64; LOCAL],
    /// Robust weight `ρ'(z²)`.
    pub weight: f64,
}

/// A sample's external pose as a whitened residual on its pose.
#[derive(Debug, Clone, Copy)]
pub struct PosePrior {
    /// `[p − y_p; log(R y_Rᵀ)]` divided by the σ.
    pub z: Vector6<f64>,
    /// `1/σ` per component: the derivative of `z` with respect to the pose increment (the
    /// log map's Jacobian is the identity to first order in the pose error).
    pub inv_sigma: Vector6<f64>,
    /// Robust weight `ρ'(z²)` per component: the loss applies to external poses as it does
    /// to readings, so one pose the tracker got wrong cannot drag the estimate.
    pub weight: Vector6<f64>,
}

impl PosePrior {
    /// This prior's part of the robust cost.
    pub fn cost(&self, loss: &Loss) -> f64 {
        self.z.iter().map(|&z| loss.cost(z)).sum()
    }
}

/// Residuals and derivatives of the whole problem at an estimate.
#[derive(Debug, Clone)]
pub struct Linearisation {
    /// `samples × wires` rows, sample-major.
    pub rows: Vec<ReadingRow>,
    pub pose_priors: Vec<Option<PosePrior>>,
    /// `(deviation − 0) / σ` for parameters with a prior, and `1/σ`.
    pub param_priors: Vec<Option<(f64, f64)>>,
}

/// A kinematics error at sample `j` (the pose it puts the platform in is singular).
pub type AtSample = (usize, KinematicsError);

/// Reading residuals `model − reading`, m, per sample and wire.
pub type Residuals = Vec<Vec<f64>>;

/// Reading residuals `model − reading` in metres at an estimate, per sample and wire.
pub fn residuals(problem: &Problem, est: &Estimate) -> Result<Residuals, AtSample> {
    problem
        .samples
        .iter()
        .zip(&est.poses)
        .enumerate()
        .map(|(j, (s, pose))| {
            est.robot
                .wires
                .iter()
                .zip(&s.readings)
                .map(|(w, m)| {
                    wire_kinematics(w, pose)
                        .map(|k| k.state.length + w.offset - m)
                        .map_err(|e| (j, e))
                })
                .collect()
        })
        .collect()
}

pub fn pose_prior(problem: &Problem, j: usize, pose: &Pose) -> Option<PosePrior> {
    problem.external_sigma(j).map(|(y, sp, so)| {
        let dp = pose.position - y.position;
        let dor = rotation_vector(&(pose.rotation * y.rotation.inverse()));
        let inv = Vector6::new(1.0 / sp, 1.0 / sp, 1.0 / sp, 1.0 / so, 1.0 / so, 1.0 / so);
        let z = Vector6::new(dp.x, dp.y, dp.z, dor.x, dor.y, dor.z).component_mul(&inv);
        PosePrior {
            z,
            inv_sigma: inv,
            weight: z.map(|v| problem.loss.weight(v)),
        }
    })
}

/// Linearise the whole problem at `est`.
pub fn linearise(problem: &Problem, est: &Estimate) -> Result<Linearisation, AtSample> {
    let n = problem.wires();
    let mut rows = Vec::with_capacity(problem.samples.len() * n);
    for (j, (sample, pose)) in problem.samples.iter().zip(&est.poses).enumerate() {
        for (i, wire) in est.robot.wires.iter().enumerate() {
            let k = wire_kinematics(wire, pose).map_err(|e| (j, e))?;
            let sens = wire_sensitivity(wire, pose, &k);
            let inv = 1.0 / problem.length_sigma[i];
            let z = (k.state.length + wire.offset - sample.readings[i]) * inv;
            let local = [
                sens.anchor.x,
                sens.anchor.y,
                sens.anchor.z,
                sens.attachment.x,
                sens.attachment.y,
                sens.attachment.z,
                sens.tilt.x,
                sens.tilt.y,
                sens.radius,
                sens.offset,
            ];
            let mut packed = [0.0; LOCAL];
            for (slot, &l) in problem.layout.free[i].iter().enumerate() {
                packed[slot] = local[l] * inv;
            }
            rows.push(ReadingRow {
                z,
                pose: sens.pose * inv,
                params: packed,
                weight: problem.loss.weight(z),
            });
        }
    }
    let pose_priors = est
        .poses
        .iter()
        .enumerate()
        .map(|(j, p)| pose_prior(problem, j, p))
        .collect();
    let dev = problem.deviation(&est.robot);
    let param_priors = problem
        .priors
        .iter()
        .zip(&dev)
        .map(|(s, d)| s.map(|s| (d / s, 1.0 / s)))
        .collect();
    Ok(Linearisation {
        rows,
        pose_priors,
        param_priors,
    })
}

/// The objective: robust cost of the readings and external poses plus the squared whitened
/// parameter priors (`χ²`-like: about the number of residuals at a good optimum).
pub fn cost(problem: &Problem, est: &Estimate, with_pose_priors: bool) -> Result<f64, AtSample> {
    evaluate(problem, est, with_pose_priors).map(|(c, _)| c)
}

/// The cost and the reading residuals (m) it came from.
pub fn evaluate(
    problem: &Problem,
    est: &Estimate,
    with_pose_priors: bool,
) -> Result<(f64, Residuals), AtSample> {
    let res = residuals(problem, est)?;
    let mut total = 0.0;
    for r in &res {
        for (i, v) in r.iter().enumerate() {
            total += problem.loss.cost(v / problem.length_sigma[i]);
        }
    }
    if with_pose_priors {
        for (j, p) in est.poses.iter().enumerate() {
            if let Some(pp) = pose_prior(problem, j, p) {
                total += pp.cost(&problem.loss);
            }
        }
    }
    let dev = problem.deviation(&est.robot);
    for (s, d) in problem.priors.iter().zip(&dev) {
        if let Some(s) = s {
            total += (d / s).powi(2);
        }
    }
    Ok((total, res))
}

/// Transform the world frame of an estimate by `t` (x ↦ R x + p): anchors, axes and poses
/// move together, so every cable length is unchanged.
pub fn transform_world(est: &mut Estimate, t: &Pose) {
    for w in &mut est.robot.wires {
        w.anchor = t.transform_point(&w.anchor);
        w.axis = nalgebra::Unit::new_normalize(t.rotation * w.axis.as_ref());
    }
    for p in &mut est.poses {
        p.position = t.transform_point(&p.position);
        p.rotation = t.rotation * p.rotation;
    }
}

/// The mean direction of a wire's cable over the estimate's poses (for naming weak
/// combinations like "anchor along its cable").
pub fn mean_cable_direction(est: &Estimate, wire: usize) -> Vector3<f64> {
    let w = &est.robot.wires[wire];
    let mut sum = Vector3::zeros();
    for p in &est.poses {
        if let Ok(k) = wire_kinematics(w, p) {
            sum += k.state.direction;
        }
    }
    sum.try_normalize(0.0).unwrap_or_else(Vector3::zeros)
}
