//! `calibrate`: identify the geometry from held poses and write the calibrated profile.

use std::path::PathBuf;

use serde::Serialize;

use super::value::{self, Stages};
use super::{
    CliError, Output, Progress, check_output, check_output_dir, exit, load, read_journal_noting,
    to_json,
};
use crate::calib::output::{Provenance, calibrated_profile, sha256_hex};
use crate::calib::samples::read_csv;
use crate::calib::{
    CalibError, Event, Layout, Loss, Noise, Options, PoseSigma, Problem, Solver, Summary,
    Termination,
};
use crate::profile::Profile;
use crate::session::journal::JOURNAL_LIMIT;
use crate::wizard::headless::{journal_calibration, recorded};

/// Calibrate the robot's geometry from held poses and write the calibrated profile
#[derive(Debug, clap::Args)]
#[command(
    long_about = "Calibrate the robot's geometry from held poses (cable readings, optional \
                  tensions and external pose measurements) and write the calibrated profile: \
                  estimates in the nominal's keys, their 1σ under `sigma:`, and a \
                  `calibration:` section with the stages run, residuals, gauge and the \
                  samples file's SHA-256.\n\n\
                  Stages: explicit (the paper's Algorithm 1: poses held at their external \
                  measurements), pose (Algorithm 2: per-pose corrections alternating with \
                  parameter re-fits), loop (Algorithm 3: self-calibration through the loop \
                  closures, poses from forward kinematics), joint (all parameters and poses \
                  at once, robust, bounded, with honest uncertainties).\n\n\
                  The samples file is CSV: a header row `pose,x,y,z,rx,ry,rz,s1,…,sN` \
                  (optionally `t1,…,tN` and `sigma_p,sigma_o`), then one row per held pose; \
                  leave x…rz empty where there is no external pose. See wirecal-samples(5).\n\n\
                  Elastic cables: where the profile gives a wire's axial stiffness `ea` and \
                  a sample carries tensions, its readings are first mapped to geometric \
                  lengths, m + (m − offset)·T/EA (the encoder counts unstretched cable).\n\n\
                  Noise: by default the joint stage estimates the noise of each group of \
                  observations from its residuals (robustly: a single gross reading does not \
                  inflate it) and weights the data and gives the ±1σ by it; the report shows \
                  the assumed and the estimated σ per group, and a group with too few \
                  degrees of freedom keeps its assumed σ. The profile records both under \
                  `calibration.noise`.",
    group(clap::ArgGroup::new("destination").required(true).args(["out", "store"]))
)]
pub struct Args {
    /// Nominal robot profile: the starting guess, with optional *_sigma priors (for a
    /// session journal: default the nominal the session started from)
    #[arg(long)]
    pub profile: Option<PathBuf>,
    /// Samples: a CSV file (see wirecal-samples(5)) or a session journal
    /// (wirecal-session(5)), whose captured samples are used
    #[arg(long)]
    pub samples: PathBuf,
    /// Stages to run, in order (default: all four; for a journal, those its session ran)
    #[arg(long, value_parser = value::stages)]
    pub stages: Option<Stages>,
    /// Free parameters by class (anchors, attachments, axes, radii, offsets), optionally
    /// per wire: "anchors:w1,w2,offsets" (default: anchors; for a journal, its
    /// reconfiguration)
    #[arg(long)]
    pub free: Option<String>,
    /// Robust loss on the readings and external poses: none, huber or cauchy
    #[arg(long, default_value = "huber", value_parser = value::loss(), hide_possible_values = true)]
    pub loss: Loss,
    /// Default 1σ of external poses, "position_m,orientation_rad", where a row gives none
    /// (default: 0.001,0.002; for a journal, its pose sensor's)
    #[arg(long, allow_hyphen_values = true, value_parser = value::pose_sigma)]
    pub pose_sigma: Option<PoseSigma>,
    /// Noise that weights the data and gives the ±1σ: "estimated" from the joint stage's
    /// residuals per group (cable readings, external positions, external orientations;
    /// variance component estimation), or "assumed" as the profile's length_sigma and
    /// --pose-sigma give it
    /// (default: estimated; for a journal, what its session used)
    #[arg(long, value_parser = value::noise(), hide_possible_values = true)]
    pub noise: Option<Noise>,
    /// Most iterations per stage
    #[arg(long, default_value_t = Options::default().max_iterations)]
    pub max_iterations: usize,
    /// Label of the calibrated profile (default: calibrated)
    #[arg(long)]
    pub label: Option<String>,
    /// Print the reports as JSON instead of tables
    #[arg(long)]
    pub json: bool,
    /// Where to write the calibrated profile: a regular file, not one of the inputs;
    /// an existing one only with --force
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Replace the --out file if it exists
    #[arg(long, requires = "out")]
    pub force: bool,
    /// Instead of --out: keep it in the profile store under this directory, as
    /// <robot>/<UTC time>-<label>.yaml, never overwriting (see `wirecal profile`)
    #[arg(long, value_name = "DIR")]
    pub store: Option<PathBuf>,
}

/// What a calibration starts from: the nominal profile, the problem with its samples, and
/// for a recorded session its own options.
struct SetUp {
    nominal: Profile,
    problem: Problem,
    journal_options: Option<Options>,
    from_journal: bool,
}

/// The problem from the samples `text` (a CSV file or a session journal) and the nominal
/// profile given, if any.
fn set_up(args: &Args, text: &str, given: Option<Profile>) -> Result<SetUp, CliError> {
    // A session journal (JSON Lines) or a CSV file.
    let from_journal = text.trim_start().starts_with('{');
    let contents = if from_journal {
        Some(read_journal_noting(&args.samples)?)
    } else {
        None
    };
    // A journal of a wizard session that calibrated: its own set-up (nominal,
    // reconfiguration, pose σ, stages), as the wizard and `wirecal replay` set it up; the
    // flags given replace parts of it.
    let session = contents.as_ref().filter(|c| recorded(c).sigma.is_some());
    let set_up = if let Some(contents) = session {
        let (nominal, mut problem, options) =
            journal_calibration(contents, given, args.free.as_deref(), args.pose_sigma)
                .map_err(|e| CliError::input(format!("{}: {e}", args.samples.display())))?;
        problem.loss = args.loss;
        SetUp {
            nominal,
            problem,
            journal_options: Some(options),
            from_journal,
        }
    } else {
        // Samples from elsewhere: a CSV file, or a journal of captures only.
        let journal_nominal = contents
            .as_ref()
            .and_then(|c| recorded(c).nominal)
            .map(|yaml| Profile::parse(&yaml, "the journal's nominal profile"))
            .transpose()
            .map_err(CliError::input)?;
        let Some(nominal) = given.or(journal_nominal) else {
            return Err(CliError::input(
                "--profile: the nominal profile is needed (the samples do not name one)",
            ));
        };
        let wires = nominal.robot.wire_count();
        let builder = Problem::builder(&nominal);
        let builder = match &contents {
            Some(c) => builder.samples(c.samples()),
            None => builder.sample_set(
                read_csv(text, &args.samples.display().to_string(), wires)
                    .map_err(CliError::input)?,
            ),
        };
        let free = args.free.as_deref().unwrap_or(Layout::DEFAULT_SPEC);
        // The wire names in --free come from the profile: checked here, not by clap.
        let layout = Layout::parse(free, &nominal.robot)
            .map_err(|e| CliError::input(format!("--free: {e}")))?;
        let problem = builder
            .free(layout)
            .pose_sigma(args.pose_sigma.unwrap_or_default())
            .loss(args.loss)
            .build()
            .map_err(|e| CliError::input(format!("{}: {e}", args.samples.display())))?;
        SetUp {
            nominal,
            problem,
            journal_options: None,
            from_journal,
        }
    };
    Ok(set_up)
}

#[derive(Serialize)]
struct Json<'a> {
    report: &'a Summary,
    profile: String,
}

pub fn run(args: &Args) -> Result<Output, CliError> {
    // Where the profile goes is checked before the work: never a device, a FIFO, a link or
    // an input, and an existing file only with --force.
    if let Some(out) = &args.out {
        let samples = format!("--samples {}", args.samples.display());
        let profile = args
            .profile
            .as_ref()
            .map(|p| format!("--profile {}", p.display()));
        let mut inputs = vec![(samples.as_str(), args.samples.as_path())];
        if let (Some(name), Some(path)) = (&profile, &args.profile) {
            inputs.push((name.as_str(), path.as_path()));
        }
        check_output("--out", out, &inputs, args.force)?;
    }
    if let Some(root) = &args.store {
        check_output_dir("--store", root)?;
    }
    // The samples are read while the nominal profile is parsed, and hashed for the
    // provenance while they are parsed: the second core is idle until the solve.
    let (bytes, given) = std::thread::scope(|scope| {
        let read = scope.spawn(|| crate::fsutil::read_regular(&args.samples, JOURNAL_LIMIT));
        let given = args.profile.as_deref().map(load).transpose();
        (read.join().expect("reading the samples panicked"), given)
    });
    // The samples' errors first, as when they were read before the profile.
    let bytes = bytes.map_err(|e| CliError::input(format!("{}: {e}", args.samples.display())))?;
    let text = std::str::from_utf8(&bytes)
        .map_err(|_| CliError::input(format!("{}: not UTF-8 text", args.samples.display())))?;
    let given = given?;
    let (samples_sha256, set_up) = std::thread::scope(|scope| {
        let hash = scope.spawn(|| sha256_hex(&bytes));
        let set_up = set_up(args, text, given);
        (hash.join().expect("hashing the samples panicked"), set_up)
    });
    let SetUp {
        nominal,
        problem,
        journal_options,
        from_journal,
    } = set_up?;
    let layout = problem.layout.clone();
    let mut options = journal_options
        .unwrap_or_default()
        .max_iterations(args.max_iterations);
    if let Some(noise) = args.noise {
        options = options.noise(noise);
    }
    if let Some(Stages(stages)) = &args.stages {
        options = options.stages(stages.clone());
    }
    let mut progress = Progress::new("calibrating");
    let limit = options.max_iterations;
    let cal = Solver::new(options).and_then(|solver| {
        solver.solve_owned(problem, &mut |event| match event {
            Event::StageStarted(stage) => {
                progress.relabel(format!("calibrating: {}, iteration", stage.name()))
            }
            Event::Iteration(_, it) => progress.update(it.iteration, limit),
            Event::StageFinished(_) => {}
        })
    });
    drop(progress);
    let cal = cal.map_err(|e| match e {
        CalibError::TooFewPoses { .. }
        | CalibError::NoGauge
        | CalibError::NoSamples
        | CalibError::Samples(_)
        | CalibError::Options(_) => CliError::input(e),
        _ => CliError::failed(format!("calibration failed: {e}")),
    })?;
    let provenance = Provenance {
        samples: args.samples.display().to_string(),
        samples_sha256,
    };
    let label = args.label.as_deref().unwrap_or("calibrated");
    let profile = calibrated_profile(&nominal, &layout, &cal, &provenance, label);
    let written = match (&args.out, &args.store) {
        (Some(out), _) => {
            profile.save(out).map_err(CliError::input)?;
            out.to_owned()
        }
        (None, Some(root)) => {
            // A journal is the session the profile came from.
            let session = from_journal.then(|| provenance.samples_sha256.clone());
            crate::profile::store::store(&profile, root, std::time::SystemTime::now(), session)
                .map_err(CliError::input)?
        }
        // clap requires one of them; kept for callers that build `Args` by hand.
        (None, None) => return Err(CliError::input("give --out FILE or --store DIR")),
    };
    let stdout = if args.json {
        to_json(&Json {
            report: &cal.summary,
            profile: written.display().to_string(),
        })
    } else {
        format!(
            "{}\nwrote {}\n",
            cal.summary.full_report(),
            written.display()
        )
    };
    let unconverged: Vec<&str> = cal
        .summary
        .stages
        .iter()
        .filter(|s| s.termination == Termination::MaxIterations)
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
