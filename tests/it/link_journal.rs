//! The session journal (append, fsync at samples, reading back with a truncated last line or
//! a corrupt one) and replay of a recorded session, including divergence.

use std::io::Write as _;
use std::path::PathBuf;
use std::time::Duration;

use crate::link_util::*;
use wirecal::link::protocol::{Address, Message, keys};
use wirecal::link::{Link, LinkConfig, LinkEvent, PortSpec, pipe_pair};
use wirecal::model::Pose;
use wirecal::model::{ExternalPose, Sample};
use wirecal::session::journal::Entry;
use wirecal::session::{
    Journal, JournalError, ReplayTransport, read_journal, samples_from_journal,
};
use wirecal::sim::{SimRig, SimServer};

fn tempdir(tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("wirecal-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn sample(id: &str, external: bool) -> Sample {
    Sample {
        id: id.into(),
        readings: vec![1.25, 2.5, 0.1 + 0.2, -0.0],
        tensions: Some(vec![50.0, 51.5, 49.0, 50.25]),
        external: external.then(|| ExternalPose {
            pose: Pose::from_array([0.1, -0.2, 1.3, 0.01, 0.0, -0.02]),
            sigma_position: Some(0.0005),
            sigma_orientation: None,
        }),
    }
}

#[test]
fn samples_survive_reopening_a_crash_mid_line_and_are_read_back_exactly() {
    let dir = tempdir("journal");
    let path = dir.join("session.jsonl");
    {
        let mut j = Journal::open(&path).unwrap();
        j.record_frame(
            wirecal::session::journal::Direction::Tx,
            0,
            "$1,0,0,HOLD*0000\n",
        )
        .unwrap();
        j.record_action("attach w1").unwrap();
        j.record_sample(&sample("p1", true)).unwrap();
        // No drop: record_sample alone must have put everything on disk.
        std::mem::forget(j);
    }
    let on_disk = std::fs::read_to_string(&path).unwrap();
    assert_eq!(on_disk.lines().count(), 4, "{on_disk}");
    {
        // A second session appends.
        let mut j = Journal::open(&path).unwrap();
        j.record_sample(&sample("p2", false)).unwrap();
    }
    // A crash in the middle of a line.
    let mut f = std::fs::OpenOptions::new()
        .append(true)
        .open(&path)
        .unwrap();
    f.write_all(br#"{"t":0.5,"kind":"sample","id":"p3","readi"#)
        .unwrap();
    drop(f);

    let contents = read_journal(&path).unwrap();
    assert!(contents.truncated_last_line());
    let kinds: Vec<&str> = contents
        .records
        .iter()
        .map(|(_, r)| match r.entry {
            Entry::Session { .. } => "session",
            Entry::Tx { .. } => "tx",
            Entry::Rx { .. } => "rx",
            Entry::Action { .. } => "action",
            Entry::Sample { .. } => "sample",
        })
        .collect();
    assert_eq!(
        kinds,
        ["session", "tx", "action", "sample", "session", "sample"]
    );
    assert!(contents.records.windows(2).all(|w| w[0].0 < w[1].0));
    let samples = samples_from_journal(&path).unwrap();
    let original = [sample("p1", true), sample("p2", false)];
    assert_eq!(samples.len(), 2);
    for (got, want) in samples.iter().zip(&original) {
        assert_eq!(got.id, want.id);
        assert_eq!(got.readings, want.readings);
        assert_eq!(got.tensions, want.tensions);
        match (&got.external, &want.external) {
            (Some(g), Some(w)) => {
                assert!(g.pose.difference(&w.pose).norm() < 1e-15);
                assert_eq!(g.sigma_position, w.sigma_position);
                assert_eq!(g.sigma_orientation, w.sigma_orientation);
            }
            (None, None) => {}
            other => panic!("{other:?}"),
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_corrupt_line_that_is_not_the_last_is_an_error_naming_it() {
    let dir = tempdir("corrupt");
    let path = dir.join("session.jsonl");
    {
        let mut j = Journal::open(&path).unwrap();
        j.record_action("one").unwrap();
        j.record_action("two").unwrap();
    }
    let text = std::fs::read_to_string(&path).unwrap();
    let mut lines: Vec<&str> = text.lines().collect();
    lines[1] = r#"{"t":0.1,"kind":"action","tex"#;
    std::fs::write(&path, lines.join("\n") + "\n").unwrap();
    match read_journal(&path) {
        Err(JournalError::Corrupt { line, path: p, .. }) => {
            assert_eq!(line, 2);
            assert_eq!(p, path);
        }
        other => panic!("{other:?}"),
    }
    // Cut short but with its newline written: not a crash mid-write, so an error too.
    std::fs::write(&path, format!("{}\n{}\n", lines[0], r#"{"t":0.2,"kind":"#)).unwrap();
    assert!(matches!(
        read_journal(&path),
        Err(JournalError::Corrupt { line: 2, .. })
    ));
    let _ = std::fs::remove_dir_all(&dir);
}

/// A short scripted session; `speed` is the value written, to make a diverging run.
fn script(link: &Link, speed: f64) -> Result<(), wirecal::link::LinkError> {
    link.hello(Address(1))?;
    link.hello(Address(2))?;
    link.set_mode(Address(1), Message::Hold)?;
    link.get(Address(2), keys::SPEED_MAX)?;
    link.set(Address(2), keys::SPEED_MAX, speed)?;
    link.save(Address(2))?;
    link.record_action("done");
    Ok(())
}

#[test]
fn a_recorded_session_replays_and_a_diverging_host_is_stopped_at_the_line() {
    let dir = tempdir("replay");
    let path = dir.join("session.jsonl");
    {
        let (host, rig_end) = pipe_pair();
        let _server = SimServer::spawn(SimRig::new(&lab()), rig_end);
        let link = Link::open(
            vec![PortSpec::Transport(Box::new(host))],
            LinkConfig::default(),
            Some(Box::new(Journal::open(&path).unwrap())),
        )
        .unwrap();
        script(&link, 0.4).unwrap();
    }
    let recorded = read_journal(&path).unwrap();
    assert!(
        recorded
            .records
            .iter()
            .any(|(_, r)| matches!(r.entry, Entry::Rx { .. }))
    );

    // The same script replays without a simulator; no heartbeats this time, so the host's
    // sequence numbers differ from the recording's.
    let replay_config = LinkConfig {
        heartbeat: None,
        ..LinkConfig::default()
    };
    let replay = ReplayTransport::from_journal(&path, 0).unwrap();
    let divergence = replay.divergence();
    {
        let link = Link::open(
            vec![PortSpec::Transport(Box::new(replay))],
            replay_config,
            None,
        )
        .unwrap();
        script(&link, 0.4).unwrap();
    }
    assert_eq!(*divergence.lock().unwrap(), None);

    // A host that writes another value is stopped, with the line and both frames.
    let replay = ReplayTransport::from_journal(&path, 0).unwrap();
    let divergence = replay.divergence();
    let link = Link::open(
        vec![PortSpec::Transport(Box::new(replay))],
        replay_config,
        None,
    )
    .unwrap();
    assert!(script(&link, 0.45).is_err());
    let reason = wait_for(&link, |e| match e {
        LinkEvent::PortLost { reason, .. } => Some(reason.clone()),
        _ => None,
    })
    .unwrap();
    let d = divergence.lock().unwrap().clone().expect("divergence");
    assert!(d.expected.contains("SET,speed.max,0.4*"), "{d:?}");
    assert!(d.actual.contains("SET,speed.max,0.45*"), "{d:?}");
    let text = std::fs::read_to_string(&path).unwrap();
    let line = text.lines().nth(d.line - 1).unwrap();
    assert!(
        line.contains(r#""kind":"tx""#) && line.contains("SET,speed.max,0.4*"),
        "{line}"
    );
    assert!(reason.contains(&format!("line {}", d.line)), "{reason}");
    assert!(reason.contains(&d.expected) && reason.contains(&d.actual));
    drop(link);
    std::thread::sleep(Duration::from_millis(1));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn paced_replay_hands_out_frames_no_earlier_than_recorded() {
    use std::time::{Duration, Instant};
    use wirecal::link::Transport;
    use wirecal::link::protocol::{Address, Frame, Message, Mode, Telemetry};
    let tlm = |seq: u16| {
        Frame {
            dst: Address(0),
            src: Address(1),
            seq,
            body: Message::Telemetry(Telemetry {
                time_us: 0,
                length: 2.0,
                speed: 0.0,
                tension: Some(50.0),
                mode: Mode::Idle,
                faults: wirecal::link::protocol::Faults(0),
            }),
        }
        .to_line()
        .unwrap()
    };
    let rate = Frame {
        dst: Address(255),
        src: Address(0),
        seq: 0,
        body: Message::Rate { hz: 50 },
    }
    .to_line()
    .unwrap();
    let dir = std::env::temp_dir().join(format!("wirecal-paced-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("s.jsonl");
    let line = |t: f64, kind: &str, frame: &str| {
        format!(
            "{{\"t\":{t},\"kind\":\"{kind}\",\"port\":0,\"line\":{}}}\n",
            serde_json::to_string(frame.trim_end()).unwrap()
        )
    };
    let text = [
        line(0.0, "tx", &rate),
        line(0.01, "rx", &tlm(1)),
        line(0.6, "rx", &tlm(2)),
    ]
    .concat();
    std::fs::write(&path, text).unwrap();
    let mut t = ReplayTransport::from_journal(&path, 0).unwrap().paced();
    let start = Instant::now();
    t.write_all(rate.as_bytes()).unwrap();
    let mut buf = [0u8; 4096];
    let mut got = String::new();
    while start.elapsed() < Duration::from_millis(200) {
        let n = t.read(&mut buf, Duration::from_millis(5)).unwrap();
        got.push_str(&String::from_utf8_lossy(&buf[..n]));
    }
    assert_eq!(
        got.matches("TLM").count(),
        1,
        "only the first frame is due: {got}"
    );
    while start.elapsed() < Duration::from_secs(3) && got.matches("TLM").count() < 2 {
        let n = t.read(&mut buf, Duration::from_millis(5)).unwrap();
        got.push_str(&String::from_utf8_lossy(&buf[..n]));
    }
    assert_eq!(got.matches("TLM").count(), 2);
    assert!(
        start.elapsed() >= Duration::from_millis(590),
        "the second came early"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Repeated position setpoints (the wizard repeats unchanged ones on a timer) are timing:
/// skipped on both sides, so a recording with more or fewer repeats than the host sends
/// replays; a changed setpoint is still compared.
#[test]
fn repeated_setpoints_are_not_compared_but_changed_ones_are() {
    use wirecal::link::Transport;
    use wirecal::link::protocol::Frame;
    let pos = |seq: u16, length: f64| {
        Frame {
            dst: Address(1),
            src: Address(0),
            seq,
            body: Message::Position { length },
        }
        .to_line()
        .unwrap()
    };
    let dir = tempdir("setpoint-repeats");
    let path = dir.join("s.jsonl");
    let line = |t: f64, frame: &str| {
        format!(
            "{{\"t\":{t},\"kind\":\"tx\",\"port\":0,\"line\":{}}}\n",
            serde_json::to_string(frame.trim_end()).unwrap()
        )
    };
    // Recorded: 2.0 three times (repeats), then 2.1.
    let text = [
        line(0.0, &pos(1, 2.0)),
        line(0.05, &pos(2, 2.0)),
        line(1.05, &pos(3, 2.0)),
        line(1.1, &pos(4, 2.1)),
    ]
    .concat();
    std::fs::write(&path, text).unwrap();
    // The host sends 2.0 once, then 2.0 five times more, then 2.1.
    let mut t = ReplayTransport::from_journal(&path, 0).unwrap();
    for seq in 10..16 {
        t.write_all(pos(seq, 2.0).as_bytes()).unwrap();
    }
    t.write_all(pos(16, 2.1).as_bytes()).unwrap();
    assert!(t.finished());
    assert_eq!(*t.divergence().lock().unwrap(), None);
    // A host that sends another length diverges, naming the recorded frame.
    let mut t = ReplayTransport::from_journal(&path, 0).unwrap();
    t.write_all(pos(10, 2.0).as_bytes()).unwrap();
    assert!(t.write_all(pos(11, 2.2).as_bytes()).is_err());
    let d = t.divergence().lock().unwrap().clone().expect("divergence");
    assert_eq!(d.line, 4, "{d:?}");
    std::fs::remove_dir_all(&dir).unwrap();
}
