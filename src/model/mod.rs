//! Robot geometry and its kinematics: pulley-aware inverse kinematics, the wire Jacobian and
//! its rate, parameter sensitivities, and forward kinematics; the calibration samples (held
//! poses) as plain data.

pub mod catenary;
pub mod forward;
pub mod kinematics;
pub mod pose;
pub mod pulley;
pub mod robot;
pub mod sample;
pub mod sensitivity;
pub mod statics;
pub mod workspace;

pub use catenary::{CatenaryError, SagDerivatives, SaggingState, sagging_state};
pub use forward::{
    ForwardError, ForwardOptions, ForwardSolution, forward_kinematics,
    forward_kinematics_under_tension,
};
pub use kinematics::{
    KinematicsError, WireJacobian, WireKinematics, cable_lengths, inverse_kinematics, jacobian,
    jacobian_rate, wire_kinematics,
};
pub use pose::Pose;
pub use pulley::{Singularity, WireState, wire_state};
pub use robot::{GeometryProblems, Platform, Robot, TensionRange, Wire, axis_frame};
pub use sample::{Excluded, ExternalPose, Sample, SampleSet};
pub(crate) use sensitivity::wire_reading_of;
pub use sensitivity::{
    Needed, WireReading, WireSensitivity, pose_reading, reading_length, sagging, sensitivities,
    wire_reading, wire_sensitivity,
};
