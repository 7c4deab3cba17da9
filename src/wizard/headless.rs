//! The wizard without a terminal: the same [`update`] fed with keys, ticks and link
//! events by a program instead of an operator. The calibration, the planner and the profile
//! store run in the driver's thread, so a replay is deterministic. `wirecal replay` uses it
//! to replay a recorded session ([`replay_session`]) and to run a script of operator
//! actions ([`super::script`]).

use std::collections::VecDeque;
use std::path::PathBuf;
use std::sync::mpsc::{self, Receiver, Sender};
use std::time::{Duration, Instant};

use crossterm::event::{KeyCode, KeyEvent, KeyModifiers};

use crate::calib::report::Event as CalibEvent;
use crate::calib::{Options, PoseSigma, Problem, solve};
use crate::export::PushPlan;
use crate::link::LinkEvent;
use crate::link::protocol::Message;
use crate::model::Sample;
use crate::profile::Profile;
use crate::session::journal::{Entry, JournalContents};

use super::app::{App, SensedPose, Session, Step};
use super::msg::{CalibMsg, Effect, JournalAction, Msg};
pub use super::msg::{JOURNAL_ACTION, NOMINAL_ACTION};
use super::runtime::{Backend, TICK, execute, store_profile_with};
use super::steps::{Action, calibrate, export};
use super::update::update;

/// A backend with no rig: a replay of journaled samples needs no link. Journal records are
/// kept in memory.
#[derive(Debug, Default)]
pub struct NullBackend {
    pub actions: Vec<String>,
}

impl Backend for NullBackend {
    fn estop(&mut self) {}
    fn clear_faults(&mut self) {}
    fn set_mode(&mut self, _: usize, _: Message) {}
    fn positions(&mut self, _: &[f64]) {}
    fn sim_pull(&mut self, _: usize, _: f64) {}
    fn sim_attach(&mut self, _: usize) {}
    fn journal_action(&mut self, text: &str) {
        self.actions.push(text.to_owned());
    }
    fn journal_sample(&mut self, _: &Sample) -> Result<(), String> {
        Ok(())
    }
    fn plan_push(&mut self, _: Profile, reply: Sender<Msg>) {
        let _ = reply.send(Msg::PushPlanned(Err(vec!["no link in a replay".into()])));
    }
    fn push(&mut self, _: PushPlan, reply: Sender<Msg>) {
        let _ = reply.send(Msg::Pushed {
            lines: vec!["no link in a replay".into()],
            ok: false,
        });
    }
    fn drain(&mut self, _: &mut Vec<LinkEvent>) {}
}

/// Drives an [`App`] through [`update`], carrying out its effects.
pub struct Driver<B: Backend> {
    pub app: App,
    pub backend: B,
    tx: Sender<Msg>,
    rx: Receiver<Msg>,
    start: Instant,
    last_tick: Instant,
    /// `Some`: profiles are written with this journal hash (a replay reuses the live
    /// session's) instead of hashing the journal.
    pub session_sha256: Option<Option<String>>,
    /// Run calibrations on a worker, as the live wizard does, instead of in this thread: a
    /// script's wait for one then times out (naming its line) instead of blocking.
    pub calibrate_on_worker: bool,
    events: Vec<LinkEvent>,
}

impl<B: Backend> Driver<B> {
    pub fn new(app: App, backend: B) -> Self {
        let (tx, rx) = mpsc::channel();
        Driver {
            app,
            backend,
            tx,
            rx,
            start: Instant::now(),
            last_tick: Instant::now(),
            session_sha256: None,
            calibrate_on_worker: false,
            events: Vec::new(),
        }
    }

    /// Carry out effects (and everything they lead to that runs in this thread).
    pub fn run_effects(&mut self, fx: Vec<Effect>) {
        let mut queue = VecDeque::new();
        for e in fx {
            self.execute(e, &mut queue);
        }
        self.pump(queue);
    }

    /// Apply one message and everything that follows from it in this thread.
    pub fn send(&mut self, msg: Msg) {
        self.pump(VecDeque::from([msg]));
    }

    fn pump(&mut self, mut queue: VecDeque<Msg>) {
        while let Some(m) = queue.pop_front() {
            for e in update(&mut self.app, m) {
                self.execute(e, &mut queue);
            }
        }
    }

    fn execute(&mut self, effect: Effect, queue: &mut VecDeque<Msg>) {
        match effect {
            e @ Effect::StartCalibration { .. } if self.calibrate_on_worker => {
                execute(e, &mut self.backend, &self.tx)
            }
            Effect::StartCalibration {
                job,
                problem,
                options,
            } => {
                let mut events = Vec::new();
                let result = solve(&problem, &options, &mut |e| {
                    events.push(match e {
                        CalibEvent::StageStarted(s) => CalibMsg::StageStarted(s),
                        CalibEvent::Iteration(s, it) => CalibMsg::Iteration(s, it.clone()),
                        CalibEvent::StageFinished(r) => CalibMsg::StageFinished(r.clone()),
                    })
                });
                events.push(CalibMsg::Done(
                    result.map(Box::new).map_err(|e| e.to_string()),
                ));
                queue.extend(events.into_iter().map(|event| Msg::Calib { job, event }));
            }
            Effect::Plan(request) => queue.push_back(Msg::Planned {
                job: request.job,
                result: super::plan::compute(&request).map(Box::new),
            }),
            Effect::CheckJog(_) | Effect::SolveHold(_) => queue.extend(motion_answer(&effect)),
            Effect::WriteProfile {
                profile,
                dir,
                journal,
            } => match &self.session_sha256 {
                Some(sha) => queue.push_back(Msg::Exported(store_profile_with(
                    &profile,
                    &dir,
                    sha.clone(),
                ))),
                None => {
                    let (tx, rx) = mpsc::channel();
                    execute(
                        Effect::WriteProfile {
                            profile,
                            dir,
                            journal,
                        },
                        &mut self.backend,
                        &tx,
                    );
                    queue.extend(rx.try_iter());
                }
            },
            other => execute(other, &mut self.backend, &self.tx),
        }
    }

    /// Press a key.
    pub fn key(&mut self, code: KeyCode) {
        self.send(Msg::Key(KeyEvent::new(code, KeyModifiers::NONE)));
    }

    /// Do what a step's key does, without the key.
    pub fn act(&mut self, action: Action) {
        self.send(Msg::Action(action));
    }

    /// Wizard time, s.
    pub fn now(&self) -> f64 {
        self.start.elapsed().as_secs_f64()
    }

    /// Feed what arrived (link events, worker answers) and the clock.
    pub fn poll(&mut self) {
        let msgs: Vec<Msg> = self.rx.try_iter().collect();
        for m in msgs {
            self.send(m);
        }
        let mut events = std::mem::take(&mut self.events);
        self.backend.drain(&mut events);
        for e in events.drain(..) {
            self.send(Msg::Link(e));
        }
        self.events = events;
        if self.last_tick.elapsed() >= TICK {
            self.last_tick = Instant::now();
            let now = self.now();
            self.send(Msg::Tick(now));
        }
    }

    /// Run until `done` holds (true) or `timeout` seconds passed (false).
    pub fn wait_until(&mut self, timeout: f64, done: impl Fn(&App) -> bool) -> bool {
        let start = Instant::now();
        loop {
            self.poll();
            if done(&self.app) {
                return true;
            }
            if start.elapsed().as_secs_f64() > timeout {
                return false;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}

/// The motion worker's answer to `effect`, worked out in this thread (`None`: not a motion
/// request).
pub fn motion_answer(effect: &Effect) -> Option<Msg> {
    match effect {
        Effect::CheckJog(request) => Some(Msg::JogChecked(super::motion::check_jog(request))),
        Effect::SolveHold(request) => Some(Msg::HoldSolved(super::motion::solve_hold(request))),
        _ => None,
    }
}

/// [`update`] with the motion work it asks for (jog checks, hold tensions) answered at once, in this thread (tests and
/// tools that drive the wizard step by step): the effects of the message and of the
/// answers, in order.
pub fn update_now(app: &mut App, msg: Msg) -> Vec<Effect> {
    let mut out = Vec::new();
    let mut queue = VecDeque::from([msg]);
    while let Some(m) = queue.pop_front() {
        for e in update(app, m) {
            if let Some(answer) = motion_answer(&e) {
                queue.push_back(answer);
            }
            out.push(e);
        }
    }
    out
}

/// The actions that make a journal replayable on its own: where it is (the profile's
/// provenance names it) and the nominal profile the session started from.
pub fn session_start_actions(journal: &std::path::Path, nominal: &Profile) -> Vec<String> {
    [
        JournalAction::JournalPath(journal.display().to_string()),
        JournalAction::NominalProfile(nominal.to_yaml()),
    ]
    .iter()
    .map(JournalAction::to_string)
    .collect()
}

/// What a journal says `wirecal replay` needs besides its samples.
#[derive(Debug, Default)]
pub struct Recorded {
    pub nominal: Option<String>,
    pub journal: Option<String>,
    /// The measurement 1σ of the last calibration run.
    pub sigma: Option<(f64, f64)>,
    /// The noise the last calibration used (`noise=`; absent in older journals).
    pub noise: Option<crate::calib::Noise>,
    /// The free parameters of the last calibration run.
    pub free: Option<String>,
    pub calibrated: bool,
    pub accepted: bool,
    /// The profile the live session wrote.
    pub exported: Option<String>,
    pub session_sha256: Option<String>,
}

pub fn recorded(contents: &JournalContents) -> Recorded {
    let mut r = Recorded::default();
    for (_, record) in &contents.records {
        let Entry::Action { text } = &record.entry else {
            continue;
        };
        match JournalAction::parse(text) {
            JournalAction::NominalProfile(yaml) if r.nominal.is_none() => r.nominal = Some(yaml),
            JournalAction::JournalPath(p) if r.journal.is_none() => r.journal = Some(p),
            JournalAction::Calibrate {
                sigma, free, noise, ..
            } => {
                r.sigma = sigma;
                r.noise = noise;
                r.free = free;
                r.calibrated = false;
                r.accepted = false;
            }
            JournalAction::Calibrated { .. } => r.calibrated = true,
            JournalAction::Accepted => r.accepted = true,
            JournalAction::SessionSha256(sha) => r.session_sha256 = Some(sha),
            JournalAction::Exported(p) => r.exported = Some(p.display().to_string()),
            _ => {}
        }
    }
    r
}

/// The result of replaying a session.
#[derive(Debug)]
pub struct Replayed {
    pub app: App,
    pub recorded: Recorded,
    /// The profile written, when the live session accepted its calibration.
    pub written: Option<PathBuf>,
}

/// The wizard's state at its calibration step as the journal leaves it (as `--resume`
/// restores it), on the journal's nominal profile or on `nominal` where given, with the
/// pose sensor's 1σ of the last calibration run; and the effects that restoring asks for.
fn restore_for_calibration(
    contents: &JournalContents,
    rec: &Recorded,
    nominal: Option<Profile>,
    out_dir: PathBuf,
) -> Result<(App, Vec<Effect>), String> {
    let nominal = match nominal {
        Some(p) => p,
        None => {
            let Some(yaml) = &rec.nominal else {
                return Err(format!(
                    "the journal does not record its nominal profile (no `{NOMINAL_ACTION}` action): \
                     it was not written by a wirecal that can replay it"
                ));
            };
            Profile::parse(yaml, "the journal's nominal profile").map_err(|e| e.to_string())?
        }
    };
    let Some(sigma) = rec.sigma else {
        return Err(
            "the session never ran a calibration (no `wizard.calibrate ... sigma=`)".into(),
        );
    };
    let session = Session {
        backend: "replay".into(),
        simulated: false,
        profile_source: "the journal's".into(),
        out_dir,
        journal: rec.journal.as_ref().map(PathBuf::from),
        color: false,
    };
    let mut app = App::new(session, nominal);
    super::resume::check(contents, app.wire_count())?;
    // The calibration weighs external poses by the sensor's 1σ, as the live session did.
    let centre = app.nominal.robot.workspace_centre().to_array();
    app.pose_sensor = Some(SensedPose {
        at: 0.0,
        pose: centre,
        sigma: [sigma.0, sigma.0, sigma.0, sigma.1, sigma.1, sigma.1],
    });
    let mut restored = super::resume::read(contents);
    // The stages the live session ran, whether the operator chose them or not.
    restored.stages = restored.ran_stages.clone().or(restored.stages);
    // The starting profile is the journaled nominal.
    restored.profile = None;
    restored.step = Some(Step::Calibration);
    let fx = super::resume::restore(&mut app, restored);
    Ok((app, fx))
}

/// What a session's last calibration was set up from: the problem (on the journal's
/// nominal, or on `nominal` where given) and the options, exactly as the wizard (and so
/// `wirecal replay`) sets them up. `free` replaces the journal's free parameters.
pub fn journal_calibration(
    contents: &JournalContents,
    nominal: Option<Profile>,
    free: Option<&str>,
    sigma: Option<PoseSigma>,
) -> Result<(Profile, Problem, Options), String> {
    let rec = recorded(contents);
    let (mut app, _) = restore_for_calibration(contents, &rec, nominal, PathBuf::new())?;
    if let Some(s) = sigma {
        app.pose_sensor = app.pose_sensor.map(|p| SensedPose {
            sigma: [
                s.position,
                s.position,
                s.position,
                s.orientation,
                s.orientation,
                s.orientation,
            ],
            ..p
        });
    }
    let free = match free.or(rec.free.as_deref()) {
        Some(f) => f.to_owned(),
        None => {
            return Err("the journal does not say which parameters were free (no `wizard.calibrate free=`): give --free".into());
        }
    };
    let layout = crate::calib::Layout::parse(&free, &app.nominal.robot)
        .map_err(|e| format!("free parameters `{free}`: {e}"))?;
    let samples = app.captured_samples();
    let external = samples.iter().any(|s| s.external.is_some());
    let stages = app
        .calib
        .stages
        .clone()
        .unwrap_or_else(|| super::app::auto_stages(external));
    let problem = calibrate::calibration_problem(&app.nominal, samples, layout, app.pose_sigma())
        .map_err(|e| e.to_string())?;
    let options = Options::default()
        .stages(stages)
        .noise(rec.noise.unwrap_or_default());
    Ok((app.nominal, problem, options))
}

/// Replay a recorded session: its state back as `--resume` restores it, then the
/// operator's decisions from the point its samples were complete (calibrate with the same
/// free parameters and measurement 1σ, accept, write) through [`update`].
pub fn replay_session(contents: &JournalContents, out_dir: PathBuf) -> Result<Replayed, String> {
    let rec = recorded(contents);
    let (app, fx) = restore_for_calibration(contents, &rec, None, out_dir)?;
    let mut driver = Driver::new(app, NullBackend::default());
    driver.session_sha256 = Some(rec.session_sha256.clone());
    driver.run_effects(fx);
    if let Some(e) = &driver.app.calib.error {
        return Err(format!("calibration: {e}"));
    }
    if driver.app.calib.result.is_none() {
        return Err(match driver.app.plan.not_ready() {
            Some(e) => format!("no plan: {e}"),
            None => "the calibration did not finish".into(),
        });
    }
    let mut written = None;
    if rec.accepted {
        driver.act(Action::Calibrate(calibrate::Action::Accept));
        if driver.app.step != Step::Export {
            return Err("the replayed calibration could not be accepted".into());
        }
        if rec.exported.is_some() {
            driver.act(Action::Export(export::Action::Write));
            if let Some(e) = &driver.app.export.error {
                return Err(format!("writing the profile: {e}"));
            }
            written = driver.app.export.written.clone();
        }
    }
    Ok(Replayed {
        app: driver.app,
        recorded: rec,
        written,
    })
}

/// A profile's YAML with its creation time and its predecessor in the store (which depends
/// on what the output directory held) blanked, for comparing a replay with the original.
pub fn comparable_yaml(profile: &Profile) -> String {
    let mut p = profile.clone();
    if let Some(v) = &mut p.provenance {
        v.created = String::new();
        v.previous = None;
    }
    p.to_yaml()
}

/// One parameter that differs by more than the tolerance.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Difference {
    pub parameter: String,
    pub expected: f64,
    pub actual: f64,
}

/// Compare the geometry per parameter (anchor, attachment, axis, radius, offset per wire):
/// the ones that differ by more than `tolerance` (m or rad; the axis as a unit vector).
pub fn compare(expected: &Profile, actual: &Profile, tolerance: f64) -> Vec<Difference> {
    let mut out = Vec::new();
    if expected.robot.wire_count() != actual.robot.wire_count() {
        out.push(Difference {
            parameter: "wire count".into(),
            expected: expected.robot.wire_count() as f64,
            actual: actual.robot.wire_count() as f64,
        });
        return out;
    }
    for (e, a) in expected.robot.wires.iter().zip(&actual.robot.wires) {
        let mut check = |what: &str, x: f64, y: f64| {
            // NaN on either side counts as a difference.
            let within = (x - y).abs() <= tolerance;
            if !within {
                out.push(Difference {
                    parameter: format!("{}.{what}", e.name),
                    expected: x,
                    actual: y,
                });
            }
        };
        for (k, c) in ["x", "y", "z"].iter().enumerate() {
            check(&format!("anchor.{c}"), e.anchor[k], a.anchor[k]);
        }
        for (k, c) in ["x", "y", "z"].iter().enumerate() {
            check(&format!("attachment.{c}"), e.attachment[k], a.attachment[k]);
        }
        for (k, c) in ["x", "y", "z"].iter().enumerate() {
            check(&format!("axis.{c}"), e.axis[k], a.axis[k]);
        }
        check("radius", e.radius, a.radius);
        check("offset", e.offset, a.offset);
    }
    out
}
