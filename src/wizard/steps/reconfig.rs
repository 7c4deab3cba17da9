//! Step 1: what changed, and what that implies.

use crossterm::event::KeyCode;
use ratatui::Frame;
use ratatui::layout::{Constraint, Layout, Rect};
use ratatui::text::{Line, Span};
use ratatui::widgets::{Block, Borders, Paragraph};

use super::Binding;
use crate::wizard::app::{App, Editing, PlanState, TextInput};
use crate::wizard::msg::{Effect, JournalAction};
use crate::wizard::plan::Change;
use crate::wizard::view::Theme;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Action {
    Up,
    Down,
    /// Tick (or untick) the change under the cursor.
    Toggle,
    EditLabel,
    /// The next starting profile.
    NextProfile,
}

pub const KEYS: &[Binding<Action>] = &[
    Binding::new(
        "↑↓",
        "choose",
        &[(KeyCode::Up, Action::Up), (KeyCode::Down, Action::Down)],
    ),
    Binding::new(
        "Enter/x",
        "tick what changed",
        &[
            (KeyCode::Enter, Action::Toggle),
            (KeyCode::Char('x'), Action::Toggle),
        ],
    ),
    Binding::new("l", "label", &[(KeyCode::Char('l'), Action::EditLabel)]),
    Binding::new(
        "p",
        "starting profile",
        &[(KeyCode::Char('p'), Action::NextProfile)],
    ),
];

pub fn perform(app: &mut App, action: Action, fx: &mut Vec<Effect>) {
    let n = Change::ALL.len();
    match action {
        Action::Up => app.reconfig.cursor = app.reconfig.cursor.saturating_sub(1),
        Action::Down => app.reconfig.cursor = (app.reconfig.cursor + 1).min(n - 1),
        Action::Toggle => {
            let change = Change::ALL[app.reconfig.cursor.min(n - 1)];
            if let Some(k) = app.reconfig.changes.iter().position(|c| *c == change) {
                app.reconfig.changes.remove(k);
            } else {
                app.reconfig.changes.push(change);
            }
            fx.push(app.request_plan());
            fx.push(Effect::Journal(reconfig_action(app)));
        }
        Action::EditLabel => {
            app.input = Some(TextInput {
                target: Editing::Label,
                text: app.reconfig.label.clone(),
            });
        }
        Action::NextProfile if app.profiles.len() > 1 => {
            let k = (app.profile_choice + 1) % app.profiles.len();
            choose_profile(app, k, fx);
        }
        Action::NextProfile => {}
    }
}

/// The label typed in: it names the profile file, so only letters, digits, `-`, `_`, `.`.
pub fn commit_label(app: &mut App, text: String, fx: &mut Vec<Effect>) {
    // The label names the profile's file: a space typed in it becomes `-`.
    let spaced = text.contains(' ');
    let text = text.split_whitespace().collect::<Vec<_>>().join("-");
    let ok = !text.is_empty()
        && text
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'));
    if ok {
        app.reconfig.label = text;
        fx.push(Effect::Journal(JournalAction::Label(
            app.reconfig.label.clone(),
        )));
        if spaced {
            app.notice = Some(format!(
                "label {} (a space becomes - in the file name)",
                app.reconfig.label
            ));
        }
    } else {
        app.notice = Some("a label is letters, digits, - _ . (it names the file)".into());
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
    fx.push(Effect::Journal(JournalAction::Profile(name)));
    fx.push(app.request_plan());
}

/// The journal line that records the reconfiguration choices (read back by `--resume`).
pub fn reconfig_action(app: &App) -> JournalAction {
    JournalAction::Changes(
        Change::ALL
            .into_iter()
            .filter(|c| app.reconfig.changes.contains(c))
            .collect(),
    )
}

pub fn draw(frame: &mut Frame, area: Rect, app: &App, t: Theme) {
    let [left, right] =
        Layout::horizontal([Constraint::Percentage(45), Constraint::Percentage(55)]).areas(area);
    let mut lines = vec![
        Line::from(vec![
            Span::styled("Robot   ", t.dim()),
            Span::raw(format!(
                "{} ({} wires)",
                app.nominal.robot_name,
                app.wire_count()
            )),
        ]),
        Line::from(vec![
            Span::styled("Profile ", t.dim()),
            Span::raw(app.session.profile_source.clone()),
            Span::styled(
                if app.profiles.len() > 1 {
                    format!(
                        "  (p: {} of {})",
                        app.profile_choice + 1,
                        app.profiles.len()
                    )
                } else {
                    String::new()
                },
                t.dim(),
            ),
        ]),
        Line::from(vec![
            Span::styled("        ", t.dim()),
            Span::raw(format!("label {}", app.nominal.label)),
        ]),
        Line::from(vec![
            Span::styled("Label   ", t.dim()),
            Span::raw(app.reconfig.label.clone()),
        ]),
        Line::from(""),
        Line::from(Span::styled("What changed?", t.title())),
    ];
    for (k, c) in Change::ALL.iter().enumerate() {
        let ticked = app.reconfig.changes.contains(c);
        let text = format!("[{}] {}", if ticked { "x" } else { " " }, c.label());
        let style = if k == app.reconfig.cursor {
            t.selected()
        } else {
            ratatui::style::Style::default()
        };
        lines.push(Line::from(Span::styled(text, style)));
    }
    frame.render_widget(
        Paragraph::new(lines)
            .wrap(ratatui::widgets::Wrap { trim: false })
            .block(
                Block::default()
                    .borders(Borders::ALL)
                    .title(" Reconfiguration "),
            ),
        left,
    );
    let mut lines = Vec::new();
    match &app.plan {
        PlanState::Ready(plan) => {
            lines.push(Line::from(vec![
                Span::styled("Free parameters ", t.dim()),
                Span::raw(format!("{} ({})", plan.free, plan.layout.count)),
            ]));
            lines.push(Line::from(vec![
                Span::styled("Poses to hold   ", t.dim()),
                Span::raw(format!("{}", plan.poses.len())),
            ]));
            lines.push(Line::from(vec![
                Span::styled("External pose   ", t.dim()),
                Span::raw(app.poses.external.label()),
            ]));
            if let Some((path, sigma)) = &app.planning_noise {
                let worst = sigma.iter().copied().fold(0.0, f64::max);
                lines.push(Line::from(vec![
                    Span::styled("Reading noise   ", t.dim()),
                    Span::raw(format!(
                        "≤ {:.3} mm, estimated by {}",
                        worst * 1e3,
                        std::path::Path::new(path)
                            .file_name()
                            .map(|f| f.to_string_lossy().into_owned())
                            .unwrap_or_else(|| path.clone())
                    )),
                ]));
            }
            lines.push(Line::from(""));
            lines.push(Line::from(Span::styled(
                "Predicted accuracy (worst 1σ, Cramér–Rao)",
                t.title(),
            )));
            for (kind, worst, undetermined) in plan.summary() {
                let unit_mm = !kind.starts_with("axis");
                let value = match worst {
                    Some(v) if unit_mm => format!("{:.2} mm", v * 1000.0),
                    Some(v) => format!("{:.2} mrad", v * 1000.0),
                    None => "—".into(),
                };
                let mut spans = vec![Span::raw(format!("  {kind:<12} {value:>12}"))];
                if undetermined > 0 {
                    spans.push(Span::styled(
                        format!("  {undetermined} not determined"),
                        t.warn(),
                    ));
                }
                lines.push(Line::from(spans));
            }
        }
        other => lines.push(Line::from(Span::styled(
            other.not_ready().unwrap_or_default(),
            t.warn(),
        ))),
    }
    frame.render_widget(
        Paragraph::new(lines)
            .wrap(ratatui::widgets::Wrap { trim: false })
            .block(Block::default().borders(Borders::ALL).title(" Plan ")),
        right,
    );
}
