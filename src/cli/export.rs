//! `export`: write a profile into the winch controllers.

use std::fmt::Write as _;
use std::path::PathBuf;

use serde::Serialize;

use super::{CliError, Output, exit, load, to_json};
use crate::export::{Outcome, WinchPlan, apply, plan};
use crate::link::{Link, LinkConfig, PortSpec, SerialConfig, pipe_pair};
use crate::sim::{Scenario, SimRig, SimServer};

/// Write a profile into the winch controllers: SET what differs, SAVE, read back, verify
#[derive(Debug, clap::Args)]
#[command(
    long_about = "Write a profile into the winch controllers. Each controller \
    (wire i of the profile at address i+1) keeps its wire's encoder offset, pulley anchor, \
    axis and radius, attachment and tension limits. wirecal reads what every controller \
    holds, writes what differs, saves it, reads it back and verifies. --dry-run only shows \
    what would change. A failure part-way says which controllers hold the new values and \
    which the old; running the command again finishes the job.",
    group(clap::ArgGroup::new("rig").required(true).args(["ports", "sim"]))
)]
pub struct Args {
    /// The profile to export
    pub profile: PathBuf,
    /// Serial port(s) of the controllers
    #[arg(long = "port", value_name = "DEV")]
    pub ports: Vec<PathBuf>,
    /// Baud rate of the serial ports
    #[arg(long, default_value_t = 115_200)]
    pub baud: u32,
    /// Export to a simulated rig instead (a scenario file, see `wirecal sim`)
    #[arg(long, value_name = "SCENARIO")]
    pub sim: Option<PathBuf>,
    /// Show what would change; write nothing
    #[arg(long)]
    pub dry_run: bool,
    /// Print JSON instead of a table
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
struct Json<'a> {
    plan: &'a [WinchPlan],
    dry_run: bool,
    outcome: Option<&'a Outcome>,
}

pub fn run(args: &Args) -> Result<Output, CliError> {
    let dry_run = args.dry_run;
    let profile = load(&args.profile)?;
    // The simulated rig lives as long as this command.
    let mut _server = None;
    let specs = match &args.sim {
        Some(path) => {
            let scenario = Scenario::load(path).map_err(CliError::input)?;
            let (host, rig) = pipe_pair();
            _server = Some(SimServer::spawn(SimRig::new(&scenario), rig));
            vec![PortSpec::Transport(Box::new(host))]
        }
        None => args
            .ports
            .iter()
            .map(|p| PortSpec::Serial(SerialConfig::new(p.display().to_string(), args.baud)))
            .collect(),
    };
    let link = Link::open(specs, LinkConfig::default(), None)
        .map_err(|e| CliError::failed(format!("cannot open the link: {e}")))?;
    let handle = link.handle();
    let plans = plan(&handle, &profile).map_err(|e| {
        CliError::failed(format!(
            "cannot read the controllers: {e}; nothing was written"
        ))
    })?;
    let outcome = (!dry_run).then(|| apply(&handle, &plans));
    let text = if args.json {
        to_json(&Json {
            plan: &plans,
            dry_run,
            outcome: outcome.as_ref(),
        })
    } else {
        table(&plans, dry_run, outcome.as_ref())
    };
    let (code, note) = match &outcome {
        Some(o) if !o.complete() => {
            let (wire, why) = o.failed.clone().unwrap_or_default();
            (
                exit::FAILED,
                Some(format!(
                    "export stopped at {wire}: {why}. New values saved on: {}. Old values still on: {}. Run the command again to finish.",
                    list(&o.updated),
                    list(&[vec![wire.clone()], o.not_reached.clone()].concat())
                )),
            )
        }
        _ => (exit::SUCCESS, None),
    };
    Ok(Output {
        stdout: text,
        code,
        note,
    })
}

fn list(v: &[String]) -> String {
    if v.is_empty() {
        "none".into()
    } else {
        v.join(", ")
    }
}

fn table(plans: &[WinchPlan], dry_run: bool, outcome: Option<&Outcome>) -> String {
    let mut out = String::new();
    for p in plans {
        if p.changes.is_empty() {
            let _ = writeln!(out, "{} (controller {}): up to date", p.wire, p.node);
            continue;
        }
        let _ = writeln!(out, "{} (controller {}):", p.wire, p.node);
        for c in &p.changes {
            let _ = writeln!(
                out,
                "    {:<16} {:>16} -> {:<16}",
                c.key,
                format!("{}", c.current),
                format!("{}", c.target)
            );
        }
    }
    match outcome {
        None if dry_run => {
            let n: usize = plans.iter().map(|p| p.changes.len()).sum();
            let _ = writeln!(out, "dry run: {n} values would change; nothing was written");
        }
        Some(o) if o.complete() => {
            let _ = writeln!(
                out,
                "exported: {} updated and verified, {} already up to date",
                o.updated.len(),
                o.unchanged.len()
            );
        }
        _ => {}
    }
    out
}
