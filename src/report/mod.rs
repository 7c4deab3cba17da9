//! The commissioning report: one self-contained HTML file (inline SVG and CSS, no script,
//! nothing fetched) that shows a colleague what a commissioning found — the geometry before
//! and after, the residuals, the parameters with their uncertainty, the fit, the
//! identifiability and what went to the controllers. It prints on A4.
//!
//! A [`Report`] is gathered from a session journal (the calibration is run again as the
//! wizard ran it, so the numbers are the profile's), from a calibrated profile (and, where
//! its `calibration.samples` journal is still there, that journal), or by the wizard's
//! export step from its own state; [`Report::html`] renders it. The output is well-formed
//! XML as well as HTML, so that tests can parse it without a browser.

mod html;
pub mod svg;

use std::path::Path;

use crate::calib::output::{Provenance, calibrated_profile, sha256_hex};
use crate::calib::{Estimate, Solution, cramer_rao, solve};
use crate::profile::Profile;
use crate::session::journal::{JOURNAL_LIMIT, read_journal};
use crate::wizard::headless::{journal_calibration, recorded};

/// Everything a report shows.
#[derive(Debug, Clone)]
pub struct Report {
    /// The calibrated profile: its numbers are the report's.
    pub calibrated: Profile,
    /// The profile the calibration started from, when known.
    pub nominal: Option<Profile>,
    /// The full calibration result (per-pose residuals, identifiability, fit), when the
    /// session is at hand; a profile alone keeps only its per-stage residuals and 1σ.
    pub solution: Option<Solution>,
    /// Predicted 1σ per free parameter (Cramér–Rao at the nominal geometry for the poses),
    /// in the order of the last stage's parameters.
    pub predicted: Option<Vec<Option<f64>>>,
    /// Reading residuals `model − reading` at the estimate, m: per sample used (in the order
    /// of the solution's `used`) and wire.
    pub residuals: Option<Vec<Vec<f64>>>,
    /// `--previous`: its path and the profile.
    pub previous: Option<(String, Profile)>,
    /// What the report was made from (a path, or "wizard session").
    pub source: String,
    pub session_sha256: Option<String>,
    /// When the profile was made (UTC), as its provenance says.
    pub date: Option<String>,
    /// What went to the controllers: one line per fact.
    pub export: Vec<String>,
    /// What the report could not show, and why.
    pub notes: Vec<String>,
}

/// Escape text for HTML and XML alike.
pub fn esc(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            // Control characters are not allowed in XML: shown, not passed on.
            c if c.is_control() && c != '\n' && c != '\t' => out.push('\u{fffd}'),
            c => out.push(c),
        }
    }
    out
}

impl Report {
    /// The report of a session journal: its calibration run again exactly as the wizard
    /// (and `wirecal replay`) ran it.
    pub fn from_journal(path: &Path) -> Result<Report, String> {
        let bytes = crate::fsutil::read_regular(path, JOURNAL_LIMIT)
            .map_err(|e| format!("{}: {e}", path.display()))?;
        let contents = read_journal(path).map_err(|e| e.to_string())?;
        let rec = recorded(&contents);
        if rec.sigma.is_none() {
            return Err(format!(
                "{}: the session never calibrated (no `wizard.calibrate` record): nothing to report",
                path.display()
            ));
        }
        let (nominal, problem, options) = journal_calibration(&contents, None, None, None)
            .map_err(|e| format!("{}: {e}", path.display()))?;
        let solution = solve(&problem, &options, &mut |_| {})
            .map_err(|e| format!("{}: calibration failed: {e}", path.display()))?;
        let provenance = Provenance {
            samples: path.display().to_string(),
            samples_sha256: sha256_hex(&bytes),
        };
        let label = recorded_label(&contents).unwrap_or_else(|| "calibrated".into());
        let calibrated =
            calibrated_profile(&nominal, &problem.layout, &solution, &provenance, &label);
        let predicted = predicted(&problem, &nominal, &solution);
        let residuals = residuals_of(&problem, &solution);
        let mut export = Vec::new();
        match &rec.exported {
            Some(p) => export.push(format!("profile written: {p}")),
            None => export.push("no profile written in this session".into()),
        }
        export.extend(pushes(&contents));
        Ok(Report {
            date: exported_date(rec.exported.as_deref()).or_else(|| session_start(&contents)),
            calibrated,
            nominal: Some(nominal),
            solution: Some(solution),
            predicted,
            residuals,
            previous: None,
            source: path.display().to_string(),
            session_sha256: Some(rec.session_sha256.unwrap_or(provenance.samples_sha256)),
            export,
            notes: Vec::new(),
        })
    }

    /// The report of a calibrated profile. Where its `calibration.samples` is a session
    /// journal that is still readable, the session's details (nominal, per-pose residuals,
    /// identifiability) come from it — if its calibration gives this profile's geometry;
    /// otherwise the report shows what the profile holds.
    pub fn from_profile(path: &Path) -> Result<Report, String> {
        let calibrated = Profile::load(path).map_err(|e| e.to_string())?;
        let Some(cal) = &calibrated.calibration else {
            return Err(format!(
                "{}: not a calibrated profile (no `calibration:` section): report a session journal instead",
                path.display()
            ));
        };
        let mut notes = Vec::new();
        let journal = Path::new(&cal.samples);
        let from_session = if journal.is_file() {
            match Report::from_journal(journal) {
                Ok(r) if same_geometry(&r.calibrated, &calibrated) => Some(r),
                Ok(_) => {
                    notes.push(format!(
                        "the session {} calibrates to a different geometry than this profile: its details are left out",
                        cal.samples
                    ));
                    None
                }
                Err(e) => {
                    notes.push(format!("the session's details are left out: {e}"));
                    None
                }
            }
        } else {
            notes.push(format!(
                "the samples ({}) are not at hand: the nominal, the per-pose residuals and the identifiability are left out",
                cal.samples
            ));
            None
        };
        let date = calibrated.provenance.as_ref().map(|p| p.created.clone());
        Ok(match from_session {
            Some(r) => Report {
                calibrated,
                source: path.display().to_string(),
                date,
                ..r
            },
            None => Report {
                session_sha256: calibrated
                    .provenance
                    .as_ref()
                    .and_then(|p| p.session_sha256.clone()),
                calibrated,
                nominal: None,
                solution: None,
                predicted: None,
                residuals: None,
                previous: None,
                source: path.display().to_string(),
                date,
                export: Vec::new(),
                notes,
            },
        })
    }

    /// A report from a session journal (JSON Lines) or a profile (YAML), by content.
    pub fn from_path(path: &Path) -> Result<Report, String> {
        use std::io::Read as _;
        // The first bytes tell a journal from a profile; a journal can be large, so only
        // they are read here (and never from a FIFO or a device, which could block).
        let meta = std::fs::metadata(path).map_err(|e| format!("{}: {e}", path.display()))?;
        if !meta.is_file() {
            return Err(format!("{}: not a regular file", path.display()));
        }
        let mut head = Vec::with_capacity(4096);
        std::fs::File::open(path)
            .and_then(|f| f.take(4096).read_to_end(&mut head))
            .map_err(|e| format!("{}: {e}", path.display()))?;
        let first = head.iter().find(|b| !b.is_ascii_whitespace());
        if first == Some(&b'{') {
            Report::from_journal(path)
        } else {
            Report::from_profile(path)
        }
    }

    /// The wizard's report at export: its own nominal, calibration and plan.
    pub fn from_wizard(
        calibrated: Profile,
        nominal: Profile,
        solution: Solution,
        predicted: Option<Vec<Option<f64>>>,
        residuals: Option<Vec<Vec<f64>>>,
        export: Vec<String>,
    ) -> Report {
        Report {
            date: calibrated.provenance.as_ref().map(|p| p.created.clone()),
            session_sha256: calibrated
                .provenance
                .as_ref()
                .and_then(|p| p.session_sha256.clone()),
            calibrated,
            nominal: Some(nominal),
            solution: Some(solution),
            predicted,
            residuals,
            previous: None,
            source: "wizard session".into(),
            export,
            notes: Vec::new(),
        }
    }

    /// Compare against an earlier profile of the robot (`--previous`).
    pub fn with_previous(mut self, path: &Path) -> Result<Report, String> {
        let p = Profile::load(path).map_err(|e| e.to_string())?;
        self.previous = Some((path.display().to_string(), p));
        Ok(self)
    }

    /// The report as one HTML document.
    pub fn html(&self) -> String {
        html::render(self)
    }
}

/// The label the session gave the reconfiguration (its last `wizard.label`).
fn recorded_label(contents: &crate::session::journal::JournalContents) -> Option<String> {
    use crate::session::journal::Entry;
    use crate::wizard::msg::JournalAction;
    contents
        .records
        .iter()
        .rev()
        .filter_map(|(_, r)| match &r.entry {
            Entry::Action { text } => match JournalAction::parse(text) {
                JournalAction::Label(l) => Some(l),
                _ => None,
            },
            _ => None,
        })
        .next()
}

/// The pushes to the controllers the journal records.
fn pushes(contents: &crate::session::journal::JournalContents) -> Vec<String> {
    use crate::session::journal::Entry;
    use crate::wizard::msg::JournalAction;
    let out: Vec<String> = contents
        .records
        .iter()
        .filter_map(|(_, r)| match &r.entry {
            Entry::Action { text } => match JournalAction::parse(text) {
                JournalAction::Pushed { ok: true } => Some(format!(
                    "pushed to the controllers at t = {:.1} s: written, saved and read back equal (verified)",
                    r.t
                )),
                JournalAction::Pushed { ok: false } => Some(format!(
                    "push to the controllers at t = {:.1} s FAILED: the controllers keep what they held",
                    r.t
                )),
                _ => None,
            },
            _ => None,
        })
        .collect();
    if out.is_empty() {
        vec!["not pushed to the controllers in this session".into()]
    } else {
        out
    }
}

/// When the session started (its journal's first `session` record), UTC.
fn session_start(contents: &crate::session::journal::JournalContents) -> Option<String> {
    use crate::session::journal::Entry;
    contents.records.iter().find_map(|(_, r)| match &r.entry {
        Entry::Session { unix_time, .. } if unix_time.is_finite() && *unix_time >= 0.0 => {
            let t = std::time::UNIX_EPOCH + std::time::Duration::from_secs_f64(*unix_time);
            Some(format!(
                "{} (the session's start)",
                crate::profile::store::utc_stamp(t).1
            ))
        }
        _ => None,
    })
}

/// The creation time of the profile the session wrote: its provenance if it is still
/// there, else the UTC stamp the profile store put in its name.
fn exported_date(exported: Option<&str>) -> Option<String> {
    let path = Path::new(exported?);
    if let Ok(p) = Profile::load(path) {
        return p.provenance.map(|v| v.created);
    }
    let name = path.file_name()?.to_str()?;
    let stamp = name.get(..16)?;
    let b = stamp.as_bytes();
    let digits = |r: std::ops::Range<usize>| b[r].iter().all(u8::is_ascii_digit);
    (digits(0..8) && b[8] == b'T' && digits(9..15) && b[15] == b'Z').then(|| {
        format!(
            "{}-{}-{}T{}:{}:{}Z (from the profile's file name)",
            &stamp[..4],
            &stamp[4..6],
            &stamp[6..8],
            &stamp[9..11],
            &stamp[11..13],
            &stamp[13..15]
        )
    })
}

/// The Cramér–Rao 1σ at the nominal geometry for the poses the calibration found: what a
/// plan of these poses predicts.
fn predicted(
    problem: &crate::calib::Problem,
    nominal: &Profile,
    solution: &Solution,
) -> Option<Vec<Option<f64>>> {
    if solution.estimate.poses.len() != problem.samples.len() {
        return None;
    }
    let truth = Estimate {
        robot: nominal.robot.clone(),
        poses: solution.estimate.poses.clone(),
    };
    cramer_rao(problem, &truth).ok()
}

/// The reading residuals of the problem's samples at the solution's estimate, m (`None`
/// when the two do not line up sample for sample, or a pose is singular).
pub fn residuals_of(problem: &crate::calib::Problem, solution: &Solution) -> Option<Vec<Vec<f64>>> {
    if solution.estimate.poses.len() != problem.samples.len() {
        return None;
    }
    crate::calib::problem::residuals(problem, &solution.estimate).ok()
}

fn same_geometry(a: &Profile, b: &Profile) -> bool {
    a.robot.wires.len() == b.robot.wires.len()
        && a.robot.wires.iter().zip(&b.robot.wires).all(|(x, y)| {
            (x.anchor - y.anchor).norm() < 1e-9
                && (x.attachment - y.attachment).norm() < 1e-9
                && (x.offset - y.offset).abs() < 1e-9
                && (x.radius - y.radius).abs() < 1e-9
        })
}

/// Where the report of a profile written at `profile` goes: beside it, `.html`.
pub fn beside(profile: &Path) -> std::path::PathBuf {
    profile.with_extension("html")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_date_comes_from_the_store_stamp_when_the_profile_is_gone() {
        assert_eq!(
            exported_date(Some("/nowhere/20261214T023833Z-lab-moved.yaml")).as_deref(),
            Some("2026-12-14T02:38:33Z (from the profile's file name)")
        );
        assert_eq!(exported_date(Some("/nowhere/lab.yaml")), None);
        assert_eq!(exported_date(None), None);
    }

    #[test]
    fn escapes_markup_and_control_characters() {
        assert_eq!(
            esc("<a href=\"x\">&'\u{1b}"),
            "&lt;a href=&quot;x&quot;&gt;&amp;&#39;\u{fffd}"
        );
    }
}
