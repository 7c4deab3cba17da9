//! Elastic cables: readings taken under tension on cables with a finite `EA`. Ignoring the
//! stretch biases the anchors; the correction removes the bias.

use crate::common::shipped_profile;
use nalgebra::Vector3;
use wirecal::calib::Options;
use wirecal::calib::stretch::{correct_samples, geometric_reading};
use wirecal::calib::synth;
use wirecal::calib::{Layout, Loss, PoseSigma, Problem, Stage, solve};
use wirecal::model::statics::{TensionSolver, platform_wrench};
use wirecal::model::{ExternalPose, Sample};
use wirecal::model::{Pose, inverse_kinematics, jacobian};
use wirecal::profile::Profile;
use wirecal::rng::Rng;

const EA: f64 = 1.0e5;

fn truth() -> Profile {
    let mut p = shipped_profile("lab-8x4m");
    p.robot.platform.mass = 40.0;
    for w in &mut p.robot.wires {
        w.stiffness = Some(EA);
        w.offset = 0.05;
    }
    p
}

/// Readings as an encoder gives them (paid-out, unstretched cable plus offset), with the
/// tensions that hold the platform and an accurate external pose.
fn samples(truth: &Profile) -> Vec<Sample> {
    let robot = &truth.robot;
    let mut rng = Rng::new(9);
    let poses = synth::poses_in_box(
        robot,
        Vector3::new(0.0, 0.0, 1.3),
        Vector3::new(1.0, 0.8, 0.5),
        0.2,
        40,
        &mut rng,
    );
    let mut solver = TensionSolver::new(robot).unwrap();
    poses
        .iter()
        .enumerate()
        .filter_map(|(j, pose)| {
            let ks = inverse_kinematics(robot, pose).unwrap();
            // Poses the wires cannot hold are not held.
            let t = solver
                .solve(&jacobian(&ks), &platform_wrench(robot, pose, None))
                .ok()?
                .tensions;
            let readings = ks
                .iter()
                .zip(&robot.wires)
                .zip(&t)
                .map(|((k, w), t)| w.unstretched_length(k.state.length, *t) + w.offset)
                .collect();
            Some(Sample {
                id: format!("p{j}"),
                readings,
                tensions: Some(t),
                external: Some(ExternalPose {
                    pose: *pose,
                    sigma_position: None,
                    sigma_orientation: None,
                }),
            })
        })
        .collect()
}

/// Calibrate from `samples` with a nominal that knows the cables' `ea` or not; the problem
/// builder corrects the readings for stretch exactly when it does.
fn anchor_error(truth: &Profile, samples: Vec<Sample>, ea_known: bool) -> f64 {
    // The nominal guess: truth with anchors moved by 2 cm.
    let mut nominal = truth.clone();
    let mut rng = Rng::new(4);
    for w in &mut nominal.robot.wires {
        w.anchor += Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 0.02;
        if !ea_known {
            w.stiffness = None;
        }
    }
    let layout = Layout::parse("anchors", &nominal.robot).unwrap();
    let problem = Problem::builder(&nominal)
        .samples(samples)
        .free(layout)
        .pose_sigma(PoseSigma::new(1e-4, 1e-4).unwrap())
        .loss(Loss::None)
        .build()
        .unwrap();
    let options = Options::default().stages(vec![Stage::Joint]);
    let cal = solve(&problem, &options, &mut |_| {}).unwrap();
    let sq: f64 = cal
        .estimate
        .robot
        .wires
        .iter()
        .zip(&truth.robot.wires)
        .map(|(a, b)| (a.anchor - b.anchor).norm_squared())
        .sum();
    (sq / (3.0 * truth.robot.wire_count() as f64)).sqrt()
}

#[test]
fn ignoring_stretch_biases_the_anchors_and_the_correction_removes_it() {
    let truth = truth();
    let raw = samples(&truth);
    let n = raw.len();
    assert!(n >= 20, "only {n} holdable poses");
    assert_eq!(correct_samples(&truth.robot, &mut raw.clone()), n);
    let biased = anchor_error(&truth, raw.clone(), false);
    let fixed = anchor_error(&truth, raw, true);
    eprintln!("anchor error rms: ignoring stretch {biased:.3e} m, corrected {fixed:.3e} m");
    assert!(
        biased > 1e-3,
        "stretch should bias the anchors by mm: {biased}"
    );
    assert!(
        fixed < 1e-5,
        "corrected anchors should match the truth: {fixed}"
    );
}

#[test]
fn geometric_reading_inverts_the_unstretched_length() {
    let truth = truth();
    let w = &truth.robot.wires[0];
    let (s, t) = (3.2, 400.0);
    let m = w.unstretched_length(s, t) + w.offset;
    assert!((geometric_reading(w, m, t) - (s + w.offset)).abs() < 1e-12);
    let mut rigid = w.clone();
    rigid.stiffness = None;
    assert_eq!(geometric_reading(&rigid, m, t), m);
    assert_eq!(rigid.unstretched_length(s, t), s);
}

#[test]
fn gravity_and_ea_round_trip_through_the_profile_and_are_validated() {
    let mut p = truth();
    p.robot.platform.gravity = Vector3::new(0.0, 0.3, -9.8);
    let text = p.to_yaml();
    assert!(text.contains("gravity: [0.0, 0.3, -9.8]") && text.contains("ea: 100000.0"));
    let back = Profile::parse(&text, "p.yaml").unwrap();
    assert_eq!(back, p);
    // Standard gravity is the default and is not written.
    let lab = shipped_profile("lab-8x4m");
    assert_eq!(lab.robot.platform.gravity, Vector3::new(0.0, 0.0, -9.81));
    assert!(!lab.to_yaml().contains("gravity"));
    let bad = text.replacen("ea: 100000.0", "ea: -5.0", 1);
    let e = Profile::parse(&bad, "p.yaml").unwrap_err().to_string();
    assert!(
        e.contains("p.yaml:") && e.contains("must be positive"),
        "{e}"
    );
    let bad = text.replace("gravity: [0.0, 0.3, -9.8]", "gravity: [0.0, 0.3]");
    let e = Profile::parse(&bad, "p.yaml").unwrap_err().to_string();
    assert!(e.contains("expected 3 numbers"), "{e}");
    let _ = Pose::identity();
}

#[test]
fn calibrate_command_corrects_samples_that_carry_tensions() {
    let truth = truth();
    let raw = samples(&truth);
    let dir = std::env::temp_dir().join(format!("wirecal-stretch-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mut nominal = truth.clone();
    for w in &mut nominal.robot.wires {
        w.anchor += Vector3::new(0.01, -0.01, 0.005);
    }
    let profile = dir.join("nominal.yaml");
    nominal.save(&profile).unwrap();
    let csv = dir.join("samples.csv");
    std::fs::write(&csv, wirecal::calib::samples::write_csv(&raw, 8)).unwrap();
    let out = dir.join("calibrated.yaml");
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_wirecal"))
        .args([
            "calibrate",
            "--profile",
            profile.to_str().unwrap(),
            "--samples",
            csv.to_str().unwrap(),
            "--stages",
            "joint",
            "--free",
            "anchors",
            "--pose-sigma",
            "0.0001,0.0001",
            "--out",
            out.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let cal = Profile::load(&out).unwrap();
    for (a, b) in cal.robot.wires.iter().zip(&truth.robot.wires) {
        assert!(
            (a.anchor - b.anchor).norm() < 1e-6,
            "{}: {}",
            a.name,
            (a.anchor - b.anchor).norm()
        );
    }
    std::fs::remove_dir_all(&dir).ok();
}
