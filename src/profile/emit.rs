//! Writes a profile as YAML in the hand-written layout (vectors in flow style, one wire per
//! block), so that saved profiles stay readable and diff well. Numbers use Rust's shortest
//! round-trip formatting, so load → save → load gives identical values.

use std::fmt::Write;

use nalgebra::Vector3;

use super::schema::FORMAT;
use super::{CalibrationRecord, EstimatedSigma, Profile, WireUncertainty};

pub fn profile(p: &Profile) -> String {
    let mut out = String::new();
    let r = &p.robot;
    // Writing to a String cannot fail.
    let _ = writeln!(out, "format: {FORMAT}");
    let _ = writeln!(out, "robot: {}", string(&p.robot_name));
    let _ = writeln!(out, "label: {}", string(&p.label));
    let _ = writeln!(out, "platform:");
    let _ = writeln!(out, "  mass: {}", number(r.platform.mass));
    let _ = writeln!(
        out,
        "  center_of_mass: {}",
        vector(&r.platform.center_of_mass)
    );
    if r.platform.gravity != Vector3::from(crate::model::Platform::STANDARD_GRAVITY) {
        let _ = writeln!(out, "  gravity: {}", vector(&r.platform.gravity));
    }
    let _ = writeln!(out, "wires:");
    for (i, w) in r.wires.iter().enumerate() {
        let _ = writeln!(out, "  - name: {}", string(&w.name));
        let _ = writeln!(out, "    anchor: {}", vector(&w.anchor));
        let _ = writeln!(out, "    axis: {}", vector(&w.axis));
        let _ = writeln!(out, "    radius: {}", number(w.radius));
        let _ = writeln!(out, "    attachment: {}", vector(&w.attachment));
        let _ = writeln!(out, "    offset: {}", number(w.offset));
        let _ = writeln!(
            out,
            "    tension: [{}, {}]",
            number(w.tension.min),
            number(w.tension.max)
        );
        if let Some(ea) = w.stiffness {
            let _ = writeln!(out, "    ea: {}", number(ea));
        }
        if w.mass_per_length > 0.0 {
            let _ = writeln!(out, "    mass_per_length: {}", number(w.mass_per_length));
        }
        if let Some(u) = p.uncertainty.get(i) {
            uncertainty(&mut out, u);
        }
        if let Some(e) = p.estimated.get(i).filter(|e| !e.is_empty()) {
            estimated(&mut out, e);
        }
    }
    if let Some(c) = &p.calibration {
        calibration(&mut out, c);
    }
    if let Some(v) = &p.provenance {
        let _ = writeln!(out, "provenance:");
        let _ = writeln!(out, "  created: {}", string(&v.created));
        if let Some(prev) = &v.previous {
            let _ = writeln!(out, "  previous: {}", string(prev));
        }
        if let Some(sha) = &v.session_sha256 {
            let _ = writeln!(out, "  session_sha256: {}", string(sha));
        }
        let _ = writeln!(out, "  wirecal_version: {}", string(&v.wirecal_version));
    }
    out
}

fn uncertainty(out: &mut String, u: &WireUncertainty) {
    if let Some(s) = &u.anchor {
        let _ = writeln!(out, "    anchor_sigma: {}", vector(s));
    }
    if let Some(s) = &u.attachment {
        let _ = writeln!(out, "    attachment_sigma: {}", vector(s));
    }
    for (key, value) in [
        ("axis_sigma", u.axis),
        ("radius_sigma", u.radius),
        ("offset_sigma", u.offset),
        ("length_sigma", u.length),
    ] {
        if let Some(v) = value {
            let _ = writeln!(out, "    {key}: {}", number(v));
        }
    }
}

fn estimated(out: &mut String, e: &EstimatedSigma) {
    let mut parts = Vec::new();
    if let Some(s) = &e.anchor {
        parts.push(format!("anchor: {}", vector(s)));
    }
    if let Some(s) = &e.attachment {
        parts.push(format!("attachment: {}", vector(s)));
    }
    if let Some([a, b]) = e.axis {
        parts.push(format!("axis: [{}, {}]", number(a), number(b)));
    }
    if let Some(s) = e.radius {
        parts.push(format!("radius: {}", number(s)));
    }
    if let Some(s) = e.offset {
        parts.push(format!("offset: {}", number(s)));
    }
    let _ = writeln!(out, "    sigma: {{{}}}", parts.join(", "));
}

fn calibration(out: &mut String, c: &CalibrationRecord) {
    let list = |items: &[String]| {
        let quoted: Vec<String> = items.iter().map(|s| string(s)).collect();
        format!("[{}]", quoted.join(", "))
    };
    let _ = writeln!(out, "calibration:");
    let _ = writeln!(out, "  stages: {}", list(&c.stages));
    let _ = writeln!(out, "  free: {}", string(&c.free));
    let _ = writeln!(out, "  gauge: {}", string(&c.gauge));
    let _ = writeln!(out, "  loss: {}", string(&c.loss));
    let _ = writeln!(out, "  samples: {}", string(&c.samples));
    let _ = writeln!(out, "  samples_sha256: {}", string(&c.samples_sha256));
    let _ = writeln!(out, "  samples_used: {}", c.samples_used);
    let _ = writeln!(out, "  excluded: {}", list(&c.excluded));
    let _ = writeln!(out, "  wirecal_version: {}", string(&c.wirecal_version));
    let _ = writeln!(out, "  residuals:");
    for r in &c.residuals {
        let _ = writeln!(out, "    - stage: {}", string(&r.stage));
        let _ = writeln!(out, "      iterations: {}", r.iterations);
        let _ = writeln!(out, "      cost: {}", number(r.cost));
        let _ = writeln!(out, "      rms: {}", numbers(&r.rms));
        let _ = writeln!(out, "      max: {}", numbers(&r.max));
    }
    if let Some(n) = &c.noise {
        let _ = writeln!(out, "  noise:");
        let _ = writeln!(out, "    mode: {}", n.mode);
        if let Some(v) = &n.length_sigma {
            let _ = writeln!(out, "    length_sigma: {}", numbers(v));
        }
        if let Some(v) = n.position_sigma {
            let _ = writeln!(out, "    position_sigma: {}", number(v));
        }
        if let Some(v) = n.orientation_sigma {
            let _ = writeln!(out, "    orientation_sigma: {}", number(v));
        }
    }
}

/// Shortest text that reads back as the same f64 (`{:?}` keeps a `.0` on integers).
pub fn number(v: f64) -> String {
    if v == 0.0 {
        // Keep the sign out of hand-edited files: -0.0 and 0.0 load as equal values.
        return "0.0".to_owned();
    }
    format!("{v:?}")
}

/// A flow sequence of numbers, `[1.0, 2.5]`.
pub fn numbers(v: &[f64]) -> String {
    let n: Vec<String> = v.iter().map(|x| number(*x)).collect();
    format!("[{}]", n.join(", "))
}

pub fn vector(v: &Vector3<f64>) -> String {
    format!("[{}, {}, {}]", number(v.x), number(v.y), number(v.z))
}

/// A YAML scalar for a string, quoted only where YAML would read it as something else.
pub fn string(s: &str) -> String {
    let plain = !s.is_empty()
        && s.chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.' | '/' | '+'))
        && !s.starts_with(['-', '.', '+'])
        && serde_yaml::from_str::<serde_yaml::Value>(s)
            .map(|v| v.is_string())
            .unwrap_or(false);
    if plain {
        s.to_owned()
    } else {
        // JSON strings are valid double-quoted YAML scalars.
        serde_json::to_string(s).unwrap_or_else(|_| format!("{s:?}"))
    }
}
