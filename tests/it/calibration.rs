//! Calibration engine: inputs (CSV samples, free parameters), the checks that refuse garbage
//! (gauge, pose count, identifiability), bounds, and the calibrated profile.

use crate::common::{repo_path, shipped_profile};
use nalgebra::Vector3;
use wirecal::calib::Options;
use wirecal::calib::bounded::{StepBounds, bounded_step};
use wirecal::calib::output::{Provenance, calibrated_profile, sha256_hex};
use wirecal::calib::samples::{read_csv, write_csv};
use wirecal::calib::synth::{self, Noise};
use wirecal::calib::{CalibError, Gauge, Layout, Loss, PoseSigma, Problem, Stage, solve};
use wirecal::model::Pose;
use wirecal::model::Sample;
use wirecal::profile::Profile;
use wirecal::rng::Rng;

/// `count` samples of the lab robot in a box about its centre, with `noise` (also used by
/// the noise-estimation tests).
pub(crate) fn lab_samples(truth: &Profile, count: usize, noise: Noise, seed: u64) -> Vec<Sample> {
    let mut rng = Rng::new(seed);
    let poses = synth::poses_in_box(
        &truth.robot,
        Vector3::new(0.0, 0.0, 1.3),
        Vector3::new(1.2, 0.9, 0.6),
        0.3,
        count,
        &mut rng,
    );
    poses
        .iter()
        .enumerate()
        .map(|(j, p)| synth::sample(&truth.robot, &format!("p{j}"), p, &noise, &mut rng).unwrap())
        .collect()
}

fn moved(truth: &Profile, by: f64, seed: u64) -> Profile {
    let mut rng = Rng::new(seed);
    let mut n = truth.clone();
    for w in &mut n.robot.wires {
        w.anchor += Vector3::new(rng.normal(), rng.normal(), rng.normal()) * by;
    }
    n
}

/// The problem with a tracker of 0.1 mm / 0.2 mrad.
fn tracked(profile: &Profile, layout: Layout, samples: Vec<Sample>, loss: Loss) -> Problem {
    Problem::builder(profile)
        .samples(samples)
        .free(layout)
        .pose_sigma(PoseSigma::new(1e-4, 2e-4).unwrap())
        .loss(loss)
        .build()
        .unwrap()
}

fn run(
    profile: &Profile,
    free: &str,
    samples: Vec<Sample>,
    stages: &[Stage],
) -> Result<wirecal::calib::Solution, CalibError> {
    let layout = Layout::parse(free, &profile.robot).unwrap();
    let problem = tracked(profile, layout, samples, Loss::None);
    let options = Options::default().stages(stages.to_vec());
    solve(&problem, &options, &mut |_| {})
}

const TRACKER: Noise = Noise {
    reading: 1e-3,
    external: Some((1e-4, 2e-4)),
};

#[test]
fn csv_round_trips_and_reports_bad_rows_with_their_line() {
    let truth = shipped_profile("lab-8x4m");
    let samples = lab_samples(&truth, 5, TRACKER, 1);
    let text = write_csv(&samples, 8);
    let set = read_csv(&text, "s.csv", 8).unwrap();
    assert!(set.excluded.is_empty());
    for (a, b) in set.samples.iter().zip(&samples) {
        assert_eq!(a.id, b.id);
        assert_eq!(a.readings, b.readings);
        let (pa, pb) = (
            a.external.as_ref().unwrap().pose,
            b.external.as_ref().unwrap().pose,
        );
        // The rotation goes through its rotation vector: equal to rounding.
        for (x, y) in pa.to_array().iter().zip(pb.to_array()) {
            assert!((x - y).abs() < 1e-15, "{x} vs {y}");
        }
    }

    let header = text.lines().next().unwrap();
    let row = text.lines().nth(1).unwrap();
    let cases: Vec<(String, &str)> = vec![
        (
            format!("{header}\n{row},1.0\n"),
            "s.csv:2: 16 fields, but the header has 15",
        ),
        (
            text.replacen("pose,", "id,", 1),
            "s.csv:1: missing column `pose`",
        ),
        (
            text.replacen(",s8", "", 1),
            "s.csv:1: 7 reading columns (s1…) but the profile has 8 wires",
        ),
        (
            text.replacen("s8", "s8,colour", 1),
            "unknown column `colour`",
        ),
        (
            format!("{header}\n{}\n", row.replacen("p0,", "p0,abc", 1)),
            "s.csv:2: column `x`: `abc",
        ),
        (
            format!("{header}\n{row}\n{row}\n"),
            "s.csv:3: duplicate pose id `p0`",
        ),
        ("".to_owned(), "no header row"),
    ];
    for (input, expected) in cases {
        let err = read_csv(&input, "s.csv", 8).unwrap_err().to_string();
        assert!(err.contains(expected), "got `{err}`, expected `{expected}`");
    }
    // A partial external pose is an error; a missing reading excludes the sample.
    let fields: Vec<&str> = row.split(',').collect();
    let mut partial = fields.clone();
    partial[2] = "";
    let err = read_csv(&format!("{header}\n{}\n", partial.join(",")), "s.csv", 8)
        .unwrap_err()
        .to_string();
    assert!(err.contains("5 of x,y,z,rx,ry,rz given"), "{err}");
    let mut missing = fields.clone();
    missing[9] = "nan";
    let set = read_csv(
        &format!(
            "{header}\n{}\n{}\n",
            missing.join(","),
            text.lines().nth(2).unwrap()
        ),
        "s.csv",
        8,
    )
    .unwrap();
    assert_eq!(set.samples.len(), 1);
    assert_eq!(set.excluded.len(), 1);
    assert!(
        set.excluded[0]
            .reason
            .contains("reading s3 is missing or not a number"),
        "{:?}",
        set.excluded
    );
    // Without external poses the pose columns stay empty.
    let mut no_ext = samples.clone();
    no_ext.iter_mut().for_each(|s| s.external = None);
    let back = read_csv(&write_csv(&no_ext, 8), "s.csv", 8).unwrap();
    assert!(back.samples.iter().all(|s| s.external.is_none()));
}

#[test]
fn free_parameter_selection() {
    let robot = shipped_profile("lab-8x4m").robot;
    let l = Layout::parse("anchors,offsets", &robot).unwrap();
    assert_eq!(l.count, 8 * 4);
    let l = Layout::parse("anchors:w1,w2,offsets", &robot).unwrap();
    assert_eq!(l.count, 2 * 3 + 8);
    assert_eq!(l.name(&robot, 0), "w1.anchor.x");
    assert_eq!(l.name(&robot, 3), "w1.offset");
    let l = Layout::parse("axes:w3,radii:w3", &robot).unwrap();
    assert_eq!(l.count, 3);
    assert_eq!(l.name(&robot, 0), "w3.axis.tilt1");
    assert!(
        Layout::parse("anchors,colours", &robot)
            .unwrap_err()
            .to_string()
            .contains("unknown parameter class `colours`")
    );
    assert!(
        Layout::parse("anchors:w9", &robot)
            .unwrap_err()
            .to_string()
            .contains("unknown wire `w9`")
    );
    assert!(
        Layout::parse("", &robot)
            .unwrap_err()
            .to_string()
            .contains("no free parameters")
    );
}

#[test]
fn self_calibration_without_external_poses_needs_a_gauge() {
    let truth = shipped_profile("lab-8x4m");
    let mut samples = lab_samples(&truth, 40, TRACKER, 2);
    samples.iter_mut().for_each(|s| s.external = None);
    let nominal = moved(&truth, 0.05, 3);
    let err = run(&nominal, "anchors", samples.clone(), &[Stage::Loop])
        .err()
        .unwrap();
    assert_eq!(err, CalibError::NoGauge);
    assert!(err.to_string().contains("world frame is not fixed"));
    // Survey priors on the anchors fix the frame.
    let mut surveyed = nominal.clone();
    for u in &mut surveyed.uncertainty {
        u.anchor = Some(Vector3::repeat(0.05));
    }
    let cal = run(
        &surveyed,
        "anchors",
        samples.clone(),
        &[Stage::Loop, Stage::Joint],
    )
    .unwrap();
    assert_eq!(cal.summary.gauge, Gauge::AnchorPriors);
    assert!(cal.summary.stages.iter().all(|s| s.converged()));
    // Anchors held at nominal fix it too; then only the re-homed encoders are calibrated.
    let mut homed = truth.clone();
    homed.robot.wires.iter_mut().for_each(|w| w.offset += 0.005);
    let cal = run(&homed, "offsets", samples, &[Stage::Loop, Stage::Joint]).unwrap();
    assert_eq!(cal.summary.gauge, Gauge::FixedAnchors { wires: 8 });
    for ((w, t), s) in cal
        .estimate
        .robot
        .wires
        .iter()
        .zip(&truth.robot.wires)
        .zip(&cal.sigma)
    {
        let sigma = s.unwrap();
        assert!(
            (w.offset - t.offset).abs() < 4.0 * sigma,
            "{}: {} vs {} (σ {sigma})",
            w.name,
            w.offset,
            t.offset
        );
    }
}

#[test]
fn too_few_poses_is_a_clear_error() {
    let truth = shipped_profile("lab-8x4m");
    let mut samples = lab_samples(&truth, 3, TRACKER, 4);
    samples.iter_mut().for_each(|s| s.external = None);
    let err = run(
        &truth,
        "anchors,attachments,offsets",
        samples.clone(),
        &[Stage::Joint],
    )
    .err()
    .unwrap();
    assert_eq!(err, CalibError::NoGauge);
    // With the tracker, 3 poses still fall short of 56 parameters.
    let tracked = lab_samples(&truth, 3, TRACKER, 4);
    let err = run(
        &truth,
        "anchors,attachments,offsets",
        tracked,
        &[Stage::Joint],
    )
    .err()
    .unwrap();
    let msg = err.to_string();
    assert!(matches!(err, CalibError::TooFewPoses { .. }), "{msg}");
    assert!(
        msg.contains("3 poses give 42 equations for 74 unknowns"),
        "{msg}"
    );
    assert!(msg.contains("capture at least 7 poses"), "{msg}");
}

#[test]
fn inseparable_parameters_are_named_instead_of_estimated() {
    // Every pose on a line through w3's anchor: its cable keeps one direction, so its offset
    // and its anchor along the cable cannot be told apart.
    let mut truth = shipped_profile("lab-8x4m");
    truth.robot.wires[2].radius = 0.0;
    let w3 = truth.robot.wires[2].clone();
    let towards = (Vector3::new(0.0, 0.0, 1.2) - w3.anchor).normalize();
    let mut rng = Rng::new(5);
    let samples: Vec<Sample> = (0..12)
        .map(|j| {
            let b = w3.anchor + towards * (2.0 + 0.1 * j as f64);
            let pose = Pose::new(b - w3.attachment, Vector3::zeros());
            synth::sample(&truth.robot, &format!("p{j}"), &pose, &TRACKER, &mut rng).unwrap()
        })
        .collect();
    let err = run(&truth, "anchors:w3,offsets:w3", samples, &[Stage::Joint])
        .err()
        .unwrap();
    let msg = err.to_string();
    assert!(matches!(err, CalibError::Unobservable(_)), "{msg}");
    assert!(
        msg.contains("w3 offset") && msg.contains("w3 anchor along its cable"),
        "{msg}"
    );
    assert!(msg.contains("cannot be separated"), "{msg}");
}

#[test]
fn bounded_step_stays_in_the_box() {
    // Minimise ½ δᵀHδ + bᵀδ with the unconstrained minimum at (2, −3), box |δ| ≤ 1.
    let h = nalgebra::DMatrix::from_row_slice(2, 2, &[2.0, 0.0, 0.0, 1.0]);
    let b = nalgebra::DVector::from_vec(vec![-4.0, 3.0]);
    let bounds = StepBounds {
        lower: vec![Some(-1.0), Some(-1.0)],
        upper: vec![Some(1.0), Some(1.0)],
    };
    let x = bounded_step(&h, &b, &bounds).unwrap();
    assert!(
        (x[0] - 1.0).abs() < 1e-7 && (x[1] + 1.0).abs() < 1e-7,
        "{x}"
    );
    // A coupled case against the KKT solution: bound on x only.
    let h = nalgebra::DMatrix::from_row_slice(2, 2, &[2.0, 1.0, 1.0, 2.0]);
    let b = nalgebra::DVector::from_vec(vec![-6.0, 0.0]);
    let bounds = StepBounds {
        lower: vec![None, None],
        upper: vec![Some(1.0), None],
    };
    let x = bounded_step(&h, &b, &bounds).unwrap();
    // x = 1 active; then y minimises y² + y → y = −0.5.
    assert!(
        (x[0] - 1.0).abs() < 1e-7 && (x[1] + 0.5).abs() < 1e-7,
        "{x}"
    );
}

#[test]
fn anchors_stay_inside_their_survey_box() {
    let truth = shipped_profile("lab-8x4m");
    let samples = lab_samples(&truth, 60, TRACKER, 6);
    let mut nominal = truth.clone();
    // The survey claims 1 cm, but w1's anchor is really 10 cm off in x: the estimate must
    // stop at the edge of its 4σ survey box.
    nominal.robot.wires[0].anchor.x += 0.10;
    for u in &mut nominal.uncertainty {
        u.anchor = Some(Vector3::repeat(0.01));
    }
    let cal = run(&nominal, "anchors", samples, &[Stage::Joint]).unwrap();
    let est = cal.estimate.robot.wires[0].anchor.x;
    let lo = nominal.robot.wires[0].anchor.x - 0.04;
    assert!((est - lo).abs() < 1e-6, "estimate {est}, box edge {lo}");
    assert!(
        cal.summary.stages[0]
            .notes
            .iter()
            .any(|n| n.contains("inside the bounds"))
    );
}

#[test]
fn calibrated_profile_carries_estimates_sigmas_and_provenance() {
    let truth = shipped_profile("lab-8x4m");
    let samples = lab_samples(&truth, 50, TRACKER, 7);
    let nominal = moved(&truth, 0.03, 8);
    let layout = Layout::parse("anchors,offsets", &nominal.robot).unwrap();
    let cal = run(
        &nominal,
        "anchors,offsets",
        samples.clone(),
        &[Stage::Explicit, Stage::Joint],
    )
    .unwrap();
    let csv = write_csv(&samples, 8);
    let provenance = Provenance {
        samples: "samples.csv".into(),
        samples_sha256: sha256_hex(csv.as_bytes()),
    };
    let out = calibrated_profile(&nominal, &layout, &cal, &provenance, "moved-calibrated");
    for ((w, t), e) in out
        .robot
        .wires
        .iter()
        .zip(&truth.robot.wires)
        .zip(&out.estimated)
    {
        let sigma = e.anchor.unwrap();
        for d in 0..3 {
            let err = (w.anchor[d] - t.anchor[d]).abs();
            assert!(
                err < 4.0 * sigma[d],
                "{}: anchor[{d}] off by {err}, σ {}",
                w.name,
                sigma[d]
            );
        }
    }
    let e = &out.estimated[0];
    assert!(e.anchor.is_some() && e.offset.is_some() && e.attachment.is_none());
    let rec = out.calibration.as_ref().unwrap();
    assert_eq!(rec.stages, vec!["explicit", "joint"]);
    assert_eq!(rec.samples_used, 50);
    assert_eq!(rec.samples_sha256.len(), 64);
    assert_eq!(rec.residuals.len(), 2);
    assert!(rec.gauge.contains("external pose"));
    // It saves and loads back exactly, and `check` accepts it.
    let dir = std::env::temp_dir().join(format!("wirecal-cal-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("cal.yaml");
    out.save(&path).unwrap();
    assert_eq!(Profile::load(&path).unwrap(), out);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn cli_calibrates_the_paper_fixture() {
    let dir = std::env::temp_dir().join(format!("wirecal-cli-cal-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let out = dir.join("agri-calibrated.yaml");
    let run = |extra: &[&str]| {
        let mut args = vec![
            "calibrate".to_owned(),
            "--profile".into(),
            repo_path("fixtures/paper/nominal.yaml")
                .display()
                .to_string(),
            "--samples".into(),
            repo_path("fixtures/paper/samples-pose-errors.csv")
                .display()
                .to_string(),
            "--stages".into(),
            "explicit,pose,loop".into(),
            "--pose-sigma".into(),
            "0.023,1e-6".into(),
            "--out".into(),
            out.display().to_string(),
        ];
        args.extend(extra.iter().map(|s| s.to_string()));
        std::process::Command::new(env!("CARGO_BIN_EXE_wirecal"))
            .args(&args)
            .output()
            .unwrap()
    };
    let o = run(&["--json"]);
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let doc: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let stages = doc["report"]["stages"].as_array().unwrap();
    assert_eq!(stages.len(), 3);
    assert_eq!(stages[2]["stage"], "loop");
    let truth = shipped_profile("agri-8x100m");
    let cal = Profile::load(&out).unwrap();
    let err = truth
        .robot
        .wires
        .iter()
        .zip(&cal.robot.wires)
        .map(|(a, b)| (a.anchor - b.anchor).norm_squared())
        .sum::<f64>()
        .sqrt();
    assert!(err < 0.05, "anchor error {err}");
    // Bad input exits 2 with a message naming the problem (--force: the output exists now).
    let o = run(&["--free", "anchors,colours", "--force"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--free: unknown parameter class"));
    let o = run(&["--pose-sigma", "0.1", "--force"]);
    assert_eq!(o.status.code(), Some(2));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn weak_combinations_are_warned_about_by_name() {
    // Poses close to a line through w3's anchor (a few cm off it): its offset and its anchor
    // along the cable are determined, but only just.
    let mut truth = shipped_profile("lab-8x4m");
    truth.robot.wires[2].radius = 0.0;
    let w3 = truth.robot.wires[2].clone();
    let towards = (Vector3::new(0.0, 0.0, 1.2) - w3.anchor).normalize();
    let side = towards.cross(&Vector3::z()).normalize();
    let up = towards.cross(&side);
    let mut rng = Rng::new(9);
    let samples: Vec<Sample> = (0..24)
        .map(|j| {
            let off = side * rng.uniform(-0.03, 0.03) + up * rng.uniform(-0.03, 0.03);
            let b = w3.anchor + towards * (1.8 + 0.05 * j as f64) + off;
            let pose = Pose::new(b - w3.attachment, Vector3::zeros());
            synth::sample(&truth.robot, &format!("p{j}"), &pose, &TRACKER, &mut rng).unwrap()
        })
        .collect();
    let cal = run(&truth, "anchors:w3,offsets:w3", samples, &[Stage::Joint]).unwrap();
    let weak: Vec<&str> = cal
        .summary
        .identifiability
        .weak
        .iter()
        .map(|w| w.message.as_str())
        .collect();
    assert!(
        weak.iter()
            .any(|m| m.contains("w3 offset") && m.contains("w3 anchor along its cable")),
        "{weak:?}"
    );
    assert!(cal.summary.identifiability.condition_number > 1e3);
    assert!(cal.sigma.iter().all(|s| s.is_some()));
}

#[test]
fn cli_reads_samples_from_a_session_journal() {
    use wirecal::session::Journal;
    let truth = shipped_profile("lab-8x4m");
    let samples = lab_samples(&truth, 40, TRACKER, 11);
    let dir = std::env::temp_dir().join(format!("wirecal-journal-cal-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let journal_path = dir.join("session.jsonl");
    {
        let mut journal = Journal::open(&journal_path).unwrap();
        // A first capture of p0 that the operator redid: the later one counts.
        let mut bad = samples[0].clone();
        bad.readings[0] += 0.5;
        journal.record_sample(&bad).unwrap();
        for s in &samples {
            journal.record_sample(s).unwrap();
        }
    }
    let nominal = moved(&truth, 0.02, 12);
    let nominal_path = dir.join("nominal.yaml");
    nominal.save(&nominal_path).unwrap();
    let out = dir.join("cal.yaml");
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_wirecal"))
        .args(["calibrate", "--profile"])
        .arg(&nominal_path)
        .arg("--samples")
        .arg(&journal_path)
        .args(["--stages", "joint", "--pose-sigma", "1e-4,2e-4", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let cal = Profile::load(&out).unwrap();
    assert_eq!(cal.calibration.as_ref().unwrap().samples_used, 40);
    for (w, t) in cal.robot.wires.iter().zip(&truth.robot.wires) {
        assert!((w.anchor - t.anchor).norm() < 0.02, "{}", w.name);
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_pose_forward_kinematics_cannot_place_is_excluded_with_the_reason() {
    let truth = shipped_profile("lab-8x4m");
    let mut samples = lab_samples(&truth, 40, TRACKER, 13);
    samples.iter_mut().for_each(|s| s.external = None);
    // Readings no pose can produce: every cable 20 m in a 4 m frame.
    samples[7].readings = vec![20.0; 8];
    let mut homed = truth.clone();
    homed.robot.wires.iter_mut().for_each(|w| w.offset += 0.002);
    let cal = run(&homed, "offsets", samples, &[Stage::Joint]).unwrap();
    assert_eq!(cal.summary.excluded.len(), 1);
    assert_eq!(cal.summary.excluded[0].id, "p7");
    assert!(
        cal.summary.excluded[0]
            .reason
            .contains("forward kinematics cannot place this pose"),
        "{:?}",
        cal.summary.excluded
    );
    assert_eq!(cal.used.len(), 39);
    assert!(cal.summary.full_report().contains("excluded sample p7"));
}

#[test]
fn fixed_anchors_stay_put_when_external_poses_exist() {
    // Attachments free, anchors held at nominal, a tracker: the loop stage must not shift
    // the world frame onto the tracker (that would move the fixed anchors).
    let truth = shipped_profile("lab-8x4m");
    let samples = lab_samples(&truth, 40, TRACKER, 21);
    let mut nominal = truth.clone();
    for w in &mut nominal.robot.wires {
        w.attachment += Vector3::new(0.01, -0.01, 0.005);
    }
    let cal = run(
        &nominal,
        "attachments",
        samples,
        &[Stage::Explicit, Stage::Loop, Stage::Joint],
    )
    .unwrap();
    for (w, n) in cal.estimate.robot.wires.iter().zip(&nominal.robot.wires) {
        assert_eq!(w.anchor, n.anchor, "{} anchor moved", w.name);
        assert_eq!(w.axis, n.axis, "{} axis moved", w.name);
    }
}

/// One external pose 5 cm off (the tracker lost its target): the robust loss alone still
/// lets it move anchors by millimetres; it is named, set aside with its readings kept, and
/// the estimate is as good as without it. Plain least squares keeps every measurement.
#[test]
fn a_gross_external_outlier_is_set_aside_and_named() {
    let truth = shipped_profile("lab-8x4m");
    let nominal = moved(&truth, 0.05, 3);
    let clean = lab_samples(&truth, 16, TRACKER, 11);
    let mut bad = clean.clone();
    bad[5].external.as_mut().unwrap().pose.position.x += 0.05;
    let fit = |samples: Vec<Sample>, loss: Loss| {
        let layout = Layout::parse("anchors", &nominal.robot).unwrap();
        let problem = tracked(&nominal, layout, samples, loss);
        solve(&problem, &Options::default(), &mut |_| {}).unwrap()
    };
    let worst = |cal: &wirecal::calib::Solution| {
        cal.estimate
            .robot
            .wires
            .iter()
            .zip(&truth.robot.wires)
            .map(|(e, t)| (e.anchor - t.anchor).norm())
            .fold(0.0, f64::max)
    };
    let reference = fit(clean.clone(), Loss::Huber(Loss::HUBER_SCALE));
    assert!(reference.summary.outliers.is_empty());
    let robust = fit(bad.clone(), Loss::Huber(Loss::HUBER_SCALE));
    let ids: Vec<&str> = robust
        .summary
        .outliers
        .iter()
        .map(|o| o.id.as_str())
        .collect();
    assert_eq!(ids, ["p5"]);
    // The reason gives the size of the error: 5 cm.
    let reason = &robust.summary.outliers[0].reason;
    let mm: f64 = reason
        .split(" mm")
        .next()
        .and_then(|s| s.rsplit('(').next())
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("{reason}"));
    assert!((mm - 50.0).abs() < 1.0, "{reason}");
    assert_eq!(robust.used.len(), 16, "its readings stay in");
    assert!(
        worst(&robust) < 1.25 * worst(&reference),
        "{} vs {}",
        worst(&robust),
        worst(&reference)
    );
    let last = robust.summary.stages.last().unwrap();
    assert!(
        last.notes.iter().any(|n| n.contains("p5")),
        "{:?}",
        last.notes
    );
    let plain = fit(bad, Loss::None);
    assert!(plain.summary.outliers.is_empty());
    assert!(
        worst(&plain) > 3.0 * worst(&reference),
        "{} vs {}",
        worst(&plain),
        worst(&reference)
    );
}

/// The fit says how the residuals compare with the assumed noise, and so how far the
/// reported ±1σ can be trusted: readings ten times better than `length_sigma` make them
/// conservative, readings five times worse optimistic.
#[test]
fn the_fit_says_whether_the_sigmas_are_conservative_or_optimistic() {
    let truth = shipped_profile("lab-8x4m");
    let nominal = moved(&truth, 0.05, 3);
    // The external poses' residuals are at their assumed 1σ in every case, which pulls the
    // ratio of the good readings towards 1 (measured: 0.143, 1.021, 5.082).
    for (reading, range, word) in [
        (1e-4, 0.1..0.3, "conservative"),
        (1e-3, 0.8..1.2, "consistent"),
        (5e-3, 4.0..6.0, "optimistic"),
    ] {
        let noise = Noise {
            reading,
            external: Some((1e-4, 2e-4)),
        };
        let samples = lab_samples(&truth, 30, noise, 7);
        let layout = Layout::parse("anchors", &nominal.robot).unwrap();
        let problem = tracked(&nominal, layout, samples, Loss::None);
        // The fit is against the noise as given; with the noise assumed, it also says what
        // that means for the ±1σ.
        let options = Options::default().noise(wirecal::calib::Noise::Assumed);
        let cal = solve(&problem, &options, &mut |_| {}).unwrap();
        let fit = cal.summary.fit.expect("a fit after the joint stage");
        // With the noise estimated (the default) the readings' σ follow the real noise.
        // (The joint stage alone: the loop stage is slow on the noisiest data.)
        let joint = Options::default().stages(vec![Stage::Joint]);
        let estimated = solve(&problem, &joint, &mut |_| {}).unwrap();
        let noise = estimated
            .summary
            .noise
            .expect("a joint stage reports its noise");
        let estimated_sigma = noise.length_sigma.clone();
        for s in estimated_sigma.unwrap_or_else(|| panic!("{:?}", noise)) {
            assert!(
                (s / reading - 1.0).abs() < 0.3,
                "noise {reading}: estimated {s}"
            );
        }
        eprintln!(
            "readings {reading} m, length_sigma 1e-3 m: fit ratio {:.3}",
            fit.ratio()
        );
        assert!(
            range.contains(&fit.ratio()),
            "noise {reading}: ratio {}",
            fit.ratio()
        );
        assert!(fit.verdict().contains(word), "{}", fit.verdict());
        assert!(cal.summary.full_report().contains("fit: χ²"));
    }
}

/// A tracker whose frame is registered 2 cm off disagrees with every pose: that is not a set
/// of outliers to drop but a systematic error to report, and nothing is set aside.
#[test]
fn a_systematic_tracker_offset_is_reported_not_set_aside() {
    let truth = shipped_profile("lab-8x4m");
    let mut samples = lab_samples(&truth, 16, TRACKER, 13);
    for s in &mut samples {
        s.external.as_mut().unwrap().pose.position.x += 0.02;
    }
    let layout = Layout::parse("offsets", &truth.robot).unwrap();
    let problem = tracked(&truth, layout, samples, Loss::Huber(Loss::HUBER_SCALE));
    let cal = solve(&problem, &Options::default(), &mut |_| {}).unwrap();
    assert!(
        cal.summary.outliers.is_empty(),
        "{:?}",
        cal.summary.outliers
    );
    let notes: Vec<&String> = cal.summary.stages.iter().flat_map(|s| &s.notes).collect();
    assert!(
        notes.iter().any(|n| n.contains("systematic disagreement")),
        "{notes:?}"
    );
    assert!(
        cal.summary
            .full_report()
            .contains("systematic disagreement")
    );
}

/// Readings no geometry near the nominal can explain are refused with the sample and wire,
/// not calibrated: one reading of 1e308 (today: NaN anchors written, exit 0), one of
/// 1000 m (an anchor moved by 1e8 m), another robot's readings (×25), all zero, negative.
#[test]
fn garbage_readings_are_refused_naming_the_sample_and_wire() {
    let truth = shipped_profile("lab-8x4m");
    let nominal = moved(&truth, 0.05, 3);
    let clean = lab_samples(&truth, 16, TRACKER, 11);
    type Spoil = fn(&mut [Sample]);
    let cases: [(&str, Spoil, &str); 5] = [
        ("1e308", |s| s[4].readings[2] = 1e308, "sample p4 w3 reads"),
        (
            "1000 m",
            |s| s[7].readings[0] = 1000.0,
            "sample p7 w1 reads",
        ),
        (
            "another robot (×25)",
            |s| {
                s.iter_mut()
                    .for_each(|s| s.readings.iter_mut().for_each(|m| *m *= 25.0))
            },
            "sample p0 w1 reads",
        ),
        (
            "all zero",
            |s| s.iter_mut().for_each(|s| s.readings.fill(0.0)),
            "reads 0.0000 m",
        ),
        (
            "negative",
            |s| s[2].readings.fill(-5.0),
            "sample p2 w1 reads -5.0000 m",
        ),
    ];
    for (what, spoil, named) in cases {
        for loss in [Loss::None, Loss::Huber(Loss::HUBER_SCALE)] {
            let mut samples = clean.clone();
            spoil(&mut samples);
            let layout = Layout::parse("anchors", &nominal.robot).unwrap();
            let problem = tracked(&nominal, layout, samples, loss);
            match solve(&problem, &Options::default(), &mut |_| {}) {
                Err(e @ CalibError::Implausible(_)) => {
                    let text = e.to_string();
                    assert!(text.contains(named), "{what}: {text}");
                }
                Err(e) => panic!("{what}: refused for the wrong reason: {e}"),
                Ok(cal) => panic!(
                    "{what} ({}): calibrated anyway; w1 anchor {:?}",
                    loss.name(),
                    cal.estimate.robot.wires[0].anchor
                ),
            }
        }
    }
    // A single plausible outlier (5 cm) stays the robust loss's to handle.
    let mut samples = clean.clone();
    samples[5].readings[3] += 0.05;
    let layout = Layout::parse("anchors", &nominal.robot).unwrap();
    let problem = tracked(&nominal, layout, samples, Loss::Huber(Loss::HUBER_SCALE));
    let cal = solve(&problem, &Options::default(), &mut |_| {}).unwrap();
    let worst = cal
        .estimate
        .robot
        .wires
        .iter()
        .zip(&truth.robot.wires)
        .map(|(a, b)| (a.anchor - b.anchor).norm())
        .fold(0.0, f64::max);
    assert!(
        worst < 1e-2,
        "one 5 cm outlier under Huber: worst anchor {worst}"
    );
}

/// A fit many times worse than the noise (readings scattered by 10 cm where the profile
/// says 1 mm) is refused with the worst readings named.
#[test]
fn a_fit_many_times_worse_than_the_noise_is_refused() {
    let truth = shipped_profile("lab-8x4m");
    let noise = Noise {
        reading: 0.1,
        external: TRACKER.external,
    };
    let samples = lab_samples(&truth, 16, noise, 11);
    let layout = Layout::parse("anchors", &truth.robot).unwrap();
    let problem = tracked(&truth, layout, samples, Loss::None);
    match solve(&problem, &Options::default(), &mut |_| {}) {
        Err(e @ CalibError::PoorFit { .. }) => {
            let text = e.to_string();
            assert!(
                text.contains("× the assumed noise") && text.contains("sample p"),
                "{text}"
            );
        }
        Err(e) => panic!("refused for another reason: {e}"),
        Ok(cal) => panic!("calibrated anyway: fit {:?}", cal.summary.fit),
    }
}

/// Options that cannot give a calibration are refused before anything runs: no iteration
/// would return the nominal as the result.
#[test]
fn options_without_iterations_or_stages_are_refused() {
    for options in [
        Options::default().max_iterations(0),
        Options::default().stages(Vec::new()),
    ] {
        assert!(matches!(
            wirecal::calib::Solver::new(options),
            Err(CalibError::Options(_))
        ));
    }
}

/// Nothing that is not a number is ever written into a profile.
#[test]
fn a_profile_with_a_non_finite_value_is_never_written() {
    let mut p = shipped_profile("lab-8x4m");
    p.robot.wires[2].anchor.x = f64::NAN;
    let dir = std::env::temp_dir().join(format!("wirecal-nan-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let out = dir.join("nan.yaml");
    let e = p.save(&out).unwrap_err().to_string();
    assert!(e.contains("refusing to write"), "{e}");
    assert!(!out.exists());
    let e = wirecal::profile::store::store(&p, &dir, std::time::SystemTime::now(), None)
        .unwrap_err()
        .to_string();
    assert!(e.contains("refusing to write"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The 1σ a joint stage reports are those of the information at the estimate it reports.
/// Plain least squares stops without stepping once its model says no step would lower the
/// cost by the tolerance, so they are the ones at the estimate to the bit. With the Huber
/// loss the reweighting's last tiny step is taken (its settling rule), and the information
/// before it stands for the estimate it reached: it must agree with a fresh one there to far
/// below its own uncertainty (a σ from 480 readings is uncertain by about 3 %), yet not to
/// the bit (which would mean the path was not taken). Measured: 2.1e-4 relative, the robust
/// weights moving with the residuals.
#[test]
fn the_reported_sigma_are_those_at_the_reported_estimate() {
    let truth = shipped_profile("lab-8x4m");
    let nominal = moved(&truth, 0.02, 3);
    let samples = lab_samples(&truth, 60, TRACKER, 11);
    for loss in [Loss::None, Loss::DEFAULT] {
        let layout = Layout::parse("anchors,attachments,offsets", &nominal.robot).unwrap();
        let problem = tracked(&nominal, layout, samples.clone(), loss);
        let options = Options::default()
            .stages(vec![Stage::Joint])
            .noise(wirecal::calib::Noise::Assumed);
        let solution = solve(&problem, &options, &mut |_| {}).unwrap();
        let fresh = wirecal::calib::covariance_sigma(&problem, &solution.estimate).unwrap();
        let worst = solution
            .sigma
            .iter()
            .zip(&fresh)
            .map(|(a, b)| {
                let (a, b) = (a.expect("determined"), b.expect("determined"));
                (a - b).abs() / b
            })
            .fold(0.0, f64::max);
        assert!(
            worst < 1e-3,
            "{}: 1σ off by {worst:e} relative",
            loss.name()
        );
        if loss == Loss::None {
            // Gauss–Newton stops where its model says no step would lower the cost by the
            // tolerance, without stepping: the information is the one at the estimate.
            assert_eq!(worst, 0.0, "plain: the 1σ are not those at the estimate");
        } else {
            // The reweighting's last tiny step is taken, and the information before it
            // stands for the estimate it reached.
            assert!(worst > 0.0, "huber: the last linearisation was not reused");
        }
    }
}
