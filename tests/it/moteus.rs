//! The moteus adapter over a pseudo-terminal: simulated moteus controllers (CAN ids 1–8)
//! behind a simulated fdcanusb, in front of the simulated lab rig, and the host's link on an
//! adapter that sees them as wirecal winch nodes: framing, telemetry through the winch
//! mechanics, native impedance, the watchdog, e-stop, a fault by name, a silent adapter.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crate::link_util::*;
use wirecal::link::adapter::moteus::{AuxAnalogInput, MoteusAdapter, MoteusAxis, TensionSensor};
use wirecal::link::adapter::moteus_protocol::mode;
use wirecal::link::protocol::{Address, Faults, Message, Mode, NakCode, keys};
use wirecal::link::transport::PtyGuard;
use wirecal::link::{Link, LinkError, NodeInfo, PortSpec, SerialConfig};
use wirecal::sim::SimRig;
use wirecal::sim::moteus::{MoteusServer, SimMoteus};

struct Bus {
    server: MoteusServer,
    _guard: PtyGuard,
    path: String,
}

fn bus() -> Bus {
    let rig = Arc::new(Mutex::new(SimRig::new(&lab())));
    let moteus = SimMoteus::new_shared(rig, drive_mechanics);
    let pty = drive_pty();
    Bus {
        server: MoteusServer::spawn(moteus, pty.master, None),
        path: pty.path,
        _guard: pty.guard,
    }
}

fn link(b: &Bus) -> Link {
    let axes: Vec<MoteusAxis> = (0..8)
        .map(|w| MoteusAxis {
            address: Address(w as u8 + 1),
            can_id: w as u8 + 1,
            mechanics: drive_mechanics(w),
            tension_sensor: None,
        })
        .collect();
    let adapter = MoteusAdapter::open(&SerialConfig::new(&b.path, 115_200), &axes).unwrap();
    adapter_link(vec![PortSpec::Transport(Box::new(adapter))])
}

fn truth_length(b: &Bus, wire: usize) -> f64 {
    b.server.moteus().rig().winch_state(wire).unwrap().length
}

#[test]
fn moteus_controllers_answer_as_winch_nodes_through_the_winch_mechanics() {
    let b = bus();
    let link = link(&b);
    for wire in 0..8usize {
        match link.hello(Address(wire as u8 + 1)).unwrap() {
            NodeInfo::Winch(info) => {
                let s = SimMoteus::serial(wire);
                assert_eq!(
                    info.serial.as_str(),
                    format!("{:08X}{:08X}{:08X}", s[0], s[1], s[2])
                );
                assert_eq!(info.firmware.as_str(), "moteus-0x0108");
                assert_eq!(info.drum_radius, 0.03);
            }
            other => panic!("{other:?}"),
        }
    }
    an_adapter_moves_holds_tension_and_springs(
        &link,
        &|w| truth_length(&b, w),
        &|w, m| b.server.moteus().rig().pull(w, m),
        &[0, 1],
        2,
        4,
    );
    // What a moteus keeps, through its diagnostic stream, in cable units: the tension limit
    // as its phase current limit (20 A × 0.083 N·m/A × 5 / 0.03 m), written and read back,
    // then written to flash.
    let tmax = link.get(Address(2), keys::TENSION_MAX).unwrap();
    assert!((tmax - 20.0 * 0.083 * 5.0 / 0.03).abs() < 1e-6, "{tmax}");
    link.set(Address(2), keys::TENSION_MAX, 1500.0).unwrap();
    let amps = 1500.0 * 0.03 / (5.0 * 0.083);
    let held = |stored| {
        b.server
            .moteus()
            .config_of(1, "servo.max_current_A", stored)
    };
    assert!((held(false).unwrap() - amps).abs() < 1e-6);
    assert_eq!(held(true), Some(20.0), "in RAM only until saved");
    link.save(Address(2)).unwrap();
    assert!((held(true).unwrap() - amps).abs() < 1e-6);
    assert!((link.get(Address(2), keys::TENSION_MAX).unwrap() - 1500.0).abs() < 1e-6);
    // The watchdog timeout is the one each command asks for from then on.
    link.set(Address(2), keys::WATCHDOG_TIMEOUT, 0.5).unwrap();
    assert_eq!(
        b.server
            .moteus()
            .config_of(1, "servo.default_timeout_s", false),
        Some(0.5)
    );
    let v = link.get(Address(2), keys::SPEED_MAX).unwrap();
    assert!(
        (v - 50.0 * std::f64::consts::TAU * 0.03 / 5.0).abs() < 1e-6,
        "{v}"
    );
    // The geometry stays in the profile.
    assert!(matches!(
        link.get(Address(1), keys::ANCHOR_X),
        Err(LinkError::Nak {
            code: NakCode::UnknownKey,
            ..
        })
    ));
}

#[test]
fn rig_check_and_export_through_the_cli_on_simulated_moteus() {
    // One fdcanusb and the pose sensor; a controller stopped at rest; the phase current limit
    // as it left the factory (20 A) back after the restore.
    rig_check_and_export_through_the_cli("moteus", 2, 0, "stopped", 20.0);
}

#[test]
fn the_moteus_watchdog_estop_faults_and_silence_reach_the_host() {
    let b = bus();
    let link = link(&b);
    // The host goes silent: its commands are no longer repeated, the controller times out.
    the_watchdog_and_estop_reach_the_host(&link, &|| {
        assert_eq!(b.server.moteus().mode_of(0), Some(mode::TIMEOUT));
    });
    // A motor driver fault: a DRIVE fault, the controller stopped, modes refused.
    b.server.moteus().raise_fault(5, 33);
    let t = telemetry_until(&link, 6, |t| t.faults.contains(Faults::DRIVE)).unwrap();
    assert_eq!(t.mode, Mode::Idle);
    assert!(matches!(
        link.set_mode(Address(6), Message::Hold),
        Err(LinkError::Nak {
            code: NakCode::Faulted,
            ..
        })
    ));
    assert_eq!(
        wirecal::link::adapter::moteus_protocol::fault_name(33),
        "motor driver fault"
    );
    // A silent fdcanusb: requests time out, then it answers again.
    b.server.moteus().go_silent(3.0);
    let quiet_from = Instant::now();
    assert!(matches!(
        link.hello(Address(2)),
        Err(LinkError::Timeout { .. })
    ));
    let back = telemetry_until(&link, 2, |_| {
        quiet_from.elapsed() > Duration::from_millis(2900)
    });
    assert!(back.is_some(), "the bus never came back");
}

#[test]
fn rig_check_reads_moteus_controllers_and_names_a_fault() {
    let b = bus();
    b.server.moteus().raise_fault(2, 33);
    // And a CAN id nobody has.
    let extra = format!(
        "  - wire: w9\n    kind: moteus\n    port: {}\n    axis: 42\n    drum_radius: 0.03\n    \
         gear_ratio: 5\n    direction: 1\n    torque_constant: 0.083\n",
        b.path
    );
    let rig = drive_rig(
        "moteus",
        |_| b.path.clone(),
        |w| w + 1,
        |w| drive_mechanics(w).torque_constant,
        &extra,
    );
    let report = wirecal::rig::check::check(&rig);
    let problems = report.problems.join("\n");
    assert_eq!(report.problems.len(), 2, "{problems}");
    assert!(
        problems.contains("wire w3: moteus CAN id 3 is in fault mode: motor driver fault"),
        "{problems}"
    );
    assert!(
        problems.contains("wire w9: moteus CAN id 42 does not answer"),
        "{problems}"
    );
    let s = SimMoteus::serial(0);
    assert_eq!(
        report.drives[0].serial.as_deref(),
        Some(format!("{:08X}{:08X}{:08X}", s[0], s[1], s[2]).as_str())
    );
    assert_eq!(report.drives[0].state.as_deref(), Some("stopped"));
    assert_eq!(report.drives[2].state.as_deref(), Some("fault"));
    assert_eq!(report.drives[2].errors, ["motor driver fault"]);
}

/// A load cell: 2000 N over the ADC's range, −20 N at a reading of zero (an amplifier's
/// zero above the ADC's floor).
fn load_cell(input: &str, scale: f64, offset: f64) -> TensionSensor {
    TensionSensor {
        input: AuxAnalogInput::parse(input).unwrap(),
        scale,
        offset,
    }
}

#[test]
fn a_load_cell_on_an_aux_input_reports_the_tension_instead_of_the_motor_torque() {
    let b = bus();
    // Wires 3 and 4 have load cells; the rig file has wire 3's as it is, wire 4's with twice
    // its scale and offset: the tension reported for wire 4 is then twice the cable's, which
    // only the load cell's reading through the rig file's scale gives (the motor torque says
    // the cable's tension).
    b.server
        .moteus()
        .set_tension_sensor(2, load_cell("aux2.0", 2000.0, -20.0));
    b.server
        .moteus()
        .set_tension_sensor(3, load_cell("aux1.4", 2000.0, -20.0));
    let mut rig = drive_rig(
        "moteus",
        |_| b.path.clone(),
        |w| w + 1,
        |w| drive_mechanics(w).torque_constant,
        "",
    );
    rig.drives[2].tension_sensor = Some(load_cell("aux2.0", 2000.0, -20.0));
    rig.drives[3].tension_sensor = Some(load_cell("aux1.4", 4000.0, -40.0));
    // The rig file's text says the same.
    let text = rig.to_yaml();
    assert!(
        text.contains(
            "    tension_sensor:\n      input: aux2.0\n      scale: 2000.0\n      offset: -20.0\n"
        ),
        "{text}"
    );
    let mut again = wirecal::rig::Rig::parse(&text, "rig.yaml").unwrap();
    again.source.clone_from(&rig.source);
    for d in &mut again.drives {
        d.line = None;
    }
    for d in &mut rig.drives {
        d.line = None;
    }
    assert_eq!(again, rig);

    // rig check names where each tension came from, and a load cell pin that is not set up
    // as an analog input (wire 5's, as it left the factory).
    let mut unset = rig.clone();
    unset.drives[4].tension_sensor = Some(load_cell("aux1.0", 2000.0, 0.0));
    let report = wirecal::rig::check::check(&unset);
    assert_eq!(
        report.problems,
        [
            "wire w5: moteus CAN id 5's load cell pin aux1.0 is not an analog input \
          (aux1.pins.0.mode is 0; set it to 16 and conf write)"
        ]
    );
    let report = wirecal::rig::check::check(&rig);
    assert!(report.problems.is_empty(), "{:?}", report.problems);
    let source = |w: usize| report.drives[w].tension_source.as_deref();
    assert_eq!(source(0), Some("motor torque"));
    assert_eq!(source(2), Some("load cell aux2.0"));
    assert_eq!(source(3), Some("load cell aux1.4"));

    // Under tension control at 80 N: wire 3's load cell reads the cable within its noise,
    // wire 4's through twice the scale reads twice it, wire 2 (no load cell) the torque.
    let names: Vec<String> = (1..=8).map(|w| format!("w{w}")).collect();
    let names: Vec<&str> = names.iter().map(String::as_str).collect();
    let link = adapter_link(rig.link_ports(&names, false).unwrap());
    link.broadcast(Message::Rate { hz: 50 }).unwrap();
    for n in [2u8, 3, 4] {
        link.set_mode(Address(n), Message::Tension { setpoint: 80.0 })
            .unwrap();
    }
    let mean = |node: u8| {
        let mut seen = Vec::new();
        telemetry_until(&link, node, |t| {
            if t.mode == Mode::Tension {
                seen.push(t.tension.unwrap());
            }
            seen.len() >= 20
        })
        .unwrap();
        let m = seen.iter().sum::<f64>() / seen.len() as f64;
        let sd = (seen.iter().map(|v| (v - m).powi(2)).sum::<f64>() / seen.len() as f64).sqrt();
        (m, sd)
    };
    let (t3, sd3) = mean(3);
    assert!((t3 - 80.0).abs() < 0.5, "{t3}");
    // A load cell's own noise (0.3 N), not the motor current's.
    assert!(sd3 > 0.1 && sd3 < 0.6, "{sd3}");
    let (t4, _) = mean(4);
    assert!((t4 - 160.0).abs() < 1.0, "{t4}");
    let (t2, sd2) = mean(2);
    assert!((t2 - 80.0).abs() < 5.0, "{t2}");
    // The motor torque carries the simulated current's noise, several times the load cell's.
    assert!(sd2 > 2.0 * sd3, "{sd2} {sd3}");
}

#[test]
fn a_bad_tension_sensor_is_named_with_file_and_line() {
    let rig = |kind: &str, sensor: &str| {
        format!(
            "format: wirecal-rig/1\nrobot: lab-8x4m\ndrives:\n  - wire: w1\n    kind: {kind}\n    \
             port: /dev/ttyACM0\n    axis: 1\n    drum_radius: 0.03\n    gear_ratio: 5\n    \
             direction: 1\n    torque_constant: 0.083\n    tension_sensor:\n{sensor}"
        )
    };
    let err = |kind: &str, sensor: &str| {
        wirecal::rig::Rig::parse(&rig(kind, sensor), "rig.yaml")
            .unwrap_err()
            .0
    };
    let good = "      input: aux2.0\n      scale: 2000\n";
    let r = wirecal::rig::Rig::parse(&rig("moteus", good), "rig.yaml").unwrap();
    let t = r.drives[0].tension_sensor.unwrap();
    assert_eq!(
        (t.input.port, t.input.pin, t.scale, t.offset),
        (2, 0, 2000.0, 0.0)
    );
    assert_eq!(t.input.register(), 0x068);
    for (sensor, says) in [
        (
            "      input: aux3.1\n      scale: 2000\n",
            "tension_sensor.input `aux3.1`: give a moteus aux analog pin",
        ),
        (
            "      input: aux1.5\n      scale: 2000\n",
            "tension_sensor.input `aux1.5`",
        ),
        (
            "      input: aux1.2\n      scale: 0\n",
            "tension_sensor.scale 0:",
        ),
        (
            "      input: aux1.2\n      scale: .nan\n",
            "tension_sensor.scale NaN:",
        ),
    ] {
        let e = err("moteus", sensor);
        assert!(e.starts_with("rig.yaml:4: drives[0]: w1: "), "{e}");
        assert!(e.contains(says), "{e}");
    }
    // Keys the parser refuses are located at their own line.
    let e = err(
        "moteus",
        "      input: aux1.2\n      scale: 2000\n      gain: 3\n",
    );
    assert!(e.starts_with("rig.yaml:15"), "{e}");
    assert!(e.contains("unknown field `gain`"), "{e}");
    let e = err("moteus", "      input: aux1.2\n");
    assert!(e.contains("missing field `scale`"), "{e}");
    // Where no load cell can be read.
    let e = err("odrive", good).replace("axis 1", "");
    assert!(e.contains("an ODrive 0.5 cannot report a load cell"), "{e}");
    let e = err("wirecal", good);
    assert!(
        e.contains("a wirecal drive reports its own tension sensor"),
        "{e}"
    );
}

/// The rig file of the bus: wire w on CAN id w + 1, [`drive_mechanics`] (odd wires wind the
/// other way).
fn bus_rig(b: &Bus) -> wirecal::rig::Rig {
    drive_rig(
        "moteus",
        |_| b.path.clone(),
        |w| w + 1,
        |w| drive_mechanics(w).torque_constant,
        "",
    )
}

fn lengths(rig: &wirecal::rig::Rig) -> Vec<f64> {
    let report = wirecal::rig::check::check(rig);
    assert!(report.problems.is_empty(), "{:?}", report.problems);
    report.drives.iter().map(|d| d.length.unwrap()).collect()
}

/// Every wire's `rig check` length now is the one `before`, within the reading noise; the
/// lengths read now.
fn same_lengths(rig: &wirecal::rig::Rig, before: &[f64]) -> Vec<f64> {
    let now = lengths(rig);
    for (w, (a, b)) in before.iter().zip(&now).enumerate() {
        assert!(
            (a - b).abs() < 6.0 * LENGTH_NOISE,
            "w{}: {a} then {b}",
            w + 1
        );
    }
    now
}

fn wire_names() -> Vec<&'static str> {
    vec!["w1", "w2", "w3", "w4", "w5", "w6", "w7", "w8"]
}

/// The lab robot's profile with an encoder offset on every wire (some negative).
fn offset_profile() -> wirecal::profile::Profile {
    let mut p =
        wirecal::profile::Profile::load(&crate::common::repo_path("profiles/lab-8x4m.yaml"))
            .unwrap();
    for (i, w) in p.robot.wires.iter_mut().enumerate() {
        w.offset = 0.05 * i as f64 - 0.17;
    }
    p
}

/// Wire 3's controller (direction +1) configured by other software to count the other way
/// from 3.25 output revolutions.
fn configured_by_hand(b: &Bus) {
    let mut m = b.server.moteus();
    m.set_config_raw(2, "motor_position.output.sign", Some(-1.0));
    m.set_config_raw(2, "motor_position.output.offset", Some(3.25));
}

/// The simulated rig's reading noise, m (1σ), from the scenario.
const LENGTH_NOISE: f64 = 0.0002;

#[test]
fn a_controller_configured_with_its_own_sign_and_offset_reads_the_same_cable() {
    let b = bus();
    let rig = bus_rig(&b);
    let before = lengths(&rig);
    // Other software set wire 3's controller (direction +1) to count the other way from
    // 3.25 revolutions, and wire 4's (direction −1) to an offset of −7.5.
    configured_by_hand(&b);
    b.server
        .moteus()
        .set_config_raw(3, "motor_position.output.offset", Some(-7.5));
    {
        let m = b.server.moteus();
        // What the controller itself reports has moved by many centimetres of cable.
        assert!((m.reported_position(2).unwrap() + m.reported_position(3).unwrap()).abs() > 1.0);
    }
    let after = same_lengths(&rig, &before);
    // Tension and motion through the new sign: wire 3 holds 80 N (the torque turned round
    // to the controller's frame) and a position command pays out where it is asked.
    let link = adapter_link(rig.link_ports(&wire_names(), false).unwrap());
    link.broadcast(Message::Rate { hz: 50 }).unwrap();
    link.set_mode(Address(3), Message::Tension { setpoint: 80.0 })
        .unwrap();
    let t = telemetry_until(&link, 3, |t| {
        t.mode == Mode::Tension && t.tension.is_some_and(|v| (v - 80.0).abs() < 10.0)
    });
    assert!(t.is_some(), "no 80 N on wire 3");
    let w = b.server.moteus().rig().winch_state(2).unwrap();
    assert_eq!(w.mode, Mode::Tension);
    let target = after[3] + 0.02;
    link.set_mode(Address(4), Message::Position { length: target })
        .unwrap();
    let t = telemetry_until(&link, 4, |t| (t.length - target).abs() < 1e-3);
    assert!(t.is_some(), "wire 4 never reached {target}");
}

#[test]
fn export_writes_the_direction_and_position_reference_and_restore_brings_the_old_back() {
    use wirecal::export::{apply, plan, read_rig, restore_plan, write_backup};
    let b = bus();
    let rig = bus_rig(&b);
    configured_by_hand(&b);
    let before = lengths(&rig);
    let profile = offset_profile();
    let store = std::env::temp_dir().join(format!("wirecal-moteus-frame-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&store);

    let link = adapter_link(rig.link_ports(&wire_names(), false).unwrap());
    let h = link.handle();
    // Armed, a controller refuses: a new frame would make moteus restart its position
    // tracking under the position loop (a jump), a new sign would turn the torque round.
    link.set_mode(Address(1), Message::Tension { setpoint: 40.0 })
        .unwrap();
    assert!(matches!(
        h.set(Address(1), keys::ENCODER_OFFSET, 0.3),
        Err(LinkError::Nak {
            code: NakCode::Busy,
            ..
        })
    ));
    // An export then says what to do instead of only "NAK Busy".
    let (states, _) = read_rig(&h, &profile).unwrap();
    let refused = apply(&h, &wirecal::export::plan_from(&profile, &states));
    let (wire, message) = refused.failed.clone().expect("refused while armed");
    assert_eq!(wire, "w1", "{refused:?}");
    assert!(
        message.contains("only while its winch is stopped") && message.contains("stop the winches"),
        "{message}"
    );
    link.set_mode(Address(1), Message::Idle).unwrap();

    let (states, _) = read_rig(&h, &profile).unwrap();
    let backup_path =
        write_backup(&store, "lab-8x4m", &states, std::time::SystemTime::now()).unwrap();
    let plans = wirecal::export::plan_from(&profile, &states);
    let keys_of = |w: usize| -> Vec<&str> {
        let mut k: Vec<&str> = plans[w].changes.iter().map(|c| c.key.as_str()).collect();
        k.sort_unstable();
        k
    };
    // Wire 1 counts the right way already; wire 2 winds the other way (direction −1, sign
    // 1 from the factory); wire 3 was set the other way by hand.
    assert_eq!(keys_of(0), ["encoder.offset", "tension.max"]);
    assert_eq!(
        keys_of(1),
        ["drive.direction", "encoder.offset", "tension.max"]
    );
    assert_eq!(
        keys_of(2),
        ["drive.direction", "encoder.offset", "tension.max"]
    );
    let outcome = apply(&h, &plans);
    assert!(outcome.complete(), "{outcome:?}");
    // Idempotent: nothing left to write.
    let again = plan(&h, &profile).unwrap();
    assert!(again.iter().all(|p| p.is_empty()), "{again:?}");
    drop(h);
    drop(link);

    // Compensated: the same cable as before the export.
    let after = same_lengths(&rig, &before);
    // Each controller itself now reports the calibrated cable length, in output
    // revolutions, growing as cable pays out: (reading − offset) / metres per revolution.
    let per_rev = std::f64::consts::TAU * 0.03 / 5.0;
    let moved = before
        .iter()
        .zip(&after)
        .map(|(a, c)| (a - c).abs())
        .fold(0.0, f64::max);
    let mut worst: f64 = 0.0;
    for (w, wire) in profile.robot.wires.iter().enumerate() {
        let (own, reading) = {
            let m = b.server.moteus();
            (m.reported_position(w).unwrap(), m.true_reading(w))
        };
        let calibrated = (reading - wire.offset) / per_rev;
        worst = worst.max((own - calibrated).abs());
        assert!(
            (own - calibrated).abs() < 1e-9,
            "w{}: reports {own} rev, calibrated {calibrated}",
            w + 1
        );
        let m = b.server.moteus();
        assert_eq!(
            m.config_of(w, "motor_position.output.sign", true),
            Some(drive_mechanics(w).direction),
            "w{}: sign in flash",
            w + 1
        );
    }
    eprintln!(
        "export: rig check lengths moved at most {:.3} mm; controllers' own positions within \
         {:.1e} rev ({:.1e} mm) of the calibrated lengths (noise-free truth)",
        moved * 1e3,
        worst,
        worst * per_rev * 1e3
    );

    // Restore: the old sign and offset, in RAM and flash, and still the same cable.
    let link = adapter_link(rig.link_ports(&wire_names(), false).unwrap());
    let h = link.handle();
    let backup = wirecal::export::load_backup(&backup_path).unwrap();
    let (now, _) = read_rig(&h, &profile).unwrap();
    let outcome = apply(&h, &restore_plan(&backup, &now));
    assert!(outcome.complete(), "{outcome:?}");
    drop(h);
    drop(link);
    {
        let m = b.server.moteus();
        for stored in [false, true] {
            assert_eq!(
                m.config_of(2, "motor_position.output.sign", stored),
                Some(-1.0)
            );
            assert_eq!(
                m.config_of(2, "motor_position.output.offset", stored),
                Some(3.25)
            );
            assert_eq!(
                m.config_of(1, "motor_position.output.sign", stored),
                Some(1.0)
            );
            assert_eq!(
                m.config_of(1, "motor_position.output.offset", stored),
                Some(0.0)
            );
        }
    }
    same_lengths(&rig, &before);

    // Exported again, tension through the new signs: wires 2 and 3 (both signs turned)
    // hold 80 N, the torque commanded in each controller's new frame.
    let link = adapter_link(rig.link_ports(&wire_names(), false).unwrap());
    let h = link.handle();
    let (states, _) = read_rig(&h, &profile).unwrap();
    let outcome = apply(&h, &wirecal::export::plan_from(&profile, &states));
    assert!(outcome.complete(), "{outcome:?}");
    link.broadcast(Message::Rate { hz: 50 }).unwrap();
    for n in [2u8, 3] {
        link.set_mode(Address(n), Message::Tension { setpoint: 80.0 })
            .unwrap();
        let held = telemetry_until(&link, n, |t| {
            t.mode == Mode::Tension && t.tension.is_some_and(|v| (v - 80.0).abs() < 10.0)
        });
        assert!(held.is_some(), "no 80 N on wire {n}");
    }
    drop(h);
    drop(link);
    let _ = std::fs::remove_dir_all(&store);
}

#[test]
fn a_controller_whose_output_frame_cannot_be_read_is_named_with_wire_and_key() {
    let b = bus();
    let rig = bus_rig(&b);
    // An older firmware without motor_position.output.offset on wire 5.
    b.server
        .moteus()
        .set_config_raw(4, "motor_position.output.offset", None);
    let report = wirecal::rig::check::check(&rig);
    assert_eq!(
        report.problems,
        [
            "wire w5: moteus CAN id 5: motor_position.output.offset: conf get answers \
          `ERR unknown item`, not a number (a firmware without it?)"
        ]
    );
    let Err(e) = rig.link_ports(&wire_names(), false) else {
        panic!("the link opened");
    };
    assert!(
        e.0.contains("wire w5: moteus CAN id 5 on") && e.0.contains("motor_position.output.offset"),
        "{e}"
    );
    // Through an adapter opened without the rig's check: the controller does not connect
    // (NAK 11) and takes no mode it would need the frame for, but it can always be stopped.
    let direct = link(&b);
    let unsupported = |r: Result<_, LinkError>| {
        matches!(
            r,
            Err(LinkError::Nak {
                code: NakCode::Unsupported,
                ..
            })
        )
    };
    assert!(unsupported(direct.hello(Address(5)).map(|_| ())));
    assert!(unsupported(direct.set_mode(Address(5), Message::Hold)));
    direct.set_mode(Address(5), Message::Idle).unwrap();
    drop(direct);
    // A sign that is not ±1 (set without the firmware's own normalisation).
    b.server
        .moteus()
        .set_config_raw(4, "motor_position.output.offset", Some(0.0));
    b.server
        .moteus()
        .set_config_raw(6, "motor_position.output.sign", Some(0.5));
    let report = wirecal::rig::check::check(&rig);
    assert_eq!(
        report.problems,
        ["wire w7: moteus CAN id 7: motor_position.output.sign is 0.5, not 1 or -1"]
    );
}

#[test]
fn sim_as_moteus_with_a_load_cell_serves_it_and_rig_check_reads_it() {
    use std::io::{BufRead, BufReader};
    use std::process::{Command, Stdio};
    let bin = env!("CARGO_BIN_EXE_wirecal");
    let dir = std::env::temp_dir().join(format!("wirecal-moteus-cell-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let run = |args: &[&str]| {
        let o = Command::new(bin).args(args).output().unwrap();
        (
            o.status.code(),
            String::from_utf8_lossy(&o.stderr).into_owned(),
        )
    };
    let scenario = fixture("lab-moved.yaml");
    let scenario = scenario.to_str().unwrap();
    let sim = |kind: &'static str, cells: &'static str| {
        [
            "sim",
            "--pty",
            "--as",
            kind,
            "--scenario",
            scenario,
            "--load-cell",
            cells,
        ]
    };
    // Refused: a wire the robot does not have, and a drive kind without aux inputs.
    let (code, err) = run(&sim("moteus", "w3,w99"));
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("--load-cell w99: the scenario's robot has no wire `w99`"),
        "{err}"
    );
    let (code, err) = run(&sim("odrive", "w3"));
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("--load-cell needs --as moteus"), "{err}");

    // Wire 3's load cell as a rig file describes it: aux1.2, 2000 N over the range, −20 N
    // at a reading of zero; wire 5 gets the default one.
    let mut given = drive_rig(
        "moteus",
        |_| "/dev/null".into(),
        |w| w + 1,
        |w| drive_mechanics(w).torque_constant,
        "",
    );
    given.drives[2].tension_sensor = Some(load_cell("aux1.2", 2000.0, -20.0));
    let given_path = dir.join("given.yaml");
    std::fs::write(&given_path, given.to_yaml()).unwrap();
    let written = dir.join("rig.yaml");
    // Killed when dropped: a failing assertion must not leave the simulator running.
    let mut child = crate::link_util::KillOnDrop(
        Command::new(bin)
            .args(sim("moteus", "w3,w5"))
            .arg("--rig")
            .arg(&given_path)
            .arg("--write-rig")
            .arg(&written)
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    let mut stdout = BufReader::new(child.0.stdout.take().unwrap());
    for _ in 0..2 {
        let mut line = String::new();
        stdout.read_line(&mut line).unwrap();
        assert!(line.starts_with("/dev/"), "{line}");
    }
    let text = std::fs::read_to_string(&written).unwrap();
    assert!(
        text.contains(
            "    tension_sensor:\n      input: aux1.2\n      scale: 2000.0\n      offset: -20.0\n"
        ),
        "{text}"
    );
    assert!(
        text.contains("    tension_sensor:\n      input: aux2.0\n"),
        "{text}"
    );
    let check = |rig_file: &std::path::Path| {
        let o = Command::new(bin)
            .args(["rig", "check", "--json"])
            .arg(rig_file)
            .output()
            .unwrap();
        let out = String::from_utf8_lossy(&o.stdout).into_owned();
        assert_eq!(
            o.status.code(),
            Some(0),
            "{out}{}",
            String::from_utf8_lossy(&o.stderr)
        );
        serde_json::from_str::<serde_json::Value>(&out).unwrap()
    };
    let v = check(&written);
    let drive = |v: &serde_json::Value, w: usize| v["drives"][w].clone();
    assert_eq!(drive(&v, 2)["tension_source"], "load cell aux1.2");
    assert_eq!(drive(&v, 4)["tension_source"], "load cell aux2.0");
    assert_eq!(drive(&v, 0)["tension_source"], "motor torque");
    // The cables hang attached at their pretension: both load cells read it (through
    // different inputs, scales and offsets, within their 0.3 N noise), the stopped motor's
    // torque says nothing.
    let tension = |v: &serde_json::Value, w: usize| drive(v, w)["tension"].as_f64().unwrap();
    let (t3, t5) = (tension(&v, 2), tension(&v, 4));
    assert!(t3 > 10.0 && (t3 - t5).abs() < 2.0, "{t3} {t5}");
    assert_eq!(tension(&v, 0), 0.0);
    // The same reading through another offset (50 N more): the tension is the load cell's
    // reading through the rig file.
    let shifted = dir.join("shifted.yaml");
    std::fs::write(&shifted, text.replace("offset: -20.0", "offset: 30.0")).unwrap();
    let t = tension(&check(&shifted), 2);
    assert!((t - t3 - 50.0).abs() < 2.0, "{t} against {t3}");
    eprintln!("load cells: w3 {t3:.2} N, w5 {t5:.2} N; w3 through +50 N offset {t:.2} N");
    // SAFETY: kill(2) on our own child's pid.
    unsafe { libc::kill(child.0.id() as libc::pid_t, libc::SIGTERM) };
    let _ = child.0.wait();
    let _ = std::fs::remove_dir_all(&dir);
}
