//! wirecal: commissioning and calibration of cable-driven parallel robots (wire robots).
//!
//! The library holds the engine; the `wirecal` binary is a thin command line over it.
//! - [`model`]: robot geometry, pulley-aware kinematics, Jacobians, sensitivities.
//! - [`profile`]: the YAML robot profile, validated on load, saved atomically.
//! - [`calib`]: calibration from held poses: the paper's stages and the joint estimator.
//! - [`link`]: the line protocol spoken with winch controllers and pose-sensor nodes.
//! - [`rig`]: the rig file: which drive moves which wire, and the winch mechanics.
//! - [`sim`]: a simulated rig whose true geometry differs from the nominal profile.
//! - [`session`]: the session journal and its replay.
//! - [`wizard`]: the interactive commissioning wizard (terminal UI).
//! - [`export`]: writing a profile into the winch controllers.
//! - [`report`]: the commissioning report, one self-contained HTML file.
//! - [`cli`]: the command-line interface.
//! - [`text`]: text bound for a terminal or a message: escapes made visible, long tokens cut.

pub mod calib;
pub mod cli;
pub mod export;
pub mod fsutil;
pub mod link;
pub mod model;
pub mod profile;
pub mod report;
pub mod rig;
pub mod rng;
pub mod session;
pub mod sim;
pub mod text;
pub mod wizard;
