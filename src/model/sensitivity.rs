//! Parameter sensitivities (paper section 4, DESIGN.md §3): how one wire's encoder reading
//! `m = s + c` changes with the pose and with each of that wire's geometric parameters.
//! These are the columns of the calibration regressor.

use nalgebra::{Vector2, Vector3, Vector6};

use super::catenary::{CatenaryError, SaggingState, sagging_state};
use super::kinematics::{
    KinematicsError, WireKinematics, wire_cable_length, wire_kinematics, wire_length_row,
};
use super::pose::Pose;
use super::robot::{Robot, Wire};

/// Partial derivatives of one wire's reading at one pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WireSensitivity {
    /// `∂m/∂[δp; δo]`: the Jacobian row (rotation perturbed on the left).
    pub pose: Vector6<f64>,
    /// `∂m/∂a = −w`: the pulley translated together with its axis.
    pub anchor: Vector3<f64>,
    /// `∂m/∂b̃ = Rᵀ w`.
    pub attachment: Vector3<f64>,
    /// `∂m/∂θ_k = −k · (L × w)` for small tilts of the swivel axis about `k1` and `k2`
    /// (see [`Wire::axis_frame`]) through the anchor.
    pub tilt: Vector2<f64>,
    /// `∂m/∂r = δ − (r h + d l) / c²`, anchor and axis held.
    pub radius: f64,
    /// `∂m/∂c = 1`.
    pub offset: f64,
}

/// Sensitivities of one wire from its inverse kinematics at `pose`.
pub fn wire_sensitivity(wire: &Wire, pose: &Pose, k: &WireKinematics) -> WireSensitivity {
    wire_sensitivity_of(wire, pose, k, Needed::ALL)
}

/// Which of a wire's parameter sensitivities a caller reads, by local parameter index
/// (0–2 anchor, 3–5 attachment, 6–7 tilt, 8 radius, 9 offset; see `calib::params`): a
/// calibration of the anchors alone has no use for the tilt's axis frame, the attachment's
/// rotation or the radius's quotient.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Needed(u16);

impl Needed {
    pub const ALL: Needed = Needed(u16::MAX);

    /// The sensitivities of the local parameters `locals`.
    pub fn of(locals: &[usize]) -> Needed {
        Needed(locals.iter().fold(0, |m, &l| m | 1 << l))
    }

    fn any(self, locals: std::ops::Range<u16>) -> bool {
        locals.into_iter().any(|l| self.0 & (1 << l) != 0)
    }
}

/// [`wire_sensitivity`], computing only the `needed` parameter sensitivities (the others are
/// 0, the pose row is always there). Those computed are [`wire_sensitivity`]'s to the bit.
#[inline]
pub(crate) fn wire_sensitivity_of(
    wire: &Wire,
    pose: &Pose,
    k: &WireKinematics,
    needed: Needed,
) -> WireSensitivity {
    let s = &k.state;
    let w = s.direction;
    let r = wire.radius;
    let attachment = if needed.any(3..6) {
        pose.rotation.inverse() * w
    } else {
        Vector3::zeros()
    };
    let tilt = if needed.any(6..8) {
        let (k1, k2) = wire.axis_frame();
        let moment = s.span.cross(&w);
        Vector2::new(-k1.dot(&moment), -k2.dot(&moment))
    } else {
        Vector2::zeros()
    };
    let radius = if needed.any(8..9) {
        s.wrap - (r * s.h + s.d * s.free_length) / s.c2
    } else {
        0.0
    };
    WireSensitivity {
        pose: k.jacobian_row(),
        anchor: -w,
        attachment,
        tilt,
        radius,
        offset: 1.0,
    }
}

/// One wire's reading model at a pose: the straight cable (`mass_per_length` 0: exactly
/// [`wire_kinematics`]'s length and [`wire_sensitivity`]) or the sagging one at the measured
/// winch tension (DESIGN.md §7), which reads unstretched cable.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WireReading {
    /// The reading without the offset, m: the cable length (straight) or the unstretched
    /// cable paid out (sagging).
    pub length: f64,
    pub sensitivity: WireSensitivity,
    /// `∂m/∂T`, the measured tension (0 for the straight model, whose readings are mapped
    /// to geometric lengths before they meet the model).
    pub tension: f64,
}

/// The reading's value only (no derivatives): what residuals need.
pub fn reading_length(
    wire: &Wire,
    pose: &Pose,
    tension: Option<f64>,
    gravity: &Vector3<f64>,
) -> Result<f64, KinematicsError> {
    if wire.mass_per_length > 0.0 {
        sagging(wire, pose, tension, gravity).map(|s| s.length)
    } else {
        wire_cable_length(wire, pose)
    }
}

/// The sagging span of `wire` at `pose` under the measured `tension`.
pub fn sagging(
    wire: &Wire,
    pose: &Pose,
    tension: Option<f64>,
    gravity: &Vector3<f64>,
) -> Result<SaggingState, KinematicsError> {
    let err = |reason| KinematicsError::Sagging {
        wire: wire.name.clone(),
        reason,
    };
    let t = tension.ok_or(err(CatenaryError::NoTension))?;
    let b = pose.position + pose.rotation * wire.attachment;
    sagging_state(wire, &b, t, gravity).map_err(err)
}

/// The reading and its pose derivative `∂m/∂[δp; δo]` only: what placing a pose needs. For
/// a straight cable this skips the parameter sensitivities (the same arithmetic as
/// [`wire_reading`] for the two values it returns, so results agree to the bit).
pub fn pose_reading(
    wire: &Wire,
    pose: &Pose,
    tension: Option<f64>,
    gravity: &Vector3<f64>,
) -> Result<(f64, Vector6<f64>), KinematicsError> {
    if wire.mass_per_length <= 0.0 {
        return wire_length_row(wire, pose);
    }
    wire_reading(wire, pose, tension, gravity).map(|r| (r.length, r.sensitivity.pose))
}

/// The reading model of one wire with its derivatives.
pub fn wire_reading(
    wire: &Wire,
    pose: &Pose,
    tension: Option<f64>,
    gravity: &Vector3<f64>,
) -> Result<WireReading, KinematicsError> {
    wire_reading_of(wire, pose, tension, gravity, Needed::ALL)
}

/// [`wire_reading`] with only the `needed` parameter sensitivities of a straight cable (see
/// [`wire_sensitivity_of`]; the sagging model computes them all).
pub(crate) fn wire_reading_of(
    wire: &Wire,
    pose: &Pose,
    tension: Option<f64>,
    gravity: &Vector3<f64>,
    needed: Needed,
) -> Result<WireReading, KinematicsError> {
    if wire.mass_per_length <= 0.0 {
        let k = wire_kinematics(wire, pose)?;
        return Ok(WireReading {
            length: k.state.length,
            sensitivity: wire_sensitivity_of(wire, pose, &k, needed),
            tension: 0.0,
        });
    }
    let s = sagging(wire, pose, tension, gravity)?;
    let d = s.derivatives(wire, gravity);
    let lever = pose.rotation * wire.attachment;
    let span = pose.position + lever - wire.anchor;
    let q = d.point;
    let m = lever.cross(&q);
    let (k1, k2) = wire.axis_frame();
    // Tilting the axis by θ about k through the anchor is, seen from the pulley, turning the
    // platform point and gravity by −θ about k.
    let tilt = |k: &Vector3<f64>| -q.dot(&k.cross(&span)) - d.gravity.dot(&k.cross(gravity));
    Ok(WireReading {
        length: s.length,
        sensitivity: WireSensitivity {
            pose: Vector6::new(q.x, q.y, q.z, m.x, m.y, m.z),
            anchor: -q,
            attachment: pose.rotation.inverse() * q,
            tilt: Vector2::new(tilt(&k1), tilt(&k2)),
            radius: d.radius,
            offset: 1.0,
        },
        tension: d.tension,
    })
}

/// Sensitivities of every wire at `pose`, in profile order.
pub fn sensitivities(robot: &Robot, pose: &Pose) -> Result<Vec<WireSensitivity>, KinematicsError> {
    robot
        .wires
        .iter()
        .map(|w| wire_kinematics(w, pose).map(|k| wire_sensitivity(w, pose, &k)))
        .collect()
}
