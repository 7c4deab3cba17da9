//! Inverse kinematics, Jacobian, Jacobian rate and parameter sensitivities, checked against
//! hand-computed geometry and central finite differences over thousands of random geometries.

use std::f64::consts::PI;

use crate::common::{Rng, random_geometry, wire};
use nalgebra::{Rotation3, Unit, Vector3, Vector6};
use wirecal::model::{
    self, Pose, Robot, Singularity, Wire, wire_kinematics, wire_sensitivity, wire_state,
};

const TRIALS: usize = 3000;

fn length(w: &Wire, pose: &Pose) -> f64 {
    wire_kinematics(w, pose).unwrap().state.length
}

/// Relative error below 1e-6, or absolute below 1e-9 where the derivative is near zero.
fn assert_close(analytic: f64, numeric: f64, what: &str) {
    let err = (analytic - numeric).abs();
    assert!(
        err < 1e-9 || err < 1e-6 * numeric.abs().max(analytic.abs()),
        "{what}: analytic {analytic:e} vs finite difference {numeric:e} (error {err:e})"
    );
}

fn central(f: impl Fn(f64) -> f64, h: f64) -> f64 {
    (f(h) - f(-h)) / (2.0 * h)
}

#[test]
fn point_anchor_is_the_straight_line() {
    let mut rng = Rng::new(1);
    for _ in 0..TRIALS {
        let (w, pose) = random_geometry(&mut rng, true);
        let k = wire_kinematics(&w, &pose).unwrap();
        let b = pose.transform_point(&w.attachment);
        let straight = (b - w.anchor).norm();
        assert!((k.state.length - straight).abs() < 1e-12 * straight.max(1.0));
        assert_eq!(k.state.length, k.state.free_length);
        // The lean paths skip the wrap angle of a point anchor (0 × δ adds nothing): the
        // same length to the bit. The state still carries δ for the radius sensitivity.
        let g = Vector3::new(0.0, 0.0, -9.81);
        let lean = model::reading_length(&w, &pose, None, &g).unwrap();
        assert_eq!(lean.to_bits(), k.state.free_length.to_bits());
        let (placed, _) = model::pose_reading(&w, &pose, None, &g).unwrap();
        assert_eq!(placed.to_bits(), k.state.free_length.to_bits());
        assert!((0.0..2.0 * PI).contains(&k.state.wrap), "{}", k.state.wrap);
        assert!((k.state.tangent - w.anchor).norm() == 0.0);
        assert!((k.state.direction - (b - w.anchor) / straight).norm() < 1e-14);
    }
}

#[test]
fn pulley_geometry_by_hand() {
    // Vertical axis at the origin, pulley radius 1, platform point 3 m out and 3 m down.
    let w = wire(
        Vector3::zeros(),
        Unit::new_normalize(Vector3::z()),
        1.0,
        Vector3::zeros(),
    );
    let s = wire_state(&w, &Vector3::new(3.0, 0.0, -3.0)).unwrap();
    // Pulley centre C = (1, 0, 0); C→B = (2, 0, -3), c = √13, free length √(13 − 1) = √12.
    assert!((s.free_length - 12f64.sqrt()).abs() < 1e-14);
    // φ = atan2(-3, 2) + acos(1/√13); wrap δ = π − φ, more than 90° since the cable turns down.
    let phi = (-3f64).atan2(2.0) + (1.0 / 13f64.sqrt()).acos();
    assert!((s.wrap - (PI - phi)).abs() < 1e-14);
    assert!(s.wrap > PI / 2.0);
    assert!((s.length - (s.wrap + 12f64.sqrt())).abs() < 1e-14);
    assert!(s.swivel(&w).abs() < 1e-15);
    // The tangent point lies on the pulley circle and the free segment is tangent there.
    let c = Vector3::new(1.0, 0.0, 0.0);
    assert!(((s.tangent - c).norm() - 1.0).abs() < 1e-14);
    assert!((s.tangent - c).dot(&s.direction).abs() < 1e-14);
    // Swivel: the same point turned 90° about the axis.
    let s90 = wire_state(&w, &Vector3::new(0.0, 3.0, -3.0)).unwrap();
    assert!((s90.swivel(&w) - PI / 2.0).abs() < 1e-14);
    assert!((s90.length - s.length).abs() < 1e-14);
}

#[test]
fn wrap_angle_can_exceed_half_a_turn() {
    // The cable arrives upwards and leaves almost straight back down, under the anchor.
    let w = wire(
        Vector3::zeros(),
        Unit::new_normalize(Vector3::z()),
        0.5,
        Vector3::zeros(),
    );
    let s = wire_state(&w, &Vector3::new(0.6, 0.0, -5.0)).unwrap();
    assert!(s.wrap > PI, "wrap {} should exceed π", s.wrap);
    let centre = Vector3::new(0.5, 0.0, 0.0);
    assert!(((s.tangent - centre).norm() - 0.5).abs() < 1e-14);
    assert!((s.tangent - centre).dot(&s.direction).abs() < 1e-13);
}

#[test]
fn free_length_identity_from_the_papers_triangles() {
    // l² = |L|² − 2 r ρ (DESIGN.md §2: the identity that follows from eq. 23).
    let mut rng = Rng::new(2);
    for _ in 0..TRIALS {
        let (w, pose) = random_geometry(&mut rng, false);
        let s = wire_kinematics(&w, &pose).unwrap().state;
        let b = pose.transform_point(&w.attachment);
        let big_l = b - w.anchor;
        let rho = (big_l - w.axis.as_ref() * w.axis.dot(&big_l)).norm();
        let lhs = s.free_length.powi(2);
        let rhs = big_l.norm_squared() - 2.0 * w.radius * rho;
        assert!((lhs - rhs).abs() < 1e-10 * rhs.abs().max(1.0));
        assert!((0.0..2.0 * PI).contains(&s.wrap));
        assert!((s.direction.norm() - 1.0).abs() < 1e-12);
    }
}

#[test]
fn singular_geometry_is_a_typed_error() {
    let w = wire(
        Vector3::zeros(),
        Unit::new_normalize(Vector3::z()),
        0.1,
        Vector3::zeros(),
    );
    assert_eq!(
        wire_state(&w, &Vector3::new(0.0, 0.0, -2.0)),
        Err(Singularity::OnSwivelAxis)
    );
    // Inside the pulley circle: centre at (0.1, 0, 0), point 0.05 from it.
    assert_eq!(
        wire_state(&w, &Vector3::new(0.15, 0.0, 0.0)),
        Err(Singularity::InsidePulley)
    );
    // A point anchor has no swivel to lose: on its axis it is still a straight line.
    let point = wire(
        Vector3::zeros(),
        Unit::new_normalize(Vector3::z()),
        0.0,
        Vector3::zeros(),
    );
    let s = wire_state(&point, &Vector3::new(0.0, 0.0, -2.0)).unwrap();
    assert!((s.length - 2.0).abs() < 1e-15);
    assert_eq!(
        wire_state(&point, &Vector3::zeros()),
        Err(Singularity::InsidePulley)
    );
    // Robot level: the error names the wire.
    let robot = Robot {
        platform: wirecal::model::Platform {
            mass: 1.0,
            center_of_mass: Vector3::zeros(),
            gravity: Vector3::new(0.0, 0.0, -9.81),
        },
        wires: vec![Wire {
            name: "w7".into(),
            ..w.clone()
        }],
    };
    let err = model::inverse_kinematics(
        &robot,
        &Pose::new(Vector3::new(0.0, 0.0, -2.0), Vector3::zeros()),
    )
    .unwrap_err();
    assert!(err.to_string().contains("w7"), "{err}");
    assert!(err.to_string().contains("swivel axis"), "{err}");
}

/// Placing a pose and pricing residuals evaluate only the length (and the Jacobian row):
/// they must give what the full inverse kinematics and the reading model give, to the bit,
/// or the stages would drift from the covariance and the joint stage.
#[test]
fn the_lean_reading_paths_agree_with_the_full_model_to_the_bit() {
    let mut rng = Rng::new(16);
    let g = Vector3::new(0.0, 0.0, -9.81);
    for trial in 0..TRIALS {
        let (w, pose) = random_geometry(&mut rng, trial % 5 == 0);
        let k = wire_kinematics(&w, &pose).unwrap();
        let full = model::wire_reading(&w, &pose, None, &g).unwrap();
        let (length, row) = model::pose_reading(&w, &pose, None, &g).unwrap();
        let tag = format!("trial {trial}");
        assert_eq!(length.to_bits(), k.state.length.to_bits(), "{tag}");
        assert_eq!(full.length.to_bits(), length.to_bits(), "{tag}");
        assert_eq!(
            model::reading_length(&w, &pose, None, &g)
                .unwrap()
                .to_bits(),
            length.to_bits(),
            "{tag}"
        );
        let bits = |v: Vector6<f64>| v.map(f64::to_bits);
        assert_eq!(bits(row), bits(k.jacobian_row()), "{tag}");
        assert_eq!(bits(row), bits(full.sensitivity.pose), "{tag}");
    }
}

#[test]
fn sensitivities_match_central_differences() {
    let mut rng = Rng::new(3);
    let h = 1e-5;
    for trial in 0..TRIALS {
        let (w, pose) = random_geometry(&mut rng, trial % 5 == 0);
        let k = wire_kinematics(&w, &pose).unwrap();
        let sens = wire_sensitivity(&w, &pose, &k);
        let tag = format!("trial {trial}");
        for i in 0..6 {
            let num = central(
                |t| {
                    let mut d = Vector6::zeros();
                    d[i] = t;
                    length(&w, &pose.perturbed(&d))
                },
                h,
            );
            assert_close(sens.pose[i], num, &format!("{tag}: ∂s/∂pose[{i}]"));
        }
        for i in 0..3 {
            let num = central(
                |t| {
                    let mut v = w.clone();
                    v.anchor[i] += t;
                    length(&v, &pose)
                },
                h,
            );
            assert_close(sens.anchor[i], num, &format!("{tag}: ∂s/∂anchor[{i}]"));
            let num = central(
                |t| {
                    let mut v = w.clone();
                    v.attachment[i] += t;
                    length(&v, &pose)
                },
                h,
            );
            assert_close(
                sens.attachment[i],
                num,
                &format!("{tag}: ∂s/∂attachment[{i}]"),
            );
        }
        let (k1, k2) = w.axis_frame();
        for (i, k) in [k1, k2].iter().enumerate() {
            let num = central(
                |t| {
                    let mut v = w.clone();
                    v.axis = Unit::new_normalize(Rotation3::new(k * t) * w.axis.as_ref());
                    length(&v, &pose)
                },
                h,
            );
            assert_close(sens.tilt[i], num, &format!("{tag}: ∂s/∂tilt[{i}]"));
        }
        if w.radius > 0.0 {
            let num = central(
                |t| {
                    let mut v = w.clone();
                    v.radius += t;
                    length(&v, &pose)
                },
                h,
            );
            assert_close(sens.radius, num, &format!("{tag}: ∂s/∂radius"));
        }
        assert_eq!(sens.offset, 1.0);
    }
}

#[test]
fn jacobian_predicts_length_rates() {
    let mut rng = Rng::new(4);
    let dt = 1e-5;
    for trial in 0..TRIALS {
        let (w, pose) = random_geometry(&mut rng, trial % 4 == 0);
        let k = wire_kinematics(&w, &pose).unwrap();
        let twist = Vector6::from_iterator((0..6).map(|_| rng.range(-1.0, 1.0)));
        let num = central(|t| length(&w, &pose.perturbed(&(twist * t))), dt);
        assert_close(
            k.jacobian_row().dot(&twist),
            num,
            &format!("trial {trial}: J t"),
        );
    }
}

#[test]
fn jacobian_rate_matches_finite_difference_of_the_jacobian() {
    let mut rng = Rng::new(5);
    let dt = 1e-5;
    for trial in 0..TRIALS {
        let (w, pose) = random_geometry(&mut rng, trial % 4 == 0);
        let robot = Robot {
            platform: wirecal::model::Platform {
                mass: 1.0,
                center_of_mass: Vector3::zeros(),
                gravity: Vector3::new(0.0, 0.0, -9.81),
            },
            wires: vec![w.clone()],
        };
        let twist = Vector6::from_iterator((0..6).map(|_| rng.range(-1.0, 1.0)));
        let ks = model::inverse_kinematics(&robot, &pose).unwrap();
        let jd = model::jacobian_rate(&robot, &ks, &twist);
        let row_at = |t: f64| {
            model::jacobian(
                &model::inverse_kinematics(&robot, &pose.perturbed(&(twist * t))).unwrap(),
            )
        };
        let num = (row_at(dt) - row_at(-dt)) / (2.0 * dt);
        for c in 0..6 {
            assert_close(jd[(0, c)], num[(0, c)], &format!("trial {trial}: J̇[{c}]"));
        }
    }
}

#[test]
fn jacobian_of_a_shipped_robot_has_full_rank_in_its_workspace() {
    for name in crate::common::SHIPPED {
        let profile = crate::common::shipped_profile(name);
        let (c, _, _) = crate::common::workspace_region(name);
        let ks =
            model::inverse_kinematics(&profile.robot, &Pose::new(c, Vector3::zeros())).unwrap();
        let j = model::jacobian(&ks);
        let sv = j.singular_values();
        assert!(sv.min() > 1e-3 * sv.max(), "{name}: singular values {sv}");
    }
}
