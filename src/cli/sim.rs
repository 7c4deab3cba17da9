//! `sim`: the simulated rig, described by a scenario file (`wirecal-session(5)` documents the
//! format). With `--pty` it serves the protocol on a pseudo-terminal until it is stopped, so
//! that a serial session can run against it end to end.

use std::fmt::Write as _;
use std::io::Write as _;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use super::{CliError, Output};
use crate::link::transport::Pty;
use crate::sim::{Scenario, SimRig, SimServer};

/// Run a simulated rig from a scenario file; with --pty, serve it on a pseudo-terminal
#[derive(Debug, clap::Args)]
#[command(
    long_about = "Run a simulated rig: one winch controller per wire (addresses 1..n) and an \
                  optional pose sensor, with a robot whose true geometry differs from the \
                  nominal profile as the scenario file says (see wirecal-session(5)).\n\n\
                  Without --pty, print what the scenario changes. With --pty, open a \
                  pseudo-terminal, print its path (e.g. /dev/pts/7) on stdout and serve the \
                  protocol there (wirecal-protocol(7)) until SIGINT or SIGTERM."
)]
pub struct Args {
    /// Scenario file (YAML, format wirecal-sim/1)
    #[arg(long)]
    pub scenario: PathBuf,
    /// Serve the protocol on a pseudo-terminal until stopped
    #[arg(long)]
    pub pty: bool,
    /// Seed for the noise, instead of the scenario's
    #[arg(long)]
    pub seed: Option<u64>,
}

static STOP: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    // Only an atomic store: async-signal-safe.
    STOP.store(true, Ordering::Relaxed);
}

pub fn run(args: &Args) -> Result<Output, CliError> {
    let mut scenario = Scenario::load(&args.scenario).map_err(CliError::input)?;
    if let Some(seed) = args.seed {
        scenario.seed = seed;
    }
    if !args.pty {
        return Ok(summary(&scenario).into());
    }
    let pty = Pty::open().map_err(CliError::failed)?;
    let path = pty.path().display().to_string();
    let (master, guard) = pty.into_parts();
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe {
        libc::signal(
            libc::SIGINT,
            on_signal as extern "C" fn(libc::c_int) as libc::sighandler_t,
        );
        libc::signal(
            libc::SIGTERM,
            on_signal as extern "C" fn(libc::c_int) as libc::sighandler_t,
        );
    }
    let server = SimServer::spawn(SimRig::new(&scenario), master);
    // The path goes out at once (the command's output is otherwise printed when it ends), so
    // that a script can read it and connect.
    let mut stdout = std::io::stdout();
    let _ = writeln!(stdout, "{path}");
    let _ = stdout.flush();
    eprintln!(
        "wirecal: simulating {} ({} winches at 1–{}{}) on {path}; stop with Ctrl-C",
        scenario.nominal.robot_name,
        scenario.truth.wire_count(),
        scenario.truth.wire_count(),
        scenario
            .pose_sensor
            .map(|s| format!(", pose sensor at {}", s.address))
            .unwrap_or_default()
    );
    while !STOP.load(Ordering::Relaxed) {
        std::thread::sleep(Duration::from_millis(50));
    }
    server.stop();
    drop(guard);
    Ok(String::new().into())
}

fn summary(s: &Scenario) -> String {
    let mut out = String::new();
    let _ = writeln!(out, "robot        {}", s.nominal.robot_name);
    let _ = writeln!(out, "seed         {}", s.seed);
    let _ = writeln!(
        out,
        "noise        length {} m, tension {} N (1σ)",
        s.length_noise, s.tension_noise
    );
    match s.pose_sensor {
        Some(p) => {
            let _ = writeln!(
                out,
                "pose sensor  address {}, σ {} m, {} rad",
                p.address, p.sigma_position, p.sigma_orientation
            );
        }
        None => {
            let _ = writeln!(out, "pose sensor  none");
        }
    }
    let p = s.start_pose.to_array().map(|v| format!("{:.4}", v + 0.0));
    let _ = writeln!(out, "start pose   [{}] (m, rad)", p.join(", "));
    let _ = writeln!(
        out,
        "{:<8} {:>4}  {:>26}  {:>26}  {:>10}",
        "wire", "addr", "anchor moved m", "attachment moved m", "rehomed m"
    );
    for (i, (t, n)) in s.truth.wires.iter().zip(&s.nominal.robot.wires).enumerate() {
        let da = t.anchor - n.anchor;
        let db = t.attachment - n.attachment;
        let _ = writeln!(
            out,
            "{:<8} {:>4}  [{:>7.3} {:>7.3} {:>7.3}]  [{:>7.3} {:>7.3} {:>7.3}]  {:>10.4}",
            n.name,
            i + 1,
            da.x,
            da.y,
            da.z,
            db.x,
            db.y,
            db.z,
            s.rehoming[i]
        );
    }
    out
}
