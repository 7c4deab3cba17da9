//! Pushing a profile to the winch controllers: `SET` each winch's parameters from the
//! profile, `SAVE`, then `GET` each one back to verify. The wizard's export step and the
//! `export` command share this.

use super::host::{LinkError, LinkHandle};
use super::protocol::{Address, keys};
use crate::profile::Profile;

/// How one winch took the push.
#[derive(Debug, Clone, PartialEq)]
pub struct WinchPush {
    pub wire: String,
    pub address: Address,
    /// `Ok` when every key was set, saved and read back equal; else the first problem.
    pub result: Result<(), String>,
}

/// The keys pushed for a wire, with their values from the profile.
pub fn wire_parameters(profile: &Profile, wire: usize) -> Vec<(&'static str, f64)> {
    let w = &profile.robot.wires[wire];
    let e = w.axis.into_inner();
    vec![
        (keys::ENCODER_OFFSET, w.offset),
        (keys::ANCHOR_X, w.anchor.x),
        (keys::ANCHOR_Y, w.anchor.y),
        (keys::ANCHOR_Z, w.anchor.z),
        (keys::AXIS_X, e.x),
        (keys::AXIS_Y, e.y),
        (keys::AXIS_Z, e.z),
        (keys::PULLEY_RADIUS, w.radius),
        (keys::ATTACHMENT_X, w.attachment.x),
        (keys::ATTACHMENT_Y, w.attachment.y),
        (keys::ATTACHMENT_Z, w.attachment.z),
    ]
}

/// Push `profile` to the winches at addresses 1..=n (wire order), blocking until every
/// winch has answered or timed out. Values are compared after the round trip through the
/// protocol's decimal text, to a relative 1e-9.
pub fn push_profile(link: &LinkHandle, profile: &Profile) -> Vec<WinchPush> {
    (0..profile.robot.wire_count())
        .map(|i| {
            let address = Address(u8::try_from(i + 1).unwrap_or(u8::MAX));
            WinchPush {
                wire: profile.robot.wires[i].name.clone(),
                address,
                result: push_wire(link, address, &wire_parameters(profile, i)),
            }
        })
        .collect()
}

fn push_wire(link: &LinkHandle, dst: Address, params: &[(&str, f64)]) -> Result<(), String> {
    let fail = |what: &str, e: LinkError| format!("{what}: {e}");
    for (key, value) in params {
        link.set(dst, key, *value).map_err(|e| fail(key, e))?;
    }
    link.save(dst).map_err(|e| fail("SAVE", e))?;
    for (key, value) in params {
        let back = link.get(dst, key).map_err(|e| fail(key, e))?;
        if (back - value).abs() > 1e-9 * value.abs().max(1.0) {
            return Err(format!("{key}: set {value}, reads back {back}"));
        }
    }
    Ok(())
}
