//! The command-line interface: argument definitions (clap) and the commands they run.
//! Commands print to stdout; errors are returned so that `main` can map them to exit codes.

use std::fmt::Write as _;
use std::path::PathBuf;

use clap::{Parser, Subcommand};
use serde::Serialize;

use crate::model::{self, ForwardOptions, Pose};
use crate::profile::Profile;

/// Exit codes, stable for scripts.
pub mod exit {
    /// The command did what it was asked.
    pub const SUCCESS: u8 = 0;
    /// The job itself failed, e.g. forward kinematics did not converge.
    pub const FAILED: u8 = 1;
    /// Bad input or usage: a malformed profile, a bad argument, a file that cannot be read.
    pub const BAD_INPUT: u8 = 2;
}

#[derive(Debug, Parser)]
#[command(
    name = "wirecal",
    version,
    about = "Commissioning and calibration of cable-driven parallel robots",
    long_about = "wirecal commissions cable-driven parallel robots (wire robots) after a \
                  reconfiguration: it validates robot profiles, computes pulley-aware \
                  kinematics, and calibrates the geometry.\n\n\
                  Exit codes: 0 success, 1 the job failed (e.g. forward kinematics did not \
                  converge), 2 bad input or usage. Errors go to stderr."
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Validate a robot profile and print a summary (wires, span, mass)
    Check {
        /// Robot profile (YAML, format wirecal-profile/1)
        profile: PathBuf,
    },
    /// Inverse kinematics: cable length, free length, wrap and swivel per wire at a pose
    Ik {
        /// Robot profile (YAML, format wirecal-profile/1)
        #[arg(long)]
        profile: PathBuf,
        /// Platform pose "x y z rx ry rz": position in m, rotation vector (axis × angle) in rad
        #[arg(long, allow_hyphen_values = true)]
        pose: String,
        /// Print JSON in SI units (radians) instead of a table
        #[arg(long)]
        json: bool,
    },
    /// Forward kinematics: the platform pose from measured cable lengths
    Fk {
        /// Robot profile (YAML, format wirecal-profile/1)
        #[arg(long)]
        profile: PathBuf,
        /// Cable lengths "s1 … sn" in m, one per wire in profile order (encoder offsets
        /// already removed; see --readings)
        #[arg(long, allow_hyphen_values = true)]
        lengths: String,
        /// The numbers given are encoder readings: subtract each wire's offset first
        #[arg(long)]
        readings: bool,
        /// Start pose "x y z rx ry rz" (default: the workspace centre)
        #[arg(long, allow_hyphen_values = true)]
        start: Option<String>,
        /// Give up after this many Levenberg–Marquardt iterations (exit code 1)
        #[arg(long, default_value_t = ForwardOptions::default().max_iterations)]
        max_iterations: usize,
        /// Print JSON instead of a table
        #[arg(long)]
        json: bool,
    },
}

/// A failed command: what to print on stderr and which exit code to return.
#[derive(Debug)]
pub struct CliError {
    pub code: u8,
    pub message: String,
}

impl CliError {
    fn input(message: impl Into<String>) -> Self {
        CliError {
            code: exit::BAD_INPUT,
            message: message.into(),
        }
    }
}

/// What a command that ran prints, and how it exits: a job that ran but failed (e.g. forward
/// kinematics that did not converge) still prints its result, with a note on stderr.
#[derive(Debug)]
pub struct Output {
    pub stdout: String,
    pub code: u8,
    pub note: Option<String>,
}

impl From<String> for Output {
    fn from(stdout: String) -> Self {
        Output {
            stdout,
            code: exit::SUCCESS,
            note: None,
        }
    }
}

/// Run a parsed command.
pub fn run(cli: &Cli) -> Result<Output, CliError> {
    match &cli.command {
        Command::Check { profile } => check(&load(profile)?).map(Output::from),
        Command::Ik {
            profile,
            pose,
            json,
        } => {
            let profile = load(profile)?;
            let pose = parse_pose(pose, "--pose")?;
            ik(&profile, &pose, *json).map(Output::from)
        }
        Command::Fk {
            profile,
            lengths,
            readings,
            start,
            max_iterations,
            json,
        } => {
            let profile = load(profile)?;
            let mut values = parse_numbers(lengths, "--lengths")?;
            if *readings {
                if values.len() != profile.robot.wire_count() {
                    return Err(CliError::input(format!(
                        "--lengths: expected {} readings (one per wire), got {}",
                        profile.robot.wire_count(),
                        values.len()
                    )));
                }
                for (v, w) in values.iter_mut().zip(&profile.robot.wires) {
                    *v -= w.offset;
                }
            }
            let start = start
                .as_deref()
                .map(|s| parse_pose(s, "--start"))
                .transpose()?;
            let options = ForwardOptions {
                max_iterations: *max_iterations,
                ..ForwardOptions::default()
            };
            fk(&profile, &values, start.as_ref(), &options, *json)
        }
    }
}

/// Load a profile; warnings about adjusted values go to stderr at once.
fn load(path: &std::path::Path) -> Result<Profile, CliError> {
    let (profile, warnings) =
        Profile::load_with_warnings(path).map_err(|e| CliError::input(e.to_string()))?;
    for w in warnings {
        eprintln!("wirecal: warning: {w}");
    }
    Ok(profile)
}

/// Numbers separated by spaces and/or commas.
pub fn parse_numbers(text: &str, what: &str) -> Result<Vec<f64>, CliError> {
    text.split(|c: char| c.is_whitespace() || c == ',')
        .filter(|t| !t.is_empty())
        .enumerate()
        .map(|(i, t)| match t.parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(v),
            _ => Err(CliError::input(format!(
                "{what}: value {} `{t}` is not a finite number",
                i + 1
            ))),
        })
        .collect()
}

pub fn parse_pose(text: &str, what: &str) -> Result<Pose, CliError> {
    let v = parse_numbers(text, what)?;
    let arr: [f64; 6] = v.as_slice().try_into().map_err(|_| {
        CliError::input(format!(
            "{what}: expected 6 numbers \"x y z rx ry rz\", got {}",
            v.len()
        ))
    })?;
    Ok(Pose::from_array(arr))
}

fn check(profile: &Profile) -> Result<String, CliError> {
    let r = &profile.robot;
    let (lo, hi) = r.anchor_bounds();
    let size = hi - lo;
    let mut out = String::new();
    let _ = writeln!(out, "robot     {}", profile.robot_name);
    let _ = writeln!(out, "label     {}", profile.label);
    let _ = writeln!(out, "wires     {}", r.wire_count());
    let _ = writeln!(
        out,
        "span      {:.3} × {:.3} × {:.3} m (anchor bounding box)",
        size.x, size.y, size.z
    );
    let _ = writeln!(
        out,
        "mass      {} kg, centre of mass [{}, {}, {}] m",
        r.platform.mass,
        r.platform.center_of_mass.x,
        r.platform.center_of_mass.y,
        r.platform.center_of_mass.z
    );
    let radii: Vec<f64> = r.wires.iter().map(|w| w.radius).collect();
    let (rmin, rmax) = radii
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| {
            (a.min(x), b.max(x))
        });
    let _ = writeln!(out, "pulleys   radius {rmin} … {rmax} m");
    if r.wire_count() < 6 {
        let _ = writeln!(
            out,
            "note      fewer than 6 wires: the platform pose cannot be found from cable lengths alone"
        );
    }
    let _ = writeln!(out, "ok");
    Ok(out)
}

#[derive(Serialize)]
struct IkJson<'a> {
    wires: Vec<IkWireJson<'a>>,
}

#[derive(Serialize)]
struct IkWireJson<'a> {
    name: &'a str,
    length: f64,
    free_length: f64,
    wrap: f64,
    swivel: f64,
}

fn ik(profile: &Profile, pose: &Pose, json: bool) -> Result<String, CliError> {
    let r = &profile.robot;
    let ks = model::inverse_kinematics(r, pose)
        .map_err(|e| CliError::input(format!("pose cannot be reached: {e}")))?;
    if json {
        let doc = IkJson {
            wires: r
                .wires
                .iter()
                .zip(&ks)
                .map(|(w, k)| IkWireJson {
                    name: &w.name,
                    length: k.state.length,
                    free_length: k.state.free_length,
                    wrap: k.state.wrap,
                    swivel: k.state.swivel,
                })
                .collect(),
        };
        return Ok(to_json(&doc));
    }
    let width = name_width(profile);
    let mut out = String::new();
    let _ = writeln!(
        out,
        "{:<width$}  {:>12}  {:>12}  {:>9}  {:>9}",
        "wire", "length m", "free m", "wrap °", "swivel °"
    );
    for (w, k) in r.wires.iter().zip(&ks) {
        let _ = writeln!(
            out,
            "{:<width$}  {:>12.6}  {:>12.6}  {:>9.3}  {:>9.3}",
            w.name,
            k.state.length,
            k.state.free_length,
            k.state.wrap.to_degrees(),
            k.state.swivel.to_degrees()
        );
    }
    Ok(out)
}

#[derive(Serialize)]
struct FkJson {
    pose: [f64; 6],
    residuals: Vec<f64>,
    converged: bool,
    iterations: usize,
}

fn fk(
    profile: &Profile,
    lengths: &[f64],
    start: Option<&Pose>,
    options: &ForwardOptions,
    json: bool,
) -> Result<Output, CliError> {
    let r = &profile.robot;
    let sol = model::forward_kinematics(r, lengths, start, options)
        .map_err(|e| CliError::input(e.to_string()))?;
    let out = if json {
        to_json(&FkJson {
            pose: sol.pose.to_array(),
            residuals: sol.residuals.clone(),
            converged: sol.converged,
            iterations: sol.iterations,
        })
    } else {
        let p = sol.pose.to_array();
        let width = name_width(profile);
        let mut out = String::new();
        let _ = writeln!(
            out,
            "pose      x {:.9}  y {:.9}  z {:.9} m",
            p[0], p[1], p[2]
        );
        let _ = writeln!(
            out,
            "rotation  rx {:.9}  ry {:.9}  rz {:.9} rad",
            p[3], p[4], p[5]
        );
        let _ = writeln!(
            out,
            "{} after {} iterations, RMS residual {:.3e} m",
            if sol.converged {
                "converged"
            } else {
                "NOT converged"
            },
            sol.iterations,
            sol.rms_residual()
        );
        let _ = writeln!(out, "{:<width$}  {:>14}", "wire", "residual m");
        for (w, res) in r.wires.iter().zip(&sol.residuals) {
            let _ = writeln!(out, "{:<width$}  {:>14.3e}", w.name, res);
        }
        out
    };
    Ok(if sol.converged {
        Output::from(out)
    } else {
        Output {
            stdout: out,
            code: exit::FAILED,
            note: Some(format!(
                "forward kinematics did not converge in {} iterations",
                sol.iterations
            )),
        }
    })
}

fn name_width(profile: &Profile) -> usize {
    profile
        .robot
        .wires
        .iter()
        .map(|w| w.name.chars().count())
        .max()
        .unwrap_or(4)
        .max(4)
}

fn to_json<T: Serialize>(v: &T) -> String {
    // Serialising plain structs of numbers and strings cannot fail.
    let mut s = serde_json::to_string(v).unwrap_or_default();
    s.push('\n');
    s
}
