//! Why a calibration cannot be set up or cannot go on.

use super::problem::{self, Problem};
use crate::model::KinematicsError;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CalibError {
    #[error("no usable samples")]
    NoSamples,
    /// The samples or the free parameters do not fit the profile (a journal of another
    /// robot, an unknown wire name).
    #[error("{0}")]
    Samples(String),
    /// A solver option out of its range.
    #[error("{0}")]
    Options(String),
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
    /// Readings that no geometry near the nominal can explain.
    #[error("readings that no geometry near the nominal can explain: {0}")]
    Implausible(String),
    /// The estimate left the robot's scale or is not a number.
    #[error("the calibration diverged: {0}")]
    Diverged(String),
    /// The residuals are many times the assumed noise.
    #[error(
        "the residuals are {ratio:.0}× the assumed noise: the data do not describe this robot (wrong profile, wrong wire order, or readings off); largest: {worst}"
    )]
    PoorFit { ratio: f64, worst: String },
    #[error("sample {sample}: {error}")]
    Kinematics {
        sample: String,
        error: KinematicsError,
    },
}

/// A kinematics error at a sample, named by the sample.
pub(crate) fn kin_error(problem: &Problem, (j, error): problem::AtSample) -> CalibError {
    CalibError::Kinematics {
        sample: problem.samples[j].id.clone(),
        error,
    }
}
