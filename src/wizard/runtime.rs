//! The wizard's runtime: the terminal (restored on exit, on panic and on Ctrl-C, which
//! arrives as a key in raw mode), an input thread, and the loop that owns the [`App`]: it
//! drains messages, calls `update`, carries out the effects and draws. Nothing in the loop
//! blocks on IO: link commands are sent without waiting for their answers (those come back
//! as link events), and the calibration, file writes and the push run on threads of their
//! own that answer with messages.

use std::io;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, Receiver, Sender};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use crossterm::event::{self, Event};
use ratatui::DefaultTerminal;

use crate::calib::report::Event as CalibEvent;
use crate::calib::stage::Options;
use crate::calib::{Problem, Sample, calibrate};
use crate::link::protocol::{Address, Faults, Message};
use crate::link::push::push_profile;
use crate::link::sim::{SimRig, SimServer};
use crate::link::{Link, LinkEvent};
use crate::profile::Profile;

use super::app::App;
use super::update::{CalibMsg, Effect, Msg, update};
use super::view;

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
    /// Push a profile to the controllers on a thread; answer with [`Msg::Pushed`].
    fn push(&mut self, profile: Profile, reply: Sender<Msg>);
    /// Link events that arrived since the last call.
    fn drain(&mut self, out: &mut Vec<LinkEvent>);
}

/// The link to a rig (real, simulated or replayed), and the simulated rig when there is one.
pub struct LinkBackend {
    pub link: Link,
    pub rig: Option<Arc<Mutex<SimRig>>>,
    pub server: Option<SimServer>,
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
    fn push(&mut self, profile: Profile, reply: Sender<Msg>) {
        let handle = self.link.handle();
        std::thread::spawn(move || {
            let results = push_profile(&handle, &profile);
            let ok = results.iter().all(|r| r.result.is_ok());
            let lines = results
                .into_iter()
                .map(|r| match r.result {
                    Ok(()) => format!("{} ok", r.wire),
                    Err(e) => format!("{}: {e}", r.wire),
                })
                .collect();
            let _ = reply.send(Msg::Pushed { lines, ok });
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

/// `YYYYMMDDTHHMMSSZ` for a wall-clock time (UTC, proleptic Gregorian).
pub fn utc_stamp(t: SystemTime) -> String {
    let secs = t
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    let days = (secs / 86_400) as i64;
    let rem = secs % 86_400;
    // Howard Hinnant's civil_from_days.
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}{m:02}{d:02}T{:02}{:02}{:02}Z",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    )
}

/// Write `profile` as `<dir>/<robot>/<stamp>-<label>.yaml`, failing if that file exists.
pub fn write_new_profile(
    profile: &Profile,
    dir: &Path,
    label: &str,
    stamp: &str,
) -> Result<PathBuf, String> {
    let folder = dir.join(&profile.robot_name);
    std::fs::create_dir_all(&folder).map_err(|e| format!("{}: {e}", folder.display()))?;
    let path = folder.join(format!("{stamp}-{label}.yaml"));
    // Claim the name first: an earlier profile is never replaced.
    std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(&path)
        .map_err(|e| format!("{}: {e}", path.display()))?;
    profile.save(&path).map_err(|e| e.to_string())?;
    Ok(path)
}

fn start_calibration(job: u64, problem: Problem, options: Options, tx: Sender<Msg>) {
    std::thread::spawn(move || {
        let send = |event| {
            let _ = tx.send(Msg::Calib { job, event });
        };
        let result = calibrate(problem, Vec::new(), &options, &mut |e| match e {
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
        Effect::ClearFaults => backend.clear_faults(),
        Effect::Mode { wire, mode } => backend.set_mode(wire, mode),
        Effect::Positions(sp) => backend.positions(&sp),
        Effect::SimPull { wire, metres } => backend.sim_pull(wire, metres),
        Effect::SimAttach { wire } => backend.sim_attach(wire),
        Effect::Journal(text) => backend.journal_action(&text),
        Effect::JournalSample(sample) => {
            if let Err(e) = backend.journal_sample(&sample) {
                backend.journal_action(&format!("wizard.journal-error {e}"));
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
            label,
        } => {
            let stamp = utc_stamp(SystemTime::now());
            let _ = tx.send(Msg::Exported(write_new_profile(
                &profile, &dir, &label, &stamp,
            )));
        }
        Effect::Push(profile) => backend.push(*profile, tx.clone()),
        Effect::Quit => {}
    }
}

fn input_thread(tx: Sender<Msg>, stop: Arc<AtomicBool>) {
    std::thread::spawn(move || {
        while !stop.load(Ordering::Relaxed) {
            match event::poll(Duration::from_millis(50)) {
                Ok(true) => {
                    if let Ok(Event::Key(k)) = event::read()
                        && tx.send(Msg::Key(k)).is_err()
                    {
                        break;
                    }
                }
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
    let mut terminal = ratatui::init();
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
        if app.quit {
            return Ok(());
        }
        if last_draw.elapsed() >= FRAME {
            last_draw = Instant::now();
            terminal.draw(|f| view::draw(f, app))?;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn utc_stamps_known_instants() {
        assert_eq!(utc_stamp(UNIX_EPOCH), "19700101T000000Z");
        let t = UNIX_EPOCH + Duration::from_secs(1_797_205_968);
        assert_eq!(utc_stamp(t), "20261213T235248Z");
        let leap = UNIX_EPOCH + Duration::from_secs(951_782_400); // 2000-02-29
        assert_eq!(utc_stamp(leap), "20000229T000000Z");
    }
}
