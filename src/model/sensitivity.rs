//! Parameter sensitivities (paper section 4, DESIGN.md §3): how one wire's encoder reading
//! `m = s + c` changes with the pose and with each of that wire's geometric parameters.
//! These are the columns of the calibration regressor.

use nalgebra::{Vector2, Vector3, Vector6};

use super::kinematics::{KinematicsError, WireKinematics, wire_kinematics};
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
    let s = &k.state;
    let w = s.direction;
    let (k1, k2) = wire.axis_frame();
    let moment = s.span.cross(&w);
    let r = wire.radius;
    WireSensitivity {
        pose: k.jacobian_row(),
        anchor: -w,
        attachment: pose.rotation.inverse() * w,
        tilt: Vector2::new(-k1.dot(&moment), -k2.dot(&moment)),
        radius: s.wrap - (r * s.h + s.d * s.free_length) / s.c2,
        offset: 1.0,
    }
}

/// Sensitivities of every wire at `pose`, in profile order.
pub fn sensitivities(robot: &Robot, pose: &Pose) -> Result<Vec<WireSensitivity>, KinematicsError> {
    robot
        .wires
        .iter()
        .map(|w| wire_kinematics(w, pose).map(|k| wire_sensitivity(w, pose, &k)))
        .collect()
}
