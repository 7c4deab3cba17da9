//! `plan`: choose calibration poses and write the plan file.

use std::fmt::Write as _;
use std::path::PathBuf;

use serde::Serialize;

use super::{CliError, Output, Progress, check_output, check_pose, load, to_json, value};
use crate::calib::Layout;
use crate::calib::plan::{ClassSigma, PlanError, PlanOptions, plan_with_progress};
use crate::model::Pose;

/// Plan calibration poses: N feasible poses that minimise the predicted uncertainty
#[derive(Debug, clap::Args)]
#[command(
    long_about = "Plan calibration poses: choose N poses from the wrench-feasible workspace \
                  (with a tension margin; only poses whose straight way from the start pose \
                  stays in it, so that each can be jogged to) that minimise the predicted \
                  uncertainty (the \
                  Cramér–Rao bound, D-optimal) of the free parameters, order them into a short \
                  jog path from the start pose, and report the predicted 1σ per parameter \
                  class. The plan file (format wirecal-plan/1, see wirecal-plan(5)) is what \
                  the wizard's jog-and-hold step follows.\n\n\
                  Limits: at most 1000 poses and 100000 candidates, and at most 1 GiB of candidate information factors (fewer candidates when many parameters are free; exit code 2 beyond). \
                  While candidates are drawn, a progress line is shown on stderr when it is \
                  a terminal."
)]
pub struct Args {
    /// Robot profile (YAML, format wirecal-profile/1): nominal geometry, reading noise
    /// (length_sigma) and survey priors
    #[arg(long)]
    pub profile: PathBuf,
    /// Number of poses to plan (at most 1000)
    #[arg(long)]
    pub poses: usize,
    /// Free parameters by class (anchors, attachments, axes, radii, offsets), optionally
    /// per wire: "anchors:w1,w2,offsets"
    #[arg(long, default_value = "anchors,offsets")]
    pub free: String,
    /// 1σ of the external pose measurement, "position_m,orientation_rad"; without it the
    /// poses are unmeasured and the frame must be fixed by anchor_sigma priors
    #[arg(long, allow_hyphen_values = true, value_parser = value::pose_sigma)]
    pub pose_sigma: Option<crate::calib::PoseSigma>,
    /// Take the reading noise (length_sigma per wire) from the noise the robot's last
    /// calibration estimated: a calibrated profile of the same robot (its
    /// `calibration.noise`), or a profile store directory (`wirecal calibrate --store`),
    /// whose newest profile of the robot that recorded one is used
    #[arg(long, value_name = "PROFILE|DIR")]
    pub noise_from: Option<PathBuf>,
    /// Candidate poses drawn from the workspace (at most 100000)
    #[arg(long, default_value_t = 2000)]
    pub candidates: usize,
    /// Largest rotation of a candidate pose, rad
    #[arg(long, default_value_t = 0.3)]
    pub max_angle: f64,
    /// Tension margin, N: every planned pose keeps each tension at least this far inside
    /// its range (default: 5 % of the narrowest wire's range, so that poses hold with
    /// some reserve rather than at a limit)
    #[arg(long)]
    pub margin: Option<f64>,
    /// Start of the jog path "x y z rx ry rz" (default: the workspace centre)
    #[arg(long, allow_hyphen_values = true, value_parser = value::pose)]
    pub start: Option<Pose>,
    /// Seed of the candidate draw
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Write the plan file here (YAML, format wirecal-plan/1)
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Print JSON instead of a table
    #[arg(long)]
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

/// Replace `profile`'s reading noise by the one its robot's last calibration estimated (from
/// a calibrated profile or a store), and say where it came from.
fn take_estimated_noise(
    profile: &mut crate::profile::Profile,
    from: &std::path::Path,
) -> Result<String, CliError> {
    let robot = profile.robot_name.clone();
    let wires = profile.robot.wire_count();
    let (path, sigma) = if from.is_dir() {
        let history = crate::profile::store::history(from, &robot)
            .map_err(|e| CliError::input(format!("--noise-from: {e}")))?;
        history
            .iter()
            .rev()
            .find_map(|h| {
                let p = crate::profile::Profile::load(std::path::Path::new(&h.path)).ok()?;
                (p.robot.wire_count() == wires)
                    .then(|| p.estimated_length_sigma())
                    .flatten()
                    .map(|s| (h.path.clone(), s))
            })
            .ok_or_else(|| {
                CliError::input(format!(
                    "--noise-from {}: no stored profile of {robot} records an estimated reading noise (calibrate with --noise estimated)",
                    from.display()
                ))
            })?
    } else {
        let p = load(from)?;
        if p.robot_name != robot || p.robot.wire_count() != wires {
            return Err(CliError::input(format!(
                "--noise-from {}: a profile of {} with {} wires, not of {robot} with {wires}",
                from.display(),
                p.robot_name,
                p.robot.wire_count()
            )));
        }
        let s = p.estimated_length_sigma().ok_or_else(|| {
            CliError::input(format!(
                "--noise-from {}: its calibration records no estimated reading noise (calibrate with --noise estimated)",
                from.display()
            ))
        })?;
        (from.display().to_string(), s)
    };
    profile.set_length_sigma(&sigma);
    let mm: Vec<String> = sigma.iter().map(|s| format!("{:.3}", s * 1e3)).collect();
    Ok(format!("reading noise from {path}: {} mm", mm.join(", ")))
}

pub fn run(args: &Args) -> Result<Output, CliError> {
    if let Some(out) = &args.out {
        let profile = format!("--profile {}", args.profile.display());
        check_output(
            "--out",
            out,
            &[(profile.as_str(), args.profile.as_path())],
            true,
        )?;
    }
    let mut profile = load(&args.profile)?;
    let noise_note = match &args.noise_from {
        Some(from) => Some(take_estimated_noise(&mut profile, from)?),
        None => None,
    };
    if let Some(start) = &args.start {
        check_pose(&profile, start, "--start")?;
    }
    let layout = Layout::parse(&args.free, &profile.robot)
        .map_err(|e| CliError::input(format!("--free: {e}")))?;
    let options = PlanOptions {
        poses: args.poses,
        candidates: args.candidates.max(args.poses),
        max_angle: args.max_angle,
        margin: args.margin.unwrap_or_else(|| default_margin(&profile)),
        clearance: None,
        pose_sigma: args.pose_sigma.map(|s| (s.position, s.orientation)),
        start: args.start,
        seed: args.seed,
        ..PlanOptions::default()
    };
    // Every planning error is about the request: the profile, the limits, the counts.
    let mut progress = Progress::new("drawing candidate poses");
    let p = plan_with_progress(&profile, &layout, &options, &mut |done, total| {
        progress.update(done, total)
    })
    .map_err(|e: PlanError| CliError::input(e.to_string()))?;
    drop(progress);
    if let Some(out) = &args.out {
        p.to_file()
            .save(out)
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
            "pose", "x m", "y m", "z m", "rx °", "ry °", "rz °", "min T N"
        );
        for q in &p.poses {
            let a = q.pose.to_array();
            let tmin = q.tensions.iter().cloned().fold(f64::INFINITY, f64::min);
            let _ = writeln!(
                s,
                "{:<5} {:>8.3} {:>8.3} {:>8.3} {:>8.2} {:>8.2} {:>8.2}  {:>10.1}",
                q.id,
                a[0],
                a[1],
                a[2],
                a[3].to_degrees(),
                a[4].to_degrees(),
                a[5].to_degrees(),
                tmin
            );
        }
        if let Some(note) = &noise_note {
            let _ = writeln!(s, "{note}");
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
        if let Some(out) = &args.out {
            let _ = writeln!(s, "wrote {}", out.display());
        }
        s
    };
    Ok(Output::from(stdout))
}

/// 5 % of the narrowest wire's tension range.
fn default_margin(profile: &crate::profile::Profile) -> f64 {
    let narrowest = profile
        .robot
        .wires
        .iter()
        .map(|w| w.tension.max - w.tension.min)
        .fold(f64::INFINITY, f64::min);
    if narrowest.is_finite() {
        0.05 * narrowest
    } else {
        0.0
    }
}
