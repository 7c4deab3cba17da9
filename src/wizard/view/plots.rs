//! The live plots: time series of tension and cable reading (steps 3 and 4), the
//! convergence of a calibration on a log axis (step 5), and tension gauges on the wire's
//! absolute range. Nothing is told by colour alone: the highlighted wire is drawn thick
//! (half blocks) and named in the legend, the others thin (braille); the tension range is
//! drawn with `▄`, the target with `•`, each named in the plot's title.

use ratatui::Frame;
use ratatui::layout::Rect;
use ratatui::style::Modifier;
use ratatui::symbols::Marker;
use ratatui::text::{Line, Span};
use ratatui::widgets::{Axis, Block, Borders, Chart, Dataset, GraphType};

use super::Theme;
use crate::wizard::app::App;
use crate::wizard::history::{Quantity, SPAN};

/// A horizontal line across the plot, named in the legend.
pub struct Reference {
    pub name: String,
    pub value: f64,
    pub marker: Marker,
}

impl Reference {
    /// The wire's tension range: drawn with `▄`.
    pub fn range(name: &str, value: f64) -> Reference {
        Reference {
            name: name.to_owned(),
            value,
            marker: Marker::Bar,
        }
    }

    /// A figure named in the title only, not drawn (the settle test's spread: on a log
    /// axis a ±7.5 N band is thinner than a row, and drawn it would hide the trace).
    pub fn note(name: String) -> Reference {
        Reference {
            name,
            value: f64::NAN,
            marker: Marker::Dot,
        }
    }

    /// A target: drawn with `•`.
    pub fn target(name: String, value: f64) -> Reference {
        Reference {
            name,
            value,
            marker: Marker::Dot,
        }
    }
}

/// Every wire's `what` over the last [`SPAN`] s (tension on a log axis), wire `selected`
/// highlighted, with reference lines. Too small an area (under 6 rows or 24 columns) draws nothing.
pub fn time_series(
    frame: &mut Frame,
    area: Rect,
    app: &App,
    what: Quantity,
    selected: Option<usize>,
    references: &[Reference],
    t: Theme,
) {
    if area.height < 6 || area.width < 24 {
        return;
    }
    let n = app.wire_count();
    // Tension on an absolute, logarithmic scale from 1 N to the decade above the largest
    // maximum: the range's bounds, a 50 N and a 740 N hold all stay apart and in view
    // (a linear 0–1500 N axis squeezes a 50 N hold into the bottom row).
    let y = |v: f64| match what {
        Quantity::Tension => v.max(1.0).log10(),
        Quantity::Reading => v,
    };
    let series: Vec<Vec<(f64, f64)>> = (0..n)
        .map(|i| {
            let mut s = app.history.series(i, what, app.now);
            for p in &mut s {
                p.1 = y(p.1);
            }
            s
        })
        .collect();
    let unit = match what {
        Quantity::Tension => "N",
        Quantity::Reading => "m",
    };
    let data_range = app.history.range(what);
    let (lo, hi) = match what {
        Quantity::Tension => {
            let top = app
                .nominal
                .robot
                .wires
                .iter()
                .map(|w| w.tension.max)
                .fold(data_range.map_or(1.0, |r| r.1), f64::max);
            (0.0, y(top).ceil().max(1.0))
        }
        Quantity::Reading => {
            let (a, b) = data_range.unwrap_or((0.0, 1.0));
            let pad = ((b - a) * 0.1).max(0.01);
            (a - pad, b + pad)
        }
    };
    // The reference lines, one scatter per marker (a point per column reads as a line; one
    // layer for all lines of a kind).
    let columns = usize::from(area.width).max(2);
    const KINDS: [Marker; 2] = [Marker::Bar, Marker::Dot];
    let mut lines: [Vec<(f64, f64)>; 2] = [Vec::new(), Vec::new()];
    for r in references.iter().filter(|r| r.value.is_finite()) {
        let k = KINDS.iter().position(|m| *m == r.marker).unwrap_or(1);
        lines[k]
            .extend((0..=columns).map(|c| (-SPAN + SPAN * c as f64 / columns as f64, y(r.value))));
    }
    // The other wires as one scatter of braille dots (a point every 0.1 s reads as a
    // line): the chart draws each dataset on a layer of its own, and 32 layers would cost
    // the frame budget.
    let others: Vec<(f64, f64)> = series
        .iter()
        .enumerate()
        .filter(|(i, _)| Some(*i) != selected)
        .flat_map(|(_, s)| s.iter().copied())
        .collect();
    let mut datasets = Vec::with_capacity(4);
    datasets.push(
        Dataset::default()
            .marker(Marker::Braille)
            .graph_type(GraphType::Scatter)
            .style(t.dim())
            .data(&others),
    );
    for (marker, points) in KINDS.iter().zip(&lines) {
        if points.is_empty() {
            continue;
        }
        datasets.push(
            Dataset::default()
                .marker(*marker)
                .graph_type(GraphType::Scatter)
                .style(t.warn())
                .data(points),
        );
    }
    // The legend goes in the title: a chart's own legend is hidden when the plot is small,
    // and these names are what tells the lines apart without colour.
    let mut title = match what {
        Quantity::Tension => " Tension N (log, 30 s)".to_owned(),
        Quantity::Reading => " Reading m (30 s)".to_owned(),
    };
    if let Some(i) = selected.filter(|&i| i < n) {
        title.push_str(&format!(" · {} thick", app.nominal.robot.wires[i].name));
    }
    for r in references.iter().filter(|r| !r.name.is_empty()) {
        title.push_str(" · ");
        title.push_str(&r.name);
    }
    title.push(' ');
    if let Some(i) = selected.filter(|&i| i < n) {
        datasets.push(
            Dataset::default()
                .marker(Marker::HalfBlock)
                .graph_type(GraphType::Line)
                .style(t.title().add_modifier(Modifier::BOLD))
                .data(&series[i]),
        );
    }
    let y_labels: Vec<Span> = match what {
        // One label per decade: 1, 10, 100, 1k, …
        Quantity::Tension => (0..=hi as i32)
            .map(|e| {
                Span::raw(match e {
                    0..=2 => format!("{}", 10i64.pow(e as u32)),
                    _ => format!("{}k", 10i64.pow(e as u32 - 3)),
                })
            })
            .collect(),
        Quantity::Reading => [lo, (lo + hi) / 2.0, hi]
            .iter()
            .map(|v| Span::raw(format!("{v:.2}")))
            .collect(),
    };
    let chart = Chart::new(datasets)
        .block(Block::default().borders(Borders::ALL).title(title))
        .x_axis(Axis::default().title("s").bounds([-SPAN, 0.0]).labels(vec![
            Span::raw(format!("-{SPAN:.0}")),
            Span::raw("-15"),
            Span::raw("now"),
        ]))
        .y_axis(
            Axis::default()
                .title(unit)
                .bounds([lo, hi])
                .labels(y_labels),
        )
        .legend_position(None);
    frame.render_widget(chart, area);
}

/// The calibration's cost and RMS residual (mm) per iteration, on one log axis.
pub fn convergence(frame: &mut Frame, area: Rect, costs: &[f64], rms: &[f64], t: Theme) {
    let log = |v: f64| v.max(1e-15).log10();
    let cost: Vec<(f64, f64)> = costs
        .iter()
        .enumerate()
        .map(|(k, v)| ((k + 1) as f64, log(*v)))
        .collect();
    let rms: Vec<(f64, f64)> = rms
        .iter()
        .enumerate()
        .map(|(k, v)| ((k + 1) as f64, log(v * 1e3)))
        .collect();
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for (_, y) in cost.iter().chain(&rms) {
        lo = lo.min(*y);
        hi = hi.max(*y);
    }
    if lo > hi {
        (lo, hi) = (-1.0, 1.0);
    }
    let (lo, hi) = (lo.floor(), hi.ceil().max(lo.floor() + 1.0));
    let iterations = costs.len().max(2) as f64;
    // The legend is the title; on a narrow panel without the figures.
    let last = match (costs.last(), rms.last()) {
        (Some(c), Some((_, r))) if area.width >= 46 => {
            format!(": cost ▀▄ {c:.2e}, RMS • {:.3} mm ", 10f64.powf(*r))
        }
        (Some(_), Some(_)) => ": cost ▀▄ RMS mm • ".to_owned(),
        _ => " not run ".to_owned(),
    };
    let datasets = vec![
        Dataset::default()
            .marker(Marker::HalfBlock)
            .graph_type(GraphType::Line)
            .style(t.ok())
            .data(&cost),
        Dataset::default()
            .marker(Marker::Dot)
            .graph_type(GraphType::Scatter)
            .style(t.title())
            .data(&rms),
    ];
    let mid = ((lo + hi) / 2.0).round();
    let chart = Chart::new(datasets)
        .block(
            Block::default()
                .borders(Borders::ALL)
                .title(Line::from(vec![
                    Span::raw(if area.width >= 46 { " Convergence" } else { "" }),
                    Span::raw(last),
                ])),
        )
        .x_axis(
            Axis::default()
                .title("it")
                .bounds([1.0, iterations])
                .labels(vec![
                    Span::raw("1"),
                    Span::raw(format!("{}", costs.len().max(2))),
                ]),
        )
        .y_axis(Axis::default().title("log").bounds([lo, hi]).labels(vec![
            Span::raw(format!("1e{lo:.0}")),
            Span::raw(format!("1e{mid:.0}")),
            Span::raw(format!("1e{hi:.0}")),
        ]))
        .legend_position(None);
    frame.render_widget(chart, area);
}

/// A tension gauge of `width` cells on the absolute scale 0 … `max`, filled to `value`,
/// the target marked `┃` (and named by the column header, not by colour).
pub fn gauge(value: f64, max: f64, target: Option<f64>, width: usize) -> String {
    let share = |v: f64| {
        if v.is_finite() && max > 0.0 {
            (v / max).clamp(0.0, 1.0)
        } else {
            0.0
        }
    };
    let mut cells: Vec<char> = super::bar(share(value), width).chars().collect();
    if let Some(target) = target.filter(|v| v.is_finite())
        && width > 0
    {
        let k = ((share(target) * width as f64) as usize).min(width - 1);
        cells[k] = '┃';
    }
    cells.into_iter().collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_gauge_is_absolute_and_marks_the_target() {
        // 50 N of 1500 N is a sliver, not a full bar; the target at 100 N is marked.
        let g = gauge(50.0, 1500.0, Some(100.0), 30);
        assert_eq!(g.chars().count(), 30);
        assert_eq!(g.chars().next(), Some('█'));
        assert_eq!(g.chars().nth(2), Some('┃'));
        assert!(g.chars().skip(3).all(|c| c == ' '));
        let full = gauge(1500.0, 1500.0, Some(1500.0), 10);
        assert_eq!(full, "█████████┃");
        assert_eq!(gauge(f64::NAN, 1500.0, None, 4), "    ");
    }
}
