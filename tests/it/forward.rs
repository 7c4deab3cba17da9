//! Forward kinematics: IK → FK round trips over the workspace of every shipped profile, and
//! the errors for inputs that cannot be solved.

use crate::common::{Rng, SHIPPED, shipped_profile, workspace_region};
use nalgebra::Vector6;
use wirecal::model::{ForwardError, ForwardOptions, Pose, cable_lengths, forward_kinematics};

fn pose_error(a: &Pose, b: &Pose) -> (f64, f64) {
    let d = a.difference(b);
    (
        Vector6::new(d[0], d[1], d[2], 0.0, 0.0, 0.0).norm(),
        Vector6::new(0.0, 0.0, 0.0, d[3], d[4], d[5]).norm(),
    )
}

#[test]
fn ik_then_fk_recovers_the_pose_over_each_workspace() {
    let opts = ForwardOptions::default();
    for name in SHIPPED {
        let profile = shipped_profile(name);
        let robot = &profile.robot;
        let (centre, half, max_angle) = workspace_region(name);
        let mut rng = Rng::new(11);
        let mut worst = (0.0f64, 0.0f64);
        for trial in 0..400 {
            let truth = rng.pose(centre, half, max_angle);
            let lengths = cable_lengths(robot, &truth).unwrap();
            let sol = forward_kinematics(robot, &lengths, None, &opts).unwrap();
            assert!(sol.converged, "{name} trial {trial}: not converged");
            let (dp, dr) = pose_error(&truth, &sol.pose);
            assert!(
                dp < 1e-9 && dr < 1e-9,
                "{name} trial {trial}: pose off by {dp:e} m, {dr:e} rad from the centre start"
            );
            worst = (worst.0.max(dp), worst.1.max(dr));
            assert!(sol.residuals.iter().all(|r| r.abs() < 1e-9));
        }
        eprintln!(
            "{name}: worst IK→FK error {:e} m, {:e} rad",
            worst.0, worst.1
        );
    }
}

#[test]
fn warm_start_converges_in_few_iterations() {
    let profile = shipped_profile("lab-8x4m");
    let robot = &profile.robot;
    let mut rng = Rng::new(12);
    let (centre, half, max_angle) = workspace_region("lab-8x4m");
    for _ in 0..100 {
        let truth = rng.pose(centre, half, max_angle);
        // 1 cm and 10 mrad off on every axis: where the last known pose would be.
        let near = truth.perturbed(&Vector6::repeat(0.01));
        let lengths = cable_lengths(robot, &truth).unwrap();
        let sol =
            forward_kinematics(robot, &lengths, Some(&near), &ForwardOptions::default()).unwrap();
        assert!(sol.converged);
        assert!(sol.iterations <= 8, "{} iterations", sol.iterations);
        let (dp, dr) = pose_error(&truth, &sol.pose);
        assert!(dp < 1e-9 && dr < 1e-9);
    }
}

#[test]
fn noisy_lengths_give_the_least_squares_pose_and_its_residuals() {
    let profile = shipped_profile("lab-8x4m");
    let robot = &profile.robot;
    let truth = Pose::from_array([0.3, -0.2, 1.2, 0.05, -0.02, 0.1]);
    let mut lengths = cable_lengths(robot, &truth).unwrap();
    let mut rng = Rng::new(13);
    for s in &mut lengths {
        *s += rng.range(-1e-3, 1e-3);
    }
    let sol = forward_kinematics(robot, &lengths, None, &ForwardOptions::default()).unwrap();
    assert!(sol.converged);
    let (dp, _) = pose_error(&truth, &sol.pose);
    assert!(dp < 5e-3, "pose off by {dp} m with 1 mm noise");
    // At the least-squares optimum the residuals are orthogonal to the Jacobian's columns.
    let ks = wirecal::model::inverse_kinematics(robot, &sol.pose).unwrap();
    let j = wirecal::model::jacobian(&ks);
    let r = nalgebra::DVector::from_vec(sol.residuals.clone());
    let g = j.transpose() * r;
    assert!(g.norm() < 1e-10, "gradient {g}");
    assert!(sol.rms_residual() > 1e-5);
}

#[test]
fn bad_inputs_are_clear_errors() {
    let profile = shipped_profile("lab-8x4m");
    let robot = &profile.robot;
    let opts = ForwardOptions::default();
    assert_eq!(
        forward_kinematics(robot, &[1.0; 7], None, &opts).unwrap_err(),
        ForwardError::LengthCount {
            expected: 8,
            got: 7
        }
    );
    let mut l = vec![2.0; 8];
    l[3] = f64::NAN;
    assert_eq!(
        forward_kinematics(robot, &l, None, &opts).unwrap_err(),
        ForwardError::NonFinite { index: 4 }
    );
    let mut small = robot.clone();
    small.wires.truncate(5);
    let err = forward_kinematics(&small, &[2.0; 5], None, &opts).unwrap_err();
    assert_eq!(err, ForwardError::UnderConstrained { wires: 5 });
    assert!(err.to_string().contains("at least 6"));
}

#[test]
fn inconsistent_lengths_do_not_pretend_to_converge_exactly() {
    // Lengths no pose can produce: every cable 10 m in a 4 m frame.
    let profile = shipped_profile("lab-8x4m");
    let sol =
        forward_kinematics(&profile.robot, &[10.0; 8], None, &ForwardOptions::default()).unwrap();
    assert!(sol.rms_residual() > 1.0, "residual {}", sol.rms_residual());
}
