//! Calibration samples from and to CSV (for data collected by other means, and fixtures),
//! and the screening of samples from the session journal. The samples themselves are plain
//! data in [`crate::model::sample`].
//!
//! CSV: one header row, then one row per held pose. Columns: `pose` (an id), `x,y,z,rx,ry,rz`
//! (external pose, m and rotation vector in rad; all six empty where there is none),
//! `s1…sN` (readings in profile wire order, m), optionally `t1…tN` (tensions, N) and
//! `sigma_p,sigma_o` (1σ of the row's external pose, m and rad). Blank lines and lines
//! starting with `#` are skipped.

use std::fmt::Write as _;

use crate::model::Pose;
pub use crate::model::sample::{Excluded, ExternalPose, Sample, SampleSet}; // TEMP(house): old path, removed after the merge

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{source_name}:{line}: {message}")]
pub struct SampleError {
    pub source_name: String,
    pub line: usize,
    pub message: String,
}

const POSE_COLUMNS: [&str; 6] = ["x", "y", "z", "rx", "ry", "rz"];

/// Where each column of the header goes.
struct Layout {
    pose: usize,
    external: [usize; 6],
    readings: Vec<usize>,
    tensions: Option<Vec<usize>>,
    sigma_p: Option<usize>,
    sigma_o: Option<usize>,
    width: usize,
}

fn layout(header: &[&str], wires: usize) -> Result<Layout, String> {
    let find = |name: &str| header.iter().position(|h| *h == name);
    let mut known = vec![false; header.len()];
    let mut take = |name: &str| -> Option<usize> {
        let i = find(name)?;
        known[i] = true;
        Some(i)
    };
    let pose = take("pose").ok_or("missing column `pose`")?;
    let mut external = [0; 6];
    for (k, name) in POSE_COLUMNS.iter().enumerate() {
        external[k] = take(name).ok_or_else(|| format!("missing column `{name}`"))?;
    }
    let series = |prefix: &str, header: &[&str]| {
        header
            .iter()
            .filter(|h| {
                h.strip_prefix(prefix)
                    .is_some_and(|n| !n.is_empty() && n.chars().all(|c| c.is_ascii_digit()))
            })
            .count()
    };
    let readings_given = series("s", header);
    if readings_given != wires {
        return Err(format!(
            "{readings_given} reading columns (s1…) but the profile has {wires} wires"
        ));
    }
    let mut readings = Vec::with_capacity(wires);
    for i in 1..=wires {
        readings.push(take(&format!("s{i}")).ok_or_else(|| format!("missing column `s{i}`"))?);
    }
    let tensions_given = series("t", header);
    let tensions = match tensions_given {
        0 => None,
        n if n == wires => {
            let mut t = Vec::with_capacity(wires);
            for i in 1..=wires {
                t.push(take(&format!("t{i}")).ok_or_else(|| format!("missing column `t{i}`"))?);
            }
            Some(t)
        }
        n => {
            return Err(format!(
                "{n} tension columns (t1…) but the profile has {wires} wires: give all or none"
            ));
        }
    };
    let sigma_p = take("sigma_p");
    let sigma_o = take("sigma_o");
    if let Some(i) = known.iter().position(|k| !k) {
        return Err(format!("unknown column `{}`", header[i]));
    }
    Ok(Layout {
        pose,
        external,
        readings,
        tensions,
        sigma_p,
        sigma_o,
        width: header.len(),
    })
}

/// A number field: `Ok(None)` when empty; NaN is reported as a missing value by the caller.
fn number(field: &str, column: &str) -> Result<Option<f64>, String> {
    let f = field.trim();
    if f.is_empty() {
        return Ok(None);
    }
    f.parse::<f64>()
        .map(Some)
        .map_err(|_| format!("column `{column}`: `{f}` is not a number"))
}

/// Read samples from CSV text for a robot with `wires` wires.
pub fn read_csv(text: &str, source_name: &str, wires: usize) -> Result<SampleSet, SampleError> {
    let err = |line: usize, message: String| SampleError {
        source_name: source_name.to_owned(),
        line,
        message,
    };
    let mut lines = text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim_end_matches('\r')))
        .filter(|(_, l)| !l.trim().is_empty() && !l.trim_start().starts_with('#'));
    let Some((header_line, header)) = lines.next() else {
        return Err(err(1, "no header row".into()));
    };
    let header: Vec<&str> = header.split(',').map(str::trim).collect();
    let layout = layout(&header, wires).map_err(|m| err(header_line, m))?;

    let mut set = SampleSet::default();
    let mut ids = std::collections::HashSet::new();
    for (line, row) in lines {
        let fields: Vec<&str> = row.split(',').collect();
        if fields.len() != layout.width {
            return Err(err(
                line,
                format!(
                    "{} fields, but the header has {}",
                    fields.len(),
                    layout.width
                ),
            ));
        }
        let id = fields[layout.pose].trim().to_owned();
        if id.is_empty() {
            return Err(err(line, "column `pose`: empty id".into()));
        }
        if !ids.insert(id.clone()) {
            return Err(err(line, format!("duplicate pose id `{id}`")));
        }
        let get = |col: usize| number(fields[col], header[col]).map_err(|m| err(line, m));

        let mut external = [None; 6];
        for (k, &col) in layout.external.iter().enumerate() {
            external[k] = get(col)?;
        }
        let given = external.iter().filter(|v| v.is_some()).count();
        let external = match given {
            0 => None,
            6 => {
                let v = external.map(|x| x.unwrap_or(0.0));
                if v.iter().any(|x| !x.is_finite()) {
                    return Err(err(line, "external pose: not a finite number".into()));
                }
                let sigma = |col: Option<usize>| -> Result<Option<f64>, SampleError> {
                    match col {
                        None => Ok(None),
                        Some(c) => match get(c)? {
                            Some(s) if s > 0.0 && s.is_finite() => Ok(Some(s)),
                            Some(s) => Err(err(
                                line,
                                format!("column `{}`: must be positive, got {s}", header[c]),
                            )),
                            None => Ok(None),
                        },
                    }
                };
                Some(ExternalPose {
                    pose: Pose::from_array(v),
                    sigma_position: sigma(layout.sigma_p)?,
                    sigma_orientation: sigma(layout.sigma_o)?,
                })
            }
            _ => {
                return Err(err(
                    line,
                    format!(
                        "external pose: {given} of x,y,z,rx,ry,rz given; give all six or leave all empty"
                    ),
                ));
            }
        };

        let mut readings = Vec::with_capacity(wires);
        let mut missing = None;
        for (i, &col) in layout.readings.iter().enumerate() {
            match get(col)? {
                Some(v) if v.is_finite() => readings.push(v),
                _ => {
                    missing.get_or_insert(i + 1);
                    readings.push(f64::NAN);
                }
            }
        }
        if let Some(i) = missing {
            set.excluded.push(Excluded {
                id,
                reason: format!("line {line}: reading s{i} is missing or not a number"),
            });
            continue;
        }
        let tensions = match &layout.tensions {
            None => None,
            Some(cols) => {
                let mut t = Vec::with_capacity(wires);
                for &col in cols {
                    match get(col)? {
                        Some(v) if v.is_finite() => t.push(v),
                        _ => {
                            return Err(err(
                                line,
                                format!(
                                    "column `{}`: tension missing or not a number",
                                    header[col]
                                ),
                            ));
                        }
                    }
                }
                Some(t)
            }
        };
        set.samples.push(Sample {
            id,
            readings,
            tensions,
            external,
        });
    }
    Ok(set)
}

/// Write samples as CSV (the format [`read_csv`] reads), with full round-trip precision.
pub fn write_csv(samples: &[Sample], wires: usize) -> String {
    let with_tensions = samples.iter().any(|s| s.tensions.is_some());
    let with_sigma = samples.iter().any(|s| {
        s.external
            .as_ref()
            .is_some_and(|e| e.sigma_position.is_some() || e.sigma_orientation.is_some())
    });
    let mut header: Vec<String> = vec!["pose".into()];
    header.extend(POSE_COLUMNS.iter().map(|s| s.to_string()));
    header.extend((1..=wires).map(|i| format!("s{i}")));
    if with_tensions {
        header.extend((1..=wires).map(|i| format!("t{i}")));
    }
    if with_sigma {
        header.push("sigma_p".into());
        header.push("sigma_o".into());
    }
    let mut out = header.join(",");
    out.push('\n');
    let opt = |v: Option<f64>| v.map(|x| format!("{x:?}")).unwrap_or_default();
    for s in samples {
        let mut row = vec![s.id.clone()];
        match &s.external {
            Some(e) => row.extend(e.pose.to_array().iter().map(|v| format!("{v:?}"))),
            None => row.extend(std::iter::repeat_n(String::new(), 6)),
        }
        row.extend(s.readings.iter().map(|v| format!("{v:?}")));
        if with_tensions {
            match &s.tensions {
                Some(t) => row.extend(t.iter().map(|v| format!("{v:?}"))),
                None => row.extend(std::iter::repeat_n(String::new(), wires)),
            }
        }
        if with_sigma {
            let e = s.external.as_ref();
            row.push(opt(e.and_then(|e| e.sigma_position)));
            row.push(opt(e.and_then(|e| e.sigma_orientation)));
        }
        let _ = writeln!(out, "{}", row.join(","));
    }
    out
}

/// Screen samples that came from elsewhere than CSV (the session journal): a sample captured
/// again under the same id replaces the earlier one (a redo), a sample with a missing or
/// non-finite reading is excluded with the reason, and one with the wrong number of readings
/// is an error (the journal belongs to another robot).
pub fn screen(samples: Vec<Sample>, wires: usize) -> Result<SampleSet, String> {
    let mut set = SampleSet::default();
    for s in samples {
        if s.readings.len() != wires {
            return Err(format!(
                "sample {} has {} readings, but the profile has {wires} wires",
                s.id,
                s.readings.len()
            ));
        }
        set.samples.retain(|t| t.id != s.id);
        set.excluded.retain(|e| e.id != s.id);
        if let Some(i) = s.readings.iter().position(|r| !r.is_finite()) {
            set.excluded.push(Excluded {
                id: s.id,
                reason: format!("reading s{} is missing or not a number", i + 1),
            });
        } else {
            set.samples.push(s);
        }
    }
    Ok(set)
}
