//! Step 3: attach each wire under impedance control, then pretension.

use ratatui::Frame;
use ratatui::layout::{Constraint, Layout, Rect};
use ratatui::style::Style;
use ratatui::text::{Line, Span};
use ratatui::widgets::{Block, Borders, Cell, Paragraph, Row, Table};

use crossterm::event::KeyCode;

use super::Binding;
use crate::link::protocol::Message;
use crate::wizard::app::{App, AttachPhase, Confirm, Step};
use crate::wizard::history::Quantity;
use crate::wizard::motion::{HoldPurpose, believed_pose, command_tensions, request_hold};
use crate::wizard::msg::{Effect, JournalAction};
use crate::wizard::view::plots::{Reference, gauge, time_series};
use crate::wizard::view::{Theme, mm};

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

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Action {
    Impedance,
    /// The simulated operator pulls the wire out.
    Pull,
    /// The simulated operator hooks it on.
    Hook,
    Confirm,
    Pretension,
    Up,
    Down,
}

pub const KEYS: &[Binding<Action>] = &[
    Binding::new("i", "impedance", &[(KeyCode::Char('i'), Action::Impedance)]),
    Binding::new("p", "pull(sim)", &[(KeyCode::Char('p'), Action::Pull)]).simulated(),
    Binding::new("a", "hook(sim)", &[(KeyCode::Char('a'), Action::Hook)]).simulated(),
    Binding::new("Enter", "confirm", &[(KeyCode::Enter, Action::Confirm)]),
    Binding::new(
        "t",
        "pretension",
        &[(KeyCode::Char('t'), Action::Pretension)],
    ),
    Binding::new(
        "↑↓",
        "wire",
        &[(KeyCode::Up, Action::Up), (KeyCode::Down, Action::Down)],
    ),
];

pub fn perform(app: &mut App, action: Action, fx: &mut Vec<Effect>) {
    let n = app.wire_count();
    let i = app.attach.selected.min(n.saturating_sub(1));
    match action {
        Action::Up => app.attach.selected = i.saturating_sub(1),
        Action::Down => app.attach.selected = (i + 1).min(n.saturating_sub(1)),
        Action::Impedance => {
            if app.attach.pretensioned && app.attach.phase[i] == AttachPhase::Attached {
                app.confirm = Some(Confirm::Slacken(i));
                app.notice = Some(format!(
                    "{} is pretensioned: make it slack in impedance? y does, any other key keeps it",
                    app.nominal.robot.wires[i].name
                ));
                return;
            }
            impedance(app, i, fx);
        }
        // The table offers these only with a simulated operator; an action sent otherwise
        // does nothing.
        Action::Pull if app.session.simulated => fx.push(Effect::SimPull {
            wire: i,
            metres: SIM_PULL,
        }),
        Action::Hook if app.session.simulated => fx.push(Effect::SimAttach { wire: i }),
        Action::Pull | Action::Hook => {}
        Action::Confirm => {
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
            if app.rig_blocked() {
                return;
            }
            app.attach.phase[i] = AttachPhase::Attached;
            fx.push(Effect::Mode {
                wire: i,
                mode: Message::Hold,
            });
            fx.push(Effect::Journal(JournalAction::Attached(
                app.nominal.robot.wires[i].name.clone(),
            )));
            if let Some(next) = (0..n).find(|&k| app.attach.phase[k] != AttachPhase::Attached) {
                app.attach.selected = next;
            }
        }
        Action::Pretension => pretension(app, fx),
    }
}

/// Put wire `i` in impedance to attach it by hand (it goes slack: the pretension is gone).
pub fn impedance(app: &mut App, i: usize, fx: &mut Vec<Effect>) {
    if app.rig_blocked() {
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
    if app.attach.pretensioned {
        app.attach.pretensioned = false;
        app.notice = Some(format!(
            "{} in impedance: the wires are no longer pretensioned (t once it is attached)",
            app.nominal.robot.wires[i].name
        ));
    }
    fx.push(Effect::Journal(JournalAction::Impedance(
        app.nominal.robot.wires[i].name.clone(),
    )));
}

/// Pretension every wire to the tensions that hold the platform where it is (step 3's `t`,
/// and step 4's after a resume, reconnect, watchdog or E-stop).
pub fn pretension(app: &mut App, fx: &mut Vec<Effect>) {
    if app.rig_blocked() {
        return;
    }
    let n = app.wire_count();
    if let Some(k) = (0..n).find(|&k| app.attach.phase[k] != AttachPhase::Attached) {
        app.notice = Some(format!(
            "attach every wire first ({} is not)",
            app.nominal.robot.wires[k].name
        ));
        return;
    }
    request_hold(app, believed_pose(app), HoldPurpose::Pretension, fx);
}

/// The tensions that hold the platform where it is came back: pretension every wire to
/// them.
pub fn pretensioned(app: &mut App, tensions: Vec<f64>, fx: &mut Vec<Effect>) {
    app.attach.hold = Some(tensions.clone());
    command_tensions(tensions, fx);
    app.attach.pretensioned = true;
    fx.push(Effect::Journal(JournalAction::Pretensioned));
    if app.step == Step::Poses {
        // Jogging starts again from the readings as they are now.
        app.poses.base = None;
        app.poses.target = believed_pose(app);
        app.poses.commanded = app.poses.target;
        app.notice = Some("re-tensioned: jogging goes on once every wire holds".into());
    } else {
        app.notice = Some("pretensioned: Tab goes on to the poses".into());
    }
}

/// Watch wire `i`'s telemetry in impedance for the tension step of a wire hooked on.
pub fn detect_attachment(app: &mut App, i: usize) {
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

pub fn draw(frame: &mut Frame, area: Rect, app: &App, t: Theme) {
    let n = app.wire_count();
    // The table first (every wire when it fits), then the live plots; the hint only when
    // the screen is tall (the key bar has the keys).
    let help_h = if area.height >= 30 { 3 } else { 0 };
    let table_h = (n as u16 + 3).min((area.height.saturating_sub(help_h) * 3 / 5).max(4));
    let [table_area, plots_area, help] = Layout::vertical([
        Constraint::Length(table_h),
        Constraint::Min(0),
        Constraint::Length(help_h),
    ])
    .areas(area);
    let visible = table_area.height.saturating_sub(3) as usize;
    let first = app
        .attach
        .selected
        .saturating_sub(visible.saturating_sub(1))
        .min(n.saturating_sub(visible.max(1)));
    let gauge_w = if area.width >= 120 { 30 } else { 12 };
    let slack = app.slack_wires();
    let rows: Vec<Row> = (first..n)
        .take(visible.max(1))
        .map(|i| {
            let w = &app.wires[i];
            let spec = &app.nominal.robot.wires[i];
            let tension = w.tension.unwrap_or(0.0);
            let hold = app.attach.hold.as_ref().and_then(|h| h.get(i).copied());
            let phase = match app.attach.phase[i] {
                AttachPhase::Waiting => Span::styled("waiting", t.dim()),
                AttachPhase::Impedance => Span::styled("impedance: pull + hook", t.warn()),
                AttachPhase::Detected => Span::styled("detected: Enter", t.warn()),
                AttachPhase::Attached => Span::styled("attached", t.ok()),
            };
            let paid = if matches!(
                app.attach.phase[i],
                AttachPhase::Impedance | AttachPhase::Detected
            ) {
                mm(w.reading - app.attach.reading_at_entry[i])
            } else {
                "—".into()
            };
            let state = if slack.contains(&i) {
                Span::styled("SLACK", t.warn())
            } else {
                Span::styled("taut", t.ok())
            };
            let style = if i == app.attach.selected {
                t.selected()
            } else {
                Style::default()
            };
            Row::new(vec![
                Cell::from(spec.name.clone()),
                Cell::from(w.mode.mnemonic()),
                Cell::from(format!("{tension:7.1}")),
                Cell::from(gauge(tension, spec.tension.max, hold, gauge_w)),
                Cell::from(
                    hold.map(|h| format!("{h:6.0}"))
                        .unwrap_or_else(|| "     —".into()),
                ),
                Cell::from(paid),
                Cell::from(Line::from(phase)),
                Cell::from(Line::from(state)),
            ])
            .style(style)
        })
        .collect();
    let top = app
        .nominal
        .robot
        .wires
        .iter()
        .map(|w| w.tension.max)
        .fold(0.0, f64::max);
    let table = Table::new(
        rows,
        [
            Constraint::Length(5),
            Constraint::Length(5),
            Constraint::Length(8),
            Constraint::Length(gauge_w as u16),
            Constraint::Length(6),
            Constraint::Length(9),
            Constraint::Length(23),
            Constraint::Length(6),
        ],
    )
    .header(
        Row::new(vec![
            "wire".to_owned(),
            "mode".to_owned(),
            "N".to_owned(),
            // The gauge's scale: zero to the wire's maximum; ┃ the hold target.
            format!("0–{top:.0} N ┃hold"),
            "hold N".to_owned(),
            "out mm".to_owned(),
            "phase".to_owned(),
            "state".to_owned(),
        ])
        .style(t.title()),
    )
    .block(Block::default().borders(Borders::ALL).title(format!(
        " Wires — {} of {} attached{} ",
        app.attach
            .phase
            .iter()
            .filter(|p| **p == AttachPhase::Attached)
            .count(),
        n,
        if app.attach.pretensioned {
            ", pretensioned"
        } else {
            ""
        }
    )));
    frame.render_widget(table, table_area);
    live_plots(
        frame,
        plots_area,
        app,
        app.attach.selected,
        app.attach.hold.as_deref(),
        &[],
        t,
    );
    if help_h > 0 {
        let text = if app.session.simulated {
            "i: impedance (soft: pull it by hand) · p: pull out (sim) · a: hook on (sim) · Enter: confirm · t: pretension all"
        } else {
            "i: impedance (soft: pull it out by hand and hook it on) · Enter: confirm the detected attachment · t: pretension all"
        };
        frame.render_widget(
            Paragraph::new(vec![Line::from(text)])
                .wrap(ratatui::widgets::Wrap { trim: true })
                .block(Block::default().borders(Borders::TOP)),
            help,
        );
    }
}

/// The tension and reading plots of steps 3 and 4 side by side (tension alone on a narrow
/// screen): wire `selected` highlighted, its tension range and `target` (if any) drawn, and
/// `extra` lines or notes (the settle test's figures).
pub fn live_plots(
    frame: &mut Frame,
    area: Rect,
    app: &App,
    selected: usize,
    target: Option<&[f64]>,
    extra: &[Reference],
    t: Theme,
) {
    let n = app.wire_count();
    if n == 0 || area.height < 6 {
        return;
    }
    let selected = selected.min(n - 1);
    let range = app.nominal.robot.wires[selected].tension;
    let mut refs = vec![
        Reference::range(&format!("▄ {:.0}–{:.0} N", range.min, range.max), range.min),
        Reference::range("", range.max),
    ];
    if let Some(v) = target.and_then(|h| h.get(selected)) {
        refs.push(Reference::target(format!("• target {v:.0}"), *v));
    }
    for r in extra {
        refs.push(Reference {
            name: r.name.clone(),
            value: r.value,
            marker: r.marker,
        });
    }
    let [tension, reading] = if area.width >= 100 {
        Layout::horizontal([Constraint::Percentage(60), Constraint::Percentage(40)]).areas(area)
    } else {
        Layout::horizontal([Constraint::Fill(1), Constraint::Length(0)]).areas(area)
    };
    time_series(
        frame,
        tension,
        app,
        Quantity::Tension,
        Some(selected),
        &refs,
        t,
    );
    time_series(
        frame,
        reading,
        app,
        Quantity::Reading,
        Some(selected),
        &[],
        t,
    );
}
