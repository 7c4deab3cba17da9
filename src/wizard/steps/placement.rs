//! Step 2: the winch geometry as surveyed, editable, with a top and a side view.

use ratatui::Frame;
use ratatui::layout::{Constraint, Layout, Rect};
use ratatui::style::{Color, Modifier, Style};
use ratatui::symbols::Marker;
use ratatui::text::{Line, Span};
use ratatui::widgets::canvas::{Canvas, Line as CLine, Points};
use ratatui::widgets::{Block, Borders, Cell, Paragraph, Row, Table};

use crossterm::event::KeyCode;
use nalgebra::Vector3;

use super::Binding;
use crate::model::Pose;
use crate::profile::Profile;
use crate::wizard::app::{App, Editing, PLACEMENT_COLUMNS, PlanState, TextInput};
use crate::wizard::msg::{Effect, JournalAction};
use crate::wizard::view::Theme;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Action {
    Up,
    Down,
    Left,
    Right,
    /// Edit the cell under the cursor.
    Edit,
}

pub const KEYS: &[Binding<Action>] = &[
    Binding::new(
        "↑↓←→",
        "cell",
        &[
            (KeyCode::Up, Action::Up),
            (KeyCode::Down, Action::Down),
            (KeyCode::Left, Action::Left),
            (KeyCode::Right, Action::Right),
        ],
    ),
    Binding::new(
        "Enter",
        "edit",
        &[
            (KeyCode::Enter, Action::Edit),
            (KeyCode::Char('e'), Action::Edit),
        ],
    ),
    // Esc is the text field's.
    Binding::new("Esc", "cancel edit", &[]),
];

pub fn perform(app: &mut App, action: Action) {
    let n = app.wire_count();
    let p = &mut app.placement;
    match action {
        Action::Up => p.row = p.row.saturating_sub(1),
        Action::Down => p.row = (p.row + 1).min(n.saturating_sub(1)),
        Action::Left => p.column = p.column.saturating_sub(1),
        Action::Right => p.column = (p.column + 1).min(PLACEMENT_COLUMNS.len() - 1),
        Action::Edit => {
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
    }
}

/// Why an edited cell was not taken.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CellError {
    #[error("no such wire")]
    NoWire,
    #[error("a radius is ≥ 0")]
    NegativeRadius,
    #[error("a survey 1σ is > 0 (m)")]
    SurveySigma,
    #[error("not an editable column")]
    NotEditable,
}

/// The number typed into cell (`wire`, `column`).
pub fn commit_cell(app: &mut App, wire: usize, column: usize, text: &str, fx: &mut Vec<Effect>) {
    match crate::wizard::parse_number(text) {
        Some(value) => match set_cell(&mut app.nominal, wire, column, value) {
            Err(e) => app.notice = Some(e.to_string()),
            Ok(()) => {
                fx.push(Effect::Journal(JournalAction::Placement {
                    wire: app.nominal.robot.wires[wire].name.clone(),
                    column,
                    value,
                }));
                fx.push(app.request_plan());
            }
        },
        None => app.notice = Some(format!("`{text}` is not a number")),
    }
}

/// Write an edited placement cell into the profile.
fn set_cell(profile: &mut Profile, wire: usize, column: usize, v: f64) -> Result<(), CellError> {
    let Some(w) = profile.robot.wires.get_mut(wire) else {
        return Err(CellError::NoWire);
    };
    match column {
        0..=2 => w.anchor[column] = v,
        3 if v >= 0.0 => w.radius = v,
        3 => return Err(CellError::NegativeRadius),
        4 if v > 0.0 => {
            if let Some(u) = profile.uncertainty.get_mut(wire) {
                u.anchor = Some(Vector3::repeat(v));
            }
        }
        4 => return Err(CellError::SurveySigma),
        _ => return Err(CellError::NotEditable),
    }
    Ok(())
}

pub fn draw(frame: &mut Frame, area: Rect, app: &App, t: Theme) {
    let n = app.wire_count();
    let table_h = (n as u16 + 3).min(area.height.saturating_sub(6).max(5));
    let [table_area, lower] =
        Layout::vertical([Constraint::Length(table_h), Constraint::Min(3)]).areas(area);
    let visible = table_h.saturating_sub(3) as usize;
    let first = app
        .placement
        .row
        .saturating_sub(visible.saturating_sub(1))
        .min(n.saturating_sub(visible.max(1)));
    let editing = match &app.input {
        Some(i) => match i.target {
            Editing::Cell(w, c) => Some((w, c, i.text.clone())),
            _ => None,
        },
        None => None,
    };
    let rows: Vec<Row> = app
        .nominal
        .robot
        .wires
        .iter()
        .enumerate()
        .skip(first)
        .take(visible.max(1))
        .map(|(i, w)| {
            let sigma = app
                .nominal
                .wire_uncertainty(i)
                .anchor
                .map(|a| format!("{:.3}", a.max()))
                .unwrap_or_else(|| "—".into());
            let values = [
                format!("{:.3}", w.anchor.x),
                format!("{:.3}", w.anchor.y),
                format!("{:.3}", w.anchor.z),
                format!("{:.3}", w.radius),
                sigma,
            ];
            let e = w.axis.into_inner();
            let mut cells = vec![Cell::from(w.name.clone())];
            for (c, v) in values.into_iter().enumerate() {
                let text = match &editing {
                    Some((ew, ec, text)) if *ew == i && *ec == c => format!("{text}▏"),
                    _ => v,
                };
                let style = if i == app.placement.row && c == app.placement.column {
                    t.selected()
                } else {
                    Style::default()
                };
                cells.push(Cell::from(text).style(style));
                if c == 2 {
                    cells.push(Cell::from(format!("{:.2} {:.2} {:.2}", e.x, e.y, e.z)));
                }
            }
            Row::new(cells)
        })
        .collect();
    let mut header = vec!["wire"];
    header.extend(&PLACEMENT_COLUMNS[..3]);
    header.push("axis");
    header.extend(&PLACEMENT_COLUMNS[3..]);
    let table = Table::new(
        rows,
        [
            Constraint::Length(5),
            Constraint::Length(9),
            Constraint::Length(9),
            Constraint::Length(9),
            Constraint::Length(16),
            Constraint::Length(7),
            Constraint::Length(9),
        ],
    )
    .header(Row::new(header).style(t.title()))
    .block(
        Block::default()
            .borders(Borders::ALL)
            .title(" Anchors, axes, radii (m); survey 1σ (m) "),
    );
    frame.render_widget(table, table_area);

    let warn_w = if lower.width >= 120 { 40 } else { 0 };
    let [top, side, warn] = Layout::horizontal([
        Constraint::Fill(1),
        Constraint::Fill(1),
        Constraint::Length(warn_w),
    ])
    .areas(lower);
    let pose = app
        .poses
        .fk_estimate
        .unwrap_or(app.nominal.robot.workspace_centre());
    view(frame, top, app, &pose, (0, 1), " Top view x–y ", t);
    view(frame, side, app, &pose, (0, 2), " Side view x–z ", t);
    let checks = app.nominal.robot.geometry_problems();
    let no_warnings = checks.warnings.is_empty();
    let mut problems: Vec<Line> = checks
        .errors
        .into_iter()
        .map(|e| Line::from(Span::styled(format!("✗ {e}"), t.warn())))
        .collect();
    problems.extend(
        checks
            .warnings
            .into_iter()
            .map(|w| Line::from(format!("! {w}"))),
    );
    match &app.plan {
        PlanState::Ready(p) if p.workspace.is_empty() => problems.push(Line::from(Span::styled(
            "✗ no wrench-feasible pose in the frame".to_owned(),
            t.warn(),
        ))),
        PlanState::Ready(p) => problems.push(Line::from(format!(
            "feasible workspace: {:.0} % of the frame (dotted); 1…n planned poses in jog order, P platform",
            100.0 * p.workspace_share
        ))),
        other => problems.push(Line::from(format!(
            "plan: {}",
            other.not_ready().unwrap_or_default()
        ))),
    }
    if problems.len() == 1 && no_warnings {
        problems.insert(0, Line::from(Span::styled("geometry ok", t.ok())));
    }
    if warn_w > 0 {
        frame.render_widget(
            Paragraph::new(problems)
                .wrap(ratatui::widgets::Wrap { trim: true })
                .block(Block::default().borders(Borders::ALL).title(" Checks ")),
            warn,
        );
    } else if let Some(first) = problems.into_iter().next() {
        // Narrow screens: the first check goes in the top view's bottom border.
        let y = top.y + top.height.saturating_sub(1);
        let r = Rect::new(top.x + 1, y, lower.width.saturating_sub(2), 1);
        if top.height > 2 {
            frame.render_widget(Paragraph::new(first), r);
        }
    }
}

/// One projection, labelled: anchors by name (anchors over one another in this view share
/// one label), cables to the platform (lines), the platform as `P`, the planned poses by
/// their number in jog order, the wrench-feasible workspace as dots; axes in metres.
fn view(
    frame: &mut Frame,
    area: Rect,
    app: &App,
    pose: &Pose,
    (a, b): (usize, usize),
    title: &str,
    t: Theme,
) {
    let pick = |c: Color| if t.color { c } else { Color::Reset };
    let (grey, blue, green, yellow) = (
        pick(Color::DarkGray),
        pick(Color::Blue),
        pick(Color::Green),
        pick(Color::Yellow),
    );
    let block = Block::default()
        .borders(Borders::ALL)
        .title(title.to_owned());
    let inner = block.inner(area);
    frame.render_widget(block, area);
    if inner.width < 12 || inner.height < 4 {
        return;
    }
    let robot = &app.nominal.robot;
    let (lo, hi) = robot.anchor_bounds();
    let pad = 0.1 * (hi - lo).max() + 0.1;
    let (x0, x1) = (lo[a] - pad, hi[a] + pad);
    let (y0, y1) = (lo[b] - pad, hi[b] + pad);
    // Axes: the y labels in a left column, the x labels in the bottom row.
    let label_w = 6u16;
    let plot = Rect::new(
        inner.x + label_w,
        inner.y,
        inner.width - label_w,
        inner.height - 1,
    );
    let axis = ["x", "y", "z"];
    let num = |v: f64| format!("{v:.1}");
    for (row, v) in [(plot.y, y1), (plot.y + plot.height - 1, y0)] {
        frame.render_widget(
            Paragraph::new(format!("{:>5}", num(v))).style(t.dim()),
            Rect::new(inner.x, row, label_w, 1),
        );
    }
    frame.render_widget(
        Paragraph::new(format!("{:>4}m", axis[b])).style(t.dim()),
        Rect::new(inner.x, plot.y + plot.height / 2, label_w, 1),
    );
    let bottom = inner.y + inner.height - 1;
    let x_text = format!("{} m", axis[a]);
    let left = num(x0);
    let right = num(x1);
    let gap = usize::from(plot.width).saturating_sub(left.len() + right.len() + x_text.len()) / 2;
    frame.render_widget(
        Paragraph::new(format!(
            "{left}{}{x_text}{}{right}",
            " ".repeat(gap),
            " ".repeat(gap)
        ))
        .style(t.dim()),
        Rect::new(plot.x, bottom, plot.width, 1),
    );
    // Anchors within one character cell of each other share a label.
    let cell = ((x1 - x0) / f64::from(plot.width)).max((y1 - y0) / f64::from(plot.height));
    let mut groups: Vec<((f64, f64), Vec<&str>)> = Vec::new();
    for w in &robot.wires {
        let p = (w.anchor[a], w.anchor[b]);
        match groups
            .iter_mut()
            .find(|(q, _)| (q.0 - p.0).abs() < 2.0 * cell && (q.1 - p.1).abs() < 2.0 * cell)
        {
            Some((_, names)) => names.push(&w.name),
            None => groups.push((p, vec![&w.name])),
        }
    }
    let labels: Vec<((f64, f64), String)> = groups
        .into_iter()
        .map(|(p, names)| (p, names.join(",")))
        .collect();
    let anchors: Vec<(f64, f64)> = robot
        .wires
        .iter()
        .map(|w| (w.anchor[a], w.anchor[b]))
        .collect();
    let attach: Vec<(f64, f64)> = robot
        .wires
        .iter()
        .map(|w| {
            let p = pose.transform_point(&w.attachment);
            (p[a], p[b])
        })
        .collect();
    let platform = (pose.position[a], pose.position[b]);
    let planned: Vec<(f64, f64)> = app
        .plan
        .ready()
        .map(|p| {
            p.poses
                .iter()
                .map(|q| (q.position[a], q.position[b]))
                .collect()
        })
        .unwrap_or_default();
    let workspace: Vec<(f64, f64)> = app
        .plan
        .ready()
        .map(|p| p.workspace.iter().map(|q| (q[a], q[b])).collect())
        .unwrap_or_default();
    let canvas = Canvas::default()
        .marker(Marker::Braille)
        .x_bounds([x0, x1])
        .y_bounds([y0, y1])
        .paint(move |ctx| {
            ctx.draw(&Points {
                coords: &workspace,
                color: grey,
            });
            for (&(x1, y1), &(x2, y2)) in anchors.iter().zip(&attach) {
                ctx.draw(&CLine {
                    x1,
                    y1,
                    x2,
                    y2,
                    color: blue,
                });
            }
            ctx.layer();
            for (k, &(x, y)) in planned.iter().enumerate() {
                ctx.print(
                    x,
                    y,
                    Span::styled(format!("{}", k + 1), Style::default().fg(green)),
                );
            }
            ctx.print(
                platform.0,
                platform.1,
                Span::styled(
                    "P",
                    Style::default().fg(yellow).add_modifier(Modifier::BOLD),
                ),
            );
            for ((x, y), name) in &labels {
                ctx.print(
                    *x,
                    *y,
                    Span::styled(name.clone(), Style::default().fg(yellow)),
                );
            }
        });
    frame.render_widget(canvas, plot);
}
