//! Scripts of operator actions (`wirecal-script(5)`): one action per line, `#` comments.
//! Each action is the keys the operator would press, then a wait for the state that should
//! follow, with a timeout that names the script line.

use std::sync::{Arc, Mutex};

use crossterm::event::KeyCode;

use crate::link::sim::SimRig;

use super::app::{App, AttachPhase, ExternalSource, Motion, Step};
use super::headless::Driver;
use super::plan::Change;
use super::runtime::{Backend, LinkBackend};
use super::update::change_key;

/// One parsed action.
#[derive(Debug, Clone, PartialEq)]
pub enum Action {
    Changes(Vec<Change>),
    Label(String),
    Next,
    AttachAll,
    GotoPose(usize),
    GotoNext,
    Capture,
    CaptureAll,
    External(ExternalSource),
    Calibrate,
    Accept,
    Export,
    Push,
    Estop,
    Clear,
    Wait(f64),
    FaultCorrupt(f64),
    FaultSilence(f64),
    FaultDropout(usize, f64),
    FaultOutlier(f64),
}

/// A script line: its 1-based number and action.
pub type Line = (usize, Action);

/// Parse a script; errors name the line.
pub fn parse(text: &str) -> Result<Vec<Line>, String> {
    let mut out = Vec::new();
    for (k, raw) in text.lines().enumerate() {
        let line = raw.split('#').next().unwrap_or("").trim();
        if line.is_empty() {
            continue;
        }
        let n = k + 1;
        let words: Vec<&str> = line.split_whitespace().collect();
        let bad = |why: &str| format!("script line {n}: `{line}`: {why}");
        let number = |w: Option<&&str>| -> Result<f64, String> {
            w.and_then(|s| s.parse::<f64>().ok())
                .filter(|v| v.is_finite() && *v >= 0.0)
                .ok_or_else(|| bad("expected a number ≥ 0"))
        };
        let index = |w: Option<&&str>| -> Result<usize, String> {
            w.and_then(|s| s.parse::<usize>().ok())
                .filter(|v| *v >= 1)
                .ok_or_else(|| bad("expected a number from 1"))
        };
        let action = match words.as_slice() {
            ["changes"] | ["changes", "none"] => Action::Changes(Vec::new()),
            ["changes", list] => Action::Changes(
                list.split(',')
                    .map(|w| {
                        Change::ALL
                            .into_iter()
                            .find(|c| change_key(*c) == w.trim())
                            .ok_or_else(|| {
                                let known: Vec<&str> =
                                    Change::ALL.iter().map(|c| change_key(*c)).collect();
                                bad(&format!(
                                    "unknown change `{w}` (known: {})",
                                    known.join(", ")
                                ))
                            })
                    })
                    .collect::<Result<_, _>>()?,
            ),
            ["label", name] => Action::Label((*name).to_owned()),
            ["next"] => Action::Next,
            ["attach", "all"] => Action::AttachAll,
            ["goto", "next"] => Action::GotoNext,
            ["goto", "pose", k] => Action::GotoPose(index(Some(k))?),
            ["capture"] => Action::Capture,
            ["capture", "all"] => Action::CaptureAll,
            ["external", "sensor"] => Action::External(ExternalSource::Sensor),
            ["external", "none"] => Action::External(ExternalSource::None),
            ["calibrate"] => Action::Calibrate,
            ["accept"] => Action::Accept,
            ["export"] => Action::Export,
            ["push"] => Action::Push,
            ["estop"] => Action::Estop,
            ["clear"] => Action::Clear,
            ["wait", s] => Action::Wait(number(Some(s))?),
            ["fault", "corrupt", r] => {
                let r = number(Some(r))?;
                if r > 1.0 {
                    return Err(bad("the rate is a probability, 0 to 1"));
                }
                Action::FaultCorrupt(r)
            }
            ["fault", "silence", s] => Action::FaultSilence(number(Some(s))?),
            ["fault", "dropout", w, s] => Action::FaultDropout(index(Some(w))?, number(Some(s))?),
            ["fault", "outlier", m] => Action::FaultOutlier(number(Some(m))?),
            _ => return Err(bad("unknown action (see wirecal-script(5))")),
        };
        out.push((n, action));
    }
    Ok(out)
}

/// How long an action may take before the script fails, s.
const SHORT: f64 = 30.0;
const CAPTURE: f64 = 90.0;
const CALIBRATE: f64 = 600.0;

type ScriptDriver = Driver<LinkBackend>;

fn wait(
    d: &mut ScriptDriver,
    n: usize,
    what: &str,
    timeout: f64,
    done: impl Fn(&App) -> bool,
) -> Result<(), String> {
    if d.wait_until(timeout, done) {
        Ok(())
    } else {
        Err(format!(
            "script line {n}: timed out after {timeout} s waiting for {what}{}",
            d.app
                .notice
                .as_ref()
                .map(|m| format!(" (the wizard says: {m})"))
                .unwrap_or_default()
        ))
    }
}

fn rig(d: &ScriptDriver, n: usize, f: impl FnOnce(&mut SimRig)) -> Result<(), String> {
    let rig: &Arc<Mutex<SimRig>> = d
        .backend
        .rig
        .as_ref()
        .ok_or_else(|| format!("script line {n}: faults need the simulated rig"))?;
    let mut guard = rig.lock().unwrap_or_else(|e| e.into_inner());
    f(&mut guard);
    Ok(())
}

fn capture(d: &mut ScriptDriver, n: usize) -> Result<(), String> {
    let before = d.app.poses.captured.len();
    // The jog there takes its time on a large robot.
    let (lin, ang) = {
        let diff = d.app.poses.commanded.difference(&d.app.poses.target);
        (
            diff.fixed_rows::<3>(0).norm(),
            diff.fixed_rows::<3>(3).norm(),
        )
    };
    let timeout =
        CAPTURE + 2.0 * (lin / super::update::JOG_SPEED.0).max(ang / super::update::JOG_SPEED.1);
    d.key(KeyCode::Enter);
    wait(d, n, "the capture", timeout, |a| {
        a.poses.captured.len() > before
            || (a.poses.motion == Motion::Idle && !a.poses.capture_armed && a.estop.engaged)
    })?;
    if d.app.poses.captured.len() > before {
        // An outlier (`fault outlier`) lasts for one capture.
        if d.backend.rig.is_some() {
            rig(d, n, SimRig::clear_sensor_bias)?;
        }
        Ok(())
    } else {
        Err(format!(
            "script line {n}: no sample captured (E-stop engaged)"
        ))
    }
}

/// Run a parsed script on a driver.
pub fn run(d: &mut ScriptDriver, script: &[Line]) -> Result<(), String> {
    // The first plan and the rig's first telemetry.
    wait(d, 0, "the first pose plan", SHORT, |a| a.plan.is_ok())?;
    for (n, action) in script {
        let n = *n;
        d.backend.journal_action(&format!("script.line {n}"));
        run_one(d, n, action)?;
    }
    Ok(())
}

fn run_one(d: &mut ScriptDriver, n: usize, action: &Action) -> Result<(), String> {
    let step_is = |d: &ScriptDriver, s: Step| -> Result<(), String> {
        if d.app.step == s {
            Ok(())
        } else {
            Err(format!(
                "script line {n}: only in step {} ({}); the wizard is at step {}",
                s.index() + 1,
                s.title(),
                d.app.step.index() + 1
            ))
        }
    };
    match action {
        Action::Changes(changes) => {
            step_is(d, Step::Reconfiguration)?;
            for (k, c) in super::plan::Change::ALL.iter().enumerate() {
                let want = changes.contains(c);
                if d.app.reconfig.changes.contains(c) != want {
                    while d.app.reconfig.cursor > k {
                        d.key(KeyCode::Up);
                    }
                    while d.app.reconfig.cursor < k {
                        d.key(KeyCode::Down);
                    }
                    d.key(KeyCode::Char('x'));
                }
            }
            wait(d, n, "the pose plan", SHORT, |a| a.plan.is_ok())
        }
        Action::Label(name) => {
            step_is(d, Step::Reconfiguration)?;
            d.key(KeyCode::Char('l'));
            for _ in 0..80 {
                d.key(KeyCode::Backspace);
            }
            for c in name.chars() {
                d.key(KeyCode::Char(c));
            }
            d.key(KeyCode::Enter);
            if d.app.reconfig.label == *name {
                Ok(())
            } else {
                Err(format!(
                    "script line {n}: label `{name}` refused (letters, digits, - _ . only)"
                ))
            }
        }
        Action::Next => {
            let from = d.app.step;
            d.key(KeyCode::Tab);
            wait(d, n, "the next step", SHORT, |a| a.step > from)
        }
        Action::AttachAll => {
            step_is(d, Step::Attachment)?;
            for w in 0..d.app.wire_count() {
                while d.app.attach.selected < w {
                    d.key(KeyCode::Down);
                }
                d.key(KeyCode::Char('i'));
                wait(d, n, "impedance mode", SHORT, |a| {
                    a.wires[w].mode == crate::link::protocol::Mode::Impedance
                })?;
                d.key(KeyCode::Char('p'));
                wait(d, n, "the wire pulled out", SHORT, |a| a.attach.pulled[w])?;
                d.key(KeyCode::Char('a'));
                let name = d.app.nominal.robot.wires[w].name.clone();
                wait(d, n, &format!("{name} detected as attached"), SHORT, |a| {
                    a.attach.phase[w] == AttachPhase::Detected
                })?;
                d.key(KeyCode::Enter);
            }
            d.key(KeyCode::Char('t'));
            wait(d, n, "the pretension", SHORT, |a| {
                a.attach.pretensioned && a.slack_wires().is_empty()
            })
        }
        Action::GotoNext | Action::GotoPose(_) => {
            step_is(d, Step::Poses)?;
            if let Action::GotoPose(k) = action {
                if *k > d.app.planned_count() {
                    return Err(format!(
                        "script line {n}: pose {k}: the plan has {} poses",
                        d.app.planned_count()
                    ));
                }
                d.app.poses.index = k - 1;
            }
            d.key(KeyCode::Char('g'));
            Ok(())
        }
        Action::Capture => {
            step_is(d, Step::Poses)?;
            capture(d, n)
        }
        Action::CaptureAll => {
            step_is(d, Step::Poses)?;
            while d.app.poses.index < d.app.planned_count() {
                d.key(KeyCode::Char('g'));
                capture(d, n)?;
            }
            Ok(())
        }
        Action::External(source) => {
            step_is(d, Step::Poses)?;
            for _ in 0..3 {
                if d.app.poses.external == *source {
                    break;
                }
                d.key(KeyCode::Char('e'));
            }
            Ok(())
        }
        Action::Calibrate => {
            match d.app.step {
                Step::Poses => d.key(KeyCode::Tab),
                Step::Calibration if !d.app.calib.running => d.key(KeyCode::Char('r')),
                _ => {}
            }
            wait(d, n, "the calibration", CALIBRATE, |a| {
                a.step == Step::Calibration
                    && !a.calib.running
                    && (a.calib.result.is_some() || a.calib.error.is_some())
            })?;
            match &d.app.calib.error {
                Some(e) => Err(format!("script line {n}: calibration failed: {e}")),
                None => Ok(()),
            }
        }
        Action::Accept => {
            step_is(d, Step::Calibration)?;
            d.key(KeyCode::Char('a'));
            wait(d, n, "the export step", SHORT, |a| a.step == Step::Export)
        }
        Action::Export => {
            step_is(d, Step::Export)?;
            d.key(KeyCode::Char('w'));
            wait(d, n, "the profile written", SHORT, |a| {
                a.export.written.is_some() || a.export.error.is_some()
            })?;
            match &d.app.export.error {
                Some(e) => Err(format!("script line {n}: writing the profile: {e}")),
                None => Ok(()),
            }
        }
        Action::Push => {
            step_is(d, Step::Export)?;
            d.key(KeyCode::Char('p'));
            wait(d, n, "the push", 60.0, |a| {
                a.export.pushed.is_some() && !a.export.pushing
            })
        }
        Action::Estop => {
            d.key(KeyCode::Char(' '));
            wait(d, n, "the E-stop", SHORT, |a| a.estop.engaged)
        }
        Action::Clear => {
            d.key(KeyCode::Char('R'));
            d.key(KeyCode::Char('y'));
            wait(d, n, "the E-stop cleared", SHORT, |a| !a.estop.engaged)
        }
        Action::Wait(s) => {
            d.wait_until(*s, |_| false);
            Ok(())
        }
        Action::FaultCorrupt(rate) => rig(d, n, |r| r.set_corruption(*rate)),
        Action::FaultSilence(s) => rig(d, n, |r| r.go_silent(*s)),
        Action::FaultDropout(w, s) => {
            if *w > d.app.wire_count() {
                return Err(format!("script line {n}: no wire {w}"));
            }
            rig(d, n, |r| r.silence_winch(w - 1, *s))
        }
        Action::FaultOutlier(m) => rig(d, n, |r| r.bias_sensor([*m, 0.0, 0.0, 0.0, 0.0, 0.0], 1e9)),
    }
}
