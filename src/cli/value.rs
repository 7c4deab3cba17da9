//! Typed value parsers for clap: a pose, lists of numbers, the calibration stages and loss.
//! A malformed value is reported by clap, naming the flag, with exit code 2, before any file
//! is read. What depends on the profile (how many wires, their names in `--free`) is checked
//! by the command once the profile is loaded.

use clap::builder::{PossibleValuesParser, TypedValueParser};
use nalgebra::{Vector3, Vector6};

use crate::calib::PoseSigma;
use crate::calib::{Loss, Stage};
use crate::model::Pose;

/// Why a value is malformed; clap prints it after the flag and the value.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ValueError {
    #[error("value {index} `{token}` is not a finite number")]
    NotANumber { index: usize, token: String },
    #[error("expected {expected} numbers \"{shape}\", got {got}")]
    Count {
        expected: usize,
        shape: &'static str,
        got: usize,
    },
    #[error("give two positive numbers \"position_m,orientation_rad\"")]
    PoseSigma,
    #[error("invalid float literal")]
    Float,
    #[error("a number ≥ 0")]
    Negative,
    #[error("{0}")]
    Stages(String),
    #[error(
        "rotation vector [{0}] is more than one turn (2π rad): give it as axis × angle, the angle in radians"
    )]
    Turn(String),
}

/// Numbers separated by spaces and/or commas, e.g. one per wire.
#[derive(Debug, Clone, PartialEq)]
pub struct Numbers(pub Vec<f64>);

pub fn numbers(text: &str) -> Result<Numbers, ValueError> {
    text.split(|c: char| c.is_whitespace() || c == ',')
        .filter(|t| !t.is_empty())
        .enumerate()
        .map(|(i, t)| match t.parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(v),
            _ => Err(ValueError::NotANumber {
                index: i + 1,
                token: t.to_owned(),
            }),
        })
        .collect::<Result<_, _>>()
        .map(Numbers)
}

/// Exactly `N` numbers, laid out as `shape` says.
fn fixed<const N: usize>(text: &str, shape: &'static str) -> Result<[f64; N], ValueError> {
    let Numbers(v) = numbers(text)?;
    v.as_slice().try_into().map_err(|_| ValueError::Count {
        expected: N,
        shape,
        got: v.len(),
    })
}

/// A platform pose "x y z rx ry rz": position in m, rotation vector in rad.
pub fn pose(text: &str) -> Result<Pose, ValueError> {
    let v = fixed::<6>(text, "x y z rx ry rz")?;
    one_turn_at_most([v[3], v[4], v[5]])?;
    Ok(Pose::from_array(v))
}

/// A rotation vector of more than one turn is a mistake (degrees for radians, a stray
/// exponent), and one of 1e155 rad has no rotation at all (its norm overflows).
fn one_turn_at_most(r: [f64; 3]) -> Result<[f64; 3], ValueError> {
    let turn = std::f64::consts::TAU;
    // Each component first, so that the norm cannot overflow.
    if r.iter().any(|x| x.abs() > turn) || Vector3::from(r).norm() > turn {
        return Err(ValueError::Turn(
            r.iter()
                .map(|x| {
                    if x.abs() < 1e6 {
                        format!("{x}")
                    } else {
                        format!("{x:e}")
                    }
                })
                .collect::<Vec<_>>()
                .join(", "),
        ));
    }
    Ok(r)
}

/// A wrench "fx fy fz mx my mz".
pub fn wrench(text: &str) -> Result<Vector6<f64>, ValueError> {
    fixed::<6>(text, "fx fy fz mx my mz").map(|w| Vector6::from_column_slice(&w))
}

/// An orientation "rx ry rz" (rotation vector).
pub fn orientation(text: &str) -> Result<Vector3<f64>, ValueError> {
    fixed::<3>(text, "rx ry rz")
        .and_then(one_turn_at_most)
        .map(Vector3::from)
}

/// 1σ of an external pose measurement, "position_m,orientation_rad", both positive.
pub fn pose_sigma(text: &str) -> Result<PoseSigma, ValueError> {
    match numbers(text)?.0.as_slice() {
        [p, o] => PoseSigma::new(*p, *o).map_err(|_| ValueError::PoseSigma),
        _ => Err(ValueError::PoseSigma),
    }
}

/// A tolerance: a number, zero or more.
pub fn non_negative(text: &str) -> Result<f64, ValueError> {
    let v: f64 = text.parse().map_err(|_| ValueError::Float)?;
    if v.is_finite() && v >= 0.0 {
        Ok(v)
    } else {
        Err(ValueError::Negative)
    }
}

/// The calibration stages to run, in order, e.g. "explicit,pose,loop,joint".
#[derive(Debug, Clone, PartialEq)]
pub struct Stages(pub Vec<Stage>);

pub fn stages(text: &str) -> Result<Stages, ValueError> {
    Stage::parse_list(text)
        .map(Stages)
        .map_err(|e| ValueError::Stages(e.to_string()))
}

/// The robust loss on the readings: none, huber or cauchy (offered to shell completion).
pub fn loss() -> impl TypedValueParser<Value = Loss> {
    PossibleValuesParser::new(["none", "huber", "cauchy"]).try_map(|name| Loss::parse(&name))
}

/// Which noise weights the data: assumed or estimated (offered to shell completion).
pub fn noise() -> impl TypedValueParser<Value = crate::calib::Noise> {
    PossibleValuesParser::new(["assumed", "estimated"])
        .try_map(|name| crate::calib::Noise::parse(&name))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbers_take_spaces_and_commas_and_name_the_bad_one() {
        assert_eq!(numbers("1, 2 3,,4").unwrap().0, vec![1.0, 2.0, 3.0, 4.0]);
        assert_eq!(
            numbers("1 2 nan").unwrap_err().to_string(),
            "value 3 `nan` is not a finite number"
        );
    }

    #[test]
    fn fixed_shapes_say_what_they_expect() {
        assert_eq!(
            pose("1 2 3").unwrap_err().to_string(),
            "expected 6 numbers \"x y z rx ry rz\", got 3"
        );
        assert_eq!(pose("1,2,3,0,0,0").unwrap().to_array()[2], 3.0);
        assert_eq!(orientation("0 0 0.5").unwrap().z, 0.5);
        assert_eq!(wrench("0 0 -9.81 0 0 0").unwrap()[2], -9.81);
        assert_eq!(
            pose_sigma("0.01,0.001").unwrap(),
            PoseSigma::new(0.01, 0.001).unwrap()
        );
        assert_eq!(pose_sigma("0.01"), Err(ValueError::PoseSigma));
        assert!(matches!(pose("0 0 1 1e155 0 0"), Err(ValueError::Turn(_))));
        assert!(matches!(pose("0 0 1 5 5 0"), Err(ValueError::Turn(_))));
        assert!(matches!(orientation("0 0 7"), Err(ValueError::Turn(_))));
        assert!(pose("0 0 1 0.1 -3 0").is_ok());
        assert_eq!(pose_sigma("0.01,-1"), Err(ValueError::PoseSigma));
    }

    #[test]
    fn tolerance_stages_and_loss() {
        assert_eq!(non_negative("1e-5"), Ok(1e-5));
        assert_eq!(non_negative("nan"), Err(ValueError::Negative));
        assert_eq!(non_negative("x"), Err(ValueError::Float));
        assert_eq!(
            stages("joint, pose").unwrap().0,
            vec![Stage::Joint, Stage::Pose]
        );
        assert!(stages("bogus").unwrap_err().to_string().contains("bogus"));
        let cmd = clap::Command::new("t");
        let loss = loss()
            .parse_ref(&cmd, None, std::ffi::OsStr::new("huber"))
            .unwrap();
        assert_eq!(loss, Loss::Huber(Loss::HUBER_SCALE));
    }
}
