//! End to end: the real binary inside tmux (send-keys / capture-pane), a whole
//! commissioning on the built-in simulated rig, and the profile it writes checked against
//! the scenario's truth. Then `--resume` on the session's journal. And the wizard over the
//! serial backend against `wirecal sim --pty`. Skipped, saying so, when tmux is not
//! installed.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use wirecal::profile::Profile;
use wirecal::session::samples_from_journal;

/// How many times longer than the figure given a wait may take (see [`Tmux::wait_for`]).
const PATIENCE: u64 = 4;

/// A private tmux server (its own socket), killed when the test ends. One per wizard run:
/// a server whose last session just ended may still be exiting, and a session started on
/// it then can vanish with it (an empty screen for the whole wait on a loaded CI machine).
struct Tmux {
    socket: String,
    session: String,
    /// Where the wizard's stderr goes, shown when a wait fails.
    stderr: Option<PathBuf>,
}

impl Tmux {
    fn run(&self, args: &[&str]) -> String {
        let out = Command::new("tmux")
            .arg("-L")
            .arg(&self.socket)
            .args(args)
            .output()
            .expect("run tmux");
        String::from_utf8_lossy(&out.stdout).into_owned()
    }

    fn start(&self, command: &str) {
        self.run(&[
            "new-session",
            "-d",
            "-s",
            &self.session,
            "-x",
            "160",
            "-y",
            "48",
            command,
        ]);
        let start = Instant::now();
        while !self.alive() {
            if start.elapsed() > Duration::from_secs(10) {
                panic!("tmux did not start `{command}`{}", self.stderr_text());
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    fn alive(&self) -> bool {
        Command::new("tmux")
            .args(["-L", &self.socket, "has-session", "-t", &self.session])
            .stderr(std::process::Stdio::null())
            .status()
            .is_ok_and(|s| s.success())
    }

    fn stderr_text(&self) -> String {
        match &self.stderr {
            Some(p) => format!(
                "\nthe wizard's stderr ({}):\n{}",
                p.display(),
                std::fs::read_to_string(p).unwrap_or_default()
            ),
            None => String::new(),
        }
    }

    fn keys(&self, keys: &[&str]) {
        for k in keys {
            self.run(&["send-keys", "-t", &self.session, k]);
            std::thread::sleep(Duration::from_millis(150));
        }
    }

    fn screen(&self) -> String {
        self.run(&["capture-pane", "-p", "-t", &self.session])
    }

    /// Wait until the screen shows `text`. The time allowed is `seconds` × [`PATIENCE`]: the
    /// figures in the calls are what an idle machine needs with room to spare; a CI machine
    /// running the whole suite in a debug build can be many times slower, and waiting longer
    /// costs nothing when the text comes.
    fn wait_for(&self, text: &str, seconds: u64) {
        let seconds = seconds * PATIENCE;
        let start = Instant::now();
        loop {
            let screen = self.screen();
            if screen.contains(text) {
                return;
            }
            if start.elapsed() > Duration::from_secs(seconds) {
                panic!(
                    "waited {seconds} s for `{text}`; the wizard is {}; the screen:\n{screen}{}",
                    if self.alive() { "running" } else { "gone" },
                    self.stderr_text()
                );
            }
            std::thread::sleep(Duration::from_millis(200));
        }
    }

    /// Step 4 after an E-stop or a resume: a jog is refused until `t` re-tensions the wires
    /// and they hold.
    fn retension(&self) {
        self.keys(&["g"]);
        self.wait_for("refused: re-tension the wires first (t)", 30);
        self.keys(&["t"]);
        self.wait_for("re-tensioned", 30);
        self.wait_for("idle (holding)", 30);
    }

    fn wait_for_step(&self, title: &str) {
        self.wait_for(title, 30);
    }

    /// Step 3 on the simulated operator: every wire attached by hand under impedance
    /// (`i`, pull, attach, confirm), then pretensioned; on to step 4.
    ///
    /// A winch whose own watchdog tripped while the loaded machine held the host up (a moteus
    /// or an ODrive then stops, as a real one does) shows IDLE in the middle of its
    /// attachment: the operator, as one would, puts it under impedance again and goes on.
    fn attach_all(&self, wires: usize, seconds: u64) {
        self.wait_for_step("3. Wire attachment");
        for w in 1..=wires {
            self.keys(&["i", "p", "a"]);
            let detected = format!("w{w}: attachment detected");
            let row = format!("│w{w} ");
            let start = Instant::now();
            let mut last_retry = Instant::now();
            loop {
                let screen = self.screen();
                if screen.contains(&detected) {
                    break;
                }
                let stopped = screen.lines().any(|l| {
                    l.starts_with(&row) && l.contains(" IDLE ") && l.contains("impedance")
                });
                if stopped && last_retry.elapsed() > Duration::from_secs(3) {
                    eprintln!(
                        "{}: w{w} stopped during its attachment; impedance again",
                        self.socket
                    );
                    self.keys(&["i", "p", "a"]);
                    last_retry = Instant::now();
                }
                if start.elapsed() > Duration::from_secs(seconds * PATIENCE) {
                    panic!(
                        "waited for `{detected}`; the wizard is {}; the screen:\n{screen}{}",
                        if self.alive() { "running" } else { "gone" },
                        self.stderr_text()
                    );
                }
                std::thread::sleep(Duration::from_millis(200));
            }
            self.keys(&["Enter"]);
        }
        self.keys(&["t"]);
        self.wait_for(&format!("{wires} of {wires} attached, pretensioned"), 30);
        self.keys(&["Tab"]);
        self.wait_for_step("4. Pose sequence");
    }

    /// Jog to each of `poses` and capture it.
    ///
    /// The operator re-tensions (`t`) and goes on when the wizard stops the motion because a
    /// winch stopped holding: a drive whose own watchdog tripped while the loaded machine
    /// held the host up for longer than its timeout (an ODrive then disarms, as a real one
    /// does). Any sample captured is still taken under tension control.
    fn capture(&self, poses: std::ops::RangeInclusive<usize>, seconds: u64) {
        for p in poses {
            let captured = format!("captured p{p} ");
            self.keys(&["g", "Enter"]);
            let start = Instant::now();
            loop {
                let screen = self.screen();
                if screen.contains(&captured) {
                    break;
                }
                if screen.contains("not holding: t re-tensions") {
                    eprintln!(
                        "{}: p{p}: the winches stopped holding; re-tensioning",
                        self.socket
                    );
                    self.keys(&["t"]);
                    self.wait_for("idle (holding)", 30);
                    self.keys(&["g", "Enter"]);
                }
                if start.elapsed() > Duration::from_secs(seconds * PATIENCE) {
                    panic!(
                        "waited for `{captured}`; the wizard is {}; the screen:\n{screen}{}",
                        if self.alive() { "running" } else { "gone" },
                        self.stderr_text()
                    );
                }
                std::thread::sleep(Duration::from_millis(200));
            }
        }
    }

    /// Step 4 → 5: calibrate, accept, and write the profile in step 6.
    fn calibrate_and_write(&self) {
        self.keys(&["Tab"]);
        self.wait_for_step("5. Calibration");
        self.wait_for("a accepts", 180);
        self.keys(&["a"]);
        self.wait_for_step("6. Export");
        self.keys(&["w"]);
        self.wait_for("written ", 20);
    }

    /// The wizard's telemetry flows, step 1 plans, and the operator goes on to step 3,
    /// puts a wire under impedance and quits: what a connected rig must allow.
    fn streams_and_reaches_attachment_then_quits(&self) {
        let screen = self.screen();
        assert!(!screen.contains(" 0 fr/s"), "no telemetry:\n{screen}");
        // Step 1 goes on once the pose plan is ready.
        self.wait_for("Poses to hold   12", 60);
        self.keys(&["Tab"]);
        self.wait_for("2. Winch placement", 30);
        self.keys(&["Tab"]);
        self.wait_for("3. Wire attachment", 30);
        self.keys(&["i"]);
        self.wait_for("IMP", 20);
        self.keys(&["q"]);
        self.wait_gone(20);
    }

    fn wait_gone(&self, seconds: u64) {
        let start = Instant::now();
        while self.alive() {
            if start.elapsed() > Duration::from_secs(seconds) {
                panic!("the wizard did not exit:\n{}", self.screen());
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}

impl Drop for Tmux {
    fn drop(&mut self) {
        let _ = Command::new("tmux")
            .args(["-L", &self.socket, "kill-server"])
            .output();
    }
}

/// Every anchor and offset of the profile written in `dir` within 5 mm of the lab scenario's
/// truth (printed per wire, `label` first); the profile.
fn written_profile_near_the_truth(dir: &Path, label: &str) -> Profile {
    let written = profiles_in(dir);
    assert_eq!(written.len(), 1, "{written:?}");
    let profile = Profile::load(&written[0]).unwrap();
    let truth = crate::wizard_util::scenario().truth;
    for (w, t) in profile.robot.wires.iter().zip(&truth.wires) {
        let da = (w.anchor - t.anchor).norm();
        let doff = (w.offset - t.offset).abs();
        eprintln!(
            "{label}{}: anchor error {:.2} mm, offset error {:.2} mm",
            w.name,
            da * 1e3,
            doff * 1e3
        );
        assert!(da < 0.005, "{}: anchor off by {da} m", w.name);
        assert!(doff < 0.005, "{}: offset off by {doff} m", w.name);
    }
    profile
}

fn tmux_available() -> bool {
    Command::new("tmux")
        .arg("-V")
        .output()
        .is_ok_and(|o| o.status.success())
}

fn profiles_in(dir: &Path) -> Vec<PathBuf> {
    std::fs::read_dir(dir)
        .map(|d| {
            d.filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.extension().is_some_and(|x| x == "yaml"))
                .collect()
        })
        .unwrap_or_default()
}

#[test]
fn a_whole_commissioning_on_the_built_in_sim_recovers_the_true_geometry() {
    if !tmux_available() {
        eprintln!("SKIPPED wizard_e2e: tmux is not on PATH (apt-get install tmux)");
        return;
    }
    let out = std::env::temp_dir().join(format!("wirecal-e2e-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    std::fs::create_dir_all(&out).unwrap();
    let bin = env!("CARGO_BIN_EXE_wirecal");
    let tmux = |run: &str| Tmux {
        socket: format!("wirecal-e2e-{run}-{}", std::process::id()),
        session: "wizard".into(),
        stderr: Some(out.join("stderr")),
    };
    let t = tmux("first");
    // exec: the pane's process is the wizard (killed with -9 below).
    t.start(&format!(
        "exec {bin} wizard --out-dir {} 2>{}",
        out.display(),
        out.join("stderr").display()
    ));
    t.wait_for("fr/s", 20);
    t.wait_for("Poses to hold   12", 20);
    // 1 → 2 → 3.
    t.keys(&["Tab", "Tab"]);
    t.attach_all(8, 20);
    for p in 1..=6 {
        t.keys(&["g", "Enter"]);
        t.wait_for(&format!("captured p{p} "), 60);
        if p == 3 {
            // An E-stop mid-jog: once cleared, nothing moves until the wires are
            // re-tensioned.
            t.keys(&["g", "Space"]);
            t.wait_for("E-STOP · R then y clears it", 30);
            t.keys(&["R", "y"]);
            t.wait_for("emergency stop cleared", 30);
            t.retension();
        }
    }
    // A crash (kill -9) after six samples, and --resume: the journal says the wires were
    // pretensioned, the rig (a new simulator: every winch IDLE) says they are not.
    let pid = t.run(&["display-message", "-p", "-t", &t.session, "#{pane_pid}"]);
    let killed = Command::new("kill")
        .args(["-9", pid.trim()])
        .status()
        .unwrap();
    assert!(killed.success(), "kill -9 {pid}");
    t.wait_gone(20);
    let journal = std::fs::read_dir(out.join("sessions"))
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .next()
        .unwrap();
    let t = tmux("resumed");
    t.start(&format!(
        "exec {bin} wizard --out-dir {} --resume {} 2>>{}",
        out.display(),
        journal.display(),
        out.join("stderr").display()
    ));
    t.wait_for("resumed: 6 of 6 journaled samples restored, at step 4", 60);
    t.wait_for("w1 IDLE", 20);
    t.wait_for("next   p7", 60);
    t.retension();
    t.capture(7..=12, 60);
    t.calibrate_and_write();
    t.keys(&["p"]);
    t.wait_for("push into the controllers?", 30);
    t.keys(&["y"]);
    t.wait_for("pushed to every controller and verified", 30);
    // An emergency stop and its clear, on the way out.
    t.keys(&["Space"]);
    t.wait_for("E-STOP", 30);
    t.keys(&["R", "y"]);
    t.wait_for("emergency stop cleared", 30);
    t.keys(&["q"]);
    t.wait_gone(20);

    // The scenario moved three anchors by 13 to 23 cm and re-homed w6 by 35 cm. The plan
    // predicts at most 8 mm 1σ assuming the profile's default 1 mm reading noise; the
    // scenario's readings carry 0.2 mm and each sample averages a 1 s dwell at 50 Hz, as it
    // does the pose sensor's 0.5 mm / 1 mrad, so the 1σ here is well under a millimetre
    // (runs land within 1 mm). 5 mm is many σ, yet a twentieth of the smallest move.
    let profile = written_profile_near_the_truth(&out.join("lab-8x4m"), "");
    assert_eq!(profile.label, "recommissioning");
    assert!(profile.calibration.is_some());
    // The journal holds every sample.
    let journals = std::fs::read_dir(out.join("sessions"))
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .collect::<Vec<_>>();
    assert_eq!(journals.len(), 1);
    let samples = samples_from_journal(&journals[0]).unwrap();
    assert_eq!(samples.len(), 12);
    // Its size: the nodes' streamed frames are thinned (before: 4 to 5 MB a minute). This
    // session jogs nearly all the time, and every host frame (POS to each winch at 20 Hz)
    // and its ACK is kept: about 1.4 MB a minute here, 0.4 MB a minute idle.
    let bytes = std::fs::metadata(&journals[0]).unwrap().len() as f64;
    let contents = wirecal::session::journal::read_journal(&journals[0]).unwrap();
    let seconds: f64 = contents
        .records
        .windows(2)
        .map(|w| (w[1].1.t - w[0].1.t).max(0.0))
        .sum();
    let per_minute = bytes / seconds.max(1.0) * 60.0 / 1e6;
    eprintln!(
        "journal: {:.2} MB over {seconds:.0} s of session: {per_minute:.2} MB/min",
        bytes / 1e6
    );
    assert!(per_minute < 2.0, "{per_minute:.2} MB/min");

    // --resume: the session comes back at the calibration with its 12 samples; they were
    // exported and pushed, so quitting does not ask about unexported samples.
    let t = tmux("again");
    t.start(&format!(
        "{bin} wizard --out-dir {} --resume {} 2>>{}",
        out.display(),
        journals[0].display(),
        out.join("stderr").display()
    ));
    t.wait_for("resumed: 12 of 12 journaled samples restored", 60);
    t.wait_for("a accepts", 180);
    t.keys(&["q"]);
    t.wait_gone(20);
    assert_eq!(
        profiles_in(&out.join("lab-8x4m")).len(),
        1,
        "nothing overwritten"
    );
    let _ = std::fs::remove_dir_all(&out);
}

/// The wizard over the real serial backend: `wirecal sim --pty` serves the rig on a
/// pseudo-terminal, the wizard opens it with `--port`, streams telemetry and commands a
/// winch into impedance mode.
#[test]
fn the_wizard_drives_a_rig_over_a_serial_port() {
    if !tmux_available() {
        eprintln!("SKIPPED wizard_e2e: tmux is not on PATH (apt-get install tmux)");
        return;
    }
    use std::io::{BufRead, BufReader};
    let bin = env!("CARGO_BIN_EXE_wirecal");
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut sim = Command::new(bin)
        .args(["sim", "--pty", "--scenario"])
        .arg(root.join("fixtures/sim/lab-moved.yaml"))
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("start the simulated rig");
    let mut line = String::new();
    BufReader::new(sim.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let port = line.trim().to_owned();
    assert!(port.starts_with("/dev/"), "{port}");
    let out = std::env::temp_dir().join(format!("wirecal-e2e-port-{}", std::process::id()));
    std::fs::create_dir_all(&out).unwrap();
    let t = Tmux {
        socket: format!("wirecal-e2e-port-{}", std::process::id()),
        session: "wizard".into(),
        stderr: None,
    };
    t.start(&format!(
        "{bin} wizard --port {port} --profile {} --out-dir {}",
        root.join("profiles/lab-8x4m.yaml").display(),
        out.display()
    ));
    t.wait_for(&format!("serial {port}"), 20);
    t.wait_for("watchdog ok", 20);
    t.streams_and_reaches_attachment_then_quits();
    let _ = sim.kill();
    let _ = sim.wait();
    let _ = std::fs::remove_dir_all(&out);
}

/// `wizard --replay`: a short recorded session (the built-in sim) played back at its
/// recorded pace, so the wizard shows the rig as it was.
#[test]
fn the_wizard_replays_a_recorded_session() {
    if !tmux_available() {
        eprintln!("SKIPPED wizard_e2e: tmux is not on PATH (apt-get install tmux)");
        return;
    }
    let bin = env!("CARGO_BIN_EXE_wirecal");
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let out = std::env::temp_dir().join(format!("wirecal-e2e-replay-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    std::fs::create_dir_all(&out).unwrap();
    let live = Tmux {
        socket: format!("wirecal-e2e-rec-{}", std::process::id()),
        session: "wizard".into(),
        stderr: None,
    };
    live.start(&format!("{bin} wizard --out-dir {}", out.display()));
    live.wait_for("watchdog ok", 30);
    std::thread::sleep(Duration::from_secs(5));
    live.keys(&["q"]);
    live.wait_gone(20);
    let journal: Vec<PathBuf> = std::fs::read_dir(out.join("sessions"))
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "jsonl"))
        .collect();
    assert_eq!(journal.len(), 1, "{journal:?}");
    let replay = Tmux {
        socket: format!("wirecal-e2e-replay-{}", std::process::id()),
        session: "wizard".into(),
        stderr: None,
    };
    replay.start(&format!(
        "{bin} wizard --replay {} --profile {} --out-dir {}",
        journal[0].display(),
        root.join("profiles/lab-8x4m.yaml").display(),
        out.join("replayed").display()
    ));
    replay.wait_for("replay ", 20);
    // Frames arrive as they were recorded: watch for them while they play (on a busy
    // machine the playback may start late or end early; one frame rate above 0 suffices).
    let start = Instant::now();
    let mut screen = replay.screen();
    while !screen.contains("fr/s") || screen.contains(" 0 fr/s") {
        assert!(
            start.elapsed() < Duration::from_secs(40),
            "nothing played back:\n{screen}"
        );
        std::thread::sleep(Duration::from_millis(100));
        screen = replay.screen();
    }
    replay.keys(&["q"]);
    replay.wait_gone(20);
    let _ = std::fs::remove_dir_all(&out);
}

/// A whole commissioning in tmux with every winch behind a simulated drive of `kind`
/// (`odrive`, `moteus`: the drive's adapter between the wizard and the simulated drives):
/// the profile it writes has the scenario's true geometry, every anchor and offset within
/// 5 mm.
fn a_whole_commissioning_on_simulated(kind: &str) {
    if !tmux_available() {
        eprintln!("SKIPPED wizard_e2e: tmux is not on PATH (apt-get install tmux)");
        return;
    }
    let tag = format!("wirecal-e2e-{kind}-{}", std::process::id());
    let out = std::env::temp_dir().join(&tag);
    let _ = std::fs::remove_dir_all(&out);
    std::fs::create_dir_all(&out).unwrap();
    let bin = env!("CARGO_BIN_EXE_wirecal");
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let t = Tmux {
        socket: tag,
        session: "wizard".into(),
        stderr: Some(out.join("stderr")),
    };
    t.start(&format!(
        "exec {bin} wizard --sim {} --as {kind} --out-dir {} 2>{}",
        root.join("fixtures/sim/lab-moved.yaml").display(),
        out.display(),
        out.join("stderr").display()
    ));
    t.wait_for(&format!("as {kind}"), 20);
    t.wait_for("watchdog ok", 30);
    t.wait_for("Poses to hold   12", 60);
    t.keys(&["Tab", "Tab"]);
    t.attach_all(8, 30);
    t.capture(1..=12, 90);
    t.calibrate_and_write();
    t.keys(&["q"]);
    t.wait_gone(20);
    written_profile_near_the_truth(&out.join("lab-8x4m"), &format!("{kind} "));
    let _ = std::fs::remove_dir_all(&out);
}

/// Every winch behind a simulated ODrive board (firmware 0.5.x, the ODrive adapter on each
/// board). Once ignored: a CI run had w4's anchor 13 mm off. The cause was a position
/// command resent by the link after the hold's tension command (the adapter answered late
/// on a loaded machine), carried out last, so the pose was captured with w4 holding the
/// nominal model's length (`link_faults::a_superseded_mode_command_is_not_sent_again`,
/// `wizard_update::a_winch_not_under_tension_control_holds_the_capture`).
#[test]
fn a_whole_commissioning_on_simulated_odrive_winches_recovers_the_true_geometry() {
    a_whole_commissioning_on_simulated("odrive");
}

/// Every winch behind a simulated moteus controller on one simulated fdcanusb.
#[test]
fn a_whole_commissioning_on_simulated_moteus_winches_recovers_the_true_geometry() {
    a_whole_commissioning_on_simulated("moteus");
}

/// `wizard --rig` on `wirecal sim --pty --as odrive`: the rig file's ODrive boards and pose
/// sensor on their ptys, telemetry streaming, a winch commanded into impedance.
#[test]
fn the_wizard_drives_odrive_winches_through_a_rig_file() {
    if !tmux_available() {
        eprintln!("SKIPPED wizard_e2e: tmux is not on PATH (apt-get install tmux)");
        return;
    }
    use std::io::{BufRead, BufReader};
    let bin = env!("CARGO_BIN_EXE_wirecal");
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let out = std::env::temp_dir().join(format!("wirecal-e2e-rig-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    std::fs::create_dir_all(&out).unwrap();
    let rig = out.join("rig.yaml");
    let mut sim = Command::new(bin)
        .args(["sim", "--pty", "--as", "odrive", "--scenario"])
        .arg(root.join("fixtures/sim/lab-moved.yaml"))
        .arg("--write-rig")
        .arg(&rig)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("start the simulated ODrives");
    let mut line = String::new();
    BufReader::new(sim.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    assert!(line.starts_with("/dev/"), "{line}");
    let t = Tmux {
        socket: format!("wirecal-e2e-rig-{}", std::process::id()),
        session: "wizard".into(),
        stderr: Some(out.join("stderr")),
    };
    t.start(&format!(
        "{bin} wizard --rig {} --profile {} --out-dir {} 2>{}",
        rig.display(),
        root.join("profiles/lab-8x4m.yaml").display(),
        out.display(),
        out.join("stderr").display()
    ));
    t.wait_for("rig ", 20);
    t.wait_for("watchdog ok", 30);
    t.streams_and_reaches_attachment_then_quits();
    let _ = sim.kill();
    let _ = sim.wait();
    let _ = std::fs::remove_dir_all(&out);
}
