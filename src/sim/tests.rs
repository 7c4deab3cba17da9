//! The rig's behaviour through the protocol, without a server.

use std::path::Path;

use super::*;
use crate::link::protocol::{Address, Decoder, Faults, Frame, Message, Mode, NakCode};
use crate::model::cable_lengths;

fn lab() -> Scenario {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/sim/lab-moved.yaml");
    Scenario::load(&path).unwrap()
}

fn send(rig: &mut SimRig, dst: u8, seq: u16, body: Message) {
    let mut out = Vec::new();
    Frame::request(Address(dst), seq, body)
        .encode(&mut out)
        .unwrap();
    rig.receive(&out);
}

fn frames(bytes: &[u8]) -> Vec<Frame> {
    let mut d = Decoder::new();
    d.feed(bytes);
    std::iter::from_fn(|| d.next_frame())
        .filter_map(Result::ok)
        .collect()
}

#[test]
fn scenario_moves_anchors_and_rehomes_an_encoder() {
    let s = lab();
    let moved = s
        .truth
        .wires
        .iter()
        .zip(&s.nominal.robot.wires)
        .filter(|(t, n)| (t.anchor - n.anchor).norm() > 0.05)
        .count();
    assert!(moved >= 2);
    assert!(s.rehoming.iter().any(|d| d.abs() > 0.01));
}

#[test]
fn same_seed_and_commands_give_the_same_bytes() {
    let run = || {
        let mut rig = SimRig::new(&lab());
        send(&mut rig, 255, 0, Message::Rate { hz: 100 });
        send(&mut rig, 3, 1, Message::Position { length: 2.0 });
        let mut all = Vec::new();
        for k in 0..200 {
            if k % 10 == 0 {
                send(&mut rig, 255, 2 + k, Message::Heartbeat);
            }
            rig.step(0.005);
            all.extend(rig.take_output());
        }
        all
    };
    let a = run();
    assert!(a.len() > 10_000);
    assert_eq!(a, run());
}

#[test]
fn position_mode_moves_the_platform_and_the_watchdog_holds() {
    let mut rig = SimRig::new(&lab());
    let start = rig.pose();
    let l0 = rig.winch_state(0).unwrap().length;
    // Ask for 5 cm less on every upper wire: the platform rises.
    for i in 0..4u8 {
        send(&mut rig, i + 1, u16::from(i), Message::Hold);
    }
    let reading = |rig: &SimRig, i: usize| rig.winch_state(i).unwrap().length;
    for i in 0..4u8 {
        let target = reading(&rig, usize::from(i)) - 0.05 + rig.true_offset[usize::from(i)];
        send(
            &mut rig,
            i + 1,
            10 + u16::from(i),
            Message::Position { length: target },
        );
    }
    for k in 0..100 {
        send(&mut rig, 255, 100 + k, Message::Heartbeat);
        rig.step(0.01);
    }
    assert!((reading(&rig, 0) - (l0 - 0.05)).abs() < 1e-3);
    assert!(rig.pose().position.z > start.position.z + 0.01);
    assert_eq!(rig.winch_state(0).unwrap().mode, Mode::Position);
    // No heartbeat: after 250 ms the winches hold, with the WATCHDOG bit.
    for _ in 0..30 {
        rig.step(0.01);
    }
    let w = rig.winch_state(0).unwrap();
    assert_eq!(w.mode, Mode::Hold);
    assert!(w.faults.contains(Faults::WATCHDOG));
    // The lower wires were never commanded: IDLE, no watchdog.
    assert_eq!(rig.winch_state(5).unwrap().faults, Faults::NONE);
}

#[test]
fn impedance_yields_to_a_pull_and_reads_the_spring() {
    let mut rig = SimRig::new(&lab());
    send(&mut rig, 2, 0, Message::Hold);
    rig.pull(1, 0.3);
    assert!(!rig.winch_state(1).unwrap().attached);
    let before = rig.winch_state(1).unwrap().length;
    send(
        &mut rig,
        2,
        1,
        Message::Impedance {
            stiffness: 100.0,
            damping: 0.0,
            pretension: 20.0,
        },
    );
    rig.pull(1, 0.5);
    assert!((rig.winch_state(1).unwrap().length - before - 0.5).abs() < 1e-12);
    rig.take_output();
    send(&mut rig, 2, 2, Message::Poll);
    let out = frames(&rig.take_output());
    let Message::Telemetry(t) = out[0].body else {
        panic!("{out:?}")
    };
    assert!((t.tension.unwrap() - 70.0).abs() < 15.0, "{t:?}");
    rig.attach(1);
    assert!(rig.winch_state(1).unwrap().attached);
}

#[test]
fn tension_control_makes_the_readings_follow_the_true_geometry() {
    let s = lab();
    let mut rig = SimRig::new(&s);
    // Command every winch 2 cm longer than the nominal lengths say: inconsistent with
    // the true robot, so the platform takes a least-squares pose.
    for i in 0..8u8 {
        let reading = rig.winch_state(usize::from(i)).unwrap().length
            + rig.true_offset[usize::from(i)]
            + 0.02 * f64::from(i % 3);
        send(
            &mut rig,
            i + 1,
            u16::from(i),
            Message::Position { length: reading },
        );
    }
    for k in 0..50 {
        send(&mut rig, 255, 100 + k, Message::Heartbeat);
        rig.step(0.01);
    }
    let geometric = cable_lengths(&s.truth, &rig.pose()).unwrap();
    let off: f64 = (0..8)
        .map(|i| (rig.winch_state(i).unwrap().length - geometric[i]).abs())
        .fold(0.0, f64::max);
    assert!(
        off > 1e-3,
        "position control leaves {off} m of disagreement"
    );
    for i in 0..8u8 {
        send(
            &mut rig,
            i + 1,
            20 + u16::from(i),
            Message::Tension { setpoint: 50.0 },
        );
    }
    for k in 0..10 {
        send(&mut rig, 255, 200 + k, Message::Heartbeat);
        rig.step(0.01);
    }
    let geometric = cable_lengths(&s.truth, &rig.pose()).unwrap();
    for (i, g) in geometric.iter().enumerate() {
        let l = rig.winch_state(i).unwrap().length;
        assert!((l - g).abs() < 1e-9, "wire {i}: {l} vs {g}");
    }
}

#[test]
fn estop_latches_and_refuses_modes_until_cleared() {
    let mut rig = SimRig::new(&lab());
    send(&mut rig, 1, 0, Message::Velocity { speed: 0.1 });
    send(&mut rig, 255, 1, Message::Estop);
    send(&mut rig, 1, 2, Message::Hold);
    send(
        &mut rig,
        1,
        3,
        Message::ClearFaults {
            mask: Faults::ESTOP,
        },
    );
    send(&mut rig, 1, 4, Message::Hold);
    let bodies: Vec<Message> = frames(&rig.take_output()).iter().map(|f| f.body).collect();
    assert_eq!(
        bodies,
        [
            Message::Ack,
            Message::Nak {
                code: NakCode::Faulted
            },
            Message::Ack,
            Message::Ack
        ]
    );
}
