//! `rig check`: connect to every drive of a rig, identify it and read it without moving
//! anything, and name every problem found on the way (a port that does not open, a drive that
//! does not answer, a drive in an error state with its errors by name, a drive whose own
//! torque constant disagrees with the rig file).

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Duration;

use serde::Serialize;

use super::{Drive, DriveKind, Rig};
use crate::link::adapter::odrive::{OdriveClient, error_names};
use crate::link::adapter::odrive_ascii::state;
use crate::link::protocol::{Address, Message};
use crate::link::transport::{SerialConfig, SerialTransport};
use crate::link::{Link, LinkConfig, NodeInfo, PortSpec};

/// What was read from one drive. `None`: could not be read.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DriveReport {
    pub wire: String,
    pub kind: DriveKind,
    pub port: String,
    pub axis: u32,
    pub serial: Option<String>,
    pub firmware: Option<String>,
    /// m of cable, from the drive's own position estimate through the winch mechanics.
    pub length: Option<f64>,
    /// N, from the motor current (ODrive), the motor torque or a load cell (moteus) or the
    /// winch's own tension sensor (wirecal).
    pub tension: Option<f64>,
    /// Where `tension` came from: `motor current`, `motor torque`, `load cell auxP.N` (a
    /// moteus aux analog input) or `node` (what a wirecal node reports).
    pub tension_source: Option<String>,
    /// The drive's state in words (`IDLE`, `CLOSED_LOOP_CONTROL`; a wirecal node's mode).
    pub state: Option<String>,
    /// The drive's errors by name, empty when none.
    pub errors: Vec<String>,
}

/// Every drive's report and every problem, in the rig file's order.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RigReport {
    pub drives: Vec<DriveReport>,
    pub problems: Vec<String>,
}

/// How long one answer is waited for.
const PATIENCE: Duration = Duration::from_millis(300);

/// Check every drive of `rig` (see the module documentation). Nothing is written to a
/// drive, nothing moves.
pub fn check(rig: &Rig) -> RigReport {
    let mut by_port: BTreeMap<PathBuf, Vec<&Drive>> = BTreeMap::new();
    for d in &rig.drives {
        by_port.entry(d.port.clone()).or_default().push(d);
    }
    let mut reports: BTreeMap<String, DriveReport> = BTreeMap::new();
    let mut problems = Vec::new();
    for (port, drives) in &by_port {
        let kind = drives[0].kind;
        let found = match kind {
            DriveKind::Odrive => check_odrive(port, drives, &mut problems),
            DriveKind::Wirecal => check_wirecal(port, drives, &mut problems),
            DriveKind::Moteus => check_moteus(port, drives, &mut problems),
        };
        for r in found {
            reports.insert(r.wire.clone(), r);
        }
    }
    let drives = rig
        .drives
        .iter()
        .filter_map(|d| reports.remove(&d.wire))
        .collect();
    RigReport { drives, problems }
}

fn blank(d: &Drive) -> DriveReport {
    DriveReport {
        wire: d.wire.clone(),
        kind: d.kind,
        port: d.port.display().to_string(),
        axis: d.axis,
        serial: None,
        firmware: None,
        length: None,
        tension: None,
        tension_source: None,
        state: None,
        errors: Vec::new(),
    }
}

fn check_odrive(
    port: &std::path::Path,
    drives: &[&Drive],
    problems: &mut Vec<String>,
) -> Vec<DriveReport> {
    let mut out: Vec<DriveReport> = drives.iter().map(|d| blank(d)).collect();
    let cfg = SerialConfig::new(port, drives[0].baud);
    let transport = match SerialTransport::open(&cfg) {
        Ok(t) => t,
        Err(e) => {
            problems.push(format!(
                "{e}: the port does not open (wires {})",
                wires(drives)
            ));
            return out;
        }
    };
    let mut c = OdriveClient::new(transport);
    c.timeout = PATIENCE;
    let info = match c.board_info() {
        Ok(info) => info,
        Err(e) => {
            problems.push(format!(
                "{}: the ODrive does not answer (wires {}): {e}",
                port.display(),
                wires(drives)
            ));
            return out;
        }
    };
    for (d, r) in drives.iter().zip(&mut out) {
        r.serial = Some(info.serial.clone());
        r.firmware = Some(info.firmware.clone());
        if !crate::link::adapter::odrive::speaks(&info.firmware) {
            problems.push(format!(
                "wire {}: ODrive firmware {} on {}: this wirecal speaks 0.5.x",
                d.wire,
                info.firmware,
                port.display()
            ));
        }
        let Some(m) = d.mechanics else { continue };
        let ax = d.axis;
        let read = (|| {
            let (turns, turns_per_s) = c.feedback(ax)?;
            let iq = c.read_f64(&format!("axis{ax}.motor.current_control.Iq_measured"))?;
            let s = c.read_u64(&format!("axis{ax}.current_state"))?;
            let errors = c.errors(ax)?;
            let kt = c.read_f64(&format!("axis{ax}.motor.config.torque_constant"))?;
            Ok::<_, crate::link::adapter::odrive::OdriveError>((
                turns,
                turns_per_s,
                iq,
                s,
                errors,
                kt,
            ))
        })();
        match read {
            Ok((turns, turns_per_s, iq, s, errors, kt)) => {
                let speed = m.speed_from_turns(turns_per_s);
                r.length = Some(m.length_from_turns(turns));
                r.tension = Some(m.tension_from_current(iq, speed));
                r.tension_source = Some("motor current".into());
                r.state = Some(state::name(s as u32).to_owned());
                r.errors = error_names(&errors);
                if !r.errors.is_empty() {
                    problems.push(format!(
                        "wire {}: ODrive {} axis {ax} is in an error state: {}",
                        d.wire,
                        info.serial,
                        r.errors.join(", ")
                    ));
                }
                if (kt - m.torque_constant).abs() > 0.01 * m.torque_constant {
                    problems.push(format!(
                        "wire {}: the rig file's torque_constant {} N·m/A differs from the drive's \
                         motor.config.torque_constant {kt}: the drive turns torque setpoints into \
                         current with its own",
                        d.wire, m.torque_constant
                    ));
                }
            }
            Err(e) => problems.push(format!("wire {}: axis {ax} does not answer: {e}", d.wire)),
        }
    }
    out
}

fn check_wirecal(
    port: &std::path::Path,
    drives: &[&Drive],
    problems: &mut Vec<String>,
) -> Vec<DriveReport> {
    let mut out: Vec<DriveReport> = drives.iter().map(|d| blank(d)).collect();
    let spec = PortSpec::Serial(SerialConfig::new(port, drives[0].baud));
    let config = LinkConfig {
        heartbeat: None,
        ..LinkConfig::default()
    };
    let link = match Link::open(vec![spec], config, None) {
        Ok(l) => l,
        Err(e) => {
            problems.push(format!(
                "{e}: the port does not open (wires {})",
                wires(drives)
            ));
            return out;
        }
    };
    for (d, r) in drives.iter().zip(&mut out) {
        let Ok(address) = u8::try_from(d.axis).map(Address) else {
            continue;
        };
        match link.hello(address) {
            Ok(NodeInfo::Winch(info)) => {
                r.serial = Some(info.serial.as_str().to_owned());
                r.firmware = Some(info.firmware.as_str().to_owned());
            }
            Ok(NodeInfo::Sensor(_)) => {
                problems.push(format!(
                    "wire {}: node {address} on {} is a pose sensor, not a winch",
                    d.wire,
                    port.display()
                ));
                continue;
            }
            Err(e) => {
                problems.push(format!("wire {}: {e} on {}", d.wire, port.display()));
                continue;
            }
        }
        match link.request(address, Message::Poll) {
            Ok(Message::Telemetry(t)) => {
                r.length = Some(t.length);
                r.tension = t.tension;
                r.tension_source = t.tension.map(|_| "node".into());
                r.state = Some(t.mode.mnemonic().to_owned());
                if !t.faults.is_empty() {
                    let names = crate::wizard::app::fault_names(t.faults);
                    r.errors = vec![names.clone()];
                    problems.push(format!(
                        "wire {}: node {address} reports faults {names}",
                        d.wire
                    ));
                }
            }
            Ok(other) => problems.push(format!(
                "wire {}: node {address} answered POLL with {}",
                d.wire,
                other.mnemonic()
            )),
            Err(e) => problems.push(format!("wire {}: {e}", d.wire)),
        }
    }
    out
}

fn check_moteus(
    port: &std::path::Path,
    drives: &[&Drive],
    problems: &mut Vec<String>,
) -> Vec<DriveReport> {
    use crate::link::adapter::moteus::{MoteusAdapter, MoteusAxis};
    use crate::link::adapter::moteus_protocol::{fault_name, mode};
    /// `aux[12].pins.X.mode` of an analog input (moteus reference, "aux[12].pins.X.mode").
    const AUX_PIN_ANALOG_IN: f64 = 16.0;
    let mut out: Vec<DriveReport> = drives.iter().map(|d| blank(d)).collect();
    let axes: Vec<MoteusAxis> = drives
        .iter()
        .filter_map(|d| {
            Some(MoteusAxis {
                address: Address(1),
                can_id: u8::try_from(d.axis).ok()?,
                mechanics: d.mechanics?,
                tension_sensor: d.tension_sensor,
            })
        })
        .collect();
    let cfg = SerialConfig::new(port, drives[0].baud);
    let mut adapter = match MoteusAdapter::open(&cfg, &axes) {
        Ok(mut a) => {
            a.timeout = PATIENCE;
            a
        }
        Err(e) => {
            problems.push(format!(
                "{e}: the port does not open (wires {})",
                wires(drives)
            ));
            return out;
        }
    };
    for (i, (d, r)) in drives.iter().zip(&mut out).enumerate() {
        let Some(m) = d.mechanics else { continue };
        let silent = || {
            format!(
                "wire {}: moteus CAN id {} does not answer through the fdcanusb on {}",
                d.wire,
                d.axis,
                port.display()
            )
        };
        let Some((serial, firmware)) = adapter.identity(i).ok().flatten() else {
            problems.push(silent());
            continue;
        };
        r.serial = Some(serial);
        r.firmware = Some(firmware);
        // Without its output sign and offset nothing it reports can be read as cable.
        if let Err(e) = adapter.read_output_frame(i) {
            problems.push(format!("wire {}: moteus CAN id {}: {e}", d.wire, d.axis));
            continue;
        }
        let Some(q) = adapter.query(i).ok().flatten() else {
            problems.push(silent());
            continue;
        };
        r.length = Some(m.length_from_turns(q.position));
        r.tension = adapter.tension(i, &q);
        r.tension_source = Some(match d.tension_sensor {
            Some(s) => format!("load cell {}", s.input),
            None => "motor torque".into(),
        });
        if let Some(s) = d.tension_sensor {
            // moteus reads every aux pin's register whatever the pin is set up as: a pin that
            // is not an analog input reads a constant, which would pass for a slack cable.
            let item = format!("aux{}.pins.{}.mode", s.input.port, s.input.pin);
            match adapter
                .diagnostic(i, &format!("conf get {item}"))
                .ok()
                .flatten()
            {
                Some(v) if v.parse::<f64>().ok() == Some(AUX_PIN_ANALOG_IN) => {}
                Some(v) => problems.push(format!(
                    "wire {}: moteus CAN id {}'s load cell pin {} is not an analog input ({item} \
                     is {v}; set it to 16 and conf write)",
                    d.wire, d.axis, s.input
                )),
                None => problems.push(format!(
                    "wire {}: moteus CAN id {} did not say what {item} is",
                    d.wire, d.axis
                )),
            }
            if q.sensor.is_none() {
                problems.push(format!(
                    "wire {}: moteus CAN id {} did not report its load cell's input {}",
                    d.wire, d.axis, s.input
                ));
            }
        }
        r.state = Some(mode::name(q.mode).to_owned());
        if q.mode == mode::FAULT {
            r.errors = vec![fault_name(q.fault)];
            problems.push(format!(
                "wire {}: moteus CAN id {} is in fault mode: {}",
                d.wire,
                d.axis,
                fault_name(q.fault)
            ));
        }
    }
    out
}

fn wires(drives: &[&Drive]) -> String {
    drives
        .iter()
        .map(|d| d.wire.as_str())
        .collect::<Vec<_>>()
        .join(", ")
}
