//! Step 3: attach each wire under impedance control, then pretension.

use ratatui::Frame;
use ratatui::layout::{Constraint, Layout, Rect};
use ratatui::style::Style;
use ratatui::text::{Line, Span};
use ratatui::widgets::{Block, Borders, Cell, Paragraph, Row, Table};

use super::{Theme, bar, mm};
use crate::wizard::app::{App, AttachPhase};

pub fn draw(frame: &mut Frame, area: Rect, app: &App, t: Theme) {
    let [table_area, help] =
        Layout::vertical([Constraint::Min(4), Constraint::Length(3)]).areas(area);
    let n = app.wire_count();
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
            let hold = app
                .attach
                .hold
                .as_ref()
                .and_then(|h| h.get(i).copied())
                .unwrap_or(50.0);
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
                Cell::from(bar(tension / (2.0 * hold).max(1.0), gauge_w)),
                Cell::from(format!("{hold:6.0}")),
                Cell::from(paid),
                Cell::from(Line::from(phase)),
                Cell::from(Line::from(state)),
            ])
            .style(style)
        })
        .collect();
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
            "wire", "mode", "N", "tension", "hold N", "out mm", "phase", "state",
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
