//! `report`: the commissioning report of a session or a calibrated profile, as one
//! self-contained HTML file.

use std::path::PathBuf;

use super::{CliError, Output, check_output, exit};
use crate::report::Report;

/// Write the commissioning report (self-contained HTML) of a session or calibrated profile
#[derive(Debug, clap::Args)]
#[command(
    long_about = "Write the commissioning report of a session journal (SESSION.jsonl) or a \
                  calibrated profile (PROFILE.yaml): one self-contained HTML file with inline \
                  SVG, no script and nothing fetched, that prints on A4. It shows the robot, \
                  the reconfiguration, the date, the session's SHA-256 and the wirecal \
                  version; top and side views of the nominal and calibrated anchors with each \
                  shift as an arrow and its 1σ as an ellipse, and the poses used; per wire \
                  the residuals per stage and per pose (outliers and set-aside poses \
                  marked); the parameter table (nominal, estimate, change, ±1σ, significant \
                  at 3σ) and the diff against --previous; the fit, the identifiability \
                  (singular values, weak combinations by name), predicted against achieved \
                  accuracy; and what went to the controllers.\n\n\
                  A journal's calibration is run again as the wizard ran it, so the numbers \
                  are the profile's. A profile whose calibration.samples journal is still \
                  readable gets the session's details from it; otherwise the report shows \
                  what the profile holds and says what it leaves out. The wizard's export \
                  step writes the same report beside the profile it writes.\n\n\
                  Exit codes: 0 written, 2 bad input (not a journal of a session that \
                  calibrated, not a calibrated profile, --out exists without --force)."
)]
pub struct Args {
    /// A session journal (JSON Lines) or a calibrated profile (YAML)
    pub input: PathBuf,
    /// An earlier profile of the robot to compare against
    #[arg(long, value_name = "OLD.yaml")]
    pub previous: Option<PathBuf>,
    /// Where to write the report (HTML); an existing file only with --force
    #[arg(long)]
    pub out: PathBuf,
    /// Replace the --out file if it exists
    #[arg(long)]
    pub force: bool,
}

pub fn run(args: &Args) -> Result<Output, CliError> {
    let input = args.input.display().to_string();
    let mut inputs = vec![(input.as_str(), args.input.as_path())];
    let previous = args
        .previous
        .as_ref()
        .map(|p| format!("--previous {}", p.display()));
    if let (Some(name), Some(path)) = (&previous, &args.previous) {
        inputs.push((name.as_str(), path.as_path()));
    }
    check_output("--out", &args.out, &inputs, args.force)?;
    let mut report = Report::from_path(&args.input).map_err(CliError::input)?;
    if let Some(p) = &args.previous {
        report = report
            .with_previous(p)
            .map_err(|e| CliError::input(format!("--previous {e}")))?;
    }
    crate::fsutil::write_atomic(&args.out, report.html().as_bytes())
        .map_err(|e| CliError::input(format!("--out {}: {e}", args.out.display())))?;
    Ok(Output {
        stdout: format!("wrote {}\n", args.out.display()),
        code: exit::SUCCESS,
        note: None,
    })
}
