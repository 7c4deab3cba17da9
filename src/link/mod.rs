//! The link between wirecal and the rig's nodes: winch controllers and pose-sensor nodes.
//!
//! - [`protocol`]: the ASCII line protocol, its frames and a streaming decoder. The protocol
//!   itself, for firmware authors, is described in `wirecal-protocol(7)`.

pub mod protocol;
