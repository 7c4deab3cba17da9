//! `replay`: a recorded session run again headless through the wizard's state machine
//! (`wirecal replay SESSION`), or a script of operator actions run on a simulated rig
//! (`wirecal replay --script SCRIPT --sim SCENARIO`).

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use serde::Serialize;

use super::{
    CliError, Output, check_output, check_output_dir, exit, load, read_journal_noting, to_json,
    value,
};
use crate::link::protocol::Message;
use crate::link::transport::pipe_pair;
use crate::link::{Link, LinkConfig, PortSpec};
use crate::profile::Profile;
use crate::session::journal::Journal;
use crate::sim::{Scenario, SimDrives, SimRig, SimServer};
use crate::wizard::headless::{Difference, Driver, comparable_yaml, compare, replay_session};
use crate::wizard::runtime::{Backend, LinkBackend};
use crate::wizard::{App, Session, script};

/// Replay a recorded commissioning session headless, or run a script of operator actions
#[derive(Debug, clap::Args)]
#[command(
    long_about = "Replay a recorded commissioning session headless: the wizard's state machine \
                  fed from the session journal (its samples, and the operator's decisions \
                  from the point the samples were complete: calibrate, accept, write). The \
                  profile written into --out is the live session's byte for byte apart from \
                  provenance.created (and provenance.previous, which names what the output \
                  directory held). With --check PROFILE, compare the geometry per parameter \
                  (anchor, attachment, axis, radius, offset of every wire) within \
                  --tolerance (m or rad, default 1e-9) and exit 1 on a difference.\n\n\
                  With --script SCRIPT --sim SCENARIO, drive a fresh session on the simulated \
                  rig from a script of operator actions, one per line, `#` comments \
                  (wirecal-script(5)): changes LIST, label NAME, next, attach all, goto pose \
                  N, goto next, capture, capture all, external sensor|none, calibrate \
                  [stages=LIST], accept, export, push, estop, clear, wait SECONDS, fault \
                  corrupt RATE, fault silence SECONDS, fault dropout WIRE SECONDS, fault \
                  outlier METRES. The session is journaled \
                  (without frames) to --journal, default OUT/session.jsonl, so that it can \
                  be replayed.\n\n\
                  Exit codes: 0 replayed (and the check passed), 1 a difference or a script \
                  action that failed or timed out (naming its line), 2 bad input (a corrupt \
                  journal, a script syntax error).",
    group(clap::ArgGroup::new("input").required(true).args(["session", "script"]))
)]
pub struct Args {
    /// Session journal to replay (JSON Lines, wirecal-session(5))
    #[arg(value_name = "SESSION")]
    pub session: Option<PathBuf>,
    /// Script of operator actions to run instead (wirecal-script(5))
    #[arg(long, value_name = "SCRIPT", requires = "sim")]
    pub script: Option<PathBuf>,
    /// Scenario of the simulated rig the script runs on (wirecal-sim/1)
    #[arg(long, value_name = "SCENARIO")]
    pub sim: Option<PathBuf>,
    /// Where the profile goes (OUT/<robot>/)
    #[arg(long, value_name = "DIR", default_value = "replay-out")]
    pub out: PathBuf,
    /// Where a script session is journaled (default OUT/session.jsonl)
    #[arg(long, value_name = "PATH")]
    pub journal: Option<PathBuf>,
    /// Expected profile: exit 1 if a parameter differs by more than --tolerance
    #[arg(long, value_name = "PROFILE")]
    pub check: Option<PathBuf>,
    /// Per-parameter tolerance for --check, m or rad
    #[arg(long, default_value_t = 1e-9, value_parser = value::non_negative)]
    pub tolerance: f64,
    /// Telemetry rate of a script session, Hz
    #[arg(long, default_value_t = 50)]
    pub telemetry_hz: u16,
    /// The drives a script session's simulated winches are: wirecal nodes, or ODrive boards
    /// (two axes each, the built-in winch mechanics) behind the ODrive adapter
    #[arg(
        long = "as",
        value_name = "KIND",
        default_value = "wirecal",
        requires = "script"
    )]
    pub kind: super::sim::DriveKindArg,
    /// Print a JSON summary instead of text
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
struct StageSummary {
    stage: String,
    iterations: usize,
    cost: Option<f64>,
    rms: Vec<f64>,
}

#[derive(Serialize)]
struct SetAside {
    sample: String,
    reason: String,
}

#[derive(Serialize)]
struct Summary {
    session: String,
    samples_used: usize,
    stages: Vec<StageSummary>,
    /// Samples left out, and samples whose external pose was set aside as a gross error.
    excluded: Vec<SetAside>,
    outliers: Vec<SetAside>,
    profile: Option<String>,
    live_profile: Option<String>,
    /// `same`, `different`, `not found`, `refused` (not a regular file of a profile's
    /// size, or not a profile) or `none` (the session wrote none).
    live_comparison: String,
    check: Option<String>,
    differences: Vec<Difference>,
}

pub fn run(args: &Args) -> Result<Output, CliError> {
    // clap's `input` group asks for one of them and the tolerance parser for a number ≥ 0;
    // both are checked again for callers that build `Args` by hand.
    if !(args.tolerance.is_finite() && args.tolerance >= 0.0) {
        return Err(CliError::input("--tolerance: a number ≥ 0"));
    }
    match (&args.session, &args.script) {
        (Some(_), Some(_)) => Err(CliError::input("give a SESSION or --script, not both")),
        (None, None) => Err(CliError::input(
            "give a SESSION journal to replay, or --script SCRIPT --sim SCENARIO",
        )),
        (Some(session), None) => replay(session, args),
        (None, Some(s)) => run_script(s, args),
    }
}

fn replay(session: &Path, args: &Args) -> Result<Output, CliError> {
    check_output_dir("--out", &args.out)?;
    let contents = read_journal_noting(session)?;
    let expected = args.check.as_deref().map(load).transpose()?;
    let r = replay_session(&contents, args.out.clone())
        .map_err(|e| CliError::input(format!("{}: cannot replay: {e}", session.display())))?;
    let mut text = String::new();
    let cal = r.app.calib.result.as_ref();
    let stages: Vec<StageSummary> = cal
        .map(|c| {
            c.summary
                .stages
                .iter()
                .map(|s| StageSummary {
                    stage: s.stage.name().to_owned(),
                    iterations: s.iterations.len(),
                    cost: s.last().map(|i| i.cost),
                    rms: s.last().map(|i| i.wire_rms.clone()).unwrap_or_default(),
                })
                .collect()
        })
        .unwrap_or_default();
    let samples_used = cal.map(|c| c.used.len()).unwrap_or(0);
    text.push_str(&format!(
        "replayed {}: {} samples used\n",
        session.display(),
        samples_used
    ));
    let set_aside = |list: &[crate::model::Excluded]| -> Vec<SetAside> {
        list.iter()
            .map(|e| SetAside {
                sample: e.id.clone(),
                reason: e.reason.clone(),
            })
            .collect()
    };
    let excluded = cal
        .map(|c| set_aside(&c.summary.excluded))
        .unwrap_or_default();
    let outliers = cal
        .map(|c| set_aside(&c.summary.outliers))
        .unwrap_or_default();
    for e in &excluded {
        text.push_str(&format!("  excluded {}: {}\n", e.sample, e.reason));
    }
    for e in &outliers {
        text.push_str(&format!("  outlier {}: {}\n", e.sample, e.reason));
    }
    for s in &stages {
        let rms = (s.rms.iter().map(|x| x * x).sum::<f64>() / s.rms.len().max(1) as f64).sqrt();
        text.push_str(&format!(
            "  {:<8} {:>3} iterations, rms {:.3} mm\n",
            s.stage,
            s.iterations,
            rms * 1e3
        ));
    }
    let mut code = exit::SUCCESS;
    let written = match &r.written {
        Some(p) => Some(Profile::load(p).map_err(CliError::failed)?),
        None => None,
    };
    match &r.written {
        Some(p) => text.push_str(&format!("profile: {}\n", p.display())),
        None => text.push_str("profile: none (the session did not write one)\n"),
    }
    // The live session's profile, where the journal names it and it can be read: only a
    // regular file of a profile's size (the journal may name a device or a FIFO).
    let live_comparison = match (&r.recorded.exported, &written) {
        (Some(live), Some(ours)) => match read_live_profile(Path::new(live)) {
            Ok(theirs) if comparable_yaml(&theirs) == comparable_yaml(ours) => {
                text.push_str(&format!(
                    "same as the live session's {live} (apart from provenance.created and .previous)\n"
                ));
                "same".to_owned()
            }
            Ok(_) => {
                code = exit::FAILED;
                text.push_str(&format!("DIFFERS from the live session's {live}\n"));
                "different".to_owned()
            }
            Err(LiveProfile::Missing) => {
                // The path is the live session's machine's (often a temporary directory):
                // named by its file only.
                let name = Path::new(live)
                    .file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_else(|| live.clone());
                text.push_str(&format!(
                    "the live session's profile ({name}) is not on this machine: not compared\n"
                ));
                "not found".to_owned()
            }
            Err(LiveProfile::Refused(why)) => {
                eprintln!("wirecal: warning: the live session's profile {live}: {why}");
                text.push_str(&format!(
                    "the live session's {live} was refused ({why}): not compared\n"
                ));
                "refused".to_owned()
            }
        },
        _ => "none".to_owned(),
    };
    let mut differences = Vec::new();
    let mut check = None;
    if let (Some(expected), Some(path)) = (&expected, &args.check) {
        match &written {
            None => {
                code = exit::FAILED;
                check = Some("no profile to check".to_owned());
                text.push_str("check: the replay wrote no profile\n");
            }
            Some(ours) => {
                differences = compare(expected, ours, args.tolerance);
                if differences.is_empty() {
                    text.push_str(&format!(
                        "check {}: every parameter within {:e}\n",
                        path.display(),
                        args.tolerance
                    ));
                    check = Some("ok".into());
                } else {
                    code = exit::FAILED;
                    text.push_str(&format!(
                        "check {}: {} parameters differ by more than {:e}:\n",
                        path.display(),
                        differences.len(),
                        args.tolerance
                    ));
                    for d in &differences {
                        text.push_str(&format!(
                            "  {:<20} expected {:.12} got {:.12} (Δ {:+.3e})\n",
                            d.parameter,
                            d.expected,
                            d.actual,
                            d.actual - d.expected
                        ));
                    }
                    check = Some("different".into());
                }
            }
        }
    }
    let stdout = if args.json {
        to_json(&Summary {
            session: session.display().to_string(),
            samples_used,
            stages,
            excluded,
            outliers,
            profile: r.written.as_ref().map(|p| p.display().to_string()),
            live_profile: r.recorded.exported.clone(),
            live_comparison,
            check,
            differences,
        })
    } else {
        text
    };
    Ok(Output {
        stdout,
        code,
        note: (code != exit::SUCCESS).then(|| "the replay differs".to_owned()),
    })
}

/// The largest profile `replay` reads back from where a journal says it was written.
const LIVE_PROFILE_LIMIT: u64 = 64 << 20;

/// Why the live session's profile was not compared.
enum LiveProfile {
    /// Not there (the journal was recorded elsewhere).
    Missing,
    /// There, but not a regular file of a profile's size, or not a profile.
    Refused(String),
}

fn read_live_profile(path: &Path) -> Result<Profile, LiveProfile> {
    let bytes =
        crate::fsutil::read_regular(path, LIVE_PROFILE_LIMIT).map_err(|e| match e.kind() {
            std::io::ErrorKind::NotFound => LiveProfile::Missing,
            _ => LiveProfile::Refused(e.to_string()),
        })?;
    let text =
        String::from_utf8(bytes).map_err(|_| LiveProfile::Refused("not UTF-8 text".into()))?;
    Profile::parse(&text, &path.display().to_string())
        .map_err(|e| LiveProfile::Refused(e.to_string()))
}

fn run_script(path: &Path, args: &Args) -> Result<Output, CliError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| CliError::input(format!("{}: {e}", path.display())))?;
    let lines =
        script::parse(&text).map_err(|e| CliError::input(format!("{}: {e}", path.display())))?;
    let Some(sim) = &args.sim else {
        return Err(CliError::input(
            "--script needs --sim SCENARIO (the simulated rig)",
        ));
    };
    let scenario = Scenario::load(sim).map_err(CliError::input)?;
    check_output_dir("--out", &args.out)?;
    std::fs::create_dir_all(&args.out)
        .map_err(|e| CliError::input(format!("{}: {e}", args.out.display())))?;
    let journal_path: PathBuf = args
        .journal
        .clone()
        .unwrap_or_else(|| args.out.join("session.jsonl"));
    let script_input = format!("--script {}", path.display());
    let sim_input = format!("--sim {}", sim.display());
    check_output(
        "--journal",
        &journal_path,
        &[
            (script_input.as_str(), path),
            (sim_input.as_str(), sim.as_path()),
        ],
        true,
    )?;
    if journal_path.exists() {
        return Err(CliError::input(format!(
            "{} exists: a script session starts a new journal",
            journal_path.display()
        )));
    }
    // Frames are left out of the journal: a replay needs the actions and the samples. The
    // journal is created exclusively: another session that took the name meanwhile is
    // not appended to.
    let journal = Journal::create(&journal_path)
        .map_err(CliError::input)?
        .record_frames(false);
    let rig = Arc::new(Mutex::new(SimRig::new(&scenario)));
    let (ports, server, sim_drives) = match SimDrives::in_process(args.kind.kind(), &rig) {
        None => {
            let (host_end, rig_end) = pipe_pair();
            let server = SimServer::spawn_shared(Arc::clone(&rig), rig_end);
            (
                vec![PortSpec::Transport(Box::new(host_end))],
                Some(server),
                None,
            )
        }
        Some((ports, drives)) => (ports, None, Some(drives)),
    };
    let link = Link::open(ports, LinkConfig::default(), Some(Box::new(journal)))
        .map_err(CliError::input)?;
    let _ = link.broadcast(Message::Rate {
        hz: args.telemetry_hz,
    });
    let session = Session {
        backend: format!("script {} on sim {}", path.display(), sim.display()),
        simulated: true,
        profile_source: format!("{} (the scenario's)", scenario.nominal.robot_name),
        out_dir: args.out.clone(),
        journal: Some(journal_path.clone()),
        color: false,
    };
    let mut app = App::new(session, scenario.nominal.clone());
    let mut backend = LinkBackend {
        link,
        rig: Some(rig),
        server,
        store: args.out.clone(),
    };
    for a in crate::wizard::headless::session_start_actions(&journal_path, &app.nominal) {
        backend.journal_action(&a);
    }
    let initial = vec![
        app.request_plan(),
        crate::wizard::Effect::Journal(crate::wizard::update::reconfig_action(&app)),
        crate::wizard::Effect::QueryWinchLimits(app.wire_count()),
    ];
    let mut driver = Driver::new(app, backend);
    // A calibration that runs long ends in the line's timeout, not in a script that hangs.
    driver.calibrate_on_worker = true;
    driver.run_effects(initial);
    let result = script::run(&mut driver, &lines);
    driver.backend.journal_action("wizard.quit script");
    let Driver { app, backend, .. } = driver;
    let LinkBackend { link, server, .. } = backend;
    drop(link);
    if let Some(s) = server {
        s.stop();
    }
    drop(sim_drives);
    result.map_err(|e| CliError::failed(format!("{}: {e}", path.display())))?;
    let mut stdout = format!("journal: {}\n", journal_path.display());
    if let Some(p) = &app.export.written {
        stdout.push_str(&format!("profile: {}\n", p.display()));
    }
    Ok(stdout.into())
}
