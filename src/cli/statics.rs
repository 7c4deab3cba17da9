//! `tension` and `workspace`: the statics commands.

use std::fmt::Write as _;
use std::path::PathBuf;

use nalgebra::{Vector3, Vector6};
use serde::Serialize;

use super::{CliError, Output, Progress, check_pose, load, name_width, to_json, value};
use crate::model::statics::{
    Distribution, Method, StaticsError, TensionSolver, platform_wrench, sagging_distribution,
};
use crate::model::workspace::{GridOptions, nothing_feasible_message, sample_grid_with_progress};
use crate::model::{Pose, inverse_kinematics, jacobian};

/// Tension distribution: the tensions that hold the platform at a pose, and their margins
#[derive(Debug, clap::Args)]
#[command(
    long_about = "Tension distribution: the wire tensions that hold the platform at a pose \
                  against its weight (mass, centre of mass and gravity from the profile) \
                  plus an optional external wrench, inside every wire's tension range and \
                  as close as possible to the middle of the ranges. The closed-form method \
                  answers when it stays inside the limits, an exact QP otherwise.\n\n\
                  A pose outside the wrench-feasible workspace is an error (exit code 2), \
                  never a wrong tension set, and so is a pose the robot cannot take (a \
                  rotation of more than one turn, a position farther outside the anchors' \
                  bounding box than its diagonal). `--json` prints \
                  {\"tensions\":[…],\"feasible\":true,\"margins\":[…],\"method\":…,\"wrench\":[…]}.\n\n\
                  With wires whose profile gives `mass_per_length` the cables' own weight \
                  is held too: each span hangs as a catenary, the tensions (and their \
                  limits) are at the winch, and `platform_tensions` (a table column) gives \
                  each wire's tension where it meets the platform."
)]
pub struct TensionArgs {
    /// Robot profile (YAML, format wirecal-profile/1)
    #[arg(long)]
    pub profile: PathBuf,
    /// Platform pose "x y z rx ry rz": position in m, rotation vector (axis × angle) in rad
    #[arg(long, allow_hyphen_values = true, value_parser = value::pose)]
    pub pose: Pose,
    /// External wrench on the platform "fx fy fz mx my mz" (N, N·m about the platform
    /// origin, world frame), added to the weight
    #[arg(long, allow_hyphen_values = true, value_parser = value::wrench)]
    pub wrench: Option<Vector6<f64>>,
    /// Print JSON instead of a table
    #[arg(long)]
    pub json: bool,
}

/// Wrench-feasible workspace: bounding box, volume and feasible share, top and side views
#[derive(Debug, clap::Args)]
#[command(
    long_about = "Sample the wrench-feasible workspace over a grid of platform positions at \
                  a fixed orientation: a position belongs to it when tensions inside every \
                  wire's range less the margin hold the platform's weight and every platform \
                  point stays clear of its pulley's swivel axis and circle. Reports the \
                  feasible bounding box, the estimated volume and the feasible share of the \
                  sampled region, and draws a top and a side view. A progress line is shown \
                  on stderr when it is a terminal."
)]
pub struct WorkspaceArgs {
    /// Robot profile (YAML, format wirecal-profile/1)
    #[arg(long)]
    pub profile: PathBuf,
    /// Tension margin, N: every tension at least this far inside its range
    #[arg(long, default_value_t = 0.0)]
    pub margin: f64,
    /// Grid cells along the longest side of the anchors' bounding box (at most 200)
    #[arg(long, default_value_t = 24)]
    pub cells: usize,
    /// Platform orientation "rx ry rz" (rotation vector, rad)
    #[arg(long, default_value = "0 0 0", allow_hyphen_values = true, value_parser = value::orientation)]
    pub orientation: Vector3<f64>,
    /// Least distance of platform points from pulley axes and circles, m (default 2 % of
    /// the anchors' bounding-box diagonal)
    #[arg(long)]
    pub clearance: Option<f64>,
    /// Print JSON instead of the summary and views
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
struct TensionJson {
    tensions: Vec<f64>,
    feasible: bool,
    /// Per wire: distance to the nearer limit, N.
    margins: Vec<f64>,
    method: Method,
    wrench: [f64; 6],
    /// With sagging cables: the tension at the platform end of each wire, N (`tensions` are
    /// at the winch).
    #[serde(skip_serializing_if = "Option::is_none")]
    platform_tensions: Option<Vec<f64>>,
}

pub fn tension(args: &TensionArgs) -> Result<Output, CliError> {
    let profile = load(&args.profile)?;
    let pose = &args.pose;
    check_pose(&profile, pose, "--pose")?;
    let r = &profile.robot;
    let ks = inverse_kinematics(r, pose)
        .map_err(|e| CliError::input(format!("pose cannot be reached: {e}")))?;
    let j = jacobian(&ks);
    let wrench = platform_wrench(r, pose, args.wrench.as_ref());
    // With sagging cables the platform feels the spans' end forces, not the winch tensions.
    let sags = r.wires.iter().any(|w| w.mass_per_length > 0.0);
    let limits: Vec<_> = r.wires.iter().map(|w| w.tension).collect();
    let solved = if sags {
        sagging_distribution(r, pose, &wrench, &limits).map(|s| {
            (
                Distribution {
                    tensions: s.winch,
                    method: s.method,
                },
                Some(s.platform),
            )
        })
    } else {
        TensionSolver::new(r)
            .and_then(|mut solver| solver.solve(&j, &wrench))
            .map(|d| (d, None))
    };
    let (d, platform) = match solved {
        Ok(d) => d,
        Err(e @ StaticsError::Infeasible { .. }) => {
            return Err(CliError::input(format!(
                "pose {}: {e}; the weight is {:.1} N ({} kg)",
                format_pose(pose),
                r.platform.mass * r.platform.gravity.norm(),
                r.platform.mass
            )));
        }
        Err(e) => return Err(CliError::input(e)),
    };
    let margins: Vec<f64> = d
        .tensions
        .iter()
        .zip(&r.wires)
        .map(|(t, w)| (t - w.tension.min).min(w.tension.max - t))
        .collect();
    if args.json {
        let mut w = [0.0; 6];
        w.copy_from_slice(wrench.as_slice());
        return Ok(to_json(&TensionJson {
            tensions: d.tensions,
            feasible: true,
            margins,
            method: d.method,
            wrench: w,
            platform_tensions: platform,
        })
        .into());
    }
    let width = name_width(&profile);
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
    let _ = write!(
        out,
        "{:<width$}  {:>12}  {:>10}  {:>10}  {:>10}",
        "wire", "tension N", "min N", "max N", "margin N"
    );
    if platform.is_some() {
        let _ = write!(out, "  {:>12}", "platform N");
    }
    let _ = writeln!(out);
    for (i, ((w, t), m)) in r.wires.iter().zip(&d.tensions).zip(&margins).enumerate() {
        let _ = write!(
            out,
            "{:<width$}  {:>12.3}  {:>10.1}  {:>10.1}  {:>10.3}",
            w.name, t, w.tension.min, w.tension.max, m
        );
        if let Some(p) = &platform {
            let _ = write!(out, "  {:>12.3}", p[i]);
        }
        let _ = writeln!(out);
    }
    if platform.is_some() {
        let _ = writeln!(
            out,
            "tension at the winch (what it measures, within its limits) and at the platform: \
             the sagging spans carry their own weight"
        );
    }
    Ok(out.into())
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

pub fn workspace(args: &WorkspaceArgs) -> Result<Output, CliError> {
    let profile = load(&args.profile)?;
    let options = GridOptions {
        region: None,
        cells: args.cells,
        orientation: args.orientation,
        margin: args.margin,
        clearance: args.clearance,
    };
    let r = &profile.robot;
    let mut progress = Progress::new("sampling the workspace, layer");
    let ws =
        sample_grid_with_progress(r, &options, &mut |done, total| progress.update(done, total))
            .map_err(CliError::input)?;
    drop(progress);
    if ws.feasible_count() == 0 {
        return Err(CliError::input(nothing_feasible_message(
            r,
            options.margin,
            ws.feasible.len(),
        )));
    }
    if args.json {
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
        })
        .into());
    }
    Ok(ws.summary().into())
}
