//! End to end: `wirecal sim --pty` in a child process, the serial backend on the path it
//! prints. The same session as against the in-process simulator must see the same.

mod link_util;

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};

use link_util::*;
use wirecal::link::{Link, LinkConfig, PortSpec, SerialConfig};

#[test]
fn a_serial_session_against_wirecal_sim_pty_behaves_like_the_in_process_sim() {
    let mut child = Command::new(env!("CARGO_BIN_EXE_wirecal"))
        .args(["sim", "--pty", "--scenario"])
        .arg(fixture("lab-moved.yaml"))
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let path = line.trim().to_owned();
    assert!(path.starts_with("/dev/"), "{path:?}");

    let observed = {
        let link = Link::open(
            vec![PortSpec::Serial(SerialConfig::new(&path, 230_400))],
            LinkConfig::default(),
            None,
        )
        .unwrap();
        session(&link)
    };
    assert_eq!(observed, expected_session());

    // SIGTERM ends the simulator cleanly.
    // SAFETY: kill(2) on our own child's pid.
    let rc = unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGTERM) };
    assert_eq!(rc, 0);
    let status = child.wait().unwrap();
    assert!(status.success(), "{status:?}");
}
