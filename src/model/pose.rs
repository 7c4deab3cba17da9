//! Platform pose: position and orientation of the platform frame in the world frame.

use nalgebra::{Rotation3, Vector3, Vector6};

/// Position `p` and rotation `R` of the platform frame. A point `b̃` given in the platform
/// frame sits at `p + R b̃` in the world.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub position: Vector3<f64>,
    pub rotation: Rotation3<f64>,
}

impl Pose {
    pub fn identity() -> Self {
        Pose {
            position: Vector3::zeros(),
            rotation: Rotation3::identity(),
        }
    }

    pub fn new(position: Vector3<f64>, rotation_vector: Vector3<f64>) -> Self {
        Pose {
            position,
            rotation: Rotation3::new(rotation_vector),
        }
    }

    /// From `[x, y, z, rx, ry, rz]`: metres and a rotation vector (axis × angle, rad).
    pub fn from_array(v: [f64; 6]) -> Self {
        Pose::new(
            Vector3::new(v[0], v[1], v[2]),
            Vector3::new(v[3], v[4], v[5]),
        )
    }

    /// `[x, y, z, rx, ry, rz]`, the inverse of [`Pose::from_array`] for angles below π.
    pub fn to_array(&self) -> [f64; 6] {
        let o = rotation_vector(&self.rotation);
        [
            self.position.x,
            self.position.y,
            self.position.z,
            o.x,
            o.y,
            o.z,
        ]
    }

    /// World position of a point given in the platform frame.
    pub fn transform_point(&self, local: &Vector3<f64>) -> Vector3<f64> {
        self.position + self.rotation * local
    }

    /// Apply a small increment `[δp; δo]`: `p ← p + δp`, `R ← exp([δo]×) R`.
    /// The rotation is perturbed on the left (a world-frame increment), matching the twist
    /// convention of the wire Jacobian, so `J · δ` predicts the change of cable lengths.
    pub fn perturbed(&self, delta: &Vector6<f64>) -> Self {
        let dp = Vector3::new(delta[0], delta[1], delta[2]);
        let dor = Vector3::new(delta[3], delta[4], delta[5]);
        Pose {
            position: self.position + dp,
            rotation: Rotation3::new(dor) * self.rotation,
        }
    }

    /// The increment that takes `self` to `other` (inverse of [`Pose::perturbed`]).
    pub fn difference(&self, other: &Pose) -> Vector6<f64> {
        let dp = other.position - self.position;
        let dor = rotation_vector(&(other.rotation * self.rotation.inverse()));
        Vector6::new(dp.x, dp.y, dp.z, dor.x, dor.y, dor.z)
    }

    pub fn is_finite(&self) -> bool {
        self.position.iter().all(|v| v.is_finite())
            && self.rotation.matrix().iter().all(|v| v.is_finite())
    }
}

impl Default for Pose {
    fn default() -> Self {
        Pose::identity()
    }
}

/// The rotation vector (log map) of `r`, accurate to rounding at small angles, where the
/// usual `acos` of the trace loses half the digits (about 1e-8 rad).
pub fn rotation_vector(r: &Rotation3<f64>) -> Vector3<f64> {
    let m = r.matrix();
    // (R − Rᵀ)/2 = sin θ [axis]×, and (tr R − 1)/2 = cos θ.
    let v = Vector3::new(
        m[(2, 1)] - m[(1, 2)],
        m[(0, 2)] - m[(2, 0)],
        m[(1, 0)] - m[(0, 1)],
    ) * 0.5;
    let sin = v.norm();
    let cos = (m.trace() - 1.0) * 0.5;
    if cos < 0.0 && sin < 1e-6 {
        // Near a half turn the antisymmetric part has no digits left; the symmetric part does.
        return r.scaled_axis();
    }
    if sin == 0.0 {
        return Vector3::zeros();
    }
    v * (sin.atan2(cos) / sin)
}
