//! Writes a profile as YAML in the hand-written layout (vectors in flow style, one wire per
//! block), so that saved profiles stay readable and diff well. Numbers use Rust's shortest
//! round-trip formatting, so load → save → load gives identical values.

use std::fmt::Write;

use nalgebra::Vector3;

use super::Profile;
use super::schema::FORMAT;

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
    let _ = writeln!(out, "wires:");
    for w in &r.wires {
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
    }
    out
}

/// Shortest text that reads back as the same f64 (`{:?}` keeps a `.0` on integers).
pub fn number(v: f64) -> String {
    if v == 0.0 {
        // Keep the sign out of hand-edited files: -0.0 and 0.0 load as equal values.
        return "0.0".to_owned();
    }
    format!("{v:?}")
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
