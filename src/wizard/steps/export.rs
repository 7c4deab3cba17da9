//! Step 6: write the calibrated profile, show what changed, push it to the controllers.

use ratatui::Frame;
use ratatui::layout::{Constraint, Layout, Rect};
use ratatui::text::{Line, Span};
use ratatui::widgets::{Block, Borders, Cell, Paragraph, Row, Table};

use crossterm::event::KeyCode;

use super::Binding;
use crate::calib::output::{Provenance, calibrated_profile, sha256_hex};
use crate::calib::samples::write_csv;
use crate::export::PushPlan;
use crate::profile::Profile;
use crate::wizard::app::{App, Confirm};
use crate::wizard::msg::{Effect, JournalAction, ReportRequest};
use crate::wizard::view::{Theme, mm};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Action {
    Write,
    Push,
}

pub const KEYS: &[Binding<Action>] = &[
    Binding::new("w", "write profile", &[(KeyCode::Char('w'), Action::Write)]),
    Binding::new(
        "p",
        "push to controllers",
        &[(KeyCode::Char('p'), Action::Push)],
    ),
];

pub fn perform(app: &mut App, action: Action, fx: &mut Vec<Effect>) {
    match action {
        Action::Write => {
            if app.export.written.is_some() {
                app.notice = Some("already written; a new run writes a new file".into());
                return;
            }
            match exported_profile(app) {
                Some(profile) => fx.push(Effect::WriteProfile {
                    profile: Box::new(profile),
                    dir: app.session.out_dir.clone(),
                    journal: app.session.journal.clone(),
                }),
                None => app.notice = Some("no accepted calibration".into()),
            }
        }
        Action::Push => {
            if app.export.written.is_none() {
                app.notice = Some("write the profile first (w)".into());
                return;
            }
            if app.rig_blocked() || app.export.pushing || app.export.reading {
                return;
            }
            if let Some(profile) = exported_profile(app) {
                app.export.reading = true;
                app.export.planned = None;
                app.export.pushed = None;
                app.notice = Some("reading what the controllers hold…".into());
                fx.push(Effect::PlanPush(Box::new(profile)));
            }
        }
    }
}

/// What the controllers hold was read: show what a push changes on each and ask, or say why
/// it is refused. Nothing to change: the controllers already hold the profile.
pub fn planned(app: &mut App, plan: Result<Box<PushPlan>, Vec<String>>, fx: &mut Vec<Effect>) {
    app.export.reading = false;
    match plan {
        Err(lines) => {
            app.notice = Some("not pushed: see the table".into());
            fx.push(Effect::Journal(JournalAction::Pushed { ok: false }));
            app.export.pushed = Some(lines);
        }
        Ok(plan) if plan.changed_values() == 0 => {
            app.notice = Some("every controller already holds this profile".into());
            fx.push(Effect::Journal(JournalAction::Pushed { ok: true }));
            app.export.pushed = Some(plan.describe());
        }
        Ok(plan) => {
            let changing = plan.plans.iter().filter(|p| !p.is_empty()).count();
            app.notice = Some(format!(
                "push into the controllers? {} values change on {changing} of {} (listed \
                 above); they are backed up first. y pushes, any other key keeps them as \
                 they are",
                plan.changed_values(),
                plan.plans.len()
            ));
            app.export.planned = Some(plan);
            app.confirm = Some(Confirm::Push);
        }
    }
}

/// Push what the operator saw (the operator said yes).
pub fn push(app: &mut App, fx: &mut Vec<Effect>) {
    if app.export.pushing {
        return;
    }
    if let Some(plan) = app.export.planned.take() {
        app.export.pushing = true;
        fx.push(Effect::Push(plan));
    }
}

/// Write the commissioning report beside the written profile: at the write, and again
/// when a push has finished, so that it says what reached the controllers.
pub fn report(app: &App) -> Option<Effect> {
    let profile = app.export.written.clone()?;
    let solution = app.calib.result.as_deref()?.clone();
    let predicted = app.plan.ready().map(|p| p.predicted.clone());
    // The per-reading residuals, from the same problem the calibration solved.
    let residuals = app.plan.ready().and_then(|plan| {
        let problem = super::calibrate::calibration_problem(
            &app.nominal,
            app.captured_samples(),
            plan.layout.clone(),
            app.pose_sigma(),
        )
        .ok()?;
        crate::report::residuals_of(&problem, &solution)
    });
    let mut export = vec![format!("profile written: {}", profile.display())];
    match &app.export.pushed {
        Some(lines) => {
            export.push(
                "pushed to the controllers (rig check, backup, read-write-save-verify):".into(),
            );
            export.extend(lines.iter().cloned());
        }
        None => export.push("not pushed to the controllers yet".into()),
    }
    Some(Effect::WriteReport(Box::new(ReportRequest {
        profile,
        nominal: app.nominal.clone(),
        solution,
        predicted,
        residuals,
        export,
    })))
}

/// The calibrated profile the export step writes.
pub fn exported_profile(app: &App) -> Option<Profile> {
    let cal = app.calib.result.as_ref()?;
    let plan = app.plan.ready()?;
    let samples = app.captured_samples();
    let csv = write_csv(&samples, app.wire_count());
    let provenance = Provenance {
        samples: app
            .session
            .journal
            .as_ref()
            .map(|p| p.display().to_string())
            .unwrap_or_else(|| "wizard session (no journal)".into()),
        samples_sha256: sha256_hex(csv.as_bytes()),
    };
    Some(calibrated_profile(
        &app.nominal,
        &plan.layout,
        cal,
        &provenance,
        &app.reconfig.label,
    ))
}

pub fn draw(frame: &mut Frame, area: Rect, app: &App, t: Theme) {
    let push_h = match &app.export.planned {
        Some(plan) => (plan.plans.len() as u16 + 3).min(area.height / 2),
        None if app.export.pushed.is_some() => 5,
        None => 3,
    };
    let [head, diff, push] = Layout::vertical([
        Constraint::Length(3),
        Constraint::Min(3),
        Constraint::Length(push_h),
    ])
    .areas(area);
    let head_line = match (&app.export.written, &app.export.error) {
        (Some(p), _) => Line::from(vec![
            Span::styled("written ", t.ok()),
            Span::raw(p.display().to_string()),
            match &app.export.report {
                Some(Ok(_)) => Span::raw(" + report .html"),
                Some(Err(e)) => Span::styled(format!(" (report not written: {e})"), t.warn()),
                None => Span::raw(""),
            },
        ]),
        (None, Some(e)) => Line::from(Span::styled(format!("not written: {e}"), t.warn())),
        (None, None) => Line::from(format!(
            "w writes {}/{}/<UTC time>-{}.yaml (never over an earlier profile)",
            app.session.out_dir.display(),
            app.nominal.robot_name,
            app.reconfig.label
        )),
    };
    frame.render_widget(
        Paragraph::new(head_line).block(Block::default().borders(Borders::ALL).title(" Profile ")),
        head,
    );
    // The diff needs only the estimate (the profile itself is built when it is written).
    let new = app.calib.result.as_ref().map(|c| &c.estimate.robot);
    let visible = diff.height.saturating_sub(3) as usize;
    let rows: Vec<Row> = match &new {
        Some(robot) => robot
            .wires
            .iter()
            .zip(&app.nominal.robot.wires)
            .take(visible.max(1))
            .map(|(n, o)| {
                let d = n.anchor - o.anchor;
                let tilt = n.axis.angle(&o.axis);
                Row::new(vec![
                    Cell::from(n.name.clone()),
                    Cell::from(mm(d.x)),
                    Cell::from(mm(d.y)),
                    Cell::from(mm(d.z)),
                    Cell::from(mm(d.norm())),
                    Cell::from(format!("{:.2}", tilt.to_degrees())),
                    Cell::from(mm(n.radius - o.radius)),
                    Cell::from(mm((n.attachment - o.attachment).norm())),
                    Cell::from(mm(n.offset - o.offset)),
                ])
            })
            .collect(),
        None => Vec::new(),
    };
    frame.render_widget(
        Table::new(
            rows,
            [
                Constraint::Length(5),
                Constraint::Length(8),
                Constraint::Length(8),
                Constraint::Length(8),
                Constraint::Length(8),
                Constraint::Length(7),
                Constraint::Length(7),
                Constraint::Length(8),
                Constraint::Length(8),
            ],
        )
        .header(
            Row::new(vec![
                "wire", "Δax mm", "Δay", "Δaz", "|Δa|", "axis°", "Δr", "|Δatt|", "Δoff",
            ])
            .style(t.title()),
        )
        .block(
            Block::default()
                .borders(Borders::ALL)
                .title(format!(" Changes against {} ", app.nominal.label)),
        ),
        diff,
    );
    let mut lines = Vec::new();
    if app.export.pushing {
        lines.push(Line::from(Span::styled("pushing…", t.warn())));
    }
    if app.export.reading {
        lines.push(Line::from(Span::styled(
            "reading what the controllers hold…",
            t.warn(),
        )));
    }
    if let Some(plan) = &app.export.planned {
        lines.push(Line::from(Span::styled(
            "a push writes (y pushes, any other key keeps them):",
            t.warn(),
        )));
        lines.extend(plan.describe().into_iter().map(Line::from));
    }
    match &app.export.pushed {
        Some(pushed) if app.export.planned.is_none() => lines.push(Line::from(pushed.join(" · "))),
        Some(_) => {}
        None if app.export.written.is_some() => {
            lines.push(Line::from("p pushes the profile to every winch controller"))
        }
        None => {}
    }
    frame.render_widget(
        Paragraph::new(lines)
            .wrap(ratatui::widgets::Wrap { trim: true })
            .block(
                Block::default()
                    .borders(Borders::ALL)
                    .title(" Controllers "),
            ),
        push,
    );
}
