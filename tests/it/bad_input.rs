//! Nothing false from bad input (issue 12): impossible lengths and poses, degenerate or absurd
//! profiles, overlong names, escape sequences, YAML oddities and unbounded requests are all
//! refused with a reason (exit 2), never answered with a wrong result or a panic.

use crate::common::{lab, stderr, stdout, wirecal};
use std::path::PathBuf;

use crate::common::{repo_path, shipped_profile};
use wirecal::model::{Pose, cable_lengths};
use wirecal::profile::Profile;

fn lab_text() -> String {
    std::fs::read_to_string(lab()).unwrap()
}

/// A scratch directory of this test, removed when dropped.
struct Scratch(PathBuf);

impl Scratch {
    fn new(name: &str) -> Scratch {
        let dir = std::env::temp_dir().join(format!("wirecal-bad-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        Scratch(dir)
    }
    fn write(&self, name: &str, text: &str) -> String {
        let path = self.0.join(name);
        std::fs::write(&path, text).unwrap();
        path.display().to_string()
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn lengths_text(lengths: &[f64]) -> String {
    lengths
        .iter()
        .map(|s| format!("{s:?}"))
        .collect::<Vec<_>>()
        .join(" ")
}

/// The lab profile's text with `from` replaced by `to` (once), which must be refused with a
/// message containing each of `expect`.
fn refused(from: &str, to: &str, expect: &[&str]) {
    let text = lab_text();
    assert!(text.contains(from), "test bug: `{from}` not in the profile");
    let text = text.replacen(from, to, 1);
    let e = match Profile::parse(&text, "lab.yaml") {
        Ok(_) => panic!("accepted: {from} → {}", &to[..to.len().min(80)]),
        Err(e) => e.to_string(),
    };
    for x in expect {
        assert!(e.contains(x), "expected `{x}` in: {e}");
    }
    assert!(e.len() < 400, "message too long: {} bytes", e.len());
}

#[test]
fn fk_refuses_lengths_that_are_no_reading() {
    for lengths in [
        "0 0 0 0 0 0 0 0",
        "-5 -5 -5 -5 -5 -5 -5 -5",
        "1e308 1e308 1e308 1e308 1e308 1e308 1e308 1e308",
    ] {
        let o = wirecal(&["fk", "--profile", &lab(), "--lengths", lengths, "--json"]);
        assert_eq!(o.status.code(), Some(2), "{lengths}: {}", stderr(&o));
        assert!(stdout(&o).is_empty(), "{lengths}: {}", stdout(&o));
        assert!(stderr(&o).contains("cable length 1 is"), "{}", stderr(&o));
    }
    // With --readings the offsets are removed first: the cable length is what must be
    // positive.
    let o = wirecal(&[
        "fk",
        "--profile",
        &lab(),
        "--readings",
        "--lengths",
        "0 0 0 0 0 0 0 0",
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
}

#[test]
fn fk_converges_only_when_the_residuals_match_the_reading_noise() {
    // Lengths of another robot (the agricultural one, 100 m across) cannot be explained by
    // the lab robot: not converged, exit 1, residuals printed.
    let agri = shipped_profile("agri-8x100m");
    let other = cable_lengths(&agri.robot, &agri.robot.workspace_centre()).unwrap();
    let o = wirecal(&[
        "fk",
        "--profile",
        &lab(),
        "--lengths",
        &lengths_text(&other),
        "--json",
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    let doc: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(doc["converged"], false);
    assert_eq!(doc["residuals"].as_array().unwrap().len(), 8);
    // Lengths of the lab robot scaled by 1.3: the solver settles, but far from the noise.
    let lab_profile = shipped_profile("lab-8x4m");
    let pose = Pose::from_array([0.2, -0.1, 1.2, 0.05, 0.0, 0.1]);
    let good = cable_lengths(&lab_profile.robot, &pose).unwrap();
    let scaled: Vec<f64> = good.iter().map(|s| s * 1.3).collect();
    let o = wirecal(&[
        "fk",
        "--profile",
        &lab(),
        "--lengths",
        &lengths_text(&scaled),
        "--json",
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    let doc: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(doc["converged"], false);
    // Good lengths, even with reading noise of about σ, converge (exit 0).
    let noisy: Vec<f64> = good
        .iter()
        .enumerate()
        .map(|(i, s)| s + if i % 2 == 0 { 0.0008 } else { -0.0008 })
        .collect();
    for lengths in [good, noisy] {
        let o = wirecal(&[
            "fk",
            "--profile",
            &lab(),
            "--lengths",
            &lengths_text(&lengths),
            "--json",
        ]);
        assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
        let doc: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
        assert_eq!(doc["converged"], true);
        assert!((doc["pose"][2].as_f64().unwrap() - 1.2).abs() < 1e-2);
    }
}

#[test]
fn ik_and_tension_refuse_absurd_rotations_and_far_away_poses() {
    for command in ["ik", "tension"] {
        for (pose, expect) in [
            ("0 0 1 1e155 0 0", "more than one turn"),
            ("0 0 1 7 0 0", "more than one turn"),
            ("10 0 1 0 0 0", "8.000 m outside the anchors' bounding box"),
            ("0 0 -1e300 0 0 0", "outside the anchors' bounding box"),
        ] {
            let o = wirecal(&[command, "--profile", &lab(), "--pose", pose]);
            assert_eq!(o.status.code(), Some(2), "{command} {pose}: {}", stderr(&o));
            assert!(stdout(&o).is_empty(), "{command} {pose}: {}", stdout(&o));
            assert!(
                stderr(&o).contains(expect),
                "{command} {pose}: {}",
                stderr(&o)
            );
            assert!(!stderr(&o).contains("NaN"), "{}", stderr(&o));
        }
    }
    // Just inside the rule (5 m outside, the diagonal is 5.55 m) is still answered.
    let o = wirecal(&["ik", "--profile", &lab(), "--pose", "7 0 1 0 0 0"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    // fk's start pose follows the same rule.
    let o = wirecal(&[
        "fk",
        "--profile",
        &lab(),
        "--lengths",
        "2 2 2 2 2 2 2 2",
        "--start",
        "50 0 1 0 0 0",
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("--start"), "{}", stderr(&o));
}

#[test]
fn degenerate_geometry_is_refused_with_the_reason() {
    let text = lab_text();
    // Every anchor at one point.
    let re = regex_lite_anchors(&text, |_| "[1.0, 1.0, 1.0]".to_owned());
    let e = Profile::parse(&re, "lab.yaml").unwrap_err().to_string();
    assert!(e.contains("all anchors are at one point"), "{e}");
    // Every anchor on one line.
    let re = regex_lite_anchors(&text, |k| format!("[{}.0, 0.0, 1.0]", k));
    let e = Profile::parse(&re, "lab.yaml").unwrap_err().to_string();
    assert!(e.contains("all anchors lie on one line"), "{e}");
    // Absurd magnitudes, each named by its field.
    refused(
        "anchor: [2.0, 1.5, 2.5]",
        "anchor: [1e308, 1.5, 2.5]",
        &["lab.yaml: wires[0].anchor:", "beyond any robot"],
    );
    refused(
        "anchor: [-2.0, 1.5, 2.5]",
        "anchor: [-2.0, 2e5, 2.5]",
        &["wires[1].anchor:", "at most 1e5 m"],
    );
    refused(
        "mass: 5.0",
        "mass: 1e300",
        &["platform.mass:", "beyond any robot"],
    );
    refused(
        "radius: 0.05",
        "radius: 1e200",
        &["wires[0].radius:", "beyond any robot"],
    );
    // Every shipped profile and simulator rig still loads.
    for name in ["lab-8x4m", "crane-7", "agri-8x100m"] {
        shipped_profile(name);
    }
}

/// The profile text with the `k`-th anchor (0-based) replaced by `with(k)`.
fn regex_lite_anchors(text: &str, with: impl Fn(usize) -> String) -> String {
    let mut k = 0;
    text.lines()
        .map(|line| match line.find("anchor: [") {
            Some(at) if !line.contains("anchor_sigma") => {
                let s = format!("{}anchor: {}", &line[..at], with(k));
                k += 1;
                s
            }
            _ => line.to_owned(),
        })
        .collect::<Vec<_>>()
        .join("\n")
}

#[test]
fn degenerate_profiles_fail_check_and_every_command() {
    let dir = Scratch::new("degenerate");
    let path = dir.write(
        "one-point.yaml",
        &regex_lite_anchors(&lab_text(), |_| "[1.0, 1.0, 1.0]".into()),
    );
    for args in [
        vec!["check", path.as_str()],
        vec!["workspace", "--profile", &path],
        vec!["plan", "--profile", &path, "--poses", "4"],
    ] {
        let o = wirecal(&args);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {}", stderr(&o));
        assert!(
            stderr(&o).contains("all anchors are at one point"),
            "{args:?}: {}",
            stderr(&o)
        );
    }
    let big = dir.write(
        "big.yaml",
        &lab_text().replacen("anchor: [2.0, 1.5, 2.5]", "anchor: [1e308, 1.5, 2.5]", 1),
    );
    let o = wirecal(&["workspace", "--profile", &big]);
    assert_eq!(o.status.code(), Some(2));
    assert!(!stderr(&o).contains("got inf"), "{}", stderr(&o));
    assert!(stderr(&o).contains("wires[0].anchor"), "{}", stderr(&o));
}

#[test]
fn names_have_a_length_limit_and_no_control_characters() {
    let long = "w".repeat(65536);
    refused(
        "name: w1",
        &format!("name: {long}"),
        &["wires[0]: name too long: 65536 characters, at most 64"],
    );
    refused(
        "robot: lab-8x4m",
        &format!("robot: {long}"),
        &["robot: name too long"],
    );
    refused(
        "label: nominal",
        &format!("label: {}", "l".repeat(300)),
        &["label: name too long: 300 characters"],
    );
    refused(
        "name: w1",
        "name: \"w\\e[31m1\"",
        &["wires[0]: name has a control character at position 2"],
    );
    // 64 characters are fine.
    let text = lab_text().replacen("name: w1", &format!("name: {}", "w".repeat(64)), 1);
    Profile::parse(&text, "lab.yaml").unwrap();
}

#[test]
fn tables_never_panic_on_long_names() {
    // A profile built in code is not limited by the loader: its tables clamp the column.
    let mut profile = shipped_profile("lab-8x4m");
    profile.robot.wires[0].name = "w".repeat(65536);
    let dir = Scratch::new("long");
    // The profile store refuses to write what would not load again: write the text as is.
    let path = dir.write("long.yaml", &profile.to_yaml());
    let o = wirecal(&["ik", "--profile", &path, "--pose", "0 0 1 0 0 0"]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("too long"), "{}", stderr(&o));
    assert!(stderr(&o).len() < 400, "{} bytes", stderr(&o).len());
    // The table code itself, on text past the format width limit.
    let width = wirecal::text::column_width(["w".repeat(70000).as_str()].into_iter(), 4, 64);
    assert_eq!(width, 64);
    let _ = format!("{:<width$}|", "w".repeat(70000));
}

#[test]
fn escape_sequences_never_reach_the_terminal_raw() {
    // A pose id with an escape sequence, in a samples file whose error names it.
    let dir = Scratch::new("escape");
    let csv = dir.write(
        "s.csv",
        "pose,x,y,z,rx,ry,rz,s1,s2,s3,s4,s5,s6,s7,s8\n\
         p\u{1b}]0;owned\u{7}\u{1b}[2J,,,,,,,1,1,1,1,1,1,1,1\n\
         p\u{1b}]0;owned\u{7}\u{1b}[2J,,,,,,,1,1,1,1,1,1,1,1\n",
    );
    let out = dir.0.join("out.yaml").display().to_string();
    let o = wirecal(&[
        "calibrate",
        "--profile",
        &lab(),
        "--samples",
        &csv,
        "--out",
        &out,
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let err = stderr(&o);
    assert!(!err.contains('\u{1b}') && !err.contains('\u{7}'), "{err:?}");
    assert!(err.contains("p\\u{1b}]0;owned\\u{7}\\u{1b}[2J"), "{err}");
    // The sanitiser keeps plain text as it is and makes C1 controls and bidi overrides
    // visible too.
    use wirecal::text::sanitize_for_terminal;
    assert_eq!(sanitize_for_terminal("w1  1.5\n"), "w1  1.5\n");
    assert_eq!(
        sanitize_for_terminal("a\u{9b}31m\u{202e}"),
        "a\\u{9b}31m\\u{202e}"
    );
}

#[test]
fn yaml_tags_hex_and_huge_numbers_are_refused_plainly() {
    refused(
        "radius: 0.05",
        "radius: !foo 0.05",
        &["wires[0].radius", "YAML tags are not allowed", "!foo"],
    );
    refused(
        "mass: 5.0",
        "mass: 0x10",
        &["platform.mass", "`0x10`", "hexadecimal"],
    );
    refused(
        "mass: 5.0",
        "mass: -0o17",
        &["hexadecimal, octal and binary"],
    );
    // 309 digits are 1e308, beyond any platform; 310 overflow. Neither is echoed whole.
    refused(
        "mass: 5.0",
        &format!("mass: 1{}", "0".repeat(308)),
        &["platform.mass: 1e308 kg is beyond any robot"],
    );
    refused(
        "mass: 5.0",
        &format!("mass: 1{}", "0".repeat(309)),
        &["platform.mass", "out of range", "(310 characters)"],
    );
    // And through `check`: exit 2.
    let dir = Scratch::new("tag");
    let path = dir.write(
        "tag.yaml",
        &lab_text().replacen("radius: 0.05", "radius: !foo 0.05", 1),
    );
    let o = wirecal(&["check", &path]);
    assert_eq!(o.status.code(), Some(2), "{}", stdout(&o));
    assert!(
        stderr(&o).contains("tags are not allowed"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn a_samples_file_with_a_byte_order_mark_is_read() {
    let profile = shipped_profile("lab-8x4m");
    let mut csv = String::from("\u{feff}pose,x,y,z,rx,ry,rz,s1,s2,s3,s4,s5,s6,s7,s8\n");
    for (k, p) in [[0.0, 0.0, 1.2], [0.3, 0.2, 1.0], [-0.3, 0.1, 1.4]]
        .iter()
        .enumerate()
    {
        let pose = Pose::from_array([p[0], p[1], p[2], 0.0, 0.0, 0.0]);
        let s = cable_lengths(&profile.robot, &pose).unwrap();
        let readings: Vec<String> = s
            .iter()
            .zip(&profile.robot.wires)
            .map(|(s, w)| format!("{:?}", s + w.offset))
            .collect();
        csv.push_str(&format!(
            "p{k},{},{},{},0,0,0,{}\n",
            p[0],
            p[1],
            p[2],
            readings.join(",")
        ));
    }
    let set = wirecal::calib::samples::read_csv(&csv, "bom.csv", 8).unwrap();
    assert_eq!(set.samples.len(), 3);
    assert_eq!(set.samples[0].id, "p0");
}

#[test]
fn requests_beyond_the_limits_are_refused_naming_the_limit() {
    let cases: &[(&[&str], &str)] = &[
        (&["plan", "--poses", "100000"], "at most 1000 poses"),
        (
            &["plan", "--poses", "10", "--candidates", "100000000"],
            "at most 100000 candidate poses",
        ),
        (&["workspace", "--cells", "100000"], "at most 200 cells"),
        // Every class free: 80 parameters, 100 000 candidates would need 1.7 GiB.
        (
            &[
                "plan",
                "--poses",
                "12",
                "--free",
                "anchors,attachments,axes,radii,offsets",
                "--candidates",
                "100000",
                "--pose-sigma",
                "0.001,0.002",
            ],
            "GiB of information factors (at most 1 GiB): draw at most",
        ),
    ];
    for (args, expect) in cases {
        let mut full = vec![args[0], "--profile"];
        let lab = lab();
        full.push(&lab);
        full.extend_from_slice(&args[1..]);
        let o = wirecal(&full);
        assert_eq!(o.status.code(), Some(2), "{full:?}: {}", stderr(&o));
        assert!(stderr(&o).contains(expect), "{full:?}: {}", stderr(&o));
    }
    // A robot of more than 64 wires is refused at load.
    let mut text = lab_text();
    let wires_at = text.find("  - name: w1").unwrap();
    let block = text[wires_at..].to_owned();
    for k in 0..8 {
        text.push_str(&block.replace("name: w", &format!("name: x{k}w")));
    }
    let e = Profile::parse(&text, "many.yaml").unwrap_err().to_string();
    assert!(e.contains("at most 64"), "{e}");
}

#[test]
fn a_script_label_too_long_is_refused_as_too_long() {
    let dir = Scratch::new("label");
    let script = dir.write(
        "long.script",
        &format!("changes winches\nlabel {}\n", "a".repeat(300)),
    );
    let out = dir.0.join("out").display().to_string();
    let o = wirecal(&[
        "replay",
        "--script",
        &script,
        "--sim",
        &repo_path("fixtures/sim/lab-moved.yaml")
            .display()
            .to_string(),
        "--out",
        &out,
    ]);
    assert_ne!(o.status.code(), Some(0));
    let err = stderr(&o);
    assert!(
        err.contains("line 2") && err.contains("too long (300 characters, at most 64)"),
        "{err}"
    );
    assert!(!err.contains("letters, digits"), "{err}");
}
