//! The information matrix at an estimate (kept between the identifiability check, the joint
//! iterations and the end-of-stage 1σ), the parameters' 1σ from it, the Cramér–Rao bound,
//! and the goodness of fit.

use nalgebra::DMatrix;

use super::counts::equation_count;
use super::dense;
use super::identify::{self, Identifiability};
use super::normal::{pseudo_inverse, reduce_reusing};
use super::problem::{self, Estimate, Problem};
use super::report::Fit;

/// χ² of the whitened residuals at `est` (readings, external poses, parameter priors) and
/// its degrees of freedom; `None` when nothing is left over.
/// `cache`, when it holds the information at `est`, gives the residuals without evaluating
/// the readings again (residuals in metres do not depend on the σ that weigh them).
pub(crate) fn fit_statistic(
    problem: &Problem,
    est: &Estimate,
    cache: &Option<Information>,
) -> Option<Fit> {
    let res = match cache {
        Some(info) if info.at == *est => info.lin.residuals(problem.wires()),
        _ => problem::residuals(problem, est).ok()?,
    };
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
    chi2.is_finite().then_some(Fit {
        chi2,
        dof,
        noise: super::variance::Noise::Assumed,
    })
}

/// The linearisation and reduced system at one estimate, kept so that the identifiability
/// check, the joint iterations and the end-of-stage covariance do not rebuild it. The
/// reduced system is factored once: the 1σ and the noise estimation's covariance of the
/// parameters both come from that factor.
pub struct Information {
    at: Estimate,
    /// Standing for `at` after a step ([`Information::stands_for`]): good for the 1σ and
    /// the noise estimate, but its gradient and derivatives are those before the step.
    stood_for: bool,
    pub(crate) lin: problem::Linearisation,
    pub(crate) red: super::normal::Reduced,
    sigma: Option<Vec<Option<f64>>>,
    /// `L⁻¹` of the Cholesky factor `S = L Lᵀ` (`None` inside: `S` is not positive definite).
    inverse_factor: Option<Option<DMatrix<f64>>>,
    covariance: Option<DMatrix<f64>>,
    identifiability: Option<Identifiability>,
}

impl Information {
    /// Let this information stand for `est`, an estimate a step away from where
    /// it was taken (the joint stage's converged last step), whose reading residuals `res`
    /// (m) are known. The residuals become those at `est`, so the noise estimate sees the
    /// estimate's own; the derivatives, robust weights and the reduced system stay those of
    /// the linearisation point, which differ from those at `est` in the step's order, far
    /// below their own uncertainty: a 1σ by 6e-9 relative with plain least squares on 32
    /// wires × 1000 poses, 1e-6 on 8 × 60; with the Huber loss, whose weights move with the
    /// residuals and whose last step may be a few tenths of a 1σ (the joint stage's settling
    /// rule), 1.1e-5 on 32 × 1000 and 2.1e-4 on 8 × 60
    /// (`calibration::the_reported_sigma_are_those_at_the_reported_estimate`).
    pub(crate) fn stands_for(&mut self, problem: &Problem, est: &Estimate, res: &[Vec<f64>]) {
        let n = problem.wires();
        for (rows, r) in self.lin.rows.chunks_mut(n.max(1)).zip(res) {
            for ((row, &v), s) in rows.iter_mut().zip(r).zip(&problem.length_sigma) {
                row.residual = v;
                row.z = v / s;
            }
        }
        for (j, (prior, pose)) in self.lin.pose_priors.iter_mut().zip(&est.poses).enumerate() {
            if let (Some(prior), Some(now)) = (prior, problem::pose_prior(problem, j, pose)) {
                prior.z = now.z;
            }
        }
        let dev = problem.deviation(&est.robot);
        for (prior, d) in self.lin.param_priors.iter_mut().zip(dev) {
            if let Some((z, inv)) = prior {
                *z = d * *inv;
            }
        }
        self.at = est.clone();
        self.stood_for = true;
        self.identifiability = None;
    }

    /// The identifiability analysis of the reduced system at this estimate (computed once).
    pub(crate) fn identifiability(&mut self, problem: &Problem) -> Identifiability {
        if self.identifiability.is_none() {
            let identified =
                identify::analyse_with(problem, &self.at, &self.red.s, self.definite_inverse());
            self.identifiability = Some(identified);
        }
        self.identifiability.clone().expect("filled above")
    }

    /// `S⁻¹` if it has been computed and `S` is positive definite (not a pseudo-inverse).
    fn definite_inverse(&self) -> Option<&DMatrix<f64>> {
        match &self.inverse_factor {
            Some(Some(l_inv)) if l_inv.iter().all(|v| v.is_finite()) => self.covariance.as_ref(),
            _ => None,
        }
    }

    /// [`Information::identifiability`] computed on another core while `beside` runs on this
    /// one: the two read the same information and neither changes it. The end of the joint
    /// stage runs the noise estimate's leverages beside it, work of about the same size.
    pub(crate) fn identifiability_beside<T: Send>(
        &mut self,
        problem: &Problem,
        beside: impl FnOnce(&Information) -> T + Send,
    ) -> T {
        if self.identifiability.is_some() {
            return beside(self);
        }
        let this = &*self;
        let (identified, out) = std::thread::scope(|scope| {
            let analysis = scope.spawn(|| {
                identify::analyse_with(problem, &this.at, &this.red.s, this.definite_inverse())
            });
            let out = beside(this);
            (
                analysis
                    .join()
                    .expect("the identifiability analysis panicked"),
                out,
            )
        });
        self.identifiability = Some(identified);
        out
    }

    /// 1σ of the free parameters at this estimate (computed once).
    pub(crate) fn sigma(&mut self) -> Vec<Option<f64>> {
        if self.sigma.is_none() {
            let sigma = match self.inverse_factor() {
                Some(l_inv) => sigma_from_inverse_factor(l_inv),
                None => sigma_singular(&self.red.s),
            };
            self.sigma = Some(sigma);
        }
        self.sigma.clone().expect("filled above")
    }

    fn inverse_factor(&mut self) -> Option<&DMatrix<f64>> {
        self.inverse_factor
            .get_or_insert_with(|| inverse_factor(&self.red.s))
            .as_ref()
    }

    /// The covariance once [`Information::covariance`] has computed it.
    pub(crate) fn computed_covariance(&self) -> Option<&DMatrix<f64>> {
        self.covariance.as_ref()
    }

    /// The parameters' covariance `S⁻¹` (the pseudo-inverse where `S` is singular: a
    /// direction the data do not fix carries no leverage), computed once.
    pub(crate) fn covariance(&mut self) -> &DMatrix<f64> {
        if self.covariance.is_none() {
            let c = match self.inverse_factor() {
                // S⁻¹ = L⁻ᵀ L⁻¹.
                Some(l_inv) if l_inv.iter().all(|v| v.is_finite()) => {
                    dense::inverse_from_inverse_factor(l_inv)
                }
                _ => pseudo_inverse(&self.red.s),
            };
            self.covariance = Some(c);
        }
        self.covariance.as_ref().expect("filled above")
    }
}

pub(crate) fn information<'a>(
    problem: &Problem,
    est: &Estimate,
    cache: &'a mut Option<Information>,
) -> Result<&'a mut Information, problem::AtSample> {
    information_for(problem, est, cache, false)
}

/// [`information`], or [`linearised_at`] when `to_step`.
fn information_for<'a>(
    problem: &Problem,
    est: &Estimate,
    cache: &'a mut Option<Information>,
    to_step: bool,
) -> Result<&'a mut Information, problem::AtSample> {
    let fresh = cache
        .as_ref()
        .is_some_and(|c| c.at == *est && !(to_step && c.stood_for));
    if !fresh {
        // The stale linearisation's rows are reused, not kept beside the new ones: two at
        // once would double the peak memory (about 10 kB a pose with 64 wires).
        let (lin, red) = match cache.take() {
            Some(c) => (Some(c.lin), Some(c.red)),
            None => (None, None),
        };
        let lin = problem::linearise_reusing(problem, est, lin)?;
        *cache = Some(Information::from_linearisation(problem, est, lin, red));
    }
    // Just filled if it was not fresh.
    Ok(cache.as_mut().expect("information cache filled above"))
}

/// The linearisation at `est` for a stage to step from: the cache's if it holds `est`'s
/// own (not one standing for it), else taken afresh (the cache is left as it is).
pub(crate) fn linearisation_at(
    problem: &Problem,
    est: &Estimate,
    cache: &Option<Information>,
) -> Result<problem::Linearisation, problem::AtSample> {
    match cache {
        Some(c) if c.at == *est && !c.stood_for => Ok(c.lin.clone()),
        _ => problem::linearise(problem, est),
    }
}

/// Let `lin`, the linearisation a stage has just taken at its final estimate `est` (the
/// whole problem's, with the pose priors, as [`problem::linearise`] gives it), be the
/// information there: the stage-end 1σ would take the same linearisation again, to the
/// bit. Only for a linearisation of `est` itself, not one that stands for it.
pub(crate) fn taken_at(
    problem: &Problem,
    est: &Estimate,
    lin: problem::Linearisation,
    cache: &mut Option<Information>,
) {
    let red = cache.take().map(|c| c.red);
    *cache = Some(Information::from_linearisation(problem, est, lin, red));
}

impl Information {
    /// The information at `est` from its linearisation `lin`, reduced into the buffers of
    /// `spare`.
    fn from_linearisation(
        problem: &Problem,
        est: &Estimate,
        lin: problem::Linearisation,
        spare: Option<super::normal::Reduced>,
    ) -> Information {
        let red = reduce_reusing(problem, &lin, 0.0, true, spare);
        Information {
            at: est.clone(),
            stood_for: false,
            lin,
            red,
            sigma: None,
            inverse_factor: None,
            covariance: None,
            identifiability: None,
        }
    }
}

/// [`information`] for a stage that steps from it: a linearisation that stands for `est`
/// after a step (the joint stage's last) is taken again, its gradient being the one before
/// that step (a stage after the joint stage, or a second joint stage, would repeat it).
pub(crate) fn linearised_at<'a>(
    problem: &Problem,
    est: &Estimate,
    cache: &'a mut Option<Information>,
) -> Result<&'a mut Information, problem::AtSample> {
    information_for(problem, est, cache, true)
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
    match inverse_factor(s) {
        Some(l_inv) => sigma_from_inverse_factor(&l_inv),
        None => sigma_singular(s),
    }
}

/// `L⁻¹` for the Cholesky factor of `s`, if it has one.
fn inverse_factor(s: &DMatrix<f64>) -> Option<DMatrix<f64>> {
    dense::cholesky(s).map(|l| dense::lower_inverse(&l))
}

/// (S⁻¹)_kk is the squared norm of column k of L⁻¹: no need for the whole inverse.
fn sigma_from_inverse_factor(l_inv: &DMatrix<f64>) -> Vec<Option<f64>> {
    (0..l_inv.ncols())
        .map(|k| Some(l_inv.column(k).norm_squared().sqrt()))
        .collect()
}

/// Singular: report σ only for parameters outside the null space.
fn sigma_singular(s: &DMatrix<f64>) -> Vec<Option<f64>> {
    let p = s.nrows();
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

#[cfg(test)]
mod tests {
    use super::*;

    /// After the joint stage's last step the information may stand for the estimate it
    /// reached (for the 1σ); a stage that steps from it must not take its gradient, which is
    /// the one before that step.
    #[test]
    fn a_linearisation_standing_for_a_step_is_taken_again_to_step_from() {
        let (problem, est) = super::super::normal::tests::lab_problem();
        let mut cache = None;
        information(&problem, &est, &mut cache).unwrap();
        let mut moved = est.clone();
        for w in &mut moved.robot.wires {
            w.anchor.x += 1e-4;
        }
        let res = problem::residuals(&problem, &moved).unwrap();
        cache
            .as_mut()
            .expect("filled")
            .stands_for(&problem, &moved, &res);
        let fresh = information(&problem, &moved, &mut None)
            .unwrap()
            .red
            .b
            .clone();
        let standing = information(&problem, &moved, &mut cache)
            .unwrap()
            .red
            .b
            .clone();
        assert_ne!(
            standing, fresh,
            "the 1σ keep the information that stands for the step"
        );
        let to_step = linearised_at(&problem, &moved, &mut cache).unwrap();
        assert_eq!(
            to_step.red.b, fresh,
            "a stage steps from the estimate's own gradient"
        );
        assert!(!to_step.stood_for);
    }
}
