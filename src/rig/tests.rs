use super::*;

const GOOD: &str = "\
format: wirecal-rig/1
robot: lab-8x4m
drives:
  - wire: w1
    kind: odrive
    port: /dev/ttyACM0
    axis: 0
    drum_radius: 0.03
    gear_ratio: 5.0
    direction: 1
    torque_constant: 0.083
  - wire: w2
    kind: odrive
    port: /dev/ttyACM0
    axis: 1
    drum_radius: 0.03
    gear_ratio: 5
    direction: -1
    torque_constant: 0.083
    friction: 2.5
  - wire: w3
    kind: wirecal
    port: /dev/ttyUSB0
    axis: 3
";

fn err(text: &str) -> String {
    Rig::parse(text, "rig.yaml").unwrap_err().0
}

#[test]
fn a_good_rig_reads_with_its_mechanics_and_lines() {
    let rig = Rig::parse(GOOD, "rig.yaml").unwrap();
    assert_eq!(rig.robot, "lab-8x4m");
    assert_eq!(rig.drives.len(), 3);
    let w2 = rig.drive("w2").unwrap();
    assert_eq!(
        (w2.kind, w2.axis, w2.baud),
        (DriveKind::Odrive, 1, DEFAULT_BAUD)
    );
    assert_eq!(w2.line, Some(12));
    let m = w2.mechanics.unwrap();
    assert_eq!((m.gear_ratio, m.direction, m.friction), (5.0, -1.0, 2.5));
    assert_eq!(rig.drive("w3").unwrap().mechanics, None);
    let ports = rig.ports();
    assert_eq!(ports.len(), 2);
    assert_eq!(ports[0].1, DriveKind::Odrive);
}

#[test]
fn two_wires_on_one_axis_are_named_with_the_line() {
    let text = GOOD.replace("    axis: 1\n", "    axis: 0\n");
    let e = err(&text);
    assert!(e.starts_with("rig.yaml:12: drives[1]:"), "{e}");
    assert!(
        e.contains("w1 and w2 are both on /dev/ttyACM0 axis 0"),
        "{e}"
    );
}

#[test]
fn a_wire_driven_twice_is_refused() {
    let text = GOOD.replace("wire: w3", "wire: w1");
    let e = err(&text);
    assert!(e.starts_with("rig.yaml:21: drives[2]:"), "{e}");
    assert!(e.contains("wire `w1` is driven twice"), "{e}");
}

#[test]
fn two_protocols_on_one_port_are_refused() {
    let text = GOOD.replace("/dev/ttyUSB0", "/dev/ttyACM0");
    let e = err(&text);
    assert!(e.contains("one port speaks one protocol"), "{e}");
}

#[test]
fn an_odrive_axis_out_of_range_and_missing_mechanics_are_named() {
    let e = err(&GOOD.replace("    axis: 1\n", "    axis: 2\n"));
    assert!(
        e.contains("axis 2 is out of range for a odrive drive: give ODrive axis 0 or 1"),
        "{e}"
    );
    let e = err(&GOOD.replacen("    gear_ratio: 5.0\n", "", 1));
    assert!(e.starts_with("rig.yaml:4: drives[0]: w1:"), "{e}");
    assert!(e.contains("missing gear_ratio"), "{e}");
}

#[test]
fn bad_values_are_located_by_the_parser() {
    let e = err(&GOOD.replace("direction: -1", "direction: 2"));
    assert!(e.starts_with("rig.yaml:18:"), "{e}");
    assert!(e.contains("direction must be 1 or -1"), "{e}");
    let e = err(&GOOD.replace(
        "drum_radius: 0.03\n    gear_ratio: 5\n",
        "drum_radius: -0.03\n    gear_ratio: 5\n",
    ));
    assert!(e.starts_with("rig.yaml:16:"), "{e}");
    assert!(e.contains("must be positive"), "{e}");
    let e = err(&GOOD.replace("kind: wirecal", "kind: roboclaw"));
    assert!(e.starts_with("rig.yaml:22:"), "{e}");
    assert!(e.contains("roboclaw"), "{e}");
    let e = err(&GOOD.replace("friction: 2.5", "fricton: 2.5"));
    assert!(e.contains("fricton"), "{e}");
    let e = err(&GOOD.replace("wirecal-rig/1", "wirecal-rig/9"));
    assert!(e.contains("this wirecal reads `wirecal-rig/1`"), "{e}");
}

#[test]
fn the_rig_must_drive_exactly_the_profiles_wires() {
    let profile = crate::profile::Profile::load(Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/profiles/lab-8x4m.yaml"
    )))
    .unwrap();
    let rig = Rig::parse(GOOD, "rig.yaml").unwrap();
    let e = rig.check_profile(&profile).unwrap_err().0;
    assert!(e.contains("no drive for wires w4, w5, w6, w7, w8"), "{e}");
    let other = Rig::parse(&GOOD.replace("wire: w3", "wire: w9"), "rig.yaml").unwrap();
    let e = other.check_profile(&profile).unwrap_err().0;
    assert!(
        e.starts_with("rig.yaml:21: wire `w9` is not in the profile"),
        "{e}"
    );
    let e = Rig::parse(&GOOD.replace("lab-8x4m", "crane"), "rig.yaml")
        .unwrap()
        .check_profile(&profile)
        .unwrap_err()
        .0;
    assert!(
        e.contains("robot `crane` but the profile is of `lab-8x4m`"),
        "{e}"
    );
}

#[test]
fn a_rig_with_adapter_drives_waits_longer_for_answers() {
    let base = LinkConfig::default();
    let mixed = Rig::parse(GOOD, "rig.yaml").unwrap();
    let config = mixed.link_config(base);
    assert_eq!(config.request_timeout, ADAPTER_REQUEST_TIMEOUT);
    assert_eq!(config.retries, base.retries);
    assert_eq!(config.heartbeat, base.heartbeat);
    let wirecal_only = "\
format: wirecal-rig/1
robot: lab-8x4m
drives:
  - wire: w3
    kind: wirecal
    port: /dev/ttyUSB0
    axis: 3
";
    let rig = Rig::parse(wirecal_only, "rig.yaml").unwrap();
    assert_eq!(rig.link_config(base), base);
}
