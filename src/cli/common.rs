//! What every command shares: exit codes, the error and output types, and loading a profile.

use std::fmt::Display;
use std::path::Path;

use serde::Serialize;

use crate::fsutil;
use crate::profile::Profile;
use crate::session::journal::{JournalContents, read_journal};

/// Exit codes, stable for scripts.
pub mod exit {
    /// The command did what it was asked.
    pub const SUCCESS: u8 = 0;
    /// The job itself failed, e.g. forward kinematics did not converge.
    pub const FAILED: u8 = 1;
    /// Bad input or usage: a malformed profile, a bad argument, a file that cannot be read.
    pub const BAD_INPUT: u8 = 2;
}

/// A failed command: what to print on stderr and which exit code to return.
#[derive(Debug, thiserror::Error)]
#[error("{message}")]
pub struct CliError {
    pub code: u8,
    pub message: String,
}

impl CliError {
    /// Bad input or usage (exit code 2): `map_err(CliError::input)` takes any error.
    pub(crate) fn input(message: impl Display) -> Self {
        CliError {
            code: exit::BAD_INPUT,
            message: message.to_string(),
        }
    }

    /// The job itself failed (exit code 1).
    pub(crate) fn failed(message: impl Display) -> Self {
        CliError {
            code: exit::FAILED,
            message: message.to_string(),
        }
    }
}

/// What a command that ran prints, and how it exits: a job that ran but failed (e.g. forward
/// kinematics that did not converge) still prints its result, with a note on stderr.
#[derive(Debug)]
pub struct Output {
    pub stdout: String,
    pub code: u8,
    pub note: Option<String>,
}

impl From<String> for Output {
    fn from(stdout: String) -> Self {
        Output {
            stdout,
            code: exit::SUCCESS,
            note: None,
        }
    }
}

/// Load a profile; warnings about adjusted values go to stderr at once.
pub(crate) fn load(path: &Path) -> Result<Profile, CliError> {
    let (profile, warnings) = Profile::load_with_warnings(path).map_err(CliError::input)?;
    for w in warnings {
        eprintln!("wirecal: warning: {w}");
    }
    Ok(profile)
}

/// Width of the wire-name column of a table.
pub(crate) fn name_width(profile: &Profile) -> usize {
    profile
        .robot
        .wires
        .iter()
        .map(|w| w.name.chars().count())
        .max()
        .unwrap_or(4)
        .max(4)
}

pub(crate) fn to_json<T: Serialize>(v: &T) -> String {
    // Serialising plain structs of numbers and strings cannot fail.
    let mut s = serde_json::to_string(v).unwrap_or_default();
    s.push('\n');
    s
}

/// Read a session journal; a partial last line it skipped (a crash mid-write) is said on
/// stderr, naming the file and the byte offset (wirecal-session(5)).
pub(crate) fn read_journal_noting(path: &Path) -> Result<JournalContents, CliError> {
    let contents = read_journal(path).map_err(CliError::input)?;
    if let Some(w) = contents.cut_warning(path) {
        eprintln!("wirecal: warning: {w}");
    }
    Ok(contents)
}

/// Check an output path before the command writes it ([`fsutil::check_output`]): a regular
/// file or nothing, none of `inputs`, and an existing file only when `replace`. Bad input
/// (exit 2) otherwise, saying what the path is.
pub(crate) fn check_output(
    flag: &str,
    path: &Path,
    inputs: &[(&str, &Path)],
    replace: bool,
) -> Result<(), CliError> {
    fsutil::check_output(path, inputs, replace).map_err(|e| CliError::input(format!("{flag} {e}")))
}

/// Check a directory the command writes into: a directory or nothing.
pub(crate) fn check_output_dir(flag: &str, path: &Path) -> Result<(), CliError> {
    fsutil::check_output_dir(path).map_err(|e| CliError::input(format!("{flag} {e}")))
}
