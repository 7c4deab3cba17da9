//! End to end: `wirecal sim --pty` in a child process, the serial backend on the path it
//! prints. The same session as against the in-process simulator must see the same.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};

use crate::link_util::*;
use wirecal::link::{Link, LinkConfig, PortSpec, SerialConfig};

#[test]
fn a_serial_session_against_wirecal_sim_pty_behaves_like_the_in_process_sim() {
    let mut child = Command::new(env!("CARGO_BIN_EXE_wirecal"))
        .args(["sim", "--pty", "--scenario"])
        .arg(fixture("lab-moved.yaml"))
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let path = line.trim().to_owned();
    assert!(path.starts_with("/dev/"), "{path:?}");

    let observed = {
        let link = Link::open(
            vec![PortSpec::Serial(SerialConfig::new(&path, 230_400))],
            LinkConfig::default(),
            None,
        )
        .unwrap();
        session(&link)
    };
    assert_eq!(observed, expected_session());

    // SIGTERM ends the simulator cleanly.
    // SAFETY: kill(2) on our own child's pid.
    let rc = unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGTERM) };
    assert_eq!(rc, 0);
    let status = child.wait().unwrap();
    assert!(status.success(), "{status:?}");
}

/// Figures for the README, not a timed test:
/// `cargo test --release --test it link_pty:: -- --ignored --nocapture`.
#[test]
#[ignore]
fn measure_round_trip_and_telemetry_over_a_pty() {
    use std::time::Instant;
    use wirecal::link::protocol::{Address, keys};
    use wirecal::link::{LinkEvent, Pty, pipe_pair};
    use wirecal::sim::{SimRig, SimServer};

    let measure = |link: &Link, what: &str| {
        link.hello(Address(1)).unwrap();
        let n = 500;
        let start = Instant::now();
        for _ in 0..n {
            link.get(Address(1), keys::SPEED_MAX).unwrap();
        }
        let rtt = start.elapsed().as_secs_f64() / f64::from(n);
        for a in 1..=8u8 {
            link.set_rate(Address(a), 250).unwrap();
        }
        while link.events().try_recv().is_ok() {}
        let start = Instant::now();
        let mut frames = 0u32;
        while start.elapsed().as_secs_f64() < 2.0 {
            if let Ok(LinkEvent::Telemetry { .. }) = link
                .events()
                .recv_timeout(std::time::Duration::from_millis(100))
            {
                frames += 1;
            }
        }
        println!(
            "{what}: GET round trip {:.0} µs; telemetry 8 × 250 Hz asked, {:.0} frames/s received",
            rtt * 1e6,
            f64::from(frames) / start.elapsed().as_secs_f64()
        );
    };
    {
        let (host, rig_end) = pipe_pair();
        let _server = SimServer::spawn(SimRig::new(&lab()), rig_end);
        let link = Link::open(
            vec![PortSpec::Transport(Box::new(host))],
            LinkConfig::default(),
            None,
        )
        .unwrap();
        measure(&link, "in-process pipe");
    }
    let pty = Pty::open().unwrap();
    let (master, guard) = pty.into_parts();
    let _server = SimServer::spawn(SimRig::new(&lab()), master);
    let link = Link::open(
        vec![PortSpec::Serial(SerialConfig::new(guard.path(), 230_400))],
        LinkConfig::default(),
        None,
    )
    .unwrap();
    measure(&link, "pty, serial backend");
}

#[test]
fn several_ports_each_reach_their_own_nodes() {
    use std::sync::{Arc, Mutex};
    use wirecal::link::protocol::{Address, Faults, Message};
    use wirecal::link::transport::Transport;
    use wirecal::link::{LinkEvent, Pty};
    use wirecal::sim::{SimRig, SimServer};

    // Winches 1–4 and the pose sensor on one port, winches 5–8 on another.
    let (a, guard_a) = Pty::open().unwrap().into_parts();
    let (b, guard_b) = Pty::open().unwrap().into_parts();
    let first: Vec<Address> = (1..=4).map(Address).chain([Address(100)]).collect();
    let second: Vec<Address> = (5..=8).map(Address).collect();
    let rig = Arc::new(Mutex::new(SimRig::new(&lab())));
    let _server = SimServer::spawn_ports(
        Arc::clone(&rig),
        vec![
            (Box::new(a) as Box<dyn Transport>, Some(first)),
            (Box::new(b) as Box<dyn Transport>, Some(second)),
        ],
    );
    let link = Link::open(
        vec![
            PortSpec::Serial(SerialConfig::new(guard_a.path(), 230_400)),
            PortSpec::Serial(SerialConfig::new(guard_b.path(), 230_400)),
        ],
        LinkConfig::default(),
        None,
    )
    .unwrap();
    for a in [1, 4, 5, 8, 100] {
        link.hello(Address(a)).unwrap();
    }
    link.set_rate(Address(2), 20).unwrap();
    link.set_rate(Address(7), 20).unwrap();
    let port_of = |node: u8| {
        wait_for(&link, |e| match e {
            LinkEvent::Telemetry { port, node: n, .. } if n.0 == node => Some(*port),
            _ => None,
        })
    };
    assert_eq!(port_of(2), Some(0));
    assert_eq!(port_of(7), Some(1));
    // A broadcast goes out on every port.
    link.set_mode(Address(7), Message::Hold).unwrap();
    link.estop().unwrap();
    assert!(telemetry_until(&link, 2, |t| t.faults.contains(Faults::ESTOP)).is_some());
    assert!(telemetry_until(&link, 7, |t| t.faults.contains(Faults::ESTOP)).is_some());
}

#[test]
fn sim_without_pty_summarises_the_scenario_and_bad_scenarios_exit_2() {
    let out = Command::new(env!("CARGO_BIN_EXE_wirecal"))
        .args(["sim", "--seed", "99", "--scenario"])
        .arg(fixture("crane-new-workpiece.yaml"))
        .output()
        .unwrap();
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(text.contains("robot        crane-7"), "{text}");
    assert!(text.contains("seed         99"), "{text}");

    let dir = std::env::temp_dir().join(format!("wirecal-badsim-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let bad = dir.join("bad.yaml");
    let profile = fixture("../../profiles/lab-8x4m.yaml");
    std::fs::write(
        &bad,
        format!(
            "format: wirecal-sim/1\nprofile: {}\ntruth:\n  anchors:\n    w9: [0.1, 0, 0]\n",
            profile.display()
        ),
    )
    .unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_wirecal"))
        .args(["sim", "--scenario"])
        .arg(&bad)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8(out.stderr).unwrap();
    assert!(
        err.contains("bad.yaml") && err.contains("no wire `w9`"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
