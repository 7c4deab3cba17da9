//! Equations against unknowns: the count behind the pose-count check and the fit's degrees
//! of freedom.

use super::error::CalibError;
use super::problem::Problem;

/// What a problem's equations and unknowns are made of.
pub(crate) struct Counts {
    pub(crate) wires: usize,
    pub(crate) poses: usize,
    pub(crate) external: usize,
    pub(crate) priors: usize,
    pub(crate) params: usize,
    /// Readings, six per external pose, and the priors.
    pub(crate) equations: usize,
    /// The parameters and six per pose.
    pub(crate) unknowns: usize,
}

pub(crate) fn equation_count(problem: &Problem) -> Counts {
    let wires = problem.wires();
    let poses = problem.samples.len();
    let external = problem
        .samples
        .iter()
        .filter(|s| s.external.is_some())
        .count();
    let priors = problem.priors.iter().filter(|p| p.is_some()).count();
    let params = problem.layout.count;
    Counts {
        wires,
        poses,
        external,
        priors,
        params,
        equations: wires * poses + 6 * external + priors,
        unknowns: params + 6 * poses,
    }
}

pub(crate) fn check_counts(problem: &Problem) -> Result<(), CalibError> {
    let Counts {
        wires: n,
        poses,
        external,
        priors,
        params,
        equations,
        unknowns,
    } = equation_count(problem);
    if equations < unknowns {
        let per_pose = if external > 0 { n } else { n.saturating_sub(6) };
        let hint = if per_pose == 0 {
            "with no external pose measurements each pose needs more than 6 wires".into()
        } else {
            let needed = (params.saturating_sub(priors)).div_ceil(per_pose.max(1));
            format!("capture at least {needed} poses, or free fewer parameters")
        };
        return Err(CalibError::TooFewPoses {
            poses,
            equations,
            unknowns,
            params,
            hint,
        });
    }
    Ok(())
}
