//! Export a profile to the winch controllers: each controller keeps its wire's encoder
//! offset, pulley geometry, attachment and tension limits. Read what every controller holds,
//! write what differs, `SAVE`, read back and verify. Running it again after a failure only
//! writes what still differs, so it finishes the job (idempotent).
//!
//! Wire `i` (profile order, from 0) is the controller at address `i + 1`.
//!
//! Before anything is written: [`read_rig`] reads who the controllers are (serial number,
//! the robot and wire names they keep), [`rig_mismatches`] says where they do not belong to
//! the profile's robot, and [`write_backup`] keeps what they hold in the profile store
//! (`<store>/<robot>/controllers/<UTC time>.yaml`, fsync'd) so that [`restore_plan`] can
//! write it back.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::SystemTime;

use serde::{Deserialize, Serialize};

use crate::link::protocol::{Address, NakCode, Token, keys};
use crate::link::{LinkError, LinkHandle, NodeInfo};
use crate::profile::Profile;
use crate::profile::store::{robot_dir, utc_stamp, yaml_files};

/// The parameters a controller keeps for its wire, with the profile's values.
pub fn controller_values(profile: &Profile, wire: usize) -> Vec<(&'static str, f64)> {
    let w = &profile.robot.wires[wire];
    vec![
        (keys::ENCODER_OFFSET, w.offset),
        (keys::ANCHOR_X, w.anchor.x),
        (keys::ANCHOR_Y, w.anchor.y),
        (keys::ANCHOR_Z, w.anchor.z),
        (keys::AXIS_X, w.axis.x),
        (keys::AXIS_Y, w.axis.y),
        (keys::AXIS_Z, w.axis.z),
        (keys::PULLEY_RADIUS, w.radius),
        (keys::ATTACHMENT_X, w.attachment.x),
        (keys::ATTACHMENT_Y, w.attachment.y),
        (keys::ATTACHMENT_Z, w.attachment.z),
        (keys::TENSION_MIN, w.tension.min),
        (keys::TENSION_MAX, w.tension.max),
        // A drive that keeps its direction (a moteus) is to report its position growing as
        // cable pays out, so that with `encoder.offset` it reports the calibrated length.
        (keys::DRIVE_DIRECTION, 1.0),
    ]
}

/// The controller address of wire `i`.
pub fn node_of(wire: usize) -> Address {
    Address((wire + 1).min(254) as u8)
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ParameterChange {
    pub key: String,
    pub current: f64,
    pub target: f64,
}

/// A word-valued parameter to write (`robot.name`, `wire.name`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct NameChange {
    pub key: &'static str,
    pub current: Option<String>,
    pub target: Option<String>,
}

/// What one controller holds against what the profile says.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct WinchPlan {
    pub wire: String,
    pub node: u8,
    pub changes: Vec<ParameterChange>,
    /// The robot and wire names the controller is to keep.
    pub names: Vec<NameChange>,
}

impl WinchPlan {
    /// Nothing to write on this controller.
    pub fn is_empty(&self) -> bool {
        self.changes.is_empty() && self.names.is_empty()
    }
}

/// Who one controller is and what it holds: its `HELLO`, its names and its parameters. A
/// backup file is a list of these.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ControllerState {
    pub node: u8,
    pub serial: String,
    pub firmware: String,
    /// The robot and wire names it keeps (`robot.name`, `wire.name`); `None`: not set.
    pub robot: Option<String>,
    pub wire: Option<String>,
    /// Every parameter of [`BACKUP_KEYS`] the controller has, as read.
    pub parameters: BTreeMap<String, f64>,
    /// The controller keeps no names (a drive behind an adapter, such as an ODrive, which
    /// has nowhere to keep them): they are neither compared nor written.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub keeps_no_names: bool,
}

/// The parameters a backup keeps: every standard key but the node's address, and the
/// optional ones.
pub const BACKUP_KEYS: [&str; 17] = {
    let mut out = [""; 17];
    let mut i = 0;
    while i < 16 {
        out[i] = keys::ALL[i];
        i += 1;
    }
    out[16] = keys::OPTIONAL[0];
    out
};

/// The format word of a controller backup file.
pub const BACKUP_FORMAT: &str = "wirecal-controllers/1";

/// What the controllers held before an export, as kept in the profile store.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Backup {
    pub format: String,
    /// The robot whose profile was about to be written.
    pub robot: String,
    /// UTC, RFC 3339.
    pub created: String,
    pub controllers: Vec<ControllerState>,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ExportError {
    #[error("wire {wire} (controller {node}): {message}")]
    Controller {
        wire: String,
        node: u8,
        message: String,
    },
    /// The controllers do not belong to the profile's robot (or to the backup's rig).
    #[error("the controllers do not match: {}", .0.join("; "))]
    Mismatch(Vec<String>),
    #[error("{path}: {message}")]
    Backup { path: PathBuf, message: String },
}

/// Read who controller `node` is (`HELLO`), the names it keeps and every [`BACKUP_KEYS`]
/// parameter.
pub fn read_controller(
    link: &LinkHandle,
    node: Address,
    wire: &str,
) -> Result<ControllerState, ExportError> {
    let fail = |message: String| ExportError::Controller {
        wire: wire.to_owned(),
        node: node.0,
        message,
    };
    let info = match link
        .hello(node)
        .map_err(|e| fail(format!("no HELLO answer: {e}")))?
    {
        NodeInfo::Winch(info) => info,
        NodeInfo::Sensor(_) => return Err(fail("a pose sensor answers, not a winch".into())),
    };
    // A key the controller does not have (NAK 6) is not one it keeps: a drive behind an
    // adapter holds only some (an ODrive: the tension limit as its current limit).
    let lacks = |e: &LinkError| {
        matches!(
            e,
            LinkError::Nak {
                code: NakCode::UnknownKey,
                ..
            }
        )
    };
    let word = |key: &str| match link.get_word(node, key) {
        Ok(w) => Ok(Some(w.map(|t| t.as_str().to_owned()))),
        Err(e) if lacks(&e) => Ok(None),
        Err(e) => Err(fail(format!("cannot read {key}: {e}"))),
    };
    let (robot, wire_name) = (word(keys::ROBOT_NAME)?, word(keys::WIRE_NAME)?);
    let keeps_no_names = robot.is_none() || wire_name.is_none();
    let (robot, wire_name) = (robot.flatten(), wire_name.flatten());
    let mut parameters = BTreeMap::new();
    for key in BACKUP_KEYS {
        match link.get(node, key) {
            Ok(v) => {
                parameters.insert(key.to_owned(), v);
            }
            Err(e) if lacks(&e) => {}
            Err(e) => return Err(fail(format!("cannot read {key}: {e}"))),
        }
    }
    Ok(ControllerState {
        node: node.0,
        serial: info.serial.as_str().to_owned(),
        firmware: info.firmware.as_str().to_owned(),
        robot,
        wire: wire_name,
        parameters,
        keeps_no_names,
    })
}

/// Read the controllers of a profile's wires, and whether one more winch answers after the
/// last (`Some(address)`): a rig with more wires than the profile.
pub fn read_rig(
    link: &LinkHandle,
    profile: &Profile,
) -> Result<(Vec<ControllerState>, Option<u8>), ExportError> {
    let states = profile
        .robot
        .wires
        .iter()
        .enumerate()
        .map(|(i, w)| {
            let mut s = read_controller(link, node_of(i), &w.name)?;
            // A controller that keeps no names is known by its place: the backup names its
            // wire, so that `--restore` can find it through a rig file.
            if s.keeps_no_names {
                s.wire = Some(w.name.clone());
            }
            Ok(s)
        })
        .collect::<Result<Vec<_>, _>>()?;
    let next = node_of(profile.robot.wire_count());
    let extra = (profile.robot.wire_count() < 254
        && matches!(link.hello(next), Ok(NodeInfo::Winch(_))))
    .then_some(next.0);
    Ok((states, extra))
}

/// Where the controllers do not belong to `profile`'s robot: a robot or wire name other than
/// the profile's, a winch beyond the profile's last wire, a serial number other than at the
/// last export (`last`, the newest backup). A controller that keeps no name (never exported)
/// is not a mismatch: the export names it.
pub fn rig_mismatches(
    profile: &Profile,
    states: &[ControllerState],
    extra: Option<u8>,
    last: Option<&Backup>,
) -> Vec<String> {
    let mut out = Vec::new();
    let robot = &profile.robot_name;
    for (w, s) in profile.robot.wires.iter().zip(states) {
        let who = format!("controller {} ({})", s.node, w.name);
        if let Some(r) = s.robot.as_ref().filter(|r| *r != robot) {
            out.push(format!(
                "{who} belongs to robot `{r}`, the profile is for `{robot}`"
            ));
        }
        if let Some(name) = s.wire.as_ref().filter(|n| **n != w.name) {
            out.push(format!(
                "{who} keeps wire `{name}`, the profile puts `{}` there",
                w.name
            ));
        }
        let before = last.and_then(|b| b.controllers.iter().find(|c| c.node == s.node));
        if let Some(b) = before.filter(|b| b.serial != s.serial) {
            out.push(format!(
                "{who} has serial {} but had {} at the last export (a replaced controller?)",
                s.serial, b.serial
            ));
        }
    }
    if let Some(node) = extra {
        out.push(format!(
            "the rig has a winch controller at address {node}; the profile has {} wires",
            profile.robot.wire_count()
        ));
    }
    out
}

/// What a push will write, read from the controllers before the operator is asked: who
/// they are and what they hold now ([`ControllerState`], kept for the backup) and, per
/// controller, what differs from the profile. Carried out by [`apply`] after
/// [`write_backup`], with no second read: the values the operator saw are the ones written.
#[derive(Debug, Clone, PartialEq)]
pub struct PushPlan {
    pub robot: String,
    pub states: Vec<ControllerState>,
    pub plans: Vec<WinchPlan>,
}

impl PushPlan {
    /// How many values change, over every controller.
    pub fn changed_values(&self) -> usize {
        self.plans
            .iter()
            .map(|p| p.changes.len() + p.names.len())
            .sum()
    }

    /// One line per controller: `w1 (1): anchor.x 2.0000 -> 2.1321, …` or
    /// `w2 (2): already current`.
    pub fn describe(&self) -> Vec<String> {
        self.plans
            .iter()
            .map(|p| {
                if p.is_empty() {
                    return format!("{} ({}): already current", p.wire, p.node);
                }
                let mut parts: Vec<String> = p
                    .changes
                    .iter()
                    .map(|c| format!("{} {:.4} -> {:.4}", c.key, c.current, c.target))
                    .collect();
                parts.extend(p.names.iter().map(|n| {
                    format!(
                        "{} {} -> {}",
                        n.key,
                        n.current.as_deref().unwrap_or("(none)"),
                        n.target.as_deref().unwrap_or("(none)")
                    )
                }));
                format!("{} ({}): {}", p.wire, p.node, parts.join(", "))
            })
            .collect()
    }
}

/// The directory of a robot's controller backups in the profile store.
pub fn backup_dir(store: &Path, robot: &str) -> PathBuf {
    robot_dir(store, robot).join("controllers")
}

/// The newest controller backup of a robot, if any (names start with the UTC stamp).
pub fn latest_backup(store: &Path, robot: &str) -> Result<Option<Backup>, ExportError> {
    let dir = backup_dir(store, robot);
    let files = yaml_files(&dir, |_| true).map_err(|e| ExportError::Backup {
        path: dir.clone(),
        message: e.to_string(),
    })?;
    files.last().map(|p| load_backup(p)).transpose()
}

/// Load a controller backup file.
pub fn load_backup(path: &Path) -> Result<Backup, ExportError> {
    let fail = |message: String| ExportError::Backup {
        path: path.to_owned(),
        message,
    };
    let text = std::fs::read_to_string(path).map_err(|e| fail(e.to_string()))?;
    let backup: Backup = serde_yaml::from_str(&text).map_err(|e| fail(e.to_string()))?;
    if backup.format != BACKUP_FORMAT {
        return Err(fail(format!(
            "format `{}`, expected `{BACKUP_FORMAT}`",
            backup.format
        )));
    }
    if let Some(bad) = backup
        .controllers
        .iter()
        .find(|c| c.node == 0 || c.node > 254)
    {
        return Err(fail(format!(
            "controller address {} is not 1-254",
            bad.node
        )));
    }
    if let Some((c, key, v)) = backup.controllers.iter().find_map(|c| {
        c.parameters
            .iter()
            .find(|(_, v)| !v.is_finite())
            .map(|(k, v)| (c.node, k, *v))
    }) {
        return Err(fail(format!(
            "controller {c}: {key} is {v}, not a finite number"
        )));
    }
    Ok(backup)
}

/// Keep what the controllers hold as `<store>/<robot>/controllers/<UTC time>.yaml`, written
/// and fsync'd (never over an earlier file) before anything is written to them. Returns the
/// path.
pub fn write_backup(
    store: &Path,
    robot: &str,
    states: &[ControllerState],
    now: SystemTime,
) -> Result<PathBuf, ExportError> {
    let dir = backup_dir(store, robot);
    let fail = |path: &Path, message: String| ExportError::Backup {
        path: path.to_owned(),
        message,
    };
    std::fs::create_dir_all(&dir).map_err(|e| fail(&dir, e.to_string()))?;
    let (stamp, created) = utc_stamp(now);
    let backup = Backup {
        format: BACKUP_FORMAT.into(),
        robot: robot.to_owned(),
        created,
        controllers: states.to_vec(),
    };
    let text = serde_yaml::to_string(&backup).map_err(|e| fail(&dir, e.to_string()))?;
    for n in 0..100 {
        let path = if n == 0 {
            dir.join(format!("{stamp}.yaml"))
        } else {
            dir.join(format!("{stamp}-{n}.yaml"))
        };
        match crate::fsutil::write_new(&path, text.as_bytes()) {
            Ok(()) => return Ok(path),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(fail(&path, e.to_string())),
        }
    }
    Err(fail(&dir, "100 backups in one second".into()))
}

/// The robot name as a controller keeps it: a protocol word.
pub fn robot_word(name: &str) -> Result<Token, String> {
    Token::new(name).map_err(|e| {
        format!("robot name `{name}` cannot be kept on a controller ({e}); a word of at most 32 characters without spaces is needed")
    })
}

fn name_changes(
    state: &ControllerState,
    robot: Option<&str>,
    wire: Option<&str>,
) -> Vec<NameChange> {
    if state.keeps_no_names {
        return Vec::new();
    }
    [
        (keys::ROBOT_NAME, &state.robot, robot),
        (keys::WIRE_NAME, &state.wire, wire),
    ]
    .into_iter()
    .filter(|(_, current, target)| current.as_deref() != *target)
    .map(|(key, current, target)| NameChange {
        key,
        current: current.clone(),
        target: target.map(str::to_owned),
    })
    .collect()
}

fn changes_to(state: &ControllerState, targets: &[(&str, f64)]) -> Vec<ParameterChange> {
    targets
        .iter()
        .filter_map(|&(key, target)| {
            // Only what the controller keeps (every key, on a wirecal controller).
            let current = state.parameters.get(key).copied()?;
            (!same(current, target)).then(|| ParameterChange {
                key: key.to_owned(),
                current,
                target,
            })
        })
        .collect()
}

/// What to write to give the controllers read in `states` the profile's values and names.
pub fn plan_from(profile: &Profile, states: &[ControllerState]) -> Vec<WinchPlan> {
    profile
        .robot
        .wires
        .iter()
        .zip(states)
        .enumerate()
        .map(|(i, (w, s))| WinchPlan {
            wire: w.name.clone(),
            node: s.node,
            changes: changes_to(s, &controller_values(profile, i)),
            names: name_changes(s, Some(&profile.robot_name), Some(&w.name)),
        })
        .collect()
}

/// What to write to bring the controllers read in `states` back to `backup`.
pub fn restore_plan(backup: &Backup, states: &[ControllerState]) -> Vec<WinchPlan> {
    backup
        .controllers
        .iter()
        .zip(states)
        .map(|(b, s)| {
            let targets: Vec<(&str, f64)> =
                b.parameters.iter().map(|(k, v)| (k.as_str(), *v)).collect();
            WinchPlan {
                wire: b
                    .wire
                    .clone()
                    .unwrap_or_else(|| format!("controller {}", b.node)),
                node: s.node,
                changes: changes_to(s, &targets),
                names: name_changes(s, b.robot.as_deref(), b.wire.as_deref()),
            }
        })
        .collect()
}

/// Where a backup's controllers are not the ones it was taken from (another serial number).
pub fn backup_mismatches(backup: &Backup, states: &[ControllerState]) -> Vec<String> {
    backup
        .controllers
        .iter()
        .zip(states)
        .filter(|(b, s)| b.serial != s.serial)
        .map(|(b, s)| {
            format!(
                "controller {} has serial {}, the backup was taken from {}",
                b.node, s.serial, b.serial
            )
        })
        .collect()
}

/// The protocol carries numbers exactly (shortest round-trip text), so values are equal or
/// they differ; this only forgives a controller that stores single precision.
fn same(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-6 * a.abs().max(b.abs()).max(1e-3)
}

/// Read every controller and list what differs from the profile (no rig check: see
/// [`read_rig`] and [`rig_mismatches`]).
pub fn plan(link: &LinkHandle, profile: &Profile) -> Result<Vec<WinchPlan>, ExportError> {
    let (states, _) = read_rig(link, profile)?;
    Ok(plan_from(profile, &states))
}

/// How an export ended: which controllers hold the new values, which failed, which were not
/// reached and so still hold their old values.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Outcome {
    /// Written, saved and read back equal (or already equal).
    pub updated: Vec<String>,
    pub unchanged: Vec<String>,
    /// The controller where it stopped, and why. It may hold some new values in RAM, not
    /// saved: a restart brings back its old ones.
    pub failed: Option<(String, String)>,
    /// Controllers after the failure: untouched, old values.
    pub not_reached: Vec<String>,
}

impl Outcome {
    pub fn complete(&self) -> bool {
        self.failed.is_none()
    }
}

/// Write the planned changes controller by controller: SET each, SAVE, GET back and verify.
pub fn apply(link: &LinkHandle, plans: &[WinchPlan]) -> Outcome {
    let mut outcome = Outcome {
        updated: Vec::new(),
        unchanged: Vec::new(),
        failed: None,
        not_reached: Vec::new(),
    };
    for (k, p) in plans.iter().enumerate() {
        if p.is_empty() {
            outcome.unchanged.push(p.wire.clone());
            continue;
        }
        match write_one(link, p) {
            Ok(()) => outcome.updated.push(p.wire.clone()),
            Err(message) => {
                outcome.failed = Some((p.wire.clone(), message));
                outcome.not_reached = plans[k + 1..]
                    .iter()
                    .filter(|p| !p.is_empty())
                    .map(|p| p.wire.clone())
                    .collect();
                break;
            }
        }
    }
    outcome
}

/// The order to write changes in so that the controller accepts each one as it comes: the
/// pulley axis stays a usable vector (largest new component first) and `tension.min` stays
/// at most `tension.max` (`tension.max` first when it rises).
fn write_order(changes: &[ParameterChange]) -> Vec<&ParameterChange> {
    let rank = |c: &ParameterChange| match c.key.as_str() {
        keys::AXIS_X | keys::AXIS_Y | keys::AXIS_Z => (1, -c.target.abs()),
        keys::TENSION_MAX if c.target > c.current => (2, 0.0),
        keys::TENSION_MIN => (3, 0.0),
        keys::TENSION_MAX => (4, 0.0),
        _ => (0, 0.0),
    };
    let mut ordered: Vec<&ParameterChange> = changes.iter().collect();
    ordered.sort_by(|a, b| {
        rank(a)
            .partial_cmp(&rank(b))
            .unwrap_or(std::cmp::Ordering::Equal)
    });
    ordered
}

/// What a failed write says. A controller that takes its configuration only while its
/// winch is stopped (moteus: any frame change restarts its position tracking; ODrive: `ss`
/// does nothing while armed) refuses with NAK 10: say what to do about it.
fn write_failed(what: &str, e: &LinkError) -> String {
    match e {
        LinkError::Nak {
            code: NakCode::Busy,
            ..
        } => format!(
            "{what} refused: this controller takes its configuration only while its winch is \
             stopped; rest the platform on its support, stop the winches, then write again"
        ),
        _ => format!("{what} failed: {e}"),
    }
}

fn write_one(link: &LinkHandle, p: &WinchPlan) -> Result<(), String> {
    let node = Address(p.node);
    for c in write_order(&p.changes) {
        link.set(node, &c.key, c.target)
            .map_err(|e| write_failed(&format!("SET {}", c.key), &e))?;
    }
    for n in &p.names {
        let word = n.target.as_deref().map(robot_word).transpose()?;
        link.set_word(node, n.key, word)
            .map_err(|e| write_failed(&format!("SET {}", n.key), &e))?;
    }
    link.save(node).map_err(|e| write_failed("SAVE", &e))?;
    for n in &p.names {
        let back = link
            .get_word(node, n.key)
            .map_err(|e| format!("reading back {} failed: {e}", n.key))?;
        if back.as_ref().map(Token::as_str) != n.target.as_deref() {
            return Err(format!(
                "{} reads back {back:?} after writing {:?}",
                n.key, n.target
            ));
        }
    }
    for c in &p.changes {
        let back = link
            .get(node, &c.key)
            .map_err(|e| format!("reading back {} failed: {e}", c.key))?;
        if !same(back, c.target) {
            return Err(format!(
                "{} reads back {back} after writing {}",
                c.key, c.target
            ));
        }
    }
    Ok(())
}
