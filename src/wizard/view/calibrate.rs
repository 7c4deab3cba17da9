//! Step 5: the staged calibration, live: per-wire and per-pose residuals, parameters,
//! convergence and identifiability.

use ratatui::Frame;
use ratatui::layout::{Constraint, Layout, Rect};
use ratatui::style::Style;
use ratatui::text::{Line, Span};
use ratatui::widgets::{Block, Borders, Cell, Paragraph, Row, Sparkline, Table};

use super::{Theme, bar, mm};
use crate::wizard::app::{App, auto_stages};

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
    let names: Vec<&str> = app
        .nominal
        .robot
        .wires
        .iter()
        .map(|w| w.name.as_str())
        .collect();
    let status = match (&c.stage, c.running, &c.error) {
        (_, _, Some(e)) => Span::styled(format!(" failed: {e} "), t.warn()),
        (Some(s), true, _) => Span::styled(format!(" running: {} ", s.name()), t.warn()),
        (_, true, _) => Span::styled(" starting ", t.warn()),
        (_, false, _) if c.result.is_some() => {
            // The fit in a word, for screens too narrow for the identifiability panel.
            let fit = c
                .result
                .as_ref()
                .and_then(|r| r.report.fit)
                .map(|f| format!(" (fit {:.2}×)", f.ratio()))
                .unwrap_or_default();
            Span::styled(format!(" done{fit}: a accepts "), t.ok())
        }
        _ => Span::raw(" not run "),
    };
    let external = app
        .poses
        .captured
        .iter()
        .any(|c| c.sample.external.is_some());
    let stages = c.stages.clone().unwrap_or_else(|| auto_stages(external));
    let stages = Span::raw(format!(
        "stages {} (1-4) ",
        crate::wizard::update::stage_list(&stages)
    ));
    // Per-wire residuals.
    let bar_w = if wide { 16 } else { 6 };
    let visible = wires_area.height.saturating_sub(3) as usize;
    let rows: Vec<Row> = match &c.last {
        Some(it) => {
            let worst = it.wire_max.iter().cloned().fold(1e-12, f64::max);
            (0..names.len())
                .skip(c.scroll.min(names.len().saturating_sub(visible.max(1))))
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
                .is_some_and(|r| r.report.outliers.iter().any(|o| o.id == id));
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
    // Convergence: log cost, scaled to integers.
    let data: Vec<u64> = c
        .costs
        .iter()
        .map(|v| ((v.max(1e-12)).log10() * 100.0 + 1300.0).max(0.0) as u64)
        .collect();
    let tail = &data[data
        .len()
        .saturating_sub(spark_area.width.saturating_sub(2) as usize)..];
    let last_cost = c
        .costs
        .last()
        .map(|v| format!(" cost {v:.3e} "))
        .unwrap_or_default();
    frame.render_widget(
        Sparkline::default()
            .block(
                Block::default()
                    .borders(Borders::ALL)
                    .title(format!(" Convergence{last_cost}")),
            )
            .style(t.ok())
            .data(tail),
        spark_area,
    );
    // Parameters and identifiability.
    let [params_area, warn_area] = Layout::horizontal([
        Constraint::Percentage(if wide { 65 } else { 100 }),
        Constraint::Percentage(if wide { 35 } else { 0 }),
    ])
    .areas(bottom);
    let parameters = c
        .result
        .as_ref()
        .and_then(|r| r.report.stages.last())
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
                Constraint::Length(8),
            ],
        )
        .header(
            Row::new(vec!["parameter", "nominal", "estimate", "Δ mm", "±1σ mm"]).style(t.title()),
        )
        .block(Block::default().borders(Borders::ALL).title(" Parameters ")),
        params_area,
    );
    if wide {
        let mut lines = Vec::new();
        if let Some(r) = &c.result {
            let id = &r.report.identifiability;
            lines.push(Line::from(format!(
                "condition number {:.2e}",
                id.condition_number
            )));
            lines.push(Line::from(format!("gauge: {}", r.report.gauge)));
            if let Some(f) = &r.report.fit {
                let r = f.ratio();
                let style = if r > 2.0 { t.warn() } else { Style::default() };
                lines.push(Line::from(Span::styled(
                    format!("fit: {}", f.verdict()),
                    style,
                )));
            }
            for o in &r.report.outliers {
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
