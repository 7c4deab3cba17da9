//! The link between wirecal and the rig's nodes: winch controllers and pose-sensor nodes.
//!
//! - [`protocol`]: the ASCII line protocol, its frames and a streaming decoder. The protocol
//!   itself, for firmware authors, is described in `wirecal-protocol(7)`.
//! - [`transport`]: byte transports: in-memory pipes, serial ports, pseudo-terminals.
//! - [`adapter`]: drives that do not speak the protocol (ODrive), seen by the host as nodes
//!   that do.
//! - [`host`]: the host side the wizard uses: [`Link`], its [`LinkHandle`] for commands, the
//!   [`LinkEvent`]s its port workers send, and the [`Recorder`] it records frames into.
//!
//! The link knows nothing of the domain (robots, profiles, samples): the simulated rig
//! (`sim`) and the session journal (`session`) sit on top of it.

pub mod adapter;
pub mod host;
pub mod protocol;
pub mod transport;

pub use host::{
    Direction, Link, LinkConfig, LinkError, LinkEvent, LinkHandle, LinkHealth, NodeInfo, PortSpec,
    RecordError, Recorder,
};
pub use transport::{Pty, SerialConfig, SerialTransport, Transport, TransportError, pipe_pair};
