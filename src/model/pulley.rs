//! Inverse kinematics of one wire with a swivelling pulley (DESIGN.md §2).
//!
//! The pulley turns about its swivel axis `e` to face the platform point `B`; the cable runs
//! along `e` into the anchor `a`, wraps the pulley to the tangent point `T` and runs straight
//! from `T` to `B`. With radius 0 everything reduces exactly to the point-anchor model.

use nalgebra::Vector3;

use super::robot::Wire;

/// Why a wire's geometry has no inverse kinematics at a pose.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum Singularity {
    #[error("platform point lies on the pulley's swivel axis (swivel angle undefined)")]
    OnSwivelAxis,
    #[error("platform point lies inside the pulley circle")]
    InsidePulley,
}

/// Everything the inverse kinematics of one wire yields at one platform point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WireState {
    /// Cable length from the anchor to the platform point, `s = r δ + l`, m.
    pub length: f64,
    /// Straight (free) segment from tangent point to platform point, m.
    pub free_length: f64,
    /// Wrap angle on the pulley, `δ ∈ [0, 2π)`, rad.
    pub wrap: f64,
    /// Tangent point where the cable leaves the pulley, world frame.
    pub tangent: Vector3<f64>,
    /// Unit direction of the free segment, from `T` towards `B`: `∂s/∂B`.
    pub direction: Vector3<f64>,
    /// `L = B − a`.
    pub(crate) span: Vector3<f64>,
    /// Unit normal of the cable plane, `n = e × û`.
    pub(crate) plane_normal: Vector3<f64>,
    /// `h = e·L`, `ρ = |L − h e|`, `d = ρ − r`, `c² = d² + h²`, `cos φ`.
    pub(crate) h: f64,
    pub(crate) rho: f64,
    pub(crate) d: f64,
    pub(crate) c2: f64,
    pub(crate) cos_phi: f64,
}

/// Relative size below which the platform point counts as on the swivel axis or on the pulley.
const SINGULAR_TOLERANCE: f64 = 1e-9;

/// The part of the inverse kinematics every caller needs: through the cable length, without
/// the tangent point and the directions (shared by [`wire_state`] and [`wire_length`], so the
/// two give the same length to the bit).
struct Wrap {
    span: Vector3<f64>,
    u_hat: Vector3<f64>,
    h: f64,
    rho: f64,
    d: f64,
    c2: f64,
    free_length: f64,
    cos_phi: f64,
    sin_phi: f64,
}

impl Wrap {
    /// The wrap angle `δ = π − φ`, `φ = atan2(sin φ, cos φ)`: the one transcendental call of
    /// the inverse kinematics (a quarter of a staged calibration's time), so only on demand.
    fn wrap(&self) -> f64 {
        std::f64::consts::PI - self.sin_phi.atan2(self.cos_phi)
    }

    /// `s = r δ + l`. A point anchor (`r` 0) adds `0 × δ = 0` to `l`: its length is `l` to
    /// the bit without the wrap angle.
    fn length(&self, r: f64) -> f64 {
        if r == 0.0 {
            self.free_length
        } else {
            self.length_with_wrap(r, self.wrap())
        }
    }

    fn length_with_wrap(&self, r: f64, wrap: f64) -> f64 {
        r * wrap + self.free_length
    }
}

#[inline(always)]
fn wrap(wire: &Wire, b_world: &Vector3<f64>) -> Result<Wrap, Singularity> {
    let e = wire.axis.as_ref();
    let r = wire.radius;
    let span = b_world - wire.anchor;
    let h = e.dot(&span);
    let u = span - e * h;
    let rho2 = u.norm_squared();
    let rho = rho2.sqrt();
    // The tolerances scale with the geometry; compared in squares, which spares the square
    // root of `|L|` (decisions differ only within rounding of the threshold).
    let scale2 = span.norm_squared().max(r * r).max(f64::MIN_POSITIVE);
    let tolerance2 = SINGULAR_TOLERANCE * SINGULAR_TOLERANCE * scale2;
    let on_axis = rho2 <= tolerance2;
    if on_axis && r > 0.0 {
        return Err(Singularity::OnSwivelAxis);
    }
    // With a point anchor the swivel is irrelevant; pick k1 so the state stays finite.
    // Quotients by one value are products with its reciprocal, here and below: the divider
    // is what a pose placement waits for (five divisions fewer a wire, at a unit in the
    // last place).
    let u_hat = if on_axis {
        wire.axis_frame().0
    } else {
        u * (1.0 / rho)
    };
    let d = rho - r;
    let c2 = d * d + h * h;
    let l2 = c2 - r * r;
    // For a point anchor this only trips when B coincides with the anchor.
    if l2 <= tolerance2 {
        return Err(Singularity::InsidePulley);
    }
    let l = l2.sqrt();
    // φ = atan2(h, d) + acos(r / c); its cosine and sine follow without trigonometry.
    let inv_c2 = 1.0 / c2;
    let cos_phi = (d * r - h * l) * inv_c2;
    let sin_phi = (h * r + d * l) * inv_c2;
    Ok(Wrap {
        span,
        u_hat,
        h,
        rho,
        d,
        c2,
        free_length: l,
        cos_phi,
        sin_phi,
    })
}

impl Wrap {
    /// The tangent point `T` where the cable leaves the pulley.
    #[inline(always)]
    fn tangent(&self, wire: &Wire) -> Vector3<f64> {
        let r = wire.radius;
        let centre = wire.anchor + self.u_hat * r;
        centre + (self.u_hat * self.cos_phi + wire.axis.as_ref() * self.sin_phi) * r
    }
}

/// Inverse kinematics of `wire` for the world platform point `b_world`.
#[inline(always)]
pub fn wire_state(wire: &Wire, b_world: &Vector3<f64>) -> Result<WireState, Singularity> {
    let e = wire.axis.as_ref();
    let r = wire.radius;
    let w = wrap(wire, b_world)?;
    let tangent = w.tangent(wire);
    // The state keeps the wrap angle even for a point anchor: the radius sensitivity needs it.
    let wrap = w.wrap();
    Ok(WireState {
        length: w.length_with_wrap(r, wrap),
        free_length: w.free_length,
        wrap,
        tangent,
        direction: (b_world - tangent) * (1.0 / w.free_length),
        span: w.span,
        plane_normal: e.cross(&w.u_hat),
        h: w.h,
        rho: w.rho,
        d: w.d,
        c2: w.c2,
        cos_phi: w.cos_phi,
    })
}

/// The cable length of [`wire_state`] alone, for residuals: the tangent point and the
/// directions are not computed.
pub fn wire_length(wire: &Wire, b_world: &Vector3<f64>) -> Result<f64, Singularity> {
    wrap(wire, b_world).map(|w| w.length(wire.radius))
}

/// The cable length of [`wire_state`] and its direction `w = ∂s/∂B` alone, for placing a
/// pose: the same arithmetic, so the two agree to the bit, without the rest of the state.
#[inline]
pub(crate) fn wire_length_direction(
    wire: &Wire,
    b_world: &Vector3<f64>,
) -> Result<(f64, Vector3<f64>), Singularity> {
    let w = wrap(wire, b_world)?;
    let direction = (b_world - w.tangent(wire)) * (1.0 / w.free_length);
    Ok((w.length(wire.radius), direction))
}

impl WireState {
    /// Swivel angle of the pulley about its axis, from the axis frame's `k1` towards `k2`,
    /// rad. (Computed on demand: calibration never needs it, and it costs an `atan2`.)
    pub fn swivel(&self, wire: &Wire) -> f64 {
        let (k1, k2) = wire.axis_frame();
        // û = n × e: the direction from the axis towards the platform point.
        let u_hat = self.plane_normal.cross(wire.axis.as_ref());
        u_hat.dot(&k2).atan2(u_hat.dot(&k1))
    }

    /// `∂w/∂B`: the Hessian of the cable length with respect to the platform point,
    /// `(I − w wᵀ − κ n nᵀ) / l` with `κ = r (1 + cos φ) / ρ`. The `κ` term is the tangent
    /// point swivelling with the pulley; the wrap along the pulley moves `T` along `w` itself
    /// and drops out.
    pub fn direction_gradient(&self, radius: f64) -> nalgebra::Matrix3<f64> {
        let w = self.direction;
        let n = self.plane_normal;
        let kappa = if radius > 0.0 {
            radius * (1.0 + self.cos_phi) / self.rho
        } else {
            0.0
        };
        (nalgebra::Matrix3::identity() - w * w.transpose() - n * n.transpose() * kappa)
            / self.free_length
    }
}
