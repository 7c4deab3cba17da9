//! Step 4: the planned poses, the jog, the hold and the captured samples.

use ratatui::Frame;
use ratatui::layout::{Constraint, Layout, Rect};
use ratatui::style::Style;
use ratatui::text::{Line, Span};
use ratatui::widgets::{Block, Borders, Cell, Gauge, Paragraph, Row, Table};

use crossterm::event::KeyCode;
use nalgebra::Vector6;

use super::{Binding, attach};
use crate::model::Pose;
use crate::wizard::app::{App, Confirm, ExternalSource, JOG_STEPS, Motion};
use crate::wizard::capture::{
    DWELL, SETTLE_SPEED, SETTLE_TENSION_SD, SETTLE_TENSION_SHARE, begin_hold,
};
use crate::wizard::history::Quantity;
use crate::wizard::motion::{ensure_base, jog_to};
use crate::wizard::msg::{Effect, JournalAction};
use crate::wizard::view::plots::Reference;
use crate::wizard::view::{Theme, mm};

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Action {
    /// Jog to the next planned pose.
    NextPose,
    /// Hold where the jog goes and capture once settled.
    Capture,
    /// Nudge the target along x, y or z (0, 1, 2), or turn about it in rotate mode.
    Jog {
        axis: usize,
        sign: f64,
    },
    Rotate,
    Coarser,
    Finer,
    External,
    Redo,
    Skip,
    /// Pretension every wire again (after a resume, reconnect, watchdog or E-stop).
    Retension,
}

const fn jog(axis: usize, sign: f64) -> Action {
    Action::Jog { axis, sign }
}

pub const KEYS: &[Binding<Action>] = &[
    Binding::new("g", "next pose", &[(KeyCode::Char('g'), Action::NextPose)]),
    Binding::new(
        "Enter",
        "hold + capture",
        &[(KeyCode::Enter, Action::Capture)],
    ),
    Binding::new(
        "←→↑↓",
        "jog x y",
        &[
            (KeyCode::Right, jog(0, 1.0)),
            (KeyCode::Left, jog(0, -1.0)),
            (KeyCode::Up, jog(1, 1.0)),
            (KeyCode::Down, jog(1, -1.0)),
        ],
    ),
    Binding::new(
        "PgUp/Dn",
        "jog z",
        &[
            (KeyCode::PageUp, jog(2, 1.0)),
            (KeyCode::PageDown, jog(2, -1.0)),
        ],
    ),
    Binding::new("r", "rotate mode", &[(KeyCode::Char('r'), Action::Rotate)]),
    Binding::new(
        "+/-",
        "step size",
        &[
            (KeyCode::Char('+'), Action::Coarser),
            (KeyCode::Char('='), Action::Coarser),
            (KeyCode::Char('-'), Action::Finer),
        ],
    ),
    Binding::new(
        "e",
        "external source",
        &[(KeyCode::Char('e'), Action::External)],
    ),
    Binding::new("d", "redo last", &[(KeyCode::Char('d'), Action::Redo)]),
    Binding::new("s", "skip pose", &[(KeyCode::Char('s'), Action::Skip)]),
    Binding::new(
        "t",
        "re-tension",
        &[(KeyCode::Char('t'), Action::Retension)],
    ),
];

pub fn perform(app: &mut App, action: Action, fx: &mut Vec<Effect>) {
    match action {
        Action::Jog { axis, sign } => {
            let (dt, dr) = JOG_STEPS[app.poses.speed_step.min(JOG_STEPS.len() - 1)];
            let mut delta = Vector6::zeros();
            if app.poses.rotate {
                delta[3 + axis] = sign * dr;
            } else {
                delta[axis] = sign * dt;
            }
            // During a detour the operator nudges the real target, not the via pose.
            let target = app.poses.then.unwrap_or(app.poses.target).perturbed(&delta);
            jog_to(app, target, fx);
        }
        Action::Rotate => app.poses.rotate = !app.poses.rotate,
        Action::Coarser => {
            app.poses.speed_step = (app.poses.speed_step + 1).min(JOG_STEPS.len() - 1);
        }
        Action::Finer => app.poses.speed_step = app.poses.speed_step.saturating_sub(1),
        Action::NextPose => match app.next_planned() {
            Some(p) => jog_to(app, p, fx),
            None => app.notice = Some("every planned pose is done".into()),
        },
        Action::Retension => {
            if app.poses.motion != Motion::Idle {
                app.notice = Some("re-tension once the platform holds still".into());
                return;
            }
            attach::pretension(app, fx);
        }
        Action::Capture => {
            if app.poses.motion == Motion::AwaitingExternal {
                return;
            }
            if let Some(why) = app.motion_blocker() {
                app.notice = Some(why);
                return;
            }
            ensure_base(app);
            app.poses.capture_armed = true;
            match app.poses.motion {
                Motion::Idle => {
                    app.poses.target = app.poses.commanded;
                    begin_hold(app, fx);
                }
                Motion::Jogging if !app.poses.arrived() => {
                    app.notice = Some(format!(
                        "capture queued: it is taken once the platform is there and settled{}",
                        if app.poses.then.is_some() {
                            " (going round by a pose that is clear)"
                        } else {
                            ""
                        }
                    ));
                }
                _ => {}
            }
        }
        Action::External => {
            app.poses.external = match app.poses.external {
                ExternalSource::Sensor => ExternalSource::Typed,
                ExternalSource::Typed => ExternalSource::None,
                ExternalSource::None => ExternalSource::Sensor,
            };
            fx.push(Effect::Journal(JournalAction::External(app.poses.external)));
        }
        Action::Skip if app.poses.index < app.planned_count() => {
            app.poses.skipped.push(app.poses.index);
            fx.push(Effect::Journal(JournalAction::Skip(app.poses.index)));
            app.poses.index += 1;
        }
        Action::Skip => {}
        Action::Redo => {
            if let Some(c) = app.poses.captured.last() {
                app.notice = Some(format!(
                    "discard {} to capture it again? y discards, any other key keeps it",
                    c.sample.id
                ));
                app.confirm = Some(Confirm::Discard);
            }
        }
    }
}

/// Discard the last captured sample (the operator said yes): the plan comes back to it.
pub fn discard_last(app: &mut App, fx: &mut Vec<Effect>) {
    if let Some(c) = app.poses.captured.pop() {
        app.export.earlier = None;
        fx.push(Effect::Journal(JournalAction::Discard(c.sample.id.clone())));
        if let Some(k) = c.planned {
            app.poses.index = k;
        }
        app.notice = Some(format!("discarded {}: capture it again", c.sample.id));
    }
}

/// A planned pose's name, as the journal and the script have it: `p1`, `p2`, … (0-based
/// index `k`).
pub fn pose_id(k: usize) -> String {
    format!("p{}", k + 1)
}

/// Each winch's mode and tension, as many to a line as fit in `width`: the ones not holding
/// their tension stand out.
fn wire_lines(app: &App, width: u16, t: Theme) -> Vec<Line<'static>> {
    const CELL: usize = 11;
    let per_line = (usize::from(width) / CELL).max(1);
    let loose = app.not_holding();
    let cells: Vec<Span<'static>> = (0..app.wire_count())
        .map(|i| {
            let w = &app.wires[i];
            let mode = if w.seen.is_none() {
                "—"
            } else {
                w.mode.mnemonic()
            };
            let tension = w
                .tension
                .map(|v| format!("{v:.0}"))
                .unwrap_or_else(|| "—".into());
            let text = format!(
                "{:<CELL$}",
                format!("{} {mode} {tension}", app.nominal.robot.wires[i].name)
            );
            if loose.contains(&i) {
                Span::styled(text, t.warn())
            } else {
                Span::raw(text)
            }
        })
        .collect();
    cells
        .chunks(per_line)
        .map(|chunk| Line::from(chunk.to_vec()))
        .collect()
}

fn pose_text(p: &Pose) -> String {
    let a = p.to_array();
    format!(
        "{:6.3} {:6.3} {:6.3} {:5.1} {:5.1} {:5.1}°",
        a[0],
        a[1],
        a[2],
        a[3].to_degrees(),
        a[4].to_degrees(),
        a[5].to_degrees()
    )
}

/// Wire `i`'s tension over the last [`DWELL`] s from the plots' history: mean and
/// standard deviation, N — what the capture's settle test looks at.
fn recent_tension(app: &App, i: usize) -> Option<(f64, f64)> {
    let s: Vec<f64> = app
        .history
        .series(i, Quantity::Tension, app.now)
        .into_iter()
        .filter(|(t, _)| *t >= -DWELL)
        .map(|(_, v)| v)
        .collect();
    if s.len() < 2 {
        return None;
    }
    let k = s.len() as f64;
    let mean = s.iter().sum::<f64>() / k;
    let sd = (s.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / k).sqrt();
    Some((mean, sd))
}

/// The wire the step-4 plots highlight: while holding, the one furthest from settled (its
/// tension's spread over the last second against its settle limit); otherwise the one
/// selected in step 3.
fn highlighted(app: &App) -> usize {
    if !matches!(app.poses.motion, Motion::Settling) {
        return app.attach.selected;
    }
    (0..app.wire_count())
        .map(|i| {
            let sd = recent_tension(app, i).map_or(0.0, |(_, sd)| sd);
            (i, sd / settle_limit(app, i))
        })
        .max_by(|a, b| a.1.total_cmp(&b.1))
        .map(|(i, _)| i)
        .unwrap_or(app.attach.selected)
}

/// The tension spread over the dwell that still counts as settled for wire `i`, N.
fn settle_limit(app: &App, i: usize) -> f64 {
    SETTLE_TENSION_SD.max(SETTLE_TENSION_SHARE * app.nominal.robot.wires[i].tension.max)
}

pub fn draw(frame: &mut Frame, area: Rect, app: &App, t: Theme) {
    // Tall screens: the live plots under the poses and the platform.
    let plots_h = if area.height >= 28 {
        area.height / 3
    } else {
        0
    };
    let [area, plots] =
        Layout::vertical([Constraint::Min(0), Constraint::Length(plots_h)]).areas(area);
    if plots_h > 0 {
        let w = highlighted(app);
        let holding = matches!(app.poses.motion, Motion::Settling);
        let target = app
            .poses
            .hold_target
            .as_deref()
            .filter(|_| holding)
            .or(app.attach.hold.as_deref());
        // While settling: the settle test's figures for this wire, its tension's spread
        // over the last second against the spread allowed.
        let band: Vec<Reference> = match recent_tension(app, w) {
            Some((_, sd)) if holding => vec![Reference::note(format!(
                "settle σ {sd:.1}/{:.1} N over {DWELL:.0} s",
                settle_limit(app, w)
            ))],
            _ => Vec::new(),
        };
        attach::live_plots(frame, plots, app, w, target, &band, t);
    }
    // On a narrow screen the plan gets just what its x y z need, the platform the rest.
    let narrow = area.width < 110;
    let [left, right] = if narrow {
        Layout::horizontal([Constraint::Length(32), Constraint::Fill(1)]).areas(area)
    } else {
        Layout::horizontal([Constraint::Percentage(38), Constraint::Percentage(62)]).areas(area)
    };
    // The plan, the next pose highlighted with its offset from the live pose.
    let live = app.sensed_pose().or(app.poses.fk_estimate);
    let planned: &[Pose] = app.plan.ready().map(|p| p.poses.as_slice()).unwrap_or(&[]);
    let visible = left.height.saturating_sub(3) as usize;
    let first = app
        .poses
        .index
        .saturating_sub(visible / 3)
        .min(planned.len().saturating_sub(visible.max(1)));
    let rows: Vec<Row> = planned
        .iter()
        .enumerate()
        .skip(first)
        .take(visible.max(1))
        .map(|(k, p)| {
            let captured = app.poses.captured.iter().find(|c| c.planned == Some(k));
            let status = if let Some(c) = captured {
                Span::styled(format!("✓ {}", mm(c.reading_spread)), t.ok())
            } else if app.poses.skipped.contains(&k) {
                Span::styled("skipped", t.dim())
            } else if k == app.poses.index {
                Span::styled("next", t.warn())
            } else {
                Span::raw("")
            };
            let offset = match live {
                Some(l) if k == app.poses.index => {
                    format!("{} mm", mm((p.position - l.position).norm()))
                }
                _ => String::new(),
            };
            let style = if k == app.poses.index {
                t.selected()
            } else {
                Style::default()
            };
            Row::new(vec![
                Cell::from(pose_id(k)),
                Cell::from(format!(
                    "{:5.2} {:5.2} {:5.2}",
                    p.position.x, p.position.y, p.position.z
                )),
                Cell::from(Line::from(status)),
                Cell::from(offset),
            ])
            .style(style)
        })
        .collect();
    // More poses than rows: the title says which are shown.
    let shown = visible.max(1).min(planned.len());
    let title = if planned.len() > shown {
        format!(
            " Plan {}–{} of {} ",
            first + 1,
            first + shown,
            planned.len()
        )
    } else {
        " Plan ".to_owned()
    };
    frame.render_widget(
        Table::new(
            rows,
            [
                Constraint::Length(4),
                Constraint::Length(17),
                Constraint::Length(if narrow { 6 } else { 9 }),
                Constraint::Fill(1),
            ],
        )
        .header(Row::new(vec!["pose", "x y z (m)", "sample", "offset"]).style(t.title()))
        .block(Block::default().borders(Borders::ALL).title(title)),
        left,
    );

    // A short screen folds the sample count into the quality box's title.
    let short = area.height < 30;
    let [info, progress, quality] = Layout::vertical([
        Constraint::Min(7),
        Constraint::Length(if short { 0 } else { 3 }),
        Constraint::Length(4),
    ])
    .areas(right);
    let (step_t, step_r) = JOG_STEPS[app.poses.speed_step.min(JOG_STEPS.len() - 1)];
    let motion = match app.poses.motion {
        Motion::Idle if app.estop.engaged => Span::styled("STOPPED (E-stop)", t.danger()),
        Motion::Idle if !app.attach.pretensioned || !app.not_holding().is_empty() => {
            Span::styled("not holding: t re-tensions", t.warn())
        }
        Motion::Idle => Span::raw("idle (holding)"),
        Motion::Jogging if app.poses.arrived() => Span::styled(
            if app.poses.capture_armed {
                "arrived — capture queued"
            } else {
                "arrived — Enter captures"
            },
            t.ok(),
        ),
        Motion::Jogging => Span::styled("jogging", t.warn()),
        Motion::Settling => {
            let held = app
                .poses
                .window
                .back()
                .zip(app.poses.window.front())
                .map(|(b, a)| b.t - a.t)
                .unwrap_or(0.0);
            Span::styled(
                format!(
                    "settling {held:.1}/{DWELL:.1} s (every winch < {:.0} mm/s, tension steady)",
                    SETTLE_SPEED * 1e3
                ),
                t.warn(),
            )
        }
        Motion::AwaitingExternal => Span::styled("type the external pose", t.warn()),
    };
    let mut lines = vec![
        Line::from(vec![
            Span::styled("target ", t.dim()),
            Span::raw(pose_text(&app.poses.target)),
        ]),
        Line::from(vec![
            Span::styled("cmd    ", t.dim()),
            Span::raw(pose_text(&app.poses.commanded)),
        ]),
        Line::from(vec![
            Span::styled("FK     ", t.dim()),
            Span::raw(
                app.poses
                    .fk_estimate
                    .map(|p| pose_text(&p))
                    .unwrap_or_else(|| "—".into()),
            ),
        ]),
        Line::from(vec![
            Span::styled("sensor ", t.dim()),
            Span::raw(
                app.sensed_pose()
                    .map(|p| pose_text(&p))
                    .unwrap_or_else(|| "—".into()),
            ),
        ]),
        Line::from(vec![
            Span::styled("jog    ", t.dim()),
            Span::raw(format!(
                "{} {} mm/{:.1}°",
                if app.poses.rotate {
                    "rotate"
                } else {
                    "translate"
                },
                step_t * 1000.0,
                step_r.to_degrees()
            )),
        ]),
        Line::from(vec![Span::styled("motion ", t.dim()), motion]),
        Line::from(vec![
            Span::styled("ext    ", t.dim()),
            Span::raw(app.poses.external.label()),
            Span::raw(if app.poses.capture_armed {
                " · capture armed"
            } else {
                ""
            }),
        ]),
    ];
    if let (Some(p), Some(l)) = (app.next_planned(), live) {
        lines.push(Line::from(vec![
            Span::styled("next   ", t.dim()),
            Span::raw(format!(
                "{} is {} mm away",
                pose_id(app.poses.index),
                mm((p.position - l.position).norm())
            )),
        ]));
    }
    lines.extend(wire_lines(app, info.width.saturating_sub(2), t));
    frame.render_widget(
        Paragraph::new(lines).block(Block::default().borders(Borders::ALL).title(" Platform ")),
        info,
    );
    let done = app.poses.captured.len();
    let total = app.planned_count().max(1);
    let count = format!(
        "{done} of {total} (at least {} to calibrate)",
        app.minimum_samples()
    );
    frame.render_widget(
        Gauge::default()
            .block(Block::default().borders(Borders::ALL).title(" Samples "))
            .gauge_style(t.ok())
            .ratio((done as f64 / total as f64).clamp(0.0, 1.0))
            .label(count.clone()),
        progress,
    );
    let quality_title = if short {
        format!(" Samples {count} ")
    } else {
        " Quality ".to_owned()
    };
    let last = app.poses.captured.last().map(|c| {
        Line::from(format!(
            "last {}: readings ±{} mm over the dwell, FK residual {} mm, {}",
            c.sample.id,
            mm(c.reading_spread),
            mm(c.fk_rms),
            if c.sample.external.is_some() {
                "with external pose"
            } else {
                "no external pose"
            }
        ))
    });
    frame.render_widget(
        Paragraph::new(last.into_iter().collect::<Vec<_>>())
            .wrap(ratatui::widgets::Wrap { trim: true })
            .block(Block::default().borders(Borders::ALL).title(quality_title)),
        quality,
    );
}
