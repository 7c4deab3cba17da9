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
//! - [`odrive_ascii`]: the ODrive ASCII protocol codec (firmware 0.5.x).
//! - [`odrive`]: the ODrive adapter, and the client `rig check` uses.

pub mod mechanics;
pub mod odrive;
pub mod odrive_ascii;

pub use mechanics::WinchMechanics;
