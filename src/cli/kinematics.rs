//! `check`, `ik` and `fk`: the kinematics commands.

use std::fmt::Write as _;

use serde::Serialize;

use super::{CliError, Output, exit, name_width, to_json};
use crate::model::{self, ForwardOptions, Pose};
use crate::profile::Profile;

pub(super) fn check(profile: &Profile) -> Result<String, CliError> {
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
    #[serde(skip_serializing_if = "Option::is_none")]
    unstretched_length: Option<f64>,
}

pub(super) fn ik(
    profile: &Profile,
    pose: &Pose,
    tensions: Option<&[f64]>,
    json: bool,
) -> Result<String, CliError> {
    let r = &profile.robot;
    let ks = model::inverse_kinematics(r, pose)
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
    let unstretched: Vec<Option<f64>> = r
        .wires
        .iter()
        .zip(&ks)
        .enumerate()
        .map(|(i, (w, k))| tensions.map(|t| w.unstretched_length(k.state.length, t[i])))
        .collect();
    if json {
        let doc = IkJson {
            wires: r
                .wires
                .iter()
                .zip(&ks)
                .zip(&unstretched)
                .map(|((w, k), u)| IkWireJson {
                    name: &w.name,
                    length: k.state.length,
                    free_length: k.state.free_length,
                    wrap: k.state.wrap,
                    swivel: k.state.swivel(w),
                    unstretched_length: *u,
                })
                .collect(),
        };
        return Ok(to_json(&doc));
    }
    let width = name_width(profile);
    let mut out = String::new();
    let _ = write!(
        out,
        "{:<width$}  {:>12}  {:>12}  {:>9}  {:>9}",
        "wire", "length m", "free m", "wrap °", "swivel °"
    );
    if tensions.is_some() {
        let _ = write!(out, "  {:>14}", "unstretched m");
    }
    let _ = writeln!(out);
    for ((w, k), u) in r.wires.iter().zip(&ks).zip(&unstretched) {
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
        let _ = writeln!(out);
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

pub(super) fn fk(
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
