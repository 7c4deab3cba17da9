//! Robot profiles: the YAML file that describes one reconfiguration of a robot.
//! Loading validates everything (see [`schema`]); saving is atomic and round-trips exactly.

mod emit;
pub mod schema;

use std::path::{Path, PathBuf};

use nalgebra::{Unit, Vector3};

use crate::fsutil;
use crate::model::{Platform, Robot, TensionRange, Wire};

/// A validated robot profile.
#[derive(Debug, Clone, PartialEq)]
pub struct Profile {
    /// Robot name, e.g. `agri-8x100m`.
    pub robot_name: String,
    /// Name of this reconfiguration, e.g. `nominal`.
    pub label: String,
    pub robot: Robot,
}

#[derive(Debug, thiserror::Error)]
pub enum ProfileError {
    /// `file:line:column: path: message`, as the parser located it.
    #[error("{0}")]
    Invalid(String),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
}

impl Profile {
    /// Read and validate a profile file.
    pub fn load(path: &Path) -> Result<Profile, ProfileError> {
        Profile::load_with_warnings(path).map(|(p, _)| p)
    }

    /// Read and validate a profile file, with warnings about values that were accepted but
    /// adjusted (an axis normalised from a norm of 0.9998, say).
    pub fn load_with_warnings(path: &Path) -> Result<(Profile, Vec<String>), ProfileError> {
        let text = std::fs::read_to_string(path).map_err(|source| ProfileError::Io {
            path: path.to_owned(),
            source,
        })?;
        Profile::parse_with_warnings(&text, &path.display().to_string())
    }

    /// Validate profile text; `source` names it in error messages (usually the file path).
    pub fn parse(text: &str, source: &str) -> Result<Profile, ProfileError> {
        Profile::parse_with_warnings(text, source).map(|(p, _)| p)
    }

    pub fn parse_with_warnings(
        text: &str,
        source: &str,
    ) -> Result<(Profile, Vec<String>), ProfileError> {
        let file: schema::ProfileFile =
            serde_yaml::from_str(text).map_err(|e| ProfileError::Invalid(locate(source, &e)))?;
        let warnings = file
            .wires
            .0
            .iter()
            .enumerate()
            .filter(|(_, w)| w.axis.was_off())
            .map(|(i, w)| {
                format!(
                    "{source}: wires[{i}].axis: norm {:.6} is not 1; normalised to {}",
                    w.axis.written_norm,
                    emit::vector(&Vector3::from(w.axis.unit))
                )
            })
            .collect();
        Ok((Profile::from_file(file), warnings))
    }

    fn from_file(file: schema::ProfileFile) -> Profile {
        let v = |a: schema::Vec3| Vector3::from(a.0);
        Profile {
            robot_name: file.robot,
            label: file.label,
            robot: Robot {
                platform: Platform {
                    mass: file.platform.mass.0,
                    center_of_mass: v(file.platform.center_of_mass),
                },
                wires: file
                    .wires
                    .0
                    .into_iter()
                    .map(|w| Wire {
                        name: w.name,
                        anchor: v(w.anchor),
                        // Already unit length (normalised while reading).
                        axis: Unit::new_unchecked(Vector3::from(w.axis.unit)),
                        radius: w.radius.0,
                        attachment: v(w.attachment),
                        offset: w.offset.0,
                        tension: TensionRange {
                            min: w.tension.0[0],
                            max: w.tension.0[1],
                        },
                    })
                    .collect(),
            },
        }
    }

    /// The profile as YAML text, in the same layout users write by hand.
    pub fn to_yaml(&self) -> String {
        emit::profile(self)
    }

    /// Write the profile atomically: a temporary file beside `path`, then a rename.
    pub fn save(&self, path: &Path) -> Result<(), ProfileError> {
        fsutil::write_atomic(path, self.to_yaml().as_bytes()).map_err(|source| ProfileError::Io {
            path: path.to_owned(),
            source,
        })
    }
}

/// Turn a YAML error into `source:line:column: path: message`.
fn locate(source: &str, e: &serde_yaml::Error) -> String {
    let text = e.to_string();
    match e.location() {
        Some(loc) => {
            let suffix = format!(" at line {} column {}", loc.line(), loc.column());
            let message = text.strip_suffix(&suffix).unwrap_or(&text);
            format!("{source}:{}:{}: {message}", loc.line(), loc.column())
        }
        None => format!("{source}: {text}"),
    }
}
