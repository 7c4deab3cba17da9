//! Replaying a recorded session: a [`Transport`] that plays a journal's received frames back
//! in order and checks every frame the host sends against the recording.
//!
//! The recording is walked in journal order. Reads hand out the received frames up to the
//! next recorded host frame; then nothing more arrives until the host sends that frame. A
//! host frame that differs from the recording stops the replay with a [`Divergence`] naming
//! the journal line and both frames.
//!
//! What depends on wall-clock timing is not compared: heartbeats (`HB`) on either side are
//! skipped, and so are recorded retries (a host frame repeating an earlier one with the same
//! sequence number), and so are repeated position setpoints (a `POS` to a node with the
//! same length as the last `POS` to it: the wizard repeats unchanged setpoints on a timer).
//! Since heartbeats take sequence numbers too, the host's sequence numbers
//! may differ from the recorded ones: they are compared as a mapping (the first host frame
//! matched to a recorded one fixes it), and recorded answers are renumbered to the host's.

use std::collections::HashMap;
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use super::journal::{Entry, JournalContents, JournalError, read_journal};
use crate::link::protocol::{Address, Decoder, Frame, Message};
use crate::link::transport::{Transport, TransportError};

/// The host sent something other than what the recording holds.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "replay diverged at journal line {line}: the recording has {expected}, the host sent {actual}"
)]
pub struct Divergence {
    /// 1-based line of the journal with the expected frame (0: past the end).
    pub line: usize,
    /// The recorded frame, or `end of recording`.
    pub expected: String,
    /// The frame the host sent.
    pub actual: String,
}

#[derive(Debug, Clone)]
struct Step {
    line: usize,
    /// Seconds since the session started, as recorded.
    t: f64,
    tx: bool,
    text: String,
    frame: Frame,
}

/// Plays a recorded session back. Cloning [`ReplayTransport::divergence`] before handing the
/// transport to a link lets the caller see why a replay stopped.
pub struct ReplayTransport {
    steps: Vec<Step>,
    next: usize,
    decoder: Decoder,
    /// Recorded host sequence number → the host's.
    seq_map: HashMap<u16, u16>,
    outbox: Vec<u8>,
    divergence: Arc<Mutex<Option<Divergence>>>,
    /// The last position setpoint the host sent to each node (its repeats are skipped).
    host_setpoints: HashMap<Address, Message>,
    /// With pacing, received frames come out no earlier than they came in, counted from the
    /// first read: the host's clock-driven logic (settling, dwell times) then sees the
    /// session as it was. Without, as fast as the host reads.
    paced_from: Option<Option<std::time::Instant>>,
}

impl ReplayTransport {
    /// Load the frames of port `port` from a journal.
    pub fn from_journal(path: &Path, port: usize) -> Result<ReplayTransport, JournalError> {
        ReplayTransport::from_contents(path, &read_journal(path)?, port)
    }

    /// Load the frames of port `port` from a journal read already (`path` names it in
    /// errors).
    pub fn from_contents(
        path: &Path,
        contents: &JournalContents,
        port: usize,
    ) -> Result<ReplayTransport, JournalError> {
        let mut steps = Vec::new();
        let mut seen_tx: Vec<Frame> = Vec::new();
        let mut setpoints: HashMap<Address, Message> = HashMap::new();
        for (line, record) in &contents.records {
            let line = *line;
            let (tx, text) = match &record.entry {
                Entry::Tx { port: p, line } if *p == port => (true, line.clone()),
                Entry::Rx { port: p, line } if *p == port => (false, line.clone()),
                _ => continue,
            };
            let frame =
                Frame::decode(text.trim_end().as_bytes()).map_err(|e| JournalError::Corrupt {
                    path: path.to_owned(),
                    line,
                    message: format!("frame `{text}`: {e}"),
                })?;
            if tx {
                if frame.body == Message::Heartbeat {
                    continue;
                }
                // A retry repeats an earlier frame exactly.
                if seen_tx.contains(&frame) || repeats_setpoint(&mut setpoints, &frame) {
                    continue;
                }
                seen_tx.push(frame);
            }
            steps.push(Step {
                line,
                t: record.t,
                tx,
                text,
                frame,
            });
        }
        Ok(ReplayTransport {
            steps,
            next: 0,
            decoder: Decoder::new(),
            seq_map: HashMap::new(),
            outbox: Vec::new(),
            divergence: Arc::new(Mutex::new(None)),
            host_setpoints: HashMap::new(),
            paced_from: None,
        })
    }

    /// Play received frames at the pace they were recorded (for a person watching).
    pub fn paced(mut self) -> Self {
        self.paced_from = Some(None);
        self
    }

    /// Where the divergence, if any, is reported.
    pub fn divergence(&self) -> Arc<Mutex<Option<Divergence>>> {
        Arc::clone(&self.divergence)
    }

    /// Whether every recorded frame has been played and matched.
    pub fn finished(&self) -> bool {
        self.next >= self.steps.len()
    }

    fn diverge(&mut self, d: Divergence) -> TransportError {
        let message = d.to_string();
        *self.divergence.lock().unwrap_or_else(|e| e.into_inner()) = Some(d);
        TransportError(message)
    }

    /// Queue the received frames up to the next recorded host frame.
    /// `all`: regardless of pacing (the host sent its next frame: it is ahead of the
    /// recording, which catches up).
    fn play_received(&mut self, all: bool) {
        let due = match &mut self.paced_from {
            _ if all => f64::INFINITY,
            None => f64::INFINITY,
            Some(start) => start
                .get_or_insert_with(std::time::Instant::now)
                .elapsed()
                .as_secs_f64(),
        };
        let first = self.steps.first().map(|s| s.t).unwrap_or(0.0);
        while let Some(step) = self
            .steps
            .get(self.next)
            .filter(|s| !s.tx && s.t - first <= due)
        {
            let mut frame = step.frame;
            let renumber = match frame.body {
                Message::Telemetry(_) | Message::Pose(_) => self.is_poll_answer(&frame),
                _ => true,
            };
            if renumber && let Some(&host_seq) = self.seq_map.get(&frame.seq) {
                frame.seq = host_seq;
            }
            let _ = frame.encode(&mut self.outbox);
            self.next += 1;
        }
    }

    fn is_poll_answer(&self, frame: &Frame) -> bool {
        matches!(frame.body, Message::Telemetry(_) | Message::Pose(_))
            && self.seq_map.contains_key(&frame.seq)
            && self.steps[..self.next].iter().rev().any(|s| {
                s.tx && s.frame.seq == frame.seq
                    && s.frame.dst == frame.src
                    && s.frame.body == Message::Poll
            })
    }

    fn check_sent(&mut self, frame: Frame) -> Result<(), TransportError> {
        if frame.body == Message::Heartbeat {
            return Ok(());
        }
        let actual = frame.to_line().unwrap_or_default().trim_end().to_owned();
        self.play_received(true);
        let Some(step) = self.steps.get(self.next).cloned() else {
            return Err(self.diverge(Divergence {
                line: 0,
                expected: "end of recording".into(),
                actual,
            }));
        };
        let mapped = self.seq_map.get(&step.frame.seq).copied();
        let same = frame.dst == step.frame.dst
            && frame.src == step.frame.src
            && frame.body == step.frame.body
            && mapped.is_none_or(|s| s == frame.seq);
        if !same {
            return Err(self.diverge(Divergence {
                line: step.line,
                expected: step.text.clone(),
                actual,
            }));
        }
        self.seq_map.insert(step.frame.seq, frame.seq);
        self.next += 1;
        Ok(())
    }
}

/// Whether `frame` is a position setpoint equal to the last one to its node (and note it
/// as the last one).
fn repeats_setpoint(last: &mut HashMap<Address, Message>, frame: &Frame) -> bool {
    if !matches!(frame.body, Message::Position { .. }) {
        return false;
    }
    last.insert(frame.dst, frame.body) == Some(frame.body)
}

impl Transport for ReplayTransport {
    fn read(&mut self, buf: &mut [u8], timeout: Duration) -> Result<usize, TransportError> {
        if let Some(d) = self
            .divergence
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
        {
            return Err(TransportError(d.to_string()));
        }
        self.play_received(false);
        if self.outbox.is_empty() {
            std::thread::sleep(timeout.min(Duration::from_millis(2)));
            return Ok(0);
        }
        let n = self.outbox.len().min(buf.len());
        buf[..n].copy_from_slice(&self.outbox[..n]);
        self.outbox.drain(..n);
        Ok(n)
    }

    fn write_all(&mut self, bytes: &[u8]) -> Result<(), TransportError> {
        self.decoder.feed(bytes);
        while let Some(result) = self.decoder.next_frame() {
            let frame =
                result.map_err(|e| TransportError(format!("host sent a bad frame: {e}")))?;
            // The host retrying a frame it already sent (same sequence number) is timing.
            if self.steps[..self.next]
                .iter()
                .rev()
                .any(|s| s.tx && self.seq_map.get(&s.frame.seq) == Some(&frame.seq))
            {
                continue;
            }
            if repeats_setpoint(&mut self.host_setpoints, &frame) {
                continue;
            }
            self.check_sent(frame)?;
            self.play_received(false);
        }
        Ok(())
    }

    fn name(&self) -> String {
        "replay".into()
    }
}
