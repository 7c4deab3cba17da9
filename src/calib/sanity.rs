//! Refusals instead of garbage: readings that no geometry near the nominal can explain, an
//! estimate that leaves the robot's scale (or is not a number), and a fit many times worse
//! than the noise end the calibration with the samples and wires to blame, so that nothing
//! false is ever written. A single outlier stays the robust loss's to handle: these limits
//! are orders of magnitude beyond what one bad reading does to a robust fit.

use std::fmt::Write as _;

use super::error::CalibError;
use super::parallel;
use super::problem::{self, Estimate, Problem};
use super::report::Fit;
use crate::model::Pose;
use crate::model::kinematics::wire_cable_length;

/// A reading further than this share of its cable's modelled length from the nominal robot
/// (and further than [`SPAN_SHARE`] of the robot's size) is not a survey error but garbage.
const LENGTH_SHARE: f64 = 0.5;
/// … the floor of that distance as a share of the anchors' extent, so that a re-homed
/// encoder or a moved pillar (decimetres to metres) stays a calibration's to find.
const SPAN_SHARE: f64 = 0.25;
/// A fit whose residuals are this many times the assumed noise does not describe the data.
pub const POOR_FIT: f64 = 30.0;
/// How many culprits a refusal names.
const NAMED: usize = 5;

/// The anchors' extent (diagonal of their bounding box), m; at least 1 m.
fn span(problem: &Problem) -> f64 {
    let (lo, hi) = problem.nominal.anchor_bounds();
    (hi - lo).norm().max(1.0)
}

fn join_limited(items: &[String]) -> String {
    let mut out = items
        .iter()
        .take(NAMED)
        .cloned()
        .collect::<Vec<_>>()
        .join("; ");
    if items.len() > NAMED {
        let _ = write!(out, "; and {} more", items.len() - NAMED);
    }
    out
}

/// Readings, at their starting poses on the nominal robot, that no nearby geometry explains:
/// non-positive cable lengths, or lengths off by more than half the cable and a quarter of
/// the robot.
pub(crate) fn implausible_readings(problem: &Problem, poses: &[Pose]) -> Result<(), CalibError> {
    let floor = SPAN_SHARE * span(problem);
    let n = problem.wires();
    // The samples on all cores, their findings in sample order.
    let found = parallel::map(problem.samples.len(), n * problem::READING_WORK, |j| {
        let (s, pose) = (&problem.samples[j], &poses[j]);
        let mut bad = Vec::new();
        for (w, &m) in problem.nominal.wires.iter().zip(&s.readings) {
            let length = m - w.offset;
            let Ok(model) = wire_cable_length(w, pose) else {
                continue;
            };
            if length <= 0.0 || (length - model).abs() > (LENGTH_SHARE * model).max(floor) {
                bad.push(format!(
                    "sample {} {} reads {m:.4} m where the nominal robot needs about {:.4} m",
                    s.id,
                    w.name,
                    model + w.offset
                ));
            }
        }
        bad
    });
    let bad: Vec<String> = found.into_iter().flatten().collect();
    if bad.is_empty() {
        Ok(())
    } else {
        Err(CalibError::Implausible(join_limited(&bad)))
    }
}

/// The largest whitened reading residuals at `est`, as `sample wire (zσ)`.
fn worst_readings(problem: &Problem, est: &Estimate) -> Vec<String> {
    let Ok(res) = problem::residuals(problem, est) else {
        return Vec::new();
    };
    let mut all: Vec<(f64, usize, usize)> = Vec::new();
    for (j, r) in res.iter().enumerate() {
        for (i, v) in r.iter().enumerate() {
            let z = (v / problem.length_sigma[i]).abs();
            all.push((if z.is_finite() { z } else { f64::INFINITY }, j, i));
        }
    }
    all.sort_by(|a, b| b.0.total_cmp(&a.0));
    all.iter()
        .take(NAMED)
        .map(|&(z, j, i)| {
            format!(
                "sample {} {} ({z:.0}σ)",
                problem.samples[j].id, problem.nominal.wires[i].name
            )
        })
        .collect()
}

/// The estimate must be numbers, stay within the robot's scale, and fit the data to within
/// [`POOR_FIT`] times the assumed noise.
pub(crate) fn check_solution(
    problem: &Problem,
    start: &Estimate,
    est: &Estimate,
    sigma: &[Option<f64>],
    fit: Option<&Fit>,
) -> Result<(), CalibError> {
    let dev = problem.deviation(&est.robot);
    let finite = dev.iter().all(|d| d.is_finite())
        && est
            .poses
            .iter()
            .all(|p| p.to_array().iter().all(|v| v.is_finite()))
        && sigma.iter().flatten().all(|s| s.is_finite());
    if !finite {
        return Err(CalibError::Diverged(format!(
            "the estimate is not a number; the readings that fit the nominal worst: {}",
            worst_readings(problem, start).join(", ")
        )));
    }
    let span = span(problem);
    let mut far = Vec::new();
    for (k, &(_, local)) in problem.layout.entries().iter().enumerate() {
        // Lengths only (tilts are angles): anchors, attachments, radius, offset.
        if !(local == 6 || local == 7) && dev[k].abs() > span {
            far.push(format!(
                "{} moved by {:.3e} m",
                problem.layout.name(&est.robot, k),
                dev[k]
            ));
        }
    }
    if !far.is_empty() {
        return Err(CalibError::Diverged(format!(
            "{} (the anchors span {span:.2} m); the readings that fit the nominal worst: {}",
            join_limited(&far),
            worst_readings(problem, start).join(", ")
        )));
    }
    if let Some(f) = fit
        && f.ratio() > POOR_FIT
    {
        return Err(CalibError::PoorFit {
            ratio: f.ratio(),
            worst: worst_readings(problem, est).join(", "),
        });
    }
    Ok(())
}
