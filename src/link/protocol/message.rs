//! The messages a frame carries, the frame itself, and encoding a frame into its line.

use std::io::Write as _;

use super::frame_decode::{FrameError, Malformed, parse_body, parse_header, parse_hex};
use super::{Address, Faults, MAX_FRAME_LEN, Mode, NakCode, Token, checksum};

/// A winch controller's answer to `HELLO`: who it is and what it can do.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WinchInfo {
    /// The protocol version the controller speaks.
    pub protocol: u16,
    pub firmware: Token,
    pub serial: Token,
    /// Drum radius, m.
    pub drum_radius: f64,
    /// Speed limit, m/s.
    pub speed_max: f64,
    /// Tension limits, N.
    pub tension_min: f64,
    pub tension_max: f64,
    /// Whether the winch measures tension; without a sensor telemetry carries no tension.
    pub tension_sensor: bool,
    /// The highest telemetry rate the winch can stream, Hz; `None` from a controller that
    /// does not send this (optional) last field.
    pub rate_max: Option<u16>,
}

/// A pose-sensor node's answer to `HELLO`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SensorInfo {
    pub protocol: u16,
    pub firmware: Token,
    pub serial: Token,
    /// The highest telemetry rate the node can stream, Hz.
    pub rate_max: u16,
}

/// One winch telemetry sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Telemetry {
    /// Controller time, µs since power-up.
    pub time_us: u64,
    /// Cable length reading, m (encoder with `encoder.offset` applied).
    pub length: f64,
    /// Cable speed, m/s; positive pays cable out.
    pub speed: f64,
    /// Measured tension, N; `None` from a winch without a tension sensor.
    pub tension: Option<f64>,
    pub mode: Mode,
    pub faults: Faults,
}

/// One pose-sensor sample: the platform pose in the world frame, with the standard
/// deviation of each coordinate (a diagonal covariance: the sensor's error is taken as
/// uncorrelated between coordinates, which is what the calibration's weighting uses).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseReading {
    /// Node time, µs since power-up.
    pub time_us: u64,
    /// x, y, z in m, then the rotation vector rx, ry, rz in rad.
    pub pose: [f64; 6],
    /// Standard deviations of the six coordinates, m and rad, each ≥ 0.
    pub sigma: [f64; 6],
}

/// The body of a frame. Each variant is one message type; its word on the wire is
/// [`Message::mnemonic`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Message {
    /// Host → node: handshake request, with the host's protocol version.
    Hello { protocol: u16 },
    /// Winch → host: handshake response.
    WinchInfo(WinchInfo),
    /// Pose sensor → host: handshake response.
    SensorInfo(SensorInfo),
    /// Host → winch: brake on, drive off.
    Idle,
    /// Host → winch: hold the current length.
    Hold,
    /// Host → winch: impedance about the length on entry. N/m, N·s/m, N.
    Impedance {
        stiffness: f64,
        damping: f64,
        pretension: f64,
    },
    /// Host → winch: tension setpoint, N.
    Tension { setpoint: f64 },
    /// Host → winch: cable speed, m/s; positive pays out.
    Velocity { speed: f64 },
    /// Host → winch: cable length setpoint, m.
    Position { length: f64 },
    /// Host → node: stream telemetry at this rate, Hz; 0 stops the stream.
    Rate { hz: u16 },
    /// Host → node: answer with one telemetry frame (for shared half-duplex buses).
    Poll,
    /// Host → node: the host is alive; keeps the watchdog from firing. Not answered.
    Heartbeat,
    /// Any → nodes: emergency stop, usually broadcast. Brake on, ESTOP latched.
    Estop,
    /// Host → node: clear these latched fault bits.
    ClearFaults { mask: Faults },
    /// Host → node: read a parameter; answered with `VAL`.
    Get { key: Token },
    /// Host → node: write a parameter (in RAM until `SAVE`).
    Set { key: Token, value: f64 },
    /// Host → node: write a word-valued parameter ([`keys::WORDS`](super::keys::WORDS));
    /// `None` clears it. On the wire it is `SET` with the word, or an empty field.
    SetWord { key: Token, word: Option<Token> },
    /// Host → node: persist all parameters.
    Save,
    /// Node → host: a parameter's value, the answer to `GET`.
    Value { key: Token, value: f64 },
    /// Node → host: a word-valued parameter, the answer to `GET` of one of
    /// [`keys::WORDS`](super::keys::WORDS); `None`: not set. On the wire it is `VAL`.
    Word { key: Token, word: Option<Token> },
    /// Node → host: request done.
    Ack,
    /// Node → host: request refused.
    Nak { code: NakCode },
    /// Winch → host: telemetry sample.
    Telemetry(Telemetry),
    /// Pose sensor → host: pose sample.
    Pose(PoseReading),
}

impl Message {
    /// The message type's word on the wire.
    pub fn mnemonic(&self) -> &'static str {
        match self {
            Message::Hello { .. } => "HELLO",
            Message::WinchInfo(_) => "WINCH",
            Message::SensorInfo(_) => "SENSOR",
            Message::Idle => Mode::Idle.mnemonic(),
            Message::Hold => Mode::Hold.mnemonic(),
            Message::Impedance { .. } => Mode::Impedance.mnemonic(),
            Message::Tension { .. } => Mode::Tension.mnemonic(),
            Message::Velocity { .. } => Mode::Velocity.mnemonic(),
            Message::Position { .. } => Mode::Position.mnemonic(),
            Message::Rate { .. } => "RATE",
            Message::Poll => "POLL",
            Message::Heartbeat => "HB",
            Message::Estop => "ESTOP",
            Message::ClearFaults { .. } => "CLR",
            Message::Get { .. } => "GET",
            Message::Set { .. } | Message::SetWord { .. } => "SET",
            Message::Save => "SAVE",
            Message::Value { .. } | Message::Word { .. } => "VAL",
            Message::Ack => "ACK",
            Message::Nak { .. } => "NAK",
            Message::Telemetry(_) => "TLM",
            Message::Pose(_) => "POSE",
        }
    }
}

/// One frame: who it is for, who sent it, its sequence number and its message.
///
/// A request carries the host's next sequence number; the answer echoes it. Streamed
/// telemetry carries the node's own counter, one up per frame, so that the host sees gaps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Frame {
    pub dst: Address,
    pub src: Address,
    pub seq: u16,
    pub body: Message,
}

/// Why a frame could not be encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum EncodeError {
    /// The protocol carries finite numbers only.
    #[error("{message}: field `{field}` is not a finite number")]
    NotFinite {
        message: &'static str,
        field: &'static str,
    },
}

impl Frame {
    /// A request from the host to `dst` (a node or [`Address::BROADCAST`]).
    pub fn request(dst: Address, seq: u16, body: Message) -> Frame {
        Frame {
            dst,
            src: Address::HOST,
            seq,
            body,
        }
    }

    /// The answer to this frame, from the node it was sent to, with its sequence number; or
    /// `None` for a broadcast, which no node answers (the answers would collide on a shared
    /// line).
    pub fn reply(&self, body: Message) -> Option<Frame> {
        (!self.dst.is_broadcast()).then_some(Frame {
            dst: self.src,
            src: self.dst,
            seq: self.seq,
            body,
        })
    }

    /// Append the frame as one line, checksum and `\n` included. On error nothing is
    /// appended.
    pub fn encode(&self, out: &mut Vec<u8>) -> Result<(), EncodeError> {
        let start = out.len();
        let result = self.write_body(out);
        if result.is_err() {
            out.truncate(start);
            return result;
        }
        let crc = checksum(&out[start..]);
        out.push(b'*');
        push_hex4(out, crc);
        out.push(b'\n');
        Ok(())
    }

    /// The frame as a line, checksum and `\n` included.
    pub fn to_line(&self) -> Result<String, EncodeError> {
        let mut out = Vec::with_capacity(64);
        self.encode(&mut out)?;
        // Encoding writes ASCII only.
        Ok(String::from_utf8_lossy(&out).into_owned())
    }

    fn write_body(&self, out: &mut Vec<u8>) -> Result<(), EncodeError> {
        out.push(b'$');
        push_u64(out, self.dst.0.into());
        out.push(b',');
        push_u64(out, self.src.0.into());
        out.push(b',');
        push_u64(out, self.seq.into());
        out.push(b',');
        let name = self.body.mnemonic();
        out.extend_from_slice(name.as_bytes());
        let mut w = FieldWriter { out, message: name };
        match &self.body {
            Message::Hello { protocol } => w.uint((*protocol).into()),
            Message::WinchInfo(info) => {
                w.uint(info.protocol.into());
                w.token(&info.firmware);
                w.token(&info.serial);
                w.real("drum_radius", info.drum_radius)?;
                w.real("speed_max", info.speed_max)?;
                w.real("tension_min", info.tension_min)?;
                w.real("tension_max", info.tension_max)?;
                w.uint(info.tension_sensor.into());
                if let Some(rate) = info.rate_max {
                    w.uint(rate.into());
                }
            }
            Message::SensorInfo(info) => {
                w.uint(info.protocol.into());
                w.token(&info.firmware);
                w.token(&info.serial);
                w.uint(info.rate_max.into());
            }
            Message::Idle
            | Message::Hold
            | Message::Poll
            | Message::Heartbeat
            | Message::Estop
            | Message::Save
            | Message::Ack => {}
            Message::Impedance {
                stiffness,
                damping,
                pretension,
            } => {
                w.real("stiffness", *stiffness)?;
                w.real("damping", *damping)?;
                w.real("pretension", *pretension)?;
            }
            Message::Tension { setpoint } => w.real("setpoint", *setpoint)?,
            Message::Velocity { speed } => w.real("speed", *speed)?,
            Message::Position { length } => w.real("length", *length)?,
            Message::Rate { hz } => w.uint((*hz).into()),
            Message::ClearFaults { mask } => w.hex(mask.0),
            Message::Get { key } => w.token(key),
            Message::Set { key, value } | Message::Value { key, value } => {
                w.token(key);
                w.real("value", *value)?;
            }
            Message::SetWord { key, word } | Message::Word { key, word } => {
                w.token(key);
                match word {
                    Some(word) => w.token(word),
                    None => w.out.push(b','),
                }
            }
            Message::Nak { code } => w.uint(code.code().into()),
            Message::Telemetry(t) => {
                w.uint(t.time_us);
                w.real("length", t.length)?;
                w.real("speed", t.speed)?;
                match t.tension {
                    Some(tension) => w.real("tension", tension)?,
                    None => w.out.push(b','),
                }
                w.word(t.mode.mnemonic());
                w.hex(t.faults.0);
            }
            Message::Pose(p) => {
                w.uint(p.time_us);
                const POSE: [&str; 6] = ["x", "y", "z", "rx", "ry", "rz"];
                const SIGMA: [&str; 6] = ["sx", "sy", "sz", "srx", "sry", "srz"];
                for (v, field) in p.pose.iter().zip(POSE) {
                    w.real(field, *v)?;
                }
                for (v, field) in p.sigma.iter().zip(SIGMA) {
                    w.real(field, *v)?;
                }
            }
        }
        Ok(())
    }

    /// The destination, source and sequence number of a frame (from its `$` through its
    /// checksum digits) whose checksum is good, whatever its message; `None` otherwise.
    pub fn header(frame: &[u8]) -> Option<(Address, Address, u16)> {
        if frame.len() > MAX_FRAME_LEN || frame.first() != Some(&b'$') {
            return None;
        }
        let star = frame.len().checked_sub(5).filter(|&s| s > 0)?;
        if frame[star] != b'*' || parse_hex(&frame[star + 1..], 4)? != checksum(&frame[..star]) {
            return None;
        }
        parse_header(&frame[1..star])
    }

    /// Decode one frame, from its `$` through its checksum digits, without line ending.
    pub fn decode(frame: &[u8]) -> Result<Frame, FrameError> {
        if frame.len() > MAX_FRAME_LEN {
            return Err(FrameError::TooLong);
        }
        if frame.first() != Some(&b'$') {
            return Err(Malformed::NoStart.into());
        }
        let Some(star) = frame.len().checked_sub(5).filter(|&s| s > 0) else {
            return Err(Malformed::NoChecksum.into());
        };
        if frame[star] != b'*' {
            return Err(Malformed::NoChecksum.into());
        }
        let received = parse_hex(&frame[star + 1..], 4).ok_or(Malformed::NoChecksum)?;
        let computed = checksum(&frame[..star]);
        if received != computed {
            return Err(FrameError::Checksum { received, computed });
        }
        parse_body(&frame[1..star]).map_err(FrameError::Malformed)
    }
}

// ---------------------------------------------------------------------------------------------
// Encoding
// ---------------------------------------------------------------------------------------------

pub(super) struct FieldWriter<'a> {
    out: &'a mut Vec<u8>,
    message: &'static str,
}

impl FieldWriter<'_> {
    fn uint(&mut self, v: u64) {
        self.out.push(b',');
        push_u64(self.out, v);
    }

    fn hex(&mut self, v: u16) {
        self.out.push(b',');
        let _ = write!(self.out, "{v:X}");
    }

    fn word(&mut self, word: &str) {
        self.out.push(b',');
        self.out.extend_from_slice(word.as_bytes());
    }

    fn token(&mut self, token: &Token) {
        self.word(token.as_str());
    }

    fn real(&mut self, field: &'static str, v: f64) -> Result<(), EncodeError> {
        if !v.is_finite() {
            return Err(EncodeError::NotFinite {
                message: self.message,
                field,
            });
        }
        self.out.push(b',');
        push_real(self.out, v);
        Ok(())
    }
}

/// Shortest round-trip decimal; exponent notation outside [1e-5, 1e16) so that no number
/// takes more than 24 characters.
pub(super) fn push_real(out: &mut Vec<u8>, v: f64) {
    let magnitude = v.abs();
    // Writing to a Vec cannot fail.
    let _ = if magnitude == 0.0 || (1e-5..1e16).contains(&magnitude) {
        write!(out, "{v}")
    } else {
        write!(out, "{v:e}")
    };
}

pub(super) fn push_u64(out: &mut Vec<u8>, mut v: u64) {
    let mut digits = [0u8; 20];
    let mut i = digits.len();
    loop {
        i -= 1;
        digits[i] = b'0' + (v % 10) as u8;
        v /= 10;
        if v == 0 {
            break;
        }
    }
    out.extend_from_slice(&digits[i..]);
}

pub(super) fn push_hex4(out: &mut Vec<u8>, v: u16) {
    const HEX: &[u8; 16] = b"0123456789ABCDEF";
    for shift in [12, 8, 4, 0] {
        out.push(HEX[usize::from((v >> shift) & 0xF)]);
    }
}
