//! The commissioning wizard: an interactive terminal UI (ratatui + crossterm) that walks an
//! operator through a recommissioning, in the Elm architecture.
//!
//! - [`app`]: the state, owned by one loop.
//! - [`msg`]: what comes in ([`Msg`]), what goes out ([`Effect`]), and the journaled
//!   actions ([`msg::JournalAction`]), written and read back by one type.
//! - [`update`]: `update(&mut App, Msg) -> Vec<Effect>`, pure and tested without a terminal:
//!   the global keys, the E-stop, routing to the step, the clock and the link events.
//! - [`steps`]: one module per step: its key table (dispatch, key bar, help and script
//!   runner in one), what its actions do, and its view.
//! - [`motion`]: the jog's checks (run on a worker), its ramp and setpoints, hold tensions.
//! - [`capture`]: settling and capture.
//! - [`history`]: the last 30 s of every wire's tension and reading, for the live plots.
//! - [`view`]: `draw(frame, &App)`, pure: the frame, the bars, the overlays, shared helpers.
//! - [`runtime`]: the terminal, the input thread, the loop, and the [`runtime::Backend`]
//!   that carries out effects on the link; the calibration, the planner and the jog checks
//!   run on worker threads.
//! - [`headless`]: the same `update` driven by a program, workers in its own thread.
//! - [`script`]: scripts of operator actions for the headless driver.
//! - [`plan`]: free parameters, pose count, pose choice and predicted accuracy.
//! - [`resume`]: state back from a session journal.

pub mod app;
pub mod capture;
pub mod headless;
pub mod history;
pub mod motion;
pub mod msg;
pub mod plan;
pub mod resume;
pub mod runtime;
pub mod script;
pub mod steps;
pub mod update;
pub mod view;

pub use app::{App, Session, Step};
pub use msg::{Effect, JournalAction, Msg};
pub use update::update;

/// A number the operator typed (finite only).
pub(crate) fn parse_number(text: &str) -> Option<f64> {
    text.trim().parse::<f64>().ok().filter(|v| v.is_finite())
}
