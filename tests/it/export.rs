//! Export to the controllers and the profile store: plans, writes, verification, a failure
//! part-way and the rerun that finishes; store, history and diff.

use std::sync::{Arc, Mutex};
use std::time::{Duration, UNIX_EPOCH};

use crate::common::{repo_path, shipped_profile};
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
            .arg("--store")
            .arg(dir.join("store"))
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

// ---------------------------------------------------------------------------------------------
// The rig check, the backup and the restore, over `wirecal sim --pty`
// ---------------------------------------------------------------------------------------------

/// `wirecal sim --pty` on a scenario, in a child process: the pty's path, and the child.
struct SimPty {
    child: std::process::Child,
    path: String,
}

impl SimPty {
    fn start(scenario: &str) -> SimPty {
        use std::io::BufRead as _;
        let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_wirecal"))
            .args(["sim", "--pty", "--scenario"])
            .arg(repo_path(scenario))
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        let mut line = String::new();
        std::io::BufReader::new(child.stdout.take().unwrap())
            .read_line(&mut line)
            .unwrap();
        let path = line.trim().to_owned();
        assert!(path.starts_with("/dev/"), "{path:?}");
        SimPty { child, path }
    }

    /// What every controller of the lab rig holds now, read over the pty.
    fn controllers(&self) -> Vec<wirecal::export::ControllerState> {
        let link = Link::open(
            vec![PortSpec::Serial(wirecal::link::SerialConfig::new(
                &self.path, 230_400,
            ))],
            LinkConfig::default(),
            None,
        )
        .unwrap();
        let lab = shipped_profile("lab-8x4m");
        wirecal::export::read_rig(&link.handle(), &lab).unwrap().0
    }

    fn export(&self, args: &[&std::ffi::OsStr]) -> std::process::Output {
        std::process::Command::new(env!("CARGO_BIN_EXE_wirecal"))
            .arg("export")
            .args(args)
            .arg("--port")
            .arg(&self.path)
            .output()
            .unwrap()
    }
}

impl Drop for SimPty {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn scratch(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("wirecal-export-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn backups(store: &std::path::Path) -> Vec<std::path::PathBuf> {
    let mut files: Vec<_> = std::fs::read_dir(store.join("lab-8x4m/controllers"))
        .map(|d| d.filter_map(|e| e.ok().map(|e| e.path())).collect())
        .unwrap_or_default();
    files.sort();
    files
}

#[test]
fn another_robots_profile_is_refused_and_writes_nothing() {
    let sim = SimPty::start("fixtures/sim/lab-moved.yaml");
    let dir = scratch("refused");
    let store = dir.join("store");
    let before = sim.controllers();
    for (profile, why) in [
        (
            "profiles/crane-7.yaml",
            "belongs to robot `lab-8x4m`, the profile is for `crane-7`",
        ),
        (
            "profiles/crane-7.yaml",
            "a winch controller at address 8; the profile has 7 wires",
        ),
        (
            "profiles/agri-8x100m.yaml",
            "the profile is for `agri-8x100m`",
        ),
    ] {
        let o = sim.export(&[
            repo_path(profile).as_os_str(),
            "--yes".as_ref(),
            "--store".as_ref(),
            store.as_os_str(),
        ]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{profile}: {err}");
        assert!(err.contains(why), "{profile}: {err}");
        assert!(err.contains("nothing was written"), "{err}");
    }
    // --force must name the profile's robot, not the rig's.
    let o = sim.export(&[
        repo_path("profiles/crane-7.yaml").as_os_str(),
        "--force".as_ref(),
        "lab-8x4m".as_ref(),
        "--store".as_ref(),
        store.as_os_str(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--force must name it"));
    assert_eq!(
        sim.controllers(),
        before,
        "a refused export changed a controller"
    );
    assert!(!store.exists(), "a refused export wrote a backup");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn backup_and_restore_round_trip_over_wirecal_sim_pty() {
    let sim = SimPty::start("fixtures/sim/lab-moved.yaml");
    let dir = scratch("restore");
    let store = dir.join("store");
    let before = sim.controllers();
    let target = calibrated(&shipped_profile("lab-8x4m"));
    let path = dir.join("cal.yaml");
    target.save(&path).unwrap();
    let o = sim.export(&[path.as_os_str(), "--store".as_ref(), store.as_os_str()]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(out.contains("exported: 8 updated and verified"), "{out}");
    let kept = backups(&store);
    assert_eq!(kept.len(), 1, "{kept:?}");
    assert!(out.contains(&kept[0].display().to_string()), "{out}");
    // The backup holds what the controllers held before, names and serials included.
    let backup = wirecal::export::load_backup(&kept[0]).unwrap();
    assert_eq!(backup.robot, "lab-8x4m");
    assert_eq!(backup.controllers, before);
    let after = sim.controllers();
    assert_ne!(after, before);
    for (state, wire) in after.iter().zip(&target.robot.wires) {
        assert_eq!(state.parameters[keys::ANCHOR_X], wire.anchor.x);
        assert_eq!(state.robot.as_deref(), Some("lab-8x4m"));
        assert_eq!(state.wire.as_deref(), Some(wire.name.as_str()));
    }
    // Restore: back to what the backup holds, itself backed up first.
    let o = sim.export(&[
        "--restore".as_ref(),
        kept[0].as_os_str(),
        "--store".as_ref(),
        store.as_os_str(),
    ]);
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert_eq!(sim.controllers(), before);
    assert_eq!(backups(&store).len(), 2);
    // A second restore has nothing to write, and writes no backup.
    let o = sim.export(&[
        "--restore".as_ref(),
        kept[0].as_os_str(),
        "--store".as_ref(),
        store.as_os_str(),
    ]);
    assert_eq!(o.status.code(), Some(0));
    assert!(String::from_utf8_lossy(&o.stdout).contains("8 already up to date"));
    assert_eq!(backups(&store).len(), 2);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_controller_replaced_since_the_last_export_is_named() {
    use wirecal::export::{latest_backup, read_rig, rig_mismatches, write_backup};
    let nominal = shipped_profile("lab-8x4m");
    let rig = Arc::new(Mutex::new(SimRig::new(&Scenario::exact(
        nominal.clone(),
        1,
    ))));
    let store = scratch("serial");
    let (link, _server) = link_to(&rig, None);
    let h = link.handle();
    let (states, extra) = read_rig(&h, &nominal).unwrap();
    assert_eq!(extra, None);
    assert!(rig_mismatches(&nominal, &states, extra, None).is_empty());
    write_backup(&store, "lab-8x4m", &states, std::time::SystemTime::now()).unwrap();
    rig.lock().unwrap().swap_controller(2, "SN-NEW-3");
    let (states, extra) = read_rig(&h, &nominal).unwrap();
    let last = latest_backup(&store, "lab-8x4m").unwrap();
    assert_eq!(
        rig_mismatches(&nominal, &states, extra, last.as_ref()),
        vec![
            "controller 3 (w3) has serial SN-NEW-3 but had SIM-0003 at the last export (a replaced controller?)"
        ]
    );
    std::fs::remove_dir_all(&store).unwrap();
}

#[test]
fn diff_of_two_different_robots_warns() {
    let (lab, crane) = (shipped_profile("lab-8x4m"), shipped_profile("crane-7"));
    let warning = diff(&lab, &crane).warning.expect("a warning");
    assert!(warning.contains("`lab-8x4m` and `crane-7`"), "{warning}");
    assert_eq!(diff(&lab, &calibrated(&lab)).warning, None);
    let run = |b: &str| {
        std::process::Command::new(env!("CARGO_BIN_EXE_wirecal"))
            .args(["profile", "diff"])
            .arg(repo_path("profiles/lab-8x4m.yaml"))
            .arg(repo_path(b))
            .output()
            .unwrap()
    };
    let o = run("profiles/crane-7.yaml");
    assert_eq!(o.status.code(), Some(0));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("warning: the profiles are of different robots"),
        "{err}"
    );
    let o = run("profiles/lab-8x4m.yaml");
    assert!(
        o.stderr.is_empty(),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
}

#[test]
fn on_a_terminal_the_export_asks_and_a_no_writes_nothing() {
    let dir = scratch("confirm");
    let store = dir.join("store");
    let path = dir.join("cal.yaml");
    calibrated(&shipped_profile("lab-8x4m"))
        .save(&path)
        .unwrap();
    let run = |answer: &[u8]| {
        // stdin is the slave side of a pseudo-terminal; the answer is typed on the master.
        let pty = wirecal::link::Pty::open().unwrap();
        let (mut master, guard) = pty.into_parts();
        let stdin = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .open(guard.path())
            .unwrap();
        master.write_all(answer).unwrap();
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_wirecal"))
            .arg("export")
            .arg(&path)
            .arg("--sim")
            .arg(repo_path("fixtures/sim/lab-moved.yaml"))
            .arg("--store")
            .arg(&store)
            .stdin(stdin)
            .output()
            .unwrap();
        drop(guard);
        o
    };
    let o = run(b"n\n");
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("w1 (controller 1):"), "{err}");
    assert!(err.contains("write these changes? [y/N]"), "{err}");
    assert!(err.contains("not confirmed: nothing was written"), "{err}");
    assert!(!store.exists());
    let o = run(b"y\n");
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(String::from_utf8_lossy(&o.stdout).contains("exported: 8 updated and verified"));
    assert_eq!(backups(&store).len(), 1);
    std::fs::remove_dir_all(&dir).unwrap();
}
