//! Decoding one frame: the errors a line can have, and its fields read in order.

use super::message::{Frame, Message};
use super::{
    Address, Faults, MAX_FRAME_LEN, Mode, NakCode, PoseReading, SensorInfo, Telemetry, Token,
    WinchInfo, keys,
};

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
    #[error("an integer is wider than its field")]
    OutOfRange,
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
pub(super) struct Fields<'a> {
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

    /// A decimal integer without sign; all digits but above `max` (or above u64) is
    /// [`Malformed::OutOfRange`], so that a node can tell "too big" from "not a number".
    fn uint(&mut self, max: u64) -> Result<u64, Malformed> {
        let field = self.next()?;
        match parse_decimal(field) {
            Some(v) if v <= max => Ok(v),
            _ if !field.is_empty() && field.iter().all(u8::is_ascii_digit) => {
                Err(Malformed::OutOfRange)
            }
            _ => Err(Malformed::Number),
        }
    }

    /// An optional last field: `None` when the frame ends here.
    fn trailing_u16(&mut self) -> Result<Option<u16>, Malformed> {
        match self.rest {
            None => Ok(None),
            Some(_) => self.u16().map(Some),
        }
    }

    fn optional_token(&mut self) -> Result<Option<Token>, Malformed> {
        match self.next()? {
            b"" => Ok(None),
            field => Token::from_bytes(field)
                .map(Some)
                .map_err(|_| Malformed::Word),
        }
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

pub(super) fn parse_decimal(field: &[u8]) -> Option<u64> {
    if field.is_empty() || field.len() > 20 {
        return None;
    }
    field.iter().try_fold(0u64, |acc, &b| {
        let digit = b.checked_sub(b'0').filter(|&d| d < 10)?;
        acc.checked_mul(10)?.checked_add(digit.into())
    })
}

/// Exactly `digits` hex digits (either case) as a u16; `digits` is at most 4.
pub(super) fn parse_hex(field: &[u8], digits: usize) -> Option<u16> {
    if field.len() != digits || digits > 4 {
        return None;
    }
    field.iter().try_fold(0u16, |acc, &b| {
        let nibble = (b as char).to_digit(16)?;
        Some((acc << 4) | nibble as u16)
    })
}

pub(super) fn parse_real(field: &[u8]) -> Result<f64, Malformed> {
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

/// The addresses and sequence number of a frame body whose checksum was good but whose
/// message did not parse: enough for a node to answer it with `NAK`. `None` if the header
/// itself is unreadable.
pub(super) fn parse_header(body: &[u8]) -> Option<(Address, Address, u16)> {
    let mut f = Fields::new(body);
    let address = |field: &[u8]| {
        parse_decimal(field)
            .filter(|&v| v <= 255)
            .map(|v| Address(v as u8))
    };
    let dst = address(f.next().ok()?)?;
    let src = address(f.next().ok()?)?;
    let seq = parse_decimal(f.next().ok()?).filter(|&v| v <= u16::MAX.into())? as u16;
    Some((dst, src, seq))
}

pub(super) fn parse_body(body: &[u8]) -> Result<Frame, Malformed> {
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
            rate_max: f.trailing_u16()?,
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
        b"SET" => match f.token()? {
            key if keys::is_word(key.as_str()) => Message::SetWord {
                key,
                word: f.optional_token()?,
            },
            key => Message::Set {
                key,
                value: f.real()?,
            },
        },
        b"SAVE" => Message::Save,
        b"VAL" => match f.token()? {
            key if keys::is_word(key.as_str()) => Message::Word {
                key,
                word: f.optional_token()?,
            },
            key => Message::Value {
                key,
                value: f.real()?,
            },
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
