//! The four stages, one file each, and what they share: the per-iteration tail (report the
//! iteration, test convergence, stop), the cost of the readings and the parameter table.

mod explicit;
mod joint;
mod loops;
mod pose;

use super::covariance::{Information, information};
use super::error::{CalibError, kin_error};
use super::problem::{self, Estimate, Problem};
use super::report::{Event, IterationReport, ParameterEstimate, StageReport, Termination};
use super::solver::Options;
use super::stage::Stage;
use super::variance::{Components, MAX_ROUNDS, Noise, Tallies};

/// Run one stage from `est` and report it.
pub(crate) fn run_stage(
    problem: &Problem,
    est: &mut Estimate,
    stage: Stage,
    options: &Options,
    cache: &mut Option<Information>,
    observe: &mut dyn FnMut(Event),
) -> Result<StageReport, CalibError> {
    observe(Event::StageStarted(stage));
    let report = solve_stage(problem, est, stage, options, cache, observe, 0)?;
    observe(Event::StageFinished(&report));
    Ok(report)
}

/// The joint stage with its noise: solve, then (when `reweight`) estimate the variance
/// components at the solution and, with the noise estimated, reweight and solve again until
/// the σ settle ([`reweight_by_noise`]). One report and one pair of start/finish events;
/// without `reweight` the caller finishes the stage (it estimates the noise later).
pub(crate) fn run_joint(
    problem: &mut Problem,
    est: &mut Estimate,
    options: &Options,
    cache: &mut Option<Information>,
    noise: &mut Components,
    observe: &mut dyn FnMut(Event),
    reweight: bool,
) -> Result<StageReport, CalibError> {
    observe(Event::StageStarted(Stage::Joint));
    let mut report = solve_stage(problem, est, Stage::Joint, options, cache, observe, 0)?;
    if reweight {
        reweight_by_noise(problem, est, options, cache, noise, observe, &mut report)?;
        observe(Event::StageFinished(&report));
    }
    Ok(report)
}

/// Estimate the variance components at the joint solution `est`; with the noise estimated,
/// rescale each group's σ by its estimate and solve the joint stage again from there, until
/// every σ settles. The iterations are added to `report`, numbered on; its parameters and
/// 1σ are those at the final noise.
pub(crate) fn reweight_by_noise(
    problem: &mut Problem,
    est: &mut Estimate,
    options: &Options,
    cache: &mut Option<Information>,
    noise: &mut Components,
    observe: &mut dyn FnMut(Event),
    report: &mut StageReport,
) -> Result<(), CalibError> {
    let apply = options.noise == Noise::Estimated;
    let first_round = noise.rounds;
    loop {
        let info = information(problem, est, cache).map_err(|e| kin_error(problem, e))?;
        info.covariance();
        let settled = if apply {
            let cov = info.computed_covariance().expect("computed above");
            noise.update(problem, &info.lin, &info.red, cov, apply)
        } else {
            // The noise as given: this information is the final one, and the report's
            // identifiability analysis of it runs beside the noise estimate's leverages.
            let p = &*problem;
            let tallies = info.identifiability_beside(p, |info| {
                let cov = info.computed_covariance().expect("computed above");
                Tallies::at(p, &info.lin, &info.red, cov)
            });
            noise.update_from(problem, tallies, apply)
        };
        if !apply {
            return Ok(());
        }
        // The σ changed (if only a little): the cached information is stale.
        *cache = None;
        if settled || noise.rounds - first_round >= MAX_ROUNDS {
            break;
        }
        let offset = report.iterations.len();
        let again = solve_stage(problem, est, Stage::Joint, options, cache, observe, offset)?;
        report.iterations.extend(again.iterations);
        report.termination = again.termination;
        report.notes.extend(again.notes);
    }
    let sigma = information(problem, est, cache)
        .map_err(|e| kin_error(problem, e))?
        .sigma();
    report.parameters = parameter_table(problem, est, &sigma);
    let rounds = noise.rounds - first_round;
    report.notes.push(if noise.converged {
        format!("noise estimated ({rounds} reweighting rounds)")
    } else {
        format!("noise estimate not settled after {rounds} reweighting rounds")
    });
    Ok(())
}

/// Run one stage without its start/finish events; iterations are numbered from `offset + 1`.
fn solve_stage(
    problem: &Problem,
    est: &mut Estimate,
    stage: Stage,
    options: &Options,
    cache: &mut Option<Information>,
    observe: &mut dyn FnMut(Event),
    offset: usize,
) -> Result<StageReport, CalibError> {
    let mut run = StageRun {
        problem,
        options,
        offset,
        report: StageReport {
            stage,
            iterations: Vec::new(),
            termination: Termination::MaxIterations,
            parameters: Vec::new(),
            samples_used: problem.samples.len(),
            notes: Vec::new(),
        },
        observe,
    };
    match stage {
        Stage::Explicit => explicit::run(&mut run, est, cache)?,
        Stage::Pose => pose::run(&mut run, est, cache)?,
        Stage::Loop => loops::run(&mut run, est)?,
        Stage::Joint => joint::run(&mut run, est, cache)?,
    }
    let mut report = run.report;
    let sigma = information(problem, est, cache)
        .map_err(|e| kin_error(problem, e))?
        .sigma();
    report.parameters = parameter_table(problem, est, &sigma);
    Ok(report)
}

/// One stage as it runs: the problem, the options, the report being filled and the observer.
pub(crate) struct StageRun<'a> {
    pub problem: &'a Problem,
    pub options: &'a Options,
    pub report: StageReport,
    observe: &'a mut dyn FnMut(Event),
    /// Iterations of earlier rounds of the same stage (the joint stage's reweighting).
    offset: usize,
}

impl StageRun<'_> {
    /// The tail every iteration shares: report it (to the observer and the report) and,
    /// when `done`, mark the stage converged. Returns `done`: the caller stops.
    pub fn iterated(
        &mut self,
        iteration: usize,
        cost: f64,
        step_norm: f64,
        res: &[Vec<f64>],
        done: bool,
    ) -> bool {
        let it = report_from_residuals(self.problem, res, self.offset + iteration, cost, step_norm);
        (self.observe)(Event::Iteration(self.report.stage, &it));
        self.report.iterations.push(it);
        if done {
            self.report.termination = Termination::Converged;
        }
        done
    }

    /// The common convergence rule: a tiny step, a tiny relative cost change, or a cost at
    /// rounding level.
    pub fn converged(&self, before: f64, after: f64, step: f64) -> bool {
        let t = &self.options.tolerances;
        step < t.step || (before - after).abs() <= t.cost * before.max(1e-300) || self.exact(after)
    }

    /// A cost at rounding level: exact data fitted exactly, nothing is left to gain.
    pub fn exact(&self, cost: f64) -> bool {
        cost <= self.options.tolerances.rounding_cost
    }

    /// The estimate is converged where it is: the model's best step would not lower the cost
    /// by the tolerance.
    pub fn converged_unmoved(&mut self) {
        self.report.termination = Termination::Converged;
    }

    /// No step lowers the cost any further.
    pub fn no_improvement(&mut self) {
        self.report.termination = Termination::NoImprovement;
    }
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

/// [`params_cost_of`] the estimate `lin` was taken at, from its residuals.
pub(crate) fn linearised_params_cost(
    problem: &Problem,
    est: &Estimate,
    lin: &problem::Linearisation,
    include: &[bool],
) -> (f64, problem::Residuals) {
    params_cost_of(problem, est, include, lin.residuals(problem.wires()))
}

/// Cost of the readings of the selected samples plus parameter priors at `est`, from the
/// reading residuals `res` (m) of all samples, which it hands back.
pub(super) fn params_cost_of(
    problem: &Problem,
    est: &Estimate,
    include: &[bool],
    res: problem::Residuals,
) -> (f64, problem::Residuals) {
    let mut total = 0.0;
    for (j, r) in res.iter().enumerate() {
        if include[j] {
            for (i, v) in r.iter().enumerate() {
                total += problem.loss.cost(v / problem.length_sigma[i]);
            }
        }
    }
    (problem::plus_param_priors(problem, est, total), res)
}

/// [`linearised_params_cost`]'s cost alone, from the rows (no residuals are collected).
pub(crate) fn linearised_cost(
    problem: &Problem,
    est: &Estimate,
    lin: &problem::Linearisation,
    include: &[bool],
) -> f64 {
    let mut total = 0.0;
    for (j, rows) in lin.rows.chunks(problem.wires().max(1)).enumerate() {
        if include[j] {
            for (i, row) in rows.iter().enumerate() {
                total += problem.loss.cost(row.residual / problem.length_sigma[i]);
            }
        }
    }
    problem::plus_param_priors(problem, est, total)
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
                name: super::params::parameter_name(&est.robot, w, l),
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

#[cfg(test)]
mod tests {
    use super::*;

    /// The explicit and pose stages hand their last linearisation to the information cache
    /// instead of taking it again: what they leave there must be the information a fresh
    /// linearisation at their final estimate gives, to the bit.
    #[test]
    fn the_information_a_stage_ends_with_is_that_of_its_estimate() {
        let (problem, start) = crate::calib::normal::tests::lab_problem();
        let options = Options::default();
        for stage in [Stage::Explicit, Stage::Pose] {
            let mut est = start.clone();
            let mut cache = None;
            information(&problem, &est, &mut cache).unwrap();
            run_stage(&problem, &mut est, stage, &options, &mut cache, &mut |_| {}).unwrap();
            assert_ne!(est, start, "{stage:?} moved nothing");
            let ended = cache.as_ref().expect("the stage ends with its information");
            let mut none = None;
            let fresh = information(&problem, &est, &mut none).unwrap();
            // Compared whole (a failure would print 80 × 80 numbers).
            assert!(ended.red.s == fresh.red.s, "{stage:?}: another S");
            assert!(ended.red.b == fresh.red.b, "{stage:?}: another gradient");
        }
    }
}
