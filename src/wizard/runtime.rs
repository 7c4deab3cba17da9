//! The wizard's runtime: the terminal (restored on exit, on panic, on Ctrl-C, which arrives
//! as a key in raw mode, and on SIGTERM or SIGHUP), an input thread, and the loop that owns
//! the [`App`]: it drains messages, calls `update`, carries out the effects and draws.
//! Nothing in the loop blocks on IO or on heavy work: link commands are sent without waiting
//! for their answers (those come back as link events), and the calibration, the planner, the
//! jog checks, file writes and the push run on threads of their own that answer with
//! messages.

use std::io;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, Receiver, Sender};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime};

use crossterm::event::{self, Event};
use ratatui::DefaultTerminal;

use crate::calib::Options;
use crate::calib::report::Event as CalibEvent;
use crate::calib::{Problem, solve};
use crate::export::PushPlan;
use crate::link::LinkHandle;
use crate::link::protocol::{Address, Faults, Message};
use crate::link::{Link, LinkEvent};
use crate::model::Sample;
use crate::profile::Profile;
use crate::session::RecordSample;
use crate::sim::{SimRig, SimServer};

use super::app::App;
use super::msg::{CalibMsg, Effect, JournalAction, Msg};
use super::update::update;
use super::view;

/// Set by SIGTERM or SIGHUP: the loop stops and the terminal is restored.
static SIGNALLED: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    // Only an atomic store: async-signal-safe.
    SIGNALLED.store(true, Ordering::Relaxed);
}

/// How often the clock ticks (jog setpoints, settling).
pub const TICK: Duration = Duration::from_millis(50);
/// The most frames drawn per second.
const FRAME: Duration = Duration::from_millis(33);

/// What carries out the effects that reach the rig. The link handle implements it; tests
/// can record instead.
pub trait Backend {
    fn estop(&mut self);
    fn clear_faults(&mut self);
    fn set_mode(&mut self, wire: usize, mode: Message);
    fn positions(&mut self, setpoints: &[f64]);
    fn sim_pull(&mut self, wire: usize, metres: f64);
    fn sim_attach(&mut self, wire: usize);
    fn journal_action(&mut self, text: &str);
    fn journal_sample(&mut self, sample: &Sample) -> Result<(), String>;
    /// Read the controllers and what pushing the profile changes, on a thread; answer with
    /// [`Msg::PushPlanned`].
    fn plan_push(&mut self, profile: Profile, reply: Sender<Msg>);
    /// Carry out a confirmed push on a thread; answer with [`Msg::Pushed`].
    fn push(&mut self, plan: PushPlan, reply: Sender<Msg>);
    /// Link events that arrived since the last call.
    fn drain(&mut self, out: &mut Vec<LinkEvent>);
    /// Ask `wires` winches their `speed.max` on a thread; answer with [`Msg::WinchLimits`].
    /// Without controllers to ask there is no answer.
    fn query_limits(&mut self, _wires: usize, _reply: Sender<Msg>) {}
}

/// The link to a rig (real, simulated or replayed), and the simulated rig when there is one.
pub struct LinkBackend {
    pub link: Link,
    pub rig: Option<Arc<Mutex<SimRig>>>,
    pub server: Option<SimServer>,
    /// The profile store, where a push keeps its backup of the controllers.
    pub store: PathBuf,
}

fn address(wire: usize) -> Address {
    Address(u8::try_from(wire + 1).unwrap_or(u8::MAX))
}

impl LinkBackend {
    fn with_rig(&self, f: impl FnOnce(&mut SimRig)) {
        if let Some(rig) = &self.rig {
            let mut guard = rig.lock().unwrap_or_else(|e| e.into_inner());
            f(&mut guard);
        }
    }
}

impl Backend for LinkBackend {
    fn estop(&mut self) {
        let _ = self.link.estop();
    }
    fn clear_faults(&mut self) {
        let _ = self
            .link
            .broadcast(Message::ClearFaults { mask: Faults::ALL });
    }
    fn set_mode(&mut self, wire: usize, mode: Message) {
        let _ = self.link.send(address(wire), mode);
    }
    fn positions(&mut self, setpoints: &[f64]) {
        for (wire, &length) in setpoints.iter().enumerate() {
            let _ = self.link.send(address(wire), Message::Position { length });
        }
    }
    fn sim_pull(&mut self, wire: usize, metres: f64) {
        self.with_rig(|r| r.pull(wire, metres));
    }
    fn sim_attach(&mut self, wire: usize) {
        self.with_rig(|r| r.attach(wire));
    }
    fn journal_action(&mut self, text: &str) {
        self.link.record_action(text);
    }
    fn journal_sample(&mut self, sample: &Sample) -> Result<(), String> {
        self.link.record_sample(sample).map_err(|e| e.to_string())
    }
    fn plan_push(&mut self, profile: Profile, reply: Sender<Msg>) {
        let handle = self.link.handle();
        let store = self.store.clone();
        std::thread::spawn(move || {
            let _ = reply.send(plan_push(&handle, &profile, &store));
        });
    }
    fn push(&mut self, plan: PushPlan, reply: Sender<Msg>) {
        let handle = self.link.handle();
        let store = self.store.clone();
        std::thread::spawn(move || {
            let _ = reply.send(push(&handle, &plan, &store));
        });
    }
    fn query_limits(&mut self, wires: usize, reply: Sender<Msg>) {
        let handle = self.link.handle();
        std::thread::spawn(move || {
            let limits = (0..wires)
                .map(|w| {
                    handle
                        .get(address(w), crate::link::protocol::keys::SPEED_MAX)
                        .ok()
                })
                .collect();
            let _ = reply.send(Msg::WinchLimits(limits));
        });
    }
    fn drain(&mut self, out: &mut Vec<LinkEvent>) {
        while let Ok(e) = self.link.events().try_recv() {
            out.push(e);
            if out.len() > 10_000 {
                break;
            }
        }
    }
}

/// Read what the controllers hold and what pushing `profile` would change on each, with the
/// export command's checks ([`crate::export`]), as a message for the wizard, which shows it
/// and asks before anything is written. Controllers that do not belong to the profile's
/// robot are refused (only `wirecal export --force` goes past that).
pub fn plan_push(link: &LinkHandle, profile: &Profile, store: &Path) -> Msg {
    let (states, extra) = match crate::export::read_rig(link, profile) {
        Ok(r) => r,
        Err(e) => return Msg::PushPlanned(Err(vec![e.to_string()])),
    };
    let last = crate::export::latest_backup(store, &profile.robot_name)
        .ok()
        .flatten();
    let mismatches = crate::export::rig_mismatches(profile, &states, extra, last.as_ref());
    if !mismatches.is_empty() {
        let mut lines = vec!["refused, nothing was written:".to_owned()];
        lines.extend(mismatches);
        lines.push(format!(
            "if these controllers are {}'s: wirecal export --force {}",
            profile.robot_name, profile.robot_name
        ));
        return Msg::PushPlanned(Err(lines));
    }
    let plans = crate::export::plan_from(profile, &states);
    Msg::PushPlanned(Ok(Box::new(PushPlan {
        robot: profile.robot_name.clone(),
        states,
        plans,
    })))
}

/// Carry out a push the operator confirmed: what the controllers held is kept in the
/// profile store under `store` before the first write, then write-verify
/// ([`crate::export::apply`]); one line per winch.
pub fn push(link: &LinkHandle, plan: &PushPlan, store: &Path) -> Msg {
    let backup = if plan.plans.iter().any(|p| !p.is_empty()) {
        match crate::export::write_backup(
            store,
            &plan.robot,
            &plan.states,
            std::time::SystemTime::now(),
        ) {
            Ok(path) => Some(path),
            Err(e) => {
                return Msg::Pushed {
                    lines: vec![format!("{e}; nothing was written")],
                    ok: false,
                };
            }
        }
    } else {
        None
    };
    let plans = &plan.plans;
    let outcome = crate::export::apply(link, plans);
    let mut lines: Vec<String> = plans
        .iter()
        .map(|p| {
            if outcome.updated.contains(&p.wire) {
                format!(
                    "{} updated ({} values)",
                    p.wire,
                    p.changes.len() + p.names.len()
                )
            } else if outcome.unchanged.contains(&p.wire) {
                format!("{} already current", p.wire)
            } else if outcome.not_reached.contains(&p.wire) {
                format!("{} not reached", p.wire)
            } else {
                format!("{} failed", p.wire)
            }
        })
        .collect();
    if let Some((wire, why)) = &outcome.failed {
        lines.push(format!("{wire}: {why}"));
    }
    if let Some(path) = backup {
        lines.push(format!("backup {}", path.display()));
    }
    Msg::Pushed {
        lines,
        ok: outcome.complete(),
    }
}

/// Store `profile` in the profile store under `dir` (never over an earlier profile), with
/// the session journal's SHA-256 as its provenance.
pub fn store_profile(
    profile: &Profile,
    dir: &Path,
    journal: Option<&Path>,
) -> Result<PathBuf, String> {
    store_profile_with(profile, dir, session_sha256(journal))
}

/// The SHA-256 of the session journal as it is on disk now.
pub fn session_sha256(journal: Option<&Path>) -> Option<String> {
    journal
        .and_then(|j| std::fs::read(j).ok())
        .map(|bytes| crate::calib::output::sha256_hex(&bytes))
}

/// [`store_profile`] with the journal's hash given (a replay reuses the live session's).
pub fn store_profile_with(
    profile: &Profile,
    dir: &Path,
    session_sha256: Option<String>,
) -> Result<PathBuf, String> {
    crate::profile::store::store(profile, dir, SystemTime::now(), session_sha256)
        .map_err(|e| e.to_string())
}

fn start_calibration(job: u64, problem: Problem, options: Options, tx: Sender<Msg>) {
    std::thread::spawn(move || {
        let send = |event| {
            let _ = tx.send(Msg::Calib { job, event });
        };
        let result = solve(&problem, &options, &mut |e| match e {
            CalibEvent::StageStarted(s) => send(CalibMsg::StageStarted(s)),
            CalibEvent::Iteration(s, it) => send(CalibMsg::Iteration(s, it.clone())),
            CalibEvent::StageFinished(r) => send(CalibMsg::StageFinished(r.clone())),
        });
        send(CalibMsg::Done(
            result.map(Box::new).map_err(|e| e.to_string()),
        ));
    });
}

/// Carry out one effect.
pub fn execute(effect: Effect, backend: &mut dyn Backend, tx: &Sender<Msg>) {
    match effect {
        Effect::Estop => backend.estop(),
        Effect::QueryWinchLimits(wires) => backend.query_limits(wires, tx.clone()),
        Effect::ClearFaults => backend.clear_faults(),
        Effect::Mode { wire, mode } => backend.set_mode(wire, mode),
        Effect::Positions(sp) => backend.positions(&sp),
        Effect::SimPull { wire, metres } => backend.sim_pull(wire, metres),
        Effect::SimAttach { wire } => backend.sim_attach(wire),
        Effect::Journal(action) => backend.journal_action(&action.to_string()),
        Effect::JournalSample(sample) => {
            if let Err(e) = backend.journal_sample(&sample) {
                backend.journal_action(&JournalAction::JournalError(e).to_string());
            }
        }
        Effect::StartCalibration {
            job,
            problem,
            options,
        } => start_calibration(job, *problem, options, tx.clone()),
        Effect::WriteProfile {
            profile,
            dir,
            journal,
        } => {
            // The hash the profile records is journaled (after it was taken), so that
            // `wirecal replay` writes the same provenance.
            let sha = session_sha256(journal.as_deref());
            let result = store_profile_with(&profile, &dir, sha.clone());
            if let (Ok(_), Some(sha)) = (&result, sha) {
                backend.journal_action(&JournalAction::SessionSha256(sha).to_string());
            }
            let _ = tx.send(Msg::Exported(result));
        }
        // Rendering the report takes about a millisecond: no worker needed.
        Effect::WriteReport(request) => {
            let _ = tx.send(Msg::Reported(request.write()));
        }
        Effect::PlanPush(profile) => backend.plan_push(*profile, tx.clone()),
        Effect::Push(plan) => backend.push(*plan, tx.clone()),
        Effect::Plan(request) => {
            let tx = tx.clone();
            std::thread::spawn(move || {
                let result = super::plan::compute(&request).map(Box::new);
                let _ = tx.send(Msg::Planned {
                    job: request.job,
                    result,
                });
            });
        }
        effect @ (Effect::CheckJog(_) | Effect::SolveHold(_)) => {
            let tx = tx.clone();
            std::thread::spawn(move || {
                if let Some(answer) = super::headless::motion_answer(&effect) {
                    let _ = tx.send(answer);
                }
            });
        }
        Effect::Quit => {}
    }
}

/// The terminal was resized since the last frame: the next one clears the screen first.
static RESIZED: AtomicBool = AtomicBool::new(false);

fn input_thread(tx: Sender<Msg>, stop: Arc<AtomicBool>) {
    std::thread::spawn(move || {
        while !stop.load(Ordering::Relaxed) {
            match event::poll(Duration::from_millis(50)) {
                Ok(true) => match event::read() {
                    Ok(Event::Key(k)) if tx.send(Msg::Key(k)).is_err() => break,
                    Ok(Event::Resize(..)) => RESIZED.store(true, Ordering::Relaxed),
                    _ => {}
                },
                Ok(false) => {}
                Err(_) => break,
            }
        }
    });
}

/// Run the wizard until the operator quits; returns the final state.
pub fn run(mut app: App, backend: &mut dyn Backend, initial: Vec<Effect>) -> io::Result<App> {
    let (tx, rx): (Sender<Msg>, Receiver<Msg>) = mpsc::channel();
    for e in initial {
        execute(e, backend, &tx);
    }
    // ratatui::init enters raw mode and the alternate screen and installs a panic hook that
    // restores the terminal before the panic message is printed.
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe {
        for sig in [libc::SIGTERM, libc::SIGHUP] {
            libc::signal(
                sig,
                on_signal as extern "C" fn(libc::c_int) as libc::sighandler_t,
            );
        }
    }
    let mut terminal = ratatui::init();
    // Whatever the shell (or a crashed session) left on the screen goes before the first
    // frame: ratatui only redraws the cells it changes.
    terminal.clear()?;
    let stop = Arc::new(AtomicBool::new(false));
    input_thread(tx.clone(), Arc::clone(&stop));
    let result = main_loop(&mut app, backend, &mut terminal, &tx, &rx);
    stop.store(true, Ordering::Relaxed);
    ratatui::restore();
    result.map(|()| app)
}

fn main_loop(
    app: &mut App,
    backend: &mut dyn Backend,
    terminal: &mut DefaultTerminal,
    tx: &Sender<Msg>,
    rx: &Receiver<Msg>,
) -> io::Result<()> {
    let start = Instant::now();
    let mut last_tick = Instant::now();
    let mut last_draw = Instant::now() - FRAME;
    let mut link_events = Vec::new();
    loop {
        let mut msgs: Vec<Msg> = Vec::new();
        if let Ok(m) = rx.recv_timeout(Duration::from_millis(5)) {
            msgs.push(m);
            msgs.extend(rx.try_iter());
        }
        backend.drain(&mut link_events);
        msgs.extend(link_events.drain(..).map(Msg::Link));
        if last_tick.elapsed() >= TICK {
            last_tick = Instant::now();
            msgs.push(Msg::Tick(start.elapsed().as_secs_f64()));
        }
        for m in msgs {
            for effect in update(app, m) {
                execute(effect, backend, tx);
            }
        }
        if SIGNALLED.load(Ordering::Relaxed) {
            backend.journal_action(&JournalAction::Quit(Some("signal".into())).to_string());
            return Ok(());
        }
        if app.quit {
            return Ok(());
        }
        if last_draw.elapsed() >= FRAME {
            last_draw = Instant::now();
            draw_frame(terminal, app, RESIZED.swap(false, Ordering::Relaxed))?;
        }
    }
}

/// Draw one frame; `clear`: clear the screen first (after a resize), so that no cell keeps
/// what was there before.
pub fn draw_frame<B: ratatui::backend::Backend>(
    terminal: &mut ratatui::Terminal<B>,
    app: &App,
    clear: bool,
) -> io::Result<()> {
    if clear {
        terminal.clear()?;
    }
    terminal.draw(|f| view::draw(f, app))?;
    Ok(())
}
