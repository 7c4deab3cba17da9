//! `update(app, msg) -> effects`: the wizard's whole behaviour, pure. Keys, link events,
//! calibration progress and clock ticks come in as [`Msg`]; what should happen outside (link
//! commands, journal records, the calibration worker, files) goes out as [`Effect`]s, which
//! the runtime carries out. Nothing here touches a terminal, a port or a clock.

use std::path::PathBuf;

use crossterm::event::{KeyCode, KeyEvent, KeyEventKind, KeyModifiers};
use nalgebra::{Vector3, Vector6};

use crate::calib::output::{Provenance, calibrated_profile, sha256_hex};
use crate::calib::report::{IterationReport, StageReport};
use crate::calib::samples::{ExternalPose, write_csv};
use crate::calib::stage::Options;
use crate::calib::{Calibration, Loss, Problem, Sample, Stage};
use crate::link::protocol::{Faults, Message, NakCode};
use crate::link::{LinkEvent, LinkHealth};
use crate::model::statics::{TensionSolver, platform_wrench};
use crate::model::workspace::{Checker, default_clearance, way_step};
use crate::model::{ForwardOptions, Pose, Robot, forward_kinematics, inverse_kinematics, jacobian};
use crate::profile::Profile;

use super::app::{
    App, AttachPhase, Captured, Editing, ExternalSource, HoldSample, JOG_STEPS, Motion, Overlay,
    PLACEMENT_COLUMNS, SILENT_AFTER, Step, TextInput, auto_stages,
};
use super::plan::{Change, Plan, PlanRequest};

/// Everything that can happen to the wizard.
#[derive(Debug)]
pub enum Msg {
    Key(KeyEvent),
    /// The clock: wizard time now, s.
    Tick(f64),
    Link(LinkEvent),
    /// Progress of calibration worker `job`.
    Calib {
        job: u64,
        event: CalibMsg,
    },
    /// The profile was written (its path), or why not.
    Exported(Result<PathBuf, String>),
    /// The push to the controllers finished: one line per winch, and whether all verified.
    Pushed {
        lines: Vec<String>,
        ok: bool,
    },
    /// Each winch's `speed.max` (m/s), as far as it answered.
    WinchLimits(Vec<Option<f64>>),
    /// The pose plan of request `job`.
    Planned {
        job: u64,
        result: Result<Box<Plan>, String>,
    },
}

/// What the calibration worker reports.
#[derive(Debug)]
pub enum CalibMsg {
    StageStarted(Stage),
    Iteration(Stage, IterationReport),
    StageFinished(StageReport),
    Done(Result<Box<Calibration>, String>),
}

/// What the wizard asks the outside world to do.
#[derive(Debug, Clone)]
pub enum Effect {
    /// Stop every winch at once.
    Estop,
    /// Ask the `n` winches their speed limit; answered with [`Msg::WinchLimits`].
    QueryWinchLimits(usize),
    /// Clear every latched fault on every winch.
    ClearFaults,
    /// Command a mode (one of the mode messages) on wire `wire` (0-based).
    Mode {
        wire: usize,
        mode: Message,
    },
    /// Position setpoints (readings, m) for every wire, in wire order.
    Positions(Vec<f64>),
    /// The simulated operator pulls cable out of a winch by hand.
    SimPull {
        wire: usize,
        metres: f64,
    },
    /// The simulated operator hooks a wire onto the platform.
    SimAttach {
        wire: usize,
    },
    /// Journal an operator action or a wizard decision.
    Journal(String),
    /// Journal a captured sample (flushed to disk).
    JournalSample(Sample),
    StartCalibration {
        job: u64,
        problem: Box<Problem>,
        options: Options,
    },
    /// Store the profile as `<dir>/<robot>/<UTC time>-<label>.yaml` (the profile store:
    /// never over an earlier one), with the session journal's hash as provenance.
    WriteProfile {
        profile: Box<Profile>,
        dir: PathBuf,
        journal: Option<PathBuf>,
    },
    /// Push the profile to the winch controllers and verify.
    Push(Box<Profile>),
    /// Plan the poses on a worker thread; answer with [`Msg::Planned`].
    Plan(Box<PlanRequest>),
    Quit,
}

/// Impedance for attaching: soft enough to pull out by hand.
pub const ATTACH_STIFFNESS: f64 = 50.0;
pub const ATTACH_DAMPING: f64 = 5.0;
pub const ATTACH_PRETENSION: f64 = 5.0;
/// A tension rise this large within [`ATTACH_WINDOW`] while in impedance means "hooked on".
pub const ATTACH_STEP: f64 = 15.0;
pub const ATTACH_WINDOW: f64 = 0.5;
/// Paid out this much in impedance: the wire was pulled.
pub const PULLED_OUT: f64 = 0.02;
/// How far the simulated operator pulls per key press, m.
pub const SIM_PULL: f64 = 0.3;
/// Settling: the platform holds still this long …
pub const DWELL: f64 = 1.0;
/// … with every winch slower than this, m/s …
pub const SETTLE_SPEED: f64 = 0.002;
/// … and every tension's standard deviation below this, N, or below
/// [`SETTLE_TENSION_SHARE`] of the wire's maximum tension where that is more (a 3 t crane's
/// load cells are noisier than a lab winch's).
pub const SETTLE_TENSION_SD: f64 = 5.0;
pub const SETTLE_TENSION_SHARE: f64 = 0.005;
/// Ramp of the commanded pose towards the jog target on a lab-sized robot: m/s and rad/s.
pub const JOG_SPEED: (f64, f64) = (0.15, 0.15);
/// On a larger robot the linear ramp crosses the anchors' widest extent in about this
/// long, s: a field robot 100 m across is not jogged at lab pace …
pub const JOG_CROSSING: f64 = 60.0;
/// … but never faster than this, m/s.
pub const JOG_SPEED_MAX: f64 = 2.0;

/// The share of the slowest winch's `speed.max` the linear ramp may use: a cable's rate is
/// at most the platform's speed plus its turn times the attachment radius, and winches that
/// saturate lag by different amounts, pulling the platform off the way that was checked.
pub const JOG_WINCH_SHARE: f64 = 0.5;

/// The jog ramp for `robot` whose slowest winch does `winch_speed_max` m/s (if known): m/s
/// and rad/s.
pub fn jog_speed(robot: &crate::model::Robot, winch_speed_max: Option<f64>) -> (f64, f64) {
    let mut lo = nalgebra::Vector3::repeat(f64::INFINITY);
    let mut hi = nalgebra::Vector3::repeat(f64::NEG_INFINITY);
    for w in &robot.wires {
        lo = lo.inf(&w.anchor);
        hi = hi.sup(&w.anchor);
    }
    let span = (hi - lo).max();
    let linear = if span.is_finite() {
        (span / JOG_CROSSING).clamp(JOG_SPEED.0, JOG_SPEED_MAX)
    } else {
        JOG_SPEED.0
    };
    let linear = match winch_speed_max {
        Some(v) => linear.min(JOG_WINCH_SHARE * v),
        None => linear,
    };
    (linear, JOG_SPEED.1)
}
/// Stay this far inside the anchors' box, m.
pub const BOX_MARGIN: f64 = 0.05;

/// The tensions that hold the platform at `pose` on the nominal robot (the statics'
/// distribution: closed form, else the QP), N per wire. Where no distribution inside the
/// limits exists, a fixed share of each wire's range (the wizard still refuses to jog there).
pub fn hold_tensions(robot: &Robot, pose: &Pose) -> Vec<f64> {
    let solved = inverse_kinematics(robot, pose).ok().and_then(|k| {
        let mut solver = TensionSolver::new(robot).ok()?;
        solver
            .solve(&jacobian(&k), &platform_wrench(robot, pose, None))
            .ok()
    });
    match solved {
        Some(d) => d
            .tensions
            .iter()
            .zip(&robot.wires)
            .map(|(t, w)| t.clamp(w.tension.min, w.tension.max))
            .collect(),
        None => robot
            .wires
            .iter()
            .map(|w| w.tension.min + 0.025 * (w.tension.max - w.tension.min))
            .collect(),
    }
}

/// Where the wizard believes the platform is: the pose sensor, else forward kinematics of
/// the readings on the nominal, else the commanded pose.
pub fn believed_pose(app: &App) -> Pose {
    app.pose_sensor
        .map(|(_, p, _)| Pose::from_array(p))
        .or(app.poses.fk_estimate)
        .unwrap_or(app.poses.commanded)
}

/// Apply one message. Returns what the runtime should do, in order.
pub fn update(app: &mut App, msg: Msg) -> Vec<Effect> {
    let mut fx = Vec::new();
    match msg {
        Msg::Key(key) => {
            if key.kind != KeyEventKind::Release {
                on_key(app, key, &mut fx);
            }
        }
        Msg::Tick(now) => on_tick(app, now, &mut fx),
        Msg::Link(event) => on_link(app, event, &mut fx),
        Msg::Calib { job, event } => on_calib(app, job, event, &mut fx),
        Msg::Exported(result) => match result {
            Ok(path) => {
                fx.push(Effect::Journal(format!(
                    "wizard.exported {}",
                    path.display()
                )));
                app.notice = Some(format!("wrote {}", path.display()));
                app.export.written = Some(path);
                app.export.error = None;
            }
            Err(e) => app.export.error = Some(e),
        },
        Msg::WinchLimits(limits) => {
            app.winch_speed_max = limits
                .into_iter()
                .flatten()
                .filter(|v| v.is_finite() && *v > 0.0)
                .reduce(f64::min);
        }
        Msg::Planned { job, result } => {
            if job == app.plan_job {
                on_planned(app, result, &mut fx);
            }
        }
        Msg::Pushed { lines, ok } => {
            app.export.pushing = false;
            app.notice = Some(if ok {
                "pushed to every controller and verified".into()
            } else {
                "push incomplete: see the table".into()
            });
            fx.push(Effect::Journal(format!("wizard.pushed ok={ok}")));
            app.export.pushed = Some(lines);
        }
    }
    fx
}

// ---------------------------------------------------------------------------------------------
// Keys
// ---------------------------------------------------------------------------------------------

fn on_key(app: &mut App, key: KeyEvent, fx: &mut Vec<Effect>) {
    // The emergency stop comes first, whatever else is open.
    if key.code == KeyCode::Char(' ') {
        engage_estop(app, fx, "operator pressed Space");
        return;
    }
    let ctrl = key.modifiers.contains(KeyModifiers::CONTROL);
    if ctrl && key.code == KeyCode::Char('c') {
        if app.overlay == Overlay::QuitConfirm || !app.has_unexported() {
            quit(app, fx);
        } else {
            app.overlay = Overlay::QuitConfirm;
        }
        return;
    }
    if app.estop.clear_armed {
        app.estop.clear_armed = false;
        if key.code == KeyCode::Char('y') {
            app.estop.engaged = false;
            app.notice = Some("emergency stop cleared: the winches are idle".into());
            fx.push(Effect::ClearFaults);
            fx.push(Effect::Journal("wizard.estop-cleared".into()));
        } else {
            app.notice = Some("emergency stop stays engaged".into());
        }
        return;
    }
    match app.overlay {
        Overlay::Help => {
            if matches!(
                key.code,
                KeyCode::Esc | KeyCode::Char('?') | KeyCode::Char('q') | KeyCode::Enter
            ) {
                app.overlay = Overlay::None;
            }
            return;
        }
        Overlay::QuitConfirm => {
            match key.code {
                KeyCode::Char('y') => quit(app, fx),
                _ => app.overlay = Overlay::None,
            }
            return;
        }
        Overlay::None => {}
    }
    if app.input.is_some() {
        on_text_key(app, key, fx);
        return;
    }
    match key.code {
        KeyCode::Char('?') => {
            app.overlay = Overlay::Help;
            return;
        }
        KeyCode::Char('q') => {
            if app.has_unexported() {
                app.overlay = Overlay::QuitConfirm;
            } else {
                quit(app, fx);
            }
            return;
        }
        KeyCode::Char('R') if app.estop.engaged => {
            app.estop.clear_armed = true;
            app.notice =
                Some("clear the emergency stop? Check the rig is safe, then press y".into());
            return;
        }
        KeyCode::Tab => {
            go_next(app, fx);
            return;
        }
        KeyCode::BackTab => {
            if let Some(prev) = app.step.previous() {
                enter_step(app, prev, fx);
            }
            return;
        }
        _ => {}
    }
    match app.step {
        Step::Reconfiguration => reconfig_key(app, key, fx),
        Step::Placement => placement_key(app, key),
        Step::Attachment => attach_key(app, key, fx),
        Step::Poses => poses_key(app, key, fx),
        Step::Calibration => calib_key(app, key, fx),
        Step::Export => export_key(app, key, fx),
    }
}

fn quit(app: &mut App, fx: &mut Vec<Effect>) {
    app.overlay = Overlay::None;
    app.quit = true;
    fx.push(Effect::Journal("wizard.quit".into()));
    fx.push(Effect::Quit);
}

pub fn engage_estop(app: &mut App, fx: &mut Vec<Effect>, why: &str) {
    fx.push(Effect::Estop);
    if !app.estop.engaged {
        fx.push(Effect::Journal(format!("wizard.estop {why}")));
    }
    app.estop.engaged = true;
    app.estop.clear_armed = false;
    app.poses.motion = Motion::Idle;
    app.poses.capture_armed = false;
    app.poses.then = None;
    app.poses.base = None;
    app.poses.window.clear();
    app.attach.pretensioned = false;
    app.notice = Some("EMERGENCY STOP: every winch stopped. R then y clears it".into());
}

/// Refuse a command to the rig while the emergency stop is engaged.
fn rig_blocked(app: &mut App) -> bool {
    if app.estop.engaged {
        app.notice = Some("emergency stop engaged: R then y clears it first".into());
    }
    app.estop.engaged
}

fn go_next(app: &mut App, fx: &mut Vec<Effect>) {
    let Some(next) = app.step.next() else {
        return;
    };
    if let Some(reason) = blocker(app) {
        app.notice = Some(reason);
        return;
    }
    enter_step(app, next, fx);
}

/// Why the current step cannot be left forwards, if it cannot.
pub fn blocker(app: &App) -> Option<String> {
    match app.step {
        Step::Reconfiguration => app.plan.as_ref().err().cloned(),
        Step::Placement => super::view::placement::geometry_errors(&app.nominal)
            .first()
            .cloned(),
        Step::Attachment => {
            let slack = app.slack_wires();
            if !slack.is_empty() {
                let names: Vec<&str> = slack
                    .iter()
                    .map(|&i| app.nominal.robot.wires[i].name.as_str())
                    .collect();
                Some(format!(
                    "not while a wire is slack or unattached: {}",
                    names.join(", ")
                ))
            } else if !app.attach.pretensioned {
                Some("pretension the wires first (t)".into())
            } else {
                None
            }
        }
        Step::Poses => {
            let need = app.minimum_samples();
            (app.poses.captured.len() < need).then(|| {
                format!(
                    "capture at least {need} samples first ({} so far)",
                    app.poses.captured.len()
                )
            })
        }
        Step::Calibration => {
            (!app.calib.accepted).then(|| "accept the calibration first (a)".into())
        }
        Step::Export => None,
    }
}

pub fn enter_step(app: &mut App, step: Step, fx: &mut Vec<Effect>) {
    if step == app.step {
        return;
    }
    if app.step == Step::Poses {
        app.poses.capture_armed = false;
        if app.poses.motion == Motion::Jogging {
            app.poses.target = app.poses.commanded;
        }
        app.poses.then = None;
    }
    app.step = step;
    app.notice = None;
    fx.push(Effect::Journal(format!("wizard.step {}", step.index() + 1)));
    if step == Step::Calibration {
        let ids: Vec<String> = app
            .poses
            .captured
            .iter()
            .map(|c| c.sample.id.clone())
            .collect();
        if !app.calib.running && (app.calib.result.is_none() || ids != app.calib.sample_ids) {
            start_calibration(app, fx);
        }
    }
}

fn on_text_key(app: &mut App, key: KeyEvent, fx: &mut Vec<Effect>) {
    let Some(input) = app.input.as_mut() else {
        return;
    };
    match key.code {
        KeyCode::Esc => {
            if input.target == Editing::ExternalPose {
                app.notice = Some("capture cancelled; Enter captures again".into());
                app.poses.motion = Motion::Idle;
                app.poses.pending_sample = None;
            }
            app.input = None;
        }
        KeyCode::Backspace => {
            input.text.pop();
        }
        KeyCode::Enter => {
            let input = app.input.take().unwrap_or(TextInput {
                target: Editing::Label,
                text: String::new(),
            });
            commit_text(app, input, fx);
        }
        KeyCode::Char(c) if input.text.chars().count() < 64 && !c.is_control() => {
            input.text.push(c);
        }
        _ => {}
    }
}

fn commit_text(app: &mut App, input: TextInput, fx: &mut Vec<Effect>) {
    match input.target {
        Editing::Label => {
            let ok = !input.text.is_empty()
                && input
                    .text
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'));
            if ok {
                app.reconfig.label = input.text;
                fx.push(Effect::Journal(format!(
                    "wizard.label {}",
                    app.reconfig.label
                )));
            } else {
                app.notice = Some("a label is letters, digits, - _ . (it names the file)".into());
            }
        }
        Editing::Cell(wire, column) => match parse_number(&input.text) {
            Some(v) => {
                if let Err(e) = set_cell(&mut app.nominal, wire, column, v) {
                    app.notice = Some(e);
                } else {
                    fx.push(Effect::Journal(format!(
                        "wizard.placement {} {} {v}",
                        app.nominal.robot.wires[wire].name, PLACEMENT_COLUMNS[column]
                    )));
                    fx.push(app.request_plan());
                }
            }
            None => app.notice = Some(format!("`{}` is not a number", input.text)),
        },
        Editing::ExternalPose => {
            let values: Vec<f64> = input
                .text
                .split([',', ';', '/'])
                .filter(|t| !t.trim().is_empty())
                .filter_map(parse_number)
                .collect();
            match <[f64; 6]>::try_from(values.as_slice()) {
                Ok(v) => {
                    if let Some(mut c) = app.poses.pending_sample.take() {
                        c.sample.external = Some(ExternalPose {
                            pose: Pose::from_array(v),
                            sigma_position: Some(0.001),
                            sigma_orientation: Some(0.002),
                        });
                        store_capture(app, c, fx);
                    }
                }
                Err(_) => {
                    app.notice = Some("type six numbers x,y,z,rx,ry,rz (m, rad)".into());
                    app.input = Some(TextInput {
                        target: Editing::ExternalPose,
                        text: input.text,
                    });
                }
            }
        }
    }
}

fn parse_number(text: &str) -> Option<f64> {
    text.trim().parse::<f64>().ok().filter(|v| v.is_finite())
}

/// Write an edited placement cell into the profile.
fn set_cell(profile: &mut Profile, wire: usize, column: usize, v: f64) -> Result<(), String> {
    let Some(w) = profile.robot.wires.get_mut(wire) else {
        return Err("no such wire".into());
    };
    match column {
        0..=2 => w.anchor[column] = v,
        3 if v >= 0.0 => w.radius = v,
        3 => return Err("a radius is ≥ 0".into()),
        4 if v > 0.0 => {
            if let Some(u) = profile.uncertainty.get_mut(wire) {
                u.anchor = Some(Vector3::repeat(v));
            }
        }
        4 => return Err("a survey 1σ is > 0 (m)".into()),
        _ => return Err("not an editable column".into()),
    }
    Ok(())
}

fn reconfig_key(app: &mut App, key: KeyEvent, fx: &mut Vec<Effect>) {
    let n = Change::ALL.len();
    match key.code {
        KeyCode::Up => app.reconfig.cursor = app.reconfig.cursor.saturating_sub(1),
        KeyCode::Down => app.reconfig.cursor = (app.reconfig.cursor + 1).min(n - 1),
        KeyCode::Enter | KeyCode::Char('x') => {
            let change = Change::ALL[app.reconfig.cursor.min(n - 1)];
            if let Some(k) = app.reconfig.changes.iter().position(|c| *c == change) {
                app.reconfig.changes.remove(k);
            } else {
                app.reconfig.changes.push(change);
            }
            fx.push(app.request_plan());
            fx.push(Effect::Journal(reconfig_action(app)));
        }
        KeyCode::Char('l') => {
            app.input = Some(TextInput {
                target: Editing::Label,
                text: app.reconfig.label.clone(),
            });
        }
        KeyCode::Char('p') if app.profiles.len() > 1 => {
            let k = (app.profile_choice + 1) % app.profiles.len();
            choose_profile(app, k, fx);
        }
        _ => {}
    }
}

/// Start from profile `k` of [`App::profiles`]: the placement, plan and diff follow it.
pub fn choose_profile(app: &mut App, k: usize, fx: &mut Vec<Effect>) {
    let Some((name, profile)) = app.profiles.get(k).cloned() else {
        return;
    };
    app.profile_choice = k;
    app.nominal = profile;
    app.session.profile_source = name.clone();
    fx.push(Effect::Journal(format!("wizard.profile {name}")));
    fx.push(app.request_plan());
}

/// The journal line that records the reconfiguration choices (read back by `--resume`).
pub fn reconfig_action(app: &App) -> String {
    let names: Vec<&str> = Change::ALL
        .iter()
        .filter(|c| app.reconfig.changes.contains(c))
        .map(|c| change_key(*c))
        .collect();
    format!("wizard.changes {}", names.join(","))
}

pub fn change_key(c: Change) -> &'static str {
    match c {
        Change::WinchesMoved => "winches",
        Change::NewPlatform => "platform",
        Change::PulleysReplaced => "pulleys",
        Change::EncodersRehomed => "encoders",
    }
}

fn placement_key(app: &mut App, key: KeyEvent) {
    let n = app.wire_count();
    let p = &mut app.placement;
    match key.code {
        KeyCode::Up => p.row = p.row.saturating_sub(1),
        KeyCode::Down => p.row = (p.row + 1).min(n.saturating_sub(1)),
        KeyCode::Left => p.column = p.column.saturating_sub(1),
        KeyCode::Right => p.column = (p.column + 1).min(PLACEMENT_COLUMNS.len() - 1),
        KeyCode::Enter | KeyCode::Char('e') => {
            let (row, column) = (p.row, p.column);
            let w = &app.nominal.robot.wires[row];
            let current = match column {
                0..=2 => w.anchor[column],
                3 => w.radius,
                _ => app
                    .nominal
                    .wire_uncertainty(row)
                    .anchor
                    .map(|a| a.max())
                    .unwrap_or(0.01),
            };
            app.input = Some(TextInput {
                target: Editing::Cell(row, column),
                text: format!("{current}"),
            });
        }
        _ => {}
    }
}

fn attach_key(app: &mut App, key: KeyEvent, fx: &mut Vec<Effect>) {
    let n = app.wire_count();
    let i = app.attach.selected.min(n.saturating_sub(1));
    match key.code {
        KeyCode::Up => app.attach.selected = i.saturating_sub(1),
        KeyCode::Down => app.attach.selected = (i + 1).min(n.saturating_sub(1)),
        KeyCode::Char('i') => {
            if rig_blocked(app) {
                return;
            }
            fx.push(Effect::Mode {
                wire: i,
                mode: Message::Impedance {
                    stiffness: ATTACH_STIFFNESS,
                    damping: ATTACH_DAMPING,
                    pretension: ATTACH_PRETENSION,
                },
            });
            app.attach.phase[i] = AttachPhase::Impedance;
            app.attach.history[i].clear();
            app.attach.reading_at_entry[i] = app.wires[i].reading;
            app.attach.pulled[i] = false;
            app.attach.pretensioned = false;
            fx.push(Effect::Journal(format!(
                "wizard.impedance {}",
                app.nominal.robot.wires[i].name
            )));
        }
        KeyCode::Char('p') if app.session.simulated => {
            fx.push(Effect::SimPull {
                wire: i,
                metres: SIM_PULL,
            });
        }
        KeyCode::Char('a') if app.session.simulated => fx.push(Effect::SimAttach { wire: i }),
        KeyCode::Enter => {
            if app.attach.phase[i] != AttachPhase::Detected {
                app.notice = Some(match app.attach.phase[i] {
                    AttachPhase::Waiting => "switch the winch to impedance first (i)".into(),
                    AttachPhase::Impedance => {
                        "no attachment seen yet: pull the wire out and hook it on".into()
                    }
                    _ => "already attached".into(),
                });
                return;
            }
            if rig_blocked(app) {
                return;
            }
            app.attach.phase[i] = AttachPhase::Attached;
            fx.push(Effect::Mode {
                wire: i,
                mode: Message::Hold,
            });
            fx.push(Effect::Journal(format!(
                "wizard.attached {}",
                app.nominal.robot.wires[i].name
            )));
            if let Some(next) = (0..n).find(|&k| app.attach.phase[k] != AttachPhase::Attached) {
                app.attach.selected = next;
            }
        }
        KeyCode::Char('t') => {
            if rig_blocked(app) {
                return;
            }
            if let Some(k) = (0..n).find(|&k| app.attach.phase[k] != AttachPhase::Attached) {
                app.notice = Some(format!(
                    "attach every wire first ({} is not)",
                    app.nominal.robot.wires[k].name
                ));
                return;
            }
            let tensions = hold_tensions(&app.nominal.robot, &believed_pose(app));
            app.attach.hold = Some(tensions.clone());
            for (wire, setpoint) in tensions.into_iter().enumerate() {
                fx.push(Effect::Mode {
                    wire,
                    mode: Message::Tension { setpoint },
                });
            }
            app.attach.pretensioned = true;
            fx.push(Effect::Journal("wizard.pretensioned".into()));
            app.notice = Some("pretensioned: Tab goes on to the poses".into());
        }
        _ => {}
    }
}

fn poses_key(app: &mut App, key: KeyEvent, fx: &mut Vec<Effect>) {
    let (dt, dr) = JOG_STEPS[app.poses.speed_step.min(JOG_STEPS.len() - 1)];
    let mut delta = Vector6::zeros();
    let axis = match key.code {
        KeyCode::Right => Some((0, 1.0)),
        KeyCode::Left => Some((0, -1.0)),
        KeyCode::Up => Some((1, 1.0)),
        KeyCode::Down => Some((1, -1.0)),
        KeyCode::PageUp => Some((2, 1.0)),
        KeyCode::PageDown => Some((2, -1.0)),
        _ => None,
    };
    if let Some((k, sign)) = axis {
        if app.poses.rotate {
            delta[3 + k] = sign * dr;
        } else {
            delta[k] = sign * dt;
        }
        // During a detour the operator nudges the real target, not the via pose.
        let target = app.poses.then.unwrap_or(app.poses.target).perturbed(&delta);
        jog_to(app, target, fx);
        return;
    }
    match key.code {
        KeyCode::Char('r') => app.poses.rotate = !app.poses.rotate,
        KeyCode::Char('+') | KeyCode::Char('=') => {
            app.poses.speed_step = (app.poses.speed_step + 1).min(JOG_STEPS.len() - 1);
        }
        KeyCode::Char('-') => app.poses.speed_step = app.poses.speed_step.saturating_sub(1),
        KeyCode::Char('g') => match next_planned(app) {
            Some(p) => jog_to(app, p, fx),
            None => app.notice = Some("every planned pose is done".into()),
        },
        KeyCode::Enter => {
            if rig_blocked(app) {
                return;
            }
            if app.poses.motion == Motion::AwaitingExternal {
                return;
            }
            ensure_base(app);
            app.poses.capture_armed = true;
            if app.poses.motion == Motion::Idle {
                app.poses.target = app.poses.commanded;
                begin_hold(app, fx);
            }
        }
        KeyCode::Char('e') => {
            app.poses.external = match app.poses.external {
                ExternalSource::Sensor => ExternalSource::Typed,
                ExternalSource::Typed => ExternalSource::None,
                ExternalSource::None => ExternalSource::Sensor,
            };
            fx.push(Effect::Journal(format!(
                "wizard.external {}",
                app.poses.external.label()
            )));
        }
        KeyCode::Char('s') if app.poses.index < app.planned_count() => {
            app.poses.skipped.push(app.poses.index);
            fx.push(Effect::Journal(format!(
                "wizard.skip p{}",
                app.poses.index + 1
            )));
            app.poses.index += 1;
        }
        KeyCode::Char('d') => {
            if let Some(c) = app.poses.captured.pop() {
                fx.push(Effect::Journal(format!("wizard.discard {}", c.sample.id)));
                if let Some(k) = c.planned {
                    app.poses.index = k;
                }
                app.notice = Some(format!("discarded {}: capture it again", c.sample.id));
            }
        }
        _ => {}
    }
}

fn next_planned(app: &App) -> Option<Pose> {
    app.plan
        .as_ref()
        .ok()
        .and_then(|p| p.poses.get(app.poses.index).copied())
}

/// Why a jog target cannot be taken, if it cannot.
pub fn check_target(robot: &Robot, pose: &Pose) -> Result<(), String> {
    check_pose(robot, &mut jog_checker(robot)?, pose)
}

/// The checker jogs are judged by: no tension margin, the default pulley clearance.
fn jog_checker(robot: &Robot) -> Result<Checker, String> {
    Checker::new(robot, 0.0, default_clearance(robot)).map_err(|e| e.to_string())
}

fn check_pose(robot: &Robot, checker: &mut Checker, pose: &Pose) -> Result<(), String> {
    let (lo, hi) = robot.anchor_bounds();
    for w in &robot.wires {
        let b = pose.transform_point(&w.attachment);
        for k in 0..3 {
            if b[k] < lo[k] + BOX_MARGIN || b[k] > hi[k] - BOX_MARGIN {
                return Err(format!(
                    "attachment of {} would leave the anchors' box",
                    w.name
                ));
            }
        }
    }
    // In the wrench-feasible workspace: tensions inside the limits hold the platform, and
    // every cable is clear of its pulley.
    checker
        .check(robot, pose)
        .map(|_| ())
        .map_err(|e| e.to_string())
}

/// Spacing of the points checked along a jog (a share of the robot's widest extent, and
/// rad), and at most this many: the ramp follows a straight line in pose space, and the
/// workspace is not convex, so a target that is fine can still be reached only through
/// poses that are not.
const PATH_STEP_SHARE: f64 = 0.01;
const PATH_STEP_RAD: f64 = 0.05;
const PATH_CHECKS_MAX: usize = 200;

/// Why the jog from `from` to `to` (the ramp's straight line) cannot be taken, if it cannot:
/// the target, then the poses along the way.
pub fn check_path(robot: &Robot, from: &Pose, to: &Pose) -> Result<(), String> {
    let mut checker = jog_checker(robot)?;
    check_pose(robot, &mut checker, to)?;
    way_clear(robot, &mut checker, from, to)
}

/// Whether the way from `from` to `to` is clear, the ends aside.
fn way_clear(robot: &Robot, checker: &mut Checker, from: &Pose, to: &Pose) -> Result<(), String> {
    // The start is where the platform is: if it is outside the workspace already, moving
    // back in is fine (the wizard's box margin is for where the platform stops).
    if checker.check(robot, from).is_err() {
        return Ok(());
    }
    // Along the way the checker keeps the platform inside the frame too; the wizard's extra
    // box margin is for the ends, where the platform stops.
    checker
        .check_way(
            robot,
            from,
            to,
            way_step(robot, PATH_STEP_SHARE, PATH_STEP_RAD),
            PATH_CHECKS_MAX,
        )
        .map_err(|(s, e)| {
            format!(
                "the way there leaves the workspace {:.0} % along ({e}): jog around it by hand",
                s * 100.0
            )
        })
}

fn jog_to(app: &mut App, target: Pose, fx: &mut Vec<Effect>) {
    if rig_blocked(app) {
        return;
    }
    if app.poses.motion == Motion::AwaitingExternal {
        app.notice = Some("type the external pose first (Esc cancels)".into());
        return;
    }
    let start = jog_start(app);
    let mut then = None;
    let mut first = target;
    let robot = &app.nominal.robot;
    // One checker (one tension solver) for the target, the way and any detour.
    let checked = jog_checker(robot).and_then(|mut checker| {
        check_pose(robot, &mut checker, &target)?;
        Ok(way_clear(robot, &mut checker, &start, &target)
            .err()
            .map(|e| (checker, e)))
    });
    let blocked = match checked {
        Err(e) => {
            app.notice = Some(format!("refused: {e}"));
            return;
        }
        Ok(blocked) => blocked,
    };
    if let Some((mut checker, e)) = blocked {
        // The plan's poses were each found clear from its start: by the start, every one
        // can be reached.
        let mut known: Vec<Pose> = app
            .plan
            .as_ref()
            .map(|p| {
                let mut v = vec![p.start];
                v.extend_from_slice(&p.poses);
                v
            })
            .unwrap_or_default();
        known.extend(
            app.poses
                .captured
                .iter()
                .filter_map(|c| c.sample.external.as_ref().map(|e| e.pose)),
        );
        match via_pose(&app.nominal.robot, &mut checker, &start, &target, &known) {
            Some(via) => {
                first = via;
                then = Some(target);
                app.notice = Some(
                    "the straight way leaves the workspace: going round by a pose that is clear"
                        .into(),
                );
            }
            _ => {
                app.notice = Some(format!("refused: {e}"));
                return;
            }
        }
    }
    if let Some((i, t)) = app
        .wires
        .iter()
        .enumerate()
        .find_map(|(i, w)| w.tension.map(|t| (i, t)))
        .filter(|&(i, t)| t > app.nominal.robot.wires[i].tension.max)
    {
        app.notice = Some(format!(
            "refused: {} is over its tension limit ({t:.0} N)",
            app.nominal.robot.wires[i].name
        ));
        return;
    }
    ensure_base(app);
    app.poses.target = first;
    app.poses.then = then;
    app.poses.motion = Motion::Jogging;
    app.poses.capture_armed = false;
    app.poses.hold_since = None;
    let _ = fx;
}

/// A pose to go round by when the straight way from `from` to `to` leaves the workspace:
/// turn in place then move, move then turn, by the workspace centre, or by one of `known`
/// (poses already found clear: the plan's, the captured ones), shortest detour first; the
/// first whose two legs are clear.
fn via_pose(
    robot: &Robot,
    checker: &mut Checker,
    from: &Pose,
    to: &Pose,
    known: &[Pose],
) -> Option<Pose> {
    let centre = robot.workspace_centre();
    let mut candidates = vec![
        Pose {
            position: from.position,
            rotation: to.rotation,
        },
        Pose {
            position: to.position,
            rotation: from.rotation,
        },
        Pose {
            position: centre.position,
            rotation: from.rotation,
        },
        Pose {
            position: centre.position,
            rotation: to.rotation,
        },
        centre,
    ];
    candidates.extend_from_slice(known);
    let lever = crate::calib::plan::platform_lever(robot);
    let detour = |via: &Pose| {
        crate::calib::plan::jog_distance(from, via, lever)
            + crate::calib::plan::jog_distance(via, to, lever)
    };
    candidates.sort_by(|a, b| detour(a).total_cmp(&detour(b)));
    candidates.truncate(VIA_CANDIDATES);
    // The plan's start (first of `known`), or the centre where the start was outside, is
    // the via the planner cleared the way to every planned pose from: always tried.
    candidates.extend(known.first().copied());
    candidates.push(centre);
    // The target itself was checked already.
    candidates.into_iter().find(|via| {
        check_pose(robot, checker, via).is_ok()
            && way_clear(robot, checker, via, to).is_ok()
            && way_clear(robot, checker, from, via).is_ok()
    })
}

/// The most via poses tried for one jog (each costs two path checks).
const VIA_CANDIDATES: usize = 40;

/// Where the next jog starts: the commanded pose while jogging has a reference, else where
/// the platform is (the sensor's pose, else forward kinematics).
fn jog_start(app: &App) -> Pose {
    if app.poses.base.is_some() {
        return app.poses.commanded;
    }
    app.pose_sensor
        .map(|(_, p, _)| Pose::from_array(p))
        .or(app.poses.fk_estimate)
        .unwrap_or(app.poses.commanded)
}

/// The reference for position setpoints, taken once when jogging begins.
fn ensure_base(app: &mut App) {
    if app.poses.base.is_some() {
        return;
    }
    let pose = jog_start(app);
    let readings = app.wires.iter().map(|w| w.reading).collect();
    app.poses.base = Some((readings, pose));
    app.poses.commanded = pose;
    if app.poses.motion == Motion::Idle {
        app.poses.target = pose;
    }
}

/// Position setpoints (readings) for `pose`: the base readings plus the nominal model's
/// change of cable length from the base pose.
pub fn setpoints(robot: &Robot, base: &(Vec<f64>, Pose), pose: &Pose) -> Option<Vec<f64>> {
    let now = crate::model::cable_lengths(robot, pose).ok()?;
    let then = crate::model::cable_lengths(robot, &base.1).ok()?;
    Some(
        base.0
            .iter()
            .zip(now.iter().zip(&then))
            .map(|(m, (s, s0))| m + s - s0)
            .collect(),
    )
}

fn begin_hold(app: &mut App, fx: &mut Vec<Effect>) {
    app.poses.motion = Motion::Settling;
    app.poses.hold_since = Some(app.now);
    app.poses.window.clear();
    // Hold under tension control: the cables stay taut at the tensions that hold the
    // platform there (the plan's, at a planned pose), so the readings follow the true
    // geometry rather than the nominal model's setpoints.
    let planned = app.plan.as_ref().ok().and_then(|p| {
        p.poses
            .iter()
            .position(|q| q.difference(&app.poses.target).norm() < 1e-9)
            .and_then(|k| p.tensions.get(k).cloned())
    });
    let tensions =
        planned.unwrap_or_else(|| hold_tensions(&app.nominal.robot, &app.poses.commanded));
    for (wire, setpoint) in tensions.into_iter().enumerate() {
        fx.push(Effect::Mode {
            wire,
            mode: Message::Tension { setpoint },
        });
    }
}

fn calib_key(app: &mut App, key: KeyEvent, fx: &mut Vec<Effect>) {
    match key.code {
        KeyCode::Char('a') => {
            if app.calib.result.is_some() && !app.calib.running {
                app.calib.accepted = true;
                fx.push(Effect::Journal("wizard.accepted".into()));
                enter_step(app, Step::Export, fx);
            } else {
                app.notice = Some("nothing to accept yet".into());
            }
        }
        KeyCode::Char('r') if !app.calib.running => start_calibration(app, fx),
        KeyCode::Char(c @ '1'..='4') => {
            let stage = Stage::ALL[usize::from(c as u8 - b'1')];
            let external = app
                .poses
                .captured
                .iter()
                .any(|c| c.sample.external.is_some());
            let mut chosen = app
                .calib
                .stages
                .clone()
                .unwrap_or_else(|| auto_stages(external));
            if chosen.contains(&stage) {
                chosen.retain(|s| *s != stage);
            } else {
                chosen.push(stage);
            }
            if chosen.is_empty() {
                app.notice = Some("at least one stage must run".into());
                return;
            }
            // Stages run in the paper's order whatever order they were picked in.
            let chosen: Vec<Stage> = Stage::ALL
                .into_iter()
                .filter(|s| chosen.contains(s))
                .collect();
            app.notice = Some(format!(
                "stages {}: r runs the calibration again",
                stage_list(&chosen)
            ));
            fx.push(Effect::Journal(format!(
                "wizard.stages {}",
                stage_list(&chosen)
            )));
            app.calib.stages = Some(chosen);
        }
        KeyCode::Down => app.calib.scroll = app.calib.scroll.saturating_add(1),
        KeyCode::Up => app.calib.scroll = app.calib.scroll.saturating_sub(1),
        _ => {}
    }
}

/// `explicit,pose,loop,joint`.
pub fn stage_list(stages: &[Stage]) -> String {
    stages
        .iter()
        .map(|s| s.name())
        .collect::<Vec<_>>()
        .join(",")
}

fn start_calibration(app: &mut App, fx: &mut Vec<Effect>) {
    let Ok(plan) = &app.plan else {
        app.calib.error = Some(match &app.plan {
            Err(e) if e == super::app::PLANNING => "waiting for the pose plan".into(),
            Err(e) => format!("no plan ({e}): go back to step 1"),
            Ok(_) => String::new(),
        });
        return;
    };
    let samples = app.captured_samples();
    let external = samples.iter().any(|s| s.external.is_some());
    let sigma = app
        .pose_sensor
        .map(|(_, _, s)| (s[0].max(1e-6), s[3].max(1e-6)))
        .unwrap_or((0.001, 0.002));
    let problem = Problem::new(
        &app.nominal,
        plan.layout.clone(),
        samples,
        sigma,
        Loss::Huber(Loss::HUBER_SCALE),
    );
    let stages = app
        .calib
        .stages
        .clone()
        .unwrap_or_else(|| auto_stages(external));
    let needing: Vec<Stage> = stages
        .iter()
        .copied()
        .filter(|s| matches!(s, Stage::Explicit | Stage::Pose))
        .collect();
    if !external && !needing.is_empty() {
        let keys: Vec<String> = needing
            .iter()
            .map(|s| {
                let k = Stage::ALL.iter().position(|x| x == s).unwrap_or(0) + 1;
                format!("{k} drops {}", s.name())
            })
            .collect();
        app.calib.error = Some(format!(
            "{} start from external poses and none was captured: {}",
            stage_list(&needing),
            keys.join(", ")
        ));
        // Nothing from an earlier run may be accepted in its place.
        app.calib.result = None;
        return;
    }
    app.calib.job += 1;
    app.calib.running = true;
    app.calib.stage = None;
    app.calib.last = None;
    app.calib.costs.clear();
    app.calib.finished.clear();
    app.calib.result = None;
    app.calib.error = None;
    app.calib.accepted = false;
    app.calib.sample_ids = app
        .poses
        .captured
        .iter()
        .map(|c| c.sample.id.clone())
        .collect();
    // The measurement 1σ goes into the journal so that `wirecal replay` solves the same
    // problem without the live pose sensor.
    fx.push(Effect::Journal(format!(
        "wizard.calibrate free={} samples={} sigma={:e},{:e} stages={}",
        plan.free,
        app.calib.sample_ids.len(),
        sigma.0,
        sigma.1,
        stage_list(&stages)
    )));
    fx.push(Effect::StartCalibration {
        job: app.calib.job,
        problem: Box::new(problem),
        options: Options {
            stages,
            ..Options::default()
        },
    });
}

fn export_key(app: &mut App, key: KeyEvent, fx: &mut Vec<Effect>) {
    match key.code {
        KeyCode::Char('w') => {
            if app.export.written.is_some() {
                app.notice = Some("already written; a new run writes a new file".into());
                return;
            }
            match exported_profile(app) {
                Some(profile) => fx.push(Effect::WriteProfile {
                    profile: Box::new(profile),
                    dir: app.session.out_dir.clone(),
                    journal: app.session.journal.clone(),
                }),
                None => app.notice = Some("no accepted calibration".into()),
            }
        }
        KeyCode::Char('p') => {
            if app.export.written.is_none() {
                app.notice = Some("write the profile first (w)".into());
                return;
            }
            if rig_blocked(app) || app.export.pushing {
                return;
            }
            if let Some(profile) = exported_profile(app) {
                app.export.pushing = true;
                fx.push(Effect::Push(Box::new(profile)));
            }
        }
        _ => {}
    }
}

/// The calibrated profile the export step writes.
pub fn exported_profile(app: &App) -> Option<Profile> {
    let cal = app.calib.result.as_ref()?;
    let plan = app.plan.as_ref().ok()?;
    let samples = app.captured_samples();
    let csv = write_csv(&samples, app.wire_count());
    let provenance = Provenance {
        samples: app
            .session
            .journal
            .as_ref()
            .map(|p| p.display().to_string())
            .unwrap_or_else(|| "wizard session (no journal)".into()),
        samples_sha256: sha256_hex(csv.as_bytes()),
    };
    Some(calibrated_profile(
        &app.nominal,
        &plan.layout,
        cal,
        &provenance,
        &app.reconfig.label,
    ))
}

// ---------------------------------------------------------------------------------------------
// Ticks: jogging, settling, capture
// ---------------------------------------------------------------------------------------------

fn on_tick(app: &mut App, now: f64, fx: &mut Vec<Effect>) {
    let dt = (now - app.now).clamp(0.0, 0.5);
    // Telemetry is stamped with the last tick's time: silence is measured up to that tick,
    // so a loop that stalled (frames queued meanwhile) does not make every winch silent.
    let previous = app.now;
    app.now = now;
    update_fk(app);
    for i in 0..app.wire_count() {
        let w = &mut app.wires[i];
        if let Some(t) = w.seen
            && !w.silent
            && previous - t > SILENT_AFTER
        {
            w.silent = true;
            let name = app.nominal.robot.wires[i].name.clone();
            fx.push(Effect::Journal(format!("wizard.wire-silent {name}")));
            app.notice = Some(format!(
                "{name}: no telemetry for {:.1} s (nothing is captured until it is back)",
                now - t
            ));
        }
    }
    if app.estop.engaged || app.step != Step::Poses {
        return;
    }
    match app.poses.motion {
        Motion::Jogging => {
            let d = app.poses.commanded.difference(&app.poses.target);
            let (lin, ang) = (d.fixed_rows::<3>(0).norm(), d.fixed_rows::<3>(3).norm());
            let speed = jog_speed(&app.nominal.robot, app.winch_speed_max);
            let scale = ((speed.0 * dt) / lin.max(1e-12))
                .min((speed.1 * dt) / ang.max(1e-12))
                .min(1.0);
            let reached = scale >= 1.0 || (lin < 1e-6 && ang < 1e-6);
            app.poses.commanded = if reached {
                app.poses.target
            } else {
                app.poses.commanded.perturbed(&(d * scale))
            };
            // A via point reached: on to the real target.
            let reached = match (reached, app.poses.then.take()) {
                (true, Some(next)) => {
                    app.poses.target = next;
                    false
                }
                (r, then) => {
                    app.poses.then = then;
                    r
                }
            };
            if let Some(base) = &app.poses.base
                && let Some(sp) = setpoints(&app.nominal.robot, base, &app.poses.commanded)
            {
                fx.push(Effect::Positions(sp));
            }
            if reached && app.poses.capture_armed {
                begin_hold(app, fx);
            }
        }
        Motion::Settling => settle(app, fx),
        Motion::Idle | Motion::AwaitingExternal => {}
    }
}

fn update_fk(app: &mut App) {
    if app.wires.iter().any(|w| w.seen.is_none()) {
        return;
    }
    let lengths: Vec<f64> = app
        .wires
        .iter()
        .zip(&app.nominal.robot.wires)
        .map(|(l, w)| l.reading - w.offset)
        .collect();
    let start = app.poses.fk_estimate;
    if let Ok(sol) = forward_kinematics(
        &app.nominal.robot,
        &lengths,
        start.as_ref(),
        &ForwardOptions {
            max_iterations: 20,
            ..ForwardOptions::default()
        },
    ) && sol.pose.is_finite()
    {
        app.poses.fk_estimate = Some(sol.pose);
    }
}

fn settle(app: &mut App, fx: &mut Vec<Effect>) {
    let snapshot = HoldSample {
        t: app.now,
        readings: app.wires.iter().map(|w| w.reading).collect(),
        tensions: app.wires.iter().map(|w| w.tension.unwrap_or(0.0)).collect(),
        speed: app.wires.iter().map(|w| w.speed.abs()).fold(0.0, f64::max),
    };
    // A silent winch's reading is the last it sent, not where the cable is now.
    let moving = snapshot.speed > SETTLE_SPEED || app.wires.iter().any(|w| w.silent);
    let n = app.wire_count();
    let window = &mut app.poses.window;
    if moving {
        window.clear();
        return;
    }
    window.push_back(snapshot);
    while window.front().is_some_and(|s| s.t < app.now - DWELL) {
        window.pop_front();
    }
    let span = match (window.front(), window.back()) {
        (Some(a), Some(b)) => b.t - a.t,
        _ => 0.0,
    };
    if span < DWELL * 0.9 || window.len() < 3 {
        return;
    }
    let k = window.len() as f64;
    let mean = |f: &dyn Fn(&HoldSample) -> f64| window.iter().map(f).sum::<f64>() / k;
    let sd = |f: &dyn Fn(&HoldSample) -> f64| {
        let m = mean(f);
        (window.iter().map(|s| (f(s) - m).powi(2)).sum::<f64>() / k).sqrt()
    };
    let unsettled = (0..n).any(|i| {
        let limit =
            SETTLE_TENSION_SD.max(SETTLE_TENSION_SHARE * app.nominal.robot.wires[i].tension.max);
        sd(&|s: &HoldSample| s.tensions[i]) > limit
    });
    if unsettled {
        return;
    }
    let readings: Vec<f64> = (0..n)
        .map(|i| mean(&|s: &HoldSample| s.readings[i]))
        .collect();
    let tensions: Vec<f64> = (0..n)
        .map(|i| mean(&|s: &HoldSample| s.tensions[i]))
        .collect();
    let reading_spread = (0..n)
        .map(|i| sd(&|s: &HoldSample| s.readings[i]))
        .fold(0.0, f64::max);
    let since = app.now - DWELL;
    let seen: Vec<&(f64, [f64; 6], [f64; 6])> = app
        .poses
        .poses_seen
        .iter()
        .filter(|(t, _, _)| *t >= since)
        .collect();
    let planned = next_planned(app)
        .filter(|p| {
            let d = p.difference(&app.poses.target);
            d.norm() < 1e-9
        })
        .map(|_| app.poses.index);
    let id = match planned {
        Some(k) => format!("p{}", k + 1),
        None => format!(
            "j{}",
            app.poses
                .captured
                .iter()
                .filter(|c| c.planned.is_none())
                .count()
                + 1
        ),
    };
    let fk_rms = forward_kinematics(
        &app.nominal.robot,
        &readings
            .iter()
            .zip(&app.nominal.robot.wires)
            .map(|(m, w)| m - w.offset)
            .collect::<Vec<_>>(),
        app.poses.fk_estimate.as_ref(),
        &ForwardOptions::default(),
    )
    .map(|s| s.rms_residual())
    .unwrap_or(f64::NAN);
    let mut captured = Captured {
        sample: Sample {
            id,
            readings,
            tensions: Some(tensions),
            external: None,
        },
        planned,
        reading_spread,
        fk_rms,
    };
    app.poses.window.clear();
    app.poses.capture_armed = false;
    match app.poses.external {
        ExternalSource::Sensor if !seen.is_empty() => {
            let m = seen.len() as f64;
            let mut avg = [0.0; 6];
            for (_, p, _) in &seen {
                for (a, v) in avg.iter_mut().zip(p) {
                    *a += v / m;
                }
            }
            let sigma = seen[0].2;
            captured.sample.external = Some(ExternalPose {
                pose: Pose::from_array(avg),
                sigma_position: Some(sigma[0]).filter(|s| *s > 0.0),
                sigma_orientation: Some(sigma[3]).filter(|s| *s > 0.0),
            });
            store_capture(app, captured, fx);
        }
        ExternalSource::Sensor => {
            app.notice = Some("no pose-sensor reading in the dwell: captured without".into());
            store_capture(app, captured, fx);
        }
        ExternalSource::Typed => {
            app.poses.motion = Motion::AwaitingExternal;
            app.poses.pending_sample = Some(captured);
            app.input = Some(TextInput {
                target: Editing::ExternalPose,
                text: String::new(),
            });
        }
        ExternalSource::None => store_capture(app, captured, fx),
    }
}

fn store_capture(app: &mut App, c: Captured, fx: &mut Vec<Effect>) {
    fx.push(Effect::JournalSample(c.sample.clone()));
    // The dwell's statistics, for the pose table of a resumed session.
    fx.push(Effect::Journal(format!(
        "wizard.captured {} spread={:e} fk-rms={:e}",
        c.sample.id, c.reading_spread, c.fk_rms
    )));
    if let Some(k) = c.planned {
        app.poses.index = k + 1;
        app.poses.captured.retain(|o| o.planned != Some(k));
    }
    app.notice = Some(format!(
        "captured {} ({} of {})",
        c.sample.id,
        app.poses.captured.len() + 1,
        app.planned_count()
    ));
    app.poses.captured.push(c);
    app.poses.motion = Motion::Idle;
    app.poses.pending_sample = None;
}

// ---------------------------------------------------------------------------------------------
// Link events
// ---------------------------------------------------------------------------------------------

fn on_link(app: &mut App, event: LinkEvent, fx: &mut Vec<Effect>) {
    match event {
        LinkEvent::Telemetry {
            node, telemetry, ..
        } => {
            let Some(i) = usize::from(node.0).checked_sub(1) else {
                return;
            };
            let Some(w) = app.wires.get_mut(i) else {
                return;
            };
            if w.silent {
                w.silent = false;
                let gap = w.seen.map(|t| app.now - t).unwrap_or(0.0);
                let name = app.nominal.robot.wires[i].name.clone();
                fx.push(Effect::Journal(format!(
                    "wizard.wire-back {name} after={gap:.1}s"
                )));
                app.notice = Some(format!("{name} is back after {gap:.1} s"));
            }
            let w = &mut app.wires[i];
            w.reading = telemetry.length;
            w.speed = telemetry.speed;
            w.tension = telemetry.tension;
            w.mode = telemetry.mode;
            let previous = w.faults;
            w.faults = telemetry.faults;
            w.seen = Some(app.now);
            // A controller that newly latched ESTOP (its own button, another host) stops the
            // wizard too. Only the rising edge counts: telemetry still in flight after the
            // operator cleared the stop carries the old latch and must not re-engage it.
            if telemetry.faults.contains(Faults::ESTOP)
                && !previous.contains(Faults::ESTOP)
                && !app.estop.engaged
            {
                let name = app.nominal.robot.wires[i].name.clone();
                engage_estop(app, fx, &format!("controller of {name} reports ESTOP"));
            }
            detect_attachment(app, i);
        }
        LinkEvent::Pose { reading, .. } => {
            app.pose_sensor = Some((app.now, reading.pose, reading.sigma));
            app.poses
                .poses_seen
                .push_back((app.now, reading.pose, reading.sigma));
            while app
                .poses
                .poses_seen
                .front()
                .is_some_and(|(t, _, _)| *t < app.now - 2.0 * DWELL)
            {
                app.poses.poses_seen.pop_front();
            }
        }
        LinkEvent::Health(h) => {
            journal_bad_frames(app, &h, fx);
            match app.health.iter_mut().find(|x| x.port == h.port) {
                Some(slot) => *slot = h,
                None => {
                    app.health.push(h);
                    app.health.sort_by_key(|h| h.port);
                }
            }
        }
        LinkEvent::Faults { node, faults, .. } => {
            if !faults.is_empty() {
                app.notice = Some(format!("node {node}: faults {:#06x}", faults.0));
            }
        }
        // Parameter reads (the speed limits, the push's plan) report their own failures.
        LinkEvent::Timeout { request } if matches!(request.body, Message::Get { .. }) => {}
        LinkEvent::Timeout { request } => {
            app.notice = Some(format!(
                "node {} did not answer {}",
                request.dst,
                request.body.mnemonic()
            ));
        }
        LinkEvent::Reply { request, reply, .. } => {
            if let Message::Nak { code } = reply.body {
                app.notice = Some(format!(
                    "node {} refused {}: {}",
                    request.dst,
                    request.body.mnemonic(),
                    nak_words(code)
                ));
            }
        }
        LinkEvent::PortLost { port, reason } => {
            app.notice = Some(format!("port {port} lost: {reason}"));
        }
        LinkEvent::PortReconnected { port } => {
            app.notice = Some(format!("port {port} is back"));
            // The controllers may have been power-cycled with other limits.
            fx.push(Effect::QueryWinchLimits(app.wire_count()));
        }
        LinkEvent::Unmatched { .. } | LinkEvent::BadFrame { .. } => {}
    }
}

/// Bad frames are journaled as they grow, at most every [`BAD_FRAMES_EVERY`] seconds per
/// port: a session's record shows how noisy its line was without a line per frame.
fn journal_bad_frames(app: &mut App, h: &LinkHealth, fx: &mut Vec<Effect>) {
    let c = &h.counters;
    let bad = c.checksum_errors + c.malformed + c.too_long;
    let slot = match app.bad_frames_journaled.iter().position(|x| x.0 == h.port) {
        Some(k) => k,
        None => {
            app.bad_frames_journaled
                .push((h.port, 0, f64::NEG_INFINITY));
            app.bad_frames_journaled.len() - 1
        }
    };
    let (_, journaled, at) = app.bad_frames_journaled[slot];
    if bad > journaled && app.now - at >= BAD_FRAMES_EVERY {
        fx.push(Effect::Journal(format!(
            "wizard.bad-frames port={} total={bad} checksum={} malformed={} too-long={} ok={}",
            h.port, c.checksum_errors, c.malformed, c.too_long, c.frames_ok
        )));
        app.bad_frames_journaled[slot] = (h.port, bad, app.now);
    }
}

const BAD_FRAMES_EVERY: f64 = 5.0;

fn nak_words(code: NakCode) -> &'static str {
    match code {
        NakCode::Faulted => "faulted (clear the emergency stop or faults first)",
        NakCode::OutOfRange => "value out of range",
        _ => "refused",
    }
}

fn detect_attachment(app: &mut App, i: usize) {
    if app.attach.phase[i] != AttachPhase::Impedance {
        return;
    }
    let Some(t) = app.wires[i].tension else {
        return;
    };
    let now = app.now;
    if app.wires[i].reading - app.attach.reading_at_entry[i] > PULLED_OUT {
        app.attach.pulled[i] = true;
    }
    let h = &mut app.attach.history[i];
    h.push_back((now, t));
    while h.front().is_some_and(|(s, _)| *s < now - ATTACH_WINDOW) {
        h.pop_front();
    }
    let low = h.iter().map(|(_, t)| *t).fold(f64::INFINITY, f64::min);
    if app.attach.pulled[i] && t - low > ATTACH_STEP {
        app.attach.phase[i] = AttachPhase::Detected;
        app.notice = Some(format!(
            "{}: attachment detected (tension step {:.0} N); Enter confirms",
            app.nominal.robot.wires[i].name,
            t - low
        ));
    }
}

fn on_planned(app: &mut App, result: Result<Box<Plan>, String>, fx: &mut Vec<Effect>) {
    app.plan = result.map(|p| *p);
    let planned = app.planned_count();
    // The next pose: the first planned one not captured or skipped.
    app.poses.index = (0..planned)
        .find(|k| {
            !app.poses.captured.iter().any(|c| c.planned == Some(*k))
                && !app.poses.skipped.contains(k)
        })
        .unwrap_or(planned);
    // A resumed session waiting at the calibration starts it now.
    if app.step == Step::Calibration
        && !app.calib.running
        && app.calib.result.is_none()
        && app.plan.is_ok()
    {
        start_calibration(app, fx);
    }
}

/// What `update` needs from a calibration event.
fn on_calib(app: &mut App, job: u64, event: CalibMsg, fx: &mut Vec<Effect>) {
    if job != app.calib.job {
        return;
    }
    match event {
        CalibMsg::StageStarted(s) => app.calib.stage = Some(s),
        CalibMsg::Iteration(s, it) => {
            app.calib.stage = Some(s);
            app.calib.costs.push(it.cost);
            app.calib.last = Some(it);
        }
        CalibMsg::StageFinished(r) => app.calib.finished.push(r),
        CalibMsg::Done(result) => {
            app.calib.running = false;
            match result {
                Ok(cal) => {
                    let ids = |list: &[crate::calib::samples::Excluded]| {
                        list.iter()
                            .map(|e| e.id.as_str())
                            .collect::<Vec<_>>()
                            .join(",")
                    };
                    let mut line = String::from("wizard.calibrated");
                    if !cal.report.outliers.is_empty() {
                        line += &format!(" outliers={}", ids(&cal.report.outliers));
                    }
                    if !cal.report.excluded.is_empty() {
                        line += &format!(" excluded={}", ids(&cal.report.excluded));
                    }
                    fx.push(Effect::Journal(line));
                    app.calib.result = Some(cal);
                }
                Err(e) => app.calib.error = Some(e),
            }
        }
    }
}
