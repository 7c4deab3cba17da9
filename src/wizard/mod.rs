//! The commissioning wizard: an interactive terminal UI (ratatui + crossterm) that walks an
//! operator through a recommissioning, in the Elm architecture.
//!
//! - [`app`]: the state, owned by one loop.
//! - [`update`]: `update(&mut App, Msg) -> Vec<Effect>`, pure and tested without a terminal.
//! - [`view`]: `draw(frame, &App)`, pure; one module per step plus the bars and overlays.
//! - [`runtime`]: the terminal, the input thread, the loop, and the [`runtime::Backend`]
//!   that carries out effects on the link; the calibration runs on a worker thread.
//! - [`plan`]: free parameters, pose count, pose choice and predicted accuracy.
//! - [`resume`]: state back from a session journal.
//! - [`keys`]: every key, for the key bar and the help.

pub mod app;
pub mod headless;
pub mod keys;
pub mod plan;
pub mod resume;
pub mod runtime;
pub mod script;
pub mod update;
pub mod view;

pub use app::{App, Session, Step};
pub use update::{Effect, Msg, update};
