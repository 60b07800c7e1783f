//! The reference trajectory: desired velocities `v_d(t)`, `w_d(t)` and the desired pose integrated
//! with the same point-C kinematics and RK4 sub-steps as the plant (MODEL.md, "The paper's
//! scenario").

use std::sync::Arc;

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};
use wmr_model::{AngleNear, ParameterError};

use crate::mission::{
    self, Blend, BlendFrom, Followed, MissionRefused, MissionState, point_c_motion, smoothstep,
};
use crate::trajectory::{self, PointMotion, Trajectory};

/// Which reference the law follows (`[reference] kind`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ReferenceKind {
    /// The paper's: constant `v_d`, sinusoidal `w_d`, the pose integrated (the default).
    #[default]
    Paper,
    /// A time-stamped trajectory of point C from a CSV file ([`crate::trajectory`]).
    Trajectory,
    /// Waypoints of point C from a CSV file, time-parametrised under the declared limits
    /// ([`crate::path`]).
    Path,
}

impl ReferenceKind {
    /// Whether the reference comes from a file (`trajectory`, `path`).
    pub fn from_file(self) -> bool {
        !matches!(self, Self::Paper)
    }
}

/// The `[reference]` section of a scenario. `kind = "paper"` (the default): `v_d = v_d_m_s`,
/// `w_d(t) = w_d_offset_rad_s + w_d_amplitude_rad_s * sin(w_d_omega_rad_s * t + w_d_phase_rad)`.
/// `kind = "trajectory"`: the samples of `file`; `kind = "path"`: the waypoints of `file`, planned
/// under the `max_*` keys (both: the `v_d`/`w_d` keys and `initial_pose` are not used), loaded by
/// the scenario's loader into [`Self::trajectory`].
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ReferenceConfig {
    /// Which reference. Default `paper`.
    #[serde(default)]
    pub kind: ReferenceKind,
    /// `kind = "trajectory"`: the CSV file (`t, x, y[, phi]` of point C, s, m, rad);
    /// `kind = "path"`: the CSV of waypoints (`x, y[, phi]`, m, rad); relative to the scenario
    /// file's directory.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub file: Option<String>,
    /// Point C's largest speed, m/s (> 0): `kind = "path"` plans under it (needed); a
    /// `trajectory` is refused beyond it (when given).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_speed_m_s: Option<f64>,
    /// Point C's largest acceleration along its path, m/s^2 (> 0): as `max_speed_m_s`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_accel_m_s2: Option<f64>,
    /// The largest rate at which point C's direction of travel turns (speed times curvature: the
    /// robot's `w` in a steady turn), rad/s (> 0): as `max_speed_m_s`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_angular_speed_rad_s: Option<f64>,
    /// The largest curvature of point C's path, 1/m (> 0; the tightest turn has radius 1 / this):
    /// as `max_speed_m_s`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_curvature_1_m: Option<f64>,
    /// `trajectory`, `path`: the farthest point C may be from its reference in the check before
    /// motion (the offline closed loop), once it first came within it, m (> 0). Default 0.05.
    #[serde(default = "default_max_tracking_error")]
    pub max_tracking_error_m: f64,
    /// `trajectory`, `path`: drive a reference the check before motion refuses anyway (with a
    /// warning, recorded in the run directory's `feasibility.json`). Default `false`.
    #[serde(default)]
    pub accept_infeasible: bool,
    /// `kind = "path"`: the time over which a step of the acceleration is spread, s (> 0; the
    /// jerk is at most `4 max_accel_m_s2 / accel_ramp_s`). Default 0.5.
    #[serde(default = "default_accel_ramp")]
    pub accel_ramp_s: f64,
    /// `kind = "trajectory"`: how far a `phi` the file gives may be from the heading its path
    /// implies, rad (> 0). Default 0.05.
    #[serde(default = "default_heading_tolerance")]
    pub heading_tolerance_rad: f64,
    /// The loaded trajectory of `file` (not a key: filled by the loader).
    #[serde(skip)]
    pub trajectory: Option<Arc<Trajectory>>,
    /// The text of `file` the trajectory was loaded from (not a key: filled by the loader; a
    /// recording keeps it whole).
    #[serde(skip)]
    pub source_text: Option<Arc<str>>,
    /// Desired linear velocity, m/s. Default 0.3 (the paper).
    #[serde(default = "default_v_d")]
    pub v_d_m_s: f64,
    /// Amplitude of the desired angular velocity's sine, rad/s. Default 0.1 (the paper).
    #[serde(default = "default_w_d_amplitude")]
    pub w_d_amplitude_rad_s: f64,
    /// Angular frequency of that sine, rad/s. Default 0.07 (the paper).
    #[serde(default = "default_w_d_omega")]
    pub w_d_omega_rad_s: f64,
    /// Phase of that sine, rad. Default 0.
    #[serde(default)]
    pub w_d_phase_rad: f64,
    /// Constant part of the desired angular velocity, rad/s. Default 0.
    #[serde(default)]
    pub w_d_offset_rad_s: f64,
    /// Desired pose at t = 0 `[x_d_m, y_d_m, phi_d_rad]`. Default `[0, 0, 0]`.
    #[serde(default)]
    pub initial_pose: [f64; 3],
}

fn default_v_d() -> f64 {
    0.3
}
fn default_max_tracking_error() -> f64 {
    0.05
}
fn default_accel_ramp() -> f64 {
    0.5
}
fn default_heading_tolerance() -> f64 {
    trajectory::DEFAULT_HEADING_TOLERANCE_RAD
}
fn default_w_d_amplitude() -> f64 {
    0.1
}
fn default_w_d_omega() -> f64 {
    0.07
}

impl Default for ReferenceConfig {
    fn default() -> Self {
        Self {
            kind: ReferenceKind::Paper,
            file: None,
            max_speed_m_s: None,
            max_accel_m_s2: None,
            max_angular_speed_rad_s: None,
            max_curvature_1_m: None,
            accel_ramp_s: default_accel_ramp(),
            max_tracking_error_m: default_max_tracking_error(),
            accept_infeasible: false,
            heading_tolerance_rad: default_heading_tolerance(),
            trajectory: None,
            source_text: None,
            v_d_m_s: default_v_d(),
            w_d_amplitude_rad_s: default_w_d_amplitude(),
            w_d_omega_rad_s: default_w_d_omega(),
            w_d_phase_rad: 0.0,
            w_d_offset_rad_s: 0.0,
            initial_pose: [0.0; 3],
        }
    }
}

impl ReferenceConfig {
    /// Every value must be finite.
    pub fn validate(&self) -> Result<(), ParameterError> {
        for (field, value) in [
            ("v_d_m_s", self.v_d_m_s),
            ("w_d_amplitude_rad_s", self.w_d_amplitude_rad_s),
            ("w_d_omega_rad_s", self.w_d_omega_rad_s),
            ("w_d_phase_rad", self.w_d_phase_rad),
            ("w_d_offset_rad_s", self.w_d_offset_rad_s),
        ] {
            ParameterError::check_finite(field, value)?;
        }
        for value in self.initial_pose {
            ParameterError::check_finite("initial_pose", value)?;
        }
        ParameterError::check_positive("heading_tolerance_rad", self.heading_tolerance_rad)?;
        self.validate_limits()?;
        if self.kind.from_file() && self.trajectory.is_none() {
            return Err(ParameterError {
                field: "reference.file",
                value: f64::NAN,
                allowed: "a file, loaded (kind = \"trajectory\" and kind = \"path\" need `file`)",
            });
        }
        Ok(())
    }

    /// The `max_*` keys given and `accel_ramp_s` must be finite and > 0.
    pub fn validate_limits(&self) -> Result<(), ParameterError> {
        ParameterError::check_positive("accel_ramp_s", self.accel_ramp_s)?;
        ParameterError::check_positive("max_tracking_error_m", self.max_tracking_error_m)?;
        for (field, value) in self.declared_limits() {
            if let Some(value) = value {
                ParameterError::check_positive(field, value)?;
            }
        }
        Ok(())
    }

    /// The `max_*` keys with their names.
    pub fn declared_limits(&self) -> [(&'static str, Option<f64>); 4] {
        [
            ("max_speed_m_s", self.max_speed_m_s),
            ("max_accel_m_s2", self.max_accel_m_s2),
            ("max_angular_speed_rad_s", self.max_angular_speed_rad_s),
            ("max_curvature_1_m", self.max_curvature_1_m),
        ]
    }

    /// The declared limits a trajectory is checked against.
    pub fn motion_limits(&self) -> trajectory::MotionLimits {
        trajectory::MotionLimits {
            speed_m_s: self.max_speed_m_s,
            accel_m_s2: self.max_accel_m_s2,
            angular_speed_rad_s: self.max_angular_speed_rad_s,
            curvature_1_m: self.max_curvature_1_m,
        }
    }

    /// The limits `kind = "path"` plans under, or the first missing key's name.
    pub fn path_limits(&self) -> Result<crate::path::PathLimits, &'static str> {
        let need = |(name, value): (&'static str, Option<f64>)| value.ok_or(name);
        let [speed, accel, turning, curvature] = self.declared_limits();
        Ok(crate::path::PathLimits {
            speed_m_s: need(speed)?,
            accel_m_s2: need(accel)?,
            angular_speed_rad_s: need(turning)?,
            curvature_1_m: need(curvature)?,
            accel_ramp_s: self.accel_ramp_s,
        })
    }

    /// Phase of the `w_d` sine at `t_s`, rad.
    #[inline]
    fn w_d_angle_rad(&self, t_s: f64) -> f64 {
        self.w_d_omega_rad_s * t_s + self.w_d_phase_rad
    }

    /// Desired body velocities `[v_d_m_s, w_d_rad_s]` at `t_s`.
    #[inline]
    pub fn velocity(&self, t_s: f64) -> [f64; 2] {
        self.velocity_near(t_s, &AngleNear::new(self.w_d_angle_rad(t_s)))
    }

    /// [`Self::velocity`] with the sine's phase anchored near `t_s` (no libm call).
    #[inline]
    fn velocity_near(&self, t_s: f64, phase: &AngleNear) -> [f64; 2] {
        self.velocity_from_sin(phase.sin_cos(self.w_d_angle_rad(t_s)).0)
    }

    /// Their time derivatives `[vdot_d_m_s2, wdot_d_rad_s2]` at `t_s`.
    #[inline]
    pub fn acceleration(&self, t_s: f64) -> [f64; 2] {
        self.acceleration_from_cos(self.w_d_angle_rad(t_s).cos())
    }

    /// [`Self::velocity`] and [`Self::acceleration`] at `t_s`, the sine's phase evaluated once
    /// (one `sin_cos`, the values of the two apart bit for bit).
    #[inline]
    pub fn velocity_acceleration(&self, t_s: f64) -> ([f64; 2], [f64; 2]) {
        let (sin, cos) = self.w_d_angle_rad(t_s).sin_cos();
        (self.velocity_from_sin(sin), self.acceleration_from_cos(cos))
    }

    #[inline]
    fn velocity_from_sin(&self, sin: f64) -> [f64; 2] {
        [
            self.v_d_m_s,
            self.w_d_offset_rad_s + self.w_d_amplitude_rad_s * sin,
        ]
    }

    #[inline]
    fn acceleration_from_cos(&self, cos: f64) -> [f64; 2] {
        [0.0, self.w_d_amplitude_rad_s * self.w_d_omega_rad_s * cos]
    }
}

/// The desired state at one tick.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct DesiredState {
    /// `[x_d_m, y_d_m, phi_d_rad]`.
    pub pose: [f64; 3],
    /// `[v_d_m_s, w_d_rad_s]`.
    pub velocity: [f64; 2],
    /// `[vdot_d_m_s2, wdot_d_rad_s2]`.
    pub acceleration: [f64; 2],
}

/// Integrates the desired pose tick by tick (RK4, `substeps` per period); can only move forward.
#[derive(Debug, Clone, PartialEq)]
pub struct ReferenceGenerator {
    config: ReferenceConfig,
    /// The trajectory followed (`kind = "trajectory"`), and the segment of the current tick.
    trajectory: Option<(Arc<Trajectory>, usize)>,
    d_m: f64,
    period_s: f64,
    substeps: u32,
    substep_s: f64,
    tick: u64,
    pose: Vector3<f64>,
    /// Poses already integrated by an identical generator ([`ReferenceTable`]), read instead of
    /// integrated again while they last.
    table: Option<ReferenceTable>,
    /// The live mission followed instead of the scenario's reference, once one started
    /// ([`Self::start_mission`]).
    mission: Option<MissionState>,
}

/// The desired poses of one reference, tick by tick, integrated once and shared (`Arc`) by every
/// generator with the same configuration: what every run of a sweep has in common. A generator
/// reading it gives exactly the poses it would have integrated itself (the table is made by the
/// same arithmetic).
#[derive(Debug, Clone, PartialEq)]
pub struct ReferenceTable {
    key: (ReferenceConfig, u64, u64, u32),
    poses: std::sync::Arc<[Vector3<f64>]>,
}

impl ReferenceTable {
    /// The poses of ticks `0..=ticks` of a generator made with these arguments.
    pub fn new(
        config: &ReferenceConfig,
        d_m: f64,
        period_s: f64,
        substeps: u32,
        ticks: u64,
    ) -> Result<Self, ParameterError> {
        let mut tables = Self::for_offsets(config, &[d_m], period_s, substeps, ticks)?;
        tables.pop().ok_or(ParameterError {
            field: "d_m",
            value: d_m,
            allowed: "one point-C offset",
        })
    }

    /// The tables of several point-C offsets `d_m` (one per offset, in order), integrated
    /// together: the heading and the desired velocities do not depend on `d_m`, so their sines
    /// are computed once for all. Each table equals [`Self::new`]'s for its offset, bit for bit.
    pub fn for_offsets(
        config: &ReferenceConfig,
        d_m: &[f64],
        period_s: f64,
        substeps: u32,
        ticks: u64,
    ) -> Result<Vec<Self>, ParameterError> {
        let generators = d_m
            .iter()
            .map(|d| ReferenceGenerator::new(config, *d, period_s, substeps))
            .collect::<Result<Vec<_>, _>>()?;
        let Some(first) = generators.first() else {
            return Ok(Vec::new());
        };
        let capacity = usize::try_from(ticks).unwrap_or(0).saturating_add(1);
        if first.trajectory.is_some() {
            // A trajectory's heading depends on the offset: each table from its own generator.
            return Ok(generators
                .into_iter()
                .map(|mut g| {
                    let mut poses = Vec::with_capacity(capacity);
                    poses.push(g.pose);
                    for tick in 1..=ticks {
                        g.advance_to(tick);
                        poses.push(g.pose);
                    }
                    Self {
                        key: Self::key_of(&g),
                        poses: poses.into(),
                    }
                })
                .collect());
        }
        let mut poses: Vec<Vec<Vector3<f64>>> = generators
            .iter()
            .map(|g| {
                let mut poses = Vec::with_capacity(capacity);
                poses.push(g.pose);
                poses
            })
            .collect();
        let mut x: Vec<f64> = generators.iter().map(|g| g.pose.x).collect();
        let mut y: Vec<f64> = generators.iter().map(|g| g.pose.y).collect();
        let mut heading_rad = first.pose.z;
        for tick in 0..ticks {
            first.integrate_tick(tick, &mut heading_rad, &mut x, &mut y, d_m);
            for (l, poses) in poses.iter_mut().enumerate() {
                poses.push(Vector3::new(x[l], y[l], heading_rad));
            }
        }
        Ok(generators
            .iter()
            .zip(poses)
            .map(|(g, poses)| Self {
                key: Self::key_of(g),
                poses: poses.into(),
            })
            .collect())
    }

    /// What a generator must match to read a table: its configuration, offset, period and
    /// sub-steps.
    fn key_of(generator: &ReferenceGenerator) -> (ReferenceConfig, u64, u64, u32) {
        (
            generator.config.clone(),
            generator.d_m.to_bits(),
            generator.period_s.to_bits(),
            generator.substeps,
        )
    }

    fn fits(&self, generator: &ReferenceGenerator) -> bool {
        let (config, d_m, period_s, substeps) = &self.key;
        *config == generator.config
            && *d_m == generator.d_m.to_bits()
            && *period_s == generator.period_s.to_bits()
            && *substeps == generator.substeps
    }
}

impl ReferenceGenerator {
    /// A generator at tick 0 for point C at `d_m` ahead of the axle.
    pub fn new(
        config: &ReferenceConfig,
        d_m: f64,
        period_s: f64,
        substeps: u32,
    ) -> Result<Self, ParameterError> {
        config.validate()?;
        ParameterError::check_non_negative("d_m", d_m)?;
        ParameterError::check_positive("period_s", period_s)?;
        if substeps == 0 {
            return Err(ParameterError {
                field: "substeps",
                value: 0.0,
                allowed: "an integer from 1 to 1000",
            });
        }
        let trajectory = match config.kind {
            ReferenceKind::Paper => None,
            ReferenceKind::Trajectory | ReferenceKind::Path => config.trajectory.clone(),
        };
        let pose = match &trajectory {
            None => Vector3::from(config.initial_pose),
            Some(trajectory) => {
                let start = trajectory.motion(0.0, &mut 0).position;
                Vector3::new(start[0], start[1], trajectory.initial_heading_rad())
            }
        };
        if trajectory.is_some() {
            ParameterError::check_positive("d_m (a trajectory's point C)", d_m)?;
        }
        Ok(Self {
            // Without the file's name: a reset (`clone_from`) in the loop then copies no string.
            config: ReferenceConfig {
                file: None,
                ..config.clone()
            },
            trajectory: trajectory.map(|t| (t, 0)),
            d_m,
            period_s,
            substeps,
            substep_s: period_s / f64::from(substeps),
            tick: 0,
            pose,
            table: None,
            mission: None,
        })
    }

    /// Reads its poses from `table` from now on where the table was made for the same
    /// configuration (returns whether it was); beyond the table's last tick it integrates again.
    pub fn share(&mut self, table: &ReferenceTable) -> bool {
        let fits = table.fits(self);
        if fits {
            self.table = Some(table.clone());
        }
        fits
    }

    /// The tick the desired pose belongs to.
    pub fn tick(&self) -> u64 {
        self.tick
    }

    /// Desired pose at [`Self::tick`].
    pub fn pose(&self) -> [f64; 3] {
        self.pose.into()
    }

    /// Puts the generator at `tick` with `pose` (warm restart from a snapshot).
    pub fn restore(&mut self, tick: u64, pose: [f64; 3]) {
        self.tick = tick;
        self.pose = Vector3::from(pose);
        if let Some((trajectory, segment)) = &mut self.trajectory {
            trajectory.motion(tick as f64 * self.period_s, segment);
        }
    }

    /// The live mission followed, if one started.
    pub fn mission(&self) -> Option<&MissionState> {
        self.mission.as_ref()
    }

    /// Follows `trajectory` as mission `id` from the current tick (its time 0), blended in over
    /// `blend_ticks` (at least 1) from what the reference does now ([`crate::mission`]); refused
    /// while an earlier mission is still blending in. Allocation-free (the `Arc` is moved in; the
    /// one it replaces is dropped here: its owner keeps its own clone so that no trajectory is
    /// freed in the loop).
    pub fn start_mission(
        &mut self,
        id: u32,
        trajectory: Arc<Trajectory>,
        blend_ticks: u64,
    ) -> Result<(), MissionRefused> {
        if let Some(MissionState {
            id: blending,
            followed,
            blend: Some(blend),
        }) = &self.mission
        {
            let left = (followed.start_tick + blend.ticks).saturating_sub(self.tick);
            return Err(MissionRefused::Blending {
                id: *blending,
                left,
            });
        }
        let from = match self.mission.take() {
            Some(previous) => BlendFrom::Trajectory(previous.followed),
            None => match self.trajectory.take() {
                Some((trajectory, segment)) => BlendFrom::Trajectory(Followed {
                    trajectory,
                    segment,
                    start_tick: 0,
                }),
                None => BlendFrom::Paper {
                    pose: self.pose.into(),
                },
            },
        };
        // The scenario's poses no longer apply.
        self.table = None;
        self.mission = Some(MissionState {
            id,
            followed: Followed {
                trajectory,
                segment: 0,
                start_tick: self.tick,
            },
            blend: Some(Blend {
                from,
                ticks: blend_ticks.max(1),
            }),
        });
        Ok(())
    }

    /// Integrates forward to `tick` (no-op when already there). Returns `false`, leaving the state
    /// unchanged, when `tick` is in the past. Cost is proportional to the ticks advanced.
    pub fn advance_to(&mut self, tick: u64) -> bool {
        if tick < self.tick {
            return false;
        }
        if let Some(mut mission) = self.mission.take() {
            while self.tick < tick {
                self.advance_mission_tick(&mut mission);
            }
            self.mission = Some(mission);
            return true;
        }
        if let Some(pose) = self
            .table
            .as_ref()
            .and_then(|t| t.poses.get(usize::try_from(tick).ok()?))
        {
            self.pose = *pose;
            self.tick = tick;
            return true;
        }
        if let Some((trajectory, segment)) = &mut self.trajectory {
            // Point C's position is the spline's; the heading is integrated (RK4, the substeps).
            while self.tick < tick {
                let t0 = self.tick as f64 * self.period_s;
                let heading_rad = trajectory.integrate_heading(
                    self.d_m,
                    t0,
                    self.pose.z,
                    self.substep_s,
                    self.substeps,
                    segment,
                );
                self.tick += 1;
                let position = trajectory
                    .motion(self.tick as f64 * self.period_s, segment)
                    .position;
                self.pose = Vector3::new(position[0], position[1], heading_rad);
            }
            return true;
        }
        while self.tick < tick {
            let (mut x, mut y, mut heading_rad) = (self.pose.x, self.pose.y, self.pose.z);
            self.integrate_tick(
                self.tick,
                &mut heading_rad,
                std::slice::from_mut(&mut x),
                std::slice::from_mut(&mut y),
                &[self.d_m],
            );
            self.pose = Vector3::new(x, y, heading_rad);
            self.tick += 1;
        }
        true
    }

    /// Integrates the desired pose from `tick` to `tick + 1` (RK4, `substeps` sub-steps) for
    /// point C at each offset `d_m[l]`, from `(x_m[l], y_m[l])` and the common `heading_rad`.
    ///
    /// This is `rk4_step` on eq. 2 with `(v_d, w_d)(t)`, written out: the derivative depends on
    /// the heading and the time only, so the stages' `(sin, cos)` of the heading and the desired
    /// velocities are shared by every offset, and each offset adds its own `x`, `y` with the
    /// operations `rk4_step` performs, in its order.
    fn integrate_tick(
        &self,
        tick: u64,
        heading_rad: &mut f64,
        x_m: &mut [f64],
        y_m: &mut [f64],
        d_m: &[f64],
    ) {
        let t0 = tick as f64 * self.period_s;
        let phase = AngleNear::new(self.config.w_d_angle_rad(t0));
        let heading = AngleNear::new(*heading_rad);
        let h = self.substep_s;
        let half = 0.5 * h;
        let sixth = h / 6.0;
        for j in 0..self.substeps {
            let t = t0 + f64::from(j) * h;
            let z = *heading_rad;
            // The four stages: (v_d, w_d, sin, cos); the heading's stage values as rk4_step
            // forms them (`y + k * h`, whose third component is `z + w_d * h`).
            let stage = |t_s: f64, z: f64| {
                let [v, w] = self.config.velocity_near(t_s, &phase);
                let (sin, cos) = heading.sin_cos(z);
                (v, w, sin, cos)
            };
            let k1 = stage(t, z);
            let k2 = stage(t + half, z + k1.1 * half);
            let k3 = stage(t + half, z + k2.1 * half);
            let k4 = stage(t + h, z + k3.1 * h);
            for ((x, y), d) in x_m.iter_mut().zip(y_m.iter_mut()).zip(d_m) {
                // point_c_velocity_from: [v cos - d w sin, v sin + d w cos, w].
                let kx = |(v, w, sin, cos): (f64, f64, f64, f64)| v * cos - d * w * sin;
                let ky = |(v, w, sin, cos): (f64, f64, f64, f64)| v * sin + d * w * cos;
                *x += (kx(k1) + (kx(k2) + kx(k3)) * 2.0 + kx(k4)) * sixth;
                *y += (ky(k1) + (ky(k2) + ky(k3)) * 2.0 + ky(k4)) * sixth;
            }
            *heading_rad = z + (k1.1 + (k2.1 + k3.1) * 2.0 + k4.1) * sixth;
        }
    }

    /// One tick of a mission: the heading integrated through point C's kinematics (RK4, the
    /// sub-steps) on the mission's motion, blended in from the old reference while the blend
    /// lasts; the old reference advanced with it; the blend ended at its last tick.
    fn advance_mission_tick(&mut self, mission: &mut MissionState) {
        let this = self;
        let (h, d) = (this.period_s, this.d_m);
        let local0 = (this.tick - mission.followed.start_tick) as f64 * h;
        let Some(blend) = &mut mission.blend else {
            let followed = &mut mission.followed;
            let heading_rad = followed.trajectory.integrate_heading(
                d,
                local0,
                this.pose.z,
                this.substep_s,
                this.substeps,
                &mut followed.segment,
            );
            this.tick += 1;
            let local = (this.tick - followed.start_tick) as f64 * h;
            let [x, y] = followed
                .trajectory
                .motion(local, &mut followed.segment)
                .position;
            this.pose = Vector3::new(x, y, heading_rad);
            return;
        };
        // The old reference's motion at the tick's start (for the paper's: the Taylor expansion
        // of its position within the tick, its velocity exact).
        let start = this.old_motion(&mut blend.from, 0.0);
        let blend_s = blend.ticks as f64 * h;
        let anchor = AngleNear::new(this.pose.z);
        let mut velocity = |tau: f64| {
            let old = this.old_motion_within(&mut blend.from, &start, tau);
            let new = mission
                .followed
                .trajectory
                .motion(local0 + tau, &mut mission.followed.segment);
            let [s, ds, dds] = smoothstep((local0 + tau) / blend_s);
            mission::blended(&old, &new, [s, ds / blend_s, dds / (blend_s * blend_s)]).velocity
        };
        let rate = |[xdot, ydot]: [f64; 2], z: f64| {
            let (sin, cos) = anchor.sin_cos(z);
            (ydot * cos - xdot * sin) / d
        };
        let (hs, mut phi) = (this.substep_s, this.pose.z);
        let mut begin = velocity(0.0);
        for j in 0..this.substeps {
            let tau = f64::from(j) * hs;
            let middle = velocity(tau + 0.5 * hs);
            let end = velocity(tau + hs);
            let k1 = rate(begin, phi);
            let k2 = rate(middle, phi + k1 * 0.5 * hs);
            let k3 = rate(middle, phi + k2 * 0.5 * hs);
            let k4 = rate(end, phi + k3 * hs);
            phi += (k1 + (k2 + k3) * 2.0 + k4) * (hs / 6.0);
            begin = end;
        }
        // The old reference one tick on.
        if let BlendFrom::Paper { pose } = &mut blend.from {
            let (mut x, mut y, mut heading) = (pose[0], pose[1], pose[2]);
            this.integrate_tick(
                this.tick,
                &mut heading,
                std::slice::from_mut(&mut x),
                std::slice::from_mut(&mut y),
                &[d],
            );
            *pose = [x, y, heading];
        }
        this.tick += 1;
        let elapsed = this.tick - mission.followed.start_tick;
        let here = this.mission_motion(mission);
        this.pose = Vector3::new(here.position[0], here.position[1], phi);
        if elapsed >= mission.blend.as_ref().map_or(0, |b| b.ticks) {
            mission.blend = None;
        }
    }

    /// The old reference's motion of point C at the current tick plus `tau` s: exact at `tau =
    /// 0` (position, velocity, acceleration).
    fn old_motion(&self, from: &mut BlendFrom, tau: f64) -> PointMotion {
        let h = self.period_s;
        match from {
            BlendFrom::Trajectory(followed) => {
                let local = (self.tick - followed.start_tick) as f64 * h + tau;
                followed.trajectory.motion(local, &mut followed.segment)
            }
            BlendFrom::Paper { pose } => self.paper_motion(pose),
        }
    }

    /// Point C's motion on the paper's reference at the current tick, its pose `pose`.
    fn paper_motion(&self, pose: &[f64; 3]) -> PointMotion {
        let t = self.tick as f64 * self.period_s;
        let (velocity, acceleration) = self.config.velocity_acceleration(t);
        point_c_motion(
            [pose[0], pose[1]],
            pose[2],
            velocity,
            acceleration,
            self.d_m,
        )
    }

    /// [`Self::old_motion`] within the tick: a trajectory's exact; the paper's velocity exact
    /// (its heading analytic: the integral of `w_d`), its position to second order from `start`.
    fn old_motion_within(
        &self,
        from: &mut BlendFrom,
        start: &PointMotion,
        tau: f64,
    ) -> PointMotion {
        let heading_rad = match from {
            BlendFrom::Paper { pose } => pose[2],
            BlendFrom::Trajectory(_) => return self.old_motion(from, tau),
        };
        let c = &self.config;
        let t = self.tick as f64 * self.period_s;
        let turned = if c.w_d_omega_rad_s == 0.0 {
            (c.w_d_offset_rad_s + c.w_d_amplitude_rad_s * c.w_d_phase_rad.sin()) * tau
        } else {
            c.w_d_offset_rad_s * tau
                + c.w_d_amplitude_rad_s / c.w_d_omega_rad_s
                    * (c.w_d_angle_rad(t).cos() - c.w_d_angle_rad(t + tau).cos())
        };
        let mut motion = point_c_motion(
            [0.0; 2],
            heading_rad + turned,
            c.velocity(t + tau),
            [0.0; 2],
            self.d_m,
        );
        for i in 0..2 {
            motion.position[i] =
                start.position[i] + tau * (start.velocity[i] + 0.5 * tau * start.acceleration[i]);
        }
        motion
    }

    /// Point C's desired motion of `mission` at the current tick (blended while the blend lasts).
    /// Read-only: the segment hints are copied (the loop's advance keeps them current), so that
    /// [`Self::desired`] neither clones the mission nor touches its `Arc`s.
    fn mission_motion(&self, mission: &MissionState) -> PointMotion {
        let h = self.period_s;
        let followed = &mission.followed;
        let local = (self.tick - followed.start_tick) as f64 * h;
        let new = followed
            .trajectory
            .motion(local, &mut followed.segment.clone());
        let Some(blend) = &mission.blend else {
            return new;
        };
        let blend_s = blend.ticks as f64 * h;
        let old = match &blend.from {
            BlendFrom::Trajectory(from) => {
                let local = (self.tick - from.start_tick) as f64 * h;
                from.trajectory.motion(local, &mut from.segment.clone())
            }
            BlendFrom::Paper { pose } => self.paper_motion(pose),
        };
        let [s, ds, dds] = smoothstep(local / blend_s);
        mission::blended(&old, &new, [s, ds / blend_s, dds / (blend_s * blend_s)])
    }

    /// The desired state at the current tick.
    pub fn desired(&self) -> DesiredState {
        if let Some(mission) = &self.mission {
            let motion = self.mission_motion(mission);
            let phi = self.pose.z;
            return DesiredState {
                pose: self.pose.into(),
                velocity: trajectory::body_velocities(&motion, phi, self.d_m),
                acceleration: trajectory::body_accelerations(&motion, phi, self.d_m),
            };
        }
        let t = self.tick as f64 * self.period_s;
        if let Some((trajectory, segment)) = &self.trajectory {
            let motion = trajectory.motion(t, &mut segment.clone());
            let phi = self.pose.z;
            return DesiredState {
                pose: self.pose.into(),
                velocity: trajectory::body_velocities(&motion, phi, self.d_m),
                acceleration: trajectory::body_accelerations(&motion, phi, self.d_m),
            };
        }
        let (velocity, acceleration) = self.config.velocity_acceleration(t);
        DesiredState {
            pose: self.pose.into(),
            velocity,
            acceleration,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A straight trajectory of point C from `from` along `angle` at `speed` for `seconds`, then at
    /// rest (samples every 0.1 s), checked with point C at 0.15 m.
    fn straight(from: [f64; 2], angle: f64, speed: f64, seconds: f64) -> Arc<Trajectory> {
        let mut text = String::from("t,x,y\n");
        let samples = (seconds / 0.1).round() as u32;
        for k in 0..=samples {
            let t = f64::from(k) * 0.1;
            let s = speed * t;
            text.push_str(&format!(
                "{t},{},{}\n",
                from[0] + s * angle.cos(),
                from[1] + s * angle.sin()
            ));
        }
        let check = trajectory::TrajectoryCheck {
            d_m: 0.15,
            heading_tolerance_rad: 0.05,
            step_s: 1e-3,
            limits: trajectory::MotionLimits::default(),
        };
        Arc::new(Trajectory::parse_csv("straight.csv", &text, &check).unwrap())
    }

    /// The largest change of each desired quantity from one tick to the next over `ticks` ticks:
    /// `[pose x, y, phi, v, w, vdot, wdot]`.
    fn largest_steps(generator: &mut ReferenceGenerator, ticks: u64) -> [f64; 7] {
        let flat = |d: DesiredState| {
            [
                d.pose[0],
                d.pose[1],
                d.pose[2],
                d.velocity[0],
                d.velocity[1],
                d.acceleration[0],
                d.acceleration[1],
            ]
        };
        let mut last = flat(generator.desired());
        let mut largest = [0.0f64; 7];
        for _ in 0..ticks {
            generator.advance_to(generator.tick() + 1);
            let now = flat(generator.desired());
            for i in 0..7 {
                largest[i] = largest[i].max((now[i] - last[i]).abs());
            }
            last = now;
        }
        largest
    }

    #[test]
    fn a_mission_takes_over_from_the_papers_reference_continuously() {
        let config = ReferenceConfig::default();
        let mut generator = ReferenceGenerator::new(&config, 0.15, 1e-3, 10).unwrap();
        generator.advance_to(20_000);
        // The paper's reference before the switch: how much its state changes in a tick.
        let before = largest_steps(&mut generator.clone(), 200);
        // A mission that starts where point C is but heads 0.4 rad off, at 0.2 m/s.
        let here = generator.desired();
        let [x, y, phi] = here.pose;
        let mission = straight([x, y], phi + 0.4, 0.2, 20.0);
        let at_switch = generator.desired();
        // Without a blend (one tick) the same switch is a jump: what the bounds below exclude.
        let mut abrupt = generator.clone();
        abrupt.start_mission(1, mission.clone(), 1).unwrap();
        let jump = largest_steps(&mut abrupt, 100);
        // Measured: v jumps by 0.12 m/s, w by 0.42 rad/s in one tick.
        assert!(jump[3] > 0.05 && jump[4] > 0.1, "{jump:?}");
        generator.start_mission(1, mission.clone(), 1000).unwrap();
        // At the switch the desired state is the old one.
        let now = generator.desired();
        assert_eq!(now.pose, at_switch.pose);
        for i in 0..2 {
            assert!(
                (now.velocity[i] - at_switch.velocity[i]).abs() < 1e-12,
                "{now:?}"
            );
            assert!(
                (now.acceleration[i] - at_switch.acceleration[i]).abs() < 1e-9,
                "{now:?}"
            );
        }
        // Through the blend: no step, only smooth change (a tick's change within a few times
        // the paper's own and the blend's accelerations: nothing like a jump).
        let during = largest_steps(&mut generator, 1100);
        // Measured: a tick's largest change of x, y 1e-4, 2.8e-4 m (point C at 0.3 and 0.2 m/s),
        // phi 6.5e-4 rad, v 4.9e-4 m/s, w 2.4e-3 rad/s, vdot 5.4e-3 m/s^2, wdot 0.034 rad/s^2
        // (a turn of 0.4 rad blended in over 1 s); the bounds are 2-3x those.
        assert!(
            during[0] < 1e-3 && during[1] < 1e-3,
            "{during:?} vs {before:?}"
        );
        assert!(during[2] < 2e-3, "heading {during:?}");
        assert!(
            during[3] < 1.5e-3 && during[4] < 7.5e-3,
            "velocity {during:?}"
        );
        assert!(
            during[5] < 0.02 && during[6] < 0.1,
            "acceleration {during:?}"
        );
        // After the blend: the mission's own trajectory, exactly.
        assert!(generator.mission().unwrap().blend.is_none());
        let local = (generator.tick() - 20_000) as f64 * 1e-3;
        let expected = mission.motion(local, &mut 0).position;
        assert_eq!([generator.pose()[0], generator.pose()[1]], expected);
        // Its end: at rest at the last sample.
        generator.advance_to(20_000 + 25_000);
        let end = generator.desired();
        assert!(end.velocity.iter().all(|v| v.abs() < 1e-12), "{end:?}");
    }

    #[test]
    fn a_second_mission_waits_for_the_first_to_blend_in_then_takes_over_continuously() {
        let config = ReferenceConfig::default();
        let mut generator = ReferenceGenerator::new(&config, 0.15, 1e-3, 10).unwrap();
        generator.advance_to(1000);
        let [x, y, phi] = generator.pose();
        generator
            .start_mission(1, straight([x, y], phi, 0.3, 30.0), 500)
            .unwrap();
        generator.advance_to(1200);
        let refused = generator.start_mission(2, straight([x, y], phi, 0.1, 5.0), 500);
        assert_eq!(refused, Err(MissionRefused::Blending { id: 1, left: 300 }));
        generator.advance_to(3000);
        let [x, y, phi] = generator.pose();
        let at_switch = generator.desired();
        generator
            .start_mission(2, straight([x, y], phi + 0.2, 0.2, 10.0), 800)
            .unwrap();
        let now = generator.desired();
        for i in 0..2 {
            assert!((now.velocity[i] - at_switch.velocity[i]).abs() < 1e-12);
            assert!((now.acceleration[i] - at_switch.acceleration[i]).abs() < 1e-9);
        }
        let during = largest_steps(&mut generator, 900);
        assert!(during[3] < 1e-3 && during[4] < 5e-3, "{during:?}");
        assert_eq!(generator.mission().map(|m| m.id), Some(2));
    }

    #[test]
    fn velocity_and_acceleration_together_equal_them_apart() {
        let config = ReferenceConfig::default();
        for k in 0..20_000 {
            let t = f64::from(k) * 0.005 - 3.0;
            let (velocity, acceleration) = config.velocity_acceleration(t);
            assert_eq!(
                velocity.map(f64::to_bits),
                config.velocity(t).map(f64::to_bits)
            );
            assert_eq!(
                acceleration.map(f64::to_bits),
                config.acceleration(t).map(f64::to_bits)
            );
        }
    }

    #[test]
    fn a_shared_table_gives_exactly_the_integrated_poses() {
        let config = ReferenceConfig::default();
        let table = ReferenceTable::new(&config, 0.15, 1e-3, 10, 5_000).unwrap();
        let mut own = ReferenceGenerator::new(&config, 0.15, 1e-3, 10).unwrap();
        let mut shared = own.clone();
        assert!(shared.share(&table));
        for tick in [1, 2, 7, 4_999, 5_000, 5_001, 6_000] {
            assert!(own.advance_to(tick) && shared.advance_to(tick));
            assert_eq!(own.pose(), shared.pose(), "tick {tick}");
            assert_eq!(own.desired(), shared.desired());
        }
        // A table of another point C is refused.
        let mut other = ReferenceGenerator::new(&config, 0.16, 1e-3, 10).unwrap();
        assert!(!other.share(&table));
    }

    #[test]
    fn tables_integrated_together_equal_tables_integrated_alone() {
        let config = ReferenceConfig {
            w_d_amplitude_rad_s: 0.8,
            w_d_offset_rad_s: 0.2,
            initial_pose: [0.1, -0.2, 2.0],
            ..ReferenceConfig::default()
        };
        let offsets = [0.15, 0.135, 0.0, 0.9, 0.15 * 1.1];
        let together = ReferenceTable::for_offsets(&config, &offsets, 1e-3, 10, 20_000).unwrap();
        assert_eq!(together.len(), offsets.len());
        for (d, table) in offsets.iter().zip(&together) {
            let alone = ReferenceTable::new(&config, *d, 1e-3, 10, 20_000).unwrap();
            assert_eq!(table.key, alone.key);
            let bits = |t: &ReferenceTable| -> Vec<u64> {
                t.poses
                    .iter()
                    .flat_map(|p| p.iter().map(|v| v.to_bits()))
                    .collect()
            };
            assert_eq!(bits(table), bits(&alone), "d = {d}");
        }
        // The offsets differ, so the tables do.
        assert_ne!(together[0].poses[20_000], together[1].poses[20_000]);
        let err = ReferenceTable::for_offsets(&config, &[0.1, -1.0], 1e-3, 10, 10).unwrap_err();
        assert_eq!(err.field, "d_m");
    }

    #[test]
    fn the_generator_is_rk4_on_point_c_kinematics_bit_for_bit() {
        // The plain formulation: rk4_step on eq. 2, sines anchored at the tick's start.
        use wmr_model::{point_c_velocity_from, rk4_step};
        let config = ReferenceConfig {
            w_d_amplitude_rad_s: 0.9,
            ..ReferenceConfig::default()
        };
        let (d_m, period_s, substeps) = (0.15, 1e-3, 10);
        let mut generator = ReferenceGenerator::new(&config, d_m, period_s, substeps).unwrap();
        let h = period_s / f64::from(substeps);
        let mut pose = Vector3::from(config.initial_pose);
        for tick in 0..5_000u64 {
            let t0 = tick as f64 * period_s;
            let phase = AngleNear::new(config.w_d_angle_rad(t0));
            let heading = AngleNear::new(pose.z);
            for j in 0..substeps {
                let t = t0 + f64::from(j) * h;
                pose = rk4_step(t, &pose, h, |t, q| {
                    let [v_d, w_d] = config.velocity_near(t, &phase);
                    Vector3::from(point_c_velocity_from(d_m, heading.sin_cos(q.z), v_d, w_d))
                });
            }
            assert!(generator.advance_to(tick + 1));
            let bits = |p: [f64; 3]| p.map(f64::to_bits);
            assert_eq!(
                bits(generator.pose()),
                bits(pose.into()),
                "tick {}",
                tick + 1
            );
        }
    }

    #[test]
    fn heading_matches_its_closed_form() {
        // phi_d(t) = (a / omega) (1 - cos(omega t)) for w_d = a sin(omega t).
        let config = ReferenceConfig::default();
        let mut generator = ReferenceGenerator::new(&config, 0.15, 1e-3, 10).unwrap();
        assert!(generator.advance_to(20_000));
        let t = 20.0;
        let a = config.w_d_amplitude_rad_s;
        let omega = config.w_d_omega_rad_s;
        let expected = a / omega * (1.0 - (omega * t).cos());
        assert!((generator.pose()[2] - expected).abs() < 1e-12);
    }

    #[test]
    fn straight_line_when_w_d_is_zero() {
        let config = ReferenceConfig {
            w_d_amplitude_rad_s: 0.0,
            ..ReferenceConfig::default()
        };
        let mut generator = ReferenceGenerator::new(&config, 0.15, 1e-3, 10).unwrap();
        generator.advance_to(1000);
        let [x, y, phi] = generator.pose();
        assert!((x - 0.3).abs() < 1e-12 && y.abs() < 1e-15 && phi == 0.0);
    }

    #[test]
    fn refuses_to_go_back_in_time() {
        let mut generator =
            ReferenceGenerator::new(&ReferenceConfig::default(), 0.15, 1e-3, 10).unwrap();
        generator.advance_to(10);
        let pose = generator.pose();
        assert!(!generator.advance_to(9));
        assert_eq!(generator.pose(), pose);
        assert_eq!(generator.tick(), 10);
    }
}
