//! Fixed-size messages exchanged between the wmr-rt processes over iceoryx2.
//!
//! Every sample is `#[repr(C)]`, made of plain integers, floats and arrays (no pointers, no
//! nalgebra types), and derives iceoryx2's [`ZeroCopySend`], so it can live in shared memory and be
//! read by another process without copying or decoding.
//!
//! # Versioning
//! Two processes built from different versions of this crate must refuse to talk rather than
//! misread each other. Two mechanisms enforce it:
//! - each type carries an iceoryx2 type name that embeds [`LAYOUT_VERSION`]
//!   (`"wmr_rt.SensorSample.v6"`, ...). iceoryx2 compares type name, size and alignment when a
//!   port opens a service, so a peer with another layout is refused at connection;
//! - each sample's [`Header::layout_version`] carries the version again, so a receiver can check
//!   a sample it got through any other path.
//!
//! Bump [`LAYOUT_VERSION`] *and* the `type_name` literals whenever a field changes; the layout tests
//! (`size_of` pinned per type) fail until both are done.
//!
//! # Units
//! SI throughout, stated in the field names: `_m`, `_rad`, `_m_s`, `_rad_s`, `_v`, `_ns`.
//! Time stamps are CLOCK_MONOTONIC nanoseconds; plant time is `tick * period`.

pub use iceoryx2_bb_derive_macros::ZeroCopySend;
pub use iceoryx2_bb_elementary_traits::zero_copy_send::ZeroCopySend;

pub mod record;

/// Version of the message layout; part of every type name and every [`Header`].
pub const LAYOUT_VERSION: u32 = 6;

/// Which process published a sample.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ProcessId {
    /// The plant / sensor emulator.
    Plant = 1,
    /// The 1 kHz controller.
    Controller = 2,
    /// The logger.
    Logger = 3,
    /// The launcher / supervisor.
    Supervisor = 4,
    /// The offline simulator.
    Simulator = 5,
    /// The fault-injection tool (`wmr-fault`).
    FaultInjector = 6,
    /// The fleet bridge (`wmr-bridge`): the stack's relay to Zenoh.
    Bridge = 7,
    /// The controller's parameter thread (`wmr-stack set`, `get`): a second events publisher of
    /// the controller process, with a sequence of its own, told apart from the loop's so that a
    /// reader tracks each ([`ProcessId::process`] is [`ProcessId::Controller`]).
    ControllerParameters = 8,
    /// The Foxglove monitor (`wmr-monitor`): it records the requests it refused.
    Monitor = 9,
}

impl ProcessId {
    /// Decodes the raw value carried in a [`Header`]; `None` for an unknown value.
    pub fn from_raw(raw: u32) -> Option<Self> {
        match raw {
            1 => Some(Self::Plant),
            2 => Some(Self::Controller),
            3 => Some(Self::Logger),
            4 => Some(Self::Supervisor),
            5 => Some(Self::Simulator),
            6 => Some(Self::FaultInjector),
            7 => Some(Self::Bridge),
            8 => Some(Self::ControllerParameters),
            9 => Some(Self::Monitor),
            _ => None,
        }
    }

    /// The name run-directory files use (`plant`, `controller`, `logger`, `supervisor`,
    /// `simulator`, `fault-injector`, `bridge`, `controller-parameters`, `monitor`).
    pub fn name(self) -> &'static str {
        match self {
            Self::Plant => "plant",
            Self::Controller => "controller",
            Self::Logger => "logger",
            Self::Supervisor => "supervisor",
            Self::Simulator => "simulator",
            Self::FaultInjector => "fault-injector",
            Self::Bridge => "bridge",
            Self::ControllerParameters => "controller-parameters",
            Self::Monitor => "monitor",
        }
    }

    /// The process this source publishes from: itself, but [`ProcessId::Controller`] for its
    /// parameter thread.
    pub fn process(self) -> Self {
        match self {
            Self::ControllerParameters => Self::Controller,
            other => other,
        }
    }

    /// The name of a raw process id (`unknown` for one this build does not know).
    pub fn name_of_raw(raw: u32) -> &'static str {
        Self::from_raw(raw).map_or("unknown", Self::name)
    }
}

/// Common first field of every sample.
#[repr(C)]
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend, serde::Serialize, serde::Deserialize,
)]
#[type_name("wmr_rt.Header.v6")]
pub struct Header {
    /// [`LAYOUT_VERSION`] of the publisher.
    pub layout_version: u32,
    /// Publishing process, a [`ProcessId`] as `u32`.
    pub source: u32,
    /// Per-topic sequence number, starting at 1 and increasing by 1 per published sample, so that a
    /// receiver can count every lost sample.
    pub seq: u64,
    /// CLOCK_MONOTONIC time at which the sample was published, in ns.
    pub stamp_ns: u64,
}

impl Header {
    /// A header for the current layout.
    pub fn new(source: ProcessId, seq: u64, stamp_ns: u64) -> Self {
        Self {
            layout_version: LAYOUT_VERSION,
            source: source as u32,
            seq,
            stamp_ns,
        }
    }

    /// Whether the publisher used the same layout as this build.
    pub fn has_current_layout(&self) -> bool {
        self.layout_version == LAYOUT_VERSION
    }
}

/// A sample that starts with a [`Header`]: every type published on the stack's topics. The loop
/// toolkit (`wmr_runtime::loop_kit`) checks and stamps samples through it.
pub trait Message: Copy + core::fmt::Debug + Default + 'static {
    /// The sample's header.
    fn header(&self) -> &Header;
    /// The sample's header, to stamp it.
    fn header_mut(&mut self) -> &mut Header;
}

macro_rules! impl_message {
    ($($t:ty),*) => {$(
        impl Message for $t {
            #[inline]
            fn header(&self) -> &Header {
                &self.header
            }
            #[inline]
            fn header_mut(&mut self) -> &mut Header {
                &mut self.header
            }
        }
    )*};
}

impl_message!(
    SensorSample,
    ActuatorCommand,
    ControllerTelemetry,
    Event,
    Request,
    HistogramSnapshot
);

/// Bits of [`SensorSample::flags`].
pub mod sensor_flags {
    /// The plant is in safe stop: it applies the safe-stop voltage, not the commands.
    pub const SAFE_STOP: u32 = 1 << 0;
    /// No fresh command arrived for `command_timeout`: the last command is being held.
    pub const HOLDING_COMMAND: u32 = 1 << 1;
    /// The applied voltage was clipped by the motor driver's limit.
    pub const VOLTAGE_SATURATED: u32 = 1 << 2;
    /// Ticks were missed since the previous sample (physics integrated the whole interval).
    pub const MISSED_TICKS: u32 = 1 << 3;
    /// The sample was deliberately corrupted by fault injection.
    pub const FAULT_INJECTED: u32 = 1 << 4;
    /// Commands were refused for their header since the previous sample (sequence number not
    /// increasing, or stamp from the future); they were not applied.
    pub const COMMAND_REFUSED: u32 = 1 << 5;
    /// The plant re-armed less than `plant.watchdog.rearm_ramp_s` ago: the growth of the
    /// applied voltage is limited to `rearm_slew_v_per_s` (the re-arm ramp).
    pub const REARM_RAMP: u32 = 1 << 6;
    /// The safe stop is latched because the drive left the safety envelope (`[envelope]`):
    /// only an explicit re-arm, with the robot back inside, clears it.
    pub const ENVELOPE_STOP: u32 = 1 << 7;
}

/// Timing of one loop iteration, measured by the process that publishes the sample (CLOCK_MONOTONIC,
/// ns). These per-tick figures feed the jitter and latency histograms.
#[repr(C)]
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend, serde::Serialize, serde::Deserialize,
)]
#[type_name("wmr_rt.LoopTiming.v6")]
pub struct LoopTiming {
    /// The absolute deadline this iteration was scheduled for (0 in lockstep mode).
    pub deadline_ns: u64,
    /// Actual wake-up time minus the deadline (0 in lockstep mode).
    pub wakeup_latency_ns: u64,
    /// This wake-up minus the previous one.
    pub period_ns: u64,
    /// Wake-up to publish of the *previous* iteration (this one's is not known until it publishes).
    pub previous_compute_ns: u64,
    /// Deadlines missed so far (late wake-ups that skipped whole periods), total.
    pub deadline_misses_total: u64,
    /// Overruns so far: iterations whose work (wake-up to publish) exceeded the period, total.
    pub overruns_total: u64,
    /// The CPU the loop woke on (`sched_getcpu` right after the wake-up; [`UNKNOWN_CPU`] where
    /// the system does not say). Deadline misses are attributed against the canaries of this
    /// CPU and of `sleep_cpu`.
    pub wake_cpu: u32,
    /// The CPU the previous iteration ended on, where the loop went to sleep and its timer was
    /// armed (an unpinned loop may wake elsewhere); [`UNKNOWN_CPU`] before the first.
    pub sleep_cpu: u32,
}

/// [`LoopTiming::wake_cpu`] and [`CanaryBatch::cpu`] when the CPU is not known.
pub const UNKNOWN_CPU: u32 = u32::MAX;

/// Measurement published by the plant every tick: the robot's state at `tick`, before the command
/// for that tick is applied.
#[repr(C)]
#[derive(
    Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, serde::Serialize, serde::Deserialize,
)]
#[type_name("wmr_rt.SensorSample.v6")]
pub struct SensorSample {
    /// Common header (sequence number, publish time).
    pub header: Header,
    /// Plant tick index k; plant time is `k * period`.
    pub tick: u64,
    /// Plant time `k * period`, in ns.
    pub plant_time_ns: u64,
    /// Pose of point C: `[x_m, y_m, phi_rad]`.
    pub pose: [f64; 3],
    /// Body velocities: `[v_m_s, w_rad_s]`.
    pub velocity: [f64; 2],
    /// Wheel speeds `[omega_r, omega_l]`, in rad/s.
    pub wheel_speed_rad_s: [f64; 2],
    /// Voltages applied over the previous tick `[u_r, u_l]`, in V.
    pub applied_voltage_v: [f64; 2],
    /// Sequence number of the command applied over the previous tick (0: none yet).
    pub command_seq: u64,
    /// Plant tick at which that command arrived (the plant's first tick before any): while the
    /// plant is in safe stop, the tick the robot stopped being driven.
    pub last_command_tick: u64,
    /// Ticks missed since the plant started (late wake-ups), total.
    pub missed_ticks_total: u64,
    /// Loop latency of the last command received: this plant's publish of the sensor sample it
    /// was computed from to its arrival here, in ns (0: none yet).
    pub loop_latency_ns: u64,
    /// The plant loop's timing for this tick.
    pub timing: LoopTiming,
    /// [`sensor_flags`] bits.
    pub flags: u32,
    /// Padding, always 0.
    pub reserved: u32,
}

impl SensorSample {
    /// Whether every physical value is finite.
    pub fn is_finite(&self) -> bool {
        self.pose
            .iter()
            .chain(&self.velocity)
            .chain(&self.wheel_speed_rad_s)
            .chain(&self.applied_voltage_v)
            .all(|x| x.is_finite())
    }
}

/// Bits of the controller's mode word ([`ActuatorCommand::mode`], [`ControllerTelemetry::mode`]).
pub mod controller_flags {
    /// The output is the safe command (zero voltage), not the control law's.
    pub const SAFE_OUTPUT: u32 = 1 << 0;
    /// An input (pose, velocity) was NaN or infinite.
    pub const NON_FINITE_INPUT: u32 = 1 << 1;
    /// The computed voltage was NaN or infinite (absurd but finite input).
    pub const NON_FINITE_OUTPUT: u32 = 1 << 2;
    /// The voltage was clamped to the actuator limit; the integral and the adaptive gain were frozen
    /// this tick (anti-windup).
    pub const SATURATED: u32 = 1 << 3;
    /// The requested tick went backwards or jumped further than the controller catches up in one
    /// step: the reference could not be evaluated at that time.
    pub const INVALID_TICK: u32 = 1 << 4;
    /// The sensor sample is stale (no new sequence number for `sensor_timeout`).
    pub const SENSOR_STALE: u32 = 1 << 5;
    /// The sensor sample is out of physical range.
    pub const SENSOR_OUT_OF_RANGE: u32 = 1 << 6;
    /// The controller started from a published state snapshot (warm restart).
    pub const WARM_STARTED: u32 = 1 << 7;
    /// The controller re-synchronised its reference on this step (the plant restarted, or came
    /// back after a stale period with a tick jump).
    pub const RESYNCED: u32 = 1 << 8;
    /// A sensor sample was refused for its header: its sequence number did not increase, or its
    /// stamp lies in the future (garbage from a broken or hostile publisher).
    pub const SENSOR_BAD_HEADER: u32 = 1 << 9;
    /// The plant is in safe stop (the sample says `SAFE_STOP`): the controller's voltage is not
    /// applied, so it outputs 0 V, freezes the integral and the adaptive gain, and pauses its
    /// reference until the plant re-arms (bumpless re-engagement).
    pub const PLANT_STOPPED: u32 = 1 << 10;
    /// The first step after a hold: the integral was initialised from the current state so that
    /// the sliding variable starts at zero (bumpless re-engagement).
    pub const REENGAGED: u32 = 1 << 11;
    /// The law changed at this step (on request or to the fallback): the bumpless transfer
    /// started (`transfer_v` of the state).
    pub const LAW_SWITCHED: u32 = 1 << 12;
    /// The sliding variable or the voltage left its fallback bound at this step: the next step
    /// runs `controller.fallback_law`.
    pub const FALLBACK_ENGAGED: u32 = 1 << 13;
    /// The controller's internal state (integral, adaptive gain, transfer term) was poisoned
    /// (non-finite, or beyond what the drive can deliver) and reset: the safe output this step,
    /// a bumpless re-engagement the next.
    pub const STATE_RESET: u32 = 1 << 14;
}

/// Motor voltages computed by the controller from one sensor sample.
#[repr(C)]
#[derive(
    Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, serde::Serialize, serde::Deserialize,
)]
#[type_name("wmr_rt.ActuatorCommand.v6")]
pub struct ActuatorCommand {
    /// Common header.
    pub header: Header,
    /// Sequence number of the sensor sample this command was computed from.
    pub sensor_seq: u64,
    /// Publish time of that sensor sample, in ns (CLOCK_MONOTONIC).
    pub sensor_stamp_ns: u64,
    /// Plant tick this command is for.
    pub tick: u64,
    /// Motor voltages `[u_r, u_l]`, in V.
    pub voltage_v: [f64; 2],
    /// [`controller_flags`] bits.
    pub mode: u32,
    /// Padding, always 0.
    pub reserved: u32,
}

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

/// What an [`Event`] reports.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EventKind {
    /// A process started (`value[0]`: 1 for a warm start, 0 for a cold one).
    ProcessStarted = 1,
    /// A process is stopping cleanly.
    ProcessStopping = 2,
    /// The plant entered safe stop (`count`: ns from the last good command to the safe stop).
    SafeStopEntered = 3,
    /// The plant left safe stop (re-armed).
    SafeStopCleared = 4,
    /// The controller's sensor input became stale, non-finite or out of range (`count`: mode bits).
    SensorFault = 5,
    /// The controller's sensor input is valid again.
    SensorRecovered = 6,
    /// A loop overran its period (`count`: iterations that overran; `value[0]`: the longest
    /// one's work, ns; `value[1]`: 1 when the episode began at the loop's start-up, its cold
    /// start, which is no fault).
    Overrun = 7,
    /// A fault was injected (`count`: the [`RequestKind`], `value[0]`: ticks, `value[1]`: the
    /// delay in ns or the [`Corruption`] code).
    FaultInjected = 8,
    /// The supervisor started a child (`subject`: which one, `count`: its pid).
    ProcessSpawned = 9,
    /// A child exited (`subject`: which one; `count`: the exit code, or the signal number when
    /// `value[0]` is 1; `value[1]`: seconds it ran).
    ProcessExited = 10,
    /// The supervisor restarts a child (`subject`; `count`: restarts within the window so far;
    /// `value[0]`: 1 for a warm restart, 0 for a cold one; `value[1]`: back-off, s).
    ProcessRestarted = 11,
    /// A child failed more often than its restart policy allows: the stack stops (`subject`,
    /// `count`: restarts within the window).
    RestartLimitReached = 12,
    /// The controller re-synchronised on a plant that restarted or came back after a stall
    /// (`count`: the new tick; `value[0]`: 1 when the adaptive state was reset, 0 when it was kept;
    /// `value[1]`: 1 when the reference was paused because the plant is in safe stop).
    ControllerResynced = 13,
    /// A request was refused (`count`: the [`RequestKind`]; `value[0]`: 1 when fault injection is
    /// disabled by `runtime.fault_injection`, 2 when the request is malformed, 3 nothing to do (a
    /// re-arm outside safe stop), 4 a re-arm onto a command outside the envelope, 5 a re-arm while
    /// no fresh command arrives).
    RequestRefused = 14,
    /// A loop woke up at least [`LATE_WAKEUP_EVENT_NS`] after its deadline: it was stalled (a
    /// host stall of its vCPU, SIGSTOP, starvation) (`count`: ns late). Tells a stall from a fault.
    LateWakeup = 15,
    /// Samples were refused for their header (`value[0]`: reason bits, 1 sequence number not
    /// increasing, 2 stamp from the future; `count`: refused so far by this process): once per
    /// episode, from the loop that refused them.
    InputRefused = 16,
    /// The supervisor found a child stalled (`subject`; `count`: ms without progress; `value[0]`:
    /// 1 when it was stopped, state T; `value[1]`: its `stall_timeout_s`): it kills it, and the
    /// restart policy decides what follows.
    ProcessStalled = 17,
    /// The supervisor found the instance's shared memory or IPC files removed during the run
    /// (`count`: files missing; `value[0]`: files expected): the processes can no longer connect,
    /// so the stack stops, non-zero.
    IpcLost = 18,
    /// The logger cannot write its files (disk full, I/O error): from now on records are counted
    /// as lost (`count`: records written so far; `value[0]`: the OS error number, `value[1]`:
    /// plant time of the failure, s).
    LogWriteFailed = 19,
    /// The supervisor's account of what a dead child published on one topic, so that the
    /// logger counts what it never received as lost even when it was down itself (`subject`: the
    /// child; `count`: [`publisher_key`] of the publisher; `value[0]`: its last sequence number;
    /// `value[1]`: the [`AccountedTopic`]).
    LastPublished = 20,
    /// The logger attributed a loop's deadline miss (`subject`: the loop; `tick`: the loop's
    /// tick; `count`: ns late; `value[0]`: the CPU it woke on, `value[1]`: the [`MissCause`]).
    DeadlineMiss = 21,
    /// The logger took an operator's request for a black-box dump ([`RequestKind::Dump`]):
    /// its black box writes the seconds before now as a fault would (`tick`: the last plant tick
    /// it received; `count`: the request kind, 5).
    DumpRequested = 22,
    /// A run-time parameter changed on request (`wmr-stack set`, the monitor): one event per
    /// value (`tick`: the first tick computed with the new value; `count`: the value's index in
    /// `wmr_controller::parameters::KEYS`; `value`: `[old, new]`).
    ParameterChanged = 23,
    /// The controller switched to `controller.fallback_law` by itself: the sliding variable or
    /// the voltage left its bound (`tick`; `count`: the law it left, as an index in
    /// `DynamicLaw::ALL`; `value[0]`: 1 for the sliding bound, 2 for the voltage bound;
    /// `value[1]`: the value that crossed it). Back only on request.
    FallbackEngaged = 24,
    /// The fleet bridge refused a request that came from the network ([`NetworkRequest`] as
    /// `count`; `value[0]`: the [`NetworkRefusal`] reason; `value[1]`: the asking user's line in
    /// the bridge's users file, 0 when no user is known): nothing was handed to the stack.
    NetworkRequestRefused = 25,
    /// The drive left the safety envelope (`[envelope]`): a latched safe stop, cleared only by
    /// an explicit re-arm with the robot back inside (`count`: the limit, 1 voltage, 2 wheel
    /// speed, 3 robot speed; `value`: `[the value seen, the limit]`, V, rad/s or m/s).
    EnvelopeExceeded = 26,
    /// The monitor refused a client's request to change the robot (a Foxglove `setParameters`):
    /// writes are off (`--writes none`, the default), or the client is not the stack's owner.
    /// One event per key asked (`count`: the key's index in
    /// `wmr_controller::parameters::SETTABLE`, `u64::MAX` for a name that is none;
    /// `value[0]`: the client's uid, -1 when unknown; `value[1]`: the client's IPv4 address and
    /// port as `address * 65536 + port`, -1 for another address family).
    MonitorRequestRefused = 27,
    /// The monitor could not serve on its address (`count`: the port; `value[0]`: the OS error
    /// number, 98 when another process holds the port): no Foxglove view of this run.
    MonitorUnavailable = 28,
    /// The controller found its internal state poisoned and reset it (`count`: which parts, 1
    /// the integral, 2 the adaptive gain, 4 the transfer term; `value[0]`: 1 when it was the
    /// state a warm restart offered, refused for a cold start).
    ControllerStateReset = 29,
    /// The logger closed the run's recording file and started the next (`[logger]
    /// split_after_s` / `split_after_bytes`; `count`: the new file's number, `run.N.mcap`;
    /// `value`: `[the closed file's bytes, its plant time, s]`).
    RecordingSplit = 30,
    /// The logger removed a whole recording file to keep the run within `[logger]
    /// disk_budget_bytes`, oldest first (`count`: its number, 0 for `run.mcap`; `value`: `[its
    /// bytes, the budget, bytes]`).
    RecordingRemoved = 31,
    /// The fleet bridge handed an operator's request to the stack ([`NetworkRequest`] as
    /// `count`; `value[0]`: 1 when the stack did it, 0 when the stack refused it; `value[1]`:
    /// the operator's line in the bridge's users file). Who asked, for every accepted request.
    NetworkRequestTaken = 32,
    /// The fleet bridge's Zenoh refused a peer's login (`count`: 1 a wrong password, 2 a user
    /// the users file does not know; `value[0]`: the peer's address as
    /// [`pack_ipv4_endpoint`], -1 when unknown). Zenoh never says which user tried.
    NetworkLoginRefused = 33,
    /// The monitor took a client's request to change the robot (a Foxglove `setParameters`
    /// from the stack's owner, with `--writes owner`) and handed it to the controller: one
    /// event per key asked, whether the controller applied it or not (what it applied are its
    /// `ParameterChanged` events). Who asked, for every accepted write (`count`: the key's index
    /// in `wmr_controller::parameters::SETTABLE`; `value[0]`: the client's uid; `value[1]`: its
    /// address as [`pack_ipv4_endpoint`]).
    MonitorRequestTaken = 34,
    /// The fleet bridge's Zenoh access control denied a peer a write on the fleet's keys: a
    /// put, a delete, a reply, a queryable or a liveliness token (what a spoofer declares).
    /// One event per peer, write and key (`count`: the [`NetworkWrite`]; `value[0]`: the
    /// peer's user's line in the bridge's reading users file, 0 when it logged in as none;
    /// `value[1]`: 1 when the key is the bridge's own robot's, 0 another's).
    NetworkWriteDenied = 35,
    /// A process could not publish samples on one of its topics: the loan or the send of
    /// iceoryx2 failed (a broken or exhausted shared-memory segment). The samples are lost (their
    /// sequence numbers are gaps the logger counts as lost), the loop keeps its period. At most
    /// one event per topic and second while they fail, and one at the process's end for the
    /// rest (`count`: samples that failed on the topic so far; `value[0]`: the
    /// [`AccountedTopic`]; `value[1]`: how many failed since the previous such event).
    PublishFailed = 36,
}

/// A write on the network that Zenoh's access control denied
/// ([`EventKind::NetworkWriteDenied`]'s `count`).
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NetworkWrite {
    /// A put (a publication).
    Put = 1,
    /// A delete.
    Delete = 2,
    /// A reply to a query.
    Reply = 3,
    /// A queryable declared (an answer to `status`, `summary`, requests).
    Queryable = 4,
    /// A liveliness token declared (`alive`).
    LivelinessToken = 5,
}

impl NetworkWrite {
    /// Every write, in code order.
    pub const ALL: [Self; 5] = [
        Self::Put,
        Self::Delete,
        Self::Reply,
        Self::Queryable,
        Self::LivelinessToken,
    ];

    /// Decodes the raw value; `None` for an unknown one.
    pub fn from_raw(raw: u64) -> Option<Self> {
        Self::ALL.into_iter().find(|w| *w as u64 == raw)
    }

    /// The write's name in `events.jsonl` (`put`, `delete`, `reply`, `queryable`,
    /// `liveliness_token`).
    pub fn name(self) -> &'static str {
        match self {
            Self::Put => "put",
            Self::Delete => "delete",
            Self::Reply => "reply",
            Self::Queryable => "queryable",
            Self::LivelinessToken => "liveliness_token",
        }
    }
}

/// An IPv4 endpoint as one event value: `address * 65536 + port` (exact in an f64, below
/// 2^48); -1 for another address family. An IPv4-mapped IPv6 address counts as IPv4.
pub fn pack_ipv4_endpoint(endpoint: std::net::SocketAddr) -> f64 {
    let ip = match endpoint.ip() {
        std::net::IpAddr::V4(v4) => Some(v4),
        std::net::IpAddr::V6(v6) => v6.to_ipv4_mapped(),
    };
    ip.map_or(-1.0, |ip| {
        (u64::from(u32::from(ip)) * 65536 + u64::from(endpoint.port())) as f64
    })
}

/// [`pack_ipv4_endpoint`] read back; `None` for -1 (or any value that is not one).
pub fn unpack_ipv4_endpoint(value: f64) -> Option<std::net::SocketAddrV4> {
    if !(0.0..281_474_976_710_656.0).contains(&value) || value.fract() != 0.0 {
        return None;
    }
    let packed = value as u64;
    Some(std::net::SocketAddrV4::new(
        std::net::Ipv4Addr::from((packed >> 16) as u32),
        (packed & 0xffff) as u16,
    ))
}

/// A request that reaches the stack from the network through the fleet bridge
/// ([`EventKind::NetworkRequestRefused`]'s `count`).
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NetworkRequest {
    /// Re-arm the plant (`wmr-fleet rearm`).
    Rearm = 1,
    /// Change run-time parameters (`wmr-fleet set`).
    Set = 2,
    /// Inject a fault (`wmr-fleet fault`).
    Fault = 3,
}

impl NetworkRequest {
    /// Every request.
    pub const ALL: [Self; 3] = [Self::Rearm, Self::Set, Self::Fault];

    /// Decodes the raw value; `None` for an unknown one.
    pub fn from_raw(raw: u64) -> Option<Self> {
        Some(match raw {
            1 => Self::Rearm,
            2 => Self::Set,
            3 => Self::Fault,
            _ => return None,
        })
    }

    /// The request's name on the network (`rearm`, `set`, `fault`: the last chunk of its key).
    pub fn name(self) -> &'static str {
        match self {
            Self::Rearm => "rearm",
            Self::Set => "set",
            Self::Fault => "fault",
        }
    }
}

/// Why the fleet bridge refused a network request ([`EventKind::NetworkRequestRefused`]'s
/// `value[0]`).
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NetworkRefusal {
    /// It came from an unauthenticated peer (the bridge's open endpoint): requests are taken
    /// only on the authenticated one.
    Unauthenticated = 1,
    /// Not a request this bridge knows.
    UnknownRequest = 2,
    /// An authenticated user who is not one of the bridge's `requests.operators`.
    NotAnOperator = 3,
    /// It came on the reading session (authenticated, but reading only): requests are taken
    /// only on the requests endpoint.
    ReadingSession = 4,
}

impl NetworkRefusal {
    /// Decodes the raw value; `None` for an unknown one.
    pub fn from_raw(raw: u32) -> Option<Self> {
        Some(match raw {
            1 => Self::Unauthenticated,
            2 => Self::UnknownRequest,
            3 => Self::NotAnOperator,
            4 => Self::ReadingSession,
            _ => return None,
        })
    }

    /// The reason's name in `events.jsonl` (`unauthenticated`, `unknown_request`,
    /// `not_an_operator`, `reading_session`).
    pub fn name(self) -> &'static str {
        match self {
            Self::Unauthenticated => "unauthenticated",
            Self::UnknownRequest => "unknown_request",
            Self::NotAnOperator => "not_an_operator",
            Self::ReadingSession => "reading_session",
        }
    }
}

/// Who took the CPU from a loop that woke late ([`EventKind::DeadlineMiss`]'s `value[1]`),
/// judged against the canary of the CPU the loop woke on (`docs/stack.md`, "Miss attribution").
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MissCause {
    /// The canary ran on time while the loop waited: the stack itself (another loop, the
    /// process stopped, its own work) kept the loop from running.
    Own = 0,
    /// The canary, above the loops' priority, was late too until about the loop's wake-up: the
    /// machine (the host, a higher-priority thread, the kernel) took the CPU.
    Outside = 1,
    /// Neither could be shown: no canary deadline fell inside the wait, no canary ran on that
    /// CPU, or its record never reached the logger.
    Unattributed = 2,
}

impl MissCause {
    /// The name summaries and event records use (`own`, `outside`, `unattributed`).
    pub fn name(self) -> &'static str {
        match self {
            Self::Own => "own",
            Self::Outside => "outside",
            Self::Unattributed => "unattributed",
        }
    }

    /// Decodes a code; `None` for an unknown one.
    pub fn from_raw(raw: u32) -> Option<Self> {
        Some(match raw {
            0 => Self::Own,
            1 => Self::Outside,
            2 => Self::Unattributed,
            _ => return None,
        })
    }
}

/// The topics whose samples are accounted `published = logged + lost` (the codes of
/// [`EventKind::LastPublished`]'s `value[1]`).
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AccountedTopic {
    /// [`SensorSample`]s.
    Sensor = 1,
    /// [`ActuatorCommand`]s.
    Command = 2,
    /// [`ControllerTelemetry`].
    Telemetry = 3,
    /// [`Event`]s.
    Events = 4,
    /// [`HistogramSnapshot`]s.
    Histograms = 5,
    /// [`CanaryBatch`]es.
    Canary = 6,
}

impl AccountedTopic {
    /// The topic's name (`sensor`, `command`, `telemetry`, `events`, `histograms`, `canary`).
    pub fn name(self) -> &'static str {
        match self {
            Self::Sensor => "sensor",
            Self::Command => "command",
            Self::Telemetry => "telemetry",
            Self::Events => "events",
            Self::Histograms => "histograms",
            Self::Canary => "canary",
        }
    }

    /// Decodes a code; `None` for an unknown one.
    pub fn from_raw(raw: u32) -> Option<Self> {
        Some(match raw {
            1 => Self::Sensor,
            2 => Self::Command,
            3 => Self::Telemetry,
            4 => Self::Events,
            5 => Self::Histograms,
            6 => Self::Canary,
            _ => return None,
        })
    }
}

/// An iceoryx2 publisher id (128 bits) folded to the 64 bits an [`Event`] carries: the two
/// halves xor-ed. Used only to tell the publishers of one topic from one process apart.
pub fn publisher_key(publisher_id: u128) -> u64 {
    ((publisher_id >> 64) as u64) ^ (publisher_id as u64)
}

/// Lateness of a wake-up that is reported as a [`EventKind::LateWakeup`] event, ns (10 ms).
pub const LATE_WAKEUP_EVENT_NS: u64 = 10_000_000;

impl EventKind {
    /// Decodes the raw value carried in an [`Event`]; `None` for an unknown value.
    pub fn from_raw(raw: u32) -> Option<Self> {
        Some(match raw {
            1 => Self::ProcessStarted,
            2 => Self::ProcessStopping,
            3 => Self::SafeStopEntered,
            4 => Self::SafeStopCleared,
            5 => Self::SensorFault,
            6 => Self::SensorRecovered,
            7 => Self::Overrun,
            8 => Self::FaultInjected,
            9 => Self::ProcessSpawned,
            10 => Self::ProcessExited,
            11 => Self::ProcessRestarted,
            12 => Self::RestartLimitReached,
            13 => Self::ControllerResynced,
            14 => Self::RequestRefused,
            15 => Self::LateWakeup,
            16 => Self::InputRefused,
            17 => Self::ProcessStalled,
            18 => Self::IpcLost,
            19 => Self::LogWriteFailed,
            20 => Self::LastPublished,
            21 => Self::DeadlineMiss,
            22 => Self::DumpRequested,
            23 => Self::ParameterChanged,
            24 => Self::FallbackEngaged,
            25 => Self::NetworkRequestRefused,
            26 => Self::EnvelopeExceeded,
            27 => Self::MonitorRequestRefused,
            28 => Self::MonitorUnavailable,
            29 => Self::ControllerStateReset,
            30 => Self::RecordingSplit,
            31 => Self::RecordingRemoved,
            32 => Self::NetworkRequestTaken,
            33 => Self::NetworkLoginRefused,
            34 => Self::MonitorRequestTaken,
            35 => Self::NetworkWriteDenied,
            36 => Self::PublishFailed,
            _ => return None,
        })
    }
}

/// A discrete event (safe-state change, fault, start, stop) for the log.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("wmr_rt.Event.v6")]
pub struct Event {
    /// Common header (`source` says which process reports).
    pub header: Header,
    /// [`EventKind`] as `u32`.
    pub kind: u32,
    /// The [`ProcessId`] the event is about, as `u32` (0: the source itself). The supervisor's
    /// events name the child they concern.
    pub subject: u32,
    /// Plant tick at which the event happened (as far as the reporter knows it).
    pub tick: u64,
    /// Event-specific integer (see [`EventKind`]).
    pub count: u64,
    /// Event-specific values (see [`EventKind`]).
    pub value: [f64; 2],
}

impl Event {
    /// An event of `kind` published by `source` as its `seq`-th event, stamped `stamp_ns`.
    pub fn new(
        source: ProcessId,
        seq: u64,
        stamp_ns: u64,
        kind: EventKind,
        tick: u64,
        count: u64,
        value: [f64; 2],
    ) -> Self {
        Self {
            header: Header::new(source, seq, stamp_ns),
            kind: kind as u32,
            subject: 0,
            tick,
            count,
            value,
        }
    }

    /// The same event, about `subject` (a supervisor's event about one of its children).
    pub fn about(mut self, subject: ProcessId) -> Self {
        self.subject = subject as u32;
        self
    }
}

/// What a [`Request`] asks for.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RequestKind {
    /// Re-arm the plant out of safe stop (the explicit re-arm rule; always honoured).
    Rearm = 1,
    /// Fault injection: add `delay_ns` of busy compute time to each of the next `ticks` loop
    /// iterations of `target`.
    Delay = 2,
    /// Fault injection: the plant publishes `ticks` corrupted sensor samples ([`Corruption`]).
    CorruptSensor = 3,
    /// Fault injection: the controller publishes `ticks` corrupted commands ([`Corruption`]:
    /// NaN or out-of-range voltages, or a bad header).
    CorruptCommand = 4,
    /// Ask the logger's black box (`logger.mode = "blackbox"`) to write the last
    /// `logger.blackbox_window_s` seconds now, as a fault would (always honoured; refused by a
    /// logger that records everything).
    Dump = 5,
}

impl RequestKind {
    /// The process that carries out a corruption request: the publisher of the stream it
    /// corrupts (`None` for the other kinds).
    pub fn corrupted_by(self) -> Option<ProcessId> {
        match self {
            Self::CorruptSensor => Some(ProcessId::Plant),
            Self::CorruptCommand => Some(ProcessId::Controller),
            Self::Rearm | Self::Delay | Self::Dump => None,
        }
    }

    /// Decodes the raw value carried in a [`Request`]; `None` for an unknown value.
    pub fn from_raw(raw: u32) -> Option<Self> {
        match raw {
            1 => Some(Self::Rearm),
            2 => Some(Self::Delay),
            3 => Some(Self::CorruptSensor),
            4 => Some(Self::CorruptCommand),
            5 => Some(Self::Dump),
            _ => None,
        }
    }
}

/// How a fault-injected sensor sample is corrupted.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Corruption {
    /// Pose and velocity are NaN.
    NotANumber = 1,
    /// Pose and velocity are finite but far out of physical range (1e9).
    OutOfRange = 2,
    /// The values are right but the header's sequence number goes backwards (the previous
    /// sample's minus one).
    SequenceBackwards = 3,
    /// The values are right but the header's stamp lies 1 s in the future.
    FutureStamp = 4,
}

/// How far in the future a [`Corruption::FutureStamp`] stamps a sample, ns (1 s).
pub const FUTURE_STAMP_OFFSET_NS: u64 = 1_000_000_000;

impl Corruption {
    /// Decodes the raw value carried in a [`Request`]; `None` for an unknown value.
    pub fn from_raw(raw: u32) -> Option<Self> {
        match raw {
            1 => Some(Self::NotANumber),
            2 => Some(Self::OutOfRange),
            3 => Some(Self::SequenceBackwards),
            4 => Some(Self::FutureStamp),
            _ => None,
        }
    }

    /// Applies a header corruption to `header` (sequence number below `last_clean_seq`, the
    /// publisher's last uncorrupted one, or a stamp [`FUTURE_STAMP_OFFSET_NS`] ahead); returns
    /// `false`, leaving the header as it is, for a value corruption (the caller corrupts its
    /// values, which differ per message).
    pub fn corrupt_header(self, header: &mut Header, last_clean_seq: u64) -> bool {
        match self {
            Self::SequenceBackwards => header.seq = last_clean_seq.saturating_sub(1),
            Self::FutureStamp => {
                header.stamp_ns = header.stamp_ns.saturating_add(FUTURE_STAMP_OFFSET_NS)
            }
            Self::NotANumber | Self::OutOfRange => return false,
        }
        true
    }

    /// The value a value corruption puts in every field it corrupts (`None` for a header one).
    pub fn bad_value(self) -> Option<f64> {
        match self {
            Self::NotANumber => Some(f64::NAN),
            Self::OutOfRange => Some(1e9),
            Self::SequenceBackwards | Self::FutureStamp => None,
        }
    }
}

/// An operator or fault-injection request to a loop process, on the `requests` topic. The loops
/// poll it once per tick; fault-injection kinds are honoured only when the scenario enables
/// `runtime.fault_injection`, and every request is answered by an event (`FaultInjected`,
/// `SafeStopCleared` or `RequestRefused`).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("wmr_rt.Request.v6")]
pub struct Request {
    /// Common header (`source`: the requesting tool, usually [`ProcessId::Supervisor`]).
    pub header: Header,
    /// The [`ProcessId`] the request is for, as `u32`.
    pub target: u32,
    /// [`RequestKind`] as `u32`.
    pub kind: u32,
    /// Loop iterations the fault lasts.
    pub ticks: u64,
    /// Extra compute time per iteration for [`RequestKind::Delay`], ns.
    pub delay_ns: u64,
    /// [`Corruption`] as `u32`, for [`RequestKind::CorruptSensor`].
    pub corruption: u32,
    /// Padding, always 0.
    pub reserved: u32,
}

/// A running stack's figures so far, published by the logger about once a second on the
/// `status` topic (history 1, so a tool that subscribes late gets the last one): what
/// `wmr-stack status`, the live status line, the monitor and a fleet bridge show.
#[repr(C)]
#[derive(
    Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, serde::Serialize, serde::Deserialize,
)]
#[type_name("wmr_rt.RunStatus.v6")]
pub struct RunStatus {
    /// Common header (`source`: the logger).
    pub header: Header,
    /// Plant time of the newest sensor sample, s.
    pub plant_time_s: f64,
    /// The run's length, s (0: until stopped).
    pub duration_s: f64,
    /// Integral of `|e_v|` so far, `[m, rad]` (as `summary.json`'s `iae`).
    pub iae: [f64; 2],
    /// [`sensor_flags`] of the newest sensor sample (`SAFE_STOP`, `HOLDING_COMMAND`, ...).
    pub plant_flags: u32,
    /// [`controller_flags`] of the newest telemetry record.
    pub controller_mode: u32,
    /// The law in effect (its index in `DynamicLaw::ALL`).
    pub law: u32,
    /// [`service_flags`] of the stack's services that are down (0: none); once padding, always
    /// 0, so the layout is unchanged.
    pub services_down: u32,
    /// Run-time parameter changes applied so far (the newest telemetry's `generation`).
    pub parameters_generation: u64,
    /// Deadline misses judged so far `[own, outside, unattributed]`, of the plant and of the
    /// controller.
    pub deadline_misses: [[u64; 3]; 2],
    /// Samples lost so far per accounted topic, in [`AccountedTopic`] order (sensor, command,
    /// telemetry, events, histograms, canary).
    pub lost: [u64; 6],
    /// Child restarts so far (`ProcessRestarted` events).
    pub restarts: u64,
    /// The newest event's [`EventKind`] (0: none yet) and tick.
    pub last_event_kind: u32,
    /// Padding, always 0.
    pub reserved2: u32,
    /// The tick of that event.
    pub last_event_tick: u64,
}

/// The services of a run that can be down while its loops run ([`RunStatus::services_down`]).
pub mod service_flags {
    /// The monitor could not serve on its address (`MonitorUnavailable`): no Foxglove view.
    pub const MONITOR: u32 = 1;
}

/// Bytes of text a [`ParameterRequest`] or [`ParameterResponse`] carries.
pub const PARAMETER_TEXT_BYTES: usize = 2048;

/// What a [`ParameterRequest`] asks.
pub mod parameter_request {
    /// The parameters in effect (`text`: empty, or keys separated by spaces).
    pub const GET: u32 = 1;
    /// Change them (`text`: `KEY=VALUE` assignments separated by newlines, all or none).
    pub const SET: u32 = 2;
}

/// How a [`ParameterResponse`] answers.
pub mod parameter_status {
    /// The change took effect on `tick` (`parameters`: the new ones; `text`: what changed).
    pub const APPLIED: u32 = 1;
    /// Refused, nothing applied (`text`: why, naming the key, the value and the range).
    pub const REFUSED: u32 = 2;
    /// The parameters in effect (`text`: one `key = value` line each).
    pub const CURRENT: u32 = 3;
}

/// A request to the controller's parameter service (`wmr/<instance>/parameters`, request-
/// response): read or change its run-time parameters. The controller validates and prepares a
/// change outside its loop, which applies it between two ticks.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("wmr_rt.ParameterRequest.v6")]
pub struct ParameterRequest {
    /// Common header (`source`: the requesting tool).
    pub header: Header,
    /// A [`parameter_request`] value.
    pub kind: u32,
    /// Bytes of `text` used.
    pub len: u32,
    /// UTF-8 text (see [`parameter_request`]).
    pub text: [u8; PARAMETER_TEXT_BYTES],
}

/// The controller's answer to a [`ParameterRequest`].
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("wmr_rt.ParameterResponse.v6")]
pub struct ParameterResponse {
    /// Common header (`source`: the controller).
    pub header: Header,
    /// A [`parameter_status`] value.
    pub status: u32,
    /// Bytes of `text` used.
    pub len: u32,
    /// The first tick computed with the change (`APPLIED`); otherwise the tick of the last change
    /// this controller applied (0: none yet).
    pub tick: u64,
    /// The parameters in effect after the request.
    pub parameters: ControllerParameters,
    /// UTF-8 text (see [`parameter_status`]).
    pub text: [u8; PARAMETER_TEXT_BYTES],
}

/// `text` into a fixed text field: the bytes used (cut at a character boundary when longer).
fn write_text(field: &mut [u8; PARAMETER_TEXT_BYTES], text: &str) -> u32 {
    let mut end = text.len().min(PARAMETER_TEXT_BYTES);
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    field[..end].copy_from_slice(&text.as_bytes()[..end]);
    end as u32
}

/// The text of a fixed text field (invalid UTF-8 replaced).
fn read_text(field: &[u8; PARAMETER_TEXT_BYTES], len: u32) -> String {
    let len = (len as usize).min(PARAMETER_TEXT_BYTES);
    String::from_utf8_lossy(&field[..len]).into_owned()
}

impl Default for ParameterRequest {
    fn default() -> Self {
        Self::new(Header::default(), 0, "")
    }
}

impl Default for ParameterResponse {
    fn default() -> Self {
        Self::new(Header::default(), 0, 0, ControllerParameters::default(), "")
    }
}

impl ParameterRequest {
    /// A request of `kind` with `text` (cut at [`PARAMETER_TEXT_BYTES`]).
    pub fn new(header: Header, kind: u32, text: &str) -> Self {
        let mut request = Self {
            header,
            kind,
            len: 0,
            text: [0; PARAMETER_TEXT_BYTES],
        };
        request.len = write_text(&mut request.text, text);
        request
    }

    /// Its text.
    pub fn text(&self) -> String {
        read_text(&self.text, self.len)
    }
}

impl ParameterResponse {
    /// An answer with `status`, `tick`, `parameters` and `text`.
    pub fn new(
        header: Header,
        status: u32,
        tick: u64,
        parameters: ControllerParameters,
        text: &str,
    ) -> Self {
        let mut response = Self {
            header,
            status,
            len: 0,
            tick,
            parameters,
            text: [0; PARAMETER_TEXT_BYTES],
        };
        response.len = write_text(&mut response.text, text);
        response
    }

    /// Its text.
    pub fn text(&self) -> String {
        read_text(&self.text, self.len)
    }
}

/// Names of the latency histograms, indexed by [`HistogramSnapshot::histogram`] (tags in
/// `histograms.hlog`, keys in `summary.json`). Plant first, then controller.
pub const HISTOGRAM_NAMES: [&str; 20] = [
    "plant.wakeup_latency",
    "plant.wakeup_latency_co",
    "plant.period",
    "plant.compute",
    "plant.loop_latency",
    "controller.wakeup_latency",
    "controller.wakeup_latency_co",
    "controller.period",
    "controller.compute",
    "controller.sample_age",
    "controller.ipc_hop",
    "plant.compute.receive",
    "plant.compute.model",
    "plant.compute.publish",
    "plant.compute.bookkeeping",
    "controller.compute.receive",
    "controller.compute.law",
    "controller.compute.publish",
    "controller.compute.bookkeeping",
    "canary.wakeup_latency",
];

/// Indices into [`HISTOGRAM_NAMES`].
pub mod histogram_ids {
    /// `plant.wakeup_latency`: actual wake-up minus the absolute deadline.
    pub const PLANT_WAKEUP_LATENCY: usize = 0;
    /// `plant.wakeup_latency_co`: the same, corrected for coordinated omission.
    pub const PLANT_WAKEUP_LATENCY_CO: usize = 1;
    /// `plant.period`: wake-up minus the previous wake-up.
    pub const PLANT_PERIOD: usize = 2;
    /// `plant.compute`: wake-up to publish.
    pub const PLANT_COMPUTE: usize = 3;
    /// `plant.loop_latency`: sensor publish to the publish of the command computed from it.
    pub const PLANT_LOOP_LATENCY: usize = 4;
    /// `controller.wakeup_latency`.
    pub const CONTROLLER_WAKEUP_LATENCY: usize = 5;
    /// `controller.wakeup_latency_co`.
    pub const CONTROLLER_WAKEUP_LATENCY_CO: usize = 6;
    /// `controller.period`.
    pub const CONTROLLER_PERIOD: usize = 7;
    /// `controller.compute`.
    pub const CONTROLLER_COMPUTE: usize = 8;
    /// `controller.sample_age`: sensor publish to command publish.
    pub const CONTROLLER_SAMPLE_AGE: usize = 9;
    /// `controller.ipc_hop`: sensor publish to controller receive.
    pub const CONTROLLER_IPC_HOP: usize = 10;
    /// `plant.compute.receive`: wake-up to the command taken (requests, an injected delay, the
    /// command intake and its header check).
    pub const PLANT_COMPUTE_RECEIVE: usize = 11;
    /// `plant.compute.model`: the command watchdog and the model's integration over the tick.
    pub const PLANT_COMPUTE_MODEL: usize = 12;
    /// `plant.compute.publish`: the sensor sample written into its loan, sent, `sensor_ready`
    /// notified.
    pub const PLANT_COMPUTE_PUBLISH: usize = 13;
    /// `plant.compute.bookkeeping`: the timing histograms recorded (the rest of `compute`).
    pub const PLANT_COMPUTE_BOOKKEEPING: usize = 14;
    /// `controller.compute.receive`: wake-up to the sample taken (requests, an injected delay,
    /// the sample intake and its header check).
    pub const CONTROLLER_COMPUTE_RECEIVE: usize = 15;
    /// `controller.compute.law`: the sensor watchdog, re-synchronisation and the control law.
    pub const CONTROLLER_COMPUTE_LAW: usize = 16;
    /// `controller.compute.publish`: command and telemetry written into their loans and sent,
    /// `command_ready` notified.
    pub const CONTROLLER_COMPUTE_PUBLISH: usize = 17;
    /// `controller.compute.bookkeeping`: the timing histograms recorded (the rest of `compute`).
    pub const CONTROLLER_COMPUTE_BOOKKEEPING: usize = 18;
    /// `canary.wakeup_latency`: the canaries' wake-up latency, every CPU merged (recorded by
    /// `wmr-stack`, which runs them).
    pub const CANARY_WAKEUP_LATENCY: usize = 19;
}

/// Period of the canaries' absolute deadlines, ns (1 ms, like cyclictest's default interval).
pub const CANARY_PERIOD_NS: u64 = 1_000_000;

/// A canary wake-up at least this late (100 us) counts as held off its CPU (miss attribution, and
/// the canaries' `late_wakes` in the summary).
pub const CANARY_LATE_NS: u64 = 100_000;

/// Wake-ups one [`CanaryBatch`] carries.
pub const CANARY_BATCH_WAKES: usize = 16;

/// Consecutive wake-ups of the canary of one CPU: a thread pinned to that CPU above the loops'
/// priority that sleeps on absolute deadlines `CANARY_PERIOD_NS` apart and records how late it
/// woke (`docs/stack.md`, "Miss attribution"). Deadline `i` of the batch is
/// `first_deadline_ns + i * period_ns`: a canary never skips a deadline (after a stall, its one
/// wake-up is recorded for every deadline passed, each with its own latency, as cyclictest's
/// catch-up would record them).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("wmr_rt.CanaryBatch.v6")]
pub struct CanaryBatch {
    /// Common header (`source`: the supervisor, which runs the canaries).
    pub header: Header,
    /// The CPU the canary is pinned to.
    pub cpu: u32,
    /// Entries of `wakeup_latency_ns` in use (1..=[`CANARY_BATCH_WAKES`]).
    pub wakes: u32,
    /// Distance between two deadlines, ns.
    pub period_ns: u64,
    /// Deadline of the first wake-up of the batch, CLOCK_MONOTONIC ns.
    pub first_deadline_ns: u64,
    /// CPU time the canary's thread had used when it woke for the batch's last deadline, ns
    /// (its cost: `cpu_time_ns` over the time it ran).
    pub cpu_time_ns: u64,
    /// Deadline of the canary's first wake-up ever, ns (with `cpu_time_ns`, its CPU share).
    pub started_ns: u64,
    /// Wake-up time minus deadline of each wake-up, ns.
    pub wakeup_latency_ns: [u64; CANARY_BATCH_WAKES],
}

impl CanaryBatch {
    /// `(deadline_ns, wakeup_latency_ns)` of each wake-up in the batch.
    pub fn wakes(&self) -> impl Iterator<Item = (u64, u64)> + '_ {
        let wakes = (self.wakes as usize).min(CANARY_BATCH_WAKES);
        self.wakeup_latency_ns[..wakes]
            .iter()
            .enumerate()
            .map(|(i, latency)| (self.first_deadline_ns + i as u64 * self.period_ns, *latency))
    }
}

impl_message!(CanaryBatch, RunStatus);

/// Bytes available for one encoded histogram interval.
pub const HISTOGRAM_SNAPSHOT_BYTES: usize = 8192;

/// One interval (one second of plant time) of one latency histogram, recorded in the loop process
/// and encoded in HdrHistogram's V2 deflate format, published on the `histograms` topic.
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("wmr_rt.HistogramSnapshot.v6")]
pub struct HistogramSnapshot {
    /// Common header (`source`: the process that recorded it).
    pub header: Header,
    /// Index into [`HISTOGRAM_NAMES`].
    pub histogram: u32,
    /// Bytes of `encoded` in use.
    pub encoded_len: u32,
    /// Plant time at the start of the interval, ns.
    pub interval_start_ns: u64,
    /// Length of the interval, ns.
    pub interval_length_ns: u64,
    /// Values the process could not record (its recording queue was full), total so far.
    pub dropped_total: u64,
    /// Values out of the histogram's range, clamped into it, total so far for this histogram.
    pub clamped_total: u64,
    /// The interval histogram, V2 deflate encoded.
    pub encoded: [u8; HISTOGRAM_SNAPSHOT_BYTES],
}

impl Default for HistogramSnapshot {
    fn default() -> Self {
        Self {
            header: Header::default(),
            histogram: 0,
            encoded_len: 0,
            interval_start_ns: 0,
            interval_length_ns: 0,
            dropped_total: 0,
            clamped_total: 0,
            encoded: [0; HISTOGRAM_SNAPSHOT_BYTES],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use core::mem::{align_of, size_of};

    fn type_name_of<T: ZeroCopySend>() -> &'static str {
        // SAFETY: `type_name` only returns the literal given to the derive macro.
        unsafe { <T as ZeroCopySend>::type_name() }
    }

    #[test]
    fn every_type_name_carries_the_layout_version() {
        let suffix = format!(".v{LAYOUT_VERSION}");
        for name in [
            type_name_of::<Header>(),
            type_name_of::<LoopTiming>(),
            type_name_of::<SensorSample>(),
            type_name_of::<ActuatorCommand>(),
            type_name_of::<ControllerState>(),
            type_name_of::<ControllerTelemetry>(),
            type_name_of::<ControllerInput>(),
            type_name_of::<ControllerParameters>(),
            type_name_of::<ParameterRequest>(),
            type_name_of::<RunStatus>(),
            type_name_of::<ParameterResponse>(),
            type_name_of::<Event>(),
            type_name_of::<HistogramSnapshot>(),
            type_name_of::<CanaryBatch>(),
        ] {
            assert!(name.starts_with("wmr_rt."), "{name}");
            assert!(name.ends_with(&suffix), "{name} must end with {suffix}");
        }
    }

    /// Pins every layout: a change here means a new `LAYOUT_VERSION` and new type names.
    #[test]
    fn layouts_are_pinned() {
        assert_eq!(
            LAYOUT_VERSION, 6,
            "bump the sizes below together with the version"
        );
        assert_eq!(size_of::<Header>(), 24);
        assert_eq!(size_of::<LoopTiming>(), 56);
        assert_eq!(
            size_of::<CanaryBatch>(),
            24 + 8 + 32 + 8 * CANARY_BATCH_WAKES
        );
        assert_eq!(
            size_of::<SensorSample>(),
            24 + 16 + 24 + 16 + 16 + 16 + 16 + 8 + 8 + 56 + 8
        );
        assert_eq!(size_of::<ActuatorCommand>(), 24 + 24 + 16 + 8);
        assert_eq!(size_of::<ControllerParameters>(), 8 + 8 * PARAMETER_COUNT);
        assert_eq!(
            size_of::<ControllerState>(),
            16 + 24 + 16 * 5 + 8 + 8 + 16 + 16 + size_of::<ControllerParameters>()
        );
        assert_eq!(
            size_of::<ControllerTelemetry>(),
            24 + 16
                + 24
                + 16
                + 24
                + 16
                + 24
                + 16
                + 16
                + 16
                + 16
                + 8
                + 16
                + 56
                + size_of::<ControllerState>()
                + size_of::<ControllerInput>()
        );
        assert_eq!(
            size_of::<ControllerInput>(),
            16 + 8 + size_of::<ControllerParameters>()
        );
        assert_eq!(size_of::<Event>(), 24 + 8 + 16 + 16);
        assert_eq!(size_of::<Request>(), 24 + 8 + 16 + 8);
        assert_eq!(
            size_of::<HistogramSnapshot>(),
            24 + 8 + 32 + HISTOGRAM_SNAPSHOT_BYTES
        );
        for align in [
            align_of::<Header>(),
            align_of::<SensorSample>(),
            align_of::<ActuatorCommand>(),
            align_of::<ControllerTelemetry>(),
            align_of::<Event>(),
        ] {
            assert_eq!(align, 8);
        }
    }

    #[test]
    fn histogram_ids_match_their_names() {
        use histogram_ids::*;
        for (id, name) in [
            (PLANT_WAKEUP_LATENCY, "plant.wakeup_latency"),
            (PLANT_WAKEUP_LATENCY_CO, "plant.wakeup_latency_co"),
            (PLANT_PERIOD, "plant.period"),
            (PLANT_COMPUTE, "plant.compute"),
            (PLANT_LOOP_LATENCY, "plant.loop_latency"),
            (CONTROLLER_WAKEUP_LATENCY, "controller.wakeup_latency"),
            (CONTROLLER_WAKEUP_LATENCY_CO, "controller.wakeup_latency_co"),
            (CONTROLLER_PERIOD, "controller.period"),
            (CONTROLLER_COMPUTE, "controller.compute"),
            (CONTROLLER_SAMPLE_AGE, "controller.sample_age"),
            (CONTROLLER_IPC_HOP, "controller.ipc_hop"),
            (CANARY_WAKEUP_LATENCY, "canary.wakeup_latency"),
        ] {
            assert_eq!(HISTOGRAM_NAMES[id], name);
        }
    }

    #[test]
    fn header_reports_layout_mismatch() {
        let mut header = Header::new(ProcessId::Plant, 1, 0);
        assert!(header.has_current_layout());
        header.layout_version += 1;
        assert!(!header.has_current_layout());
    }

    #[test]
    fn raw_enums_round_trip_and_reject_unknown_values() {
        for id in [
            ProcessId::Plant,
            ProcessId::Controller,
            ProcessId::Logger,
            ProcessId::Supervisor,
            ProcessId::Simulator,
            ProcessId::FaultInjector,
            ProcessId::Bridge,
            ProcessId::ControllerParameters,
        ] {
            assert_eq!(ProcessId::from_raw(id as u32), Some(id));
        }
        assert_eq!(
            ProcessId::ControllerParameters.process(),
            ProcessId::Controller
        );
        assert_eq!(ProcessId::from_raw(0), None);
        for raw in 1..=36 {
            assert_eq!(EventKind::from_raw(raw).map(|k| k as u32), Some(raw));
        }
        assert_eq!(EventKind::from_raw(37), None);
        for write in NetworkWrite::ALL {
            assert_eq!(NetworkWrite::from_raw(write as u64), Some(write));
        }
        assert_eq!(NetworkWrite::from_raw(0), None);
        for refusal in [
            NetworkRefusal::Unauthenticated,
            NetworkRefusal::UnknownRequest,
            NetworkRefusal::NotAnOperator,
            NetworkRefusal::ReadingSession,
        ] {
            assert_eq!(NetworkRefusal::from_raw(refusal as u32), Some(refusal));
        }
        assert_eq!(NetworkRefusal::from_raw(5), None);
        for request in NetworkRequest::ALL {
            assert_eq!(NetworkRequest::from_raw(request as u64), Some(request));
        }
        assert_eq!(EventKind::from_raw(99), None);
        for kind in [
            RequestKind::Rearm,
            RequestKind::Delay,
            RequestKind::CorruptSensor,
            RequestKind::CorruptCommand,
            RequestKind::Dump,
        ] {
            assert_eq!(RequestKind::from_raw(kind as u32), Some(kind));
        }
        assert_eq!(RequestKind::from_raw(0), None);
        for corruption in [
            Corruption::NotANumber,
            Corruption::OutOfRange,
            Corruption::SequenceBackwards,
            Corruption::FutureStamp,
        ] {
            assert_eq!(Corruption::from_raw(corruption as u32), Some(corruption));
        }
        assert_eq!(Corruption::from_raw(5), None);
    }

    #[test]
    fn ipv4_endpoints_round_trip_through_one_event_value() {
        for text in [
            "127.0.0.1:7447",
            "255.255.255.255:65535",
            "0.0.0.0:0",
            "[::ffff:10.0.0.2]:80",
        ] {
            let endpoint: std::net::SocketAddr = text.parse().unwrap();
            let packed = pack_ipv4_endpoint(endpoint);
            let back = unpack_ipv4_endpoint(packed).unwrap();
            assert_eq!(back.port(), endpoint.port());
            assert_eq!(
                std::net::IpAddr::V4(*back.ip()).to_canonical(),
                endpoint.ip().to_canonical()
            );
        }
        assert_eq!(pack_ipv4_endpoint("[::1]:7447".parse().unwrap()), -1.0);
        for not_one in [-1.0, 0.5, f64::NAN, 2.0f64.powi(48)] {
            assert_eq!(unpack_ipv4_endpoint(not_one), None);
        }
    }

    #[test]
    fn non_finite_sensor_values_are_detected() {
        let mut sample = SensorSample::default();
        assert!(sample.is_finite());
        sample.velocity[1] = f64::NAN;
        assert!(!sample.is_finite());
        sample.velocity[1] = 0.0;
        sample.pose[0] = f64::INFINITY;
        assert!(!sample.is_finite());
    }
}
