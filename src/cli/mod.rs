//! The command-line interface. Each command's module owns its arguments (a clap `Args`
//! struct, whose doc comments are the help) and its `run`; this module parses and dispatches.
//! Commands print to stdout; errors are returned so that `main` can map them to exit codes.

pub mod calibrate;
pub mod check;
mod common;
pub mod completions;
pub mod export;
pub mod kinematics;
pub mod plan;
pub mod profile;
pub mod replay;
pub mod report;
pub mod rig;
pub mod sim;
pub mod statics;
pub mod value;
pub mod wizard;

use clap::{Parser, Subcommand};

pub use common::{CliError, Output, exit};
pub(crate) use common::{
    Progress, check_output, check_output_dir, check_pose, load, name_width, read_journal_noting,
    to_json,
};

#[derive(Debug, Parser)]
#[command(
    name = "wirecal",
    version,
    about = "Commissioning and calibration of cable-driven parallel robots",
    long_about = "wirecal commissions cable-driven parallel robots (wire robots) after a \
                  reconfiguration: it validates robot profiles, computes pulley-aware \
                  kinematics, and calibrates the geometry.\n\n\
                  Exit codes: 0 success, 1 the job failed (e.g. forward kinematics did not \
                  converge), 2 bad input or usage. Errors go to stderr."
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

/// The commands, in the order `--help` lists them; each one's help is its `Args`' doc.
#[derive(Debug, Subcommand)]
pub enum Command {
    Check(check::Args),
    Ik(kinematics::IkArgs),
    Tension(statics::TensionArgs),
    Workspace(statics::WorkspaceArgs),
    Plan(plan::Args),
    Fk(kinematics::FkArgs),
    Calibrate(calibrate::Args),
    Wizard(wizard::Args),
    Replay(replay::Args),
    Report(report::Args),
    Sim(sim::Args),
    Profile(profile::Args),
    Export(export::Args),
    Rig(rig::Args),
    Completions(completions::Args),
}

/// Run a parsed command.
pub fn run(cli: &Cli) -> Result<Output, CliError> {
    match &cli.command {
        Command::Check(args) => check::run(args),
        Command::Ik(args) => kinematics::ik(args),
        Command::Tension(args) => statics::tension(args),
        Command::Workspace(args) => statics::workspace(args),
        Command::Plan(args) => plan::run(args),
        Command::Fk(args) => kinematics::fk(args),
        Command::Calibrate(args) => calibrate::run(args),
        Command::Wizard(args) => wizard::run(args),
        Command::Replay(args) => replay::run(args),
        Command::Report(args) => report::run(args),
        Command::Sim(args) => sim::run(args),
        Command::Profile(args) => profile::run(args),
        Command::Export(args) => export::run(args),
        Command::Rig(args) => rig::run(args),
        Command::Completions(args) => completions::run(args),
    }
}
