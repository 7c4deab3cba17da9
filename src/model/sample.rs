//! Calibration samples as plain data: one held pose each, with the winches' readings,
//! optional tensions and an optional external pose measurement. Reading and writing them
//! (CSV, the session journal) is done elsewhere: `calib::samples`, `session::journal`.

use super::Pose;

/// An external measurement of a held pose (tracker, camera, total station).
#[derive(Debug, Clone, PartialEq)]
pub struct ExternalPose {
    pub pose: Pose,
    /// 1σ of the position, m, when the row gives it.
    pub sigma_position: Option<f64>,
    /// 1σ of the orientation, rad, when the row gives it.
    pub sigma_orientation: Option<f64>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    pub id: String,
    /// Encoder readings `m = s + offset`, m, in profile wire order.
    pub readings: Vec<f64>,
    /// Cable tensions, N, when measured.
    pub tensions: Option<Vec<f64>>,
    pub external: Option<ExternalPose>,
}

/// A sample left out of calibration, and why.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Excluded {
    pub id: String,
    pub reason: String,
}

/// The samples a calibration uses, and those it leaves out.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SampleSet {
    pub samples: Vec<Sample>,
    pub excluded: Vec<Excluded>,
}
