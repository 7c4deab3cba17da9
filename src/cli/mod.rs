//! The command-line interface: argument definitions (clap) and the commands they run.
//! Commands print to stdout; errors are returned so that `main` can map them to exit codes.

use std::path::PathBuf;

mod calibrate;
mod export;
mod kinematics;
mod plan;
mod profile;
mod replay;
mod sim;
mod statics;
mod wizard;

use clap::{Parser, Subcommand};
use serde::Serialize;

use crate::model::{ForwardOptions, Pose};
use crate::profile::Profile;
use kinematics::{check, fk, ik};

/// Exit codes, stable for scripts.
pub mod exit {
    /// The command did what it was asked.
    pub const SUCCESS: u8 = 0;
    /// The job itself failed, e.g. forward kinematics did not converge.
    pub const FAILED: u8 = 1;
    /// Bad input or usage: a malformed profile, a bad argument, a file that cannot be read.
    pub const BAD_INPUT: u8 = 2;
}

#[derive(Debug, Parser)]
#[command(
    name = "wirecal",
    version,
    about = "Commissioning and calibration of cable-driven parallel robots",
    long_about = "wirecal commissions cable-driven parallel robots (wire robots) after a \
                  reconfiguration: it validates robot profiles, computes pulley-aware \
                  kinematics, and calibrates the geometry.\n\n\
                  Exit codes: 0 success, 1 the job failed (e.g. forward kinematics did not \
                  converge), 2 bad input or usage. Errors go to stderr."
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Validate a robot profile and print a summary (wires, span, mass)
    Check {
        /// Robot profile (YAML, format wirecal-profile/1)
        profile: PathBuf,
    },
    /// Inverse kinematics: cable length, free length, wrap and swivel per wire at a pose
    Ik {
        /// Robot profile (YAML, format wirecal-profile/1)
        #[arg(long)]
        profile: PathBuf,
        /// Platform pose "x y z rx ry rz": position in m, rotation vector (axis × angle) in rad
        #[arg(long, allow_hyphen_values = true)]
        pose: String,
        /// Measured tensions "t1 … tn" in N: also report each cable's unstretched length
        /// (for wires whose profile gives the stiffness `ea`)
        #[arg(long, allow_hyphen_values = true)]
        tensions: Option<String>,
        /// Print JSON in SI units (radians) instead of a table
        #[arg(long)]
        json: bool,
    },
    /// Tension distribution: the tensions that hold the platform at a pose, and their margins
    #[command(
        long_about = "Tension distribution: the wire tensions that hold the platform at a pose \
                      against its weight (mass, centre of mass and gravity from the profile) \
                      plus an optional external wrench, inside every wire's tension range and \
                      as close as possible to the middle of the ranges. The closed-form method \
                      answers when it stays inside the limits, an exact QP otherwise.\n\n\
                      A pose outside the wrench-feasible workspace is an error (exit code 2), \
                      never a wrong tension set. `--json` prints \
                      {\"tensions\":[…],\"feasible\":true,\"margins\":[…],\"method\":…,\"wrench\":[…]}."
    )]
    Tension {
        /// Robot profile (YAML, format wirecal-profile/1)
        #[arg(long)]
        profile: PathBuf,
        /// Platform pose "x y z rx ry rz": position in m, rotation vector (axis × angle) in rad
        #[arg(long, allow_hyphen_values = true)]
        pose: String,
        /// External wrench on the platform "fx fy fz mx my mz" (N, N·m about the platform
        /// origin, world frame), added to the weight
        #[arg(long, allow_hyphen_values = true)]
        wrench: Option<String>,
        /// Print JSON instead of a table
        #[arg(long)]
        json: bool,
    },
    /// Wrench-feasible workspace: bounding box, volume and feasible share, top and side views
    #[command(
        long_about = "Sample the wrench-feasible workspace over a grid of platform positions at \
                      a fixed orientation: a position belongs to it when tensions inside every \
                      wire's range less the margin hold the platform's weight and every platform \
                      point stays clear of its pulley's swivel axis and circle. Reports the \
                      feasible bounding box, the estimated volume and the feasible share of the \
                      sampled region, and draws a top and a side view."
    )]
    Workspace {
        /// Robot profile (YAML, format wirecal-profile/1)
        #[arg(long)]
        profile: PathBuf,
        /// Tension margin, N: every tension at least this far inside its range
        #[arg(long, default_value_t = 0.0)]
        margin: f64,
        /// Grid cells along the longest side of the anchors' bounding box
        #[arg(long, default_value_t = 24)]
        cells: usize,
        /// Platform orientation "rx ry rz" (rotation vector, rad)
        #[arg(long, default_value = "0 0 0", allow_hyphen_values = true)]
        orientation: String,
        /// Least distance of platform points from pulley axes and circles, m (default 2 % of
        /// the anchors' bounding-box diagonal)
        #[arg(long)]
        clearance: Option<f64>,
        /// Print JSON instead of the summary and views
        #[arg(long)]
        json: bool,
    },
    /// Plan calibration poses: N feasible poses that minimise the predicted uncertainty
    #[command(
        long_about = "Plan calibration poses: choose N poses from the wrench-feasible workspace \
                      (with a tension margin; only poses whose straight way from the start pose \
                      stays in it, so that each can be jogged to) that minimise the predicted \
                      uncertainty (the \
                      Cramér–Rao bound, D-optimal) of the free parameters, order them into a short \
                      jog path from the start pose, and report the predicted 1σ per parameter \
                      class. The plan file (format wirecal-plan/1, see wirecal-plan(5)) is what \
                      the wizard's jog-and-hold step follows."
    )]
    Plan {
        /// Robot profile (YAML, format wirecal-profile/1): nominal geometry, reading noise
        /// (length_sigma) and survey priors
        #[arg(long)]
        profile: PathBuf,
        /// Number of poses to plan
        #[arg(long)]
        poses: usize,
        /// Free parameters by class (anchors, attachments, axes, radii, offsets), optionally
        /// per wire: "anchors:w1,w2,offsets"
        #[arg(long, default_value = "anchors,offsets")]
        free: String,
        /// 1σ of the external pose measurement, "position_m,orientation_rad"; without it the
        /// poses are unmeasured and the frame must be fixed by anchor_sigma priors
        #[arg(long, allow_hyphen_values = true)]
        pose_sigma: Option<String>,
        /// Candidate poses drawn from the workspace
        #[arg(long, default_value_t = 2000)]
        candidates: usize,
        /// Largest rotation of a candidate pose, rad
        #[arg(long, default_value_t = 0.3)]
        max_angle: f64,
        /// Tension margin, N: every planned pose keeps each tension at least this far inside
        /// its range (default: 5 % of the narrowest wire's range, so that poses hold with
        /// some reserve rather than at a limit)
        #[arg(long)]
        margin: Option<f64>,
        /// Start of the jog path "x y z rx ry rz" (default: the workspace centre)
        #[arg(long, allow_hyphen_values = true)]
        start: Option<String>,
        /// Seed of the candidate draw
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Write the plan file here (YAML, format wirecal-plan/1)
        #[arg(long)]
        out: Option<PathBuf>,
        /// Print JSON instead of a table
        #[arg(long)]
        json: bool,
    },
    /// Forward kinematics: the platform pose from measured cable lengths
    Fk {
        /// Robot profile (YAML, format wirecal-profile/1)
        #[arg(long)]
        profile: PathBuf,
        /// Cable lengths "s1 … sn" in m, one per wire in profile order (encoder offsets
        /// already removed; see --readings)
        #[arg(long, allow_hyphen_values = true)]
        lengths: String,
        /// The numbers given are encoder readings: subtract each wire's offset first
        #[arg(long)]
        readings: bool,
        /// Start pose "x y z rx ry rz" (default: the workspace centre)
        #[arg(long, allow_hyphen_values = true)]
        start: Option<String>,
        /// Give up after this many Levenberg–Marquardt iterations (exit code 1)
        #[arg(long, default_value_t = ForwardOptions::default().max_iterations)]
        max_iterations: usize,
        /// Print JSON instead of a table
        #[arg(long)]
        json: bool,
    },
    /// Calibrate the robot's geometry from held poses and write the calibrated profile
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
                      lengths, m + (m − offset)·T/EA (the encoder counts unstretched cable)."
    )]
    Calibrate {
        /// Nominal robot profile: the starting guess, with optional *_sigma priors
        #[arg(long)]
        profile: PathBuf,
        /// Samples: a CSV file (see wirecal-samples(5)) or a session journal
        /// (wirecal-session(5)), whose captured samples are used
        #[arg(long)]
        samples: PathBuf,
        /// Stages to run, in order
        #[arg(long, default_value = "explicit,pose,loop,joint")]
        stages: String,
        /// Free parameters by class (anchors, attachments, axes, radii, offsets), optionally
        /// per wire: "anchors:w1,w2,offsets"
        #[arg(long, default_value = "anchors")]
        free: String,
        /// Robust loss on the readings: none, huber or cauchy
        #[arg(long, default_value = "none")]
        loss: String,
        /// Default 1σ of external poses, "position_m,orientation_rad", where a row gives none
        #[arg(long, default_value = "0.01,0.001", allow_hyphen_values = true)]
        pose_sigma: String,
        /// Most iterations per stage
        #[arg(long, default_value_t = 50)]
        max_iterations: usize,
        /// Label of the calibrated profile (default: calibrated)
        #[arg(long)]
        label: Option<String>,
        /// Print the reports as JSON instead of tables
        #[arg(long)]
        json: bool,
        /// Where to write the calibrated profile
        #[arg(long, required_unless_present = "store", conflicts_with = "store")]
        out: Option<PathBuf>,
        /// Instead of --out: keep it in the profile store under this directory, as
        /// <robot>/<UTC time>-<label>.yaml, never overwriting (see `wirecal profile`)
        #[arg(long, value_name = "DIR")]
        store: Option<PathBuf>,
    },
    /// The interactive commissioning wizard (on the built-in simulated lab robot by default)
    #[command(
        long_about = "The interactive commissioning wizard: six steps walk an operator through \
                      a recommissioning. 1 Reconfiguration: what changed (winches moved, new \
                      platform, pulleys replaced, encoders re-homed) sets the free parameters, \
                      the pose plan and the predicted accuracy. 2 Winch placement: the surveyed \
                      geometry, editable, with top and side views. 3 Wire attachment under \
                      impedance control, then pretension. 4 Jog-and-hold pose sequence, samples \
                      captured once the platform settles. 5 Staged calibration with live \
                      residual tables. 6 Export: the calibrated profile, its diff, the push to \
                      the controllers.\n\n\
                      With no backend flag the wizard runs on a simulated lab robot built into \
                      the binary (fixtures/sim/lab-moved.yaml). Every frame, action and sample \
                      goes to a session journal (wirecal-session(5)) under OUT_DIR/sessions; \
                      --resume continues a session that stopped, even after a crash.\n\n\
                      Keys in every step: Space EMERGENCY STOP (every winch at once); R then y \
                      clears it; Tab next step; Shift-Tab back; ? help; q quit (asks first while \
                      captured samples are not exported); Ctrl-C quit.\n\
                      1: Up/Down choose, Enter or x tick, l edit the label, p pick the starting \
                      profile (the one given, or one of the robot's stored profiles).\n\
                      2: arrows move between cells, Enter edit, Esc cancel.\n\
                      3: Up/Down wire, i impedance, p pull and a hook on (simulated rig), Enter \
                      confirm the detected attachment, t pretension all.\n\
                      4: arrows jog x/y, PgUp/PgDn z, r rotate mode, +/- step size, g go to the \
                      next planned pose, Enter hold and capture, e external pose source (sensor, \
                      typed, none), d redo the last sample, s skip a pose.\n\
                      5: a accept, r run again, 1-4 choose the stages (explicit, pose, loop, \
                      joint), Up/Down scroll.\n\
                      6: w write the profile, p push to the controllers.\n\n\
                      Works down to 80x24; NO_COLOR turns colours off."
    )]
    Wizard {
        /// Nominal robot profile (default: the simulated rig's)
        #[arg(long)]
        profile: Option<PathBuf>,
        /// Run on a simulated rig from this scenario file (wirecal-sim/1)
        #[arg(long, value_name = "SCENARIO")]
        sim: Option<PathBuf>,
        /// Serial ports of the rig's nodes (one per node, or one shared bus); one not there
        /// yet is waited for
        #[arg(long = "port", value_name = "DEV", num_args = 1..)]
        ports: Vec<PathBuf>,
        /// Baud rate of the serial ports
        #[arg(long, default_value_t = 115_200)]
        baud: u32,
        /// Play a recorded session journal back as the rig
        #[arg(long, value_name = "SESSION")]
        replay: Option<PathBuf>,
        /// Continue the session of this journal (appended to)
        #[arg(long, value_name = "JOURNAL")]
        resume: Option<PathBuf>,
        /// Where profiles (OUT_DIR/<robot>/) and session journals (OUT_DIR/sessions/) go
        #[arg(long, value_name = "OUT_DIR", default_value = "profiles")]
        out_dir: PathBuf,
        /// Seed for the simulated rig's noise, instead of the scenario's
        #[arg(long)]
        seed: Option<u64>,
    },
    /// Replay a recorded commissioning session headless, or run a script of operator actions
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
                      journal, a script syntax error)."
    )]
    Replay {
        /// Session journal to replay (JSON Lines, wirecal-session(5))
        #[arg(value_name = "SESSION")]
        session: Option<PathBuf>,
        /// Script of operator actions to run instead (wirecal-script(5))
        #[arg(long, value_name = "SCRIPT", requires = "sim")]
        script: Option<PathBuf>,
        /// Scenario of the simulated rig the script runs on (wirecal-sim/1)
        #[arg(long, value_name = "SCENARIO")]
        sim: Option<PathBuf>,
        /// Where the profile goes (OUT/<robot>/)
        #[arg(long, value_name = "DIR", default_value = "replay-out")]
        out: PathBuf,
        /// Where a script session is journaled (default OUT/session.jsonl)
        #[arg(long, value_name = "PATH")]
        journal: Option<PathBuf>,
        /// Expected profile: exit 1 if a parameter differs by more than --tolerance
        #[arg(long, value_name = "PROFILE")]
        check: Option<PathBuf>,
        /// Per-parameter tolerance for --check, m or rad
        #[arg(long, default_value_t = 1e-9)]
        tolerance: f64,
        /// Telemetry rate of a script session, Hz
        #[arg(long, default_value_t = 50)]
        telemetry_hz: u16,
        /// Print a JSON summary instead of text
        #[arg(long)]
        json: bool,
    },
    /// Run a simulated rig from a scenario file; with --pty, serve it on a pseudo-terminal
    #[command(
        long_about = "Run a simulated rig: one winch controller per wire (addresses 1..n) and an \
                      optional pose sensor, with a robot whose true geometry differs from the \
                      nominal profile as the scenario file says (see wirecal-session(5)).\n\n\
                      Without --pty, print what the scenario changes. With --pty, open a \
                      pseudo-terminal, print its path (e.g. /dev/pts/7) on stdout and serve the \
                      protocol there (wirecal-protocol(7)) until SIGINT or SIGTERM."
    )]
    Sim {
        /// Scenario file (YAML, format wirecal-sim/1)
        #[arg(long)]
        scenario: PathBuf,
        /// Serve the protocol on a pseudo-terminal until stopped
        #[arg(long)]
        pty: bool,
        /// Seed for the noise, instead of the scenario's
        #[arg(long)]
        seed: Option<u64>,
    },
    /// The profile store: diff two profiles, list a robot's reconfigurations, store one
    Profile {
        #[command(subcommand)]
        action: ProfileCommand,
    },
    /// Write a profile into the winch controllers: SET what differs, SAVE, read back, verify
    #[command(
        long_about = "Write a profile into the winch controllers. Each controller \
        (wire i of the profile at address i+1) keeps its wire's encoder offset, pulley anchor, \
        axis and radius, attachment and tension limits. wirecal reads what every controller \
        holds, writes what differs, saves it, reads it back and verifies. --dry-run only shows \
        what would change. A failure part-way says which controllers hold the new values and \
        which the old; running the command again finishes the job."
    )]
    Export {
        /// The profile to export
        profile: PathBuf,
        /// Serial port(s) of the controllers
        #[arg(
            long = "port",
            value_name = "DEV",
            required_unless_present = "sim",
            conflicts_with = "sim"
        )]
        ports: Vec<PathBuf>,
        /// Baud rate of the serial ports
        #[arg(long, default_value_t = 115_200)]
        baud: u32,
        /// Export to a simulated rig instead (a scenario file, see `wirecal sim`)
        #[arg(long, value_name = "SCENARIO")]
        sim: Option<PathBuf>,
        /// Show what would change; write nothing
        #[arg(long)]
        dry_run: bool,
        /// Print JSON instead of a table
        #[arg(long)]
        json: bool,
    },
    /// Print a shell completion script (bash, zsh, fish, elvish, powershell)
    Completions { shell: clap_complete::Shell },
}

#[derive(Debug, Subcommand)]
pub enum ProfileCommand {
    /// Per-wire changes from profile A to B, in mm and mrad, with their σ and significance
    Diff {
        a: PathBuf,
        b: PathBuf,
        /// Print JSON instead of a table
        #[arg(long)]
        json: bool,
    },
    /// A robot's reconfigurations over time, from the profile store
    History {
        robot: String,
        /// The store's directory
        #[arg(long, default_value = "profiles")]
        root: PathBuf,
        /// Print JSON instead of a table
        #[arg(long)]
        json: bool,
    },
    /// Keep a profile in the store as <robot>/<UTC time>-<label>.yaml (never overwritten)
    Store {
        profile: PathBuf,
        /// The store's directory
        #[arg(long, default_value = "profiles")]
        root: PathBuf,
    },
}

/// A failed command: what to print on stderr and which exit code to return.
#[derive(Debug)]
pub struct CliError {
    pub code: u8,
    pub message: String,
}

impl CliError {
    pub(crate) fn input(message: impl Into<String>) -> Self {
        CliError {
            code: exit::BAD_INPUT,
            message: message.into(),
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

/// Run a parsed command.
pub fn run(cli: &Cli) -> Result<Output, CliError> {
    match &cli.command {
        Command::Check { profile } => check(&load(profile)?).map(Output::from),
        Command::Ik {
            profile,
            pose,
            tensions,
            json,
        } => {
            let profile = load(profile)?;
            let pose = parse_pose(pose, "--pose")?;
            let tensions = tensions
                .as_deref()
                .map(|t| parse_numbers(t, "--tensions"))
                .transpose()?;
            ik(&profile, &pose, tensions.as_deref(), *json).map(Output::from)
        }
        Command::Tension {
            profile,
            pose,
            wrench,
            json,
        } => {
            let profile = load(profile)?;
            let pose = parse_pose(pose, "--pose")?;
            let wrench = wrench
                .as_deref()
                .map(|w| {
                    let v = parse_numbers(w, "--wrench")?;
                    if v.len() != 6 {
                        return Err(CliError::input(format!(
                            "--wrench: expected 6 numbers \"fx fy fz mx my mz\", got {}",
                            v.len()
                        )));
                    }
                    Ok(nalgebra::Vector6::from_column_slice(&v))
                })
                .transpose()?;
            statics::tension(&profile, &pose, wrench.as_ref(), *json).map(Output::from)
        }
        Command::Workspace {
            profile,
            margin,
            cells,
            orientation,
            clearance,
            json,
        } => {
            let profile = load(profile)?;
            let o = parse_numbers(orientation, "--orientation")?;
            let [rx, ry, rz]: [f64; 3] = o.as_slice().try_into().map_err(|_| {
                CliError::input(format!(
                    "--orientation: expected 3 numbers \"rx ry rz\", got {}",
                    o.len()
                ))
            })?;
            let options = crate::model::workspace::GridOptions {
                region: None,
                cells: *cells,
                orientation: nalgebra::Vector3::new(rx, ry, rz),
                margin: *margin,
                clearance: *clearance,
            };
            statics::workspace(&profile, &options, *json).map(Output::from)
        }
        Command::Plan {
            profile,
            poses,
            free,
            pose_sigma,
            candidates,
            max_angle,
            margin,
            start,
            seed,
            out,
            json,
        } => plan::run(&plan::Args {
            profile,
            poses: *poses,
            free,
            pose_sigma: pose_sigma.as_deref(),
            candidates: *candidates,
            max_angle: *max_angle,
            margin: *margin,
            start: start.as_deref(),
            seed: *seed,
            out: out.as_deref(),
            json: *json,
        }),
        Command::Fk {
            profile,
            lengths,
            readings,
            start,
            max_iterations,
            json,
        } => {
            let profile = load(profile)?;
            let mut values = parse_numbers(lengths, "--lengths")?;
            if *readings {
                if values.len() != profile.robot.wire_count() {
                    return Err(CliError::input(format!(
                        "--lengths: expected {} readings (one per wire), got {}",
                        profile.robot.wire_count(),
                        values.len()
                    )));
                }
                for (v, w) in values.iter_mut().zip(&profile.robot.wires) {
                    *v -= w.offset;
                }
            }
            let start = start
                .as_deref()
                .map(|s| parse_pose(s, "--start"))
                .transpose()?;
            let options = ForwardOptions {
                max_iterations: *max_iterations,
                ..ForwardOptions::default()
            };
            fk(&profile, &values, start.as_ref(), &options, *json)
        }
        Command::Calibrate {
            profile,
            samples,
            stages,
            free,
            loss,
            pose_sigma,
            max_iterations,
            label,
            json,
            out,
            store,
        } => calibrate::run(&calibrate::Args {
            profile,
            samples,
            stages,
            free,
            loss,
            pose_sigma,
            max_iterations: *max_iterations,
            label: label.as_deref(),
            json: *json,
            out: out.as_deref(),
            store: store.as_deref(),
        }),
        Command::Sim {
            scenario,
            pty,
            seed,
        } => sim::run(scenario, *pty, *seed),
        Command::Wizard {
            profile,
            sim,
            ports,
            baud,
            replay,
            resume,
            out_dir,
            seed,
        } => wizard::run(&wizard::Args {
            profile: profile.as_deref(),
            sim: sim.as_deref(),
            ports,
            baud: *baud,
            replay: replay.as_deref(),
            resume: resume.as_deref(),
            out_dir,
            seed: *seed,
        }),
        Command::Replay {
            session,
            script,
            sim,
            out,
            journal,
            check,
            tolerance,
            telemetry_hz,
            json,
        } => replay::run(&replay::Args {
            session: session.as_deref(),
            script: script.as_deref(),
            sim: sim.as_deref(),
            out,
            journal: journal.as_deref(),
            check: check.as_deref(),
            tolerance: *tolerance,
            json: *json,
            telemetry_hz: *telemetry_hz,
        }),
        Command::Profile { action } => profile::run(action),
        Command::Export {
            profile,
            ports,
            baud,
            sim,
            dry_run,
            json,
        } => export::run(profile, ports, *baud, sim.as_deref(), *dry_run, *json),
        Command::Completions { shell } => {
            let mut out = Vec::new();
            clap_complete::generate(
                *shell,
                &mut <Cli as clap::CommandFactory>::command(),
                "wirecal",
                &mut out,
            );
            Ok(String::from_utf8_lossy(&out).into_owned().into())
        }
    }
}

/// Load a profile; warnings about adjusted values go to stderr at once.
pub(crate) fn load(path: &std::path::Path) -> Result<Profile, CliError> {
    let (profile, warnings) =
        Profile::load_with_warnings(path).map_err(|e| CliError::input(e.to_string()))?;
    for w in warnings {
        eprintln!("wirecal: warning: {w}");
    }
    Ok(profile)
}

/// Numbers separated by spaces and/or commas.
pub fn parse_numbers(text: &str, what: &str) -> Result<Vec<f64>, CliError> {
    text.split(|c: char| c.is_whitespace() || c == ',')
        .filter(|t| !t.is_empty())
        .enumerate()
        .map(|(i, t)| match t.parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(v),
            _ => Err(CliError::input(format!(
                "{what}: value {} `{t}` is not a finite number",
                i + 1
            ))),
        })
        .collect()
}

pub fn parse_pose(text: &str, what: &str) -> Result<Pose, CliError> {
    let v = parse_numbers(text, what)?;
    let arr: [f64; 6] = v.as_slice().try_into().map_err(|_| {
        CliError::input(format!(
            "{what}: expected 6 numbers \"x y z rx ry rz\", got {}",
            v.len()
        ))
    })?;
    Ok(Pose::from_array(arr))
}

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
