//! The host link against the in-process simulator (over an in-memory pipe).

use crate::link_util::*;
use wirecal::link::protocol::{Address, Message, Mode, NakCode};
use wirecal::link::{Link, LinkConfig, LinkError, PortSpec, pipe_pair};
use wirecal::sim::{SimRig, SimServer};

fn in_process() -> (Link, SimServer) {
    let (host, rig_end) = pipe_pair();
    let server = SimServer::spawn(SimRig::new(&lab()), rig_end);
    let link = Link::open(
        vec![PortSpec::Transport(Box::new(host))],
        LinkConfig::default(),
        None,
    )
    .unwrap();
    (link, server)
}

#[test]
fn handshake_modes_telemetry_and_parameters() {
    let (link, server) = in_process();
    assert_eq!(session(&link), expected_session());
    // SAVE reached the controller's non-volatile memory.
    assert_eq!(
        server.rig().saved_parameter(5, "encoder.offset"),
        Some(0.35)
    );
}

#[test]
fn impedance_mode_yields_to_the_operator_and_attach_makes_the_wire_taut() {
    let (link, server) = in_process();
    link.set_rate(Address(2), 100).unwrap();
    let imp = Message::Impedance {
        stiffness: 200.0,
        damping: 0.0,
        pretension: 20.0,
    };
    link.set_mode(Address(2), imp).unwrap();
    let before = telemetry_until(&link, 2, |t| t.mode == Mode::Impedance)
        .unwrap()
        .length;
    server.rig().pull(1, 0.4);
    // The cable paid out 0.4 m; the tension reads the spring: 20 + 200 · 0.4 = 100 N.
    let pulled = telemetry_until(&link, 2, |t| t.length > before + 0.39).unwrap();
    assert!((pulled.tension.unwrap() - 100.0).abs() < 15.0, "{pulled:?}");
    server.rig().attach(1);
    assert!(server.rig().winch_state(1).unwrap().attached);
    let attached = telemetry_until(&link, 2, |t| t.length < before + 0.01).unwrap();
    assert!(attached.tension.unwrap() >= 20.0 - 10.0);
}

#[test]
fn refusals_come_back_as_naks() {
    let (link, _server) = in_process();
    let too_fast = link.set_mode(Address(3), Message::Velocity { speed: 5.0 });
    assert!(
        matches!(
            too_fast,
            Err(LinkError::Nak {
                code: NakCode::OutOfRange,
                ..
            })
        ),
        "{too_fast:?}"
    );
    let sensor_mode = link.set_mode(Address(100), Message::Hold);
    assert!(
        matches!(
            sensor_mode,
            Err(LinkError::Nak {
                code: NakCode::Unsupported,
                ..
            })
        ),
        "{sensor_mode:?}"
    );
    assert!(matches!(
        link.get(Address(3), "no.such.key"),
        Err(LinkError::Nak {
            code: NakCode::UnknownKey,
            ..
        })
    ));
    // Nobody at 42: retried, then a timeout.
    assert!(matches!(
        link.hello(Address(42)),
        Err(LinkError::Timeout { .. })
    ));
}

/// The simulated watchdog is judged at the start of each step: frames read after the
/// server's own thread was held up (a loaded machine) do not trip it, a host that is really
/// silent does.
#[test]
fn a_stalled_simulator_does_not_blame_the_host_but_a_silent_host_trips_the_watchdog() {
    use wirecal::link::protocol::{Address, Faults, Frame, Message, Mode};
    let scenario = wirecal::sim::Scenario::load(
        &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/sim/lab-moved.yaml"),
    )
    .unwrap();
    let mut rig = SimRig::new(&scenario);
    let frame = |seq: u16, body: Message| {
        Frame {
            dst: Address(1),
            src: Address(0),
            seq,
            body,
        }
        .to_line()
        .unwrap()
    };
    let length = rig.winch_state(0).unwrap().length;
    rig.receive(frame(1, Message::Position { length }).as_bytes());
    rig.step(0.01);
    assert_eq!(rig.winch_state(0).unwrap().mode, Mode::Position);
    // Half a second without a step (the simulator's thread held up), the host's frame read
    // at its end: no watchdog.
    rig.receive(frame(2, Message::Heartbeat).as_bytes());
    rig.step(0.5);
    let w = rig.winch_state(0).unwrap();
    assert!(!w.faults.contains(Faults::WATCHDOG), "{w:?}");
    assert_eq!(w.mode, Mode::Position);
    // Then the host is silent for longer than the 0.25 s timeout: it trips.
    for _ in 0..40 {
        rig.step(0.01);
    }
    let w = rig.winch_state(0).unwrap();
    assert!(w.faults.contains(Faults::WATCHDOG), "{w:?}");
    assert_eq!(w.mode, Mode::Hold);
}
