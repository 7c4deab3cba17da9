//! `profile diff`, `profile history`, `profile store`.

use std::fmt::Write as _;
use std::path::PathBuf;

use clap::Subcommand;

use super::{CliError, Output, exit, load, to_json};
use crate::profile::diff::{Diff, diff};
use crate::profile::store::{history, store};

/// The profile store: diff two profiles, list a robot's reconfigurations, store one
#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(subcommand)]
    pub action: Action,
}

#[derive(Debug, Subcommand)]
pub enum Action {
    /// Per-wire changes from profile A to B, in mm and mrad, with their σ and significance
    Diff {
        a: PathBuf,
        b: PathBuf,
        /// Print JSON instead of a table
        #[arg(long)]
        json: bool,
    },
    /// A robot's reconfigurations over time, from the profile store
    History {
        robot: String,
        /// The store's directory
        #[arg(long, default_value = "profiles")]
        root: PathBuf,
        /// Print JSON instead of a table
        #[arg(long)]
        json: bool,
    },
    /// Keep a profile in the store as <robot>/<UTC time>-<label>.yaml (never overwritten)
    Store {
        profile: PathBuf,
        /// The store's directory
        #[arg(long, default_value = "profiles")]
        root: PathBuf,
    },
}

pub fn run(args: &Args) -> Result<Output, CliError> {
    match &args.action {
        Action::Diff { a, b, json } => {
            let (pa, pb) = (load(a)?, load(b)?);
            let d = diff(&pa, &pb);
            Ok(Output {
                stdout: if *json { to_json(&d) } else { diff_table(&d) },
                code: exit::SUCCESS,
                note: d.warning.as_ref().map(|w| format!("warning: {w}")),
            })
        }
        Action::History { robot, root, json } => {
            let entries = history(root, robot).map_err(CliError::input)?;
            if *json {
                return Ok(to_json(&entries).into());
            }
            let mut out = String::new();
            let _ = writeln!(
                out,
                "{:<22} {:<24} {:<26} {:>8} {:>12}",
                "created", "label", "stages", "samples", "residual m"
            );
            for e in &entries {
                let _ = writeln!(
                    out,
                    "{:<22} {:<24} {:<26} {:>8} {:>12}",
                    e.created.as_deref().unwrap_or("—"),
                    e.label,
                    if e.stages.is_empty() {
                        "—".to_owned()
                    } else {
                        e.stages.join(",")
                    },
                    e.samples_used
                        .map(|n| n.to_string())
                        .unwrap_or_else(|| "—".into()),
                    e.residual_rms
                        .map(|r| format!("{r:.3e}"))
                        .unwrap_or_else(|| "—".into())
                );
                let _ = writeln!(out, "    {}", e.path);
            }
            Ok(out.into())
        }
        Action::Store { profile, root } => {
            let p = load(profile)?;
            let path =
                store(&p, root, std::time::SystemTime::now(), None).map_err(CliError::input)?;
            Ok(format!("{}\n", path.display()).into())
        }
    }
}

/// Changes in mm (lengths) and mrad (the axis), with the combined σ and a mark for changes
/// beyond 3σ.
fn diff_table(d: &Diff) -> String {
    let mut out = String::new();
    if d.changes.is_empty() && d.added.is_empty() && d.removed.is_empty() {
        out.push_str("no differences\n");
        return out;
    }
    let _ = writeln!(
        out,
        "{:<8} {:<13} {:>12} {:>10} {:>13}",
        "wire", "parameter", "change", "±1σ", "significant"
    );
    for c in &d.changes {
        let (scale, unit) = if c.parameter == "axis" {
            (1e3, "mrad")
        } else {
            (1e3, "mm")
        };
        let sigma = c
            .sigma
            .map(|s| format!("{:.2}", s * scale))
            .unwrap_or_else(|| "—".into());
        let significant = match c.significant {
            Some(true) => "yes",
            Some(false) => "no",
            None => "unknown",
        };
        let _ = writeln!(
            out,
            "{:<8} {:<13} {:>7.2} {:<4} {:>10} {:>13}",
            c.wire,
            c.parameter,
            c.change * scale,
            unit,
            sigma,
            significant
        );
    }
    for w in &d.removed {
        let _ = writeln!(out, "{w:<8} removed");
    }
    for w in &d.added {
        let _ = writeln!(out, "{w:<8} added");
    }
    out
}
