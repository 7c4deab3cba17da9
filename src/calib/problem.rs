//! The calibration problem: the measurement model (readings, external poses, parameter
//! priors), its whitened residuals and their derivatives at an estimate.

use nalgebra::{Vector3, Vector6};

use super::parallel;
use super::params::{self, LOCAL, Layout};
use crate::model::pose::rotation_vector;
use crate::model::{Excluded, Sample, SampleSet};
use crate::model::{
    KinematicsError, Needed, Pose, Robot, WireReading, reading_length, wire_kinematics,
    wire_reading_of,
};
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
    /// The one default every caller uses: robust, so a single bad capture cannot drag the
    /// estimate, and identical to plain least squares on clean data.
    pub const DEFAULT: Loss = Loss::Huber(Self::HUBER_SCALE);
    pub const CAUCHY_SCALE: f64 = 2.0;

    pub fn parse(text: &str) -> Result<Loss, UnknownLoss> {
        match text {
            "none" => Ok(Loss::None),
            "huber" => Ok(Loss::Huber(Self::HUBER_SCALE)),
            "cauchy" => Ok(Loss::Cauchy(Self::CAUCHY_SCALE)),
            _ => Err(UnknownLoss(text.to_owned())),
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

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("unknown loss `{0}` (expected none, huber or cauchy)")]
pub struct UnknownLoss(pub String);

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("give two positive numbers \"position_m,orientation_rad\" (got {position}, {orientation})")]
pub struct BadPoseSigma {
    pub position: f64,
    pub orientation: f64,
}

/// The 1σ of an external pose measurement where a sample does not give its own: position
/// (m) and orientation (rad).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct PoseSigma {
    pub position: f64,
    pub orientation: f64,
}

impl PoseSigma {
    /// The one default every caller uses (CLI, wizard, replay, planner): a pose sensor good to
    /// about a millimetre and two milliradians.
    pub const DEFAULT: PoseSigma = PoseSigma {
        position: 0.001,
        orientation: 0.002,
    };

    /// Both must be positive and finite.
    pub fn new(position: f64, orientation: f64) -> Result<PoseSigma, BadPoseSigma> {
        let ok = |v: f64| v.is_finite() && v > 0.0;
        if ok(position) && ok(orientation) {
            Ok(PoseSigma {
                position,
                orientation,
            })
        } else {
            Err(BadPoseSigma {
                position,
                orientation,
            })
        }
    }
}

impl Default for PoseSigma {
    fn default() -> Self {
        PoseSigma::DEFAULT
    }
}

/// Everything fixed about a calibration run: the model, the data and the noise levels.
/// Built by [`Problem::builder`], the one place where samples are screened and corrected and
/// where the defaults live, so that every caller solves the same problem for the same data.
#[derive(Debug, Clone)]
pub struct Problem {
    pub nominal: Robot,
    pub layout: Layout,
    pub samples: Vec<Sample>,
    /// Samples screened out before the solve, with the reason.
    pub excluded: Vec<Excluded>,
    /// 1σ of each wire's readings, m.
    pub length_sigma: Vec<f64>,
    /// Default 1σ of external poses where a sample does not give its own.
    pub pose_sigma: PoseSigma,
    /// Prior 1σ of each free parameter (survey), if any.
    pub priors: Vec<Option<f64>>,
    pub bounds: Vec<(Option<f64>, Option<f64>)>,
    pub loss: Loss,
}

/// Sets up a [`Problem`] from a nominal profile: `Problem::builder(&profile).samples(s)
/// .free(layout).pose_sigma(σ).loss(loss).build()`.
#[derive(Debug, Clone)]
pub struct ProblemBuilder<'a> {
    profile: &'a Profile,
    samples: Vec<Sample>,
    excluded: Vec<Excluded>,
    layout: Option<Layout>,
    pose_sigma: PoseSigma,
    loss: Loss,
}

impl<'a> ProblemBuilder<'a> {
    /// Samples as captured (a journal, the wizard): screened at [`build`](Self::build).
    pub fn samples(mut self, samples: Vec<Sample>) -> Self {
        self.samples = samples;
        self
    }

    /// Samples already screened by their reader (CSV), with what it excluded; screened again
    /// at [`build`](Self::build), which changes nothing for them.
    pub fn sample_set(mut self, set: SampleSet) -> Self {
        self.samples = set.samples;
        self.excluded = set.excluded;
        self
    }

    /// The free parameters (default: [`Layout::DEFAULT_SPEC`]).
    pub fn free(mut self, layout: Layout) -> Self {
        self.layout = Some(layout);
        self
    }

    /// 1σ of external poses that do not carry their own (default [`PoseSigma::DEFAULT`]).
    pub fn pose_sigma(mut self, sigma: PoseSigma) -> Self {
        self.pose_sigma = sigma;
        self
    }

    /// The robust loss (default [`Loss::DEFAULT`]).
    pub fn loss(mut self, loss: Loss) -> Self {
        self.loss = loss;
        self
    }

    /// Screen the samples (a redo replaces the earlier capture, non-finite readings are
    /// excluded, a wrong reading count is an error), map readings taken under tension on
    /// elastic cables to geometric lengths, and take the noise levels, priors and bounds from
    /// the profile.
    pub fn build(self) -> Result<Problem, super::CalibError> {
        let profile = self.profile;
        let wires = profile.robot.wire_count();
        let mut set =
            super::samples::screen(self.samples, wires).map_err(super::CalibError::Samples)?;
        // What the reader excluded first, in its order; a later capture of the same id
        // (screened in) supersedes an earlier exclusion.
        let mut excluded: Vec<Excluded> = self
            .excluded
            .into_iter()
            .filter(|e| !set.samples.iter().any(|s| s.id == e.id))
            .collect();
        excluded.append(&mut set.excluded);
        // A sagging cable's shape depends on its tension: the sag model needs it measured.
        if let Some(problem) = missing_tensions(&profile.robot, &set.samples) {
            return Err(super::CalibError::Samples(problem));
        }
        // Readings taken under tension on elastic straight cables: map them to geometric
        // lengths (the sagging model reads unstretched cable itself).
        super::stretch::correct_samples(&profile.robot, &mut set.samples);
        let layout = match self.layout {
            Some(l) => l,
            None => Layout::parse(Layout::DEFAULT_SPEC, &profile.robot)
                .map_err(|e| super::CalibError::Samples(e.to_string()))?,
        };
        let length_sigma = (0..wires)
            .map(|i| profile.wire_uncertainty(i).length_sigma())
            .collect();
        Ok(Problem {
            nominal: profile.robot.clone(),
            priors: params::priors(profile, &layout),
            bounds: params::bounds(profile, &layout),
            layout,
            samples: set.samples,
            excluded,
            length_sigma,
            pose_sigma: self.pose_sigma,
            loss: self.loss,
        })
    }
}

/// Why the samples cannot be fitted with the sagging model, if they cannot: a sample without
/// a tension for a wire with `mass_per_length` (its shape, hence its reading, depends on it).
fn missing_tensions(robot: &Robot, samples: &[Sample]) -> Option<String> {
    samples.iter().find_map(|s| {
        let (i, w) = robot.wires.iter().enumerate().find(|(i, w)| {
            w.mass_per_length > 0.0 && tension(s, *i).is_none_or(|t| !(t > 0.0 && t.is_finite()))
        })?;
        Some(format!(
            "sample {}: no positive tension t{} for wire {}, whose cable sags (mass_per_length \
             {} kg/m): the sag model needs the measured winch tensions t1 … t{} in every \
             sample (remove mass_per_length from the profile to fit the straight model)",
            s.id,
            i + 1,
            w.name,
            w.mass_per_length,
            robot.wire_count()
        ))
    })
}

impl Problem {
    /// Start setting up a calibration of `profile` (the nominal geometry).
    pub fn builder(profile: &Profile) -> ProblemBuilder<'_> {
        ProblemBuilder {
            profile,
            samples: Vec::new(),
            excluded: Vec::new(),
            layout: None,
            pose_sigma: PoseSigma::DEFAULT,
            loss: Loss::DEFAULT,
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
                e.sigma_position.unwrap_or(self.pose_sigma.position),
                e.sigma_orientation.unwrap_or(self.pose_sigma.orientation),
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
    /// `model − reading`, m: the residual the cost is taken of (kept so a stage can price
    /// the estimate it linearised without evaluating its readings again).
    pub residual: f64,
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
    let n = problem.wires();
    // The first failing sample's error, as a sequential loop would give it.
    parallel::map(problem.samples.len(), n * READING_WORK, |j| {
        sample_residuals(problem, est, j)
    })
    .into_iter()
    .collect()
}

/// [`residuals`] of sample `j` alone.
pub(crate) fn sample_residuals(
    problem: &Problem,
    est: &Estimate,
    j: usize,
) -> Result<Vec<f64>, AtSample> {
    let (s, pose) = (&problem.samples[j], &est.poses[j]);
    est.robot
        .wires
        .iter()
        .zip(&s.readings)
        .enumerate()
        .map(|(i, (w, m))| {
            model_length(s, i, w, pose, &est.robot.platform.gravity)
                .map(|l| l + w.offset - m)
                .map_err(|e| (j, e))
        })
        .collect()
}

/// About the cost of one reading's model in multiply-adds, for splitting work over threads.
pub(crate) const READING_WORK: usize = 150;

/// The measurement model of wire `i`'s reading in `sample` at `pose`, without the offset:
/// the straight cable (readings already mapped to geometric lengths at build) or, for a wire
/// with `mass_per_length`, the sagging one at the sample's measured tension. Every stage,
/// the covariance and the pose fits evaluate readings through this and [`model_reading`].
pub(crate) fn model_length(
    sample: &Sample,
    i: usize,
    wire: &crate::model::Wire,
    pose: &Pose,
    gravity: &Vector3<f64>,
) -> Result<f64, KinematicsError> {
    reading_length(wire, pose, tension(sample, i), gravity)
}

/// [`model_length`] with its derivatives: the pose row and the `needed` parameter
/// sensitivities ([`Needed::ALL`] for all of them).
pub(crate) fn model_reading(
    sample: &Sample,
    i: usize,
    wire: &crate::model::Wire,
    pose: &Pose,
    gravity: &Vector3<f64>,
    needed: Needed,
) -> Result<WireReading, KinematicsError> {
    wire_reading_of(wire, pose, tension(sample, i), gravity, needed)
}

/// [`model_length`] with its pose derivative only (placing a pose, parameters held).
pub(crate) fn model_pose_reading(
    sample: &Sample,
    i: usize,
    wire: &crate::model::Wire,
    pose: &Pose,
    gravity: &Vector3<f64>,
) -> Result<(f64, Vector6<f64>), KinematicsError> {
    crate::model::pose_reading(wire, pose, tension(sample, i), gravity)
}

fn tension(sample: &Sample, i: usize) -> Option<f64> {
    sample.tensions.as_ref().and_then(|t| t.get(i).copied())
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

/// Linearise the whole problem at `est` (the samples on all cores).
pub fn linearise(problem: &Problem, est: &Estimate) -> Result<Linearisation, AtSample> {
    linearise_reusing(problem, est, None)
}

/// [`linearise`] into the rows of a `spare` linearisation that is no longer needed: the joint
/// stage linearises once an iteration, and a fresh buffer of some 150 bytes a reading would
/// be faulted in page by page each time (a third of the process's time at 1000 poses).
pub fn linearise_reusing(
    problem: &Problem,
    est: &Estimate,
    spare: Option<Linearisation>,
) -> Result<Linearisation, AtSample> {
    let n = problem.wires();
    // Every row is written below, so a spare buffer of the right size is taken as it is.
    let mut rows = spare.map(|l| l.rows).unwrap_or_default();
    if rows.len() != problem.samples.len() * n {
        rows = zeroed_rows(problem.samples.len() * n);
    }
    parallel::fill(&mut rows, n, n * 2 * READING_WORK, |j, out| {
        linearise_sample(problem, est, j, out)
    })?;
    Ok(linearisation_from_rows(problem, est, rows, true))
}

/// Sample `j`'s rows of [`linearise`] into `out` (one per wire): what the linearisation
/// computes for it, so a stage that evaluates one sample at a time (pricing a trial pose
/// by pose) gets the same rows to the bit.
pub(crate) fn linearise_sample(
    problem: &Problem,
    est: &Estimate,
    j: usize,
    out: &mut [ReadingRow],
) -> Result<(), AtSample> {
    let (sample, pose) = (&problem.samples[j], &est.poses[j]);
    let gravity = &est.robot.platform.gravity;
    for ((i, wire), slot) in est.robot.wires.iter().enumerate().zip(out) {
        // Only the free parameters' sensitivities are packed below.
        let needed = Needed::of(&problem.layout.free[i]);
        let reading = model_reading(sample, i, wire, pose, gravity, needed).map_err(|e| (j, e))?;
        let sens = reading.sensitivity;
        let inv = 1.0 / problem.length_sigma[i];
        // The same expression as `residuals`, so the two agree to the bit.
        let residual = reading.length + wire.offset - sample.readings[i];
        let z = residual * inv;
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
        *slot = ReadingRow {
            z,
            pose: sens.pose * inv,
            params: packed,
            weight: problem.loss.weight(z),
            residual,
        };
    }
    Ok(())
}

/// The linearisation at `est` whose reading rows `rows` (sample-major) are already
/// computed: the parameter priors added, and the pose priors `with_pose_priors` (without,
/// every sample's is `None`: for an objective that has none, the loop stage's).
pub(crate) fn linearisation_from_rows(
    problem: &Problem,
    est: &Estimate,
    rows: Vec<ReadingRow>,
    with_pose_priors: bool,
) -> Linearisation {
    let pose_priors = if with_pose_priors {
        est.poses
            .iter()
            .enumerate()
            .map(|(j, p)| pose_prior(problem, j, p))
            .collect()
    } else {
        vec![None; est.poses.len()]
    };
    let dev = problem.deviation(&est.robot);
    let param_priors = problem
        .priors
        .iter()
        .zip(&dev)
        .map(|(s, d)| s.map(|s| (d / s, 1.0 / s)))
        .collect();
    Linearisation {
        rows,
        pose_priors,
        param_priors,
    }
}

/// `len` rows of zeros, from the allocator's zeroed memory. A large block comes as fresh
/// pages, zero already, that nothing touches here: the threads filling the rows fault them
/// in side by side. (Copying an empty row into each, as `vec!` does, faulted 5 MB in on one
/// core at 32 wires × 1000 poses: a quarter of the first linearisation.)
fn zeroed_rows(len: usize) -> Vec<ReadingRow> {
    // Every field by name and type: a new one, or another type, stops this compiling until
    // the safety argument below is looked at again.
    #[allow(dead_code)]
    fn fields_are_f64s(row: ReadingRow) -> (f64, Vector6<f64>, [f64; LOCAL], f64, f64) {
        let ReadingRow {
            z,
            pose,
            params,
            weight,
            residual,
        } = row;
        (z, pose, params, weight, residual)
    }
    let Ok(layout) = std::alloc::Layout::array::<ReadingRow>(len) else {
        panic!("{len} reading rows do not fit in the address space");
    };
    if layout.size() == 0 {
        return Vec::new();
    }
    // SAFETY: a `ReadingRow` is `f64`s only (plain, in arrays and in nalgebra's array
    // storage), for which all-zero bytes are the value 0.0, so the zeroed block holds `len`
    // valid rows; it comes from the global allocator with exactly the layout of `len` rows,
    // which is what `Vec::from_raw_parts` needs to own and free it.
    unsafe {
        let ptr = std::alloc::alloc_zeroed(layout).cast::<ReadingRow>();
        if ptr.is_null() {
            std::alloc::handle_alloc_error(layout);
        }
        Vec::from_raw_parts(ptr, len, len)
    }
}

/// A row of nothing, to size a buffer of rows before they are filled.
pub(crate) const EMPTY_ROW: ReadingRow = ReadingRow {
    z: 0.0,
    pose: Vector6::new(0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
    params: [0.0; LOCAL],
    weight: 0.0,
    residual: 0.0,
};

impl Linearisation {
    /// The reading residuals (m) the linearisation was taken at: [`residuals`] at the same
    /// estimate, without evaluating the readings again.
    pub fn residuals(&self, wires: usize) -> Residuals {
        self.rows
            .chunks(wires.max(1))
            .map(|r| r.iter().map(|row| row.residual).collect())
            .collect()
    }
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
    Ok((cost_of_residuals(problem, est, &res, with_pose_priors), res))
}

/// [`cost`] at `est` from its reading residuals `res` (m), as [`residuals`] gives them.
pub(crate) fn cost_of_residuals(
    problem: &Problem,
    est: &Estimate,
    res: &Residuals,
    with_pose_priors: bool,
) -> f64 {
    let mut total = 0.0;
    for r in res {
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
    plus_param_priors(problem, est, total)
}

/// `total` with the parameter priors' terms at `est` added, one by one, in parameter
/// order (the last terms of [`cost`]).
pub(crate) fn plus_param_priors(problem: &Problem, est: &Estimate, mut total: f64) -> f64 {
    let dev = problem.deviation(&est.robot);
    for (s, d) in problem.priors.iter().zip(&dev) {
        if let Some(s) = s {
            total += (d / s).powi(2);
        }
    }
    total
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
