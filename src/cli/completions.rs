//! `completions`: a shell completion script, generated from the argument definitions.

use clap::CommandFactory;

use super::{Cli, CliError, Output};

/// Print a shell completion script (bash, zsh, fish, elvish, powershell)
#[derive(Debug, clap::Args)]
pub struct Args {
    pub shell: clap_complete::Shell,
}

pub fn run(args: &Args) -> Result<Output, CliError> {
    let mut out = Vec::new();
    clap_complete::generate(args.shell, &mut Cli::command(), "wirecal", &mut out);
    Ok(String::from_utf8_lossy(&out).into_owned().into())
}
