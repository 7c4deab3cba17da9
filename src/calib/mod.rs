//! Calibration: identify a robot's geometry from held poses.
//!
//! A [`Problem`] is set up by [`Problem::builder`] from a nominal profile, the samples, the
//! free parameters ([`params::Layout`]) and the noise levels — the one place where samples
//! are screened and corrected and the defaults live. A [`Solver`] with [`Options`] runs the
//! stages ([`Stage`]) and returns a [`Solution`]: the estimate, its 1σ and a [`Summary`].
//! The math knows nothing of terminals: summaries are plain data, and live progress goes to
//! an observer callback.

pub mod bounded;
mod counts;
pub mod covariance;
pub mod error;
mod gauge;
pub mod identify;
pub mod normal;
mod outliers;
pub mod output;
pub mod params;
pub mod plan;
mod pose_fit;
pub mod problem;
pub mod report;
pub mod samples;
mod sanity;
pub mod solver;
pub mod stage;
mod stages;
pub mod stretch;
pub mod synth;

pub use covariance::{covariance_sigma, cramer_rao};
pub use error::CalibError;
pub use params::{Class, Layout};
pub use problem::{Estimate, Loss, PoseSigma, Problem, ProblemBuilder};
pub use report::{Event, Gauge, IterationReport, StageReport, Summary, Termination};
pub use samples::{Excluded, ExternalPose, Sample, SampleSet};
pub use solver::{Options, Solution, Solver, solve};
pub use stage::Stage;

// TEMP(house): the old entry points, kept while the wizard and CLI branches merge.
pub type Calibration = Solution;
pub type CalibrationReport = Summary;

/// TEMP(house): the old entry point.
pub fn calibrate(
    mut problem: Problem,
    mut excluded: Vec<Excluded>,
    options: &Options,
    observe: &mut dyn FnMut(Event),
) -> Result<Solution, CalibError> {
    excluded.append(&mut problem.excluded);
    problem.excluded = excluded;
    solve(&problem, options, observe)
}

impl Problem {
    /// TEMP(house): the old constructor, without screening or stretch correction.
    pub fn new(
        profile: &crate::profile::Profile,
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
            excluded: Vec::new(),
            length_sigma,
            pose_sigma: PoseSigma {
                position: pose_sigma.0,
                orientation: pose_sigma.1,
            },
            loss,
        }
    }
}

impl Summary {
    /// TEMP(house): the old name of [`Summary::full_report`].
    pub fn table(&self) -> String {
        self.full_report()
    }
}
