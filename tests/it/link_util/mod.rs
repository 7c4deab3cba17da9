//! Shared helpers for the link tests: a scripted session that runs the same against the
//! in-process simulator and over a pseudo-terminal, and event waiting with generous limits.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use wirecal::link::protocol::{Address, Faults, Message, Mode, keys};
use wirecal::link::{Link, LinkEvent, NodeInfo};
use wirecal::sim::Scenario;

/// Everything in these tests waits at most this long for something that should happen.
pub const PATIENCE: Duration = Duration::from_secs(10);

pub fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("fixtures/sim")
        .join(name)
}

pub fn lab() -> Scenario {
    Scenario::load(&fixture("lab-moved.yaml")).unwrap()
}

/// Wait for the first event that `pick` maps to `Some`, dropping the others.
pub fn wait_for<T>(link: &Link, mut pick: impl FnMut(&LinkEvent) -> Option<T>) -> Option<T> {
    let deadline = Instant::now() + PATIENCE;
    while let Some(left) = deadline.checked_duration_since(Instant::now()) {
        match link.events().recv_timeout(left) {
            Ok(e) => {
                if let Some(v) = pick(&e) {
                    return Some(v);
                }
            }
            Err(_) => return None,
        }
    }
    None
}

/// The next telemetry of `node` that satisfies `ok`.
pub fn telemetry_until(
    link: &Link,
    node: u8,
    mut ok: impl FnMut(&wirecal::link::protocol::Telemetry) -> bool,
) -> Option<wirecal::link::protocol::Telemetry> {
    wait_for(link, |e| match e {
        LinkEvent::Telemetry {
            node: n, telemetry, ..
        } if n.0 == node && ok(telemetry) => Some(*telemetry),
        _ => None,
    })
}

/// What a session saw, in terms that do not depend on noise or timing.
#[derive(Debug, PartialEq)]
pub struct Observed {
    pub winch_serials: Vec<String>,
    pub sensor: Option<String>,
    pub modes: Vec<Mode>,
    pub rehomed_offset_param: f64,
    pub saved: f64,
    pub reached_target: bool,
    pub pose_seen: bool,
}

/// A commissioning-like session on the lab scenario: handshake with every node, stream
/// telemetry, hold, move one winch by 5 cm, read/write/save a parameter.
pub fn session(link: &Link) -> Observed {
    let mut winch_serials = Vec::new();
    for a in 1..=8u8 {
        match link.hello(Address(a)).unwrap() {
            NodeInfo::Winch(info) => winch_serials.push(info.serial.to_string()),
            other => panic!("{a}: {other:?}"),
        }
    }
    let sensor = match link.hello(Address(100)).unwrap() {
        NodeInfo::Sensor(info) => Some(info.serial.to_string()),
        other => panic!("{other:?}"),
    };
    for a in 1..=8u8 {
        link.set_rate(Address(a), 50).unwrap();
        link.set_mode(Address(a), Message::Hold).unwrap();
    }
    link.set_rate(Address(100), 20).unwrap();
    let mut modes = Vec::new();
    for a in 1..=8u8 {
        let t = telemetry_until(link, a, |t| t.mode == Mode::Hold).expect("telemetry");
        modes.push(t.mode);
        assert!(t.tension.unwrap() > 10.0, "{t:?}");
        assert_eq!(t.faults, Faults::NONE);
    }
    let start = telemetry_until(link, 1, |_| true).unwrap().length;
    let target = start - 0.05;
    link.set_mode(Address(1), Message::Position { length: target })
        .unwrap();
    let reached_target = telemetry_until(link, 1, |t| {
        t.mode == Mode::Position && (t.length - target).abs() < 0.003
    })
    .is_some();
    let pose_seen = wait_for(link, |e| matches!(e, LinkEvent::Pose { .. }).then_some(())).is_some();
    let rehomed_offset_param = link.get(Address(6), keys::ENCODER_OFFSET).unwrap();
    link.set(Address(6), keys::ENCODER_OFFSET, 0.35).unwrap();
    link.save(Address(6)).unwrap();
    let saved = link.get(Address(6), keys::ENCODER_OFFSET).unwrap();
    Observed {
        winch_serials,
        sensor,
        modes,
        rehomed_offset_param,
        saved,
        reached_target,
        pose_seen,
    }
}

pub fn expected_session() -> Observed {
    Observed {
        winch_serials: (1..=8).map(|i| format!("SIM-{i:04}")).collect(),
        sensor: Some("SIM-POSE".into()),
        modes: vec![Mode::Hold; 8],
        rehomed_offset_param: 0.0,
        saved: 0.35,
        reached_target: true,
        pose_seen: true,
    }
}

/// What every drive adapter must do, against the simulated rig's truth (`truth_length` of a
/// wire, `pull` by the operator's hands): a position move of 0.1 m on each of `moves` (wires,
/// 0-based), which the true cable makes too; a tension of 80 N on `tension` held as the
/// motor's torque or current comes back as 80 N; an impedance spring (200 N/m, 10 N) on
/// `spring` pulled out by 0.1 m pulls back with 30 N.
pub fn an_adapter_moves_holds_tension_and_springs(
    link: &Link,
    truth_length: &dyn Fn(usize) -> f64,
    pull: &dyn Fn(usize, f64),
    moves: &[usize],
    tension: usize,
    spring: usize,
) {
    let node = |w: usize| w as u8 + 1;
    link.broadcast(Message::Rate { hz: 50 }).unwrap();
    for &wire in moves {
        let start = telemetry_until(link, node(wire), |_| true).unwrap().length;
        let truth0 = truth_length(wire);
        link.set_mode(
            Address(node(wire)),
            Message::Position {
                length: start + 0.1,
            },
        )
        .unwrap();
        let t =
            telemetry_until(link, node(wire), |t| (t.length - start - 0.1).abs() < 0.002).unwrap();
        assert_eq!(t.mode, Mode::Position);
        std::thread::sleep(Duration::from_millis(300));
        let moved = truth_length(wire) - truth0;
        assert!((moved - 0.1).abs() < 0.002, "wire {wire} moved {moved}");
    }
    link.set_mode(Address(node(tension)), Message::Tension { setpoint: 80.0 })
        .unwrap();
    let mut seen = Vec::new();
    telemetry_until(link, node(tension), |t| {
        if t.mode == Mode::Tension {
            seen.push(t.tension.unwrap());
        }
        seen.len() >= 20
    })
    .unwrap();
    let mean = seen.iter().sum::<f64>() / seen.len() as f64;
    assert!((mean - 80.0).abs() < 2.0, "{mean}");
    link.set_mode(
        Address(node(spring)),
        Message::Impedance {
            stiffness: 200.0,
            damping: 40.0,
            pretension: 10.0,
        },
    )
    .unwrap();
    telemetry_until(link, node(spring), |t| t.mode == Mode::Impedance).unwrap();
    pull(spring, 0.1);
    let t = telemetry_until(link, node(spring), |t| {
        (t.tension.unwrap() - 30.0).abs() < 6.0
    })
    .unwrap();
    assert_eq!(t.mode, Mode::Impedance);
}

/// A host link on these ports with requests waited for 300 ms (an adapter answers after a
/// round trip to its drive).
pub fn adapter_link(ports: Vec<wirecal::link::PortSpec>) -> Link {
    Link::open(
        ports,
        wirecal::link::LinkConfig {
            request_timeout: Duration::from_millis(300),
            ..wirecal::link::LinkConfig::default()
        },
        None,
    )
    .unwrap()
}

/// The winch mechanics of the simulated drives in the adapter tests: the simulator's, with
/// odd wires winding the other way, so that both signs of `direction` are exercised.
pub fn drive_mechanics(wire: usize) -> wirecal::link::adapter::WinchMechanics {
    wirecal::link::adapter::WinchMechanics {
        direction: if wire % 2 == 1 { -1.0 } else { 1.0 },
        ..wirecal::sim::odrive::SIM_MECHANICS
    }
}

/// A pseudo-terminal for a simulated drive: the master end it serves on, and the slave's
/// path that an adapter (or a rig file) opens. The pty lives as long as `guard`.
pub struct DrivePty {
    pub master: Box<dyn wirecal::link::Transport>,
    pub path: String,
    pub guard: wirecal::link::transport::PtyGuard,
}

pub fn drive_pty() -> DrivePty {
    let (master, guard) = wirecal::link::Pty::open().unwrap().into_parts();
    DrivePty {
        master: Box::new(master),
        path: guard.path().display().to_string(),
        guard,
    }
}

/// A rig file for the lab robot's eight wires on drives of `kind`, wire `w` (0-based) on
/// `port(w)` and `axis(w)`, with [`drive_mechanics`] and the torque constant `kt(w)`; `extra`
/// entries follow.
pub fn drive_rig(
    kind: &str,
    port: impl Fn(usize) -> String,
    axis: impl Fn(usize) -> usize,
    kt: impl Fn(usize) -> f64,
    extra: &str,
) -> wirecal::rig::Rig {
    let mut text = String::from("format: wirecal-rig/1\nrobot: lab-8x4m\ndrives:\n");
    for wire in 0..8 {
        let m = drive_mechanics(wire);
        text.push_str(&format!(
            "  - wire: w{}\n    kind: {kind}\n    port: {}\n    axis: {}\n    drum_radius: {}\n    \
             gear_ratio: {}\n    direction: {}\n    torque_constant: {}\n",
            wire + 1,
            port(wire),
            axis(wire),
            m.drum_radius,
            m.gear_ratio,
            m.direction as i32,
            kt(wire)
        ));
    }
    text.push_str(extra);
    wirecal::rig::Rig::parse(&text, "rig.yaml").unwrap()
}

/// What every drive adapter does when the host goes silent and at an e-stop: with the
/// heartbeat stopped the drive stops wire 1 by itself (WATCHDOG, IDLE; `timed_out` checks
/// the drive's own state), a mode command after the heartbeat is back clears it; an e-stop
/// stops every drive, latched (modes refused) until cleared.
pub fn the_watchdog_and_estop_reach_the_host(link: &Link, timed_out: &dyn Fn()) {
    link.broadcast(Message::Rate { hz: 50 }).unwrap();
    link.set_mode(Address(1), Message::Hold).unwrap();
    telemetry_until(link, 1, |t| t.mode == Mode::Hold).unwrap();
    link.set_heartbeat(false);
    let t = telemetry_until(link, 1, |t| t.faults.contains(Faults::WATCHDOG)).unwrap();
    assert_eq!(t.mode, Mode::Idle);
    timed_out();
    link.set_heartbeat(true);
    link.set_mode(Address(1), Message::Hold).unwrap();
    telemetry_until(link, 1, |t| t.mode == Mode::Hold && t.faults.is_empty()).unwrap();
    link.set_mode(Address(4), Message::Hold).unwrap();
    link.estop().unwrap();
    for n in [1u8, 4, 8] {
        let t = telemetry_until(link, n, |t| t.faults.contains(Faults::ESTOP)).unwrap();
        assert_eq!(t.mode, Mode::Idle);
    }
    assert!(matches!(
        link.set_mode(Address(4), Message::Hold),
        Err(wirecal::link::LinkError::Nak {
            code: wirecal::link::protocol::NakCode::Faulted,
            ..
        })
    ));
    link.broadcast(Message::ClearFaults { mask: Faults::ALL })
        .unwrap();
    // A broadcast is not answered: give every drive time to have cleared it.
    std::thread::sleep(Duration::from_millis(200));
    link.set_mode(Address(4), Message::Hold).unwrap();
}

/// A child process killed and reaped when dropped (a test that fails half-way must not leave
/// its simulator running).
pub struct KillOnDrop(pub std::process::Child);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// `rig check` and `export` (backup, write, read back, idempotent, restore) through the
/// CLI on `wirecal sim --pty --as KIND`: `ports` lines of pty paths (the drives', then the
/// pose sensor's), wire w8 on `paths[w8_port]`, a drive in the state `idle_state` at rest,
/// and its current limit `factory_amps` (A) before the export and after the restore.
pub fn rig_check_and_export_through_the_cli(
    kind: &str,
    ports: usize,
    w8_port: usize,
    idle_state: &str,
    factory_amps: f64,
) {
    use std::io::{BufRead, BufReader};
    use std::process::{Command, Stdio};
    let bin = env!("CARGO_BIN_EXE_wirecal");
    let dir = std::env::temp_dir().join(format!("wirecal-{kind}-cli-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let rig = dir.join("rig.yaml");
    // Killed when dropped: a failing assertion must not leave the simulator running.
    let mut child = crate::link_util::KillOnDrop(
        Command::new(bin)
            .args(["sim", "--pty", "--as", kind, "--scenario"])
            .arg(fixture("lab-moved.yaml"))
            .arg("--write-rig")
            .arg(&rig)
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    let mut stdout = BufReader::new(child.0.stdout.take().unwrap());
    let mut paths = Vec::new();
    for _ in 0..ports {
        let mut line = String::new();
        stdout.read_line(&mut line).unwrap();
        paths.push(line.trim().to_owned());
    }
    assert!(paths.iter().all(|p| p.starts_with("/dev/")), "{paths:?}");
    let run = |args: &[&str]| {
        let o = Command::new(bin).args(args).output().unwrap();
        (
            o.status.code(),
            String::from_utf8_lossy(&o.stdout).into_owned(),
            String::from_utf8_lossy(&o.stderr).into_owned(),
        )
    };
    let rig_arg = rig.to_str().unwrap();
    let (code, out, err) = run(&["rig", "check", rig_arg, "--json"]);
    assert_eq!(code, Some(0), "{out}{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let drives = v["drives"].as_array().unwrap();
    assert_eq!(drives.len(), 8);
    for key in [
        "wire", "kind", "port", "axis", "serial", "firmware", "length", "tension", "state",
    ] {
        assert!(drives[0].get(key).is_some(), "{key} missing: {out}");
    }
    assert_eq!(drives[7]["kind"], kind);
    assert_eq!(drives[7]["port"], paths[w8_port].as_str());
    assert_eq!(drives[7]["state"], idle_state);

    let profile = crate::common::repo_path("profiles/lab-8x4m.yaml");
    let profile = profile.to_str().unwrap();
    let store = dir.join("store");
    let store = store.to_str().unwrap();
    let (code, out, err) = run(&[
        "export", profile, "--rig", rig_arg, "--yes", "--store", store, "--json",
    ]);
    assert_eq!(code, Some(0), "{out}{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    // What the drive keeps: the tension limit, as its current limit (1500 N through the
    // winch: 1500 × 0.03 / (5 × 0.083) A); no names, no geometry.
    let changes = v["plan"][0]["changes"].as_array().unwrap();
    assert_eq!(changes.len(), 1, "{out}");
    assert_eq!(changes[0]["key"], "tension.max");
    assert!(v["plan"][0]["names"].as_array().unwrap().is_empty());
    assert_eq!(
        v["outcome"]["updated"].as_array().unwrap().len(),
        8,
        "{out}"
    );
    let backup = v["backup"].as_str().unwrap().to_owned();
    let dry_run = || {
        let (code, out, err) = run(&[
            "export",
            profile,
            "--rig",
            rig_arg,
            "--dry-run",
            "--json",
            "--store",
            store,
        ]);
        assert_eq!(code, Some(0), "{out}{err}");
        let v: serde_json::Value = serde_json::from_str(&out).unwrap();
        (v, out)
    };
    let (v, out) = dry_run();
    assert!(
        v["plan"]
            .as_array()
            .unwrap()
            .iter()
            .all(|p| p["changes"].as_array().unwrap().is_empty()),
        "a second export has nothing to write: {out}"
    );
    let (code, out, err) = run(&[
        "export",
        "--restore",
        &backup,
        "--rig",
        rig_arg,
        "--yes",
        "--store",
        store,
        "--json",
    ]);
    assert_eq!(code, Some(0), "{out}{err}");
    let (v, out) = dry_run();
    assert_eq!(
        v["plan"][0]["changes"][0]["current"]
            .as_f64()
            .map(|c| (c - factory_amps * 0.083 * 5.0 / 0.03).abs() < 1e-2),
        Some(true),
        "restored: {out}"
    );
    // SAFETY: kill(2) on our own child's pid.
    unsafe { libc::kill(child.0.id() as libc::pid_t, libc::SIGTERM) };
    let _ = child.0.wait();
    let _ = std::fs::remove_dir_all(&dir);
}
