//! `ik` and `fk`: the kinematics commands.

use std::fmt::Write as _;
use std::path::PathBuf;

use serde::Serialize;

use super::value::{self, Numbers};
use super::{CliError, Output, check_pose, exit, load, name_width, to_json};
use crate::model::{self, ForwardOptions, Pose};

/// Inverse kinematics: cable length, free length, wrap and swivel per wire at a pose
#[derive(Debug, clap::Args)]
#[command(
    long_about = "Inverse kinematics: cable length, free length, wrap and swivel per wire at \
                  a pose.\n\n\
                  A pose the robot cannot take is bad input (exit code 2): a rotation vector \
                  of more than one turn (2π rad), or a position farther outside the anchors' \
                  bounding box than the box's diagonal."
)]
pub struct IkArgs {
    /// Robot profile (YAML, format wirecal-profile/1)
    #[arg(long)]
    pub profile: PathBuf,
    /// Platform pose "x y z rx ry rz": position in m, rotation vector (axis × angle) in rad
    #[arg(long, allow_hyphen_values = true, value_parser = value::pose)]
    pub pose: Pose,
    /// Measured tensions "t1 … tn" in N (at the winch): also report each cable's unstretched
    /// length (stretch by the profile's `ea`; with `mass_per_length`, the sagging span's,
    /// and its sag)
    #[arg(long, allow_hyphen_values = true, value_parser = value::numbers)]
    pub tensions: Option<Numbers>,
    /// Print JSON in SI units (radians) instead of a table
    #[arg(long)]
    pub json: bool,
}

/// Forward kinematics: the platform pose from measured cable lengths
#[derive(Debug, clap::Args)]
#[command(
    long_about = "Forward kinematics: the platform pose from measured cable lengths, by \
                  Levenberg–Marquardt on the length residuals.\n\n\
                  Converged means the solver settled and the residuals are consistent with \
                  the reading noise: their RMS, each in units of its wire's length_sigma, is \
                  at most 3. Otherwise the pose and residuals are still printed \
                  (\"converged\":false) and the exit code is 1. Cable lengths that are zero, \
                  negative or beyond 1e5 m are bad input (exit code 2), as is a --start pose \
                  the robot cannot take (see ik)."
)]
pub struct FkArgs {
    /// Robot profile (YAML, format wirecal-profile/1)
    #[arg(long)]
    pub profile: PathBuf,
    /// Cable lengths "s1 … sn" in m, one per wire in profile order (encoder offsets
    /// already removed; see --readings)
    #[arg(long, allow_hyphen_values = true, value_parser = value::numbers)]
    pub lengths: Numbers,
    /// The numbers given are encoder readings: subtract each wire's offset first
    #[arg(long)]
    pub readings: bool,
    /// Start pose "x y z rx ry rz" (default: the workspace centre)
    #[arg(long, allow_hyphen_values = true, value_parser = value::pose)]
    pub start: Option<Pose>,
    /// Measured winch tensions "t1 … tn" in N: the lengths are then the cable paid out
    /// (unstretched), stretched by each wire's `ea` and, with `mass_per_length`, hung as a
    /// sagging catenary
    #[arg(long, allow_hyphen_values = true, value_parser = value::numbers)]
    pub tensions: Option<Numbers>,
    /// Give up after this many Levenberg–Marquardt iterations (exit code 1)
    #[arg(long, default_value_t = ForwardOptions::default().max_iterations)]
    pub max_iterations: usize,
    /// Print JSON instead of a table
    #[arg(long)]
    pub json: bool,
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
    #[serde(skip_serializing_if = "Option::is_none")]
    unstretched_length: Option<f64>,
    /// The largest distance between the sagging cable and its chord, m.
    #[serde(skip_serializing_if = "Option::is_none")]
    sag: Option<f64>,
}

pub fn ik(args: &IkArgs) -> Result<Output, CliError> {
    let profile = load(&args.profile)?;
    check_pose(&profile, &args.pose, "--pose")?;
    let tensions = args.tensions.as_ref().map(|t| t.0.as_slice());
    let r = &profile.robot;
    let ks = model::inverse_kinematics(r, &args.pose)
        .map_err(|e| CliError::input(format!("pose cannot be reached: {e}")))?;
    if let Some(t) = tensions {
        if t.len() != r.wire_count() {
            return Err(CliError::input(format!(
                "--tensions: expected {} tensions (one per wire), got {}",
                r.wire_count(),
                t.len()
            )));
        }
        if let Some(i) = t.iter().position(|t| *t < 0.0) {
            return Err(CliError::input(format!(
                "--tensions: tension {} is negative ({}); a cable can only pull",
                i + 1,
                t[i]
            )));
        }
    }
    // Per wire with tensions: the unstretched cable paid out (sag and stretch included) and,
    // for a cable with mass_per_length, its sag.
    let loaded: Vec<(Option<f64>, Option<f64>)> = match tensions {
        None => vec![(None, None); r.wire_count()],
        Some(t) => r
            .wires
            .iter()
            .zip(&ks)
            .enumerate()
            .map(|(i, (w, k))| {
                if w.mass_per_length > 0.0 {
                    let s = model::sagging(w, &args.pose, Some(t[i]), &r.platform.gravity)
                        .map_err(|e| CliError::input(format!("--tensions: {e}")))?;
                    Ok((Some(s.length), Some(s.sag)))
                } else {
                    Ok((Some(w.unstretched_length(k.state.length, t[i])), None))
                }
            })
            .collect::<Result<_, CliError>>()?,
    };
    let unstretched: Vec<Option<f64>> = loaded.iter().map(|l| l.0).collect();
    let sags: Vec<Option<f64>> = loaded.iter().map(|l| l.1).collect();
    if args.json {
        let doc = IkJson {
            wires: r
                .wires
                .iter()
                .zip(&ks)
                .zip(&unstretched)
                .zip(&sags)
                .map(|(((w, k), u), sag)| IkWireJson {
                    name: &w.name,
                    length: k.state.length,
                    free_length: k.state.free_length,
                    wrap: k.state.wrap,
                    swivel: k.state.swivel(w),
                    unstretched_length: *u,
                    sag: *sag,
                })
                .collect(),
        };
        return Ok(to_json(&doc).into());
    }
    let width = name_width(&profile);
    let mut out = String::new();
    let _ = write!(
        out,
        "{:<width$}  {:>12}  {:>12}  {:>9}  {:>9}",
        "wire", "length m", "free m", "wrap °", "swivel °"
    );
    if tensions.is_some() {
        let _ = write!(out, "  {:>14}", "unstretched m");
    }
    let any_sag = sags.iter().any(Option::is_some);
    if any_sag {
        let _ = write!(out, "  {:>9}", "sag m");
    }
    let _ = writeln!(out);
    for (((w, k), u), sag) in r.wires.iter().zip(&ks).zip(&unstretched).zip(&sags) {
        let _ = write!(
            out,
            "{:<width$}  {:>12.6}  {:>12.6}  {:>9.3}  {:>9.3}",
            w.name,
            k.state.length,
            k.state.free_length,
            k.state.wrap.to_degrees(),
            k.state.swivel(w).to_degrees()
        );
        if let Some(u) = u {
            let _ = write!(out, "  {u:>14.6}");
        }
        match sag {
            Some(sag) => {
                let _ = write!(out, "  {sag:>9.4}");
            }
            None if any_sag => {
                let _ = write!(out, "  {:>9}", "-");
            }
            None => {}
        }
        let _ = writeln!(out);
    }
    Ok(out.into())
}

/// Forward kinematics has converged only when its residuals are consistent with the reading
/// noise: their RMS, each in units of its wire's `length_sigma`, at most this.
pub const FK_NOISE_FACTOR: f64 = 3.0;

/// The RMS of the residuals in units of each wire's reading noise (`length_sigma`).
fn noise_rms(profile: &crate::profile::Profile, residuals: &[f64]) -> f64 {
    let n = residuals.len().max(1) as f64;
    let sum: f64 = residuals
        .iter()
        .enumerate()
        .map(|(i, r)| (r / profile.wire_uncertainty(i).length_sigma()).powi(2))
        .sum();
    (sum / n).sqrt()
}

/// Cable lengths must be positive and within what a profile allows (100 km): a zero,
/// negative or absurd length is no reading at all.
fn check_lengths(lengths: &[f64], readings: bool) -> Result<(), CliError> {
    let limit = crate::profile::validate::MAX_LENGTH;
    let what = if readings {
        "less its wire's offset "
    } else {
        ""
    };
    for (i, s) in lengths.iter().enumerate() {
        if *s <= 0.0 || s.is_nan() {
            return Err(CliError::input(format!(
                "--lengths: cable length {} {what}is {s} m: a cable length must be positive",
                i + 1
            )));
        }
        if *s > limit {
            return Err(CliError::input(format!(
                "--lengths: cable length {} {what}is {s:e} m: beyond any robot (at most {limit:e} m)",
                i + 1
            )));
        }
    }
    Ok(())
}

#[derive(Serialize)]
struct FkJson {
    pose: [f64; 6],
    residuals: Vec<f64>,
    converged: bool,
    iterations: usize,
}

pub fn fk(args: &FkArgs) -> Result<Output, CliError> {
    let profile = load(&args.profile)?;
    let mut lengths = args.lengths.0.clone();
    if args.readings {
        if lengths.len() != profile.robot.wire_count() {
            return Err(CliError::input(format!(
                "--lengths: expected {} readings (one per wire), got {}",
                profile.robot.wire_count(),
                lengths.len()
            )));
        }
        for (v, w) in lengths.iter_mut().zip(&profile.robot.wires) {
            *v -= w.offset;
        }
    }
    if lengths.len() == profile.robot.wire_count() {
        check_lengths(&lengths, args.readings)?;
    }
    if let Some(start) = &args.start {
        check_pose(&profile, start, "--start")?;
    }
    let options = ForwardOptions {
        max_iterations: args.max_iterations,
        ..ForwardOptions::default()
    };
    let r = &profile.robot;
    let mut sol = match &args.tensions {
        Some(t) => model::forward_kinematics_under_tension(
            r,
            &lengths,
            &t.0,
            args.start.as_ref(),
            &options,
        ),
        None => model::forward_kinematics(r, &lengths, args.start.as_ref(), &options),
    }
    .map_err(CliError::input)?;
    let solver_converged = sol.converged;
    let noise = noise_rms(&profile, &sol.residuals);
    sol.converged &= noise <= FK_NOISE_FACTOR;
    let out = if args.json {
        to_json(&FkJson {
            pose: sol.pose.to_array(),
            residuals: sol.residuals.clone(),
            converged: sol.converged,
            iterations: sol.iterations,
        })
    } else {
        let p = sol.pose.to_array();
        let width = name_width(&profile);
        let mut out = String::new();
        let _ = writeln!(
            out,
            "pose      x {:.9}  y {:.9}  z {:.9} m",
            p[0], p[1], p[2]
        );
        let _ = writeln!(
            out,
            "rotation  rx {:.6}  ry {:.6}  rz {:.6} °",
            p[3].to_degrees(),
            p[4].to_degrees(),
            p[5].to_degrees()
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
            note: Some(if solver_converged {
                format!(
                    "forward kinematics found no pose that explains these lengths: RMS residual \
                     {:.3e} m is {noise:.1} times the reading noise (length_sigma), more than \
                     {FK_NOISE_FACTOR}; are they this robot's cable lengths?",
                    sol.rms_residual()
                )
            } else {
                format!(
                    "forward kinematics did not converge in {} iterations",
                    sol.iterations
                )
            }),
        }
    })
}
