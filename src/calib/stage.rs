//! The calibration stages by name (DESIGN.md §4): the paper's Algorithms 1–3 and the joint
//! estimator. Their implementations are in [`super::stages`].

use serde::Serialize;

/// Why a stage list does not parse.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StageListError {
    #[error("unknown stage `{0}` (expected explicit, pose, loop, joint)")]
    Unknown(String),
    #[error("no stages given")]
    Empty,
}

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

    pub fn parse_list(text: &str) -> Result<Vec<Stage>, StageListError> {
        let stages: Vec<Stage> = text
            .split(',')
            .map(str::trim)
            .filter(|t| !t.is_empty())
            .map(|t| {
                Stage::ALL
                    .into_iter()
                    .find(|s| s.name() == t)
                    .ok_or_else(|| StageListError::Unknown(t.to_owned()))
            })
            .collect::<Result<_, _>>()?;
        if stages.is_empty() {
            return Err(StageListError::Empty);
        }
        Ok(stages)
    }
}
