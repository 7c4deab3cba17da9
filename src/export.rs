//! Export a profile to the winch controllers: each controller keeps its wire's encoder
//! offset, pulley geometry, attachment and tension limits. Read what every controller holds,
//! write what differs, `SAVE`, read back and verify. Running it again after a failure only
//! writes what still differs, so it finishes the job (idempotent).
//!
//! Wire `i` (profile order, from 0) is the controller at address `i + 1`.

use serde::Serialize;

use crate::link::LinkHandle;
use crate::link::protocol::{Address, keys};
use crate::profile::Profile;

/// The parameters a controller keeps for its wire, with the profile's values.
pub fn controller_values(profile: &Profile, wire: usize) -> Vec<(&'static str, f64)> {
    let w = &profile.robot.wires[wire];
    vec![
        (keys::ENCODER_OFFSET, w.offset),
        (keys::ANCHOR_X, w.anchor.x),
        (keys::ANCHOR_Y, w.anchor.y),
        (keys::ANCHOR_Z, w.anchor.z),
        (keys::AXIS_X, w.axis.x),
        (keys::AXIS_Y, w.axis.y),
        (keys::AXIS_Z, w.axis.z),
        (keys::PULLEY_RADIUS, w.radius),
        (keys::ATTACHMENT_X, w.attachment.x),
        (keys::ATTACHMENT_Y, w.attachment.y),
        (keys::ATTACHMENT_Z, w.attachment.z),
        (keys::TENSION_MIN, w.tension.min),
        (keys::TENSION_MAX, w.tension.max),
    ]
}

/// The controller address of wire `i`.
pub fn node_of(wire: usize) -> Address {
    Address((wire + 1).min(254) as u8)
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ParameterChange {
    pub key: &'static str,
    pub current: f64,
    pub target: f64,
}

/// What one controller holds against what the profile says.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct WinchPlan {
    pub wire: String,
    pub node: u8,
    pub changes: Vec<ParameterChange>,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ExportError {
    #[error("wire {wire} (controller {node}): {message}")]
    Controller {
        wire: String,
        node: u8,
        message: String,
    },
}

/// The protocol carries numbers exactly (shortest round-trip text), so values are equal or
/// they differ; this only forgives a controller that stores single precision.
fn same(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-6 * a.abs().max(b.abs()).max(1e-3)
}

/// Read every controller's parameters and list what differs from the profile.
pub fn plan(link: &LinkHandle, profile: &Profile) -> Result<Vec<WinchPlan>, ExportError> {
    (0..profile.robot.wire_count())
        .map(|i| {
            let node = node_of(i);
            let wire = profile.robot.wires[i].name.clone();
            let mut changes = Vec::new();
            for (key, target) in controller_values(profile, i) {
                let current = link.get(node, key).map_err(|e| ExportError::Controller {
                    wire: wire.clone(),
                    node: node.0,
                    message: format!("cannot read {key}: {e}"),
                })?;
                if !same(current, target) {
                    changes.push(ParameterChange {
                        key,
                        current,
                        target,
                    });
                }
            }
            Ok(WinchPlan {
                wire,
                node: node.0,
                changes,
            })
        })
        .collect()
}

/// How an export ended: which controllers hold the new values, which failed, which were not
/// reached and so still hold their old values.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Outcome {
    /// Written, saved and read back equal (or already equal).
    pub updated: Vec<String>,
    pub unchanged: Vec<String>,
    /// The controller where it stopped, and why. It may hold some new values in RAM, not
    /// saved: a restart brings back its old ones.
    pub failed: Option<(String, String)>,
    /// Controllers after the failure: untouched, old values.
    pub not_reached: Vec<String>,
}

impl Outcome {
    pub fn complete(&self) -> bool {
        self.failed.is_none()
    }
}

/// Write the planned changes controller by controller: SET each, SAVE, GET back and verify.
pub fn apply(link: &LinkHandle, plans: &[WinchPlan]) -> Outcome {
    let mut outcome = Outcome {
        updated: Vec::new(),
        unchanged: Vec::new(),
        failed: None,
        not_reached: Vec::new(),
    };
    for (k, p) in plans.iter().enumerate() {
        if p.changes.is_empty() {
            outcome.unchanged.push(p.wire.clone());
            continue;
        }
        match write_one(link, p) {
            Ok(()) => outcome.updated.push(p.wire.clone()),
            Err(message) => {
                outcome.failed = Some((p.wire.clone(), message));
                outcome.not_reached = plans[k + 1..]
                    .iter()
                    .filter(|p| !p.changes.is_empty())
                    .map(|p| p.wire.clone())
                    .collect();
                break;
            }
        }
    }
    outcome
}

fn write_one(link: &LinkHandle, p: &WinchPlan) -> Result<(), String> {
    let node = Address(p.node);
    for c in &p.changes {
        link.set(node, c.key, c.target)
            .map_err(|e| format!("SET {} failed: {e}", c.key))?;
    }
    link.save(node).map_err(|e| format!("SAVE failed: {e}"))?;
    for c in &p.changes {
        let back = link
            .get(node, c.key)
            .map_err(|e| format!("reading back {} failed: {e}", c.key))?;
        if !same(back, c.target) {
            return Err(format!(
                "{} reads back {back} after writing {}",
                c.key, c.target
            ));
        }
    }
    Ok(())
}
