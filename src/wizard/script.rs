//! Scripts of operator actions (`wirecal-script(5)`): one action per line, `#` comments.
//! Each action is what the operator's keys would do (the steps' actions, sent to the wizard;
//! keys where there is no action: typing, the E-stop and its clear, Tab), then a wait for
//! the state that should follow, with a timeout that names the script line.

use std::sync::{Arc, Mutex};

use crossterm::event::KeyCode;

use crate::sim::SimRig;

use super::app::{App, AttachPhase, ExternalSource, Motion, Step, auto_stages};
use super::headless::Driver;
use super::msg::{JournalAction, change_from_key, change_key, stage_list};
use super::plan::Change;
use super::runtime::{Backend, LinkBackend};
use super::steps::{Action as Do, attach, calibrate, export, poses, reconfig};
use crate::calib::Stage;

/// Stages in the order they run.
fn canonical(stages: &[Stage]) -> Vec<Stage> {
    Stage::ALL
        .into_iter()
        .filter(|s| stages.contains(s))
        .collect()
}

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
    /// Calibrate, with the stages chosen (`None`: the wizard's choice).
    Calibrate(Option<Vec<Stage>>),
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
        // A time or a distance beyond what a session can use is a typo, not a wait.
        let at_most = |w: Option<&&str>, max: f64, unit: &str| -> Result<f64, String> {
            let v = number(w)?;
            if v > max {
                return Err(bad(&format!("at most {max} {unit}")));
            }
            Ok(v)
        };
        let seconds = |w: Option<&&str>| at_most(w, MAX_SECONDS, "s");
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
                        change_from_key(w.trim()).ok_or_else(|| {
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
            ["calibrate"] => Action::Calibrate(None),
            ["calibrate", option] => {
                let list = option
                    .strip_prefix("stages=")
                    .ok_or_else(|| bad("expected `calibrate` or `calibrate stages=…`"))?;
                let stages = Stage::parse_list(list).map_err(|e| bad(&e.to_string()))?;
                let mut seen = Vec::new();
                for st in &stages {
                    if seen.contains(st) {
                        return Err(bad(&format!("stage `{}` given twice", st.name())));
                    }
                    seen.push(*st);
                }
                if stages != canonical(&stages) {
                    return Err(bad(&format!(
                        "stages run in the order explicit, pose, loop, joint: write `stages={}`",
                        stage_list(&canonical(&stages))
                    )));
                }
                Action::Calibrate(Some(stages))
            }
            ["accept"] => Action::Accept,
            ["export"] => Action::Export,
            ["push"] => Action::Push,
            ["estop"] => Action::Estop,
            ["clear"] => Action::Clear,
            ["wait", s] => Action::Wait(seconds(Some(s))?),
            ["fault", "corrupt", r] => {
                let r = number(Some(r))?;
                if r > 1.0 {
                    return Err(bad("the rate is a probability, 0 to 1"));
                }
                Action::FaultCorrupt(r)
            }
            ["fault", "silence", s] => Action::FaultSilence(seconds(Some(s))?),
            ["fault", "dropout", w, s] => Action::FaultDropout(index(Some(w))?, seconds(Some(s))?),
            ["fault", "outlier", m] => Action::FaultOutlier(at_most(Some(m), MAX_OUTLIER, "m")?),
            _ => return Err(bad("unknown action (see wirecal-script(5))")),
        };
        out.push((n, action));
    }
    Ok(out)
}

/// The longest `wait` or fault a script may ask for, s.
pub const MAX_SECONDS: f64 = 3600.0;
/// The largest outlier a script may plant, m.
pub const MAX_OUTLIER: f64 = 100.0;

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

/// The wizard did not do what the line asked (a key it refused): the script ends at once
/// with the wizard's reason, when it gave one.
fn refused(d: &ScriptDriver, n: usize, what: &str) -> String {
    format!(
        "script line {n}: the wizard refused {what}{}",
        d.app
            .notice
            .as_ref()
            .map(|m| format!(": {m}"))
            .unwrap_or_default()
    )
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
        let legs = [
            d.app.poses.commanded.difference(&d.app.poses.target),
            d.app
                .poses
                .then
                .map(|t| d.app.poses.target.difference(&t))
                .unwrap_or_default(),
        ];
        (
            legs.iter()
                .map(|l| l.fixed_rows::<3>(0).norm())
                .sum::<f64>(),
            legs.iter()
                .map(|l| l.fixed_rows::<3>(3).norm())
                .sum::<f64>(),
        )
    };
    let speed = super::motion::jog_speed(&d.app.nominal.robot, d.app.winch_speed_max);
    let timeout = CAPTURE + 2.0 * (lin / speed.0).max(ang / speed.1);
    d.app.notice = None;
    d.act(Do::Poses(poses::Action::Capture));
    if !d.app.poses.capture_armed && d.app.poses.captured.len() == before {
        return Err(refused(d, n, "to capture"));
    }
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

/// Jog to the next planned pose (g); an error with the wizard's reason if it refuses.
fn go(d: &mut ScriptDriver, n: usize) -> Result<(), String> {
    d.app.notice = None;
    d.act(Do::Poses(poses::Action::NextPose));
    match &d.app.notice {
        Some(m) if d.app.poses.motion != Motion::Jogging && m.starts_with("refused") => {
            Err(format!("script line {n}: the wizard {m}"))
        }
        _ => Ok(()),
    }
}

/// Run a parsed script on a driver.
pub fn run(d: &mut ScriptDriver, script: &[Line]) -> Result<(), String> {
    // The first plan and the rig's first telemetry.
    wait(d, 0, "the first pose plan", SHORT, |a| a.plan.is_ready())?;
    for (n, action) in script {
        let n = *n;
        d.backend
            .journal_action(&JournalAction::ScriptLine(n).to_string());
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
                        d.act(Do::Reconfig(reconfig::Action::Up));
                    }
                    while d.app.reconfig.cursor < k {
                        d.act(Do::Reconfig(reconfig::Action::Down));
                    }
                    d.act(Do::Reconfig(reconfig::Action::Toggle));
                }
            }
            wait(d, n, "the pose plan", SHORT, |a| a.plan.is_ready())
        }
        Action::Label(name) => {
            step_is(d, Step::Reconfiguration)?;
            d.act(Do::Reconfig(reconfig::Action::EditLabel));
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
                let max = crate::profile::schema::MAX_NAME_CHARS;
                let count = name.chars().count();
                Err(if count > max {
                    format!(
                        "script line {n}: label refused: too long ({count} characters, at most {max})"
                    )
                } else {
                    format!("script line {n}: label `{name}` refused (letters, digits, - _ . only)")
                })
            }
        }
        Action::Next => {
            let from = d.app.step;
            d.app.notice = None;
            d.key(KeyCode::Tab);
            if d.app.step > from {
                Ok(())
            } else {
                Err(refused(d, n, "the next step"))
            }
        }
        Action::AttachAll => {
            step_is(d, Step::Attachment)?;
            for w in 0..d.app.wire_count() {
                while d.app.attach.selected < w {
                    d.act(Do::Attach(attach::Action::Down));
                }
                d.act(Do::Attach(attach::Action::Impedance));
                wait(d, n, "impedance mode", SHORT, |a| {
                    a.wires[w].mode == crate::link::protocol::Mode::Impedance
                })?;
                d.act(Do::Attach(attach::Action::Pull));
                wait(d, n, "the wire pulled out", SHORT, |a| a.attach.pulled[w])?;
                d.act(Do::Attach(attach::Action::Hook));
                let name = d.app.nominal.robot.wires[w].name.clone();
                wait(d, n, &format!("{name} detected as attached"), SHORT, |a| {
                    a.attach.phase[w] == AttachPhase::Detected
                })?;
                d.act(Do::Attach(attach::Action::Confirm));
            }
            d.act(Do::Attach(attach::Action::Pretension));
            // Pretensioned as the wizard judges it before any jog: every winch holding.
            wait(d, n, "the pretension", SHORT, |a| {
                a.attach.pretensioned && a.slack_wires().is_empty() && a.motion_blocker().is_none()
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
            go(d, n)
        }
        Action::Capture => {
            step_is(d, Step::Poses)?;
            capture(d, n)
        }
        Action::CaptureAll => {
            step_is(d, Step::Poses)?;
            while d.app.poses.index < d.app.planned_count() {
                go(d, n)?;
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
                d.act(Do::Poses(poses::Action::External));
            }
            Ok(())
        }
        Action::Calibrate(stages) => {
            let done = |a: &App| {
                a.step == Step::Calibration
                    && !a.calib.running
                    && (a.calib.result.is_some() || a.calib.error.is_some())
            };
            match d.app.step {
                Step::Poses => {
                    // Stages the wizard would refuse for these samples end the line before
                    // anything runs, with its reason.
                    if let Some(why) = stages
                        .as_ref()
                        .and_then(|w| calibrate::stages_refused(&d.app, w))
                    {
                        return Err(format!(
                            "script line {n}: the wizard refuses stages={}: {why}",
                            stage_list(stages.as_deref().unwrap_or_default())
                        ));
                    }
                    // Entering the step runs the calibration with the current choice.
                    d.app.notice = None;
                    d.key(KeyCode::Tab);
                    if d.app.step != Step::Calibration {
                        return Err(refused(d, n, "the calibration step"));
                    }
                    wait(d, n, "the calibration", CALIBRATE, done)?;
                }
                Step::Calibration => {}
                _ => step_is(d, Step::Poses)?,
            }
            // A run in progress finishes first: 'r' is ignored while one runs.
            wait(d, n, "the calibration", CALIBRATE, |a| !a.calib.running)?;
            if let Some(wanted) = stages {
                // Toggle the stages as the operator would (keys 1–4), then run again: the
                // wanted ones on first, so that the choice never passes through empty.
                for adding in [true, false] {
                    for st in &Stage::ALL {
                        let chosen = d.app.calib.stages.clone().unwrap_or_else(|| {
                            auto_stages(
                                d.app
                                    .poses
                                    .captured
                                    .iter()
                                    .any(|c| c.sample.external.is_some()),
                            )
                        });
                        let want = wanted.contains(st);
                        if chosen.contains(st) != want && want == adding {
                            d.act(Do::Calibrate(calibrate::Action::ToggleStage(*st)));
                        }
                    }
                }
                if d.app.calib.stages.as_ref() != Some(wanted) {
                    return Err(format!(
                        "script line {n}: the wizard did not take stages={}{}",
                        stage_list(wanted),
                        d.app
                            .notice
                            .as_ref()
                            .map(|m| format!(" (the wizard says: {m})"))
                            .unwrap_or_default()
                    ));
                }
            }
            let ran_with = |a: &App| a.calib.result.as_ref().map(|r| r.summary.stages.clone());
            let current = ran_with(&d.app).map(|st| {
                let mut names: Vec<Stage> = st.iter().map(|r| r.stage).collect();
                names.dedup();
                names
            });
            let rerun = match (stages, current) {
                (Some(w), Some(c)) => *w != c,
                (Some(_), None) => true,
                (None, _) => d.app.step == Step::Calibration && d.app.calib.result.is_none(),
            };
            if rerun || d.app.calib.error.is_some() {
                d.act(Do::Calibrate(calibrate::Action::Rerun));
                wait(d, n, "the calibration", CALIBRATE, done)?;
            }
            match &d.app.calib.error {
                Some(e) => Err(format!("script line {n}: calibration failed: {e}")),
                None => Ok(()),
            }
        }
        Action::Accept => {
            step_is(d, Step::Calibration)?;
            d.app.notice = None;
            d.act(Do::Calibrate(calibrate::Action::Accept));
            if d.app.step == Step::Export {
                Ok(())
            } else {
                Err(refused(d, n, "to accept"))
            }
        }
        Action::Export => {
            step_is(d, Step::Export)?;
            d.act(Do::Export(export::Action::Write));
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
            d.app.notice = None;
            d.act(Do::Export(export::Action::Push));
            if !d.app.export.reading && d.app.export.pushed.is_none() {
                return Err(refused(d, n, "to push"));
            }
            // The wizard reads the controllers, shows what will change and asks; the script
            // says yes.
            wait(d, n, "the controllers read", 60.0, |a| !a.export.reading)?;
            if d.app.confirm == Some(crate::wizard::app::Confirm::Push) {
                d.key(KeyCode::Char('y'));
            }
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn actions_parse_with_their_line_numbers() {
        let script = "# a demo\nchanges winches,encoders\nlabel field-2\n\nnext\nattach all\n\
                      external sensor\ngoto pose 3\ncapture   # the third\ncapture all\n\
                      fault dropout 3 2.5\ncalibrate\ncalibrate stages=loop,joint\naccept\nexport\n";
        let lines = parse(script).unwrap();
        let numbers: Vec<usize> = lines.iter().map(|(n, _)| *n).collect();
        assert_eq!(numbers, [2, 3, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15]);
        assert_eq!(lines[5].1, Action::GotoPose(3));
        assert_eq!(lines[8].1, Action::FaultDropout(3, 2.5));
        assert_eq!(lines[9].1, Action::Calibrate(None));
        assert_eq!(
            lines[10].1,
            Action::Calibrate(Some(vec![Stage::Loop, Stage::Joint]))
        );
    }

    #[test]
    fn a_bad_stage_list_is_refused_naming_the_line() {
        for (text, why) in [
            ("calibrate stages=loop,fast", "unknown stage `fast`"),
            ("calibrate stages=joint,loop", "write `stages=loop,joint`"),
            ("calibrate stages=loop,loop", "`loop` given twice"),
            ("calibrate stages=", "no stages given"),
            (
                "calibrate quickly",
                "expected `calibrate` or `calibrate stages=…`",
            ),
        ] {
            let e = parse(&format!("next\n{text}\n")).unwrap_err();
            assert!(e.starts_with("script line 2: "), "{e}");
            assert!(e.contains(why), "{text}: {e}");
        }
    }
}
