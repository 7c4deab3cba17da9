//! The solver: its options (stages, iterations, tolerances, damping, outlier handling), the
//! driver that runs the stages in order and re-runs the last one without gross external
//! outliers, and what it returns ([`Solution`]: estimate, 1σ, [`Summary`]). The split
//! follows Ceres' Problem / Solver::Options / Summary.

use super::counts::check_counts;
use super::covariance::{fit_statistic, information};
use super::error::{CalibError, kin_error};
use super::gauge::gauge;
use super::identify;
use super::outliers::{self, Verdict};
use super::pose_fit::fk_pose;
use super::problem::{Estimate, Problem};
use super::report::{Event, Summary};
use super::sanity;
use super::stage::Stage;
use super::stages::{reweight_by_noise, run_joint, run_stage};
use super::variance::{Assumed, Components, Noise};
use crate::model::Excluded;

/// When a stage stops.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tolerances {
    /// Relative cost change below which a stage has converged.
    pub cost: f64,
    /// Parameter step (m, rad) below which a stage has converged.
    pub step: f64,
    /// A cost this small means residuals at rounding level (about 1e-11 m against a 1 mm σ
    /// for a few hundred readings): exact data has been fitted exactly.
    pub rounding_cost: f64,
    /// The joint stage stops when an iteration lowers the whitened cost (a χ²) by less than
    /// this (the estimate then moves by a few hundredths of its 1σ at most), or, its
    /// decreases shrinking geometrically, when those still to come sum to less than this.
    pub joint_chi2: f64,
    /// Algorithm 2 alternates until one round improves the objective by less than this
    /// share: block-wise alternation converges only linearly, the later stages do the rest.
    pub pose_stall: f64,
}

impl Default for Tolerances {
    fn default() -> Self {
        Tolerances {
            cost: 1e-10,
            step: 1e-11,
            rounding_cost: 1e-16,
            joint_chi2: 1e-3,
            pose_stall: 1e-2,
        }
    }
}

/// Levenberg–Marquardt damping of the joint stage.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Damping {
    /// λ₀, relative to the reduced system's diagonal.
    pub initial: f64,
    /// Damped solves tried per iteration before the stage gives up improving.
    pub tries: usize,
}

impl Default for Damping {
    fn default() -> Self {
        Damping {
            initial: 1e-9,
            tries: 40,
        }
    }
}

/// Gross errors among the external poses (a tracker that lost its target for a moment).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OutlierOptions {
    /// Set such poses aside and run the last stage again (only with a robust loss).
    pub set_aside: bool,
    /// An external pose this many σ (Mahalanobis, both uncertainties) from where its own
    /// readings put the platform is a gross error, not noise: a χ² with six degrees of
    /// freedom exceeds 7² about once in 10⁸ draws.
    pub gross: f64,
    /// At most this many (or a fifth of the external poses, if more) are set aside; more is
    /// a systematic disagreement between tracker and model.
    pub max: usize,
    /// … and none when the median distance is this far (σ; the median of a χ with six
    /// degrees of freedom is 2.35).
    pub systematic_median: f64,
}

impl Default for OutlierOptions {
    fn default() -> Self {
        OutlierOptions {
            set_aside: true,
            gross: 7.0,
            max: 2,
            systematic_median: 4.0,
        }
    }
}

/// How to solve: the one set of defaults every caller (CLI, wizard, replay, scripts) uses,
/// changed field by field with the builder methods.
#[derive(Debug, Clone, PartialEq)]
pub struct Options {
    pub stages: Vec<Stage>,
    /// Iterations per stage.
    pub max_iterations: usize,
    pub tolerances: Tolerances,
    pub damping: Damping,
    pub outliers: OutlierOptions,
    /// Which noise weights the data and gives the ±1σ: the profile's and the pose sensor's
    /// σ as given, or estimated in the joint stage (variance component estimation).
    pub noise: Noise,
}

impl Default for Options {
    fn default() -> Self {
        Options {
            stages: Stage::ALL.to_vec(),
            max_iterations: 50,
            tolerances: Tolerances::default(),
            damping: Damping::default(),
            outliers: OutlierOptions::default(),
            noise: Noise::Estimated,
        }
    }
}

impl Options {
    pub fn stages(mut self, stages: Vec<Stage>) -> Self {
        self.stages = stages;
        self
    }

    pub fn max_iterations(mut self, n: usize) -> Self {
        self.max_iterations = n;
        self
    }

    pub fn tolerances(mut self, t: Tolerances) -> Self {
        self.tolerances = t;
        self
    }

    pub fn damping(mut self, d: Damping) -> Self {
        self.damping = d;
        self
    }

    pub fn outliers(mut self, o: OutlierOptions) -> Self {
        self.outliers = o;
        self
    }

    pub fn noise(mut self, noise: Noise) -> Self {
        self.noise = noise;
        self
    }

    /// Options that cannot give a meaningful result are refused, not run: no stage, no
    /// iteration (that would return the nominal as a calibration), a tolerance that is not
    /// a non-negative number.
    pub fn validate(&self) -> Result<(), CalibError> {
        let bad = |what: &str| Err(CalibError::Options(what.to_owned()));
        if self.stages.is_empty() {
            return bad("no stages given");
        }
        if self.max_iterations == 0 {
            return bad("the iteration limit must be at least 1");
        }
        let t = &self.tolerances;
        let d = &self.damping;
        let o = &self.outliers;
        let tolerances = [t.cost, t.step, t.rounding_cost, t.joint_chi2, t.pose_stall];
        if tolerances.iter().any(|v| !v.is_finite() || *v < 0.0) {
            return bad("tolerances must be non-negative numbers");
        }
        if !(d.initial.is_finite() && d.initial > 0.0) || d.tries == 0 {
            return bad("the damping must start positive and be tried at least once");
        }
        if !(o.gross.is_finite() && o.gross > 0.0 && o.systematic_median.is_finite()) {
            return bad("outlier thresholds must be positive numbers");
        }
        Ok(())
    }
}

/// What a solve returns.
#[derive(Debug, Clone)]
pub struct Solution {
    pub estimate: Estimate,
    /// Final 1σ of every free parameter, in layout order.
    pub sigma: Vec<Option<f64>>,
    pub summary: Summary,
    /// The samples used, in estimate order (the poses in `estimate` belong to these).
    pub used: Vec<String>,
}

/// Runs calibrations with one set of [`Options`].
#[derive(Debug, Clone)]
pub struct Solver {
    options: Options,
}

impl Solver {
    /// A solver with validated options.
    pub fn new(options: Options) -> Result<Solver, CalibError> {
        options.validate()?;
        Ok(Solver { options })
    }

    pub fn options(&self) -> &Options {
        &self.options
    }

    /// Calibrate `problem` in the options' stages, reporting every iteration to `observe`.
    pub fn solve(
        &self,
        problem: &Problem,
        observe: &mut dyn FnMut(Event),
    ) -> Result<Solution, CalibError> {
        drive(problem.clone(), &self.options, observe)
    }

    /// [`Solver::solve`] taking the problem over: a caller done with it is spared copying
    /// it (every sample's readings and id: a millisecond at 1000 poses, with the freeing).
    pub fn solve_owned(
        &self,
        problem: Problem,
        observe: &mut dyn FnMut(Event),
    ) -> Result<Solution, CalibError> {
        drive(problem, &self.options, observe)
    }
}

/// [`Solver::solve`] in one call.
pub fn solve(
    problem: &Problem,
    options: &Options,
    observe: &mut dyn FnMut(Event),
) -> Result<Solution, CalibError> {
    Solver::new(options.clone())?.solve(problem, observe)
}

fn drive(
    mut problem: Problem,
    options: &Options,
    observe: &mut dyn FnMut(Event),
) -> Result<Solution, CalibError> {
    let mut excluded = std::mem::take(&mut problem.excluded);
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
    if keep.len() < problem.samples.len() {
        let mut kept = vec![false; problem.samples.len()];
        for &j in &keep {
            kept[j] = true;
        }
        let mut j = 0;
        problem.samples.retain(|_| {
            j += 1;
            kept[j - 1]
        });
    }
    if problem.samples.is_empty() {
        return Err(CalibError::NoSamples);
    }
    sanity::implausible_readings(&problem, &poses)?;
    let mut gauge = gauge(&problem)?;
    check_counts(&problem)?;
    let mut est = Estimate {
        robot: problem.nominal.clone(),
        poses,
    };
    let start = est.clone();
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

    // The noise levels as given, before the joint stage estimates them.
    let mut noise = Components::new(Assumed::of(&problem));
    // Gross external poses are judged after the last stage at the noise as given (the
    // tracker's σ as stated): an estimated tracker σ would absorb a systematic disagreement
    // that should be reported, and the estimate it weights would hide gross poses. So a
    // joint stage that is judged afterwards estimates its noise after the judgement.
    let judged = options.outliers.set_aside
        && problem.loss != super::Loss::None
        && matches!(options.stages.last(), Some(Stage::Pose | Stage::Joint));
    let defer_noise = judged && options.noise == Noise::Estimated;
    let mut reports = Vec::new();
    for (k, &stage) in options.stages.iter().enumerate() {
        let last = k + 1 == options.stages.len();
        let report = if stage == Stage::Joint {
            let reweight = !(last && defer_noise);
            let (n, o) = (&mut noise, &mut *observe);
            run_joint(&mut problem, &mut est, options, &mut cache, n, o, reweight)?
        } else {
            run_stage(&problem, &mut est, stage, options, &mut cache, observe)?
        };
        reports.push(report);
    }
    // Gross errors among the external poses: the robust loss bounds their pull but does not
    // remove it, and with a few dozen poses one of them still moves anchors by millimetres.
    // Set such poses aside, keep their readings, and run the last stage again.
    let mut outliers = Vec::new();
    if judged && let Some(&last) = options.stages.last() {
        // A joint stage whose noise estimation waits for the judgement is not finished yet.
        let deferred = defer_noise && last == Stage::Joint;
        match outliers::judge(&problem, &est, &options.outliers) {
            Verdict::None => {}
            Verdict::Kept(note) => {
                if let Some(r) = reports.last_mut() {
                    r.notes.push(note);
                }
            }
            Verdict::SetAside { trial, found } => {
                if deferred && let Some(r) = reports.last() {
                    observe(Event::StageFinished(r));
                }
                outliers = found;
                gauge = super::gauge::gauge(&trial)?;
                problem = *trial;
                cache = None;
                let mut report = if last == Stage::Joint {
                    let (n, o) = (&mut noise, &mut *observe);
                    run_joint(&mut problem, &mut est, options, &mut cache, n, o, true)?
                } else {
                    run_stage(&problem, &mut est, last, options, &mut cache, observe)?
                };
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
        }
        // Nothing set aside: the joint stage goes on at the estimated noise, then finishes.
        if deferred
            && outliers.is_empty()
            && let Some(report) = reports.last_mut()
        {
            let n = &mut noise;
            reweight_by_noise(
                &mut problem,
                &mut est,
                options,
                &mut cache,
                n,
                observe,
                report,
            )?;
            observe(Event::StageFinished(report));
        }
    }
    // The fit is against the noise as given (the plausibility check and the fit line mean
    // that); the noise report says what was estimated and used.
    let joint_last = options.stages.last() == Some(&Stage::Joint);
    let fit = if joint_last {
        fit_statistic(&noise.assumed_problem(&problem), &est, &cache).map(|mut f| {
            f.noise = options.noise;
            f
        })
    } else {
        None
    };
    let noise = joint_last.then(|| noise.report(options.noise, &problem));
    let (identifiability, sigma) = {
        let info = information(&problem, &est, &mut cache).map_err(|e| kin_error(&problem, e))?;
        (info.identifiability(&problem), info.sigma())
    };
    sanity::check_solution(&problem, &start, &est, &sigma, fit.as_ref())?;
    Ok(Solution {
        summary: Summary {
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
            noise,
        },
        used: problem.samples.iter().map(|s| s.id.clone()).collect(),
        estimate: est,
        sigma,
    })
}
