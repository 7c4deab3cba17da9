//! Step 5: the staged calibration, live: per-wire and per-pose residuals, parameters,
//! convergence and identifiability.

use ratatui::Frame;
use ratatui::layout::{Constraint, Layout, Rect};
use ratatui::style::Style;
use ratatui::text::{Line, Span};
use ratatui::widgets::{Block, Borders, Cell, Paragraph, Row, Table};

use crossterm::event::KeyCode;

use super::Binding;
use crate::calib::{CalibError, Options, PoseSigma, Problem, Stage};
use crate::model::Sample;
use crate::profile::Profile;
use crate::wizard::app::{App, PlanState, Step, auto_stages};
use crate::wizard::msg::{CalibMsg, Effect, JournalAction, stage_list};
use crate::wizard::view::plots::convergence;
use crate::wizard::view::{Theme, bar, mm};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Action {
    Accept,
    Rerun,
    /// Add or drop a stage from the next run.
    ToggleStage(Stage),
    ScrollDown,
    ScrollUp,
}

pub const KEYS: &[Binding<Action>] = &[
    Binding::new("a", "accept", &[(KeyCode::Char('a'), Action::Accept)]),
    Binding::new("r", "run again", &[(KeyCode::Char('r'), Action::Rerun)]),
    Binding::new(
        "1-4",
        "stages",
        &[
            (KeyCode::Char('1'), Action::ToggleStage(Stage::ALL[0])),
            (KeyCode::Char('2'), Action::ToggleStage(Stage::ALL[1])),
            (KeyCode::Char('3'), Action::ToggleStage(Stage::ALL[2])),
            (KeyCode::Char('4'), Action::ToggleStage(Stage::ALL[3])),
        ],
    ),
    Binding::new(
        "↑↓",
        "scroll",
        &[
            (KeyCode::Down, Action::ScrollDown),
            (KeyCode::Up, Action::ScrollUp),
        ],
    ),
];

/// Whether any captured sample has an external pose.
fn any_external(app: &App) -> bool {
    app.poses
        .captured
        .iter()
        .any(|c| c.sample.external.is_some())
}

/// The stages the next run uses: the operator's choice, else the automatic one.
pub fn chosen_stages(app: &App) -> Vec<Stage> {
    app.calib
        .stages
        .clone()
        .unwrap_or_else(|| auto_stages(any_external(app)))
}

pub fn perform(app: &mut App, action: Action, fx: &mut Vec<Effect>) {
    match action {
        Action::Accept => {
            if app.calib.result.is_some() && !app.calib.running {
                app.calib.accepted = true;
                fx.push(Effect::Journal(JournalAction::Accepted));
                crate::wizard::update::enter_step(app, Step::Export, fx);
            } else {
                app.notice = Some("nothing to accept yet".into());
            }
        }
        Action::Rerun if !app.calib.running => start_calibration(app, fx),
        Action::Rerun => {}
        Action::ToggleStage(stage) => {
            let mut chosen = chosen_stages(app);
            if chosen.contains(&stage) {
                chosen.retain(|s| *s != stage);
            } else {
                chosen.push(stage);
            }
            if chosen.is_empty() {
                app.notice = Some("at least one stage must run".into());
                return;
            }
            // Stages run in the paper's order whatever order they were picked in.
            let chosen: Vec<Stage> = Stage::ALL
                .into_iter()
                .filter(|s| chosen.contains(s))
                .collect();
            app.notice = Some(format!(
                "stages {}: r runs the calibration again",
                stage_list(&chosen)
            ));
            fx.push(Effect::Journal(JournalAction::Stages(chosen.clone())));
            app.calib.stages = Some(chosen);
        }
        Action::ScrollDown => app.calib.scroll = app.calib.scroll.saturating_add(1),
        Action::ScrollUp => app.calib.scroll = app.calib.scroll.saturating_sub(1),
    }
}

/// Why a calibration with `stages` would not start on the samples captured: the explicit
/// and pose stages start from external poses (a script asks before it runs one).
pub fn stages_refused(app: &App, stages: &[Stage]) -> Option<String> {
    let external = any_external(app);
    let needing: Vec<Stage> = stages
        .iter()
        .copied()
        .filter(|s| matches!(s, Stage::Explicit | Stage::Pose))
        .collect();
    if external || needing.is_empty() {
        return None;
    }
    let keys: Vec<String> = needing
        .iter()
        .map(|s| {
            let k = Stage::ALL.iter().position(|x| x == s).unwrap_or(0) + 1;
            format!("{k} drops {}", s.name())
        })
        .collect();
    Some(format!(
        "{} start from external poses and none was captured: {}",
        stage_list(&needing),
        keys.join(", ")
    ))
}

/// Start a calibration of the captured samples on a worker (or say why not).
pub fn start_calibration(app: &mut App, fx: &mut Vec<Effect>) {
    let plan = match &app.plan {
        PlanState::Ready(plan) => plan,
        PlanState::Planning => {
            app.calib.error = Some("waiting for the pose plan".into());
            return;
        }
        PlanState::Failed(e) => {
            app.calib.error = Some(format!("no plan ({e}): go back to step 1"));
            return;
        }
    };
    let samples = app.captured_samples();
    let external = samples.iter().any(|s| s.external.is_some());
    let sigma = app.pose_sigma();
    let problem = match calibration_problem(&app.nominal, samples, plan.layout.clone(), sigma) {
        Ok(p) => p,
        Err(e) => {
            app.calib.error = Some(e.to_string());
            app.calib.result = None;
            return;
        }
    };
    let stages = app
        .calib
        .stages
        .clone()
        .unwrap_or_else(|| auto_stages(external));
    if let Some(why) = stages_refused(app, &stages) {
        app.calib.error = Some(why);
        // Nothing from an earlier run may be accepted in its place.
        app.calib.result = None;
        return;
    }
    let free = plan.free.clone();
    app.calib.job += 1;
    app.calib.running = true;
    app.calib.stage = None;
    app.calib.last = None;
    app.calib.costs.clear();
    app.calib.rms.clear();
    app.calib.finished.clear();
    app.calib.result = None;
    app.calib.error = None;
    app.calib.accepted = false;
    app.calib.sample_ids = app
        .poses
        .captured
        .iter()
        .map(|c| c.sample.id.clone())
        .collect();
    // The measurement 1σ goes into the journal so that `wirecal replay` solves the same
    // problem without the live pose sensor.
    fx.push(Effect::Journal(JournalAction::Calibrate {
        free: Some(free),
        samples: Some(app.calib.sample_ids.len()),
        sigma: Some((sigma.position, sigma.orientation)),
        stages: Some(stages.clone()),
        noise: Some(app.calib.noise),
    }));
    fx.push(Effect::StartCalibration {
        job: app.calib.job,
        problem: Box::new(problem),
        options: Options::default().stages(stages).noise(app.calib.noise),
    });
}

/// The calibration problem of a session's captured samples: the wizard's calibrate key,
/// `wirecal replay` and `wirecal calibrate --samples JOURNAL` all set it up here, so that
/// they solve the same problem (stretch correction, screening and defaults included).
pub fn calibration_problem(
    nominal: &Profile,
    samples: Vec<Sample>,
    layout: crate::calib::Layout,
    sigma: PoseSigma,
) -> Result<Problem, CalibError> {
    Problem::builder(nominal)
        .samples(samples)
        .free(layout)
        .pose_sigma(sigma)
        .build()
}

/// Progress of calibration worker `job` (an older worker's is ignored).
pub fn on_progress(app: &mut App, job: u64, event: CalibMsg, fx: &mut Vec<Effect>) {
    if job != app.calib.job {
        return;
    }
    match event {
        CalibMsg::StageStarted(s) => app.calib.stage = Some(s),
        CalibMsg::Iteration(s, it) => {
            app.calib.stage = Some(s);
            app.calib.costs.push(it.cost);
            let n = it.wire_rms.len().max(1) as f64;
            app.calib
                .rms
                .push((it.wire_rms.iter().map(|r| r * r).sum::<f64>() / n).sqrt());
            app.calib.last = Some(it);
        }
        CalibMsg::StageFinished(r) => app.calib.finished.push(r),
        CalibMsg::Done(result) => {
            app.calib.running = false;
            match result {
                Ok(cal) => {
                    let ids = |list: &[crate::model::Excluded]| {
                        list.iter().map(|e| e.id.clone()).collect()
                    };
                    fx.push(Effect::Journal(JournalAction::Calibrated {
                        outliers: ids(&cal.summary.outliers),
                        excluded: ids(&cal.summary.excluded),
                    }));
                    app.calib.result = Some(cal);
                }
                Err(e) => app.calib.error = Some(e),
            }
        }
    }
}

pub fn draw(frame: &mut Frame, area: Rect, app: &App, t: Theme) {
    let c = &app.calib;
    let wide = area.width >= 120;
    let [top, bottom] =
        Layout::vertical([Constraint::Percentage(55), Constraint::Percentage(45)]).areas(area);
    let [wires_area, poses_area, spark_area] = Layout::horizontal([
        Constraint::Percentage(if wide { 40 } else { 50 }),
        Constraint::Percentage(if wide { 30 } else { 25 }),
        Constraint::Percentage(if wide { 30 } else { 25 }),
    ])
    .areas(top);
    let names = app.nominal.robot.wire_names();
    let status = match (&c.stage, c.running, &c.error) {
        (_, _, Some(e)) => Span::styled(format!(" failed: {e} "), t.warn()),
        (Some(s), true, _) => Span::styled(format!(" running: {} ", s.name()), t.warn()),
        (_, true, _) => Span::styled(" starting ", t.warn()),
        (_, false, _) if c.result.is_some() => {
            // The fit in a word, for screens too narrow for the identifiability panel.
            let fit = c
                .result
                .as_ref()
                .and_then(|r| r.summary.fit)
                .map(|f| format!(" (fit {:.2}×)", f.ratio()))
                .unwrap_or_default();
            Span::styled(format!(" done{fit}: a accepts "), t.ok())
        }
        _ => Span::raw(" not run "),
    };
    let stages = Span::raw(format!("stages {} (1-4) ", stage_list(&chosen_stages(app))));
    // Per-wire residuals.
    let bar_w = if wide { 16 } else { 6 };
    let rows_room = wires_area.height.saturating_sub(3) as usize;
    // Wires past the box: the last row says which are shown and that ↑↓ scrolls.
    let scrolls = names.len() > rows_room.max(1);
    let visible = if scrolls {
        rows_room.saturating_sub(1).max(1)
    } else {
        rows_room
    };
    let first_wire = c.scroll.min(names.len().saturating_sub(visible.max(1)));
    let wire_hint = (c.last.is_some() && scrolls).then(|| {
        format!(
            "↑↓ scrolls: {}–{} of {}",
            names[first_wire],
            names[(first_wire + visible.max(1)).min(names.len()) - 1],
            names.len()
        )
    });
    let rows: Vec<Row> = match &c.last {
        Some(it) => {
            let worst = it.wire_max.iter().cloned().fold(1e-12, f64::max);
            (0..names.len())
                .skip(first_wire)
                .take(visible.max(1))
                .map(|i| {
                    Row::new(vec![
                        Cell::from(names[i]),
                        Cell::from(mm(it.wire_rms.get(i).copied().unwrap_or(0.0))),
                        Cell::from(mm(it.wire_max.get(i).copied().unwrap_or(0.0))),
                        Cell::from(bar(
                            it.wire_max.get(i).copied().unwrap_or(0.0) / worst,
                            bar_w,
                        )),
                    ])
                })
                .collect()
        }
        None => Vec::new(),
    };
    frame.render_widget(
        Table::new(
            rows,
            [
                Constraint::Length(5),
                Constraint::Length(8),
                Constraint::Length(8),
                Constraint::Length(bar_w as u16),
            ],
        )
        .header(Row::new(vec!["wire", "rms mm", "max mm", ""]).style(t.title()))
        .block(
            Block::default()
                .borders(Borders::ALL)
                .title(Line::from(vec![Span::raw(" Wires "), status]))
                .title_bottom(Line::from(vec![Span::raw(" "), stages])),
        ),
        wires_area,
    );
    if let Some(hint) = wire_hint
        && wires_area.height >= 4
    {
        let row = Rect::new(
            wires_area.x + 1,
            wires_area.y + wires_area.height - 2,
            wires_area.width.saturating_sub(2),
            1,
        );
        frame.render_widget(Paragraph::new(Span::styled(hint, t.dim())), row);
    }
    // Per-pose residuals; outliers (beyond 3× the median) highlighted.
    let mut pose_lines = Vec::new();
    if let Some(it) = &c.last {
        let mut sorted = it.pose_max.clone();
        sorted.sort_by(f64::total_cmp);
        let median = sorted.get(sorted.len() / 2).copied().unwrap_or(0.0);
        let mut order: Vec<usize> = (0..it.pose_max.len()).collect();
        order.sort_by(|&a, &b| it.pose_max[b].total_cmp(&it.pose_max[a]));
        for k in order
            .into_iter()
            .take(poses_area.height.saturating_sub(2) as usize)
        {
            let id = c.sample_ids.get(k).map(String::as_str).unwrap_or("?");
            let v = it.pose_max[k];
            let text = format!("{id:<5} {:>7} mm", mm(v));
            let set_aside = c
                .result
                .as_ref()
                .is_some_and(|r| r.summary.outliers.iter().any(|o| o.id == id));
            pose_lines.push(if set_aside {
                Line::from(Span::styled(format!("{text} ext. set aside"), t.warn()))
            } else if v > 3.0 * median && v > 1e-4 {
                Line::from(Span::styled(format!("{text} outlier"), t.warn()))
            } else {
                Line::from(text)
            });
        }
    }
    frame.render_widget(
        Paragraph::new(pose_lines).block(
            Block::default()
                .borders(Borders::ALL)
                .title(" Worst poses "),
        ),
        poses_area,
    );
    // Convergence: cost and RMS per iteration on a log axis.
    convergence(frame, spark_area, &c.costs, &c.rms, t);
    // Parameters and identifiability.
    // On a narrow screen the identifiability panel keeps what the parameter table leaves.
    let show_id = area.width >= 80;
    let [params_area, warn_area] = if wide {
        Layout::horizontal([Constraint::Percentage(65), Constraint::Percentage(35)]).areas(bottom)
    } else if show_id {
        Layout::horizontal([Constraint::Length(56), Constraint::Fill(1)]).areas(bottom)
    } else {
        Layout::horizontal([Constraint::Fill(1), Constraint::Length(0)]).areas(bottom)
    };
    let parameters = c
        .result
        .as_ref()
        .and_then(|r| r.summary.stages.last())
        .or(c.finished.last())
        .map(|s| s.parameters.as_slice())
        .unwrap_or(&[]);
    let visible = params_area.height.saturating_sub(3) as usize;
    let rows: Vec<Row> = parameters
        .iter()
        .skip(
            c.scroll
                .min(parameters.len().saturating_sub(visible.max(1))),
        )
        .take(visible.max(1))
        .map(|p| {
            let change = p.estimate - p.nominal;
            let big = p.sigma.is_some_and(|s| change.abs() > 3.0 * s);
            Row::new(vec![
                Cell::from(p.name.clone()),
                Cell::from(format!("{:9.4}", p.nominal)),
                Cell::from(format!("{:9.4}", p.estimate)),
                Cell::from(format!("{:>8}", mm(change))),
                Cell::from(
                    p.sigma
                        .map(|s| format!("{:>7}", mm(s)))
                        .unwrap_or_else(|| "      —".into()),
                ),
            ])
            .style(if big { t.warn() } else { Style::default() })
        })
        .collect();
    frame.render_widget(
        Table::new(
            rows,
            [
                Constraint::Length(14),
                Constraint::Length(10),
                Constraint::Length(10),
                Constraint::Length(9),
                Constraint::Length(7),
            ],
        )
        .header(
            Row::new(vec!["parameter", "nominal", "estimate", "Δ mm", "±1σ mm"]).style(t.title()),
        )
        .block(Block::default().borders(Borders::ALL).title(" Parameters ")),
        params_area,
    );
    if show_id {
        let mut lines = Vec::new();
        if let Some(r) = &c.result {
            let id = &r.summary.identifiability;
            lines.push(Line::from(format!(
                "condition number {:.2e}",
                id.condition_number
            )));
            lines.push(Line::from(format!("gauge: {}", r.summary.gauge)));
            if let Some(f) = &r.summary.fit {
                let r = f.ratio();
                let style = if r > 2.0 { t.warn() } else { Style::default() };
                lines.push(Line::from(Span::styled(
                    format!("fit: {}", f.verdict()),
                    style,
                )));
            }
            // Beside the fit: the noise the ±1σ shown are computed with.
            if let Some(n) = &r.summary.noise {
                lines.push(Line::from(n.brief()));
            }
            for o in &r.summary.outliers {
                lines.push(Line::from(Span::styled(
                    format!("! {}: {}", o.id, o.reason),
                    t.warn(),
                )));
            }
            for w in &id.weak {
                lines.push(Line::from(Span::styled(
                    format!("! {}", w.message),
                    t.warn(),
                )));
            }
            if id.weak.is_empty() {
                lines.push(Line::from(Span::styled(
                    "every parameter identifiable",
                    t.ok(),
                )));
            }
        }
        frame.render_widget(
            Paragraph::new(lines)
                .wrap(ratatui::widgets::Wrap { trim: true })
                .block(
                    Block::default()
                        .borders(Borders::ALL)
                        .title(" Identifiability "),
                ),
            warn_area,
        );
    }
}
