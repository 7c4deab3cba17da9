//! `wizard`: the interactive commissioning wizard. With no backend flag it runs on the
//! built-in simulated lab robot (scenario and profile compiled into the binary), so it works
//! from any directory.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::SystemTime;

use super::{CliError, Output, exit, load};
use crate::link::journal::{Journal, read_journal};
use crate::link::protocol::Message;
use crate::link::sim::{Scenario, SimRig, SimServer};
use crate::link::transport::pipe_pair;
use crate::link::{Link, LinkConfig, PortSpec, ReplayTransport, SerialConfig};
use crate::profile::Profile;
use crate::profile::store::utc_stamp;
use crate::wizard::runtime::LinkBackend;
use crate::wizard::{App, Session, resume};

/// The built-in rig: the lab robot after a reconfiguration (`fixtures/sim/lab-moved.yaml`).
pub const BUILTIN_SCENARIO: &str = include_str!("../../fixtures/sim/lab-moved.yaml");
pub const BUILTIN_PROFILE: &str = include_str!("../../profiles/lab-8x4m.yaml");

/// The built-in scenario, parsed.
pub fn builtin_scenario() -> Result<Scenario, String> {
    let profile =
        Profile::parse(BUILTIN_PROFILE, "built-in lab-8x4m.yaml").map_err(|e| e.to_string())?;
    Scenario::parse(BUILTIN_SCENARIO, "built-in lab-moved.yaml", profile).map_err(|e| e.to_string())
}

pub struct Args<'a> {
    pub profile: Option<&'a Path>,
    pub sim: Option<&'a Path>,
    pub ports: &'a [PathBuf],
    pub baud: u32,
    pub replay: Option<&'a Path>,
    pub resume: Option<&'a Path>,
    pub out_dir: &'a Path,
    pub seed: Option<u64>,
}

fn failed(message: String) -> CliError {
    CliError {
        code: exit::FAILED,
        message,
    }
}

pub fn run(args: &Args) -> Result<Output, CliError> {
    let chosen = usize::from(args.sim.is_some())
        + usize::from(!args.ports.is_empty())
        + usize::from(args.replay.is_some());
    if chosen > 1 {
        return Err(CliError::input(
            "give one of --sim, --port and --replay (none: the built-in simulated rig)",
        ));
    }
    let given_profile = args.profile.map(load).transpose()?;
    // Backend: ports, and the simulated rig if there is one.
    let (ports, rig, server, backend_name, profile, profile_source) = if !args.ports.is_empty()
        || args.replay.is_some()
    {
        let Some(profile) = given_profile else {
            return Err(CliError::input(
                "--port and --replay need --profile (the robot's nominal profile)",
            ));
        };
        let source = args
            .profile
            .map(|p| p.display().to_string())
            .unwrap_or_default();
        if let Some(replay) = args.replay {
            let t = ReplayTransport::from_journal(replay, 0)
                .map_err(|e| CliError::input(e.to_string()))?
                .paced();
            (
                vec![PortSpec::Transport(Box::new(t))],
                None,
                None,
                format!("replay {}", replay.display()),
                profile,
                source,
            )
        } else {
            let ports = args
                .ports
                .iter()
                .map(|p| PortSpec::Serial(SerialConfig::new(p.clone(), args.baud)))
                .collect();
            let names: Vec<String> = args.ports.iter().map(|p| p.display().to_string()).collect();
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
        let (mut scenario, name) = match args.sim {
            Some(path) => (
                Scenario::load(path).map_err(|e| CliError::input(e.to_string()))?,
                format!("sim {}", path.display()),
            ),
            None => (
                builtin_scenario().map_err(failed)?,
                "built-in sim".to_owned(),
            ),
        };
        if let Some(seed) = args.seed {
            scenario.seed = seed;
        }
        let (profile, source) = match (given_profile, args.profile) {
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
        let (host_end, rig_end) = pipe_pair();
        let rig = Arc::new(Mutex::new(SimRig::new(&scenario)));
        let server = SimServer::spawn_shared(Arc::clone(&rig), rig_end);
        (
            vec![PortSpec::Transport(Box::new(host_end))],
            Some(rig),
            Some(server),
            name,
            profile,
            source,
        )
    };
    // The session journal: appended to when resuming, else a new one beside the profiles.
    let journal_path = match args.resume {
        Some(p) => p.to_owned(),
        None => {
            let dir = args.out_dir.join("sessions");
            std::fs::create_dir_all(&dir)
                .map_err(|e| CliError::input(format!("{}: {e}", dir.display())))?;
            dir.join(format!(
                "{}-{}.jsonl",
                profile.robot_name,
                utc_stamp(SystemTime::now()).0
            ))
        }
    };
    let restored = match args.resume {
        Some(p) => Some(resume::read(
            &read_journal(p).map_err(|e| CliError::input(e.to_string()))?,
        )),
        None => None,
    };
    let journal = Journal::open(&journal_path).map_err(|e| CliError::input(e.to_string()))?;
    // A serial adapter plugged in after the start is waited for: the wizard shows the port
    // as lost until it appears.
    let config = LinkConfig {
        wait_for_ports: true,
        ..LinkConfig::default()
    };
    let link = Link::open(ports, config, Some(Box::new(journal)))
        .map_err(|e| CliError::input(e.to_string()))?;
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
    // The robot's stored profiles (newest first) are the other places to start from.
    if let Ok(history) = crate::profile::store::history(args.out_dir, &app.nominal.robot_name) {
        for entry in history.iter().rev() {
            if let Ok(p) = Profile::load(Path::new(&entry.path))
                && p.robot.wire_count() == app.wire_count()
            {
                app.profiles.push((entry.path.clone(), p));
            }
        }
    }
    let mut initial = match restored {
        Some(r) => resume::restore(&mut app, r),
        None => vec![
            crate::wizard::Effect::Journal(format!(
                "{} {}",
                crate::wizard::headless::JOURNAL_ACTION,
                journal_path.display()
            )),
            crate::wizard::Effect::Journal(format!(
                "{} {}",
                crate::wizard::headless::NOMINAL_ACTION,
                app.nominal.to_yaml()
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
    let mut backend = LinkBackend { link, rig, server };
    let app = crate::wizard::runtime::run(app, &mut backend, initial)
        .map_err(|e| failed(format!("terminal: {e}")))?;
    if let Some(s) = backend.server.take() {
        s.stop();
    }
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
