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
mod dense;
pub mod error;
mod gauge;
pub mod identify;
pub mod normal;
mod outliers;
pub mod output;
mod parallel;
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
pub mod variance;

pub use covariance::{covariance_sigma, cramer_rao};
pub use error::CalibError;
pub use params::{Class, Layout};
pub use problem::{Estimate, Loss, PoseSigma, Problem, ProblemBuilder};
pub use report::{Event, Gauge, IterationReport, StageReport, Summary, Termination};
pub use solver::{Options, Solution, Solver, solve};
pub use stage::Stage;
pub use variance::{Noise, NoiseReport};
