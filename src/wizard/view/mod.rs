//! Rendering: `draw(frame, &app)` is a pure function of the state. It never waits on IO or
//! on the solver; everything it shows is already in [`App`]. The steps' bodies are drawn by
//! their modules ([`super::steps`]); this is the frame around them and the helpers they
//! share.
//!
//! Layout, top to bottom: the step bar, the step's one-line purpose, the step's body, the
//! notice line, the key bar and the status bar. Overlays (help, quit confirmation) draw on
//! top.

use ratatui::Frame;
use ratatui::layout::{Constraint, Layout, Rect};
use ratatui::style::{Color, Modifier, Style};
use ratatui::text::{Line, Span};
use ratatui::widgets::{Block, Borders, Clear, Paragraph, Wrap};

use super::app::{App, Editing, Overlay, PLACEMENT_COLUMNS, Step};
use super::steps;

pub mod plots;

/// Styles, with and without colour (NO_COLOR): without, emphasis is bold, reverse video and
/// underline only.
#[derive(Debug, Clone, Copy)]
pub struct Theme {
    pub color: bool,
}

impl Theme {
    fn fg(self, c: Color) -> Style {
        if self.color {
            Style::default().fg(c)
        } else {
            Style::default()
        }
    }
    pub fn title(self) -> Style {
        self.fg(Color::Cyan).add_modifier(Modifier::BOLD)
    }
    pub fn ok(self) -> Style {
        self.fg(Color::Green)
    }
    pub fn warn(self) -> Style {
        self.fg(Color::Yellow).add_modifier(Modifier::BOLD)
    }
    pub fn danger(self) -> Style {
        if self.color {
            Style::default()
                .fg(Color::White)
                .bg(Color::Red)
                .add_modifier(Modifier::BOLD)
        } else {
            Style::default().add_modifier(Modifier::BOLD | Modifier::REVERSED)
        }
    }
    pub fn dim(self) -> Style {
        if self.color {
            Style::default().fg(Color::DarkGray)
        } else {
            Style::default()
        }
    }
    pub fn selected(self) -> Style {
        Style::default().add_modifier(Modifier::REVERSED)
    }
    pub fn key(self) -> Style {
        self.fg(Color::Cyan).add_modifier(Modifier::BOLD)
    }
}

pub fn theme(app: &App) -> Theme {
    Theme {
        color: app.session.color,
    }
}

/// Draw the whole screen.
pub fn draw(frame: &mut Frame, app: &App) {
    let t = theme(app);
    let area = frame.area();
    // During an E-stop the purpose line gives way to a banner of two lines.
    let banner_h = if app.estop.engaged { 2 } else { 1 };
    let [bar, purpose, body, notice, keys_area, status] = Layout::vertical([
        Constraint::Length(1),
        Constraint::Length(banner_h),
        Constraint::Min(3),
        Constraint::Length(1),
        Constraint::Length(1),
        Constraint::Length(1),
    ])
    .areas(area);
    step_bar(frame, bar, app, t);
    if app.estop.engaged {
        frame.render_widget(
            Paragraph::new(Line::from(Span::styled(
                format!(" {} ", app.estop_banner()),
                t.danger(),
            )))
            .wrap(Wrap { trim: false }),
            purpose,
        );
    } else {
        let title = format!(" {}. {}: ", app.step.index() + 1, app.step.title());
        let full = app.step.purpose();
        let text = if title.chars().count() + full.chars().count() <= usize::from(area.width) {
            full
        } else {
            app.step.short_purpose()
        };
        frame.render_widget(
            Paragraph::new(Line::from(vec![
                Span::styled(title, t.title()),
                Span::raw(text),
            ])),
            purpose,
        );
    }
    steps::draw(frame, body, app, t);
    notice_line(frame, notice, app, t);
    key_bar(frame, keys_area, app, t);
    status_bar(frame, status, app, t);
    match app.overlay {
        Overlay::Help => help(frame, area, app, t),
        Overlay::QuitConfirm => quit_confirm(frame, area, app, t),
        Overlay::None => {}
    }
}

fn step_bar(frame: &mut Frame, area: Rect, app: &App, t: Theme) {
    let narrow = area.width < 110;
    let mut spans = Vec::new();
    for s in Step::ALL {
        let name = if narrow { short_title(s) } else { s.title() };
        let text = format!(" {} {} ", s.index() + 1, name);
        let style = if s == app.step {
            t.selected().add_modifier(Modifier::BOLD)
        } else if s < app.step {
            t.ok()
        } else {
            t.dim()
        };
        spans.push(Span::styled(text, style));
        if s != Step::Export {
            spans.push(Span::styled("›", t.dim()));
        }
    }
    frame.render_widget(Paragraph::new(Line::from(spans)), area);
}

fn short_title(s: Step) -> &'static str {
    match s {
        Step::Reconfiguration => "Reconfig",
        Step::Placement => "Winches",
        Step::Attachment => "Attach",
        Step::Poses => "Poses",
        Step::Calibration => "Calibrate",
        Step::Export => "Export",
    }
}

fn notice_line(frame: &mut Frame, area: Rect, app: &App, t: Theme) {
    let line = if let Some(input) = &app.input {
        let what = match input.target {
            Editing::Label => "label".to_owned(),
            Editing::Cell(w, c) => {
                format!(
                    "{} {}",
                    app.nominal.robot.wires[w].name, PLACEMENT_COLUMNS[c]
                )
            }
            Editing::ExternalPose => "external pose x,y,z,rx,ry,rz".to_owned(),
        };
        Line::from(vec![
            Span::styled(format!(" {what}: "), t.key()),
            Span::raw(input.text.clone()),
            Span::styled("█", t.dim()),
            Span::styled("  Enter ok, Esc cancel, F12 E-STOP", t.dim()),
        ])
    } else if let Some(n) = &app.notice {
        let style = if app.estop.engaged {
            t.warn()
        } else {
            Style::default()
        };
        Line::from(Span::styled(format!(" {n}"), style))
    } else {
        Line::from("")
    };
    frame.render_widget(Paragraph::new(line), area);
}

fn key_bar(frame: &mut Frame, area: Rect, app: &App, t: Theme) {
    if app.input.is_some() {
        // Typing: Space is a space; F12 is the E-stop.
        let spans = vec![
            Span::styled(" F12", t.key()),
            Span::raw(" E-STOP"),
            Span::styled("  Enter", t.key()),
            Span::raw(" ok"),
            Span::styled("  Esc", t.key()),
            Span::raw(" cancel"),
        ];
        frame.render_widget(Paragraph::new(Line::from(spans)), area);
        return;
    }
    // The E-stop's keys, then as many of the step's keys as fit; `?` (always shown) lists
    // the rest.
    let stop = if area.width < 110 {
        "Space"
    } else {
        "Space/F12"
    };
    let room = usize::from(area.width).saturating_sub(12 + stop.len() + 7);
    let mut used = 0;
    let mut spans = vec![
        Span::styled(format!(" {stop}"), t.key()),
        Span::raw(" E-STOP"),
    ];
    let keys = steps::rows(app.step, app.session.simulated);
    let mut shown = 0;
    for (k, what) in &keys {
        let w = k.chars().count() + what.chars().count() + 2;
        if used + w > room {
            break;
        }
        used += w;
        shown += 1;
        spans.push(Span::styled(format!(" {k}"), t.key()));
        spans.push(Span::raw(format!(" {what}")));
    }
    spans.push(Span::styled("  ?", t.key()));
    spans.push(Span::raw(if shown < keys.len() {
        " more keys"
    } else {
        " help"
    }));
    frame.render_widget(Paragraph::new(Line::from(spans)), area);
}

fn status_bar(frame: &mut Frame, area: Rect, app: &App, t: Theme) {
    let fps = if app.health.is_empty() {
        "—".to_owned()
    } else {
        format!(
            "{:.0}",
            app.health.iter().map(|h| h.frames_per_second).sum::<f64>()
        )
    };
    let bad: u64 = app.health.iter().map(|h| h.counters.checksum_errors).sum();
    let watchdog: Vec<String> = app
        .health
        .iter()
        .flat_map(|h| h.watchdog_fired.iter().map(|a| a.to_string()))
        .collect();
    let connected = app.health.iter().all(|h| h.connected);
    let mut spans = vec![if app.estop.engaged {
        Span::styled(" E-STOP ", t.danger())
    } else {
        Span::styled(" RUN ", t.ok().add_modifier(Modifier::REVERSED))
    }];
    // What matters most first: the backend's name, which can be long, comes last.
    let narrow = area.width < 110;
    spans.push(Span::raw(format!(
        " {}{}/6 {} │ {} samples │ {} fr/s │ {} bad │ ",
        if narrow { "" } else { "step " },
        app.step.index() + 1,
        short_title(app.step),
        app.poses.captured.len(),
        fps,
        bad
    )));
    let wd = if narrow { "wd" } else { "watchdog" };
    if watchdog.is_empty() {
        spans.push(Span::styled(format!("{wd} ok"), t.ok()));
    } else {
        spans.push(Span::styled(
            format!("{wd} {}", watchdog.join(",")),
            t.warn(),
        ));
    }
    if !connected {
        spans.push(Span::styled(" │ PORT LOST", t.warn()));
    }
    spans.push(Span::raw(format!(" │ {}", app.session.backend)));
    frame.render_widget(Paragraph::new(Line::from(spans)), area);
}

/// A rectangle of at most `w` × `h` centred in `area`.
pub fn centred(area: Rect, w: u16, h: u16) -> Rect {
    let w = w.min(area.width);
    let h = h.min(area.height);
    Rect::new(
        area.x + (area.width - w) / 2,
        area.y + (area.height - h) / 2,
        w,
        h,
    )
}

fn help(frame: &mut Frame, area: Rect, app: &App, t: Theme) {
    let mut lines = vec![Line::from(Span::styled("Every step", t.title()))];
    let row = |k: &str, what: &str| {
        Line::from(vec![
            Span::styled(format!("  {k:<10}"), t.key()),
            Span::raw(what.to_owned()),
        ])
    };
    for (k, what) in steps::global_rows() {
        lines.push(row(k, what));
    }
    lines.push(row("Ctrl-C", "quit (asks first with unexported samples)"));
    for s in Step::ALL {
        let mut header = format!("{}. {}", s.index() + 1, s.title());
        if s == app.step {
            header.push_str("  (this step)");
        }
        lines.push(Line::from(Span::styled(header, t.title())));
        for (k, what) in steps::rows(s, app.session.simulated) {
            lines.push(row(k, what));
        }
    }
    if lines.len() + 2 > area.height as usize {
        // Too short for every step: the global keys and this step's.
        let mut short = vec![Line::from(Span::styled("Every step", t.title()))];
        for (k, what) in steps::global_rows() {
            short.push(row(k, what));
        }
        short.push(Line::from(Span::styled(
            format!("{}. {}", app.step.index() + 1, app.step.title()),
            t.title(),
        )));
        for (k, what) in steps::rows(app.step, app.session.simulated) {
            short.push(row(k, what));
        }
        short.push(Line::from(Span::styled(
            "(taller terminal: every step's keys)",
            t.dim(),
        )));
        lines = short;
    }
    let h = (lines.len() as u16 + 2).min(area.height);
    let rect = centred(area, 64, h);
    frame.render_widget(Clear, rect);
    frame.render_widget(
        Paragraph::new(lines).block(
            Block::default()
                .borders(Borders::ALL)
                .title(" Keys — Esc closes "),
        ),
        rect,
    );
}

fn quit_confirm(frame: &mut Frame, area: Rect, app: &App, t: Theme) {
    let rect = centred(area, 60, 7);
    frame.render_widget(Clear, rect);
    let text = vec![
        Line::from(Span::styled(
            format!(
                "{} captured samples are not exported yet.",
                app.poses.captured.len()
            ),
            t.warn(),
        )),
        Line::from("They are safe in the session journal: --resume continues."),
        Line::from(""),
        Line::from(vec![
            Span::styled("y", t.key()),
            Span::raw(" quit anyway   "),
            Span::styled("any other key", t.key()),
            Span::raw(" stay"),
        ]),
    ];
    frame.render_widget(
        Paragraph::new(text)
            .wrap(Wrap { trim: true })
            .block(Block::default().borders(Borders::ALL).title(" Quit? ")),
        rect,
    );
}

/// A text bar of `width` cells filled to `share` (0 to 1).
pub fn bar(share: f64, width: usize) -> String {
    let share = if share.is_finite() {
        share.clamp(0.0, 1.0)
    } else {
        0.0
    };
    let eighths = (share * width as f64 * 8.0).round() as usize;
    let full = eighths / 8;
    let part = eighths % 8;
    let mut s = "█".repeat(full);
    if full < width {
        s.push([' ', '▏', '▎', '▍', '▌', '▋', '▊', '▉'][part]);
        s.push_str(&" ".repeat(width - full - 1));
    }
    s
}

/// Metres as millimetres with one decimal.
/// Metres as millimetres; `—` for a value not known (a sample restored from an older
/// journal has no dwell statistics).
pub fn mm(v: f64) -> String {
    if v.is_nan() {
        "—".into()
    } else {
        format!("{:.1}", v * 1000.0)
    }
}
