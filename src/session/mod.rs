//! A commissioning session on disk: the journal the link records into, and its replay.
//!
//! - [`journal`]: the session journal, JSON Lines (`wirecal-session(5)`): every frame, the
//!   operator's actions and the captured samples, and reading it back.
//! - [`replay`]: plays a journal back as a transport and stops where the host diverges from
//!   it.

pub mod journal;
pub mod replay;

pub use journal::{
    Cut, Journal, JournalContents, JournalError, Record, RecordSample, Resumed, read_journal,
    samples_from_journal,
};
pub use replay::{Divergence, ReplayTransport};
