//! Robot profiles: the YAML file that describes one reconfiguration of a robot.
//! Loading validates everything (see [`schema`]); saving is atomic and round-trips exactly.

pub mod diff;
pub(crate) mod emit;
pub mod plan_file;
pub mod schema;
pub mod store;
pub mod validate;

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
    /// Prior uncertainty and reading noise per wire, in wire order.
    pub uncertainty: Vec<WireUncertainty>,
    /// 1σ of calibrated values per wire (the `sigma:` maps), in wire order.
    pub estimated: Vec<EstimatedSigma>,
    /// How a calibrated profile came about.
    pub calibration: Option<CalibrationRecord>,
    /// Where a stored profile came from (see [`store`]).
    pub provenance: Option<Provenance>,
}

/// Where a stored profile came from: when it was written, the profile it replaces, the
/// session that produced it.
#[derive(Debug, Clone, PartialEq)]
pub struct Provenance {
    /// UTC, RFC 3339, e.g. `2026-12-13T23:45:00Z`.
    pub created: String,
    /// Path of the profile this one follows, as stored.
    pub previous: Option<String>,
    /// SHA-256 of the session journal the profile came from.
    pub session_sha256: Option<String>,
    pub wirecal_version: String,
}

/// What is known about a wire before calibration, as 1σ: the placement survey's accuracy
/// per parameter (`anchor_sigma`, ...) and the noise of its length readings.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct WireUncertainty {
    /// m, per world axis.
    pub anchor: Option<Vector3<f64>>,
    /// m, per platform axis.
    pub attachment: Option<Vector3<f64>>,
    /// rad, each of the two tilts of the swivel axis.
    pub axis: Option<f64>,
    /// m
    pub radius: Option<f64>,
    /// m
    pub offset: Option<f64>,
    /// m, 1σ of one reading; `None` means [`WireUncertainty::DEFAULT_LENGTH_SIGMA`].
    pub length: Option<f64>,
}

impl WireUncertainty {
    pub const DEFAULT_LENGTH_SIGMA: f64 = 0.001;

    pub fn length_sigma(&self) -> f64 {
        self.length.unwrap_or(Self::DEFAULT_LENGTH_SIGMA)
    }
}

/// 1σ of a calibrated wire's estimates, keyed like the values (`sigma:` in the file).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct EstimatedSigma {
    pub anchor: Option<Vector3<f64>>,
    pub attachment: Option<Vector3<f64>>,
    /// rad, the two tilts of the swivel axis about its frame's `k1` and `k2`.
    pub axis: Option<[f64; 2]>,
    pub radius: Option<f64>,
    pub offset: Option<f64>,
}

impl EstimatedSigma {
    pub fn is_empty(&self) -> bool {
        *self == EstimatedSigma::default()
    }
}

/// Provenance of a calibrated profile (the `calibration:` section).
#[derive(Debug, Clone, PartialEq)]
pub struct CalibrationRecord {
    pub stages: Vec<String>,
    /// The free-parameter selection, as given to `--free`.
    pub free: String,
    /// How the world frame was fixed.
    pub gauge: String,
    pub loss: String,
    /// The samples file as named on the command line.
    pub samples: String,
    pub samples_sha256: String,
    pub samples_used: usize,
    /// Samples left out, with the reason.
    pub excluded: Vec<String>,
    pub wirecal_version: String,
    pub residuals: Vec<StageResiduals>,
    /// The noise used and estimated (absent in profiles calibrated before wirecal estimated
    /// it).
    pub noise: Option<NoiseRecord>,
}

/// The `calibration.noise:` section.
#[derive(Debug, Clone, PartialEq)]
pub struct NoiseRecord {
    /// `assumed` or `estimated`: which noise weighted the data and gave the 1σ.
    pub mode: String,
    /// Estimated 1σ of each wire's readings, m, in wire order.
    pub length_sigma: Option<Vec<f64>>,
    /// Estimated 1σ of the external positions (m) and orientations (rad).
    pub position_sigma: Option<f64>,
    pub orientation_sigma: Option<f64>,
}

impl Profile {
    /// Set every wire's reading noise (`length_sigma`, m), e.g. to what a calibration
    /// estimated.
    pub fn set_length_sigma(&mut self, sigma: &[f64]) {
        self.uncertainty
            .resize(self.robot.wire_count(), WireUncertainty::default());
        for (u, &s) in self.uncertainty.iter_mut().zip(sigma) {
            u.length = Some(s);
        }
    }

    /// The reading noise the last calibration of this profile estimated, per wire (m), if it
    /// recorded one for every wire.
    pub fn estimated_length_sigma(&self) -> Option<Vec<f64>> {
        let n = self.calibration.as_ref()?.noise.as_ref()?;
        n.length_sigma
            .clone()
            .filter(|v| v.len() == self.robot.wire_count())
    }
}

/// Residual statistics at the end of one stage, m, per wire in profile order.
#[derive(Debug, Clone, PartialEq)]
pub struct StageResiduals {
    pub stage: String,
    pub iterations: usize,
    pub cost: f64,
    pub rms: Vec<f64>,
    pub max: Vec<f64>,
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

/// The largest profile file read (a profile of 64 wires is a few tens of kilobytes).
pub const MAX_PROFILE_BYTES: u64 = 64 << 20;

impl Profile {
    /// Read and validate a profile file.
    pub fn load(path: &Path) -> Result<Profile, ProfileError> {
        Profile::load_with_warnings(path).map(|(p, _)| p)
    }

    /// Read and validate a profile file, with warnings about values that were accepted but
    /// adjusted (an axis normalised from a norm of 0.9998, say).
    pub fn load_with_warnings(path: &Path) -> Result<(Profile, Vec<String>), ProfileError> {
        // Only a regular file, and not without bound: a FIFO or a device named as a profile
        // is refused at once instead of blocking or growing.
        let bytes =
            fsutil::read_regular(path, MAX_PROFILE_BYTES).map_err(|source| ProfileError::Io {
                path: path.to_owned(),
                source,
            })?;
        let text = String::from_utf8(bytes)
            .map_err(|_| ProfileError::Invalid(format!("{}: not UTF-8 text", path.display())))?;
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
        let file: schema::ProfileFile = serde_yaml::from_str(text)
            .map_err(|e| ProfileError::Invalid(locate(source, text, &e)))?;
        if let Some(problem) = validate::tag_problem(text) {
            return Err(ProfileError::Invalid(format!("{source}: {problem}")));
        }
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
        let profile = Profile::from_file(file);
        if let Some(problem) = validate::problem(&profile) {
            return Err(ProfileError::Invalid(format!("{source}: {problem}")));
        }
        Ok((profile, warnings))
    }

    fn from_file(file: schema::ProfileFile) -> Profile {
        let v = |a: schema::Vec3| Vector3::from(a.0);
        let mut wires = Vec::new();
        let mut uncertainty = Vec::new();
        let mut estimated = Vec::new();
        for w in file.wires.0 {
            uncertainty.push(WireUncertainty {
                anchor: w.anchor_sigma.map(|s| Vector3::from(s.0)),
                attachment: w.attachment_sigma.map(|s| Vector3::from(s.0)),
                axis: w.axis_sigma.map(|s| s.0),
                radius: w.radius_sigma.map(|s| s.0),
                offset: w.offset_sigma.map(|s| s.0),
                length: w.length_sigma.map(|s| s.0),
            });
            estimated.push(
                w.sigma
                    .map(|s| EstimatedSigma {
                        anchor: s.anchor.map(v),
                        attachment: s.attachment.map(v),
                        axis: s.axis.map(|p| p.0),
                        radius: s.radius.map(|x| x.0),
                        offset: s.offset.map(|x| x.0),
                    })
                    .unwrap_or_default(),
            );
            wires.push(Wire {
                name: w.name.0,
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
                stiffness: w.ea.map(|e| e.0),
                mass_per_length: w.mass_per_length.map_or(0.0, |m| m.0),
            });
        }
        Profile {
            robot_name: file.robot,
            label: file.label,
            robot: Robot {
                platform: Platform {
                    mass: file.platform.mass.0,
                    center_of_mass: v(file.platform.center_of_mass),
                    gravity: file
                        .platform
                        .gravity
                        .map(v)
                        .unwrap_or_else(|| Vector3::from(Platform::STANDARD_GRAVITY)),
                },
                wires,
            },
            uncertainty,
            estimated,
            provenance: file.provenance.map(|p| Provenance {
                created: p.created,
                previous: p.previous,
                session_sha256: p.session_sha256,
                wirecal_version: p.wirecal_version,
            }),
            calibration: file.calibration.map(|c| CalibrationRecord {
                stages: c.stages,
                free: c.free,
                gauge: c.gauge,
                loss: c.loss,
                samples: c.samples,
                samples_sha256: c.samples_sha256,
                samples_used: c.samples_used,
                excluded: c.excluded,
                wirecal_version: c.wirecal_version,
                residuals: c
                    .residuals
                    .into_iter()
                    .map(|r| StageResiduals {
                        stage: r.stage,
                        iterations: r.iterations,
                        cost: r.cost.0,
                        rms: r.rms.into_iter().map(|x| x.0).collect(),
                        max: r.max.into_iter().map(|x| x.0).collect(),
                    })
                    .collect(),
                noise: c.noise.map(|n| NoiseRecord {
                    mode: match n.mode {
                        schema::NoiseMode::Assumed => "assumed".to_owned(),
                        schema::NoiseMode::Estimated => "estimated".to_owned(),
                    },
                    length_sigma: n.length_sigma.map(|v| v.into_iter().map(|x| x.0).collect()),
                    position_sigma: n.position_sigma.map(|x| x.0),
                    orientation_sigma: n.orientation_sigma.map(|x| x.0),
                }),
            }),
        }
    }

    /// A profile with no priors, estimates or provenance (e.g. built in code).
    pub fn new(robot_name: &str, label: &str, robot: Robot) -> Profile {
        let n = robot.wires.len();
        Profile {
            robot_name: robot_name.to_owned(),
            label: label.to_owned(),
            robot,
            uncertainty: vec![WireUncertainty::default(); n],
            estimated: vec![EstimatedSigma::default(); n],
            calibration: None,
            provenance: None,
        }
    }

    /// The uncertainty of wire `i` (defaults where the profile gives none).
    pub fn wire_uncertainty(&self, i: usize) -> WireUncertainty {
        self.uncertainty.get(i).cloned().unwrap_or_default()
    }

    /// The profile as YAML text, in the same layout users write by hand.
    pub fn to_yaml(&self) -> String {
        emit::profile(self)
    }

    /// The YAML text, provided it loads again as this profile would: nothing that is not a
    /// number (or otherwise invalid) is ever written. `path` names it in the refusal.
    pub fn to_checked_yaml(&self, path: &Path) -> Result<String, ProfileError> {
        let text = self.to_yaml();
        match Profile::parse(&text, &path.display().to_string()) {
            Ok(_) => Ok(text),
            Err(e) => Err(ProfileError::Invalid(format!(
                "refusing to write a profile that would not load again: {e}"
            ))),
        }
    }

    /// Write the profile atomically: a temporary file beside `path`, then a rename. A
    /// profile that would not load again (a value that is not a number, say) is refused
    /// before anything is written.
    pub fn save(&self, path: &Path) -> Result<(), ProfileError> {
        let text = self.to_checked_yaml(path)?;
        fsutil::write_atomic(path, text.as_bytes()).map_err(|source| ProfileError::Io {
            path: path.to_owned(),
            source,
        })
    }
}

/// Turn a YAML error into `source:line:column: path: message`. A number written in hex,
/// octal or binary is said to be one (serde reports the integer it stands for), and long
/// quoted tokens (a 309-digit number) are cut.
pub(crate) fn locate(source: &str, text: &str, e: &serde_yaml::Error) -> String {
    let full = e.to_string();
    let Some(loc) = e.location() else {
        return format!("{source}: {}", crate::text::truncate_quoted(&full));
    };
    let suffix = format!(" at line {} column {}", loc.line(), loc.column());
    let message = full.strip_suffix(&suffix).unwrap_or(&full);
    let token = text
        .get(loc.index()..)
        .and_then(|rest| rest.split([' ', ',', ']', '}', '\n', '\r', '#']).next())
        .unwrap_or("");
    let digits = token.trim_start_matches(['-', '+']);
    let message = if message.contains("invalid type: integer")
        && ["0x", "0o", "0b"].iter().any(|p| digits.starts_with(p))
    {
        let field = message.split(": invalid type").next().unwrap_or("");
        format!(
            "{field}: `{}`: hexadecimal, octal and binary numbers are not allowed; write it in decimal",
            crate::text::truncate(token)
        )
    } else if message.contains("invalid type: ")
        && digits.parse::<f64>().is_ok_and(|v| v.is_infinite())
    {
        let field = message.split(": invalid type").next().unwrap_or("");
        format!(
            "{field}: `{}`: number out of range (not a finite number)",
            crate::text::truncate(token)
        )
    } else {
        crate::text::truncate_quoted(message).into_owned()
    };
    format!("{source}:{}:{}: {message}", loc.line(), loc.column())
}
