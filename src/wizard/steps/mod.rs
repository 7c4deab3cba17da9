//! The six steps, one module each: its key table, what its actions do, and how it is drawn.
//!
//! A step's key table ([`Binding`]s) is the one list of its keys: [`lookup`] dispatches a
//! key press through it, the key bar and the `?` help show it ([`rows`]), and the script
//! runner sends its actions ([`super::msg::Msg::Action`]) without pressing keys.

pub mod attach;
pub mod calibrate;
pub mod export;
pub mod placement;
pub mod poses;
pub mod reconfig;

use crossterm::event::KeyCode;
use ratatui::Frame;
use ratatui::layout::Rect;

use super::app::{App, Step};
use super::msg::Effect;
use super::view::Theme;

/// One row of a key table: the keys as shown, what they are for, and what each key does.
#[derive(Debug)]
pub struct Binding<A: 'static> {
    /// As the key bar and the help show it (`↑↓`, `Enter/x`).
    pub key: &'static str,
    pub help: &'static str,
    /// Each key and its action (none: handled elsewhere, e.g. by the text field).
    pub action: &'static [(KeyCode, A)],
    /// Only where the operator is simulated (the built-in or a scenario sim).
    pub simulated: bool,
}

impl<A> Binding<A> {
    pub const fn new(
        key: &'static str,
        help: &'static str,
        action: &'static [(KeyCode, A)],
    ) -> Self {
        Binding {
            key,
            help,
            action,
            simulated: false,
        }
    }

    /// The row for the simulated operator only.
    pub const fn simulated(self) -> Self {
        Binding {
            simulated: true,
            ..self
        }
    }
}

/// What the keys that work in every step do.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Global {
    Estop,
    /// Arm the clear of the E-stop (the `y` that confirms is the clear's own key).
    ClearEstop,
    Next,
    Back,
    Help,
    Quit,
}

/// Keys that work in every step.
pub const GLOBAL: &[Binding<Global>] = &[
    // Space types a space in a text field; F12 stops there too (`update::is_estop_key`).
    Binding::new(
        "Space/F12",
        "EMERGENCY STOP",
        &[
            (KeyCode::Char(' '), Global::Estop),
            (KeyCode::F(12), Global::Estop),
        ],
    ),
    Binding::new(
        "R y",
        "clear E-stop",
        &[(KeyCode::Char('R'), Global::ClearEstop)],
    ),
    Binding::new("Tab", "next step", &[(KeyCode::Tab, Global::Next)]),
    Binding::new("S-Tab", "back", &[(KeyCode::BackTab, Global::Back)]),
    Binding::new("?", "help", &[(KeyCode::Char('?'), Global::Help)]),
    Binding::new("q", "quit", &[(KeyCode::Char('q'), Global::Quit)]),
];

/// An action of one step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Action {
    Reconfig(reconfig::Action),
    Placement(placement::Action),
    Attach(attach::Action),
    Poses(poses::Action),
    Calibrate(calibrate::Action),
    Export(export::Action),
}

impl Action {
    /// The step the action belongs to.
    pub fn step(self) -> Step {
        match self {
            Action::Reconfig(_) => Step::Reconfiguration,
            Action::Placement(_) => Step::Placement,
            Action::Attach(_) => Step::Attachment,
            Action::Poses(_) => Step::Poses,
            Action::Calibrate(_) => Step::Calibration,
            Action::Export(_) => Step::Export,
        }
    }
}

/// The action of `code` in `table`, if it has one.
pub fn find<A: Copy>(table: &[Binding<A>], code: KeyCode, simulated: bool) -> Option<A> {
    table
        .iter()
        .filter(|b| simulated || !b.simulated)
        .flat_map(|b| b.action)
        .find(|(k, _)| *k == code)
        .map(|(_, a)| *a)
}

fn shown<A>(table: &[Binding<A>], simulated: bool) -> Vec<(&'static str, &'static str)> {
    table
        .iter()
        .filter(|b| simulated || !b.simulated)
        .map(|b| (b.key, b.help))
        .collect()
}

/// The keys of one step as the key bar and the help show them.
pub fn rows(step: Step, simulated: bool) -> Vec<(&'static str, &'static str)> {
    match step {
        Step::Reconfiguration => shown(reconfig::KEYS, simulated),
        Step::Placement => shown(placement::KEYS, simulated),
        Step::Attachment => shown(attach::KEYS, simulated),
        Step::Poses => shown(poses::KEYS, simulated),
        Step::Calibration => shown(calibrate::KEYS, simulated),
        Step::Export => shown(export::KEYS, simulated),
    }
}

/// The global keys as the help shows them.
pub fn global_rows() -> Vec<(&'static str, &'static str)> {
    shown(GLOBAL, true)
}

/// What `code` does in `step`, if anything.
pub fn lookup(step: Step, code: KeyCode, simulated: bool) -> Option<Action> {
    match step {
        Step::Reconfiguration => find(reconfig::KEYS, code, simulated).map(Action::Reconfig),
        Step::Placement => find(placement::KEYS, code, simulated).map(Action::Placement),
        Step::Attachment => find(attach::KEYS, code, simulated).map(Action::Attach),
        Step::Poses => find(poses::KEYS, code, simulated).map(Action::Poses),
        Step::Calibration => find(calibrate::KEYS, code, simulated).map(Action::Calibrate),
        Step::Export => find(export::KEYS, code, simulated).map(Action::Export),
    }
}

/// Carry out a step's action.
pub fn perform(app: &mut App, action: Action, fx: &mut Vec<Effect>) {
    match action {
        Action::Reconfig(a) => reconfig::perform(app, a, fx),
        Action::Placement(a) => placement::perform(app, a),
        Action::Attach(a) => attach::perform(app, a, fx),
        Action::Poses(a) => poses::perform(app, a, fx),
        Action::Calibrate(a) => calibrate::perform(app, a, fx),
        Action::Export(a) => export::perform(app, a, fx),
    }
}

/// Draw the body of the current step.
pub fn draw(frame: &mut Frame, area: Rect, app: &App, t: Theme) {
    match app.step {
        Step::Reconfiguration => reconfig::draw(frame, area, app, t),
        Step::Placement => placement::draw(frame, area, app, t),
        Step::Attachment => attach::draw(frame, area, app, t),
        Step::Poses => poses::draw(frame, area, app, t),
        Step::Calibration => calibrate::draw(frame, area, app, t),
        Step::Export => export::draw(frame, area, app, t),
    }
}
