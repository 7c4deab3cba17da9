//! `check`: validate a robot profile and summarise it.

use std::fmt::Write as _;
use std::path::PathBuf;

use super::{CliError, Output, load};

/// Validate a robot profile and print a summary (wires, span, mass)
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Robot profile (YAML, format wirecal-profile/1)
    pub profile: PathBuf,
}

pub fn run(args: &Args) -> Result<Output, CliError> {
    let profile = load(&args.profile)?;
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
    Ok(out.into())
}
