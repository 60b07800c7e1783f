//! The simulated robot: point-C kinematics (eq. 2) and DC-motor dynamics (eq. 9), integrated with
//! RK4 in sub-steps while the motor voltage is held (zero-order hold).

use nalgebra::{SVector, Vector2};
use serde::{Deserialize, Serialize};

use crate::ParameterError;
use crate::disturbance::{Disturbance, DisturbanceNear, DisturbanceSpec};
use crate::kinematics::{AngleNear, point_c_velocity_from, rk4_step};
use crate::params::{Dynamics, RobotParams};
use crate::watchdog::WatchdogConfig;

/// Default number of RK4 sub-steps per control period (MODEL.md: 10 sub-steps of 0.1 ms).
pub const DEFAULT_SUBSTEPS: u32 = 10;

/// The `[plant]` section of a scenario. Field names are the TOML keys.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct PlantConfig {
    /// RK4 sub-steps per control period, 1 to 1000. Default 10. The velocity pole sits at 0.38 ms:
    /// with a 1 ms period one sub-step is at RK4's stability edge.
    #[serde(default = "default_substeps")]
    pub substeps: u32,
    /// Initial pose of point C `[x_m, y_m, phi_rad]`. Default `[0, 0, 0]`.
    #[serde(default)]
    pub initial_pose: [f64; 3],
    /// Initial body velocities `[v_m_s, w_rad_s]`. Default `[0, 0]`.
    #[serde(default)]
    pub initial_velocity: [f64; 2],
    /// Disturbance terms `Fa(t)` summed (`[[plant.disturbance]]`). Default: none.
    #[serde(default)]
    pub disturbance: Vec<DisturbanceSpec>,
    /// The real-time plant's command watchdog (`[plant.watchdog]`). Unused offline.
    #[serde(default)]
    pub watchdog: WatchdogConfig,
}

fn default_substeps() -> u32 {
    DEFAULT_SUBSTEPS
}

impl Default for PlantConfig {
    fn default() -> Self {
        Self {
            substeps: DEFAULT_SUBSTEPS,
            initial_pose: [0.0; 3],
            initial_velocity: [0.0; 2],
            disturbance: Vec::new(),
            watchdog: WatchdogConfig::default(),
        }
    }
}

/// The robot's state: pose of point C and body velocities.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PlantState {
    /// `[x_m, y_m, phi_rad]`.
    pub pose: [f64; 3],
    /// `[v_m_s, w_rad_s]`.
    pub velocity: [f64; 2],
}

impl PlantState {
    fn to_vector(self) -> SVector<f64, 5> {
        SVector::from([
            self.pose[0],
            self.pose[1],
            self.pose[2],
            self.velocity[0],
            self.velocity[1],
        ])
    }

    fn from_vector(s: &SVector<f64, 5>) -> Self {
        Self {
            pose: [s[0], s[1], s[2]],
            velocity: [s[3], s[4]],
        }
    }
}

/// What the motor driver actually applied for a requested voltage.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct AppliedVoltage {
    /// Voltage applied `[u_r, u_l]`, V.
    pub voltage_v: [f64; 2],
    /// The request exceeded the driver's limit and was clipped.
    pub saturated: bool,
    /// The request was NaN or infinite; the driver applied 0 V on that channel.
    pub rejected_non_finite: bool,
}

/// The robot and its motors, advanced tick by tick with the voltage held over each tick.
#[derive(Debug, Clone)]
pub struct Plant {
    dynamics: Dynamics,
    robot: RobotParams,
    disturbance: Disturbance,
    voltage_limit_v: Option<f64>,
    period_s: f64,
    substeps: u32,
    substep_s: f64,
    state: SVector<f64, 5>,
    tick: u64,
}

impl Plant {
    /// A plant at tick 0 in `config`'s initial state. `voltage_limit_v` is the driver's symmetric
    /// limit (`None`: unlimited); `period_s` the control period.
    pub fn new(
        robot: &RobotParams,
        config: &PlantConfig,
        voltage_limit_v: Option<f64>,
        period_s: f64,
    ) -> Result<Self, ParameterError> {
        let dynamics = Dynamics::new(robot)?;
        ParameterError::check_positive("period_s", period_s)?;
        if config.substeps == 0 || config.substeps > 1000 {
            return Err(ParameterError {
                field: "substeps",
                value: f64::from(config.substeps),
                allowed: "an integer from 1 to 1000",
            });
        }
        if let Some(limit) = voltage_limit_v {
            ParameterError::check_positive("voltage_limit_v", limit)?;
        }
        for value in config.initial_pose {
            ParameterError::check_finite("initial_pose", value)?;
        }
        for value in config.initial_velocity {
            ParameterError::check_finite("initial_velocity", value)?;
        }
        let initial = PlantState {
            pose: config.initial_pose,
            velocity: config.initial_velocity,
        };
        Ok(Self {
            dynamics,
            robot: *robot,
            disturbance: Disturbance::new(&config.disturbance)?,
            voltage_limit_v,
            period_s,
            substeps: config.substeps,
            substep_s: period_s / f64::from(config.substeps),
            state: initial.to_vector(),
            tick: 0,
        })
    }

    /// The current state (at [`Self::tick`]).
    pub fn state(&self) -> PlantState {
        PlantState::from_vector(&self.state)
    }

    /// Overwrites the state, e.g. to restart from a snapshot. The tick is kept.
    pub fn set_state(&mut self, state: PlantState) {
        self.state = state.to_vector();
    }

    /// Puts the plant at `tick` in `state`: a restarted emulator resumes where the previous one
    /// stopped (the disturbances are functions of time, so they resume too).
    pub fn resume_at(&mut self, tick: u64, state: PlantState) {
        self.tick = tick;
        self.set_state(state);
    }

    /// The tick the state belongs to.
    pub fn tick(&self) -> u64 {
        self.tick
    }

    /// Plant time of the current tick, s.
    pub fn time_s(&self) -> f64 {
        self.tick as f64 * self.period_s
    }

    /// The control period, s.
    pub fn period_s(&self) -> f64 {
        self.period_s
    }

    /// The driver's symmetric voltage limit, V (`None`: unlimited).
    pub fn voltage_limit_v(&self) -> Option<f64> {
        self.voltage_limit_v
    }

    /// RK4 sub-steps per control period.
    pub fn substeps(&self) -> u32 {
        self.substeps
    }

    /// One RK4 sub-step, s.
    pub(crate) fn substep_s(&self) -> f64 {
        self.substep_s
    }

    /// The model's matrices (eq. 9).
    pub fn dynamics(&self) -> &Dynamics {
        &self.dynamics
    }

    /// The state as the integrator holds it.
    pub(crate) fn state_vector(&self) -> SVector<f64, 5> {
        self.state
    }

    /// Ends a tick integrated elsewhere ([`crate::lanes::PlantLanes`]) with its final state.
    pub(crate) fn finish_tick(&mut self, state: SVector<f64, 5>) {
        self.state = state;
        self.tick += 1;
    }

    /// The robot's physical parameters.
    pub fn robot(&self) -> &RobotParams {
        &self.robot
    }

    /// The disturbance model.
    pub fn disturbance(&self) -> &Disturbance {
        &self.disturbance
    }

    /// Wheel speeds `[omega_r, omega_l]` of the current state, rad/s.
    pub fn wheel_speeds_rad_s(&self) -> [f64; 2] {
        self.robot.wheel_speeds_rad_s(self.state[3], self.state[4])
    }

    /// What the driver applies for a request: NaN/inf gives 0 V, values beyond the limit clip.
    pub fn apply_driver(&self, request_v: [f64; 2]) -> AppliedVoltage {
        let mut applied = AppliedVoltage::default();
        for (out, request) in applied.voltage_v.iter_mut().zip(request_v) {
            *out = if !request.is_finite() {
                applied.rejected_non_finite = true;
                0.0
            } else if let Some(limit) = self.voltage_limit_v.filter(|l| request.abs() > *l) {
                applied.saturated = true;
                limit.copysign(request)
            } else {
                request
            };
        }
        applied
    }

    /// The state derivative `[xdot, ydot, phidot, vdot, wdot]` at `t_s`, with the input term
    /// `Ba u` precomputed for the tick and sines anchored at the tick's start.
    #[inline]
    fn derivative(
        &self,
        t_s: f64,
        s: &SVector<f64, 5>,
        ba_u: &Vector2<f64>,
        heading: &AngleNear,
        disturbance: &DisturbanceNear<'_>,
    ) -> SVector<f64, 5> {
        let [xdot, ydot, phidot] =
            point_c_velocity_from(self.dynamics.d_m, heading.sin_cos(s[2]), s[3], s[4]);
        let eta = Vector2::new(s[3], s[4]);
        let etadot = self.dynamics.aa(eta.y) * eta + ba_u + disturbance.value(t_s);
        SVector::from([xdot, ydot, phidot, etadot.x, etadot.y])
    }

    /// Holds `request_v` (through the driver) for `ticks` periods and integrates the whole interval
    /// in RK4 sub-steps. After a late wake-up, pass the number of ticks that elapsed: physics
    /// follows the clock, nothing is replayed. Allocation-free.
    pub fn advance(&mut self, request_v: [f64; 2], ticks: u64) -> AppliedVoltage {
        let applied = self.apply_driver(request_v);
        let ba_u = self.dynamics.ba * Vector2::from(applied.voltage_v);
        for _ in 0..ticks {
            let t0 = self.time_s();
            let heading = AngleNear::new(self.state[2]);
            let disturbance = self.disturbance.near(t0);
            let mut state = self.state;
            for j in 0..self.substeps {
                let t = t0 + f64::from(j) * self.substep_s;
                state = rk4_step(t, &state, self.substep_s, |t, s| {
                    self.derivative(t, s, &ba_u, &heading, &disturbance)
                });
            }
            self.finish_tick(state);
        }
        applied
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plant(config: PlantConfig, limit: Option<f64>) -> Plant {
        Plant::new(&RobotParams::table_i(), &config, limit, 1e-3).unwrap()
    }

    #[test]
    fn constant_voltage_reaches_the_analytic_steady_speed() {
        // Straight line, no disturbance: vdot = Aa11 v + 2 Ba11 u = 0 at steady state.
        let mut p = plant(PlantConfig::default(), None);
        let u = 10.0;
        p.advance([u, u], 100);
        let v_ss = -2.0 * 8.1 * u / -2624.4;
        let s = p.state();
        assert!((s.velocity[0] - v_ss).abs() < 1e-12, "{}", s.velocity[0]);
        assert!(s.velocity[1].abs() < 1e-15);
        assert!(s.pose[1].abs() < 1e-15);
        assert_eq!(p.tick(), 100);
    }

    #[test]
    fn one_substep_is_visibly_wrong_ten_are_converged() {
        let run = |substeps| {
            let config = PlantConfig {
                substeps,
                ..PlantConfig::default()
            };
            let mut p = plant(config, None);
            p.advance([12.0, -3.0], 1);
            p.state().velocity
        };
        let reference = run(200);
        let ten = run(10);
        let one = run(1);
        let err = |a: [f64; 2]| (a[0] - reference[0]).abs().max((a[1] - reference[1]).abs());
        assert!(err(ten) < 1e-6, "10 sub-steps: {}", err(ten));
        assert!(err(one) > 100.0 * err(ten), "1 sub-step: {}", err(one));
    }

    #[test]
    fn advance_over_several_ticks_equals_tick_by_tick() {
        let mut a = plant(PlantConfig::default(), None);
        let mut b = a.clone();
        a.advance([3.0, 4.0], 5);
        for _ in 0..5 {
            b.advance([3.0, 4.0], 1);
        }
        assert_eq!(a.state(), b.state());
        assert_eq!(a.tick(), b.tick());
    }

    #[test]
    fn driver_clips_and_rejects_non_finite_requests() {
        let p = plant(PlantConfig::default(), Some(12.0));
        let applied = p.apply_driver([30.0, -30.0]);
        assert_eq!(applied.voltage_v, [12.0, -12.0]);
        assert!(applied.saturated);
        let applied = p.apply_driver([f64::NAN, 1.0]);
        assert_eq!(applied.voltage_v, [0.0, 1.0]);
        assert!(applied.rejected_non_finite);
    }

    #[test]
    fn invalid_plant_configuration_names_the_field() {
        let bad = PlantConfig {
            substeps: 0,
            ..PlantConfig::default()
        };
        let err = Plant::new(&RobotParams::table_i(), &bad, None, 1e-3).unwrap_err();
        assert_eq!(err.field, "substeps");
        let err =
            Plant::new(&RobotParams::table_i(), &PlantConfig::default(), None, 0.0).unwrap_err();
        assert_eq!(err.field, "period_s");
    }
}
