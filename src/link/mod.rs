//! The link between wirecal and the rig's nodes: winch controllers and pose-sensor nodes.
//!
//! - [`protocol`]: the ASCII line protocol, its frames and a streaming decoder. The protocol
//!   itself, for firmware authors, is described in `wirecal-protocol(7)`.
//! - [`transport`]: byte transports: in-memory pipes, serial ports, pseudo-terminals.
//! - [`host`]: the host side the wizard uses: [`Link`], its [`LinkHandle`] for commands and
//!   the [`LinkEvent`]s its port workers send.
//! - [`sim`]: a simulated rig whose true geometry differs from the nominal profile.
//! - [`journal`]: the session journal, JSON Lines (`wirecal-session(5)`).
//! - [`replay`]: plays a journal back and stops where the host diverges from it.

pub mod host;
pub mod journal;
pub mod protocol;
pub mod replay;
pub mod sim;
pub mod transport;

pub use host::{
    Link, LinkConfig, LinkError, LinkEvent, LinkHandle, LinkHealth, NodeInfo, PortSpec,
};
pub use journal::{Journal, JournalError, Record, read_journal, samples_from_journal};
pub use replay::{Divergence, ReplayTransport};
pub use sim::{Scenario, SimRig, SimServer};
pub use transport::{Pty, SerialConfig, SerialTransport, Transport, TransportError, pipe_pair};
