//! Export to the controllers and the profile store: plans, writes, verification, a failure
//! part-way and the rerun that finishes; store, history and diff.

mod common;

use std::sync::{Arc, Mutex};
use std::time::{Duration, UNIX_EPOCH};

use common::{repo_path, shipped_profile};
use nalgebra::Vector3;
use wirecal::export::{apply, plan};
use wirecal::link::protocol::keys;
use wirecal::link::{Link, LinkConfig, PortSpec, Transport, TransportError, pipe_pair};
use wirecal::profile::Profile;
use wirecal::profile::diff::diff;
use wirecal::profile::store::{history, store, utc_stamp};
use wirecal::sim::{Scenario, SimRig, SimServer};

/// A transport that loses every SET frame for one controller: a cable fault on its drop.
struct LosesSetsTo {
    inner: Box<dyn Transport>,
    prefix: String,
}

impl Transport for LosesSetsTo {
    fn read(&mut self, buf: &mut [u8], timeout: Duration) -> Result<usize, TransportError> {
        self.inner.read(buf, timeout)
    }
    fn write_all(&mut self, bytes: &[u8]) -> Result<(), TransportError> {
        let text = String::from_utf8_lossy(bytes);
        if text.starts_with(&self.prefix) && text.contains(",SET,") {
            return Ok(());
        }
        self.inner.write_all(bytes)
    }
    fn name(&self) -> String {
        "lossy".into()
    }
}

fn calibrated(nominal: &Profile) -> Profile {
    let mut p = nominal.clone();
    for (i, w) in p.robot.wires.iter_mut().enumerate() {
        w.anchor += Vector3::new(0.01 * i as f64, -0.02, 0.005);
        w.offset += 0.001 * (i as f64 + 1.0);
    }
    p
}

fn link_to(rig: &Arc<Mutex<SimRig>>, lossy_node: Option<u8>) -> (Link, SimServer) {
    let (host, rig_end) = pipe_pair();
    let server = SimServer::spawn_shared(rig.clone(), rig_end);
    let transport: Box<dyn Transport> = match lossy_node {
        Some(n) => Box::new(LosesSetsTo {
            inner: Box::new(host),
            prefix: format!("${n},"),
        }),
        None => Box::new(host),
    };
    let link = Link::open(
        vec![PortSpec::Transport(transport)],
        LinkConfig::default(),
        None,
    )
    .unwrap();
    (link, server)
}

#[test]
fn export_writes_saves_verifies_and_finishes_after_a_failure() {
    let nominal = shipped_profile("lab-8x4m");
    let scenario = Scenario::exact(nominal.clone(), 1);
    let rig = Arc::new(Mutex::new(SimRig::new(&scenario)));
    let target = calibrated(&nominal);

    // A lost SET on controller 5: w1…w4 end up updated, w5 failed, w6…w8 not reached.
    {
        let (link, _server) = link_to(&rig, Some(5));
        let h = link.handle();
        let plans = plan(&h, &target).unwrap();
        assert!(plans.iter().all(|p| !p.changes.is_empty()));
        assert!(
            plans[0]
                .changes
                .iter()
                .any(|c| c.key == keys::ENCODER_OFFSET)
        );
        let outcome = apply(&h, &plans);
        assert_eq!(outcome.updated, vec!["w1", "w2", "w3", "w4"]);
        assert_eq!(outcome.failed.as_ref().unwrap().0, "w5");
        assert!(
            outcome.failed.as_ref().unwrap().1.contains("SET"),
            "{:?}",
            outcome.failed
        );
        assert_eq!(outcome.not_reached, vec!["w6", "w7", "w8"]);
    }
    {
        let r = rig.lock().unwrap();
        // Saved on the updated controllers, the old values on the others.
        let saved = |i: usize| r.saved_parameter(i, keys::ENCODER_OFFSET).unwrap();
        assert_eq!(saved(0), target.robot.wires[0].offset);
        assert_eq!(saved(5), nominal.robot.wires[5].offset);
    }
    // Running again only touches what still differs, and finishes the job.
    {
        let (link, _server) = link_to(&rig, None);
        let h = link.handle();
        let plans = plan(&h, &target).unwrap();
        let pending: Vec<&str> = plans
            .iter()
            .filter(|p| !p.changes.is_empty())
            .map(|p| p.wire.as_str())
            .collect();
        assert_eq!(pending, vec!["w5", "w6", "w7", "w8"]);
        let outcome = apply(&h, &plans);
        assert!(outcome.complete());
        assert_eq!(outcome.updated.len(), 4);
        assert_eq!(outcome.unchanged.len(), 4);
        // And a third run has nothing to do.
        let plans = plan(&h, &target).unwrap();
        assert!(plans.iter().all(|p| p.changes.is_empty()));
    }
    let r = rig.lock().unwrap();
    for (i, w) in target.robot.wires.iter().enumerate() {
        assert_eq!(r.saved_parameter(i, keys::ANCHOR_X).unwrap(), w.anchor.x);
        assert_eq!(
            r.saved_parameter(i, keys::ENCODER_OFFSET).unwrap(),
            w.offset
        );
    }
}

#[test]
fn export_cli_dry_run_lists_changes_and_writes_nothing() {
    let dir = std::env::temp_dir().join(format!("wirecal-export-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("cal.yaml");
    calibrated(&shipped_profile("lab-8x4m"))
        .save(&path)
        .unwrap();
    let scenario = repo_path("fixtures/sim/lab-moved.yaml");
    let run = |extra: &[&str]| {
        std::process::Command::new(env!("CARGO_BIN_EXE_wirecal"))
            .arg("export")
            .arg(&path)
            .arg("--sim")
            .arg(&scenario)
            .args(extra)
            .output()
            .unwrap()
    };
    let o = run(&["--dry-run", "--json"]);
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let doc: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(doc["dry_run"], true);
    assert!(doc["outcome"].is_null());
    assert_eq!(doc["plan"].as_array().unwrap().len(), 8);
    assert!(doc["plan"][1]["changes"].as_array().unwrap().len() >= 2);
    let o = run(&[]);
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(String::from_utf8_lossy(&o.stdout).contains("exported: 8 updated and verified"));
    // No backend: a usage error.
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_wirecal"))
        .arg("export")
        .arg(&path)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn utc_stamps_are_calendar_correct() {
    let at = |secs: u64| utc_stamp(UNIX_EPOCH + Duration::from_secs(secs));
    assert_eq!(
        at(0),
        ("19700101T000000Z".into(), "1970-01-01T00:00:00Z".into())
    );
    // 2024-02-29 12:34:56 (a leap day) and 2026-12-13 23:45:00.
    assert_eq!(at(1_709_210_096).1, "2024-02-29T12:34:56Z");
    assert_eq!(at(1_797_205_500).0, "20261213T234500Z");
}

#[test]
fn store_never_overwrites_and_history_lists_in_time_order() {
    let root = std::env::temp_dir().join(format!("wirecal-store-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let nominal = shipped_profile("lab-8x4m");
    let t0 = UNIX_EPOCH + Duration::from_secs(1_797_205_500);
    let first = store(&nominal, &root, t0, None).unwrap();
    assert!(
        first.ends_with("lab-8x4m/20261213T234500Z-nominal.yaml"),
        "{}",
        first.display()
    );
    // The same second and label again (a replay run twice): `-2`, the first file untouched.
    let before = std::fs::read(&first).unwrap();
    let again = store(&nominal, &root, t0, None).unwrap();
    assert!(
        again.ends_with("lab-8x4m/20261213T234500Z-nominal-2.yaml"),
        "{}",
        again.display()
    );
    assert_eq!(std::fs::read(&first).unwrap(), before);
    std::fs::remove_file(&again).unwrap();
    let mut moved = calibrated(&nominal);
    moved.label = "winches moved".into();
    let second = store(
        &moved,
        &root,
        t0 + Duration::from_secs(3600),
        Some("ab".repeat(32)),
    )
    .unwrap();
    assert!(
        second
            .display()
            .to_string()
            .ends_with("20261214T004500Z-winches-moved.yaml")
    );
    let loaded = Profile::load(&second).unwrap();
    let prov = loaded.provenance.unwrap();
    assert_eq!(prov.created, "2026-12-14T00:45:00Z");
    assert_eq!(
        prov.previous.as_deref(),
        Some(first.display().to_string().as_str())
    );
    assert_eq!(
        prov.session_sha256.as_deref(),
        Some("ab".repeat(32).as_str())
    );
    let h = history(&root, "lab-8x4m").unwrap();
    assert_eq!(h.len(), 2);
    assert_eq!(h[0].label, "nominal");
    assert_eq!(h[1].label, "winches moved");
    assert!(
        history(&root, "nobody")
            .unwrap_err()
            .to_string()
            .contains("no stored profiles")
    );
    // No temporary files left behind.
    let names: Vec<String> = std::fs::read_dir(root.join("lab-8x4m"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(names.iter().all(|n| !n.starts_with('.')), "{names:?}");
    std::fs::remove_dir_all(&root).unwrap();
}

#[test]
fn diff_reports_changes_with_significance() {
    let a = shipped_profile("lab-8x4m");
    let mut b = a.clone();
    b.robot.wires[0].anchor.x += 0.010;
    b.robot.wires[1].offset += 0.0005;
    b.estimated[0].anchor = Some(Vector3::repeat(0.002));
    b.estimated[1].offset = Some(0.001);
    b.robot.wires.pop();
    let d = diff(&a, &b);
    assert_eq!(d.removed, vec!["w8"]);
    let ax = d
        .changes
        .iter()
        .find(|c| c.wire == "w1" && c.parameter == "anchor.x")
        .unwrap();
    assert!((ax.change - 0.010).abs() < 1e-12);
    assert_eq!(ax.significant, Some(true));
    let off = d
        .changes
        .iter()
        .find(|c| c.wire == "w2" && c.parameter == "offset")
        .unwrap();
    assert_eq!(off.significant, Some(false));
    assert_eq!(d.changes.len(), 2);
    // The CLI table in mm.
    let dir = std::env::temp_dir().join(format!("wirecal-diff-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    a.save(&dir.join("a.yaml")).unwrap();
    b.save(&dir.join("b.yaml")).unwrap();
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_wirecal"))
        .args(["profile", "diff"])
        .arg(dir.join("a.yaml"))
        .arg(dir.join("b.yaml"))
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(0));
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        out.contains("anchor.x") && out.contains("10.00 mm") && out.contains("yes"),
        "{out}"
    );
    assert!(out.contains("w8       removed"), "{out}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn completions_are_generated() {
    for shell in ["bash", "zsh", "fish"] {
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_wirecal"))
            .args(["completions", shell])
            .output()
            .unwrap();
        assert_eq!(o.status.code(), Some(0));
        let text = String::from_utf8_lossy(&o.stdout);
        assert!(
            text.contains("calibrate") && text.contains("export"),
            "{shell}"
        );
    }
}
