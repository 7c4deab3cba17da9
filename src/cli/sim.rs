//! `sim`: the simulated rig, described by a scenario file (`wirecal-session(5)` documents the
//! format). With `--pty` it serves the protocol on a pseudo-terminal until it is stopped, so
//! that a serial session can run against it end to end; with `--as odrive` it serves the
//! winches as ODrive boards, one pty each.

use std::fmt::Write as _;
use std::io::Write as _;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use super::{CliError, Output};
use crate::fsutil;
use crate::link::Transport;
use crate::link::adapter::WinchMechanics;
use crate::link::adapter::moteus::{AuxAnalogInput, TensionSensor};
use crate::link::transport::{Pty, PtyGuard};
use crate::rig::{Drive, DriveKind, PoseSensorPort, Rig};
use crate::sim::moteus::{MoteusServer, SimMoteus};
use crate::sim::odrive::{OdriveServer, SIM_FIRMWARE, SIM_MECHANICS, SimOdrives};
use crate::sim::{Scenario, SimRig, SimServer};

/// Run a simulated rig from a scenario file; with --pty, serve it on a pseudo-terminal
#[derive(Debug, clap::Args)]
#[command(
    long_about = "Run a simulated rig: one winch controller per wire (addresses 1..n) and an \
                  optional pose sensor, with a robot whose true geometry differs from the \
                  nominal profile as the scenario file says (see wirecal-session(5)). Wires \
                  whose profile gives mass_per_length hang as elastic catenaries: the winches \
                  read unstretched cable and the tensions of the statics with the cables' \
                  weight.\n\n\
                  Without --pty, print what the scenario changes. With --pty, open a \
                  pseudo-terminal, print its path (e.g. /dev/pts/7) on stdout and serve the \
                  protocol there (wirecal-protocol(7)) until SIGINT or SIGTERM.\n\n\
                  With --pty --as odrive, serve the winches as ODrive boards instead (firmware \
                  0.5.x, the ODrive ASCII protocol; wires 2k and 2k+1 on board k, axes 0 and \
                  1), one pty per board, and the pose sensor, if any, on a pty of its own: \
                  the paths are printed one per line, boards first. The cable tension shows as \
                  motor current through each winch's mechanics (--rig RIG gives them per \
                  wire; otherwise a 30 mm drum, 5:1 gear, 0.083 N·m/A). --write-rig PATH \
                  writes a rig file (wirecal-rig(5)) naming the ptys, for wizard --rig, \
                  export --rig and rig check. With --pty --as moteus, serve them as moteus \
                  controllers (CAN id i for wire i) behind one simulated fdcanusb on a pty, \
                  and the pose sensor, if any, on a pty of its own (the fdcanusb's path \
                  first); --load-cell WIRE,... gives those wires' controllers a load cell on \
                  an aux analog input, read by the rig file's tension_sensor (wirecal-rig(5))."
)]
pub struct Args {
    /// Scenario file (YAML, format wirecal-sim/1)
    #[arg(long)]
    pub scenario: PathBuf,
    /// Serve the protocol on a pseudo-terminal until stopped
    #[arg(long)]
    pub pty: bool,
    /// Seed for the noise, instead of the scenario's
    #[arg(long)]
    pub seed: Option<u64>,
    /// With --pty: the drives to serve the winches as: wirecal nodes on one pty, or ODrive
    /// boards (two axes each, one pty per board)
    #[arg(
        long = "as",
        value_name = "KIND",
        default_value = "wirecal",
        requires = "pty"
    )]
    pub kind: DriveKindArg,
    /// The winches' mechanics (drum, gear, direction, torque constant) from this rig file,
    /// by wire name; without it the simulated winches have the built-in mechanics
    #[arg(long, value_name = "RIG", requires = "pty")]
    pub rig: Option<PathBuf>,
    /// Write a rig file (wirecal-rig(5)) naming the ptys served, for --rig elsewhere
    #[arg(long, value_name = "PATH", requires = "pty")]
    pub write_rig: Option<PathBuf>,
    /// With --as moteus: these wires' controllers have a load cell on an aux analog input,
    /// the one their --rig entry's tension_sensor names, or aux2.0 at 2000 N over the ADC's
    /// range; --write-rig writes their tension_sensor
    #[arg(long, value_name = "WIRE,...", value_delimiter = ',', requires = "pty")]
    pub load_cell: Vec<String>,
}

/// The load cell `sim --load-cell` gives a wire whose `--rig` entry has none: pin 0 of aux2,
/// 2000 N over the ADC's range, 0 N at a reading of zero.
pub const DEFAULT_LOAD_CELL: TensionSensor = TensionSensor {
    input: AuxAnalogInput { port: 2, pin: 0 },
    scale: 2000.0,
    offset: 0.0,
};

/// The drive kinds `sim --as` serves.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum DriveKindArg {
    Wirecal,
    Odrive,
    Moteus,
}

impl DriveKindArg {
    pub fn kind(self) -> DriveKind {
        match self {
            DriveKindArg::Wirecal => DriveKind::Wirecal,
            DriveKindArg::Odrive => DriveKind::Odrive,
            DriveKindArg::Moteus => DriveKind::Moteus,
        }
    }
}

static STOP: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    // Only an atomic store: async-signal-safe.
    STOP.store(true, Ordering::Relaxed);
}

pub fn run(args: &Args) -> Result<Output, CliError> {
    let mut scenario = Scenario::load(&args.scenario).map_err(CliError::input)?;
    if let Some(seed) = args.seed {
        scenario.seed = seed;
    }
    if !args.pty {
        return Ok(summary(&scenario).into());
    }
    if !args.load_cell.is_empty() && args.kind != DriveKindArg::Moteus {
        return Err(CliError::input(
            "--load-cell needs --as moteus: the simulated load cell is a moteus aux analog \
             input (ODrive 0.5 cannot report one; a wirecal node reports its own tension)",
        ));
    }
    install_signal_handlers();
    match args.kind {
        DriveKindArg::Odrive => return serve_odrives(args, &scenario),
        DriveKindArg::Moteus => return serve_moteus(args, &scenario),
        DriveKindArg::Wirecal => {}
    }
    let pty = Pty::open().map_err(CliError::failed)?;
    let path = pty.path().display().to_string();
    let (master, guard) = pty.into_parts();
    if let Some(path) = &args.write_rig {
        let rig = wirecal_rig(&scenario, &path_of(&guard));
        fsutil::write_atomic(path, rig.to_yaml().as_bytes())
            .map_err(|e| CliError::input(format!("--write-rig {}: {e}", path.display())))?;
    }
    let server = SimServer::spawn(SimRig::new(&scenario), master);
    // The path goes out at once (the command's output is otherwise printed when it ends), so
    // that a script can read it and connect.
    let mut stdout = std::io::stdout();
    let _ = writeln!(stdout, "{path}");
    let _ = stdout.flush();
    eprintln!(
        "wirecal: simulating {} ({} winches at 1–{}{}) on {path}; stop with Ctrl-C",
        scenario.nominal.robot_name,
        scenario.truth.wire_count(),
        scenario.truth.wire_count(),
        scenario
            .pose_sensor
            .map(|s| format!(", pose sensor at {}", s.address))
            .unwrap_or_default()
    );
    while !STOP.load(Ordering::Relaxed) {
        std::thread::sleep(Duration::from_millis(50));
    }
    server.stop();
    drop(guard);
    Ok(String::new().into())
}

fn install_signal_handlers() {
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe {
        libc::signal(
            libc::SIGINT,
            on_signal as extern "C" fn(libc::c_int) as libc::sighandler_t,
        );
        libc::signal(
            libc::SIGTERM,
            on_signal as extern "C" fn(libc::c_int) as libc::sighandler_t,
        );
    }
}

fn path_of(guard: &PtyGuard) -> PathBuf {
    guard.path().to_owned()
}

/// The rig file of what is served: wire i's drive is `kind`, on port and axis `place(i)`,
/// with `mechanics(i)` (wirecal nodes: none); the pose sensor, if the scenario has one, on
/// `sensor_port`.
fn served_rig(
    scenario: &Scenario,
    kind: DriveKind,
    place: impl Fn(usize) -> (PathBuf, u32),
    mechanics: impl Fn(usize) -> Option<WinchMechanics>,
    sensor_port: Option<PathBuf>,
) -> Rig {
    Rig {
        robot: scenario.nominal.robot_name.clone(),
        drives: scenario
            .nominal
            .robot
            .wires
            .iter()
            .enumerate()
            .map(|(i, w)| {
                let (port, axis) = place(i);
                Drive {
                    wire: w.name.clone(),
                    kind,
                    port,
                    axis,
                    baud: crate::rig::DEFAULT_BAUD,
                    mechanics: mechanics(i),
                    tension_sensor: None,
                    line: None,
                }
            })
            .collect(),
        pose_sensor: scenario
            .pose_sensor
            .zip(sensor_port)
            .map(|(s, port)| PoseSensorPort {
                port,
                address: s.address.0,
                baud: crate::rig::DEFAULT_BAUD,
            }),
        source: String::new(),
    }
}

/// The rig file of a scenario served as wirecal nodes on one pty.
fn wirecal_rig(scenario: &Scenario, port: &std::path::Path) -> Rig {
    served_rig(
        scenario,
        DriveKind::Wirecal,
        |i| (port.to_owned(), i as u32 + 1),
        |_| None,
        Some(port.to_owned()),
    )
}

/// Serve the scenario's winches as ODrive boards (wires 2k and 2k+1 on board k), one pty
/// per board, and its pose sensor, if any, on a pty of its own; print the paths, boards
/// first, one per line.
fn serve_odrives(args: &Args, scenario: &Scenario) -> Result<Output, CliError> {
    let given = given_rig(args)?;
    let names: Vec<String> = scenario
        .nominal
        .robot
        .wires
        .iter()
        .map(|w| w.name.clone())
        .collect();
    let mechanics = |i: usize| {
        given
            .as_ref()
            .and_then(|r| r.drive(&names[i]))
            .and_then(|d| d.mechanics)
            .unwrap_or(SIM_MECHANICS)
    };
    let odrives = SimOdrives::new(SimRig::new(scenario), mechanics);
    let mut masters: Vec<Box<dyn Transport>> = Vec::new();
    let mut guards = Vec::new();
    for _ in 0..odrives.board_count() {
        let (master, guard) = Pty::open().map_err(CliError::failed)?.into_parts();
        masters.push(Box::new(master));
        guards.push(guard);
    }
    let sensor = match scenario.pose_sensor {
        Some(_) => Some(Pty::open().map_err(CliError::failed)?.into_parts()),
        None => None,
    };
    let rig = served_rig(
        scenario,
        DriveKind::Odrive,
        |i| {
            let (board, axis) = SimOdrives::place(i);
            (path_of(&guards[board]), axis)
        },
        |i| Some(mechanics(i)),
        sensor.as_ref().map(|(_, g)| path_of(g)),
    );
    if let Some(path) = &args.write_rig {
        fsutil::write_atomic(path, rig.to_yaml().as_bytes())
            .map_err(|e| CliError::input(format!("--write-rig {}: {e}", path.display())))?;
    }
    let (sensor_master, sensor_guard) = match sensor {
        Some((m, g)) => (Some(Box::new(m) as Box<dyn Transport>), Some(g)),
        None => (None, None),
    };
    let server = OdriveServer::spawn(odrives, masters, sensor_master);
    let mut stdout = std::io::stdout();
    for g in guards.iter().chain(sensor_guard.iter()) {
        let _ = writeln!(stdout, "{}", g.path().display());
    }
    let _ = stdout.flush();
    eprintln!(
        "wirecal: simulating {} as {} ODrive boards (firmware {SIM_FIRMWARE}, wires 2k and 2k+1 \
         on board k){}; stop with Ctrl-C",
        scenario.nominal.robot_name,
        guards.len(),
        sensor_guard
            .as_ref()
            .map(|g| format!(", pose sensor on {}", g.path().display()))
            .unwrap_or_default()
    );
    while !STOP.load(Ordering::Relaxed) {
        std::thread::sleep(Duration::from_millis(50));
    }
    server.stop();
    drop(guards);
    drop(sensor_guard);
    Ok(String::new().into())
}

/// The rig file of `--rig`, if given.
fn given_rig(args: &Args) -> Result<Option<Rig>, CliError> {
    args.rig
        .as_deref()
        .map(Rig::load)
        .transpose()
        .map_err(CliError::input)
}

/// The rig's winches' mechanics: from the rig file given, by wire name, or the built-in ones.
fn mechanics_for(args: &Args, scenario: &Scenario) -> Result<Vec<WinchMechanics>, CliError> {
    let given = given_rig(args)?;
    Ok(scenario
        .nominal
        .robot
        .wires
        .iter()
        .map(|w| {
            given
                .as_ref()
                .and_then(|r| r.drive(&w.name))
                .and_then(|d| d.mechanics)
                .unwrap_or(SIM_MECHANICS)
        })
        .collect())
}

/// The load cell of each wire (`None`: none), from `--load-cell`: the wire's `--rig` entry's
/// tension sensor, or [`DEFAULT_LOAD_CELL`]. A name that is not one of the scenario's wires
/// is a usage error.
fn load_cells_for(
    args: &Args,
    scenario: &Scenario,
) -> Result<Vec<Option<TensionSensor>>, CliError> {
    let names = scenario.nominal.robot.wire_names();
    if let Some(bad) = args.load_cell.iter().find(|w| !names.contains(&w.as_str())) {
        return Err(CliError::input(format!(
            "--load-cell {bad}: the scenario's robot has no wire `{bad}` (wires: {})",
            names.join(", ")
        )));
    }
    let given = given_rig(args)?;
    Ok(names
        .iter()
        .map(|name| {
            args.load_cell.iter().any(|w| w == name).then(|| {
                given
                    .as_ref()
                    .and_then(|r| r.drive(name))
                    .and_then(|d| d.tension_sensor)
                    .unwrap_or(DEFAULT_LOAD_CELL)
            })
        })
        .collect())
}

/// Serve the scenario's winches as moteus controllers (CAN id i + 1 for wire i) behind one
/// fdcanusb on a pty, and its pose sensor, if any, on a pty of its own; print the paths.
fn serve_moteus(args: &Args, scenario: &Scenario) -> Result<Output, CliError> {
    let mechanics = mechanics_for(args, scenario)?;
    let sensors = load_cells_for(args, scenario)?;
    let rig = std::sync::Arc::new(std::sync::Mutex::new(SimRig::new(scenario)));
    let mut moteus = SimMoteus::new_shared(rig, |i| mechanics[i]);
    for (i, sensor) in sensors.iter().enumerate() {
        if let Some(s) = sensor {
            moteus.set_tension_sensor(i, *s);
        }
    }
    let (master, guard) = Pty::open().map_err(CliError::failed)?.into_parts();
    let sensor = match scenario.pose_sensor {
        Some(_) => Some(Pty::open().map_err(CliError::failed)?.into_parts()),
        None => None,
    };
    if let Some(path) = &args.write_rig {
        let mut rig = served_rig(
            scenario,
            DriveKind::Moteus,
            |i| (path_of(&guard), SimMoteus::can_id(i)),
            |i| Some(mechanics[i]),
            sensor.as_ref().map(|(_, g)| path_of(g)),
        );
        for (d, s) in rig.drives.iter_mut().zip(&sensors) {
            d.tension_sensor = *s;
        }
        fsutil::write_atomic(path, rig.to_yaml().as_bytes())
            .map_err(|e| CliError::input(format!("--write-rig {}: {e}", path.display())))?;
    }
    let (sensor_master, sensor_guard) = match sensor {
        Some((m, g)) => (Some(Box::new(m) as Box<dyn Transport>), Some(g)),
        None => (None, None),
    };
    let server = MoteusServer::spawn(moteus, Box::new(master), sensor_master);
    let mut stdout = std::io::stdout();
    for g in std::iter::once(&guard).chain(sensor_guard.iter()) {
        let _ = writeln!(stdout, "{}", g.path().display());
    }
    let _ = stdout.flush();
    eprintln!(
        "wirecal: simulating {} as {} moteus controllers (CAN ids 1–{}) behind an fdcanusb on {}{}; \
         stop with Ctrl-C",
        scenario.nominal.robot_name,
        mechanics.len(),
        mechanics.len(),
        guard.path().display(),
        sensor_guard
            .as_ref()
            .map(|g| format!(", pose sensor on {}", g.path().display()))
            .unwrap_or_default()
    );
    while !STOP.load(Ordering::Relaxed) {
        std::thread::sleep(Duration::from_millis(50));
    }
    server.stop();
    drop(guard);
    drop(sensor_guard);
    Ok(String::new().into())
}

fn summary(s: &Scenario) -> String {
    let mut out = String::new();
    let _ = writeln!(out, "robot        {}", s.nominal.robot_name);
    let _ = writeln!(out, "seed         {}", s.seed);
    let _ = writeln!(
        out,
        "noise        length {} m, tension {} N (1σ)",
        s.length_noise, s.tension_noise
    );
    let sagging = s
        .truth
        .wires
        .iter()
        .filter(|w| w.mass_per_length > 0.0)
        .count();
    if sagging > 0 {
        let _ = writeln!(
            out,
            "cables       {sagging} of {} sag (mass_per_length): elastic catenaries, the winches \
             read unstretched cable",
            s.truth.wire_count()
        );
    }
    match s.pose_sensor {
        Some(p) => {
            let _ = writeln!(
                out,
                "pose sensor  address {}, σ {} m, {} rad",
                p.address, p.sigma_position, p.sigma_orientation
            );
        }
        None => {
            let _ = writeln!(out, "pose sensor  none");
        }
    }
    let p = s.start_pose.to_array().map(|v| format!("{:.4}", v + 0.0));
    let _ = writeln!(out, "start pose   [{}] (m, rad)", p.join(", "));
    let _ = writeln!(
        out,
        "{:<8} {:>4}  {:>26}  {:>26}  {:>10}",
        "wire", "addr", "anchor moved m", "attachment moved m", "rehomed m"
    );
    for (i, (t, n)) in s.truth.wires.iter().zip(&s.nominal.robot.wires).enumerate() {
        let da = t.anchor - n.anchor;
        let db = t.attachment - n.attachment;
        let _ = writeln!(
            out,
            "{:<8} {:>4}  [{:>7.3} {:>7.3} {:>7.3}]  [{:>7.3} {:>7.3} {:>7.3}]  {:>10.4}",
            n.name,
            i + 1,
            da.x,
            da.y,
            da.z,
            db.x,
            db.y,
            db.z,
            s.rehoming[i]
        );
    }
    out
}
