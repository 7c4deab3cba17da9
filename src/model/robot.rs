//! The robot's geometry: wires (pulley, attachment, encoder zero, tension range) and platform.
//! Values here are already validated (see `profile`), so the kinematics never re-checks them.

use nalgebra::{Unit, Vector3};

/// Allowed cable tension, N. Invariant: `0 ≤ min ≤ max`, both finite.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TensionRange {
    pub min: f64,
    pub max: f64,
}

/// One wire: the pulley it leaves the frame through, where it attaches to the platform, and
/// how its winch reads its length.
#[derive(Debug, Clone, PartialEq)]
pub struct Wire {
    pub name: String,
    /// World point where the cable meets the pulley; it lies on the swivel axis, m.
    pub anchor: Vector3<f64>,
    /// Unit swivel axis: the direction the cable travels as it reaches the anchor.
    pub axis: Unit<Vector3<f64>>,
    /// Pulley radius to the cable centreline, m; 0 is the point-anchor model.
    pub radius: f64,
    /// Attachment point in the platform frame, m.
    pub attachment: Vector3<f64>,
    /// Encoder zero, m: reading = cable length + offset.
    pub offset: f64,
    pub tension: TensionRange,
    /// Axial stiffness `EA` of the cable, N, when known: under tension `T` a cable of
    /// unstretched length `l₀` spans `l₀ (1 + T/EA)`.
    pub stiffness: Option<f64>,
    /// Mass of the cable per unit unstretched length, kg/m; 0 is a weightless cable, whose
    /// free span is straight (DESIGN.md §7). Invariant: finite, `≥ 0`.
    pub mass_per_length: f64,
}

impl Wire {
    /// The unstretched (material) length of a cable that spans `stretched` under `tension`:
    /// `l₀ = l / (1 + T/EA)`; without a stiffness the cable is taken as rigid.
    pub fn unstretched_length(&self, stretched: f64, tension: f64) -> f64 {
        match self.stiffness {
            Some(ea) => stretched / (1.0 + tension / ea),
            None => stretched,
        }
    }

    /// Two unit directions `k1`, `k2` perpendicular to the swivel axis, `k2 = e × k1`.
    /// They are the reference of the swivel angle (measured from `k1` towards `k2`) and the
    /// two tilt directions of the axis in the sensitivity model. `k1` is the world axis least
    /// aligned with `e`, made perpendicular, so a vertical axis gets `k1 = x`, `k2 = y`.
    pub fn axis_frame(&self) -> (Vector3<f64>, Vector3<f64>) {
        axis_frame(&self.axis)
    }
}

pub fn axis_frame(e: &Unit<Vector3<f64>>) -> (Vector3<f64>, Vector3<f64>) {
    let reference = if e.x.abs() <= e.y.abs() && e.x.abs() <= e.z.abs() {
        Vector3::x()
    } else if e.y.abs() <= e.z.abs() {
        Vector3::y()
    } else {
        Vector3::z()
    };
    let k1 = (reference - e.as_ref() * e.dot(&reference)).normalize();
    let k2 = e.cross(&k1);
    (k1, k2)
}

/// The platform's mass properties.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Platform {
    /// kg
    pub mass: f64,
    /// m, platform frame
    pub center_of_mass: Vector3<f64>,
    /// Gravitational acceleration, m/s², world frame.
    pub gravity: Vector3<f64>,
}

impl Platform {
    /// Standard gravity along −z, the default when a profile gives none.
    pub const STANDARD_GRAVITY: [f64; 3] = [0.0, 0.0, -9.81];
}

/// Geometry of a whole robot: the platform and its wires, in profile order.
#[derive(Debug, Clone, PartialEq)]
pub struct Robot {
    pub platform: Platform,
    pub wires: Vec<Wire>,
}

impl Robot {
    pub fn wire_count(&self) -> usize {
        self.wires.len()
    }

    /// The wires' names, in profile order.
    pub fn wire_names(&self) -> Vec<&str> {
        self.wires.iter().map(|w| w.name.as_str()).collect()
    }

    /// Axis-aligned bounding box of the anchors, `(min, max)`.
    pub fn anchor_bounds(&self) -> (Vector3<f64>, Vector3<f64>) {
        let mut lo = Vector3::repeat(f64::INFINITY);
        let mut hi = Vector3::repeat(f64::NEG_INFINITY);
        for w in &self.wires {
            lo = lo.inf(&w.anchor);
            hi = hi.sup(&w.anchor);
        }
        (lo, hi)
    }

    /// A neutral starting pose for forward kinematics: the platform frame placed so that the
    /// centroid of its attachments sits at the centroid of the anchors, unrotated.
    pub fn workspace_centre(&self) -> crate::model::Pose {
        let n = self.wires.len().max(1) as f64;
        let anchors: Vector3<f64> = self.wires.iter().map(|w| w.anchor).sum::<Vector3<f64>>() / n;
        let attachments: Vector3<f64> = self
            .wires
            .iter()
            .map(|w| w.attachment)
            .sum::<Vector3<f64>>()
            / n;
        crate::model::Pose::new(anchors - attachments, Vector3::zeros())
    }

    /// Why `pose` is not a pose this robot could take, if it is not: a position farther
    /// outside the anchors' bounding box than the box's diagonal (the frame is the robot's
    /// reach; a platform that far out is a typo or a unit mix-up). Rotations are checked
    /// where they are read (at most one turn).
    pub fn pose_problem(&self, pose: &crate::model::Pose) -> Option<String> {
        let [x, y, z, ..] = pose.to_array();
        let (lo, hi) = self.anchor_bounds();
        let margin = (hi - lo).norm();
        let p = Vector3::new(x, y, z);
        let outside = (lo - p).sup(&(p - hi)).max();
        (outside.is_nan() || outside > margin).then(|| {
            format!(
                "position [{x}, {y}, {z}] m is {outside:.3} m outside the anchors' bounding box \
                 [{:.3}, {:.3}, {:.3}] … [{:.3}, {:.3}, {:.3}] m; at most its diagonal, {margin:.3} m, is allowed",
                lo.x, lo.y, lo.z, hi.x, hi.y, hi.z
            )
        })
    }

    /// What is wrong with this geometry before anything is solved: errors (it cannot work
    /// at all) and warnings (it may work but deserves a second look).
    pub fn geometry_problems(&self) -> GeometryProblems {
        let mut errors = Vec::new();
        if self.wire_count() < 6 {
            errors.push(format!(
                "{} wires cannot hold a platform in six degrees of freedom (need ≥ 6)",
                self.wire_count()
            ));
        }
        if crate::model::cable_lengths(self, &self.workspace_centre()).is_err() {
            errors.push("the workspace centre is singular for some wire".into());
        }
        let mut warnings = Vec::new();
        for (i, a) in self.wires.iter().enumerate() {
            for b in &self.wires[i + 1..] {
                if (a.anchor - b.anchor).norm() < 0.05 {
                    warnings.push(format!(
                        "{} and {} anchors are less than 5 cm apart",
                        a.name, b.name
                    ));
                }
            }
        }
        let (lo, hi) = self.anchor_bounds();
        let span = hi - lo;
        if span.min() < 0.2 {
            warnings.push(format!(
                "the anchors are nearly coplanar (box {:.2} × {:.2} × {:.2} m): poor stiffness",
                span.x, span.y, span.z
            ));
        }
        if !self
            .wires
            .iter()
            .any(|w| w.anchor.z > self.workspace_centre().position.z)
        {
            warnings.push("no anchor above the platform: it cannot be held against gravity".into());
        }
        GeometryProblems { errors, warnings }
    }
}

/// The result of [`Robot::geometry_problems`].
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct GeometryProblems {
    /// Geometry that cannot work at all (a wizard does not go on with it).
    pub errors: Vec<String>,
    /// Geometry that may work but deserves a second look.
    pub warnings: Vec<String>,
}
