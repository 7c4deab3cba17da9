//! The rig file (`format: wirecal-rig/1`, `wirecal-rig(5)`): which drive moves which wire and
//! the winch mechanics that turn the drive's motor units into cable units. It is not
//! geometry, so it lives beside the profile, not in it: the same profile commissions the
//! robot whatever drives its winches, and a drive swapped for another kind changes only the
//! rig file.
//!
//! Loading validates everything and names the file and line of a bad entry: the values as
//! they are read (serde's position), the checks between entries (two wires on one axis, two
//! protocols on one port) by the line of the entry's `-`.

use std::collections::HashMap;
use std::fmt;
use std::path::{Path, PathBuf};

use serde::Deserialize;
use serde::de::{self, Deserializer};

use crate::fsutil;
use crate::profile::schema::{Name, NonNegative, Positive};
use crate::profile::{Profile, locate};

pub mod check;

pub use crate::link::adapter::WinchMechanics;
pub use crate::link::adapter::moteus::{AuxAnalogInput, TensionSensor};
use crate::link::adapter::moteus::{MoteusAdapter, MoteusAxis};
use crate::link::adapter::odrive::{OdriveAdapter, OdriveAxis};
use crate::link::protocol::Address;
use crate::link::{LinkConfig, PortSpec, SerialConfig};

pub const FORMAT: &str = "wirecal-rig/1";

/// A rig file is a few dozen lines; anything much bigger is not one.
pub const MAX_RIG_BYTES: u64 = 1 << 20;

/// The serial speed used when a drive gives none: what ODrive's UART and the wirecal
/// firmware default to (USB CDC ports ignore it).
pub const DEFAULT_BAUD: u32 = 115_200;

/// How long a request to a drive behind an adapter is waited for before it is sent again
/// ([`Rig::link_config`]); with the link's 3 resends, 1 s before it counts as unanswered.
pub const ADAPTER_REQUEST_TIMEOUT: std::time::Duration = std::time::Duration::from_millis(250);

/// What a drive is, and so which protocol its port speaks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum DriveKind {
    /// A controller running wirecal firmware (`wirecal-protocol(7)`); `axis` is its address.
    Wirecal,
    /// An ODrive (firmware 0.5.x, ASCII protocol); `axis` is 0 or 1.
    Odrive,
    /// A moteus controller behind an fdcanusb; `axis` is its CAN id.
    Moteus,
}

impl DriveKind {
    pub fn name(self) -> &'static str {
        match self {
            DriveKind::Wirecal => "wirecal",
            DriveKind::Odrive => "odrive",
            DriveKind::Moteus => "moteus",
        }
    }

    /// The `axis` values this kind takes, as a range and in words.
    fn axis_range(self) -> (u32, u32, &'static str) {
        match self {
            DriveKind::Wirecal => (1, 254, "a node address 1–254"),
            DriveKind::Odrive => (0, 1, "ODrive axis 0 or 1"),
            DriveKind::Moteus => (1, 127, "a CAN id 1–127"),
        }
    }
}

impl fmt::Display for DriveKind {
    fn fmt(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// One drive: the wire it moves, where it is reached and its winch's mechanics.
#[derive(Debug, Clone, PartialEq)]
pub struct Drive {
    pub wire: String,
    pub kind: DriveKind,
    pub port: PathBuf,
    /// ODrive axis, moteus CAN id or wirecal node address.
    pub axis: u32,
    pub baud: u32,
    /// `None` only for a wirecal drive, whose firmware does the conversion itself.
    pub mechanics: Option<WinchMechanics>,
    /// A load cell that measures the cable's tension instead of the motor current (moteus:
    /// on an aux analog input).
    pub tension_sensor: Option<TensionSensor>,
    /// The line of the entry in the rig file, for messages.
    pub line: Option<usize>,
}

/// A pose-sensor node (wirecal-protocol) on a port of its own or on a wirecal bus.
#[derive(Debug, Clone, PartialEq)]
pub struct PoseSensorPort {
    pub port: PathBuf,
    pub address: u8,
    pub baud: u32,
}

/// A validated rig file.
#[derive(Debug, Clone, PartialEq)]
pub struct Rig {
    pub robot: String,
    pub drives: Vec<Drive>,
    pub pose_sensor: Option<PoseSensorPort>,
    /// The file as named, for messages.
    pub source: String,
}

/// Why a rig file was refused: always `file[:line[:column]]: what`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct RigError(pub String);

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RigFile {
    format: String,
    robot: Name,
    drives: Vec<DriveFile>,
    #[serde(default)]
    pose_sensor: Option<PoseSensorFile>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct PoseSensorFile {
    port: String,
    #[serde(default)]
    address: Option<u8>,
    #[serde(default)]
    baud: Option<u32>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct DriveFile {
    wire: Name,
    kind: DriveKind,
    port: String,
    axis: u32,
    #[serde(default)]
    baud: Option<u32>,
    #[serde(default)]
    drum_radius: Option<Positive>,
    #[serde(default)]
    gear_ratio: Option<Positive>,
    #[serde(default)]
    direction: Option<Sign>,
    #[serde(default)]
    torque_constant: Option<Positive>,
    #[serde(default)]
    friction: Option<NonNegative>,
    #[serde(default)]
    tension_sensor: Option<TensionSensorFile>,
}

/// `tension_sensor:` of a drive: where the load cell's reading comes from and how it turns
/// into newtons.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct TensionSensorFile {
    input: String,
    scale: f64,
    #[serde(default)]
    offset: Option<f64>,
}

/// `direction`: exactly 1 or −1.
#[derive(Debug, Clone, Copy)]
struct Sign(f64);

impl<'de> Deserialize<'de> for Sign {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        // The check runs inside the visitor, so that the error carries the value's position.
        struct V;
        impl de::Visitor<'_> for V {
            type Value = Sign;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("direction 1 or -1")
            }
            fn visit_i64<E: de::Error>(self, v: i64) -> Result<Sign, E> {
                match v {
                    1 | -1 => Ok(Sign(v as f64)),
                    _ => Err(E::custom(format!("direction must be 1 or -1 (got {v})"))),
                }
            }
            fn visit_u64<E: de::Error>(self, v: u64) -> Result<Sign, E> {
                self.visit_i64(i64::try_from(v).unwrap_or(i64::MAX))
            }
            fn visit_f64<E: de::Error>(self, v: f64) -> Result<Sign, E> {
                Err(E::custom(format!(
                    "direction must be 1 or -1 (got {v}); write it as an integer"
                )))
            }
        }
        d.deserialize_i64(V)
    }
}

impl Rig {
    /// Read and validate a rig file.
    pub fn load(path: &Path) -> Result<Rig, RigError> {
        let source = path.display().to_string();
        let bytes = fsutil::read_regular(path, MAX_RIG_BYTES)
            .map_err(|e| RigError(format!("{source}: {e}")))?;
        let text =
            String::from_utf8(bytes).map_err(|_| RigError(format!("{source}: not UTF-8 text")))?;
        Rig::parse(&text, &source)
    }

    /// Validate a rig file's text; `source` names it in messages.
    pub fn parse(text: &str, source: &str) -> Result<Rig, RigError> {
        let file: RigFile =
            serde_yaml::from_str(text).map_err(|e| RigError(locate(source, text, &e)))?;
        if file.format != FORMAT {
            return Err(RigError(format!(
                "{source}: unknown format `{}`: this wirecal reads `{FORMAT}`",
                file.format
            )));
        }
        if file.drives.is_empty() {
            return Err(RigError(format!(
                "{source}: drives: the rig has no drives; list one per wire"
            )));
        }
        let lines = entry_lines(text, "drives", file.drives.len());
        let mut drives = Vec::with_capacity(file.drives.len());
        for (i, d) in file.drives.into_iter().enumerate() {
            let line = lines.get(i).copied();
            let at =
                |what: String| RigError(format!("{}: drives[{i}]: {what}", here(source, line)));
            let wire = d.wire.0;
            if wire.trim().is_empty() {
                return Err(at("wire must not be empty".into()));
            }
            let (lo, hi, words) = d.kind.axis_range();
            if !(lo..=hi).contains(&d.axis) {
                return Err(at(format!(
                    "{wire}: axis {} is out of range for a {} drive: give {words}",
                    d.axis, d.kind
                )));
            }
            if d.port.trim().is_empty() {
                return Err(at(format!("{wire}: port must not be empty")));
            }
            let baud = d.baud.unwrap_or(DEFAULT_BAUD);
            if baud == 0 {
                return Err(at(format!("{wire}: baud must be positive")));
            }
            let mechanics = match (d.drum_radius, d.gear_ratio, d.direction, d.torque_constant) {
                (Some(r), Some(g), Some(s), Some(k)) => Some(WinchMechanics {
                    drum_radius: r.0,
                    gear_ratio: g.0,
                    direction: s.0,
                    torque_constant: k.0,
                    friction: d.friction.map_or(0.0, |f| f.0),
                }),
                (None, None, None, None) if d.kind == DriveKind::Wirecal => None,
                (r, g, s, k) => {
                    let missing: Vec<&str> = [
                        ("drum_radius", r.is_none()),
                        ("gear_ratio", g.is_none()),
                        ("direction", s.is_none()),
                        ("torque_constant", k.is_none()),
                    ]
                    .iter()
                    .filter(|(_, m)| *m)
                    .map(|(k, _)| *k)
                    .collect();
                    return Err(at(format!(
                        "{wire}: a {} drive needs its winch mechanics: missing {}",
                        d.kind,
                        missing.join(", ")
                    )));
                }
            };
            let tension_sensor = match d.tension_sensor {
                None => None,
                Some(t) => Some(tension_sensor(d.kind, &wire, t).map_err(at)?),
            };
            drives.push(Drive {
                wire,
                kind: d.kind,
                port: PathBuf::from(d.port),
                axis: d.axis,
                baud,
                mechanics,
                tension_sensor,
                line,
            });
        }
        check_between(&drives, source)?;
        let pose_sensor = match file.pose_sensor {
            None => None,
            Some(p) => {
                let address = p.address.unwrap_or(crate::sim::DEFAULT_SENSOR_ADDRESS);
                if !(1..=254).contains(&address) {
                    return Err(RigError(format!(
                        "{source}: pose_sensor.address {address}: give a node address 1–254"
                    )));
                }
                let port = PathBuf::from(p.port);
                if let Some(d) = drives
                    .iter()
                    .find(|d| d.port == port && d.kind != DriveKind::Wirecal)
                {
                    return Err(RigError(format!(
                        "{source}: pose_sensor.port {} is the {} port of wire {}: the pose sensor \
                         speaks wirecal-protocol(7) on a port of its own or on a wirecal bus",
                        port.display(),
                        d.kind,
                        d.wire
                    )));
                }
                Some(PoseSensorPort {
                    port,
                    address,
                    baud: p.baud.unwrap_or(DEFAULT_BAUD),
                })
            }
        };
        Ok(Rig {
            robot: file.robot.0,
            drives,
            pose_sensor,
            source: source.to_owned(),
        })
    }

    /// The drive of `wire`, if the rig has one.
    pub fn drive(&self, wire: &str) -> Option<&Drive> {
        self.drives.iter().find(|d| d.wire == wire)
    }

    /// Check that the rig drives exactly the profile's wires, of the same robot.
    pub fn check_profile(&self, profile: &Profile) -> Result<(), RigError> {
        if self.robot != profile.robot_name {
            return Err(RigError(format!(
                "{}: robot `{}` but the profile is of `{}`",
                self.source, self.robot, profile.robot_name
            )));
        }
        self.check_wires(&profile.robot.wire_names())
    }

    /// Check that the rig drives exactly `wires`, wire i of which the host addresses as
    /// node i + 1 (a wirecal drive must be at that address).
    pub fn check_wires(&self, names: &[&str]) -> Result<(), RigError> {
        let source = &self.source;
        if let Some(d) = self
            .drives
            .iter()
            .find(|d| !names.contains(&d.wire.as_str()))
        {
            return Err(RigError(format!(
                "{}: wire `{}` is not in the profile (its wires: {})",
                here(source, d.line),
                d.wire,
                names.join(", ")
            )));
        }
        let missing: Vec<&str> = names
            .iter()
            .filter(|n| self.drive(n).is_none())
            .copied()
            .collect();
        if !missing.is_empty() {
            return Err(RigError(format!(
                "{source}: no drive for wire{} {}",
                if missing.len() == 1 { "" } else { "s" },
                missing.join(", ")
            )));
        }
        for (i, name) in names.iter().enumerate() {
            if let Some(d) = self.drive(name)
                && d.kind == DriveKind::Wirecal
                && d.axis as usize != i + 1
            {
                return Err(RigError(format!(
                    "{}: wire {name} is wire {} of the profile, so its wirecal node must be at \
                     address {} (axis: {})",
                    here(source, d.line),
                    i + 1,
                    i + 1,
                    d.axis
                )));
            }
        }
        Ok(())
    }

    /// The link's ports for this rig driving `profile`'s wires (checked with
    /// [`Rig::check_profile`]); see [`Rig::link_ports`].
    pub fn link_ports_for(&self, profile: &Profile, wait: bool) -> Result<Vec<PortSpec>, RigError> {
        self.check_profile(profile)?;
        self.link_ports(&profile.robot.wire_names(), wait)
    }

    /// The link's ports for this rig, driving `wires` (wire i at node address i + 1, checked
    /// with [`Rig::check_wires`]): a wirecal port as a serial port, an ODrive port behind
    /// its adapter, each axis at the address of its wire; the pose sensor's port if it has
    /// one of its own. With `wait`, a port that is not there yet is waited for; otherwise it
    /// is an error.
    pub fn link_ports(&self, wires: &[&str], wait: bool) -> Result<Vec<PortSpec>, RigError> {
        self.check_wires(wires)?;
        let address = |wire: &str| {
            let i = wires.iter().position(|w| *w == wire).unwrap_or(0);
            Address(u8::try_from(i + 1).unwrap_or(u8::MAX))
        };
        let mut specs = Vec::new();
        for (port, kind, baud) in self.ports() {
            let config = SerialConfig::new(port.clone(), baud);
            let on_port = self.drives.iter().filter(|d| d.port == port);
            match kind {
                DriveKind::Wirecal => specs.push(PortSpec::Serial(config)),
                DriveKind::Odrive => {
                    let axes: Vec<OdriveAxis> = on_port
                        .filter_map(|d| {
                            Some(OdriveAxis {
                                address: address(&d.wire),
                                axis: d.axis,
                                mechanics: d.mechanics?,
                            })
                        })
                        .collect();
                    let adapter = if wait {
                        OdriveAdapter::waiting(&config, &axes)
                    } else {
                        OdriveAdapter::open(&config, &axes).map_err(|e| RigError(e.0))?
                    };
                    specs.push(PortSpec::Transport(Box::new(adapter)));
                }
                DriveKind::Moteus => {
                    let (wires_on_port, axes): (Vec<&str>, Vec<MoteusAxis>) = on_port
                        .filter_map(|d| {
                            Some((
                                d.wire.as_str(),
                                MoteusAxis {
                                    address: address(&d.wire),
                                    can_id: u8::try_from(d.axis).ok()?,
                                    mechanics: d.mechanics?,
                                    tension_sensor: d.tension_sensor,
                                },
                            ))
                        })
                        .unzip();
                    // An fdcanusb is not waited for: it is on the host, not at the winch.
                    let adapter = MoteusAdapter::open(&config, &axes).map_err(|e| {
                        RigError(format!(
                            "{}: {}{}",
                            self.source,
                            e.0,
                            if wait {
                                " (an fdcanusb is not waited for)"
                            } else {
                                ""
                            }
                        ))
                    })?;
                    let adapter = self.with_output_frames(adapter, &wires_on_port, &port)?;
                    specs.push(PortSpec::Transport(Box::new(adapter)));
                }
            }
        }
        if let Some(p) = &self.pose_sensor
            && !self.drives.iter().any(|d| d.port == p.port)
        {
            specs.push(PortSpec::Serial(SerialConfig::new(p.port.clone(), p.baud)));
        }
        Ok(specs)
    }

    /// Read every moteus controller's output sign and offset before the link starts, so that
    /// a controller configured in a way the adapter cannot map is named here, with its wire,
    /// controller and key. One that does not answer is left to the link (its `HELLO`).
    fn with_output_frames(
        &self,
        mut adapter: MoteusAdapter,
        wires: &[&str],
        port: &Path,
    ) -> Result<MoteusAdapter, RigError> {
        use crate::link::adapter::moteus::OutputFrameError;
        for (i, wire) in wires.iter().enumerate() {
            match adapter.read_output_frame(i) {
                Ok(_) | Err(OutputFrameError::NoAnswer { .. }) => {}
                Err(e) => {
                    let id = self.drive(wire).map_or(0, |d| d.axis);
                    return Err(RigError(format!(
                        "{}: wire {wire}: moteus CAN id {id} on {}: {e}",
                        self.source,
                        port.display()
                    )));
                }
            }
        }
        Ok(adapter)
    }

    /// The rig file's text (`format: wirecal-rig/1`); reads back as this rig.
    pub fn to_yaml(&self) -> String {
        use crate::profile::emit::{number, string};
        use std::fmt::Write as _;
        let mut out = String::new();
        let _ = writeln!(out, "format: {FORMAT}");
        let _ = writeln!(out, "robot: {}", string(&self.robot));
        let _ = writeln!(out, "drives:");
        for d in &self.drives {
            let _ = writeln!(out, "  - wire: {}", string(&d.wire));
            let _ = writeln!(out, "    kind: {}", d.kind);
            let _ = writeln!(out, "    port: {}", string(&d.port.display().to_string()));
            let _ = writeln!(out, "    axis: {}", d.axis);
            if d.baud != DEFAULT_BAUD {
                let _ = writeln!(out, "    baud: {}", d.baud);
            }
            if let Some(m) = d.mechanics {
                let _ = writeln!(out, "    drum_radius: {}", number(m.drum_radius));
                let _ = writeln!(out, "    gear_ratio: {}", number(m.gear_ratio));
                let _ = writeln!(out, "    direction: {}", m.direction as i32);
                let _ = writeln!(out, "    torque_constant: {}", number(m.torque_constant));
                if m.friction != 0.0 {
                    let _ = writeln!(out, "    friction: {}", number(m.friction));
                }
            }
            if let Some(t) = d.tension_sensor {
                let _ = writeln!(out, "    tension_sensor:");
                let _ = writeln!(out, "      input: {}", t.input);
                let _ = writeln!(out, "      scale: {}", number(t.scale));
                if t.offset != 0.0 {
                    let _ = writeln!(out, "      offset: {}", number(t.offset));
                }
            }
        }
        if let Some(p) = &self.pose_sensor {
            let _ = writeln!(out, "pose_sensor:");
            let _ = writeln!(out, "  port: {}", string(&p.port.display().to_string()));
            let _ = writeln!(out, "  address: {}", p.address);
            if p.baud != DEFAULT_BAUD {
                let _ = writeln!(out, "  baud: {}", p.baud);
            }
        }
        out
    }

    /// The ports in the order of their first drive, each with its kind and baud.
    /// The link's timing for this rig: a drive behind an adapter (ODrive, moteus) answers a
    /// request only after the adapter's own exchanges with it (an ODrive property read per
    /// value, the moteus diagnostic stream's round trips at `HELLO`), which on a busy USB
    /// bus or host take longer than the 50 ms a wirecal node is given. Resending such a
    /// request early only makes the adapter do the whole exchange again.
    pub fn link_config(&self, base: LinkConfig) -> LinkConfig {
        if self.drives.iter().all(|d| d.kind == DriveKind::Wirecal) {
            return base;
        }
        LinkConfig {
            request_timeout: base.request_timeout.max(ADAPTER_REQUEST_TIMEOUT),
            ..base
        }
    }

    pub fn ports(&self) -> Vec<(PathBuf, DriveKind, u32)> {
        let mut out: Vec<(PathBuf, DriveKind, u32)> = Vec::new();
        for d in &self.drives {
            if !out.iter().any(|(p, _, _)| *p == d.port) {
                out.push((d.port.clone(), d.kind, d.baud));
            }
        }
        out
    }
}

/// A drive's `tension_sensor:` checked against its kind; `Err`: what is wrong, for the
/// entry's `file:line`.
fn tension_sensor(
    kind: DriveKind,
    wire: &str,
    t: TensionSensorFile,
) -> Result<TensionSensor, String> {
    match kind {
        DriveKind::Moteus => {}
        // ODrive 0.5 reads an analog input only through the function `get_adc_voltage(pin)`,
        // which the ASCII protocol cannot call; its analog mapping writes the voltage into
        // another property (a command input), not a place to read it back from.
        DriveKind::Odrive => {
            return Err(format!(
                "{wire}: tension_sensor: an ODrive 0.5 cannot report a load cell over its ASCII \
                 protocol (its analog inputs are read only by the function get_adc_voltage); \
                 read the load cell with a wirecal node, or drop the key to measure tension \
                 from the motor current"
            ));
        }
        DriveKind::Wirecal => {
            return Err(format!(
                "{wire}: tension_sensor: a wirecal drive reports its own tension sensor; the \
                 key is for moteus drives"
            ));
        }
    }
    let input = AuxAnalogInput::parse(&t.input).ok_or_else(|| {
        format!(
            "{wire}: tension_sensor.input `{}`: give a moteus aux analog pin as auxP.N, P 1 or \
             2 and N 0–4 as in aux[12].pins.N.mode (e.g. aux2.0)",
            t.input
        )
    })?;
    if !(t.scale.is_finite() && t.scale != 0.0) {
        return Err(format!(
            "{wire}: tension_sensor.scale {}: give the load cell's newtons per unit of reading \
             (the whole ADC range), finite and not zero",
            t.scale
        ));
    }
    let offset = t.offset.unwrap_or(0.0);
    if !offset.is_finite() {
        return Err(format!(
            "{wire}: tension_sensor.offset must be a finite number of newtons"
        ));
    }
    Ok(TensionSensor {
        input,
        scale: t.scale,
        offset,
    })
}

/// `file:line` when the line is known.
fn here(source: &str, line: Option<usize>) -> String {
    match line {
        Some(l) => format!("{source}:{l}"),
        None => source.to_owned(),
    }
}

/// The checks between drives: one wire per drive, one drive per axis, one protocol (and
/// one speed) per port.
fn check_between(drives: &[Drive], source: &str) -> Result<(), RigError> {
    let mut wires: HashMap<&str, usize> = HashMap::new();
    let mut axes: HashMap<(&Path, u32), usize> = HashMap::new();
    let mut ports: HashMap<&Path, usize> = HashMap::new();
    for (i, d) in drives.iter().enumerate() {
        let at = |what: String| RigError(format!("{}: drives[{i}]: {what}", here(source, d.line)));
        if let Some(&j) = wires.get(d.wire.as_str()) {
            return Err(at(format!(
                "wire `{}` is driven twice (drives[{j}] and drives[{i}])",
                d.wire
            )));
        }
        wires.insert(&d.wire, i);
        if let Some(&j) = axes.get(&(d.port.as_path(), d.axis)) {
            return Err(at(format!(
                "wires {} and {} are both on {} axis {}",
                drives[j].wire,
                d.wire,
                d.port.display(),
                d.axis
            )));
        }
        axes.insert((&d.port, d.axis), i);
        if let Some(&j) = ports.get(d.port.as_path()) {
            let first = &drives[j];
            if first.kind != d.kind {
                return Err(at(format!(
                    "{} is a {} port (wire {}) but wire {} puts a {} drive on it: one port \
                     speaks one protocol",
                    d.port.display(),
                    first.kind,
                    first.wire,
                    d.wire,
                    d.kind
                )));
            }
            if first.baud != d.baud {
                return Err(at(format!(
                    "{} is opened at {} baud for wire {} but at {} for wire {}",
                    d.port.display(),
                    first.baud,
                    first.wire,
                    d.baud,
                    d.wire
                )));
            }
        } else {
            ports.insert(&d.port, i);
        }
    }
    Ok(())
}

/// The 1-based lines of the first `count` block-sequence entries (`- `) under the top-level
/// key `key`; empty when the list is not written as a block sequence (then messages name the
/// file only).
fn entry_lines(text: &str, key: &str, count: usize) -> Vec<usize> {
    let mut lines = text.lines().enumerate();
    let header = format!("{key}:");
    if !lines.any(|(_, l)| l.trim_end().starts_with(&header) && !l.starts_with(' ')) {
        return Vec::new();
    }
    let mut out = Vec::new();
    let mut indent = None;
    for (n, line) in lines {
        let body = line.trim_start();
        if body.is_empty() || body.starts_with('#') {
            continue;
        }
        let depth = line.len() - body.len();
        if depth == 0 && !body.starts_with('-') {
            break;
        }
        if body.starts_with("- ") || body == "-" {
            let first = *indent.get_or_insert(depth);
            if depth == first {
                out.push(n + 1);
            }
        }
        if out.len() == count {
            break;
        }
    }
    if out.len() == count { out } else { Vec::new() }
}

#[cfg(test)]
mod tests;
