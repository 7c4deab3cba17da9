//! The wirecal link protocol, version 1: one ASCII frame per line between the host and the
//! winch controllers and pose-sensor nodes. `man 7 wirecal-protocol` is the reference for
//! firmware authors; this module is the host's codec.
//!
//! ```text
//! $<dst>,<src>,<seq>,<TYPE>[,<field>...]*<CRC>\n
//! ```
//!
//! The checksum is CRC-16/XMODEM of every byte from the `$` up to (not including) the `*`,
//! as four hex digits. Addresses and sequence numbers are decimal; fault masks are hex.
//!
//! Numbers are written in Rust's shortest round-trip decimal form, so every finite `f64`
//! survives encode → decode bit for bit (positional notation for magnitudes in
//! [1e-5, 1e16), exponent notation such as `1e-7` outside it, which keeps lines short). The
//! decoder accepts any decimal float a C `printf` writes (`%f`, `%g`, `%e`) and rejects
//! `nan`/`inf`.
//!
//! The decoder works on byte slices of its one buffer: decoding a frame allocates nothing.
//! It never panics, whatever bytes it is fed; see [`Decoder`].

use std::fmt;
use std::io::Write as _;

/// The protocol version this build speaks, sent in the handshake.
pub const PROTOCOL_VERSION: u16 = 1;

/// The longest frame accepted, from the `$` through the four checksum digits. Longer lines
/// are dropped and counted, so a stream without newlines cannot grow the buffer.
pub const MAX_FRAME_LEN: usize = 512;

/// The longest frame the host ever sends; a controller's receive buffer of this size (plus
/// the line ending) is enough. Held by a test over the longest host messages.
pub const MAX_HOST_FRAME_LEN: usize = 128;

/// The longest [`Token`] (firmware version, serial number, parameter key).
pub const MAX_TOKEN_LEN: usize = 32;

/// The default watchdog timeout of a controller, s (parameter `watchdog.timeout`).
pub const DEFAULT_WATCHDOG_TIMEOUT: f64 = 0.25;

// Slice-by-16 tables (8 KiB): the checksum is most of the decoding cost of a frame.
const CRC16: crc::Crc<u16, crc::Table<16>> =
    crc::Crc::<u16, crc::Table<16>>::new(&crc::CRC_16_XMODEM);

/// CRC-16/XMODEM (poly 0x1021, init 0, no reflection, no final xor) of `bytes`.
pub fn checksum(bytes: &[u8]) -> u16 {
    CRC16.checksum(bytes)
}

// ---------------------------------------------------------------------------------------------
// Addresses and small value types
// ---------------------------------------------------------------------------------------------

/// A node address on the link. The host is 0, nodes are 1–254, 255 is broadcast.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Address(pub u8);

impl Address {
    pub const HOST: Address = Address(0);
    pub const BROADCAST: Address = Address(255);

    pub fn is_broadcast(self) -> bool {
        self == Self::BROADCAST
    }
}

impl fmt::Display for Address {
    fn fmt(&self, f: &mut fmt::Formatter) -> fmt::Result {
        write!(f, "{}", self.0)
    }
}

/// A short printable word: a firmware version, a serial number or a parameter key. At most
/// [`MAX_TOKEN_LEN`] bytes of printable ASCII without spaces and without the frame's
/// delimiters `$ , *`. Held inline, so that messages are `Copy` and decoding never allocates.
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
pub struct Token {
    len: u8,
    // Unused bytes stay zero, so the derived equality compares the text only.
    bytes: [u8; MAX_TOKEN_LEN],
}

/// Why a string cannot be a [`Token`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum TokenError {
    #[error("empty")]
    Empty,
    #[error("longer than {MAX_TOKEN_LEN} bytes")]
    TooLong,
    #[error("contains a space, a control or non-ASCII character, or one of `$ , *`")]
    BadCharacter,
}

impl Token {
    pub fn new(text: &str) -> Result<Token, TokenError> {
        Token::from_bytes(text.as_bytes())
    }

    fn from_bytes(text: &[u8]) -> Result<Token, TokenError> {
        if text.is_empty() {
            return Err(TokenError::Empty);
        }
        if text.len() > MAX_TOKEN_LEN {
            return Err(TokenError::TooLong);
        }
        if !text.iter().all(|&b| is_token_byte(b)) {
            return Err(TokenError::BadCharacter);
        }
        let mut bytes = [0; MAX_TOKEN_LEN];
        bytes[..text.len()].copy_from_slice(text);
        Ok(Token {
            len: text.len() as u8,
            bytes,
        })
    }

    pub fn as_str(&self) -> &str {
        // Only ASCII is ever stored, so this never falls back.
        std::str::from_utf8(&self.bytes[..usize::from(self.len)]).unwrap_or("")
    }
}

fn is_token_byte(b: u8) -> bool {
    b.is_ascii_graphic() && !matches!(b, b'$' | b',' | b'*')
}

impl fmt::Debug for Token {
    fn fmt(&self, f: &mut fmt::Formatter) -> fmt::Result {
        write!(f, "{:?}", self.as_str())
    }
}

impl fmt::Display for Token {
    fn fmt(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The parameter keys every winch controller knows (`GET`, `SET`, `SAVE`). Units are SI; a
/// controller may add keys of its own.
pub mod keys {
    /// Added to the encoder's cable length to give the reading, m (the profile's `offset`).
    pub const ENCODER_OFFSET: &str = "encoder.offset";
    /// Drum radius, m (the same figure as in the handshake).
    pub const DRUM_RADIUS: &str = "drum.radius";
    /// Speed limit, m/s.
    pub const SPEED_MAX: &str = "speed.max";
    /// Tension limits, N.
    pub const TENSION_MIN: &str = "tension.min";
    pub const TENSION_MAX: &str = "tension.max";
    /// Watchdog timeout, s; default 0.25.
    pub const WATCHDOG_TIMEOUT: &str = "watchdog.timeout";
    /// Pulley geometry from the robot profile, world frame, m; the axis is a unit vector.
    pub const ANCHOR_X: &str = "anchor.x";
    pub const ANCHOR_Y: &str = "anchor.y";
    pub const ANCHOR_Z: &str = "anchor.z";
    pub const AXIS_X: &str = "axis.x";
    pub const AXIS_Y: &str = "axis.y";
    pub const AXIS_Z: &str = "axis.z";
    pub const PULLEY_RADIUS: &str = "pulley.radius";
    /// Cable attachment on the platform, platform frame, m.
    pub const ATTACHMENT_X: &str = "attachment.x";
    pub const ATTACHMENT_Y: &str = "attachment.y";
    pub const ATTACHMENT_Z: &str = "attachment.z";
    /// The node's own address, 1–254; takes effect after `SAVE` and a restart.
    pub const ADDRESS: &str = "address";

    /// Every key above, in the order the manual lists them.
    pub const ALL: [&str; 17] = [
        ENCODER_OFFSET,
        DRUM_RADIUS,
        SPEED_MAX,
        TENSION_MIN,
        TENSION_MAX,
        WATCHDOG_TIMEOUT,
        ANCHOR_X,
        ANCHOR_Y,
        ANCHOR_Z,
        AXIS_X,
        AXIS_Y,
        AXIS_Z,
        PULLEY_RADIUS,
        ATTACHMENT_X,
        ATTACHMENT_Y,
        ATTACHMENT_Z,
        ADDRESS,
    ];
}

/// A winch controller's control mode, as commanded and as reported in telemetry.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Mode {
    /// Brake engaged, drive off.
    Idle,
    /// Hold the cable length the winch had on entering the mode.
    Hold,
    /// Spring–damper about the length on entry: pretension + stiffness·Δl + damping·v.
    Impedance,
    /// Tension control to a setpoint.
    Tension,
    /// Velocity control.
    Velocity,
    /// Position control to a length setpoint.
    Position,
}

impl Mode {
    pub const ALL: [Mode; 6] = [
        Mode::Idle,
        Mode::Hold,
        Mode::Impedance,
        Mode::Tension,
        Mode::Velocity,
        Mode::Position,
    ];

    /// The word for the mode on the wire, the same as its command's type.
    pub fn mnemonic(self) -> &'static str {
        match self {
            Mode::Idle => "IDLE",
            Mode::Hold => "HOLD",
            Mode::Impedance => "IMP",
            Mode::Tension => "TEN",
            Mode::Velocity => "VEL",
            Mode::Position => "POS",
        }
    }

    fn from_mnemonic(word: &[u8]) -> Option<Mode> {
        Mode::ALL
            .into_iter()
            .find(|m| m.mnemonic().as_bytes() == word)
    }
}

/// A controller's fault bits. `ESTOP` and the limit faults latch until cleared with
/// `CLR`; `WATCHDOG` is cleared by the next accepted mode command as well.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash)]
pub struct Faults(pub u16);

impl Faults {
    pub const NONE: Faults = Faults(0);
    /// An emergency stop was received; mode commands other than IDLE are refused.
    pub const ESTOP: Faults = Faults(1 << 0);
    /// The watchdog fired and the controller went to HOLD by itself.
    pub const WATCHDOG: Faults = Faults(1 << 1);
    /// Tension above `tension.max`.
    pub const OVERTENSION: Faults = Faults(1 << 2);
    /// Tension below `tension.min`: the cable is slack.
    pub const SLACK: Faults = Faults(1 << 3);
    /// Speed above `speed.max`.
    pub const OVERSPEED: Faults = Faults(1 << 4);
    /// Motor drive fault.
    pub const DRIVE: Faults = Faults(1 << 5);
    /// Encoder fault: lost counts, no signal.
    pub const ENCODER: Faults = Faults(1 << 6);
    /// Brake did not engage or release as commanded.
    pub const BRAKE: Faults = Faults(1 << 7);
    /// Motor or drive over temperature.
    pub const OVERTEMP: Faults = Faults(1 << 8);
    /// Cable length outside its travel.
    pub const TRAVEL: Faults = Faults(1 << 9);
    /// Tension sensor fault.
    pub const TENSION_SENSOR: Faults = Faults(1 << 10);
    pub const ALL: Faults = Faults(0x07FF);

    pub fn contains(self, other: Faults) -> bool {
        self.0 & other.0 == other.0
    }

    pub fn is_empty(self) -> bool {
        self.0 == 0
    }
}

impl std::ops::BitOr for Faults {
    type Output = Faults;
    fn bitor(self, rhs: Faults) -> Faults {
        Faults(self.0 | rhs.0)
    }
}

/// Why a node refused a request (`NAK`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum NakCode {
    /// 1: the message type is unknown to the node.
    UnknownMessage,
    /// 2: wrong number of fields, or a field that does not parse.
    BadArguments,
    /// 3: a value outside the node's limits (tension above `tension.max`, say).
    OutOfRange,
    /// 4: refused while a latched fault is set (ESTOP).
    Faulted,
    /// 5: `CLR` of a fault whose condition is still present.
    StillActive,
    /// 6: `GET`/`SET` of a parameter key the node does not have.
    UnknownKey,
    /// 7: `SET` of a read-only parameter.
    ReadOnly,
    /// 8: `SAVE` could not write the non-volatile memory.
    StorageFailed,
    /// 9: the node does not speak the host's protocol version.
    UnsupportedVersion,
    /// 10: the node cannot take the request now (saving, homing); retry later.
    Busy,
    /// 11: the message is known but this node cannot do it (TEN without a tension sensor,
    /// a mode command sent to a pose-sensor node).
    Unsupported,
    /// A code this build does not know, kept as received.
    Other(u8),
}

impl NakCode {
    pub const KNOWN: [NakCode; 11] = [
        NakCode::UnknownMessage,
        NakCode::BadArguments,
        NakCode::OutOfRange,
        NakCode::Faulted,
        NakCode::StillActive,
        NakCode::UnknownKey,
        NakCode::ReadOnly,
        NakCode::StorageFailed,
        NakCode::UnsupportedVersion,
        NakCode::Busy,
        NakCode::Unsupported,
    ];

    pub fn code(self) -> u8 {
        match self {
            NakCode::UnknownMessage => 1,
            NakCode::BadArguments => 2,
            NakCode::OutOfRange => 3,
            NakCode::Faulted => 4,
            NakCode::StillActive => 5,
            NakCode::UnknownKey => 6,
            NakCode::ReadOnly => 7,
            NakCode::StorageFailed => 8,
            NakCode::UnsupportedVersion => 9,
            NakCode::Busy => 10,
            NakCode::Unsupported => 11,
            NakCode::Other(code) => code,
        }
    }

    pub fn from_code(code: u8) -> NakCode {
        NakCode::KNOWN
            .into_iter()
            .find(|k| k.code() == code)
            .unwrap_or(NakCode::Other(code))
    }
}

// ---------------------------------------------------------------------------------------------
// Messages
// ---------------------------------------------------------------------------------------------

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
    /// Host → node: persist all parameters.
    Save,
    /// Node → host: a parameter's value, the answer to `GET`.
    Value { key: Token, value: f64 },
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
            Message::Set { .. } => "SET",
            Message::Save => "SAVE",
            Message::Value { .. } => "VAL",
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

struct FieldWriter<'a> {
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
fn push_real(out: &mut Vec<u8>, v: f64) {
    let magnitude = v.abs();
    // Writing to a Vec cannot fail.
    let _ = if magnitude == 0.0 || (1e-5..1e16).contains(&magnitude) {
        write!(out, "{v}")
    } else {
        write!(out, "{v:e}")
    };
}

fn push_u64(out: &mut Vec<u8>, mut v: u64) {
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

fn push_hex4(out: &mut Vec<u8>, v: u16) {
    const HEX: &[u8; 16] = b"0123456789ABCDEF";
    for shift in [12, 8, 4, 0] {
        out.push(HEX[usize::from((v >> shift) & 0xF)]);
    }
}

// ---------------------------------------------------------------------------------------------
// Decoding a frame
// ---------------------------------------------------------------------------------------------

/// Why a line was not a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    #[error("checksum mismatch: frame says {received:04X}, bytes give {computed:04X}")]
    Checksum { received: u16, computed: u16 },
    #[error("malformed frame: {0}")]
    Malformed(Malformed),
    #[error("frame longer than {MAX_FRAME_LEN} bytes")]
    TooLong,
}

/// What was wrong with a frame whose checksum was right (or absent).
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum Malformed {
    #[error("does not start with `$`")]
    NoStart,
    #[error("no `*` and four hex checksum digits at the end")]
    NoChecksum,
    #[error("bad address")]
    Address,
    #[error("bad sequence number")]
    Sequence,
    #[error("unknown message type")]
    UnknownMessage,
    #[error("too few fields")]
    MissingField,
    #[error("too many fields")]
    ExtraField,
    #[error("a field is not a number of the expected kind")]
    Number,
    #[error("a number is not finite")]
    NotFinite,
    #[error("a field is not a valid word")]
    Word,
}

impl From<Malformed> for FrameError {
    fn from(m: Malformed) -> FrameError {
        FrameError::Malformed(m)
    }
}

/// The comma-separated fields of a frame body, read in order.
struct Fields<'a> {
    rest: Option<&'a [u8]>,
}

impl<'a> Fields<'a> {
    fn new(body: &'a [u8]) -> Self {
        Fields { rest: Some(body) }
    }

    fn next(&mut self) -> Result<&'a [u8], Malformed> {
        let rest = self.rest.ok_or(Malformed::MissingField)?;
        match rest.iter().position(|&b| b == b',') {
            Some(i) => {
                self.rest = Some(&rest[i + 1..]);
                Ok(&rest[..i])
            }
            None => {
                self.rest = None;
                Ok(rest)
            }
        }
    }

    fn finish(self) -> Result<(), Malformed> {
        match self.rest {
            None => Ok(()),
            Some(_) => Err(Malformed::ExtraField),
        }
    }

    fn uint(&mut self, max: u64) -> Result<u64, Malformed> {
        parse_decimal(self.next()?)
            .filter(|&v| v <= max)
            .ok_or(Malformed::Number)
    }

    fn u16(&mut self) -> Result<u16, Malformed> {
        self.uint(u16::MAX.into()).map(|v| v as u16)
    }

    fn flag(&mut self) -> Result<bool, Malformed> {
        match self.next()? {
            b"0" => Ok(false),
            b"1" => Ok(true),
            _ => Err(Malformed::Number),
        }
    }

    fn hex(&mut self) -> Result<u16, Malformed> {
        let field = self.next()?;
        if field.is_empty() || field.len() > 4 {
            return Err(Malformed::Number);
        }
        parse_hex(field, field.len()).ok_or(Malformed::Number)
    }

    fn real(&mut self) -> Result<f64, Malformed> {
        parse_real(self.next()?)
    }

    fn optional_real(&mut self) -> Result<Option<f64>, Malformed> {
        match self.next()? {
            b"" => Ok(None),
            field => parse_real(field).map(Some),
        }
    }

    fn token(&mut self) -> Result<Token, Malformed> {
        Token::from_bytes(self.next()?).map_err(|_| Malformed::Word)
    }

    fn reals<const N: usize>(&mut self) -> Result<[f64; N], Malformed> {
        let mut out = [0.0; N];
        for v in &mut out {
            *v = self.real()?;
        }
        Ok(out)
    }
}

fn parse_decimal(field: &[u8]) -> Option<u64> {
    if field.is_empty() || field.len() > 20 {
        return None;
    }
    field.iter().try_fold(0u64, |acc, &b| {
        let digit = b.checked_sub(b'0').filter(|&d| d < 10)?;
        acc.checked_mul(10)?.checked_add(digit.into())
    })
}

/// Exactly `digits` hex digits (either case) as a u16; `digits` is at most 4.
fn parse_hex(field: &[u8], digits: usize) -> Option<u16> {
    if field.len() != digits || digits > 4 {
        return None;
    }
    field.iter().try_fold(0u16, |acc, &b| {
        let nibble = (b as char).to_digit(16)?;
        Some((acc << 4) | nibble as u16)
    })
}

fn parse_real(field: &[u8]) -> Result<f64, Malformed> {
    // Rust's float syntax also takes `inf`, `nan` and `infinity`; all are refused below, and
    // only ASCII digits, signs, `.` and `e` can make up a finite number.
    let text = std::str::from_utf8(field).map_err(|_| Malformed::Number)?;
    let v: f64 = text.parse().map_err(|_| Malformed::Number)?;
    if v.is_finite() {
        Ok(v)
    } else {
        Err(Malformed::NotFinite)
    }
}

fn parse_body(body: &[u8]) -> Result<Frame, Malformed> {
    let mut f = Fields::new(body);
    let address = |field: &[u8]| {
        parse_decimal(field)
            .filter(|&v| v <= 255)
            .map(|v| Address(v as u8))
            .ok_or(Malformed::Address)
    };
    let dst = address(f.next()?)?;
    let src = address(f.next()?)?;
    let seq = parse_decimal(f.next()?)
        .filter(|&v| v <= u16::MAX.into())
        .ok_or(Malformed::Sequence)? as u16;
    let name = f.next()?;
    let body = match name {
        b"TLM" => Message::Telemetry(Telemetry {
            time_us: f.uint(u64::MAX)?,
            length: f.real()?,
            speed: f.real()?,
            tension: f.optional_real()?,
            mode: Mode::from_mnemonic(f.next()?).ok_or(Malformed::Word)?,
            faults: Faults(f.hex()?),
        }),
        b"POSE" => Message::Pose(PoseReading {
            time_us: f.uint(u64::MAX)?,
            pose: f.reals()?,
            sigma: f.reals()?,
        }),
        b"HELLO" => Message::Hello { protocol: f.u16()? },
        b"WINCH" => Message::WinchInfo(WinchInfo {
            protocol: f.u16()?,
            firmware: f.token()?,
            serial: f.token()?,
            drum_radius: f.real()?,
            speed_max: f.real()?,
            tension_min: f.real()?,
            tension_max: f.real()?,
            tension_sensor: f.flag()?,
        }),
        b"SENSOR" => Message::SensorInfo(SensorInfo {
            protocol: f.u16()?,
            firmware: f.token()?,
            serial: f.token()?,
            rate_max: f.u16()?,
        }),
        b"IDLE" => Message::Idle,
        b"HOLD" => Message::Hold,
        b"IMP" => Message::Impedance {
            stiffness: f.real()?,
            damping: f.real()?,
            pretension: f.real()?,
        },
        b"TEN" => Message::Tension {
            setpoint: f.real()?,
        },
        b"VEL" => Message::Velocity { speed: f.real()? },
        b"POS" => Message::Position { length: f.real()? },
        b"RATE" => Message::Rate { hz: f.u16()? },
        b"POLL" => Message::Poll,
        b"HB" => Message::Heartbeat,
        b"ESTOP" => Message::Estop,
        b"CLR" => Message::ClearFaults {
            mask: Faults(f.hex()?),
        },
        b"GET" => Message::Get { key: f.token()? },
        b"SET" => Message::Set {
            key: f.token()?,
            value: f.real()?,
        },
        b"SAVE" => Message::Save,
        b"VAL" => Message::Value {
            key: f.token()?,
            value: f.real()?,
        },
        b"ACK" => Message::Ack,
        b"NAK" => Message::Nak {
            code: NakCode::from_code(f.uint(u8::MAX.into())? as u8),
        },
        _ => return Err(Malformed::UnknownMessage),
    };
    f.finish()?;
    Ok(Frame {
        dst,
        src,
        seq,
        body,
    })
}

// ---------------------------------------------------------------------------------------------
// The streaming decoder
// ---------------------------------------------------------------------------------------------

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
                return Some(event);
            }
        }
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
fn take_line(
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reals_keep_their_bits_and_stay_short() {
        for v in [
            0.0,
            -0.0,
            1.0,
            -2.5,
            0.1,
            1e-5,
            9.999e-6,
            1e16,
            123456789.125,
            f64::MIN_POSITIVE,
            f64::MAX,
            -f64::MAX,
            5e-324,
        ] {
            let mut out = Vec::new();
            push_real(&mut out, v);
            assert!(out.len() <= 24, "{v}: {}", String::from_utf8_lossy(&out));
            let back = parse_real(&out).unwrap();
            assert_eq!(back.to_bits(), v.to_bits(), "{v}");
        }
    }

    #[test]
    fn printf_style_numbers_are_read() {
        for (text, v) in [
            ("1.500000", 1.5),
            ("1.5e+02", 150.0),
            ("-3E-3", -0.003),
            ("+2", 2.0),
        ] {
            assert_eq!(parse_real(text.as_bytes()), Ok(v));
        }
        for text in ["nan", "inf", "-infinity", "", "1,5", "0x10"] {
            assert!(parse_real(text.as_bytes()).is_err(), "{text}");
        }
    }

    #[test]
    fn integers_are_bounded() {
        assert_eq!(parse_decimal(b"18446744073709551615"), Some(u64::MAX));
        assert_eq!(parse_decimal(b"18446744073709551616"), None);
        assert_eq!(parse_decimal(b"-1"), None);
        assert_eq!(parse_hex(b"ffFF", 4), Some(0xFFFF));
        assert_eq!(parse_hex(b"+FFF", 4), None);
    }
}
