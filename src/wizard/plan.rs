//! What the reconfiguration implies: the free parameters, how many poses to hold, which
//! poses, and the accuracy those poses predict (the Cramér–Rao bound at the nominal).
//!
//! [`plan_poses`] is the one place the pose choice is made, so that the planner of the
//! planning issue (`calib::plan`, D/A-optimal on the Cramér–Rao bound) can replace the
//! random box sampling used until it lands.

use nalgebra::Vector3;

use crate::calib::samples::{ExternalPose, Sample};
use crate::calib::synth;
use crate::calib::{Estimate, Layout, Loss, Problem, cramer_rao};
use crate::model::{Pose, Robot, cable_lengths};
use crate::profile::Profile;
use crate::rng::Rng;

/// What the operator says changed in the reconfiguration.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Change {
    WinchesMoved,
    NewPlatform,
    PulleysReplaced,
    EncodersRehomed,
}

impl Change {
    pub const ALL: [Change; 4] = [
        Change::WinchesMoved,
        Change::NewPlatform,
        Change::PulleysReplaced,
        Change::EncodersRehomed,
    ];

    pub fn label(self) -> &'static str {
        match self {
            Change::WinchesMoved => "winches moved",
            Change::NewPlatform => "new platform or workpiece",
            Change::PulleysReplaced => "pulleys replaced",
            Change::EncodersRehomed => "encoders re-homed",
        }
    }

    /// The parameter classes this change makes uncertain.
    pub fn classes(self) -> &'static [&'static str] {
        match self {
            Change::WinchesMoved => &["anchors", "offsets"],
            Change::NewPlatform => &["attachments"],
            Change::PulleysReplaced => &["axes", "radii"],
            Change::EncodersRehomed => &["offsets"],
        }
    }
}

/// The free-parameter spec (`Layout::parse` syntax) for a set of changes: the union of
/// their classes, in a fixed order; `None` when nothing changed.
pub fn free_spec(changes: &[Change]) -> Option<String> {
    let order = ["anchors", "attachments", "axes", "radii", "offsets"];
    let chosen: Vec<&str> = order
        .into_iter()
        .filter(|c| changes.iter().any(|ch| ch.classes().contains(c)))
        .collect();
    (!chosen.is_empty()).then(|| chosen.join(","))
}

/// How many poses to hold: enough that the readings give three equations per free
/// parameter, and never fewer than 12.
pub fn pose_count(free_parameters: usize, wires: usize) -> usize {
    (3 * free_parameters).div_ceil(wires.max(1)).max(12)
}

/// Noise levels the prediction assumes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExpectedNoise {
    /// 1σ of an external pose (m, rad), or `None` when no external pose will be taken.
    pub external: Option<(f64, f64)>,
}

/// The pose plan of a reconfiguration.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    pub free: String,
    pub layout: Layout,
    pub poses: Vec<Pose>,
    /// Predicted 1σ of each free parameter (`None`: not determined by these poses).
    pub predicted: Vec<Option<f64>>,
    /// Names of the free parameters, in layout order.
    pub names: Vec<String>,
}

impl Plan {
    /// The worst predicted 1σ per parameter kind (`anchor`, `offset`, ...), with how many
    /// of that kind the poses leave undetermined.
    pub fn summary(&self) -> Vec<(String, Option<f64>, usize)> {
        let mut out: Vec<(String, Option<f64>, usize)> = Vec::new();
        for (name, s) in self.names.iter().zip(&self.predicted) {
            let kind = name
                .split_once('.')
                .map(|(_, rest)| rest.split('.').next().unwrap_or(rest))
                .unwrap_or(name)
                .to_owned();
            let entry = match out.iter_mut().find(|(k, _, _)| *k == kind) {
                Some(e) => e,
                None => {
                    out.push((kind, None, 0));
                    out.last_mut().expect("just pushed")
                }
            };
            match s {
                Some(v) => entry.1 = Some(entry.1.map_or(*v, |w: f64| w.max(*v))),
                None => entry.2 += 1,
            }
        }
        out
    }
}

/// The region the pose plan samples: the middle of the anchors' box (60 % of each side).
pub fn pose_region(robot: &Robot) -> (Vector3<f64>, Vector3<f64>) {
    let (lo, hi) = robot.anchor_bounds();
    ((lo + hi) / 2.0, (hi - lo) * 0.3)
}

/// Choose `count` poses for `robot`, ordered so that each is near the last (short jogs).
pub fn plan_poses(robot: &Robot, start: &Pose, count: usize, seed: u64) -> Vec<Pose> {
    let (centre, half) = pose_region(robot);
    let mut rng = Rng::new(seed);
    let mut pool = synth::poses_in_box(robot, centre, half, 0.2, count, &mut rng);
    let mut out = Vec::with_capacity(pool.len());
    let mut at = start.position;
    while !pool.is_empty() {
        let (k, _) = pool
            .iter()
            .enumerate()
            .map(|(k, p)| (k, (p.position - at).norm()))
            .fold(
                (0, f64::INFINITY),
                |best, c| if c.1 < best.1 { c } else { best },
            );
        let p = pool.swap_remove(k);
        at = p.position;
        out.push(p);
    }
    out
}

/// Plan a reconfiguration: free parameters from the changes, pose count, poses and the
/// predicted accuracy. `Err` says why no plan can be made.
pub fn plan(
    profile: &Profile,
    changes: &[Change],
    start: &Pose,
    noise: ExpectedNoise,
) -> Result<Plan, String> {
    let free = free_spec(changes).ok_or("say what changed: nothing is free")?;
    let layout = Layout::parse(&free, &profile.robot)?;
    let wires = profile.robot.wire_count();
    let count = pose_count(layout.count, wires);
    let poses = plan_poses(&profile.robot, start, count, 1);
    if poses.len() < count {
        return Err(format!(
            "only {} of {count} poses fit the workspace",
            poses.len()
        ));
    }
    let predicted = predict(profile, &layout, &poses, noise)?;
    let names = (0..layout.count)
        .map(|k| layout.name(&profile.robot, k))
        .collect();
    Ok(Plan {
        free,
        layout,
        poses,
        predicted,
        names,
    })
}

/// The Cramér–Rao 1σ of each free parameter for these poses, at the nominal geometry.
pub fn predict(
    profile: &Profile,
    layout: &Layout,
    poses: &[Pose],
    noise: ExpectedNoise,
) -> Result<Vec<Option<f64>>, String> {
    let robot = &profile.robot;
    let samples: Vec<Sample> = poses
        .iter()
        .enumerate()
        .map(|(j, p)| {
            let readings = cable_lengths(robot, p)
                .map_err(|e| e.to_string())?
                .into_iter()
                .zip(&robot.wires)
                .map(|(s, w)| s + w.offset)
                .collect();
            Ok(Sample {
                id: format!("p{}", j + 1),
                readings,
                tensions: None,
                external: noise.external.map(|(sp, so)| ExternalPose {
                    pose: *p,
                    sigma_position: Some(sp),
                    sigma_orientation: Some(so),
                }),
            })
        })
        .collect::<Result<_, String>>()?;
    let sigma = noise.external.unwrap_or((0.01, 0.01));
    let problem = Problem::new(profile, layout.clone(), samples, sigma, Loss::None);
    let truth = Estimate {
        robot: robot.clone(),
        poses: poses.to_vec(),
    };
    cramer_rao(&problem, &truth).map_err(|e| format!("{e:?}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn changes_map_to_free_classes() {
        assert_eq!(free_spec(&[]), None);
        assert_eq!(
            free_spec(&[Change::EncodersRehomed, Change::WinchesMoved]).as_deref(),
            Some("anchors,offsets")
        );
        assert_eq!(
            free_spec(&[Change::PulleysReplaced, Change::NewPlatform]).as_deref(),
            Some("attachments,axes,radii")
        );
        assert_eq!(pose_count(32, 8), 12);
        assert_eq!(pose_count(80, 8), 30);
    }
}
