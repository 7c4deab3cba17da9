//! The wrench-feasible workspace: every feasible cell really holds the weight with the margin,
//! the views and figures agree with the cells, and impossible requests are errors.

use crate::common::shipped_profile;
use nalgebra::Vector3;
use wirecal::model::workspace::{
    Checker, GridOptions, Rejection, WorkspaceError, default_clearance, margin_limits, sample_grid,
};
use wirecal::model::{Pose, TensionRange};

#[test]
fn feasible_cells_hold_the_weight_with_the_margin() {
    let robot = shipped_profile("lab-8x4m").robot;
    let options = GridOptions {
        cells: 12,
        margin: 100.0,
        ..GridOptions::default()
    };
    let ws = sample_grid(&robot, &options).unwrap();
    assert!(ws.feasible_count() > 10, "{}", ws.feasible_count());
    assert!(ws.share() > 0.0 && ws.share() < 1.0);
    let (lo, hi) = ws.bounding_box().unwrap();
    assert!(lo.x >= ws.region.0.x - 1e-12 && hi.z <= ws.region.1.z + 1e-12);
    let cell_volume = ws.cell.x * ws.cell.y * ws.cell.z;
    assert!((ws.volume() - ws.feasible_count() as f64 * cell_volume).abs() < 1e-12);
    // Re-check every feasible cell with an independent checker: tensions at least the
    // margin inside the limits.
    let mut checker = Checker::new(&robot, 100.0, default_clearance(&robot)).unwrap();
    for p in ws.points() {
        let d = checker
            .check(&robot, &Pose::new(p, Vector3::zeros()))
            .unwrap();
        for (t, w) in d.tensions.iter().zip(&robot.wires) {
            assert!(*t >= w.tension.min + 100.0 - 1e-6 && *t <= w.tension.max - 100.0 + 1e-6);
        }
    }
    // The centre of the frame is in; the views show as many rows as cells up the axis.
    assert!(ws.top_view().contains('#'));
    assert_eq!(ws.side_view().lines().count(), ws.dims[2]);
    assert_eq!(
        ws.top_view().lines().next().unwrap().chars().count(),
        ws.dims[0]
    );
    let summary = ws.summary();
    assert!(
        summary.contains("top view") && summary.contains("side view"),
        "{summary}"
    );
}

#[test]
fn a_larger_margin_shrinks_the_workspace() {
    let robot = shipped_profile("lab-8x4m").robot;
    let at = |margin| {
        sample_grid(
            &robot,
            &GridOptions {
                cells: 10,
                margin,
                ..GridOptions::default()
            },
        )
        .unwrap()
        .feasible_count()
    };
    let (a, b) = (at(0.0), at(400.0));
    assert!(b < a, "{b} ≥ {a}");
}

#[test]
fn poses_near_a_pulley_are_rejected() {
    let robot = shipped_profile("lab-8x4m").robot;
    let mut checker = Checker::new(&robot, 0.0, 0.3).unwrap();
    // The platform's corner w5 attaches to, 0.1 m from its pulley.
    let w5 = &robot.wires[4];
    let p = w5.anchor - w5.attachment + Vector3::new(-0.1, 0.0, 0.0);
    let e = checker
        .check(&robot, &Pose::new(p, Vector3::zeros()))
        .unwrap_err();
    assert!(
        matches!(e, Rejection::NearPulley { .. } | Rejection::Singular(_)),
        "{e}"
    );
}

#[test]
fn impossible_limits_and_margins_are_errors() {
    let mut robot = shipped_profile("lab-8x4m").robot;
    let e = margin_limits(&robot, 800.0).unwrap_err();
    assert!(matches!(e, WorkspaceError::MarginTooLarge { .. }));
    assert!(e.to_string().contains("w1"), "{e}");
    robot.platform.mass = 500.0;
    for w in &mut robot.wires {
        w.tension = TensionRange {
            min: 10.0,
            max: 100.0,
        };
    }
    let ws = sample_grid(
        &robot,
        &GridOptions {
            cells: 8,
            ..GridOptions::default()
        },
    )
    .unwrap();
    assert_eq!(ws.feasible_count(), 0);
    assert!(ws.bounding_box().is_none());
}

#[test]
fn poses_outside_the_frame_are_rejected_and_plans_stay_inside() {
    let profile = shipped_profile("lab-8x4m");
    let robot = &profile.robot;
    let mut checker = Checker::new(robot, 0.0, 0.1).unwrap();
    // Centred in y and z, but with its corners past the frame's x = 2 m posts.
    let e = checker
        .check(
            robot,
            &Pose::new(Vector3::new(1.95, 0.0, 1.3), Vector3::zeros()),
        )
        .unwrap_err();
    assert!(matches!(e, Rejection::OutsideFrame { .. }), "{e}");
    assert!(e.to_string().contains("leaves the frame"), "{e}");
    // Every candidate a plan draws keeps its attachments inside the frame.
    let layout = wirecal::calib::Layout::parse("anchors", robot).unwrap();
    let options = wirecal::calib::plan::PlanOptions {
        candidates: 200,
        pose_sigma: Some((1e-3, 1e-3)),
        ..Default::default()
    };
    let (candidates, _) =
        wirecal::calib::plan::draw_candidates(&profile, &layout, &options).unwrap();
    let (lo, hi) = robot.anchor_bounds();
    for c in &candidates {
        for w in &robot.wires {
            let b = c.pose.transform_point(&w.attachment);
            assert!((0..3).all(|d| b[d] > lo[d] && b[d] < hi[d]), "{b}");
        }
    }
}
