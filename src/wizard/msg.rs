//! What goes into the wizard ([`Msg`]), what comes out ([`Effect`]), and the operator
//! actions and wizard decisions it journals ([`JournalAction`]): one type that the journal
//! writer displays and that `--resume`, `wirecal replay` and the headless driver parse back.

use std::fmt;
use std::path::PathBuf;
use std::str::FromStr;

use crossterm::event::KeyEvent;

use crate::calib::Options;
use crate::calib::report::{IterationReport, StageReport};
use crate::calib::{Problem, Solution, Stage};
use crate::export::PushPlan;
use crate::link::LinkEvent;
use crate::link::protocol::Message;
use crate::model::Sample;
use crate::profile::Profile;

use super::app::{ExternalSource, PLACEMENT_COLUMNS, Step};
use super::motion::{HoldReply, HoldRequest, JogReply, JogRequest};
use super::plan::{Change, Plan, PlanRequest};
use super::steps::Action;

/// Everything that can happen to the wizard.
#[derive(Debug)]
pub enum Msg {
    Key(KeyEvent),
    /// What a key would do, without the key (the script runner).
    Action(Action),
    /// The clock: wizard time now, s.
    Tick(f64),
    Link(LinkEvent),
    /// Progress of calibration worker `job`.
    Calib {
        job: u64,
        event: CalibMsg,
    },
    /// The profile was written (its path), or why not.
    Exported(Result<PathBuf, String>),
    /// What a push would change on each controller (read from them), or why it is refused.
    PushPlanned(Result<Box<PushPlan>, Vec<String>>),
    /// The commissioning report was written (its path), or why not.
    Reported(Result<PathBuf, String>),
    /// The push to the controllers finished: one line per winch, and whether all verified.
    Pushed {
        lines: Vec<String>,
        ok: bool,
    },
    /// Each winch's `speed.max` (m/s), as far as it answered.
    WinchLimits(Vec<Option<f64>>),
    /// The pose plan of request `job`.
    Planned {
        job: u64,
        result: Result<Box<Plan>, String>,
    },
    /// The way of a jog, checked on a worker ([`Effect::CheckJog`]).
    JogChecked(JogReply),
    /// The tensions of a hold, solved on a worker ([`Effect::SolveHold`]).
    HoldSolved(HoldReply),
}

/// What the export step's report is made of: the written profile (read back, with the
/// provenance the store gave it) and the session's own calibration.
#[derive(Debug, Clone)]
pub struct ReportRequest {
    pub profile: PathBuf,
    pub nominal: Profile,
    pub solution: Solution,
    /// The plan's predicted 1σ, in layout order.
    pub predicted: Option<Vec<Option<f64>>>,
    /// Reading residuals per sample used and wire, m.
    pub residuals: Option<Vec<Vec<f64>>>,
    pub export: Vec<String>,
}

impl ReportRequest {
    /// Read the profile back and write its report beside it.
    pub fn write(self) -> Result<PathBuf, String> {
        let calibrated = Profile::load(&self.profile).map_err(|e| e.to_string())?;
        let report = crate::report::Report::from_wizard(
            calibrated,
            self.nominal,
            self.solution,
            self.predicted,
            self.residuals,
            self.export,
        );
        let out = crate::report::beside(&self.profile);
        crate::fsutil::write_atomic(&out, report.html().as_bytes())
            .map_err(|e| format!("{}: {e}", out.display()))?;
        Ok(out)
    }
}

/// What the calibration worker reports.
#[derive(Debug)]
pub enum CalibMsg {
    StageStarted(Stage),
    Iteration(Stage, IterationReport),
    StageFinished(StageReport),
    Done(Result<Box<Solution>, String>),
}

/// What the wizard asks the outside world to do.
#[derive(Debug, Clone)]
pub enum Effect {
    /// Stop every winch at once.
    Estop,
    /// Ask the `n` winches their speed limit; answered with [`Msg::WinchLimits`].
    QueryWinchLimits(usize),
    /// Clear every latched fault on every winch.
    ClearFaults,
    /// Command a mode (one of the mode messages) on wire `wire` (0-based).
    Mode {
        wire: usize,
        mode: Message,
    },
    /// Position setpoints (readings, m) for every wire, in wire order.
    Positions(Vec<f64>),
    /// The simulated operator pulls cable out of a winch by hand.
    SimPull {
        wire: usize,
        metres: f64,
    },
    /// The simulated operator hooks a wire onto the platform.
    SimAttach {
        wire: usize,
    },
    /// Journal an operator action or a wizard decision.
    Journal(JournalAction),
    /// Journal a captured sample (flushed to disk).
    JournalSample(Sample),
    StartCalibration {
        job: u64,
        problem: Box<Problem>,
        options: Options,
    },
    /// Store the profile as `<dir>/<robot>/<UTC time>-<label>.yaml` (the profile store:
    /// never over an earlier one), with the session journal's hash as provenance.
    WriteProfile {
        profile: Box<Profile>,
        dir: PathBuf,
        journal: Option<PathBuf>,
    },
    /// Write the commissioning report beside the written profile (`.html`); answer with
    /// [`Msg::Reported`].
    WriteReport(Box<ReportRequest>),
    /// Read the winch controllers and what pushing the profile would change on each; answer
    /// with [`Msg::PushPlanned`].
    PlanPush(Box<Profile>),
    /// Carry out a push the operator confirmed (backup, write, verify).
    Push(Box<PushPlan>),
    /// Plan the poses on a worker thread; answer with [`Msg::Planned`].
    Plan(Box<PlanRequest>),
    /// Check a jog's target and way (and find a way round) on a worker thread; answer with
    /// [`Msg::JogChecked`].
    CheckJog(Box<JogRequest>),
    /// Solve the tensions of a hold on a worker thread; answer with [`Msg::HoldSolved`].
    SolveHold(Box<HoldRequest>),
    Quit,
}

/// Journal verbs that `wirecal replay` needs (written by the runtime at the session start).
pub const NOMINAL_ACTION: &str = "wizard.nominal-profile";
pub const JOURNAL_ACTION: &str = "wizard.journal";

/// One journaled action line. [`fmt::Display`] writes the journal's text; [`FromStr`] reads
/// every form written now or by older versions, and keeps any other line as
/// [`JournalAction::Other`] (older or foreign actions are tolerated, never an error).
#[derive(Debug, Clone, PartialEq)]
pub enum JournalAction {
    /// `wizard.journal PATH`: where the session journal is.
    JournalPath(String),
    /// `wizard.nominal-profile YAML`: the profile the session started from.
    NominalProfile(String),
    /// `wizard.changes winches,platform,…` (empty: nothing ticked).
    Changes(Vec<Change>),
    Label(String),
    /// The starting profile chosen, by its source name.
    Profile(String),
    /// An edited placement cell: wire name, column ([`PLACEMENT_COLUMNS`]), value.
    Placement {
        wire: String,
        column: usize,
        value: f64,
    },
    /// Entered step (written 1-based).
    Step(Step),
    Impedance(String),
    Attached(String),
    Pretensioned,
    External(ExternalSource),
    /// A planned pose skipped (0-based; written `p1`…).
    Skip(usize),
    Discard(String),
    /// The dwell statistics of a captured sample, m.
    Captured {
        id: String,
        spread: f64,
        fk_rms: f64,
    },
    Stages(Vec<Stage>),
    /// A calibration started. Older journals lack `stages=` (and the oldest `sigma=`).
    Calibrate {
        free: Option<String>,
        samples: Option<usize>,
        sigma: Option<(f64, f64)>,
        stages: Option<Vec<Stage>>,
        /// Older journals lack `noise=` (they are calibrated with the default, estimated).
        noise: Option<crate::calib::Noise>,
    },
    /// A calibration finished: the samples it found outlying and excluded.
    Calibrated {
        outliers: Vec<String>,
        excluded: Vec<String>,
    },
    Accepted,
    Exported(PathBuf),
    SessionSha256(String),
    Pushed {
        ok: bool,
    },
    Estop(String),
    EstopCleared,
    WireSilent(String),
    /// A silent wire is back after `after` seconds (written to 0.1 s).
    WireBack {
        wire: String,
        after: f64,
    },
    BadFrames {
        port: usize,
        total: u64,
        checksum: u64,
        malformed: u64,
        too_long: u64,
        ok: u64,
    },
    Resumed {
        samples: usize,
    },
    JournalError(String),
    /// `wizard.quit`, with why when it was not the operator (`signal`, `script`).
    Quit(Option<String>),
    /// `script.line N`: the script line that follows.
    ScriptLine(usize),
    /// Anything else, kept as it was written.
    Other(String),
}

/// The word a change is journaled (and scripted) as.
pub fn change_key(c: Change) -> &'static str {
    match c {
        Change::WinchesMoved => "winches",
        Change::NewPlatform => "platform",
        Change::PulleysReplaced => "pulleys",
        Change::EncodersRehomed => "encoders",
    }
}

/// The change journaled (and scripted) as `key`.
pub fn change_from_key(key: &str) -> Option<Change> {
    Change::ALL.into_iter().find(|c| change_key(*c) == key)
}

/// `explicit,pose,loop,joint`.
pub fn stage_list(stages: &[Stage]) -> String {
    stages
        .iter()
        .map(|s| s.name())
        .collect::<Vec<_>>()
        .join(",")
}

impl fmt::Display for JournalAction {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        use JournalAction as A;
        match self {
            A::JournalPath(p) => write!(f, "{JOURNAL_ACTION} {p}"),
            A::NominalProfile(yaml) => write!(f, "{NOMINAL_ACTION} {yaml}"),
            A::Changes(changes) => {
                // In the fixed order of the list, whatever order they were ticked in.
                let names: Vec<&str> = Change::ALL
                    .iter()
                    .filter(|c| changes.contains(c))
                    .map(|c| change_key(*c))
                    .collect();
                write!(f, "wizard.changes {}", names.join(","))
            }
            A::Label(l) => write!(f, "wizard.label {l}"),
            A::Profile(p) => write!(f, "wizard.profile {p}"),
            A::Placement {
                wire,
                column,
                value,
            } => write!(
                f,
                "wizard.placement {wire} {} {value}",
                PLACEMENT_COLUMNS[*column]
            ),
            A::Step(s) => write!(f, "wizard.step {}", s.index() + 1),
            A::Impedance(w) => write!(f, "wizard.impedance {w}"),
            A::Attached(w) => write!(f, "wizard.attached {w}"),
            A::Pretensioned => f.write_str("wizard.pretensioned"),
            A::External(e) => write!(f, "wizard.external {}", e.label()),
            A::Skip(k) => write!(f, "wizard.skip p{}", k + 1),
            A::Discard(id) => write!(f, "wizard.discard {id}"),
            A::Captured { id, spread, fk_rms } => {
                write!(
                    f,
                    "wizard.captured {id} spread={spread:e} fk-rms={fk_rms:e}"
                )
            }
            A::Stages(s) => write!(f, "wizard.stages {}", stage_list(s)),
            A::Calibrate {
                free,
                samples,
                sigma,
                stages,
                noise,
            } => {
                f.write_str("wizard.calibrate")?;
                if let Some(free) = free {
                    write!(f, " free={free}")?;
                }
                if let Some(n) = samples {
                    write!(f, " samples={n}")?;
                }
                if let Some((p, o)) = sigma {
                    write!(f, " sigma={p:e},{o:e}")?;
                }
                if let Some(n) = noise {
                    write!(f, " noise={}", n.name())?;
                }
                if let Some(s) = stages {
                    write!(f, " stages={}", stage_list(s))?;
                }
                Ok(())
            }
            A::Calibrated { outliers, excluded } => {
                f.write_str("wizard.calibrated")?;
                if !outliers.is_empty() {
                    write!(f, " outliers={}", outliers.join(","))?;
                }
                if !excluded.is_empty() {
                    write!(f, " excluded={}", excluded.join(","))?;
                }
                Ok(())
            }
            A::Accepted => f.write_str("wizard.accepted"),
            A::Exported(p) => write!(f, "wizard.exported {}", p.display()),
            A::SessionSha256(s) => write!(f, "wizard.session-sha256 {s}"),
            A::Pushed { ok } => write!(f, "wizard.pushed ok={ok}"),
            A::Estop(why) => write!(f, "wizard.estop {why}"),
            A::EstopCleared => f.write_str("wizard.estop-cleared"),
            A::WireSilent(w) => write!(f, "wizard.wire-silent {w}"),
            A::WireBack { wire, after } => write!(f, "wizard.wire-back {wire} after={after:.1}s"),
            A::BadFrames {
                port,
                total,
                checksum,
                malformed,
                too_long,
                ok,
            } => write!(
                f,
                "wizard.bad-frames port={port} total={total} checksum={checksum} \
                 malformed={malformed} too-long={too_long} ok={ok}"
            ),
            A::Resumed { samples } => write!(f, "wizard.resumed samples={samples}"),
            A::JournalError(e) => write!(f, "wizard.journal-error {e}"),
            A::Quit(None) => f.write_str("wizard.quit"),
            A::Quit(Some(why)) => write!(f, "wizard.quit {why}"),
            A::ScriptLine(n) => write!(f, "script.line {n}"),
            A::Other(text) => f.write_str(text),
        }
    }
}

/// The value of `key=` among the words of `rest`.
fn field<'a>(rest: &'a str, key: &str) -> Option<&'a str> {
    rest.split_whitespace().find_map(|w| w.strip_prefix(key))
}

fn list(text: &str) -> Vec<String> {
    text.split(',')
        .filter(|s| !s.is_empty())
        .map(str::to_owned)
        .collect()
}

impl JournalAction {
    /// Read one journaled action line (never fails: see [`JournalAction::Other`]).
    pub fn parse(text: &str) -> JournalAction {
        use JournalAction as A;
        let (verb, rest) = text.split_once(' ').unwrap_or((text, ""));
        let other = || A::Other(text.to_owned());
        match verb {
            JOURNAL_ACTION => A::JournalPath(rest.to_owned()),
            NOMINAL_ACTION => A::NominalProfile(rest.to_owned()),
            "wizard.changes" => A::Changes(
                rest.split(',')
                    .filter_map(|k| change_from_key(k.trim()))
                    .collect(),
            ),
            "wizard.label" => A::Label(rest.to_owned()),
            "wizard.profile" => A::Profile(rest.to_owned()),
            "wizard.placement" => {
                // The column names have spaces: the wire is the first word, the value the
                // last, the column what is between.
                let parsed = rest.split_once(' ').and_then(|(wire, more)| {
                    let (column, value) = more.rsplit_once(' ')?;
                    Some(A::Placement {
                        wire: wire.to_owned(),
                        column: PLACEMENT_COLUMNS.iter().position(|c| *c == column)?,
                        value: value.parse().ok()?,
                    })
                });
                parsed.unwrap_or_else(other)
            }
            "wizard.step" => rest
                .trim()
                .parse::<usize>()
                .ok()
                .and_then(|n| n.checked_sub(1))
                .and_then(|i| Step::ALL.get(i))
                .map(|s| A::Step(*s))
                .unwrap_or_else(other),
            "wizard.impedance" => A::Impedance(rest.to_owned()),
            "wizard.attached" => A::Attached(rest.to_owned()),
            "wizard.pretensioned" => A::Pretensioned,
            "wizard.external" => ExternalSource::ALL
                .into_iter()
                .find(|e| e.label() == rest)
                .map(A::External)
                .unwrap_or_else(other),
            "wizard.skip" => rest
                .strip_prefix('p')
                .and_then(|k| k.parse::<usize>().ok())
                .and_then(|k| k.checked_sub(1))
                .map(A::Skip)
                .unwrap_or_else(other),
            "wizard.discard" => A::Discard(rest.to_owned()),
            "wizard.captured" => {
                let mut words = rest.split_whitespace();
                let id = words.next().unwrap_or("").to_owned();
                // Positional, as written; a value missing or unreadable is not known.
                let mut value = |key: &str| {
                    words
                        .next()
                        .and_then(|w| w.strip_prefix(key))
                        .and_then(|v| v.parse::<f64>().ok())
                        .unwrap_or(f64::NAN)
                };
                let spread = value("spread=");
                let fk_rms = value("fk-rms=");
                A::Captured { id, spread, fk_rms }
            }
            "wizard.stages" => Stage::parse_list(rest)
                .map(A::Stages)
                .unwrap_or_else(|_| other()),
            "wizard.calibrate" => A::Calibrate {
                free: field(rest, "free=").map(str::to_owned),
                samples: field(rest, "samples=").and_then(|n| n.parse().ok()),
                sigma: field(rest, "sigma=")
                    .and_then(|s| s.split_once(','))
                    .and_then(|(a, b)| Some((a.parse().ok()?, b.parse().ok()?))),
                stages: field(rest, "stages=").and_then(|s| Stage::parse_list(s).ok()),
                noise: field(rest, "noise=").and_then(|s| crate::calib::Noise::parse(s).ok()),
            },
            "wizard.calibrated" => A::Calibrated {
                outliers: field(rest, "outliers=").map(list).unwrap_or_default(),
                excluded: field(rest, "excluded=").map(list).unwrap_or_default(),
            },
            "wizard.accepted" => A::Accepted,
            "wizard.exported" => A::Exported(PathBuf::from(rest)),
            "wizard.session-sha256" => A::SessionSha256(rest.to_owned()),
            "wizard.pushed" => match rest {
                "ok=true" => A::Pushed { ok: true },
                "ok=false" => A::Pushed { ok: false },
                _ => other(),
            },
            "wizard.estop" => A::Estop(rest.to_owned()),
            "wizard.estop-cleared" => A::EstopCleared,
            "wizard.wire-silent" => A::WireSilent(rest.to_owned()),
            "wizard.wire-back" => rest
                .split_once(' ')
                .and_then(|(wire, after)| {
                    let after = after.strip_prefix("after=")?.strip_suffix('s')?;
                    Some(A::WireBack {
                        wire: wire.to_owned(),
                        after: after.parse().ok()?,
                    })
                })
                .unwrap_or_else(other),
            "wizard.bad-frames" => {
                let n = |key: &str| field(rest, key).and_then(|v| v.parse::<u64>().ok());
                let parsed = (|| {
                    Some(A::BadFrames {
                        port: field(rest, "port=")?.parse().ok()?,
                        total: n("total=")?,
                        checksum: n("checksum=")?,
                        malformed: n("malformed=")?,
                        too_long: n("too-long=")?,
                        ok: n("ok=")?,
                    })
                })();
                parsed.unwrap_or_else(other)
            }
            "wizard.resumed" => field(rest, "samples=")
                .and_then(|n| n.parse().ok())
                .map(|samples| A::Resumed { samples })
                .unwrap_or_else(other),
            "wizard.journal-error" => A::JournalError(rest.to_owned()),
            "wizard.quit" if text == "wizard.quit" => A::Quit(None),
            "wizard.quit" => A::Quit(Some(rest.to_owned())),
            "script.line" => rest.parse().map(A::ScriptLine).unwrap_or_else(|_| other()),
            _ => other(),
        }
    }
}

impl FromStr for JournalAction {
    type Err = std::convert::Infallible;
    fn from_str(text: &str) -> Result<Self, Self::Err> {
        Ok(JournalAction::parse(text))
    }
}

impl From<JournalAction> for Effect {
    fn from(a: JournalAction) -> Effect {
        Effect::Journal(a)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every form the wizard writes reads back as itself and writes back to the same text.
    #[test]
    fn every_action_line_round_trips() {
        for text in [
            "wizard.journal /tmp/s.jsonl",
            "wizard.nominal-profile format: wirecal-profile/1\nrobot: lab\n",
            "wizard.changes winches,encoders",
            "wizard.changes ",
            "wizard.label hall-3",
            "wizard.profile profiles/lab/x.yaml",
            "wizard.placement w2 anchor z 2.55",
            "wizard.placement w1 σ survey 0.02",
            "wizard.step 4",
            "wizard.impedance w1",
            "wizard.attached w8",
            "wizard.pretensioned",
            "wizard.external typed (total station)",
            "wizard.skip p3",
            "wizard.discard p1",
            "wizard.captured p1 spread=2e-4 fk-rms=3.5e-3",
            "wizard.captured j2 spread=NaN fk-rms=NaN",
            "wizard.stages loop,joint",
            "wizard.calibrate free=anchors,offsets samples=12 sigma=5e-4,1e-3 stages=loop,joint",
            "wizard.calibrated",
            "wizard.calibrated outliers=p3,p7",
            "wizard.calibrated outliers=p3 excluded=p9",
            "wizard.accepted",
            "wizard.exported /tmp/x/lab/t-a.yaml",
            "wizard.session-sha256 abc123",
            "wizard.pushed ok=true",
            "wizard.estop operator pressed Space",
            "wizard.estop-cleared",
            "wizard.wire-silent w3",
            "wizard.wire-back w3 after=2.5s",
            "wizard.bad-frames port=0 total=3 checksum=3 malformed=0 too-long=0 ok=1000",
            "wizard.resumed samples=2",
            "wizard.journal-error disk full",
            "wizard.quit",
            "wizard.quit signal",
            "script.line 12",
        ] {
            let a = JournalAction::parse(text);
            assert!(!matches!(a, JournalAction::Other(_)), "{text}: {a:?}");
            assert_eq!(a.to_string(), text);
        }
    }

    #[test]
    fn the_noise_choice_round_trips_through_the_journal() {
        let a = JournalAction::Calibrate {
            free: Some("anchors".into()),
            samples: Some(12),
            sigma: Some((1e-3, 2e-3)),
            stages: Some(vec![Stage::Joint]),
            noise: Some(crate::calib::Noise::Assumed),
        };
        let text = a.to_string();
        assert!(text.contains(" noise=assumed stages=joint"), "{text}");
        assert_eq!(JournalAction::parse(&text), a);
    }

    #[test]
    fn older_and_unknown_lines_are_read_as_they_were() {
        // Before the stage choice was journaled.
        assert_eq!(
            JournalAction::parse("wizard.calibrate free=anchors samples=12 sigma=1e-3,2e-3"),
            JournalAction::Calibrate {
                free: Some("anchors".into()),
                samples: Some(12),
                sigma: Some((1e-3, 2e-3)),
                stages: None,
                noise: None,
            }
        );
        assert!(matches!(
            JournalAction::parse("wizard.calibrate free=anchors samples=12"),
            JournalAction::Calibrate { sigma: None, .. }
        ));
        for text in [
            "wizard.something-new 1 2",
            "operator.note hello",
            "wizard.step x",
        ] {
            assert_eq!(
                JournalAction::parse(text),
                JournalAction::Other(text.into())
            );
            assert_eq!(JournalAction::parse(text).to_string(), text);
        }
    }
}
