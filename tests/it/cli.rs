//! The `wirecal` binary: outputs checked against the library, JSON shapes, exit codes.

use crate::common::{lab, stderr, stdout, wirecal};

use crate::common::{repo_path, shipped_profile};
use wirecal::model::{Pose, cable_lengths, inverse_kinematics};

#[test]
fn check_summarises_each_shipped_profile() {
    for (name, wires, span) in [
        ("agri-8x100m", "8", "100.000 × 100.000 × 25.000 m"),
        ("lab-8x4m", "8", "4.000 × 3.000 × 2.400 m"),
        ("crane-7", "7", "12.000 × 10.392 × 11.000 m"),
    ] {
        let path = repo_path(&format!("profiles/{name}.yaml"));
        let o = wirecal(&["check", path.to_str().unwrap()]);
        assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
        let out = stdout(&o);
        assert!(out.contains(&format!("wires     {wires}")), "{out}");
        assert!(out.contains(span), "{name}: {out}");
    }
}

#[test]
fn bad_profile_exits_2_with_located_message() {
    let dir = std::env::temp_dir().join(format!("wirecal-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("bad.yaml");
    let text = std::fs::read_to_string(repo_path("profiles/lab-8x4m.yaml"))
        .unwrap()
        .replacen("radius: 0.05", "radius: -0.05", 1);
    std::fs::write(&path, text).unwrap();
    let o = wirecal(&["check", path.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    let err = stderr(&o);
    assert!(err.contains("bad.yaml:"), "{err}");
    assert!(
        err.contains("wires[0].radius: must not be negative"),
        "{err}"
    );
    assert!(stdout(&o).is_empty());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn ik_json_matches_the_library() {
    let pose = "0.3 -0.2 1.2 0.05 -0.02 0.1";
    let o = wirecal(&["ik", "--profile", &lab(), "--pose", pose, "--json"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let doc: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    let profile = shipped_profile("lab-8x4m");
    let ks = inverse_kinematics(
        &profile.robot,
        &Pose::from_array([0.3, -0.2, 1.2, 0.05, -0.02, 0.1]),
    )
    .unwrap();
    let wires = doc["wires"].as_array().unwrap();
    assert_eq!(wires.len(), 8);
    for ((w, k), spec) in wires.iter().zip(&ks).zip(&profile.robot.wires) {
        assert_eq!(w["name"], spec.name.as_str());
        assert_eq!(w["length"].as_f64().unwrap(), k.state.length);
        assert_eq!(w["free_length"].as_f64().unwrap(), k.state.free_length);
        assert_eq!(w["wrap"].as_f64().unwrap(), k.state.wrap);
        assert_eq!(w["swivel"].as_f64().unwrap(), k.state.swivel(spec));
    }
}

#[test]
fn ik_table_shows_degrees() {
    let o = wirecal(&["ik", "--profile", &lab(), "--pose", "0,0,1.3,0,0,0"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let out = stdout(&o);
    let profile = shipped_profile("lab-8x4m");
    let ks = inverse_kinematics(
        &profile.robot,
        &Pose::from_array([0.0, 0.0, 1.3, 0.0, 0.0, 0.0]),
    )
    .unwrap();
    let line = out.lines().find(|l| l.starts_with("w1 ")).unwrap();
    let cols: Vec<f64> = line
        .split_whitespace()
        .skip(1)
        .map(|c| c.parse().unwrap())
        .collect();
    assert!((cols[0] - ks[0].state.length).abs() < 1e-6);
    assert!((cols[2] - ks[0].state.wrap.to_degrees()).abs() < 1e-3);
    assert!((cols[3] - ks[0].state.swivel(&profile.robot.wires[0]).to_degrees()).abs() < 1e-3);
}

#[test]
fn ik_bad_pose_exits_2() {
    for pose in ["1 2 3", "1 2 3 4 5 x", "1 2 3 4 5 nan"] {
        let o = wirecal(&["ik", "--profile", &lab(), "--pose", pose]);
        assert_eq!(o.status.code(), Some(2), "{pose}");
        assert!(stderr(&o).contains("--pose"), "{}", stderr(&o));
    }
    // A pose the robot cannot take: w1's attachment right on its anchor, inside the pulley.
    let profile = shipped_profile("lab-8x4m");
    let w1 = &profile.robot.wires[0];
    let p = w1.anchor - w1.attachment;
    let pose = format!("{} {} {} 0 0 0", p.x, p.y, p.z);
    let o = wirecal(&["ik", "--profile", &lab(), "--pose", &pose]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("wire w1"), "{}", stderr(&o));
}

#[test]
fn fk_json_recovers_the_pose() {
    let profile = shipped_profile("lab-8x4m");
    let truth = [0.4, 0.3, 1.5, -0.1, 0.05, 0.2];
    let lengths = cable_lengths(&profile.robot, &Pose::from_array(truth)).unwrap();
    let text: Vec<String> = lengths.iter().map(|s| format!("{s:?}")).collect();
    let o = wirecal(&[
        "fk",
        "--profile",
        &lab(),
        "--lengths",
        &text.join(" "),
        "--json",
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let doc: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(doc["converged"], true);
    let pose: Vec<f64> = doc["pose"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    for (a, b) in pose.iter().zip(truth) {
        assert!((a - b).abs() < 1e-9, "{pose:?} vs {truth:?}");
    }
    assert_eq!(doc["residuals"].as_array().unwrap().len(), 8);
}

#[test]
fn fk_readings_subtract_offsets() {
    let dir = std::env::temp_dir().join(format!("wirecal-fk-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mut profile = shipped_profile("lab-8x4m");
    for (i, w) in profile.robot.wires.iter_mut().enumerate() {
        w.offset = 0.1 * i as f64;
    }
    let path = dir.join("offsets.yaml");
    profile.save(&path).unwrap();
    let truth = [0.1, 0.2, 1.0, 0.0, 0.0, 0.1];
    let lengths = cable_lengths(&profile.robot, &Pose::from_array(truth)).unwrap();
    let readings: Vec<String> = lengths
        .iter()
        .zip(&profile.robot.wires)
        .map(|(s, w)| format!("{:?}", s + w.offset))
        .collect();
    let o = wirecal(&[
        "fk",
        "--profile",
        path.to_str().unwrap(),
        "--lengths",
        &readings.join(","),
        "--readings",
        "--json",
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let doc: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert!((doc["pose"][2].as_f64().unwrap() - 1.0).abs() < 1e-9);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn fk_errors_and_failures_have_distinct_exit_codes() {
    // Wrong count: bad input.
    let o = wirecal(&["fk", "--profile", &lab(), "--lengths", "1 2 3"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("expected 8 cable lengths"),
        "{}",
        stderr(&o)
    );
    // Not converged within the iterations allowed: the job failed (exit 1), but the result
    // is still printed.
    let profile = shipped_profile("lab-8x4m");
    let lengths = cable_lengths(
        &profile.robot,
        &Pose::from_array([1.0, 0.8, 2.0, 0.2, 0.1, 0.3]),
    )
    .unwrap();
    let text: Vec<String> = lengths.iter().map(|s| format!("{s:?}")).collect();
    let o = wirecal(&[
        "fk",
        "--profile",
        &lab(),
        "--lengths",
        &text.join(" "),
        "--json",
        "--start",
        "0 0 1.3 0 0 0",
        "--max-iterations",
        "1",
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("did not converge in 1 iterations"),
        "{}",
        stderr(&o)
    );
    let doc: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(doc["converged"], false);
    // The same input with the default limit converges.
    let o = wirecal(&[
        "fk",
        "--profile",
        &lab(),
        "--lengths",
        &text.join(" "),
        "--start",
        "0 0 1.3 0 0 0",
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    // Under-constrained robot.
    let dir = std::env::temp_dir().join(format!("wirecal-fk5-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mut profile = shipped_profile("lab-8x4m");
    profile.robot.wires.truncate(5);
    let path = dir.join("five.yaml");
    profile.save(&path).unwrap();
    let o = wirecal(&[
        "fk",
        "--profile",
        path.to_str().unwrap(),
        "--lengths",
        "1 1 1 1 1",
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("at least 6"), "{}", stderr(&o));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn usage_errors_exit_2_and_help_is_complete() {
    let o = wirecal(&["ik", "--pose", "0 0 0 0 0 0"]);
    assert_eq!(o.status.code(), Some(2));
    let o = wirecal(&["frobnicate"]);
    assert_eq!(o.status.code(), Some(2));
    for cmd in ["check", "ik", "fk"] {
        let o = wirecal(&[cmd, "--help"]);
        assert_eq!(o.status.code(), Some(0));
        assert!(stdout(&o).contains("Usage: wirecal"), "{cmd}");
    }
    let o = wirecal(&["--help"]);
    assert!(stdout(&o).contains("Exit codes"));
}

/// Each command line exits 2 with the text given on stderr.
fn assert_usage_errors(cases: &[(Vec<&str>, &str)]) {
    for (args, expected) in cases {
        let o = wirecal(args);
        assert_eq!(o.status.code(), Some(2), "{args:?}");
        assert!(stderr(&o).contains(expected), "{args:?}: {}", stderr(&o));
    }
}

#[test]
fn malformed_values_are_reported_by_flag_before_any_file_is_read() {
    // The profile does not exist: clap's value parsers report the value first, naming its
    // flag, with the usage exit code.
    let p = "no-such-profile.yaml";
    let calibrate = |extra: &[&'static str]| -> Vec<&'static str> {
        let mut v = vec!["calibrate", "--profile", p, "--samples", "no.csv"];
        v.extend_from_slice(extra);
        v
    };
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (
            vec!["ik", "--profile", p, "--pose", "1 2 3"],
            "'--pose <POSE>': expected 6 numbers \"x y z rx ry rz\", got 3",
        ),
        (
            vec![
                "ik",
                "--profile",
                p,
                "--pose",
                "0,0,1,0,0,0",
                "--tensions",
                "1 x",
            ],
            "'--tensions <TENSIONS>': value 2 `x` is not a finite number",
        ),
        (
            vec![
                "tension",
                "--profile",
                p,
                "--pose",
                "0 0 1 0 0 0",
                "--wrench",
                "1 2",
            ],
            "'--wrench <WRENCH>': expected 6 numbers",
        ),
        (
            vec!["workspace", "--profile", p, "--orientation", "1 2"],
            "'--orientation <ORIENTATION>': expected 3 numbers \"rx ry rz\"",
        ),
        (
            vec!["fk", "--profile", p, "--lengths", "1", "--start", "0 0 1"],
            "'--start <START>'",
        ),
        (
            vec![
                "plan",
                "--profile",
                p,
                "--poses",
                "8",
                "--pose-sigma",
                "0.01",
            ],
            "'--pose-sigma <POSE_SIGMA>': give two positive numbers",
        ),
        (
            calibrate(&["--out", "x.yaml", "--stages", "explicit,bogus"]),
            "'--stages <STAGES>': unknown stage `bogus`",
        ),
        (
            calibrate(&["--out", "x.yaml", "--loss", "hubre"]),
            "[possible values: none, huber, cauchy]",
        ),
        (
            calibrate(&["--out", "x.yaml", "--pose-sigma", "0.01,-1"]),
            "'--pose-sigma <POSE_SIGMA>'",
        ),
        (
            vec!["replay", "s.jsonl", "--tolerance", "nan"],
            "'--tolerance <TOLERANCE>': a number ≥ 0",
        ),
    ];
    assert_usage_errors(&cases);
}

#[test]
fn backends_and_destinations_are_one_of_a_group() {
    let p = "no-such-profile.yaml";
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (
            vec!["calibrate", "--profile", p, "--samples", "no.csv"],
            "<--out <OUT>|--store <DIR>>",
        ),
        (
            vec![
                "calibrate",
                "--profile",
                p,
                "--samples",
                "s",
                "--out",
                "a",
                "--store",
                "b",
            ],
            "'--out <OUT>' cannot be used with '--store <DIR>'",
        ),
        (
            vec!["wizard", "--sim", "a.yaml", "--replay", "b.jsonl"],
            "'--sim <SCENARIO>' cannot be used with '--replay <SESSION>'",
        ),
        (
            vec!["wizard", "--port", "/dev/null", "--sim", "a.yaml"],
            "cannot be used with",
        ),
        (
            vec!["export", p],
            "<--port <DEV>|--rig <RIG>|--sim <SCENARIO>>",
        ),
        (
            vec!["export", p, "--port", "/dev/null", "--sim", "a.yaml"],
            "'--port <DEV>' cannot be used with '--sim <SCENARIO>'",
        ),
        (vec!["replay"], "<SESSION|--script <SCRIPT>>"),
        (
            vec!["replay", "s.jsonl", "--script", "a", "--sim", "b"],
            "cannot be used with '--script <SCRIPT>'",
        ),
    ];
    assert_usage_errors(&cases);
}

#[test]
fn completions_offer_the_loss_names() {
    let o = wirecal(&["completions", "bash"]);
    assert_eq!(o.status.code(), Some(0));
    assert!(stdout(&o).contains("none huber cauchy"), "{}", stdout(&o));
}
