//! Profile loading, validation messages, atomic saving and exact round trips.

use crate::common::{SHIPPED, repo_path, shipped_profile};
use wirecal::profile::Profile;

const GOOD: &str = "\
format: wirecal-profile/1
robot: test-2
label: nominal
platform:
  mass: 10.0
  center_of_mass: [0, 0, 0.1]
wires:
  - name: w1
    anchor: [1, 1, 2]
    axis: [0, 0, 1]
    radius: 0.05
    attachment: [0.1, 0.1, 0]
    offset: 0.25
    tension: [10, 500]
  - name: w2
    anchor: [-1, 1, 2]
    axis: [0, 0, 1]
    radius: 0
    attachment: [-0.1, 0.1, 0]
    tension: [10, 500]
";

/// Replace the first occurrence of `from` in the good profile and return the error message.
fn error_for(from: &str, to: &str) -> String {
    assert!(GOOD.contains(from), "test bug: `{from}` not in the profile");
    let text = GOOD.replacen(from, to, 1);
    match Profile::parse(&text, "profiles/x.yaml") {
        Ok(_) => panic!("`{to}` was accepted"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn good_profile_loads_with_defaults() {
    let p = Profile::parse(GOOD, "good.yaml").unwrap();
    assert_eq!(p.robot_name, "test-2");
    assert_eq!(p.robot.wires.len(), 2);
    assert_eq!(p.robot.wires[0].offset, 0.25);
    assert_eq!(p.robot.wires[1].offset, 0.0);
    assert_eq!(p.robot.wires[1].radius, 0.0);
    assert_eq!(p.robot.platform.center_of_mass.z, 0.1);
    assert_eq!(p.robot.wires[0].tension.max, 500.0);
}

#[test]
fn errors_name_file_line_column_and_field() {
    let cases: &[(&str, &str, &str)] = &[
        (
            "    axis: [0, 0, 1]\n    radius: 0.05",
            "    axis: [0, 0, 0.2]\n    radius: 0.05",
            "profiles/x.yaml:10:11: wires[0].axis: not a unit vector (norm 0.20)",
        ),
        (
            "radius: 0.05",
            "radius: -0.05",
            "profiles/x.yaml:11:13: wires[0].radius: must not be negative",
        ),
        (
            "anchor: [-1, 1, 2]",
            "anchor: [-1, 1]",
            "profiles/x.yaml:16:13: wires[1].anchor: expected 3 numbers [x, y, z], found 2",
        ),
        (
            "anchor: [-1, 1, 2]",
            "anchor: [-1, 1, 2, 4]",
            "wires[1].anchor: expected 3 numbers [x, y, z], found 4",
        ),
        (
            "attachment: [0.1, 0.1, 0]",
            "attachment: [0.1, .nan, 0]",
            "profiles/x.yaml:12:23: wires[0].attachment[1]: not a finite number",
        ),
        (
            "mass: 10.0",
            "mass: .inf",
            "profiles/x.yaml:5:9: platform.mass: not a finite number",
        ),
        ("mass: 10.0", "mass: 0", "platform.mass: must be positive"),
        (
            "tension: [10, 500]",
            "tension: [600, 500]",
            "profiles/x.yaml:14:14: wires[0].tension: minimum tension 600 exceeds maximum 500",
        ),
        (
            "tension: [10, 500]",
            "tension: [-1, 500]",
            "wires[0].tension: minimum tension must not be negative",
        ),
        (
            "    offset: 0.25",
            "    offset: 0.25\n    colour: red",
            "profiles/x.yaml:14:5: wires[0]: unknown field `colour`",
        ),
        (
            "label: nominal",
            "label: nominal\nowner: me",
            "unknown field `owner`",
        ),
        (
            "format: wirecal-profile/1",
            "format: wirecal-profile/2",
            "profiles/x.yaml:1:9: format: unknown format `wirecal-profile/2`",
        ),
        (
            "name: w2",
            "name: w1",
            "wires: duplicate wire name `w1` (wires[0] and wires[1])",
        ),
        ("name: w2", "name: ''", "wire name must not be empty"),
        (
            "radius: 0.05",
            "radius: fast",
            "wires[0].radius: invalid type: string \"fast\"",
        ),
        ("robot: test-2\n", "", "missing field `robot`"),
        (
            "    tension: [10, 500]\n  - name: w2",
            "    tension: [10, 500]\n  - nme: w2",
            "unknown field `nme`",
        ),
    ];
    for (from, to, expected) in cases {
        let msg = error_for(from, to);
        assert!(
            msg.contains(expected),
            "replacing `{from}` by `{to}`:\n  got      {msg}\n  expected {expected}"
        );
    }
}

#[test]
fn fewer_than_two_wires_is_rejected() {
    let one = &GOOD[..GOOD.find("  - name: w2").unwrap()];
    let msg = Profile::parse(one, "one.yaml").unwrap_err().to_string();
    assert!(msg.contains("at least 2 wires, found 1"), "{msg}");
    assert!(msg.starts_with("one.yaml:8:"), "{msg}");
}

#[test]
fn nearly_unit_axes_are_normalised_and_others_rejected() {
    // Within 1e-6: normalised silently.
    let (p, warnings) = Profile::parse_with_warnings(
        &GOOD.replacen("axis: [0, 0, 1]", "axis: [0, 0, 1.0000005]", 1),
        "a.yaml",
    )
    .unwrap();
    assert_eq!(p.robot.wires[0].axis.z, 1.0);
    assert!(warnings.is_empty(), "{warnings:?}");
    // Hand-typed to three digits: normalised, with a warning that names the field.
    let (p, warnings) = Profile::parse_with_warnings(
        &GOOD.replacen("axis: [0, 0, 1]", "axis: [0.707, 0, 0.707]", 1),
        "a.yaml",
    )
    .unwrap();
    assert!((p.robot.wires[0].axis.norm() - 1.0).abs() < 1e-15);
    assert!((p.robot.wires[0].axis.x - 0.5f64.sqrt()).abs() < 1e-15);
    assert_eq!(warnings.len(), 1);
    assert!(
        warnings[0].starts_with("a.yaml: wires[0].axis: norm 0.999849"),
        "{warnings:?}"
    );
    // Beyond 1e-3: rejected.
    let msg = error_for("axis: [0, 0, 1]", "axis: [0, 0, 1.01]");
    assert!(msg.contains("not a unit vector (norm 1.01)"), "{msg}");
    let msg = error_for("axis: [0, 0, 1]", "axis: [0, 0, 0]");
    assert!(msg.contains("not a unit vector (norm 0.00)"), "{msg}");
}

#[test]
fn garbage_never_panics() {
    let inputs = [
        "",
        "---",
        "[1, 2, 3]",
        "format: wirecal-profile/1\nwires: 7",
        "format: [",
        "\u{0}\u{1}\u{2}",
        "wires:\n  - name: w1\n    anchor: {a: 1}",
        &"a: [".repeat(200),
    ];
    for text in inputs {
        assert!(Profile::parse(text, "g.yaml").is_err());
    }
    // Every truncation of a good profile is either valid or a clean error.
    for cut in 0..GOOD.len() {
        if GOOD.is_char_boundary(cut) {
            let _ = Profile::parse(&GOOD[..cut], "cut.yaml");
        }
    }
}

#[test]
fn save_then_load_round_trips_exactly() {
    let dir = std::env::temp_dir().join(format!("wirecal-profile-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for name in SHIPPED {
        let p = shipped_profile(name);
        let path = dir.join(format!("{name}.yaml"));
        p.save(&path).unwrap();
        let again = Profile::load(&path).unwrap();
        assert_eq!(p, again, "{name}");
        // Saving what was loaded writes the same text again.
        again.save(&path).unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap(), p.to_yaml());
    }
    // Awkward values survive too: tiny, huge, negative zero, names that look like numbers.
    let mut p = Profile::parse(GOOD, "g").unwrap();
    p.robot_name = "1.5".into();
    p.label = "after move: pillars #3".into();
    p.robot.wires[0].anchor.x = 1e-300;
    // Within the 1e5 m a profile allows (see wirecal-profile(5)), with all 17 digits.
    p.robot.wires[0].anchor.y = -98_765.432_109_876_54;
    p.robot.wires[0].offset = -0.0;
    p.robot.wires[1].name = "yes".into();
    let path = dir.join("awkward.yaml");
    p.save(&path).unwrap();
    let again = Profile::load(&path).unwrap();
    assert_eq!(again.robot_name, "1.5");
    assert_eq!(again.label, "after move: pillars #3");
    assert_eq!(again.robot.wires[0].anchor, p.robot.wires[0].anchor);
    assert_eq!(again.robot.wires[1].name, "yes");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn save_is_atomic_and_leaves_no_temporary_files() {
    let dir = std::env::temp_dir().join(format!("wirecal-atomic-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("p.yaml");
    std::fs::write(&path, "old contents").unwrap();
    let p = shipped_profile("lab-8x4m");
    p.save(&path).unwrap();
    assert_eq!(Profile::load(&path).unwrap(), p);
    let names: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names, vec![std::ffi::OsString::from("p.yaml")]);
    // A save that cannot happen leaves the old file as it was.
    let missing = dir.join("no-such-dir").join("p.yaml");
    assert!(p.save(&missing).is_err());
    assert!(path.exists());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn unreadable_file_names_the_path() {
    let msg = Profile::load(&repo_path("profiles/does-not-exist.yaml"))
        .unwrap_err()
        .to_string();
    assert!(msg.contains("does-not-exist.yaml"), "{msg}");
}
