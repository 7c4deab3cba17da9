//! `plan`: choose calibration poses and write the plan file.

use std::fmt::Write as _;
use std::path::Path;

use serde::Serialize;

use super::{CliError, Output, load, parse_numbers, parse_pose, to_json};
use crate::calib::Layout;
use crate::calib::plan::{ClassSigma, PlanError, PlanOptions, plan};

pub struct Args<'a> {
    pub profile: &'a Path,
    pub poses: usize,
    pub free: &'a str,
    pub pose_sigma: Option<&'a str>,
    pub candidates: usize,
    pub max_angle: f64,
    pub margin: f64,
    pub start: Option<&'a str>,
    pub seed: u64,
    pub out: Option<&'a Path>,
    pub json: bool,
}

#[derive(Serialize)]
struct PoseJson<'a> {
    id: &'a str,
    pose: [f64; 6],
    tensions: &'a [f64],
}

#[derive(Serialize)]
struct Json<'a> {
    poses: Vec<PoseJson<'a>>,
    predicted_sigma: &'a [ClassSigma],
    path_length: f64,
    candidates: usize,
}

pub fn run(args: &Args) -> Result<Output, CliError> {
    let profile = load(args.profile)?;
    let layout = Layout::parse(args.free, &profile.robot)
        .map_err(|e| CliError::input(format!("--free: {e}")))?;
    let pose_sigma = match args.pose_sigma {
        None => None,
        Some(text) => match parse_numbers(text, "--pose-sigma")?.as_slice() {
            [p, o] if *p > 0.0 && *o > 0.0 => Some((*p, *o)),
            _ => {
                return Err(CliError::input(
                    "--pose-sigma: give two positive numbers \"position_m,orientation_rad\"",
                ));
            }
        },
    };
    let start = args.start.map(|s| parse_pose(s, "--start")).transpose()?;
    let options = PlanOptions {
        poses: args.poses,
        candidates: args.candidates.max(args.poses),
        max_angle: args.max_angle,
        margin: args.margin,
        clearance: None,
        pose_sigma,
        start,
        seed: args.seed,
        ..PlanOptions::default()
    };
    // Every planning error is about the request: the profile, the limits, the counts.
    let p =
        plan(&profile, &layout, &options).map_err(|e: PlanError| CliError::input(e.to_string()))?;
    if let Some(out) = args.out {
        p.save(out)
            .map_err(|e| CliError::input(format!("{}: {e}", out.display())))?;
    }
    let stdout = if args.json {
        to_json(&Json {
            poses: p
                .poses
                .iter()
                .map(|q| PoseJson {
                    id: &q.id,
                    pose: q.pose.to_array(),
                    tensions: &q.tensions,
                })
                .collect(),
            predicted_sigma: &p.classes,
            path_length: p.path_length,
            candidates: p.candidates,
        })
    } else {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "{} poses from {} feasible candidates, jog path {:.3} m (free: {})",
            p.poses.len(),
            p.candidates,
            p.path_length,
            p.free
        );
        let _ = writeln!(
            s,
            "{:<5} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8}  {:>10}",
            "pose", "x m", "y m", "z m", "rx", "ry", "rz", "min T N"
        );
        for q in &p.poses {
            let a = q.pose.to_array();
            let tmin = q.tensions.iter().cloned().fold(f64::INFINITY, f64::min);
            let _ = writeln!(
                s,
                "{:<5} {:>8.3} {:>8.3} {:>8.3} {:>8.3} {:>8.3} {:>8.3}  {:>10.1}",
                q.id, a[0], a[1], a[2], a[3], a[4], a[5], tmin
            );
        }
        let _ = writeln!(s, "predicted 1σ (Cramér–Rao bound)");
        for c in &p.classes {
            let _ = writeln!(
                s,
                "  {:<12} rms {:.3e} {}  max {:.3e} {}",
                c.class.name(),
                c.rms,
                c.unit,
                c.max,
                c.unit
            );
        }
        if let Some(out) = args.out {
            let _ = writeln!(s, "wrote {}", out.display());
        }
        s
    };
    Ok(Output::from(stdout))
}
