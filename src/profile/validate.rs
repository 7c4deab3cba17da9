//! Checks that need the whole profile: geometry that cannot form a robot, magnitudes no robot
//! has, and YAML tags (which serde would otherwise ignore). Each message names the field.

use nalgebra::Vector3;
use serde_yaml::Value;

use super::Profile;

/// The largest length (m) a profile may give, by magnitude: anchors, attachments, radii,
/// offsets, the centre of mass and every 1σ. A robot 100 km across is a typo, and beyond
/// such values the kinematics loses all precision (or overflows).
pub const MAX_LENGTH: f64 = 1e5;
/// The heaviest platform, kg.
pub const MAX_MASS: f64 = 1e7;
/// The largest tension limit and cable stiffness `EA`, N.
pub const MAX_FORCE: f64 = 1e12;
/// The heaviest cable, kg/m (the heaviest steel ropes weigh some 100 kg/m).
pub const MAX_MASS_PER_LENGTH: f64 = 1e4;
/// The largest gravity component, m/s².
pub const MAX_GRAVITY: f64 = 1e3;
/// Anchors closer than this fraction of the anchors' extent count as one point, or as on
/// one line.
const DEGENERATE: f64 = 1e-9;

/// What makes the profile's geometry impossible, as `field: reason`; `None` if it is sound.
pub fn problem(p: &Profile) -> Option<String> {
    name_problem(p)
        .or_else(|| magnitude_problem(p))
        .or_else(|| anchor_problem(p))
}

/// The robot name and the label (wire names are checked as they are read).
fn name_problem(p: &Profile) -> Option<String> {
    [("robot", &p.robot_name), ("label", &p.label)]
        .iter()
        .find_map(|(field, name)| {
            super::schema::name_problem(name).map(|problem| format!("{field}: name {problem}"))
        })
}

fn too_big(path: &str, value: f64, limit: f64, unit: &str) -> Option<String> {
    (value.abs() > limit).then(|| {
        format!(
            "{path}: {value:e} {unit} is beyond any robot (at most {limit:e} {unit} by magnitude)"
        )
    })
}

fn vector_too_big(path: &str, v: &Vector3<f64>, limit: f64, unit: &str) -> Option<String> {
    v.iter().find_map(|x| too_big(path, *x, limit, unit))
}

fn magnitude_problem(p: &Profile) -> Option<String> {
    let r = &p.robot;
    let mut found = too_big("platform.mass", r.platform.mass, MAX_MASS, "kg")
        .or_else(|| {
            vector_too_big(
                "platform.center_of_mass",
                &r.platform.center_of_mass,
                MAX_LENGTH,
                "m",
            )
        })
        .or_else(|| vector_too_big("platform.gravity", &r.platform.gravity, MAX_GRAVITY, "m/s²"));
    for (i, w) in r.wires.iter().enumerate() {
        let f = |field: &str| format!("wires[{i}].{field}");
        let u = p.wire_uncertainty(i);
        let s = p.estimated.get(i).cloned().unwrap_or_default();
        let lengths = [
            ("radius", Some(w.radius)),
            ("offset", Some(w.offset)),
            ("radius_sigma", u.radius),
            ("offset_sigma", u.offset),
            ("length_sigma", u.length),
            ("sigma.radius", s.radius),
            ("sigma.offset", s.offset),
        ];
        let vectors = [
            ("anchor", Some(w.anchor)),
            ("attachment", Some(w.attachment)),
            ("anchor_sigma", u.anchor),
            ("attachment_sigma", u.attachment),
            ("sigma.anchor", s.anchor),
            ("sigma.attachment", s.attachment),
        ];
        found = found
            .or_else(|| {
                lengths
                    .iter()
                    .find_map(|(k, v)| v.and_then(|v| too_big(&f(k), v, MAX_LENGTH, "m")))
            })
            .or_else(|| {
                vectors.iter().find_map(|(k, v)| {
                    v.as_ref()
                        .and_then(|v| vector_too_big(&f(k), v, MAX_LENGTH, "m"))
                })
            })
            .or_else(|| too_big(&f("tension"), w.tension.max, MAX_FORCE, "N"))
            .or_else(|| {
                w.stiffness
                    .and_then(|ea| too_big(&f("ea"), ea, MAX_FORCE, "N"))
            })
            .or_else(|| {
                too_big(
                    &f("mass_per_length"),
                    w.mass_per_length,
                    MAX_MASS_PER_LENGTH,
                    "kg/m",
                )
            });
        if found.is_some() {
            break;
        }
    }
    found
}

/// Fewer than two distinct anchors, or (with three wires or more) all anchors on one line:
/// no platform can be held by that.
fn anchor_problem(p: &Profile) -> Option<String> {
    let anchors: Vec<Vector3<f64>> = p.robot.wires.iter().map(|w| w.anchor).collect();
    let first = *anchors.first()?;
    // The anchor farthest from the first, and then the one farthest from their line.
    let (far, extent) = anchors
        .iter()
        .map(|a| (*a, (a - first).norm()))
        .fold((first, 0.0), |best, x| if x.1 > best.1 { x } else { best });
    if extent <= DEGENERATE * (1.0 + first.norm()) {
        return Some(format!(
            "wires[*].anchor: all anchors are at one point {}: wires cannot hold a platform",
            super::emit::vector(&first)
        ));
    }
    if anchors.len() < 3 {
        return None;
    }
    let dir = (far - first) / extent;
    let off_line = anchors
        .iter()
        .map(|a| {
            let d = a - first;
            (d - dir * d.dot(&dir)).norm()
        })
        .fold(0.0, f64::max);
    (off_line <= DEGENERATE * extent).then(|| {
        "wires[*].anchor: all anchors lie on one line: the platform could turn about it freely"
            .to_owned()
    })
}

/// The first YAML tag in the document (`!foo 0.05`), as `path: message`. Tags mean nothing in
/// a profile, and serde would silently read the value under them.
pub fn tag_problem(text: &str) -> Option<String> {
    // Every tag (and `%TAG` handle) is written with a `!`: without one the document need not
    // be parsed a second time (that took as long as reading the profile itself).
    if !text.contains('!') {
        return None;
    }
    let doc: Value = serde_yaml::from_str(text).ok()?;
    find_tag(&doc, "")
}

fn find_tag(v: &Value, path: &str) -> Option<String> {
    match v {
        Value::Tagged(t) => Some(format!(
            "{}: YAML tags are not allowed (found `{}`); write the plain value",
            if path.is_empty() { "(document)" } else { path },
            crate::text::truncate(&t.tag.to_string())
        )),
        Value::Sequence(items) => items
            .iter()
            .enumerate()
            .find_map(|(i, x)| find_tag(x, &format!("{path}[{i}]"))),
        Value::Mapping(m) => m.iter().find_map(|(k, x)| {
            let key = match k {
                Value::String(s) => s.clone(),
                Value::Tagged(_) => return find_tag(k, path),
                other => serde_yaml::to_string(other)
                    .unwrap_or_default()
                    .trim()
                    .to_owned(),
            };
            let sub = if path.is_empty() {
                key
            } else {
                format!("{path}.{key}")
            };
            find_tag(x, &sub)
        }),
        _ => None,
    }
}
