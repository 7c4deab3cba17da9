//! Issue 18's consistency points: angles in degrees in the `fk` and `plan` tables, one pose
//! name style (p1), `plan` without an external pose says why in one sentence, and a replay
//! does not name another machine's temporary directory.

use std::process::{Command, Output};

use wirecal::model::{Pose, cable_lengths};
use wirecal::profile::Profile;

fn wirecal(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_wirecal"))
        .args(args)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .unwrap()
}

fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

/// `plan` of 12 poses on the lab robot, with `extra` arguments.
fn plan(extra: &[&str]) -> Output {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("plan.yaml");
    let mut args = vec![
        "plan",
        "--profile",
        "profiles/lab-8x4m.yaml",
        "--poses",
        "12",
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    wirecal(&args)
}

#[test]
fn the_fk_table_gives_the_rotation_in_degrees() {
    let profile = Profile::load(std::path::Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/profiles/lab-8x4m.yaml"
    )))
    .unwrap();
    let truth = [0.4, 0.3, 1.5, 0.0, 0.0, 0.2];
    let lengths = cable_lengths(&profile.robot, &Pose::from_array(truth)).unwrap();
    let list: Vec<String> = lengths.iter().map(|s| format!("{s:?}")).collect();
    let o = wirecal(&[
        "fk",
        "--profile",
        "profiles/lab-8x4m.yaml",
        "--lengths",
        &list.join(" "),
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let out = text(&o);
    let line = out.lines().find(|l| l.starts_with("rotation")).unwrap();
    assert!(line.ends_with('°'), "{line}");
    // 0.2 rad about z is 11.459156°.
    assert!(line.contains("rz 11.459156"), "{line}");
}

#[test]
fn the_plan_table_is_in_degrees_with_the_wizards_pose_names() {
    let o = plan(&["--pose-sigma", "0.0005,0.001"]);
    let all = text(&o);
    assert_eq!(o.status.code(), Some(0), "{all}");
    assert!(all.contains("rx °"), "{all}");
    assert!(all.lines().any(|l| l.starts_with("p1 ")), "{all}");
    assert!(!all.contains("p01"), "{all}");
}

#[test]
fn plan_without_an_external_pose_says_why_in_one_sentence() {
    let o = plan(&[]);
    let all = text(&o);
    assert_ne!(o.status.code(), Some(0), "{all}");
    assert!(all.contains("cannot fix the world frame"), "{all}");
    assert!(all.contains("--pose-sigma"), "{all}");
    // Not every parameter's name, and not "plan more poses", which would not help.
    assert!(all.matches("anchor.").count() <= 1, "{all}");
    assert!(!all.contains("plan more poses"), "{all}");
    assert_eq!(all.trim().lines().count(), 1, "{all}");
}

#[test]
fn a_replay_does_not_name_the_live_sessions_temporary_directory() {
    let dir = tempfile::tempdir().unwrap();
    let o = wirecal(&[
        "replay",
        "fixtures/sessions/lab-moved.jsonl",
        "--out",
        dir.path().to_str().unwrap(),
    ]);
    let all = text(&o);
    assert_eq!(o.status.code(), Some(0), "{all}");
    assert!(!all.contains("wirecal-replay-regen"), "{all}");
    assert!(all.contains("is not on this machine"), "{all}");
}
