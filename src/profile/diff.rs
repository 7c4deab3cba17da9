//! What changed between two profiles of a robot, per wire, with the significance of each
//! change judged against the calibrated 1σ both profiles carry.

use serde::Serialize;

use super::{EstimatedSigma, Profile};

/// A change is significant when it exceeds this many combined standard deviations.
pub const SIGNIFICANCE: f64 = 3.0;

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Change {
    pub wire: String,
    /// e.g. `anchor.x`, `offset`; `axis` is the angle between the two axes (rad).
    pub parameter: &'static str,
    pub before: f64,
    pub after: f64,
    pub change: f64,
    /// Combined 1σ of the two values, where either profile gives one.
    pub sigma: Option<f64>,
    /// `|change| > 3σ`; `None` where no σ is known.
    pub significant: Option<bool>,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Diff {
    /// Set when the two profiles are of different robots: the comparison is then of
    /// wires that only share a name.
    pub warning: Option<String>,
    pub changes: Vec<Change>,
    /// Wires only in the first or only in the second profile.
    pub removed: Vec<String>,
    pub added: Vec<String>,
}

fn sigma_of(e: &EstimatedSigma, parameter: &str) -> Option<f64> {
    let comp = |v: &Option<nalgebra::Vector3<f64>>, k: usize| v.map(|s| s[k]);
    match parameter {
        "anchor.x" => comp(&e.anchor, 0),
        "anchor.y" => comp(&e.anchor, 1),
        "anchor.z" => comp(&e.anchor, 2),
        "attachment.x" => comp(&e.attachment, 0),
        "attachment.y" => comp(&e.attachment, 1),
        "attachment.z" => comp(&e.attachment, 2),
        "axis" => e.axis.map(|[a, b]| (a * a + b * b).sqrt()),
        "radius" => e.radius,
        "offset" => e.offset,
        _ => None,
    }
}

/// Every parameter of every wire (matched by name) whose value differs, plus the wires
/// that were added or removed.
pub fn diff(a: &Profile, b: &Profile) -> Diff {
    let mut changes = Vec::new();
    let mut removed = Vec::new();
    for (ia, wa) in a.robot.wires.iter().enumerate() {
        let Some(ib) = b.robot.wires.iter().position(|w| w.name == wa.name) else {
            removed.push(wa.name.clone());
            continue;
        };
        let wb = &b.robot.wires[ib];
        let values = [
            ("anchor.x", wa.anchor.x, wb.anchor.x),
            ("anchor.y", wa.anchor.y, wb.anchor.y),
            ("anchor.z", wa.anchor.z, wb.anchor.z),
            ("attachment.x", wa.attachment.x, wb.attachment.x),
            ("attachment.y", wa.attachment.y, wb.attachment.y),
            ("attachment.z", wa.attachment.z, wb.attachment.z),
            (
                "axis",
                0.0,
                wa.axis.cross(&wb.axis).norm().atan2(wa.axis.dot(&wb.axis)),
            ),
            ("radius", wa.radius, wb.radius),
            ("offset", wa.offset, wb.offset),
        ];
        let ea = a.estimated.get(ia).cloned().unwrap_or_default();
        let eb = b.estimated.get(ib).cloned().unwrap_or_default();
        for (parameter, before, after) in values {
            if before == after {
                continue;
            }
            let (sa, sb) = (sigma_of(&ea, parameter), sigma_of(&eb, parameter));
            let sigma = match (sa, sb) {
                (None, None) => None,
                (x, y) => Some((x.unwrap_or(0.0).powi(2) + y.unwrap_or(0.0).powi(2)).sqrt()),
            };
            let change = after - before;
            changes.push(Change {
                wire: wa.name.clone(),
                parameter,
                before,
                after,
                change,
                sigma,
                significant: sigma.map(|s| change.abs() > SIGNIFICANCE * s),
            });
        }
    }
    let added = b
        .robot
        .wires
        .iter()
        .filter(|w| !a.robot.wires.iter().any(|x| x.name == w.name))
        .map(|w| w.name.clone())
        .collect();
    let warning = (a.robot_name != b.robot_name).then(|| {
        format!(
            "the profiles are of different robots (`{}` and `{}`): wires are compared by name only",
            a.robot_name, b.robot_name
        )
    });
    Diff {
        warning,
        changes,
        removed,
        added,
    }
}
