//! Seeded Monte-Carlo check of the joint estimator against the Cramér–Rao bound on the lab
//! robot: 100 well-spread poses, 1 mm reading noise, tracker noise 0.1 mm / 0.2 mrad, free
//! anchors + attachments + offsets. Ignored by default (it runs many calibrations):
//! `cargo test --release --test it monte_carlo:: -- --ignored --nocapture`.
//!
//! The noise-estimation checks state 1 mm for the readings while the real noise is 7× better
//! or worse, and compare the reported σ with the spread and the accuracy with the bound of
//! the real noise, with the noise estimated (the default) and assumed.

use crate::common::shipped_profile;
use nalgebra::Vector3;
use wirecal::calib::synth::{self, Noise};
use wirecal::calib::{Estimate, Layout, Loss, PoseSigma, Problem, Stage, cramer_rao, solve};
use wirecal::calib::{NoiseReport, Options};
use wirecal::model::{Pose, Robot};
use wirecal::profile::Profile;
use wirecal::rng::Rng;

const TRIALS: usize = 100;
const POSES: usize = 100;
const FREE: &str = "anchors,attachments,offsets";
const TRACKER: (f64, f64) = (1e-4, 2e-4);

fn truth() -> Profile {
    let mut p = shipped_profile("lab-8x4m");
    // Encoders homed somewhere: offsets are part of the truth.
    for (i, w) in p.robot.wires.iter_mut().enumerate() {
        w.offset = 0.01 * i as f64 - 0.03;
    }
    p
}

fn poses(robot: &Robot) -> Vec<Pose> {
    let mut rng = Rng::new(7);
    synth::poses_in_box(
        robot,
        Vector3::new(0.0, 0.0, 1.3),
        Vector3::new(1.2, 0.9, 0.6),
        0.3,
        POSES,
        &mut rng,
    )
}

/// A nominal guess: the truth moved by survey-sized errors.
fn nominal(truth: &Profile, rng: &mut Rng) -> Profile {
    let mut n = truth.clone();
    for w in &mut n.robot.wires {
        w.anchor += Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 0.05;
        w.attachment += Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 0.01;
        w.offset += 0.02 * rng.normal();
    }
    n
}

#[derive(Clone)]
struct Trial {
    /// Anchor errors per coordinate (estimate − truth), m.
    anchor_errors: Vec<f64>,
    /// Every free parameter's error and reported σ.
    errors: Vec<f64>,
    sigmas: Vec<f64>,
    /// The fit's `√(χ²/dof)`.
    fit: f64,
}

fn anchor_indices(layout: &Layout) -> Vec<usize> {
    layout
        .entries()
        .iter()
        .enumerate()
        .filter(|(_, (_, l))| *l < 3)
        .map(|(k, _)| k)
        .collect()
}

fn trial(truth: &Profile, poses: &[Pose], seed: u64, outliers: bool, loss: Loss) -> Trial {
    trial_with(
        truth,
        poses,
        seed,
        outliers,
        loss,
        1e-3,
        wirecal::calib::Noise::Estimated,
    )
    .0
}

/// One calibration with readings of real 1σ `reading` (the profile states 1 mm) and the
/// noise `mode`; also its noise report.
fn trial_with(
    truth: &Profile,
    poses: &[Pose],
    seed: u64,
    outliers: bool,
    loss: Loss,
    reading: f64,
    mode: wirecal::calib::Noise,
) -> (Trial, NoiseReport) {
    let mut rng = Rng::new(seed);
    let noise = Noise {
        reading,
        external: Some(TRACKER),
    };
    let mut samples: Vec<_> = poses
        .iter()
        .enumerate()
        .map(|(j, p)| synth::sample(&truth.robot, &format!("p{j}"), p, &noise, &mut rng).unwrap())
        .collect();
    if outliers {
        // 5 % of the poses badly captured: one wire's reading off by 5 cm.
        for j in (0..POSES).step_by(20) {
            let wire = rng.index(8);
            samples[j].readings[wire] += 0.05;
        }
    }
    let nominal = nominal(truth, &mut rng);
    let layout = Layout::parse(FREE, &nominal.robot).unwrap();
    let problem = Problem::builder(&nominal)
        .samples(samples)
        .free(layout.clone())
        .pose_sigma(PoseSigma::new(TRACKER.0, TRACKER.1).unwrap())
        .loss(loss)
        .build()
        .unwrap();
    let options = Options::default().stages(vec![Stage::Joint]).noise(mode);
    let cal = solve(&problem, &options, &mut |_| {}).unwrap();
    assert!(
        cal.summary.stages[0].converged(),
        "seed {seed}: joint stage did not converge"
    );
    let est_dev = problem.deviation(&cal.estimate.robot);
    let true_dev = problem.deviation(&truth.robot);
    let errors: Vec<f64> = est_dev.iter().zip(&true_dev).map(|(e, t)| e - t).collect();
    let trial = Trial {
        anchor_errors: anchor_indices(&layout).iter().map(|&k| errors[k]).collect(),
        sigmas: cal.sigma.iter().map(|s| s.expect("σ")).collect(),
        errors,
        fit: cal
            .summary
            .fit
            .expect("a joint stage reports its fit")
            .ratio(),
    };
    (
        trial,
        cal.summary.noise.expect("a joint stage reports its noise"),
    )
}

fn rms(v: impl Iterator<Item = f64>) -> f64 {
    let (sum, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x * x, n + 1));
    (sum / n.max(1) as f64).sqrt()
}

/// The Cramér–Rao bound on the anchors for this pose set: RMS over anchor coordinates of the
/// predicted 1σ, evaluated at the truth.
fn crb_anchor_rms(truth: &Profile, poses: &[Pose]) -> f64 {
    crb_anchor_rms_with(truth, poses, 1e-3)
}

/// The same with readings of 1σ `reading`.
fn crb_anchor_rms_with(truth: &Profile, poses: &[Pose], reading: f64) -> f64 {
    let mut truth = truth.clone();
    for u in &mut truth.uncertainty {
        u.length = Some(reading);
    }
    let truth = &truth;
    let noise = Noise {
        reading: 0.0,
        external: Some((0.0, 0.0)),
    };
    let mut rng = Rng::new(0);
    let samples = poses
        .iter()
        .enumerate()
        .map(|(j, p)| synth::sample(&truth.robot, &format!("p{j}"), p, &noise, &mut rng).unwrap())
        .collect();
    let layout = Layout::parse(FREE, &truth.robot).unwrap();
    let problem = Problem::builder(truth)
        .samples(samples)
        .free(layout.clone())
        .pose_sigma(PoseSigma::new(TRACKER.0, TRACKER.1).unwrap())
        .loss(Loss::None)
        .build()
        .unwrap();
    let at_truth = Estimate {
        robot: truth.robot.clone(),
        poses: poses.to_vec(),
    };
    let bound = cramer_rao(&problem, &at_truth).unwrap();
    rms(anchor_indices(&layout).iter().map(|&k| bound[k].unwrap()))
}

#[test]
#[ignore]
fn joint_stage_reaches_the_cramer_rao_bound_with_honest_sigmas() {
    let truth = truth();
    let poses = poses(&truth.robot);
    assert_eq!(poses.len(), POSES);
    let bound = crb_anchor_rms(&truth, &poses);
    let trials: Vec<Trial> = (0..TRIALS as u64)
        .map(|t| trial(&truth, &poses, 1000 + t, false, Loss::None))
        .collect();
    let observed = rms(trials.iter().flat_map(|t| t.anchor_errors.iter().copied()));
    let ratio = observed / bound;
    eprintln!(
        "anchor RMS error {observed:.4e} m over {TRIALS} trials, Cramér–Rao bound {bound:.4e} m: ratio {ratio:.3}"
    );
    assert!(
        (ratio - 1.0).abs() <= 0.10,
        "anchor RMS error / CRB = {ratio}"
    );
    // Reported σ against the observed spread, per parameter, then over all parameters.
    let p = trials[0].errors.len();
    let mut ratios = Vec::with_capacity(p);
    for k in 0..p {
        let spread = rms(trials.iter().map(|t| t.errors[k]));
        let reported = rms(trials.iter().map(|t| t.sigmas[k]));
        ratios.push(spread / reported);
    }
    let mean = ratios.iter().sum::<f64>() / p as f64;
    let worst = ratios
        .iter()
        .cloned()
        .fold(0.0f64, |m, r| m.max((r - 1.0).abs()));
    eprintln!(
        "observed spread / reported σ: mean {mean:.3}, worst single parameter off by {worst:.3}"
    );
    assert!((mean - 1.0).abs() <= 0.15, "mean spread/σ = {mean}");
    // With the noise as assumed the fit says so: √(χ²/dof) about 1.
    let fit = trials.iter().map(|t| t.fit).sum::<f64>() / trials.len() as f64;
    eprintln!("fit √(χ²/dof): mean {fit:.3}");
    assert!((fit - 1.0).abs() <= 0.1, "fit ratio {fit}");
}

/// Mean over parameters of observed spread / RMS reported σ.
fn spread_over_sigma(trials: &[Trial]) -> f64 {
    let p = trials[0].errors.len();
    let mut sum = 0.0;
    for k in 0..p {
        let spread = rms(trials.iter().map(|t| t.errors[k]));
        let reported = rms(trials.iter().map(|t| t.sigmas[k]));
        sum += spread / reported;
    }
    sum / p as f64
}

/// Stated 1 mm, real `reading`: the figures for both noise modes; asserts the estimated one.
fn wrong_stated_noise(reading: f64, seed: u64) {
    use wirecal::calib::Noise as Mode;
    let truth = truth();
    let poses = poses(&truth.robot);
    let bound = crb_anchor_rms_with(&truth, &poses, reading);
    for mode in [Mode::Estimated, Mode::Assumed] {
        let runs: Vec<(Trial, NoiseReport)> = (0..TRIALS as u64)
            .map(|t| {
                trial_with(
                    &truth,
                    &poses,
                    seed + t,
                    false,
                    Loss::DEFAULT,
                    reading,
                    mode,
                )
            })
            .collect();
        let trials: Vec<Trial> = runs.iter().map(|r| r.0.clone()).collect();
        let anchor = rms(trials.iter().flat_map(|t| t.anchor_errors.iter().copied()));
        let ratio = anchor / bound;
        let spread = spread_over_sigma(&trials);
        // The pooled (or per-wire) reading σ estimated, averaged over trials and wires.
        let estimated: Vec<f64> = runs
            .iter()
            .flat_map(|r| {
                r.1.components
                    .iter()
                    .filter(|c| c.group.starts_with("cable readings"))
                    .filter_map(|c| c.estimated)
                    .collect::<Vec<_>>()
            })
            .collect();
        let mean_est = estimated.iter().sum::<f64>() / estimated.len().max(1) as f64;
        eprintln!(
            "real reading noise {:.2} mm, stated 1 mm, --noise {}: anchor RMS {anchor:.4e} m, CRB(real) {bound:.4e} m, ratio {ratio:.3}; spread/σ mean {spread:.3}; estimated reading σ mean {:.4} mm",
            reading * 1e3,
            mode.name(),
            mean_est * 1e3
        );
        if mode == Mode::Estimated {
            assert!(
                (ratio - 1.0).abs() <= 0.10,
                "anchor RMS / CRB(real) = {ratio}"
            );
            assert!((spread - 1.0).abs() <= 0.15, "spread / σ = {spread}");
            assert!(
                (mean_est / reading - 1.0).abs() <= 0.05,
                "estimated reading σ {mean_est} vs real {reading}"
            );
        }
    }
}

#[test]
#[ignore]
fn estimated_noise_follows_readings_seven_times_better_than_stated() {
    wrong_stated_noise(0.15e-3, 3000);
}

#[test]
#[ignore]
fn estimated_noise_follows_readings_seven_times_worse_than_stated() {
    wrong_stated_noise(7e-3, 4000);
}

#[test]
#[ignore]
fn robust_loss_resists_badly_captured_poses() {
    let truth = truth();
    let poses = poses(&truth.robot);
    let n = 30;
    let clean: Vec<f64> = (0..n)
        .map(|t| {
            rms(trial(
                &truth,
                &poses,
                2000 + t,
                false,
                Loss::Huber(Loss::HUBER_SCALE),
            )
            .anchor_errors
            .into_iter())
        })
        .collect();
    let robust: Vec<f64> = (0..n)
        .map(|t| {
            rms(trial(
                &truth,
                &poses,
                2000 + t,
                true,
                Loss::Huber(Loss::HUBER_SCALE),
            )
            .anchor_errors
            .into_iter())
        })
        .collect();
    let plain: Vec<f64> = (0..n)
        .map(|t| {
            rms(trial(&truth, &poses, 2000 + t, true, Loss::None)
                .anchor_errors
                .into_iter())
        })
        .collect();
    let c = rms(clean.into_iter());
    let r = rms(robust.into_iter());
    let l = rms(plain.into_iter());
    eprintln!(
        "anchor RMS error: clean {c:.4e}, 5 % outliers with huber {r:.4e} ({:.2}×), plain least squares {l:.4e} ({:.2}×)",
        r / c,
        l / c
    );
    assert!(r <= 1.2 * c, "robust {r} vs clean {c}");
    assert!(
        l > 1.2 * c,
        "plain least squares {l} should be dragged (clean {c})"
    );
}
