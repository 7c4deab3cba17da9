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
