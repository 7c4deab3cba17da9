//! The report's HTML: sections in the order a colleague asks — what robot and when, where
//! the anchors went, how well the readings fit, which parameters changed and how sure that
//! is, what the poses could not separate, and what reached the controllers.
//!
//! Written as XHTML-compatible markup (every element closed, attributes quoted, only the
//! five XML entities) so that an XML parser accepts it too.
//!
//! One file of about 800 lines because it is one document: one function per section, in
//! the document's order, sharing the escaping and table helpers; split up, the order of the
//! report would no longer be readable in one place. The drawing primitives are in
//! [`super::svg`].

use std::fmt::Write as _;

use nalgebra::Vector3;

use super::svg::{self, Frame};
use super::{Report, esc};
use crate::calib::report::ParameterEstimate;
use crate::profile::Profile;

/// Colours: nominal grey, calibrated dark blue, warnings dark red. Each also has a shape.
const NOMINAL: &str = "#888888";
const CALIBRATED: &str = "#1f4e9a";
const WARN: &str = "#b01c1c";

const CSS: &str = "@page { size: A4; margin: 14mm 12mm; }
body { font-family: sans-serif; font-size: 10pt; color: #111; max-width: 186mm; margin: 0 auto; }
h1 { font-size: 16pt; margin: 0 0 4pt 0; } h2 { font-size: 12pt; border-bottom: 1px solid #999; margin: 14pt 0 4pt 0; }
table { border-collapse: collapse; margin: 4pt 0; } td, th { padding: 1pt 5pt; text-align: right; border-bottom: 1px solid #ddd; }
th { background: #eee; } td.l, th.l { text-align: left; }
.grid { display: flex; flex-wrap: wrap; gap: 4mm; } .grid figure { flex: 1 1 88mm; margin: 0; }
figure, table, .keep { page-break-inside: avoid; break-inside: avoid; }
figcaption { font-size: 8.5pt; color: #333; } .warn { color: #b01c1c; font-weight: bold; }
.meta td { text-align: left; border: none; } .small { font-size: 8.5pt; }
@media print { h2 { page-break-after: avoid; break-after: avoid; } }";

pub fn render(r: &Report) -> String {
    let p = &r.calibrated;
    let mut o = String::with_capacity(64 * 1024);
    o.push_str("<!DOCTYPE html>\n<html xmlns=\"http://www.w3.org/1999/xhtml\" lang=\"en\"><head><meta charset=\"utf-8\"/>");
    let _ = write!(
        o,
        "<title>wirecal commissioning report: {} {}</title><style>{CSS}</style></head><body>",
        esc(&p.robot_name),
        esc(&p.label)
    );
    header(&mut o, r);
    geometry(&mut o, r);
    residuals(&mut o, r);
    parameters(&mut o, r);
    previous(&mut o, r);
    fit(&mut o, r);
    accuracy(&mut o, r);
    export(&mut o, r);
    o.push_str("</body></html>\n");
    o
}

fn header(o: &mut String, r: &Report) {
    let p = &r.calibrated;
    let _ = write!(
        o,
        "<h1>Commissioning report: {} — {}</h1><table class=\"meta\">",
        esc(&p.robot_name),
        esc(&p.label)
    );
    let mut row = |k: &str, v: &str| {
        let _ = write!(o, "<tr><td><b>{}</b></td><td>{}</td></tr>", esc(k), esc(v));
    };
    row("robot", &p.robot_name);
    row("reconfiguration", &p.label);
    row("date (UTC)", r.date.as_deref().unwrap_or("not recorded"));
    row(
        "session SHA-256",
        r.session_sha256.as_deref().unwrap_or("not recorded"),
    );
    row(
        "wirecal version",
        &match &p.calibration {
            Some(c) if c.wirecal_version != env!("CARGO_PKG_VERSION") => format!(
                "{} (calibrated), {} (this report)",
                c.wirecal_version,
                env!("CARGO_PKG_VERSION")
            ),
            _ => env!("CARGO_PKG_VERSION").to_owned(),
        },
    );
    row("made from", &r.source);
    if let Some(c) = &p.calibration {
        row("stages", &c.stages.join(", "));
        row("free parameters", &c.free);
        row("world frame fixed by", &c.gauge);
        row("robust loss", &c.loss);
        row(
            "samples",
            &format!("{} used, from {}", c.samples_used, c.samples),
        );
    }
    o.push_str("</table>");
    for n in &r.notes {
        let _ = write!(o, "<p class=\"small\">Note: {}</p>", esc(n));
    }
}

/// The wires' 1σ per anchor coordinate from the calibrated profile.
fn anchor_sigma(p: &Profile, w: usize) -> Option<Vector3<f64>> {
    p.estimated.get(w).and_then(|e| e.anchor)
}

fn geometry(o: &mut String, r: &Report) {
    o.push_str("<h2>Geometry</h2>");
    let cal = &r.calibrated.robot;
    let nominal = r.nominal.as_ref().map(|n| &n.robot);
    // The shifts are centimetres on a frame of metres: drawn enlarged by a round factor
    // that makes the largest about a tenth of the frame, and said so.
    let (lo, hi) = cal.anchor_bounds();
    let extent = (hi - lo).max().max(1e-3);
    let largest = nominal
        .map(|n| {
            n.wires
                .iter()
                .zip(&cal.wires)
                .map(|(a, b)| (b.anchor - a.anchor).norm())
                .fold(0.0, f64::max)
        })
        .unwrap_or(0.0);
    let largest_sigma = (0..cal.wires.len())
        .filter_map(|w| anchor_sigma(&r.calibrated, w).map(|s| s.max()))
        .fold(0.0, f64::max);
    let k = svg::round_factor(0.1 * extent / largest.max(largest_sigma * 3.0).max(1e-9));
    let poses: Vec<Vector3<f64>> = r
        .solution
        .as_ref()
        .map(|s| s.estimate.poses.iter().map(|p| p.position).collect())
        .unwrap_or_default();
    o.push_str("<div class=\"grid\">");
    for (title, (a, b)) in [("Top view (x–y)", (0, 1)), ("Side view (x–z)", (0, 2))] {
        let pad = 0.12 * extent + 0.1;
        let f = Frame::new(
            400.0,
            300.0,
            (lo[a] - pad, hi[a] + pad),
            (lo[b] - pad, hi[b] + pad),
            true,
        );
        o.push_str("<figure>");
        f.open(
            o,
            title,
            &format!("{} (m)", ["x", "y", "z"][a]),
            &format!("{} (m)", ["x", "y", "z"][b]),
        );
        // Poses used: small crosses, numbered in capture order.
        for (j, q) in poses.iter().enumerate() {
            let (x, y) = (f.px(q[a]), f.py(q[b]));
            let _ = write!(
                o,
                r##"<path d="M{:.1} {:.1}l5 5m0 -5l-5 5" stroke="#555" stroke-width="0.8"/><text x="{:.1}" y="{:.1}" font-size="7" fill="#555">{}</text>"##,
                x - 2.5,
                y - 2.5,
                x + 3.0,
                y - 3.0,
                j + 1
            );
        }
        let mut labels: Vec<(f64, f64)> = Vec::new();
        for (w, wire) in cal.wires.iter().enumerate() {
            let (cx, cy) = (f.px(wire.anchor[a]), f.py(wire.anchor[b]));
            if let Some(s) = anchor_sigma(&r.calibrated, w) {
                let _ = write!(
                    o,
                    r#"<ellipse cx="{cx:.1}" cy="{cy:.1}" rx="{:.1}" ry="{:.1}" fill="none" stroke="{CALIBRATED}" stroke-dasharray="2 1.5" stroke-width="0.8"/>"#,
                    (s[a] * k * f.scale()).max(0.5),
                    (s[b] * k * f.scale()).max(0.5)
                );
            }
            if let Some(n) = nominal.and_then(|n| n.wires.get(w)) {
                let (nx, ny) = (f.px(n.anchor[a]), f.py(n.anchor[b]));
                // The arrow starts at the nominal (hollow circle) and ends where the
                // enlarged shift puts it; the calibrated anchor is the filled dot.
                let (ex, ey) = (nx + (cx - nx) * k, ny + (cy - ny) * k);
                let _ = write!(
                    o,
                    r#"<circle cx="{nx:.1}" cy="{ny:.1}" r="3.2" fill="none" stroke="{NOMINAL}" stroke-width="1.2"/>"#
                );
                svg::arrow(o, nx, ny, ex, ey, CALIBRATED);
            }
            let _ = write!(
                o,
                r#"<circle cx="{cx:.1}" cy="{cy:.1}" r="2" fill="{CALIBRATED}"/>"#
            );
            // Anchors above one another in this view share a spot: their names stack.
            let (mut lx, mut ly) = (cx + 5.0, cy - 5.0);
            while labels
                .iter()
                .any(|(x, y): &(f64, f64)| (x - lx).abs() < 16.0 && (y - ly).abs() < 9.0)
            {
                ly += 10.0;
                lx = cx + 5.0;
            }
            labels.push((lx, ly));
            svg::text(o, lx, ly, "start", &wire.name);
        }
        svg::close(o);
        let _ = write!(
            o,
            "<figcaption>{title}: ○ nominal anchor, ● calibrated anchor, → its shift drawn ×{} (dashed ellipse: 1σ per coordinate, ×{} too), ✕ the poses used, numbered in capture order.</figcaption></figure>",
            svg::num(k),
            svg::num(k)
        );
    }
    o.push_str("</div>");
    if let Some(n) = nominal {
        o.push_str("<table><tr><th class=\"l\">wire</th><th>Δx mm</th><th>Δy mm</th><th>Δz mm</th><th>|Δ| mm</th><th>1σ x/y/z mm</th></tr>");
        for (w, (a, b)) in n.wires.iter().zip(&cal.wires).enumerate() {
            let d = b.anchor - a.anchor;
            let s = anchor_sigma(&r.calibrated, w)
                .map(|s| format!("{:.1} / {:.1} / {:.1}", s.x * 1e3, s.y * 1e3, s.z * 1e3))
                .unwrap_or_else(|| "—".into());
            let _ = write!(
                o,
                "<tr><td class=\"l\">{}</td><td>{:.1}</td><td>{:.1}</td><td>{:.1}</td><td>{:.1}</td><td>{s}</td></tr>",
                esc(&b.name),
                d.x * 1e3,
                d.y * 1e3,
                d.z * 1e3,
                d.norm() * 1e3
            );
        }
        o.push_str("</table>");
    }
}

/// A stage's first letter, its mark on the bars.
fn initial(stage: &str) -> &str {
    stage
        .char_indices()
        .nth(1)
        .map(|(i, _)| &stage[..i])
        .unwrap_or(stage)
}

/// Residuals below this are drawn at it (the loop stage reaches rounding level).
const FLOOR_MM: f64 = 1e-4;

fn residuals(o: &mut String, r: &Report) {
    o.push_str("<h2>Residuals</h2>");
    let Some(cal) = &r.calibrated.calibration else {
        return;
    };
    let stages = &cal.residuals;
    let names = r.calibrated.robot.wire_names();
    if !stages.is_empty() && !names.is_empty() {
        let hi = stages
            .iter()
            .flat_map(|s| s.rms.iter())
            .map(|v| v * 1e3)
            .fold(FLOOR_MM * 10.0, f64::max);
        let top = 10f64.powf(hi.log10().ceil());
        let f = Frame::log(760.0, 240.0, (0.0, names.len() as f64), (FLOOR_MM, top)).categorical();
        o.push_str("<figure>");
        f.open(
            o,
            "RMS reading residual per wire and stage",
            "wire",
            "RMS residual (mm, log)",
        );
        let group = (f.px(1.0) - f.px(0.0)) * 0.8;
        let bar = group / stages.len() as f64;
        // Each stage its own grey and its own hatch-free fill order, named in the legend
        // and by its initial above each bar.
        let fills = ["#c8c8c8", "#8c8c8c", "#505050", CALIBRATED];
        for (i, name) in names.iter().enumerate() {
            let x0 = f.px(i as f64) + (f.px(1.0) - f.px(0.0)) * 0.1;
            for (s, st) in stages.iter().enumerate() {
                let v = st.rms.get(i).copied().unwrap_or(0.0) * 1e3;
                let (y, base) = (f.py(v.max(FLOOR_MM)), f.py(FLOOR_MM));
                let x = x0 + bar * s as f64;
                let _ = write!(
                    o,
                    r##"<rect x="{x:.1}" y="{y:.1}" width="{:.1}" height="{:.1}" fill="{}" stroke="#222" stroke-width="0.4"><title>{} {}: {:.4} mm</title></rect>"##,
                    bar * 0.95,
                    (base - y).max(0.0),
                    fills[s % fills.len()],
                    esc(name),
                    esc(&st.stage),
                    v
                );
                if bar >= 7.0 {
                    svg::text(o, x + bar / 2.0, y - 2.0, "middle", initial(&st.stage));
                }
            }
            svg::text(o, x0 + group / 2.0, f.h - 22.0, "middle", name);
        }
        svg::close(o);
        let legend: Vec<String> = stages
            .iter()
            .enumerate()
            .map(|(s, st)| {
                format!(
                    "<span style=\"background:{}; border:1px solid #222\">&#160;&#160;&#160;</span> {} ({})",
                    fills[s % fills.len()],
                    esc(&st.stage),
                    esc(initial(&st.stage))
                )
            })
            .collect();
        let _ = write!(
            o,
            "<figcaption>Bars left to right per wire: {}. Below {FLOOR_MM} mm drawn at {FLOOR_MM} mm.</figcaption></figure>",
            legend.join(", ")
        );
        o.push_str("<table><tr><th class=\"l\">stage</th><th>iterations</th><th>cost</th>");
        for n in &names {
            let _ = write!(o, "<th>{} rms mm</th>", esc(n));
        }
        o.push_str("</tr>");
        for st in stages {
            let _ = write!(
                o,
                "<tr><td class=\"l\">{}</td><td>{}</td><td>{:.4e}</td>",
                esc(&st.stage),
                st.iterations,
                st.cost
            );
            for v in &st.rms {
                let _ = write!(o, "<td>{:.4}</td>", v * 1e3);
            }
            o.push_str("</tr>");
        }
        o.push_str("</table>");
    }
    pose_scatter(o, r);
}

/// The per-pose largest residual of the last stage: outliers (over 3× the median) as
/// triangles, poses whose external measurement was set aside as squares, both labelled.
fn pose_scatter(o: &mut String, r: &Report) {
    let Some(sol) = &r.solution else {
        return;
    };
    let Some(last) = sol.summary.stages.iter().rev().find_map(|s| s.last()) else {
        return;
    };
    let v: Vec<f64> = last.pose_max.iter().map(|x| x * 1e3).collect();
    if v.is_empty() {
        return;
    }
    let mut sorted = v.clone();
    sorted.sort_by(f64::total_cmp);
    let median = sorted[sorted.len() / 2];
    let hi = sorted.last().copied().unwrap_or(1.0).max(FLOOR_MM * 10.0);
    let top = 10f64.powf(hi.log10().ceil());
    let f = Frame::log(760.0, 220.0, (0.0, v.len() as f64 + 1.0), (FLOOR_MM, top));
    o.push_str("<figure>");
    f.open(
        o,
        "Largest reading residual per pose (last stage)",
        "pose (capture order)",
        "largest residual (mm, log)",
    );
    let mut marked = Vec::new();
    for (j, &x) in v.iter().enumerate() {
        let id = sol.used.get(j).map(String::as_str).unwrap_or("?");
        let (px, py) = (f.px(j as f64 + 1.0), f.py(x.max(FLOOR_MM)));
        let set_aside = sol.summary.outliers.iter().any(|e| e.id == id);
        let outlier = x > 3.0 * median && x > 0.1;
        if set_aside {
            let _ = write!(
                o,
                r#"<rect x="{:.1}" y="{:.1}" width="7" height="7" fill="none" stroke="{WARN}" stroke-width="1.4"/>"#,
                px - 3.5,
                py - 3.5
            );
            svg::text(
                o,
                px + 6.0,
                py - 4.0,
                "start",
                &format!("{id}: external set aside"),
            );
            marked.push(format!("{id} (external pose set aside, readings kept)"));
        } else if outlier {
            let _ = write!(
                o,
                r#"<polygon points="{px:.1},{:.1} {:.1},{:.1} {:.1},{:.1}" fill="{WARN}"/>"#,
                py - 4.5,
                px - 4.0,
                py + 3.0,
                px + 4.0,
                py + 3.0
            );
            svg::text(o, px + 6.0, py - 4.0, "start", &format!("{id}: outlier"));
            marked.push(format!("{id} (outlier, over 3× the median)"));
        } else {
            let _ = write!(
                o,
                r#"<circle cx="{px:.1}" cy="{py:.1}" r="2.5" fill="{CALIBRATED}"/>"#
            );
        }
    }
    svg::close(o);
    let _ = write!(
        o,
        "<figcaption>● a pose, ▲ an outlier (over 3× the median {:.3} mm), □ a pose whose external measurement was set aside. {}</figcaption></figure>",
        median,
        if marked.is_empty() {
            "None marked.".to_owned()
        } else {
            format!("Marked: {}.", esc(&marked.join(", ")))
        }
    );
    per_wire(o, r);
    let excluded: Vec<String> = sol
        .summary
        .excluded
        .iter()
        .map(|e| format!("{}: {}", e.id, e.reason))
        .collect();
    if !excluded.is_empty() {
        let _ = write!(o, "<p>Samples left out: {}</p>", esc(&excluded.join("; ")));
    }
}

/// Per wire, the signed reading residual of every pose at the estimate: one small plot a
/// wire, the same scale for all; ▲ a residual over 3× the wire's median (and 0.1 mm), □ a
/// pose whose external measurement was set aside.
fn per_wire(o: &mut String, r: &Report) {
    let (Some(sol), Some(res)) = (&r.solution, &r.residuals) else {
        return;
    };
    let names = r.calibrated.robot.wire_names();
    let largest = res
        .iter()
        .flatten()
        .map(|v| v.abs() * 1e3)
        .fold(1e-3, f64::max);
    let m = largest * 1.1;
    o.push_str("<figure><div class=\"grid\">");
    for (i, name) in names.iter().enumerate() {
        let v: Vec<f64> = res
            .iter()
            .map(|row| row.get(i).copied().unwrap_or(f64::NAN) * 1e3)
            .collect();
        let mut abs: Vec<f64> = v
            .iter()
            .map(|x| x.abs())
            .filter(|x| x.is_finite())
            .collect();
        abs.sort_by(f64::total_cmp);
        let median = abs.get(abs.len() / 2).copied().unwrap_or(0.0);
        let f = Frame::new(230.0, 140.0, (0.0, v.len() as f64 + 1.0), (-m, m), false);
        o.push_str("<div style=\"flex: 0 1 31%\">");
        f.open(o, &format!("{name}: residual per pose"), "pose", "mm");
        let zero = f.py(0.0);
        let _ = write!(
            o,
            r##"<line x1="{:.1}" y1="{zero:.1}" x2="{:.1}" y2="{zero:.1}" stroke="#999"/>"##,
            f.px(0.0),
            f.px(v.len() as f64 + 1.0)
        );
        svg::text(o, f.px(0.3), 24.0, "start", name);
        for (j, &x) in v.iter().enumerate() {
            if !x.is_finite() {
                continue;
            }
            let id = sol.used.get(j).map(String::as_str).unwrap_or("?");
            let (px, py) = (f.px(j as f64 + 1.0), f.py(x));
            if sol.summary.outliers.iter().any(|e| e.id == id) {
                let _ = write!(
                    o,
                    r#"<rect x="{:.1}" y="{:.1}" width="6" height="6" fill="none" stroke="{WARN}" stroke-width="1.2"><title>{}: external set aside</title></rect>"#,
                    px - 3.0,
                    py - 3.0,
                    esc(id)
                );
            } else if x.abs() > 3.0 * median && x.abs() > 0.1 {
                let _ = write!(
                    o,
                    r#"<polygon points="{px:.1},{:.1} {:.1},{:.1} {:.1},{:.1}" fill="{WARN}"><title>{}: outlier</title></polygon>"#,
                    py - 4.0,
                    px - 3.5,
                    py + 2.5,
                    px + 3.5,
                    py + 2.5,
                    esc(id)
                );
                svg::text(o, px + 4.0, py - 3.0, "start", id);
            } else {
                let _ = write!(
                    o,
                    r#"<circle cx="{px:.1}" cy="{py:.1}" r="2" fill="{CALIBRATED}"/>"#
                );
            }
        }
        svg::close(o);
        o.push_str("</div>");
    }
    let _ = write!(
        o,
        "</div><figcaption>Per wire, the reading residual (model − reading, mm) of every pose in capture order at the estimate: ● a pose, ▲ over 3× the wire's median and 0.1 mm (named), □ a pose whose external measurement was set aside. Same scale, ±{:.3} mm, for every wire.</figcaption></figure>",
        m
    );
}

/// The last stage's free parameters; from a profile alone, its estimates and 1σ.
fn parameter_rows(r: &Report) -> Vec<ParameterEstimate> {
    if let Some(sol) = &r.solution
        && let Some(last) = sol
            .summary
            .stages
            .iter()
            .rev()
            .find(|s| !s.parameters.is_empty())
    {
        return last.parameters.clone();
    }
    // From the profile: every value that has a 1σ was free.
    let mut out = Vec::new();
    let mut push = |name: String, estimate: f64, sigma: f64| {
        out.push(ParameterEstimate {
            name,
            nominal: f64::NAN,
            estimate,
            sigma: Some(sigma),
        })
    };
    for (w, wire) in r.calibrated.robot.wires.iter().enumerate() {
        let Some(e) = r.calibrated.estimated.get(w) else {
            continue;
        };
        let points = [
            ("anchor", e.anchor, wire.anchor),
            ("attachment", e.attachment, wire.attachment),
        ];
        for (what, sigma, value) in points {
            if let Some(s) = sigma {
                for (k, c) in ["x", "y", "z"].iter().enumerate() {
                    push(format!("{}.{what}.{c}", wire.name), value[k], s[k]);
                }
            }
        }
        let scalars = [
            ("radius", e.radius, wire.radius),
            ("offset", e.offset, wire.offset),
        ];
        for (what, sigma, value) in scalars {
            if let Some(s) = sigma {
                push(format!("{}.{what}", wire.name), value, s);
            }
        }
    }
    out
}

/// Whether a parameter is an angle (axis tilts), shown in mrad rather than mm.
fn is_angle(name: &str) -> bool {
    name.contains(".axis")
}

fn parameters(o: &mut String, r: &Report) {
    o.push_str("<h2>Parameters</h2>");
    let rows = parameter_rows(r);
    if rows.is_empty() {
        o.push_str("<p>No free parameter recorded.</p>");
        return;
    }
    o.push_str("<table><tr><th class=\"l\">parameter</th><th>nominal (m | rad)</th><th>estimate (m | rad)</th><th>change (mm | mrad)</th><th>±1σ (mm | mrad)</th><th class=\"l\">significant at 3σ</th></tr>");
    for p in &rows {
        let change = p.estimate - p.nominal;
        let unit = if is_angle(&p.name) { "mrad" } else { "mm" };
        let sig = match (p.sigma, change.is_finite()) {
            (Some(s), true) if change.abs() > 3.0 * s => "<b>yes</b>".to_owned(),
            (Some(_), true) => "no".to_owned(),
            (None, _) => "<span class=\"warn\">not determined</span>".to_owned(),
            (Some(_), false) => "—".to_owned(),
        };
        let fmt = |v: f64| {
            if v.is_finite() {
                format!("{v:.6}")
            } else {
                "—".into()
            }
        };
        let _ = write!(
            o,
            "<tr><td class=\"l\">{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td class=\"l\">{sig}</td></tr>",
            esc(&p.name),
            fmt(p.nominal),
            fmt(p.estimate),
            if change.is_finite() {
                format!("{:.2} {unit}", change * 1e3)
            } else {
                "—".into()
            },
            p.sigma
                .map(|s| format!("{:.2} {unit}", s * 1e3))
                .unwrap_or_else(|| "—".into()),
        );
    }
    o.push_str("</table>");
}

fn previous(o: &mut String, r: &Report) {
    let Some((path, prev)) = &r.previous else {
        return;
    };
    let _ = write!(o, "<h2>Against the previous profile</h2><p>{}", esc(path));
    if let Some(p) = &prev.provenance {
        let _ = write!(o, " (made {})", esc(&p.created));
    }
    o.push_str("</p>");
    let d = crate::profile::diff::diff(prev, &r.calibrated);
    if let Some(w) = &d.warning {
        let _ = write!(o, "<p class=\"warn\">{}</p>", esc(w));
    }
    if d.changes.is_empty() {
        o.push_str("<p>No parameter differs.</p>");
    } else {
        o.push_str("<table><tr><th class=\"l\">wire</th><th class=\"l\">parameter</th><th>before</th><th>after</th><th>change (mm | mrad)</th><th>±1σ</th><th class=\"l\">significant at 3σ</th></tr>");
        for c in &d.changes {
            let _ = write!(
                o,
                "<tr><td class=\"l\">{}</td><td class=\"l\">{}</td><td>{:.6}</td><td>{:.6}</td><td>{:.2}</td><td>{}</td><td class=\"l\">{}</td></tr>",
                esc(&c.wire),
                esc(c.parameter),
                c.before,
                c.after,
                c.change * 1e3,
                c.sigma
                    .map(|s| format!("{:.2}", s * 1e3))
                    .unwrap_or_else(|| "—".into()),
                match c.significant {
                    Some(true) => "<b>yes</b>",
                    Some(false) => "no",
                    None => "—",
                }
            );
        }
        o.push_str("</table>");
    }
    for (what, names) in [("only in the previous", &d.removed), ("new", &d.added)] {
        if !names.is_empty() {
            let _ = write!(o, "<p>Wires {what}: {}</p>", esc(&names.join(", ")));
        }
    }
}

fn fit(o: &mut String, r: &Report) {
    o.push_str("<h2>Fit and identifiability</h2>");
    let Some(sol) = &r.solution else {
        o.push_str("<p>Not known from the profile alone (the session's samples are needed).</p>");
        return;
    };
    let s = &sol.summary;
    match &s.fit {
        Some(f) => {
            let _ = write!(
                o,
                "<p class=\"keep\"><b>Fit:</b> χ² = {:.1} over {} degrees of freedom, √(χ²/dof) = {:.2}: {}.</p>",
                f.chi2,
                f.dof,
                f.ratio(),
                esc(&f.verdict())
            );
        }
        None => o.push_str("<p><b>Fit:</b> not computed (no joint stage).</p>"),
    }
    // The noise per group of observations: assumed, estimated from the residuals, and
    // which the weights and the ±1σ used.
    if let Some(n) = &s.noise {
        let _ = write!(
            o,
            "<p class=\"keep\"><b>Noise</b> ({}):</p><ul>",
            match n.mode {
                crate::calib::Noise::Estimated =>
                    "estimated from the residuals; the weights and the ±1σ use it",
                crate::calib::Noise::Assumed => "as given; the weights and the ±1σ use it",
            }
        );
        for line in n.lines() {
            let _ = write!(o, "<li>{}</li>", esc(&line));
        }
        o.push_str("</ul>");
    }
    let id = &s.identifiability;
    let _ = write!(
        o,
        "<p><b>Identifiability:</b> condition number {:.3e} over {} singular values{}.</p>",
        id.condition_number,
        id.singular_values.len(),
        if id.spectrum_complete {
            ""
        } else {
            " (the largest and smallest only)"
        }
    );
    if !id.singular_values.is_empty() {
        let n = id.singular_values.len();
        let lo = id
            .singular_values
            .iter()
            .copied()
            .filter(|v| *v > 0.0)
            .fold(f64::INFINITY, f64::min)
            .max(1e-12);
        let hi = id.singular_values[0].max(lo * 10.0);
        let f = Frame::log(
            760.0,
            180.0,
            (0.0, n as f64 + 1.0),
            (
                10f64.powf(lo.log10().floor()),
                10f64.powf(hi.log10().ceil()),
            ),
        );
        o.push_str("<figure>");
        f.open(
            o,
            "Scaled singular values",
            "index (largest first)",
            "singular value (log)",
        );
        let weak = crate::calib::identify::WEAK * hi;
        let y = f.py(weak);
        let _ = write!(
            o,
            r#"<line x1="{:.1}" y1="{y:.1}" x2="{:.1}" y2="{y:.1}" stroke="{WARN}" stroke-dasharray="4 2"/>"#,
            f.px(0.0),
            f.px(n as f64 + 1.0)
        );
        svg::text(
            o,
            f.px(0.3),
            y - 3.0,
            "start",
            "weak below this line (10⁻³ of the largest)",
        );
        for (k, v) in id.singular_values.iter().enumerate() {
            let (x, y) = (f.px(k as f64 + 1.0), f.py(v.max(lo)));
            let _ = write!(
                o,
                r#"<circle cx="{x:.1}" cy="{y:.1}" r="2" fill="{CALIBRATED}"/>"#
            );
        }
        svg::close(o);
        o.push_str("<figcaption>The parameter Jacobian's singular values, columns scaled to unit norm so that metres and radians compare.</figcaption></figure>");
    }
    if id.weak.is_empty() {
        o.push_str("<p>No weak combination: the poses separate every free parameter.</p>");
    } else {
        o.push_str("<ul>");
        for w in &id.weak {
            let _ = write!(
                o,
                "<li>{}{} (relative singular value {:.1e})</li>",
                if w.unobservable {
                    "<span class=\"warn\">not determined:</span> "
                } else {
                    ""
                },
                esc(&w.message),
                w.relative
            );
        }
        o.push_str("</ul>");
    }
}

/// Worst 1σ per parameter kind (`anchor`, `offset`, …), in first-seen order.
fn worst_per_kind(names: &[String], sigma: &[Option<f64>]) -> Vec<(String, Option<f64>)> {
    let mut out: Vec<(String, Option<f64>)> = Vec::new();
    for (name, s) in names.iter().zip(sigma) {
        let kind = name.split('.').nth(1).unwrap_or(name).to_owned();
        let e = match out.iter().position(|(k, _)| *k == kind) {
            Some(i) => &mut out[i],
            None => {
                out.push((kind, None));
                out.last_mut().expect("just pushed")
            }
        };
        if let Some(v) = s {
            e.1 = Some(e.1.map_or(*v, |w: f64| w.max(*v)));
        }
    }
    out
}

fn accuracy(o: &mut String, r: &Report) {
    let (Some(predicted), Some(_)) = (&r.predicted, &r.solution) else {
        return;
    };
    let rows = parameter_rows(r);
    if rows.len() != predicted.len() {
        return;
    }
    let names: Vec<String> = rows.iter().map(|p| p.name.clone()).collect();
    let achieved: Vec<Option<f64>> = rows.iter().map(|p| p.sigma).collect();
    let pred = worst_per_kind(&names, predicted);
    let got = worst_per_kind(&names, &achieved);
    o.push_str("<h2>Predicted and achieved accuracy</h2><table class=\"keep\"><tr><th class=\"l\">parameter kind</th><th>predicted worst 1σ (mm | mrad)</th><th>achieved worst 1σ</th><th>achieved / predicted</th></tr>");
    for ((kind, p), (_, a)) in pred.iter().zip(&got) {
        let cell = |v: &Option<f64>| {
            v.map(|v| format!("{:.2}", v * 1e3))
                .unwrap_or_else(|| "—".into())
        };
        let ratio = match (p, a) {
            (Some(p), Some(a)) if *p > 0.0 => format!("{:.2}", a / p),
            _ => "—".into(),
        };
        let _ = write!(
            o,
            "<tr><td class=\"l\">{}</td><td>{}</td><td>{}</td><td>{ratio}</td></tr>",
            esc(kind),
            cell(p),
            cell(a)
        );
    }
    o.push_str("</table><p class=\"small\">Predicted: the Cramér–Rao bound at the nominal geometry for the poses used (what the planner predicts); achieved: the calibration's 1σ at its estimate.</p>");
}

fn export(o: &mut String, r: &Report) {
    o.push_str("<h2>Controllers</h2>");
    if r.export.is_empty() {
        o.push_str("<p>Not known from the profile alone.</p>");
        return;
    }
    o.push_str("<ul>");
    for line in &r.export {
        let _ = write!(o, "<li>{}</li>", esc(line));
    }
    o.push_str("</ul>");
}
