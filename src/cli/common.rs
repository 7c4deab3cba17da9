//! What every command shares: exit codes, the error and output types, and loading a profile.

use std::fmt::Display;
use std::path::Path;

use serde::Serialize;

use crate::fsutil;
use crate::model::Pose;
use crate::profile::Profile;
use crate::profile::schema::MAX_NAME_CHARS;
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

/// A one-line progress report on stderr that overwrites itself, for long jobs; silent when
/// stderr is not a terminal, so that scripts and tests see clean output.
pub(crate) struct Progress {
    what: String,
    enabled: bool,
    shown: bool,
    last: Option<std::time::Instant>,
}

impl Progress {
    pub(crate) fn new(what: impl Into<String>) -> Progress {
        use std::io::IsTerminal;
        Progress {
            what: what.into(),
            enabled: std::io::stderr().is_terminal(),
            shown: false,
            last: None,
        }
    }

    /// What the steps are of, from now on (a calibration's stage, say).
    pub(crate) fn relabel(&mut self, what: impl Into<String>) {
        self.what = what.into();
        self.last = None;
    }

    /// `done` of `total` steps; redrawn at most five times a second.
    pub(crate) fn update(&mut self, done: usize, total: usize) {
        if !self.enabled {
            return;
        }
        let now = std::time::Instant::now();
        if self
            .last
            .is_some_and(|t| now.duration_since(t).as_millis() < 200)
        {
            return;
        }
        self.last = Some(now);
        let percent = 100 * done / total.max(1);
        eprint!("\r{}: {done} of {total} ({percent} %)\x1b[K", self.what);
        self.shown = true;
    }
}

impl Drop for Progress {
    /// Clear the line, so that what follows starts on a clean one.
    fn drop(&mut self) {
        if self.shown {
            eprint!("\r\x1b[K");
        }
    }
}

/// A pose given with `flag` that this robot could take: anything else is bad input.
pub(crate) fn check_pose(profile: &Profile, pose: &Pose, flag: &str) -> Result<(), CliError> {
    match profile.robot.pose_problem(pose) {
        Some(problem) => Err(CliError::input(format!("{flag}: {problem}"))),
        None => Ok(()),
    }
}

/// Width of the wire-name column of a table: the longest name, within the longest a profile
/// allows.
pub(crate) fn name_width(profile: &Profile) -> usize {
    crate::text::column_width(
        profile.robot.wires.iter().map(|w| w.name.as_str()),
        4,
        MAX_NAME_CHARS,
    )
}

/// JSON text of `v`, with a newline. Control characters serde_json leaves raw (DEL and the
/// C1 range, where a terminal's CSI lives) are written as `\u` escapes too, so that JSON
/// on a terminal is as safe as a table.
pub(crate) fn to_json<T: Serialize>(v: &T) -> String {
    // Serialising plain structs of numbers and strings cannot fail.
    let text = serde_json::to_string(v).unwrap_or_default();
    let mut s = String::with_capacity(text.len() + 1);
    for c in text.chars() {
        if c.is_control() {
            // Only inside strings: outside them JSON has no control characters.
            s.push_str(&format!("\\u{:04x}", c as u32));
        } else {
            s.push(c);
        }
    }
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
