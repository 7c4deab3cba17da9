//! Step 6: write the calibrated profile, show what changed, push it to the controllers.

use ratatui::Frame;
use ratatui::layout::{Constraint, Layout, Rect};
use ratatui::text::{Line, Span};
use ratatui::widgets::{Block, Borders, Cell, Paragraph, Row, Table};

use crossterm::event::KeyCode;

use super::Binding;
use crate::calib::output::{Provenance, calibrated_profile, sha256_hex};
use crate::calib::samples::write_csv;
use crate::profile::Profile;
use crate::wizard::app::{App, Confirm};
use crate::wizard::msg::{Effect, ReportRequest};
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
            if app.rig_blocked() || app.export.pushing {
                return;
            }
            if let Some(profile) = exported_profile(app) {
                app.notice = Some(format!(
                    "push into the controllers? {} — then only what differs from what each \
                     holds is written, after the rig check and a backup. y pushes, any other \
                     key keeps them as they are",
                    push_changes(&app.nominal, &profile)
                ));
                app.confirm = Some(Confirm::Push);
            }
        }
    }
}

/// Push the written profile (the operator said yes).
pub fn push(app: &mut App, fx: &mut Vec<Effect>) {
    if app.export.pushing {
        return;
    }
    if let Some(profile) = exported_profile(app) {
        app.export.pushing = true;
        fx.push(Effect::Push(Box::new(profile)));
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

/// What the push changes on which controller (wire i's controller at address i+1), against
/// the nominal the session started from: `w1 (1): anchor 132.1 mm, offset 0.4 mm; …`.
pub fn push_changes(nominal: &Profile, profile: &Profile) -> String {
    let mut out = Vec::new();
    for (i, (n, w)) in nominal
        .robot
        .wires
        .iter()
        .zip(&profile.robot.wires)
        .enumerate()
    {
        let mut parts = Vec::new();
        let moved = |what: &str, d: f64, parts: &mut Vec<String>| {
            if d.abs() >= 5e-5 {
                parts.push(format!("{what} {:.1} mm", d * 1e3));
            }
        };
        moved("anchor", (w.anchor - n.anchor).norm(), &mut parts);
        moved(
            "attachment",
            (w.attachment - n.attachment).norm(),
            &mut parts,
        );
        moved("radius", w.radius - n.radius, &mut parts);
        moved("offset", w.offset - n.offset, &mut parts);
        if (w.axis.into_inner() - n.axis.into_inner()).norm() >= 1e-5 {
            parts.push("axis".into());
        }
        if !parts.is_empty() {
            out.push(format!("{} ({}): {}", w.name, i + 1, parts.join(", ")));
        }
    }
    if out.is_empty() {
        "no parameter differs from the nominal".into()
    } else {
        out.join("; ")
    }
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
    let push_h = if app.export.pushed.is_some() { 5 } else { 3 };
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
    match &app.export.pushed {
        Some(pushed) => lines.push(Line::from(pushed.join(" · "))),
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
