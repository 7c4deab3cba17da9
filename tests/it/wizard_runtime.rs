//! The wizard's runtime without a terminal: effects carried out on a real link to the
//! simulated rig (modes, E-stop, the push to the controllers), and the profile store that
//! never overwrites.

use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crate::wizard_util::scenario;
use nalgebra::Vector3;
use wirecal::link::protocol::{Faults, Message, Mode, keys};
use wirecal::link::{Link, LinkConfig, LinkEvent, PortSpec, pipe_pair};
use wirecal::sim::{SimRig, SimServer};
use wirecal::wizard::msg::{Effect, Msg};
use wirecal::wizard::runtime::{Backend, LinkBackend, execute, store_profile};

/// A profile store of the test's own.
fn store_dir(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("wirecal-rt-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

fn rig() -> LinkBackend {
    let (host, rig_end) = pipe_pair();
    let rig = Arc::new(Mutex::new(SimRig::new(&scenario())));
    let server = SimServer::spawn_shared(Arc::clone(&rig), rig_end);
    let link = Link::open(
        vec![PortSpec::Transport(Box::new(host))],
        LinkConfig::default(),
        None,
    )
    .unwrap();
    link.broadcast(Message::Rate { hz: 50 }).unwrap();
    LinkBackend {
        link,
        rig: Some(rig),
        server: Some(server),
        store: store_dir("push"),
    }
}

/// Wait until a winch's telemetry satisfies `pred`.
fn telemetry_until(
    b: &mut LinkBackend,
    node: u8,
    pred: impl Fn(&wirecal::link::protocol::Telemetry) -> bool,
) {
    let start = Instant::now();
    let mut events = Vec::new();
    while start.elapsed() < Duration::from_secs(5) {
        b.drain(&mut events);
        for e in events.drain(..) {
            if let LinkEvent::Telemetry {
                node: n, telemetry, ..
            } = e
                && n.0 == node
                && pred(&telemetry)
            {
                return;
            }
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    panic!("no telemetry from {node} as expected");
}

#[test]
fn effects_reach_the_rig_and_the_estop_stops_every_winch() {
    let mut b = rig();
    let (tx, _rx) = mpsc::channel();
    for wire in 0..8 {
        execute(
            Effect::Mode {
                wire,
                mode: Message::Tension { setpoint: 80.0 },
            },
            &mut b,
            &tx,
        );
    }
    telemetry_until(&mut b, 8, |t| t.mode == Mode::Tension);
    execute(Effect::Estop, &mut b, &tx);
    for node in 1..=8 {
        telemetry_until(&mut b, node, |t| {
            t.mode == Mode::Idle && t.faults.contains(Faults::ESTOP)
        });
    }
    execute(Effect::ClearFaults, &mut b, &tx);
    telemetry_until(&mut b, 3, |t| !t.faults.contains(Faults::ESTOP));
    // The simulated operator's pull reaches the rig.
    execute(
        Effect::SimPull {
            wire: 1,
            metres: 0.2,
        },
        &mut b,
        &tx,
    );
    let attached = b
        .rig
        .as_ref()
        .unwrap()
        .lock()
        .unwrap()
        .winch_state(1)
        .unwrap()
        .attached;
    assert!(!attached);
}

#[test]
fn the_push_writes_saves_and_verifies_every_controller() {
    let mut b = rig();
    let mut profile = scenario().nominal;
    profile.robot.wires[5].offset = 0.35;
    profile.robot.wires[0].anchor += Vector3::new(0.12, -0.05, 0.0);
    let (tx, rx) = mpsc::channel();
    // First what the controllers hold and what changes, read from the rig.
    execute(Effect::PlanPush(Box::new(profile.clone())), &mut b, &tx);
    let Ok(Msg::PushPlanned(Ok(plan))) = rx.recv_timeout(Duration::from_secs(20)) else {
        panic!("no plan of the push");
    };
    let described = plan.describe();
    let nominal_x = scenario().nominal.robot.wires[0].anchor.x;
    assert!(
        described[0].starts_with(&format!(
            "w1 (1): anchor.x {nominal_x:.4} -> {:.4}",
            profile.robot.wires[0].anchor.x
        )),
        "{described:?}"
    );
    assert!(described[5].contains("encoder.offset"), "{described:?}");
    assert_eq!(described[2], "w3 (3): already current", "{described:?}");
    assert!(plan.changed_values() >= 3, "{described:?}");
    // Nothing was written by reading.
    assert_eq!(
        b.rig
            .as_ref()
            .unwrap()
            .lock()
            .unwrap()
            .saved_parameter(0, keys::ANCHOR_X),
        Some(nominal_x)
    );
    execute(Effect::Push(plan), &mut b, &tx);
    let Ok(Msg::Pushed { lines, ok }) = rx.recv_timeout(Duration::from_secs(20)) else {
        panic!("no answer from the push");
    };
    assert!(ok, "{lines:?}");
    assert_eq!(lines.len(), 9, "{lines:?}");
    // The controllers' previous values were kept in the store first.
    let backup = lines[8].strip_prefix("backup ").expect("a backup line");
    assert!(backup.contains("lab-8x4m/controllers/"), "{backup}");
    let kept = wirecal::export::load_backup(std::path::Path::new(backup)).unwrap();
    assert_eq!(
        kept.controllers[5].parameters[keys::ENCODER_OFFSET],
        scenario().nominal.robot.wires[5].offset
    );
    let rig = b.rig.as_ref().unwrap().lock().unwrap();
    assert_eq!(rig.saved_parameter(5, keys::ENCODER_OFFSET), Some(0.35));
    assert_eq!(
        rig.saved_parameter(0, keys::ANCHOR_X),
        Some(profile.robot.wires[0].anchor.x)
    );
}

#[test]
fn the_push_refuses_another_robots_profile_and_writes_nothing() {
    let mut b = rig();
    b.store = store_dir("push-refused");
    let mut profile = scenario().nominal;
    profile.robot_name = "crane-7".into();
    profile.robot.wires[0].anchor += Vector3::new(0.12, -0.05, 0.0);
    let (tx, rx) = mpsc::channel();
    execute(Effect::PlanPush(Box::new(profile)), &mut b, &tx);
    let Ok(Msg::PushPlanned(Err(lines))) = rx.recv_timeout(Duration::from_secs(20)) else {
        panic!("no refusal of the push");
    };
    assert!(lines[0].starts_with("refused"), "{lines:?}");
    assert!(
        lines
            .iter()
            .any(|l| l.contains("belongs to robot `lab-8x4m`")),
        "{lines:?}"
    );
    let rig = b.rig.as_ref().unwrap().lock().unwrap();
    assert_eq!(
        rig.saved_parameter(0, keys::ANCHOR_X),
        Some(scenario().nominal.robot.wires[0].anchor.x)
    );
    assert!(!b.store.exists(), "nothing is backed up for a refused push");
}

#[test]
fn stored_profiles_are_never_overwritten() {
    let dir = std::env::temp_dir().join(format!("wirecal-store-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let mut p = scenario().nominal;
    p.label = "field-b".into();
    let first = store_profile(&p, &dir, None).unwrap();
    assert!(first.starts_with(dir.join("lab-8x4m")));
    assert!(first.to_string_lossy().ends_with("-field-b.yaml"));
    // Within the same second the same name comes up (a replay run twice): the next gets
    // `-2`, `-3`; the first stays as it was.
    let before = std::fs::read(&first).unwrap();
    let now = std::time::UNIX_EPOCH + Duration::from_secs(1_800_000_000);
    let a = wirecal::profile::store::store(&p, &dir, now, None).unwrap();
    let b = wirecal::profile::store::store(&p, &dir, now, None).unwrap();
    let c = wirecal::profile::store::store(&p, &dir, now, None).unwrap();
    assert!(a.to_string_lossy().ends_with("-field-b.yaml"), "{a:?}");
    assert!(b.to_string_lossy().ends_with("-field-b-2.yaml"), "{b:?}");
    assert!(c.to_string_lossy().ends_with("-field-b-3.yaml"), "{c:?}");
    assert_eq!(std::fs::read(&first).unwrap(), before);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_winches_tell_their_speed_limit() {
    let mut b = rig();
    let (tx, rx) = mpsc::channel();
    execute(Effect::QueryWinchLimits(8), &mut b, &tx);
    let Ok(Msg::WinchLimits(limits)) = rx.recv_timeout(Duration::from_secs(20)) else {
        panic!("no answer to the limits query");
    };
    // The simulated winches' default speed.max.
    assert_eq!(limits, vec![Some(0.5); 8]);
}

/// Old shell text in cells the wizard leaves blank is gone once the screen is cleared (on
/// start and on a resize); without the clear ratatui redraws only the cells it changes.
#[test]
fn a_cleared_frame_leaves_no_old_text_on_the_screen() {
    use ratatui::Terminal;
    use ratatui::backend::{Backend as _, TestBackend};
    use ratatui::buffer::Cell;
    use wirecal::wizard::runtime::draw_frame;
    let app = crate::wizard_util::app();
    let mut terminal = Terminal::new(TestBackend::new(80, 24)).unwrap();
    let screen = |t: &Terminal<TestBackend>| {
        let b = t.backend().buffer();
        (0..24)
            .map(|y| (0..80).map(|x| b[(x, y)].symbol()).collect::<String>())
            .collect::<Vec<_>>()
            .join("\n")
    };
    draw_frame(&mut terminal, &app, true).unwrap();
    let clean = screen(&terminal);
    // Text left by the shell in a blank cell of the last line.
    let junk = Cell::new("X");
    let scribble = || (70..79).map(|x| (x, 23, &junk)).collect::<Vec<_>>();
    terminal.backend_mut().draw(scribble().into_iter()).unwrap();
    draw_frame(&mut terminal, &app, false).unwrap();
    assert!(
        screen(&terminal).contains("XXXXXXXXX"),
        "the test is not vacuous"
    );
    draw_frame(&mut terminal, &app, true).unwrap();
    assert_eq!(screen(&terminal), clean);
}
