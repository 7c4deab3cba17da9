//! `tension` and `workspace`: the statics commands.

use std::fmt::Write as _;

use nalgebra::{Vector3, Vector6};
use serde::Serialize;

use super::{CliError, name_width, to_json};
use crate::model::statics::{Method, StaticsError, TensionSolver, platform_wrench};
use crate::model::workspace::{GridOptions, nothing_feasible_message, sample_grid};
use crate::model::{Pose, inverse_kinematics, jacobian};
use crate::profile::Profile;

#[derive(Serialize)]
struct TensionJson {
    tensions: Vec<f64>,
    feasible: bool,
    /// Per wire: distance to the nearer limit, N.
    margins: Vec<f64>,
    method: Method,
    wrench: [f64; 6],
}

pub(super) fn tension(
    profile: &Profile,
    pose: &Pose,
    external: Option<&Vector6<f64>>,
    json: bool,
) -> Result<String, CliError> {
    let r = &profile.robot;
    let ks = inverse_kinematics(r, pose)
        .map_err(|e| CliError::input(format!("pose cannot be reached: {e}")))?;
    let j = jacobian(&ks);
    let wrench = platform_wrench(r, pose, external);
    let mut solver = TensionSolver::new(r).map_err(|e| CliError::input(e.to_string()))?;
    let d = match solver.solve(&j, &wrench) {
        Ok(d) => d,
        Err(e @ StaticsError::Infeasible { .. }) => {
            return Err(CliError::input(format!(
                "pose {}: {e}; the weight is {:.1} N ({} kg)",
                format_pose(pose),
                r.platform.mass * r.platform.gravity.norm(),
                r.platform.mass
            )));
        }
        Err(e) => return Err(CliError::input(e.to_string())),
    };
    let margins: Vec<f64> = d
        .tensions
        .iter()
        .zip(&r.wires)
        .map(|(t, w)| (t - w.tension.min).min(w.tension.max - t))
        .collect();
    if json {
        let mut w = [0.0; 6];
        w.copy_from_slice(wrench.as_slice());
        return Ok(to_json(&TensionJson {
            tensions: d.tensions,
            feasible: true,
            margins,
            method: d.method,
            wrench: w,
        }));
    }
    let width = name_width(profile);
    let mut out = String::new();
    let _ = writeln!(
        out,
        "wrench    f [{:.3}, {:.3}, {:.3}] N  m [{:.3}, {:.3}, {:.3}] N·m",
        wrench[0], wrench[1], wrench[2], wrench[3], wrench[4], wrench[5]
    );
    let _ = writeln!(
        out,
        "method    {}",
        match d.method {
            Method::ClosedForm => "closed form",
            Method::ImprovedClosedForm => "improved closed form",
            Method::Qp => "QP (closed form left the limits)",
        }
    );
    let _ = writeln!(
        out,
        "{:<width$}  {:>12}  {:>10}  {:>10}  {:>10}",
        "wire", "tension N", "min N", "max N", "margin N"
    );
    for ((w, t), m) in r.wires.iter().zip(&d.tensions).zip(&margins) {
        let _ = writeln!(
            out,
            "{:<width$}  {:>12.3}  {:>10.1}  {:>10.1}  {:>10.3}",
            w.name, t, w.tension.min, w.tension.max, m
        );
    }
    Ok(out)
}

fn format_pose(p: &Pose) -> String {
    let a = p.to_array();
    format!(
        "[{:.3}, {:.3}, {:.3}, {:.3}, {:.3}, {:.3}]",
        a[0], a[1], a[2], a[3], a[4], a[5]
    )
}

#[derive(Serialize)]
struct WorkspaceJson {
    bounding_box: Option<[[f64; 3]; 2]>,
    volume: f64,
    feasible_share: f64,
    feasible_cells: usize,
    cells: usize,
    dims: [usize; 3],
    region: [[f64; 3]; 2],
    tension_margin: f64,
    clearance: f64,
}

fn arr(v: &Vector3<f64>) -> [f64; 3] {
    [v.x, v.y, v.z]
}

pub(super) fn workspace(
    profile: &Profile,
    options: &GridOptions,
    json: bool,
) -> Result<String, CliError> {
    let r = &profile.robot;
    let ws = sample_grid(r, options).map_err(|e| CliError::input(e.to_string()))?;
    if ws.feasible_count() == 0 {
        return Err(CliError::input(nothing_feasible_message(
            r,
            options.margin,
            ws.feasible.len(),
        )));
    }
    if json {
        return Ok(to_json(&WorkspaceJson {
            bounding_box: ws.bounding_box().map(|(a, b)| [arr(&a), arr(&b)]),
            volume: ws.volume(),
            feasible_share: ws.share(),
            feasible_cells: ws.feasible_count(),
            cells: ws.feasible.len(),
            dims: ws.dims,
            region: [arr(&ws.region.0), arr(&ws.region.1)],
            tension_margin: ws.margin,
            clearance: ws.clearance,
        }));
    }
    Ok(ws.summary())
}
