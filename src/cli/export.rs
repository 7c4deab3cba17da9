//! `export`: write a profile into the winch controllers.

use std::fmt::Write as _;
use std::io::IsTerminal as _;
use std::path::PathBuf;
use std::time::SystemTime;

use serde::Serialize;

use super::{CliError, Output, exit, load, to_json};
use crate::export::{
    Backup, ExportError, Outcome, WinchPlan, apply, backup_mismatches, latest_backup, load_backup,
    plan_from, read_controller, read_rig, restore_plan, rig_mismatches, robot_word, write_backup,
};
use crate::link::protocol::Address;
use crate::link::{Link, LinkConfig, PortSpec, SerialConfig, pipe_pair};
use crate::rig::Rig;
use crate::sim::{Scenario, SimRig, SimServer};

/// Write a profile into the winch controllers: check the rig, back up, SET what differs, SAVE, verify
#[derive(Debug, clap::Args)]
#[command(
    long_about = "Write a profile into the winch controllers. Each controller \
    (wire i of the profile at address i+1) keeps its wire's encoder offset, pulley anchor, \
    axis and radius, attachment and tension limits, and the robot's and the wire's name. \
    First wirecal establishes that the controllers belong to the profile's robot: the robot \
    and wire names they keep, a winch beyond the profile's last wire, and a serial number \
    other than at the last export are refused (exit 2) with what differs, writing nothing; \
    --force ROBOT, naming the profile's robot, is the only way past it. Then it saves what \
    the controllers hold as <store>/<robot>/controllers/<UTC time>.yaml (fsync'd before the \
    first SET), shows what will change and asks y/n when stdin is a terminal (--yes skips \
    the question), writes what differs, saves it, reads it back and verifies. --dry-run only \
    shows what would change. --restore BACKUP writes a backup file back the same way. A \
    failure part-way says which controllers hold the new values and which the old; running \
    the command again finishes the job.",
    group(clap::ArgGroup::new("backend").required(true).args(["ports", "rig", "sim"]))
)]
pub struct Args {
    /// The profile to export
    #[arg(required_unless_present = "restore", conflicts_with = "restore")]
    pub profile: Option<PathBuf>,
    /// Write a controller backup (from <store>/<robot>/controllers/) back instead
    #[arg(long, value_name = "BACKUP")]
    pub restore: Option<PathBuf>,
    /// Serial port(s) of the controllers
    #[arg(long = "port", value_name = "DEV")]
    pub ports: Vec<PathBuf>,
    /// Baud rate of the serial ports
    #[arg(long, default_value_t = 115_200)]
    pub baud: u32,
    /// The rig file (wirecal-rig(5)): which drive moves which wire (ODrive or wirecal
    /// controllers); a drive keeps only what it can (an ODrive: the tension limit as its
    /// current limit)
    #[arg(long, value_name = "RIG")]
    pub rig: Option<PathBuf>,
    /// Export to a simulated rig instead (a scenario file, see `wirecal sim`)
    #[arg(long, value_name = "SCENARIO")]
    pub sim: Option<PathBuf>,
    /// The profile store, where the controller backups are kept
    #[arg(long, value_name = "DIR", default_value = "profiles")]
    pub store: PathBuf,
    /// Write although the controllers do not match; give the robot's name to confirm
    #[arg(long, value_name = "ROBOT")]
    pub force: Option<String>,
    /// Write without asking, even when stdin is a terminal
    #[arg(long)]
    pub yes: bool,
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
    backup: Option<String>,
    forced: &'a [String],
    outcome: Option<&'a Outcome>,
}

/// What is to be written and onto which rig: a profile, or a backup to restore.
enum Job {
    Export(Box<crate::profile::Profile>),
    Restore(Backup),
}

impl Job {
    fn robot(&self) -> &str {
        match self {
            Job::Export(p) => &p.robot_name,
            Job::Restore(b) => &b.robot,
        }
    }
}

/// The wires of a backup in node order (node i + 1 is wire i), for finding them in a rig file.
fn backup_wires(b: &Backup, rig: &std::path::Path) -> Result<Vec<String>, CliError> {
    let mut controllers: Vec<_> = b.controllers.iter().collect();
    controllers.sort_by_key(|c| c.node);
    controllers
        .iter()
        .enumerate()
        .map(|(i, c)| match &c.wire {
            Some(w) if usize::from(c.node) == i + 1 => Ok(w.clone()),
            _ => Err(CliError::input(format!(
                "--rig {}: the backup does not name the wire of controller {}; restore it with --port",
                rig.display(),
                c.node
            ))),
        })
        .collect()
}

pub fn run(args: &Args) -> Result<Output, CliError> {
    let dry_run = args.dry_run;
    let job = match (&args.profile, &args.restore) {
        (_, Some(path)) => Job::Restore(load_backup(path).map_err(CliError::input)?),
        (Some(path), None) => Job::Export(Box::new(load(path)?)),
        (None, None) => return Err(CliError::input("give a profile, or --restore BACKUP")),
    };
    if let Job::Export(p) = &job {
        robot_word(&p.robot_name).map_err(CliError::input)?;
    }
    if let Some(robot) = args.force.as_deref().filter(|r| *r != job.robot()) {
        return Err(CliError::input(format!(
            "--force {robot}: the {} is for robot `{}`; --force must name it",
            if matches!(job, Job::Export(_)) {
                "profile"
            } else {
                "backup"
            },
            job.robot()
        )));
    }
    // The simulated rig lives as long as this command.
    let mut _server = None;
    let mut config = LinkConfig::default();
    let specs = match &args.sim {
        Some(path) => {
            let scenario = Scenario::load(path).map_err(CliError::input)?;
            let (host, rig) = pipe_pair();
            _server = Some(SimServer::spawn(SimRig::new(&scenario), rig));
            vec![PortSpec::Transport(Box::new(host))]
        }
        None => match &args.rig {
            Some(path) => {
                let rig = Rig::load(path).map_err(CliError::input)?;
                config = rig.link_config(config);
                match &job {
                    Job::Export(p) => rig.link_ports_for(p, false),
                    Job::Restore(b) => {
                        let wires = backup_wires(b, path)?;
                        let names: Vec<&str> = wires.iter().map(String::as_str).collect();
                        rig.link_ports(&names, false)
                    }
                }
                .map_err(CliError::input)?
            }
            None => args
                .ports
                .iter()
                .map(|p| PortSpec::Serial(SerialConfig::new(p.display().to_string(), args.baud)))
                .collect(),
        },
    };
    let link = Link::open(specs, config, None)
        .map_err(|e| CliError::failed(format!("cannot open the link: {e}")))?;
    let handle = link.handle();
    let unreadable = |e: ExportError| {
        CliError::failed(format!(
            "cannot read the controllers: {e}; nothing was written"
        ))
    };
    let (states, plans, mismatches) = match &job {
        Job::Export(profile) => {
            let (states, extra) = read_rig(&handle, profile).map_err(unreadable)?;
            let last = latest_backup(&args.store, &profile.robot_name).map_err(CliError::input)?;
            let mismatches = rig_mismatches(profile, &states, extra, last.as_ref());
            let plans = plan_from(profile, &states);
            (states, plans, mismatches)
        }
        Job::Restore(backup) => {
            let states = backup
                .controllers
                .iter()
                .map(|c| {
                    let name = c
                        .wire
                        .clone()
                        .unwrap_or_else(|| format!("controller {}", c.node));
                    read_controller(&handle, Address(c.node), &name)
                })
                .collect::<Result<Vec<_>, _>>()
                .map_err(unreadable)?;
            let mismatches = backup_mismatches(backup, &states);
            (states.clone(), restore_plan(backup, &states), mismatches)
        }
    };
    if !mismatches.is_empty() && args.force.is_none() {
        return Err(CliError::input(format!(
            "refused, nothing was written: {}. If these controllers are to be {}'s, run again with --force {}",
            mismatches.join("; "),
            job.robot(),
            job.robot()
        )));
    }
    let pending = plans.iter().any(|p| !p.is_empty());
    let mut backup = None;
    let mut outcome = None;
    let mut declined = false;
    if !dry_run && pending && !args.yes && std::io::stdin().is_terminal() {
        eprint!(
            "{}write these changes? [y/N] ",
            table(&plans, false, None, &[])
        );
        declined = !confirmed();
    }
    if !dry_run && !declined {
        if pending {
            // What the controllers hold, on disk and fsync'd before the first SET.
            let path = write_backup(&args.store, job.robot(), &states, SystemTime::now())
                .map_err(|e| CliError::failed(format!("{e}; nothing was written")))?;
            backup = Some(path.display().to_string());
        }
        // With nothing pending this writes nothing and reports every controller current.
        outcome = Some(apply(&handle, &plans));
    }
    let forced = if args.force.is_some() {
        mismatches
    } else {
        Vec::new()
    };
    let text = if args.json {
        to_json(&Json {
            plan: &plans,
            dry_run,
            backup: backup.clone(),
            forced: &forced,
            outcome: outcome.as_ref(),
        })
    } else {
        let mut t = table(&plans, dry_run, outcome.as_ref(), &forced);
        if let Some(b) = &backup {
            let _ = writeln!(t, "backup of the controllers' previous values: {b}");
        }
        t
    };
    let (code, note) = match &outcome {
        Some(o) if !o.complete() => {
            let (wire, why) = o.failed.clone().unwrap_or_default();
            (
                exit::FAILED,
                Some(format!(
                    "export stopped at {wire}: {why}. New values saved on: {}. Old values still on: {}. Run the command again to finish, or restore the backup with --restore {}.",
                    list(&o.updated),
                    list(&[vec![wire.clone()], o.not_reached.clone()].concat()),
                    backup.as_deref().unwrap_or("BACKUP"),
                )),
            )
        }
        None if declined => (
            exit::FAILED,
            Some("not confirmed: nothing was written".to_owned()),
        ),
        _ => (exit::SUCCESS, None),
    };
    Ok(Output {
        stdout: text,
        code,
        note,
    })
}

/// The operator's answer on stdin: `y` or `yes` goes on, anything else stops.
fn confirmed() -> bool {
    let mut answer = String::new();
    std::io::stdin().read_line(&mut answer).is_ok()
        && matches!(answer.trim().to_ascii_lowercase().as_str(), "y" | "yes")
}

fn list(v: &[String]) -> String {
    if v.is_empty() {
        "none".into()
    } else {
        v.join(", ")
    }
}

fn table(
    plans: &[WinchPlan],
    dry_run: bool,
    outcome: Option<&Outcome>,
    forced: &[String],
) -> String {
    let mut out = String::new();
    for m in forced {
        let _ = writeln!(out, "forced past: {m}");
    }
    for p in plans {
        if p.is_empty() {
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
        for n in &p.names {
            let _ = writeln!(
                out,
                "    {:<16} {:>16} -> {:<16}",
                n.key,
                n.current.as_deref().unwrap_or("(none)"),
                n.target.as_deref().unwrap_or("(none)")
            );
        }
    }
    match outcome {
        None if dry_run => {
            let n: usize = plans.iter().map(|p| p.changes.len() + p.names.len()).sum();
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
