//! Robot-level inverse kinematics, the wire Jacobian and its time derivative (paper eq. 9–15).

use nalgebra::{Dyn, OMatrix, U6, Vector3, Vector6};

use super::pose::Pose;
use super::pulley::{Singularity, WireState, wire_length, wire_length_direction, wire_state};
use super::robot::{Robot, Wire};

/// `n × 6` matrix: row `i` maps the platform twist `[v; ω]` to the rate of cable length `i`.
pub type WireJacobian = OMatrix<f64, Dyn, U6>;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum KinematicsError {
    #[error("wire {wire}: {reason}")]
    Singular { wire: String, reason: Singularity },
    #[error("wire {wire}: {reason}")]
    Sagging {
        wire: String,
        reason: super::catenary::CatenaryError,
    },
}

/// One wire's inverse kinematics at a pose, with the world lever arm `b = R b̃` that the
/// Jacobian needs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WireKinematics {
    pub state: WireState,
    /// `b = R b̃`: attachment relative to the platform origin, world frame.
    pub lever: Vector3<f64>,
}

impl WireKinematics {
    /// The wire's Jacobian row `[wᵀ, (b × w)ᵀ]`.
    pub fn jacobian_row(&self) -> Vector6<f64> {
        let w = self.state.direction;
        let m = self.lever.cross(&w);
        Vector6::new(w.x, w.y, w.z, m.x, m.y, m.z)
    }
}

/// Inverse kinematics of one wire at a platform pose.
#[inline(always)]
pub fn wire_kinematics(wire: &Wire, pose: &Pose) -> Result<WireKinematics, KinematicsError> {
    let lever = pose.rotation * wire.attachment;
    let b_world = pose.position + lever;
    let state = wire_state(wire, &b_world).map_err(|reason| KinematicsError::Singular {
        wire: wire.name.clone(),
        reason,
    })?;
    Ok(WireKinematics { state, lever })
}

/// The cable length of one wire at a platform pose: [`wire_kinematics`]'s length, computed
/// without the directions.
pub fn wire_cable_length(wire: &Wire, pose: &Pose) -> Result<f64, KinematicsError> {
    let b_world = pose.position + pose.rotation * wire.attachment;
    wire_length(wire, &b_world).map_err(|reason| KinematicsError::Singular {
        wire: wire.name.clone(),
        reason,
    })
}

/// The cable length of one wire at a platform pose and its Jacobian row: [`wire_kinematics`]'s
/// length and [`WireKinematics::jacobian_row`], the same arithmetic without the rest of the
/// state (placing a pose needs nothing else).
#[inline]
pub fn wire_length_row(wire: &Wire, pose: &Pose) -> Result<(f64, Vector6<f64>), KinematicsError> {
    let lever = pose.rotation * wire.attachment;
    let b_world = pose.position + lever;
    let (length, w) =
        wire_length_direction(wire, &b_world).map_err(|reason| KinematicsError::Singular {
            wire: wire.name.clone(),
            reason,
        })?;
    let m = lever.cross(&w);
    Ok((length, Vector6::new(w.x, w.y, w.z, m.x, m.y, m.z)))
}

/// Inverse kinematics of every wire at `pose`, in profile order.
pub fn inverse_kinematics(
    robot: &Robot,
    pose: &Pose,
) -> Result<Vec<WireKinematics>, KinematicsError> {
    robot
        .wires
        .iter()
        .map(|w| wire_kinematics(w, pose))
        .collect()
}

/// Cable lengths `s` at `pose`, without encoder offsets.
pub fn cable_lengths(robot: &Robot, pose: &Pose) -> Result<Vec<f64>, KinematicsError> {
    robot
        .wires
        .iter()
        .map(|w| wire_cable_length(w, pose))
        .collect()
}

/// The wire Jacobian from already computed inverse kinematics.
pub fn jacobian(kinematics: &[WireKinematics]) -> WireJacobian {
    let mut j = WireJacobian::zeros(kinematics.len());
    for (i, k) in kinematics.iter().enumerate() {
        j.set_row(i, &k.jacobian_row().transpose());
    }
    j
}

/// `J̇` along the platform twist `twist = [v; ω]` (paper eq. 11–15): the derivative of each
/// row `[wᵀ, (b × w)ᵀ]` with `ḃ = ω × b` and `ẇ = (∂w/∂B) Ḃ`, `Ḃ = v + ω × b`.
pub fn jacobian_rate(
    robot: &Robot,
    kinematics: &[WireKinematics],
    twist: &Vector6<f64>,
) -> WireJacobian {
    let v = Vector3::new(twist[0], twist[1], twist[2]);
    let omega = Vector3::new(twist[3], twist[4], twist[5]);
    let mut jd = WireJacobian::zeros(kinematics.len());
    for (i, (k, wire)) in kinematics.iter().zip(&robot.wires).enumerate() {
        let b_rate = omega.cross(&k.lever);
        let w_rate = k.state.direction_gradient(wire.radius) * (v + b_rate);
        let m_rate = b_rate.cross(&k.state.direction) + k.lever.cross(&w_rate);
        jd.set_row(
            i,
            &Vector6::new(w_rate.x, w_rate.y, w_rate.z, m_rate.x, m_rate.y, m_rate.z).transpose(),
        );
    }
    jd
}
