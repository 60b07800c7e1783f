//! The controller's telemetry and state: what it computed, with what, and the state a warm
//! restart or a replay resumes from ([`ControllerTelemetry`], [`ControllerState`],
//! [`ControllerInput`], [`ControllerParameters`]).

use crate::*;

/// Bits of [`ControllerState::flags`].
pub mod controller_state_flags {
    /// The snapshot holds a controller's state (an all-zero snapshot is not one).
    pub const VALID: u32 = 1 << 0;
    /// `last_*` fields hold the last step's values (at least one step was taken).
    pub const HAS_LAST_STEP: u32 = 1 << 1;
    /// The last step saturated: its integral and gain updates were frozen (anti-windup).
    pub const LAST_STEP_FROZEN: u32 = 1 << 2;
    /// `previous_eta_c` holds a value (for the finite-difference `etadot_c` option).
    pub const HAS_PREVIOUS_ETA_C: u32 = 1 << 3;
    /// The last output was a hold (the plant was in safe stop): the next step re-engages
    /// bumplessly (integral initialised so that the sliding variable starts at zero).
    pub const REENGAGE_PENDING: u32 = 1 << 4;
    /// The law changed since the last step: the next step starts the bumpless transfer from
    /// `last_voltage_v`.
    pub const SWITCH_PENDING: u32 = 1 << 5;
}

/// How many run-time parameters a controller has ([`ControllerParameters::values`]); their keys,
/// order, units and ranges are the controller library's (`wmr_controller::parameters`).
pub const PARAMETER_COUNT: usize = 21;

/// The run-time parameters a controller runs with: every `[controller]` key that may change while
/// it runs (gains, limits, the law), as numbers in the controller library's order
/// (`wmr_controller::parameters::KEYS`; a law is its index in `DynamicLaw::ALL`, an absent
/// optional bound is 0, an absent fallback law -1): finite numbers only, so that the JSON of a
/// resume file and of an event carries them.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, serde::Serialize, serde::Deserialize)]
#[type_name("wmr_rt.ControllerParameters.v6")]
pub struct ControllerParameters {
    /// How many requested changes were applied since the controller started from its scenario
    /// (0: the scenario's parameters). A replay applies `values` where it changes.
    pub generation: u64,
    /// The values, in `wmr_controller::parameters::KEYS` order.
    pub values: [f64; PARAMETER_COUNT],
}

impl Default for ControllerParameters {
    fn default() -> Self {
        Self {
            generation: 0,
            values: [0.0; PARAMETER_COUNT],
        }
    }
}

/// Everything a controller needs to resume without a transient (warm restart): the reference
/// generator's state, the integral of the velocity error and the adaptive gain, as they stand
/// *after* a step (ready for the tick after `last_tick`).
///
/// It is also the JSON a restarted controller resumes from (`--resume-from`), hence serde.
#[repr(C)]
#[derive(
    Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, serde::Serialize, serde::Deserialize,
)]
#[type_name("wmr_rt.ControllerState.v6")]
pub struct ControllerState {
    /// Tick of the last step taken.
    pub last_tick: u64,
    /// Tick of the reference generator (its own time: plant tick minus `reference_lag_ticks`).
    pub reference_tick: u64,
    /// Desired pose at `reference_tick`: `[x_d_m, y_d_m, phi_d_rad]`.
    pub reference_pose: [f64; 3],
    /// Integral of the velocity error `I = h * sum e_v`, ready for `last_tick + 1`, `[m, rad]`.
    pub integral_ev: [f64; 2],
    /// Adaptive switching gain `gamma_hat`, ready for `last_tick + 1`.
    pub gamma_hat: [f64; 2],
    /// Velocity error of the last step (held over skipped ticks), `[m/s, rad/s]`.
    pub last_velocity_error: [f64; 2],
    /// Sliding variable of the last step (held over skipped ticks).
    pub last_sliding: [f64; 2],
    /// Previous virtual velocity `[v_c, w_c]` (for the finite-difference `etadot_c` option).
    pub previous_eta_c: [f64; 2],
    /// Plant ticks the reference was paused for (while the plant was in safe stop): the
    /// reference is evaluated at plant tick minus this lag (0 when absent from a resume file).
    #[serde(default)]
    pub reference_lag_ticks: u64,
    /// [`controller_state_flags`] bits.
    pub flags: u32,
    /// Padding, always 0.
    pub reserved: u32,
    /// The bumpless-transfer term still added to the law's voltage after a law switch
    /// `[u_r, u_l]`, V (decays to 0 with the time constant `controller.switch_blend_s`).
    #[serde(default)]
    pub transfer_v: [f64; 2],
    /// The last step's voltage `[u_r, u_l]`, V (where a law switch starts from).
    #[serde(default)]
    pub last_voltage_v: [f64; 2],
    /// The run-time parameters in effect (a warm restart keeps what was set while running;
    /// `generation` 0 with all-zero values in a resume file of an older layout: the scenario's).
    #[serde(default)]
    pub parameters: ControllerParameters,
}

/// Which call of the control law made a telemetry record's output ([`ControllerInput::call`]).
pub mod controller_call {
    /// No call recorded (a record of an older layout).
    pub const NONE: u32 = 0;
    /// `step(tick, pose, velocity)`: the sample was used.
    pub const STEP: u32 = 1;
    /// `hold(tick)`: the plant was in safe stop.
    pub const HOLD: u32 = 2;
    /// `refuse(tick, call_flags)`: the sensor watchdog refused the sample.
    pub const REFUSE: u32 = 3;
    /// `safe_output(call_flags)`: nothing of the controller's state moves (a sample refused for
    /// its header, or no fresh sample at all).
    pub const SAFE_OUTPUT: u32 = 4;
}

/// Which re-synchronisation came before the call ([`ControllerInput::resync`]).
pub mod controller_resync {
    /// None.
    pub const NONE: u32 = 0;
    /// `resync(tick)`.
    pub const RESYNC: u32 = 1;
    /// `resync_paused(tick, driven_until_tick)`.
    pub const PAUSED: u32 = 2;
}

/// What the controller process did with one sample, in the control law's own terms: which
/// library call, with which arguments beyond the sample, after which re-synchronisation. The
/// decisions behind it depend on the wall clock (the sensor watchdog, staleness); recorded, they
/// let a replay make the same calls from the recorded samples and compare every output bit for
/// bit (`wmr-replay`).
#[repr(C)]
#[derive(
    Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, serde::Serialize, serde::Deserialize,
)]
#[type_name("wmr_rt.ControllerInput.v6")]
pub struct ControllerInput {
    /// A [`controller_call`] value.
    pub call: u32,
    /// The flags passed to `refuse` or `safe_output` (0 otherwise).
    pub call_flags: u32,
    /// A [`controller_resync`] value.
    pub resync: u32,
    /// [`controller_flags`] OR-ed into the call's output (`WARM_STARTED` on a warm start's first
    /// step, `RESYNCED`).
    pub added_flags: u32,
    /// `resync_paused`'s `driven_until_tick` (0 otherwise).
    pub driven_until_tick: u64,
    /// The run-time parameters the call was made with: a `generation` other than the previous
    /// call's means a requested change was applied just before this call (`set_parameters`).
    pub parameters: ControllerParameters,
}

/// Controller internals published every tick for the logger and for warm restarts.
#[repr(C)]
#[derive(
    Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, serde::Serialize, serde::Deserialize,
)]
#[type_name("wmr_rt.ControllerTelemetry.v6")]
pub struct ControllerTelemetry {
    /// Common header.
    pub header: Header,
    /// Sequence number of the sensor sample used.
    pub sensor_seq: u64,
    /// Plant tick of that sample.
    pub tick: u64,
    /// The measurement used: pose `[x_m, y_m, phi_rad]` at `tick`.
    pub measured_pose: [f64; 3],
    /// The measurement used: body velocities `[v_m_s, w_rad_s]` at `tick`.
    pub measured_velocity: [f64; 2],
    /// Desired pose `[x_d_m, y_d_m, phi_d_rad]` at `tick`.
    pub reference_pose: [f64; 3],
    /// Virtual velocities from the kinematic law `[v_c_m_s, w_c_rad_s]`.
    pub virtual_velocity: [f64; 2],
    /// Pose error in the robot frame `[e_x_m, e_y_m, e_phi_rad]`.
    pub pose_error: [f64; 3],
    /// Velocity error `e_v = eta_c - eta`, `[m/s, rad/s]`.
    pub velocity_error: [f64; 2],
    /// Sliding variable `S = e_v + C * I`.
    pub sliding: [f64; 2],
    /// Adaptive gain used at this tick.
    pub gamma_hat: [f64; 2],
    /// Voltage output `[u_r, u_l]`, in V.
    pub voltage_v: [f64; 2],
    /// [`controller_flags`] bits.
    pub mode: u32,
    /// Padding, always 0.
    pub reserved: u32,
    /// Age of the sensor sample when the step used it (use time minus its publish time), ns.
    pub sample_age_ns: u64,
    /// Sensor publish to controller receive, ns.
    pub ipc_hop_ns: u64,
    /// The controller loop's timing for this step.
    pub timing: LoopTiming,
    /// State after this step, for warm restarts.
    pub state: ControllerState,
    /// The call that made this output, for replay.
    pub input: ControllerInput,
}
