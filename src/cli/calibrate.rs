//! `calibrate`: identify the geometry from held poses and write the calibrated profile.

use std::path::Path;

use serde::Serialize;

use super::{CliError, Output, exit, load, parse_numbers, to_json};
use crate::calib::Summary as CalibrationReport;
use crate::calib::output::{Provenance, calibrated_profile, sha256_hex};
use crate::calib::samples::{read_csv, screen};
use crate::calib::stage::{CalibError, Options};
use crate::calib::{Layout, Loss, Problem, Stage, calibrate};

pub struct Args<'a> {
    pub profile: &'a Path,
    pub samples: &'a Path,
    pub stages: &'a str,
    pub free: &'a str,
    pub loss: &'a str,
    pub pose_sigma: &'a str,
    pub max_iterations: usize,
    pub label: Option<&'a str>,
    pub json: bool,
    pub out: Option<&'a Path>,
    pub store: Option<&'a Path>,
}

#[derive(Serialize)]
struct Json<'a> {
    report: &'a CalibrationReport,
    profile: String,
}

pub fn run(args: &Args) -> Result<Output, CliError> {
    let nominal = load(args.profile)?;
    let stages =
        Stage::parse_list(args.stages).map_err(|e| CliError::input(format!("--stages: {e}")))?;
    let layout = Layout::parse(args.free, &nominal.robot)
        .map_err(|e| CliError::input(format!("--free: {e}")))?;
    let loss = Loss::parse(args.loss).map_err(|e| CliError::input(format!("--loss: {e}")))?;
    let sigma = parse_numbers(args.pose_sigma, "--pose-sigma")?;
    let pose_sigma = match sigma.as_slice() {
        [p, o] if *p > 0.0 && *o > 0.0 => (*p, *o),
        _ => {
            return Err(CliError::input(
                "--pose-sigma: give two positive numbers \"position_m,orientation_rad\"",
            ));
        }
    };
    let bytes = std::fs::read(args.samples)
        .map_err(|e| CliError::input(format!("{}: {e}", args.samples.display())))?;
    let text = String::from_utf8(bytes.clone())
        .map_err(|_| CliError::input(format!("{}: not UTF-8 text", args.samples.display())))?;
    let wires = nominal.robot.wire_count();
    // A session journal (JSON Lines) or a CSV file.
    let from_journal = text.trim_start().starts_with('{');
    let set = if from_journal {
        let samples = crate::link::samples_from_journal(args.samples)
            .map_err(|e| CliError::input(e.to_string()))?;
        screen(samples, wires)
            .map_err(|e| CliError::input(format!("{}: {e}", args.samples.display())))?
    } else {
        read_csv(&text, &args.samples.display().to_string(), wires)
            .map_err(|e| CliError::input(e.to_string()))?
    };
    let mut samples = set.samples;
    // Readings taken under tension on elastic cables: map them to geometric lengths first.
    crate::calib::stretch::correct_samples(&nominal.robot, &mut samples);
    let problem = Problem::new(&nominal, layout.clone(), samples, pose_sigma, loss);
    let options = Options {
        stages,
        max_iterations: args.max_iterations,
        ..Options::default()
    };
    let cal = calibrate(problem, set.excluded, &options, &mut |_| {}).map_err(|e| match e {
        CalibError::TooFewPoses { .. } | CalibError::NoGauge | CalibError::NoSamples => {
            CliError::input(e.to_string())
        }
        _ => CliError {
            code: exit::FAILED,
            message: format!("calibration failed: {e}"),
        },
    })?;
    let provenance = Provenance {
        samples: args.samples.display().to_string(),
        samples_sha256: sha256_hex(&bytes),
    };
    let label = args.label.unwrap_or("calibrated");
    let profile = calibrated_profile(&nominal, &layout, &cal, &provenance, label);
    let written = match (args.out, args.store) {
        (Some(out), _) => {
            profile
                .save(out)
                .map_err(|e| CliError::input(e.to_string()))?;
            out.to_owned()
        }
        (None, Some(root)) => {
            // A journal is the session the profile came from.
            let session = from_journal.then(|| provenance.samples_sha256.clone());
            crate::profile::store::store(&profile, root, std::time::SystemTime::now(), session)
                .map_err(|e| CliError::input(e.to_string()))?
        }
        (None, None) => return Err(CliError::input("give --out FILE or --store DIR")),
    };
    let stdout = if args.json {
        to_json(&Json {
            report: &cal.report,
            profile: written.display().to_string(),
        })
    } else {
        format!("{}\nwrote {}\n", cal.report.table(), written.display())
    };
    let unconverged: Vec<&str> = cal
        .report
        .stages
        .iter()
        .filter(|s| s.termination == crate::calib::Termination::MaxIterations)
        .map(|s| s.stage.name())
        .collect();
    let note = (!unconverged.is_empty()).then(|| {
        format!(
            "warning: stage(s) {} stopped at --max-iterations before converging",
            unconverged.join(", ")
        )
    });
    Ok(Output {
        stdout,
        code: exit::SUCCESS,
        note,
    })
}
