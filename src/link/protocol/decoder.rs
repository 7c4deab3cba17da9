//! The streaming decoder: frames out of a byte stream that arrives in pieces, with noise,
//! in bounded memory; and the counters the link-health line shows.

use super::frame_decode::FrameError;
use super::message::Frame;
use super::{Address, MAX_FRAME_LEN};

/// What the decoder has seen, for the link-health line in the wizard.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LinkCounters {
    /// Frames decoded.
    pub frames_ok: u64,
    /// Frames whose checksum did not match.
    pub checksum_errors: u64,
    /// Frames with a good (or no) checksum that did not parse.
    pub malformed: u64,
    /// Frames longer than [`MAX_FRAME_LEN`].
    pub too_long: u64,
    /// Bytes of decoded frames, with their line endings.
    pub bytes_accepted: u64,
    /// Bytes thrown away: noise between frames and the bytes of every rejected frame.
    pub bytes_dropped: u64,
}

/// A streaming decoder: [`feed`](Decoder::feed) it bytes as they arrive, in pieces of any
/// size, then call [`next_frame`](Decoder::next_frame) until it returns `None`.
///
/// A frame starts at the last `$` of its line, so noise before a frame on the same line is
/// dropped and the frame still decoded; noise lines, frames with a bad checksum and
/// malformed frames are dropped up to their newline, and counted. Memory stays bounded: a
/// line that grows past [`MAX_FRAME_LEN`] without a newline is dropped as it arrives. The
/// buffer holds at most that plus the bytes of one `feed` not yet pulled.
///
/// ```
/// use wirecal::link::protocol::{Address, Decoder, Frame, Message};
///
/// let hello = Frame::request(Address(3), 1, Message::Hello { protocol: 1 });
/// let mut wire = b"noise\n".to_vec();
/// hello.encode(&mut wire).unwrap();
///
/// let mut decoder = Decoder::new();
/// for piece in wire.chunks(5) {
///     decoder.feed(piece);
///     while let Some(event) = decoder.next_frame() {
///         assert_eq!(event, Ok(hello));
///     }
/// }
/// assert_eq!(decoder.counters().frames_ok, 1);
/// assert_eq!(decoder.counters().bytes_dropped, 6);
/// ```
#[derive(Debug, Default)]
pub struct Decoder {
    buf: Vec<u8>,
    /// The first byte of the current line not yet consumed.
    start: usize,
    /// Bytes before this index (from `start`) are known to hold no newline.
    scanned: usize,
    /// The current line has already been counted as too long.
    overlong: bool,
    counters: LinkCounters,
    /// The header of the last frame rejected as malformed, see [`Decoder::rejected_header`].
    rejected: Option<(Address, Address, u16)>,
}

impl Decoder {
    pub fn new() -> Self {
        Decoder {
            buf: Vec::with_capacity(2 * MAX_FRAME_LEN),
            ..Decoder::default()
        }
    }

    /// Take received bytes. Nothing is decoded until [`next_frame`](Decoder::next_frame).
    pub fn feed(&mut self, bytes: &[u8]) {
        if self.start > 0 {
            // Only the unfinished line remains; keep it at the front.
            self.buf.drain(..self.start);
            self.scanned -= self.start;
            self.start = 0;
        }
        self.buf.extend_from_slice(bytes);
    }

    /// The next frame, or why the next frame-like line was rejected; `None` when the bytes
    /// fed so far hold no further complete line.
    pub fn next_frame(&mut self) -> Option<Result<Frame, FrameError>> {
        loop {
            let Some(offset) = self.buf[self.scanned..].iter().position(|&b| b == b'\n') else {
                self.scanned = self.buf.len();
                return self.trim_unfinished_line().map(Err);
            };
            let newline = self.scanned + offset;
            let line_start = self.start;
            self.start = newline + 1;
            self.scanned = self.start;
            let counted_overlong = std::mem::take(&mut self.overlong);
            let line = &self.buf[line_start..newline];
            if let Some(event) = take_line(line, counted_overlong, &mut self.counters) {
                self.rejected = match &event {
                    Err(FrameError::Malformed(_)) => {
                        line.iter().rposition(|&b| b == b'$').and_then(|start| {
                            let frame = &line[start..];
                            Frame::header(frame.strip_suffix(b"\r").unwrap_or(frame))
                        })
                    }
                    _ => None,
                };
                return Some(event);
            }
        }
    }

    /// After [`next_frame`](Decoder::next_frame) returned [`FrameError::Malformed`]: the
    /// frame's destination, source and sequence number when its checksum was good and its
    /// header readable, so that a node can answer it with `NAK` 1 or 2; else `None`.
    pub fn rejected_header(&self) -> Option<(Address, Address, u16)> {
        self.rejected
    }

    pub fn counters(&self) -> LinkCounters {
        self.counters
    }

    /// Bytes held for the line not yet complete (and lines fed but not yet pulled).
    pub fn buffered(&self) -> usize {
        self.buf.len() - self.start
    }

    /// Keep an unfinished line from growing past a frame's length: drop the bytes before its
    /// last `$` if what follows could still be a frame, else drop it all.
    fn trim_unfinished_line(&mut self) -> Option<FrameError> {
        let line = &self.buf[self.start..];
        // One byte of slack for the `\r` of a `\r\n` ending.
        if line.len() <= MAX_FRAME_LEN + 1 {
            return None;
        }
        let keep_from = match line.iter().rposition(|&b| b == b'$') {
            Some(last) if line.len() - last <= MAX_FRAME_LEN + 1 => last,
            _ => line.len(),
        };
        let report = keep_from == line.len() && line[0] == b'$' && !self.overlong;
        self.counters.bytes_dropped += keep_from as u64;
        self.start += keep_from;
        self.scanned = self.scanned.max(self.start);
        if report {
            self.overlong = true;
            self.counters.too_long += 1;
            return Some(FrameError::TooLong);
        }
        None
    }
}

/// Decode one complete line (without its `\n`), counting what happens to it. `None` for a
/// line that holds no frame at all.
pub(super) fn take_line(
    line: &[u8],
    counted_overlong: bool,
    counters: &mut LinkCounters,
) -> Option<Result<Frame, FrameError>> {
    let with_newline = line.len() as u64 + 1;
    let Some(start) = line.iter().rposition(|&b| b == b'$') else {
        counters.bytes_dropped += with_newline;
        return None;
    };
    counters.bytes_dropped += start as u64;
    let frame_bytes = with_newline - start as u64;
    let frame = &line[start..];
    let frame = frame.strip_suffix(b"\r").unwrap_or(frame);
    let result = Frame::decode(frame);
    match &result {
        Ok(_) => {
            counters.frames_ok += 1;
            counters.bytes_accepted += frame_bytes;
        }
        Err(e) => {
            counters.bytes_dropped += frame_bytes;
            match e {
                FrameError::Checksum { .. } => counters.checksum_errors += 1,
                FrameError::Malformed(_) => counters.malformed += 1,
                FrameError::TooLong if counted_overlong => return None,
                FrameError::TooLong => counters.too_long += 1,
            }
        }
    }
    Some(result)
}
