//! Calibration samples from and to CSV (for data collected by other means, and fixtures),
//! and the screening of samples from the session journal. The samples themselves are plain
//! data in [`crate::model::sample`].
//!
//! CSV: one header row, then one row per held pose. Columns: `pose` (an id), `x,y,z,rx,ry,rz`
//! (external pose, m and rotation vector in rad; all six empty where there is none),
//! `s1…sN` (readings in profile wire order, m), optionally `t1…tN` (tensions, N) and
//! `sigma_p,sigma_o` (1σ of the row's external pose, m and rad), in any order. Fields may be
//! quoted (RFC 4180). Blank lines and lines starting with `#` are skipped.

use crate::model::Pose;
use crate::model::sample::{Excluded, ExternalPose, Sample, SampleSet};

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

/// The 1-based line a record starts on. The reader's position is where it began looking for
/// the record: before the blank lines and `#` comments it skipped on the way.
fn record_line(text: &str, position: Option<&csv::Position>) -> usize {
    let Some(p) = position else { return 1 };
    let mut line = usize::try_from(p.line()).unwrap_or(usize::MAX);
    let mut rest = usize::try_from(p.byte())
        .ok()
        .and_then(|b| text.get(b..))
        .unwrap_or("");
    loop {
        let skipped = match rest.as_bytes().first() {
            Some(b'\n') => 1,
            Some(b'\r') => {
                rest = &rest[1..];
                continue;
            }
            Some(b'#') => match rest.find('\n') {
                Some(end) => end + 1,
                None => break,
            },
            _ => break,
        };
        rest = &rest[skipped..];
        line += 1;
    }
    line
}

/// The most rows a samples file may hold: a session holds tens to hundreds of poses, and
/// every row adds a pose to the calibration's unknowns.
pub const MAX_ROWS: usize = 100_000;

/// Read samples from CSV text for a robot with `wires` wires. Fields may be quoted (`"a,b"`);
/// every error names the line it is on. A leading UTF-8 byte-order mark (as spreadsheets
/// write) is skipped.
pub fn read_csv(text: &str, source_name: &str, wires: usize) -> Result<SampleSet, SampleError> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let err = |line: usize, message: String| SampleError {
        source_name: source_name.to_owned(),
        line,
        message,
    };
    let mut reader = csv::ReaderBuilder::new()
        .has_headers(false)
        .flexible(true)
        .comment(Some(b'#'))
        .from_reader(text.as_bytes());
    let mut lines = reader
        .records()
        .map(|r| match r {
            Ok(record) => Ok((record_line(text, record.position()), record)),
            Err(e) => Err(err(record_line(text, e.position()), e.to_string())),
        })
        // Blank lines, and comments after white space, are skipped too.
        .filter(|r| {
            r.as_ref().map_or(true, |(_, record)| {
                let first = record.get(0).unwrap_or("").trim_start();
                let blank = record.len() == 1 && first.is_empty();
                !(blank || first.starts_with('#'))
            })
        });
    let Some(first) = lines.next() else {
        return Err(err(1, "no header row".into()));
    };
    let (header_line, header) = first?;
    let header: Vec<&str> = header.iter().map(str::trim).collect();
    let layout = layout(&header, wires).map_err(|m| err(header_line, m))?;

    let mut set = SampleSet::default();
    let mut ids = std::collections::HashSet::new();
    for (count, row) in lines.enumerate() {
        let (line, row) = row?;
        if count == MAX_ROWS {
            return Err(err(
                line,
                format!(
                    "more than {MAX_ROWS} samples: a samples file holds at most {MAX_ROWS} rows"
                ),
            ));
        }
        let fields: Vec<&str> = row.iter().collect();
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

/// Write samples as CSV (the format [`read_csv`] reads), with full round-trip precision; a
/// field that needs it (an id with a comma) is quoted.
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
    let mut out = csv::WriterBuilder::new()
        .terminator(csv::Terminator::Any(b'\n'))
        .from_writer(Vec::new());
    let _ = out.write_record(&header);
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
        let _ = out.write_record(&row);
    }
    // Writing into memory cannot fail, and every field is valid UTF-8.
    String::from_utf8(out.into_inner().unwrap_or_default()).unwrap_or_default()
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

#[cfg(test)]
mod tests {
    use super::*;

    const HEADER: &str = "pose,x,y,z,rx,ry,rz,s1,s2";

    #[test]
    fn a_quoted_field_may_hold_commas_and_quotes_and_round_trips() {
        let text = format!(
            "{HEADER}\n\"p1, after \"\"the\"\" fix\",,,,,,,\"1.5\",2.5\n# a comment\n\n  \np2,,,,,,,3,4\n"
        );
        let set = read_csv(&text, "s.csv", 2).unwrap();
        let ids: Vec<&str> = set.samples.iter().map(|s| s.id.as_str()).collect();
        assert_eq!(ids, ["p1, after \"the\" fix", "p2"]);
        assert_eq!(set.samples[0].readings, [1.5, 2.5]);
        assert_eq!(set.samples[1].readings, [3.0, 4.0]);
        let written = write_csv(&set.samples, 2);
        assert!(
            written.contains("\"p1, after \"\"the\"\" fix\""),
            "{written}"
        );
        assert_eq!(read_csv(&written, "s.csv", 2).unwrap(), set);
    }

    #[test]
    fn columns_may_come_in_any_order() {
        let text = "s2, sigma_o ,pose,rz,ry,rx,z,y,x,s1,sigma_p\n\
                    2.5,0.002,p1,0.3,0.2,0.1,1.2,0.5,-0.5,1.5,0.001\n";
        let set = read_csv(text, "s.csv", 2).unwrap();
        let s = &set.samples[0];
        assert_eq!(s.id, "p1");
        assert_eq!(s.readings, [1.5, 2.5]);
        let e = s.external.as_ref().unwrap();
        assert_eq!(e.pose.position.as_slice(), [-0.5, 0.5, 1.2]);
        let r = e.pose.to_array();
        for (got, want) in r[3..].iter().zip([0.1, 0.2, 0.3]) {
            assert!((got - want).abs() < 1e-15, "{r:?}");
        }
        assert_eq!(e.sigma_position, Some(0.001));
        assert_eq!(e.sigma_orientation, Some(0.002));
    }

    #[test]
    fn a_byte_order_mark_is_skipped() {
        let text = format!("\u{feff}{HEADER}\np1,,,,,,,1.5,2.5\n");
        let set = read_csv(&text, "s.csv", 2).unwrap();
        assert_eq!(set.samples.len(), 1);
        assert_eq!(set.samples[0].id, "p1");
    }

    #[test]
    fn more_rows_than_the_limit_are_refused_naming_it() {
        let mut text = format!("{HEADER}\n");
        for k in 0..=MAX_ROWS {
            text.push_str(&format!("p{k},,,,,,,1.5,2.5\n"));
        }
        let e = read_csv(&text, "s.csv", 2).unwrap_err().to_string();
        assert!(e.contains("at most 100000 rows"), "{e}");
        assert!(e.starts_with(&format!("s.csv:{}:", MAX_ROWS + 2)), "{e}");
    }

    #[test]
    fn errors_name_the_line_after_comments_blank_lines_and_quoted_line_breaks() {
        let text = format!("# samples\n\n{HEADER}\n\"p1\nsecond line\",,,,,,,1,2\np2,,,,,,,1,x\n");
        let err = read_csv(&text, "s.csv", 2).unwrap_err();
        assert_eq!(err.to_string(), "s.csv:6: column `s2`: `x` is not a number");
        let text = format!("{HEADER}\np1,,,,,,,1,2\n# note\n\n# more\np1,,,,,,,1,2\n");
        let err = read_csv(&text, "s.csv", 2).unwrap_err();
        assert_eq!(err.to_string(), "s.csv:6: duplicate pose id `p1`");
        let err = read_csv(&format!("\n{HEADER},s3\n"), "s.csv", 2).unwrap_err();
        assert_eq!(
            err.to_string(),
            "s.csv:2: 3 reading columns (s1…) but the profile has 2 wires"
        );
    }
}
