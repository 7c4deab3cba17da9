//! The scenario of a simulated rig (`wirecal-sim/1`, a YAML file): the nominal profile,
//! how the real rig differs from it, the noise, the seed and the optional pose sensor. This
//! module owns the file format and its validation; [`super::rig`] builds the rig from it.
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

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nalgebra::Vector3;
use serde::Deserialize;

use crate::link::protocol::Address;
use crate::model::{Pose, Robot, cable_lengths};
use crate::profile::Profile;

/// Default pose-sensor address.
pub const DEFAULT_SENSOR_ADDRESS: u8 = 100;
/// Every winch's `speed.max` at power-on when the scenario does not say, m/s.
pub(super) const SPEED_MAX: f64 = 0.5;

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
        let names = nominal.robot.wire_names();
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
