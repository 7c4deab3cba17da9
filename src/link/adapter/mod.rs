//! Drive adapters: motor drives that do not speak `wirecal-protocol(7)` (ODrive), made to
//! look like wirecal winch nodes to the host.
//!
//! An adapter is a [`Transport`](super::Transport): the host writes wirecal frames into it
//! and reads wirecal frames out of it, and behind it the adapter speaks the drive's own
//! protocol on the drive's serial port. So the host, the session journal and replay stay as
//! they are: the journal records the wirecal frames the host saw, a recorded session
//! replays without the drives, and the wizard and `export` need no drive-specific code. The
//! price is that the adapter must answer in the wirecal protocol's terms what the drive
//! offers in its own: where the drive has no equivalent (a word-valued parameter, the pulley
//! geometry) it answers `NAK 6` (unknown key), as a controller that lacks a key does.
//!
//! - [`mechanics`]: motor turns and current ↔ cable length and tension.
//! - [`moteus`]: the moteus adapter (controllers behind an fdcanusb).
//! - [`moteus_protocol`]: the moteus register protocol and the fdcanusb text protocol.
//! - [`odrive_ascii`]: the ODrive ASCII protocol codec (firmware 0.5.x).
//! - [`odrive`]: the ODrive adapter, and the client `rig check` uses.

pub mod mechanics;
pub mod moteus;
pub mod moteus_protocol;
pub mod odrive;
pub mod odrive_ascii;

pub use mechanics::WinchMechanics;

use std::time::{Duration, Instant};

use crate::link::protocol::{Address, Decoder, Frame, Message};

/// The host side of an adapter: the wirecal frames the host writes, decoded, and the ones
/// queued for it to read.
pub(crate) struct HostSide {
    decoder: Decoder,
    outbox: Vec<u8>,
}

impl HostSide {
    pub(crate) fn new() -> HostSide {
        HostSide {
            decoder: Decoder::new(),
            outbox: Vec::new(),
        }
    }

    /// The good frames in what the host wrote (a bad one is dropped, as a node drops it).
    pub(crate) fn frames(&mut self, bytes: &[u8]) -> Vec<Frame> {
        self.decoder.feed(bytes);
        let mut out = Vec::new();
        while let Some(result) = self.decoder.next_frame() {
            if let Ok(frame) = result {
                out.push(frame);
            }
        }
        out
    }

    /// Queue a frame for the host.
    pub(crate) fn emit(&mut self, frame: &Frame) {
        let _ = frame.encode(&mut self.outbox);
    }

    /// Queue a drive's telemetry for the host, as node `src` streaming it.
    pub(crate) fn emit_telemetry(
        &mut self,
        src: Address,
        seq: u16,
        telemetry: crate::link::protocol::Telemetry,
    ) {
        self.emit(&Frame {
            dst: Address::HOST,
            src,
            seq,
            body: Message::Telemetry(telemetry),
        });
    }

    pub(crate) fn is_empty(&self) -> bool {
        self.outbox.is_empty()
    }

    /// Hand the host what is queued; with nothing queued, wait until `due` (the next poll),
    /// at most `timeout`, and hand it nothing.
    pub(crate) fn read(
        &mut self,
        buf: &mut [u8],
        due: Option<Instant>,
        timeout: Duration,
    ) -> usize {
        if self.outbox.is_empty() {
            let wait = due.map_or(timeout, |d| {
                d.saturating_duration_since(Instant::now()).min(timeout)
            });
            std::thread::sleep(wait.max(Duration::from_micros(200)));
            return 0;
        }
        let n = self.outbox.len().min(buf.len());
        buf[..n].copy_from_slice(&self.outbox[..n]);
        self.outbox.drain(..n);
        n
    }
}

/// The drives behind an adapter as the host's nodes: their addresses and what each answers.
pub(crate) trait Nodes {
    /// The node addresses, drive by drive.
    fn addresses(&self) -> Vec<Address>;
    /// Drive `i`'s answer to `frame` (`None`: none, as a silent node or a broadcast).
    fn answer_node(&mut self, i: usize, frame: &Frame) -> Option<Message>;
    fn host(&mut self) -> &mut HostSide;
}

/// Hand a host frame to the drives it is for (every one, for a broadcast) and queue their
/// answers; a broadcast is never answered.
pub(crate) fn dispatch<N: Nodes>(nodes: &mut N, frame: Frame) {
    if frame.src != Address::HOST {
        return;
    }
    let addresses = nodes.addresses();
    for (i, &address) in addresses.iter().enumerate() {
        if !frame.dst.is_broadcast() && frame.dst != address {
            continue;
        }
        if let Some(body) = nodes.answer_node(i, &frame)
            && !frame.dst.is_broadcast()
        {
            nodes.host().emit(&Frame {
                dst: frame.src,
                src: address,
                seq: frame.seq,
                body,
            });
        }
    }
}
