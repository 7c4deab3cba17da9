//! Calibration: identify a robot's geometry from held poses.
//!
//! A [`Problem`] is built from a nominal profile, the free parameters ([`params::Layout`]),
//! the samples and the noise levels; [`calibrate`] runs the stages ([`Stage`]) and returns
//! the estimate with a [`report::CalibrationReport`]. The math knows nothing of terminals:
//! reports are plain data, and live progress goes to an observer callback.

pub mod bounded;
pub mod identify;
pub mod normal;
pub mod output;
pub mod params;
pub mod plan;
pub mod problem;
pub mod report;
pub mod samples;
pub mod stage;
pub mod stretch;
pub mod synth;

pub use params::{Class, Layout};
pub use problem::{Estimate, Loss, Problem};
pub use report::{CalibrationReport, Event, Gauge, IterationReport, StageReport};
pub use samples::{Excluded, ExternalPose, Sample, SampleSet};
pub use stage::{CalibError, Calibration, Options, Stage, calibrate, covariance_sigma, cramer_rao};
