//! `--resume JOURNAL`: rebuild the wizard's state from a session journal, so that a session
//! that stopped (or crashed) goes on where it was. Pure: it reads the journal's records.

use crate::calib::Stage;
use crate::model::Sample;
use crate::profile::schema::MAX_NAME_CHARS;
use crate::session::journal::{Entry, JournalContents};

use super::app::{App, AttachPhase, Captured, ExternalSource, Step};
use super::msg::{Effect, JournalAction};
use super::plan::Change;
use super::steps::reconfig::choose_profile;
use super::update::enter_step;

/// What a journal says about the session, in journal order.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct Restored {
    pub changes: Option<Vec<Change>>,
    pub label: Option<String>,
    pub step: Option<Step>,
    pub external: Option<ExternalSource>,
    /// The starting profile chosen, by its source name.
    pub profile: Option<String>,
    /// Samples still standing (a later sample with the same id replaces an earlier one;
    /// discarded ones are gone).
    pub samples: Vec<Sample>,
    /// The calibration stages the operator chose (`wizard.stages`): a resumed session keeps
    /// the choice (and an automatic one stays automatic).
    pub stages: Option<Vec<Stage>>,
    /// The stages the last calibration ran (`wizard.calibrate … stages=`): a replay runs
    /// the same ones.
    pub ran_stages: Option<Vec<Stage>>,
    /// Per sample id: the readings' spread over the dwell and the FK residual, m.
    pub quality: Vec<(String, f64, f64)>,
    /// The profile last exported (`wizard.exported`), unless samples changed after it.
    pub exported: Option<std::path::PathBuf>,
    /// Whether the last push after that export verified (`wizard.pushed ok=`).
    pub pushed: Option<bool>,
}

pub fn read(contents: &JournalContents) -> Restored {
    let mut r = Restored::default();
    for (_, record) in &contents.records {
        match &record.entry {
            Entry::Action { text } => match JournalAction::parse(text) {
                JournalAction::Changes(changes) => r.changes = Some(changes),
                JournalAction::Label(l) if !l.is_empty() => r.label = Some(l),
                JournalAction::Profile(p) if !p.is_empty() => r.profile = Some(p),
                JournalAction::Step(s) => r.step = Some(s),
                JournalAction::External(e) => r.external = Some(e),
                JournalAction::Discard(id) => {
                    r.samples.retain(|s| s.id != id);
                    r.exported = None;
                    r.pushed = None;
                }
                JournalAction::Exported(path) => {
                    r.exported = Some(path);
                    r.pushed = None;
                }
                JournalAction::Pushed { ok } if r.exported.is_some() => r.pushed = Some(ok),
                JournalAction::Stages(stages) => r.stages = Some(stages),
                JournalAction::Captured { id, spread, fk_rms } => {
                    r.quality.retain(|q| q.0 != id);
                    r.quality.push((id, spread, fk_rms));
                }
                JournalAction::Calibrate {
                    stages: Some(stages),
                    ..
                } => r.ran_stages = Some(stages),
                _ => {}
            },
            Entry::Sample { .. } => {
                r.exported = None;
                r.pushed = None;
                if let Some(sample) = record.entry.to_sample() {
                    r.samples.retain(|s| s.id != sample.id);
                    r.samples.push(sample);
                }
            }
            _ => {}
        }
    }
    r
}

/// The journal's verdict, the same for `--resume`, `wirecal replay` and `wirecal calibrate`
/// (which all restore a session through here): a sample with other than `wires` readings,
/// or a calibration record whose pose σ or stages do not parse, makes the journal unusable,
/// with the journal line and the sample named. Nothing is left out quietly.
pub fn check(contents: &JournalContents, wires: usize) -> Result<(), String> {
    for (line, record) in &contents.records {
        match &record.entry {
            Entry::Sample { id, readings, .. } if readings.len() != wires => {
                return Err(format!(
                    "line {line}: sample `{id}` has {} readings but the robot has {wires} wires \
                     (a sample of another robot?)",
                    readings.len()
                ));
            }
            // A sample id names a pose on the wizard's screen and in profiles: no control
            // characters (an escape sequence from an edited journal) and not without end.
            Entry::Sample { id, .. }
                if id.chars().count() > MAX_NAME_CHARS || id.chars().any(char::is_control) =>
            {
                return Err(format!(
                    "line {line}: sample `{}`: a sample id is at most {MAX_NAME_CHARS} characters \
                     without control characters",
                    crate::text::sanitize_for_terminal(
                        &id.chars().take(MAX_NAME_CHARS).collect::<String>()
                    )
                ));
            }
            Entry::Action { text } => {
                if let Some(rest) = text.strip_prefix("wizard.calibrate ") {
                    check_calibrate(rest).map_err(|e| format!("line {line}: `{text}`: {e}"))?;
                }
            }
            _ => {}
        }
    }
    Ok(())
}

/// The fields of a `wizard.calibrate` record that a replay uses: `sigma=P,O` (each a number
/// > 0), `stages=LIST` and `noise=assumed|estimated`.
fn check_calibrate(fields: &str) -> Result<(), String> {
    for word in fields.split_whitespace() {
        if let Some(sigma) = word.strip_prefix("sigma=") {
            let ok = sigma.split_once(',').is_some_and(|(p, o)| {
                [p, o]
                    .iter()
                    .all(|v| v.parse::<f64>().is_ok_and(|x| x.is_finite() && x > 0.0))
            });
            if !ok {
                return Err(format!(
                    "sigma=`{sigma}`: expected two numbers > 0, position (m) and orientation (rad)"
                ));
            }
        } else if let Some(stages) = word.strip_prefix("stages=") {
            Stage::parse_list(stages).map_err(|e| format!("stages=`{stages}`: {e}"))?;
        } else if let Some(noise) = word.strip_prefix("noise=") {
            crate::calib::Noise::parse(noise).map_err(|e| format!("noise=`{noise}`: {e}"))?;
        }
    }
    Ok(())
}

/// Put what the journal holds back into `app` (after [`check`]). Samples of the wrong wire
/// count, which [`check`] refuses, are left out and counted in the notice.
pub fn restore(app: &mut App, r: Restored) -> Vec<Effect> {
    let mut fx = Vec::new();
    if let Some(changes) = r.changes {
        app.reconfig.changes = changes;
    }
    if let Some(label) = r.label {
        app.reconfig.label = label;
    }
    if let Some(e) = r.external {
        app.poses.external = e;
    }
    if r.stages.is_some() {
        app.calib.stages = r.stages;
    }
    // Samples exported (and pushed) before the stop are not "unexported" again.
    let earlier = r.exported.map(|path| (path, r.pushed));
    match r
        .profile
        .and_then(|name| app.profiles.iter().position(|(n, _)| *n == name))
    {
        // choose_profile asks for the plan.
        Some(k) => choose_profile(app, k, &mut fx),
        None => fx.push(app.request_plan()),
    }
    let n = app.wire_count();
    let total = r.samples.len();
    let quality = r.quality;
    app.poses.captured = r
        .samples
        .into_iter()
        .filter(|s| s.readings.len() == n)
        .map(|sample| {
            let planned = sample
                .id
                .strip_prefix('p')
                .and_then(|k| k.parse::<usize>().ok())
                .and_then(|k| k.checked_sub(1));
            let (reading_spread, fk_rms) = quality
                .iter()
                .find(|q| q.0 == sample.id)
                .map(|q| (q.1, q.2))
                .unwrap_or((f64::NAN, f64::NAN));
            Captured {
                sample,
                planned,
                reading_spread,
                fk_rms,
            }
        })
        .collect();
    let step = r.step.unwrap_or(Step::Reconfiguration);
    if step >= Step::Poses {
        // The wires were attached when the session stopped; whether they still hold their
        // tension is for the rig to say: nothing moves until they are re-tensioned (t) and
        // every winch reports holding ([`App::motion_blocker`]).
        app.attach.phase = vec![AttachPhase::Attached; n];
        app.attach.pretensioned = false;
    }
    let resume_at = step.min(Step::Calibration);
    enter_step(app, resume_at, &mut fx);
    app.export.earlier = earlier;
    app.notice = Some(format!(
        "resumed: {} of {total} journaled samples restored, at step {}{}",
        app.poses.captured.len(),
        resume_at.index() + 1,
        if step >= Step::Poses {
            "; t re-tensions the wires before any jog"
        } else {
            ""
        }
    ));
    fx.push(Effect::Journal(JournalAction::Resumed {
        samples: app.poses.captured.len(),
    }));
    fx
}
