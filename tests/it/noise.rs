//! Noise estimation in the joint stage (variance component estimation): the estimated σ
//! follow the real noise, a gross reading does not inflate them, a group with too few
//! degrees of freedom keeps its assumption, and `calibrate --noise` reports and records it.

use crate::common::{repo_path, shipped_profile};
use nalgebra::Vector3;
use wirecal::calib::synth::Noise as SynthNoise;
use wirecal::calib::{Layout, Loss, Noise, Options, PoseSigma, Problem, Solution, Stage, solve};
use wirecal::model::Sample;
use wirecal::profile::Profile;
use wirecal::rng::Rng;

const FREE: &str = "anchors,offsets";
/// The tracker's noise, stated right.
const TRACKER: (f64, f64) = (1e-4, 2e-4);

fn samples(truth: &Profile, count: usize, reading: f64, seed: u64) -> Vec<Sample> {
    let noise = SynthNoise {
        reading,
        external: Some(TRACKER),
    };
    crate::calibration::lab_samples(truth, count, noise, seed)
}

/// Calibrate from a nominal 2 cm off the truth, the profile stating 1 mm for the readings.
fn calibrate(truth: &Profile, samples: Vec<Sample>, loss: Loss, noise: Noise) -> Solution {
    let mut nominal = truth.clone();
    let mut rng = Rng::new(99);
    for w in &mut nominal.robot.wires {
        w.anchor += Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 0.02;
    }
    assert_eq!(nominal.wire_uncertainty(0).length_sigma(), 1e-3);
    let layout = Layout::parse(FREE, &nominal.robot).unwrap();
    let problem = Problem::builder(&nominal)
        .samples(samples)
        .free(layout)
        .pose_sigma(PoseSigma::new(TRACKER.0, TRACKER.1).unwrap())
        .loss(loss)
        .build()
        .unwrap();
    let options = Options::default().stages(vec![Stage::Joint]).noise(noise);
    solve(&problem, &options, &mut |_| {}).unwrap()
}

/// The estimated reading σ (RMS over the groups of readings), m.
fn reading_sigma(cal: &Solution) -> f64 {
    let n = cal
        .summary
        .noise
        .as_ref()
        .expect("a joint stage reports its noise");
    let v: Vec<f64> = n.length_sigma.clone().expect("readings estimated");
    (v.iter().map(|s| s * s).sum::<f64>() / v.len() as f64).sqrt()
}

fn anchor_sigma_rms(cal: &Solution) -> f64 {
    let s: Vec<f64> = cal.sigma.iter().map(|s| s.unwrap()).collect();
    (s.iter().map(|v| v * v).sum::<f64>() / s.len() as f64).sqrt()
}

#[test]
fn readings_better_than_stated_are_estimated_and_give_the_sigma() {
    let truth = shipped_profile("lab-8x4m");
    let data = samples(&truth, 40, 0.15e-3, 5);
    let estimated = calibrate(&truth, data.clone(), Loss::DEFAULT, Noise::Estimated);
    let assumed = calibrate(&truth, data, Loss::DEFAULT, Noise::Assumed);
    let s = reading_sigma(&estimated);
    assert!((s / 0.15e-3 - 1.0).abs() < 0.12, "estimated reading σ {s}");
    // The ±1σ follow: several times smaller than with the stated 1 mm.
    let shrink = anchor_sigma_rms(&assumed) / anchor_sigma_rms(&estimated);
    assert!((3.0..9.0).contains(&shrink), "σ shrink {shrink}");
    let report = estimated.summary.full_report();
    assert!(
        report.contains("noise: estimated from the residuals"),
        "{report}"
    );
    assert!(
        report.contains("cable readings w1: assumed 1.0 mm, estimated 0.1"),
        "{report}"
    );
    assert!(
        report.contains("external positions: assumed 0.10 mm, estimated 0.1"),
        "{report}"
    );
    // With --noise assumed the σ stay the stated ones and the estimate is shown, not used.
    let noise = assumed.summary.noise.as_ref().unwrap();
    assert!(noise.components.iter().all(|c| c.used == c.assumed));
    assert!(
        assumed
            .summary
            .full_report()
            .contains("(not used: --noise assumed)")
    );
}

#[test]
fn one_fifty_sigma_reading_does_not_inflate_the_reading_variance() {
    let truth = shipped_profile("lab-8x4m");
    let real = 0.15e-3;
    let clean = samples(&truth, 40, real, 6);
    let mut bad = clean.clone();
    bad[17].readings[3] += 50.0 * real;
    let base = reading_sigma(&calibrate(
        &truth,
        clean.clone(),
        Loss::DEFAULT,
        Noise::Estimated,
    ));
    let robust = reading_sigma(&calibrate(
        &truth,
        bad.clone(),
        Loss::DEFAULT,
        Noise::Estimated,
    ));
    assert!(
        (robust / base - 1.0).abs() < 0.03,
        "huber: {robust} with the gross reading, {base} without"
    );
    // Plain least squares has nothing to bound it: the same reading inflates the estimate.
    let plain = reading_sigma(&calibrate(&truth, bad, Loss::None, Noise::Estimated));
    let plain_clean = reading_sigma(&calibrate(&truth, clean, Loss::None, Noise::Estimated));
    assert!(
        plain / plain_clean > 1.3,
        "least squares: {plain} vs {plain_clean}"
    );
}

#[test]
fn a_group_with_too_few_degrees_of_freedom_keeps_its_assumption() {
    let truth = shipped_profile("lab-8x4m");
    let cal = calibrate(
        &truth,
        samples(&truth, 4, 0.15e-3, 7),
        Loss::DEFAULT,
        Noise::Estimated,
    );
    let noise = cal.summary.noise.as_ref().unwrap();
    let readings = noise
        .components
        .iter()
        .find(|c| c.group == "cable readings")
        .expect("pooled: too little redundancy per wire");
    assert!(readings.redundancy < 10.0, "{}", readings.redundancy);
    assert_eq!(readings.estimated, None);
    assert_eq!(readings.used, readings.assumed);
    assert_eq!(noise.length_sigma, None);
    let lines = noise.lines().join("\n");
    assert!(
        lines.contains("cable readings: assumed 1.0 mm; too few degrees of freedom"),
        "{lines}"
    );
    assert!(lines.contains("the assumption is used"), "{lines}");
}

#[test]
fn with_the_stated_noise_right_the_estimate_barely_moves() {
    let truth = shipped_profile("lab-8x4m");
    let data = samples(&truth, 40, 1e-3, 8);
    let estimated = calibrate(&truth, data.clone(), Loss::DEFAULT, Noise::Estimated);
    let assumed = calibrate(&truth, data, Loss::DEFAULT, Noise::Assumed);
    let s = reading_sigma(&estimated);
    assert!((s / 1e-3 - 1.0).abs() < 0.12, "estimated reading σ {s}");
    // The parameters move by a small share of their σ.
    for ((a, b), s) in estimated
        .summary
        .stages
        .last()
        .unwrap()
        .parameters
        .iter()
        .zip(&assumed.summary.stages.last().unwrap().parameters)
        .zip(&assumed.sigma)
    {
        let d = (a.estimate - b.estimate).abs() / s.unwrap();
        assert!(d < 0.3, "{}: moved {d}σ", a.name);
    }
}

#[test]
fn calibrate_takes_noise_and_the_profile_records_it() {
    let dir = tempfile::tempdir().unwrap();
    let nominal = repo_path("fixtures/paper/nominal.yaml");
    let samples = repo_path("fixtures/paper/samples-pose-errors.csv");
    let mut outputs = Vec::new();
    for mode in ["estimated", "assumed"] {
        let out = dir.path().join(format!("{mode}.yaml"));
        let run = crate::common::wirecal(&[
            "calibrate",
            "--profile",
            nominal.to_str().unwrap(),
            "--samples",
            samples.to_str().unwrap(),
            "--pose-sigma",
            "0.023,1e-6",
            "--noise",
            mode,
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(
            run.status.success(),
            "{}",
            String::from_utf8_lossy(&run.stderr)
        );
        let stdout = String::from_utf8_lossy(&run.stdout).into_owned();
        assert!(stdout.contains(&format!("(--noise {mode})")), "{stdout}");
        assert!(stdout.contains("cable readings"), "{stdout}");
        let p = Profile::load(&out).unwrap();
        let record = p.calibration.as_ref().unwrap().noise.as_ref().unwrap();
        assert_eq!(record.mode, mode);
        outputs.push(p);
    }
    let bad = crate::common::wirecal(&["calibrate", "--noise", "guessed", "--samples", "x"]);
    assert!(!bad.status.success());
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(err.contains("guessed"), "{err}");
}

/// The predicted anchor 1σ (rms, m) from `wirecal plan --json` with extra arguments.
fn planned_anchor_sigma(extra: &[&str]) -> Result<f64, String> {
    let profile = repo_path("profiles/lab-8x4m.yaml");
    let mut args = vec![
        "plan",
        "--profile",
        profile.to_str().unwrap(),
        "--poses",
        "12",
        "--candidates",
        "200",
        "--pose-sigma",
        "0.0001,0.0002",
        "--json",
    ];
    args.extend_from_slice(extra);
    let run = crate::common::wirecal(&args);
    if !run.status.success() {
        return Err(String::from_utf8_lossy(&run.stderr).into_owned());
    }
    let json: serde_json::Value = serde_json::from_slice(&run.stdout).unwrap();
    let classes = json["predicted_sigma"].as_array().unwrap();
    let anchors = classes
        .iter()
        .find(|c| c["class"] == "anchors")
        .expect("anchors class");
    Ok(anchors["rms"].as_f64().unwrap())
}

#[test]
fn plan_takes_the_noise_the_last_calibration_estimated() {
    // The recorded lab session's profile: readings estimated at about 0.05 mm, not 1 mm.
    let calibrated = repo_path("fixtures/sessions/lab-moved.expected.yaml");
    let stated = planned_anchor_sigma(&[]).unwrap();
    let estimated = planned_anchor_sigma(&["--noise-from", calibrated.to_str().unwrap()]).unwrap();
    assert!(
        estimated < 0.5 * stated,
        "predicted anchor σ {estimated} with the estimated noise, {stated} with the stated"
    );
    // The same from a store holding it.
    let store = tempfile::tempdir().unwrap();
    let dir = store.path().join("lab-8x4m");
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::copy(&calibrated, dir.join("20261214T000000Z-lab-moved.yaml")).unwrap();
    let from_store =
        planned_anchor_sigma(&["--noise-from", store.path().to_str().unwrap()]).unwrap();
    assert_eq!(from_store, estimated);
    // A profile without a noise record is refused, naming the flag and the fix.
    let nominal = repo_path("profiles/lab-8x4m.yaml");
    let err = planned_anchor_sigma(&["--noise-from", nominal.to_str().unwrap()]).unwrap_err();
    assert!(err.contains("--noise-from"), "{err}");
    assert!(err.contains("--noise estimated"), "{err}");
    // … and so is another robot's.
    let other = repo_path("fixtures/sessions/agri.expected.yaml");
    let err = planned_anchor_sigma(&["--noise-from", other.to_str().unwrap()]).unwrap_err();
    assert!(err.contains("not of lab-8x4m"), "{err}");
}
