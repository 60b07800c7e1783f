//! The control law of wmr-rt, as a plain library with no I/O: the reference trajectory generator,
//! the backstepping kinematic controller (paper eq. 10) and the adaptive sliding-mode dynamic
//! controller (eq. 14-18) in the discrete scheme of `../shared/MODEL.md`, with the classic SMC and a
//! boundary-layer variant for comparison, and anti-windup under voltage saturation.
//!
//! One [`TrackingController::step`] per control tick: no heap allocation, no I/O, no panic on any
//! input; a non-finite input (or an output that overflows) gives zero voltage and a flag.

pub mod kinematic;
pub mod mission;
pub mod model_uncertainty;
pub mod parameters;
pub mod path;
pub mod reference;
pub mod sensor_watchdog;
pub mod trajectory;

use nalgebra::Vector2;
use serde::{Deserialize, Serialize};
pub use wmr_model::ParameterError;
use wmr_model::{Dynamics, RobotParams};
use wmr_shared_types::{
    ControllerParameters, ControllerState, ControllerTelemetry, controller_flags,
    controller_state_flags,
};

pub use kinematic::{ErrorRotation, KinematicGains, KinematicLaw, KinematicOutput};
pub use model_uncertainty::ModelUncertainty;
pub use reference::{
    DesiredState, ReferenceConfig, ReferenceGenerator, ReferenceKind, ReferenceTable,
};
pub use sensor_watchdog::{SampleVerdict, SensorTransition, SensorWatchdog, SensorWatchdogConfig};

/// The dynamic (velocity-loop) law, `sigma(S)` in eq. 18.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum DynamicLaw {
    /// Adaptive SMC (eq. 16-17): `sigma = gamma_hat .* sgn(S) + beta S` (the default).
    #[default]
    Asmc,
    /// Classic SMC (eq. 15): `sigma = gamma sgn(S)` with the fixed `smc_gamma`.
    Smc,
    /// Boundary-layer SMC: `sigma = gamma tanh(S / boundary_layer)` with the fixed `smc_gamma`.
    Tanh,
    /// The paper's adaptive SMC with a margin (`asmc-robust`, `docs/robust-law.md`): the same
    /// `sigma` as `asmc`, but the model's dynamics `Aa` are compensated at the *virtual*
    /// velocities, `- Aa(eta_c) eta_c`, instead of cancelled at the measured ones,
    /// `- Aa(eta) eta`. The motor's own back-EMF damping then stays in the error dynamics
    /// (`de_v/dt = (Aa - G C) e_v - G sigma + d`, `G = Ba Ba_model^-1`), which are stable for any
    /// positive damping and input gain, however far the model's are off; a model error only
    /// leaves a bounded disturbance `d`, which the sliding terms and the integral absorb. It adds
    /// `K_r e_v`, `K_r` sized from `[controller.model_uncertainty]`, so that the error decays at
    /// least at the model's rate for every robot within the declared bounds.
    #[serde(rename = "asmc-robust", alias = "asmc_robust")]
    AsmcRobust,
}

impl DynamicLaw {
    /// Every law, in the order the docs list them.
    pub const ALL: [Self; 4] = [Self::Asmc, Self::Smc, Self::Tanh, Self::AsmcRobust];

    /// The law named `name` (as [`Self::name`] spells it; a command line's `--law`), or an error
    /// naming the value and the names allowed.
    pub fn parse(name: &str) -> Result<Self, String> {
        Self::ALL
            .into_iter()
            .find(|l| l.name() == name)
            .ok_or_else(|| {
                let names: Vec<&str> = Self::ALL.iter().map(|l| l.name()).collect();
                format!("unknown law `{name}`: expected one of {}", names.join(", "))
            })
    }

    /// The name used in files and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Self::Asmc => "asmc",
            Self::Smc => "smc",
            Self::Tanh => "tanh",
            Self::AsmcRobust => "asmc-robust",
        }
    }
}

/// How `etadot_c`, the derivative of the virtual velocities, is obtained.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum EtadotSource {
    /// Analytic, from the error dynamics with the measured `eta` (the default).
    #[default]
    Analytic,
    /// Backward difference `(eta_c,k - eta_c,k-1) / h`; 0 at the first tick.
    FiniteDifference,
}

/// The `[controller]` section of a scenario (paper Table I defaults). Field names are TOML keys.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ControllerConfig {
    /// Kinematic gain `k_x`, 1/s. Default 1.
    #[serde(default = "one")]
    pub k_x: f64,
    /// Kinematic gain `k_y`. Default 1.
    #[serde(default = "one")]
    pub k_y: f64,
    /// Kinematic gain `k_phi`. Default 1.5.
    #[serde(default = "default_k_phi")]
    pub k_phi: f64,
    /// Form of `w_c`: `printed` (default) or `kanayama`.
    #[serde(default)]
    pub kinematic_law: KinematicLaw,
    /// Error rotation: `standard` (default) or `paper_printed` (wrong; regression guard only).
    #[serde(default)]
    pub error_rotation: ErrorRotation,
    /// Dynamic law: `asmc` (default), `smc` or `tanh`.
    #[serde(default)]
    pub law: DynamicLaw,
    /// Sliding-surface gains `C = diag(c)`, 1/s. Default `[50, 50]`.
    #[serde(default = "default_c")]
    pub c: [f64; 2],
    /// Proportional term `beta = diag(beta)` of eq. 16, 1/s. Default `[30, 30]`.
    #[serde(default = "default_beta")]
    pub beta: [f64; 2],
    /// `alpha1` of eq. 17, s. Default 0.1.
    #[serde(default = "default_alpha1")]
    pub alpha1: f64,
    /// `alpha2` of eq. 17 (dimensionless). Default 10.
    #[serde(default = "default_alpha2")]
    pub alpha2: f64,
    /// Fixed switching gain `gamma` of `smc` and `tanh`, `[m/s^2, rad/s^2]`. Default `[5, 5]`.
    #[serde(default = "default_smc_gamma")]
    pub smc_gamma: [f64; 2],
    /// Boundary-layer width `eps` of `tanh`, same units as S. Default 0.01.
    #[serde(default = "default_boundary_layer")]
    pub boundary_layer: f64,
    /// Source of `etadot_c`: `analytic` (default) or `finite_difference`.
    #[serde(default)]
    pub etadot_c: EtadotSource,
    /// Upper bound of the adaptive gain per channel (anti-windup). Default: none.
    #[serde(default)]
    pub gamma_max: Option<[f64; 2]>,
    /// Bound of `|I|`, the integral of the velocity error, per channel `[m, rad]`. Default: none.
    #[serde(default)]
    pub integral_limit: Option<[f64; 2]>,
    /// Most ticks one step may advance the reference (a larger jump is refused as an invalid
    /// tick). Default 1000 (1 s at 1 kHz).
    #[serde(default = "default_max_catch_up_ticks")]
    pub max_catch_up_ticks: u64,
    /// `[controller.sensor_watchdog]`: when a sensor sample is refused or the input is stale
    /// (used by the real-time controller process; validated on its own).
    #[serde(default)]
    pub sensor_watchdog: SensorWatchdogConfig,
    /// `[controller.model_uncertainty]`: the declared bounds of the robot's parameters around
    /// the model's, from which `asmc-robust` sizes its robust gain (validated on its own; not a
    /// run-time parameter). Default: every parameter within ±10%.
    #[serde(default)]
    pub model_uncertainty: ModelUncertainty,
    /// Time constant of the bumpless transfer after a law switch, s: the new law's voltage plus
    /// a term that starts at the last voltage's difference from it and decays as
    /// `exp(-t / switch_blend_s)` (0: switch hard). Default 0.1, at most 10.
    #[serde(default = "default_switch_blend_s")]
    pub switch_blend_s: f64,
    /// The law the controller switches to by itself (bumplessly, with an event) when the
    /// sliding variable or the voltage leaves its bound below; back only on request. Default:
    /// none.
    #[serde(default)]
    pub fallback_law: Option<DynamicLaw>,
    /// Bound of `max |S_i|` that engages `fallback_law` (> 0). Default: none.
    #[serde(default)]
    pub fallback_max_abs_sliding: Option<f64>,
    /// Bound of `max |u_i|`, the law's voltage before the actuator limit, that engages
    /// `fallback_law`, V (> 0). Default: none.
    #[serde(default)]
    pub fallback_max_abs_voltage_v: Option<f64>,
    /// Whether a run-time change may remove the fallback (`fallback_law = none`, or a bound of
    /// the file taken away). Default false: the fallback the file sets stays armed whatever is
    /// asked while the robot runs. Not a run-time parameter itself.
    #[serde(default)]
    pub fallback_may_be_disabled_at_runtime: bool,
}

fn default_switch_blend_s() -> f64 {
    0.1
}

fn one() -> f64 {
    1.0
}
fn default_k_phi() -> f64 {
    1.5
}
fn default_c() -> [f64; 2] {
    [50.0, 50.0]
}
fn default_beta() -> [f64; 2] {
    [30.0, 30.0]
}
fn default_alpha1() -> f64 {
    0.1
}
fn default_alpha2() -> f64 {
    10.0
}
fn default_smc_gamma() -> [f64; 2] {
    [5.0, 5.0]
}
fn default_boundary_layer() -> f64 {
    0.01
}
fn default_max_catch_up_ticks() -> u64 {
    1000
}

impl Default for ControllerConfig {
    fn default() -> Self {
        Self {
            k_x: one(),
            k_y: one(),
            k_phi: default_k_phi(),
            kinematic_law: KinematicLaw::default(),
            error_rotation: ErrorRotation::default(),
            law: DynamicLaw::default(),
            c: default_c(),
            beta: default_beta(),
            alpha1: default_alpha1(),
            alpha2: default_alpha2(),
            smc_gamma: default_smc_gamma(),
            boundary_layer: default_boundary_layer(),
            etadot_c: EtadotSource::default(),
            gamma_max: None,
            integral_limit: None,
            max_catch_up_ticks: default_max_catch_up_ticks(),
            sensor_watchdog: SensorWatchdogConfig::default(),
            model_uncertainty: ModelUncertainty::default(),
            switch_blend_s: default_switch_blend_s(),
            fallback_law: None,
            fallback_max_abs_sliding: None,
            fallback_max_abs_voltage_v: None,
            fallback_may_be_disabled_at_runtime: false,
        }
    }
}

impl ControllerConfig {
    /// Checks every gain. Errors name the field (the TOML key).
    pub fn validate(&self) -> Result<(), ParameterError> {
        for (field, value) in [
            ("k_x", self.k_x),
            ("k_y", self.k_y),
            ("k_phi", self.k_phi),
            ("alpha1", self.alpha1),
            ("boundary_layer", self.boundary_layer),
        ] {
            ParameterError::check_positive(field, value)?;
        }
        ParameterError::check_non_negative("alpha2", self.alpha2)?;
        for (field, pair) in [
            ("c", self.c),
            ("beta", self.beta),
            ("smc_gamma", self.smc_gamma),
        ] {
            for value in pair {
                ParameterError::check_non_negative(field, value)?;
            }
        }
        for (field, pair) in [
            ("gamma_max", self.gamma_max),
            ("integral_limit", self.integral_limit),
        ] {
            for value in pair.into_iter().flatten() {
                if value.is_nan() || value <= 0.0 {
                    return Err(ParameterError {
                        field,
                        value,
                        allowed: "a number > 0 (inf allowed)",
                    });
                }
            }
        }
        if !(0.0..=10.0).contains(&self.switch_blend_s) {
            return Err(ParameterError {
                field: "switch_blend_s",
                value: self.switch_blend_s,
                allowed: "0 to 10 s",
            });
        }
        for (field, bound) in [
            ("fallback_max_abs_sliding", self.fallback_max_abs_sliding),
            (
                "fallback_max_abs_voltage_v",
                self.fallback_max_abs_voltage_v,
            ),
        ] {
            if let Some(value) = bound {
                ParameterError::check_positive(field, value)?;
            }
        }
        if let Some(fallback) = self.fallback_law
            && self.fallback_max_abs_sliding.is_none()
            && self.fallback_max_abs_voltage_v.is_none()
        {
            return Err(ParameterError {
                field: "fallback_law",
                value: parameters::law_code(fallback),
                allowed: "a fallback law only with fallback_max_abs_sliding or \
                          fallback_max_abs_voltage_v set",
            });
        }
        if self.max_catch_up_ticks == 0 {
            return Err(ParameterError {
                field: "max_catch_up_ticks",
                value: 0.0,
                allowed: "an integer >= 1",
            });
        }
        Ok(())
    }

    /// The kinematic law's gains and form.
    pub fn kinematic_gains(&self) -> KinematicGains {
        KinematicGains {
            k_x: self.k_x,
            k_y: self.k_y,
            k_phi: self.k_phi,
            law: self.kinematic_law,
            rotation: self.error_rotation,
        }
    }
}

/// Everything one step computed.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ControlOutput {
    /// Motor voltages `[u_r, u_l]` to apply, V (zero in a safe output).
    pub voltage_v: [f64; 2],
    /// [`controller_flags`] bits.
    pub flags: u32,
    /// Desired state at this tick.
    pub desired: DesiredState,
    /// Errors and virtual velocities of the kinematic law.
    pub kinematic: KinematicOutput,
    /// `etadot_c` actually used (analytic or finite difference).
    pub etadot_c: [f64; 2],
    /// Velocity error `e_v = eta_c - eta`.
    pub velocity_error: [f64; 2],
    /// Sliding variable `S = e_v + C I`.
    pub sliding: [f64; 2],
    /// Switching gain used at this tick (`gamma_hat` for `asmc`, `smc_gamma` otherwise).
    pub gamma: [f64; 2],
    /// The fallback law engaged at this step (`FALLBACK_ENGAGED` in `flags`): why.
    pub fallback: Option<FallbackTrigger>,
    /// The internal state was poisoned and reset at this step (`STATE_RESET` in `flags`): which
    /// parts ([`state_fault`] bits; 0: none).
    pub state_reset: u32,
}

/// Which bound engaged the fallback law.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FallbackBound {
    /// `fallback_max_abs_sliding`.
    Sliding = 1,
    /// `fallback_max_abs_voltage_v`.
    Voltage = 2,
}

/// The fallback law engaged: the law it left, the bound crossed and the value that crossed it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FallbackTrigger {
    /// The law that ran until this step.
    pub from: DynamicLaw,
    /// The bound crossed.
    pub bound: FallbackBound,
    /// `max |S_i|` or `max |u_i|` (V) at this step.
    pub value: f64,
}

/// Per-tick decay factor of the bumpless transfer term for a time constant `blend_s`.
fn transfer_decay(blend_s: f64, period_s: f64) -> f64 {
    if blend_s > 0.0 {
        (-period_s / blend_s).exp()
    } else {
        0.0
    }
}

/// A transfer term smaller than this is dropped, V.
const TRANSFER_NEGLIGIBLE_V: f64 = 1e-12;

impl ControlOutput {
    /// Whether the voltage is the safe output rather than the control law's.
    pub fn is_safe_output(&self) -> bool {
        self.flags & controller_flags::SAFE_OUTPUT != 0
    }

    /// Writes this step's figures into `telemetry` (everything but the header, the sensor's
    /// sequence number, the timing fields and the state snapshot, which the caller owns):
    /// the one place that maps a step to the published record.
    pub fn fill_telemetry(
        &self,
        tick: u64,
        pose: [f64; 3],
        velocity: [f64; 2],
        telemetry: &mut ControllerTelemetry,
    ) {
        telemetry.tick = tick;
        telemetry.measured_pose = pose;
        telemetry.measured_velocity = velocity;
        telemetry.reference_pose = self.desired.pose;
        telemetry.virtual_velocity = self.kinematic.eta_c;
        telemetry.pose_error = self.kinematic.pose_error;
        telemetry.velocity_error = self.velocity_error;
        telemetry.sliding = self.sliding;
        telemetry.gamma_hat = self.gamma;
        telemetry.voltage_v = self.voltage_v;
        telemetry.mode = self.flags;
    }
}

/// `sgn` with `sgn(0) = 0` (MODEL.md).
#[inline]
fn sgn(x: f64) -> f64 {
    if x > 0.0 {
        1.0
    } else if x < 0.0 {
        -1.0
    } else {
        0.0
    }
}

/// The complete trajectory-tracking controller: reference, kinematic law, dynamic law.
///
/// Discrete scheme (MODEL.md): at tick k, `S_k = e_v,k + C I_k` with `I_k = h sum_{j<k} e_v,j`,
/// then `u_k`, then `I_{k+1} = I_k + h e_v,k` and
/// `gamma_{k+1} = gamma_k + (h / alpha1)(|S_k| - alpha2 gamma_k)`, `gamma_0 = 0`.
///
/// How [`TrackingController::resync`] re-synchronised.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Resync {
    /// The reference was integrated forward; the adaptive state was kept.
    Forward,
    /// The tick was behind the reference: reference and adaptive state were reset to tick 0.
    Reset,
    /// The plant is in safe stop: the reference stayed where it was (paused; the lag grew) and
    /// the adaptive state was kept ([`TrackingController::resync_paused`]).
    Paused,
}

/// Skipped ticks: when a step comes `n > 1` ticks after the previous one, the previous `e_v` and
/// `|S|` are held over the `n - 1` ticks in between (the integral and the gain are updated as if
/// the controller had run), and the reference is integrated up to the new tick.
///
/// Anti-windup (when a voltage limit is set): a channel whose `|u|` exceeds the limit is clamped,
/// and on any saturated tick the integral and the adaptive gain only unwind (conditional
/// integration: a channel's integral moves only towards `S = 0`, `gamma_hat` only decreases).
/// Independently, `gamma_max` and `integral_limit` clamp them at every update.
#[derive(Debug, Clone)]
pub struct TrackingController {
    config: ControllerConfig,
    gains: KinematicGains,
    model: Dynamics,
    /// `asmc-robust`'s gain on the velocity error, `K_r`, 1/s
    /// ([`ModelUncertainty::robust_gain_per_s`]).
    robust_gain_per_s: Vector2<f64>,
    reference: ReferenceGenerator,
    /// The reference at tick 0, for a reset on a plant that restarted from its start.
    initial_reference: ReferenceGenerator,
    voltage_limit_v: Option<f64>,
    period_s: f64,
    integral: Vector2<f64>,
    gamma_hat: Vector2<f64>,
    last_tick: Option<u64>,
    last_velocity_error: Vector2<f64>,
    last_sliding: Vector2<f64>,
    last_frozen: bool,
    previous_eta_c: Option<Vector2<f64>>,
    /// Plant ticks the reference was paused for (safe stops): the reference is evaluated at
    /// plant tick `k - reference_lag_ticks`.
    reference_lag_ticks: u64,
    /// The last output was a [`Self::hold`]: the next step re-engages bumplessly.
    reengage_pending: bool,
    /// Requested parameter changes applied ([`Self::set_parameters`]).
    generation: u64,
    /// Bumpless transfer term added to the law's voltage after a law switch, V.
    transfer_v: Vector2<f64>,
    /// Its per-tick decay (`exp(-h / switch_blend_s)`).
    transfer_decay: f64,
    /// The voltage of the last output, V (a safe output's is 0).
    last_voltage_v: Vector2<f64>,
    /// The law changed since the last step: the next step starts the transfer.
    switch_pending: bool,
    /// The largest acceleration the drive can ask for, per channel `[m/s^2, rad/s^2]`
    /// (`|Ba|` row sums times the envelope's voltage; infinite when no bound is set): the
    /// internal state is poisoned beyond [`STATE_BOUND_FACTOR`] times it.
    state_bound: Vector2<f64>,
    /// The envelope's voltage, V (infinite: none), for the transfer term's bound.
    state_bound_v: f64,
}

/// How far beyond what the drive can deliver the controller's internal state may reach before it
/// is poisoned (a wound-up or overflowed value no law means): ten times.
pub const STATE_BOUND_FACTOR: f64 = 10.0;

/// Which part of the controller's internal state was poisoned ([`ControlOutput::state_reset`]).
pub mod state_fault {
    /// The integral of the velocity error (non-finite, or `c_i |I_i|` times the faster of
    /// `beta_i` and `c_i` beyond the bound).
    pub const INTEGRAL: u32 = 1 << 0;
    /// The adaptive gain `gamma_hat` (non-finite, negative, or beyond the bound).
    pub const GAMMA: u32 = 1 << 1;
    /// The law-switch transfer term (non-finite, or beyond the bound in volts).
    pub const TRANSFER: u32 = 1 << 2;
}

impl TrackingController {
    /// Bounds the internal state by what a drive limited to `max_voltage_v` (the safety
    /// envelope's voltage) can deliver ([`STATE_BOUND_FACTOR`]); checked before every step.
    pub fn set_state_bound_v(&mut self, max_voltage_v: f64) {
        let ba = self.model.ba.abs();
        self.state_bound = Vector2::new(ba[(0, 0)] + ba[(0, 1)], ba[(1, 0)] + ba[(1, 1)])
            * (STATE_BOUND_FACTOR * max_voltage_v);
        self.state_bound_v = STATE_BOUND_FACTOR * max_voltage_v;
    }

    /// Which parts of an internal state are poisoned ([`state_fault`] bits; 0: sound).
    fn poisoned(
        &self,
        integral: &Vector2<f64>,
        gamma: &Vector2<f64>,
        transfer: &Vector2<f64>,
    ) -> u32 {
        let mut bits = 0;
        for i in 0..2 {
            let reach = self.config.c[i].max(self.config.beta[i]);
            let integral_share = self.config.c[i] * integral[i].abs() * reach;
            if !integral[i].is_finite() || integral_share > self.state_bound[i] {
                bits |= state_fault::INTEGRAL;
            }
            if !(gamma[i].is_finite() && gamma[i] >= 0.0 && gamma[i] <= self.state_bound[i]) {
                bits |= state_fault::GAMMA;
            }
            if !(transfer[i].is_finite() && transfer[i].abs() <= self.state_bound_v) {
                bits |= state_fault::TRANSFER;
            }
        }
        bits
    }

    /// Which parts of a warm-restart state are poisoned ([`state_fault`] bits; 0: sound), by
    /// the bounds of this controller.
    pub fn restored_state_fault(&self, state: &ControllerState) -> u32 {
        self.poisoned(
            &Vector2::from(state.integral_ev),
            &Vector2::from(state.gamma_hat),
            &Vector2::from(state.transfer_v),
        )
    }

    /// Reads the reference's poses from `table` (integrated once for many runs: a sweep) where
    /// it was made for this controller's reference; returns whether it was. The outputs are
    /// bit-identical either way.
    pub fn share_reference(&mut self, table: &ReferenceTable) -> bool {
        self.initial_reference.share(table) && self.reference.share(table)
    }

    /// A controller at tick 0. `model` is the nominal robot the law inverts (it may differ from
    /// the simulated one); `reference_substeps` the RK4 sub-steps of the reference integration;
    /// `voltage_limit_v` the actuator limit used for anti-windup (`None`: unlimited).
    pub fn new(
        config: &ControllerConfig,
        model: &RobotParams,
        reference: &ReferenceConfig,
        period_s: f64,
        reference_substeps: u32,
        voltage_limit_v: Option<f64>,
    ) -> Result<Self, ParameterError> {
        config.validate()?;
        if let Some(limit) = voltage_limit_v {
            ParameterError::check_positive("voltage_limit_v", limit)?;
        }
        let dynamics = Dynamics::new(model)?;
        let robust_gain_per_s = config.model_uncertainty.robust_gain_per_s(model)?;
        let reference =
            ReferenceGenerator::new(reference, model.d_m, period_s, reference_substeps)?;
        Ok(Self {
            config: *config,
            gains: config.kinematic_gains(),
            model: dynamics,
            robust_gain_per_s: Vector2::from(robust_gain_per_s),
            initial_reference: reference.clone(),
            reference,
            voltage_limit_v,
            period_s,
            integral: Vector2::zeros(),
            gamma_hat: Vector2::zeros(),
            last_tick: None,
            last_velocity_error: Vector2::zeros(),
            last_sliding: Vector2::zeros(),
            last_frozen: false,
            previous_eta_c: None,
            reference_lag_ticks: 0,
            reengage_pending: false,
            state_bound: Vector2::repeat(f64::INFINITY),
            state_bound_v: f64::INFINITY,
            generation: 0,
            transfer_v: Vector2::zeros(),
            transfer_decay: transfer_decay(config.switch_blend_s, period_s),
            last_voltage_v: Vector2::zeros(),
            switch_pending: false,
        })
    }

    /// The run-time parameters in effect ([`parameters`]), with the number of requested changes
    /// applied so far.
    pub fn parameters(&self) -> ControllerParameters {
        parameters::of_config(&self.config, self.generation)
    }

    /// Applies requested run-time parameters (all at once, before the next call), validated as
    /// a configuration file is; on an error nothing changes. A new law starts with a bumpless
    /// transfer at the next step: the voltage continues from the last output's and the
    /// difference decays with the time constant `switch_blend_s` (the integral and the adaptive
    /// gain are shared by every law, so the new law starts from the old one's state).
    /// Allocation-free.
    pub fn set_parameters(
        &mut self,
        parameters: &ControllerParameters,
    ) -> Result<(), ParameterError> {
        let config = parameters::apply(&self.config, &parameters.values)?;
        // The new configuration (its switch_blend_s included) with the old law, then the switch.
        self.use_config(ControllerConfig {
            law: self.config.law,
            ..config
        });
        self.switch_law_to(config.law);
        self.generation = parameters.generation;
        Ok(())
    }

    /// The law becomes `law` (a switch if it is another, from the next step on).
    fn switch_law_to(&mut self, law: DynamicLaw) {
        if law != self.config.law && self.last_tick.is_some() && self.config.switch_blend_s > 0.0 {
            self.switch_pending = true;
        }
        self.config.law = law;
    }

    fn use_config(&mut self, config: ControllerConfig) {
        self.config = config;
        self.gains = config.kinematic_gains();
        self.transfer_decay = transfer_decay(config.switch_blend_s, self.period_s);
    }

    /// The configuration in use.
    pub fn config(&self) -> &ControllerConfig {
        &self.config
    }

    /// Integrates the reference up to `tick` without stepping the law (a cold start on a plant
    /// that is already running). Not real-time: cost is proportional to `tick`.
    pub fn sync_reference_to(&mut self, tick: u64) -> bool {
        tick.checked_sub(self.reference_lag_ticks)
            .is_some_and(|reference_tick| self.reference.advance_to(reference_tick))
    }

    /// Re-synchronises on a plant whose ticks jumped (it restarted, or came back after a stall):
    /// the next [`Self::step`] at `tick` is then accepted as a first step. When `tick` is ahead of
    /// the reference, the reference is integrated up to it and the adaptive state (integral of
    /// `e_v`, `gamma_hat`) is kept ([`Resync::Forward`]); when it is behind (a plant that started
    /// over), everything is reset to tick 0 first ([`Resync::Reset`]). Allocation-free; cost is
    /// proportional to the ticks integrated.
    pub fn resync(&mut self, tick: u64) -> Resync {
        let kind = if tick >= self.reference_tick() {
            Resync::Forward
        } else {
            self.reset_to_start();
            Resync::Reset
        };
        self.reference.advance_to(tick - self.reference_lag_ticks);
        self.forget_last_step();
        kind
    }

    /// Re-synchronises on `tick` while the plant is in safe stop (the robot is not driven), so
    /// that the mission continues from where the robot stopped instead of sprinting after a
    /// reference that ran on: a controller that has a trajectory to resume (it stepped before,
    /// or was warm-started) keeps its reference where it is; a cold one (nothing stepped, at tick
    /// 0) syncs its reference to `driven_until_tick`, the plant tick of the last command the
    /// plant applied (when the robot stopped being driven). Either way the reference then stays
    /// paused (the lag grows) until the plant re-arms. A tick behind the reference (a plant that
    /// started over) resets as [`Self::resync`] does. Allocation-free; cost is proportional to the
    /// ticks integrated.
    pub fn resync_paused(&mut self, tick: u64, driven_until_tick: u64) -> Resync {
        let has_trajectory = self.last_tick.is_some() || self.reference.tick() > 0;
        if tick < self.reference_tick() {
            return self.resync(tick);
        }
        if !has_trajectory {
            self.resync(driven_until_tick.min(tick));
        }
        self.reference_lag_ticks = tick - self.reference.tick();
        self.forget_last_step();
        Resync::Paused
    }

    /// Reference, lag and adaptive state back to tick 0.
    fn reset_to_start(&mut self) {
        self.reference.clone_from(&self.initial_reference);
        self.reference_lag_ticks = 0;
        self.reengage_pending = false;
        self.integral = Vector2::zeros();
        self.gamma_hat = Vector2::zeros();
        self.transfer_v = Vector2::zeros();
        self.switch_pending = false;
    }

    /// The next step is a first step: nothing is held over the gap before it.
    fn forget_last_step(&mut self) {
        self.last_tick = None;
        self.last_frozen = false;
        self.last_velocity_error = Vector2::zeros();
        self.last_sliding = Vector2::zeros();
        self.previous_eta_c = None;
    }

    /// Follows `trajectory` as live mission `id` from the reference's current tick on, blended
    /// in over `blend_s` (at least one tick) from what the reference does now
    /// ([`mission`]); returns the plant tick of the first step that uses it (the next). Refused
    /// while an earlier mission is still blending in. Allocation-free; the trajectory's owner
    /// keeps its own clone of the `Arc` (nothing is freed here). A reset to tick 0 (a plant that
    /// started over) goes back to the scenario's reference.
    pub fn start_mission(
        &mut self,
        id: u32,
        trajectory: std::sync::Arc<trajectory::Trajectory>,
        blend_s: f64,
    ) -> Result<u64, mission::MissionRefused> {
        let ticks = (blend_s / self.period_s).round().max(1.0) as u64;
        self.reference.start_mission(id, trajectory, ticks)?;
        Ok(self.reference_tick() + 1)
    }

    /// The live mission followed, if one started.
    pub fn mission(&self) -> Option<&mission::MissionState> {
        self.reference.mission()
    }

    /// The plant tick the reference is at (its own tick plus the pause lag).
    pub fn reference_tick(&self) -> u64 {
        self.reference.tick() + self.reference_lag_ticks
    }

    /// Plant ticks the reference was paused for (see [`Self::hold`]).
    pub fn reference_lag_ticks(&self) -> u64 {
        self.reference_lag_ticks
    }

    /// The tick of the last step (accepted or refused), if any.
    pub fn last_tick(&self) -> Option<u64> {
        self.last_tick
    }

    /// The output for a sample that must not be used (the sensor watchdog refused it), with the
    /// reason `flags`: zero voltage, the reference advanced to `tick` when the tick is valid, the
    /// integral and the gain frozen over it. Allocation-free.
    pub fn refuse(&mut self, tick: u64, flags: u32) -> ControlOutput {
        if !self.tick_is_valid(tick) {
            return self.safe_output(flags | controller_flags::INVALID_TICK);
        }
        self.reference.advance_to(tick - self.reference_lag_ticks);
        self.reject_input(tick, flags)
    }

    /// The output for plant tick `tick` while the plant is in safe stop (its sample says
    /// `SAFE_STOP`): the plant does not apply our voltage and the robot is not driven, so the
    /// controller outputs 0 V (`SAFE_OUTPUT | PLANT_STOPPED`), freezes the integral and the
    /// adaptive gain, and pauses the reference (the lag grows by the ticks held). When the plant
    /// re-arms, the next step continues from the paused reference with the frozen gain and
    /// re-engages bumplessly: the integral is initialised from the current state so that the
    /// sliding variable starts at zero (`I = -e_v / C`, the integrator initialisation of a
    /// bumpless transfer), so the robot resumes its trajectory from where it stopped, from rest,
    /// with no wound-up integral or gain and no overshoot from the integral. Allocation-free.
    pub fn hold(&mut self, tick: u64) -> ControlOutput {
        let flags = controller_flags::PLANT_STOPPED;
        if !self.follows_last_step(tick) {
            return self.safe_output(flags | controller_flags::INVALID_TICK);
        }
        self.reference_lag_ticks = tick - self.reference.tick();
        self.reengage_pending = true;
        self.reject_input(tick, flags)
    }

    /// The state after the last step, for warm restarts.
    pub fn snapshot(&self) -> ControllerState {
        let mut flags = controller_state_flags::VALID;
        if self.last_tick.is_some() {
            flags |= controller_state_flags::HAS_LAST_STEP;
        }
        if self.last_frozen {
            flags |= controller_state_flags::LAST_STEP_FROZEN;
        }
        if self.previous_eta_c.is_some() {
            flags |= controller_state_flags::HAS_PREVIOUS_ETA_C;
        }
        if self.reengage_pending {
            flags |= controller_state_flags::REENGAGE_PENDING;
        }
        if self.switch_pending {
            flags |= controller_state_flags::SWITCH_PENDING;
        }
        ControllerState {
            last_tick: self.last_tick.unwrap_or(0),
            reference_tick: self.reference.tick(),
            reference_pose: self.reference.pose(),
            integral_ev: self.integral.into(),
            gamma_hat: self.gamma_hat.into(),
            last_velocity_error: self.last_velocity_error.into(),
            last_sliding: self.last_sliding.into(),
            previous_eta_c: self.previous_eta_c.unwrap_or_default().into(),
            reference_lag_ticks: self.reference_lag_ticks,
            flags,
            reserved: 0,
            transfer_v: self.transfer_v.into(),
            last_voltage_v: self.last_voltage_v.into(),
            parameters: self.parameters(),
        }
    }

    /// Resumes from a snapshot (warm restart). Returns `false`, changing nothing, for a snapshot
    /// that is not valid or holds non-finite values.
    pub fn restore(&mut self, state: &ControllerState) -> bool {
        let finite = state
            .reference_pose
            .iter()
            .chain(&state.integral_ev)
            .chain(&state.gamma_hat)
            .chain(&state.last_velocity_error)
            .chain(&state.last_sliding)
            .chain(&state.previous_eta_c)
            .chain(&state.transfer_v)
            .chain(&state.last_voltage_v)
            .all(|x| x.is_finite());
        if state.flags & controller_state_flags::VALID == 0
            || !finite
            || self.restored_state_fault(state) != 0
        {
            return false;
        }
        // The parameters set while running (all zeros: a state of an older layout, which had
        // none: the scenario's stay).
        let parameters = &state.parameters;
        let config = if parameters.values.iter().all(|v| *v == 0.0) {
            self.config
        } else {
            match parameters::apply(&self.config, &parameters.values) {
                Ok(config) => config,
                Err(_) => return false,
            }
        };
        self.use_config(config);
        self.generation = parameters.generation;
        self.transfer_v = Vector2::from(state.transfer_v);
        self.last_voltage_v = Vector2::from(state.last_voltage_v);
        let has = |bit: u32| state.flags & bit != 0;
        self.reference
            .restore(state.reference_tick, state.reference_pose);
        self.reference_lag_ticks = state.reference_lag_ticks;
        self.integral = Vector2::from(state.integral_ev);
        self.gamma_hat = Vector2::from(state.gamma_hat);
        self.last_tick = has(controller_state_flags::HAS_LAST_STEP).then_some(state.last_tick);
        self.last_velocity_error = Vector2::from(state.last_velocity_error);
        self.last_sliding = Vector2::from(state.last_sliding);
        self.last_frozen = has(controller_state_flags::LAST_STEP_FROZEN);
        self.reengage_pending = has(controller_state_flags::REENGAGE_PENDING);
        self.switch_pending = has(controller_state_flags::SWITCH_PENDING);
        self.previous_eta_c = has(controller_state_flags::HAS_PREVIOUS_ETA_C)
            .then_some(Vector2::from(state.previous_eta_c));
        true
    }

    /// The safe output for a tick whose input cannot be used: the integral and the gain are
    /// frozen over it (as on a saturated tick), so that a sensor fault never winds them up.
    fn reject_input(&mut self, tick: u64, flags: u32) -> ControlOutput {
        self.last_tick = Some(tick);
        self.last_frozen = true;
        self.previous_eta_c = None;
        // The output is 0 V: a later switch continues from there, and no transfer is left.
        self.last_voltage_v = Vector2::zeros();
        self.transfer_v = Vector2::zeros();
        self.safe_output(flags)
    }

    /// The safe output with `flags` (plus `SAFE_OUTPUT`), changing nothing: what the controller
    /// sends while it has no usable sample at all (stale input).
    pub fn safe_output(&self, flags: u32) -> ControlOutput {
        ControlOutput {
            voltage_v: [0.0; 2],
            flags: flags | controller_flags::SAFE_OUTPUT,
            desired: self.reference.desired(),
            gamma: self.gamma_hat.into(),
            ..ControlOutput::default()
        }
    }

    /// A tick later than the last step's and at most `max_catch_up_ticks` ahead of it and of the
    /// reference.
    fn tick_is_valid(&self, tick: u64) -> bool {
        self.follows_last_step(tick)
            && tick - self.reference_tick() <= self.config.max_catch_up_ticks
    }

    /// A tick later than the last step's and at most `max_catch_up_ticks` ahead of it, not behind
    /// the reference (a hold may be any distance ahead of the paused reference).
    fn follows_last_step(&self, tick: u64) -> bool {
        let max_ahead = self.config.max_catch_up_ticks;
        self.last_tick
            .is_none_or(|last| tick > last && tick - last <= max_ahead)
            && tick >= self.reference_tick()
    }

    /// One Euler update of the integral and the adaptive gain with a step's `e_v` and `S`. On a
    /// saturated tick (`saturated`) only the updates that unwind are made: a channel's integral
    /// moves only when that moves its `S` towards zero (`e_v S < 0`: `S` changes by `C e_v h`),
    /// and `gamma_hat` only decreases. Freezing both outright latched the loop in saturation: an
    /// integral wound up while the robot accelerated kept `S` and the voltage at the limit for
    /// good once the wheel saturated (seen after a re-arm on a 24 V drive).
    #[inline]
    fn integrate(
        &mut self,
        velocity_error: &Vector2<f64>,
        sliding: &Vector2<f64>,
        saturated: bool,
    ) {
        let h = self.period_s;
        let mut integral = self.integral + velocity_error * h;
        let mut gamma = self.gamma_hat
            + (sliding.abs() - self.gamma_hat * self.config.alpha2) * (h / self.config.alpha1);
        if saturated {
            for i in 0..2 {
                if velocity_error[i] * sliding[i] >= 0.0 {
                    integral[i] = self.integral[i];
                }
                gamma[i] = gamma[i].min(self.gamma_hat[i]);
            }
        }
        if let Some(limit) = self.config.integral_limit {
            for i in 0..2 {
                integral[i] = integral[i].clamp(-limit[i], limit[i]);
            }
        }
        for i in 0..2 {
            let upper = self.config.gamma_max.map_or(f64::INFINITY, |g| g[i]);
            gamma[i] = gamma[i].clamp(0.0, upper);
        }
        self.integral = integral;
        self.gamma_hat = gamma;
    }

    /// Computes the voltages for the measurement taken at plant tick `tick`. Allocation-free.
    ///
    /// Safe output (zero voltage, [`controller_flags::SAFE_OUTPUT`] and a reason flag):
    /// - the tick is not later than the previous step's, or more than `max_catch_up_ticks` ahead
    ///   (`INVALID_TICK`): nothing changes;
    /// - the input is NaN or infinite (`NON_FINITE_INPUT`), or the voltage overflows
    ///   (`NON_FINITE_OUTPUT`): the reference still advances to `tick`, the integral and the gain
    ///   are frozen over the tick.
    pub fn step(&mut self, tick: u64, pose: [f64; 3], velocity: [f64; 2]) -> ControlOutput {
        if !self.tick_is_valid(tick) {
            return self.safe_output(controller_flags::INVALID_TICK);
        }
        // The internal state, checked every step: a poisoned one (non-finite, or beyond what the
        // drive can deliver) is reset, this step is the safe output, and the next re-engages
        // bumplessly from the reset state.
        let poisoned = self.poisoned(&self.integral, &self.gamma_hat, &self.transfer_v);
        if poisoned != 0 {
            self.integral = Vector2::zeros();
            self.gamma_hat = Vector2::zeros();
            self.reengage_pending = true;
            self.reference.advance_to(tick - self.reference_lag_ticks);
            let mut out = self.reject_input(tick, controller_flags::STATE_RESET);
            out.state_reset = poisoned;
            return out;
        }
        // The reference depends on time alone: it follows the tick even when the input is bad.
        self.reference.advance_to(tick - self.reference_lag_ticks);
        let desired = self.reference.desired();
        if !pose.iter().chain(&velocity).all(|x| x.is_finite()) {
            return self.reject_input(tick, controller_flags::NON_FINITE_INPUT);
        }
        // Work on a copy of the integral and gain; commit them only if the output is finite.
        let before = (self.integral, self.gamma_hat);
        if let Some(last) = self.last_tick
            && !self.last_frozen
        {
            let held_error = self.last_velocity_error;
            let held_sliding = self.last_sliding;
            for _ in 1..(tick - last) {
                self.integrate(&held_error, &held_sliding, false);
            }
        }
        let kinematic = self
            .gains
            .compute(self.model.d_m, &desired, &pose, &velocity);

        let h = self.period_s;
        let eta = Vector2::from(velocity);
        let eta_c = Vector2::from(kinematic.eta_c);
        let etadot_c = match self.config.etadot_c {
            EtadotSource::Analytic => Vector2::from(kinematic.etadot_c),
            EtadotSource::FiniteDifference => self
                .previous_eta_c
                .map_or(Vector2::zeros(), |previous| (eta_c - previous) / h),
        };
        let c = Vector2::from(self.config.c);
        let velocity_error = eta_c - eta;
        // Bumpless re-engagement (the first step after a hold): the integral starts from the
        // current state, so that S starts at zero.
        let bumpless = self.reengage_pending;
        if bumpless {
            for i in 0..2 {
                if c[i] > 0.0 {
                    let limit = self.config.integral_limit.map_or(f64::INFINITY, |l| l[i]);
                    self.integral[i] = (-velocity_error[i] / c[i]).clamp(-limit, limit);
                }
            }
        }
        let sliding = velocity_error + c.component_mul(&self.integral);
        let (gamma, sigma) = match self.config.law {
            DynamicLaw::Asmc | DynamicLaw::AsmcRobust => (
                self.gamma_hat,
                self.gamma_hat.component_mul(&sliding.map(sgn))
                    + Vector2::from(self.config.beta).component_mul(&sliding),
            ),
            DynamicLaw::Smc => {
                let gamma = Vector2::from(self.config.smc_gamma);
                (gamma, gamma.component_mul(&sliding.map(sgn)))
            }
            DynamicLaw::Tanh => {
                let gamma = Vector2::from(self.config.smc_gamma);
                let eps = self.config.boundary_layer;
                (
                    gamma,
                    gamma.component_mul(&sliding.map(|s| (s / eps).tanh())),
                )
            }
        };
        // Eq. 18: u = Ba^-1 (etadot_c + C e_v - Aa(eta) eta + sigma(S)); the robust law
        // compensates Aa at the virtual velocities instead, and adds K_r e_v (see
        // DynamicLaw::AsmcRobust).
        let compensated = match self.config.law {
            DynamicLaw::AsmcRobust => {
                self.model.aa(eta_c.y) * eta_c
                    - self.robust_gain_per_s.component_mul(&velocity_error)
            }
            _ => self.model.aa(eta.y) * eta,
        };
        let demanded = etadot_c + c.component_mul(&velocity_error) - compensated + sigma;
        let mut voltage = self.model.ba_inv * demanded;
        if !voltage.iter().all(|u| u.is_finite()) {
            (self.integral, self.gamma_hat) = before;
            return self.reject_input(tick, controller_flags::NON_FINITE_OUTPUT);
        }
        let mut flags = 0;
        if core::mem::take(&mut self.reengage_pending) {
            flags |= controller_flags::REENGAGED;
        }
        // A law switch: the voltage continues from the last output's, the difference decays.
        let law_voltage = voltage;
        if core::mem::take(&mut self.switch_pending) {
            self.transfer_v = self.last_voltage_v - voltage;
            flags |= controller_flags::LAW_SWITCHED;
        } else if self.transfer_v != Vector2::zeros() {
            self.transfer_v *= self.transfer_decay;
            if self.transfer_v.abs().max() < TRANSFER_NEGLIGIBLE_V {
                self.transfer_v = Vector2::zeros();
            }
        }
        if self.transfer_v != Vector2::zeros() {
            voltage += self.transfer_v;
        }
        let fallback = self.check_fallback(&sliding, &law_voltage);
        if fallback.is_some() {
            flags |= controller_flags::FALLBACK_ENGAGED;
        }
        if let Some(limit) = self.voltage_limit_v {
            for u in voltage.iter_mut() {
                if u.abs() > limit {
                    *u = limit.copysign(*u);
                    flags |= controller_flags::SATURATED;
                }
            }
        }
        let saturated = flags & controller_flags::SATURATED != 0;
        if !bumpless {
            self.integrate(&velocity_error, &sliding, saturated);
        }
        // A gap after a bumpless or saturated step holds nothing over (see `Self::step`).
        let frozen = bumpless || saturated;
        self.last_tick = Some(tick);
        self.last_velocity_error = velocity_error;
        self.last_sliding = sliding;
        self.last_frozen = frozen;
        self.previous_eta_c = Some(eta_c);
        self.last_voltage_v = voltage;
        ControlOutput {
            voltage_v: voltage.into(),
            flags,
            desired,
            kinematic,
            etadot_c: etadot_c.into(),
            velocity_error: velocity_error.into(),
            sliding: sliding.into(),
            gamma: gamma.into(),
            fallback,
            state_reset: 0,
        }
    }

    /// Engages `fallback_law` (from the next step, bumplessly) when this step's sliding variable
    /// or law voltage (before the actuator limit) left its bound; returns why.
    fn check_fallback(
        &mut self,
        sliding: &Vector2<f64>,
        law_voltage: &Vector2<f64>,
    ) -> Option<FallbackTrigger> {
        let fallback = self.config.fallback_law?;
        if fallback == self.config.law {
            return None;
        }
        let sliding_max = sliding.abs().max();
        let voltage_max = law_voltage.abs().max();
        let (bound, value) = match (
            self.config.fallback_max_abs_sliding,
            self.config.fallback_max_abs_voltage_v,
        ) {
            (Some(limit), _) if sliding_max > limit => (FallbackBound::Sliding, sliding_max),
            (_, Some(limit)) if voltage_max > limit => (FallbackBound::Voltage, voltage_max),
            _ => return None,
        };
        let from = self.config.law;
        self.switch_law_to(fallback);
        Some(FallbackTrigger { from, bound, value })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn controller(config: ControllerConfig, limit: Option<f64>) -> TrackingController {
        TrackingController::new(
            &config,
            &RobotParams::table_i(),
            &ReferenceConfig::default(),
            1e-3,
            10,
            limit,
        )
        .unwrap()
    }

    #[test]
    fn paper_initial_voltage() {
        let mut ctrl = controller(ControllerConfig::default(), None);
        let out = ctrl.step(0, [0.3, 0.4, 0.0], [0.0, 0.0]);
        assert!(
            (out.voltage_v[0] - -10.953).abs() < 5e-4,
            "{:?}",
            out.voltage_v
        );
        assert!(
            (out.voltage_v[1] - 10.990).abs() < 5e-4,
            "{:?}",
            out.voltage_v
        );
        assert_eq!(out.flags, 0);
        // After the step: I_1 = h e_v,0 and gamma_1 = (h / alpha1) |S_0|.
        let snapshot = ctrl.snapshot();
        assert!((snapshot.integral_ev[1] - 1e-3 * -0.4).abs() < 1e-15);
        assert!((snapshot.gamma_hat[1] - 0.01 * 0.4).abs() < 1e-15);
    }

    #[test]
    fn non_finite_input_gives_zero_voltage_and_freezes_integral_and_gain() {
        let mut ctrl = controller(ControllerConfig::default(), None);
        ctrl.step(0, [0.3, 0.4, 0.0], [0.0, 0.0]);
        let before = ctrl.snapshot();
        let out = ctrl.step(1, [f64::NAN, 0.4, 0.0], [0.0, 0.0]);
        assert_eq!(out.voltage_v, [0.0, 0.0]);
        assert!(out.is_safe_output());
        assert_ne!(out.flags & controller_flags::NON_FINITE_INPUT, 0);
        let out = ctrl.step(2, [0.3, 0.4, 0.0], [f64::INFINITY, 0.0]);
        assert!(out.is_safe_output());
        let after = ctrl.snapshot();
        assert_eq!(after.integral_ev, before.integral_ev);
        assert_eq!(after.gamma_hat, before.gamma_hat);
        assert_eq!(after.reference_tick, 2, "the reference follows time");
        // It resumes when valid input returns, without integrating over the bad ticks.
        let out = ctrl.step(3, [0.3, 0.4, 0.0], [0.0, 0.0]);
        assert!(!out.is_safe_output());
        let resumed = ctrl.snapshot();
        let expected = before.integral_ev[1] + 1e-3 * resumed.last_velocity_error[1];
        assert!((resumed.integral_ev[1] - expected).abs() < 1e-15);
    }

    #[test]
    fn overflowing_output_is_caught() {
        let mut ctrl = controller(ControllerConfig::default(), None);
        let out = ctrl.step(0, [1e300, -1e300, 1e300], [1e300, -1e300]);
        assert!(out.is_safe_output());
        assert_ne!(out.flags & controller_flags::NON_FINITE_OUTPUT, 0);
        assert_eq!(ctrl.snapshot().integral_ev, [0.0, 0.0]);
        assert_eq!(ctrl.snapshot().gamma_hat, [0.0, 0.0]);
    }

    #[test]
    fn ticks_must_move_forward_within_the_catch_up_window() {
        let mut ctrl = controller(ControllerConfig::default(), None);
        assert!(!ctrl.step(5, [0.3, 0.4, 0.0], [0.0; 2]).is_safe_output());
        let repeat = ctrl.step(5, [0.3, 0.4, 0.0], [0.0; 2]);
        assert_ne!(repeat.flags & controller_flags::INVALID_TICK, 0);
        let back = ctrl.step(4, [0.3, 0.4, 0.0], [0.0; 2]);
        assert_ne!(back.flags & controller_flags::INVALID_TICK, 0);
        let far = ctrl.step(5 + 1001, [0.3, 0.4, 0.0], [0.0; 2]);
        assert_ne!(far.flags & controller_flags::INVALID_TICK, 0);
        assert!(
            !ctrl
                .step(5 + 1000, [0.3, 0.4, 0.0], [0.0; 2])
                .is_safe_output()
        );
    }

    #[test]
    fn resync_forward_keeps_the_adaptive_state_and_accepts_the_jump() {
        let mut ctrl = controller(ControllerConfig::default(), None);
        let pose = [0.3, 0.4, 0.0];
        for k in 0..50 {
            ctrl.step(k, pose, [0.0; 2]);
        }
        let before = ctrl.snapshot();
        // A jump beyond the catch-up window is refused until the caller re-syncs.
        assert!(ctrl.step(5000, pose, [0.0; 2]).is_safe_output());
        assert_eq!(ctrl.resync(5000), Resync::Forward);
        let out = ctrl.step(5000, pose, [0.0; 2]);
        assert!(!out.is_safe_output(), "{:#x}", out.flags);
        let after = ctrl.snapshot();
        assert_eq!(after.reference_tick, 5000);
        // The integral moved by one step (h e_v) only: nothing was integrated over the gap.
        let step = 1e-3 * after.last_velocity_error[1];
        assert!((after.integral_ev[1] - (before.integral_ev[1] + step)).abs() < 1e-12);
        // The reference after the jump is the one a controller that ran all along would have.
        let mut fresh = controller(ControllerConfig::default(), None);
        fresh.sync_reference_to(5000);
        assert_eq!(fresh.snapshot().reference_pose, after.reference_pose);
    }

    #[test]
    fn resync_behind_the_reference_resets_to_tick_zero() {
        let mut ctrl = controller(ControllerConfig::default(), None);
        let pose = [0.3, 0.4, 0.0];
        for k in 0..50 {
            ctrl.step(k, pose, [0.0; 2]);
        }
        assert_eq!(ctrl.resync(0), Resync::Reset);
        let mut fresh = controller(ControllerConfig::default(), None);
        let a = ctrl.step(0, pose, [0.0; 2]);
        let b = fresh.step(0, pose, [0.0; 2]);
        assert_eq!(a.voltage_v, b.voltage_v);
        assert_eq!(ctrl.snapshot(), fresh.snapshot());
    }

    #[test]
    fn refused_samples_advance_the_reference_and_freeze_the_state() {
        let mut ctrl = controller(ControllerConfig::default(), None);
        ctrl.step(0, [0.3, 0.4, 0.0], [0.0; 2]);
        let before = ctrl.snapshot();
        let out = ctrl.refuse(1, controller_flags::SENSOR_OUT_OF_RANGE);
        assert!(out.is_safe_output());
        assert_eq!(out.voltage_v, [0.0; 2]);
        assert_ne!(out.flags & controller_flags::SENSOR_OUT_OF_RANGE, 0);
        let after = ctrl.snapshot();
        assert_eq!(after.reference_tick, 1);
        assert_eq!(after.integral_ev, before.integral_ev);
        assert_eq!(ctrl.last_tick(), Some(1));
        // A refused tick that goes backwards is flagged as such too.
        let back = ctrl.refuse(0, controller_flags::SENSOR_OUT_OF_RANGE);
        assert_ne!(back.flags & controller_flags::INVALID_TICK, 0);
    }

    #[test]
    fn skipped_ticks_hold_the_last_error_in_the_integral() {
        let mut a = controller(ControllerConfig::default(), None);
        let pose = [0.3, 0.4, 0.0];
        a.step(0, pose, [0.0; 2]);
        // Ticks 1 and 2 are missed: tick 0's error is held over them.
        let e0 = a.snapshot();
        a.step(3, pose, [0.0; 2]);
        let mut expected = e0.integral_ev;
        for _ in 0..2 {
            expected[0] += 1e-3 * e0.last_velocity_error[0];
            expected[1] += 1e-3 * e0.last_velocity_error[1];
        }
        // `a`'s integral after tick 3 = expected + h e_v,3.
        let after = a.snapshot();
        let ev3 = after.last_velocity_error;
        assert!((after.integral_ev[1] - (expected[1] + 1e-3 * ev3[1])).abs() < 1e-15);
        assert!((after.integral_ev[0] - (expected[0] + 1e-3 * ev3[0])).abs() < 1e-15);
        assert_eq!(after.reference_tick, 3);
    }

    #[test]
    fn saturation_clamps_and_freezes_integral_and_gain() {
        let mut ctrl = controller(ControllerConfig::default(), Some(5.0));
        let out = ctrl.step(0, [0.3, 0.4, 0.0], [0.0; 2]);
        assert_eq!(out.voltage_v, [-5.0, 5.0]);
        assert_ne!(out.flags & controller_flags::SATURATED, 0);
        let snapshot = ctrl.snapshot();
        assert_eq!(snapshot.integral_ev, [0.0, 0.0]);
        assert_eq!(snapshot.gamma_hat, [0.0, 0.0]);
    }

    #[test]
    fn a_saturated_tick_unwinds_the_integral_and_the_gain_but_never_winds_them_up() {
        let mut ctrl = controller(ControllerConfig::default(), Some(5.0));
        ctrl.step(0, [0.3, 0.4, 0.0], [0.0; 2]);
        // A wound-up state: S = e_v + C I > 0 while the robot runs far faster than eta_c.
        let mut state = ctrl.snapshot();
        state.integral_ev = [0.1, 0.0];
        state.gamma_hat = [0.05, 0.05];
        assert!(ctrl.restore(&state));
        let out = ctrl.step(1, [0.3, 0.4, 0.0], [2.0, 0.0]);
        assert_ne!(out.flags & controller_flags::SATURATED, 0);
        let (e_v, s) = (out.velocity_error, out.sliding);
        assert!(e_v[0] < 0.0 && s[0] > 0.0, "e_v {e_v:?}, S {s:?}");
        let after = ctrl.snapshot();
        // Channel 1 unwinds (its S moves towards zero); the gain does not grow.
        assert!((after.integral_ev[0] - (0.1 + 1e-3 * e_v[0])).abs() < 1e-15);
        assert!(after.gamma_hat[0] <= 0.05 && after.gamma_hat[1] <= 0.05);
        // Channel 2 would wind up (its integral is 0, so S = e_v and e_v S >= 0): frozen.
        assert!(e_v[1] * s[1] >= 0.0);
        assert_eq!(after.integral_ev[1], 0.0);
    }

    #[test]
    fn gamma_max_and_integral_limit_clamp() {
        let config = ControllerConfig {
            gamma_max: Some([1e-4, 1e-4]),
            integral_limit: Some([1e-5, 1e-5]),
            ..ControllerConfig::default()
        };
        let mut ctrl = controller(config, None);
        for k in 0..100 {
            ctrl.step(k, [0.3, 0.4, 0.0], [0.0; 2]);
        }
        let s = ctrl.snapshot();
        assert!(s.gamma_hat.iter().all(|g| *g <= 1e-4 && *g >= 0.0));
        assert!(s.integral_ev.iter().all(|i| i.abs() <= 1e-5));
    }

    #[test]
    fn warm_restart_continues_bit_for_bit() {
        let mut original = controller(ControllerConfig::default(), None);
        let mut pose = [0.3, 0.4, 0.0];
        for k in 0..50 {
            pose[0] -= 1e-3;
            original.step(k, pose, [0.1, 0.01]);
        }
        let mut restarted = controller(ControllerConfig::default(), None);
        assert!(restarted.restore(&original.snapshot()));
        for k in 50..60 {
            let a = original.step(k, pose, [0.1, 0.02]);
            let b = restarted.step(k, pose, [0.1, 0.02]);
            assert_eq!(a, b);
        }
        assert!(!restarted.restore(&ControllerState::default()));
    }

    /// The default reference's pose at `tick`, integrated on its own.
    fn reference_pose_at(tick: u64) -> [f64; 3] {
        let mut reference = ReferenceGenerator::new(
            &ReferenceConfig::default(),
            RobotParams::table_i().d_m,
            1e-3,
            10,
        )
        .unwrap();
        reference.advance_to(tick);
        reference.pose()
    }

    #[test]
    fn a_poisoned_state_is_reset_with_a_safe_output_and_a_warm_restart_refuses_it() {
        let mut ctrl = controller(ControllerConfig::default(), None);
        ctrl.set_state_bound_v(100.0);
        let pose = [0.3, 0.4, 0.0];
        for k in 0..50 {
            let out = ctrl.step(k, pose, [0.05, 0.0]);
            assert_eq!(out.state_reset, 0, "a sound state at tick {k}");
        }
        // A gain wound up to 9e294 (k_x = 1e300 once did it): reset, safe output, then the law
        // again from the reset state.
        let mut poisoned = ctrl.snapshot();
        poisoned.gamma_hat = [9e294, 0.0];
        assert_eq!(ctrl.restored_state_fault(&poisoned), state_fault::GAMMA);
        let mut fresh = controller(ControllerConfig::default(), None);
        fresh.set_state_bound_v(100.0);
        assert!(!fresh.restore(&poisoned), "a warm restart refuses it");
        let sound = ctrl.snapshot();
        assert!(fresh.restore(&sound));
        ctrl.gamma_hat = Vector2::new(9e294, 0.0);
        ctrl.integral = Vector2::new(f64::NAN, 0.0);
        let out = ctrl.step(50, pose, [0.05, 0.0]);
        assert_eq!(out.state_reset, state_fault::GAMMA | state_fault::INTEGRAL);
        assert_ne!(out.flags & controller_flags::STATE_RESET, 0);
        assert_ne!(out.flags & controller_flags::SAFE_OUTPUT, 0);
        assert_eq!(out.voltage_v, [0.0; 2]);
        let next = ctrl.step(51, pose, [0.05, 0.0]);
        assert_eq!(next.state_reset, 0);
        assert_eq!(next.flags & controller_flags::SAFE_OUTPUT, 0);
        assert_ne!(
            next.flags & controller_flags::REENGAGED,
            0,
            "bumpless from the reset"
        );
        assert!(
            next.voltage_v
                .iter()
                .all(|u| u.is_finite() && u.abs() < 100.0)
        );
        // Without a bound (a controller built outside a scenario) only non-finite values are.
        let mut unbounded = controller(ControllerConfig::default(), None);
        unbounded.gamma_hat = Vector2::new(1e200, 0.0);
        assert_eq!(unbounded.step(0, pose, [0.0; 2]).state_reset, 0);
    }

    #[test]
    fn hold_freezes_the_state_pauses_the_reference_and_reengages_bumplessly() {
        let mut ctrl = controller(ControllerConfig::default(), None);
        let pose = [0.3, 0.4, 0.0];
        for k in 0..100 {
            ctrl.step(k, pose, [0.05, 0.0]);
        }
        let before = ctrl.snapshot();
        // The plant is in safe stop for 3 s (longer than the catch-up window).
        for k in 100..3100 {
            let out = ctrl.hold(k);
            assert_eq!(out.voltage_v, [0.0; 2]);
            assert_ne!(out.flags & controller_flags::PLANT_STOPPED, 0);
        }
        let held = ctrl.snapshot();
        assert_eq!(held.integral_ev, before.integral_ev, "integral frozen");
        assert_eq!(held.gamma_hat, before.gamma_hat, "gain frozen");
        assert_eq!(
            held.reference_pose, before.reference_pose,
            "reference paused"
        );
        assert_eq!(ctrl.reference_lag_ticks(), 3000);
        // Re-armed: the step continues from the paused reference with S = 0.
        let out = ctrl.step(3100, pose, [0.0; 2]);
        assert!(!out.is_safe_output(), "{:#x}", out.flags);
        assert_ne!(out.flags & controller_flags::REENGAGED, 0);
        assert!(
            out.sliding.iter().all(|s| s.abs() < 1e-12),
            "{:?}",
            out.sliding
        );
        assert_eq!(
            out.desired.pose,
            reference_pose_at(100),
            "tick 3100 - 3000 lag"
        );
        assert!(
            out.voltage_v.iter().all(|u| u.abs() < 20.0),
            "{:?}",
            out.voltage_v
        );
        // A warm restart keeps the lag.
        let mut restarted = controller(ControllerConfig::default(), None);
        assert!(restarted.restore(&ctrl.snapshot()));
        assert_eq!(restarted.reference_tick(), ctrl.reference_tick());
        assert_eq!(
            restarted.step(3101, pose, [0.0; 2]),
            ctrl.step(3101, pose, [0.0; 2])
        );
    }

    #[test]
    fn a_cold_controller_in_safe_stop_resumes_where_the_robot_stopped() {
        let mut cold = controller(ControllerConfig::default(), None);
        assert_eq!(cold.resync_paused(2500, 2040), Resync::Paused);
        let out = cold.hold(2500);
        assert!(out.is_safe_output());
        assert_eq!(cold.snapshot().reference_pose, reference_pose_at(2040));
        assert_eq!(cold.reference_lag_ticks(), 460);
        // A warm one keeps its own reference; a plant that started over resets.
        let mut warm = controller(ControllerConfig::default(), None);
        for k in 0..10 {
            warm.step(k, [0.3, 0.4, 0.0], [0.0; 2]);
        }
        assert_eq!(warm.resync_paused(2500, 2040), Resync::Paused);
        assert_eq!(warm.reference_tick(), 2500);
        assert_eq!(warm.reference_lag_ticks(), 2500 - 9);
        assert_eq!(warm.resync_paused(3, 3), Resync::Reset);
        assert_eq!(warm.reference_lag_ticks(), 0);
    }

    #[test]
    fn invalid_gains_name_their_field() {
        let bad = ControllerConfig {
            alpha1: 0.0,
            ..ControllerConfig::default()
        };
        let err = TrackingController::new(
            &bad,
            &RobotParams::table_i(),
            &ReferenceConfig::default(),
            1e-3,
            10,
            None,
        )
        .unwrap_err();
        assert_eq!(err.field, "alpha1");
    }

    mod no_panic {
        use super::*;
        use proptest::prelude::*;

        proptest! {
            #![proptest_config(ProptestConfig::with_cases(2000))]
            /// Any input, finite or not, gives an output without panicking, and a finite voltage.
            #[test]
            fn step_never_panics(
                tick in any::<u64>(),
                pose in prop::array::uniform3(any::<f64>()),
                velocity in prop::array::uniform2(any::<f64>()),
                law in prop::sample::select(vec![DynamicLaw::Asmc, DynamicLaw::Smc, DynamicLaw::Tanh, DynamicLaw::AsmcRobust]),
            ) {
                let config = ControllerConfig { law, ..ControllerConfig::default() };
                let mut ctrl = controller(config, Some(24.0));
                let out = ctrl.step(tick % 2000, pose, velocity);
                prop_assert!(out.voltage_v.iter().all(|u| u.is_finite() && u.abs() <= 24.0));
                let out = ctrl.step(tick, pose, velocity);
                prop_assert!(out.voltage_v.iter().all(|u| u.is_finite()));
            }
        }
    }
}
