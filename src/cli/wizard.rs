//! `wizard`: the interactive commissioning wizard. With no backend flag it runs on the
//! built-in simulated lab robot (scenario and profile compiled into the binary), so it works
//! from any directory.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::SystemTime;

use super::{CliError, Output, check_output, check_output_dir, exit, load, read_journal_noting};
use crate::link::protocol::Message;
use crate::link::transport::pipe_pair;
use crate::link::{Link, LinkConfig, PortSpec, SerialConfig};
use crate::profile::store::utc_stamp;
use crate::profile::{Profile, ProfileError};
use crate::rig::Rig;
use crate::session::ReplayTransport;
use crate::session::journal::{Journal, Resumed};
use crate::sim::{Scenario, ScenarioError, SimDrives, SimRig, SimServer};
use crate::wizard::runtime::LinkBackend;
use crate::wizard::{App, Session, resume};

/// The built-in rig: the lab robot after a reconfiguration (`fixtures/sim/lab-moved.yaml`).
pub const BUILTIN_SCENARIO: &str = include_str!("../../fixtures/sim/lab-moved.yaml");
pub const BUILTIN_PROFILE: &str = include_str!("../../profiles/lab-8x4m.yaml");

/// The built-in rig's profile or scenario does not parse: a broken build, not bad input.
#[derive(Debug, thiserror::Error)]
pub enum BuiltinError {
    #[error(transparent)]
    Profile(#[from] ProfileError),
    #[error(transparent)]
    Scenario(#[from] ScenarioError),
}

/// The built-in scenario, parsed.
pub fn builtin_scenario() -> Result<Scenario, BuiltinError> {
    let profile = Profile::parse(BUILTIN_PROFILE, "built-in lab-8x4m.yaml")?;
    Ok(Scenario::parse(
        BUILTIN_SCENARIO,
        "built-in lab-moved.yaml",
        profile,
    )?)
}

/// The interactive commissioning wizard (on the built-in simulated lab robot by default)
#[derive(Debug, clap::Args)]
#[command(
    long_about = "The interactive commissioning wizard: six steps walk an operator through \
                  a recommissioning. 1 Reconfiguration: what changed (winches moved, new \
                  platform, pulleys replaced, encoders re-homed) sets the free parameters, \
                  the pose plan and the predicted accuracy. 2 Winch placement: the surveyed \
                  geometry, editable, with labelled top and side views (axes in m, anchor \
                  names, the platform P, the planned poses numbered in jog order). 3 Wire \
                  attachment under impedance control, then pretension, with tension gauges \
                  on each wire's absolute range and live plots of every wire's tension and \
                  reading over the last 30 s. 4 Jog-and-hold pose sequence, samples \
                  captured once the platform settles (the plots show the settle band). 5 \
                  Staged calibration with live residual tables and the cost and RMS per \
                  iteration on a log axis. 6 Export: the calibrated profile, its diff, the \
                  push to the controllers; a commissioning report (wirecal-report(1)) is \
                  written beside the profile as .html.\n\n\
                  With no backend flag the wizard runs on a simulated lab robot built into \
                  the binary (fixtures/sim/lab-moved.yaml). Every frame, action and sample \
                  goes to a session journal (wirecal-session(5)) under OUT_DIR/sessions; \
                  --resume continues a session that stopped, even after a crash.\n\n\
                  Keys in every step: Space or F12 EMERGENCY STOP (every winch at once; in a \
                  text field Space is a space and F12 stops); R then y clears it, then t \
                  re-tensions the wires; Tab next step; Shift-Tab back; ? help; q quit (asks first while \
                  captured samples are not exported); Ctrl-C quit.\n\
                  1: Up/Down choose, Enter or x tick, l edit the label, p pick the starting \
                  profile (the one given, or one of the robot's stored profiles).\n\
                  2: arrows move between cells, Enter edit, Esc cancel.\n\
                  3: Up/Down wire, i impedance, p pull and a hook on (simulated rig), Enter \
                  confirm the detected attachment, t pretension all (i on a pretensioned \
                  wire asks first).\n\
                  4: arrows jog x/y, PgUp/PgDn z, r rotate mode, +/- step size, g go to the \
                  next planned pose, Enter hold and capture, e external pose source (sensor, \
                  typed, none), d redo the last sample (asks first), s skip a pose, t \
                  re-tension. After --resume, a reconnect, a watchdog or an E-stop nothing \
                  moves until t re-tensioned the wires and every winch reports holding its \
                  tension (mode and tension of each winch are shown).\n\
                  5: a accept, r run again, 1-4 choose the stages (explicit, pose, loop, \
                  joint), Up/Down scroll.\n\
                  6: w write the profile, p push to the controllers (it reads them, lists what changes on \
                  each and asks y/n first).\n\n\
                  Works down to 80x24; NO_COLOR turns colours off.",
    group(clap::ArgGroup::new("backend").args(["sim", "ports", "rig", "replay"]))
)]
pub struct Args {
    /// Nominal robot profile (default: the simulated rig's)
    #[arg(long)]
    pub profile: Option<PathBuf>,
    /// Run on a simulated rig from this scenario file (wirecal-sim/1)
    #[arg(long, value_name = "SCENARIO")]
    pub sim: Option<PathBuf>,
    /// Serial ports of the rig's nodes (one per node, or one shared bus); one not there
    /// yet is waited for
    #[arg(long = "port", value_name = "DEV", num_args = 1..)]
    pub ports: Vec<PathBuf>,
    /// Baud rate of the serial ports
    #[arg(long, default_value_t = 115_200)]
    pub baud: u32,
    /// The rig file (wirecal-rig(5)): which drive (ODrive or wirecal controller) moves which
    /// wire, and the pose sensor's port; a port not there yet is waited for
    #[arg(long, value_name = "RIG")]
    pub rig: Option<PathBuf>,
    /// Play a recorded session journal back as the rig
    #[arg(long, value_name = "SESSION")]
    pub replay: Option<PathBuf>,
    /// Continue the session of this journal (appended to)
    #[arg(long, value_name = "JOURNAL")]
    pub resume: Option<PathBuf>,
    /// Where profiles (OUT_DIR/<robot>/) and session journals (OUT_DIR/sessions/) go
    #[arg(long, value_name = "OUT_DIR", default_value = "profiles")]
    pub out_dir: PathBuf,
    /// Seed for the simulated rig's noise, instead of the scenario's
    #[arg(long)]
    pub seed: Option<u64>,
    /// Noise that weights the data and gives the ±1σ in step 5: "estimated" from the
    /// residuals (default) or "assumed" as the profile's length_sigma and the pose
    /// sensor's σ give it (see wirecal-calibrate(1) --noise)
    #[arg(long, default_value = "estimated", value_parser = super::value::noise(), hide_possible_values = true)]
    pub noise: crate::calib::Noise,
    /// The drives the simulated rig's winches are: wirecal nodes, or ODrive boards (two axes
    /// each, the built-in winch mechanics) behind the ODrive adapter
    #[arg(long = "as", value_name = "KIND", default_value = "wirecal")]
    pub kind: super::sim::DriveKindArg,
}

pub fn run(args: &Args) -> Result<Output, CliError> {
    // At most one of --sim, --port and --replay: clap's `backend` group sees to it.
    let given_profile = args.profile.as_deref().map(load).transpose()?;
    // Simulated ODrive boards live as long as the wizard.
    let mut sim_drives = None;
    // Backend: ports, and the simulated rig if there is one.
    let mut rig_config = LinkConfig::default();
    let (ports, rig, server, backend_name, profile, profile_source) =
        if !args.ports.is_empty() || args.replay.is_some() || args.rig.is_some() {
            let Some(profile) = given_profile else {
                return Err(CliError::input(
                    "--port, --rig and --replay need --profile (the robot's nominal profile)",
                ));
            };
            let source = args
                .profile
                .as_ref()
                .map(|p| p.display().to_string())
                .unwrap_or_default();
            if let Some(replay) = &args.replay {
                let contents = read_journal_noting(replay)?;
                let t = ReplayTransport::from_contents(replay, &contents, 0)
                    .map_err(CliError::input)?
                    .paced();
                (
                    vec![PortSpec::Transport(Box::new(t))],
                    None,
                    None,
                    format!("replay {}", replay.display()),
                    profile,
                    source,
                )
            } else if let Some(path) = &args.rig {
                let rig = Rig::load(path).map_err(CliError::input)?;
                let ports = rig
                    .link_ports_for(&profile, true)
                    .map_err(CliError::input)?;
                rig_config = rig.link_config(rig_config);
                (
                    ports,
                    None,
                    None,
                    format!("rig {}", path.display()),
                    profile,
                    source,
                )
            } else {
                let ports = args
                    .ports
                    .iter()
                    .map(|p| PortSpec::Serial(SerialConfig::new(p.clone(), args.baud)))
                    .collect();
                let names: Vec<String> =
                    args.ports.iter().map(|p| p.display().to_string()).collect();
                (
                    ports,
                    None,
                    None,
                    format!("serial {}", names.join(",")),
                    profile,
                    source,
                )
            }
        } else {
            let (mut scenario, name) = match &args.sim {
                Some(path) => (
                    Scenario::load(path).map_err(CliError::input)?,
                    format!("sim {}", path.display()),
                ),
                None => (
                    builtin_scenario().map_err(CliError::failed)?,
                    "built-in sim".to_owned(),
                ),
            };
            if let Some(seed) = args.seed {
                scenario.seed = seed;
            }
            let (profile, source) = match (given_profile, &args.profile) {
                (Some(p), Some(path)) => {
                    if p.robot.wire_count() != scenario.nominal.robot.wire_count() {
                        return Err(CliError::input(format!(
                            "--profile {} has {} wires but the simulated rig {}",
                            path.display(),
                            p.robot.wire_count(),
                            scenario.nominal.robot.wire_count()
                        )));
                    }
                    (p, path.display().to_string())
                }
                _ => (
                    scenario.nominal.clone(),
                    match args.sim {
                        Some(_) => format!("{} (the scenario's)", scenario.nominal.robot_name),
                        None => "built-in lab-8x4m.yaml".to_owned(),
                    },
                ),
            };
            let rig = Arc::new(Mutex::new(SimRig::new(&scenario)));
            let (ports, server, name) = match SimDrives::in_process(args.kind.kind(), &rig) {
                None => {
                    let (host_end, rig_end) = pipe_pair();
                    let server = SimServer::spawn_shared(Arc::clone(&rig), rig_end);
                    (
                        vec![PortSpec::Transport(Box::new(host_end))],
                        Some(server),
                        name,
                    )
                }
                Some((ports, drives)) => {
                    let name = format!("{name} as {}", args.kind.kind());
                    sim_drives = Some(drives);
                    (ports, None, name)
                }
            };
            (ports, Some(rig), server, name, profile, source)
        };
    // The session journal: appended to when resuming (after the journal's verdict on its
    // samples, before anything is written to it), else a new one beside the profiles, its
    // name unique.
    check_output_dir("--out-dir", &args.out_dir)?;
    let (restored, journal, set_aside) = match &args.resume {
        Some(p) => {
            check_output("--resume", p, &[], true)?;
            let contents = read_journal_noting(p)?;
            resume::check(&contents, profile.robot.wire_count())
                .map_err(|e| CliError::input(format!("{}: {e}", p.display())))?;
            let Resumed {
                mut journal,
                contents,
                set_aside,
            } = Journal::resume(p).map_err(CliError::input)?;
            if let (Some(cut), Some(side)) = (&contents.cut, &set_aside) {
                let said = format!(
                    "the cut last line from byte {} of {} is kept in {}",
                    cut.offset,
                    p.display(),
                    side.display()
                );
                eprintln!("wirecal: {said}");
                journal.record_action(&said).map_err(CliError::input)?;
            }
            (Some(resume::read(&contents)), journal, set_aside)
        }
        None => {
            let dir = args.out_dir.join("sessions");
            std::fs::create_dir_all(&dir)
                .map_err(|e| CliError::input(format!("{}: {e}", dir.display())))?;
            let stem = format!("{}-{}", profile.robot_name, utc_stamp(SystemTime::now()).0);
            let journal = Journal::create_unique(&dir, &stem).map_err(CliError::input)?;
            (None, journal, None)
        }
    };
    let journal_path = journal.path().to_owned();
    // A serial adapter plugged in after the start is waited for: the wizard shows the port
    // as lost until it appears.
    let config = LinkConfig {
        wait_for_ports: true,
        ..rig_config
    };
    let link = Link::open(ports, config, Some(Box::new(journal))).map_err(CliError::input)?;
    // Telemetry at 50 Hz from every node (winches and the pose sensor).
    let _ = link.broadcast(Message::Rate { hz: 50 });
    let session = Session {
        backend: backend_name,
        simulated: rig.is_some(),
        profile_source,
        out_dir: args.out_dir.to_owned(),
        journal: Some(journal_path.clone()),
        color: std::env::var_os("NO_COLOR").is_none_or(|v| v.is_empty()),
    };
    let mut app = App::new(session, profile);
    app.calib.noise = args.noise;
    // The robot's stored profiles (newest first) are the other places to start from.
    if let Ok(history) = crate::profile::store::history(&args.out_dir, &app.nominal.robot_name) {
        for entry in history.iter().rev() {
            if let Ok(p) = Profile::load(Path::new(&entry.path))
                && p.robot.wire_count() == app.wire_count()
            {
                app.profiles.push((entry.path.clone(), p));
            }
        }
    }
    // Step 1 plans with the reading noise the robot's last calibration estimated, where one
    // did (wirecal plan --noise-from does the same).
    app.planning_noise = app
        .profiles
        .iter()
        .find_map(|(path, p)| p.estimated_length_sigma().map(|s| (path.clone(), s)));
    let mut initial = match restored {
        Some(r) => {
            let fx = resume::restore(&mut app, r);
            if let Some(side) = &set_aside {
                app.notice = Some(format!(
                    "{}; the journal's cut last line is kept in {}",
                    app.notice.take().unwrap_or_default(),
                    side.display()
                ));
            }
            fx
        }
        None => vec![
            crate::wizard::Effect::Journal(crate::wizard::JournalAction::JournalPath(
                journal_path.display().to_string(),
            )),
            crate::wizard::Effect::Journal(crate::wizard::JournalAction::NominalProfile(
                app.nominal.to_yaml(),
            )),
            app.request_plan(),
            crate::wizard::Effect::Journal(crate::wizard::update::reconfig_action(&app)),
        ],
    };
    // The jog ramp stays within what the winches can follow (a replayed rig answers only
    // what it was asked when it was recorded).
    if args.replay.is_none() {
        initial.push(crate::wizard::Effect::QueryWinchLimits(app.wire_count()));
    }
    let mut backend = LinkBackend {
        link,
        rig,
        server,
        store: args.out_dir.clone(),
    };
    let app = crate::wizard::runtime::run(app, &mut backend, initial)
        .map_err(|e| CliError::failed(format!("terminal: {e}")))?;
    if let Some(s) = backend.server.take() {
        s.stop();
    }
    drop(sim_drives.take());
    let mut stdout = format!("journal: {}\n", journal_path.display());
    if let Some(p) = &app.export.written {
        stdout.push_str(&format!("profile: {}\n", p.display()));
    }
    Ok(Output {
        stdout,
        code: exit::SUCCESS,
        note: (app.has_unexported()).then(|| {
            format!(
                "{} captured samples not exported; continue with --resume {}",
                app.poses.captured.len(),
                journal_path.display()
            )
        }),
    })
}
