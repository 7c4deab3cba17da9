//! A simulated rig: one winch controller per wire (addresses 1..=n) and an optional pose
//! sensor, speaking the protocol over any [`Transport`](crate::link::Transport), with a robot
//! whose true geometry differs from the nominal profile.
//!
//! [`SimRig`] is a pure state machine: feed it the host's bytes ([`SimRig::receive`]),
//! advance it by an explicit time step ([`SimRig::step`]) and collect what it sends
//! ([`SimRig::take_output`]). Given the seed, the sequence of host bytes and the sequence of
//! steps, its output is the same bit for bit. [`SimServer`] runs it in real time on a
//! transport (an in-memory pipe or a pty master) in a thread of its own.
//!
//! - [`scenario`]: the scenario file (`wirecal-sim/1`): nominal profile, truth, noise, seed.
//! - [`rig`]: the rig's physics and what its sensors read; the operator and fault injection.
//! - [`node`]: the winch controllers' and the pose sensor's firmware: the protocol.
//! - [`server`]: the real-time server on transports.
//! - [`moteus`]: the rig's winches behind simulated moteus controllers on an fdcanusb.
//! - [`odrive`]: the rig's winches behind simulated ODrive boards (ODrive ASCII protocol).

pub mod moteus;
pub mod node;
pub mod odrive;
pub mod rig;
pub mod scenario;
pub mod server;
#[cfg(test)]
mod tests;

pub use rig::{LENGTH_TIME_CONSTANT, PRETENSION, SimRig, WinchState};
pub use scenario::{DEFAULT_SENSOR_ADDRESS, PoseSensorSpec, Scenario, ScenarioError};
pub use server::{SERVER_PERIOD, SimServer, WiredPort};

/// Simulated drives in front of a rig in this process (ODrive boards, or moteus controllers
/// behind an fdcanusb), served until dropped.
pub enum SimDrives {
    Odrive(odrive::OdriveServer),
    Moteus(moteus::MoteusServer),
}

impl SimDrives {
    /// The host's ports to the rig's winches served as `kind` drives behind their adapters;
    /// `None` for wirecal nodes, which need no adapter.
    pub fn in_process(
        kind: crate::rig::DriveKind,
        rig: &std::sync::Arc<std::sync::Mutex<SimRig>>,
    ) -> Option<(Vec<crate::link::PortSpec>, SimDrives)> {
        match kind {
            crate::rig::DriveKind::Wirecal => None,
            crate::rig::DriveKind::Odrive => {
                let (ports, s) = odrive::in_process_ports(rig);
                Some((ports, SimDrives::Odrive(s)))
            }
            crate::rig::DriveKind::Moteus => {
                let (ports, s) = moteus::in_process_ports(rig);
                Some((ports, SimDrives::Moteus(s)))
            }
        }
    }
}
