//! The robot model of wmr-rt, as a plain library with no I/O: point-C kinematics (paper eq. 2),
//! the DC-motor-driven dynamics (eq. 9), disturbance models `Fa(t)`, an optional motor-driver
//! voltage limit, and the RK4 sub-stepped plant used by the offline simulator, the plant process,
//! the tests and the benchmarks alike. See `../shared/MODEL.md` for the equations.

pub mod disturbance;
pub mod envelope;
pub mod lanes;
pub mod plant;
pub mod watchdog;

pub use disturbance::{Disturbance, DisturbanceSpec};
pub use envelope::{EnvelopeBreach, EnvelopeConfig, EnvelopeGuard, EnvelopeLimit, SafetyEnvelope};
pub use lanes::{LANES, LanesError, PlantLanes};
pub use plant::{AppliedVoltage, Plant, PlantConfig, PlantState};
pub use watchdog::{
    CommandWatchdog, RearmRefusal, SafeStopLaw, WatchdogConfig, WatchdogState, WatchdogTransition,
};
/// The model pieces shared with the controller live in `wmr-model`; re-exported here.
pub use wmr_model::{
    AngleNear, Dynamics, ParameterError, RobotParams, kinematics, params, point_c_velocity,
    point_c_velocity_from, rk4_step, shown_value,
};
