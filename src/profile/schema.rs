//! The on-disk schema of a robot profile, `format: wirecal-profile/1`.
//!
//! Every value is checked while it is being read, inside serde's visitors, so that the YAML
//! parser attaches the line, column and field path of the offending node to the error.

use std::collections::HashMap;
use std::fmt;

use serde::Deserialize;
use serde::de::{self, Deserializer, SeqAccess, Visitor};

pub const FORMAT: &str = "wirecal-profile/1";

/// An axis within this distance of unit length is normalised silently; further off (a
/// hand-typed `0.707`) it is normalised with a warning.
pub const AXIS_NORMALISE_TOLERANCE: f64 = 1e-6;
/// Beyond this distance from unit length an axis is rejected as a mistake.
pub const AXIS_REJECT_TOLERANCE: f64 = 1e-3;
/// The longest robot name, label or wire name, in characters.
pub const MAX_NAME_CHARS: usize = 64;
/// The most wires a robot may have: more makes no physical sense and only costs time.
pub const MAX_WIRES: usize = 64;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProfileFile {
    pub format: Format,
    /// Checked like a [`Name`] once read (see `validate`), so that the message names it.
    pub robot: String,
    pub label: String,
    pub platform: PlatformFile,
    pub wires: WireList,
    #[serde(default)]
    pub calibration: Option<CalibrationFile>,
    #[serde(default)]
    pub provenance: Option<ProvenanceFile>,
}

/// The `provenance:` section of a stored profile.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProvenanceFile {
    pub created: String,
    #[serde(default)]
    pub previous: Option<String>,
    #[serde(default)]
    pub session_sha256: Option<String>,
    pub wirecal_version: String,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlatformFile {
    pub mass: Positive,
    #[serde(default)]
    pub center_of_mass: Vec3,
    /// Gravitational acceleration, m/s², world frame; standard gravity along −z if absent.
    #[serde(default)]
    pub gravity: Option<Vec3>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WireFile {
    pub name: Name,
    pub anchor: Vec3,
    pub axis: Axis,
    pub radius: NonNegative,
    pub attachment: Vec3,
    #[serde(default)]
    pub offset: Finite,
    pub tension: Tension,
    /// Axial stiffness `EA` of the cable, N.
    #[serde(default)]
    pub ea: Option<Positive>,
    /// Mass of the cable per unit unstretched length, kg/m; absent or 0 is a weightless
    /// (straight) cable.
    #[serde(default)]
    pub mass_per_length: Option<NonNegative>,
    #[serde(default)]
    pub anchor_sigma: Option<Sigma3>,
    #[serde(default)]
    pub attachment_sigma: Option<Sigma3>,
    #[serde(default)]
    pub axis_sigma: Option<Positive>,
    #[serde(default)]
    pub radius_sigma: Option<Positive>,
    #[serde(default)]
    pub offset_sigma: Option<Positive>,
    #[serde(default)]
    pub length_sigma: Option<Positive>,
    /// 1σ of calibrated values, written by `wirecal calibrate`.
    #[serde(default)]
    pub sigma: Option<SigmaFile>,
}

/// The `sigma:` map of a calibrated wire: the same key names as the values they qualify.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SigmaFile {
    #[serde(default)]
    pub anchor: Option<Vec3>,
    #[serde(default)]
    pub attachment: Option<Vec3>,
    /// The two tilts of the swivel axis, rad.
    #[serde(default)]
    pub axis: Option<Pair>,
    #[serde(default)]
    pub radius: Option<NonNegative>,
    #[serde(default)]
    pub offset: Option<NonNegative>,
}

/// The `calibration:` section: how a calibrated profile came about.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrationFile {
    pub stages: Vec<String>,
    pub free: String,
    pub gauge: String,
    pub loss: String,
    pub samples: String,
    pub samples_sha256: String,
    pub samples_used: usize,
    #[serde(default)]
    pub excluded: Vec<String>,
    pub wirecal_version: String,
    pub residuals: Vec<StageResidualFile>,
    #[serde(default)]
    pub noise: Option<NoiseFile>,
}

/// The `calibration.noise:` section: which noise weighted the data and gave the 1σ, and the
/// noise the calibration estimated from its residuals (m, rad), where it could.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NoiseFile {
    pub mode: NoiseMode,
    #[serde(default)]
    pub length_sigma: Option<Vec<Positive>>,
    #[serde(default)]
    pub position_sigma: Option<Positive>,
    #[serde(default)]
    pub orientation_sigma: Option<Positive>,
}

/// `assumed` or `estimated`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum NoiseMode {
    Assumed,
    Estimated,
}

/// Residual statistics of one stage, per wire in profile order, m.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StageResidualFile {
    pub stage: String,
    pub iterations: usize,
    pub cost: Finite,
    pub rms: Vec<Finite>,
    pub max: Vec<Finite>,
}

/// A robot name, label or wire name: at most [`MAX_NAME_CHARS`] characters, no control
/// characters (they would reach terminals and file names).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Name(pub String);

/// Why a name is refused, if it is: too long, or a control character in it.
pub fn name_problem(name: &str) -> Option<String> {
    let count = name.chars().count();
    if count > MAX_NAME_CHARS {
        return Some(format!(
            "too long: {count} characters, at most {MAX_NAME_CHARS}"
        ));
    }
    name.chars()
        .position(char::is_control)
        .map(|i| format!("has a control character at position {}", i + 1))
}

impl<'de> Deserialize<'de> for Name {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let name = String::deserialize(d)?;
        match name_problem(&name) {
            Some(problem) => Err(de::Error::custom(format!("name {problem}"))),
            None => Ok(Name(name)),
        }
    }
}

/// The `format` key: only the version this build reads.
#[derive(Debug)]
pub struct Format;

impl<'de> Deserialize<'de> for Format {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl Visitor<'_> for V {
            type Value = Format;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                write!(f, "the string `{FORMAT}`")
            }
            fn visit_str<E: de::Error>(self, v: &str) -> Result<Format, E> {
                if v == FORMAT {
                    Ok(Format)
                } else {
                    Err(E::custom(format!(
                        "unknown format `{v}`: this wirecal reads `{FORMAT}`"
                    )))
                }
            }
        }
        d.deserialize_str(V)
    }
}

fn finite<E: de::Error>(v: f64) -> Result<f64, E> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err(E::custom(format!("not a finite number ({v})")))
    }
}

/// A number visitor shared by the scalar newtypes: integers are accepted as numbers, and the
/// check runs inside the visitor so that the error carries the node's position.
struct NumberVisitor<F>(&'static str, F);

impl<F: Fn(f64) -> Result<f64, String>> Visitor<'_> for NumberVisitor<F> {
    type Value = f64;
    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str(self.0)
    }
    fn visit_f64<E: de::Error>(self, v: f64) -> Result<f64, E> {
        (self.1)(finite(v)?).map_err(E::custom)
    }
    fn visit_i64<E: de::Error>(self, v: i64) -> Result<f64, E> {
        self.visit_f64(v as f64)
    }
    fn visit_u64<E: de::Error>(self, v: u64) -> Result<f64, E> {
        self.visit_f64(v as f64)
    }
}

macro_rules! number_type {
    ($name:ident, $expecting:literal, $check:expr) => {
        #[derive(Debug, Clone, Copy, Default, PartialEq)]
        pub struct $name(pub f64);
        impl<'de> Deserialize<'de> for $name {
            fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
                d.deserialize_f64(NumberVisitor($expecting, $check))
                    .map($name)
            }
        }
    };
}

number_type!(Finite, "a finite number", Ok);
number_type!(NonNegative, "a number ≥ 0", |v: f64| if v >= 0.0 {
    Ok(v)
} else {
    Err(format!("must not be negative (got {v})"))
});
number_type!(Positive, "a number > 0", |v: f64| if v > 0.0 {
    Ok(v)
} else {
    Err(format!("must be positive (got {v})"))
});

/// Read a fixed number of finite numbers from a YAML sequence.
fn read_numbers<'de, A: SeqAccess<'de>, const N: usize>(
    mut seq: A,
    what: &str,
) -> Result<[f64; N], A::Error> {
    let mut out = [0.0; N];
    let mut count = 0;
    while let Some(v) = seq.next_element::<Finite>()? {
        if count < N {
            out[count] = v.0;
        }
        count += 1;
    }
    if count != N {
        return Err(de::Error::custom(format!(
            "expected {N} numbers {what}, found {count}"
        )));
    }
    Ok(out)
}

/// A sequence visitor shared by the vector newtypes, with the check inside the visitor.
struct ArrayVisitor<const N: usize, F>(&'static str, F);

impl<'de, const N: usize, F: Fn([f64; N]) -> Result<[f64; N], String>> Visitor<'de>
    for ArrayVisitor<N, F>
{
    type Value = [f64; N];
    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        write!(f, "a list of {N} numbers {}", self.0)
    }
    fn visit_seq<A: SeqAccess<'de>>(self, seq: A) -> Result<[f64; N], A::Error> {
        let v = read_numbers::<A, N>(seq, self.0)?;
        (self.1)(v).map_err(de::Error::custom)
    }
}

/// A point or vector `[x, y, z]`.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Vec3(pub [f64; 3]);

impl<'de> Deserialize<'de> for Vec3 {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        d.deserialize_seq(ArrayVisitor("[x, y, z]", Ok)).map(Vec3)
    }
}

/// Two numbers `[a, b]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pair(pub [f64; 2]);

impl<'de> Deserialize<'de> for Pair {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        d.deserialize_seq(ArrayVisitor("[a, b]", Ok)).map(Pair)
    }
}

/// A 1σ for a vector: one number for all three axes, or `[sx, sy, sz]`; each positive.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sigma3(pub [f64; 3]);

impl<'de> Deserialize<'de> for Sigma3 {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        fn positive(v: f64) -> Result<f64, String> {
            if v > 0.0 {
                Ok(v)
            } else {
                Err(format!("a standard deviation must be positive (got {v})"))
            }
        }
        impl<'de> Visitor<'de> for V {
            type Value = [f64; 3];
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("a standard deviation, or a list [sx, sy, sz]")
            }
            fn visit_f64<E: de::Error>(self, v: f64) -> Result<[f64; 3], E> {
                let v = positive(finite(v)?).map_err(E::custom)?;
                Ok([v; 3])
            }
            fn visit_i64<E: de::Error>(self, v: i64) -> Result<[f64; 3], E> {
                self.visit_f64(v as f64)
            }
            fn visit_u64<E: de::Error>(self, v: u64) -> Result<[f64; 3], E> {
                self.visit_f64(v as f64)
            }
            fn visit_seq<A: SeqAccess<'de>>(self, seq: A) -> Result<[f64; 3], A::Error> {
                let v = read_numbers::<A, 3>(seq, "[sx, sy, sz]")?;
                for x in v {
                    positive(x).map_err(de::Error::custom)?;
                }
                Ok(v)
            }
        }
        d.deserialize_any(V).map(Sigma3)
    }
}

/// A swivel axis, normalised on reading, with the norm it was written with.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Axis {
    pub unit: [f64; 3],
    pub written_norm: f64,
}

impl Axis {
    /// Whether the written axis was far enough from unit length to tell the user.
    pub fn was_off(&self) -> bool {
        (self.written_norm - 1.0).abs() > AXIS_NORMALISE_TOLERANCE
    }
}

fn norm3(v: [f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

fn check_axis(v: [f64; 3]) -> Result<[f64; 3], String> {
    let norm = norm3(v);
    if (norm - 1.0).abs() > AXIS_REJECT_TOLERANCE {
        return Err(format!(
            "not a unit vector (norm {norm:.2}); give the direction with length 1"
        ));
    }
    Ok(v)
}

/// Scale to unit length; a vector already unit to rounding is left alone, so that
/// load → save → load is exact.
pub fn normalise(v: [f64; 3]) -> [f64; 3] {
    let norm = norm3(v);
    if (norm - 1.0).abs() <= 2.0 * f64::EPSILON {
        return v;
    }
    [v[0] / norm, v[1] / norm, v[2] / norm]
}

impl<'de> Deserialize<'de> for Axis {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let v = d.deserialize_seq(ArrayVisitor("[ex, ey, ez]", check_axis))?;
        Ok(Axis {
            unit: normalise(v),
            written_norm: norm3(v),
        })
    }
}

/// Allowed tension `[min, max]`, N.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tension(pub [f64; 2]);

impl<'de> Deserialize<'de> for Tension {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        d.deserialize_seq(ArrayVisitor("[min, max]", |[lo, hi]: [f64; 2]| {
            if lo < 0.0 {
                Err(format!("minimum tension must not be negative (got {lo})"))
            } else if lo > hi {
                Err(format!("minimum tension {lo} exceeds maximum {hi}"))
            } else {
                Ok([lo, hi])
            }
        }))
        .map(Tension)
    }
}

/// The `wires` list: at least two wires with distinct names.
#[derive(Debug)]
pub struct WireList(pub Vec<WireFile>);

impl<'de> Deserialize<'de> for WireList {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = WireList;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("a list of wires")
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<WireList, A::Error> {
                let mut wires: Vec<WireFile> = Vec::new();
                let mut seen: HashMap<String, usize> = HashMap::new();
                while let Some(w) = seq.next_element::<WireFile>()? {
                    if wires.len() == MAX_WIRES {
                        return Err(de::Error::custom(format!(
                            "more than {MAX_WIRES} wires: a robot has at most {MAX_WIRES}"
                        )));
                    }
                    if w.name.0.trim().is_empty() {
                        return Err(de::Error::custom(format!(
                            "wire name must not be empty (wires[{}])",
                            wires.len()
                        )));
                    }
                    if let Some(first) = seen.insert(w.name.0.clone(), wires.len()) {
                        return Err(de::Error::custom(format!(
                            "duplicate wire name `{}` (wires[{first}] and wires[{}])",
                            w.name.0,
                            wires.len()
                        )));
                    }
                    wires.push(w);
                }
                if wires.len() < 2 {
                    return Err(de::Error::custom(format!(
                        "a robot needs at least 2 wires, found {}",
                        wires.len()
                    )));
                }
                Ok(WireList(wires))
            }
        }
        d.deserialize_seq(V)
    }
}
