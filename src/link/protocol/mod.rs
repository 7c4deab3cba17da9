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
//!
//! The codec is split by what it does (the items are all here, at `link::protocol`):
//! - `values`: addresses, tokens, parameter keys, modes, fault bits, NAK codes.
//! - `message`: the messages, the frame, and encoding a frame.
//! - `frame_decode`: decoding one frame's line, field by field.
//! - `decoder`: the streaming decoder over a byte stream, and its counters.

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

mod decoder;
mod frame_decode;
mod message;
#[cfg(test)]
mod tests;
mod values;

pub use decoder::{Decoder, LinkCounters};
pub use frame_decode::{FrameError, Malformed};
pub use message::{EncodeError, Frame, Message, PoseReading, SensorInfo, Telemetry, WinchInfo};
pub use values::{Address, Faults, Mode, NakCode, Token, TokenError, keys};
