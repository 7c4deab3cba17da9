//! Reproduce the reference paper's section 5 example on the 8-wire, 100 m agricultural robot:
//! 20 poses near the middle of the workspace, nominal anchors about 4 m off (2-norm over all
//! anchors), exact cable lengths.

mod common;

use common::shipped_profile;
use nalgebra::Vector3;
use wirecal::calib::stage::Options;
use wirecal::calib::synth::{self, Noise};
use wirecal::calib::{Layout, Loss, Problem, Stage, calibrate};
use wirecal::model::Robot;
use wirecal::profile::Profile;
use wirecal::rng::Rng;

struct Scenario {
    truth: Robot,
    nominal: Profile,
    samples: Vec<wirecal::calib::Sample>,
}

/// `pose_error`: half-width of the uniform error on each coordinate of each measured position.
fn scenario(pose_error: f64, seed: u64) -> Scenario {
    let truth_profile = shipped_profile("agri-8x100m");
    let truth = truth_profile.robot.clone();
    let mut rng = Rng::new(seed);
    // Nominal anchors: the truth displaced so that the whole 24-vector of errors has norm 4 m.
    let mut d: Vec<Vector3<f64>> = (0..8)
        .map(|_| Vector3::new(rng.normal(), rng.normal(), rng.normal()))
        .collect();
    let norm = d.iter().map(|v| v.norm_squared()).sum::<f64>().sqrt();
    d.iter_mut().for_each(|v| *v *= 4.0 / norm);
    let mut nominal = truth_profile.clone();
    for (w, dv) in nominal.robot.wires.iter_mut().zip(&d) {
        w.anchor += dv;
    }
    let poses = synth::poses_in_box(
        &truth,
        Vector3::new(0.0, 0.0, 12.5),
        Vector3::new(10.0, 10.0, 5.0),
        0.1,
        20,
        &mut rng,
    );
    let noise = Noise {
        reading: 0.0,
        external: Some((0.0, 0.0)),
    };
    let samples = poses
        .iter()
        .enumerate()
        .map(|(j, p)| {
            let mut s = synth::sample(&truth, &format!("p{}", j + 1), p, &noise, &mut rng).unwrap();
            if let Some(e) = &mut s.external {
                e.pose.position += Vector3::new(
                    rng.uniform(-pose_error, pose_error),
                    rng.uniform(-pose_error, pose_error),
                    rng.uniform(-pose_error, pose_error),
                );
            }
            s
        })
        .collect();
    Scenario {
        truth,
        nominal,
        samples,
    }
}

fn anchor_error(truth: &Robot, est: &Robot) -> f64 {
    truth
        .wires
        .iter()
        .zip(&est.wires)
        .map(|(a, b)| (a.anchor - b.anchor).norm_squared())
        .sum::<f64>()
        .sqrt()
}

fn run(s: &Scenario, stages: &[Stage], pose_sigma: (f64, f64)) -> wirecal::calib::Calibration {
    let layout = Layout::parse("anchors", &s.nominal.robot).unwrap();
    let problem = Problem::new(
        &s.nominal,
        layout,
        s.samples.clone(),
        pose_sigma,
        Loss::None,
    );
    let options = Options {
        stages: stages.to_vec(),
        ..Options::default()
    };
    calibrate(problem, Vec::new(), &options, &mut |_| {}).unwrap()
}

#[test]
fn explicit_converges_exactly_without_pose_errors() {
    let s = scenario(0.0, 1);
    assert!((anchor_error(&s.truth, &s.nominal.robot) - 4.0).abs() < 1e-9);
    let cal = run(&s, &[Stage::Explicit], (0.01, 0.001));
    let err = anchor_error(&s.truth, &cal.estimate.robot);
    let iterations = cal.report.stages[0].iterations.len();
    eprintln!("explicit, exact poses: anchor error {err:e} m after {iterations} iterations");
    assert!(err < 1e-9, "anchor error {err}");
    assert!(iterations <= 8, "{iterations} iterations");
}

fn aligned_anchor_error(truth: &Robot, est: &Robot) -> f64 {
    // Best rigid alignment of the estimated anchors onto the true ones (Kabsch).
    let n = truth.wires.len() as f64;
    let ct: Vector3<f64> = truth.wires.iter().map(|w| w.anchor).sum::<Vector3<f64>>() / n;
    let ce: Vector3<f64> = est.wires.iter().map(|w| w.anchor).sum::<Vector3<f64>>() / n;
    let mut h = nalgebra::Matrix3::zeros();
    for (t, e) in truth.wires.iter().zip(&est.wires) {
        h += (e.anchor - ce) * (t.anchor - ct).transpose();
    }
    let svd = h.svd(true, true);
    let (u, vt) = (svd.u.unwrap(), svd.v_t.unwrap());
    let mut d = nalgebra::Matrix3::identity();
    if (vt.transpose() * u.transpose()).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    let r = vt.transpose() * d * u.transpose();
    truth
        .wires
        .iter()
        .zip(&est.wires)
        .map(|(t, e)| (r * (e.anchor - ce) + ct - t.anchor).norm_squared())
        .sum::<f64>()
        .sqrt()
}

#[test]
fn staged_calibration_with_pose_errors() {
    for (reading, a) in [("per pose", 0.04), ("whole vector", 0.04 / 20f64.sqrt())] {
        for seed in [2, 3, 4] {
            let s = scenario(a, seed);
            let all = [Stage::Explicit, Stage::Pose, Stage::Loop, Stage::Joint];
            for k in 1..=4 {
                let mut o = Options::default();
                let layout = Layout::parse("anchors", &s.nominal.robot).unwrap();
                let problem = Problem::new(
                    &s.nominal,
                    layout,
                    s.samples.clone(),
                    (a / 3f64.sqrt(), 1e-6),
                    Loss::None,
                );
                o.stages = all[..k].to_vec();
                let cal = calibrate(problem, Vec::new(), &o, &mut |_| {}).unwrap();
                let st = cal.report.stages.last().unwrap();
                let last = st.last().unwrap();
                let rms = (last.wire_rms.iter().map(|r| r * r).sum::<f64>() / 8.0).sqrt();
                let err = anchor_error(&s.truth, &cal.estimate.robot);
                let al = aligned_anchor_error(&s.truth, &cal.estimate.robot);
                eprintln!(
                    "{reading} seed {seed} {:?}: {} it, residual rms {rms:.2e}, anchors {err:.4} aligned {al:.2e} {:?} conv {}",
                    st.stage,
                    st.iterations.len(),
                    st.notes,
                    st.converged
                );
            }
        }
    }
}

#[test]
fn debug_loop() {
    let s = scenario(0.04 / 20f64.sqrt(), 3);
    let layout = Layout::parse("anchors", &s.nominal.robot).unwrap();
    let problem = Problem::new(
        &s.nominal,
        layout,
        s.samples.clone(),
        (0.005, 1e-6),
        Loss::None,
    );
    let o = Options {
        stages: vec![Stage::Explicit, Stage::Pose, Stage::Loop],
        ..Options::default()
    };
    let cal = calibrate(problem, Vec::new(), &o, &mut |_| {}).unwrap();
    for it in &cal.report.stages[2].iterations {
        eprintln!(
            "{} cost {:e} step {:e}",
            it.iteration, it.cost, it.step_norm
        );
    }
}
