//! The gauge: how the world frame of an estimate is fixed (external poses, survey priors,
//! anchors held), the parameter directions no cable length can see, and the alignment of a
//! free frame to the external poses.

use nalgebra::{DMatrix, DVector, Vector6};

use super::error::CalibError;
use super::params::Class;
use super::problem::{Estimate, Problem};
use super::report::Gauge;
use crate::model::{Pose, Robot};

pub(crate) fn gauge(problem: &Problem) -> Result<Gauge, CalibError> {
    let external = problem
        .samples
        .iter()
        .filter(|s| s.external.is_some())
        .count();
    if external > 0 {
        return Ok(Gauge::ExternalPoses { samples: external });
    }
    let layout = &problem.layout;
    if !layout.has(Class::Anchors) {
        return Ok(Gauge::FixedAnchors {
            wires: problem.wires(),
        });
    }
    let anchor_free = |w: usize| layout.free[w].iter().any(|&l| l < 3);
    let fixed = (0..problem.wires()).filter(|&w| !anchor_free(w)).count();
    if fixed >= 3 {
        return Ok(Gauge::FixedAnchors { wires: fixed });
    }
    let entries = layout.entries();
    let all_priors = entries
        .iter()
        .zip(&problem.priors)
        .filter(|((_, l), _)| *l < 3)
        .all(|(_, p)| p.is_some());
    if all_priors {
        return Ok(Gauge::AnchorPriors);
    }
    Err(CalibError::NoGauge)
}

/// Directions in parameter space that no cable length can see: a rigid motion of the world
/// frame (when every anchor is free: anchors move with it, axes turn with it) and of the
/// platform frame (when every attachment is free; the poses absorb it).
pub(crate) fn gauge_basis(problem: &Problem, robot: &Robot) -> Option<DMatrix<f64>> {
    let layout = &problem.layout;
    let all = |locals: std::ops::Range<usize>| {
        layout
            .free
            .iter()
            .all(|f| locals.clone().all(|l| f.contains(&l)))
    };
    let mut columns: Vec<nalgebra::DVector<f64>> = Vec::new();
    let motion = |point: &dyn Fn(usize) -> nalgebra::Vector3<f64>,
                  first: usize,
                  axes: bool,
                  rotations: &[nalgebra::Vector3<f64>],
                  columns: &mut Vec<nalgebra::DVector<f64>>| {
        for d in 0..3 + rotations.len() {
            let mut col = nalgebra::DVector::zeros(layout.count);
            let mut t = nalgebra::Vector3::zeros();
            let mut w = nalgebra::Vector3::zeros();
            if d < 3 {
                t[d] = 1.0;
            } else {
                w = rotations[d - 3];
            }
            for (wi, free) in layout.free.iter().enumerate() {
                let dp = t + w.cross(&point(wi));
                for (j, &l) in free.iter().enumerate() {
                    let k = layout.start[wi] + j;
                    if (first..first + 3).contains(&l) {
                        col[k] = dp[l - first];
                    } else if axes && (l == 6 || l == 7) {
                        let (k1, k2) = robot.wires[wi].axis_frame();
                        col[k] = w.dot(if l == 6 { &k1 } else { &k2 });
                    }
                }
            }
            columns.push(col);
        }
    };
    if all(0..3) {
        let rotations = gauge_rotations(problem, robot);
        motion(
            &|wi| robot.wires[wi].anchor,
            0,
            true,
            &rotations,
            &mut columns,
        );
    }
    if all(3..6) {
        let all_turns = [
            nalgebra::Vector3::x(),
            nalgebra::Vector3::y(),
            nalgebra::Vector3::z(),
        ];
        motion(
            &|wi| robot.wires[wi].attachment,
            3,
            false,
            &all_turns,
            &mut columns,
        );
    }
    (!columns.is_empty()).then(|| DMatrix::from_columns(&columns))
}

/// The rotations of the world frame that the cable lengths cannot see: all of them if the
/// pulley axes turn along (all free) or there are no pulleys; otherwise only turns about a
/// direction every axis is parallel to (e.g. vertical axes: turning about z). A turn that
/// tilts a fixed axis changes the wrap angles, so the data see it, weakly but truly.
pub(crate) fn gauge_rotations(problem: &Problem, robot: &Robot) -> Vec<nalgebra::Vector3<f64>> {
    let axes_free = problem
        .layout
        .free
        .iter()
        .all(|f| f.contains(&6) && f.contains(&7));
    if axes_free || robot.wires.iter().all(|w| w.radius == 0.0) {
        return vec![
            nalgebra::Vector3::x(),
            nalgebra::Vector3::y(),
            nalgebra::Vector3::z(),
        ];
    }
    let e0 = robot.wires[0].axis.into_inner();
    let parallel = robot
        .wires
        .iter()
        .filter(|w| w.radius > 0.0)
        .all(|w| w.axis.cross(&e0).norm() < 1e-9);
    if parallel { vec![e0] } else { Vec::new() }
}

/// Restrict `H x = r` to the complement of the columns of `g`: the solution has no component
/// along them. (`P H P + c G Gᵀ` is regular where `H` was singular only along `G`.)
pub(crate) fn project_out(
    h: &DMatrix<f64>,
    r: &DVector<f64>,
    g: Option<&DMatrix<f64>>,
) -> (DMatrix<f64>, DVector<f64>) {
    let Some(g) = g else {
        return (h.clone(), r.clone());
    };
    let n = h.nrows();
    let gtg = g.transpose() * g;
    let Some(inv) = gtg.clone().try_inverse() else {
        return (h.clone(), r.clone());
    };
    let p = DMatrix::identity(n, n) - g * inv * g.transpose();
    let c = h.trace() / n as f64;
    (&p * h * &p + g * g.transpose() * c, &p * r)
}

/// The rigid transform of the world frame that best maps the estimated poses onto their
/// external measurements (weighted by their σ), by Gauss–Newton from the identity.
pub(crate) fn align_to_external(
    problem: &Problem,
    est: &Estimate,
    rotations: &[nalgebra::Vector3<f64>],
) -> Option<Pose> {
    let pairs: Vec<(Pose, Pose, f64, f64)> = (0..problem.samples.len())
        .filter_map(|j| {
            problem
                .external_sigma(j)
                .map(|(y, sp, so)| (est.poses[j], y, sp, so))
        })
        .collect();
    if pairs.is_empty() {
        return None;
    }
    let mut t = Pose::identity();
    for _ in 0..30 {
        let mut h = nalgebra::Matrix6::<f64>::zeros();
        let mut g = Vector6::zeros();
        for (x, y, sp, so) in &pairs {
            let q = t.transform_point(&x.position);
            let rp = (q - y.position) / *sp;
            let ro = crate::model::pose::rotation_vector(
                &(t.rotation * x.rotation * y.rotation.inverse()),
            ) / *so;
            // d(R x + t)/d[δt; δo] = [I, −[R x]×]; the orientation residual moves one to one.
            let rx = t.rotation * x.position;
            let skew = rx.cross_matrix();
            let mut jp = nalgebra::Matrix3x6::<f64>::zeros();
            jp.fixed_view_mut::<3, 3>(0, 0)
                .copy_from(&nalgebra::Matrix3::identity());
            jp.fixed_view_mut::<3, 3>(0, 3).copy_from(&(-skew));
            let jp = jp / *sp;
            let mut jo = nalgebra::Matrix3x6::<f64>::zeros();
            jo.fixed_view_mut::<3, 3>(0, 3)
                .copy_from(&(nalgebra::Matrix3::identity() / *so));
            h += jp.transpose() * jp + jo.transpose() * jo;
            g += jp.transpose() * rp + jo.transpose() * ro;
        }
        // Only translations and the invisible turns are the frame's to choose.
        let mut basis = DMatrix::<f64>::zeros(6, 3 + rotations.len());
        for d in 0..3 {
            basis[(d, d)] = 1.0;
        }
        for (k, u) in rotations.iter().enumerate() {
            for d in 0..3 {
                basis[(3 + d, 3 + k)] = u[d];
            }
        }
        let hd = DMatrix::from_column_slice(6, 6, h.as_slice());
        let gd = DVector::from_column_slice(g.as_slice());
        let y = -(basis.transpose() * &hd * &basis)
            .cholesky()?
            .solve(&(basis.transpose() * gd));
        let step = &basis * y;
        let dp = nalgebra::Vector3::new(step[0], step[1], step[2]);
        let dor = nalgebra::Vector3::new(step[3], step[4], step[5]);
        // Left-perturb the transform: rotation about the world origin, then translation.
        let turn = nalgebra::Rotation3::new(dor);
        t = Pose {
            position: turn * t.position + dp,
            rotation: turn * t.rotation,
        };
        if step.norm() < 1e-14 {
            break;
        }
    }
    Some(t)
}
