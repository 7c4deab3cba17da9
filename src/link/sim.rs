//! A simulated rig: one winch controller per wire (addresses 1..=n) and an optional pose
//! sensor, speaking the protocol over any [`Transport`], with a robot whose true geometry
//! differs from the nominal profile.
//!
//! [`SimRig`] is a pure state machine: feed it the host's bytes ([`SimRig::receive`]),
//! advance it by an explicit time step ([`SimRig::step`]) and collect what it sends
//! ([`SimRig::take_output`]). Given the seed, the sequence of host bytes and the sequence of
//! steps, its output is the same bit for bit. [`SimServer`] runs it in real time on a
//! transport (an in-memory pipe or a pty master) in a thread of its own.
//!
//! # Scenario files
//!
//! ```yaml
//! format: wirecal-sim/1
//! profile: ../../profiles/lab-8x4m.yaml   # nominal profile, relative to this file
//! seed: 7                                  # optional, default 1
//! start_pose: [0, 0, 1.2, 0, 0, 0]         # optional, default the workspace centre
//! noise:                                   # optional, 1σ
//!   length: 0.0002                         # m, on every reading
//!   tension: 2.0                           # N
//! truth:                                   # how the real rig differs from the profile
//!   anchors: { w1: [0.12, -0.05, 0.0] }    # m, world, added to the nominal anchor
//!   attachments: { w2: [0.0, 0.1, 0.0] }   # m, platform frame, added
//!   encoder_offsets: { w3: 0.35 }          # m, the encoder was re-homed by this much
//! pose_sensor:                             # optional
//!   address: 100
//!   sigma: [0.0005, 0.001]                 # m and rad, 1σ of the reported pose
//! winches:                                 # optional
//!   speed_max: 0.5                         # m/s, every winch's speed.max (default 0.5)
//! ```
//!
//! # Physics (quasi-static, deliberately simple)
//!
//! Each winch has a paid-out cable length `l` with first-order dynamics (time constant
//! [`LENGTH_TIME_CONSTANT`]) towards what its mode asks, limited by `speed.max`. A wire is
//! either *attached* to the platform (taut) or hanging free. While every wire is attached
//! the platform pose is the forward kinematics of the *true* robot at the paid-out lengths,
//! warm-started from the last pose; otherwise the platform rests where it is. A reading is
//! `l + encoder re-homing + encoder.offset` plus noise.
//!
//! The repository has no statics yet, so tensions are approximated: an attached wire under
//! length control reads a fixed pretension ([`PRETENSION`], within the wire's range) plus
//! noise; a free wire reads ≈ 0, except in impedance mode, where it reads the spring force
//! `pretension + stiffness·(l − l₀)` as the operator pulls it out ([`SimRig::pull`]); in
//! tension mode it reads the setpoint. Tension control keeps a cable taut: while every wire
//! is attached, a winch in tension mode pays out exactly the true geometric length to the
//! platform, so readings held under tension control are consistent with the true robot
//! (lengths commanded from a wrong model are not).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use nalgebra::Vector3;
use serde::Deserialize;

use super::protocol::{
    Address, Decoder, Faults, Frame, Message, Mode, NakCode, PROTOCOL_VERSION, PoseReading,
    SensorInfo, Telemetry, Token, WinchInfo, keys,
};
use super::transport::Transport;
use crate::model::{ForwardOptions, Pose, Robot, cable_lengths, forward_kinematics};
use crate::profile::Profile;
use crate::rng::Rng;

/// Time constant of the winches' length and speed loops, s.
pub const LENGTH_TIME_CONSTANT: f64 = 0.05;
/// The tension an attached wire reads under length control, N (no statics yet).
pub const PRETENSION: f64 = 50.0;
/// Default pose-sensor address.
pub const DEFAULT_SENSOR_ADDRESS: u8 = 100;
const SPEED_MAX: f64 = 0.5;
const DRUM_RADIUS: f64 = 0.0625;

// ---------------------------------------------------------------------------------------------
// Scenario
// ---------------------------------------------------------------------------------------------

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct ScenarioFile {
    format: String,
    profile: PathBuf,
    #[serde(default)]
    seed: Option<u64>,
    #[serde(default)]
    start_pose: Option<[f64; 6]>,
    #[serde(default)]
    noise: NoiseFile,
    #[serde(default)]
    truth: TruthFile,
    #[serde(default)]
    pose_sensor: Option<SensorFile>,
    #[serde(default)]
    winches: WinchesFile,
}

#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct WinchesFile {
    #[serde(default)]
    speed_max: Option<f64>,
}

#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct NoiseFile {
    #[serde(default)]
    length: f64,
    #[serde(default)]
    tension: f64,
}

#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct TruthFile {
    #[serde(default)]
    anchors: BTreeMap<String, [f64; 3]>,
    #[serde(default)]
    attachments: BTreeMap<String, [f64; 3]>,
    #[serde(default)]
    encoder_offsets: BTreeMap<String, f64>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct SensorFile {
    #[serde(default = "default_sensor_address")]
    address: u8,
    sigma: [f64; 2],
}

fn default_sensor_address() -> u8 {
    DEFAULT_SENSOR_ADDRESS
}

/// The optional pose sensor of a scenario.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseSensorSpec {
    pub address: Address,
    /// 1σ of position, m, and orientation, rad.
    pub sigma_position: f64,
    pub sigma_orientation: f64,
}

/// A simulated rig's description: nominal profile, true robot, noise, seed.
#[derive(Debug, Clone, PartialEq)]
pub struct Scenario {
    pub nominal: Profile,
    /// The real rig's geometry (nominal plus the deltas).
    pub truth: Robot,
    /// Per wire, how far each encoder was re-homed, m (reading grows by this).
    pub rehoming: Vec<f64>,
    pub seed: u64,
    pub start_pose: Pose,
    /// 1σ of readings, m, and tensions, N.
    pub length_noise: f64,
    pub tension_noise: f64,
    pub pose_sensor: Option<PoseSensorSpec>,
    /// Every winch's `speed.max` at power-on, m/s.
    pub winch_speed_max: f64,
}

#[derive(Debug, thiserror::Error)]
#[error("{source_name}: {message}")]
pub struct ScenarioError {
    pub source_name: String,
    pub message: String,
}

impl Scenario {
    /// Read a scenario file; its `profile` is resolved against the file's directory.
    pub fn load(path: &Path) -> Result<Scenario, ScenarioError> {
        let err = |message: String| ScenarioError {
            source_name: path.display().to_string(),
            message,
        };
        let text = std::fs::read_to_string(path).map_err(|e| err(e.to_string()))?;
        let file: ScenarioFile = serde_yaml::from_str(&text).map_err(|e| err(e.to_string()))?;
        let dir = path.parent().unwrap_or(Path::new("."));
        let profile_path = dir.join(&file.profile);
        let nominal = Profile::load(&profile_path).map_err(|e| err(e.to_string()))?;
        Scenario::from_file(file, nominal).map_err(err)
    }

    /// A scenario from its text, with its nominal profile already loaded (the `profile` key
    /// is then only checked to be present): for scenarios built into the binary.
    pub fn parse(
        text: &str,
        source_name: &str,
        nominal: Profile,
    ) -> Result<Scenario, ScenarioError> {
        let err = |message: String| ScenarioError {
            source_name: source_name.to_owned(),
            message,
        };
        let file: ScenarioFile = serde_yaml::from_str(text).map_err(|e| err(e.to_string()))?;
        Scenario::from_file(file, nominal).map_err(err)
    }

    /// A scenario whose rig is exactly the nominal robot, without noise (for tests).
    pub fn exact(nominal: Profile, seed: u64) -> Scenario {
        let n = nominal.robot.wire_count();
        Scenario {
            truth: nominal.robot.clone(),
            start_pose: nominal.robot.workspace_centre(),
            nominal,
            rehoming: vec![0.0; n],
            seed,
            length_noise: 0.0,
            tension_noise: 0.0,
            pose_sensor: None,
            winch_speed_max: SPEED_MAX,
        }
    }

    fn from_file(file: ScenarioFile, nominal: Profile) -> Result<Scenario, String> {
        if file.format != "wirecal-sim/1" {
            return Err(format!("format: `{}` is not `wirecal-sim/1`", file.format));
        }
        let names: Vec<&str> = nominal
            .robot
            .wires
            .iter()
            .map(|w| w.name.as_str())
            .collect();
        let index = |name: &str, what: &str| {
            names.iter().position(|n| *n == name).ok_or_else(|| {
                format!(
                    "truth.{what}: no wire `{name}` in profile {} (wires: {})",
                    nominal.robot_name,
                    names.join(", ")
                )
            })
        };
        let finite = |v: &[f64], what: &str| {
            if v.iter().all(|x| x.is_finite()) {
                Ok(())
            } else {
                Err(format!("{what}: not a finite number"))
            }
        };
        let mut truth = nominal.robot.clone();
        for (name, d) in &file.truth.anchors {
            finite(d, "truth.anchors")?;
            truth.wires[index(name, "anchors")?].anchor += Vector3::from(*d);
        }
        for (name, d) in &file.truth.attachments {
            finite(d, "truth.attachments")?;
            truth.wires[index(name, "attachments")?].attachment += Vector3::from(*d);
        }
        let mut rehoming = vec![0.0; names.len()];
        for (name, d) in &file.truth.encoder_offsets {
            finite(&[*d], "truth.encoder_offsets")?;
            let i = index(name, "encoder_offsets")?;
            rehoming[i] = *d;
            truth.wires[i].offset += d;
        }
        for (v, what) in [
            (file.noise.length, "noise.length"),
            (file.noise.tension, "noise.tension"),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(format!("{what}: must be a finite number ≥ 0"));
            }
        }
        let start_pose = match file.start_pose {
            Some(p) => {
                finite(&p, "start_pose")?;
                Pose::from_array(p)
            }
            None => truth.workspace_centre(),
        };
        cable_lengths(&truth, &start_pose).map_err(|e| format!("start_pose: {e}"))?;
        let pose_sensor = match file.pose_sensor {
            Some(s) => {
                if s.address == 0 || s.address == 255 || usize::from(s.address) <= names.len() {
                    return Err(format!(
                        "pose_sensor.address: {} is the host, broadcast or a winch (1–{})",
                        s.address,
                        names.len()
                    ));
                }
                if !s.sigma.iter().all(|v| v.is_finite() && *v >= 0.0) {
                    return Err("pose_sensor.sigma: must be finite numbers ≥ 0".into());
                }
                Some(PoseSensorSpec {
                    address: Address(s.address),
                    sigma_position: s.sigma[0],
                    sigma_orientation: s.sigma[1],
                })
            }
            None => None,
        };
        if names.len() > 250 {
            return Err("more than 250 wires do not fit the address space".into());
        }
        let winch_speed_max = file.winches.speed_max.unwrap_or(SPEED_MAX);
        if !(winch_speed_max.is_finite() && winch_speed_max > 0.0) {
            return Err("winches.speed_max: must be a positive number of m/s".into());
        }
        Ok(Scenario {
            nominal,
            truth,
            rehoming,
            seed: file.seed.unwrap_or(1),
            start_pose,
            length_noise: file.noise.length,
            tension_noise: file.noise.tension,
            pose_sensor,
            winch_speed_max,
        })
    }
}

// ---------------------------------------------------------------------------------------------
// The rig
// ---------------------------------------------------------------------------------------------

#[derive(Debug, Clone)]
struct Winch {
    address: Address,
    mode: Mode,
    /// Paid-out cable length, m (the true geometric length while attached).
    length: f64,
    speed: f64,
    /// The length HOLD keeps, POS goes to, or IMP springs about (l₀).
    target: f64,
    velocity: f64,
    tension_setpoint: f64,
    stiffness: f64,
    damping: f64,
    pretension: f64,
    faults: Faults,
    attached: bool,
    params: BTreeMap<String, f64>,
    saved: BTreeMap<String, f64>,
    rate_hz: u16,
    next_tlm: f64,
    tlm_seq: u16,
    last_host: f64,
    tension_range: (f64, f64),
}

impl Winch {
    fn param(&self, key: &str) -> f64 {
        self.params.get(key).copied().unwrap_or(0.0)
    }
}

#[derive(Debug, Clone)]
struct Sensor {
    spec: PoseSensorSpec,
    rate_hz: u16,
    next: f64,
    seq: u16,
}

/// Fault injection on the link side of the whole rig.
#[derive(Debug, Clone, Copy, Default)]
struct Injection {
    /// Probability that an outgoing frame gets one byte changed (its checksum fails).
    corrupt_rate: f64,
    /// Until this sim time the rig neither hears nor answers.
    silent_until: f64,
}

/// What [`SimRig::winch_state`] shows of a simulated winch (truth, for tests).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WinchState {
    pub mode: Mode,
    pub length: f64,
    pub speed: f64,
    pub faults: Faults,
    pub attached: bool,
}

/// The simulated rig. See the module documentation.
pub struct SimRig {
    truth: Robot,
    /// Reading minus true cable length, per wire: the nominal offset plus the re-homing.
    /// Fixed by the hardware: `encoder.offset` is what the controller *knows* of it (it
    /// converts with it), writing it does not move the readings.
    true_offset: Vec<f64>,
    winches: Vec<Winch>,
    sensor: Option<Sensor>,
    pose: Pose,
    time: f64,
    rng: Rng,
    length_noise: f64,
    tension_noise: f64,
    /// One per port the rig is served on: each bus has its own line stream.
    decoders: Vec<Decoder>,
    /// What the rig sent, frame by frame, with the node that sent it (`None`: line noise).
    out: Vec<(Option<Address>, Vec<u8>)>,
    injection: Injection,
    /// Per winch: until this sim time it sends nothing (a node dropped off the bus).
    winch_silent_until: Vec<f64>,
    /// Until this sim time the pose sensor reports this offset on top of the truth (a
    /// disturbed tracker: an outlier pose).
    sensor_bias: Option<(f64, [f64; 6])>,
}

impl SimRig {
    pub fn new(scenario: &Scenario) -> SimRig {
        let lengths = cable_lengths(&scenario.truth, &scenario.start_pose)
            .unwrap_or_else(|_| vec![1.0; scenario.truth.wire_count()]);
        let winches = scenario
            .nominal
            .robot
            .wires
            .iter()
            .zip(&lengths)
            .enumerate()
            .map(|(i, (w, &l))| {
                let mut params = BTreeMap::new();
                let a = w.anchor;
                let e = w.axis.into_inner();
                let b = w.attachment;
                for (k, v) in [
                    (keys::ENCODER_OFFSET, w.offset),
                    (keys::DRUM_RADIUS, DRUM_RADIUS),
                    (keys::SPEED_MAX, scenario.winch_speed_max),
                    (keys::TENSION_MIN, w.tension.min),
                    (keys::TENSION_MAX, w.tension.max),
                    (
                        keys::WATCHDOG_TIMEOUT,
                        super::protocol::DEFAULT_WATCHDOG_TIMEOUT,
                    ),
                    (keys::ANCHOR_X, a.x),
                    (keys::ANCHOR_Y, a.y),
                    (keys::ANCHOR_Z, a.z),
                    (keys::AXIS_X, e.x),
                    (keys::AXIS_Y, e.y),
                    (keys::AXIS_Z, e.z),
                    (keys::PULLEY_RADIUS, w.radius),
                    (keys::ATTACHMENT_X, b.x),
                    (keys::ATTACHMENT_Y, b.y),
                    (keys::ATTACHMENT_Z, b.z),
                    (keys::ADDRESS, (i + 1) as f64),
                ] {
                    params.insert(k.to_owned(), v);
                }
                Winch {
                    address: Address((i + 1) as u8),
                    mode: Mode::Idle,
                    length: l,
                    speed: 0.0,
                    target: l,
                    velocity: 0.0,
                    tension_setpoint: 0.0,
                    stiffness: 0.0,
                    damping: 0.0,
                    pretension: 0.0,
                    faults: Faults::NONE,
                    attached: true,
                    saved: params.clone(),
                    params,
                    rate_hz: 0,
                    next_tlm: 0.0,
                    tlm_seq: 0,
                    last_host: 0.0,
                    tension_range: (w.tension.min, w.tension.max),
                }
            })
            .collect();
        SimRig {
            truth: scenario.truth.clone(),
            true_offset: scenario
                .nominal
                .robot
                .wires
                .iter()
                .zip(&scenario.rehoming)
                .map(|(w, h)| w.offset + h)
                .collect(),
            winches,
            sensor: scenario.pose_sensor.map(|spec| Sensor {
                spec,
                rate_hz: 0,
                next: 0.0,
                seq: 0,
            }),
            pose: scenario.start_pose,
            time: 0.0,
            rng: Rng::new(scenario.seed),
            length_noise: scenario.length_noise,
            tension_noise: scenario.tension_noise,
            decoders: Vec::new(),
            out: Vec::new(),
            injection: Injection::default(),
            winch_silent_until: Vec::new(),
            sensor_bias: None,
        }
    }

    /// Sim time, s since start.
    pub fn time(&self) -> f64 {
        self.time
    }

    /// The platform's true pose.
    pub fn pose(&self) -> Pose {
        self.pose
    }

    pub fn wire_count(&self) -> usize {
        self.winches.len()
    }

    /// The true state of winch `wire` (0-based), or `None` past the last wire.
    pub fn winch_state(&self, wire: usize) -> Option<WinchState> {
        self.winches.get(wire).map(|w| WinchState {
            mode: w.mode,
            length: w.length,
            speed: w.speed,
            faults: w.faults,
            attached: w.attached,
        })
    }

    /// A parameter as the controller holds it in non-volatile memory (after `SAVE`).
    pub fn saved_parameter(&self, wire: usize, key: &str) -> Option<f64> {
        self.winches.get(wire)?.saved.get(key).copied()
    }

    /// Bytes from the host, on a rig whose nodes all share one bus.
    pub fn receive(&mut self, bytes: &[u8]) {
        self.receive_on(0, bytes, None);
    }

    /// Bytes from the host on port `port`, which only the nodes in `hears` are wired to
    /// (`None`: all of them).
    pub fn receive_on(&mut self, port: usize, bytes: &[u8], hears: Option<&[Address]>) {
        if self.time < self.injection.silent_until || port > 255 {
            return;
        }
        if self.decoders.len() <= port {
            self.decoders.resize_with(port + 1, Decoder::new);
        }
        self.decoders[port].feed(bytes);
        while let Some(result) = self.decoders[port].next_frame() {
            if let Ok(frame) = result {
                self.handle(&frame, hears);
            }
        }
    }

    /// Everything the rig has sent since the last call, as one stream.
    pub fn take_output(&mut self) -> Vec<u8> {
        self.out.drain(..).flat_map(|(_, bytes)| bytes).collect()
    }

    /// What the rig has sent since the last call, split over ports: port `k` carries the
    /// frames of the nodes in `ports[k]` (`None`: every node) and all line noise.
    pub fn take_output_split(&mut self, ports: &[Option<Vec<Address>>]) -> Vec<Vec<u8>> {
        let mut split = vec![Vec::new(); ports.len()];
        for (src, bytes) in self.out.drain(..) {
            for (k, nodes) in ports.iter().enumerate() {
                let wired = match (src, nodes) {
                    (None, _) | (_, None) => true,
                    (Some(a), Some(list)) => list.contains(&a),
                };
                if wired {
                    split[k].extend_from_slice(&bytes);
                }
            }
        }
        split
    }

    // ---- operator and fault injection ----

    /// The operator pulls `extra` metres of cable out of winch `wire` by hand. A winch in
    /// impedance mode yields (the cable pays out, the tension reads the spring force); in
    /// any other mode the drive or brake holds and nothing moves. Detaches the wire.
    pub fn pull(&mut self, wire: usize, extra: f64) {
        if let Some(w) = self.winches.get_mut(wire) {
            w.attached = false;
            if w.mode == Mode::Impedance && extra.is_finite() {
                w.length = (w.length + extra).max(0.0);
            }
        }
    }

    /// The operator hooks wire `wire` onto the platform: the cable becomes taut at the true
    /// length to its attachment at the present pose.
    pub fn attach(&mut self, wire: usize) {
        let Ok(lengths) = cable_lengths(&self.truth, &self.pose) else {
            return;
        };
        if let (Some(w), Some(&l)) = (self.winches.get_mut(wire), lengths.get(wire)) {
            w.attached = true;
            w.length = l;
            if matches!(w.mode, Mode::Hold | Mode::Impedance | Mode::Position) {
                w.target = l;
            }
        }
    }

    /// Detach wire `wire` from the platform (it hangs free).
    pub fn detach(&mut self, wire: usize) {
        if let Some(w) = self.winches.get_mut(wire) {
            w.attached = false;
        }
    }

    /// Change one byte of each outgoing frame with this probability (0 to 1).
    pub fn set_corruption(&mut self, rate: f64) {
        self.injection.corrupt_rate = if rate.is_finite() {
            rate.clamp(0.0, 1.0)
        } else {
            0.0
        };
    }

    /// Send these bytes as they are (line noise).
    pub fn inject_bytes(&mut self, bytes: &[u8]) {
        self.out.push((None, bytes.to_vec()));
    }

    /// For `seconds` of sim time, hear nothing and answer nothing (a cut line, a hung
    /// controller board). The winches' own control goes on, and so do their watchdogs.
    pub fn go_silent(&mut self, seconds: f64) {
        if seconds.is_finite() && seconds > 0.0 {
            self.injection.silent_until = self.time + seconds;
        }
    }

    /// Winch `wire` sends nothing for `seconds` (it dropped off the bus and comes back).
    pub fn silence_winch(&mut self, wire: usize, seconds: f64) {
        if wire < self.winches.len() && seconds.is_finite() && seconds > 0.0 {
            if self.winch_silent_until.len() < self.winches.len() {
                self.winch_silent_until.resize(self.winches.len(), 0.0);
            }
            self.winch_silent_until[wire] = self.time + seconds;
        }
    }

    /// For `seconds`, the pose sensor reports the true pose plus `offset` (x y z m, rotation
    /// vector rad): an outlier pose for whatever is captured meanwhile.
    pub fn bias_sensor(&mut self, offset: [f64; 6], seconds: f64) {
        if seconds.is_finite() && seconds > 0.0 && offset.iter().all(|v| v.is_finite()) {
            self.sensor_bias = Some((self.time + seconds, offset));
        }
    }

    /// The pose sensor reports the truth again.
    pub fn clear_sensor_bias(&mut self) {
        self.sensor_bias = None;
    }

    /// Raise fault bits on winch `wire`, as its firmware would. Drive, encoder and brake
    /// faults put it in IDLE, the others in HOLD (as `wirecal-protocol(7)` says).
    pub fn raise_fault(&mut self, wire: usize, faults: Faults) {
        if let Some(w) = self.winches.get_mut(wire) {
            w.faults = w.faults | faults;
            if faults.0 & (Faults::DRIVE.0 | Faults::ENCODER.0 | Faults::BRAKE.0) != 0 {
                w.mode = Mode::Idle;
            } else if w.mode != Mode::Idle {
                w.mode = Mode::Hold;
                w.target = w.length;
            }
        }
    }

    // ---- time ----

    /// Advance sim time by `dt` seconds: control loops, watchdogs, platform, telemetry.
    pub fn step(&mut self, dt: f64) {
        if !(dt.is_finite() && dt > 0.0) {
            return;
        }
        self.time += dt;
        let now = self.time;
        let alpha = (dt / LENGTH_TIME_CONSTANT).min(1.0);
        for w in &mut self.winches {
            let timeout = w.param(keys::WATCHDOG_TIMEOUT);
            let guarded = matches!(
                w.mode,
                Mode::Impedance | Mode::Tension | Mode::Velocity | Mode::Position
            );
            if guarded && now - w.last_host > timeout {
                w.mode = Mode::Hold;
                w.target = w.length;
                w.faults = w.faults | Faults::WATCHDOG;
            }
            let speed_max = w.param(keys::SPEED_MAX).abs();
            let wanted = match w.mode {
                Mode::Idle | Mode::Impedance | Mode::Tension => 0.0,
                Mode::Hold | Mode::Position => {
                    ((w.target - w.length) / LENGTH_TIME_CONSTANT).clamp(-speed_max, speed_max)
                }
                Mode::Velocity => w.velocity,
            };
            w.speed = if w.mode == Mode::Idle {
                0.0
            } else {
                w.speed + (wanted - w.speed) * alpha
            };
            w.length = (w.length + w.speed * dt).max(0.0);
        }
        if self.winches.iter().all(|w| w.attached) && self.winches.len() >= 6 {
            let lengths: Vec<f64> = self.winches.iter().map(|w| w.length).collect();
            if let Ok(sol) = forward_kinematics(
                &self.truth,
                &lengths,
                Some(&self.pose),
                &ForwardOptions {
                    max_iterations: 20,
                    ..ForwardOptions::default()
                },
            ) && sol.pose.is_finite()
            {
                self.pose = sol.pose;
            }
            // A winch under tension control keeps its cable taut: it reels in or pays out
            // until the cable runs straight to the platform, so its length is the true
            // geometric one at the pose (the other winches' lengths, when they disagree
            // with the true geometry, only decide where the platform is).
            if self.winches.iter().any(|w| w.mode == Mode::Tension)
                && let Ok(geometric) = cable_lengths(&self.truth, &self.pose)
            {
                for (w, l) in self.winches.iter_mut().zip(geometric) {
                    if w.mode == Mode::Tension {
                        w.length = l;
                        w.target = l;
                    }
                }
            }
        }
        for i in 0..self.winches.len() {
            let w = &self.winches[i];
            if w.rate_hz > 0 && now >= w.next_tlm && now >= self.injection.silent_until {
                let period = 1.0 / f64::from(w.rate_hz);
                let next = (w.next_tlm + period).max(now);
                let seq = w.tlm_seq;
                self.winches[i].next_tlm = next;
                self.winches[i].tlm_seq = seq.wrapping_add(1);
                self.send_telemetry(i, seq);
            }
        }
        if let Some(s) = &self.sensor
            && s.rate_hz > 0
            && now >= s.next
            && now >= self.injection.silent_until
        {
            let period = 1.0 / f64::from(s.rate_hz);
            let seq = s.seq;
            if let Some(s) = &mut self.sensor {
                s.next = (s.next + period).max(now);
                s.seq = seq.wrapping_add(1);
            }
            self.send_pose(seq);
        }
    }

    fn time_us(&self) -> u64 {
        (self.time * 1e6) as u64
    }

    fn telemetry(&mut self, i: usize) -> Telemetry {
        let noise_l = self.length_noise * self.rng.normal();
        let noise_t = self.tension_noise * self.rng.normal();
        let w = &self.winches[i];
        let all_attached = self.winches.iter().all(|w| w.attached);
        let reading = w.length + self.true_offset[i] + noise_l;
        let tension = match w.mode {
            Mode::Tension => w.tension_setpoint,
            Mode::Impedance if !w.attached => {
                w.pretension + w.stiffness * (w.length - w.target).max(0.0) + w.damping * w.speed
            }
            Mode::Impedance => w.pretension.max(PRETENSION),
            _ if w.attached && all_attached => {
                PRETENSION.clamp(w.tension_range.0, w.tension_range.1)
            }
            _ if w.attached => PRETENSION * 0.2,
            _ => 0.0,
        };
        Telemetry {
            time_us: self.time_us(),
            length: reading,
            speed: w.speed,
            // Absurd gains from the host must not make the frame unencodable.
            tension: Some((tension + noise_t).clamp(0.0, 1e9)),
            mode: w.mode,
            faults: w.faults,
        }
    }

    fn send_telemetry(&mut self, i: usize, seq: u16) {
        let body = Message::Telemetry(self.telemetry(i));
        let frame = Frame {
            dst: Address::HOST,
            src: self.winches[i].address,
            seq,
            body,
        };
        self.send(&frame);
    }

    fn pose_reading(&mut self) -> Option<PoseReading> {
        let s = self.sensor.as_ref()?.spec;
        let mut pose = self.pose.to_array();
        if let Some((until, offset)) = self.sensor_bias
            && self.time < until
        {
            for (v, o) in pose.iter_mut().zip(offset) {
                *v += o;
            }
        }
        for (k, v) in pose.iter_mut().enumerate() {
            let sigma = if k < 3 {
                s.sigma_position
            } else {
                s.sigma_orientation
            };
            *v += sigma * self.rng.normal();
        }
        let (p, o) = (s.sigma_position, s.sigma_orientation);
        Some(PoseReading {
            time_us: self.time_us(),
            pose,
            sigma: [p, p, p, o, o, o],
        })
    }

    fn send_pose(&mut self, seq: u16) {
        let (Some(reading), Some(s)) = (self.pose_reading(), &self.sensor) else {
            return;
        };
        let frame = Frame {
            dst: Address::HOST,
            src: s.spec.address,
            seq,
            body: Message::Pose(reading),
        };
        self.send(&frame);
    }

    fn send(&mut self, frame: &Frame) {
        if self.time < self.injection.silent_until {
            return;
        }
        if let Some(until) = usize::from(frame.src.0)
            .checked_sub(1)
            .and_then(|w| self.winch_silent_until.get(w))
            && self.time < *until
        {
            return;
        }
        let mut bytes = Vec::with_capacity(80);
        if frame.encode(&mut bytes).is_err() {
            return;
        }
        if self.injection.corrupt_rate > 0.0 && self.rng.unit() < self.injection.corrupt_rate {
            // Flip a bit of a digit or letter after the `$`: the checksum no longer matches,
            // and no `$` or newline is created.
            let len = bytes.len();
            if len > 7 {
                let k = 1 + self.rng.index(len - 7);
                bytes[k] ^= 0x01;
                if matches!(bytes[k], b'$' | b'\n' | b'\r') {
                    bytes[k] = b'#';
                }
            }
        }
        self.out.push((Some(frame.src), bytes));
    }

    fn reply(&mut self, request: &Frame, body: Message) {
        if let Some(frame) = request.reply(body) {
            self.send(&frame);
        }
    }

    // ---- protocol ----

    fn handle(&mut self, frame: &Frame, hears: Option<&[Address]>) {
        let wired = |a: Address| hears.is_none_or(|list| list.contains(&a));
        let targets: Vec<usize> = (0..self.winches.len())
            .filter(|&i| {
                let a = self.winches[i].address;
                wired(a) && (frame.dst.is_broadcast() || frame.dst == a)
            })
            .collect();
        let to_sensor = self.sensor.as_ref().is_some_and(|s| {
            wired(s.spec.address) && (frame.dst.is_broadcast() || frame.dst == s.spec.address)
        });
        if frame.body == Message::Estop {
            for &i in &targets {
                let w = &mut self.winches[i];
                w.mode = Mode::Idle;
                w.speed = 0.0;
                w.faults = w.faults | Faults::ESTOP;
            }
            if !targets.is_empty() || to_sensor {
                self.reply(frame, Message::Ack);
            }
            return;
        }
        if frame.src != Address::HOST {
            return;
        }
        for i in targets {
            self.winches[i].last_host = self.time;
            let answer = self.winch_command(i, frame);
            if let Some(body) = answer {
                self.reply(frame, body);
            }
        }
        if to_sensor {
            let answer = self.sensor_command(frame);
            if let Some(body) = answer {
                self.reply(frame, body);
            }
        }
    }

    fn nak(code: NakCode) -> Option<Message> {
        Some(Message::Nak { code })
    }

    fn winch_command(&mut self, i: usize, frame: &Frame) -> Option<Message> {
        let time = self.time;
        match frame.body {
            Message::Hello { protocol } => {
                if protocol != PROTOCOL_VERSION {
                    return Self::nak(NakCode::UnsupportedVersion);
                }
                let w = &self.winches[i];
                let serial = Token::new(&format!("SIM-{:04}", i + 1)).ok()?;
                Some(Message::WinchInfo(WinchInfo {
                    protocol: PROTOCOL_VERSION,
                    firmware: Token::new(concat!("wirecal-sim-", env!("CARGO_PKG_VERSION")))
                        .ok()?,
                    serial,
                    drum_radius: w.param(keys::DRUM_RADIUS),
                    speed_max: w.param(keys::SPEED_MAX),
                    tension_min: w.param(keys::TENSION_MIN),
                    tension_max: w.param(keys::TENSION_MAX),
                    tension_sensor: true,
                }))
            }
            Message::Idle
            | Message::Hold
            | Message::Impedance { .. }
            | Message::Tension { .. }
            | Message::Velocity { .. }
            | Message::Position { .. } => self.mode_command(i, &frame.body),
            Message::Rate { hz } => {
                if hz > 1000 {
                    return Self::nak(NakCode::OutOfRange);
                }
                let w = &mut self.winches[i];
                w.rate_hz = hz;
                w.next_tlm = time;
                Some(Message::Ack)
            }
            Message::Poll => {
                let body = Message::Telemetry(self.telemetry(i));
                if let Some(reply) = frame.reply(body) {
                    self.send(&reply);
                }
                None
            }
            Message::Heartbeat => None,
            Message::ClearFaults { mask } => {
                let w = &mut self.winches[i];
                w.faults = Faults(w.faults.0 & !mask.0);
                Some(Message::Ack)
            }
            Message::Get { key } => match self.winches[i].params.get(key.as_str()) {
                Some(&value) => Some(Message::Value { key, value }),
                None => Self::nak(NakCode::UnknownKey),
            },
            Message::Set { key, value } => {
                let w = &mut self.winches[i];
                let Some(slot) = w.params.get_mut(key.as_str()) else {
                    return Self::nak(NakCode::UnknownKey);
                };
                let ok = match key.as_str() {
                    keys::WATCHDOG_TIMEOUT => value >= 0.02,
                    keys::ADDRESS => (1.0..=254.0).contains(&value) && value.fract() == 0.0,
                    keys::SPEED_MAX | keys::DRUM_RADIUS => value > 0.0,
                    keys::TENSION_MIN | keys::TENSION_MAX => value >= 0.0,
                    _ => true,
                };
                if !ok {
                    return Self::nak(NakCode::OutOfRange);
                }
                *slot = value;
                Some(Message::Ack)
            }
            Message::Save => {
                let w = &mut self.winches[i];
                w.saved = w.params.clone();
                Some(Message::Ack)
            }
            _ => Self::nak(NakCode::UnknownMessage),
        }
    }

    fn mode_command(&mut self, i: usize, body: &Message) -> Option<Message> {
        let w = &mut self.winches[i];
        let speed_max = w.param(keys::SPEED_MAX);
        let (tmin, tmax) = (w.param(keys::TENSION_MIN), w.param(keys::TENSION_MAX));
        if w.faults.contains(Faults::ESTOP) && *body != Message::Idle {
            return Self::nak(NakCode::Faulted);
        }
        let same = w.mode.mnemonic() == body.mnemonic();
        match *body {
            Message::Idle => {
                w.mode = Mode::Idle;
                w.speed = 0.0;
            }
            Message::Hold => {
                if !same {
                    w.target = w.length;
                }
                w.mode = Mode::Hold;
            }
            Message::Impedance {
                stiffness,
                damping,
                pretension,
            } => {
                if stiffness < 0.0 || damping < 0.0 || !(0.0..=tmax).contains(&pretension) {
                    return Self::nak(NakCode::OutOfRange);
                }
                if !same {
                    w.target = w.length;
                }
                w.mode = Mode::Impedance;
                (w.stiffness, w.damping, w.pretension) = (stiffness, damping, pretension);
            }
            Message::Tension { setpoint } => {
                if !(tmin..=tmax).contains(&setpoint) {
                    return Self::nak(NakCode::OutOfRange);
                }
                w.mode = Mode::Tension;
                w.tension_setpoint = setpoint;
            }
            Message::Velocity { speed } => {
                if speed.abs() > speed_max {
                    return Self::nak(NakCode::OutOfRange);
                }
                w.mode = Mode::Velocity;
                w.velocity = speed;
            }
            Message::Position { length } => {
                // The setpoint is a reading; the drive moves the cable to the matching length.
                let cable = length - self.true_offset[i];
                if cable < 0.0 {
                    return Self::nak(NakCode::OutOfRange);
                }
                w.mode = Mode::Position;
                w.target = cable;
            }
            _ => return Self::nak(NakCode::UnknownMessage),
        }
        let w = &mut self.winches[i];
        w.faults = Faults(w.faults.0 & !Faults::WATCHDOG.0);
        Some(Message::Ack)
    }

    fn sensor_command(&mut self, frame: &Frame) -> Option<Message> {
        let time = self.time;
        let s = self.sensor.as_mut()?;
        match frame.body {
            Message::Hello { protocol } => {
                if protocol != PROTOCOL_VERSION {
                    return Self::nak(NakCode::UnsupportedVersion);
                }
                Some(Message::SensorInfo(SensorInfo {
                    protocol: PROTOCOL_VERSION,
                    firmware: Token::new("wirecal-sim-pose").ok()?,
                    serial: Token::new("SIM-POSE").ok()?,
                    rate_max: 500,
                }))
            }
            Message::Rate { hz } => {
                if hz > 500 {
                    return Self::nak(NakCode::OutOfRange);
                }
                s.rate_hz = hz;
                s.next = time;
                Some(Message::Ack)
            }
            Message::Poll => {
                if let Some(reading) = self.pose_reading()
                    && let Some(reply) = frame.reply(Message::Pose(reading))
                {
                    self.send(&reply);
                }
                None
            }
            Message::Heartbeat => None,
            Message::ClearFaults { .. } => Some(Message::Ack),
            Message::Idle
            | Message::Hold
            | Message::Impedance { .. }
            | Message::Tension { .. }
            | Message::Velocity { .. }
            | Message::Position { .. }
            | Message::Get { .. }
            | Message::Set { .. }
            | Message::Save => Self::nak(NakCode::Unsupported),
            _ => Self::nak(NakCode::UnknownMessage),
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Real-time server
// ---------------------------------------------------------------------------------------------

/// A [`SimRig`] served in real time on a transport by a thread of its own. The rig stays
/// reachable through [`SimServer::rig`] for the operator's actions and fault injection.
pub struct SimServer {
    rig: Arc<Mutex<SimRig>>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

/// A transport and the nodes wired to it (`None`: every node).
pub type WiredPort = (Box<dyn Transport>, Option<Vec<Address>>);

/// How often the server steps the rig, s: the control period of the simulated winches.
pub const SERVER_PERIOD: Duration = Duration::from_millis(2);

impl SimServer {
    pub fn spawn<T: Transport + 'static>(rig: SimRig, transport: T) -> SimServer {
        SimServer::spawn_shared(Arc::new(Mutex::new(rig)), transport)
    }

    /// Serve a rig that may outlive this server: a port that vanishes and comes back on a
    /// new transport, with the controllers still powered.
    pub fn spawn_shared<T: Transport + 'static>(
        rig: Arc<Mutex<SimRig>>,
        transport: T,
    ) -> SimServer {
        SimServer::spawn_ports(rig, vec![(Box::new(transport), None)])
    }

    /// Serve a rig on several ports: each transport is wired to the listed nodes (`None`:
    /// all), which hear only that port and answer only on it.
    pub fn spawn_ports(rig: Arc<Mutex<SimRig>>, ports: Vec<WiredPort>) -> SimServer {
        let stop = Arc::new(AtomicBool::new(false));
        let thread = {
            let rig = Arc::clone(&rig);
            let stop = Arc::clone(&stop);
            std::thread::spawn(move || {
                let (mut transports, wiring): (Vec<_>, Vec<_>) = ports.into_iter().unzip();
                let poll = SERVER_PERIOD / u32::try_from(transports.len().max(1)).unwrap_or(1);
                let mut buf = [0u8; 4096];
                let mut last = Instant::now();
                while !stop.load(Ordering::Relaxed) {
                    for (k, transport) in transports.iter_mut().enumerate() {
                        let n = match transport.read(&mut buf, poll) {
                            Ok(n) => n,
                            // No peer (a pty whose host went away): wait and go on serving.
                            Err(_) => {
                                std::thread::sleep(poll);
                                0
                            }
                        };
                        if n > 0 {
                            lock(&rig).receive_on(k, &buf[..n], wiring[k].as_deref());
                        }
                    }
                    let out = {
                        let mut rig = lock(&rig);
                        let now = Instant::now();
                        rig.step(now.duration_since(last).as_secs_f64());
                        last = now;
                        rig.take_output_split(&wiring)
                    };
                    for (transport, bytes) in transports.iter_mut().zip(out) {
                        if !bytes.is_empty() {
                            let _ = transport.write_all(&bytes);
                        }
                    }
                }
            })
        };
        SimServer {
            rig,
            stop,
            thread: Some(thread),
        }
    }

    /// The rig, locked: for the simulated operator and fault injection.
    pub fn rig(&self) -> MutexGuard<'_, SimRig> {
        lock(&self.rig)
    }

    /// The rig, shared: see [`SimServer::spawn_shared`].
    pub fn shared_rig(&self) -> Arc<Mutex<SimRig>> {
        Arc::clone(&self.rig)
    }

    /// Stop serving and wait for the thread; drops the transport.
    pub fn stop(mut self) {
        self.shutdown();
    }

    fn shutdown(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for SimServer {
    fn drop(&mut self) {
        self.shutdown();
    }
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // A panic in another holder cannot leave the rig half-updated in a way that matters
    // more than stopping would.
    m.lock().unwrap_or_else(|e| e.into_inner())
}

#[cfg(test)]
mod tests {
    use super::*;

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
}
