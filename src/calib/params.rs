//! The free parameters of a calibration: which of each wire's geometric parameters are
//! estimated, how they are laid out in the parameter vector, and how an increment is applied.
//!
//! Each wire has ten possible parameters, in this local order: anchor x, y, z; attachment
//! x, y, z; two tilts of the swivel axis (about the axis frame's `k1`, `k2`); radius; offset.

use nalgebra::{Rotation3, Unit, Vector3};

use crate::model::{Robot, Wire, axis_frame};
use crate::profile::Profile;

/// Parameters per wire in the local layout.
pub const LOCAL: usize = 10;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Class {
    Anchors,
    Attachments,
    Axes,
    Radii,
    Offsets,
}

impl Class {
    pub const ALL: [Class; 5] = [
        Class::Anchors,
        Class::Attachments,
        Class::Axes,
        Class::Radii,
        Class::Offsets,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Class::Anchors => "anchors",
            Class::Attachments => "attachments",
            Class::Axes => "axes",
            Class::Radii => "radii",
            Class::Offsets => "offsets",
        }
    }

    /// The local indices this class occupies.
    pub fn locals(self) -> std::ops::Range<usize> {
        match self {
            Class::Anchors => 0..3,
            Class::Attachments => 3..6,
            Class::Axes => 6..8,
            Class::Radii => 8..9,
            Class::Offsets => 9..10,
        }
    }

    fn index(self) -> usize {
        self as usize
    }

    fn of_local(local: usize) -> Class {
        match local {
            0..3 => Class::Anchors,
            3..6 => Class::Attachments,
            6..8 => Class::Axes,
            8 => Class::Radii,
            _ => Class::Offsets,
        }
    }
}

/// The human name of one local parameter, e.g. `anchor.x`, `axis.tilt1`, `offset`.
pub fn local_name(local: usize) -> &'static str {
    [
        "anchor.x",
        "anchor.y",
        "anchor.z",
        "attachment.x",
        "attachment.y",
        "attachment.z",
        "axis.tilt1",
        "axis.tilt2",
        "radius",
        "offset",
    ][local]
}

/// Why a free-parameter spec does not parse.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LayoutError {
    #[error("unknown parameter class `{0}`")]
    UnknownClass(String),
    #[error(
        "unknown parameter class `{0}` (expected one of anchors, attachments, axes, radii, offsets)"
    )]
    UnknownClassExpected(String),
    #[error("unknown wire `{wire}` (the profile has {known})")]
    UnknownWire { wire: String, known: String },
    #[error("no free parameters selected")]
    Nothing,
}

/// Which parameters are free, per wire, and where they sit in the parameter vector.
#[derive(Debug, Clone, PartialEq)]
pub struct Layout {
    /// As the user wrote it, e.g. `anchors,offsets:w1,w2`.
    pub spec: String,
    /// Per wire: the free local indices in increasing order.
    pub free: Vec<Vec<usize>>,
    /// Per wire: index of its first free parameter in the parameter vector.
    pub start: Vec<usize>,
    pub count: usize,
}

impl Layout {
    /// The free parameters when nothing says otherwise: the anchors (winches moved), the
    /// most common reconfiguration.
    pub const DEFAULT_SPEC: &'static str = "anchors";

    /// Parse `anchors,offsets` or `anchors:w1,w2,offsets` — a class applies to every wire
    /// unless followed by `:` and wire names (which run until the next class name).
    pub fn parse(spec: &str, robot: &Robot) -> Result<Layout, LayoutError> {
        let names = robot.wire_names();
        let mut chosen = vec![[false; 5]; names.len()];
        let mut current: Option<(usize, bool)> = None; // (class index, has wire list)
        let class_of = |t: &str| Class::ALL.iter().position(|c| c.name() == t);
        for token in spec.split(',').map(str::trim).filter(|t| !t.is_empty()) {
            let (head, wire) = match token.split_once(':') {
                Some((h, w)) => (h.trim(), Some(w.trim())),
                None => (token, None),
            };
            if let Some(ci) = class_of(head) {
                if let Some((prev, false)) = current {
                    chosen.iter_mut().for_each(|c| c[prev] = true);
                }
                match wire {
                    Some(w) => {
                        select(&names, &mut chosen, ci, w)?;
                        current = Some((ci, true));
                    }
                    None => current = Some((ci, false)),
                }
            } else if let Some((ci, true)) = current {
                if wire.is_some() {
                    return Err(LayoutError::UnknownClass(head.to_owned()));
                }
                select(&names, &mut chosen, ci, head)?;
            } else {
                return Err(LayoutError::UnknownClassExpected(head.to_owned()));
            }
        }
        if let Some((prev, false)) = current {
            chosen.iter_mut().for_each(|c| c[prev] = true);
        }
        let free: Vec<Vec<usize>> = chosen
            .iter()
            .map(|c| {
                (0..LOCAL)
                    .filter(|&l| c[Class::of_local(l).index()])
                    .collect()
            })
            .collect();
        let mut start = Vec::with_capacity(free.len());
        let mut count = 0;
        for f in &free {
            start.push(count);
            count += f.len();
        }
        if count == 0 {
            return Err(LayoutError::Nothing);
        }
        Ok(Layout {
            spec: spec.to_owned(),
            free,
            start,
            count,
        })
    }

    /// Whether any wire has this class free.
    pub fn has(&self, class: Class) -> bool {
        self.free
            .iter()
            .any(|f| f.iter().any(|&l| class.locals().contains(&l)))
    }

    /// (wire, local) of every parameter, in vector order.
    pub fn entries(&self) -> Vec<(usize, usize)> {
        self.free
            .iter()
            .enumerate()
            .flat_map(|(w, f)| f.iter().map(move |&l| (w, l)))
            .collect()
    }

    /// Name of parameter `k`, e.g. `w3.anchor.z`.
    pub fn name(&self, robot: &Robot, k: usize) -> String {
        let (w, l) = self.entries()[k];
        parameter_name(robot, w, l)
    }
}

/// Name of wire `w`'s local parameter `l`, e.g. `w3.anchor.z` (what [`Layout::name`] gives
/// for its entry `(w, l)`).
pub fn parameter_name(robot: &Robot, w: usize, l: usize) -> String {
    let (wire, local) = (robot.wires[w].name.as_str(), local_name(l));
    let mut name = String::with_capacity(wire.len() + 1 + local.len());
    name.push_str(wire);
    name.push('.');
    name.push_str(local);
    name
}

fn select(
    names: &[&str],
    chosen: &mut [[bool; 5]],
    class: usize,
    wire: &str,
) -> Result<(), LayoutError> {
    let i = names
        .iter()
        .position(|n| *n == wire)
        .ok_or_else(|| LayoutError::UnknownWire {
            wire: wire.to_owned(),
            known: names.join(", "),
        })?;
    chosen[i][class] = true;
    Ok(())
}

/// The current value of every local parameter of `wire` relative to `nominal`:
/// displacements of anchor and attachment, tilts of the axis (about the nominal axis frame),
/// radius and offset changes.
pub fn deviation(nominal: &Wire, wire: &Wire) -> [f64; LOCAL] {
    let da = wire.anchor - nominal.anchor;
    let db = wire.attachment - nominal.attachment;
    let tilt = axis_tilt(&nominal.axis, &wire.axis);
    [
        da.x,
        da.y,
        da.z,
        db.x,
        db.y,
        db.z,
        tilt[0],
        tilt[1],
        wire.radius - nominal.radius,
        wire.offset - nominal.offset,
    ]
}

/// The two tilts that turn the nominal axis into `axis`, about the nominal axis frame.
pub fn axis_tilt(nominal: &Unit<Vector3<f64>>, axis: &Unit<Vector3<f64>>) -> [f64; 2] {
    let (k1, k2) = axis_frame(nominal);
    let cross = nominal.cross(axis);
    let sin = cross.norm();
    let angle = sin.atan2(nominal.dot(axis));
    let v = if sin > 0.0 {
        cross * (angle / sin)
    } else {
        Vector3::zeros()
    };
    [v.dot(&k1), v.dot(&k2)]
}

/// Apply an increment of the free parameters to `robot` in place. Tilts turn the current
/// axis about its own current frame (a small-angle update on the sphere of directions).
pub fn apply(robot: &mut Robot, layout: &Layout, delta: &[f64]) {
    for (w, free) in layout.free.iter().enumerate() {
        let wire = &mut robot.wires[w];
        let mut local = [0.0; LOCAL];
        for (j, &l) in free.iter().enumerate() {
            local[l] = delta[layout.start[w] + j];
        }
        wire.anchor += Vector3::new(local[0], local[1], local[2]);
        wire.attachment += Vector3::new(local[3], local[4], local[5]);
        if local[6] != 0.0 || local[7] != 0.0 {
            let (k1, k2) = wire.axis_frame();
            let turn = Rotation3::new(k1 * local[6] + k2 * local[7]);
            wire.axis = Unit::new_normalize(turn * wire.axis.as_ref());
        }
        wire.radius += local[8];
        wire.offset += local[9];
    }
}

/// Prior 1σ of each free parameter from the profile's survey uncertainties, if given.
pub fn priors(profile: &Profile, layout: &Layout) -> Vec<Option<f64>> {
    layout
        .entries()
        .iter()
        .map(|&(w, l)| {
            let u = profile.wire_uncertainty(w);
            match l {
                0..3 => u.anchor.map(|s| s[l]),
                3..6 => u.attachment.map(|s| s[l - 3]),
                6 | 7 => u.axis,
                8 => u.radius,
                _ => u.offset,
            }
        })
        .collect()
}

/// How many standard deviations of the survey an anchor may move: the survey box.
pub const SURVEY_BOX_SIGMAS: f64 = 4.0;

/// Lower and upper bounds on the deviation of each free parameter from nominal: radius stays
/// positive, anchors with a survey σ stay within their survey box. `None` = unbounded.
pub fn bounds(profile: &Profile, layout: &Layout) -> Vec<(Option<f64>, Option<f64>)> {
    let pri = priors(profile, layout);
    layout
        .entries()
        .iter()
        .zip(pri)
        .map(|(&(w, l), sigma)| match l {
            0..3 => match sigma {
                Some(s) => (Some(-SURVEY_BOX_SIGMAS * s), Some(SURVEY_BOX_SIGMAS * s)),
                None => (None, None),
            },
            // A pulley needs a positive radius; the point-anchor model (0) is a choice made in
            // the profile, not something calibration may fall into.
            8 => (Some(1e-6 - profile.robot.wires[w].radius), None),
            _ => (None, None),
        })
        .collect()
}
