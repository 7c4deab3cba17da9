//! The small value types of the protocol: node addresses, tokens, the parameter keys, the
//! control modes, the fault bits and the NAK codes, each with its form on the wire.

use std::fmt;

use super::MAX_TOKEN_LEN;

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

    pub(super) fn from_bytes(text: &[u8]) -> Result<Token, TokenError> {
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

    /// Optional (a drive behind an adapter may have it, `NAK 6` otherwise): +1 when the
    /// drive's own position grows as cable pays out, −1 when it shrinks.
    pub const DRIVE_DIRECTION: &str = "drive.direction";
    /// The optional numeric keys a controller may have beside [`ALL`].
    pub const OPTIONAL: [&str; 1] = [DRIVE_DIRECTION];

    /// The robot this controller was last exported for (a word, see [`WORDS`]).
    pub const ROBOT_NAME: &str = "robot.name";
    /// The name of this controller's wire in that robot's profile (a word).
    pub const WIRE_NAME: &str = "wire.name";

    /// The keys whose value is a word, not a number: `SET`/`VAL` carry the word itself, or
    /// an empty field for "not set".
    pub const WORDS: [&str; 2] = [ROBOT_NAME, WIRE_NAME];

    /// Whether `key`'s value is a word (see [`WORDS`]).
    pub fn is_word(key: &str) -> bool {
        WORDS.contains(&key)
    }

    /// Every numeric key above, in the order the manual lists them.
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

    pub(super) fn from_mnemonic(word: &[u8]) -> Option<Mode> {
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
