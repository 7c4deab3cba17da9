//! `update(app, msg) -> effects`: the wizard's whole behaviour, pure. Keys, link events,
//! worker answers and clock ticks come in as [`Msg`]; what should happen outside (link
//! commands, journal records, workers, files) goes out as [`Effect`]s, which the runtime
//! carries out. Nothing here touches a terminal, a port or a clock.
//!
//! This module is the dispatcher: the keys of every step (the E-stop first), the text
//! field, going from step to step, the clock and the link events. What a step's keys do is
//! in [`super::steps`]; the jog in [`super::motion`]; settling and capture in
//! [`super::capture`].

use crossterm::event::{KeyCode, KeyEvent, KeyEventKind, KeyModifiers};

use crate::link::protocol::{Faults, Message, NakCode};
use crate::link::{LinkEvent, LinkHealth};

use super::app::{
    App, AttachPhase, Confirm, Editing, Motion, Overlay, PlanState, SILENT_AFTER, SensedPose, Step,
    TextInput, fault_names,
};
use super::capture::{self, DWELL};
use super::motion;
use super::msg::JournalAction;
pub use super::msg::{CalibMsg, Effect, Msg};
use super::plan::Plan;
pub use super::steps::reconfig::reconfig_action;
use super::steps::{
    self, Action, GLOBAL, Global, attach, calibrate, export, placement, poses, reconfig,
};

/// Apply one message. Returns what the runtime should do, in order.
pub fn update(app: &mut App, msg: Msg) -> Vec<Effect> {
    let mut fx = Vec::new();
    match msg {
        Msg::Key(key) if key.kind == KeyEventKind::Release => {}
        // While a motion worker's answer is awaited the operator's keys wait their turn,
        // the E-stop excepted.
        Msg::Key(key) if app.awaiting.is_some() && !is_estop_key(app, key) => {
            app.deferred.push_back(Msg::Key(key));
        }
        Msg::Action(a) if app.awaiting.is_some() => app.deferred.push_back(Msg::Action(a)),
        Msg::Key(key) => on_key(app, key, &mut fx),
        Msg::Action(a) => on_action(app, a, &mut fx),
        Msg::JogChecked(reply) => {
            motion::on_jog_checked(app, reply);
            take_deferred(app, &mut fx);
        }
        Msg::HoldSolved(reply) => {
            motion::on_hold_solved(app, reply, &mut fx);
            take_deferred(app, &mut fx);
        }
        Msg::Tick(now) => on_tick(app, now, &mut fx),
        Msg::Link(event) => on_link(app, event, &mut fx),
        Msg::Calib { job, event } => calibrate::on_progress(app, job, event, &mut fx),
        Msg::Exported(result) => match result {
            Ok(path) => {
                fx.push(Effect::Journal(JournalAction::Exported(path.clone())));
                app.notice = Some(format!("wrote {}", path.display()));
                app.export.written = Some(path);
                app.export.error = None;
                fx.extend(export::report(app));
            }
            Err(e) => app.export.error = Some(e),
        },
        Msg::Reported(result) => app.export.report = Some(result),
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
        Msg::PushPlanned(plan) => export::planned(app, plan, &mut fx),
        Msg::Pushed { lines, ok } => {
            app.export.pushing = false;
            app.notice = Some(if ok {
                "pushed to every controller and verified".into()
            } else {
                "push incomplete: see the table".into()
            });
            fx.push(Effect::Journal(JournalAction::Pushed { ok }));
            app.export.pushed = Some(lines);
            // The report says what reached the controllers.
            fx.extend(export::report(app));
        }
    }
    fx
}

/// The keys that waited for a motion answer, in order (they wait again behind a new one).
fn take_deferred(app: &mut App, fx: &mut Vec<Effect>) {
    if app.awaiting.is_none() {
        for m in std::mem::take(&mut app.deferred) {
            fx.extend(update(app, m));
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Keys
// ---------------------------------------------------------------------------------------------

/// The emergency stop's keys: F12 everywhere, text fields included; Space wherever no text
/// is typed (in a text field it is a space).
pub fn is_estop_key(app: &App, key: KeyEvent) -> bool {
    match key.code {
        KeyCode::F(12) => true,
        KeyCode::Char(' ') => app.input.is_none(),
        _ => false,
    }
}

fn on_key(app: &mut App, key: KeyEvent, fx: &mut Vec<Effect>) {
    // The emergency stop comes first, whatever else is open.
    if is_estop_key(app, key) {
        let which = if key.code == KeyCode::F(12) {
            "F12"
        } else {
            "Space"
        };
        engage_estop(app, fx, &format!("operator pressed {which}"));
        return;
    }
    let global = steps::find(GLOBAL, key.code, true);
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
            app.notice = Some(
                "emergency stop cleared: the winches are idle; t re-tensions them before any jog"
                    .into(),
            );
            fx.push(Effect::ClearFaults);
            fx.push(Effect::Journal(JournalAction::EstopCleared));
        } else {
            app.notice = Some("emergency stop stays engaged".into());
        }
        return;
    }
    if let Some(c) = app.confirm.take() {
        if key.code == KeyCode::Char('y') {
            match c {
                Confirm::Slacken(i) => attach::impedance(app, i, fx),
                Confirm::Discard => poses::discard_last(app, fx),
                Confirm::Push => export::push(app, fx),
            }
        } else {
            app.notice = Some(match c {
                Confirm::Slacken(i) => {
                    format!("{} stays pretensioned", app.nominal.robot.wires[i].name)
                }
                Confirm::Discard => "the sample is kept".into(),
                Confirm::Push => {
                    app.export.planned = None;
                    "not pushed: the controllers are unchanged".into()
                }
            });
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
    match global {
        Some(Global::Help) => app.overlay = Overlay::Help,
        Some(Global::Quit) => {
            if app.has_unexported() {
                app.overlay = Overlay::QuitConfirm;
            } else {
                quit(app, fx);
            }
        }
        Some(Global::ClearEstop) if app.estop.engaged => {
            app.estop.clear_armed = true;
            app.notice =
                Some("clear the emergency stop? Check the rig is safe, then press y".into());
        }
        Some(Global::Next) => go_next(app, fx),
        Some(Global::Back) => {
            if let Some(prev) = app.step.previous() {
                enter_step(app, prev, fx);
            }
        }
        _ => {
            if let Some(action) = steps::lookup(app.step, key.code, app.session.simulated) {
                steps::perform(app, action, fx);
            }
        }
    }
}

/// A step's action sent without its key: it meets what a key meets (an armed E-stop clear
/// is cancelled, an open overlay or text field takes it) and counts only in its own step.
fn on_action(app: &mut App, action: Action, fx: &mut Vec<Effect>) {
    // A question asked of the operator is not answered by a script's action.
    app.confirm = None;
    if app.estop.clear_armed {
        app.estop.clear_armed = false;
        app.notice = Some("emergency stop stays engaged".into());
        return;
    }
    if app.overlay != Overlay::None {
        if app.overlay == Overlay::QuitConfirm {
            app.overlay = Overlay::None;
        }
        return;
    }
    if app.input.is_none() && action.step() == app.step {
        steps::perform(app, action, fx);
    }
}

fn quit(app: &mut App, fx: &mut Vec<Effect>) {
    app.overlay = Overlay::None;
    app.quit = true;
    fx.push(Effect::Journal(JournalAction::Quit(None)));
    fx.push(Effect::Quit);
}

pub fn engage_estop(app: &mut App, fx: &mut Vec<Effect>, why: &str) {
    fx.push(Effect::Estop);
    if !app.estop.engaged {
        fx.push(Effect::Journal(JournalAction::Estop(why.to_owned())));
    }
    app.estop.engaged = true;
    app.estop.clear_armed = false;
    // A question asked before the stop is void: R (then y) goes to the clear.
    app.confirm = None;
    app.poses.motion = Motion::Idle;
    app.poses.capture_armed = false;
    app.poses.then = None;
    app.poses.base = None;
    app.poses.window.clear();
    // A motion answer awaited is void, and so are the keys that waited for it.
    app.awaiting = None;
    app.deferred.clear();
    app.attach.pretensioned = false;
    app.notice = Some("EMERGENCY STOP: every winch stopped. R then y clears it".into());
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
        Step::Reconfiguration => app.plan.not_ready(),
        Step::Placement => app
            .nominal
            .robot
            .geometry_problems()
            .errors
            .into_iter()
            .next(),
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
    fx.push(Effect::Journal(JournalAction::Step(step)));
    if step == Step::Calibration {
        let ids: Vec<String> = app
            .poses
            .captured
            .iter()
            .map(|c| c.sample.id.clone())
            .collect();
        if !app.calib.running && (app.calib.result.is_none() || ids != app.calib.sample_ids) {
            calibrate::start_calibration(app, fx);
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
            match input.target {
                Editing::Label => reconfig::commit_label(app, input.text, fx),
                Editing::Cell(wire, column) => {
                    placement::commit_cell(app, wire, column, &input.text, fx)
                }
                Editing::ExternalPose => capture::commit_external(app, input.text, fx),
            }
        }
        KeyCode::Char(c) if input.text.chars().count() < 64 && !c.is_control() => {
            input.text.push(c);
        }
        _ => {}
    }
}

// ---------------------------------------------------------------------------------------------
// The clock
// ---------------------------------------------------------------------------------------------

fn on_tick(app: &mut App, now: f64, fx: &mut Vec<Effect>) {
    let dt = (now - app.now).clamp(0.0, 0.5);
    // Telemetry is stamped with the last tick's time: silence is measured up to that tick,
    // so a loop that stalled (frames queued meanwhile) does not make every winch silent.
    let previous = app.now;
    app.now = now;
    app.history.record(now, &app.wires);
    motion::update_fk(app);
    for i in 0..app.wire_count() {
        let w = &mut app.wires[i];
        if let Some(t) = w.seen
            && !w.silent
            && previous - t > SILENT_AFTER
        {
            w.silent = true;
            let name = app.nominal.robot.wires[i].name.clone();
            app.notice = Some(format!(
                "{name}: no telemetry for {:.1} s (nothing is captured until it is back)",
                now - t
            ));
            fx.push(Effect::Journal(JournalAction::WireSilent(name)));
        }
    }
    // While a motion answer is awaited the ramp holds where it is (a jog's check starts
    // from there) and settling waits for the hold's tensions.
    if app.estop.engaged || app.step != Step::Poses || app.awaiting.is_some() {
        return;
    }
    match app.poses.motion {
        Motion::Jogging => motion::ramp(app, dt, fx),
        Motion::Settling => capture::settle(app, fx),
        Motion::Idle | Motion::AwaitingExternal => {}
    }
}

// ---------------------------------------------------------------------------------------------
// Link events
// ---------------------------------------------------------------------------------------------

fn on_link(app: &mut App, event: LinkEvent, fx: &mut Vec<Effect>) {
    // A question waiting for y/n stays on screen: what the link reports meanwhile is added
    // to it, so that the operator never answers a question that is no longer shown.
    let asked = app.confirm.is_some().then(|| app.notice.clone()).flatten();
    on_link_event(app, event, fx);
    if let Some(question) = asked
        && app.notice.as_ref() != Some(&question)
    {
        app.notice = Some(match app.notice.take() {
            Some(news) => format!("{question} (meanwhile: {news})"),
            None => question,
        });
    }
}

fn on_link_event(app: &mut App, event: LinkEvent, fx: &mut Vec<Effect>) {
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
                app.notice = Some(format!("{name} is back after {gap:.1} s"));
                fx.push(Effect::Journal(JournalAction::WireBack {
                    wire: name,
                    after: gap,
                }));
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
            // A watchdog that fired left the winch holding by itself: the wizard no longer
            // knows the tensions it holds.
            if telemetry.faults.contains(Faults::WATCHDOG)
                && !previous.contains(Faults::WATCHDOG)
                && app.attach.pretensioned
            {
                let name = app.nominal.robot.wires[i].name.clone();
                app.tension_lost(&format!("the watchdog of {name} fired"));
            }
            // A winch whose watchdog stopped it while its wire was being attached is no
            // longer soft: say so, and how to go on, rather than wait for a hook-on that
            // cannot be felt.
            if telemetry.faults.contains(Faults::WATCHDOG)
                && !previous.contains(Faults::WATCHDOG)
                && app.attach.phase[i] == AttachPhase::Impedance
            {
                let name = &app.nominal.robot.wires[i].name;
                app.notice = Some(format!(
                    "the watchdog of {name} fired during its attachment: i puts it under impedance again"
                ));
            }
            attach::detect_attachment(app, i);
        }
        LinkEvent::Pose { reading, .. } => {
            let sensed = SensedPose {
                at: app.now,
                pose: reading.pose,
                sigma: reading.sigma,
            };
            app.pose_sensor = Some(sensed);
            let seen = &mut app.poses.poses_seen;
            seen.push_back(sensed);
            while seen.front().is_some_and(|s| s.at < app.now - 2.0 * DWELL) {
                seen.pop_front();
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
                let who = usize::from(node.0)
                    .checked_sub(1)
                    .and_then(|i| app.nominal.robot.wires.get(i))
                    .map(|w| w.name.clone())
                    .unwrap_or_else(|| format!("node {node}"));
                app.notice = Some(format!("{who}: faults {}", fault_names(faults)));
            }
        }
        // Parameter reads (the speed limits, the push's plan) and HELLOs (the push's check
        // for a winch beyond the profile's last wire) report their own failures.
        LinkEvent::Timeout { request }
            if matches!(request.body, Message::Get { .. } | Message::Hello { .. }) => {}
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
            // The controllers may have been power-cycled with other limits, and may no longer
            // hold the tensions they held.
            fx.push(Effect::QueryWinchLimits(app.wire_count()));
            if app.attach.pretensioned {
                app.tension_lost(&format!("port {port} is back"));
            }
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
        fx.push(Effect::Journal(JournalAction::BadFrames {
            port: h.port,
            total: bad,
            checksum: c.checksum_errors,
            malformed: c.malformed,
            too_long: c.too_long,
            ok: c.frames_ok,
        }));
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

fn on_planned(app: &mut App, result: Result<Box<Plan>, String>, fx: &mut Vec<Effect>) {
    app.plan = match result {
        Ok(p) => PlanState::Ready(p),
        Err(e) => PlanState::Failed(e),
    };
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
        && app.plan.is_ready()
    {
        calibrate::start_calibration(app, fx);
    }
}
