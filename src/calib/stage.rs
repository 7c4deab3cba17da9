//! The calibration stages (DESIGN.md §4): the paper's Algorithms 1–3 and the joint
//! estimator, and the driver that runs them in order.

use nalgebra::{DMatrix, DVector, Vector6};
use serde::Serialize;

use super::bounded::{StepBounds, bounded_step};
use super::identify;
use super::normal::{back_substitute, parameter_system, pseudo_inverse, reduce, solve_psd};
use super::params::{self, Class};
use super::problem::{self, Estimate, Problem};
use super::report::{
    CalibrationReport, Event, Fit, Gauge, IterationReport, ParameterEstimate, StageReport,
};
use super::samples::Excluded;
use crate::model::{ForwardOptions, KinematicsError, Pose, forward_kinematics};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Stage {
    /// Algorithm 1: poses held at their external measurements; regression of the parameters.
    Explicit,
    /// Algorithm 2: per-pose corrections through the Jacobian, alternating with parameter
    /// re-fits.
    Pose,
    /// Algorithm 3: self-calibration through the kinematic loop closures, poses from FK.
    Loop,
    /// One weighted, robust least-squares problem over parameters and poses.
    Joint,
}

impl Stage {
    pub const ALL: [Stage; 4] = [Stage::Explicit, Stage::Pose, Stage::Loop, Stage::Joint];

    pub fn name(self) -> &'static str {
        match self {
            Stage::Explicit => "explicit",
            Stage::Pose => "pose",
            Stage::Loop => "loop",
            Stage::Joint => "joint",
        }
    }

    pub fn parse_list(text: &str) -> Result<Vec<Stage>, String> {
        let stages: Vec<Stage> = text
            .split(',')
            .map(str::trim)
            .filter(|t| !t.is_empty())
            .map(|t| {
                Stage::ALL
                    .into_iter()
                    .find(|s| s.name() == t)
                    .ok_or_else(|| {
                        format!("unknown stage `{t}` (expected explicit, pose, loop, joint)")
                    })
            })
            .collect::<Result<_, _>>()?;
        if stages.is_empty() {
            return Err("no stages given".into());
        }
        Ok(stages)
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct Options {
    pub stages: Vec<Stage>,
    pub max_iterations: usize,
}

impl Default for Options {
    fn default() -> Self {
        Options {
            stages: Stage::ALL.to_vec(),
            max_iterations: 50,
        }
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CalibError {
    #[error("no usable samples")]
    NoSamples,
    #[error(
        "{poses} poses give {equations} equations for {unknowns} unknowns ({params} free parameters and 6 per pose): {hint}"
    )]
    TooFewPoses {
        poses: usize,
        equations: usize,
        unknowns: usize,
        params: usize,
        hint: String,
    },
    #[error(
        "the world frame is not fixed: cable lengths alone cannot tell where the robot stands. Give external pose measurements, anchor_sigma survey priors, or keep the anchors of at least three wires fixed"
    )]
    NoGauge,
    #[error("the samples do not determine the free parameters: {0}")]
    Unobservable(String),
    #[error("sample {sample}: {error}")]
    Kinematics {
        sample: String,
        error: KinematicsError,
    },
}

#[derive(Debug, Clone)]
pub struct Calibration {
    pub estimate: Estimate,
    pub report: CalibrationReport,
    /// The samples used, in estimate order (the poses in `estimate` belong to these).
    pub used: Vec<String>,
    /// Final 1σ of every free parameter.
    pub sigma: Vec<Option<f64>>,
}

/// Calibrate `problem` (whose samples have been screened) in the given stages, reporting
/// every iteration to `observe`.
pub fn calibrate(
    mut problem: Problem,
    mut excluded: Vec<Excluded>,
    options: &Options,
    observe: &mut dyn FnMut(Event),
) -> Result<Calibration, CalibError> {
    // Starting poses: the external measurement, or forward kinematics on the nominal robot.
    let mut poses = Vec::new();
    let mut keep = Vec::new();
    for (j, s) in problem.samples.iter().enumerate() {
        if let Some(e) = &s.external {
            poses.push(e.pose);
            keep.push(j);
            continue;
        }
        match fk_pose(&problem, &problem.nominal, j, None) {
            Ok(p) => {
                poses.push(p);
                keep.push(j);
            }
            Err(reason) => excluded.push(Excluded {
                id: s.id.clone(),
                reason,
            }),
        }
    }
    problem.samples = keep.iter().map(|&j| problem.samples[j].clone()).collect();
    if problem.samples.is_empty() {
        return Err(CalibError::NoSamples);
    }
    let mut gauge = gauge(&problem)?;
    check_counts(&problem)?;
    let mut est = Estimate {
        robot: problem.nominal.clone(),
        poses,
    };
    let mut cache = None;
    // Refuse to produce a garbage estimate: name what cannot be determined before we start.
    {
        let info = information(&problem, &est, &mut cache).map_err(|e| kin_error(&problem, e))?;
        let sigma = info.sigma();
        if !identify::surely_observable(&info.red.s, &sigma) {
            let initial = identify::analyse(&problem, &est, &info.red.s);
            let unobservable: Vec<&str> =
                initial.unobservable().map(|w| w.message.as_str()).collect();
            if !unobservable.is_empty() {
                return Err(CalibError::Unobservable(unobservable.join("; ")));
            }
        }
    }

    let mut reports = Vec::new();
    for &stage in &options.stages {
        let report = run_stage(&problem, &mut est, stage, options, &mut cache, observe)?;
        reports.push(report);
    }
    // Gross errors among the external poses (a tracker that lost its target for a moment):
    // the robust loss bounds their pull but does not remove it, and with a few dozen poses
    // one of them still moves anchors by millimetres. Set such poses aside, keep their
    // readings, and run the last stage again.
    let mut outliers = Vec::new();
    if problem.loss != problem::Loss::None
        && let Some(&last) = options.stages.last()
        && matches!(last, Stage::Pose | Stage::Joint)
    {
        let (found, median) = gross_external_outliers(&problem, &est);
        let external = problem
            .samples
            .iter()
            .filter(|s| s.external.is_some())
            .count();
        let mut trial = problem.clone();
        for (j, _) in &found {
            trial.samples[*j].external = None;
        }
        // Many at once is not a tracker hiccup but a disagreement between tracker and model
        // (a frame registered off, a wrong nominal): setting them aside would quietly drop
        // the tracker.
        let refusal = if found.is_empty() {
            None
        } else if found.len() > MAX_OUTLIERS.max(external / 5) || median > SYSTEMATIC_MEDIAN {
            Some(format!(
                "{} of {external} external poses are more than {GROSS_OUTLIER}σ from their readings \
                 and the median is {median:.1}σ: a systematic disagreement between tracker and \
                 model, not outliers; none set aside",
                found.len()
            ))
        } else if self::gauge(&trial).is_err() || check_counts(&trial).is_err() {
            Some(format!(
                "{} external poses look like gross errors, but without them the frame or the pose count is not enough; kept",
                found.len()
            ))
        } else {
            let observable = information(&trial, &est, &mut None)
                .map(|info| {
                    let sigma = info.sigma();
                    identify::surely_observable(&info.red.s, &sigma)
                        || identify::analyse(&trial, &est, &info.red.s)
                            .unobservable()
                            .next()
                            .is_none()
                })
                .unwrap_or(false);
            (!observable).then(|| {
                format!(
                    "{} external poses look like gross errors, but without them a parameter is not determined; kept",
                    found.len()
                )
            })
        };
        match refusal {
            Some(note) => {
                if let Some(r) = reports.last_mut() {
                    r.notes.push(note);
                }
            }
            None if !found.is_empty() => {
                for (j, reason) in found {
                    outliers.push(Excluded {
                        id: problem.samples[j].id.clone(),
                        reason,
                    });
                }
                gauge = self::gauge(&trial)?;
                problem = trial;
                cache = None;
                let mut report = run_stage(&problem, &mut est, last, options, &mut cache, observe)?;
                report.notes.push(format!(
                    "run again without the external poses of {}",
                    outliers
                        .iter()
                        .map(|o| o.id.as_str())
                        .collect::<Vec<_>>()
                        .join(", ")
                ));
                reports.push(report);
            }
            None => {}
        }
    }
    let fit = if options.stages.last() == Some(&Stage::Joint) {
        fit_statistic(&problem, &est)
    } else {
        None
    };
    let (identifiability, sigma) = {
        let info = information(&problem, &est, &mut cache).map_err(|e| kin_error(&problem, e))?;
        (identify::analyse(&problem, &est, &info.red.s), info.sigma())
    };
    Ok(Calibration {
        report: CalibrationReport {
            wires: problem
                .nominal
                .wires
                .iter()
                .map(|w| w.name.clone())
                .collect(),
            free: problem.layout.spec.clone(),
            loss: problem.loss.name().into(),
            gauge,
            stages: reports,
            identifiability,
            excluded,
            outliers,
            fit,
        },
        used: problem.samples.iter().map(|s| s.id.clone()).collect(),
        estimate: est,
        sigma,
    })
}

/// χ² of the whitened residuals at `est` (readings, external poses, parameter priors) and
/// its degrees of freedom; `None` when nothing is left over.
fn fit_statistic(problem: &Problem, est: &Estimate) -> Option<Fit> {
    let res = problem::residuals(problem, est).ok()?;
    let mut chi2 = 0.0;
    for r in &res {
        for (i, v) in r.iter().enumerate() {
            chi2 += (v / problem.length_sigma[i]).powi(2);
        }
    }
    for (j, p) in est.poses.iter().enumerate() {
        if let Some(pp) = problem::pose_prior(problem, j, p) {
            chi2 += pp.z.norm_squared();
        }
    }
    let dev = problem.deviation(&est.robot);
    for (s, d) in problem.priors.iter().zip(&dev) {
        if let Some(s) = s {
            chi2 += (d / s).powi(2);
        }
    }
    let c = equation_count(problem);
    let dof = c.equations.checked_sub(c.unknowns).filter(|d| *d > 0)?;
    chi2.is_finite().then_some(Fit { chi2, dof })
}

/// Run one stage from `est` and report it.
fn run_stage(
    problem: &Problem,
    est: &mut Estimate,
    stage: Stage,
    options: &Options,
    cache: &mut Option<Information>,
    observe: &mut dyn FnMut(Event),
) -> Result<StageReport, CalibError> {
    observe(Event::StageStarted(stage));
    let mut report = StageReport {
        stage,
        iterations: Vec::new(),
        converged: false,
        parameters: Vec::new(),
        samples_used: problem.samples.len(),
        notes: Vec::new(),
    };
    let mut emit = |it: IterationReport, report: &mut StageReport| {
        observe(Event::Iteration(stage, &it));
        report.iterations.push(it);
    };
    match stage {
        Stage::Explicit => explicit(problem, est, options, &mut report, &mut emit)?,
        Stage::Pose => pose_stage(problem, est, options, &mut report, &mut emit)?,
        Stage::Loop => loop_stage(problem, est, options, &mut report, &mut emit)?,
        Stage::Joint => joint(problem, est, options, &mut report, &mut emit, cache)?,
    }
    let sigma = information(problem, est, cache)
        .map_err(|e| kin_error(problem, e))?
        .sigma();
    report.parameters = parameter_table(problem, est, &sigma);
    observe(Event::StageFinished(&report));
    Ok(report)
}

/// An external pose whose distance from where the sample's own readings put the platform is
/// this many σ (Mahalanobis, both uncertainties) is a gross error, not noise: a χ² with six
/// degrees of freedom exceeds 7² about once in 10⁸ draws.
pub const GROSS_OUTLIER: f64 = 7.0;

/// At most this many external poses (or a fifth of them, if more) are set aside as gross
/// errors; more is a systematic disagreement.
pub const MAX_OUTLIERS: usize = 2;
/// … and none when the typical external pose is this far from its readings (σ; the median
/// of a χ with six degrees of freedom is 2.35).
pub const SYSTEMATIC_MEDIAN: f64 = 4.0;

/// Samples whose external pose is a gross error at `est`, with the reason, and the median
/// distance over all (about 2.35 for a χ with six degrees of freedom). The test is per
/// sample against its readings alone, not against the fitted pose: with an accurate tracker
/// the joint fit follows the tracker and lets the readings take the blame.
fn gross_external_outliers(problem: &Problem, est: &Estimate) -> (Vec<(usize, String)>, f64) {
    let mut out = Vec::new();
    let mut distances = Vec::new();
    for (j, start) in est.poses.iter().enumerate() {
        let Some((y, sp, so)) = problem.external_sigma(j) else {
            continue;
        };
        let Some((pose, info, worst_reading)) = readings_pose(problem, &est.robot, j, start) else {
            continue;
        };
        // Readings that disagree among themselves (a slipped cable, a bad encoder count) put
        // the platform nowhere in particular: then the tracker is not to blame.
        if worst_reading > GROSS_OUTLIER {
            continue;
        }
        let dp = pose.position - y.position;
        let dr = crate::model::pose::rotation_vector(&(pose.rotation * y.rotation.inverse()));
        let e = Vector6::new(dp.x, dp.y, dp.z, dr.x, dr.y, dr.z);
        let Some(cov) = info.try_inverse() else {
            continue;
        };
        let total = cov
            + nalgebra::Matrix6::from_diagonal(&Vector6::new(
                sp * sp,
                sp * sp,
                sp * sp,
                so * so,
                so * so,
                so * so,
            ));
        let Some(d2) = total.cholesky().map(|c| e.dot(&c.solve(&e))) else {
            continue;
        };
        let d = d2.max(0.0).sqrt();
        distances.push(d);
        if d > GROSS_OUTLIER {
            out.push((
                j,
                format!(
                    "external pose set aside (its readings kept): {d:.0}σ from where its readings put the platform ({:.1} mm, {:.1} mrad)",
                    dp.norm() * 1e3,
                    dr.norm() * 1e3
                ),
            ));
        }
    }
    distances.sort_by(f64::total_cmp);
    let median = distances.get(distances.len() / 2).copied().unwrap_or(0.0);
    (out, median)
}

/// The pose sample `j`'s readings alone put the platform in (Gauss–Newton from `start`,
/// parameters held), its information matrix and the largest whitened reading residual
/// left there; `None` where that fails.
fn readings_pose(
    problem: &Problem,
    robot: &crate::model::Robot,
    j: usize,
    start: &Pose,
) -> Option<(Pose, nalgebra::Matrix6<f64>, f64)> {
    let readings = &problem.samples[j].readings;
    // Normal matrix, gradient and largest whitened residual of the readings at `pose`.
    let normal = |pose: &Pose| -> Option<(nalgebra::Matrix6<f64>, Vector6<f64>, f64)> {
        let mut h = nalgebra::Matrix6::<f64>::zeros();
        let mut g = Vector6::zeros();
        let mut worst = 0.0f64;
        for (i, w) in robot.wires.iter().enumerate() {
            let k = crate::model::wire_kinematics(w, pose).ok()?;
            let inv = 1.0 / problem.length_sigma[i];
            let z = (k.state.length + w.offset - readings[i]) * inv;
            let row = k.jacobian_row() * inv;
            h += row * row.transpose();
            g += row * z;
            worst = worst.max(z.abs());
        }
        Some((h, g, worst))
    };
    let mut pose = *start;
    for _ in 0..20 {
        let (h, g, _) = normal(&pose)?;
        let step = -h.cholesky()?.solve(&g);
        pose = pose.perturbed(&step);
        if step.norm() < 1e-12 {
            break;
        }
    }
    let (h, _, worst) = normal(&pose)?;
    Some((pose, h, worst))
}

fn kin_error(problem: &Problem, (j, error): problem::AtSample) -> CalibError {
    CalibError::Kinematics {
        sample: problem.samples[j].id.clone(),
        error,
    }
}

/// Forward kinematics of sample `j` on `robot`: the pose its readings put the platform in.
fn fk_pose(
    problem: &Problem,
    robot: &crate::model::Robot,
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

/// Readings whose best pose leaves an RMS residual above this share of the mean cable length
/// belong to no pose of the robot.
const IMPLAUSIBLE_SHARE: f64 = 0.05;

/// One Gauss–Newton step on one pose, parameters held: the readings (robustly weighted)
/// and, with `with_prior`, the sample's external pose as a prior. `Ok(None)` when the
/// normal matrix is singular.
fn pose_step(
    problem: &Problem,
    robot: &crate::model::Robot,
    j: usize,
    pose: &Pose,
    with_prior: bool,
) -> Result<Option<Vector6<f64>>, KinematicsError> {
    let readings = &problem.samples[j].readings;
    let mut h = nalgebra::Matrix6::<f64>::zeros();
    let mut g = Vector6::zeros();
    for (i, w) in robot.wires.iter().enumerate() {
        let k = crate::model::wire_kinematics(w, pose)?;
        let inv = 1.0 / problem.length_sigma[i];
        let z = (k.state.length + w.offset - readings[i]) * inv;
        let row = k.jacobian_row() * inv;
        let weight = problem.loss.weight(z);
        h += row * row.transpose() * weight;
        g += row * (weight * z);
    }
    if with_prior && let Some(pp) = problem::pose_prior(problem, j, pose) {
        for d in 0..6 {
            h[(d, d)] += pp.weight[d] * pp.inv_sigma[d] * pp.inv_sigma[d];
            g[d] += pp.weight[d] * pp.inv_sigma[d] * pp.z[d];
        }
    }
    Ok(h.cholesky().map(|c| -c.solve(&g)))
}

/// Forward kinematics from a nearby pose by plain Gauss–Newton on the readings: after a small
/// parameter step the last pose is within the quadratic basin, so this needs two or three
/// steps and no safeguards. `None` when it does not settle (the caller falls back to the
/// damped solver).
fn place_pose(
    problem: &Problem,
    robot: &crate::model::Robot,
    j: usize,
    start: &Pose,
) -> Option<Pose> {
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

fn gauge(problem: &Problem) -> Result<Gauge, CalibError> {
    let external = problem
        .samples
        .iter()
        .filter(|s| s.external.is_some())
        .count();
    if external > 0 {
        return Ok(Gauge::ExternalPoses { samples: external });
    }
    let layout = &problem.layout;
    if !layout.has(Class::Anchors) {
        return Ok(Gauge::FixedAnchors {
            wires: problem.wires(),
        });
    }
    let anchor_free = |w: usize| layout.free[w].iter().any(|&l| l < 3);
    let fixed = (0..problem.wires()).filter(|&w| !anchor_free(w)).count();
    if fixed >= 3 {
        return Ok(Gauge::FixedAnchors { wires: fixed });
    }
    let entries = layout.entries();
    let all_priors = entries
        .iter()
        .zip(&problem.priors)
        .filter(|((_, l), _)| *l < 3)
        .all(|(_, p)| p.is_some());
    if all_priors {
        return Ok(Gauge::AnchorPriors);
    }
    Err(CalibError::NoGauge)
}

/// What a problem's equations and unknowns are made of.
struct Counts {
    wires: usize,
    poses: usize,
    external: usize,
    priors: usize,
    params: usize,
    /// Readings, six per external pose, and the priors.
    equations: usize,
    /// The parameters and six per pose.
    unknowns: usize,
}

fn equation_count(problem: &Problem) -> Counts {
    let wires = problem.wires();
    let poses = problem.samples.len();
    let external = problem
        .samples
        .iter()
        .filter(|s| s.external.is_some())
        .count();
    let priors = problem.priors.iter().filter(|p| p.is_some()).count();
    let params = problem.layout.count;
    Counts {
        wires,
        poses,
        external,
        priors,
        params,
        equations: wires * poses + 6 * external + priors,
        unknowns: params + 6 * poses,
    }
}

fn check_counts(problem: &Problem) -> Result<(), CalibError> {
    let Counts {
        wires: n,
        poses,
        external,
        priors,
        params,
        equations,
        unknowns,
    } = equation_count(problem);
    if equations < unknowns {
        let per_pose = if external > 0 { n } else { n.saturating_sub(6) };
        let hint = if per_pose == 0 {
            "with no external pose measurements each pose needs more than 6 wires".into()
        } else {
            let needed = (params.saturating_sub(priors)).div_ceil(per_pose.max(1));
            format!("capture at least {needed} poses, or free fewer parameters")
        };
        return Err(CalibError::TooFewPoses {
            poses,
            equations,
            unknowns,
            params,
            hint,
        });
    }
    Ok(())
}

/// Residual statistics for one iteration row, from the reading residuals (m).
fn report_from_residuals(
    problem: &Problem,
    res: &[Vec<f64>],
    iteration: usize,
    cost: f64,
    step_norm: f64,
) -> IterationReport {
    let n = problem.wires();
    let mut wire_rms = vec![0.0; n];
    let mut wire_max = vec![0.0f64; n];
    let mut pose_max = Vec::with_capacity(res.len());
    for r in res {
        let mut worst = 0.0f64;
        for (i, v) in r.iter().enumerate() {
            wire_rms[i] += v * v;
            wire_max[i] = wire_max[i].max(v.abs());
            worst = worst.max(v.abs());
        }
        pose_max.push(worst);
    }
    for v in &mut wire_rms {
        *v = (*v / res.len().max(1) as f64).sqrt();
    }
    IterationReport {
        iteration,
        cost,
        wire_rms,
        wire_max,
        pose_max,
        step_norm,
    }
}

type Emit<'a> = dyn FnMut(IterationReport, &mut StageReport) + 'a;

/// Relative cost change below which a stage has converged.
const COST_TOLERANCE: f64 = 1e-10;
/// Parameter step (m, rad) below which a stage has converged.
const STEP_TOLERANCE: f64 = 1e-11;

fn converged(before: f64, after: f64, step: f64) -> bool {
    step < STEP_TOLERANCE
        || (before - after).abs() <= COST_TOLERANCE * before.max(1e-300)
        || after <= ROUNDING_COST
}

/// A cost this small means residuals at rounding level (about 1e-11 m against a 1 mm σ for
/// a few hundred readings): exact data has been fitted exactly, nothing is left to gain.
const ROUNDING_COST: f64 = 1e-16;

/// Algorithm 1: the poses are held at their external measurements and the parameters are
/// fitted by iterated linear regression on the reading residuals through the sensitivity
/// model. Samples without an external pose take no part.
fn explicit(
    problem: &Problem,
    est: &mut Estimate,
    options: &Options,
    report: &mut StageReport,
    emit: &mut Emit,
) -> Result<(), CalibError> {
    let with_external: Vec<bool> = problem
        .samples
        .iter()
        .map(|s| s.external.is_some())
        .collect();
    if !with_external.iter().any(|&e| e) {
        report.samples_used = 0;
        report
            .notes
            .push("skipped: no sample has an external pose measurement to hold".into());
        return Ok(());
    }
    for (j, s) in problem.samples.iter().enumerate() {
        if let Some(e) = &s.external {
            est.poses[j] = e.pose;
        }
    }
    report.samples_used = with_external.iter().filter(|&&e| e).count();
    if report.samples_used < problem.samples.len() {
        report.notes.push(format!(
            "{} samples without an external pose left out",
            problem.samples.len() - report.samples_used
        ));
    }
    let mut cost = params_cost(problem, est, &with_external)?.0;
    for iteration in 1..=options.max_iterations {
        let lin = problem::linearise(problem, est).map_err(|e| kin_error(problem, e))?;
        let (h, b) = parameter_system(problem, &lin, |j| with_external[j]);
        let (step, singular) = solve_psd(&h, &(-b));
        if singular && iteration == 1 {
            report
                .notes
                .push("regression matrix singular: minimum-norm steps".into());
        }
        let mut trial = est.clone();
        params::apply(&mut trial.robot, &problem.layout, step.as_slice());
        let (new_cost, res) = params_cost(problem, &trial, &with_external)?;
        let step_norm = step.norm();
        *est = trial;
        emit(
            report_from_residuals(problem, &res, iteration, new_cost, step_norm),
            report,
        );
        let done = converged(cost, new_cost, step_norm);
        cost = new_cost;
        if done {
            report.converged = true;
            break;
        }
    }
    Ok(())
}

/// Cost of the readings of the selected samples plus parameter priors, poses as they are,
/// and the reading residuals (m) of all samples.
fn params_cost(
    problem: &Problem,
    est: &Estimate,
    include: &[bool],
) -> Result<(f64, problem::Residuals), CalibError> {
    let res = problem::residuals(problem, est).map_err(|e| kin_error(problem, e))?;
    let mut total = 0.0;
    for (j, r) in res.iter().enumerate() {
        if include[j] {
            for (i, v) in r.iter().enumerate() {
                total += problem.loss.cost(v / problem.length_sigma[i]);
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

/// The external-pose part of the cost.
fn pose_prior_cost(problem: &Problem, est: &Estimate) -> f64 {
    est.poses
        .iter()
        .enumerate()
        .filter_map(|(j, p)| problem::pose_prior(problem, j, p))
        .map(|pp| pp.cost(&problem.loss))
        .sum()
}

/// Refine one pose by Gauss–Newton on its readings and its external measurement (the prior),
/// parameters held: the paper's per-pose correction through the wire Jacobian.
fn refine_pose(problem: &Problem, est: &mut Estimate, j: usize) -> Result<(), CalibError> {
    for _ in 0..POSE_STEPS {
        let step = pose_step(problem, &est.robot, j, &est.poses[j], true)
            .map_err(|e| kin_error(problem, (j, e)))?;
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

/// Gauss–Newton steps per pose and alternation of Algorithm 2.
const POSE_STEPS: usize = 3;
/// Algorithm 2 alternates until one round improves the objective by less than this share:
/// block-wise alternation converges only linearly, and the stages after it do the rest.
const POSE_STALL: f64 = 1e-2;

/// Algorithm 2: each pose is corrected through the wire Jacobian with its measurement as a
/// prior (six unknowns per pose), alternating with parameter re-fits, to convergence.
fn pose_stage(
    problem: &Problem,
    est: &mut Estimate,
    options: &Options,
    report: &mut StageReport,
    emit: &mut Emit,
) -> Result<(), CalibError> {
    let all = vec![true; problem.samples.len()];
    let mut cost = problem::cost(problem, est, true).map_err(|e| kin_error(problem, e))?;
    for iteration in 1..=options.max_iterations {
        for j in 0..problem.samples.len() {
            refine_pose(problem, est, j)?;
        }
        let lin = problem::linearise(problem, est).map_err(|e| kin_error(problem, e))?;
        let (h, b) = parameter_system(problem, &lin, |_| true);
        let (step, _) = solve_psd(&h, &(-b));
        let mut trial = est.clone();
        params::apply(&mut trial.robot, &problem.layout, step.as_slice());
        // Keep the re-fit only if it helps with the poses as they are (it always should for
        // a Gauss–Newton step on a convex sub-problem; this guards the nonlinearity).
        let current = params_cost(problem, est, &all)?;
        let refit = params_cost(problem, &trial, &all)?;
        let (readings_cost, res) = if refit.0 <= current.0 {
            *est = trial;
            refit
        } else {
            current
        };
        let new_cost = readings_cost + pose_prior_cost(problem, est);
        let step_norm = step.norm();
        emit(
            report_from_residuals(problem, &res, iteration, new_cost, step_norm),
            report,
        );
        let stalled = cost - new_cost <= POSE_STALL * cost;
        let done = converged(cost, new_cost, step_norm) || stalled;
        cost = new_cost;
        if done {
            report.converged = true;
            break;
        }
    }
    Ok(())
}

/// Algorithm 3: self-calibration through the kinematic loop closures. The poses come from
/// forward kinematics with the current parameters, so the only information left in the
/// readings is what no pose can explain — the closure of the loops anchor → cable → platform
/// → cable → anchor between the wires (the paper's n(n−1)/2 pairwise closures per pose are
/// combinations of it). Parameters are fitted to it with the poses eliminated; external
/// measurements only fix the world frame afterwards.
fn loop_stage(
    problem: &Problem,
    est: &mut Estimate,
    options: &Options,
    report: &mut StageReport,
    emit: &mut Emit,
) -> Result<(), CalibError> {
    let mut failed: Vec<String> = Vec::new();
    let place = |est: &mut Estimate, failed: &mut Vec<String>| {
        for j in 0..problem.samples.len() {
            let placed = place_pose(problem, &est.robot, j, &est.poses[j])
                .or_else(|| fk_pose(problem, &est.robot, j, Some(&est.poses[j])).ok());
            match placed.ok_or_else(|| "forward kinematics cannot place this pose".to_owned()) {
                Ok(p) => est.poses[j] = p,
                Err(reason) => failed.push(format!("{}: {reason}", problem.samples[j].id)),
            }
        }
    };
    place(est, &mut failed);
    let mut cost = problem::cost(problem, est, false).map_err(|e| kin_error(problem, e))?;
    let free_gauge = matches!(gauge(problem), Ok(Gauge::ExternalPoses { .. }));
    for iteration in 1..=options.max_iterations {
        let lin = problem::linearise(problem, est).map_err(|e| kin_error(problem, e))?;
        let red = reduce(problem, &lin, 0.0, false);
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
            let mut trial_failed = Vec::new();
            place(&mut trial, &mut trial_failed);
            if let Ok((c, res)) = problem::evaluate(problem, &trial, false)
                && c <= cost
            {
                accepted = Some((trial, c, res));
                break;
            }
            scale *= 0.5;
        }
        let step_norm = step.norm() * scale;
        let Some((next, new_cost, res)) = accepted else {
            report.converged = true;
            report
                .notes
                .push("no further improvement of the loop closures".into());
            break;
        };
        *est = next;
        emit(
            report_from_residuals(problem, &res, iteration, new_cost, step_norm),
            report,
        );
        let done = converged(cost, new_cost, step_norm);
        cost = new_cost;
        if done {
            report.converged = true;
            break;
        }
    }
    if !failed.is_empty() {
        failed.sort();
        failed.dedup();
        report.notes.push(format!(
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
        report.notes.push(match rotations.len() {
            3 => "world frame aligned to the external pose measurements".into(),
            1 => "world frame shifted and turned about the common pulley axis onto the external pose measurements (its tilt is fixed by the pulley axes)".into(),
            _ => "world frame shifted onto the external pose measurements (its orientation is fixed by the pulley axes)".into(),
        });
    }
    Ok(())
}

/// Directions in parameter space that no cable length can see: a rigid motion of the world
/// frame (when every anchor is free: anchors move with it, axes turn with it) and of the
/// platform frame (when every attachment is free; the poses absorb it).
fn gauge_basis(problem: &Problem, robot: &crate::model::Robot) -> Option<DMatrix<f64>> {
    let layout = &problem.layout;
    let all = |locals: std::ops::Range<usize>| {
        layout
            .free
            .iter()
            .all(|f| locals.clone().all(|l| f.contains(&l)))
    };
    let mut columns: Vec<nalgebra::DVector<f64>> = Vec::new();
    let motion = |point: &dyn Fn(usize) -> nalgebra::Vector3<f64>,
                  first: usize,
                  axes: bool,
                  rotations: &[nalgebra::Vector3<f64>],
                  columns: &mut Vec<nalgebra::DVector<f64>>| {
        for d in 0..3 + rotations.len() {
            let mut col = nalgebra::DVector::zeros(layout.count);
            let mut t = nalgebra::Vector3::zeros();
            let mut w = nalgebra::Vector3::zeros();
            if d < 3 {
                t[d] = 1.0;
            } else {
                w = rotations[d - 3];
            }
            for (wi, free) in layout.free.iter().enumerate() {
                let dp = t + w.cross(&point(wi));
                for (j, &l) in free.iter().enumerate() {
                    let k = layout.start[wi] + j;
                    if (first..first + 3).contains(&l) {
                        col[k] = dp[l - first];
                    } else if axes && (l == 6 || l == 7) {
                        let (k1, k2) = robot.wires[wi].axis_frame();
                        col[k] = w.dot(if l == 6 { &k1 } else { &k2 });
                    }
                }
            }
            columns.push(col);
        }
    };
    if all(0..3) {
        let rotations = gauge_rotations(problem, robot);
        motion(
            &|wi| robot.wires[wi].anchor,
            0,
            true,
            &rotations,
            &mut columns,
        );
    }
    if all(3..6) {
        let all_turns = [
            nalgebra::Vector3::x(),
            nalgebra::Vector3::y(),
            nalgebra::Vector3::z(),
        ];
        motion(
            &|wi| robot.wires[wi].attachment,
            3,
            false,
            &all_turns,
            &mut columns,
        );
    }
    (!columns.is_empty()).then(|| DMatrix::from_columns(&columns))
}

/// The rotations of the world frame that the cable lengths cannot see: all of them if the
/// pulley axes turn along (all free) or there are no pulleys; otherwise only turns about a
/// direction every axis is parallel to (e.g. vertical axes: turning about z). A turn that
/// tilts a fixed axis changes the wrap angles, so the data see it, weakly but truly.
fn gauge_rotations(problem: &Problem, robot: &crate::model::Robot) -> Vec<nalgebra::Vector3<f64>> {
    let axes_free = problem
        .layout
        .free
        .iter()
        .all(|f| f.contains(&6) && f.contains(&7));
    if axes_free || robot.wires.iter().all(|w| w.radius == 0.0) {
        return vec![
            nalgebra::Vector3::x(),
            nalgebra::Vector3::y(),
            nalgebra::Vector3::z(),
        ];
    }
    let e0 = robot.wires[0].axis.into_inner();
    let parallel = robot
        .wires
        .iter()
        .filter(|w| w.radius > 0.0)
        .all(|w| w.axis.cross(&e0).norm() < 1e-9);
    if parallel { vec![e0] } else { Vec::new() }
}

/// Restrict `H x = r` to the complement of the columns of `g`: the solution has no component
/// along them. (`P H P + c G Gᵀ` is regular where `H` was singular only along `G`.)
fn project_out(
    h: &DMatrix<f64>,
    r: &DVector<f64>,
    g: Option<&DMatrix<f64>>,
) -> (DMatrix<f64>, DVector<f64>) {
    let Some(g) = g else {
        return (h.clone(), r.clone());
    };
    let n = h.nrows();
    let gtg = g.transpose() * g;
    let Some(inv) = gtg.clone().try_inverse() else {
        return (h.clone(), r.clone());
    };
    let p = DMatrix::identity(n, n) - g * inv * g.transpose();
    let c = h.trace() / n as f64;
    (&p * h * &p + g * g.transpose() * c, &p * r)
}

/// The rigid transform of the world frame that best maps the estimated poses onto their
/// external measurements (weighted by their σ), by Gauss–Newton from the identity.
fn align_to_external(
    problem: &Problem,
    est: &Estimate,
    rotations: &[nalgebra::Vector3<f64>],
) -> Option<Pose> {
    let pairs: Vec<(Pose, Pose, f64, f64)> = (0..problem.samples.len())
        .filter_map(|j| {
            problem
                .external_sigma(j)
                .map(|(y, sp, so)| (est.poses[j], y, sp, so))
        })
        .collect();
    if pairs.is_empty() {
        return None;
    }
    let mut t = Pose::identity();
    for _ in 0..30 {
        let mut h = nalgebra::Matrix6::<f64>::zeros();
        let mut g = Vector6::zeros();
        for (x, y, sp, so) in &pairs {
            let q = t.transform_point(&x.position);
            let rp = (q - y.position) / *sp;
            let ro = crate::model::pose::rotation_vector(
                &(t.rotation * x.rotation * y.rotation.inverse()),
            ) / *so;
            // d(R x + t)/d[δt; δo] = [I, −[R x]×]; the orientation residual moves one to one.
            let rx = t.rotation * x.position;
            let skew = rx.cross_matrix();
            let mut jp = nalgebra::Matrix3x6::<f64>::zeros();
            jp.fixed_view_mut::<3, 3>(0, 0)
                .copy_from(&nalgebra::Matrix3::identity());
            jp.fixed_view_mut::<3, 3>(0, 3).copy_from(&(-skew));
            let jp = jp / *sp;
            let mut jo = nalgebra::Matrix3x6::<f64>::zeros();
            jo.fixed_view_mut::<3, 3>(0, 3)
                .copy_from(&(nalgebra::Matrix3::identity() / *so));
            h += jp.transpose() * jp + jo.transpose() * jo;
            g += jp.transpose() * rp + jo.transpose() * ro;
        }
        // Only translations and the invisible turns are the frame's to choose.
        let mut basis = DMatrix::<f64>::zeros(6, 3 + rotations.len());
        for d in 0..3 {
            basis[(d, d)] = 1.0;
        }
        for (k, u) in rotations.iter().enumerate() {
            for d in 0..3 {
                basis[(3 + d, 3 + k)] = u[d];
            }
        }
        let hd = DMatrix::from_column_slice(6, 6, h.as_slice());
        let gd = DVector::from_column_slice(g.as_slice());
        let y = -(basis.transpose() * &hd * &basis)
            .cholesky()?
            .solve(&(basis.transpose() * gd));
        let step = &basis * y;
        let dp = nalgebra::Vector3::new(step[0], step[1], step[2]);
        let dor = nalgebra::Vector3::new(step[3], step[4], step[5]);
        // Left-perturb the transform: rotation about the world origin, then translation.
        let turn = nalgebra::Rotation3::new(dor);
        t = Pose {
            position: turn * t.position + dp,
            rotation: turn * t.rotation,
        };
        if step.norm() < 1e-14 {
            break;
        }
    }
    Some(t)
}

/// The joint estimator: Levenberg–Marquardt over all free parameters and all poses at once,
/// pose blocks eliminated by Schur complement, robust loss by reweighting, bounds by a QP.
///
/// The damping acts on the reduced system only: the pose blocks are always well
/// conditioned (six or more wires per pose), so each pose step is the exact minimiser for
/// its parameter step, and a rejected step costs a Cholesky factorisation rather than a new
/// elimination. The damping follows the gain ratio (Nielsen's rule).
fn joint(
    problem: &Problem,
    est: &mut Estimate,
    options: &Options,
    report: &mut StageReport,
    emit: &mut Emit,
    cache: &mut Option<Information>,
) -> Result<(), CalibError> {
    let mut cost = problem::cost(problem, est, true).map_err(|e| kin_error(problem, e))?;
    let mut lambda = 1e-9;
    let mut nu = 2.0;
    let mut qp_steps = 0;
    for iteration in 1..=options.max_iterations {
        let info = information(problem, est, cache).map_err(|e| kin_error(problem, e))?;
        let (lin, red) = (&info.lin, &info.red);
        let dev = problem.deviation(&est.robot);
        let bounds = StepBounds::from_deviation(&problem.bounds, &dev);
        let mut accepted = None;
        for _ in 0..40 {
            let mut damped = red.s.clone();
            for k in 0..damped.nrows() {
                damped[(k, k)] += lambda * red.s[(k, k)].max(1e-9);
            }
            let (mut step, _) = solve_psd(&damped, &(-&red.b));
            if !bounds.is_empty() && !bounds.satisfied_by(&step) {
                match bounded_step(&damped, &red.b, &bounds) {
                    Some(s) => step = s,
                    None => bounds.clip(&mut step),
                }
                qp_steps += 1;
            }
            let pose_steps = back_substitute(problem, lin, red, &step);
            let mut trial = est.clone();
            params::apply(&mut trial.robot, &problem.layout, step.as_slice());
            for (p, d) in trial.poses.iter_mut().zip(&pose_steps) {
                *p = p.perturbed(d);
            }
            // The Gauss–Newton model's decrease of the cost Σz² for this step.
            let predicted = -2.0 * red.b.dot(&step) - (&red.s * &step).dot(&step);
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
                    accepted = Some((trial, c, step.norm(), res));
                    break;
                }
                _ => {
                    lambda *= nu;
                    nu *= 2.0;
                }
            }
        }
        let Some((next, new_cost, step_norm, res)) = accepted else {
            report.converged = true;
            break;
        };
        *est = next;
        emit(
            report_from_residuals(problem, &res, iteration, new_cost, step_norm),
            report,
        );
        let done = step_norm < STEP_TOLERANCE
            || cost - new_cost <= JOINT_CHI2_TOLERANCE.max(1e-12 * cost)
            || new_cost <= ROUNDING_COST;
        cost = new_cost;
        if done {
            report.converged = true;
            break;
        }
    }
    if qp_steps > 0 {
        report
            .notes
            .push(format!("{qp_steps} steps held inside the bounds (QP)"));
    }
    Ok(())
}

/// The joint stage stops when an iteration lowers the whitened cost (a χ²) by less than
/// this: the estimate then moves by a few hundredths of its 1σ at most.
const JOINT_CHI2_TOLERANCE: f64 = 1e-3;

/// The linearisation and reduced system at one estimate, kept so that the identifiability
/// check, the joint iterations and the end-of-stage covariance do not rebuild it.
pub struct Information {
    at: Estimate,
    lin: problem::Linearisation,
    red: super::normal::Reduced,
    sigma: Option<Vec<Option<f64>>>,
}

impl Information {
    /// 1σ of the free parameters at this estimate (computed once).
    fn sigma(&mut self) -> Vec<Option<f64>> {
        self.sigma
            .get_or_insert_with(|| sigma_from_information(&self.red.s))
            .clone()
    }
}

fn information<'a>(
    problem: &Problem,
    est: &Estimate,
    cache: &'a mut Option<Information>,
) -> Result<&'a mut Information, problem::AtSample> {
    let fresh = cache.as_ref().is_some_and(|c| c.at == *est);
    if !fresh {
        let lin = problem::linearise(problem, est)?;
        let red = reduce(problem, &lin, 0.0, true);
        *cache = Some(Information {
            at: est.clone(),
            lin,
            red,
            sigma: None,
        });
    }
    // Just filled if it was not fresh.
    Ok(cache.as_mut().expect("information cache filled above"))
}

/// 1σ of every free parameter from the inverse of the reduced information matrix; `None`
/// for a parameter that lies in a direction the data and priors do not determine.
pub fn covariance_sigma(
    problem: &Problem,
    est: &Estimate,
) -> Result<Vec<Option<f64>>, problem::AtSample> {
    let mut cache = None;
    let info = information(problem, est, &mut cache)?;
    Ok(sigma_from_information(&info.red.s))
}

pub fn sigma_from_information(s: &DMatrix<f64>) -> Vec<Option<f64>> {
    let p = s.nrows();
    if let Some(c) = s.clone().cholesky() {
        // (S⁻¹)_kk is the squared norm of column k of L⁻¹: no need for the whole inverse.
        if let Some(l_inv) = c.l().solve_lower_triangular(&DMatrix::identity(p, p)) {
            return (0..p)
                .map(|k| Some(l_inv.column(k).norm_squared().sqrt()))
                .collect();
        }
    }
    // Singular: report σ only for parameters outside the null space.
    let eig = s.clone().symmetric_eigen();
    let max = eig.eigenvalues.iter().cloned().fold(0.0, f64::max);
    let inv = pseudo_inverse(s);
    (0..p)
        .map(|k| {
            let in_null = eig.eigenvalues.iter().enumerate().any(|(e, &l)| {
                l <= super::normal::RANK_TOLERANCE * max && eig.eigenvectors[(k, e)].abs() > 1e-6
            });
            (!in_null).then(|| inv[(k, k)].max(0.0).sqrt())
        })
        .collect()
}

/// The Cramér–Rao bound: the smallest 1σ any unbiased estimator can reach for each free
/// parameter with these poses and noise levels (poses are nuisance parameters, external
/// measurements and priors included).
pub fn cramer_rao(
    problem: &Problem,
    truth: &Estimate,
) -> Result<Vec<Option<f64>>, problem::AtSample> {
    let mut p = problem.clone();
    p.loss = super::problem::Loss::None;
    covariance_sigma(&p, truth)
}

fn parameter_table(
    problem: &Problem,
    est: &Estimate,
    sigma: &[Option<f64>],
) -> Vec<ParameterEstimate> {
    let dev = problem.deviation(&est.robot);
    problem
        .layout
        .entries()
        .iter()
        .enumerate()
        .map(|(k, &(w, l))| {
            let nominal = nominal_value(&problem.nominal.wires[w], l);
            ParameterEstimate {
                name: problem.layout.name(&est.robot, k),
                nominal,
                estimate: nominal + dev[k],
                sigma: sigma[k],
            }
        })
        .collect()
}

/// The nominal value of a local parameter (tilts are 0 at nominal).
fn nominal_value(w: &crate::model::Wire, local: usize) -> f64 {
    match local {
        0..3 => w.anchor[local],
        3..6 => w.attachment[local - 3],
        6 | 7 => 0.0,
        8 => w.radius,
        _ => w.offset,
    }
}
