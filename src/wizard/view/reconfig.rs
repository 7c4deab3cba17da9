//! Step 1: what changed, and what that implies.

use ratatui::Frame;
use ratatui::layout::{Constraint, Layout, Rect};
use ratatui::text::{Line, Span};
use ratatui::widgets::{Block, Borders, Paragraph};

use super::Theme;
use crate::wizard::app::App;
use crate::wizard::plan::Change;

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
        Paragraph::new(lines).block(
            Block::default()
                .borders(Borders::ALL)
                .title(" Reconfiguration "),
        ),
        left,
    );
    let mut lines = Vec::new();
    match &app.plan {
        Ok(plan) => {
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
        Err(e) => lines.push(Line::from(Span::styled(e.clone(), t.warn()))),
    }
    frame.render_widget(
        Paragraph::new(lines).block(Block::default().borders(Borders::ALL).title(" Plan ")),
        right,
    );
}
